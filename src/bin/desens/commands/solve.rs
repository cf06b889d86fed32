//! `desens solve`: the nominal or robust plan of one problem.

use crate::Failure;
use crate::args::{RangeKindArg, SolveArgs};
use crate::commands::{
    Progress, check_out, deadline, expired, load_plan, on_case, prepare_out, problem_file,
};
use crate::exact;
use crate::output::{Target, plan_csv};
use desens::analysis::ResidualWindow;
use desens::continuation::ContinuationRecord;
use desens::error::Error;
use desens::plant::Plant;
use desens::problem::Problem;
use desens::problem_file::{BuiltProblem, ProblemFile, Route, Solver, route};
use desens::range::{RangeOutcome, RangePlanKind, RangeRequest, RedundancyReport, plan_over_range};
use desens::robust::RobustOptions;
use desens::shooting::Guess;
use desens::solution::Solution;
use serde_json::{Value, json};
use std::borrow::Cow;
use std::fmt::Write as _;
use std::time::Instant;

/// A solve's result: the plan (or the last iterate) and how it was reached.
pub(crate) struct Planned {
    /// The plan, or the last iterate when not converged.
    pub(crate) plan: Solution,
    /// The nominal plan the robust chain started from.
    pub(crate) nominal: Option<Solution>,
    /// The σ-continuation path of the robust chain.
    pub(crate) path: Vec<ContinuationRecord>,
    /// Whether the whole chain converged.
    pub(crate) converged: bool,
    /// What did not converge, when something did not.
    pub(crate) failure: Option<String>,
    /// How the plan was reached.
    pub(crate) route: &'static str,
    /// Wall time.
    pub(crate) seconds: f64,
    /// Whether the time limit had passed when the solve ended (only reported when it did
    /// not converge).
    pub(crate) time_limited: bool,
    /// The redundancy check of the robust chain's terminal conditions at the nominal plan:
    /// the report (the dropped conditions were solved free), or why the check did not run.
    pub(crate) redundancy: Option<Result<RedundancyReport, String>>,
}

/// Solves `problem` with `solver` from `guess`, in one run.
pub(crate) use desens::problem_file::route::solve_direct as direct_solve;

/// Solves `problem`: from `guess` directly; else nominal problems and collocation directly from
/// the default guess; else the shooting chain nominal → σ-continuation → robust.
///
/// `deadline` ends every Newton iteration, line search, shooting integration and σ-step once
/// it has passed (the last iterate, or the last good plan of the σ-ramp, comes back as a
/// non-converged [`Planned`]).
pub(crate) fn plan<P: Plant + Clone>(
    problem: &Problem<P>,
    solver: &Solver,
    robust: &RobustOptions,
    guess: Option<&Solution>,
    deadline: Option<Instant>,
    progress: Progress,
) -> Result<Planned, Error> {
    let start = Instant::now();
    let label = if problem.desensitized_names().is_empty() {
        "nominal"
    } else {
        "robust"
    };
    // The deadline and the live progress reach into every Newton iteration and every step.
    let hook = progress.hook(match (guess, solver) {
        (None, Solver::Shooting(_)) if label == "robust" => "nominal solve",
        _ if label == "robust" => "robust solve",
        _ => "nominal solve",
    });
    let mut robust = robust.clone();
    robust.continuation.deadline = deadline;
    robust.continuation.progress = hook.clone();
    let robust = &robust;
    let mut solver = solver.clone();
    match &mut solver {
        Solver::Shooting(s) => {
            s.options.nonlinear.deadline = deadline;
            s.options.nonlinear.progress = hook;
        }
        Solver::Collocation(c) => c.options.deadline = deadline,
    }
    let solver = &solver;
    match Route::of(problem, solver, guess.is_some()) {
        Route::GivenGuess => progress.line(format_args!("{label} solve from the given guess")),
        Route::DefaultGuess => progress.line(format_args!("{label} solve from the default guess")),
        Route::RobustChain => progress.line(format_args!(
            "robust chain: nominal solve, then σ-continuation (w.r.t. {})",
            problem.desensitized_names().join(", ")
        )),
    }
    let routed = route::plan(problem, solver, robust, guess)?;
    if let Some(Ok(report)) = &routed.redundancy
        && !report.dropped.is_empty()
    {
        progress.line(format_args!(
            "redundant terminal conditions dropped: {} (rank {} of {} conditions)",
            report
                .dropped
                .iter()
                .map(|d| d.name.as_str())
                .collect::<Vec<_>>()
                .join(", "),
            report.rank,
            report.conditions
        ));
    }
    for r in &routed.path {
        progress.line(format_args!(
            "σ-continuation: σ = {:.6}, {} Newton iterations, residual {:.3e}",
            r.sigma, r.iterations, r.residual_norm
        ));
    }
    Ok(Planned {
        plan: routed.solution,
        nominal: routed.nominal,
        path: routed.path,
        converged: routed.converged,
        failure: routed.failure,
        route: routed.route.describe(),
        seconds: start.elapsed().as_secs_f64(),
        time_limited: expired(deadline),
        redundancy: routed.redundancy,
    })
}

