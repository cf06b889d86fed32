//! The subcommands, one file each, and what they share: turning arguments into a
//! [`ProblemFile`] and the output checks.
//!
//! | module | command |
//! |---|---|
//! | [`solve`] | `desens solve`: a plan, its report and trajectory |
//! | [`sweep`] | `desens sweep`: residual vibration of the nominal and robust plans |
//! | [`simulate`] | `desens simulate`: a saved plan on a perturbed plant |
//! | [`reproduce`] | `desens reproduce`: the paper's results |

pub(crate) mod reproduce;
pub(crate) mod simulate;
pub(crate) mod solve;
pub(crate) mod sweep;

use crate::Failure;
use crate::args::{FrictionArg, IntegratorArg, ProblemArgs, SolverArg};
use crate::output::{Target, check_manifest};
use desens::integrate::Method;
use desens::nonlinear::{ProgressEvent, ProgressHook};
use desens::problem_file::{
    Case, FrictionSpec, PlantFriction, ProblemFile, SolverMethod, load_solution_capped,
};
use desens::solution::Solution;
use std::io::IsTerminal as _;
use std::path::Path;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// Largest `--points` of a sweep.
pub(crate) const MAX_POINTS: usize = 100_000;

/// Largest `--max-iterations`.
pub(crate) const MAX_ITERATIONS: u64 = 1_000_000;

/// Bytes of `--max-input-mib`.
pub(crate) fn input_cap(args: &ProblemArgs) -> u64 {
    args.max_input_mib.saturating_mul(1024 * 1024)
}

