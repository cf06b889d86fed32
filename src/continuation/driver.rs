//! The continuation driver: one loop behind every homotopy of the library.
//!
//! A [`Homotopy`] is a family of problems `R(y; λ) = 0` in a scalar parameter `λ`, solved at a
//! given `λ` from a guess. It supplies
//!
//! * **the parameter map**: the chart `c = χ(λ)` in which the driver steps and in which the
//!   secant predictor is linear ([`Homotopy::coordinate`], [`Homotopy::value`]; `σ` itself for
//!   the sensitivity ramp, `ln ε` for a smoothing scale);
//! * **the corrector**: [`Homotopy::solve`] at `λ` from a [`Predictor`], and
//!   [`Homotopy::assess`], which tells whether the result converged and how hard it was;
//! * optionally, **structure changes**: [`Homotopy::restructure`] may change the point at the
//!   current `λ` before each step (an arc split where a velocity changed sign), which the driver
//!   then re-solves at the same `λ`; [`Homotopy::rescue`] may change the problem when the step
//!   has shrunk (turn a degenerate arc into a rest) and return a fresh step.
//!
//! The driver ([`Driver`]) owns the step control ([`StepRule`]), the predictor (the secant through
//! the last two converged points, [`super::predictor`]), the wall-clock deadline, the progress
//! events ([`ProgressEvent::Continuation`]) and the last good point: every way of stopping early
//! ([`Stop`]) leaves the last converged point and its `λ` in the driver, so no work is lost.
//! [`Driver::advance_to`] runs one segment `λ → λ_end`; several segments in a row (the targets of
//! an `ε` chain) share the step, the predictor's history and the step budget.

use std::time::Instant;

use crate::nonlinear::{ProgressEvent, ProgressHook, emit};
use crate::solution::Termination;

use super::StepFailure;
use super::predictor::Predictor;
use super::step::StepRule;

/// How one solve of a homotopy ended, as the driver needs to know it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Attempt {
    /// The solve converged: the step is accepted.
    pub converged: bool,
    /// Newton iterations it took (for the step control).
    pub iterations: u64,
    /// Max-norm of its residual.
    pub residual_norm: f64,
    /// How it ended.
    pub termination: Termination,
}

/// A one-parameter family of problems that [`Driver`] follows (see the module docs).
pub trait Homotopy {
    /// What one solve produces (a solution, a plan, a multi-arc solution with its structure).
    type Point;
    /// What a solve may fail with (kept as the source of a [`StepFailure::Solve`]).
    type Error: Into<Box<dyn std::error::Error + Send + Sync>>;

    /// Name of the parameter (`"σ"`, `"ε"`, `"λ"`), for progress events and errors.
    fn parameter(&self) -> &'static str;

    /// The chart `c = χ(λ)`, increasing; the identity by default.
    fn coordinate(&self, value: f64) -> f64 {
        value
    }

    /// The inverse chart `λ = χ⁻¹(c)`.
    fn value(&self, coordinate: f64) -> f64 {
        coordinate
    }

    /// Solves the problem at `value` from `predictor`.
    fn solve(
        &mut self,
        value: f64,
        predictor: Predictor<'_, Self::Point>,
    ) -> Result<Self::Point, Self::Error>;

    /// Whether `point` (a result of [`Homotopy::solve`]) converged, and its work.
    fn assess(&self, point: &Self::Point) -> Attempt;

    /// Called before every step with the last converged point: return `true` after changing it
    /// (its structure), so that the driver re-solves it at the same `value` before stepping on.
    fn restructure(&mut self, _value: f64, _point: &mut Self::Point) -> bool {
        false
    }

    /// Called before every step and after every rejected one (with the shrunk step): return a
    /// new step after changing the problem so that the homotopy may go on (default: never).
    fn rescue(&mut self, _value: f64, _step: f64, _point: &mut Self::Point) -> Option<f64> {
        None
    }
}

/// One accepted step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Step {
    /// The parameter value reached.
    pub value: f64,
    /// Newton iterations it took.
    pub iterations: u64,
    /// Max-norm of the residual there.
    pub residual_norm: f64,
}

