//! The nominal and robust planners: one arc solved coarse to fine, then the structure it implies
//! re-solved by multi-arc shooting ([`super::structure`]).

use nalgebra::{DMatrix, DVector};

use crate::free_time::Duration;
use crate::friction::{FrictionModel, FrictionPlant, WithFriction};
use crate::integrate::IntegratorOptions;
use crate::problem::Problem;
use crate::robust::{BvpSolver, ShootingWithJacobianIntegrator, ramp_from_nominal_with};
use crate::shooting::{Guess, MultipleShooting, Nodes, ShootingOptions};
use crate::solution::{Solution, SolveCounters};

use super::arc::timed_arc_problem;
use super::conditions::{SampledArc, after_stick_conditions};
use super::structure::{conditions_for, refine_structure, velocity_zeros};
use super::{
    AfterStick, ArcMode, FrictionPlan, FrictionPlanError, FrictionTask, ModePlant, PlanOptions,
    PlannedArc,
};

fn validate<P: FrictionPlant>(plant: &P, task: &FrictionTask) -> Result<(), FrictionPlanError> {
    let n = plant.states();
    if task.x0.len() != n || task.xf.len() != n {
        return Err(FrictionPlanError::InvalidTask {
            what: "x0 and xf must have one entry per state",
        });
    }
    if !(task.tf.is_finite() && task.tf > 0.0) {
        return Err(FrictionPlanError::InvalidTask {
            what: "tf must be finite and positive",
        });
    }
    let w = plant.slip_velocity();
    if w >= n {
        return Err(FrictionPlanError::InvalidTask {
            what: "the slip-velocity index is out of range",
        });
    }
    if task.x0[w] != 0.0 || task.xf[w] != 0.0 {
        return Err(FrictionPlanError::InvalidTask {
            what: "the task must start and end at rest (slip velocity 0)",
        });
    }
    if task.x0.iter().chain(&task.xf).any(|v| !v.is_finite()) {
        return Err(FrictionPlanError::InvalidTask {
            what: "x0 and xf must be finite",
        });
    }
    Ok(())
}

/// The problem of one arc of `plant` in `mode`, from `x0` at `t_start` to `xf` (at the time
/// `end` when given), robust: desensitized w.r.t. the task's parameters with the after-stick
/// conditions `after`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn arc_problem<P: FrictionPlant + Clone>(
    plant: &P,
    mode: ArcMode,
    duration: Duration,
    t_start: f64,
    end: Option<f64>,
    x0: &[f64],
    xf: &[f64],
    desensitize: &[&str],
    after: Option<&AfterStick>,
) -> Result<Problem<ModePlant<P>>, FrictionPlanError> {
    arc_problem_with(
        plant,
        mode.model(),
        duration,
        t_start,
        end,
        x0,
        xf,
        desensitize,
        after,
    )
}

/// The problem of one arc of `plant` with any friction model (a scaled sliding sign, for the
/// homotopy between the modes of [`super::structure::refine_structure`]; the stuck mode; a
/// smoothed model), from `x0` at `t_start` to `xf` (at the time `end` when given), desensitized
/// w.r.t. `desensitize` with the after-stick conditions `after` when given (otherwise `S_x = 0`
/// at the end).
#[allow(clippy::too_many_arguments)]
pub fn arc_problem_with<P: FrictionPlant + Clone>(
    plant: &P,
    model: FrictionModel,
    duration: Duration,
    t_start: f64,
    end: Option<f64>,
    x0: &[f64],
    xf: &[f64],
    desensitize: &[&str],
    after: Option<&AfterStick>,
) -> Result<Problem<ModePlant<P>>, FrictionPlanError> {
    let wrapped = WithFriction::new(plant.clone(), model)?;
    let mut problem = timed_arc_problem(wrapped, t_start, duration, end, x0, xf, desensitize)?;
    if let Some(after) = after {
        let n = x0.len();
        let a = after.matrix();
        let q = desensitize.len();
        let (r, m) = (a.nrows(), n * q);
        let mut components = Vec::with_capacity(m);
        let mut matrix = DMatrix::zeros(r * q, m);
        for j in 0..q {
            for i in 0..n {
                components.push(j * (n + 2) + i);
            }
            matrix.view_mut((j * r, j * n), (r, n)).copy_from(&a);
        }
        problem.set_sensitivity_linear(&components, matrix)?;
    }
    Ok(problem)
}

