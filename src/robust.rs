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
//! A failure is a [`RobustError`] that names the stage ([`RobustStage`]: nominal solve,
//! embedding or σ-ramp) and carries that stage's error; a failed ramp's
//! [`crate::continuation::ContinuationError`] holds the last good solution.
//!
//! [`ramp_from_nominal_with`] runs steps 2 and 3 on solvers of your choice: the embedding on the
//! nodes of one [`MultipleShooting`], the σ-steps with any [`BvpSolver`], for example a coarse
//! [`ShootingWithJacobianIntegrator`] (loose tolerances, looser Jacobians) whose plan a solve at
//! the full tolerances then polishes, as `cases::flexible_link::exact::robust_vibration` does.

use crate::collocation::Collocation;
use crate::continuation::{
    ContinuationError, ContinuationOptions, ContinuationRecord, continuation,
};
use crate::error::Error;
pub use crate::error::{RobustError, RobustStage};
use crate::integrate::{IntegratorOptions, integrate};
use crate::nonlinear::NonlinearOptions;
use crate::plant::Plant;
use crate::problem::Problem;
use crate::shooting::ShootingError;
use crate::shooting::{
    FastPath, Guess, HamiltonianField, MultipleShooting, ShootingOptions, ShootingSystem,
};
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
    let (nominal, stages) = nominal_stage(robust, solver, options)?;
    ramp(
        robust,
        nominal,
        &MultipleShooting::default(),
        solver,
        options,
        stages,
    )
}

/// Step 1 of every chain: the options checked, then the nominal problem solved from the default
/// guess on `solver` (it must converge), with its work as the first stage's.
fn nominal_stage<P: Plant + Clone, S: BvpSolver<Error = Error>>(
    robust: &Problem<P>,
    solver: &S,
    options: &RobustOptions,
) -> Result<(Solution, StageCounters), Error> {
    check_options(options)?;
    stage(options, "nominal solve");
    let nominal = solver
        .solve_bvp(&robust.nominal(), &Guess::Default)
        .and_then(|s| require_converged("nominal solve", s))
        .map_err(RobustError::at(RobustStage::NominalSolve))?;
    let stages = StageCounters {
        nominal: nominal.counters,
        ..Default::default()
    };
    Ok((nominal, stages))
}

/// The continuation options checked, and a given nominal plan required to be converged (the
/// start of [`ramp_from_nominal`] and [`ramp_from_nominal_with`]).
fn given_nominal(nominal: Solution, options: &RobustOptions) -> Result<Solution, Error> {
    check_options(options)?;
    require_converged("nominal plan", nominal).map_err(RobustError::at(RobustStage::NominalSolve))
}

/// Invalid continuation options, reported before any stage runs.
fn check_options(options: &RobustOptions) -> Result<(), Error> {
    options
        .continuation
        .validate()
        .map_err(|e| Error::Continuation(Box::new(e)))
}

/// Tells the progress hook of `options`, if any, that a stage begins.
fn stage(options: &RobustOptions, name: &'static str) {
    crate::nonlinear::emit(
        options.continuation.progress.as_ref(),
        crate::nonlinear::ProgressEvent::Stage(name),
    );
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
    /// Work of the whole chain (nominal solve, embedding, continuation and polish): the sum of
    /// [`Self::stages`]. [`Solution::counters`] of [`Self::nominal`] and [`Self::robust`] stay
    /// those of their own solves.
    pub counters: SolveCounters,
    /// Work of each stage of the chain.
    pub stages: StageCounters,
}

/// Work of each stage of the robust chain.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StageCounters {
    /// The nominal solve (zero when the nominal plan was given, as in [`ramp_from_nominal`]).
    pub nominal: SolveCounters,
    /// Embedding the nominal plan in the augmented problem.
    pub embedding: SolveCounters,
    /// Every σ-step of the continuation, accepted or not (on the coarse stage when the
    /// solver's [`crate::shooting::FastPath`] has one, plus any fallback ramp).
    pub ramp: SolveCounters,
    /// The solve at the full tolerances from the coarse robust plan (zero without one).
    pub polish: SolveCounters,
}