/// The problem whose Hamiltonian state `plan` carries: `problem` itself, or its nominal
/// problem for the last iterate of a failed nominal stage; `None` when neither fits.
pub(crate) fn problem_of<'a, P: Plant + Clone>(
    problem: &'a Problem<P>,
    plan: &Solution,
) -> Option<Cow<'a, Problem<P>>> {
    let d = plan.knots.first().map_or(0, |k| k.y.len());
    if d == problem.dimension() {
        Some(Cow::Borrowed(problem))
    } else {
        let nominal = problem.nominal();
        (d == nominal.dimension()).then_some(Cow::Owned(nominal))
    }
}

/// `u*(t)` of a plan, NaN where it cannot be evaluated (a diverged last iterate).
pub(crate) fn control_at<P: Plant>(
    problem: Option<&Problem<P>>,
    plan: &Solution,
    t: f64,
) -> Vec<f64> {
    problem
        .and_then(|p| plan.control(p, t).ok())
        .map_or_else(|| vec![f64::NAN; plan.controls], |u| u.as_slice().to_vec())
}

/// The report of a solve, as JSON.
pub(crate) fn report<P: Plant + Clone>(
    problem: &Problem<P>,
    case: &str,
    planned: &Planned,
) -> Value {
    let plan = &planned.plan;
    let problem = problem_of(problem, plan);
    json!({
        "case": case,
        "desensitized": plan.desensitized,
        "converged": planned.converged,
        "time_limited": !planned.converged && planned.time_limited,
        "failure": planned.failure,
        "route": planned.route,
        "method": plan.method,
        "termination": plan.termination.to_string(),
        "cost": plan.cost,
        "u0": control_at(problem.as_deref(), plan, plan.t0),
        "residual_norm": plan.residual_norm,
        "boundary_residual": plan.boundary_residual,
        "lambda0": plan.initial_costate().as_slice(),
        "newton_iterations": plan.counters.newton_iterations,
        "counters": plan.counters,
        "continuation": planned.path,
        "nominal_cost": planned.nominal.as_ref().map(|n| n.cost),
        "solve_seconds": planned.seconds,
        "redundant_conditions": redundancy_report(planned.redundancy.as_ref()),
    })
}

/// The `redundant_conditions` object of report.json: the conditions analysed, the rank, the
/// dropped ones (solved free; they still hold as combinations of the kept ones) and those
/// dependent at one test point only; `null` for a solve without the check.
fn redundancy_report(r: Option<&Result<RedundancyReport, String>>) -> Value {
    match r {
        None => Value::Null,
        Some(Ok(report)) => json!({
            "checked": true,
            "conditions": report.conditions,
            "rank": report.rank,
            "dropped": report.dropped.iter().map(|d| d.name.as_str()).collect::<Vec<_>>(),
            "dropped_details": report.dropped,
            "near_dependent": report.near_dependent,
            "tolerance": report.tolerance,
        }),
        Some(Err(e)) => json!({
            "checked": false,
            "error": e,
            "dropped": [],
        }),
    }
}