fn straight_line(x0: &[f64], xf: &[f64], duration: f64, d: usize) -> impl Fn(f64) -> DVector<f64> {
    let (x0, xf) = (x0.to_vec(), xf.to_vec());
    move |s: f64| {
        let mut y = DVector::zeros(d);
        for i in 0..x0.len() {
            y[i] = x0[i] + s * (xf[i] - x0[i]);
        }
        y[x0.len()] = duration;
        y[x0.len() + 1] = s * duration;
        y
    }
}

fn loosened(base: &IntegratorOptions, tol: f64) -> IntegratorOptions {
    let mut integrator = base.clone();
    integrator.rtol = integrator.rtol.max(tol);
    integrator.atol = integrator.atol.max(tol);
    integrator
}

/// A one-arc plan.
fn one_arc<P: FrictionPlant + Clone>(
    mode: ArcMode,
    problem: Problem<ModePlant<P>>,
    solution: Solution,
    task: &FrictionTask,
    counters: SolveCounters,
    after_stick: Option<AfterStick>,
) -> FrictionPlan<P> {
    let duration = solution.state(0.0)[task.xf.len()];
    FrictionPlan {
        cost: solution.cost,
        residual_norm: solution.residual_norm,
        counters,
        arcs: vec![PlannedArc {
            mode,
            t_start: 0.0,
            duration,
            problem,
            solution,
        }],
        tf: task.tf,
        xf: task.xf.clone(),
        after_stick,
    }
}

/// The arc in `mode` of fixed duration `tf` (the whole horizon), from a straight-line guess, by
/// Newton (Jacobians at the fine tolerance of the recipe).
fn moving_arc<P: FrictionPlant + Clone>(
    plant: &P,
    mode: ArcMode,
    task: &FrictionTask,
    options: &PlanOptions,
    counters: &mut SolveCounters,
) -> Result<SolvedArc<P>, FrictionPlanError> {
    let solver = MultipleShooting::new(options.shooting.clone())?;
    let problem = arc_problem(
        plant,
        mode,
        Duration::Fixed(task.tf),
        0.0,
        None,
        &task.x0,
        &task.xf,
        &[],
        None,
    )?;
    let guess = straight_line(&task.x0, &task.xf, task.tf, problem.dimension());
    let jac = options.coarse.map_or(1e-6_f64, |c| c.fine_jacobian);
    let jacobian = loosened(&options.shooting.integrator, jac);
    let s = solver.solve_with_jacobian_integrator(&problem, &Guess::Function(&guess), &jacobian)?;
    counters.add(&s.counters);
    if !s.converged() {
        return Err(FrictionPlanError::NotConverged {
            stage: "nominal arc over the whole horizon",
            residual: s.residual_norm,
        });
    }
    Ok((problem, s))
}

/// An arc problem with its solution.
type SolvedArc<P> = (Problem<ModePlant<P>>, Solution);

