//! `desens`: the command-line tool (see `desens --help`).
//!
//! | module | what it is for |
//! |---|---|
//! | `args` | the clap definitions: every subcommand and option with its help |
//! | `output` | all-or-nothing writing of result files |
//! | `main` (here) | turning arguments into a [`ProblemFile`], solving, sweeping, simulating, and the exit status |
//!
//! Exit status: 0 on success; 1 when a solve does not converge or breaks down numerically
//! (after writing the last iterate and a report); 2 for bad arguments or bad files, with a
//! one-line message on stderr and no output files.

mod args;
mod exact;
mod output;

use args::{
    Cli, Command, FrictionArg, IntegratorArg, ProblemArgs, ReproduceArgs, SimulateArgs, SolveArgs,
    SolverArg, SweepArgs,
};
use clap::Parser;
use desens::analysis::{
    AnalysisError, Evaluator, FeedForward, Output as ResponseOutput, ResidualVibration,
    ResidualWindow, residual_vibration, sweep,
};
use desens::cases::exact_friction::ExactOptions;
use desens::cases::flexible_link::RESIDUAL_WINDOW;
use desens::collocation::CollocationError;
use desens::continuation::{ContinuationError, ContinuationRecord};
use desens::error::{Error, FileError, ProblemError, ShootingError};
use desens::integrate::{IntegrationError, IntegratorOptions, Method};
use desens::nonlinear::NonlinearError;
use desens::plant::Plant;
use desens::problem::Problem;
use desens::problem_file::{
    BuiltProblem, Case, CaseProblem, FrictionSpec, ProblemFile, Solver, SolverMethod, load_solution,
};
use desens::robust::{RobustOptions, solve_robust};
use desens::shooting::Guess;
use desens::solution::Solution;
use output::Output;
use serde_json::{Value, json};
use std::borrow::Cow;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

/// Why a command failed, and so its exit status.
#[derive(Debug)]
pub(crate) enum Failure {
    /// Bad arguments or a bad file: status 2.
    Input(String),
    /// Non-convergence or numerical breakdown: status 1.
    Solve(String),
}

impl Failure {
    fn code(&self) -> u8 {
        match self {
            Failure::Input(_) => 2,
            Failure::Solve(_) => 1,
        }
    }
    fn message(&self) -> &str {
        match self {
            Failure::Input(m) | Failure::Solve(m) => m,
        }
    }
}

/// True when an error is the caller's (invalid input) rather than the numerics'.
fn is_input_error(e: &Error) -> bool {
    match e {
        Error::Problem(_)
        | Error::File(_)
        | Error::Solution(_)
        | Error::Io { .. }
        | Error::Json { .. } => true,
        Error::Integration(e) => matches!(e, IntegrationError::InvalidOption { .. }),
        Error::Nonlinear(e) => matches!(e, NonlinearError::InvalidOption { .. }),
        Error::Shooting(e) => matches!(
            e,
            ShootingError::InvalidOption { .. }
                | ShootingError::GuessDimension { .. }
                | ShootingError::GuessNonFinite { .. }
                | ShootingError::Nonlinear(NonlinearError::InvalidOption { .. })
        ),
        Error::Collocation(e) => matches!(
            e,
            CollocationError::InvalidOption { .. }
                | CollocationError::GuessDimension { .. }
                | CollocationError::GuessNonFinite { .. }
        ),
        Error::Continuation(e) => matches!(**e, ContinuationError::InvalidOption { .. }),
        Error::Analysis(e) => is_input_analysis_error(e),
        Error::Robust(e) => is_input_error(e.stage_error()),
        _ => false,
    }
}

fn is_input_analysis_error(e: &AnalysisError) -> bool {
    matches!(
        e,
        AnalysisError::InvalidOption { .. }
            | AnalysisError::DimensionMismatch { .. }
            | AnalysisError::ParameterIndex { .. }
            | AnalysisError::StateIndex { .. }
    )
}

