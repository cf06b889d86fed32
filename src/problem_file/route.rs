//! Which planner solves a problem file's problem, and the plan it gives: the route shared by
//! `desens solve` and the Python bindings.
//!
//! * With a guess (a saved plan), the file's solver solves the problem directly from it
//!   ([`Route::GivenGuess`]).
//! * A nominal problem, and any problem for [`Solver::Collocation`], is solved directly from
//!   the default guess ([`Route::DefaultGuess`]).
//! * A desensitized problem for [`Solver::Shooting`] goes through the chain nominal solve →
//!   σ-continuation of `S(tf)` to 0 → robust solve ([`Route::RobustChain`]). After the nominal
//!   solve, the terminal conditions that are structurally dependent at the nominal plan
//!   ([`crate::range::reduce_redundant`], tolerance [`REDUNDANCY_TOLERANCE`]) are dropped
//!   (solved free) before the σ-ramp, and [`RoutedPlan::redundancy`] names them. When the
//!   nominal solve fails, the library chain ([`crate::robust::solve_robust`]) repeats it, so
//!   that the failing stage's own error is reported.
//!
//! A stage that stops without converging gives its last iterate: a non-converged
//! [`RoutedPlan`] that says what failed, not an error. Only a chain stage that has no iterate
//! to show (a σ-ramp that failed before its first step, an invalid option) is an error.

use super::Solver;
use crate::bvp::Guess;
use crate::continuation::ContinuationRecord;
use crate::error::Error;
use crate::plant::Plant;
use crate::problem::Problem;
use crate::range::{RedundancyReport, reduce_redundant};
use crate::robust::{RobustOptions, ramp_from_nominal, solve_robust};
use crate::solution::Solution;

/// How a plan is reached (see the [module docs](self)).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Route {
    /// The file's solver from the given guess.
    GivenGuess,
    /// The file's solver from the default guess.
    DefaultGuess,
    /// Nominal solve, σ-continuation, robust solve (multiple shooting).
    RobustChain,
}

impl Route {
    /// The route of `problem` with `solver`, with or without a given guess.
    pub fn of<P: Plant>(problem: &Problem<P>, solver: &Solver, guess_given: bool) -> Route {
        if guess_given {
            Route::GivenGuess
        } else if matches!(solver, Solver::Shooting(_)) && !problem.desensitized_names().is_empty()
        {
            Route::RobustChain
        } else {
            Route::DefaultGuess
        }
    }

    /// The route in words, as reports give it.
    pub fn describe(self) -> &'static str {
        match self {
            Route::GivenGuess => "direct solve from the given guess",
            Route::DefaultGuess => "direct solve from the default guess",
            Route::RobustChain => "nominal solve, then σ-continuation of S(tf) to 0",
        }
    }
}

/// A plan and how it was reached.
#[derive(Clone, Debug)]
pub struct RoutedPlan {
    /// The plan, or the last iterate when the route did not converge.
    pub solution: Solution,
    /// The nominal plan the robust chain started from (a converged chain only).
    pub nominal: Option<Solution>,
    /// The σ-continuation path of a converged chain.
    pub path: Vec<ContinuationRecord>,
    /// Whether the whole route converged.
    pub converged: bool,
    /// What did not converge, when something did not.
    pub failure: Option<String>,
    /// The route taken.
    pub route: Route,
    /// The redundancy check of the robust chain's terminal conditions at the nominal plan: the
    /// report (its dropped conditions were solved free), or why the check could not run
    /// (then the full problem was solved); `None` off the robust chain.
    pub redundancy: Option<Result<RedundancyReport, String>>,
}

/// The relative distance below which a normalised terminal-condition row counts as dependent
/// on the others ([`reduce_redundant`]).
pub const REDUNDANCY_TOLERANCE: f64 = 1e-6;

/// Solves `problem` with `solver` from `guess`, in one run.
pub fn solve_direct<P: Plant>(
    problem: &Problem<P>,
    solver: &Solver,
    guess: &Guess,
) -> Result<Solution, Error> {
    Ok(match solver {
        Solver::Shooting(s) => s.solve(problem, guess)?,
        Solver::Collocation(c) => c.solve(problem, guess)?,
    })
}

/// Plans `problem` by the route [`Route::of`] gives (see the [module docs](self)).
pub fn plan<P: Plant + Clone>(
    problem: &Problem<P>,
    solver: &Solver,
    robust: &RobustOptions,
    guess: Option<&Solution>,
) -> Result<RoutedPlan, Error> {
    let route = Route::of(problem, solver, guess.is_some());
    let single = |solution: Solution| {
        let converged = solution.converged();
        RoutedPlan {
            failure: (!converged).then(|| {
                format!(
                    "the solve did not converge: {} (residual {:.3e})",
                    solution.termination, solution.residual_norm
                )
            }),
            solution,
            nominal: None,
            path: Vec::new(),
            converged,
            route,
            redundancy: None,
        }
    };
    let shooting = match (route, solver, guess) {
        (Route::GivenGuess, _, Some(g)) => {
            return Ok(single(solve_direct(problem, solver, &Guess::Solution(g))?));
        }
        (Route::RobustChain, Solver::Shooting(s), _) => s,
        _ => return Ok(single(solve_direct(problem, solver, &Guess::Default)?)),
    };
    let nominal = shooting
        .solve(&problem.nominal(), &Guess::Default)
        .ok()
        .filter(Solution::converged);
    let mut redundancy = None;
    let chain = match nominal {
        Some(nominal) => {
            let reduced = match reduce_redundant(problem, &nominal, REDUNDANCY_TOLERANCE) {
                Ok((reduced, report)) => {
                    redundancy = Some(Ok(report));
                    Some(reduced)
                }
                Err(e) => {
                    redundancy = Some(Err(e.to_string()));
                    None
                }
            };
            ramp_from_nominal(
                reduced.as_ref().unwrap_or(problem),
                nominal,
                shooting,
                robust,
            )
        }
        None => solve_robust(problem, shooting, robust),
    };
    let failed = |solution: Solution, failure: String, redundancy| RoutedPlan {
        solution,
        nominal: None,
        path: Vec::new(),
        converged: false,
        failure: Some(failure),
        route,
        redundancy,
    };
    // The failing stage's own error decides what is reported.
    match chain.map_err(|e| match e {
        Error::Robust(r) => r.into_stage_error(),
        e => e,
    }) {
        Ok(chain) => {
            let converged = chain.robust.converged();
            Ok(RoutedPlan {
                failure: (!converged).then(|| "the robust solve did not converge".to_string()),
                solution: chain.robust,
                nominal: Some(chain.nominal),
                path: chain.path,
                converged,
                route,
                redundancy,
            })
        }
        Err(Error::NotConverged {
            stage,
            termination,
            residual_norm,
            last,
        }) => Ok(failed(
            *last,
            format!("the {stage} did not converge: {termination} (residual {residual_norm:.3e})"),
            redundancy,
        )),
        Err(Error::Continuation(e)) => match e.last_good() {
            Some(last) => Ok(failed(
                last.clone(),
                format!("the robust solve did not converge: {e}"),
                redundancy,
            )),
            None => Err(Error::Continuation(e)),
        },
        Err(e) => Err(e),
    }
}
