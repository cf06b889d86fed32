//! The command line: every subcommand and option, documented for `--help`.

use clap::{Args, Parser, Subcommand, ValueEnum};
use desens::problem_file::{BoundarySpec, Case};
use std::path::PathBuf;

/// Robust trajectory planning by desensitized optimal control (indirect method, PMP).
///
/// Plans rest-to-rest motions of the paper's built-in plants, nominally or robustly
/// (sensitivities of the uncertain parameters driven to zero at both ends), and measures the
/// residual vibration of a plan on perturbed plants.
///
/// Exit status: 0 on success (the results replace --out DIR as a whole); 1 when a solve does
/// not converge, breaks down numerically or reaches --time-limit (its last iterate and a report
/// go to DIR/failed/, the rest of DIR is kept); 2 for bad arguments or bad files (nothing is
/// written); 128 + N when ended by signal N (DIR is kept). See docs/cli.md.
#[derive(Debug, Parser)]
#[command(name = "desens", version)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Solve the optimal-control problem of a built-in case or a problem file: the nominal plan,
    /// or with --robust the desensitized one. Writes problem.json, solution.json,
    /// report.json, trajectory.csv and manifest.json to --out (a failed solve: its last
    /// iterate as last_iterate.json with the report to --out/failed/). With --friction exact
    /// (flexible link): report.json (cost, arcs, residual, mode check) and trajectory.csv.
    Solve(SolveArgs),
    /// Residual vibration of the nominal and the robust plan against one plant parameter
    /// (peak and RMS of the case's output over a window after tf). Writes sweep.csv and
    /// sweep.json to --out. With --friction exact: the peak of |Γ|/c after tf on the
    /// stick–slip plant against c.
    Sweep(SweepArgs),
    /// Feed a saved plan (a solution.json written by `solve`) forward to a plant with perturbed
    /// parameters and report its residual vibration. Writes simulation.csv and residual.json to
    /// --out.
    Simulate(SimulateArgs),
    /// Reproduce the paper: nominal and robust plans of both test cases and their residual
    /// vibration sweeps, with summary.json. Test case II: the nominal plan with exact friction
    /// (swept on the stick–slip plant) and the robust plan with smoothed tanh friction (swept
    /// on the smoothed plant), each labelled in the output.
    Reproduce(ReproduceArgs),
    /// Print the JSON Schema of problem files (derived from the serde types), for editors to
    /// validate and complete them.
    Schema,
}

/// Built-in cases.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum CaseArg {
    /// Test case I: the Duffing spring–mass, m q'' = -k q - k q³ + u.
    MassSpring,
    /// Test case II: the flexible link on a geared motor with smoothed Coulomb friction.
    FlexibleLink,
}

impl From<CaseArg> for Case {
    fn from(c: CaseArg) -> Self {
        match c {
            CaseArg::MassSpring => Case::MassSpring,
            CaseArg::FlexibleLink => Case::FlexibleLink,
        }
    }
}

/// Solution methods.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum SolverArg {
    /// Multiple shooting; a robust plan is reached from the nominal one by continuation.
    Shooting,
    /// Lobatto IIIA collocation with mesh refinement, solving the robust problem directly.
    Collocation,
}

/// Integrators.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum IntegratorArg {
    /// Explicit Tsitouras 5(4) Runge–Kutta (non-stiff).
    Tsit45,
    /// Variable-order BDF (stiff).
    Bdf,
    /// ESDIRK 3(4) (stiff).
    Esdirk34,
    /// TR-BDF2 (stiff).
    TrBdf2,
}

/// Friction models of the flexible link.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum FrictionArg {
    /// Smoothed: tanh(θm'/ε).
    Tanh,
    /// Smoothed: θm'/√(θm'² + ε²).
    Sqrt,
    /// Exact sign(θm') with stiction: plans are sequences of sliding arcs and rest, solved
    /// as multi-arc problems with the switching times as unknowns, and evaluated on the
    /// event-driven stick–slip plant. Only the built-in test case II (with --tf and --nodes)
    /// is supported; the robust homotopy may stall (exit status 1, last good plan written).
    Exact,
}