impl From<Error> for Failure {
    fn from(e: Error) -> Self {
        if is_input_error(&e) {
            Failure::Input(e.to_string())
        } else {
            Failure::Solve(e.to_string())
        }
    }
}

impl From<FileError> for Failure {
    fn from(e: FileError) -> Self {
        Failure::Input(e.to_string())
    }
}

impl From<ProblemError> for Failure {
    fn from(e: ProblemError) -> Self {
        Failure::Input(e.to_string())
    }
}

impl From<AnalysisError> for Failure {
    fn from(e: AnalysisError) -> Self {
        Error::Analysis(e).into()
    }
}

/// A panic is a bug of the library or the tool: say so on one line, without a backtrace.
fn one_line_panic_report(info: &std::panic::PanicHookInfo<'_>) {
    let payload = info
        .payload()
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| info.payload().downcast_ref::<String>().cloned())
        .unwrap_or_default();
    let location = info
        .location()
        .map(|l| format!(" at {}:{}", l.file(), l.line()))
        .unwrap_or_default();
    eprintln!(
        "desens: internal error{location}: {} (please report this bug)",
        payload.replace(['\n', '\r'], " ")
    );
}

fn main() -> ExitCode {
    std::panic::set_hook(Box::new(one_line_panic_report));
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Solve(a) => solve_command(&a),
        Command::Sweep(a) => sweep_command(&a),
        Command::Simulate(a) => simulate_command(&a),
        Command::Reproduce(a) => reproduce_command(&a),
        Command::Schema => {
            println!(
                "{}",
                String::from_utf8_lossy(&json_bytes(&desens::problem_file::json_schema()))
            );
            Ok(())
        }
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(f) => {
            // One line, whatever the error's display contains.
            let line: String = f.message().replace(['\n', '\r'], " ");
            eprintln!("desens: error: {line}");
            ExitCode::from(f.code())
        }
    }
}

// ---------------------------------------------------------------------------------------------
// From arguments to a problem file
// ---------------------------------------------------------------------------------------------

