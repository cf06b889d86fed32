//! The solution object: dense output, cost, residuals, work counters and termination.
//!
//! A [`Solution`] stores the Hamiltonian state `y = [z, λ]` at every accepted integration step
//! (the *knots*) together with `y' = G(y)` and `y'' = G_y G`, so that [`Solution::evaluate`] is a
//! quintic Hermite interpolant, accurate to `O(h⁶)` in the step size. It serializes with serde
//! and is a valid warm start ([`crate::shooting::Guess::Solution`]) for the next solve.

use crate::nonlinear::IterationRecord;
use nalgebra::DVector;
use serde::{Deserialize, Serialize};

pub use crate::nonlinear::Termination;

/// One dense-output knot.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Knot {
    /// Time.
    pub t: f64,
    /// `y = [z, λ]`.
    pub y: Vec<f64>,
    /// `y'`.
    pub dy: Vec<f64>,
    /// `y''`.
    pub ddy: Vec<f64>,
    /// `u*(t, y)`.
    pub u: Vec<f64>,
}

/// Work done by a solve.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct SolveCounters {
    /// Newton (or LM) iterations, summed over continuation steps.
    pub newton_iterations: u64,
    /// Evaluations of the shooting (or collocation) residual.
    pub residual_evaluations: u64,
    /// Evaluations of its Jacobian.
    pub jacobian_evaluations: u64,
    /// Evaluations of the Hamiltonian vector field.
    pub rhs_evaluations: u64,
    /// Jacobian–vector products of the vector field.
    pub jacobian_vector_products: u64,
    /// Accepted integration steps.
    pub integration_steps: u64,
    /// Continuation steps attempted (0 for a plain solve).
    pub continuation_steps: u64,
}

impl SolveCounters {
    /// Adds another solve's counts.
    pub fn add(&mut self, other: &SolveCounters) {
        self.newton_iterations += other.newton_iterations;
        self.residual_evaluations += other.residual_evaluations;
        self.jacobian_evaluations += other.jacobian_evaluations;
        self.rhs_evaluations += other.rhs_evaluations;
        self.jacobian_vector_products += other.jacobian_vector_products;
        self.integration_steps += other.integration_steps;
        self.continuation_steps += other.continuation_steps;
    }
}

/// A structural defect of a [`Solution`], found by [`Solution::validate`].
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("not a valid solution: knot {knot}: {defect}")]
pub struct SolutionDefect {
    /// Index of the first defective knot (0 when the defect is global).
    pub knot: usize,
    /// What is wrong.
    pub defect: &'static str,
}

