//! Continuation: one driver behind every homotopy of the library.
//!
//! A homotopy follows a family of problems `R(y; λ) = 0` from a solved one to the one wanted,
//! warm starting every solve from the last. The mechanism is written once:
//!
//! * [`Homotopy`] (in `driver`): the parameter map (the chart `c = χ(λ)` in which steps are
//!   taken), the corrector (a solve at `λ` from a guess), and optional structure changes;
//! * [`predictor`]: the warm start, or the secant through the last two points, linear in `c`;
//! * [`step`]: the adaptive step rule (grow after easy steps, shrink after failures, give up
//!   below a minimum);
//! * [`Driver`]: the loop, with the deadline, the progress events and the last good point.
//!
//! Every ramp of the library runs on it:
//!
//! * the sensitivity ramp of the robust problem, `S(tf) = (1 - σ) S_nominal(tf)`, `σ: 0 → 1`
//!   ([`continuation`], used by [`crate::robust`] and [`crate::range`]);
//! * the smoothing chain of any friction plant, `ε` decreasing, in the chart `ln ε`
//!   ([`crate::friction::smoothed`]);
//! * the mode homotopy of the exact-friction planner: the sliding sign of reversed arcs and the
//!   reversal conditions ramped together ([`crate::friction::plan::structure`]).
//!
//! [`continuation`] advances `σ` from 0 to 1 with an adaptive step: the step shrinks after a
//! failed solve and grows after an easy success (few Newton iterations). When the step falls
//! below its minimum, it stops with [`ContinuationError::StepTooSmall`], which carries the last
//! good solution and its `σ`, so no work is lost.

mod driver;
pub mod predictor;
pub mod step;

pub use driver::{Attempt, Driver, DriverSettings, Homotopy, Step, Stop};
pub use predictor::{Predictor, secant};
pub use step::StepRule;

use crate::nonlinear::ProgressHook;
use crate::shooting::Guess;
use crate::solution::{Solution, SolveCounters, Termination};
use serde::{Deserialize, Serialize};

/// Step-size control of the continuation. Deserialisation is strict about field names and
/// fills missing fields with their defaults; [`ContinuationOptions::validate`] checks values.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ContinuationOptions {
    /// First step in σ.
    pub initial_step: f64,
    /// Smallest step before giving up.
    pub min_step: f64,
    /// Largest step.
    pub max_step: f64,
    /// Factor applied to the step after an easy success (> 1).
    pub growth: f64,
    /// Factor applied to the step after a failure (in (0, 1)).
    pub shrink: f64,
    /// A solve with at most this many Newton iterations counts as easy.
    pub easy_iterations: u64,
    /// Bound on the number of attempted steps.
    pub max_steps: usize,
    /// Predict each step by the secant through the last two solutions (default `true`).
    pub secant_predictor: bool,
    /// Wall-clock deadline: no step starts after it, and the driver returns
    /// [`ContinuationError::TimeLimit`] with the last converged solution (default `None`, no
    /// limit). A step already running is not interrupted, so the overrun is at most one step.
    /// A point in time of this process: never serialized.
    #[serde(skip)]
    pub deadline: Option<std::time::Instant>,
    /// Told of every step, accepted or rejected ([`ProgressEvent::Continuation`]); default
    /// `None`. Never serialized.
    ///
    /// [`ProgressEvent::Continuation`]: crate::nonlinear::ProgressEvent::Continuation
    #[serde(skip)]
    pub progress: Option<ProgressHook>,
}

/// Smallest continuation step [`ContinuationOptions::validate`] accepts. σ runs over [0, 1],
/// where an `f64` resolves about 1.1e-16; steps near that leave σ unchanged (`σ + h = σ`) and
/// the homotopy would never advance. 1e-12 keeps four digits of the step itself at σ ≈ 1.
pub const MIN_CONTINUATION_STEP: f64 = 1e-12;

/// Largest `max_steps` [`ContinuationOptions::validate`] accepts: a bound on the work of one
/// homotopy whatever the step rules.
pub const MAX_CONTINUATION_STEPS: usize = 100_000;

impl Default for ContinuationOptions {
    fn default() -> Self {
        Self {
            initial_step: 1.0,
            min_step: 1e-3,
            max_step: 1.0,
            growth: 2.0,
            shrink: 0.35,
            easy_iterations: 5,
            max_steps: 200,
            secant_predictor: true,
            deadline: None,
            progress: None,
        }
    }
}