/// The problem file the arguments describe: `--problem`, else `--case`, else `fallback` (a
/// problem.json next to a plan), with the overrides applied.
fn problem_file(args: &ProblemArgs, fallback: Option<&Path>) -> Result<ProblemFile, Failure> {
    let mut spec = match (&args.problem, args.case) {
        (Some(path), _) => ProblemFile::load(path)?,
        (None, Some(case)) => ProblemFile::for_case(case.into()),
        (None, None) => match fallback {
            Some(path) if path.is_file() => ProblemFile::load(path)?,
            _ => {
                return Err(Failure::Input(
                    "no problem given: use --case NAME or --problem FILE".into(),
                ));
            }
        },
    };
    let case = spec.plant.case;
    if let Some(t0) = args.t0 {
        spec.t0 = t0;
    }
    if let Some(tf) = args.tf {
        spec.tf = tf;
    }
    let shorthands = [("k", args.k), ("m", args.m), ("c", args.c)];
    for (name, value) in shorthands
        .iter()
        .filter_map(|&(n, v)| v.map(|v| (n.to_string(), v)))
        .chain(args.params.iter().cloned())
    {
        spec.plant.parameters.insert(name, value);
    }
    if let Some(x0) = &args.x0 {
        spec.initial = Some(x0.clone());
    }
    if let Some(xf) = &args.xf {
        spec.terminal = Some(xf.clone());
    }
    // Exact friction is planned by its own module (`exact`), not through a problem file.
    if (args.friction.is_some() && args.friction != Some(FrictionArg::Exact)) || args.eps.is_some()
    {
        let current = match case {
            Some(Case::FlexibleLink) => Some(spec.plant.friction.unwrap_or_default()),
            _ => spec.plant.friction,
        };
        // For the spring–mass this is reported as not applicable when the problem is built.
        let eps_now = match current {
            Some(FrictionSpec::Tanh { eps } | FrictionSpec::Sqrt { eps }) => eps,
            None => FrictionSpec::default().eps(),
        };
        let eps = args.eps.unwrap_or(eps_now);
        let sqrt = match args.friction {
            Some(FrictionArg::Sqrt) => true,
            Some(FrictionArg::Tanh | FrictionArg::Exact) => false,
            None => matches!(current, Some(FrictionSpec::Sqrt { .. })),
        };
        spec.plant.friction = Some(if sqrt {
            FrictionSpec::Sqrt { eps }
        } else {
            FrictionSpec::Tanh { eps }
        });
    }
    if !args.desensitize.is_empty() {
        spec.desensitize = args.desensitize.clone();
    } else if args.robust && spec.desensitize.is_empty() {
        let Some(name) = spec.uncertain_parameter() else {
            return Err(Failure::Input(
                "--robust: name the parameters to desensitize (--desensitize or the file's desensitize) for a plant given as equations".into(),
            ));
        };
        spec.desensitize = vec![name];
    }
    if let Some(s) = args.solver {
        spec.solver.method = match s {
            SolverArg::Shooting => SolverMethod::Shooting,
            SolverArg::Collocation => SolverMethod::Collocation,
        };
    }
    if let Some(n) = args.nodes {
        spec.set_intervals(n);
    }
    if let Some(i) = args.integrator {
        spec.solver.shooting.integrator.method = match i {
            IntegratorArg::Tsit45 => Method::Tsit45,
            IntegratorArg::Bdf => Method::Bdf,
            IntegratorArg::Esdirk34 => Method::Esdirk34,
            IntegratorArg::TrBdf2 => Method::TrBdf2,
        };
    }
    if let Some(tol) = args.tolerance {
        match spec.solver.method {
            SolverMethod::Shooting => spec.solver.shooting.nonlinear.tolerance = tol,
            SolverMethod::Collocation => spec.solver.collocation.tolerance = tol,
        }
    }
    if let Some(n) = args.max_iterations {
        match spec.solver.method {
            SolverMethod::Shooting => spec.solver.shooting.nonlinear.max_iterations = n,
            SolverMethod::Collocation => spec.solver.collocation.max_newton_iterations = n,
        }
    }
    Ok(spec)
}

/// Rejects an output path that exists and is not a directory, before any work is done.
fn check_out(out: Option<&Path>) -> Result<(), Failure> {
    match out {
        Some(dir) if dir.exists() && !dir.is_dir() => Err(Failure::Input(format!(
            "--out {} exists and is not a directory",
            dir.display()
        ))),
        _ => Ok(()),
    }
}

/// Runs `$body` with `$p` bound to the typed problem of either case.
macro_rules! on_case {
    ($problem:expr, $p:ident => $body:expr) => {
        match $problem {
            CaseProblem::MassSpring($p) => $body,
            CaseProblem::FlexibleLink($p) => $body,
            CaseProblem::Equations($p) => $body,
        }
    };
}

// ---------------------------------------------------------------------------------------------
// Solving
// ---------------------------------------------------------------------------------------------

/// A solve's result: the plan (or the last iterate) and how it was reached.
struct Planned {
    /// The plan, or the last iterate when not converged.
    plan: Solution,
    /// The nominal plan the robust chain started from.
    nominal: Option<Solution>,
    /// The σ-continuation path of the robust chain.
    path: Vec<ContinuationRecord>,
    /// Whether the whole chain converged.
    converged: bool,
    /// What did not converge, when something did not.
    failure: Option<String>,
    /// How the plan was reached.
    route: &'static str,
    /// Wall time.
    seconds: f64,
}

fn direct_solve<P: Plant>(
    problem: &Problem<P>,
    solver: &Solver,
    guess: &Guess,
) -> Result<Solution, Error> {
    Ok(match solver {
        Solver::Shooting(s) => s.solve(problem, guess)?,
        Solver::Collocation(c) => c.solve(problem, guess)?,
    })
}

