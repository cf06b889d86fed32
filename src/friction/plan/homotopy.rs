//! The structure-adaptive friction homotopy: a robust plan with every sensitivity zero after the
//! final stick, reached from the one-mode robust plan by deforming the friction of its reversed
//! pieces.
//!
//! [`plan_robust_one_mode`] with no free direction solves the robust arc in one friction mode;
//! when its slip velocity changes sign that arc is not a plan for the exact plant. The homotopy
//! in `λ ∈ [0, 1]`:
//!
//! 1. splits the arc where `w` changes sign, into pieces that slide forward or backward;
//! 2. ramps the friction of every new piece from its parent's sign (`λ = λ₀`) to its own (`λ = 1`),
//!    [`FrictionModel::Sliding`] with a scaled sign, and the reversal sensitivity `S_w(τ⁻)`
//!    from its value at the split to `0` ([`super::switching_rules`] with a moving target);
//! 3. solves the multi-arc problem at every `λ` on the [`crate::continuation::Driver`]
//!    (adaptive step, secant predictor), splitting again whenever a new sign change of `w`
//!    appears ([`Homotopy::restructure`]);
//! 4. once, when the step has shrunk below [`HomotopyOptions::rest_insertion_step`], turns the
//!    shortest interior sliding piece into a rest ([`Homotopy::rescue`]): a reversal that
//!    degenerates should be a stop held by stiction instead.
//!
//! It is the indirect route to the fully robust plan through reversals. On the flexible link it
//! stalls at `λ ≈ 0.23` (`docs/method.md` §9: the control jumps at a reversal, so the
//! sensitivities of a perturbed plant are one-sided there); [`HomotopyError::Stalled`] returns
//! the last converged plan. The direct method on the event-driven plant
//! ([`crate::friction::direct::plan_robust`]) reaches that plan.

use crate::continuation::{Attempt, Driver, DriverSettings, Homotopy, Predictor, StepRule};
use crate::free_time::Duration;
use crate::friction::{FrictionModel, FrictionPlant};
use crate::multi_arc::{Junction, MultiArc};
use crate::problem::Problem;
use crate::shooting::Guess;
use crate::solution::{Solution, SolveCounters, Termination};

use super::structure::{sub_arc_guess, velocity_zeros};
use super::{
    AfterStick, ArcMode, FrictionPlan, FrictionPlanError, FrictionTask, ModePlant, PlanOptions,
    PlannedArc, arc_problem_with, breakaway_rules, plan_robust_one_mode, switching_rules,
};

/// Step control of [`plan_robust_homotopy`].
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct HomotopyOptions {
    /// First step in `λ` (default 0.1), and the step after a rest is inserted.
    pub initial_step: f64,
    /// Smallest step before the homotopy stops (default 1e-4).
    pub min_step: f64,
    /// Most steps (default 200).
    pub max_steps: usize,
    /// The step below which the shortest interior sliding piece becomes a rest, once
    /// (default 1e-3).
    pub rest_insertion_step: f64,
}

impl Default for HomotopyOptions {
    fn default() -> Self {
        Self {
            initial_step: 0.1,
            min_step: 1e-4,
            max_steps: 200,
            rest_insertion_step: 1e-3,
        }
    }
}

