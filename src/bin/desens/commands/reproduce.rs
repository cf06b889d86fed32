//! `desens reproduce`: both test cases of the paper, nominal and robust, with their sweeps.

use crate::Failure;
use crate::args::ReproduceArgs;
use crate::commands::solve::json_bytes;
use crate::commands::sweep::{study, sweep_values};
use crate::commands::{MAX_POINTS, Progress, prepare_out};
use crate::exact;
use crate::output::Staged;
use desens::cases::flexible_link::RESIDUAL_WINDOW;
use desens::cases::flexible_link::exact::ExactOptions;
use desens::problem_file::{Case, ProblemFile};
use serde_json::{Value, json};
use std::fmt::Write as _;
use std::time::Instant;

pub(crate) fn reproduce_command(args: &ReproduceArgs) -> Result<(), Failure> {
    if args.points == 0 || args.points > MAX_POINTS {
        return Err(Failure::Input(format!(
            "--points must be from 1 to {MAX_POINTS}, found {}",
            args.points
        )));
    }
    let target =
        prepare_out(Some(&args.out))?.ok_or_else(|| Failure::Input("--out is required".into()))?;
    let progress = Progress(std::io::IsTerminal::is_terminal(&std::io::stderr()));
    let start = Instant::now();
    let mut sections = serde_json::Map::new();
    let mut out = target.staging()?;
    let mut failures = Vec::new();
    for (case, prefix) in [
        (Case::MassSpring, "mass_spring/"),
        (Case::FlexibleLink, "flexible_link/"),
    ] {
        println!(
            "{case}: nominal and robust plans, sweep of {}",
            case.uncertain_parameter()
        );
        let spec = ProblemFile::for_case(case);
        if matches!(case, Case::FlexibleLink) {
            let (summary, failure) = reproduce_flexible_link(&spec, args.points, &mut out, prefix)?;
            if let Some(f) = failure {
                failures.push(format!("{case}: {f}"));
            }
            sections.insert(case.name().to_string(), summary);
            continue;
        }
        let result = study(&spec, None, None, None, args.points, None, None, progress)?;
        result.print();
        out.stage(&format!("{prefix}problem.json"), spec.to_json().as_bytes())?;
        result.stage(&mut out, prefix)?;
        if let Some(f) = result.failure() {
            failures.push(format!("{case}: {f}"));
        }
        sections.insert(case.name().to_string(), result.summary);
    }
    sections.insert("seconds".into(), json!(start.elapsed().as_secs_f64()));
    sections.insert("failures".into(), json!(failures));
    out.stage("summary.json", &json_bytes(&Value::Object(sections)))?;
    if !failures.is_empty() {
        // Everything goes to DIR/failed/, the previous results stay.
        let dir = out.commit_failed("reproduce")?;
        Err(Failure::Solve(format!(
            "{}; results in {}",
            failures.join("; "),
            dir.display()
        )))
    } else {
        out.commit("reproduce", "converged")?;
        println!(
            "done in {:.1} s; results in {}",
            start.elapsed().as_secs_f64(),
            args.out.display()
        );
        Ok(())
    }
}

/// Test case II of `reproduce`: the nominal and the robust plan with exact friction
/// ([`exact::plan`]), both swept on the stick–slip plant. `spec` supplies the problem file that
/// is written beside them (the planners build their own arc problems).
pub(crate) fn reproduce_flexible_link(
    spec: &ProblemFile,
    points: usize,
    out: &mut Staged<'_>,
    prefix: &str,
) -> Result<(Value, Option<String>), Failure> {
    let case = Case::FlexibleLink;
    let values = sweep_values(spec, "c", None, None, points)?;
    let options = ExactOptions::default();
    let nominal = exact::plan(&options, false)?;
    println!("{}", exact::summary_line(&nominal));
    let nominal_peaks = exact::sweep_peaks(&nominal.plan, &values)?;
    let robust = exact::plan(&options, true)?;
    println!("{}", exact::summary_line(&robust));
    let robust_peaks = exact::sweep_peaks(&robust.plan, &values)?;
    let exact_plant = "the stick–slip plant (exact friction with stiction)";
    let mut nominal_report = exact::report(&nominal);
    nominal_report["evaluated_on"] = json!(exact_plant);
    let mut robust_report = exact::report(&robust);
    robust_report["evaluated_on"] = json!(exact_plant);
    let mut csv = String::from("c,nominal_exact_peak,robust_exact_peak\n");
    for (i, v) in values.iter().enumerate() {
        let _ = writeln!(csv, "{v},{},{}", nominal_peaks[i], robust_peaks[i]);
    }
    let summary = json!({
        "case": case.name(),
        "nominal": nominal_report,
        "robust": robust_report,
        "sweep": {
            "parameter": "c",
            "values": values,
            "window_s": RESIDUAL_WINDOW,
            "nominal_peak": nominal_peaks,
            "robust_peak": robust_peaks,
            "evaluated_on": exact_plant,
        },
    });
    let mut robust_spec = spec.clone();
    robust_spec.desensitize = vec![case.uncertain_parameter().to_string()];
    out.stage(
        &format!("{prefix}problem.json"),
        robust_spec.to_json().as_bytes(),
    )?;
    out.stage(
        &format!("{prefix}nominal.json"),
        &json_bytes(&nominal_report),
    )?;
    out.stage(
        &format!("{prefix}nominal_trajectory.csv"),
        exact::trajectory_csv(&nominal.plan).as_bytes(),
    )?;
    out.stage(&format!("{prefix}robust.json"), &json_bytes(&robust_report))?;
    out.stage(
        &format!("{prefix}robust_trajectory.csv"),
        exact::trajectory_csv(&robust.plan).as_bytes(),
    )?;
    out.stage(&format!("{prefix}sweep.csv"), csv.as_bytes())?;
    out.stage(&format!("{prefix}sweep.json"), &json_bytes(&summary))?;
    let failure = robust.failure.clone().filter(|_| !robust.converged);
    Ok((summary, failure))
}