/// The problem file the arguments describe: `--problem`, else `--case`, else `fallback` (a
/// problem.json next to a plan), with the overrides applied.
pub(crate) fn problem_file(
    args: &ProblemArgs,
    fallback: Option<&Path>,
) -> Result<ProblemFile, Failure> {
    let mut spec = match (&args.problem, args.case) {
        (Some(path), _) => ProblemFile::load_capped(path, input_cap(args))?,
        (None, Some(case)) => ProblemFile::for_case(case.into()),
        (None, None) => match fallback {
            Some(path) if path.is_file() => {
                // A problem.json beside a plan must be the one written with it.
                check_manifest(path)?;
                ProblemFile::load_capped(path, input_cap(args))?
            }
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
            Some(Case::FlexibleLink) => Some(spec.plant.smoothed_friction().unwrap_or_default()),
            _ => spec.plant.smoothed_friction(),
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
        spec.plant.friction = Some(PlantFriction::Smoothed(if sqrt {
            FrictionSpec::Sqrt { eps }
        } else {
            FrictionSpec::Tanh { eps }
        }));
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
        if n > MAX_ITERATIONS {
            return Err(Failure::Input(format!(
                "--max-iterations {n} exceeds the limit of {MAX_ITERATIONS}"
            )));
        }
        match spec.solver.method {
            SolverMethod::Shooting => spec.solver.shooting.nonlinear.max_iterations = n,
            SolverMethod::Collocation => spec.solver.collocation.max_newton_iterations = n,
        }
    }
    Ok(spec)
}

/// Rejects an output path that exists and is not a directory, before any work is done.
pub(crate) fn check_out(out: Option<&Path>) -> Result<(), Failure> {
    match out {
        Some(dir) if dir.exists() && !dir.is_dir() => Err(Failure::Input(format!(
            "--out {} exists and is not a directory",
            dir.display()
        ))),
        _ => Ok(()),
    }
}

/// Locks `--out` and checks that it can be written, before any solving ([`Target::prepare`]).
pub(crate) fn prepare_out(out: Option<&Path>) -> Result<Option<Target>, Failure> {
    out.map(|dir| Target::prepare(dir).map_err(|e| Failure::Input(format!("--out: {e}"))))
        .transpose()
}

/// A saved solution for `--guess` or `--plan`: read with the input cap, checked against its
/// folder's manifest when there is one. Returns the plan and the manifest's status.
pub(crate) fn load_plan(
    path: &Path,
    args: &ProblemArgs,
) -> Result<(Solution, Option<String>), Failure> {
    let status = check_manifest(path)?;
    Ok((load_solution_capped(path, input_cap(args))?, status))
}

/// The run's deadline: `--time-limit`, else the problem file's `solver.time_limit`.
pub(crate) fn deadline(
    args: &ProblemArgs,
    spec: Option<&ProblemFile>,
) -> Result<Option<Instant>, Failure> {
    let limit = args
        .time_limit
        .or_else(|| spec.and_then(|s| s.solver.time_limit));
    match limit {
        None => Ok(None),
        Some(s) if s.is_finite() && s > 0.0 && s < 1e9 => {
            Ok(Some(Instant::now() + Duration::from_secs_f64(s)))
        }
        Some(s) => Err(Failure::Input(format!(
            "the time limit must be positive and below 1e9 s, found {}",
            desens::error::num(s)
        ))),
    }
}

/// True once `deadline` has passed.
pub(crate) fn expired(deadline: Option<Instant>) -> bool {
    deadline.is_some_and(|d| Instant::now() >= d)
}

/// Progress lines on stderr: `desens: <stage>: <what>`.
#[derive(Clone, Copy)]
pub(crate) struct Progress(pub(crate) bool);

/// Least time between two Newton-iteration lines of one solve.
const ITERATION_LINE_INTERVAL: Duration = Duration::from_millis(500);

impl Progress {
    /// On with `--progress`, or when stderr is a terminal; off with `--quiet`.
    pub(crate) fn new(args: &ProblemArgs) -> Self {
        Self(!args.quiet && (args.progress || std::io::stderr().is_terminal()))
    }

    /// Prints one line when enabled.
    pub(crate) fn line(self, text: std::fmt::Arguments<'_>) {
        if self.0 {
            eprintln!("desens: {text}");
        }
    }

    /// The live progress of the solvers, when enabled: every continuation step, and a Newton
    /// iteration at most every 0.5 s, each line naming the current stage (`stage` until the
    /// solver names another).
    pub(crate) fn hook(self, stage: &'static str) -> Option<ProgressHook> {
        if !self.0 {
            return None;
        }
        let state = Mutex::new((stage, None::<Instant>));
        Some(ProgressHook::new(move |event| {
            let Ok(mut state) = state.lock() else {
                return;
            };
            match event {
                ProgressEvent::Stage(name) => {
                    state.0 = name;
                    state.1 = None;
                    eprintln!("desens: {name}");
                }
                ProgressEvent::Iteration(r) => {
                    let now = Instant::now();
                    if state.1.is_none_or(|t| now >= t + ITERATION_LINE_INTERVAL) {
                        state.1 = Some(now);
                        eprintln!(
                            "desens: {}: Newton iteration {}, residual {:.3e}",
                            state.0, r.iteration, r.residual_norm
                        );
                    }
                }
                ProgressEvent::Continuation {
                    parameter,
                    value,
                    accepted,
                    iterations,
                    residual_norm,
                } => {
                    eprintln!(
                        "desens: {}: {parameter} = {value:.6} {}, {iterations} Newton iterations, residual {residual_norm:.3e}",
                        state.0,
                        if *accepted { "accepted" } else { "rejected" },
                    );
                }
                _ => {}
            }
        }))
    }
}

/// Runs `$body` with `$p` bound to the typed problem of either case.
macro_rules! on_case {
    ($problem:expr, $p:ident => $body:expr) => {
        match $problem {
            desens::problem_file::CaseProblem::MassSpring($p) => $body,
            desens::problem_file::CaseProblem::FlexibleLink($p) => $body,
            desens::problem_file::CaseProblem::Equations($p) => $body,
        }
    };
}
pub(crate) use on_case;