/// Which problem, and how to solve it: a built-in case or a problem file, with overrides.
#[derive(Debug, Args)]
pub struct ProblemArgs {
    /// Built-in case (the paper's test cases).
    #[arg(long, value_enum, conflicts_with = "problem")]
    pub case: Option<CaseArg>,
    /// Problem file (JSON): plant and parameters, horizon, boundary conditions, parameters to
    /// desensitize, solver settings. The options below override it.
    #[arg(long, value_name = "FILE")]
    pub problem: Option<PathBuf>,
    /// Plan robustly: desensitize the case's uncertain parameter (k for mass-spring, c for
    /// flexible-link) unless --desensitize or the problem file names others.
    #[arg(long)]
    pub robust: bool,
    /// Desensitize this parameter (repeatable). Replaces the problem file's list.
    #[arg(long, value_name = "NAME")]
    pub desensitize: Vec<String>,
    /// Solution method.
    #[arg(long, value_enum)]
    pub solver: Option<SolverArg>,
    /// Initial time t0 [s] (default 0).
    #[arg(long, value_name = "SECONDS", allow_negative_numbers = true)]
    pub t0: Option<f64>,
    /// Final time tf [s] (default: the case's, 2 s).
    #[arg(long, value_name = "SECONDS", allow_negative_numbers = true)]
    pub tf: Option<f64>,
    /// Set a plant parameter, e.g. `--param k=1.2` (repeatable). mass-spring: k, m;
    /// flexible-link: c, mu_r, m, L, Jm, k, n, v.
    #[arg(short = 'p', long = "param", value_name = "NAME=VALUE", value_parser = parse_assignment)]
    pub params: Vec<(String, f64)>,
    /// Shorthand for --param k=VALUE (the spring stiffness; the motor constant of the
    /// flexible link).
    #[arg(long, value_name = "VALUE", allow_negative_numbers = true)]
    pub k: Option<f64>,
    /// Shorthand for --param m=VALUE (the mass; the tip mass of the flexible link).
    #[arg(long, value_name = "VALUE", allow_negative_numbers = true)]
    pub m: Option<f64>,
    /// Shorthand for --param c=VALUE (the link stiffness of the flexible link).
    #[arg(long, value_name = "VALUE", allow_negative_numbers = true)]
    pub c: Option<f64>,
    /// Initial state x(t0), comma separated, each a number or `free` (e.g. `--x0 0,1`).
    #[arg(
        long,
        value_name = "LIST",
        value_delimiter = ',',
        allow_hyphen_values = true
    )]
    pub x0: Option<Vec<BoundarySpec>>,
    /// Final state x(tf), comma separated, each a number or `free`.
    #[arg(
        long,
        value_name = "LIST",
        value_delimiter = ',',
        allow_hyphen_values = true
    )]
    pub xf: Option<Vec<BoundarySpec>>,
    /// Friction model of the flexible link (default tanh smoothing).
    #[arg(long, value_enum)]
    pub friction: Option<FrictionArg>,
    /// Velocity scale ε of the friction smoothing [rad/s] (default 2: smaller values need
    /// more shooting intervals, or do not converge from the default guess).
    #[arg(long, value_name = "EPS", allow_negative_numbers = true)]
    pub eps: Option<f64>,
    /// Shooting intervals, or initial collocation mesh intervals (default 4 and 10).
    #[arg(long, value_name = "N")]
    pub nodes: Option<usize>,
    /// Integrator of the shooting method.
    #[arg(long, value_enum)]
    pub integrator: Option<IntegratorArg>,
    /// Tolerance: of ‖residual‖∞ for shooting (default 1e-10), of the RMS collocation
    /// residual for collocation (default 1e-8).
    #[arg(long, value_name = "TOL", allow_negative_numbers = true)]
    pub tolerance: Option<f64>,
    /// Newton iterations per solve (shooting default 50, collocation default 20 per mesh;
    /// at most 1000000).
    #[arg(long, value_name = "N")]
    pub max_iterations: Option<u64>,
    /// Wall-clock limit of the run [s] (overrides the problem file's `solver.time_limit`).
    /// Checked in every Newton iteration and line-search trial, before each shooting interval's
    /// integration, between continuation steps and before each sweep point; when it passes, the
    /// run ends with status 1 and the last iterate is written to DIR/failed/.
    #[arg(long, value_name = "SECONDS")]
    pub time_limit: Option<f64>,
    /// Largest input file (--problem, --guess, --plan) read [MiB] (default 256).
    #[arg(long, value_name = "MIB", default_value_t = 256)]
    pub max_input_mib: u64,
    /// Live progress lines on stderr (stage, σ, Newton iteration, residual). On by default
    /// when stderr is a terminal.
    #[arg(long, conflicts_with = "quiet")]
    pub progress: bool,
    /// No progress lines, even when stderr is a terminal.
    #[arg(long)]
    pub quiet: bool,
}

/// Options of `solve`.
#[derive(Debug, Args)]
pub struct SolveArgs {
    /// The problem.
    #[command(flatten)]
    pub problem: ProblemArgs,
    /// Warm start from a saved solution (solution.json) of the same problem; solved directly,
    /// without the nominal-to-robust continuation.
    #[arg(long, value_name = "FILE")]
    pub guess: Option<PathBuf>,
    /// Directory for the results (created if needed). Without it, only the summary is
    /// printed.
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Also a plan robust over an interval of one parameter, e.g. `--range k=0.6:1.4`, planned
    /// after the first-order plan of that parameter (desensitized when nothing else is).
    /// Overrides the file's `range`.
    #[arg(long, value_name = "NAME=LO:HI", value_parser = parse_range)]
    pub range: Option<(String, f64, f64)>,
    /// Sample points (copies) of the range plan, 1 to 16 (default 5).
    #[arg(long, value_name = "N")]
    pub points: Option<usize>,
    /// The kind of range plan (default minimax).
    #[arg(long, value_enum)]
    pub range_kind: Option<RangeKindArg>,
    /// A tolerable worst-case residual over the range: the least-effort range plan meeting it
    /// on the grid (instead of the most robust one within the first-order plan's effort).
    #[arg(long, value_name = "V", allow_negative_numbers = true)]
    pub limit: Option<f64>,
}

