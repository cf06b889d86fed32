//! From the nominal plan to the robust plan by continuation in the sensitivity end-constraint.
//!
//! [`solve_robust`] runs the chain the design card asks for:
//!
//! 1. solve the nominal problem (no sensitivities) from the default guess;
//! 2. embed it in the augmented problem: integrate `S' = f_x S + f_η` along the nominal
//!    trajectory with zero sensitivity costates. With `λ_S ≡ 0` the augmented Hamiltonian system
//!    reproduces the nominal `x`, `λ_x` and `u*` exactly, so this is the exact solution of the
//!    augmented problem with the end target `S(tf) = S_nominal(tf)` (σ = 0);
//! 3. ramp the target `S(tf) = (1 - σ) S_nominal(tf)` from σ = 0 to σ = 1 with the adaptive
//!    [`crate::continuation`] driver, warm starting each step from the last.
//!
//! A failed ramp returns [`crate::continuation::ContinuationError`] with the last good solution.
//!
//! [`ramp_from_nominal_with`] runs steps 2 and 3 on solvers of your choice: the embedding on the
//! nodes of one [`MultipleShooting`], the σ-steps with any [`BvpSolver`], for example a coarse
//! [`ShootingWithJacobianIntegrator`] (loose tolerances, looser Jacobians) whose plan a solve at
//! the full tolerances then polishes, as `exact_friction::robust_vibration` does.

use crate::collocation::Collocation;
use crate::continuation::{ContinuationOptions, ContinuationRecord, continuation};
use crate::error::{Error, ShootingError};
use crate::integrate::{IntegratorOptions, integrate};
use crate::plant::Plant;
use crate::problem::Problem;
use crate::shooting::{Guess, HamiltonianField, MultipleShooting, ShootingSystem};
use crate::solution::{Solution, SolveCounters};
use nalgebra::DVector;
use serde::{Deserialize, Serialize};

pub use crate::bvp::BvpSolver;

impl BvpSolver for MultipleShooting {
    type Error = Error;
    fn solve_bvp<P: Plant>(&self, problem: &Problem<P>, guess: &Guess) -> Result<Solution, Error> {
        Ok(self.solve(problem, guess)?)
    }
}

/// Multiple shooting whose Newton matrices are integrated with their own tolerances
/// ([`MultipleShooting::solve_with_jacobian_integrator`]), as a [`BvpSolver`]: σ-steps with
/// looser Jacobians. The residuals, the convergence test and the solutions keep the accuracy of
/// the shooting options; the looser Jacobian only slows Newton from quadratic to fast linear
/// convergence, and each Jacobian evaluation (the variational equations, `d` directions) is
/// much cheaper.
#[derive(Clone, Debug)]
pub struct ShootingWithJacobianIntegrator {
    /// The solver (nodes, integrator of the residuals, nonlinear options).
    pub shooting: MultipleShooting,
    /// The integrator of the variational equations.
    pub jacobian: IntegratorOptions,
}

impl BvpSolver for ShootingWithJacobianIntegrator {
    type Error = Error;
    fn solve_bvp<P: Plant>(&self, problem: &Problem<P>, guess: &Guess) -> Result<Solution, Error> {
        Ok(self
            .shooting
            .solve_with_jacobian_integrator(problem, guess, &self.jacobian)?)
    }
}

impl BvpSolver for Collocation {
    type Error = Error;
    fn solve_bvp<P: Plant>(&self, problem: &Problem<P>, guess: &Guess) -> Result<Solution, Error> {
        Ok(self.solve(problem, guess)?)
    }
}

/// The chain of [`solve_robust`] on any [`BvpSolver`]: the nominal solve and every σ-step run on
/// `solver`; the embedding (step 2) integrates the sensitivities along the nominal plan on the
/// nodes of `MultipleShooting::default()` and hands the result to `solver` as a warm start.
pub fn solve_robust_with<P: Plant + Clone, S: BvpSolver<Error = Error>>(
    robust: &Problem<P>,
    solver: &S,
    options: &RobustOptions,
) -> Result<RobustPlan, Error> {
    options
        .continuation
        .validate()
        .map_err(|e| Error::Continuation(Box::new(e)))?;
    let nominal = require_converged(
        "nominal solve",
        solver.solve_bvp(&robust.nominal(), &Guess::Default)?,
    )?;
    ramp(
        robust,
        nominal,
        &MultipleShooting::default(),
        solver,
        options,
    )
}

/// Options of the robust chain.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobustOptions {
    /// Step control of the σ-ramp.
    pub continuation: ContinuationOptions,
}

/// The nominal and the robust plan with the continuation path between them.
#[derive(Clone, Debug)]
pub struct RobustPlan {
    /// Solution of the nominal problem.
    pub nominal: Solution,
    /// Solution of the desensitized problem.
    pub robust: Solution,
    /// `S(tf)` of the nominal plan (the σ = 0 target).
    pub nominal_sensitivity: Vec<f64>,
    /// Accepted continuation steps.
    pub path: Vec<ContinuationRecord>,
    /// Work of the whole chain (nominal solve, embedding and continuation).
    pub counters: SolveCounters,
}

fn require_converged(stage: &'static str, s: Solution) -> Result<Solution, Error> {
    if s.converged() {
        Ok(s)
    } else {
        Err(Error::NotConverged {
            stage,
            termination: s.termination,
            residual_norm: s.residual_norm,
            last: Box::new(s),
        })
    }
}

