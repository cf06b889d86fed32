//! Problem files whose plant equations have an exact `friction` block
//! ([`desens::problem_file::FrictionProblem`]): `solve` plans with exact friction (sliding arcs
//! and rests, [`desens::friction::plan`]) and writes `friction_plan.json`; `simulate` evaluates
//! such a plan on the event-driven stick–slip plant. `sweep` rejects these files (status 2).

use crate::Failure;
use crate::args::{SimulateArgs, SolveArgs};
use crate::commands::simulate::{
    describe, perturbed, residual_window, simulation_csv, write_results,
};
use crate::commands::solve::{json_bytes, write_failed};
use crate::commands::{input_cap, prepare_out, problem_file};
use crate::output::{check_manifest, plan_csv};
use desens::friction::ExprFrictionPlant;
use desens::friction::FrictionPlant;
use desens::friction::plan::{ArcMode, FrictionPlan};
use desens::problem_file::{FrictionFileError, FrictionProblem, ProblemFile, SavedFrictionPlan};
use serde_json::{Value, json};
use std::path::PathBuf;
use std::time::Instant;

/// The file name of a saved plan with exact friction.
pub(crate) const PLAN_FILE: &str = "friction_plan.json";

fn failure(e: FrictionFileError) -> Failure {
    if e.is_input() {
        Failure::Input(e.to_string())
    } else {
        Failure::Solve(e.to_string())
    }
}

fn mode_name(mode: ArcMode) -> &'static str {
    match mode {
        ArcMode::Forward => "forward",
        ArcMode::Backward => "backward",
        ArcMode::Stuck => "rest",
    }
}

fn arcs_line(plan: &FrictionPlan<ExprFrictionPlant>) -> String {
    plan.structure()
        .iter()
        .map(|a| format!("{} [{:.4}, {:.4}]", mode_name(a.mode), a.t_start, a.t_end))
        .collect::<Vec<_>>()
        .join(", ")
}

fn report(
    problem: &FrictionProblem,
    plan: &FrictionPlan<ExprFrictionPlant>,
    seconds: f64,
) -> Value {
    let check = plan.check_modes(&problem.plant, 400);
    json!({
        "case": "equations",
        "friction": "exact",
        "desensitized": problem.task.desensitize,
        "converged": check.is_ok(),
        "cost": plan.cost,
        "residual_norm": plan.residual_norm,
        "tf": plan.tf,
        "motion_end": plan.motion_end(),
        "arcs": plan.structure().iter().map(|a| json!({
            "mode": mode_name(a.mode), "t_start": a.t_start, "t_end": a.t_end
        })).collect::<Vec<_>>(),
        "mode_check": { "consistent": check.is_ok(), "violation": check.err().map(|e| e.to_string()) },
        "u0": plan.control(0.0).as_slice(),
        "counters": plan.counters,
        "solve_seconds": seconds,
    })
}

fn trajectory_csv(problem: &FrictionProblem, plan: &FrictionPlan<ExprFrictionPlant>) -> String {
    let names = (problem.plant.state_names(), problem.plant.control_names());
    plan_csv(names, (0.0, plan.tf), plan.breakpoints(), |t| {
        plan.state(t)
            .iter()
            .chain(plan.control(t).iter())
            .copied()
            .collect()
    })
}