impl ContinuationOptions {
    /// Checks that the options are consistent.
    pub fn validate(&self) -> Result<(), ContinuationError> {
        let bad = |name: &'static str, value: f64| ContinuationError::InvalidOption { name, value };
        if !(self.min_step >= MIN_CONTINUATION_STEP && self.min_step.is_finite()) {
            return Err(bad("min_step", self.min_step));
        }
        if !(self.max_step >= self.min_step && self.max_step.is_finite()) {
            return Err(bad("max_step", self.max_step));
        }
        if !(self.initial_step >= self.min_step && self.initial_step <= self.max_step) {
            return Err(bad("initial_step", self.initial_step));
        }
        if !(self.growth >= 1.0 && self.growth.is_finite()) {
            return Err(bad("growth", self.growth));
        }
        if !(self.shrink > 0.0 && self.shrink < 1.0) {
            return Err(bad("shrink", self.shrink));
        }
        if self.max_steps == 0 || self.max_steps > MAX_CONTINUATION_STEPS {
            return Err(bad("max_steps", self.max_steps as f64));
        }
        Ok(())
    }
}

/// Why one continuation step failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum StepFailure {
    /// The solve at the step's parameter value ended without converging.
    #[error(
        "{termination} with residual {residual_norm:e} after {iterations} Newton iterations at {parameter} = {value}"
    )]
    NotConverged {
        /// Name of the homotopy parameter (`"σ"`, `"ε"`, …).
        parameter: &'static str,
        /// The value the step aimed at.
        value: f64,
        /// How the solve ended.
        termination: Termination,
        /// `‖r‖∞` of its last iterate.
        residual_norm: f64,
        /// Its Newton iterations.
        iterations: u64,
    },
    /// The solve at the step's parameter value failed with an error.
    #[error("{source} (at {parameter} = {value})")]
    Solve {
        /// Name of the homotopy parameter.
        parameter: &'static str,
        /// The value the step aimed at.
        value: f64,
        /// The solver's error.
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
}

/// Errors of the continuation driver.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ContinuationError {
    /// An option is out of range (steps below [`MIN_CONTINUATION_STEP`], more than
    /// [`MAX_CONTINUATION_STEPS`] steps, …).
    #[error("invalid continuation option {name} = {value:e}")]
    InvalidOption {
        /// Option name.
        name: &'static str,
        /// Its value.
        value: f64,
    },
    /// The step fell below `min_step`; the last converged solution is attached.
    #[error(
        "continuation stalled at σ = {sigma} (step {step:e} < minimum); last failure: {last_failure}"
    )]
    StepTooSmall {
        /// σ of the last good solution.
        sigma: f64,
        /// The step that failed.
        step: f64,
        /// Why the last attempt failed.
        last_failure: StepFailure,
        /// The last converged solution, at `sigma`.
        last_good: Box<Solution>,
    },
    /// [`ContinuationOptions::deadline`] passed before σ = 1; the last converged solution is
    /// attached.
    #[error("continuation stopped at σ = {sigma} by the time limit after {steps} steps")]
    TimeLimit {
        /// σ of the last good solution.
        sigma: f64,
        /// Steps attempted.
        steps: usize,
        /// The last converged solution, at `sigma`.
        last_good: Box<Solution>,
    },
    /// `max_steps` attempts did not reach σ = 1; the last converged solution is attached.
    #[error("continuation used its {max_steps} steps and stopped at σ = {sigma}")]
    TooManySteps {
        /// σ of the last good solution.
        sigma: f64,
        /// The limit.
        max_steps: usize,
        /// The last converged solution, at `sigma`.
        last_good: Box<Solution>,
    },
}

impl ContinuationError {
    /// The last good solution, when the driver got that far.
    pub fn last_good(&self) -> Option<&Solution> {
        match self {
            ContinuationError::StepTooSmall { last_good, .. }
            | ContinuationError::TimeLimit { last_good, .. }
            | ContinuationError::TooManySteps { last_good, .. } => Some(last_good),
            ContinuationError::InvalidOption { .. } => None,
        }
    }
}

/// One accepted continuation step.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ContinuationRecord {
    /// σ reached.
    pub sigma: f64,
    /// Newton iterations it took.
    pub iterations: u64,
    /// Max-norm of the residual there.
    pub residual_norm: f64,
}