/// Failures of [`Solution::from_json`].
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SolutionError {
    /// The text is not JSON of a solution's shape.
    #[error("not a solution in JSON: {0}")]
    Json(#[from] serde_json::Error),
    /// Well-formed, but not a usable solution.
    #[error(transparent)]
    Invalid(#[from] SolutionDefect),
}

/// A solved (or last-iterate) TPBVP.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Solution {
    /// Which method produced it, e.g. `"multiple shooting (tsit45)"`.
    pub method: String,
    /// Plant states `n`.
    pub states: usize,
    /// Controls `m`.
    pub controls: usize,
    /// Names of the desensitized parameters (`q` of them).
    pub desensitized: Vec<String>,
    /// Initial time.
    pub t0: f64,
    /// Final time.
    pub tf: f64,
    /// Shooting nodes (interval boundaries, including `t0` and `tf`).
    pub nodes: Vec<f64>,
    /// Dense-output knots in increasing time (node times appear twice, once per side).
    pub knots: Vec<Knot>,
    /// The cost `J = φ(x(tf)) + ∫ L dt`, by Gauss–Legendre quadrature on the dense output.
    pub cost: f64,
    /// Max-norm of the boundary conditions at the returned solution.
    pub boundary_residual: f64,
    /// Per-interval residual measure: the max-norm continuity defect at each shooting
    /// interval's end (shooting), or the RMS relative collocation residual (collocation).
    pub interval_defects: Vec<f64>,
    /// Max-norm of the whole nonlinear residual (boundary conditions and continuity).
    pub residual_norm: f64,
    /// Work counters.
    pub counters: SolveCounters,
    /// Why the solver stopped.
    pub termination: Termination,
    /// Iteration log of the last nonlinear solve.
    pub log: Vec<IterationRecord>,
    /// The last Newton matrix of the shooting unknowns (not serialized; `None` from
    /// collocation or a file). A warm start from this solution on the same nodes
    /// ([`crate::shooting::Guess::Solution`]) takes it as Newton's first matrix when the
    /// solver reuses Jacobians ([`crate::nonlinear::NonlinearOptions::jacobian_reuse`]), so
    /// the next continuation step or the polish of a coarse plan does not start by
    /// integrating the variational equations. Kept only by solvers that reuse Jacobians, and
    /// shared between clones (a continuation path holds one per step, not one per copy).
    #[serde(skip)]
    pub newton_matrix: Option<std::sync::Arc<nalgebra::DMatrix<f64>>>,
}

/// Quintic Hermite basis on `s ∈ [0, 1]`.
fn hermite5(s: f64) -> [f64; 6] {
    let s2 = s * s;
    let s3 = s2 * s;
    let s4 = s3 * s;
    let s5 = s4 * s;
    [
        1.0 - 10.0 * s3 + 15.0 * s4 - 6.0 * s5,
        s - 6.0 * s3 + 8.0 * s4 - 3.0 * s5,
        0.5 * (s2 - 3.0 * s3 + 3.0 * s4 - s5),
        10.0 * s3 - 15.0 * s4 + 6.0 * s5,
        -4.0 * s3 + 7.0 * s4 - 3.0 * s5,
        0.5 * (s3 - 2.0 * s4 + s5),
    ]
}

/// Derivative of the quintic Hermite basis with respect to `s`.
fn hermite5_derivative(s: f64) -> [f64; 6] {
    let s2 = s * s;
    let s3 = s2 * s;
    let s4 = s3 * s;
    [
        -30.0 * s2 + 60.0 * s3 - 30.0 * s4,
        1.0 - 18.0 * s2 + 32.0 * s3 - 15.0 * s4,
        0.5 * (2.0 * s - 9.0 * s2 + 12.0 * s3 - 5.0 * s4),
        30.0 * s2 - 60.0 * s3 + 30.0 * s4,
        -12.0 * s2 + 28.0 * s3 - 15.0 * s4,
        0.5 * (3.0 * s2 - 8.0 * s3 + 5.0 * s4),
    ]
}

impl Solution {
    /// Length `N = n(1+q)` of the augmented state.
    pub fn augmented_states(&self) -> usize {
        self.states * (1 + self.desensitized.len())
    }

    /// Length `2N` of the Hamiltonian state `y = [z, λ]` that every knot carries.
    pub fn dimension(&self) -> usize {
        2 * self.augmented_states()
    }

    /// Checks the structure that dense evaluation relies on: a finite, increasing horizon, at
    /// least one state and one control, at least two knots, every `y`, `y'`, `y''` of length
    /// [`Self::dimension`], every `u` of length `m`, finite values, and non-decreasing knot
    /// times inside `[t0, tf]`. Solutions produced by the solvers pass; a solution read from a
    /// file or assembled by hand should be checked before it is evaluated (a defective one
    /// evaluates to NaN where its data are missing, and never panics).
    pub fn validate(&self) -> Result<(), SolutionDefect> {
        let fail = |knot, defect| Err(SolutionDefect { knot, defect });
        if !(self.t0.is_finite() && self.tf.is_finite() && self.tf > self.t0) {
            return fail(0, "the horizon [t0, tf] is not finite and increasing");
        }
        if self.states == 0 || self.controls == 0 {
            return fail(0, "no states or no controls");
        }
        if self.knots.len() < 2 {
            return fail(0, "fewer than two knots");
        }
        let Some(d) = self
            .states
            .checked_mul(1 + self.desensitized.len())
            .and_then(|nz| nz.checked_mul(2))
        else {
            return fail(0, "dimensions overflow");
        };
        let slack = 1e-9 * (self.tf - self.t0);
        let mut last = f64::NEG_INFINITY;
        for (i, k) in self.knots.iter().enumerate() {
            if k.y.len() != d || k.dy.len() != d || k.ddy.len() != d {
                return fail(i, "y, y' and y'' must have length 2 n (1 + q)");
            }
            if k.u.len() != self.controls {
                return fail(i, "u must have one entry per control");
            }
            let finite = k.t.is_finite()
                && k.y
                    .iter()
                    .chain(&k.dy)
                    .chain(&k.ddy)
                    .chain(&k.u)
                    .all(|v| v.is_finite());
            if !finite {
                return fail(i, "non-finite value");
            }
            if k.t < last || k.t < self.t0 - slack || k.t > self.tf + slack {
                return fail(i, "knot times must increase within [t0, tf]");
            }
            last = k.t;
        }
        Ok(())
    }

    /// True when the nonlinear solver converged.
    pub fn converged(&self) -> bool {
        self.termination == Termination::Converged
    }

    /// Index `i` of the knot segment `[knots[i], knots[i+1]]` containing `t` (clamped).
    fn segment(&self, t: f64) -> Option<usize> {
        let k = self.knots.len();
        if k < 2 {
            return None;
        }
        // First knot with time > t; node times appear twice, so step back over empty segments.
        let upper = self.knots.partition_point(|kn| kn.t <= t);
        let mut i = upper.saturating_sub(1).min(k - 2);
        while i > 0 && self.knots[i + 1].t <= self.knots[i].t {
            i -= 1;
        }
        Some(i)
    }

    /// The quintic Hermite interpolant (or its derivative) on the segment containing `t`.
    ///
    /// The result has length [`Self::dimension`]. On a defective solution (see
    /// [`Self::validate`]) entries whose data are missing from a knot are NaN; nothing panics.
    fn interpolate(&self, t: f64, derivative: bool) -> DVector<f64> {
        let d = self.dimension();
        let at = |v: &[f64], r: usize| v.get(r).copied().unwrap_or(f64::NAN);
        let Some(i) = self.segment(t) else {
            return match self.knots.first() {
                Some(k) if !derivative => DVector::from_fn(d, |r, _| at(&k.y, r)),
                Some(k) => DVector::from_fn(d, |r, _| at(&k.dy, r)),
                None => DVector::from_element(d, f64::NAN),
            };
        };
        let (a, b) = (&self.knots[i], &self.knots[i + 1]);
        let h = b.t - a.t;
        if !(h > 0.0) {
            let v = if derivative { &a.dy } else { &a.y };
            return DVector::from_fn(d, |r, _| at(v, r));
        }
        let s = ((t - a.t) / h).clamp(0.0, 1.0);
        let w = if derivative {
            hermite5_derivative(s)
        } else {
            hermite5(s)
        };
        let scale = if derivative { 1.0 / h } else { 1.0 };
        DVector::from_fn(d, |r, _| {
            scale
                * (w[0] * at(&a.y, r)
                    + h * w[1] * at(&a.dy, r)
                    + h * h * w[2] * at(&a.ddy, r)
                    + w[3] * at(&b.y, r)
                    + h * w[4] * at(&b.dy, r)
                    + h * h * w[5] * at(&b.ddy, r))
        })
    }

    /// `y(t) = [z, λ]` at any `t` in `[t0, tf]` (clamped outside), of length
    /// [`Self::dimension`].
    pub fn evaluate(&self, t: f64) -> DVector<f64> {
        self.interpolate(t, false)
    }

    /// `y'(t)` from the dense output.
    pub fn evaluate_derivative(&self, t: f64) -> DVector<f64> {
        self.interpolate(t, true)
    }

    /// Plant state `x(t)`.
    pub fn state(&self, t: f64) -> DVector<f64> {
        self.evaluate(t).rows(0, self.states).into_owned()
    }

    /// Sensitivities `S(t)` (length `n·q`, parameter by parameter).
    pub fn sensitivity(&self, t: f64) -> DVector<f64> {
        let nz = self.augmented_states();
        self.evaluate(t)
            .rows(self.states, nz - self.states)
            .into_owned()
    }

    /// Costates `λ(t)` (length `N`).
    pub fn costate(&self, t: f64) -> DVector<f64> {
        let nz = self.augmented_states();
        self.evaluate(t).rows(nz, nz).into_owned()
    }

    /// Initial costate `λ(t0)`.
    pub fn initial_costate(&self) -> DVector<f64> {
        self.costate(self.t0)
    }

    /// The optimal control `u*(t)` computed from `y(t)` with the problem's Hamiltonian system;
    /// exact to the accuracy of the dense output.
    ///
    /// A solution of another problem (other numbers of states, controls or desensitized
    /// parameters) gives [`crate::pmp::PmpError::DimensionMismatch`]. These checks are O(1),
    /// as this runs at every step of a feed-forward simulation; the knots themselves are
    /// checked by [`Self::validate`] (a defective knot evaluates to NaN, which gives
    /// [`crate::pmp::PmpError::NonFinite`] here).
    pub fn control<P: crate::plant::Plant>(
        &self,
        problem: &crate::problem::Problem<P>,
        t: f64,
    ) -> Result<DVector<f64>, crate::pmp::PmpError> {
        let system = problem.system();
        let mismatch = |what, expected, found| crate::pmp::PmpError::DimensionMismatch {
            what,
            expected,
            found,
        };
        if self.states != system.states() {
            return Err(mismatch("solution states", system.states(), self.states));
        }
        if self.controls != system.controls() {
            return Err(mismatch(
                "solution controls",
                system.controls(),
                self.controls,
            ));
        }
        if self.dimension() != system.dimension() {
            return Err(mismatch(
                "solution dimension 2n(1+q)",
                system.dimension(),
                self.dimension(),
            ));
        }
        let y = self.evaluate(t);
        let mut u = DVector::zeros(self.controls);
        system.optimal_control(t, y.as_slice(), u.as_mut_slice())?;
        Ok(u)
    }

    /// Knot times (the steps of the integrator).
    pub fn times(&self) -> Vec<f64> {
        self.knots.iter().map(|k| k.t).collect()
    }

    /// Serializes to a JSON string.
    pub fn to_json(&self) -> Result<String, serde_json::Error> {
        serde_json::to_string(self)
    }

    /// Reads a solution from JSON and checks it with [`Self::validate`].
    pub fn from_json(text: &str) -> Result<Self, SolutionError> {
        let solution: Self = serde_json::from_str(text)?;
        solution.validate()?;
        Ok(solution)
    }
}

/// Five-point Gauss–Legendre nodes on `[-1, 1]` and weights.
pub(crate) const GAUSS5: [(f64, f64); 5] = [
    (0.0, 0.568_888_888_888_888_9),
    (-0.538_469_310_105_683_1, 0.478_628_670_499_366_5),
    (0.538_469_310_105_683_1, 0.478_628_670_499_366_5),
    (-0.906_179_845_938_664, 0.236_926_885_056_189_1),
    (0.906_179_845_938_664, 0.236_926_885_056_189_1),
];