/// `solve` of a file with exact friction: `problem.json`, `friction_plan.json`, `report.json`
/// and `trajectory.csv`.
pub(crate) fn solve(
    args: &SolveArgs,
    spec: &ProblemFile,
    problem: &FrictionProblem,
) -> Result<(), Failure> {
    if args.guess.is_some() {
        return Err(Failure::Input(
            "--guess is not supported for a plant with exact friction".into(),
        ));
    }
    let completed = spec.completed()?;
    let target = prepare_out(args.out.as_deref())?;
    let start = Instant::now();
    let label = if problem.robust() {
        format!(
            "robust plan w.r.t. {}, exact friction",
            problem.task.desensitize.join(", ")
        )
    } else {
        "nominal plan, exact friction".to_string()
    };
    let plan = match problem.plan() {
        Ok(plan) => plan,
        Err(e) => {
            let f = failure(e);
            return Err(match (&f, &target) {
                (Failure::Solve(m), Some(t)) => {
                    let report = json!({"case": "equations", "friction": "exact",
                        "desensitized": problem.task.desensitize, "converged": false, "failure": m});
                    write_failed(
                        t,
                        "solve",
                        &[
                            ("problem.json", completed.to_json().into_bytes()),
                            ("report.json", json_bytes(&report)),
                        ],
                        m.clone(),
                    )
                }
                _ => f,
            });
        }
    };
    let seconds = start.elapsed().as_secs_f64();
    let check = plan.check_modes(&problem.plant, 400);
    println!(
        "{label}: {} — J = {:.10}, arcs {}, u*(0) = {:?}, residual {:.2e}, {:.3} s",
        if check.is_ok() {
            "converged"
        } else {
            "NOT consistent"
        },
        plan.cost,
        arcs_line(&plan),
        plan.control(0.0).as_slice(),
        plan.residual_norm,
        seconds
    );
    let saved = SavedFrictionPlan::new(&plan, &problem.task.desensitize);
    let files = [
        ("problem.json", completed.to_json().into_bytes()),
        (PLAN_FILE, json_bytes(&saved)),
        ("report.json", json_bytes(&report(problem, &plan, seconds))),
        (
            "trajectory.csv",
            trajectory_csv(problem, &plan).into_bytes(),
        ),
    ];
    match (check, &target) {
        (Ok(()), Some(t)) => {
            let mut out = t.staging()?;
            for (name, bytes) in &files {
                out.stage(name, bytes)?;
            }
            let dir = out.commit("solve", "converged")?;
            println!("results in {}", dir.display());
            Ok(())
        }
        (Ok(()), None) => Ok(()),
        (Err(v), Some(t)) => Err(write_failed(
            t,
            "solve",
            &files,
            format!("the plan is not consistent with the exact plant: {v}"),
        )),
        (Err(v), None) => Err(Failure::Solve(format!(
            "the plan is not consistent with the exact plant: {v}"
        ))),
    }
}

/// `simulate` of a plan with exact friction, when the problem (`--problem`, or the
/// `problem.json` beside the plan) has an exact friction block; `None` otherwise.
pub(crate) fn simulate(args: &SimulateArgs) -> Option<Result<(), Failure>> {
    let beside = args
        .plan
        .parent()
        .map_or_else(|| PathBuf::from("problem.json"), |d| d.join("problem.json"));
    let spec = problem_file(&args.problem, Some(&beside)).ok()?;
    spec.plant.exact_friction()?;
    Some(run_simulate(args, spec))
}

fn run_simulate(args: &SimulateArgs, spec: ProblemFile) -> Result<(), Failure> {
    let Some(problem) = spec.friction_problem()? else {
        return Err(Failure::Input("the problem has no exact friction".into()));
    };
    let status = check_manifest(&args.plan)?;
    let text = desens::problem_file::read_capped(&args.plan, input_cap(&args.problem))?;
    let saved: SavedFrictionPlan = serde_json::from_str(&text).map_err(|e| {
        Failure::Input(format!(
            "{}: not a plan with exact friction ({PLAN_FILE}): {e}",
            args.plan.display()
        ))
    })?;
    let converged = status.as_deref() != Some("failed");
    if !converged && !args.allow_unconverged {
        return Err(Failure::Input(format!(
            "{}: the plan did not converge; pass --allow-unconverged to simulate it anyway",
            args.plan.display()
        )));
    }
    let plan = problem.restore(&saved).map_err(failure)?;
    let perturbed = perturbed(&spec, &args.perturb);
    let parameters = perturbed.parameter_values()?;
    if perturbed.parameter_names() != spec.parameter_names() {
        return Err(Failure::Input(format!(
            "--perturb: unknown parameter; the parameters are {}",
            spec.parameter_names().join(", ")
        )));
    }
    let window = residual_window(&spec, args.window)?;
    let target = prepare_out(args.out.as_deref())?;
    let (residual, sim) = problem
        .evaluate(&plan, &parameters, &window)
        .map_err(failure)?;
    let (which, on) = describe(&saved.desensitized, &args.perturb);
    println!(
        "equations plan ({which}, exact friction) on the event-driven plant with {on}: residual vibration over {} s after tf: peak {:.6e}, RMS {:.6e}, {} events",
        window.duration, residual.peak, residual.rms, sim.events
    );
    if let Some(target) = &target {
        let traj = &sim.trajectory;
        let csv = simulation_csv(&problem.plant.state_names(), traj);
        let summary = json!({
            "case": "equations",
            "friction": "exact",
            "evaluated_on": "the event-driven stick–slip plant",
            "plan": args.plan.display().to_string(),
            "desensitized": saved.desensitized,
            "converged": converged,
            "parameter_names": spec.parameter_names(),
            "parameters": parameters,
            "window_s": window.duration,
            "peak": residual.peak,
            "rms": residual.rms,
            "events": sim.events,
            "state_at_tf": traj.state(plan.tf).as_slice(),
        });
        write_results(target, &csv, &summary, converged)?;
    }
    Ok(())
}