/// Why [`Driver::advance_to`] stopped before the end of its segment. The last converged point
/// stays in the driver ([`Driver::current`], [`Driver::into_current`]).
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Stop {
    /// The step fell below [`StepRule::min`].
    #[error("stalled at {value} (step {step:e} < minimum); last failure: {last_failure}")]
    StepTooSmall {
        /// Parameter value of the last good point.
        value: f64,
        /// The step that failed.
        step: f64,
        /// Why the last attempt failed.
        last_failure: StepFailure,
    },
    /// The deadline passed.
    #[error("stopped at {value} by the time limit after {steps} steps")]
    TimeLimit {
        /// Parameter value of the last good point.
        value: f64,
        /// Steps attempted.
        steps: usize,
    },
    /// [`StepRule::max_steps`] steps were attempted.
    #[error("used its {max_steps} steps and stopped at {value}")]
    TooManySteps {
        /// Parameter value of the last good point.
        value: f64,
        /// The limit.
        max_steps: usize,
    },
}

/// Settings of a [`Driver`] beyond its step rule.
#[derive(Clone, Debug, Default)]
pub struct DriverSettings {
    /// Predict by the secant through the last two converged points (otherwise warm start from
    /// the last one).
    pub secant: bool,
    /// No step starts after this instant ([`Stop::TimeLimit`]); a running step is not
    /// interrupted.
    pub deadline: Option<Instant>,
    /// Told of every solve that returned a point, accepted or not.
    pub progress: Option<ProgressHook>,
}

/// The continuation driver (see the module docs).
pub struct Driver<H: Homotopy> {
    /// The homotopy being followed.
    pub homotopy: H,
    rule: StepRule,
    settings: DriverSettings,
    value: f64,
    current: H::Point,
    previous: Option<(f64, H::Point)>,
    step: f64,
    attempts: usize,
    path: Vec<Step>,
    rejected: usize,
}

impl<H: Homotopy> Driver<H> {
    /// A driver at the converged point `start` of `homotopy` at the parameter value `value`.
    pub fn new(
        homotopy: H,
        value: f64,
        start: H::Point,
        rule: StepRule,
        settings: DriverSettings,
    ) -> Self {
        Self {
            homotopy,
            rule,
            settings,
            value,
            current: start,
            previous: None,
            step: rule.initial,
            attempts: 0,
            path: Vec::new(),
            rejected: 0,
        }
    }

    /// The parameter value of the last converged point.
    pub fn value(&self) -> f64 {
        self.value
    }

    /// The current step (in the coordinate).
    pub fn step(&self) -> f64 {
        self.step
    }

    /// The last converged point.
    pub fn current(&self) -> &H::Point {
        &self.current
    }

    /// The last converged point, mutably (for a caller that post-processes it).
    pub fn current_mut(&mut self) -> &mut H::Point {
        &mut self.current
    }

    /// The accepted steps so far.
    pub fn path(&self) -> &[Step] {
        &self.path
    }

    /// Attempts that were rejected so far.
    pub fn rejected(&self) -> usize {
        self.rejected
    }

    /// Steps attempted so far.
    pub fn attempts(&self) -> usize {
        self.attempts
    }

    /// The homotopy and the last converged point.
    pub fn into_parts(self) -> (H, H::Point) {
        (self.homotopy, self.current)
    }

    /// The last converged point.
    pub fn into_current(self) -> H::Point {
        self.current
    }