/// Kinds of range plan.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum RangeKindArg {
    /// Smooth maximum (p = 8) of the residual energy of copies at the Chebyshev points.
    Minimax,
    /// Mean residual energy of copies at the Gauss–Legendre points.
    MultiModel,
    /// Second-order desensitization, S(tf) = d²x/dη²(tf) = 0.
    SecondOrder,
}

/// Options of `sweep`.
#[derive(Debug, Args)]
pub struct SweepArgs {
    /// The problem. Both its nominal plan and its robust plan (desensitized as for --robust)
    /// are solved and swept.
    #[command(flatten)]
    pub problem: ProblemArgs,
    /// The plant parameter to sweep (default: the case's uncertain parameter, k or c).
    #[arg(long, value_name = "NAME")]
    pub parameter: Option<String>,
    /// First value (default 0.3 × nominal).
    #[arg(long, value_name = "VALUE", allow_negative_numbers = true)]
    pub from: Option<f64>,
    /// Last value (default 1.7 × nominal).
    #[arg(long, value_name = "VALUE", allow_negative_numbers = true)]
    pub to: Option<f64>,
    /// Number of equally spaced values, from 1 to 100000 (default 141).
    #[arg(long, value_name = "N", default_value_t = 141)]
    pub points: usize,
    /// Length of the window after tf in which the residual vibration is measured [s]
    /// (default: 15 s for mass-spring, 5 s for flexible-link).
    #[arg(long, value_name = "SECONDS", allow_negative_numbers = true)]
    pub window: Option<f64>,
    /// Directory for the results (created if needed).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
}

/// Options of `simulate`.
#[derive(Debug, Args)]
pub struct SimulateArgs {
    /// The saved plan (a solution.json written by `solve --out`).
    #[arg(long, value_name = "FILE")]
    pub plan: PathBuf,
    /// The problem the plan solves: --case or --problem with the same overrides as for
    /// `solve`; by default the problem.json next to the plan. The horizon and the
    /// desensitized parameters are taken from the plan.
    #[command(flatten)]
    pub problem: ProblemArgs,
    /// A parameter of the simulated plant, off its nominal value, e.g. `--perturb k=1.4`
    /// (repeatable).
    #[arg(long, value_name = "NAME=VALUE", value_parser = parse_assignment)]
    pub perturb: Vec<(String, f64)>,
    /// Length of the window after tf in which the residual vibration is measured [s]
    /// (default: 15 s for mass-spring, 5 s for flexible-link).
    #[arg(long, value_name = "SECONDS", allow_negative_numbers = true)]
    pub window: Option<f64>,
    /// Simulate a plan that did not converge (a last iterate, or a plan whose folder's
    /// manifest says failed). The result then says `"converged": false`.
    #[arg(long)]
    pub allow_unconverged: bool,
    /// Directory for the results (created if needed).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
}

/// Options of `reproduce`.
#[derive(Debug, Args)]
pub struct ReproduceArgs {
    /// Directory for the results: mass_spring/, flexible_link/ and summary.json.
    #[arg(long, value_name = "DIR", default_value = "results/cli")]
    pub out: PathBuf,
    /// Points of each residual-vibration sweep, from 1 to 100000.
    #[arg(long, value_name = "N", default_value_t = 141)]
    pub points: usize,
}

/// Parses `NAME=VALUE` with a number as the value.
fn parse_range(s: &str) -> Result<(String, f64, f64), String> {
    let (name, interval) = s
        .split_once('=')
        .ok_or_else(|| format!("expected NAME=LO:HI, found {s:?}"))?;
    let name = name.trim();
    if name.is_empty() {
        return Err(format!("missing parameter name in {s:?}"));
    }
    let (lo, hi) = interval
        .split_once(':')
        .ok_or_else(|| format!("expected NAME=LO:HI, found {s:?}"))?;
    let number = |v: &str| {
        v.trim()
            .parse::<f64>()
            .map_err(|_| format!("{:?} is not a number", v.trim()))
    };
    Ok((name.to_string(), number(lo)?, number(hi)?))
}

fn parse_assignment(s: &str) -> Result<(String, f64), String> {
    let (name, value) = s
        .split_once('=')
        .ok_or_else(|| format!("expected NAME=VALUE, found {s:?}"))?;
    let name = name.trim();
    if name.is_empty() {
        return Err(format!("missing parameter name in {s:?}"));
    }
    let value: f64 = value
        .trim()
        .parse()
        .map_err(|_| format!("{:?} is not a number", value.trim()))?;
    Ok((name.to_string(), value))
}