/// The free-duration nominal arc in `mode`, coarse to fine; `None` when its optimal duration
/// exceeds the horizon or a solve fails.
fn free_arc<P: FrictionPlant + Clone>(
    plant: &P,
    mode: ArcMode,
    task: &FrictionTask,
    options: &PlanOptions,
    counters: &mut SolveCounters,
) -> Result<Option<SolvedArc<P>>, FrictionPlanError> {
    let solver = MultipleShooting::new(options.shooting.clone())?;
    let problem = arc_problem(
        plant,
        mode,
        Duration::Free,
        0.0,
        None,
        &task.x0,
        &task.xf,
        &[],
        None,
    )?;
    let t_guess = 0.5 * task.tf;
    let fixed = arc_problem(
        plant,
        mode,
        Duration::Fixed(t_guess),
        0.0,
        None,
        &task.x0,
        &task.xf,
        &[],
        None,
    )?;
    let guess = straight_line(&task.x0, &task.xf, t_guess, fixed.dimension());
    let recipe = options.coarse.unwrap_or_default();
    let (coarse, coarse_jacobian) = if options.coarse.is_some() {
        let mut coarse = options.shooting.clone();
        coarse.nodes = Nodes::Uniform(recipe.intervals);
        coarse.integrator = loosened(&coarse.integrator, recipe.integration);
        coarse.nonlinear.tolerance = coarse.nonlinear.tolerance.max(recipe.newton);
        (
            coarse,
            loosened(&options.shooting.integrator, recipe.jacobian),
        )
    } else {
        (
            options.shooting.clone(),
            options.shooting.integrator.clone(),
        )
    };
    let mut one_step = coarse.clone();
    one_step.nonlinear.max_iterations = one_step.nonlinear.max_iterations.min(1);
    let Ok(a) = MultipleShooting::new(one_step)?.solve_with_jacobian_integrator(
        &fixed,
        &Guess::Function(&guess),
        &coarse_jacobian,
    ) else {
        return Ok(None);
    };
    counters.add(&a.counters);
    let Ok(b) = MultipleShooting::new(coarse)?.solve_with_jacobian_integrator(
        &problem,
        &Guess::Solution(&a),
        &coarse_jacobian,
    ) else {
        return Ok(None);
    };
    counters.add(&b.counters);
    if !b.converged() || !(b.state(0.0)[task.xf.len()] > 0.0) {
        return Ok(None);
    }
    let fine_jacobian = loosened(&options.shooting.integrator, recipe.fine_jacobian);
    let Ok(s) =
        solver.solve_with_jacobian_integrator(&problem, &Guess::Solution(&b), &fine_jacobian)
    else {
        return Ok(None);
    };
    counters.add(&s.counters);
    let duration = s.state(0.0)[task.xf.len()];
    if !(s.converged() && duration > 0.0 && duration <= task.tf) {
        return Ok(None);
    }
    Ok(Some((problem, s)))
}

/// The exact-friction nominal plan of `plant` for `task`.
///
/// Solves the arc that slides in the first direction ([`PlanOptions::first_direction`], forward
/// by default) with free duration, coarse to fine (the optimum rests after it when its duration
/// is below `tf`); when that duration exceeds the horizon, the arc of duration `tf`. When the
/// slip velocity of that arc changes sign, or its start does not break away, the structure it
/// implies is re-solved by multi-arc shooting ([`super::structure`]). The plan is checked
/// against the exact plant's mode rules ([`FrictionPlan::check_modes`]).
pub fn plan_nominal<P: FrictionPlant + Clone>(
    plant: &P,
    task: &FrictionTask,
    options: &PlanOptions,
) -> Result<FrictionPlan<P>, FrictionPlanError> {
    let mode = first_slide(plant, task, options)?;
    let mut counters = SolveCounters::default();
    let (problem, solution) = match free_arc(plant, mode, task, options, &mut counters)? {
        Some(found) => found,
        None => moving_arc(plant, mode, task, options, &mut counters)?,
    };
    let plan = one_arc(mode, problem, solution, task, counters, None);
    finish(plant, task, options, plan)
}

/// The nominal plan of `plant` for `task` that slides in the first direction
/// ([`PlanOptions::first_direction`], forward by default) over the whole horizon: the arc of
/// duration `tf` from a straight-line guess, by Newton with Jacobians integrated at the fine
/// tolerance of the recipe. When the free optimum rests before `tf` this is only a local
/// extremal (kept for comparison); it is not checked against the mode rules.
pub fn plan_over_horizon<P: FrictionPlant + Clone>(
    plant: &P,
    task: &FrictionTask,
    options: &PlanOptions,
) -> Result<FrictionPlan<P>, FrictionPlanError> {
    let mode = first_slide(plant, task, options)?;
    let mut counters = SolveCounters::default();
    let (problem, solution) = moving_arc(plant, mode, task, options, &mut counters)?;
    Ok(one_arc(mode, problem, solution, task, counters, None))
}

