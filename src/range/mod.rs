//! Robust over a range of a parameter, not only at a point.
//!
//! First-order desensitization ([`crate::robust`]) zeroes `S = ∂x/∂η` at `tf`: the residual
//! vibration grows like `|Δη|²` away from the nominal value instead of `|Δη|`, which protects a
//! neighbourhood of the nominal value but says nothing about a specified interval
//! `η ∈ [η_lo, η_hi]`. This module builds range plans on top of the public API, as plant
//! wrappers, so that every solver (shooting, collocation, the σ-ramp) works unchanged and every
//! derivative still comes from forward-mode AD:
//!
//! | item | what it is |
//! |---|---|
//! | [`SecondOrder`] | the plant augmented with `S = ∂x/∂η`, `S' = f_x S + f_η` by one dual pass; desensitizing it gives `∂²x/∂η²` (the ZVD analogue) |
//! | [`Ensemble`] | `N` copies of the plant at sampled values of `η` driven by one control: every copy at rest (hard), or a weighted penalty on their terminal residual energy, mean or `p`-norm (smooth minimax) |
//! | [`vibration_limited`], [`cost_limited`], [`pareto_front`] | the least-cost penalty plan whose worst-case residual over a dense grid is `≤ V`; the most robust one within an effort budget; the front cost against worst-case residual |
//! | [`reduce_redundant`], [`solve_robust_reduced`] | structurally dependent terminal conditions found by a rank-revealing selection of their Jacobian, dropped, and reported |
//! | [`RangeRequest`], [`plan_over_range`] | one range plan from a declarative request (the `desens` tool's `--range` and problem files' `range`), evaluated next to the first-order plan |
//! | [`RangeResiduals`], [`range_residuals`] | the residual as the user measures it (peak of an output after `tf`) on a grid over the interval |
//!
//! # Sample points
//!
//! [`SamplePoints::GaussLegendre`] puts the copies at the Gauss–Legendre nodes of the interval
//! with the normalised quadrature weights, so that the mean penalty `Σ ωᵢ Eᵢ` approximates the
//! average residual energy `∫ E(η) dη / |I|` with degree `2N − 1`;
//! [`SamplePoints::Chebyshev`] uses the Chebyshev points of the first kind (equal weights), which
//! reach closer to the ends of the interval, where the worst case usually is.
//!
//! # Limits
//! One uncertain parameter per range (several parameters multiply the copies); the residual
//! energy of the penalty is a quadratic form `Σ q_k (x_k − x_f,k)²` chosen by the user
//! (for a lightly damped oscillator its energy at the nominal parameters). The numbers measured
//! on test case I are in `docs/robustness.md`.

mod design;
mod ensemble;
mod redundant;
mod request;
mod second_order;

pub use design::{
    DesignOptions, ParetoPoint, VibrationLimitedPlan, cost_limited, pareto_front, vibration_limited,
};
pub use ensemble::{
    Aggregate, Ensemble, EnsembleOptions, EnsemblePlan, EnsembleTerminal, Penalty,
    ensemble_problem, solve_ensemble,
};
pub use redundant::{
    DroppedCondition, ReducedRobustPlan, RedundancyReport, reduce_redundant, solve_robust_reduced,
};
pub use request::{RangeOutcome, RangePlanKind, RangeRequest, plan_over_range};
pub use second_order::{SecondOrder, SecondOrderPlan, second_order_problem, solve_second_order};

use crate::analysis::{AnalysisError, Evaluator, ResidualWindow, residual_vibration, sweep};
use crate::continuation::ContinuationError;
use crate::error::{Error, ProblemError, ShootingError};
use crate::solution::Solution;
use serde::{Deserialize, Serialize};