/// The result of a completed continuation.
#[derive(Clone, Debug)]
pub struct ContinuationOutcome {
    /// The solution at σ = 1.
    pub solution: Solution,
    /// Accepted steps in order.
    pub path: Vec<ContinuationRecord>,
    /// Attempts that failed and were retried with a smaller step.
    pub rejected_steps: usize,
    /// Work summed over every attempt, accepted or not.
    pub counters: SolveCounters,
}

/// The σ-ramp as a [`Homotopy`]: `solve_at(σ, guess)` with the work of every solve counted.
struct SigmaRamp<F> {
    solve_at: F,
    counters: SolveCounters,
}

impl<F, E> Homotopy for SigmaRamp<F>
where
    F: FnMut(f64, &Guess) -> Result<Solution, E>,
    E: Into<Box<dyn std::error::Error + Send + Sync>>,
{
    type Point = Solution;
    type Error = E;

    fn parameter(&self) -> &'static str {
        "σ"
    }

    fn solve(&mut self, sigma: f64, predictor: Predictor<'_, Solution>) -> Result<Solution, E> {
        self.counters.continuation_steps += 1;
        let result = match predictor {
            Predictor::Secant {
                current,
                previous,
                ratio,
            } => {
                let guess = secant(current, previous, ratio);
                (self.solve_at)(sigma, &Guess::Function(&guess))
            }
            Predictor::Last(current) => (self.solve_at)(sigma, &Guess::Solution(current)),
        };
        if let Ok(sol) = &result {
            self.counters.add(&sol.counters);
        }
        result
    }

    fn assess(&self, sol: &Solution) -> Attempt {
        Attempt {
            converged: sol.converged(),
            iterations: sol.counters.newton_iterations,
            residual_norm: sol.residual_norm,
            termination: sol.termination,
        }
    }
}

impl ContinuationOptions {
    /// The step rule of these options.
    pub fn step_rule(&self) -> StepRule {
        StepRule {
            initial: self.initial_step,
            min: self.min_step,
            max: self.max_step,
            growth: self.growth,
            shrink: self.shrink,
            easy_iterations: Some(self.easy_iterations),
            max_steps: self.max_steps,
        }
    }

    /// The driver settings of these options.
    pub fn driver_settings(&self) -> DriverSettings {
        DriverSettings {
            secant: self.secant_predictor,
            deadline: self.deadline,
            progress: self.progress.clone(),
        }
    }
}