impl StageCounters {
    /// The sum over the stages.
    pub fn total(&self) -> SolveCounters {
        let mut t = self.nominal;
        t.add(&self.embedding);
        t.add(&self.ramp);
        t.add(&self.polish);
        t
    }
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
    let mut work = crate::integrate::WorkCounters::default();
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
        work.add(&flow.counters);
        s_carry.copy_from_slice(&flow.y_end.as_slice()[n..nz]);
    }
    let shooting = ShootingSystem::new(
        robust,
        nodes,
        solver.options.integrator.clone(),
        solver.options.jacobian_error_control,
    );
    let mut embedded =
        shooting.build_solution(&x, "nominal plan embedded in the augmented problem".into())?;
    // The work of the embedding: the integrations above and those of the dense output.
    let mut counters = shooting.counters();
    counters.rhs_evaluations += work.rhs_evaluations as u64;
    counters.jacobian_vector_products += work.jacobian_evaluations as u64;
    counters.integration_steps += work.steps as u64;
    embedded.counters = counters;
    Ok((embedded, s_carry))
}

/// Solves the nominal problem, then ramps the sensitivity constraint in (see the module docs).
pub fn solve_robust<P: Plant + Clone>(
    robust: &Problem<P>,
    solver: &MultipleShooting,
    options: &RobustOptions,
) -> Result<RobustPlan, Error> {
    let (nominal, stages) = nominal_stage(robust, solver, options)?;
    fast_ramp(robust, nominal, solver, options, stages)
}

/// Steps 2 and 3 of [`solve_robust`] from a given converged nominal plan (for problems whose
/// nominal solve needs its own guess or continuation, such as a free-time arc).
pub fn ramp_from_nominal<P: Plant + Clone>(
    robust: &Problem<P>,
    nominal: Solution,
    solver: &MultipleShooting,
    options: &RobustOptions,
) -> Result<RobustPlan, Error> {
    let nominal = given_nominal(nominal, options)?;
    fast_ramp(robust, nominal, solver, options, StageCounters::default())
}

/// Steps 2 and 3 on `solver`, coarse to fine when its [`FastPath`] has a coarse stage: the
/// embedding and the σ-ramp run on the coarse solver (integration, Newton and Jacobian
/// tolerances of [`crate::shooting::CoarseStage`]), then one solve at the solver's full
/// tolerances (without a coarse stage of its own) polishes the coarse robust plan. Should the
/// coarse ramp or the polish fail, the ramp runs again from the nominal plan at the full
/// tolerances (σ-steps without a coarse stage). The answer is that of a fine solve either way.
fn fast_ramp<P: Plant + Clone>(
    robust: &Problem<P>,
    nominal: Solution,
    solver: &MultipleShooting,
    options: &RobustOptions,
    mut stages: StageCounters,
) -> Result<RobustPlan, Error> {
    let fine = without_coarse_stage(solver);
    let Some(coarse) = coarse_solver(solver) else {
        return ramp(robust, nominal, solver, &fine, options, stages);
    };
    let mut spent = SolveCounters::default();
    match ramp(robust, nominal.clone(), &coarse, &coarse, options, stages) {
        Ok(plan) => {
            spent = plan.stages.embedding;
            spent.add(&plan.stages.ramp);
            stage(options, "polish of the coarse robust plan");
            let polished = fine.solve(robust, &Guess::Solution(&plan.robust));
            if crate::nonlinear::expired(options.continuation.deadline) {
                // No time for the ramp at full tolerances: the coarse plan at σ = 1 is the
                // best iterate there is.
                let steps = plan.path.len();
                return Err(RobustError::at(RobustStage::SigmaRamp)(
                    Error::Continuation(Box::new(ContinuationError::TimeLimit {
                        sigma: 1.0,
                        steps,
                        last_good: Box::new(plan.robust),
                    })),
                ));
            }
            match polished {
                Ok(robust_solution) if robust_solution.converged() => {
                    stages.embedding = plan.stages.embedding;
                    stages.ramp = plan.stages.ramp;
                    stages.polish = robust_solution.counters;
                    return Ok(RobustPlan {
                        nominal: plan.nominal,
                        robust: robust_solution,
                        nominal_sensitivity: plan.nominal_sensitivity,
                        path: plan.path,
                        counters: stages.total(),
                        stages,
                    });
                }
                Ok(s) => spent.add(&s.counters),
                Err(_) => {}
            }
        }
        // A coarse ramp stopped by the time limit: the full ramp would stop at once.
        Err(e) if crate::nonlinear::expired(options.continuation.deadline) => return Err(e),
        Err(_) => {}
    }
    // The coarse chain failed (its work is counted in the ramp): the ramp at full tolerances.
    let mut plan = ramp(robust, nominal, solver, &fine, options, stages)?;
    plan.stages.ramp.add(&spent);
    plan.counters = plan.stages.total();
    Ok(plan)
}