/// Failures of the range layer.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RangeError {
    /// Building a problem failed.
    #[error(transparent)]
    Problem(#[from] ProblemError),
    /// A residual evaluation failed.
    #[error(transparent)]
    Analysis(#[from] AnalysisError),
    /// Evaluating a shooting residual or Jacobian failed.
    #[error(transparent)]
    Shooting(#[from] ShootingError),
    /// A solve of `stage` failed with an error.
    #[error("{stage} failed: {source}")]
    Solve {
        /// Which solve.
        stage: &'static str,
        /// The solver's error.
        source: Box<Error>,
    },
    /// A solve of `stage` did not converge; the last iterate is attached.
    #[error("{stage} did not converge (residual {residual_norm:e})")]
    NotConverged {
        /// Which solve.
        stage: &'static str,
        /// Max-norm of its residual.
        residual_norm: f64,
        /// The last iterate.
        last: Box<Solution>,
    },
    /// A continuation of `stage` stalled; the error carries the last good solution.
    #[error("{stage}: {source}")]
    Continuation {
        /// Which homotopy.
        stage: &'static str,
        /// The driver's error.
        source: Box<ContinuationError>,
    },
    /// The range parameter is not a parameter of the plant.
    #[error("unknown range parameter {name:?}; the plant has {available:?}")]
    UnknownParameter {
        /// The name given.
        name: String,
        /// The plant's parameter names.
        available: Vec<String>,
    },
    /// The interval is empty, not finite, or does not contain the nominal value.
    #[error("invalid range [{lo}, {hi}] around the nominal value {nominal}: {reason}")]
    InvalidRange {
        /// Lower end.
        lo: f64,
        /// Upper end.
        hi: f64,
        /// Nominal value of the parameter.
        nominal: f64,
        /// What is wrong.
        reason: &'static str,
    },
    /// An option is out of range.
    #[error("invalid {name} = {value}")]
    InvalidOption {
        /// The option.
        name: &'static str,
        /// Its value.
        value: f64,
    },
    /// An input has the wrong length.
    #[error("dimension mismatch in {what}: expected {expected}, found {found}")]
    DimensionMismatch {
        /// Which input.
        what: &'static str,
        /// Expected length.
        expected: usize,
        /// Actual length.
        found: usize,
    },
    /// No penalty weight up to the largest tried meets the vibration limit.
    #[error(
        "no plan meets the vibration limit {limit:e} up to weight {weight:e} (best worst case {best:e})"
    )]
    LimitNotReached {
        /// The tolerable residual `V`.
        limit: f64,
        /// The largest weight tried.
        weight: f64,
        /// The smallest worst-case residual reached.
        best: f64,
    },
    /// Terminal conditions on the plant state (not sensitivities) are dependent: the problem
    /// itself is ill-posed and no sensitivity condition can be dropped to fix it.
    #[error("the terminal conditions on the states {names:?} are dependent on the others")]
    DependentStateConditions {
        /// Their names.
        names: Vec<String>,
    },
}

pub(crate) fn require_converged(stage: &'static str, s: Solution) -> Result<Solution, RangeError> {
    if s.converged() {
        Ok(s)
    } else {
        Err(RangeError::NotConverged {
            stage,
            residual_norm: s.residual_norm,
            last: Box::new(s),
        })
    }
}

pub(crate) fn solve_error(stage: &'static str) -> impl Fn(Error) -> RangeError {
    move |e| RangeError::Solve {
        stage,
        source: Box::new(e),
    }
}

/// Where the copies of an [`Ensemble`] sit in the interval.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum SamplePoints {
    /// The `N` Gauss–Legendre nodes, with the quadrature weights (normalised to sum 1).
    GaussLegendre(usize),
    /// The `N` Chebyshev points of the first kind `cos((2k − 1)π / 2N)`, equal weights.
    Chebyshev(usize),
}

impl SamplePoints {
    /// Nodes on `[-1, 1]` (increasing) and weights summing to 1.
    pub fn unit_nodes(&self) -> (Vec<f64>, Vec<f64>) {
        match *self {
            SamplePoints::GaussLegendre(n) => gauss_legendre(n),
            SamplePoints::Chebyshev(n) => {
                let mut x: Vec<f64> = (1..=n)
                    .map(|k| ((2 * k - 1) as f64 * std::f64::consts::PI / (2 * n) as f64).cos())
                    .collect();
                x.reverse();
                (x, vec![1.0 / n as f64; n])
            }
        }
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        match *self {
            SamplePoints::GaussLegendre(n) | SamplePoints::Chebyshev(n) => n,
        }
    }

    /// True when there are no points.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Gauss–Legendre nodes and normalised weights by Newton's method on `P_n` (three-term
/// recurrence), started at the Chebyshev-like guesses `cos(π (i − 1/4) / (n + 1/2))`.
fn gauss_legendre(n: usize) -> (Vec<f64>, Vec<f64>) {
    let mut x = vec![0.0; n];
    let mut w = vec![0.0; n];
    for i in 0..n {
        let mut z = (std::f64::consts::PI * (i as f64 + 0.75) / (n as f64 + 0.5)).cos();
        let mut dp = 1.0;
        for _ in 0..100 {
            let (mut p0, mut p1) = (1.0, z);
            for k in 2..=n {
                let p2 = ((2 * k - 1) as f64 * z * p1 - (k - 1) as f64 * p0) / k as f64;
                p0 = p1;
                p1 = p2;
            }
            if n == 1 {
                p0 = 1.0;
                p1 = z;
            }
            dp = n as f64 * (z * p1 - p0) / (z * z - 1.0);
            let step = p1 / dp;
            z -= step;
            if step.abs() < 1e-15 {
                break;
            }
        }
        x[n - 1 - i] = z;
        w[n - 1 - i] = 1.0 / ((1.0 - z * z) * dp * dp); // 2/((1-z²)P'²), halved
    }
    (x, w)
}

/// A range of one parameter: `name ∈ [lo, hi]`, sampled by `points`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RangeSpec {
    /// The uncertain parameter.
    pub parameter: String,
    /// Lower end of the interval.
    pub lo: f64,
    /// Upper end of the interval.
    pub hi: f64,
    /// Where the copies of an ensemble sit.
    pub points: SamplePoints,
}