/// Checks `task` for `plant` and returns the mode of the first arc
/// ([`PlanOptions::first_direction`], forward by default), which must slide.
fn first_slide<P: FrictionPlant>(
    plant: &P,
    task: &FrictionTask,
    options: &PlanOptions,
) -> Result<ArcMode, FrictionPlanError> {
    validate(plant, task)?;
    let mode = options.first_direction.unwrap_or(ArcMode::Forward);
    if mode == ArcMode::Stuck {
        return Err(FrictionPlanError::InvalidTask {
            what: "the first arc must slide",
        });
    }
    Ok(mode)
}

/// Re-solves the structure when the one-arc plan is not a plan for the exact plant, then checks.
fn finish<P: FrictionPlant + Clone>(
    plant: &P,
    task: &FrictionTask,
    options: &PlanOptions,
    plan: FrictionPlan<P>,
) -> Result<FrictionPlan<P>, FrictionPlanError> {
    let w = plant.slip_velocity();
    let needs_split = plan
        .arcs
        .iter()
        .any(|a| a.mode != ArcMode::Stuck && !velocity_zeros(&a.solution, w).is_empty());
    let plan = if needs_split {
        refine_structure(plant, task, options, plan)?
    } else {
        plan
    };
    plan.check_modes(plant, 400)?;
    Ok(plan)
}

/// The exact-friction robust plan of `plant` for `task`: insensitive to the task's parameters
/// ([`FrictionTask::desensitize`]) after the final stick.
///
/// From the nominal plan ([`plan_nominal`]), the after-stick conditions are generated
/// ([`super::conditions`], with [`PlanOptions::free_directions`] left free) and ramped in by the
/// σ-ramp of [`crate::robust`], coarse to fine; the arc keeps the nominal plan's duration rule
/// (free, or the horizon when the free optimum does not fit). A robust arc whose slip velocity
/// changes sign is re-solved as a multi-arc plan with `S_w = 0` at every reversal.
pub fn plan_robust<P: FrictionPlant + Clone>(
    plant: &P,
    task: &FrictionTask,
    options: &PlanOptions,
) -> Result<FrictionPlan<P>, FrictionPlanError> {
    let plan = plan_robust_one_mode(plant, task, options)?;
    if plan.arcs.len() > 1 {
        return Ok(plan);
    }
    finish(plant, task, options, plan)
}

