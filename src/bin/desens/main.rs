//! `desens`: the command-line tool (see `desens --help`).
//!
//! | module | what it is for |
//! |---|---|
//! | `args` | the clap definitions: every subcommand and option with its help |
//! | `output` | all-or-nothing writing of result files |
//! | `commands` | one file per subcommand (`solve`, `sweep`, `simulate`, `reproduce`) |
//! | `exact` | `--friction exact`: test case II with exact friction |
//! | `friction_file` | problem files with an exact `friction` block: `solve` and `simulate` |
//! | `main` (here) | the exit status |
//!
//! Exit status (docs/cli.md says what each leaves on disk): 0 on success, the results
//! replacing `--out DIR` as a whole; 1 when a solve does not converge, breaks down numerically
//! or reaches `--time-limit`, after writing its last iterate and a report to `DIR/failed/`
//! (the rest of `DIR` is kept); 2 for bad arguments or bad files, with a one-line message on
//! stderr and nothing written; `128 + N` when ended by signal N (`DIR` is kept).

mod args;
mod commands;
mod exact;
mod friction_file;
mod output;

use args::{Cli, Command};
use clap::Parser;
use desens::analysis::AnalysisError;
use desens::error::{Error, FileError, ProblemError, ShootingError};
use std::process::ExitCode;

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
    pub(crate) fn message(&self) -> &str {
        match self {
            Failure::Input(m) | Failure::Solve(m) => m,
        }
    }
}

impl From<Error> for Failure {
    fn from(e: Error) -> Self {
        if e.is_input() {
            Failure::Input(e.to_string())
        } else {
            Failure::Solve(format!("{e}{}", hint(&e)))
        }
    }
}

/// What to try after a numerical failure of the plant's integration.
fn hint(e: &Error) -> &'static str {
    let integration = matches!(
        e,
        Error::Integration(_) | Error::Shooting(ShootingError::Integration { .. })
    );
    if integration {
        " (hint: a stiff plant needs --integrator bdf and more --nodes; a runaway plant, whose \
         state grows without bound, a shorter or longer horizon --tf)"
    } else {
        ""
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
    output::install_signal_handlers();
    let result = match cli.command {
        Command::Solve(a) => commands::solve::solve_command(&a),
        Command::Sweep(a) => commands::sweep::sweep_command(&a),
        Command::Simulate(a) => commands::simulate::simulate_command(&a),
        Command::Reproduce(a) => commands::reproduce::reproduce_command(&a),
        Command::Schema => {
            println!(
                "{}",
                String::from_utf8_lossy(&commands::solve::json_bytes(
                    &desens::problem_file::json_schema()
                ))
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
