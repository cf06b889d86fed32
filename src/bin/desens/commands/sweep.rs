//! `desens sweep`: residual vibration of the nominal and the robust plan against one plant
//! parameter.

use crate::Failure;
use crate::args::SweepArgs;
use crate::commands::solve::{Planned, json_bytes, plan, report, solution_bytes, write_failed};
use crate::commands::{
    MAX_POINTS, Progress, check_out, deadline, expired, on_case, prepare_out, problem_file,
};
use crate::exact;
use crate::output::Staged;
use desens::analysis::{
    AnalysisError, Evaluator, FeedForward, Output as ResponseOutput, ResidualVibration,
    ResidualWindow, residual_vibration, sweep,
};
use desens::cases::flexible_link::RESIDUAL_WINDOW;
use desens::error::ProblemError;
use desens::integrate::IntegratorOptions;
use desens::plant::Plant;
use desens::problem::Problem;
use desens::problem_file::{BuiltProblem, Case, ProblemFile};
use desens::solution::Solution;
use serde_json::{Value, json};
use std::fmt::Write as _;
use std::time::Instant;

/// What a sweep point left: its residual vibration (NaN when it failed) and the error.
pub(crate) type Row = (ResidualVibration, Option<String>);

/// The message of a sweep point skipped because the time limit passed.
const SKIPPED: &str = "not evaluated: the time limit passed";

/// The output whose residual vibration is measured ([`ProblemFile::response_output`]).
pub(crate) fn response_output(spec: &ProblemFile) -> Result<ResponseOutput, Failure> {
    spec.response_output()
        .map_err(|e| Failure::from(desens::error::Error::from(e)))
}

pub(crate) fn window_length(spec: &ProblemFile, window: Option<f64>) -> Result<f64, Failure> {
    let w = window.unwrap_or_else(|| spec.residual_window());
    if w.is_finite() && w > 0.0 {
        Ok(w)
    } else {
        Err(Failure::Input(format!(
            "--window must be positive and finite, found {w}"
        )))
    }
}

/// Residual vibration of `plan` on the plant with `parameters`.
pub(crate) fn residual_of<P: Plant + Clone>(
    problem: &Problem<P>,
    plan: &Solution,
    parameters: &[f64],
    window: &ResidualWindow,
) -> Result<(ResidualVibration, desens::simulate::Trajectory), AnalysisError> {
    let ev = FeedForward::from_plan(problem, plan, &IntegratorOptions::default())?;
    let tf = ev.motion_end();
    let trajectory = ev.simulate(parameters, tf + window.duration)?;
    Ok((
        residual_vibration(&trajectory, tf, parameters, window)?,
        trajectory,
    ))
}

/// Residual vibration of `plan` at every parameter vector of the sweep, in parallel. A point
/// whose simulation fails is a row of NaN with its error, not the end of the study; points not
/// started before `deadline` are rows of NaN marked as skipped.
pub(crate) fn sweep_plan<P: Plant + Clone + Send>(
    problem: &Problem<P>,
    plan: &Solution,
    index: usize,
    values: &[f64],
    window: &ResidualWindow,
    deadline: Option<Instant>,
) -> Result<Vec<Row>, AnalysisError> {
    let ev = FeedForward::from_plan(problem, plan, &IntegratorOptions::default())?;
    let nan = ResidualVibration {
        peak: f64::NAN,
        rms: f64::NAN,
    };
    sweep(&ev, index, values, None, |ev, p| {
        if expired(deadline) {
            return Ok((nan, Some(SKIPPED.to_string())));
        }
        let tf = ev.motion_end();
        let point = ev
            .simulate(p, tf + window.duration)
            .and_then(|trajectory| residual_vibration(&trajectory, tf, p, window));
        Ok(match point {
            Ok(r) if r.peak.is_finite() && r.rms.is_finite() => (r, None),
            Ok(r) => (r, Some("non-finite residual vibration".to_string())),
            Err(e) => (nan, Some(e.to_string())),
        })
    })
}

/// A nominal and a robust plan of one problem and their residual vibration over a sweep.
pub(crate) struct Study {
    pub(crate) case: &'static str,
    pub(crate) parameter: String,
    pub(crate) values: Vec<f64>,
    pub(crate) window: f64,
    pub(crate) nominal: Planned,
    pub(crate) robust: Planned,
    pub(crate) nominal_sweep: Vec<Row>,
    pub(crate) robust_sweep: Vec<Row>,
    pub(crate) summary: Value,
}