/// The plan sampled at 401 times: `t`, the states, the controls.
pub(crate) fn trajectory_csv<P: Plant + Clone>(problem: &Problem<P>, plan: &Solution) -> String {
    let plant = problem.plant();
    let problem = problem_of(problem, plan);
    let names = (plant.state_names(), plant.control_names());
    plan_csv(names, (plan.t0, plan.tf), Vec::new(), |t| {
        let control = control_at(problem.as_deref(), plan, t);
        plan.state(t).iter().chain(&control).copied().collect()
    })
}

pub(crate) fn json_bytes(value: &impl serde::Serialize) -> Vec<u8> {
    serde_json::to_vec_pretty(value).unwrap_or_default()
}

pub(crate) fn solution_bytes(s: &Solution) -> Result<Vec<u8>, Failure> {
    s.to_json()
        .map(String::into_bytes)
        .map_err(|e| Failure::Solve(format!("cannot serialize the solution: {e}")))
}

pub(crate) fn print_summary(label: &str, planned: &Planned, u0: &[f64]) {
    let plan = &planned.plan;
    println!(
        "{label}: {} — J = {:.10}, u*(t0) = {:?}, residual {:.2e}, {} Newton iterations, {:.3} s",
        if planned.converged {
            "converged"
        } else {
            "NOT converged"
        },
        plan.cost,
        u0,
        plan.residual_norm,
        plan.counters.newton_iterations,
        planned.seconds
    );
    match &planned.redundancy {
        Some(Ok(r)) if !r.dropped.is_empty() => println!(
            "redundant terminal conditions dropped: {} (rank {} of {}; they hold as combinations of the kept ones)",
            r.dropped
                .iter()
                .map(|d| d.name.as_str())
                .collect::<Vec<_>>()
                .join(", "),
            r.rank,
            r.conditions
        ),
        Some(Err(e)) => println!("redundancy check of the terminal conditions not done: {e}"),
        _ => {}
    }
}

/// The report of a solve that ended with an error and no iterate (an integration failure,
/// a breakdown of the linear algebra, …).
pub(crate) fn error_report(case: &str, desensitized: &[String], error: &Failure) -> Value {
    json!({
        "case": case,
        "desensitized": desensitized,
        "converged": false,
        "failure": error.message(),
        "last_iterate": Value::Null,
    })
}

/// Writes a failed run's files to `DIR/failed/` and returns the failure naming that place.
pub(crate) fn write_failed(
    target: &Target,
    command: &str,
    files: &[(&str, Vec<u8>)],
    failure: String,
) -> Failure {
    let written = target.staging().and_then(|mut staged| {
        for (name, bytes) in files {
            staged.stage(name, bytes)?;
        }
        staged.commit_failed(command)
    });
    match written {
        Ok(dir) => Failure::Solve(format!(
            "{failure}; last iterate and report in {}",
            dir.display()
        )),
        Err(e) => Failure::Solve(format!(
            "{failure}; and the report could not be written: {e}"
        )),
    }
}

pub(crate) fn solve_command(args: &SolveArgs) -> Result<(), Failure> {
    check_out(args.out.as_deref())?;
    if exact::requested(&args.problem) {
        return exact::solve(args);
    }
    let mut spec = problem_file(&args.problem, None)?;
    apply_range_args(&mut spec, args)?;
    if let Some(friction) = spec.friction_problem()? {
        if spec.range.is_some() {
            return Err(Failure::Input(
                "range: range plans of exact-friction plants are not available from the tool"
                    .into(),
            ));
        }
        return crate::friction_file::solve(args, &spec, &friction);
    }
    let built = spec.build()?;
    let guess = args
        .guess
        .as_deref()
        .map(|g| load_plan(g, &args.problem).map(|(plan, _)| plan))
        .transpose()?;
    let deadline = deadline(&args.problem, Some(&spec))?;
    let progress = Progress::new(&args.problem);
    let target = prepare_out(args.out.as_deref())?;
    let BuiltProblem {
        problem,
        solver,
        robust,
    } = &built;
    let case = spec.plant.label();
    // The problem as solved, every field filled in (parameters, `initial`, `terminal`).
    let spec = spec.completed()?;
    on_case!(problem, p => {
        let planned = match plan(p, solver, robust, guess.as_ref(), deadline, progress) {
            Ok(planned) => planned,
            Err(e) => {
                let failure = Failure::from(e);
                return Err(match (&failure, &target) {
                    (Failure::Solve(m), Some(t)) => {
                        let report = error_report(case, &spec.desensitize, &failure);
                        write_failed(
                            t,
                            "solve",
                            &[
                                ("problem.json", spec.to_json().into_bytes()),
                                ("report.json", json_bytes(&report)),
                            ],
                            m.clone(),
                        )
                    }
                    _ => failure,
                });
            }
        };
        let u0 = control_at(
            problem_of(p, &planned.plan).as_deref(),
            &planned.plan,
            planned.plan.t0,
        );
        print_summary(
            if p.desensitized_names().is_empty() { "nominal plan" } else { "robust plan" },
            &planned,
            &u0,
        );
        let range = match (&spec.range, planned.converged) {
            (Some(request), true) => Some(range_plan(p, &planned, request, &spec, solver, progress)),
            _ => None,
        };
        stage_solve(target.as_ref(), &spec, p, case, &planned, range.as_ref())
    })
}

