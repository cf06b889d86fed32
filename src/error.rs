//! Typed errors, one enum per layer, joined in [`Error`].
//!
//! Outcomes are not errors: a Newton solve that stops at its iteration limit returns a solution
//! whose [`crate::solution::Termination`] says so. Errors are reserved for invalid input and
//! numerical breakdown, and every variant carries the context needed to act on it.

use serde::{Deserialize, Serialize};

pub use crate::collocation::CollocationError;
pub use crate::continuation::ContinuationError;
pub use crate::format::num;
pub use crate::integrate::IntegrationError;
pub use crate::nonlinear::NonlinearError;
pub use crate::pmp::PmpError;
pub use crate::problem::ProblemError;
pub use crate::shooting::ShootingError;
pub use crate::simulate::SimulationError;

/// Failures to read, parse or write a file: a problem file, a saved solution, an output
/// (the I/O layer). Every variant names the file.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum FileError {
    /// The file could not be read.
    #[error("cannot read {path}: {source}")]
    Read {
        /// The file.
        path: String,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// The file is larger than the reader's cap (or endless, like `/dev/zero`).
    #[error("{path} is larger than the input limit of {max_bytes} bytes")]
    TooLarge {
        /// The file.
        path: String,
        /// The cap.
        max_bytes: u64,
    },
    /// The file could not be written (or renamed into place).
    #[error("cannot write {path}: {source}")]
    Write {
        /// The file.
        path: String,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// The file is not valid JSON, or does not have the expected shape: an unknown field, a
    /// wrong type, a missing field. `field` is the path of the offending field, e.g.
    /// `solver.shooting.nonlinear.tolerance` (`.` for the top level).
    #[error("{path}: {}{source}", field_prefix(field))]
    Parse {
        /// The file.
        path: String,
        /// Path of the field where parsing failed.
        field: String,
        /// serde_json's error (with line and column).
        #[source]
        source: serde_json::Error,
    },
    /// A saved solution is well-formed JSON but not a usable solution.
    #[error("{path}: not a valid solution: knot {knot}: {defect}")]
    InvalidSolution {
        /// The file.
        path: String,
        /// Index of the first defective knot (0 when the defect is global).
        knot: usize,
        /// What is wrong.
        defect: &'static str,
    },
}

fn field_prefix(field: &str) -> String {
    if field.is_empty() || field == "." {
        String::new()
    } else {
        format!("field `{field}`: ")
    }
}

/// Any error of the library.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// Problem building.
    #[error(transparent)]
    Problem(#[from] ProblemError),
    /// Integration.
    #[error(transparent)]
    Integration(#[from] IntegrationError),
    /// Hamiltonian evaluation.
    #[error(transparent)]
    Pmp(#[from] PmpError),
    /// Nonlinear solve.
    #[error(transparent)]
    Nonlinear(#[from] NonlinearError),
    /// Shooting.
    #[error(transparent)]
    Shooting(#[from] ShootingError),
    /// Collocation.
    #[error(transparent)]
    Collocation(#[from] CollocationError),
    /// Continuation.
    #[error(transparent)]
    Continuation(#[from] Box<ContinuationError>),
    /// Invalid plant equations (a plant given as equations in a problem file).
    #[error(transparent)]
    Equations(#[from] crate::expr::ExprError),
    /// A stage of the robust chain failed ([`RobustError`] names it).
    #[error(transparent)]
    Robust(#[from] RobustError),
    /// Robustness analysis (simulation of a plan, sweeps).
    #[error(transparent)]
    Analysis(#[from] crate::analysis::AnalysisError),
    /// A stage of a multi-stage solve did not converge; its last iterate is attached.
    #[error("{stage} did not converge ({termination:?}, residual {residual_norm:e})")]
    NotConverged {
        /// Which stage.
        stage: &'static str,
        /// Why its solver stopped.
        termination: crate::solution::Termination,
        /// Residual max-norm of the last iterate.
        residual_norm: f64,
        /// The last iterate.
        last: Box<crate::solution::Solution>,
    },
    /// A solution read with [`crate::solution::Solution::from_json`] is not valid.
    #[error(transparent)]
    Solution(#[from] crate::solution::SolutionError),
    /// Problem files, saved solutions and outputs.
    #[error(transparent)]
    File(#[from] FileError),
    /// File input/output.
    #[error("I/O error on {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// JSON (de)serialization.
    #[error("JSON error in {path}: {source}")]
    Json {
        /// The file.
        path: String,
        /// The underlying error.
        #[source]
        source: serde_json::Error,
    },
}

/// A simulation's failure as the error of the layer that reports it: the integrator's and the
/// control's errors as themselves, an inconsistent trajectory as an analysis error.
impl From<crate::simulate::SimulationError> for Error {
    fn from(e: crate::simulate::SimulationError) -> Self {
        use crate::simulate::SimulationError as S;
        match e {
            S::Integration(e) => Error::Integration(e),
            S::Control(e) => Error::Pmp(e),
            other => Error::Analysis(other.into()),
        }
    }
}

impl Error {
    /// True when the error is the caller's (invalid input: a bad problem, option, file or
    /// guess) rather than the numerics' (non-convergence, integration breakdown, a stalled
    /// continuation). The `desens` tool exits with status 2 for the first kind and 1 for the
    /// second.
    pub fn is_input(&self) -> bool {
        use crate::analysis::AnalysisError;
        match self {
            Error::Problem(_)
            | Error::Equations(_)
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
            Error::Robust(e) => e.stage_error().is_input(),
            Error::Analysis(e) => matches!(
                e,
                AnalysisError::InvalidOption { .. }
                    | AnalysisError::DimensionMismatch { .. }
                    | AnalysisError::ParameterIndex { .. }
                    | AnalysisError::StateIndex { .. }
            ),
            _ => false,
        }
    }
}

// The robust chain's errors live here, not in `crate::robust`: they wrap an [`Error`] of the
// failing stage, and `robust` (which returns `Error`) sits above this module.

/// The stage of the robust chain in which a failure happened.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[non_exhaustive]
pub enum RobustStage {
    /// Solving the nominal problem (or checking a given nominal plan).
    NominalSolve,
    /// Embedding the nominal plan in the augmented problem (integrating `S` along it).
    Embedding,
    /// The σ-ramp of the sensitivity end target (the continuation).
    SigmaRamp,
}

impl std::fmt::Display for RobustStage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            RobustStage::NominalSolve => "nominal solve",
            RobustStage::Embedding => "embedding of the nominal plan",
            RobustStage::SigmaRamp => "σ-ramp",
        })
    }
}

/// Errors of the robust chain ([`crate::robust::solve_robust`],
/// [`crate::robust::solve_robust_with`], [`crate::robust::ramp_from_nominal`],
/// [`crate::robust::ramp_from_nominal_with`]): the failure of one stage, with the
/// stage named. Invalid continuation options are reported before any stage runs, as
/// [`Error::Continuation`].
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RobustError {
    /// A stage of the chain failed; `source` is that stage's own error (for the σ-ramp a
    /// [`Error::Continuation`] carrying the last good solution, for a nominal solve that did
    /// not converge an [`Error::NotConverged`] carrying its last iterate).
    #[error("robust chain, {stage}: {source}")]
    Stage {
        /// Which stage failed.
        stage: RobustStage,
        /// Its error.
        #[source]
        source: Box<Error>,
    },
}

impl RobustError {
    /// Wraps the error of `stage` (as [`Error::Robust`]).
    pub(crate) fn at(stage: RobustStage) -> impl FnOnce(Error) -> Error {
        move |e| {
            Error::Robust(RobustError::Stage {
                stage,
                source: Box::new(e),
            })
        }
    }

    /// The stage that failed.
    pub fn stage(&self) -> RobustStage {
        match self {
            RobustError::Stage { stage, .. } => *stage,
        }
    }

    /// The failing stage's own error.
    pub fn stage_error(&self) -> &Error {
        match self {
            RobustError::Stage { source, .. } => source,
        }
    }

    /// The failing stage's own error, by value.
    pub fn into_stage_error(self) -> Error {
        match self {
            RobustError::Stage { source, .. } => *source,
        }
    }
}
