//! `desens simulate`: a saved plan fed forward to a perturbed plant.

use crate::Failure;
use crate::args::SimulateArgs;
use crate::commands::solve::json_bytes;
use crate::commands::sweep::{residual_of, response_output, window_length};
use crate::commands::{check_out, load_plan, on_case, prepare_out, problem_file};
use crate::output::Target;
use desens::analysis::ResidualWindow;
use desens::plant::Plant;
use desens::problem_file::ProblemFile;
use desens::simulate::Trajectory;
use serde_json::{Value, json};
use std::fmt::Write as _;
use std::path::PathBuf;

pub(crate) fn simulate_command(args: &SimulateArgs) -> Result<(), Failure> {
    check_out(args.out.as_deref())?;
    if let Some(result) = crate::friction_file::simulate(args) {
        return result;
    }
    let (plan, status) = load_plan(&args.plan, &args.problem)?;
    let converged = plan.converged() && status.as_deref() != Some("failed");
    if !converged && !args.allow_unconverged {
        return Err(Failure::Input(format!(
            "{}: the plan did not converge ({}, residual {:.3e}); pass --allow-unconverged to simulate it anyway",
            args.plan.display(),
            plan.termination,
            plan.residual_norm
        )));
    }
    let beside = args
        .plan
        .parent()
        .map_or_else(|| PathBuf::from("problem.json"), |d| d.join("problem.json"));
    let mut spec = problem_file(&args.problem, Some(&beside))?;
    // The plan fixes the horizon and the augmentation.
    spec.t0 = plan.t0;
    spec.tf = plan.tf;
    spec.desensitize = plan.desensitized.clone();
    let case = spec.plant.label();
    let problem = spec.problem()?;
    let parameters = perturbed(&spec, &args.perturb).parameter_values()?;
    let window = residual_window(&spec, args.window)?;
    let target = prepare_out(args.out.as_deref())?;
    let (residual, trajectory, names) = on_case!(&problem, p => {
        if plan.states != p.plant().states() || plan.controls != p.plant().controls() {
            return Err(Failure::Input(format!(
                "{}: the plan has {} states and {} controls, the {case} plant {} and {}",
                args.plan.display(),
                plan.states,
                plan.controls,
                p.plant().states(),
                p.plant().controls()
            )));
        }
        let (r, t) = residual_of(p, &plan, &parameters, &window)?;
        (r, t, p.plant().state_names())
    });
    if !converged {
        eprintln!("desens: warning: simulating a plan that did not converge (--allow-unconverged)");
    }
    let (which, on) = describe(&plan.desensitized, &args.perturb);
    println!(
        "{case} plan ({which}) on the plant with {on}: residual vibration over {} s after tf: peak {:.6e}, RMS {:.6e}",
        window.duration, residual.peak, residual.rms
    );
    if let Some(target) = &target {
        let csv = simulation_csv(&names, &trajectory);
        let tf = plan.tf;
        let summary = json!({
            "case": case,
            "plan": args.plan.display().to_string(),
            "desensitized": plan.desensitized,
            "converged": converged,
            "parameter_names": spec.parameter_names(),
            "parameters": parameters,
            "window_s": window.duration,
            "peak": residual.peak,
            "rms": residual.rms,
            "state_at_tf": trajectory.state(tf).as_slice(),
        });
        write_results(target, &csv, &summary, converged)?;
    }
    Ok(())
}

/// `spec` with the `--perturb` values in place of its parameters.
pub(crate) fn perturbed(spec: &ProblemFile, perturb: &[(String, f64)]) -> ProblemFile {
    let mut perturbed = spec.clone();
    for (name, value) in perturb {
        perturbed.plant.parameters.insert(name.clone(), *value);
    }
    perturbed
}

/// The window after `tf` in which the residual vibration of `spec` is measured (`--window`,
/// or the problem's own).
pub(crate) fn residual_window(
    spec: &ProblemFile,
    window: Option<f64>,
) -> Result<ResidualWindow, Failure> {
    Ok(ResidualWindow {
        output: response_output(spec)?,
        duration: window_length(spec, window)?,
    })
}

/// What the summary line of a simulation says about the plan (`"nominal"` or `"desensitized
/// w.r.t. …"`) and about the plant (`"nominal parameters"` or the perturbations).
pub(crate) fn describe(desensitized: &[String], perturb: &[(String, f64)]) -> (String, String) {
    let which = if desensitized.is_empty() {
        "nominal".to_string()
    } else {
        format!("desensitized w.r.t. {}", desensitized.join(", "))
    };
    let on = if perturb.is_empty() {
        "nominal parameters".to_string()
    } else {
        let perturbations: Vec<String> =
            perturb.iter().map(|(n, v)| format!("{n} = {v}")).collect();
        perturbations.join(", ")
    };
    (which, on)
}

/// `simulation.csv`: `t` and the states `names` at the trajectory's step times.
pub(crate) fn simulation_csv(names: &[String], trajectory: &Trajectory) -> String {
    let mut csv = String::from("t");
    for name in names {
        let _ = write!(csv, ",{name}");
    }
    csv.push('\n');
    for (t, x) in trajectory.times.iter().zip(&trajectory.states) {
        let _ = write!(csv, "{t}");
        for v in x.iter() {
            let _ = write!(csv, ",{v}");
        }
        csv.push('\n');
    }
    csv
}

/// Writes `simulation.csv` and `residual.json` into `target` (the manifest says whether the
/// plan had converged) and says where.
pub(crate) fn write_results(
    target: &Target,
    csv: &str,
    summary: &Value,
    converged: bool,
) -> Result<(), Failure> {
    let mut out = target.staging()?;
    out.stage("simulation.csv", csv.as_bytes())?;
    out.stage("residual.json", &json_bytes(summary))?;
    let dir = out.commit(
        "simulate",
        if converged { "ok" } else { "unconverged plan" },
    )?;
    println!("results in {}", dir.display());
    Ok(())
}
