//! Two smooth plants written against the public API as a new user would (shared by the
//! `test_case_one` bench and the `solve_timing` example): the README oscillator (2 states)
//! and two masses joined by an uncertain spring (4 states).

use desens::plant::{Plant, Scalar};
use desens::problem::{Problem, ProblemBuilder};

/// `q'' = -k q + u`, `L = u²/2` (the README example).
#[derive(Clone, Debug)]
pub struct Oscillator;

impl Plant for Oscillator {
    fn state_names(&self) -> Vec<String> {
        vec!["q".into(), "v".into()]
    }
    fn control_names(&self) -> Vec<String> {
        vec!["u".into()]
    }
    fn parameter_names(&self) -> Vec<String> {
        vec!["k".into()]
    }
    fn nominal_parameters(&self) -> Vec<f64> {
        vec![4.0]
    }
    fn dynamics<T: Scalar>(&self, _t: f64, x: &[T], u: &[T], p: &[T], dx: &mut [T]) {
        dx[0] = x[1];
        dx[1] = -p[0] * x[0] + u[0];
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

/// Two unit masses joined by a spring of uncertain stiffness `k`, the force on the first:
/// state `[x1, x2, v1, v2]`, `L = u²/2`.
#[derive(Clone, Debug)]
pub struct TwoMass;

impl Plant for TwoMass {
    fn state_names(&self) -> Vec<String> {
        vec!["x1".into(), "x2".into(), "v1".into(), "v2".into()]
    }
    fn control_names(&self) -> Vec<String> {
        vec!["u".into()]
    }
    fn parameter_names(&self) -> Vec<String> {
        vec!["k".into()]
    }
    fn nominal_parameters(&self) -> Vec<f64> {
        vec![2.0]
    }
    fn dynamics<T: Scalar>(&self, _t: f64, x: &[T], u: &[T], p: &[T], dx: &mut [T]) {
        let f = p[0] * (x[1] - x[0]);
        dx[0] = x[2];
        dx[1] = x[3];
        dx[2] = f + u[0];
        dx[3] = -f;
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

/// The README problem: rest to `q = 1` in 3 s, desensitized to `k`.
pub fn oscillator() -> Problem<Oscillator> {
    ProblemBuilder::new(Oscillator)
        .horizon(0.0, 3.0)
        .initial_state(&[0.0, 0.0])
        .final_state(&[1.0, 0.0])
        .desensitize(&["k"])
        .build()
        .expect("valid problem")
}

/// Both masses from rest at 0 to rest at 1 in 4 s, desensitized to `k`.
pub fn two_mass() -> Problem<TwoMass> {
    ProblemBuilder::new(TwoMass)
        .horizon(0.0, 4.0)
        .initial_state(&[0.0, 0.0, 0.0, 0.0])
        .final_state(&[1.0, 1.0, 0.0, 0.0])
        .desensitize(&["k"])
        .build()
        .expect("valid problem")
}
