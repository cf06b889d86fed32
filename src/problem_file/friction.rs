//! Problem files of plants with exact friction: plant equations with a `friction` block
//! ([`super::ExactFrictionSpec`]).
//!
//! Such a plant is not one [`crate::problem::Problem`]: its plan is a sequence of sliding and
//! stuck arcs, found and solved by the exact-friction planners ([`crate::friction::plan`]), and
//! evaluated on the event-driven stick–slip plant ([`crate::friction::apply_plan`]).
//! [`ProblemFile::friction_problem`] turns the file into a [`FrictionProblem`]: the compiled
//! [`ExprFrictionPlant`], the rest-to-rest [`FrictionTask`] and the planner's [`PlanOptions`].
//!
//! What the file must say: `t0 = 0`; `initial` and `terminal` with every component fixed and the
//! slip velocity 0 (a plan with friction is rest to rest); the shooting solver. The solver
//! block's `shooting` settings, when they differ from the defaults, replace the planner's
//! single-arc settings (default 8 uniform intervals; the integrator and Newton settings also go
//! to the multi-arc solves), and `continuation` is the σ-ramp of robust plans.
//!
//! A plan is saved as a [`SavedFrictionPlan`] (`friction_plan.json`): every arc's mode, start,
//! duration and solution on scaled time, from which [`FrictionProblem::restore`] rebuilds the
//! plan exactly (the control is evaluated from the saved costates as when it was solved).

use serde::{Deserialize, Serialize};

use super::{ProblemFile, ShootingSpec, SolverMethod};
use crate::analysis::{AnalysisError, ResidualVibration, ResidualWindow, residual_vibration};
use crate::error::{Error, NonlinearError, ShootingError};
use crate::expr::ExprError;
use crate::free_time::Duration;
use crate::friction::ExprFrictionPlant;
use crate::friction::plan::{
    AfterStick, ArcMode, FrictionPlan, FrictionPlanError, FrictionTask, PlanOptions, PlannedArc,
    plan_nominal, plan_robust, timed_arc_problem,
};
use crate::friction::{self, FrictionPlant, Mode, WithFriction};
use crate::hybrid::{HybridError, HybridOptions, HybridSimulation};
use crate::problem::Boundary;
use crate::robust::RobustOptions;
use crate::shooting::{MultipleShooting, ShootingOptions};
use crate::solution::{Solution, SolveCounters};

/// A problem file with exact friction, ready to plan.
#[derive(Clone, Debug)]
pub struct FrictionProblem {
    /// The compiled plant.
    pub plant: ExprFrictionPlant,
    /// Rest to rest from `initial` to `terminal` in `tf`, desensitized w.r.t. `desensitize`.
    pub task: FrictionTask,
    /// The planner's options.
    pub options: PlanOptions,
}

