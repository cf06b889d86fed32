//! Fixtures shared by the integration tests: the double integrator and the test cases'
//! problems, and tolerance helpers.

use desens::cases::mass_spring::{self, MassSpring};
use desens::plant::{Plant, Scalar};
use desens::problem::Problem;
use desens::robust::{RobustPlan, solve_robust};
use desens::shooting::{Guess, MultipleShooting};
use desens::solution::Solution;
use std::sync::OnceLock;

/// The double integrator `q'' = u`, state `[q, q']`, running cost `u²/2 + ρ` (`ρ` the price of
/// a second of motion; 0 for a fixed horizon).
#[derive(Clone, Debug, Default)]
pub struct DoubleIntegrator {
    /// Cost per second.
    pub rho: f64,
}

impl Plant for DoubleIntegrator {
    fn state_names(&self) -> Vec<String> {
        vec!["q".into(), "q'".into()]
    }
    fn control_names(&self) -> Vec<String> {
        vec!["u".into()]
    }
    fn parameter_names(&self) -> Vec<String> {
        vec![]
    }
    fn nominal_parameters(&self) -> Vec<f64> {
        vec![]
    }
    fn dynamics<T: Scalar>(&self, _t: f64, x: &[T], u: &[T], _p: &[T], dx: &mut [T]) {
        dx[0] = x[1];
        dx[1] = u[0];
    }
    fn running_cost<T: Scalar>(&self, _t: f64, _x: &[T], u: &[T]) -> T {
        u[0] * u[0] * 0.5 + self.rho
    }
    fn control_affine(&self) -> bool {
        true
    }
    fn cost_quadratic_in_control(&self) -> bool {
        true
    }
}

/// Test case I, nominal (`robust = false`) or desensitized w.r.t. `k`.
pub fn test_case_one(robust: bool) -> Problem<MassSpring> {
    match mass_spring::problem(robust) {
        Ok(p) => p,
        Err(e) => panic!("test case I: {e}"),
    }
}

/// Test case I solved by multiple shooting with the default options: the nominal plan, the
/// robust plan directly from the default guess, and the robust chain (nominal → σ-ramp →
/// robust).
pub struct TestCaseOnePlans {
    /// The nominal plan.
    pub nominal: Solution,
    /// The robust problem solved directly from the default guess.
    pub robust_direct: Solution,
    /// The robust chain of [`solve_robust`].
    pub chain: RobustPlan,
}

/// [`TestCaseOnePlans`], solved once per test binary.
pub fn test_case_one_plans() -> &'static TestCaseOnePlans {
    static PLANS: OnceLock<TestCaseOnePlans> = OnceLock::new();
    PLANS.get_or_init(|| {
        let solver = MultipleShooting::default();
        let nominal = solver
            .solve(&test_case_one(false), &Guess::Default)
            .unwrap();
        let robust_problem = test_case_one(true);
        let robust_direct = solver.solve(&robust_problem, &Guess::Default).unwrap();
        let chain = solve_robust(&robust_problem, &solver, &Default::default()).unwrap();
        assert!(nominal.converged() && robust_direct.converged() && chain.robust.converged());
        TestCaseOnePlans {
            nominal,
            robust_direct,
            chain,
        }
    })
}

/// `|a − b| / |b|`.
pub fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs()
}