/// Failures of [`plan_robust_homotopy`].
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum HomotopyError<P: FrictionPlant + Clone> {
    /// The start (the one-mode robust plan) or an arc problem failed.
    #[error(transparent)]
    Plan(#[from] FrictionPlanError),
    /// The homotopy stopped before `λ = 1`; the last converged plan (at `lambda`, its arcs in
    /// the friction of that `λ`) is kept.
    #[error("friction homotopy stalled at λ = {lambda} (step {step:e})")]
    Stalled {
        /// The last `λ` reached.
        lambda: f64,
        /// The step that failed.
        step: f64,
        /// The plan at `lambda`.
        last_good: Box<FrictionPlan<P>>,
    },
}

/// One piece of the homotopy: an arc with its friction moving from `sign_start` to its mode's
/// sign as `λ` goes from `lambda_start` to 1, and its guess, the part `range` of `solution`.
#[derive(Clone, Debug)]
struct Piece {
    mode: ArcMode,
    sign_start: f64,
    lambda_start: f64,
    solution: Solution,
    range: (f64, f64),
}

/// `(λ - λ₀) / (1 - λ₀)` clamped to `[0, 1]`; 1 when `λ₀ ≥ 1`.
fn local(lambda: f64, lambda_start: f64) -> f64 {
    if lambda_start >= 1.0 {
        1.0
    } else {
        ((lambda - lambda_start) / (1.0 - lambda_start)).clamp(0.0, 1.0)
    }
}

impl Piece {
    /// The scaled sliding sign at `lambda`.
    fn sign(&self, lambda: f64) -> f64 {
        let end = self.mode.sign();
        self.sign_start + (end - self.sign_start) * local(lambda, self.lambda_start)
    }

    fn model(&self, lambda: f64) -> FrictionModel {
        if self.mode == ArcMode::Stuck {
            FrictionModel::Stuck
        } else {
            FrictionModel::Sliding {
                sign: self.sign(lambda),
            }
        }
    }
}

/// A reversal of the homotopy: its sensitivity targets `S_w(τ⁻)` (one per parameter) move from
/// `start` to 0.
#[derive(Clone, Debug)]
struct Reversal {
    start: Vec<f64>,
    lambda_start: f64,
}

/// A point of the homotopy: the arc structure with its solutions.
#[derive(Clone, Debug)]
struct Structure {
    pieces: Vec<Piece>,
    reversals: Vec<Reversal>,
    residual: f64,
    /// How the solve that produced it ended (`None` for the start).
    attempt: Option<Attempt>,
}

struct FrictionHomotopy<'a, P: FrictionPlant + Clone> {
    plant: &'a P,
    task: &'a FrictionTask,
    after: &'a AfterStick,
    solver: MultiArc,
    counters: SolveCounters,
    options: HomotopyOptions,
    inserted_rest: bool,
}