/// Applies `--range`, `--points`, `--range-kind` and `--limit` to `spec`, desensitizes the range
/// parameter when nothing is, and checks the request before any work is done.
fn apply_range_args(spec: &mut ProblemFile, args: &SolveArgs) -> Result<(), Failure> {
    if let Some((name, lo, hi)) = &args.range {
        spec.range = Some(RangeRequest::new(name, *lo, *hi));
    }
    let Some(range) = spec.range.as_mut() else {
        if args.points.is_some() || args.range_kind.is_some() || args.limit.is_some() {
            return Err(Failure::Input(
                "--points, --range-kind and --limit need a range (--range NAME=LO:HI or the file's range)".into(),
            ));
        }
        return Ok(());
    };
    if let Some(n) = args.points {
        range.points = n;
    }
    if let Some(kind) = args.range_kind {
        range.kind = match kind {
            RangeKindArg::Minimax => RangePlanKind::Minimax,
            RangeKindArg::MultiModel => RangePlanKind::MultiModel,
            RangeKindArg::SecondOrder => RangePlanKind::SecondOrder,
        };
    }
    if let Some(v) = args.limit {
        range.limit = Some(v);
    }
    let range = range.clone();
    if spec.desensitize.is_empty() {
        spec.desensitize = vec![range.parameter.clone()];
    } else if spec.desensitize != [range.parameter.clone()] {
        return Err(Failure::Input(format!(
            "range: the range plan starts from the first-order plan of {0}, so desensitize must be [\"{0}\"], not {1:?}",
            range.parameter, spec.desensitize
        )));
    }
    let values = spec.parameter_values()?;
    range
        .validate(&spec.parameter_names(), &values)
        .map_err(|e| Failure::Input(format!("range: {e}")))?;
    Ok(())
}

/// The range plan of `request` from a converged first-order chain (`planned`); an error is
/// reported as text, beside the first-order plan, which is written either way.
fn range_plan<P: Plant + Clone + Send + Sync>(
    p: &Problem<P>,
    planned: &Planned,
    request: &RangeRequest,
    spec: &ProblemFile,
    solver: &Solver,
    progress: Progress,
) -> Result<RangeOutcome, String> {
    let start = Instant::now();
    progress.line(format_args!(
        "range plan ({}) over {} in [{}, {}]",
        request.kind.name(),
        request.parameter,
        request.interval[0],
        request.interval[1]
    ));
    let nominal = match &planned.nominal {
        Some(n) => n.clone(),
        None => direct_solve(&p.nominal(), solver, &Guess::Default).map_err(|e| e.to_string())?,
    };
    let window = ResidualWindow {
        output: spec.response_output().map_err(|e| e.to_string())?,
        duration: spec.residual_window(),
    };
    let outcome = match solver {
        Solver::Shooting(s) => plan_over_range(p, &nominal, &planned.plan, request, &window, s),
        Solver::Collocation(c) => plan_over_range(p, &nominal, &planned.plan, request, &window, c),
    }
    .map_err(|e| e.to_string())?;
    let (worst, at) = outcome.residuals.worst_case();
    println!(
        "range plan ({} over {} in [{}, {}]): J = {:.6} (first order {:.6}), worst-case residual {worst:.4e} at {at} (first order {:.4e}; ratio {:.3}), {:.3} s",
        request.kind.name(),
        request.parameter,
        request.interval[0],
        request.interval[1],
        outcome.cost,
        outcome.first_order_cost,
        outcome.first_order.worst_case().0,
        outcome.worst_case_ratio(),
        start.elapsed().as_secs_f64()
    );
    if !outcome.dropped_conditions.is_empty() {
        println!(
            "range plan: redundant terminal conditions dropped: {} (duplicates of kept ones)",
            outcome.dropped_conditions.join(", ")
        );
    }
    Ok(outcome)
}

