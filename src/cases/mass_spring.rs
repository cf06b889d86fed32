//! Test case I (paper section 4): the nonlinear (Duffing) spring–mass system.
//!
//! State `x = [q', q]` (the paper's order), control the force `u`, parameters `k` (stiffness,
//! nominal 1 N/m, the uncertain one) and `m` (mass, 1 kg):
//!
//! ```text
//! m q'' = -k q - k q³ + u,        L = u²/2,
//! q(0) = 1, q'(0) = 0, q(tf) = 0, q'(tf) = 0, tf = 2 s.
//! ```

use crate::error::ProblemError;
use crate::plant::{Plant, Scalar};
use crate::problem::{Problem, ProblemBuilder};

/// The Duffing spring–mass plant.
#[derive(Clone, Debug, PartialEq)]
pub struct MassSpring {
    /// Nominal stiffness `k` [N/m].
    pub k: f64,
    /// Nominal mass `m` \[kg\].
    pub m: f64,
}

impl Default for MassSpring {
    fn default() -> Self {
        Self { k: 1.0, m: 1.0 }
    }
}

impl MassSpring {
    /// Residual energy `E = m q'²/2 + k (q²/2 + q⁴/4)` of a state `[q', q]` at stiffness `k`.
    pub fn energy(&self, x: &[f64], k: f64) -> f64 {
        let (v, q) = (x[0], x[1]);
        0.5 * self.m * v * v + k * (0.5 * q * q + 0.25 * q * q * q * q)
    }

    /// Amplitude `A` of the free undamped oscillation with energy `E`: `k (A²/2 + A⁴/4) = E`.
    pub fn amplitude_from_energy(energy: f64, k: f64) -> f64 {
        // A² solves a²/4 + a/2 - E/k = 0.
        let e = (energy / k).max(0.0);
        let a2 = -1.0 + (1.0 + 4.0 * e).sqrt();
        a2.max(0.0).sqrt()
    }
}

impl Plant for MassSpring {
    fn state_names(&self) -> Vec<String> {
        vec!["q'".into(), "q".into()]
    }
    fn control_names(&self) -> Vec<String> {
        vec!["u".into()]
    }
    fn parameter_names(&self) -> Vec<String> {
        vec!["k".into(), "m".into()]
    }
    fn nominal_parameters(&self) -> Vec<f64> {
        vec![self.k, self.m]
    }
    fn dynamics<T: Scalar>(&self, _t: f64, x: &[T], u: &[T], p: &[T], dx: &mut [T]) {
        let (v, q) = (x[0], x[1]);
        let (k, m) = (p[0], p[1]);
        dx[0] = (-k * q - k * q * q * q + u[0]) / m;
        dx[1] = v;
    }
    fn running_cost<T: Scalar>(&self, _t: f64, _x: &[T], u: &[T]) -> T {
        u[0] * u[0] * 0.5
    }
    fn control_affine(&self) -> bool {
        true
    }
    fn cost_quadratic_in_control(&self) -> bool {
        true
    }
}

/// Final time of test case I.
pub const FINAL_TIME: f64 = 2.0;

/// The test-case-I problem: nominal when `robust` is false, desensitized w.r.t. `k` otherwise.
pub fn problem(robust: bool) -> Result<Problem<MassSpring>, ProblemError> {
    problem_with(
        MassSpring::default(),
        FINAL_TIME,
        if robust { &["k"] } else { &[] },
    )
}

/// Test case I with a given plant, final time and desensitized parameters.
pub fn problem_with(
    plant: MassSpring,
    tf: f64,
    desensitize: &[&str],
) -> Result<Problem<MassSpring>, ProblemError> {
    ProblemBuilder::new(plant)
        .horizon(0.0, tf)
        .initial_state(&[0.0, 1.0])
        .final_state(&[0.0, 0.0])
        .desensitize(desensitize)
        .build()
}
/// Test case I (paper eq. 23–25): `E = m q'²/2 + k (q²/2 + q⁴/4)` of `x = [q', q]`,
/// `p = [k, m]`.
impl crate::analysis::ResidualEnergy for MassSpring {
    fn residual_energy<T: Scalar>(&self, x: &[T], p: &[T]) -> T {
        let (v, q) = (x[0], x[1]);
        let (k, m) = (p[0], p[1]);
        let q2 = q * q;
        m * v * v * 0.5 + k * (q2 * 0.5 + q2 * q2 * 0.25)
    }
}