/// Solves `problem`: from `guess` directly; else nominal problems and collocation directly from
/// the default guess; else the shooting chain nominal → σ-continuation → robust.
fn plan<P: Plant + Clone>(
    problem: &Problem<P>,
    solver: &Solver,
    robust: &RobustOptions,
    guess: Option<&Solution>,
) -> Result<Planned, Error> {
    let start = Instant::now();
    let single = |plan: Solution, route| {
        let converged = plan.converged();
        Planned {
            failure: (!converged).then(|| {
                format!(
                    "the solve did not converge: {} (residual {:.3e})",
                    plan.termination, plan.residual_norm
                )
            }),
            plan,
            nominal: None,
            path: Vec::new(),
            converged,
            route,
            seconds: start.elapsed().as_secs_f64(),
        }
    };
    if let Some(g) = guess {
        return Ok(single(
            direct_solve(problem, solver, &Guess::Solution(g))?,
            "direct solve from the given guess",
        ));
    }
    let shooting = match solver {
        Solver::Shooting(s) if !problem.desensitized_names().is_empty() => s,
        _ => {
            return Ok(single(
                direct_solve(problem, solver, &Guess::Default)?,
                "direct solve from the default guess",
            ));
        }
    };
    let route = "nominal solve, then σ-continuation of S(tf) to 0";
    // The failing stage's own error decides what is reported.
    let chain = solve_robust(problem, shooting, robust).map_err(|e| match e {
        Error::Robust(r) => r.into_stage_error(),
        e => e,
    });
    match chain {
        Ok(chain) => {
            let converged = chain.robust.converged();
            Ok(Planned {
                failure: (!converged).then(|| "the robust solve did not converge".to_string()),
                plan: chain.robust,
                nominal: Some(chain.nominal),
                path: chain.path,
                converged,
                route,
                seconds: start.elapsed().as_secs_f64(),
            })
        }
        Err(Error::NotConverged {
            stage,
            termination,
            residual_norm,
            last,
        }) => Ok(Planned {
            plan: *last,
            nominal: None,
            path: Vec::new(),
            converged: false,
            failure: Some(format!(
                "the {stage} did not converge: {termination} (residual {residual_norm:.3e})"
            )),
            route,
            seconds: start.elapsed().as_secs_f64(),
        }),
        Err(Error::Continuation(e)) => match e.last_good() {
            Some(last) => Ok(Planned {
                plan: last.clone(),
                nominal: None,
                path: Vec::new(),
                converged: false,
                failure: Some(format!("the robust solve did not converge: {e}")),
                route,
                seconds: start.elapsed().as_secs_f64(),
            }),
            None => Err(Error::Continuation(e)),
        },
        Err(e) => Err(e),
    }
}

/// The problem whose Hamiltonian state `plan` carries: `problem` itself, or its nominal
/// problem for the last iterate of a failed nominal stage; `None` when neither fits.
fn problem_of<'a, P: Plant + Clone>(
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
fn control_at<P: Plant>(problem: Option<&Problem<P>>, plan: &Solution, t: f64) -> Vec<f64> {
    problem
        .and_then(|p| plan.control(p, t).ok())
        .map_or_else(|| vec![f64::NAN; plan.controls], |u| u.as_slice().to_vec())
}

/// The report of a solve, as JSON.
fn report<P: Plant + Clone>(problem: &Problem<P>, case: &str, planned: &Planned) -> Value {
    let plan = &planned.plan;
    let problem = problem_of(problem, plan);
    json!({
        "case": case,
        "desensitized": plan.desensitized,
        "converged": planned.converged,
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
    })
}

