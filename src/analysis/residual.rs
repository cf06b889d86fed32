//! Residual-vibration metrics over a window after the end of the motion.

use super::AnalysisError;
use crate::simulate::Trajectory;
use crate::solution::GAUSS5;
use serde::{Deserialize, Serialize};

/// The scalar output whose residual vibration is measured.
#[derive(Clone, Debug)]
pub enum Output {
    /// One state component, `x_i`.
    State(usize),
    /// A linear combination `cᵀ x`.
    Linear(Vec<f64>),
    /// Any function `y(x, p)` of the state and the (perturbed) parameters, e.g. `Γ / c`.
    Function(fn(&[f64], &[f64]) -> f64),
}

impl Output {
    /// Checks the output against a plant with `n` states: a [`Output::State`] index must be
    /// below `n` ([`AnalysisError::StateIndex`]), [`Output::Linear`] weights must number `n`
    /// ([`AnalysisError::DimensionMismatch`]). [`residual_vibration`] and
    /// [`super::residual_spectrum`] call it before evaluating anything.
    pub fn validate(&self, n: usize) -> Result<(), AnalysisError> {
        match self {
            Output::State(i) if *i >= n => Err(AnalysisError::StateIndex {
                index: *i,
                states: n,
            }),
            Output::Linear(c) if c.len() != n => Err(AnalysisError::DimensionMismatch {
                what: "output weights",
                expected: n,
                found: c.len(),
            }),
            _ => Ok(()),
        }
    }

    /// `y(x, p)`. A [`Output::State`] index outside `x` gives NaN (check the output once with
    /// [`Self::validate`] instead of testing every value); [`Output::Linear`] weights are
    /// paired with the entries of `x` that exist.
    pub fn evaluate(&self, x: &[f64], parameters: &[f64]) -> f64 {
        match self {
            Output::State(i) => x.get(*i).copied().unwrap_or(f64::NAN),
            Output::Linear(c) => c.iter().zip(x).map(|(a, b)| a * b).sum(),
            Output::Function(f) => f(x, parameters),
        }
    }

    /// The weights `c` of a linear output (`None` for [`Output::Function`]).
    fn weights(&self, n: usize) -> Option<Vec<f64>> {
        match self {
            Output::State(i) => {
                let mut c = vec![0.0; n];
                if *i < n {
                    c[*i] = 1.0;
                }
                Some(c)
            }
            Output::Linear(c) => Some(c.clone()),
            Output::Function(_) => None,
        }
    }
}

/// Where residual vibration is measured: `output` over `[tf, tf + duration]`.
#[derive(Clone, Debug)]
pub struct ResidualWindow {
    /// The output.
    pub output: Output,
    /// Length of the window after `tf` \[s\]; cover at least one period of the slowest mode.
    pub duration: f64,
}

impl ResidualWindow {
    /// Checks that the duration is positive and finite.
    pub fn validate(&self) -> Result<(), AnalysisError> {
        if self.duration.is_finite() && self.duration > 0.0 {
            Ok(())
        } else {
            Err(AnalysisError::InvalidOption {
                name: "window duration",
                value: self.duration.to_string(),
            })
        }
    }
}

/// Peak and RMS of the residual vibration.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ResidualVibration {
    /// `max |y(t)|` over the window.
    pub peak: f64,
    /// `sqrt(mean y(t)²)` over the window (time average).
    pub rms: f64,
}