/// The `range` object of report.json.
fn range_report(range: &Result<RangeOutcome, String>) -> Value {
    match range {
        Ok(r) => {
            let (worst, at) = r.residuals.worst_case();
            let (first_worst, first_at) = r.first_order.worst_case();
            json!({
                "request": r.request,
                "kind": r.request.kind.name(),
                "cost": r.cost,
                "weight": r.weight,
                "worst_case_residual": worst,
                "worst_case_at": at,
                "first_order_cost": r.first_order_cost,
                "first_order_worst_case_residual": first_worst,
                "first_order_worst_case_at": first_at,
                "worst_case_ratio": r.worst_case_ratio(),
                "grid": r.residuals.grid,
                "residuals": r.residuals.residuals,
                "first_order_residuals": r.first_order.residuals,
                "dropped_conditions": r.dropped_conditions,
            })
        }
        Err(e) => json!({ "error": e }),
    }
}

/// The range plan's control as CSV (`t,u…`).
fn range_control_csv<P: Plant>(p: &Problem<P>, r: &RangeOutcome) -> String {
    let mut text = String::from("t");
    for name in p.plant().control_names() {
        let _ = write!(text, ",{name}");
    }
    text.push('\n');
    for row in &r.control {
        let cells: Vec<String> = row.iter().map(|v| format!("{v:e}")).collect();
        text.push_str(&cells.join(","));
        text.push('\n');
    }
    text
}

/// Writes a solve's results: into `DIR` when converged, into `DIR/failed/` (with the plan as
/// `last_iterate.json`) when not.
fn stage_solve<P: Plant + Clone>(
    target: Option<&Target>,
    spec: &ProblemFile,
    p: &Problem<P>,
    case: &str,
    planned: &Planned,
    range: Option<&Result<RangeOutcome, String>>,
) -> Result<(), Failure> {
    let mut files = vec![("problem.json", spec.to_json().into_bytes())];
    let plan_name = if planned.converged {
        "solution.json"
    } else {
        "last_iterate.json"
    };
    files.push((plan_name, solution_bytes(&planned.plan)?));
    if let Some(n) = &planned.nominal {
        files.push(("nominal.json", solution_bytes(n)?));
    }
    let mut solve_report = report(p, case, planned);
    if let Some(r) = range {
        solve_report["range"] = range_report(r);
        if let Ok(outcome) = r {
            files.push((
                "range_control.csv",
                range_control_csv(p, outcome).into_bytes(),
            ));
        }
    }
    files.push(("report.json", json_bytes(&solve_report)));
    files.push((
        "trajectory.csv",
        trajectory_csv(p, &planned.plan).into_bytes(),
    ));
    // A failed range plan fails the run like a failed solve (status 1, `DIR/failed/`, with the
    // converged first-order plan in it as solution.json).
    let range_failure = match range {
        Some(Err(e)) => Some(format!("the range plan failed: {e}")),
        _ => None,
    };
    if !planned.converged || range_failure.is_some() {
        let f = planned
            .failure
            .clone()
            .or(range_failure)
            .unwrap_or_else(|| "the solve did not converge".into());
        return Err(match target {
            Some(t) => write_failed(t, "solve", &files, f),
            None => Failure::Solve(f),
        });
    }
    if let Some(t) = target {
        let mut staged = t.staging()?;
        for (name, bytes) in &files {
            staged.stage(name, bytes)?;
        }
        let dir = staged.commit("solve", "converged")?;
        println!("results in {}", dir.display());
    }
    Ok(())
}