/// The sweep values: `points` equally spaced from `from` to `to`, each checked as a value of
/// `parameter` in `spec`.
pub(crate) fn sweep_values(
    spec: &ProblemFile,
    parameter: &str,
    from: Option<f64>,
    to: Option<f64>,
    points: usize,
) -> Result<Vec<f64>, Failure> {
    let names = spec.parameter_names();
    let Some(index) = names.iter().position(|n| n == parameter) else {
        return Err(ProblemError::UnknownParameter {
            name: parameter.to_string(),
            available: names,
        }
        .into());
    };
    let nominal = spec.parameter_values()?[index];
    let (a, b) = (from.unwrap_or(0.3 * nominal), to.unwrap_or(1.7 * nominal));
    if !(a.is_finite() && b.is_finite()) {
        return Err(Failure::Input(format!(
            "the sweep range must be finite, found [{a}, {b}]"
        )));
    }
    if points == 0 || points > MAX_POINTS {
        return Err(Failure::Input(format!(
            "--points must be from 1 to {MAX_POINTS}, found {points}"
        )));
    }
    let values: Vec<f64> = (0..points)
        .map(|i| {
            if points == 1 {
                a
            } else {
                a + (b - a) * i as f64 / (points - 1) as f64
            }
        })
        .collect();
    for &v in &values {
        let mut probe = spec.clone();
        probe.plant.parameters.insert(parameter.to_string(), v);
        probe.parameter_values()?;
    }
    Ok(values)
}

/// Solves `built` and, when it converged, sweeps the residual vibration of its plan.
pub(crate) fn plan_and_sweep(
    built: &BuiltProblem,
    case: &str,
    index: usize,
    values: &[f64],
    window: &ResidualWindow,
    deadline: Option<Instant>,
    progress: Progress,
) -> Result<(Planned, Vec<Row>, Value), Failure> {
    on_case!(&built.problem, p => {
        let planned = plan(p, &built.solver, &built.robust, None, deadline, progress)?;
        let report = report(p, case, &planned);
        if !planned.converged {
            return Ok((planned, Vec::new(), report));
        }
        progress.line(format_args!("sweep of {} points", values.len()));
        let rows = sweep_plan(p, &planned.plan, index, values, window, deadline)?;
        Ok((planned, rows, report))
    })
}

/// Solves the nominal and the robust plan of `spec` and sweeps both.
#[allow(clippy::too_many_arguments)] // the sweep command's options, passed through as parsed
pub(crate) fn study(
    spec: &ProblemFile,
    parameter: Option<&str>,
    from: Option<f64>,
    to: Option<f64>,
    points: usize,
    window: Option<f64>,
    deadline: Option<Instant>,
    progress: Progress,
) -> Result<Study, Failure> {
    let case = spec.plant.label();
    let uncertain = spec.uncertain_parameter();
    let Some(parameter) = parameter.map(str::to_string).or_else(|| uncertain.clone()) else {
        return Err(Failure::Input(
            "sweep: name the parameter (--parameter or the file's desensitize) for a plant given as equations".into(),
        ));
    };
    let values = sweep_values(spec, &parameter, from, to, points)?;
    let window = window_length(spec, window)?;
    let mut nominal_spec = spec.clone();
    nominal_spec.desensitize.clear();
    let mut robust_spec = spec.clone();
    if robust_spec.desensitize.is_empty() {
        robust_spec.desensitize = vec![uncertain.unwrap_or_else(|| parameter.clone())];
    }
    let nominal_built = nominal_spec.build()?;
    let robust_built = robust_spec.build()?;
    let residual_window = ResidualWindow {
        output: response_output(spec)?,
        duration: window,
    };
    let index = spec
        .parameter_names()
        .iter()
        .position(|n| *n == parameter)
        .unwrap_or_default();
    let run = |built: &BuiltProblem| {
        plan_and_sweep(
            built,
            case,
            index,
            &values,
            &residual_window,
            deadline,
            progress,
        )
    };
    let (nominal, nominal_sweep, nominal_report) = run(&nominal_built)?;
    let (robust, robust_sweep, robust_report) = run(&robust_built)?;
    let peaks = |rows: &[Row]| rows.iter().map(|r| r.0.peak).collect::<Vec<_>>();
    let errors = |rows: &[Row]| rows.iter().map(|r| r.1.clone()).collect::<Vec<_>>();
    let summary = json!({
        "case": case,
        "nominal": nominal_report,
        "robust": robust_report,
        "sweep": {
            "parameter": parameter,
            "values": values,
            "window_s": window,
            "nominal_peak": peaks(&nominal_sweep),
            "robust_peak": peaks(&robust_sweep),
            "nominal_error": errors(&nominal_sweep),
            "robust_error": errors(&robust_sweep),
        },
    });
    Ok(Study {
        case,
        parameter,
        values,
        window,
        nominal,
        robust,
        nominal_sweep,
        robust_sweep,
        summary,
    })
}

