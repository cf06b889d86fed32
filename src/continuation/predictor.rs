//! Predictors of the continuation driver: the guess for the next solve.
//!
//! After one accepted step the guess is the last converged point `y_k`. After two, with the
//! secant predictor on, it is the secant through the last two, linear in the homotopy
//! coordinate `c` ([`super::Homotopy::coordinate`]):
//!
//! ```text
//! y(c) ≈ y_k + r (y_k − y_{k−1}),      r = (c − c_k) / (c_k − c_{k−1}).
//! ```
//!
//! For points that are trajectories ([`Solution`]s) the secant is taken pointwise in time
//! ([`secant`]).

use nalgebra::DVector;

use crate::solution::Solution;

/// The information the driver gives a homotopy for its next solve.
#[derive(Debug)]
pub enum Predictor<'a, P> {
    /// Warm start from the last converged point.
    Last(&'a P),
    /// The secant through the last two converged points: `current + ratio (current − previous)`.
    Secant {
        /// The last converged point `y_k`.
        current: &'a P,
        /// The one before `y_{k−1}`.
        previous: &'a P,
        /// `r = (c − c_k) / (c_k − c_{k−1})` in the homotopy coordinate.
        ratio: f64,
    },
}

impl<'a, P> Predictor<'a, P> {
    /// The last converged point.
    pub fn current(&self) -> &'a P {
        match self {
            Predictor::Last(p) => p,
            Predictor::Secant { current, .. } => current,
        }
    }
}

/// The secant predictor `t ↦ y_k(t) + ratio (y_k(t) − y_{k−1}(t))` of two solutions, evaluated
/// on their dense output.
pub fn secant<'a>(
    current: &'a Solution,
    previous: &'a Solution,
    ratio: f64,
) -> impl Fn(f64) -> DVector<f64> + 'a {
    move |t: f64| {
        let yk = current.evaluate(t);
        let yp = previous.evaluate(t);
        &yk + (&yk - yp) * ratio
    }
}