/// The coarse stage of `solver`'s fast path as a solver of its own (same nodes and method,
/// loose tolerances, no coarse stage); `None` when there is none or it would not be coarser.
fn coarse_solver(solver: &MultipleShooting) -> Option<MultipleShooting> {
    let options = &solver.options;
    let fast = options.fast_path.as_ref()?;
    let coarse = fast.coarse.as_ref()?;
    let tol = coarse.integrator_tolerance;
    if !(options.integrator.rtol < tol || options.integrator.atol < tol) {
        return None;
    }
    let nonlinear = &options.nonlinear;
    Some(MultipleShooting {
        options: ShootingOptions {
            integrator: IntegratorOptions {
                rtol: options.integrator.rtol.max(tol),
                atol: options.integrator.atol.max(tol),
                ..options.integrator.clone()
            },
            nonlinear: NonlinearOptions {
                tolerance: nonlinear.tolerance.max(coarse.newton_tolerance),
                correction_tolerance: if nonlinear.correction_tolerance > 0.0 {
                    nonlinear.correction_tolerance.max(100.0 * tol)
                } else {
                    0.0
                },
                ..nonlinear.clone()
            },
            fast_path: Some(FastPath {
                jacobian_tolerance: coarse.jacobian_tolerance,
                coarse: None,
                polish: false,
                jacobian_reuse: fast.jacobian_reuse,
            }),
            ..options.clone()
        },
    })
}

/// `solver` without the coarse stage of its fast path (for warm starts).
fn without_coarse_stage(solver: &MultipleShooting) -> MultipleShooting {
    let mut fine = solver.clone();
    if let Some(fast) = fine.options.fast_path.as_mut() {
        fast.coarse = None;
    }
    fine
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
    let nominal = given_nominal(nominal, options)?;
    ramp(
        robust,
        nominal,
        embedding,
        solver,
        options,
        StageCounters::default(),
    )
}