/// Runs the homotopy from `start` (the converged solution at σ = 0) to σ = 1 on the
/// [`Driver`].
///
/// `solve_at(σ, guess)` solves the problem at `σ` from the guess. It returns a solution
/// (accepted if [`Solution::converged`]) or an error (treated as a failed step and kept as the
/// [`StepFailure::Solve`] source of a stall).
///
/// The guess is the last converged solution for the first step, and afterwards the secant
/// predictor `y_k + (σ - σ_k)/(σ_k - σ_{k-1}) · (y_k - y_{k-1})` through the last two.
pub fn continuation<F, E>(
    options: &ContinuationOptions,
    start: Solution,
    solve_at: F,
) -> Result<ContinuationOutcome, ContinuationError>
where
    F: FnMut(f64, &Guess) -> Result<Solution, E>,
    E: Into<Box<dyn std::error::Error + Send + Sync>>,
{
    options.validate()?;
    let ramp = SigmaRamp {
        solve_at,
        counters: SolveCounters::default(),
    };
    let mut driver = Driver::new(
        ramp,
        0.0,
        start,
        options.step_rule(),
        options.driver_settings(),
    );
    let stopped = driver.advance_to(1.0);
    let path = driver
        .path()
        .iter()
        .map(|s| ContinuationRecord {
            sigma: s.value,
            iterations: s.iterations,
            residual_norm: s.residual_norm,
        })
        .collect();
    let rejected_steps = driver.rejected();
    let (ramp, mut current) = driver.into_parts();
    if let Err(stop) = stopped {
        return Err(match stop {
            Stop::StepTooSmall {
                value,
                step,
                last_failure,
            } => ContinuationError::StepTooSmall {
                sigma: value,
                step,
                last_failure,
                last_good: Box::new(current),
            },
            Stop::TimeLimit { value, steps } => ContinuationError::TimeLimit {
                sigma: value,
                steps,
                last_good: Box::new(current),
            },
            Stop::TooManySteps { value, max_steps } => ContinuationError::TooManySteps {
                sigma: value,
                max_steps,
                last_good: Box::new(current),
            },
        });
    }
    current.counters = ramp.counters;
    Ok(ContinuationOutcome {
        solution: current,
        path,
        rejected_steps,
        counters: ramp.counters,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cases::mass_spring;
    use crate::shooting::{Guess, MultipleShooting};

    fn converged_solution() -> Solution {
        let problem = mass_spring::problem(false).expect("valid");
        MultipleShooting::default()
            .solve(&problem, &Guess::Default)
            .expect("solves")
    }

    #[test]
    fn adaptive_steps_reach_one_and_grow_after_easy_solves() {
        let mut start = converged_solution();
        // Every step "solves" in 3 Newton iterations: easy.
        start.counters.newton_iterations = 3;
        let mut sigmas = Vec::new();
        let options = ContinuationOptions {
            initial_step: 0.25,
            ..Default::default()
        };
        let outcome = continuation(&options, start.clone(), |sigma, _| {
            sigmas.push(sigma);
            Ok::<_, String>(start.clone())
        })
        .expect("completes");
        assert_eq!(sigmas, vec![0.25, 0.75, 1.0]);
        assert_eq!(outcome.path.len(), 3);
        assert_eq!(outcome.rejected_steps, 0);
    }

    #[test]
    fn a_failing_step_returns_the_last_good_solution() {
        let start = converged_solution();
        let mut last_converged = 0.0;
        let err = continuation(
            &ContinuationOptions::default(),
            start.clone(),
            |sigma, _| {
                if sigma <= 0.3 {
                    last_converged = sigma;
                    let mut s = start.clone();
                    s.cost = sigma; // tag the solution with its σ
                    Ok(s)
                } else {
                    Err(format!("cannot solve at {sigma}"))
                }
            },
        )
        .expect_err("must stall");
        match &err {
            ContinuationError::StepTooSmall {
                sigma, last_good, ..
            } => {
                assert!(*sigma <= 0.3 && *sigma > 0.29, "stalled at {sigma}");
                assert_eq!(last_good.cost, *sigma);
                assert_eq!(*sigma, last_converged);
            }
            other => panic!("unexpected {other:?}"),
        }
        assert!(err.last_good().is_some());
    }

    #[test]
    fn steps_below_the_resolution_of_sigma_and_endless_step_counts_are_rejected() {
        // σ + 1e-300 = σ: such a ramp would never advance.
        let o = ContinuationOptions {
            initial_step: 1e-300,
            min_step: 1e-300,
            growth: 1.0,
            ..Default::default()
        };
        assert!(matches!(
            o.validate(),
            Err(ContinuationError::InvalidOption {
                name: "min_step",
                ..
            })
        ));
        let o = ContinuationOptions {
            max_steps: MAX_CONTINUATION_STEPS + 1,
            ..Default::default()
        };
        let err = o.validate().expect_err("capped");
        assert!(err.to_string().contains("max_steps = 1.00001e5"), "{err}");
    }

    #[test]
    fn a_passed_deadline_stops_the_ramp_with_the_last_good_solution() {
        let start = converged_solution();
        let options = ContinuationOptions {
            initial_step: 0.25,
            max_step: 0.25,
            deadline: Some(std::time::Instant::now()),
            ..Default::default()
        };
        let mut calls = 0;
        let err = continuation(&options, start.clone(), |_, _| {
            calls += 1;
            Ok::<_, String>(start.clone())
        })
        .expect_err("deadline passed");
        assert_eq!(calls, 0);
        match err {
            ContinuationError::TimeLimit {
                sigma,
                steps,
                last_good,
            } => {
                assert_eq!((sigma, steps), (0.0, 0));
                assert_eq!(last_good.cost, start.cost);
            }
            other => panic!("unexpected {other:?}"),
        }
    }

    #[test]
    fn invalid_options_are_rejected() {
        let o = ContinuationOptions {
            shrink: 1.5,
            ..Default::default()
        };
        assert!(matches!(
            o.validate(),
            Err(ContinuationError::InvalidOption { name: "shrink", .. })
        ));
    }
}