impl<P: FrictionPlant + Clone> FrictionHomotopy<'_, P> {
    fn dims(&self) -> (usize, usize, usize) {
        (
            self.task.xf.len(),
            self.plant.slip_velocity(),
            self.task.desensitize.len(),
        )
    }

    fn problem(&self, model: FrictionModel) -> Result<Problem<ModePlant<P>>, FrictionPlanError> {
        let names: Vec<&str> = self.task.desensitize.iter().map(String::as_str).collect();
        arc_problem_with(
            self.plant,
            model,
            Duration::Free,
            0.0,
            None,
            &self.task.x0,
            &self.task.xf,
            &names,
            Some(self.after),
        )
    }

    /// The junction rules after each piece at `lambda`.
    fn junctions(&self, point: &Structure, lambda: f64) -> Vec<Vec<Junction>> {
        let (n, w, q) = self.dims();
        point
            .reversals
            .iter()
            .zip(&point.pieces)
            .map(|(r, p)| {
                if p.mode == ArcMode::Stuck {
                    return breakaway_rules(n, q);
                }
                let mut rules = switching_rules(n, w, q);
                let scale = 1.0 - local(lambda, r.lambda_start);
                for (j, s) in r.start.iter().enumerate() {
                    rules[(j + 1) * (n + 2) + w] = Junction::Interior(s * scale);
                }
                rules
            })
            .collect()
    }

    /// Splits every piece whose slip velocity changes sign inside it (at `lambda`) and inserts
    /// the reversal junctions, in time order.
    fn split(&self, pieces: Vec<Piece>, reversals: Vec<Reversal>, lambda: f64) -> Structure {
        let (n, w, q) = self.dims();
        let mut out = Vec::with_capacity(pieces.len());
        let mut junctions = Vec::with_capacity(reversals.len());
        let mut reversals = reversals.into_iter();
        for p in pieces {
            let zeros = if p.mode == ArcMode::Stuck {
                Vec::new()
            } else {
                velocity_zeros(&p.solution, w)
            };
            let next = reversals.next();
            if zeros.is_empty() {
                out.push(p);
            } else {
                let sign_now = p.sign(lambda);
                let mut bounds = vec![0.0];
                bounds.extend(zeros.iter().copied());
                bounds.push(1.0);
                for k in 0..bounds.len() - 1 {
                    let (sa, sb) = (bounds[k], bounds[k + 1]);
                    out.push(Piece {
                        mode: if p.solution.state(0.5 * (sa + sb))[w] > 0.0 {
                            ArcMode::Forward
                        } else {
                            ArcMode::Backward
                        },
                        sign_start: sign_now,
                        lambda_start: lambda,
                        solution: p.solution.clone(),
                        range: (sa, sb),
                    });
                    if k + 2 < bounds.len() {
                        let end = p.solution.evaluate(sb);
                        junctions.push(Reversal {
                            start: (1..=q).map(|j| end[j * (n + 2) + w]).collect(),
                            lambda_start: lambda,
                        });
                    }
                }
            }
            if let Some(r) = next {
                junctions.push(r);
            }
        }
        Structure {
            pieces: out,
            reversals: junctions,
            residual: 0.0,
            attempt: None,
        }
    }

    /// The plan of `pieces` at `lambda`.
    fn assemble(
        &self,
        point: &Structure,
        lambda: f64,
    ) -> Result<FrictionPlan<P>, FrictionPlanError> {
        let n = self.task.xf.len();
        let mut arcs = Vec::with_capacity(point.pieces.len());
        let (mut t, mut cost) = (0.0, 0.0);
        for p in &point.pieces {
            let duration = p.solution.state(0.0)[n];
            cost += p.solution.cost;
            arcs.push(PlannedArc {
                mode: p.mode,
                t_start: t,
                duration,
                problem: self.problem(p.model(lambda))?,
                solution: p.solution.clone(),
            });
            t += duration;
        }
        Ok(FrictionPlan {
            arcs,
            tf: self.task.tf,
            xf: self.task.xf.clone(),
            cost,
            residual_norm: point.residual,
            counters: self.counters,
            after_stick: Some(self.after.clone()),
        })
    }
}