impl Study {
    fn converged(&self) -> bool {
        self.nominal.converged && self.robust.converged
    }

    /// Why the study failed: a plan that did not converge, or sweep points skipped by the
    /// time limit. Points whose simulation failed are rows, not failures.
    pub(crate) fn failure(&self) -> Option<String> {
        let plan = [&self.nominal, &self.robust]
            .iter()
            .find_map(|p| p.failure.clone().filter(|_| !p.converged));
        plan.or_else(|| {
            let skipped = self
                .nominal_sweep
                .iter()
                .chain(&self.robust_sweep)
                .filter(|r| r.1.as_deref() == Some(SKIPPED))
                .count();
            (skipped > 0).then(|| {
                format!("the time limit passed: {skipped} sweep points were not evaluated")
            })
        })
    }

    /// Sweep points whose simulation failed (each is a NaN row with its error in sweep.json).
    pub(crate) fn failed_points(&self) -> usize {
        self.nominal_sweep
            .iter()
            .chain(&self.robust_sweep)
            .filter(|r| r.1.as_deref().is_some_and(|e| e != SKIPPED))
            .count()
    }

    pub(crate) fn csv(&self) -> String {
        let mut text = format!(
            "{},nominal_peak,nominal_rms,robust_peak,robust_rms\n",
            self.parameter
        );
        let nan = ResidualVibration {
            peak: f64::NAN,
            rms: f64::NAN,
        };
        for (i, v) in self.values.iter().enumerate() {
            let n = self.nominal_sweep.get(i).map_or(&nan, |r| &r.0);
            let r = self.robust_sweep.get(i).map_or(&nan, |r| &r.0);
            let _ = writeln!(text, "{v},{},{},{},{}", n.peak, n.rms, r.peak, r.rms);
        }
        text
    }

    pub(crate) fn print(&self) {
        println!(
            "{}: nominal J = {:.8} ({}), robust J = {:.8} ({}); residual vibration over {} s after tf:",
            self.case,
            self.nominal.plan.cost,
            if self.nominal.converged {
                "converged"
            } else {
                "NOT converged"
            },
            self.robust.plan.cost,
            if self.robust.converged {
                "converged"
            } else {
                "NOT converged"
            },
            self.window
        );
        if !self.converged() {
            return;
        }
        let stride = (self.values.len() / 10).max(1);
        println!(
            "{:>12} {:>14} {:>14}",
            self.parameter, "nominal peak", "robust peak"
        );
        for i in (0..self.values.len()).step_by(stride) {
            println!(
                "{:>12.6} {:>14.6e} {:>14.6e}",
                self.values[i], self.nominal_sweep[i].0.peak, self.robust_sweep[i].0.peak
            );
        }
    }

    /// Stages the study's files into `out` under `prefix`.
    pub(crate) fn stage(&self, out: &mut Staged<'_>, prefix: &str) -> Result<(), Failure> {
        out.stage(&format!("{prefix}sweep.csv"), self.csv().as_bytes())?;
        out.stage(&format!("{prefix}sweep.json"), &json_bytes(&self.summary))?;
        out.stage(
            &format!("{prefix}nominal.json"),
            &solution_bytes(&self.nominal.plan)?,
        )?;
        out.stage(
            &format!("{prefix}robust.json"),
            &solution_bytes(&self.robust.plan)?,
        )?;
        Ok(())
    }
}

pub(crate) fn sweep_command(args: &SweepArgs) -> Result<(), Failure> {
    check_out(args.out.as_deref())?;
    if exact::requested(&args.problem) {
        return sweep_exact(args);
    }
    let spec = problem_file(&args.problem, None)?;
    let deadline = deadline(&args.problem, Some(&spec))?;
    let progress = Progress::new(&args.problem);
    // Cheap checks of the sweep's own arguments before the output folder is locked.
    if let Some(parameter) = args
        .parameter
        .clone()
        .or_else(|| spec.uncertain_parameter())
    {
        sweep_values(&spec, &parameter, args.from, args.to, args.points)?;
    }
    window_length(&spec, args.window)?;
    let target = prepare_out(args.out.as_deref())?;
    let result = study(
        &spec,
        args.parameter.as_deref(),
        args.from,
        args.to,
        args.points,
        args.window,
        deadline,
        progress,
    )?;
    result.print();
    let failed_points = result.failed_points();
    if failed_points > 0 {
        eprintln!(
            "desens: warning: {failed_points} sweep points failed to simulate (NaN rows; their errors are in sweep.json)"
        );
    }
    let failure = result.failure();
    if let Some(t) = &target {
        let mut staged = t.staging()?;
        staged.stage("problem.json", spec.to_json().as_bytes())?;
        result.stage(&mut staged, "")?;
        match &failure {
            None => {
                let dir = staged.commit("sweep", "converged")?;
                println!("results in {}", dir.display());
            }
            Some(f) => {
                drop(staged);
                let mut files = vec![("problem.json", spec.to_json().into_bytes())];
                files.push(("sweep.csv", result.csv().into_bytes()));
                files.push(("sweep.json", json_bytes(&result.summary)));
                files.push(("nominal.json", solution_bytes(&result.nominal.plan)?));
                files.push(("robust.json", solution_bytes(&result.robust.plan)?));
                return Err(write_failed(t, "sweep", &files, f.clone()));
            }
        }
    }
    match failure {
        Some(f) => Err(Failure::Solve(f)),
        None => Ok(()),
    }
}