/// Steps 2 and 3 of the chain: embed `nominal` on `embedding`'s nodes, then ramp the
/// sensitivity target in with `solver`; `stages` holds the work done before.
fn ramp<P: Plant + Clone, S: BvpSolver<Error = Error>>(
    robust: &Problem<P>,
    nominal: Solution,
    embedding: &MultipleShooting,
    solver: &S,
    options: &RobustOptions,
    mut stages: StageCounters,
) -> Result<RobustPlan, Error> {
    let (embedded, s_nominal) = embed_nominal(robust, &nominal, embedding)
        .map_err(|e| RobustError::at(RobustStage::Embedding)(e.into()))?;
    stages.embedding = embedded.counters;
    stage(options, "σ-ramp");
    let solve_at = |sigma: f64, guess: &Guess| -> Result<Solution, Error> {
        let mut p = robust.clone();
        let target: Vec<f64> = s_nominal.iter().map(|s| (1.0 - sigma) * s).collect();
        p.set_sensitivity_target(&target)?;
        solver.solve_bvp(&p, guess)
    };
    let outcome = continuation(&options.continuation, embedded, solve_at)
        .map_err(|e| RobustError::at(RobustStage::SigmaRamp)(Error::Continuation(Box::new(e))))?;
    stages.ramp = outcome.counters;
    Ok(RobustPlan {
        nominal,
        robust: outcome.solution,
        nominal_sensitivity: s_nominal,
        path: outcome.path,
        counters: stages.total(),
        stages,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cases::mass_spring;
    use crate::continuation::ContinuationOptions;

    #[test]
    fn stage_counters_are_kept_apart_and_sum_to_the_total() {
        let robust = mass_spring::problem(true).expect("valid");
        let coarse_to_fine = MultipleShooting::new(ShootingOptions {
            fast_path: Some(FastPath::default()),
            ..Default::default()
        })
        .expect("valid");
        let fast =
            solve_robust(&robust, &coarse_to_fine, &RobustOptions::default()).expect("solves");
        let plain = MultipleShooting::new(ShootingOptions {
            fast_path: None,
            ..Default::default()
        })
        .expect("valid");
        let slow = solve_robust(&robust, &plain, &RobustOptions::default()).expect("solves");
        for plan in [&fast, &slow] {
            let st = &plan.stages;
            println!("{st:?}");
            assert_eq!(plan.counters, st.total());
            assert_eq!(plan.nominal.counters, st.nominal);
            assert!(st.nominal.newton_iterations > 0);
            assert!(st.embedding.integration_steps > 0 && st.embedding.newton_iterations == 0);
            assert!(st.ramp.newton_iterations > 0);
            // The robust solution keeps the counters of its own solve, not the chain's.
            assert!(plan.robust.counters.newton_iterations < plan.counters.newton_iterations);
            assert!(plan.robust.converged());
            assert!(
                (plan.robust.cost - 69.982408).abs() < 1e-6,
                "{}",
                plan.robust.cost
            );
        }
        // Coarse to fine: the polish is the robust solution's own solve.
        assert_eq!(fast.robust.counters, fast.stages.polish);
        assert!(fast.stages.polish.newton_iterations >= 1);
        // Without the fast path there is no polish; the σ = 1 step is the robust solve.
        assert_eq!(slow.stages.polish, SolveCounters::default());
        assert!(slow.robust.counters.newton_iterations <= slow.stages.ramp.newton_iterations);
        // Same answer either way.
        let rel = (fast.robust.cost - slow.robust.cost).abs() / slow.robust.cost;
        assert!(rel < 1e-9, "J differs by {rel:e}");
        let rel = (fast.nominal.cost - slow.nominal.cost).abs() / slow.nominal.cost;
        assert!(rel < 1e-9, "nominal J differs by {rel:e}");
    }

    #[test]
    fn failures_name_their_stage() {
        let robust = mass_spring::problem(true).expect("valid");
        let solver = MultipleShooting::default();
        // σ-ramp: steps of 1e-3 and at most 2 of them cannot reach σ = 1.
        let options = RobustOptions {
            continuation: ContinuationOptions {
                initial_step: 1e-3,
                min_step: 1e-3,
                max_step: 1e-3,
                max_steps: 2,
                ..Default::default()
            },
        };
        match solve_robust(&robust, &solver, &options) {
            Err(Error::Robust(e)) => {
                assert_eq!(e.stage(), RobustStage::SigmaRamp, "{e}");
                assert!(e.to_string().contains("σ-ramp"), "{e}");
                match e.into_stage_error() {
                    Error::Continuation(c) => assert!(c.last_good().is_some()),
                    other => panic!("expected a continuation error, got {other}"),
                }
            }
            other => panic!("expected a σ-ramp failure, got {other:?}"),
        }
        // Nominal solve: no Newton iteration allowed.
        let mut stalled = MultipleShooting::default();
        stalled.options.nonlinear.max_iterations = 0;
        match solve_robust(&robust, &stalled, &RobustOptions::default()) {
            Err(Error::Robust(e)) => {
                assert_eq!(e.stage(), RobustStage::NominalSolve, "{e}");
                assert!(matches!(e.stage_error(), Error::NotConverged { .. }), "{e}");
            }
            other => panic!("expected a nominal-solve failure, got {other:?}"),
        }
        // Embedding: a "nominal" plan of the wrong dimension (the robust plan itself).
        let plan = solve_robust(&robust, &solver, &RobustOptions::default()).expect("solves");
        match ramp_from_nominal(&robust, plan.robust, &solver, &RobustOptions::default()) {
            Err(Error::Robust(e)) => {
                assert_eq!(e.stage(), RobustStage::Embedding, "{e}");
                assert!(
                    matches!(
                        e.stage_error(),
                        Error::Shooting(ShootingError::GuessDimension { .. })
                    ),
                    "{e}"
                );
            }
            other => panic!("expected an embedding failure, got {other:?}"),
        }
        // Invalid options are input errors reported before any stage runs.
        let bad = RobustOptions {
            continuation: ContinuationOptions {
                shrink: 2.0,
                ..Default::default()
            },
        };
        assert!(matches!(
            solve_robust(&robust, &solver, &bad),
            Err(Error::Continuation(_))
        ));
    }
}