impl<P: FrictionPlant + Clone> Homotopy for FrictionHomotopy<'_, P> {
    type Point = Structure;
    type Error = FrictionPlanError;

    fn parameter(&self) -> &'static str {
        "λ"
    }

    fn solve(
        &mut self,
        next: f64,
        predictor: Predictor<'_, Structure>,
    ) -> Result<Structure, FrictionPlanError> {
        let (n, w, q) = self.dims();
        let current = predictor.current();
        let arcs: Vec<Problem<ModePlant<P>>> = current
            .pieces
            .iter()
            .map(|p| self.problem(p.model(next)))
            .collect::<Result<_, _>>()?;
        let junctions = self.junctions(current, next);
        let guess_fns: Vec<_> = current
            .pieces
            .iter()
            .map(|p| sub_arc_guess(&p.solution, p.range, n, q, ArcMode::Forward, false, w))
            .collect();
        let guesses: Vec<Guess> = guess_fns.iter().map(|g| Guess::Function(g)).collect();
        let s = self.solver.solve(&arcs, &junctions, &guesses)?;
        self.counters.add(&s.counters);
        let mut out = current.clone();
        out.attempt = Some(Attempt {
            converged: s.converged(),
            iterations: s.counters.newton_iterations,
            residual_norm: s.residual_norm,
            termination: s.termination,
        });
        if s.converged() {
            out.residual = s.residual_norm;
            self.counters.continuation_steps += 1;
            for (p, sol) in out.pieces.iter_mut().zip(s.arcs) {
                p.solution = sol;
                p.range = (0.0, 1.0);
            }
        }
        Ok(out)
    }

    fn assess(&self, point: &Structure) -> Attempt {
        point.attempt.unwrap_or(Attempt {
            converged: true,
            iterations: 0,
            residual_norm: point.residual,
            termination: Termination::Converged,
        })
    }

    fn restructure(&mut self, lambda: f64, point: &mut Structure) -> bool {
        let pieces = std::mem::take(&mut point.pieces);
        let reversals = std::mem::take(&mut point.reversals);
        let split = self.split(pieces, reversals, lambda);
        (point.pieces, point.reversals) = (split.pieces, split.reversals);
        !point.pieces.iter().all(|p| p.range == (0.0, 1.0))
    }

    fn rescue(&mut self, lambda: f64, step: f64, point: &mut Structure) -> Option<f64> {
        if step >= self.options.rest_insertion_step || self.inserted_rest {
            return None;
        }
        let n = self.task.xf.len();
        let pieces = &mut point.pieces;
        let interior = (1..pieces.len().saturating_sub(1))
            .filter(|&i| pieces[i].mode != ArcMode::Stuck)
            .min_by(|&a, &b| {
                let da = pieces[a].solution.state(0.0)[n];
                let db = pieces[b].solution.state(0.0)[n];
                da.total_cmp(&db)
            })?;
        pieces[interior].mode = ArcMode::Stuck;
        pieces[interior].lambda_start = lambda;
        self.inserted_rest = true;
        Some(self.options.initial_step)
    }
}

/// The fully robust plan of `plant` for `task` (every sensitivity zero after the final stick,
/// no free direction) by the friction homotopy of the module docs, from
/// [`plan_robust_one_mode`] with `options` (whose free directions are ignored). On a stall,
/// [`HomotopyError::Stalled`] carries the last converged plan.
pub fn plan_robust_homotopy<P: FrictionPlant + Clone>(
    plant: &P,
    task: &FrictionTask,
    options: &PlanOptions,
    homotopy: &HomotopyOptions,
) -> Result<FrictionPlan<P>, HomotopyError<P>> {
    let options = PlanOptions {
        free_directions: Vec::new(),
        ..options.clone()
    };
    let start = plan_robust_one_mode(plant, task, &options)?;
    let (Some(after), [arc]) = (start.after_stick.as_ref(), start.arcs.as_slice()) else {
        return Err(FrictionPlanError::InvalidTask {
            what: "the friction homotopy starts from a one-arc robust plan",
        }
        .into());
    };
    let first = Structure {
        pieces: vec![Piece {
            mode: arc.mode,
            sign_start: arc.mode.sign(),
            lambda_start: 0.0,
            solution: arc.solution.clone(),
            range: (0.0, 1.0),
        }],
        reversals: Vec::new(),
        residual: start.residual_norm,
        attempt: None,
    };
    let state = FrictionHomotopy {
        plant,
        task,
        after,
        solver: MultiArc::new(options.multi_arc.clone()).map_err(FrictionPlanError::from)?,
        counters: start.counters,
        options: *homotopy,
        inserted_rest: false,
    };
    let rule = StepRule {
        initial: homotopy.initial_step,
        min: homotopy.min_step,
        max: 0.25,
        growth: 1.5,
        shrink: 0.5,
        easy_iterations: None,
        max_steps: homotopy.max_steps,
    };
    let mut driver = Driver::new(state, 0.0, first, rule, DriverSettings::default());
    let stopped = driver.advance_to(1.0);
    let (lambda, step) = (driver.value(), driver.step());
    let (state, last) = driver.into_parts();
    match stopped {
        Ok(()) => Ok(state.assemble(&last, 1.0)?),
        Err(_) => Err(HomotopyError::Stalled {
            lambda,
            step,
            last_good: Box::new(state.assemble(&last, lambda)?),
        }),
    }
}