/// Peak and RMS of `window.output` over `[from, from + window.duration]` of `trajectory`,
/// measured on its cubic Hermite dense output.
///
/// For a state or linear output the output is a cubic on every step, so the peak is exact (the
/// critical points of the cubic are solved for) and so is the RMS (Gauss–Legendre, exact for the
/// degree-6 square). A [`Output::Function`] is sampled at 16 points per step instead. The window
/// is clipped to the trajectory's time span.
///
/// Errors: an invalid window duration ([`AnalysisError::InvalidOption`]), an output that does
/// not fit the trajectory's state ([`Output::validate`]), a trajectory whose times, states and
/// derivatives do not match ([`AnalysisError::DimensionMismatch`]).
pub fn residual_vibration(
    trajectory: &Trajectory,
    from: f64,
    parameters: &[f64],
    window: &ResidualWindow,
) -> Result<ResidualVibration, AnalysisError> {
    window.validate()?;
    let n = trajectory.validate()?;
    if !trajectory.times.is_empty() {
        window.output.validate(n)?;
    }
    let to = from + window.duration;
    let weights = window.output.weights(n);
    let mut peak = 0.0_f64;
    let mut square = 0.0;
    let mut length = 0.0;
    let times = &trajectory.times;
    for i in 0..times.len().saturating_sub(1) {
        let (ta, tb) = (times[i], times[i + 1]);
        let (lo, hi) = (ta.max(from), tb.min(to));
        if tb <= ta || hi < lo {
            continue;
        }
        let h = tb - ta;
        let (s_lo, s_hi) = ((lo - ta) / h, (hi - ta) / h);
        match &weights {
            Some(c) => {
                let dot = |v: &nalgebra::DVector<f64>| {
                    c.iter().zip(v.iter()).map(|(a, b)| a * b).sum::<f64>()
                };
                let (y0, y1) = (dot(&trajectory.states[i]), dot(&trajectory.states[i + 1]));
                let (d0, d1) = (
                    h * dot(&trajectory.derivatives[i]),
                    h * dot(&trajectory.derivatives[i + 1]),
                );
                // y(s) = a0 + a1 s + a2 s² + a3 s³ on s ∈ [0, 1].
                let a = [
                    y0,
                    d0,
                    -3.0 * y0 - 2.0 * d0 + 3.0 * y1 - d1,
                    2.0 * y0 + d0 - 2.0 * y1 + d1,
                ];
                let y = |s: f64| a[0] + s * (a[1] + s * (a[2] + s * a[3]));
                peak = peak.max(y(s_lo).abs()).max(y(s_hi).abs());
                for s in quadratic_roots(3.0 * a[3], 2.0 * a[2], a[1]) {
                    if s > s_lo && s < s_hi {
                        peak = peak.max(y(s).abs());
                    }
                }
                let half = 0.5 * (s_hi - s_lo);
                let mid = 0.5 * (s_hi + s_lo);
                for &(x, w) in &GAUSS5 {
                    let v = y(mid + half * x);
                    square += half * h * w * v * v;
                }
            }
            None => {
                let y = |t: f64| {
                    window
                        .output
                        .evaluate(trajectory.state(t).as_slice(), parameters)
                };
                for j in 0..=16 {
                    let t = lo + (hi - lo) * j as f64 / 16.0;
                    peak = peak.max(y(t).abs());
                }
                let half = 0.5 * (hi - lo);
                let mid = 0.5 * (hi + lo);
                for &(x, w) in &GAUSS5 {
                    let v = y(mid + half * x);
                    square += half * w * v * v;
                }
            }
        }
        length += hi - lo;
    }
    let rms = if length > 0.0 {
        (square / length).sqrt()
    } else {
        0.0
    };
    Ok(ResidualVibration { peak, rms })
}

/// Real roots of `a s² + b s + c` (a linear or constant polynomial has at most one or none).
fn quadratic_roots(a: f64, b: f64, c: f64) -> Vec<f64> {
    let scale = a.abs().max(b.abs()).max(c.abs());
    if scale == 0.0 {
        return Vec::new();
    }
    if a.abs() <= 1e-14 * scale {
        return if b != 0.0 { vec![-c / b] } else { Vec::new() };
    }
    let disc = b * b - 4.0 * a * c;
    if disc < 0.0 {
        return Vec::new();
    }
    // Numerically stable form.
    let q = -0.5 * (b + b.signum() * disc.sqrt());
    let mut roots = vec![q / a];
    if q != 0.0 {
        roots.push(c / q);
    }
    roots
}

/// Control effort `∫ u² / 2 dt` of sampled controls on a uniform grid of spacing `dt`
/// (trapezoidal rule).
pub fn control_effort(u: &[f64], dt: f64) -> f64 {
    if u.len() < 2 {
        return 0.0;
    }
    let inner: f64 = u[1..u.len() - 1].iter().map(|v| v * v).sum();
    0.5 * dt * (inner + 0.5 * (u[0] * u[0] + u[u.len() - 1] * u[u.len() - 1]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::DVector;

    /// q = sin t sampled densely: peak 1 (exact on the cubic up to interpolation error), RMS 1/√2.
    #[test]
    fn sine_peak_and_rms() {
        let mut tr = Trajectory::default();
        let steps = 2000;
        let t_end = 4.0 * std::f64::consts::PI;
        for i in 0..=steps {
            let t = t_end * i as f64 / steps as f64;
            tr.times.push(t);
            tr.states.push(DVector::from_vec(vec![t.sin()]));
            tr.derivatives.push(DVector::from_vec(vec![t.cos()]));
        }
        let w = ResidualWindow {
            output: Output::State(0),
            duration: t_end,
        };
        let r = residual_vibration(&tr, 0.0, &[], &w).unwrap();
        assert!((r.peak - 1.0).abs() < 1e-10, "peak {}", r.peak);
        assert!((r.rms - 0.5_f64.sqrt()).abs() < 1e-10, "rms {}", r.rms);
    }

    #[test]
    fn trapezoid_effort() {
        let u = vec![1.0; 11];
        assert!((control_effort(&u, 0.1) - 0.5).abs() < 1e-14);
    }
}