/// The plan sampled at 401 times: `t`, the states, the controls.
fn trajectory_csv<P: Plant + Clone>(problem: &Problem<P>, plan: &Solution) -> String {
    let plant = problem.plant();
    let problem = problem_of(problem, plan);
    let mut text = String::from("t");
    for name in plant.state_names().iter().chain(&plant.control_names()) {
        let _ = write!(text, ",{name}");
    }
    text.push('\n');
    let samples = 400;
    for i in 0..=samples {
        let t = plan.t0 + (plan.tf - plan.t0) * i as f64 / samples as f64;
        let _ = write!(text, "{t}");
        for v in plan
            .state(t)
            .iter()
            .chain(&control_at(problem.as_deref(), plan, t))
        {
            let _ = write!(text, ",{v}");
        }
        text.push('\n');
    }
    text
}

pub(crate) fn json_bytes(value: &impl serde::Serialize) -> Vec<u8> {
    serde_json::to_vec_pretty(value).unwrap_or_default()
}

fn solution_bytes(s: &Solution) -> Result<Vec<u8>, Failure> {
    s.to_json()
        .map(String::into_bytes)
        .map_err(|e| Failure::Solve(format!("cannot serialize the solution: {e}")))
}

fn print_summary(label: &str, planned: &Planned, u0: &[f64]) {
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
}

fn solve_command(args: &SolveArgs) -> Result<(), Failure> {
    check_out(args.out.as_deref())?;
    if exact::requested(&args.problem) {
        return exact::solve(args);
    }
    let spec = problem_file(&args.problem, None)?;
    let built = spec.build()?;
    let guess = args.guess.as_deref().map(load_solution).transpose()?;
    let BuiltProblem {
        problem,
        solver,
        robust,
    } = &built;
    let case = spec.plant.label();
    let complete = spec.completed()?;
    on_case!(problem, p => {
        let planned = plan(p, solver, robust, guess.as_ref())?;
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
        if let Some(dir) = &args.out {
            let mut out = Output::new(dir);
            out.stage("problem.json", complete.to_json().as_bytes())?;
            out.stage("solution.json", &solution_bytes(&planned.plan)?)?;
            if let Some(n) = &planned.nominal {
                out.stage("nominal.json", &solution_bytes(n)?)?;
            }
            out.stage("report.json", &json_bytes(&report(p, case, &planned)))?;
            out.stage("trajectory.csv", trajectory_csv(p, &planned.plan).as_bytes())?;
            out.commit()?;
            println!("results in {}", dir.display());
        }
        match planned.failure {
            Some(f) if !planned.converged => Err(Failure::Solve(match &args.out {
                Some(dir) => format!("{f}; last iterate and report in {}", dir.display()),
                None => f,
            })),
            _ => Ok(()),
        }
    })
}

// ---------------------------------------------------------------------------------------------
// Residual vibration
// ---------------------------------------------------------------------------------------------

/// The output whose residual vibration is measured ([`ProblemFile::response_output`]).
fn response_output(spec: &ProblemFile) -> Result<ResponseOutput, Failure> {
    spec.response_output()
        .map_err(|e| Failure::from(ProblemError::from(e)))
}