impl RangeSpec {
    /// `parameter ∈ [lo, hi]` sampled by `points`.
    pub fn new(parameter: &str, lo: f64, hi: f64, points: SamplePoints) -> Self {
        Self {
            parameter: parameter.into(),
            lo,
            hi,
            points,
        }
    }

    /// Index of the parameter among `names`, with the interval checked against `nominal`.
    pub(crate) fn resolve(&self, names: &[String], nominal: &[f64]) -> Result<usize, RangeError> {
        let Some(index) = names.iter().position(|n| *n == self.parameter) else {
            return Err(RangeError::UnknownParameter {
                name: self.parameter.clone(),
                available: names.to_vec(),
            });
        };
        let p = nominal[index];
        let bad = |reason| RangeError::InvalidRange {
            lo: self.lo,
            hi: self.hi,
            nominal: p,
            reason,
        };
        if !(self.lo.is_finite() && self.hi.is_finite()) {
            return Err(bad("the ends must be finite"));
        }
        if self.hi <= self.lo {
            return Err(bad("the interval is empty"));
        }
        if !(self.lo <= p && p <= self.hi) {
            return Err(bad("the nominal value must lie in the interval"));
        }
        if self.points.is_empty() {
            return Err(RangeError::InvalidOption {
                name: "sample points",
                value: 0.0,
            });
        }
        Ok(index)
    }

    /// The sampled parameter values and their weights.
    pub fn samples(&self) -> (Vec<f64>, Vec<f64>) {
        let (x, w) = self.points.unit_nodes();
        let mid = 0.5 * (self.lo + self.hi);
        let half = 0.5 * (self.hi - self.lo);
        (x.iter().map(|&s| mid + half * s).collect(), w)
    }

    /// `count ≥ 2` equally spaced values from `lo` to `hi` (the dense check grid).
    pub fn grid(&self, count: usize) -> Vec<f64> {
        let count = count.max(2);
        (0..count)
            .map(|i| self.lo + (self.hi - self.lo) * i as f64 / (count - 1) as f64)
            .collect()
    }
}

/// Residual of one plan at each value of a grid over the interval.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RangeResiduals {
    /// The parameter values.
    pub grid: Vec<f64>,
    /// The residual (peak of the output after `tf`) at each.
    pub residuals: Vec<f64>,
}

impl RangeResiduals {
    /// The worst case `max_i r_i` and the value of the parameter where it occurs.
    pub fn worst_case(&self) -> (f64, f64) {
        self.grid.iter().zip(&self.residuals).fold(
            (f64::NEG_INFINITY, f64::NAN),
            |(r, v), (&g, &x)| {
                if x > r || x.is_nan() { (x, g) } else { (r, v) }
            },
        )
    }
}

/// The peak residual vibration of `window.output` after the end of the motion, as the user
/// measures it, for the parameter `index` set to each value of `grid` (a parallel
/// [`crate::analysis::sweep`]).
pub fn range_residuals<E: Evaluator + Clone + Send>(
    evaluator: &E,
    index: usize,
    grid: &[f64],
    window: &ResidualWindow,
) -> Result<RangeResiduals, RangeError> {
    let tf = evaluator.motion_end();
    let residuals = sweep(evaluator, index, grid, None, |ev, p| {
        let trajectory = ev.simulate(p, tf + window.duration)?;
        Ok(residual_vibration(&trajectory, tf, p, window)?.peak)
    })?;
    Ok(RangeResiduals {
        grid: grid.to_vec(),
        residuals,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gauss_legendre_integrates_degree_2n_minus_1() {
        for n in 1..7 {
            let (x, w) = SamplePoints::GaussLegendre(n).unit_nodes();
            assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-14);
            assert!(x.windows(2).all(|p| p[1] > p[0]));
            for deg in 0..2 * n {
                let q: f64 = x.iter().zip(&w).map(|(x, w)| w * x.powi(deg as i32)).sum();
                let exact = if deg % 2 == 1 {
                    0.0
                } else {
                    1.0 / (deg as f64 + 1.0)
                };
                assert!(
                    (q - exact).abs() < 1e-13,
                    "n = {n}, degree {deg}: {q} vs {exact}"
                );
            }
        }
    }

    #[test]
    fn chebyshev_points_are_the_cosines() {
        let (x, w) = SamplePoints::Chebyshev(3).unit_nodes();
        assert!((x[0] + 3f64.sqrt() / 2.0).abs() < 1e-15 && x[1].abs() < 1e-15);
        assert_eq!(w, vec![1.0 / 3.0; 3]);
    }
}