/// The first stage of [`plan_robust`]: the robust plan on the nominal plan's structure. When
/// the nominal plan has one arc, this is the robust arc in that arc's mode over its duration
/// rule, which is not checked against the mode rules of the exact plant: its slip velocity may
/// change sign (the cart's does, four times). It is the natural guess of the direct method on
/// the event-driven plant ([`crate::friction::direct`]), which finds the real structure. When
/// the nominal plan has several arcs, it is their robust multi-arc plan, checked against the
/// mode rules, as [`plan_robust`] returns it.
pub fn plan_robust_one_mode<P: FrictionPlant + Clone>(
    plant: &P,
    task: &FrictionTask,
    options: &PlanOptions,
) -> Result<FrictionPlan<P>, FrictionPlanError> {
    if task.desensitize.is_empty() {
        return Err(FrictionPlanError::InvalidTask {
            what: "a robust plan needs at least one parameter to desensitize",
        });
    }
    let nominal = plan_nominal(plant, task, options)?;
    let mut counters = nominal.counters;
    let Some(last) = nominal.arcs.last() else {
        return Err(FrictionPlanError::InvalidTask {
            what: "the nominal plan has no arc",
        });
    };
    let u_end = last.solution.control(&last.problem, 1.0).map_err(|e| {
        FrictionPlanError::Shooting(crate::shooting::ShootingError::Pmp {
            interval: 0,
            source: e,
        })
    })?;
    let after = after_stick_conditions(
        plant,
        &task.xf,
        u_end.as_slice(),
        last.mode.sign(),
        &options.free_directions,
    )?;
    // Only the conditions that act on the sensitivities this structure can reach.
    let n = plant.states();
    let arcs: Vec<SampledArc> = nominal
        .arcs
        .iter()
        .map(|a| SampledArc {
            mode: a.mode,
            samples: (0..=40)
                .map(|i| {
                    let y = a.solution.state(i as f64 / 40.0);
                    (
                        y.rows(0, n).iter().copied().collect(),
                        u_end.as_slice().to_vec(),
                    )
                })
                .collect(),
        })
        .collect();
    let after = conditions_for(plant, task, &after, &arcs)?;
    if nominal.arcs.len() > 1 {
        let plan = refine_structure(
            plant,
            task,
            options,
            FrictionPlan {
                after_stick: Some(after),
                ..nominal
            },
        )?;
        plan.check_modes(plant, 400)?;
        return Ok(plan);
    }
    let free = nominal.motion_end() < task.tf;
    let names: Vec<&str> = task.desensitize.iter().map(String::as_str).collect();
    let mode = nominal.arcs[0].mode;
    let duration = if free {
        Duration::Free
    } else {
        Duration::Fixed(task.tf)
    };
    let robust = arc_problem(
        plant,
        mode,
        duration,
        0.0,
        None,
        &task.x0,
        &task.xf,
        &names,
        Some(&after),
    )?;
    let mut s = nominal.arcs[0].solution.clone();
    s.counters = SolveCounters::default();
    let solution = robust_ramp(&robust, s, options, &mut counters)?;
    let mut plan = one_arc(mode, robust, solution, task, counters, Some(after.clone()));
    if plan.motion_end() > task.tf {
        // The robust optimum does not fit: the arc over the whole horizon.
        let (fixed_nominal, s) = moving_arc(plant, mode, task, options, &mut counters)?;
        drop(fixed_nominal);
        let robust = arc_problem(
            plant,
            mode,
            Duration::Fixed(task.tf),
            0.0,
            None,
            &task.x0,
            &task.xf,
            &names,
            Some(&after),
        )?;
        let solution = robust_ramp(&robust, s, options, &mut counters)?;
        plan = one_arc(mode, robust, solution, task, counters, Some(after));
    }
    Ok(plan)
}

/// The σ-ramp of `robust` from the nominal solution `s` on the nodes of
/// [`PlanOptions::shooting`], coarse to fine (see the module docs of [`super`]).
fn robust_ramp<P: FrictionPlant + Clone>(
    robust: &Problem<ModePlant<P>>,
    s: Solution,
    options: &PlanOptions,
    counters: &mut SolveCounters,
) -> Result<Solution, FrictionPlanError> {
    let solver = MultipleShooting::new(options.shooting.clone())?;
    let recipe = options.coarse.unwrap_or_default();
    let fine_steps = ShootingWithJacobianIntegrator {
        shooting: solver,
        jacobian: loosened(&options.shooting.integrator, recipe.fine_jacobian),
    };
    let mut target = robust.clone();
    let ns = target.system().augmented_states() - target.system().states();
    target.set_sensitivity_target(&vec![0.0; ns])?;
    if options.coarse.is_some() {
        let mut coarse: ShootingOptions = options.shooting.clone();
        coarse.nodes = Nodes::Uniform(recipe.intervals);
        coarse.integrator = loosened(&coarse.integrator, recipe.integration);
        coarse.nonlinear.tolerance = coarse.nonlinear.tolerance.max(recipe.newton);
        let coarse = MultipleShooting::new(coarse)?;
        let coarse_steps = ShootingWithJacobianIntegrator {
            shooting: coarse.clone(),
            jacobian: loosened(&options.shooting.integrator, recipe.ramp_jacobian),
        };
        if let Ok(c) =
            ramp_from_nominal_with(robust, s.clone(), &coarse, &coarse_steps, &options.robust)
        {
            counters.add(&c.counters);
            if let Ok(f) = fine_steps.solve_bvp(&target, &Guess::Solution(&c.robust)) {
                counters.add(&f.counters);
                if f.converged() {
                    return Ok(f);
                }
            }
        }
    }
    let plan = ramp_from_nominal_with(
        robust,
        s,
        &fine_steps.shooting,
        &fine_steps,
        &options.robust,
    )
    .map_err(|e| FrictionPlanError::Robust(Box::new(e)))?;
    counters.add(&plan.counters);
    Ok(plan.robust)
}