/// `sweep --friction exact`: the peak residual of the exact nominal and robust plans against
/// `c` on the stick–slip plant.
pub(crate) fn sweep_exact(args: &SweepArgs) -> Result<(), Failure> {
    let options = exact::options(&args.problem)?;
    if let Some(p) = args.parameter.as_deref().filter(|p| *p != "c") {
        return Err(Failure::Input(format!(
            "--friction exact sweeps the link stiffness c only, not {p:?}"
        )));
    }
    exact::check_window(args.window)?;
    let spec = ProblemFile::for_case(Case::FlexibleLink);
    let values = sweep_values(&spec, "c", args.from, args.to, args.points)?;
    let target = prepare_out(args.out.as_deref())?;
    let failed = |f: Failure| match (&f, &target) {
        (Failure::Solve(m), Some(t)) => {
            let report = json!({"case": Case::FlexibleLink.name(), "friction": "exact", "converged": false, "failure": m});
            write_failed(
                t,
                "sweep",
                &[("report.json", json_bytes(&report))],
                m.clone(),
            )
        }
        _ => f,
    };
    let nominal = exact::plan(&options, false).map_err(failed)?;
    println!("{}", exact::summary_line(&nominal));
    let nominal_peaks = exact::sweep_peaks(&nominal.plan, &values).map_err(failed)?;
    let robust = exact::plan(&options, true).map_err(failed)?;
    println!("{}", exact::summary_line(&robust));
    let robust_peaks = if robust.converged {
        exact::sweep_peaks(&robust.plan, &values).map_err(failed)?
    } else {
        Vec::new()
    };
    let column = |peaks: &[f64], i: usize| peaks.get(i).copied().unwrap_or(f64::NAN);
    println!(
        "peak residual max |Γ|/c over {RESIDUAL_WINDOW} s after tf on the stick–slip plant:\n{:>12} {:>14} {:>14}",
        "c", "nominal peak", "robust peak"
    );
    let stride = (values.len() / 10).max(1);
    for i in (0..values.len()).step_by(stride) {
        println!(
            "{:>12.6} {:>14.6e} {:>14.6e}",
            values[i],
            column(&nominal_peaks, i),
            column(&robust_peaks, i)
        );
    }
    if let Some(t) = &target {
        let mut csv = String::from("c,nominal_peak,robust_peak\n");
        for (i, v) in values.iter().enumerate() {
            let _ = writeln!(
                csv,
                "{v},{},{}",
                column(&nominal_peaks, i),
                column(&robust_peaks, i)
            );
        }
        let summary = json!({
            "case": Case::FlexibleLink.name(),
            "friction": "exact",
            "nominal": exact::report(&nominal),
            "robust": exact::report(&robust),
            "sweep": {
                "parameter": "c",
                "values": values,
                "window_s": RESIDUAL_WINDOW,
                "metric": "max |Γ|/c over [tf, tf + window] on the stick–slip plant",
                "nominal_peak": nominal_peaks,
                "robust_peak": robust_peaks,
            },
        });
        let mut out = t.staging()?;
        out.stage("sweep.csv", csv.as_bytes())?;
        out.stage("sweep.json", &json_bytes(&summary))?;
        out.stage(
            "nominal_trajectory.csv",
            exact::trajectory_csv(&nominal.plan).as_bytes(),
        )?;
        out.stage(
            "robust_trajectory.csv",
            exact::trajectory_csv(&robust.plan).as_bytes(),
        )?;
        let dir = out.commit("sweep", "converged")?;
        println!("results in {}", dir.display());
    }
    match robust.failure.filter(|_| !robust.converged) {
        Some(f) => Err(Failure::Solve(format!(
            "{f}; the robust plan was not swept"
        ))),
        None => Ok(()),
    }
}