/// Embeds a nominal solution in the augmented problem `robust` (see the module docs), on the
/// solver's shooting nodes. Returns the embedded solution and `S_nominal(tf)`.
pub fn embed_nominal<P: Plant>(
    robust: &Problem<P>,
    nominal: &Solution,
    solver: &MultipleShooting,
) -> Result<(Solution, Vec<f64>), ShootingError> {
    let nodes = solver.options.node_times(robust.t0(), robust.tf())?;
    let system = robust.system();
    let n = system.states();
    let nz = system.augmented_states();
    let d = 2 * nz;
    let kk = nodes.len() - 1;
    let field = HamiltonianField::new(system);
    let mut x = DVector::zeros(d * kk);
    let mut s_carry = vec![0.0; nz - n];
    for k in 0..kk {
        let yn = nominal.evaluate(nodes[k]);
        if yn.len() != 2 * n {
            return Err(ShootingError::GuessDimension {
                expected: 2 * n,
                found: yn.len(),
            });
        }
        let mut y = DVector::zeros(d);
        y.rows_mut(0, n).copy_from(&yn.rows(0, n));
        y.rows_mut(n, nz - n).copy_from_slice(&s_carry);
        y.rows_mut(nz, n).copy_from(&yn.rows(n, n));
        x.rows_mut(k * d, d).copy_from(&y);
        let result = integrate(
            &field,
            nodes[k],
            nodes[k + 1],
            y.as_slice(),
            None,
            false,
            &solver.options.integrator,
        );
        // A pointwise PMP failure is the root cause of any integration failure it provoked.
        if let Some(e) = field.failure.borrow_mut().take() {
            return Err(ShootingError::Pmp {
                interval: k,
                source: e,
            });
        }
        let flow = result.map_err(|source| ShootingError::Integration {
            interval: k,
            source,
        })?;
        s_carry.copy_from_slice(&flow.y_end.as_slice()[n..nz]);
    }
    let shooting = ShootingSystem::new(
        robust,
        nodes,
        solver.options.integrator.clone(),
        solver.options.jacobian_error_control,
    );
    let embedded =
        shooting.build_solution(&x, "nominal plan embedded in the augmented problem".into())?;
    Ok((embedded, s_carry))
}

/// Solves the nominal problem, then ramps the sensitivity constraint in (see the module docs).
pub fn solve_robust<P: Plant + Clone>(
    robust: &Problem<P>,
    solver: &MultipleShooting,
    options: &RobustOptions,
) -> Result<RobustPlan, Error> {
    options
        .continuation
        .validate()
        .map_err(|e| Error::Continuation(Box::new(e)))?;
    let nominal_problem = robust.nominal();
    let nominal = require_converged(
        "nominal solve",
        solver.solve(&nominal_problem, &Guess::Default)?,
    )?;
    ramp_from_nominal(robust, nominal, solver, options)
}

/// Steps 2 and 3 of [`solve_robust`] from a given converged nominal plan (for problems whose
/// nominal solve needs its own guess or continuation, such as a free-time arc).
pub fn ramp_from_nominal<P: Plant + Clone>(
    robust: &Problem<P>,
    nominal: Solution,
    solver: &MultipleShooting,
    options: &RobustOptions,
) -> Result<RobustPlan, Error> {
    ramp_from_nominal_with(robust, nominal, solver, solver, options)
}

/// [`ramp_from_nominal`] with the nominal plan embedded on the nodes of `embedding` and every
/// σ-step solved by `solver` (for example a [`ShootingWithJacobianIntegrator`], or a coarse
/// solver whose result a finer one polishes).
pub fn ramp_from_nominal_with<P: Plant + Clone, S: BvpSolver<Error = Error>>(
    robust: &Problem<P>,
    nominal: Solution,
    embedding: &MultipleShooting,
    solver: &S,
    options: &RobustOptions,
) -> Result<RobustPlan, Error> {
    options
        .continuation
        .validate()
        .map_err(|e| Error::Continuation(Box::new(e)))?;
    let nominal = require_converged("nominal plan", nominal)?;
    ramp(robust, nominal, embedding, solver, options)
}

/// Steps 2 and 3 of the chain: embed `nominal` on `embedding`'s nodes, then ramp the
/// sensitivity target in with `solver`.
fn ramp<P: Plant + Clone, S: BvpSolver<Error = Error>>(
    robust: &Problem<P>,
    nominal: Solution,
    embedding: &MultipleShooting,
    solver: &S,
    options: &RobustOptions,
) -> Result<RobustPlan, Error> {
    let mut counters = nominal.counters;
    let (embedded, s_nominal) = embed_nominal(robust, &nominal, embedding)?;
    let solve_at = |sigma: f64, guess: &Guess| -> Result<Solution, String> {
        let mut p = robust.clone();
        let target: Vec<f64> = s_nominal.iter().map(|s| (1.0 - sigma) * s).collect();
        p.set_sensitivity_target(&target)
            .map_err(|e| e.to_string())?;
        solver.solve_bvp(&p, guess).map_err(|e| e.to_string())
    };
    let outcome = continuation(&options.continuation, embedded, solve_at)
        .map_err(|e| Error::Continuation(Box::new(e)))?;
    counters.add(&outcome.counters);
    let mut robust_solution = outcome.solution;
    robust_solution.counters = counters;
    Ok(RobustPlan {
        nominal,
        robust: robust_solution,
        nominal_sensitivity: s_nominal,
        path: outcome.path,
        counters,
    })
}