fn window_length(spec: &ProblemFile, window: Option<f64>) -> Result<f64, Failure> {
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
fn residual_of<P: Plant + Clone>(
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

/// Residual vibration of `plan` at every parameter vector of the sweep, in parallel.
fn sweep_plan<P: Plant + Clone + Send>(
    problem: &Problem<P>,
    plan: &Solution,
    index: usize,
    values: &[f64],
    window: &ResidualWindow,
) -> Result<Vec<ResidualVibration>, AnalysisError> {
    let ev = FeedForward::from_plan(problem, plan, &IntegratorOptions::default())?;
    sweep(&ev, index, values, None, |ev, p| {
        let tf = ev.motion_end();
        let trajectory = ev.simulate(p, tf + window.duration)?;
        residual_vibration(&trajectory, tf, p, window)
    })
}

/// A nominal and a robust plan of one problem and their residual vibration over a sweep.
struct Study {
    case: &'static str,
    parameter: String,
    values: Vec<f64>,
    window: f64,
    nominal: Planned,
    robust: Planned,
    nominal_sweep: Vec<ResidualVibration>,
    robust_sweep: Vec<ResidualVibration>,
    summary: Value,
}

/// The sweep values: `points` equally spaced from `from` to `to`, each checked as a value of
/// `parameter` in `spec`.
fn sweep_values(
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
    if points == 0 {
        return Err(Failure::Input("--points must be at least 1".into()));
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
fn plan_and_sweep(
    built: &BuiltProblem,
    case: &str,
    index: usize,
    values: &[f64],
    window: &ResidualWindow,
) -> Result<(Planned, Vec<ResidualVibration>, Value), Failure> {
    on_case!(&built.problem, p => {
        let planned = plan(p, &built.solver, &built.robust, None)?;
        let report = report(p, case, &planned);
        if !planned.converged {
            return Ok((planned, Vec::new(), report));
        }
        let rows = sweep_plan(p, &planned.plan, index, values, window)?;
        Ok((planned, rows, report))
    })
}

/// Solves the nominal and the robust plan of `spec` and sweeps both.
fn study(
    spec: &ProblemFile,
    parameter: Option<&str>,
    from: Option<f64>,
    to: Option<f64>,
    points: usize,
    window: Option<f64>,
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
    let run = |built: &BuiltProblem| plan_and_sweep(built, case, index, &values, &residual_window);
    let (nominal, nominal_sweep, nominal_report) = run(&nominal_built)?;
    let (robust, robust_sweep, robust_report) = run(&robust_built)?;
    let peaks = |rows: &[ResidualVibration]| rows.iter().map(|r| r.peak).collect::<Vec<_>>();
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

    fn failure(&self) -> Option<String> {
        [&self.nominal, &self.robust]
            .iter()
            .find_map(|p| p.failure.clone().filter(|_| !p.converged))
    }

    fn csv(&self) -> String {
        let mut text = format!(
            "{},nominal_peak,nominal_rms,robust_peak,robust_rms\n",
            self.parameter
        );
        let nan = ResidualVibration {
            peak: f64::NAN,
            rms: f64::NAN,
        };
        for (i, v) in self.values.iter().enumerate() {
            let n = self.nominal_sweep.get(i).unwrap_or(&nan);
            let r = self.robust_sweep.get(i).unwrap_or(&nan);
            let _ = writeln!(text, "{v},{},{},{},{}", n.peak, n.rms, r.peak, r.rms);
        }
        text
    }

    fn print(&self) {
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
                self.values[i], self.nominal_sweep[i].peak, self.robust_sweep[i].peak
            );
        }
    }

    /// Stages the study's files into `out` under `prefix`.
    fn stage(&self, out: &mut Output, prefix: &str) -> Result<(), Failure> {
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

fn sweep_command(args: &SweepArgs) -> Result<(), Failure> {
    check_out(args.out.as_deref())?;
    if exact::requested(&args.problem) {
        return sweep_exact(args);
    }
    let spec = problem_file(&args.problem, None)?;
    let result = study(
        &spec,
        args.parameter.as_deref(),
        args.from,
        args.to,
        args.points,
        args.window,
    )?;
    result.print();
    if let Some(dir) = &args.out {
        let mut out = Output::new(dir);
        out.stage("problem.json", spec.to_json().as_bytes())?;
        result.stage(&mut out, "")?;
        out.commit()?;
        println!("results in {}", dir.display());
    }
    match result.failure() {
        Some(f) => Err(Failure::Solve(f)),
        None => Ok(()),
    }
}

/// `sweep --friction exact`: the peak residual of the exact nominal and robust plans against
/// `c` on the stick–slip plant.
fn sweep_exact(args: &SweepArgs) -> Result<(), Failure> {
    let options = exact::options(&args.problem)?;
    if let Some(p) = args.parameter.as_deref().filter(|p| *p != "c") {
        return Err(Failure::Input(format!(
            "--friction exact sweeps the link stiffness c only, not {p:?}"
        )));
    }
    exact::check_window(args.window)?;
    let spec = ProblemFile::for_case(Case::FlexibleLink);
    let values = sweep_values(&spec, "c", args.from, args.to, args.points)?;
    let nominal = exact::plan(&options, false)?;
    println!("{}", exact::summary_line(&nominal));
    let nominal_peaks = exact::sweep_peaks(&nominal.plan, &values)?;
    let robust = exact::plan(&options, true)?;
    println!("{}", exact::summary_line(&robust));
    let robust_peaks = if robust.converged {
        exact::sweep_peaks(&robust.plan, &values)?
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
    if let Some(dir) = &args.out {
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
        let mut out = Output::new(dir);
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
        out.commit()?;
        println!("results in {}", dir.display());
    }
    match robust.failure.filter(|_| !robust.converged) {
        Some(f) => Err(Failure::Solve(format!(
            "{f}; the robust plan was not swept"
        ))),
        None => Ok(()),
    }
}

// ---------------------------------------------------------------------------------------------
// Simulation of a saved plan
// ---------------------------------------------------------------------------------------------

fn simulate_command(args: &SimulateArgs) -> Result<(), Failure> {
    check_out(args.out.as_deref())?;
    let plan = load_solution(&args.plan)?;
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
    let mut perturbed = spec.clone();
    for (name, value) in &args.perturb {
        perturbed.plant.parameters.insert(name.clone(), *value);
    }
    let parameters = perturbed.parameter_values()?;
    let window = ResidualWindow {
        output: response_output(&spec)?,
        duration: window_length(&spec, args.window)?,
    };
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
    let perturbations: Vec<String> = args
        .perturb
        .iter()
        .map(|(n, v)| format!("{n} = {v}"))
        .collect();
    println!(
        "{case} plan ({}) on the plant with {}: residual vibration over {} s after tf: peak {:.6e}, RMS {:.6e}",
        if plan.desensitized.is_empty() {
            "nominal".to_string()
        } else {
            format!("desensitized w.r.t. {}", plan.desensitized.join(", "))
        },
        if perturbations.is_empty() {
            "nominal parameters".to_string()
        } else {
            perturbations.join(", ")
        },
        window.duration,
        residual.peak,
        residual.rms
    );
    if let Some(dir) = &args.out {
        let mut csv = String::from("t");
        for name in &names {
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
        let tf = plan.tf;
        let summary = json!({
            "case": case,
            "plan": args.plan.display().to_string(),
            "desensitized": plan.desensitized,
            "parameter_names": spec.parameter_names(),
            "parameters": parameters,
            "window_s": window.duration,
            "peak": residual.peak,
            "rms": residual.rms,
            "state_at_tf": trajectory.state(tf).as_slice(),
        });
        let mut out = Output::new(dir);
        out.stage("simulation.csv", csv.as_bytes())?;
        out.stage("residual.json", &json_bytes(&summary))?;
        out.commit()?;
        println!("results in {}", dir.display());
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// The paper
// ---------------------------------------------------------------------------------------------

fn reproduce_command(args: &ReproduceArgs) -> Result<(), Failure> {
    if args.points == 0 {
        return Err(Failure::Input("--points must be at least 1".into()));
    }
    check_out(Some(&args.out))?;
    let start = Instant::now();
    let mut sections = serde_json::Map::new();
    let mut out = Output::new(&args.out);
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
        let result = study(&spec, None, None, None, args.points, None)?;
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
    out.commit()?;
    println!(
        "done in {:.1} s; results in {}",
        start.elapsed().as_secs_f64(),
        args.out.display()
    );
    if failures.is_empty() {
        Ok(())
    } else {
        Err(Failure::Solve(failures.join("; ")))
    }
}

/// Test case II of `reproduce`: the nominal and the robust plan with exact friction
/// ([`exact::plan`]), both swept on the stick–slip plant. `spec` supplies the problem file that
/// is written beside them (the planners build their own arc problems).
fn reproduce_flexible_link(
    spec: &ProblemFile,
    points: usize,
    out: &mut Output,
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