    /// Follows the homotopy from the current value to `end` (in either direction). On success
    /// the current point is the one at `end` (exactly: the last step lands on it).
    pub fn advance_to(&mut self, end: f64) -> Result<(), Stop> {
        let up = end >= self.value;
        let remaining = |v: f64| if up { v < end } else { v > end };
        let name = self.homotopy.parameter();
        loop {
            let stay = self.homotopy.restructure(self.value, &mut self.current);
            if !stay && !remaining(self.value) {
                return Ok(());
            }
            if self.attempts >= self.rule.max_steps {
                return Err(Stop::TooManySteps {
                    value: self.value,
                    max_steps: self.rule.max_steps,
                });
            }
            if crate::nonlinear::expired(self.settings.deadline) {
                return Err(Stop::TimeLimit {
                    value: self.value,
                    steps: self.attempts,
                });
            }
            self.attempts += 1;
            if let Some(step) = self
                .homotopy
                .rescue(self.value, self.step, &mut self.current)
            {
                self.step = step;
            }
            let from = self.homotopy.coordinate(self.value);
            let target = if stay {
                self.value
            } else {
                let c = if up {
                    from + self.step
                } else {
                    from - self.step
                };
                let c_end = self.homotopy.coordinate(end);
                if (up && c >= c_end) || (!up && c <= c_end) {
                    end
                } else {
                    self.homotopy.value(c)
                }
            };
            let predictor = match &self.previous {
                Some((v_prev, prev)) if self.settings.secant && !stay => Predictor::Secant {
                    current: &self.current,
                    previous: prev,
                    ratio: (self.homotopy.coordinate(target) - from)
                        / (from - self.homotopy.coordinate(*v_prev)),
                },
                _ => Predictor::Last(&self.current),
            };
            let failure = match self.homotopy.solve(target, predictor) {
                Ok(point) => {
                    let a = self.homotopy.assess(&point);
                    emit(
                        self.settings.progress.as_ref(),
                        ProgressEvent::Continuation {
                            parameter: name,
                            value: target,
                            accepted: a.converged,
                            iterations: a.iterations,
                            residual_norm: a.residual_norm,
                        },
                    );
                    if a.converged {
                        self.path.push(Step {
                            value: target,
                            iterations: a.iterations,
                            residual_norm: a.residual_norm,
                        });
                        let old = std::mem::replace(&mut self.current, point);
                        self.previous = Some((self.value, old));
                        self.value = target;
                        if !stay {
                            self.step = self.rule.after_success(self.step, a.iterations);
                        }
                        continue;
                    }
                    StepFailure::NotConverged {
                        parameter: name,
                        value: target,
                        termination: a.termination,
                        residual_norm: a.residual_norm,
                        iterations: a.iterations,
                    }
                }
                Err(source) => StepFailure::Solve {
                    parameter: name,
                    value: target,
                    source: source.into(),
                },
            };
            self.rejected += 1;
            self.step = self.rule.after_failure(self.step);
            if let Some(step) = self
                .homotopy
                .rescue(self.value, self.step, &mut self.current)
            {
                self.step = step;
            }
            if self.step < self.rule.min {
                return Err(Stop::StepTooSmall {
                    value: self.value,
                    step: self.step,
                    last_failure: failure,
                });
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A scalar homotopy whose "solve" records the values asked for and fails on a set of
    /// intervals; its point is the value it was solved at.
    struct Probe {
        log: bool,
        asked: Vec<f64>,
        guesses: Vec<f64>,
        fails: fn(f64) -> bool,
        splits: usize,
        rescues: usize,
    }

    impl Homotopy for Probe {
        type Point = f64;
        type Error = String;
        fn parameter(&self) -> &'static str {
            "p"
        }
        fn coordinate(&self, v: f64) -> f64 {
            if self.log { v.ln() } else { v }
        }
        fn value(&self, c: f64) -> f64 {
            if self.log { c.exp() } else { c }
        }
        fn solve(&mut self, v: f64, predictor: Predictor<'_, f64>) -> Result<f64, String> {
            self.asked.push(v);
            self.guesses.push(match predictor {
                Predictor::Last(p) => *p,
                Predictor::Secant {
                    current,
                    previous,
                    ratio,
                } => current + (current - previous) * ratio,
            });
            if (self.fails)(v) {
                Err(format!("fails at {v}"))
            } else {
                Ok(v)
            }
        }
        fn assess(&self, _: &f64) -> Attempt {
            Attempt {
                converged: true,
                iterations: 1,
                residual_norm: 0.0,
                termination: Termination::Converged,
            }
        }
        fn restructure(&mut self, value: f64, _: &mut f64) -> bool {
            // One structure change at 0.5: re-solved there before stepping on.
            if !self.log && value == 0.5 && self.splits == 0 {
                self.splits += 1;
                return true;
            }
            false
        }
        fn rescue(&mut self, _: f64, step: f64, _: &mut f64) -> Option<f64> {
            (step < 0.05 && self.rescues == 0).then(|| {
                self.rescues += 1;
                0.5
            })
        }
    }

    fn probe(log: bool, fails: fn(f64) -> bool) -> Probe {
        Probe {
            log,
            asked: Vec::new(),
            guesses: Vec::new(),
            fails,
            splits: 0,
            rescues: 0,
        }
    }

    /// A driver of `probe` from `start` (value and solution) with default settings.
    fn driver(p: Probe, start: f64, r: StepRule) -> Driver<Probe> {
        Driver::new(p, start, start, r, DriverSettings::default())
    }

    fn rule() -> StepRule {
        StepRule {
            initial: 0.25,
            min: 1e-3,
            max: 0.5,
            growth: 2.0,
            shrink: 0.5,
            easy_iterations: Some(5),
            max_steps: 100,
        }
    }

    #[test]
    fn steps_grow_land_on_the_end_and_predict_by_the_secant() {
        let settings = DriverSettings {
            secant: true,
            ..Default::default()
        };
        let mut d = Driver::new(probe(false, |_| false), 0.0, 0.0, rule(), settings);
        d.advance_to(1.0).expect("reaches 1");
        // 0.25, then a doubled step to 0.75, then the end.
        assert_eq!(d.homotopy.asked, vec![0.25, 0.75, 1.0]);
        // The secant of a linear family is exact.
        assert_eq!(d.homotopy.guesses, vec![0.0, 0.75, 1.0]);
        assert_eq!(*d.current(), 1.0);
        assert_eq!(d.path().len(), 3);
    }

    #[test]
    fn a_structure_change_is_re_solved_at_the_same_value() {
        let mut r = rule();
        r.initial = 0.5;
        r.growth = 1.0;
        let mut d = driver(probe(false, |_| false), 0.0, r);
        d.advance_to(1.0).expect("reaches 1");
        assert_eq!(d.homotopy.asked, vec![0.5, 0.5, 1.0]);
        assert_eq!(d.homotopy.splits, 1);
    }

    #[test]
    fn the_log_chart_steps_geometrically_and_segments_share_the_step() {
        let mut r = rule();
        r.initial = std::f64::consts::LN_2;
        r.max = 10.0;
        r.growth = 1.0;
        let mut d = driver(probe(true, |_| false), 8.0, r);
        d.advance_to(3.0).expect("reaches 3");
        d.advance_to(0.5).expect("reaches 0.5");
        let asked = &d.homotopy.asked;
        // 8 → 4 → 3 (landing exactly on the target), then 1.5 → 0.75 → 0.5.
        assert_eq!(asked.len(), 5);
        assert!((asked[0] - 4.0).abs() < 1e-12);
        assert_eq!(asked[1], 3.0);
        assert!((asked[2] - 1.5).abs() < 1e-12 && (asked[3] - 0.75).abs() < 1e-12);
        assert_eq!(asked[4], 0.5);
        assert_eq!(d.value(), 0.5);
    }

    #[test]
    fn failures_shrink_the_step_rescue_once_then_stall_with_the_last_good_point() {
        let mut d = driver(probe(false, |v| v > 0.3), 0.0, rule());
        let err = d.advance_to(1.0).expect_err("stalls");
        match err {
            Stop::StepTooSmall {
                value,
                step,
                last_failure,
            } => {
                assert!(value <= 0.3 && value > 0.29, "{value}");
                assert!(step < 1e-3);
                assert!(matches!(last_failure, StepFailure::Solve { .. }));
            }
            other => panic!("unexpected {other:?}"),
        }
        assert_eq!(d.homotopy.rescues, 1);
        assert_eq!(*d.current(), d.value());
        assert!(d.rejected() > 0);
    }

    #[test]
    fn the_step_budget_and_the_deadline_stop_the_driver() {
        let mut r = rule();
        r.max_steps = 2;
        r.growth = 1.0;
        let mut d = driver(probe(false, |_| false), 0.0, r);
        assert!(matches!(
            d.advance_to(1.0),
            Err(Stop::TooManySteps { max_steps: 2, .. })
        ));
        assert_eq!(d.value(), 0.5);
        let settings = DriverSettings {
            deadline: Some(Instant::now()),
            ..Default::default()
        };
        let mut d = Driver::new(probe(false, |_| false), 0.0, 0.0, rule(), settings);
        assert!(matches!(
            d.advance_to(1.0),
            Err(Stop::TimeLimit { steps: 0, .. })
        ));
        assert!(d.homotopy.asked.is_empty());
    }
}
