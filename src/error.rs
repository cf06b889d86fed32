//! Typed errors, one enum per layer, joined in [`Error`].
//!
//! Outcomes are not errors: a Newton solve that stops at its iteration limit returns a solution
//! whose [`crate::solution::Termination`] says so. Errors are reserved for invalid input and
//! numerical breakdown, and every variant carries the context needed to act on it.

pub use crate::collocation::CollocationError;
pub use crate::continuation::ContinuationError;
pub use crate::integrate::IntegrationError;
pub use crate::nonlinear::NonlinearError;
pub use crate::pmp::PmpError;

/// Invalid problem definitions, found by [`crate::problem::ProblemBuilder::build`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ProblemError {
    /// The plant has no state.
    #[error("the plant has no states")]
    NoStates,
    /// The plant has no control.
    #[error("the plant has no controls")]
    NoControls,
    /// `tf <= t0`.
    #[error("tf must be greater than t0 (t0 = {}, tf = {})", num(*t0), num(*tf))]
    EmptyHorizon {
        /// Initial time.
        t0: f64,
        /// Final time.
        tf: f64,
    },
    /// A vector has the wrong length.
    #[error("{what}: expected {expected} values, found {found}")]
    DimensionMismatch {
        /// Which input.
        what: &'static str,
        /// Required length.
        expected: usize,
        /// Given length.
        found: usize,
    },
    /// A value is NaN or infinite.
    #[error("{}", non_finite(what, *index))]
    NonFinite {
        /// Which input.
        what: &'static str,
        /// Index of the entry.
        index: usize,
    },
    /// A parameter value is outside its valid range.
    #[error("parameter {name} = {} is invalid: {reason}", num(*value))]
    InvalidParameter {
        /// The parameter.
        name: String,
        /// Its value.
        value: f64,
        /// What it must satisfy.
        reason: &'static str,
    },
    /// A parameter to desensitize does not exist in the plant.
    #[error("unknown parameter {name:?}; the plant has {available:?}")]
    UnknownParameter {
        /// The name asked for.
        name: String,
        /// The plant's parameter names.
        available: Vec<String>,
    },
    /// A parameter was named twice.
    #[error("parameter {name:?} is listed twice")]
    DuplicateParameter {
        /// The repeated name.
        name: String,
    },
    /// A setting was given that the chosen plant does not have (e.g. a friction model for the
    /// spring–mass case).
    #[error("{setting} does not apply to the {case} case")]
    NotApplicable {
        /// The setting.
        setting: &'static str,
        /// The case it was given for.
        case: &'static str,
    },
}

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

/// A number for a message: plain when moderate, `{:e}` when huge or tiny (no 300-digit
/// expansions of `1e-300`).
pub fn num(x: f64) -> String {
    let a = x.abs();
    if x == 0.0 || !x.is_finite() || (1e-4..1e6).contains(&a) {
        format!("{x}")
    } else {
        format!("{x:e}")
    }
}

fn non_finite(what: &str, index: usize) -> String {
    match (what, index) {
        ("horizon", 0) => "horizon: t0 is not finite".to_string(),
        ("horizon", _) => "horizon: tf is not finite".to_string(),
        _ => format!("{what}: entry {index} is not finite"),
    }
}

fn field_prefix(field: &str) -> String {
    if field.is_empty() || field == "." {
        String::new()
    } else {
        format!("field `{field}`: ")
    }
}

/// Failures of the shooting method, found while solving.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ShootingError {
    /// The shooting options are invalid.
    #[error("invalid shooting option {name}: {reason}")]
    InvalidOption {
        /// Option name.
        name: &'static str,
        /// Why it is invalid.
        reason: String,
    },
    /// The guess does not fit the problem.
    #[error("guess: expected {expected} values per node, found {found}")]
    GuessDimension {
        /// Required length.
        expected: usize,
        /// Given length.
        found: usize,
    },
    /// The guess contains NaN or infinity.
    #[error("the guess is not finite at node {node}")]
    GuessNonFinite {
        /// Node index.
        node: usize,
    },
    /// Integration of a shooting interval failed.
    #[error("integration of shooting interval {interval} failed: {source}")]
    Integration {
        /// Interval index.
        interval: usize,
        /// The integrator's error.
        #[source]
        source: IntegrationError,
    },
    /// A pointwise evaluation of the Hamiltonian system failed.
    #[error("shooting interval {interval}: {source}")]
    Pmp {
        /// Interval index.
        interval: usize,
        /// The PMP error.
        #[source]
        source: PmpError,
    },
    /// The nonlinear solver broke down.
    #[error(transparent)]
    Nonlinear(#[from] NonlinearError),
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

impl Error {
    /// True when the error is the caller's (invalid input: a bad problem, option, file or
    /// guess) rather than the numerics' (non-convergence, integration breakdown, a stalled
    /// continuation). The `desens` tool exits with status 2 for the first kind and 1 for the
    /// second.
    pub fn is_input(&self) -> bool {
        use crate::analysis::AnalysisError;
        match self {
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