/// Errors of planning, restoring and evaluating a plan with exact friction.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum FrictionFileError {
    /// An invalid file or option.
    #[error(transparent)]
    Input(#[from] Error),
    /// The planner failed.
    #[error("exact-friction planner: {0}")]
    Plan(#[from] FrictionPlanError),
    /// The event-driven simulation failed.
    #[error("event-driven simulation: {0}")]
    Simulation(#[from] HybridError),
    /// Measuring the residual vibration failed.
    #[error(transparent)]
    Analysis(#[from] AnalysisError),
    /// A saved plan that does not fit the problem.
    #[error("saved friction plan: {0}")]
    Saved(String),
}

impl FrictionFileError {
    /// True when the error is the caller's (a bad file, option or saved plan).
    pub fn is_input(&self) -> bool {
        match self {
            FrictionFileError::Input(e) => e.is_input(),
            FrictionFileError::Plan(FrictionPlanError::Problem(_))
            | FrictionFileError::Plan(FrictionPlanError::InvalidTask { .. })
            | FrictionFileError::Saved(_) => true,
            FrictionFileError::Plan(FrictionPlanError::Shooting(s)) => matches!(
                s,
                ShootingError::InvalidOption { .. }
                    | ShootingError::GuessDimension { .. }
                    | ShootingError::GuessNonFinite { .. }
                    | ShootingError::Nonlinear(NonlinearError::InvalidOption { .. })
            ),
            _ => false,
        }
    }
}

fn bad(field: &str, reason: String) -> Error {
    Error::Equations(ExprError::Friction {
        field: field.to_string(),
        reason,
    })
}

impl ProblemFile {
    /// The plant with exact friction of a file whose plant equations have a `friction` block
    /// (`None` without one), compiled and checked ([`ExprFrictionPlant::new`]).
    pub fn friction_plant(&self) -> Result<Option<ExprFrictionPlant>, ExprError> {
        let Some(block) = self.plant.exact_friction() else {
            return Ok(None);
        };
        if self.plant.case.is_some() {
            self.plant.check_case_fields()?;
        }
        let plant = ExprFrictionPlant::new(&self.plant.equations()?, &block.into(), "plant")?;
        self.response_output()?;
        let declared = plant.parameter_names();
        for (i, name) in self.desensitize.iter().enumerate() {
            if !declared.contains(name) {
                return Err(ExprError::UndeclaredParameter {
                    field: format!("desensitize[{i}]"),
                    name: name.clone(),
                    declared,
                });
            }
        }
        Ok(Some(plant))
    }

    /// The plan problem of a file with exact friction (`None` without a `friction` block in
    /// the plant equations), checked as the module docs say.
    pub fn friction_problem(&self) -> Result<Option<FrictionProblem>, Error> {
        let Some(plant) = self.friction_plant()? else {
            return Ok(None);
        };
        if self.t0 != 0.0 {
            return Err(bad(
                "t0",
                format!(
                    "a plan with exact friction starts at t0 = 0, found {}",
                    self.t0
                ),
            ));
        }
        if !(self.tf.is_finite() && self.tf > 0.0) {
            return Err(bad(
                "tf",
                format!("must be finite and positive, found {}", self.tf),
            ));
        }
        if self.solver.method == SolverMethod::Collocation {
            return Err(bad(
                "solver.method",
                "a plan with exact friction is solved by multiple shooting, arc by arc".into(),
            ));
        }
        let n = plant.states();
        let w = plant.slip_velocity();
        let fixed = |name: &str, given: Option<&Vec<super::BoundarySpec>>| {
            let Some(given) = given else {
                return Err(Error::Equations(ExprError::MissingField {
                    field: if name == "initial" {
                        "initial"
                    } else {
                        "terminal"
                    },
                }));
            };
            if given.len() != n {
                return Err(bad(
                    name,
                    format!("expected {n} values (one per state), found {}", given.len()),
                ));
            }
            let mut out = Vec::with_capacity(n);
            for (i, b) in given.iter().enumerate() {
                match b.0 {
                    Boundary::Fixed(v) if v.is_finite() => out.push(v),
                    Boundary::Fixed(v) => {
                        return Err(bad(&format!("{name}[{i}]"), format!("{v} is not finite")));
                    }
                    Boundary::Free => {
                        return Err(bad(
                            &format!("{name}[{i}]"),
                            "a plan with exact friction is rest to rest: every component is fixed"
                                .into(),
                        ));
                    }
                }
            }
            if out[w] != 0.0 {
                return Err(bad(
                    &format!("{name}[{w}]"),
                    format!(
                        "the slip velocity must be 0 (a plan with exact friction is rest to rest), found {}",
                        out[w]
                    ),
                ));
            }
            Ok(out)
        };
        let x0 = fixed("initial", self.initial.as_ref())?;
        let xf = fixed("terminal", self.terminal.as_ref())?;
        let mut options = PlanOptions::default();
        if self.solver.shooting != ShootingSpec::default() {
            let given: ShootingOptions = (&self.solver.shooting).into();
            MultipleShooting::new(given.clone())?;
            options.multi_arc.integrator = given.integrator.clone();
            options.multi_arc.nonlinear = given.nonlinear.clone();
            options.shooting = given;
        }
        options.robust = RobustOptions {
            continuation: (&self.solver.continuation).into(),
        };
        options
            .robust
            .continuation
            .validate()
            .map_err(|e| Error::Continuation(Box::new(e)))?;
        Ok(Some(FrictionProblem {
            plant,
            task: FrictionTask {
                x0,
                xf,
                tf: self.tf,
                desensitize: self.desensitize.clone(),
            },
            options,
        }))
    }
}

impl FrictionProblem {
    /// Whether the plan is desensitized (`desensitize` is not empty).
    pub fn robust(&self) -> bool {
        !self.task.desensitize.is_empty()
    }

    /// The exact-friction plan: [`plan_robust`] when something is desensitized, else
    /// [`plan_nominal`].
    pub fn plan(&self) -> Result<FrictionPlan<ExprFrictionPlant>, FrictionFileError> {
        Ok(if self.robust() {
            plan_robust(&self.plant, &self.task, &self.options)?
        } else {
            plan_nominal(&self.plant, &self.task, &self.options)?
        })
    }

    /// Applies `plan` on `[0, tf]` and `u = 0` for `window.duration` after it to the
    /// event-driven plant with `parameters`, and measures the residual vibration of
    /// `window.output` after `tf`.
    pub fn evaluate(
        &self,
        plan: &FrictionPlan<ExprFrictionPlant>,
        parameters: &[f64],
        window: &ResidualWindow,
    ) -> Result<(ResidualVibration, HybridSimulation<Mode>), FrictionFileError> {
        let options = HybridOptions {
            breakpoints: plan.breakpoints(),
            ..HybridOptions::default()
        };
        let sim = friction::apply_plan(
            &self.plant,
            parameters,
            &self.task.x0,
            0.0,
            plan.tf,
            plan.tf + window.duration,
            |t, u| {
                let v = plan.control(t);
                if v.len() == u.len() {
                    u.copy_from_slice(v.as_slice());
                } else {
                    u.fill(f64::NAN);
                }
            },
            &options,
        )?;
        let residual = residual_vibration(&sim.trajectory, plan.tf, parameters, window)?;
        Ok((residual, sim))
    }

    /// Rebuilds a plan saved with [`SavedFrictionPlan::new`]: each arc's problem from its
    /// mode and duration (desensitized as saved when the solution carries the sensitivities),
    /// each solution checked ([`super::check_solution`]) and matched to its problem.
    pub fn restore(
        &self,
        saved: &SavedFrictionPlan,
    ) -> Result<FrictionPlan<ExprFrictionPlant>, FrictionFileError> {
        let n = self.plant.states();
        if saved.xf.len() != n {
            return Err(FrictionFileError::Saved(format!(
                "its final state has {} entries, the plant {n} states",
                saved.xf.len()
            )));
        }
        if !(saved.tf.is_finite() && saved.tf > 0.0) || saved.arcs.is_empty() {
            return Err(FrictionFileError::Saved(
                "it needs a positive tf and at least one arc".into(),
            ));
        }
        let names: Vec<&str> = saved.desensitized.iter().map(String::as_str).collect();
        let mut arcs = Vec::with_capacity(saved.arcs.len());
        for (i, arc) in saved.arcs.iter().enumerate() {
            super::check_solution(&arc.solution).map_err(|(knot, defect)| {
                FrictionFileError::Saved(format!("arc {i}: knot {knot}: {defect}"))
            })?;
            if !(arc.duration.is_finite() && arc.duration > 0.0 && arc.t_start.is_finite()) {
                return Err(FrictionFileError::Saved(format!(
                    "arc {i}: the duration must be positive and the start finite"
                )));
            }
            let d = arc.solution.knots[0].y.len();
            let mut problem = None;
            for desensitize in [&names[..], &[]] {
                let wrapped =
                    WithFriction::new(self.plant.clone(), arc.mode.model()).map_err(Error::from)?;
                let p = timed_arc_problem(
                    wrapped,
                    arc.t_start,
                    Duration::Fixed(arc.duration),
                    None,
                    &self.task.x0,
                    &self.task.xf,
                    desensitize,
                )
                .map_err(Error::from)?;
                if p.dimension() == d {
                    problem = Some(p);
                    break;
                }
            }
            let Some(problem) = problem else {
                return Err(FrictionFileError::Saved(format!(
                    "arc {i}: its solution has dimension {d}, which fits neither the nominal nor the desensitized arc problem"
                )));
            };
            arcs.push(PlannedArc {
                mode: arc.mode,
                t_start: arc.t_start,
                duration: arc.duration,
                problem,
                solution: arc.solution.clone(),
            });
        }
        Ok(FrictionPlan {
            arcs,
            tf: saved.tf,
            xf: saved.xf.clone(),
            cost: saved.cost,
            residual_norm: saved.residual_norm,
            counters: SolveCounters::default(),
            after_stick: saved.after_stick.clone(),
        })
    }
}

/// One arc of a [`SavedFrictionPlan`].
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SavedArc {
    /// Its friction mode.
    pub mode: ArcMode,
    /// Start time \[s\].
    pub t_start: f64,
    /// Duration \[s\].
    pub duration: f64,
    /// The arc's solution on scaled time `s ∈ [0, 1]` (its state carries the duration).
    pub solution: Solution,
}

/// A plan with exact friction as a file (`friction_plan.json`).
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SavedFrictionPlan {
    /// End of the horizon \[s\].
    pub tf: f64,
    /// The final rest state.
    pub xf: Vec<f64>,
    /// `J`.
    pub cost: f64,
    /// Largest residual of the final solve.
    pub residual_norm: f64,
    /// The desensitized parameters (empty for a nominal plan).
    pub desensitized: Vec<String>,
    /// The robust after-stick conditions.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub after_stick: Option<AfterStick>,
    /// The arcs in time order (the final rest is implicit).
    pub arcs: Vec<SavedArc>,
}

impl SavedFrictionPlan {
    /// The file form of `plan`, desensitized w.r.t. `desensitized`.
    pub fn new<P: FrictionPlant + Clone>(plan: &FrictionPlan<P>, desensitized: &[String]) -> Self {
        Self {
            tf: plan.tf,
            xf: plan.xf.clone(),
            cost: plan.cost,
            residual_norm: plan.residual_norm,
            desensitized: desensitized.to_vec(),
            after_stick: plan.after_stick.clone(),
            arcs: plan
                .arcs
                .iter()
                .map(|a| SavedArc {
                    mode: a.mode,
                    t_start: a.t_start,
                    duration: a.duration,
                    solution: a.solution.clone(),
                })
                .collect(),
        }
    }
}
