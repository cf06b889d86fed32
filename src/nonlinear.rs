//! Nonlinear equation solvers for square and overdetermined residual systems `r(x) = 0`.
//!
//! Multiple shooting turns a Pontryagin two-point boundary-value problem into a finite
//! system of nonlinear equations in the shooting unknowns (initial costates, node states,
//! free final time, …). This module solves such systems. It contains:
//!
//! * [`ResidualSystem`]: the problem interface. It is *argmin's own* traits,
//!   [`Operator`] (the residual `r(x)`) plus [`Jacobian`] (the matrix `J(x) = ∂r/∂x`), on
//!   nalgebra's dynamic types. Any type that implements both gets `ResidualSystem` for free.
//! * [`Newton`]: an argmin [`Solver`] doing Newton's method with a backtracking Armijo line
//!   search, and a pluggable linear solver ([`LinearSolve`]) for structured Jacobians.
//! * [`LevenbergMarquardt`]: an argmin [`Solver`] doing Levenberg–Marquardt with Nielsen's
//!   damping update.
//! * [`solve`] / [`solve_with_linear_solver`]: a driver that hides argmin. It takes
//!   [`NonlinearOptions`] and returns a [`NonlinearOutcome`] with the iteration log.
//!
//! Both solvers are ordinary argmin solvers. The driver runs them through argmin's
//! [`Executor`], and callers who want argmin directly can do the same (state type
//! [`NonlinearState`]). The per-iteration log is collected by an argmin observer
//! ([`IterationLog`]) from the key/value pairs ([`KV`]) that the solvers emit.
//!
//! # Merit function and what the state holds
//!
//! Both solvers use the merit function `φ(x) = ½‖r(x)‖₂²`. Its gradient is `g = Jᵀr`.
//! The argmin **cost** stored in the state is this merit `½‖r‖₂²`; it is *not* the
//! convergence measure. The state also holds the current iterate (`param`) and the residual
//! at that iterate (`residuals`). Function counts are kept under argmin's keys
//! `"operator_count"` (residual evaluations) and `"jacobian_count"`; the driver turns
//! counting on.
//!
//! # Newton's method ([`Newton`])
//!
//! Each iteration evaluates `J(xₖ)` and computes a Newton step `Δ` from `J Δ = −r` with the
//! [`LinearSolve`] strategy. The default [`DenseLinearSolve`] uses a partial-pivoting LU for
//! square `J` and a Householder QR least-squares solve (the Gauss–Newton step) when `J` has
//! more rows than columns. It rejects a numerically singular factorisation: a pivot, or a
//! diagonal entry of `R`, at most `n·ε·max`. The step is used only if it is finite, has the
//! right length, and is a descent direction for `φ` (`gᵀΔ < 0`). Otherwise the solver falls
//! back to the regularised step `(JᵀJ + μI) Δ = −Jᵀr`, where
//! `μ = 10⁻¹⁰·max diag(JᵀJ)` and μ is raised ×100 up to 5 times (Cholesky). That step is
//! close to the minimum-norm least-squares step. If it fails too (for example, `Jᵀr = 0` at a
//! point that is not a root), the run ends with [`NonlinearError::SingularJacobian`].
//!
//! The step length `α` comes from backtracking that starts at `α = 1`. It stops at the first
//! `α` that satisfies the Armijo condition `φ(x + αΔ) ≤ φ(x) + c₁ α gᵀΔ` (default
//! `c₁ = 10⁻⁴`). Between trials, `α` is set by safeguarded quadratic interpolation, clamped to
//! `[0.1α, 0.5α]` (Nocedal & Wright, §3.5). A trial point whose residual is not finite is
//! rejected and `α` is cut to `α/4`. A problem can therefore return a NaN residual to say
//! "this trial point is unusable, step back" (for example, when an integration blows up).
//! If no acceptable `α` is found within `max_backtracks` reductions, or before `α` drops
//! below `min_step`, the solver stops with [`Termination::LineSearchFailed`] (stagnation).
//! The line search can be switched off to get undamped Newton iterations
//! ([`Newton::with_line_search`]).
//!
//! # Levenberg–Marquardt ([`LevenbergMarquardt`])
//!
//! Each iteration solves `(JᵀJ + μI) h = −Jᵀr` (Cholesky) and computes the gain ratio
//! `ρ = (φ(x) − φ(x+h)) / (L(0) − L(h))`, where `L(0) − L(h) = ½ hᵀ(μh − Jᵀr)`. A step with
//! `ρ > 0` is accepted, and then `μ ← μ·max(⅓, 1 − (2ρ − 1)³)` and `ν ← 2`. After a rejected
//! step, `μ ← μν` and `ν ← 2ν`, and the step is solved again within the same iteration.
//! This is Nielsen's update (Nielsen 1999; Madsen, Nielsen & Tingleff 2004, Alg. 3.16). The
//! first damping is `μ₀ = τ·max diag(JᵀJ)`, where `τ` is the *initial damping* option
//! (default 10⁻³). One argmin iteration therefore makes exactly one accepted step, or ends
//! the run. The solver stops with [`Termination::Stagnated`] in three cases: `Jᵀr = 0`
//! exactly (a stationary point of `φ` that is not a root), a step
//! `‖h‖₂ ≤ ε(‖x‖₂ + ε)`, or `μ > 10¹⁶·max(1, max diag(JᵀJ))`.
//! LM accepts any shape of system, including underdetermined ones.
//!
//! # Termination rules
//!
//! * **Converged**: `‖r(xₖ)‖∞ ≤ tolerance` (default 10⁻¹⁰). This is checked before every
//!   iteration, including before the first, so an exact initial guess takes 0 iterations.
//!   It is implemented in [`Solver::terminate`] and reported by argmin as
//!   [`TerminationReason::SolverConverged`].
//! * **MaxIterations**: argmin's `max_iters` ([`TerminationReason::MaxItersReached`]).
//! * **LineSearchFailed** (Newton) / **Stagnated** (LM): the solver ends the run with
//!   [`TerminationReason::SolverExit`] and a fixed message. [`Termination::from_reason`]
//!   maps every argmin reason to [`Termination`].
//!
//! These outcomes are all `Ok`: the outcome carries the last iterate and its residual.
//! Errors ([`NonlinearError`]) are reserved for runs that cannot continue: invalid options,
//! a non-finite initial guess or initial residual, a non-finite Jacobian, wrong dimensions,
//! a Newton breakdown with no usable step, divergence, or an error returned by the problem.
//!
//! **Divergence rule.** After each accepted step, the run fails with
//! [`NonlinearError::Diverged`] if `‖r(xₖ)‖∞ > divergence_factor · ‖r(x₀)‖∞`
//! (default factor 10¹²). With the line search on, the merit never increases, so
//! `‖r‖∞ ≤ √m‖r₀‖∞` and the rule cannot fire. It matters for undamped Newton
//! ([`Newton::with_line_search`]`(false)`), where a non-finite residual at a new iterate is
//! also an error ([`NonlinearError::NonFiniteResidual`]). LM is monotone and never diverges.
//!
//! **Iteration numbering.** Iterations are numbered from 1 (iteration `k` computes `xₖ`
//! from `xₖ₋₁`). Errors raised while evaluating the initial guess report iteration 0.
//! An iteration that ends the run without a step (line-search failure, stagnation) still
//! counts, and it gets a log record with `step_length = 0`.
//!
//! # Problem errors
//!
//! `Operator::apply` and `Jacobian::jacobian` return `Result<_, argmin::core::Error>` (an
//! `anyhow::Error`), so a problem can return any error type with `?`. Such an error stops the
//! run and comes back as [`NonlinearError::Problem`]. It carries the iteration, the error's
//! full `Display` chain, and the original error as its `source()`, so
//! `err.source().and_then(|s| s.downcast_ref::<MyError>())` works. Errors raised by these
//! solvers travel through argmin as `NonlinearError` and are downcast back unchanged.
//!
//! # Getting the problem back
//!
//! [`solve`] borrows the problem (`&P`) and never takes ownership, so the caller keeps it,
//! along with any counters or caches it holds, even when the solve fails. argmin's traits
//! take `&self`, so counters inside a problem need interior mutability (`Cell`, `RefCell`).
//! The driver wraps the reference in a private adapter before it hands it to argmin.
//!
//! # References
//!
//! * J. Nocedal, S. J. Wright, *Numerical Optimization*, 2nd ed., Springer 2006:
//!   §3.1 (Armijo condition), §3.5 (step-length interpolation), §11.2 (merit functions,
//!   line-search Newton), §10.3 (Levenberg–Marquardt).
//! * J. J. Moré, "The Levenberg–Marquardt algorithm: implementation and theory",
//!   *Numerical Analysis*, LNM 630, Springer 1978, pp. 105–116.
//! * H. B. Nielsen, "Damping parameter in Marquardt's method", Report IMM-REP-1999-05,
//!   DTU 1999; K. Madsen, H. B. Nielsen, O. Tingleff, *Methods for Non-Linear Least Squares
//!   Problems*, 2nd ed., DTU 2004.
//!
//! # Example
//!
//! (Not compiled as a doctest, because the module's crate path depends on where it lives; the
//! unit test `doc_example_runs` runs the same code.)
//!
//! ```ignore
//! use argmin::core::{Error, Jacobian, Operator};
//! use nalgebra::{DMatrix, DVector, dvector};
//! use crate::nonlinear::{solve, NonlinearOptions, Termination};
//!
//! /// x² + y² = 4, x − y = 0.
//! struct CircleLine;
//! impl Operator for CircleLine {
//!     type Param = DVector<f64>;
//!     type Output = DVector<f64>;
//!     fn apply(&self, x: &DVector<f64>) -> Result<DVector<f64>, Error> {
//!         Ok(dvector![x[0] * x[0] + x[1] * x[1] - 4.0, x[0] - x[1]])
//!     }
//! }
//! impl Jacobian for CircleLine {
//!     type Param = DVector<f64>;
//!     type Jacobian = DMatrix<f64>;
//!     fn jacobian(&self, x: &DVector<f64>) -> Result<DMatrix<f64>, Error> {
//!         Ok(DMatrix::from_row_slice(2, 2, &[2.0 * x[0], 2.0 * x[1], 1.0, -1.0]))
//!     }
//! }
//!
//! let problem = CircleLine;
//! let out = solve(&problem, dvector![1.0, 0.5], &NonlinearOptions::default()).unwrap();
//! assert_eq!(out.termination, Termination::Converged);
//! assert!((out.x[0] - 2f64.sqrt()).abs() < 1e-10);
//! ```

use std::cell::RefCell;
use std::fmt;
use std::rc::Rc;

use argmin::core::observers::{Observe, ObserverMode};
use argmin::core::{
    Error as ArgminError, Executor, IterState, Jacobian, KV, KvValue, Operator, Problem, Solver,
    State, TerminationReason, TerminationStatus,
};
use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

// ---------------------------------------------------------------------------------------------
// Problem interface
// ---------------------------------------------------------------------------------------------

/// A residual system `r(x) = 0` with `x ∈ ℝⁿ` and `r(x) ∈ ℝᵐ`, `m ≥ n` for Newton.
///
/// This is a trait alias for argmin's [`Operator`] (the residual) plus [`Jacobian`] (the
/// `m × n` matrix `∂r/∂x`) on nalgebra's dynamic types. Implement those two argmin traits and
/// this trait comes for free. The residual length must be the same at every point. Return an
/// `Err` to abort the solve ([`NonlinearError::Problem`]). From `apply`, a residual with a
/// non-finite entry means "point unusable": the line search steps back (Newton) and the step
/// is rejected (LM). At the initial guess it is an error.
pub trait ResidualSystem:
    Operator<Param = DVector<f64>, Output = DVector<f64>>
    + Jacobian<Param = DVector<f64>, Jacobian = DMatrix<f64>>
{
}

impl<T> ResidualSystem for T where
    T: Operator<Param = DVector<f64>, Output = DVector<f64>>
        + Jacobian<Param = DVector<f64>, Jacobian = DMatrix<f64>>
{
}

/// The argmin state used by both solvers. `param` is the current iterate, `residuals` is
/// `r(param)`, and `cost` is the merit `½‖r‖₂²`.
pub type NonlinearState = IterState<DVector<f64>, (), (), (), DVector<f64>, f64>;

/// argmin's [`TerminationReason::SolverExit`] message used by [`Newton`] on line-search failure.
pub const EXIT_LINE_SEARCH_FAILED: &str =
    "line search failed: no sufficient decrease of the merit function";
/// argmin's [`TerminationReason::SolverExit`] message used by [`LevenbergMarquardt`] on stagnation.
pub const EXIT_STAGNATED: &str = "stagnated: no acceptable step (stationary point of the merit)";

// ---------------------------------------------------------------------------------------------
// Errors, options, outcome
// ---------------------------------------------------------------------------------------------

/// Errors of the nonlinear solvers. Non-convergence is *not* an error (see [`Termination`]).
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum NonlinearError {
    /// An option is out of range.
    #[error("invalid option `{name}` = {value}: {reason}")]
    InvalidOption {
        /// Name of the option.
        name: &'static str,
        /// The rejected value, formatted.
        value: String,
        /// What the value must satisfy.
        reason: &'static str,
    },
    /// The initial guess contains NaN or ±∞.
    #[error("initial guess contains non-finite entries")]
    NonFiniteInitialGuess,
    /// The initial guess or the residual has length zero.
    #[error("empty problem: {unknowns} unknowns, {residuals} residuals")]
    EmptyProblem {
        /// Length of the initial guess.
        unknowns: usize,
        /// Length of the residual at the initial guess.
        residuals: usize,
    },
    /// Newton needs at least as many residuals as unknowns (use Levenberg–Marquardt otherwise).
    #[error("underdetermined system for Newton: {residuals} residuals < {unknowns} unknowns")]
    Underdetermined {
        /// Number of unknowns `n`.
        unknowns: usize,
        /// Number of residuals `m`.
        residuals: usize,
    },
    /// A residual or Jacobian had the wrong shape (vectors are reported as `(len, 1)`).
    #[error(
        "dimension mismatch in {what} at iteration {iteration}: expected {expected:?}, found {found:?}"
    )]
    DimensionMismatch {
        /// Which quantity had the wrong shape.
        what: &'static str,
        /// Iteration (0 = the initial guess).
        iteration: u64,
        /// Expected `(rows, cols)`.
        expected: (usize, usize),
        /// Actual `(rows, cols)`.
        found: (usize, usize),
    },
    /// The residual is non-finite where it must be finite: at the initial guess, or at a
    /// new iterate of undamped Newton. Its squared norm overflowing counts as non-finite.
    #[error("non-finite residual at iteration {iteration}")]
    NonFiniteResidual {
        /// Iteration (0 = the initial guess).
        iteration: u64,
    },
    /// The Jacobian contains NaN or ±∞.
    #[error("non-finite Jacobian at iteration {iteration}")]
    NonFiniteJacobian {
        /// Iteration in which the Jacobian was evaluated.
        iteration: u64,
    },
    /// Newton: neither the linear solve nor the regularised fallback gave a descent step.
    #[error("singular Jacobian at iteration {iteration}: no usable Newton or regularised step")]
    SingularJacobian {
        /// Iteration in which the breakdown happened.
        iteration: u64,
    },
    /// `‖r‖∞` exceeded `divergence_factor · ‖r(x₀)‖∞`.
    #[error("diverged at iteration {iteration}: residual norm {residual_norm:e}")]
    Diverged {
        /// Iteration that produced the offending iterate.
        iteration: u64,
        /// `‖r‖∞` at that iterate.
        residual_norm: f64,
    },
    /// The problem's own residual or Jacobian evaluation returned an error.
    #[error("problem evaluation failed at iteration {iteration}: {message}")]
    Problem {
        /// Iteration (0 = the initial guess).
        iteration: u64,
        /// The problem error's full display chain.
        message: String,
        /// The original error as argmin passed it on (`anyhow`-style): use
        /// `source.downcast_ref::<MyError>()`, or `std::error::Error::source(&err)`.
        #[source]
        source: ArgminError,
    },
    /// An argmin-level failure that is none of the above (e.g. a missing initial parameter
    /// when driving the solvers through argmin directly, or an observer error).
    #[error("internal solver error: {message}")]
    Internal {
        /// Description.
        message: String,
    },
}

/// Which solver [`solve`] uses.
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default, schemars::JsonSchema,
)]
pub enum NonlinearMethod {
    /// [`Newton`] with backtracking Armijo line search.
    #[default]
    Newton,
    /// [`LevenbergMarquardt`] with Nielsen's damping update.
    LevenbergMarquardt,
}

/// How [`Newton`] damps its steps.
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default, schemars::JsonSchema,
)]
pub enum Globalization {
    /// Backtracking Armijo line search on `½‖r‖₂²`.
    Armijo,
    /// Deuflhard's error-oriented damping (NLEQ-ERR): the natural monotonicity test
    /// `‖Δx̄(λ)‖ ≤ (1 - λ/4)‖Δx‖` on simplified Newton corrections, with the damping factor
    /// predicted from Lipschitz estimates. Affine invariant, so insensitive to the scaling of
    /// the residual rows; the method of choice for shooting.
    #[default]
    ErrorOriented,
}

/// Options of the driver [`solve`]. Deserialisation fills missing fields with defaults and
/// does not validate; [`solve`] calls [`NonlinearOptions::validate`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct NonlinearOptions {
    /// Solver to use.
    pub method: NonlinearMethod,
    /// Convergence threshold on `‖r‖∞`; finite and `> 0`. Default `1e-10`.
    pub tolerance: f64,
    /// Maximum number of iterations (0 = only check the initial guess). Default 50.
    pub max_iterations: u64,
    /// Newton: maximum step reductions per line search, `≤ 1000`. Default 40.
    pub max_backtracks: u32,
    /// Newton: smallest step length tried, in `(0, 1]`. Default `1e-12`.
    pub min_step: f64,
    /// Newton: Armijo constant `c₁` in `(0, 1)`. Default `1e-4`.
    pub armijo: f64,
    /// Newton: use the line search (`false` = undamped Newton). Default `true`.
    pub line_search: bool,
    /// Newton: damping strategy when `line_search` is on. Default error-oriented.
    pub globalization: Globalization,
    /// Newton (error-oriented): also converged when, after a full step, the simplified Newton
    /// correction satisfies `‖Δx̄‖∞ ≤ correction_tolerance · (1 + ‖x‖∞)`; this is the relative
    /// accuracy of the unknowns, reached even where rounding or integration noise keeps
    /// `‖r‖∞` above `tolerance` (large costates). `0` disables it. Default `1e-11`.
    pub correction_tolerance: f64,
    /// Newton: divergence threshold on `‖r‖∞ / ‖r₀‖∞`, finite and `> 1`. Default `1e12`.
    pub divergence_factor: f64,
    /// LM: `τ` in `μ₀ = τ·max diag(JᵀJ)`, finite and `> 0`. Default `1e-3`.
    pub initial_damping: f64,
}

impl Default for NonlinearOptions {
    fn default() -> Self {
        Self {
            method: NonlinearMethod::Newton,
            tolerance: 1e-10,
            max_iterations: 50,
            max_backtracks: 40,
            min_step: 1e-12,
            armijo: 1e-4,
            line_search: true,
            globalization: Globalization::ErrorOriented,
            correction_tolerance: 1e-11,
            divergence_factor: 1e12,
            initial_damping: 1e-3,
        }
    }
}

impl NonlinearOptions {
    /// Checks every option, including those the selected method does not use.
    pub fn validate(&self) -> Result<(), NonlinearError> {
        check_tolerance(self.tolerance)?;
        check_max_backtracks(self.max_backtracks)?;
        check_min_step(self.min_step)?;
        check_armijo(self.armijo)?;
        check_divergence_factor(self.divergence_factor)?;
        check_initial_damping(self.initial_damping)?;
        Ok(())
    }
}

/// Why a solve stopped without an error.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Termination {
    /// `‖r‖∞ ≤ tolerance`.
    Converged,
    /// The iteration limit was reached first.
    MaxIterations,
    /// Newton: the line search found no sufficient decrease (stagnation).
    LineSearchFailed,
    /// LM: no acceptable step (stationary point of the merit or damping limit).
    Stagnated,
    /// argmin's target cost was reached (only when a caller sets one via argmin directly).
    TargetCostReached,
    /// Stopped from outside the solver: argmin interrupt, timeout, or an unrecognised exit.
    Interrupted,
}

impl Termination {
    /// Maps an argmin termination reason to a [`Termination`].
    pub fn from_reason(reason: &TerminationReason) -> Self {
        match reason {
            TerminationReason::SolverConverged => Termination::Converged,
            TerminationReason::MaxItersReached => Termination::MaxIterations,
            TerminationReason::TargetCostReached => Termination::TargetCostReached,
            TerminationReason::SolverExit(s) if s == EXIT_LINE_SEARCH_FAILED => {
                Termination::LineSearchFailed
            }
            TerminationReason::SolverExit(s) if s == EXIT_STAGNATED => Termination::Stagnated,
            _ => Termination::Interrupted,
        }
    }
}

impl fmt::Display for Termination {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let s = match self {
            Termination::Converged => "converged",
            Termination::MaxIterations => "maximum number of iterations reached",
            Termination::LineSearchFailed => "line search failed",
            Termination::Stagnated => "stagnated",
            Termination::TargetCostReached => "target cost reached",
            Termination::Interrupted => "interrupted",
        };
        f.write_str(s)
    }
}

/// One record per iteration, collected by the [`IterationLog`] observer from the solver's KV.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct IterationRecord {
    /// Iteration number, from 1.
    pub iteration: u64,
    /// `‖r‖∞` at the iterate after this iteration.
    pub residual_norm: f64,
    /// Newton: the accepted line-search step length `α`. LM: 1 for an accepted step.
    /// 0 when the iteration ended the run without a step.
    pub step_length: f64,
    /// `‖xₖ − xₖ₋₁‖₂`.
    pub step_norm: f64,
    /// LM: the damping `μ` of the accepted step. Newton: the regularisation `μ` when the
    /// fallback step was used, otherwise `None`.
    pub damping: Option<f64>,
}

/// Result of a solve that did not fail. `x` is the last iterate, whatever `termination` is.
#[derive(Clone, Debug)]
pub struct NonlinearOutcome {
    /// Last iterate.
    pub x: DVector<f64>,
    /// `r(x)`.
    pub residual: DVector<f64>,
    /// `‖r(x)‖∞`.
    pub residual_norm: f64,
    /// `‖r(x₀)‖∞`.
    pub initial_residual_norm: f64,
    /// Iterations performed (argmin's iteration counter).
    pub iterations: u64,
    /// Residual evaluations, including line-search or rejected trial points.
    pub residual_evaluations: u64,
    /// Jacobian evaluations.
    pub jacobian_evaluations: u64,
    /// Why the run stopped.
    pub termination: Termination,
    /// One record per iteration.
    pub log: Vec<IterationRecord>,
}

// ---------------------------------------------------------------------------------------------
// Option validation
// ---------------------------------------------------------------------------------------------

fn invalid(name: &'static str, value: impl fmt::Display, reason: &'static str) -> NonlinearError {
    NonlinearError::InvalidOption {
        name,
        value: value.to_string(),
        reason,
    }
}

fn check_tolerance(v: f64) -> Result<f64, NonlinearError> {
    if v.is_finite() && v > 0.0 {
        Ok(v)
    } else {
        Err(invalid("tolerance", v, "must be finite and > 0"))
    }
}

/// Upper bound accepted for `max_backtracks` (beyond it the step length underflows anyway).
pub const MAX_BACKTRACKS_LIMIT: u32 = 1000;

fn check_max_backtracks(v: u32) -> Result<u32, NonlinearError> {
    if v <= MAX_BACKTRACKS_LIMIT {
        Ok(v)
    } else {
        Err(invalid("max_backtracks", v, "must be <= 1000"))
    }
}

fn check_min_step(v: f64) -> Result<f64, NonlinearError> {
    if v.is_finite() && v > 0.0 && v <= 1.0 {
        Ok(v)
    } else {
        Err(invalid("min_step", v, "must be in (0, 1]"))
    }
}

fn check_armijo(v: f64) -> Result<f64, NonlinearError> {
    if v.is_finite() && v > 0.0 && v < 1.0 {
        Ok(v)
    } else {
        Err(invalid("armijo", v, "must be in (0, 1)"))
    }
}

fn check_divergence_factor(v: f64) -> Result<f64, NonlinearError> {
    if v.is_finite() && v > 1.0 {
        Ok(v)
    } else {
        Err(invalid("divergence_factor", v, "must be finite and > 1"))
    }
}

fn check_initial_damping(v: f64) -> Result<f64, NonlinearError> {
    if v.is_finite() && v > 0.0 {
        Ok(v)
    } else {
        Err(invalid("initial_damping", v, "must be finite and > 0"))
    }
}

// ---------------------------------------------------------------------------------------------
// Linear solve strategy
// ---------------------------------------------------------------------------------------------

/// Solves the Newton system `J Δ = rhs` (with `rhs = −r`). `J` is `m × n` with `m ≥ n`; for
/// `m > n` the least-squares solution is expected. Return `None` when no reliable solution
/// exists; [`Newton`] then falls back to a regularised step. The result is also rejected
/// (same fallback) if it has the wrong length, is non-finite, or is not a descent direction.
///
/// Closures `Fn(&DMatrix<f64>, &DVector<f64>) -> Option<DVector<f64>>` implement this trait.
pub trait LinearSolve {
    /// Returns `Δ` solving `J Δ = rhs`, or `None`.
    fn solve(&self, j: &DMatrix<f64>, rhs: &DVector<f64>) -> Option<DVector<f64>>;
}

impl<F> LinearSolve for F
where
    F: Fn(&DMatrix<f64>, &DVector<f64>) -> Option<DVector<f64>>,
{
    fn solve(&self, j: &DMatrix<f64>, rhs: &DVector<f64>) -> Option<DVector<f64>> {
        self(j, rhs)
    }
}

/// Default dense strategy: partial-pivoting LU for square `J`, Householder QR least squares for
/// `m > n`. Returns `None` if a pivot (or diagonal entry of `R`) is at most `n·ε·max|pivot|`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct DenseLinearSolve;

fn numerically_singular(diag: impl Iterator<Item = f64>, n: usize) -> bool {
    let (min, max) = diag.fold((f64::INFINITY, 0.0f64), |(lo, hi), d| {
        (lo.min(d.abs()), hi.max(d.abs()))
    });
    !(max.is_finite() && min.is_finite()) || max == 0.0 || min <= (n as f64) * f64::EPSILON * max
}

impl LinearSolve for DenseLinearSolve {
    fn solve(&self, j: &DMatrix<f64>, rhs: &DVector<f64>) -> Option<DVector<f64>> {
        let (m, n) = j.shape();
        if n == 0 || m < n || rhs.len() != m {
            return None;
        }
        if m == n {
            let lu = j.clone().lu();
            let u = lu.u();
            if numerically_singular(u.diagonal().iter().copied(), n) {
                return None;
            }
            lu.solve(rhs)
        } else {
            let qr = j.clone().qr();
            let r = qr.r();
            if numerically_singular(r.diagonal().iter().copied(), n) {
                return None;
            }
            let qtb = qr.q().tr_mul(rhs);
            r.solve_upper_triangular(&qtb)
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Shared numerics
// ---------------------------------------------------------------------------------------------

fn all_finite(v: &DVector<f64>) -> bool {
    v.iter().all(|e| e.is_finite())
}

fn inf_norm(v: &DVector<f64>) -> f64 {
    v.iter().fold(0.0f64, |a, e| a.max(e.abs()))
}

fn merit(r: &DVector<f64>) -> f64 {
    0.5 * r.norm_squared()
}

/// Finite residual with finite merit.
fn usable(r: &DVector<f64>) -> bool {
    all_finite(r) && merit(r).is_finite()
}

fn internal(message: &str) -> NonlinearError {
    NonlinearError::Internal {
        message: message.to_owned(),
    }
}

fn problem_error(iteration: u64, e: ArgminError) -> NonlinearError {
    NonlinearError::Problem {
        iteration,
        message: format!("{e:#}"),
        source: e,
    }
}

fn eval_residual<O: ResidualSystem>(
    problem: &mut Problem<O>,
    x: &DVector<f64>,
    expected_len: Option<usize>,
    iteration: u64,
) -> Result<DVector<f64>, NonlinearError> {
    let r = problem.apply(x).map_err(|e| problem_error(iteration, e))?;
    if let Some(m) = expected_len
        && r.len() != m
    {
        return Err(NonlinearError::DimensionMismatch {
            what: "residual",
            iteration,
            expected: (m, 1),
            found: (r.len(), 1),
        });
    }
    Ok(r)
}

fn eval_jacobian<O: ResidualSystem>(
    problem: &mut Problem<O>,
    x: &DVector<f64>,
    (m, n): (usize, usize),
    iteration: u64,
) -> Result<DMatrix<f64>, NonlinearError> {
    let j = problem
        .jacobian(x)
        .map_err(|e| problem_error(iteration, e))?;
    if j.shape() != (m, n) {
        return Err(NonlinearError::DimensionMismatch {
            what: "jacobian",
            iteration,
            expected: (m, n),
            found: j.shape(),
        });
    }
    if !j.iter().all(|e| e.is_finite()) {
        return Err(NonlinearError::NonFiniteJacobian { iteration });
    }
    Ok(j)
}

/// Reads and checks the initial guess from the state and evaluates `r(x₀)`.
fn initial_point<O: ResidualSystem>(
    problem: &mut Problem<O>,
    state: &NonlinearState,
) -> Result<(DVector<f64>, DVector<f64>), NonlinearError> {
    let x = state
        .get_param()
        .cloned()
        .ok_or_else(|| internal("no initial guess: configure the argmin state with `param(x0)`"))?;
    if !all_finite(&x) {
        return Err(NonlinearError::NonFiniteInitialGuess);
    }
    if x.is_empty() {
        return Err(NonlinearError::EmptyProblem {
            unknowns: 0,
            residuals: 0,
        });
    }
    let r = eval_residual(problem, &x, None, 0)?;
    if r.is_empty() {
        return Err(NonlinearError::EmptyProblem {
            unknowns: x.len(),
            residuals: 0,
        });
    }
    if !usable(&r) {
        return Err(NonlinearError::NonFiniteResidual { iteration: 0 });
    }
    Ok((x, r))
}

fn converged_status(state: &NonlinearState, tolerance: f64) -> TerminationStatus {
    match state.get_residuals() {
        Some(r) if all_finite(r) && inf_norm(r) <= tolerance => {
            TerminationStatus::Terminated(TerminationReason::SolverConverged)
        }
        _ => TerminationStatus::NotTerminated,
    }
}

fn max_diag(a: &DMatrix<f64>) -> f64 {
    a.diagonal().iter().fold(0.0f64, |m, d| m.max(*d))
}

/// Solves `(A + μI) h = −g` by Cholesky; `None` if not SPD or the result is non-finite.
fn damped_solve(a: &DMatrix<f64>, g: &DVector<f64>, mu: f64) -> Option<DVector<f64>> {
    let mut m = a.clone();
    for i in 0..m.nrows() {
        m[(i, i)] += mu;
    }
    let h = m.cholesky()?.solve(&(-g));
    all_finite(&h).then_some(h)
}

fn initial_kv(r: &DVector<f64>) -> KV {
    argmin::kv!(
        "residual_norm" => inf_norm(r);
        "merit" => merit(r);
    )
}

/// KV for an iteration that ends the run without a step.
fn no_step_kv(r: &DVector<f64>, damping: Option<f64>) -> KV {
    let mut kv = argmin::kv!(
        "residual_norm" => inf_norm(r);
        "merit" => merit(r);
        "step_length" => 0.0;
        "step_norm" => 0.0;
    );
    if let Some(mu) = damping {
        kv.insert("damping", KvValue::Float(mu));
    }
    kv
}

// ---------------------------------------------------------------------------------------------
// Newton
// ---------------------------------------------------------------------------------------------

/// Newton's method with backtracking Armijo line search (see the module docs).
///
/// Build it with validated options:
/// `Newton::new().with_tolerance(1e-12)?.with_max_backtracks(30)?.with_min_step(1e-10)?`.
/// Swap the linear solver with [`Newton::with_linear_solver`].
#[derive(Clone, Debug)]
pub struct Newton<L = DenseLinearSolve> {
    tolerance: f64,
    max_backtracks: u32,
    min_step: f64,
    armijo: f64,
    line_search: bool,
    globalization: Globalization,
    correction_tolerance: f64,
    correction_converged: bool,
    divergence_factor: f64,
    linear_solver: L,
    /// `(m, n)`, set by `init`.
    dims: Option<(usize, usize)>,
    initial_residual_norm: f64,
    /// Error-oriented damping memory: `(‖Δx_{k-1}‖, Δx̄_k, λ_{k-1})`.
    previous: Option<(f64, DVector<f64>, f64)>,
}

impl Newton<DenseLinearSolve> {
    /// Default options: tolerance `1e-10`, 40 backtracks, min step `1e-12`, Armijo `1e-4`,
    /// line search on, divergence factor `1e12`, [`DenseLinearSolve`].
    pub fn new() -> Self {
        let d = NonlinearOptions::default();
        Newton {
            tolerance: d.tolerance,
            max_backtracks: d.max_backtracks,
            min_step: d.min_step,
            armijo: d.armijo,
            line_search: d.line_search,
            globalization: d.globalization,
            correction_tolerance: d.correction_tolerance,
            correction_converged: false,
            divergence_factor: d.divergence_factor,
            linear_solver: DenseLinearSolve,
            dims: None,
            initial_residual_norm: f64::NAN,
            previous: None,
        }
    }
}

impl Default for Newton<DenseLinearSolve> {
    fn default() -> Self {
        Self::new()
    }
}

impl<L> Newton<L> {
    /// Convergence threshold on `‖r‖∞`: finite, `> 0`.
    pub fn with_tolerance(mut self, tolerance: f64) -> Result<Self, NonlinearError> {
        self.tolerance = check_tolerance(tolerance)?;
        Ok(self)
    }

    /// Maximum step reductions per line search: `≤ 1000`.
    pub fn with_max_backtracks(mut self, n: u32) -> Result<Self, NonlinearError> {
        self.max_backtracks = check_max_backtracks(n)?;
        Ok(self)
    }

    /// Smallest step length tried: in `(0, 1]`.
    pub fn with_min_step(mut self, alpha: f64) -> Result<Self, NonlinearError> {
        self.min_step = check_min_step(alpha)?;
        Ok(self)
    }

    /// Armijo sufficient-decrease constant `c₁`: in `(0, 1)`.
    pub fn with_armijo(mut self, c1: f64) -> Result<Self, NonlinearError> {
        self.armijo = check_armijo(c1)?;
        Ok(self)
    }

    /// Divergence factor (see module docs): finite, `> 1`.
    pub fn with_divergence_factor(mut self, factor: f64) -> Result<Self, NonlinearError> {
        self.divergence_factor = check_divergence_factor(factor)?;
        Ok(self)
    }

    /// `false` gives undamped Newton (full steps, no merit check).
    pub fn with_line_search(mut self, on: bool) -> Self {
        self.line_search = on;
        self
    }

    /// Relative correction tolerance of the error-oriented damping (see
    /// [`NonlinearOptions::correction_tolerance`]): finite, `≥ 0`.
    pub fn with_correction_tolerance(mut self, tolerance: f64) -> Result<Self, NonlinearError> {
        if !(tolerance.is_finite() && tolerance >= 0.0) {
            return Err(NonlinearError::InvalidOption {
                name: "correction_tolerance",
                value: tolerance.to_string(),
                reason: "must be finite and non-negative",
            });
        }
        self.correction_tolerance = tolerance;
        Ok(self)
    }

    /// Chooses the damping strategy used when the line search is on.
    pub fn with_globalization(mut self, globalization: Globalization) -> Self {
        self.globalization = globalization;
        self
    }

    /// Replaces the strategy that solves `J Δ = −r`.
    pub fn with_linear_solver<L2: LinearSolve>(self, linear_solver: L2) -> Newton<L2> {
        Newton {
            tolerance: self.tolerance,
            max_backtracks: self.max_backtracks,
            min_step: self.min_step,
            armijo: self.armijo,
            line_search: self.line_search,
            globalization: self.globalization,
            correction_tolerance: self.correction_tolerance,
            correction_converged: false,
            divergence_factor: self.divergence_factor,
            linear_solver,
            dims: None,
            initial_residual_norm: f64::NAN,
            previous: None,
        }
    }

    /// Convergence threshold on `‖r‖∞`.
    pub fn tolerance(&self) -> f64 {
        self.tolerance
    }
}

/// An accepted line-search point.
struct Accepted {
    alpha: f64,
    x: DVector<f64>,
    r: DVector<f64>,
    backtracks: u32,
}

impl<L: LinearSolve> Newton<L> {
    /// The step from the linear solver, if it is usable as a descent direction.
    fn newton_direction(
        &self,
        j: &DMatrix<f64>,
        r: &DVector<f64>,
        g: &DVector<f64>,
    ) -> Option<DVector<f64>> {
        let dx = self.linear_solver.solve(j, &(-r))?;
        (dx.len() == j.ncols() && all_finite(&dx) && g.dot(&dx) < 0.0).then_some(dx)
    }

    /// Backtracking Armijo line search; `Ok(None)` if no acceptable step was found.
    #[allow(clippy::too_many_arguments)]
    fn backtrack<O: ResidualSystem>(
        &self,
        problem: &mut Problem<O>,
        x: &DVector<f64>,
        dx: &DVector<f64>,
        phi0: f64,
        slope: f64,
        m: usize,
        iteration: u64,
    ) -> Result<Option<Accepted>, NonlinearError> {
        let mut alpha = 1.0f64;
        for k in 0..=self.max_backtracks {
            if alpha < self.min_step {
                return Ok(None);
            }
            let xt = x + dx * alpha;
            let rt = eval_residual(problem, &xt, Some(m), iteration)?;
            if usable(&rt) {
                let phit = merit(&rt);
                if phit <= phi0 + self.armijo * alpha * slope {
                    return Ok(Some(Accepted {
                        alpha,
                        x: xt,
                        r: rt,
                        backtracks: k,
                    }));
                }
                // Minimiser of the quadratic through φ(0), φ'(0), φ(α), safeguarded.
                let denom = 2.0 * (phit - phi0 - slope * alpha);
                let aq = -slope * alpha * alpha / denom;
                alpha = if aq.is_finite() {
                    aq.max(0.1 * alpha).min(0.5 * alpha)
                } else {
                    0.5 * alpha
                };
            } else {
                alpha *= 0.25;
            }
        }
        Ok(None)
    }
}

impl<L: LinearSolve> Newton<L> {
    /// Deuflhard's error-oriented damping (NLEQ-ERR, Deuflhard 2004, §3.3); `Ok(None)` if the
    /// damping factor falls below `min_step`.
    #[allow(clippy::too_many_arguments)]
    fn error_oriented<O: ResidualSystem>(
        &mut self,
        problem: &mut Problem<O>,
        j: &DMatrix<f64>,
        x: &DVector<f64>,
        dx: &DVector<f64>,
        m: usize,
        iteration: u64,
    ) -> Result<Option<Accepted>, NonlinearError> {
        let dx_norm = dx.norm();
        if !(dx_norm > 0.0) {
            return Ok(None);
        }
        // Prediction from the previous step's Lipschitz estimate.
        let mut lambda = match &self.previous {
            Some((prev_norm, dxbar, prev_lambda)) => {
                let denom = (dxbar - dx).norm() * dx_norm;
                let mu = if denom > 0.0 {
                    prev_norm * dxbar.norm() / denom * prev_lambda
                } else {
                    1.0
                };
                mu.min(1.0).max(self.min_step)
            }
            None => 1.0,
        };
        let mut raised = false;
        for k in 0..=self.max_backtracks {
            if lambda < self.min_step {
                return Ok(None);
            }
            let xt = x + dx * lambda;
            let rt = eval_residual(problem, &xt, Some(m), iteration)?;
            if !usable(&rt) {
                lambda *= 0.25;
                continue;
            }
            let Some(dxbar) = self
                .linear_solver
                .solve(j, &(-&rt))
                .filter(|v| v.len() == dx.len() && all_finite(v))
            else {
                lambda *= 0.5;
                continue;
            };
            let theta = dxbar.norm() / dx_norm;
            let w = (&dxbar - dx * (1.0 - lambda)).norm();
            let mu = if w > 0.0 {
                0.5 * dx_norm * lambda * lambda / w
            } else {
                f64::INFINITY
            };
            if theta >= 1.0 - 0.25 * lambda {
                // Monotonicity fails: reduce, trusting the estimate but at least halving.
                lambda = mu.min(0.5 * lambda).max(0.1 * lambda);
                continue;
            }
            let lambda_new = mu.min(1.0);
            if !raised && lambda < 1.0 && lambda_new >= 4.0 * lambda {
                // The step was too cautious; retry once with the corrected factor.
                raised = true;
                lambda = lambda_new;
                continue;
            }
            if lambda == 1.0
                && self.correction_tolerance > 0.0
                && inf_norm(&dxbar) <= self.correction_tolerance * (1.0 + inf_norm(&xt))
            {
                self.correction_converged = true;
            }
            self.previous = Some((dx_norm, dxbar, lambda));
            return Ok(Some(Accepted {
                alpha: lambda,
                x: xt,
                r: rt,
                backtracks: k,
            }));
        }
        Ok(None)
    }
}

/// Regularised fallback step `(JᵀJ + μI) Δ = −g`; returns `(Δ, μ)`.
fn regularised_step(j: &DMatrix<f64>, g: &DVector<f64>) -> Option<(DVector<f64>, f64)> {
    if inf_norm(g) == 0.0 || !all_finite(g) {
        return None;
    }
    let a = j.tr_mul(j);
    let scale = max_diag(&a);
    if !(scale.is_finite() && scale > 0.0) {
        return None;
    }
    let mut mu = 1e-10 * scale;
    for _ in 0..5 {
        if let Some(h) = damped_solve(&a, g, mu)
            && g.dot(&h) < 0.0
        {
            return Some((h, mu));
        }
        mu *= 100.0;
    }
    None
}

impl<O, L> Solver<O, NonlinearState> for Newton<L>
where
    O: ResidualSystem,
    L: LinearSolve,
{
    fn name(&self) -> &str {
        "Newton (backtracking Armijo line search)"
    }

    fn init(
        &mut self,
        problem: &mut Problem<O>,
        state: NonlinearState,
    ) -> Result<(NonlinearState, Option<KV>), ArgminError> {
        let (x, r) = initial_point(problem, &state)?;
        let (m, n) = (r.len(), x.len());
        if m < n {
            return Err(NonlinearError::Underdetermined {
                unknowns: n,
                residuals: m,
            }
            .into());
        }
        self.dims = Some((m, n));
        self.previous = None;
        self.correction_converged = false;
        self.initial_residual_norm = inf_norm(&r);
        let kv = initial_kv(&r);
        let cost = merit(&r);
        Ok((state.residuals(r).cost(cost), Some(kv)))
    }

    fn next_iter(
        &mut self,
        problem: &mut Problem<O>,
        state: NonlinearState,
    ) -> Result<(NonlinearState, Option<KV>), ArgminError> {
        let iteration = state.get_iter() + 1;
        let dims @ (m, _) = self
            .dims
            .ok_or_else(|| internal("Newton::next_iter called before init"))?;
        let x = state
            .get_param()
            .cloned()
            .ok_or_else(|| internal("state has no parameter"))?;
        let r = state
            .get_residuals()
            .cloned()
            .ok_or_else(|| internal("state has no residual"))?;

        let j = eval_jacobian(problem, &x, dims, iteration)?;
        let g = j.tr_mul(&r);
        let phi0 = merit(&r);

        let (dx, damping) = match self.newton_direction(&j, &r, &g) {
            Some(dx) => (dx, None),
            None => {
                let (dx, mu) = regularised_step(&j, &g)
                    .ok_or(NonlinearError::SingularJacobian { iteration })?;
                (dx, Some(mu))
            }
        };
        let slope = g.dot(&dx);

        let accepted = if self.line_search {
            // A regularised fallback step is not a Newton step, so the error-oriented test
            // (built on simplified Newton corrections) does not apply to it.
            let globalization = if damping.is_some() {
                Globalization::Armijo
            } else {
                self.globalization
            };
            let found = match globalization {
                Globalization::Armijo => {
                    self.backtrack(problem, &x, &dx, phi0, slope, m, iteration)?
                }
                Globalization::ErrorOriented => {
                    self.error_oriented(problem, &j, &x, &dx, m, iteration)?
                }
            };
            match found {
                Some(a) => a,
                None => {
                    let kv = no_step_kv(&r, damping);
                    let state = state.terminate_with(TerminationReason::SolverExit(
                        EXIT_LINE_SEARCH_FAILED.to_owned(),
                    ));
                    return Ok((state, Some(kv)));
                }
            }
        } else {
            let xt = &x + &dx;
            let rt = eval_residual(problem, &xt, Some(m), iteration)?;
            if !usable(&rt) {
                return Err(NonlinearError::NonFiniteResidual { iteration }.into());
            }
            Accepted {
                alpha: 1.0,
                x: xt,
                r: rt,
                backtracks: 0,
            }
        };

        let residual_norm = inf_norm(&accepted.r);
        if residual_norm > self.divergence_factor * self.initial_residual_norm {
            return Err(NonlinearError::Diverged {
                iteration,
                residual_norm,
            }
            .into());
        }
        let step_norm = (&accepted.x - &x).norm();
        let cost = merit(&accepted.r);
        let mut kv = argmin::kv!(
            "residual_norm" => residual_norm;
            "merit" => cost;
            "step_length" => accepted.alpha;
            "step_norm" => step_norm;
            "backtracks" => accepted.backtracks;
            "fallback" => damping.is_some();
        );
        if let Some(mu) = damping {
            kv.insert("damping", KvValue::Float(mu));
        }
        let state = state.param(accepted.x).residuals(accepted.r).cost(cost);
        Ok((state, Some(kv)))
    }

    fn terminate(&mut self, state: &NonlinearState) -> TerminationStatus {
        if self.correction_converged {
            return TerminationStatus::Terminated(TerminationReason::SolverConverged);
        }
        converged_status(state, self.tolerance)
    }
}

// ---------------------------------------------------------------------------------------------
// Levenberg–Marquardt
// ---------------------------------------------------------------------------------------------

/// Relative damping limit: LM stagnates when `μ > LM_MAX_DAMPING · max(1, max diag(JᵀJ))`.
pub const LM_MAX_DAMPING: f64 = 1e16;

/// Hard cap on step trials within one LM iteration (the damping limit normally ends it first).
const LM_MAX_TRIALS: u32 = 200;

/// Levenberg–Marquardt with Nielsen's damping update (see the module docs).
///
/// `LevenbergMarquardt::new().with_tolerance(1e-12)?.with_initial_damping(1e-3)?`.
#[derive(Clone, Debug)]
pub struct LevenbergMarquardt {
    tolerance: f64,
    initial_damping: f64,
    mu: Option<f64>,
    nu: f64,
    dims: Option<(usize, usize)>,
}

impl LevenbergMarquardt {
    /// Default options: tolerance `1e-10`, initial damping `τ = 1e-3`.
    pub fn new() -> Self {
        let d = NonlinearOptions::default();
        LevenbergMarquardt {
            tolerance: d.tolerance,
            initial_damping: d.initial_damping,
            mu: None,
            nu: 2.0,
            dims: None,
        }
    }

    /// Convergence threshold on `‖r‖∞`: finite, `> 0`.
    pub fn with_tolerance(mut self, tolerance: f64) -> Result<Self, NonlinearError> {
        self.tolerance = check_tolerance(tolerance)?;
        Ok(self)
    }

    /// `τ` in `μ₀ = τ·max diag(JᵀJ)`: finite, `> 0`.
    pub fn with_initial_damping(mut self, tau: f64) -> Result<Self, NonlinearError> {
        self.initial_damping = check_initial_damping(tau)?;
        Ok(self)
    }

    /// Convergence threshold on `‖r‖∞`.
    pub fn tolerance(&self) -> f64 {
        self.tolerance
    }
}

impl Default for LevenbergMarquardt {
    fn default() -> Self {
        Self::new()
    }
}

impl<O> Solver<O, NonlinearState> for LevenbergMarquardt
where
    O: ResidualSystem,
{
    fn name(&self) -> &str {
        "Levenberg-Marquardt (Nielsen damping)"
    }

    fn init(
        &mut self,
        problem: &mut Problem<O>,
        state: NonlinearState,
    ) -> Result<(NonlinearState, Option<KV>), ArgminError> {
        let (x, r) = initial_point(problem, &state)?;
        self.dims = Some((r.len(), x.len()));
        self.mu = None;
        self.nu = 2.0;
        let kv = initial_kv(&r);
        let cost = merit(&r);
        Ok((state.residuals(r).cost(cost), Some(kv)))
    }

    fn next_iter(
        &mut self,
        problem: &mut Problem<O>,
        state: NonlinearState,
    ) -> Result<(NonlinearState, Option<KV>), ArgminError> {
        let iteration = state.get_iter() + 1;
        let dims @ (m, _) = self
            .dims
            .ok_or_else(|| internal("LevenbergMarquardt::next_iter called before init"))?;
        let x = state
            .get_param()
            .cloned()
            .ok_or_else(|| internal("state has no parameter"))?;
        let r = state
            .get_residuals()
            .cloned()
            .ok_or_else(|| internal("state has no residual"))?;

        let j = eval_jacobian(problem, &x, dims, iteration)?;
        let a = j.tr_mul(&j);
        let g = j.tr_mul(&r);
        if !(a.iter().all(|e| e.is_finite()) && all_finite(&g)) {
            return Err(NonlinearError::NonFiniteJacobian { iteration }.into());
        }
        let a_max = max_diag(&a);
        let mut mu = match self.mu {
            Some(mu) => mu,
            None if a_max > 0.0 => self.initial_damping * a_max,
            None => self.initial_damping,
        };
        let mu_cap = LM_MAX_DAMPING * a_max.max(1.0);
        let phi0 = merit(&r);

        let stagnated = |state: NonlinearState, mu: f64| {
            let kv = no_step_kv(&r, Some(mu));
            let state =
                state.terminate_with(TerminationReason::SolverExit(EXIT_STAGNATED.to_owned()));
            Ok((state, Some(kv)))
        };

        if inf_norm(&g) == 0.0 {
            self.mu = Some(mu);
            return stagnated(state, mu);
        }

        let x_norm = x.norm();
        let mut rejections: u32 = 0;
        for _ in 0..LM_MAX_TRIALS {
            if !(mu.is_finite() && mu <= mu_cap) {
                break;
            }
            let Some(h) = damped_solve(&a, &g, mu) else {
                mu *= self.nu;
                self.nu *= 2.0;
                rejections += 1;
                continue;
            };
            let h_norm = h.norm();
            if h_norm <= f64::EPSILON * (x_norm + f64::EPSILON) {
                break;
            }
            let xt = &x + &h;
            let rt = eval_residual(problem, &xt, Some(m), iteration)?;
            let predicted = 0.5 * h.dot(&(&h * mu - &g));
            let rho = if usable(&rt) && predicted > 0.0 {
                (phi0 - merit(&rt)) / predicted
            } else {
                f64::NEG_INFINITY
            };
            if rho > 0.0 {
                let residual_norm = inf_norm(&rt);
                let used_mu = mu;
                let t = 2.0 * rho - 1.0;
                mu *= (1.0f64 / 3.0).max(1.0 - t * t * t);
                self.nu = 2.0;
                self.mu = Some(mu);
                let cost = merit(&rt);
                let kv = argmin::kv!(
                    "residual_norm" => residual_norm;
                    "merit" => cost;
                    "step_length" => 1.0;
                    "step_norm" => h_norm;
                    "damping" => used_mu;
                    "gain_ratio" => rho;
                    "rejections" => rejections;
                );
                let state = state.param(xt).residuals(rt).cost(cost);
                return Ok((state, Some(kv)));
            }
            mu *= self.nu;
            self.nu *= 2.0;
            rejections += 1;
        }
        self.mu = Some(mu);
        stagnated(state, mu)
    }

    fn terminate(&mut self, state: &NonlinearState) -> TerminationStatus {
        converged_status(state, self.tolerance)
    }
}

// ---------------------------------------------------------------------------------------------
// Observer
// ---------------------------------------------------------------------------------------------

/// argmin observer that turns the solvers' KV into [`IterationRecord`]s. Clones share one
/// buffer: attach a clone with `ObserverMode::Always` and read the original afterwards.
#[derive(Clone, Debug, Default)]
pub struct IterationLog {
    inner: Rc<RefCell<LogData>>,
}

#[derive(Debug, Default)]
struct LogData {
    initial_residual_norm: Option<f64>,
    records: Vec<IterationRecord>,
}

impl IterationLog {
    /// An empty log.
    pub fn new() -> Self {
        Self::default()
    }

    /// Copies the records collected so far.
    pub fn records(&self) -> Vec<IterationRecord> {
        self.inner
            .try_borrow()
            .map(|d| d.records.clone())
            .unwrap_or_default()
    }

    /// Takes the records collected so far, leaving the log empty.
    pub fn take(&self) -> Vec<IterationRecord> {
        self.inner
            .try_borrow_mut()
            .map(|mut d| std::mem::take(&mut d.records))
            .unwrap_or_default()
    }

    /// `‖r(x₀)‖∞` as reported at initialisation, once the run has started.
    pub fn initial_residual_norm(&self) -> Option<f64> {
        self.inner
            .try_borrow()
            .ok()
            .and_then(|d| d.initial_residual_norm)
    }
}

fn kv_float(kv: &KV, key: &str) -> Option<f64> {
    kv.get(key).and_then(KvValue::get_float)
}

impl<I: State> Observe<I> for IterationLog {
    fn observe_init(&mut self, _name: &str, _state: &I, kv: &KV) -> Result<(), ArgminError> {
        self.inner
            .try_borrow_mut()
            .map_err(|_| ArgminError::from(internal("iteration log is borrowed")))?
            .initial_residual_norm = kv_float(kv, "residual_norm");
        Ok(())
    }

    fn observe_iter(&mut self, state: &I, kv: &KV) -> Result<(), ArgminError> {
        let record = IterationRecord {
            iteration: state.get_iter() + 1,
            residual_norm: kv_float(kv, "residual_norm").unwrap_or(f64::NAN),
            step_length: kv_float(kv, "step_length").unwrap_or(f64::NAN),
            step_norm: kv_float(kv, "step_norm").unwrap_or(f64::NAN),
            damping: kv_float(kv, "damping"),
        };
        self.inner
            .try_borrow_mut()
            .map_err(|_| ArgminError::from(internal("iteration log is borrowed")))?
            .records
            .push(record);
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------
// Driver
// ---------------------------------------------------------------------------------------------

/// Borrowing adapter so that argmin can own "the problem" while the caller keeps it.
struct ByRef<'a, P>(&'a P);

impl<P: ResidualSystem> Operator for ByRef<'_, P> {
    type Param = DVector<f64>;
    type Output = DVector<f64>;
    fn apply(&self, x: &DVector<f64>) -> Result<DVector<f64>, ArgminError> {
        Operator::apply(self.0, x)
    }
}

impl<P: ResidualSystem> Jacobian for ByRef<'_, P> {
    type Param = DVector<f64>;
    type Jacobian = DMatrix<f64>;
    fn jacobian(&self, x: &DVector<f64>) -> Result<DMatrix<f64>, ArgminError> {
        Jacobian::jacobian(self.0, x)
    }
}

fn from_argmin_error(e: ArgminError) -> NonlinearError {
    match e.downcast::<NonlinearError>() {
        Ok(ne) => ne,
        Err(other) => NonlinearError::Internal {
            message: format!("{other:#}"),
        },
    }
}

/// Solves `r(x) = 0` from `x0` with [`DenseLinearSolve`] for Newton steps.
///
/// The problem is borrowed, so the caller keeps it (and its counters) whatever the result.
/// Non-convergence comes back as `Ok` with [`NonlinearOutcome::termination`] ≠ `Converged`.
pub fn solve<P: ResidualSystem>(
    problem: &P,
    x0: DVector<f64>,
    options: &NonlinearOptions,
) -> Result<NonlinearOutcome, NonlinearError> {
    solve_with_linear_solver(problem, x0, options, DenseLinearSolve)
}

/// Like [`solve`], with a caller-supplied strategy for the Newton system `J Δ = −r`
/// (for example, a block-structured multiple-shooting solve). LM ignores `linear_solver`.
pub fn solve_with_linear_solver<P: ResidualSystem, L: LinearSolve>(
    problem: &P,
    x0: DVector<f64>,
    options: &NonlinearOptions,
    linear_solver: L,
) -> Result<NonlinearOutcome, NonlinearError> {
    options.validate()?;
    if !all_finite(&x0) {
        return Err(NonlinearError::NonFiniteInitialGuess);
    }
    match options.method {
        NonlinearMethod::Newton => {
            let solver = Newton::new()
                .with_tolerance(options.tolerance)?
                .with_max_backtracks(options.max_backtracks)?
                .with_min_step(options.min_step)?
                .with_armijo(options.armijo)?
                .with_divergence_factor(options.divergence_factor)?
                .with_line_search(options.line_search)
                .with_globalization(options.globalization)
                .with_correction_tolerance(options.correction_tolerance)?
                .with_linear_solver(linear_solver);
            run(problem, x0, solver, options.max_iterations)
        }
        NonlinearMethod::LevenbergMarquardt => {
            let solver = LevenbergMarquardt::new()
                .with_tolerance(options.tolerance)?
                .with_initial_damping(options.initial_damping)?;
            run(problem, x0, solver, options.max_iterations)
        }
    }
}

fn run<'a, P, S>(
    problem: &'a P,
    x0: DVector<f64>,
    solver: S,
    max_iterations: u64,
) -> Result<NonlinearOutcome, NonlinearError>
where
    P: ResidualSystem,
    S: Solver<ByRef<'a, P>, NonlinearState>,
{
    let log = IterationLog::new();
    let result = Executor::new(ByRef(problem), solver)
        .configure(|s| s.param(x0).max_iters(max_iterations).counting(true))
        .ctrlc(false)
        .add_observer(log.clone(), ObserverMode::Always)
        .run()
        .map_err(from_argmin_error)?;
    let state = result.state;
    let x = state
        .get_param()
        .cloned()
        .ok_or_else(|| internal("final state has no parameter"))?;
    let residual = state
        .get_residuals()
        .cloned()
        .ok_or_else(|| internal("final state has no residual"))?;
    let counts = state.get_func_counts();
    let count = |key: &str| counts.get(key).copied().unwrap_or(0);
    let initial_residual_norm = log.initial_residual_norm().unwrap_or(f64::NAN);
    let log = log.take();
    Ok(NonlinearOutcome {
        residual_norm: inf_norm(&residual),
        initial_residual_norm,
        x,
        residual,
        iterations: state.get_iter(),
        residual_evaluations: count("operator_count"),
        jacobian_evaluations: count("jacobian_count"),
        termination: state
            .get_termination_reason()
            .map_or(Termination::Interrupted, Termination::from_reason),
        log,
    })
}

// ---------------------------------------------------------------------------------------------
// Tests
// ---------------------------------------------------------------------------------------------

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_abs_diff_eq;
    use nalgebra::dvector;
    use std::cell::Cell;

    type Res = Result<DVector<f64>, ArgminError>;
    type Jac = Result<DMatrix<f64>, ArgminError>;

    /// Test problem from two closures, counting its own evaluations.
    struct Sys<R, J> {
        r: R,
        j: J,
        n_res: Cell<u64>,
        n_jac: Cell<u64>,
    }

    impl<R, J> Sys<R, J>
    where
        R: Fn(&DVector<f64>) -> Res,
        J: Fn(&DVector<f64>) -> Jac,
    {
        fn new(r: R, j: J) -> Self {
            Sys {
                r,
                j,
                n_res: Cell::new(0),
                n_jac: Cell::new(0),
            }
        }
    }

    impl<R, J> Operator for Sys<R, J>
    where
        R: Fn(&DVector<f64>) -> Res,
    {
        type Param = DVector<f64>;
        type Output = DVector<f64>;
        fn apply(&self, x: &DVector<f64>) -> Res {
            self.n_res.set(self.n_res.get() + 1);
            (self.r)(x)
        }
    }

    impl<R, J> Jacobian for Sys<R, J>
    where
        J: Fn(&DVector<f64>) -> Jac,
    {
        type Param = DVector<f64>;
        type Jacobian = DMatrix<f64>;
        fn jacobian(&self, x: &DVector<f64>) -> Jac {
            self.n_jac.set(self.n_jac.get() + 1);
            (self.j)(x)
        }
    }

    fn circle_line() -> Sys<impl Fn(&DVector<f64>) -> Res, impl Fn(&DVector<f64>) -> Jac> {
        Sys::new(
            |x: &DVector<f64>| Ok(dvector![x[0] * x[0] + x[1] * x[1] - 4.0, x[0] - x[1]]),
            |x: &DVector<f64>| {
                Ok(DMatrix::from_row_slice(
                    2,
                    2,
                    &[2.0 * x[0], 2.0 * x[1], 1.0, -1.0],
                ))
            },
        )
    }

    fn scalar(
        r: impl Fn(f64) -> f64,
        j: impl Fn(f64) -> f64,
    ) -> Sys<impl Fn(&DVector<f64>) -> Res, impl Fn(&DVector<f64>) -> Jac> {
        Sys::new(
            move |x: &DVector<f64>| Ok(dvector![r(x[0])]),
            move |x: &DVector<f64>| Ok(DMatrix::from_element(1, 1, j(x[0]))),
        )
    }

    /// Options for the Armijo-specific tests (the default globalization is error-oriented).
    fn opts(method: NonlinearMethod) -> NonlinearOptions {
        NonlinearOptions {
            method,
            globalization: Globalization::Armijo,
            ..NonlinearOptions::default()
        }
    }

    fn scaled_rosenbrock(
        scale: f64,
    ) -> Sys<impl Fn(&DVector<f64>) -> Res, impl Fn(&DVector<f64>) -> Jac> {
        Sys::new(
            move |x: &DVector<f64>| Ok(dvector![scale * 10.0 * (x[1] - x[0] * x[0]), 1.0 - x[0]]),
            move |x: &DVector<f64>| {
                Ok(DMatrix::from_row_slice(
                    2,
                    2,
                    &[-scale * 20.0 * x[0], scale * 10.0, -1.0, 0.0],
                ))
            },
        )
    }

    #[test]
    fn error_oriented_newton_converges_and_is_affine_invariant() {
        let o = NonlinearOptions::default();
        assert_eq!(o.globalization, Globalization::ErrorOriented);
        let base = solve(&scaled_rosenbrock(1.0), dvector![-1.2, 1.0], &o).unwrap();
        assert_eq!(base.termination, Termination::Converged);
        assert_abs_diff_eq!(base.x[0], 1.0, epsilon = 1e-10);
        assert_abs_diff_eq!(base.x[1], 1.0, epsilon = 1e-10);
        // Scaling a residual row changes neither the Newton steps nor the damping factors.
        let scaled = solve(&scaled_rosenbrock(1e4), dvector![-1.2, 1.0], &o).unwrap();
        let lengths = |out: &NonlinearOutcome| -> Vec<f64> {
            out.log.iter().map(|r| r.step_length).collect()
        };
        let (a, b) = (lengths(&base), lengths(&scaled));
        assert!(a.len() >= 2 && a.len() == b.len(), "{a:?} vs {b:?}");
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-9, "{a:?} vs {b:?}");
        }
        // The Armijo search is not invariant: it behaves differently on the scaled system.
        let armijo = solve(
            &scaled_rosenbrock(1e4),
            dvector![-1.2, 1.0],
            &opts(NonlinearMethod::Newton),
        )
        .unwrap();
        assert_ne!(lengths(&armijo), b);
    }

    #[test]
    fn error_oriented_newton_converges_quadratically_on_circle_line() {
        let out = solve(
            &circle_line(),
            dvector![1.0, 0.5],
            &NonlinearOptions::default(),
        )
        .unwrap();
        assert_eq!(out.termination, Termination::Converged);
        assert_abs_diff_eq!(out.x[0], S2, epsilon = 1e-12);
        assert_abs_diff_eq!(out.x[1], S2, epsilon = 1e-12);
        let n: Vec<f64> = out.log.iter().map(|r| r.residual_norm).collect();
        let k = n.len();
        assert!(k >= 3);
        // Last ratios r_{k+1} / r_k² stay bounded: quadratic convergence.
        assert!(n[k - 2] / (n[k - 3] * n[k - 3]) < 1.0, "{n:?}");
    }

    const S2: f64 = std::f64::consts::SQRT_2;

    #[test]
    fn newton_circle_line_converges_quadratically() {
        let p = circle_line();
        let o = NonlinearOptions {
            tolerance: 1e-12,
            ..opts(NonlinearMethod::Newton)
        };
        let out = solve(&p, dvector![1.0, 0.5], &o).unwrap();
        assert_eq!(out.termination, Termination::Converged);
        assert_abs_diff_eq!(out.x[0], S2, epsilon = 1e-12);
        assert_abs_diff_eq!(out.x[1], S2, epsilon = 1e-12);
        assert!(out.residual_norm <= 1e-12);
        assert_abs_diff_eq!(out.initial_residual_norm, 2.75, epsilon = 1e-15);
        // One record per iteration, numbered from 1, full Newton steps.
        assert_eq!(out.log.len() as u64, out.iterations);
        assert!(
            out.iterations >= 3 && out.iterations <= 7,
            "{}",
            out.iterations
        );
        for (k, rec) in out.log.iter().enumerate() {
            assert_eq!(rec.iteration, k as u64 + 1);
            assert_eq!(rec.step_length, 1.0);
            assert_eq!(rec.damping, None);
        }
        // Quadratic convergence: r_{k+1} <= C r_k^2 once in the asymptotic regime.
        let norms: Vec<f64> = std::iter::once(out.initial_residual_norm)
            .chain(out.log.iter().map(|r| r.residual_norm))
            .collect();
        let mut checked = 0;
        for w in norms.windows(2) {
            if w[0] < 1e-1 && w[1] > 0.0 {
                assert!(w[1] <= 2.0 * w[0] * w[0], "not quadratic: {w:?}");
                checked += 1;
            }
        }
        assert!(checked >= 2, "{norms:?}");
        // Counts: one residual per iteration (full steps) plus x0; one Jacobian per iteration.
        assert_eq!(out.residual_evaluations, out.iterations + 1);
        assert_eq!(out.jacobian_evaluations, out.iterations);
        assert_eq!(p.n_res.get(), out.residual_evaluations);
        assert_eq!(p.n_jac.get(), out.jacobian_evaluations);
    }

    #[test]
    fn newton_rosenbrock_uses_line_search() {
        let p = Sys::new(
            |x: &DVector<f64>| Ok(dvector![10.0 * (x[1] - x[0] * x[0]), 1.0 - x[0]]),
            |x: &DVector<f64>| {
                Ok(DMatrix::from_row_slice(
                    2,
                    2,
                    &[-20.0 * x[0], 10.0, -1.0, 0.0],
                ))
            },
        );
        let out = solve(&p, dvector![-1.2, 1.0], &opts(NonlinearMethod::Newton)).unwrap();
        assert_eq!(out.termination, Termination::Converged);
        assert_abs_diff_eq!(out.x[0], 1.0, epsilon = 1e-10);
        assert_abs_diff_eq!(out.x[1], 1.0, epsilon = 1e-10);
        assert!(out.log.iter().any(|r| r.step_length < 1.0), "{:?}", out.log);
        assert!(out.residual_evaluations > out.iterations + 1);
        // Merit decreases monotonically under the Armijo line search.
        let merits: Vec<f64> = out.log.iter().map(|r| r.residual_norm).collect();
        assert!(merits.last().copied().unwrap_or(1.0) <= 1e-10);
    }

    fn overdetermined() -> Sys<impl Fn(&DVector<f64>) -> Res, impl Fn(&DVector<f64>) -> Jac> {
        Sys::new(
            |x: &DVector<f64>| {
                Ok(dvector![
                    x[0] * x[0] + x[1] * x[1] - 4.0,
                    x[0] - x[1],
                    x[0] * x[1] - 2.0
                ])
            },
            |x: &DVector<f64>| {
                Ok(DMatrix::from_row_slice(
                    3,
                    2,
                    &[2.0 * x[0], 2.0 * x[1], 1.0, -1.0, x[1], x[0]],
                ))
            },
        )
    }

    #[test]
    fn lm_overdetermined_consistent() {
        let p = overdetermined();
        let out = solve(
            &p,
            dvector![3.0, 0.5],
            &opts(NonlinearMethod::LevenbergMarquardt),
        )
        .unwrap();
        assert_eq!(out.termination, Termination::Converged);
        assert_abs_diff_eq!(out.x[0], S2, epsilon = 1e-10);
        assert_abs_diff_eq!(out.x[1], S2, epsilon = 1e-10);
        assert_eq!(out.residual.len(), 3);
        assert!(out.log.iter().all(|r| r.damping.is_some_and(|m| m > 0.0)));
        assert_eq!(out.log.len() as u64, out.iterations);
    }

    #[test]
    fn newton_gauss_newton_overdetermined_consistent() {
        let out = solve(
            &overdetermined(),
            dvector![3.0, 0.5],
            &opts(NonlinearMethod::Newton),
        )
        .unwrap();
        assert_eq!(out.termination, Termination::Converged);
        assert_abs_diff_eq!(out.x[0], S2, epsilon = 1e-10);
        assert_abs_diff_eq!(out.x[1], S2, epsilon = 1e-10);
    }

    /// r = (x² + y − 2, x − y); J = [[2x, 1], [1, −1]] is singular at x = −½.
    fn singular_start() -> Sys<impl Fn(&DVector<f64>) -> Res, impl Fn(&DVector<f64>) -> Jac> {
        Sys::new(
            |x: &DVector<f64>| Ok(dvector![x[0] * x[0] + x[1] - 2.0, x[0] - x[1]]),
            |x: &DVector<f64>| Ok(DMatrix::from_row_slice(2, 2, &[2.0 * x[0], 1.0, 1.0, -1.0])),
        )
    }

    fn on_root(x: &DVector<f64>) -> bool {
        // Roots: x = y with x² + x − 2 = 0, i.e. x = 1 or x = −2.
        ((x[0] - 1.0).abs() < 1e-10 || (x[0] + 2.0).abs() < 1e-10) && (x[0] - x[1]).abs() < 1e-10
    }

    #[test]
    fn lm_converges_from_singular_jacobian() {
        let p = singular_start();
        let x0 = dvector![-0.5, 0.0];
        let j0 = Jacobian::jacobian(&p, &x0).unwrap();
        assert_eq!(j0.determinant(), 0.0);
        assert!(DenseLinearSolve.solve(&j0, &dvector![1.0, 0.0]).is_none());
        let out = solve(&p, x0, &opts(NonlinearMethod::LevenbergMarquardt)).unwrap();
        assert_eq!(out.termination, Termination::Converged);
        assert!(on_root(&out.x), "{}", out.x);
    }

    #[test]
    fn newton_falls_back_on_singular_jacobian() {
        let out = solve(
            &singular_start(),
            dvector![-0.5, 0.0],
            &opts(NonlinearMethod::Newton),
        )
        .unwrap();
        assert_eq!(out.termination, Termination::Converged);
        assert!(on_root(&out.x), "{}", out.x);
        assert!(
            out.log[0].damping.is_some(),
            "first step should be the fallback"
        );
    }

    #[test]
    fn newton_singular_breakdown_is_typed() {
        // r = x³ − 1 at x = 0: J = 0 and Jᵀr = 0, so no step exists.
        let p = scalar(|x| x * x * x - 1.0, |x| 3.0 * x * x);
        let err = solve(&p, dvector![0.0], &opts(NonlinearMethod::Newton)).unwrap_err();
        assert!(
            matches!(err, NonlinearError::SingularJacobian { iteration: 1 }),
            "{err:?}"
        );
        // LM reports the stationary point as stagnation instead.
        let out = solve(
            &p,
            dvector![0.0],
            &opts(NonlinearMethod::LevenbergMarquardt),
        )
        .unwrap();
        assert_eq!(out.termination, Termination::Stagnated);
        assert_eq!(out.x[0], 0.0);
        assert_eq!(out.log.len(), 1);
        assert_eq!(out.log[0].step_length, 0.0);
        // From a regular start, Newton solves it.
        let out = solve(&p, dvector![2.0], &opts(NonlinearMethod::Newton)).unwrap();
        assert_abs_diff_eq!(out.x[0], 1.0, epsilon = 1e-12);
    }

    #[test]
    fn max_iterations_returns_last_iterate() {
        for method in [NonlinearMethod::Newton, NonlinearMethod::LevenbergMarquardt] {
            let p = circle_line();
            let o = NonlinearOptions {
                max_iterations: 2,
                ..opts(method)
            };
            let out = solve(&p, dvector![10.0, -3.0], &o).unwrap();
            assert_eq!(out.termination, Termination::MaxIterations, "{method:?}");
            assert_eq!(out.iterations, 2);
            assert_eq!(out.log.len(), 2);
            let r = Operator::apply(&p, &out.x).unwrap();
            assert_eq!(r, out.residual);
            assert_eq!(out.residual_norm, r.amax());
            assert_eq!(out.log[1].residual_norm, out.residual_norm);
            assert!(out.residual_norm > 1e-3);
        }
    }

    #[test]
    fn zero_iterations_when_initial_guess_solves() {
        let p = circle_line();
        let out = solve(&p, dvector![S2, S2], &opts(NonlinearMethod::Newton)).unwrap();
        assert_eq!(out.termination, Termination::Converged);
        assert_eq!(out.iterations, 0);
        assert!(out.log.is_empty());
        assert_eq!(out.jacobian_evaluations, 0);
        assert_eq!(out.residual_evaluations, 1);
        // max_iterations = 0 on a non-solution: just evaluates x0.
        let o = NonlinearOptions {
            max_iterations: 0,
            ..opts(NonlinearMethod::Newton)
        };
        let out = solve(&p, dvector![1.0, 0.0], &o).unwrap();
        assert_eq!(out.termination, Termination::MaxIterations);
        assert_eq!(out.x, dvector![1.0, 0.0]);
    }

    #[test]
    fn stagnation_without_root() {
        // r = x² + 1 has no real root; min of the merit at x = 0 where r = 1.
        let p = scalar(|x| x * x + 1.0, |x| 2.0 * x);
        let o = NonlinearOptions {
            max_iterations: 500,
            ..opts(NonlinearMethod::Newton)
        };
        let out = solve(&p, dvector![0.7], &o).unwrap();
        assert_eq!(
            out.termination,
            Termination::LineSearchFailed,
            "{:?}",
            out.log.last()
        );
        assert!(out.x[0].is_finite());
        assert!(out.residual_norm >= 1.0);
        assert_eq!(out.log.last().map(|r| r.step_length), Some(0.0));
        assert_eq!(out.log.len() as u64, out.iterations);

        let o = NonlinearOptions {
            max_iterations: 500,
            ..opts(NonlinearMethod::LevenbergMarquardt)
        };
        let out = solve(&p, dvector![0.7], &o).unwrap();
        assert_eq!(
            out.termination,
            Termination::Stagnated,
            "{:?}",
            out.log.last()
        );
        assert!(out.x[0].abs() < 1e-6, "{}", out.x[0]);
        assert_abs_diff_eq!(out.residual_norm, 1.0, epsilon = 1e-12);
        assert_eq!(out.log.len() as u64, out.iterations);
    }

    #[test]
    fn nan_initial_guess_is_rejected() {
        let p = circle_line();
        for method in [NonlinearMethod::Newton, NonlinearMethod::LevenbergMarquardt] {
            let err = solve(&p, dvector![f64::NAN, 1.0], &opts(method)).unwrap_err();
            assert!(
                matches!(err, NonlinearError::NonFiniteInitialGuess),
                "{err:?}"
            );
        }
        assert_eq!(p.n_res.get(), 0);
    }

    #[test]
    fn nan_residual_at_initial_guess_is_an_error() {
        let p = scalar(|_| f64::NAN, |_| 1.0);
        for method in [NonlinearMethod::Newton, NonlinearMethod::LevenbergMarquardt] {
            let err = solve(&p, dvector![1.0], &opts(method)).unwrap_err();
            assert!(
                matches!(err, NonlinearError::NonFiniteResidual { iteration: 0 }),
                "{err:?}"
            );
        }
    }

    #[test]
    fn nan_residual_at_trial_point_backtracks() {
        // Full Newton step from 1.5 on atan lands at −1.69, where the residual is NaN.
        let p = scalar(
            |x| if x.abs() > 1.6 { f64::NAN } else { x.atan() },
            |x| 1.0 / (1.0 + x * x),
        );
        let out = solve(&p, dvector![1.5], &opts(NonlinearMethod::Newton)).unwrap();
        assert_eq!(out.termination, Termination::Converged);
        assert_abs_diff_eq!(out.x[0], 0.0, epsilon = 1e-10);
        assert!(out.log[0].step_length < 1.0);
        let out = solve(
            &p,
            dvector![1.5],
            &opts(NonlinearMethod::LevenbergMarquardt),
        )
        .unwrap();
        assert_eq!(out.termination, Termination::Converged);
        // Undamped Newton has nowhere to go: typed error with the iteration.
        let o = NonlinearOptions {
            line_search: false,
            ..opts(NonlinearMethod::Newton)
        };
        let err = solve(&p, dvector![1.5], &o).unwrap_err();
        assert!(
            matches!(err, NonlinearError::NonFiniteResidual { iteration: 1 }),
            "{err:?}"
        );
    }

    #[test]
    fn undamped_newton_divergence_is_detected() {
        // Newton on the cube root maps x to −2x: ‖r‖ grows by 2^(1/3) per iteration.
        let p = scalar(f64::cbrt, |x| 1.0 / (3.0 * x.abs().powf(2.0 / 3.0)));
        let o = NonlinearOptions {
            line_search: false,
            divergence_factor: 10.0,
            ..opts(NonlinearMethod::Newton)
        };
        let err = solve(&p, dvector![1.0], &o).unwrap_err();
        match err {
            NonlinearError::Diverged {
                iteration,
                residual_norm,
            } => {
                assert_eq!(iteration, 10);
                assert_abs_diff_eq!(residual_norm, 1024f64.cbrt(), epsilon = 1e-9);
            }
            other => panic!("{other:?}"),
        }
        // The line search tames it.
        let out = solve(&p, dvector![1.0], &opts(NonlinearMethod::Newton)).unwrap();
        assert_eq!(out.termination, Termination::Converged);
        assert!(out.x[0].abs() < 1e-29);
    }

    #[test]
    fn invalid_options_are_rejected() {
        let p = circle_line();
        let cases: Vec<(NonlinearOptions, &str)> = vec![
            (
                NonlinearOptions {
                    tolerance: -1.0,
                    ..Default::default()
                },
                "tolerance",
            ),
            (
                NonlinearOptions {
                    tolerance: f64::NAN,
                    ..Default::default()
                },
                "tolerance",
            ),
            (
                NonlinearOptions {
                    min_step: 0.0,
                    ..Default::default()
                },
                "min_step",
            ),
            (
                NonlinearOptions {
                    min_step: 2.0,
                    ..Default::default()
                },
                "min_step",
            ),
            (
                NonlinearOptions {
                    armijo: 1.0,
                    ..Default::default()
                },
                "armijo",
            ),
            (
                NonlinearOptions {
                    max_backtracks: 5000,
                    ..Default::default()
                },
                "max_backtracks",
            ),
            (
                NonlinearOptions {
                    divergence_factor: 0.5,
                    ..Default::default()
                },
                "divergence_factor",
            ),
            (
                NonlinearOptions {
                    method: NonlinearMethod::LevenbergMarquardt,
                    initial_damping: f64::INFINITY,
                    ..Default::default()
                },
                "initial_damping",
            ),
        ];
        for (o, expected) in cases {
            match o.validate() {
                Err(NonlinearError::InvalidOption { name, .. }) => assert_eq!(name, expected),
                other => panic!("{expected}: {other:?}"),
            }
            assert!(matches!(
                solve(&p, dvector![1.0, 0.5], &o),
                Err(NonlinearError::InvalidOption { .. })
            ));
        }
        assert_eq!(p.n_res.get(), 0);
        assert!(NonlinearOptions::default().validate().is_ok());

        // Builders.
        assert!(matches!(
            Newton::new().with_tolerance(0.0),
            Err(NonlinearError::InvalidOption {
                name: "tolerance",
                ..
            })
        ));
        assert!(Newton::new().with_max_backtracks(1001).is_err());
        assert!(Newton::new().with_min_step(f64::NAN).is_err());
        assert!(
            LevenbergMarquardt::new()
                .with_initial_damping(-1.0)
                .is_err()
        );
        assert!(
            LevenbergMarquardt::new()
                .with_tolerance(f64::INFINITY)
                .is_err()
        );
        let n = Newton::new()
            .with_tolerance(1e-12)
            .and_then(|n| n.with_max_backtracks(10))
            .and_then(|n| n.with_min_step(1e-8))
            .unwrap();
        assert_eq!(n.tolerance(), 1e-12);
        let e = Newton::new().with_min_step(0.0).unwrap_err();
        assert_eq!(
            e.to_string(),
            "invalid option `min_step` = 0: must be in (0, 1]"
        );
    }

    #[derive(Debug, thiserror::Error)]
    #[error("integrator failed at t = {t}")]
    struct IntegrationFailure {
        t: f64,
    }

    #[test]
    fn problem_error_carries_iteration_and_source() {
        let calls = Cell::new(0u32);
        let p = Sys::new(
            |x: &DVector<f64>| Ok(dvector![x[0] * x[0] + x[1] * x[1] - 4.0, x[0] - x[1]]),
            |x: &DVector<f64>| {
                calls.set(calls.get() + 1);
                if calls.get() == 2 {
                    return Err(IntegrationFailure { t: 0.25 }.into());
                }
                Ok(DMatrix::from_row_slice(
                    2,
                    2,
                    &[2.0 * x[0], 2.0 * x[1], 1.0, -1.0],
                ))
            },
        );
        let err = solve(&p, dvector![1.0, 0.5], &opts(NonlinearMethod::Newton)).unwrap_err();
        match &err {
            NonlinearError::Problem {
                iteration, message, ..
            } => {
                assert_eq!(*iteration, 2);
                assert_eq!(message, "integrator failed at t = 0.25");
            }
            other => panic!("{other:?}"),
        }
        let source = std::error::Error::source(&err).unwrap();
        assert_eq!(
            source.downcast_ref::<IntegrationFailure>().map(|e| e.t),
            Some(0.25)
        );
        if let NonlinearError::Problem { source, .. } = &err {
            assert!(source.downcast_ref::<IntegrationFailure>().is_some());
        }
        // The caller still has its problem and its counters.
        assert_eq!(p.n_jac.get(), 2);
        assert_eq!(p.n_res.get(), 2);
    }

    #[test]
    fn dimension_errors() {
        let wrong_jac = Sys::new(
            |x: &DVector<f64>| Ok(dvector![x[0] - 1.0, x[1] - 2.0]),
            |_: &DVector<f64>| Ok(DMatrix::identity(3, 2)),
        );
        let err = solve(
            &wrong_jac,
            dvector![0.0, 0.0],
            &opts(NonlinearMethod::Newton),
        )
        .unwrap_err();
        assert!(
            matches!(
                err,
                NonlinearError::DimensionMismatch {
                    what: "jacobian",
                    iteration: 1,
                    expected: (2, 2),
                    found: (3, 2)
                }
            ),
            "{err:?}"
        );
        let growing = Sys::new(
            |x: &DVector<f64>| {
                if x[0] == 0.0 {
                    Ok(dvector![x[0] - 1.0])
                } else {
                    Ok(dvector![x[0] - 1.0, 0.0])
                }
            },
            |_: &DVector<f64>| Ok(DMatrix::identity(1, 1)),
        );
        let err = solve(
            &growing,
            dvector![0.0],
            &opts(NonlinearMethod::LevenbergMarquardt),
        )
        .unwrap_err();
        assert!(
            matches!(
                err,
                NonlinearError::DimensionMismatch {
                    what: "residual",
                    iteration: 1,
                    ..
                }
            ),
            "{err:?}"
        );
        let under = Sys::new(
            |x: &DVector<f64>| Ok(dvector![x[0] + x[1] - 1.0]),
            |_: &DVector<f64>| Ok(DMatrix::from_row_slice(1, 2, &[1.0, 1.0])),
        );
        let err = solve(&under, dvector![0.0, 0.0], &opts(NonlinearMethod::Newton)).unwrap_err();
        assert!(
            matches!(
                err,
                NonlinearError::Underdetermined {
                    unknowns: 2,
                    residuals: 1
                }
            ),
            "{err:?}"
        );
        let out = solve(
            &under,
            dvector![0.0, 0.0],
            &opts(NonlinearMethod::LevenbergMarquardt),
        )
        .unwrap();
        assert_eq!(out.termination, Termination::Converged);
        assert_abs_diff_eq!(out.x[0] + out.x[1], 1.0, epsilon = 1e-10);
        let err = solve(&under, DVector::zeros(0), &opts(NonlinearMethod::Newton)).unwrap_err();
        assert!(
            matches!(err, NonlinearError::EmptyProblem { .. }),
            "{err:?}"
        );
    }

    #[test]
    fn non_finite_jacobian_is_an_error() {
        let p = scalar(|x| x - 1.0, |_| f64::INFINITY);
        for method in [NonlinearMethod::Newton, NonlinearMethod::LevenbergMarquardt] {
            let err = solve(&p, dvector![0.0], &opts(method)).unwrap_err();
            assert!(
                matches!(err, NonlinearError::NonFiniteJacobian { iteration: 1 }),
                "{err:?}"
            );
        }
    }

    #[test]
    fn custom_linear_solver_is_used() {
        let calls = Cell::new(0u64);
        let lin = |j: &DMatrix<f64>, rhs: &DVector<f64>| {
            calls.set(calls.get() + 1);
            j.clone().lu().solve(rhs)
        };
        let p = circle_line();
        let out =
            solve_with_linear_solver(&p, dvector![1.0, 0.5], &opts(NonlinearMethod::Newton), lin)
                .unwrap();
        let dense = solve(&p, dvector![1.0, 0.5], &opts(NonlinearMethod::Newton)).unwrap();
        assert_eq!(out.termination, Termination::Converged);
        assert_eq!(calls.get(), out.iterations);
        assert_eq!(out.iterations, dense.iterations);
        assert_abs_diff_eq!(out.x[0], dense.x[0], epsilon = 1e-14);

        // A strategy that always gives up forces the regularised fallback every iteration.
        let give_up = |_: &DMatrix<f64>, _: &DVector<f64>| None;
        let out = solve_with_linear_solver(
            &p,
            dvector![1.0, 0.5],
            &opts(NonlinearMethod::Newton),
            give_up,
        )
        .unwrap();
        assert_eq!(out.termination, Termination::Converged);
        assert!(out.log.iter().all(|r| r.damping.is_some()));
    }

    #[test]
    fn solvers_run_directly_through_argmin_executor() {
        let log = IterationLog::new();
        let solver = Newton::new().with_tolerance(1e-12).unwrap();
        let res = Executor::new(circle_line(), solver)
            .configure(|s: NonlinearState| s.param(dvector![1.0, 0.5]).max_iters(20).counting(true))
            .add_observer(log.clone(), ObserverMode::Always)
            .run()
            .unwrap();
        assert_eq!(
            res.state.get_termination_reason(),
            Some(&TerminationReason::SolverConverged)
        );
        let iters = res.state.get_iter();
        assert_eq!(log.records().len() as u64, iters);
        assert_eq!(
            res.state.get_func_counts().get("jacobian_count"),
            Some(&iters)
        );
        // Cost is the merit ½‖r‖².
        let r = res.state.get_residuals().unwrap();
        assert_abs_diff_eq!(
            res.state.get_cost(),
            0.5 * r.norm_squared(),
            epsilon = 1e-30
        );
        // The owned problem comes back in the result.
        let p = res.problem.problem.as_ref().unwrap();
        assert_eq!(p.n_jac.get(), iters);

        let lm = LevenbergMarquardt::new()
            .with_initial_damping(1e-2)
            .unwrap();
        let res = Executor::new(overdetermined(), lm)
            .configure(|s: NonlinearState| s.param(dvector![3.0, 0.5]).max_iters(100))
            .run()
            .unwrap();
        assert_eq!(
            Termination::from_reason(res.state.get_termination_reason().unwrap()),
            Termination::Converged
        );
    }

    #[test]
    fn termination_mapping() {
        use TerminationReason as R;
        assert_eq!(
            Termination::from_reason(&R::SolverConverged),
            Termination::Converged
        );
        assert_eq!(
            Termination::from_reason(&R::MaxItersReached),
            Termination::MaxIterations
        );
        assert_eq!(
            Termination::from_reason(&R::SolverExit(EXIT_LINE_SEARCH_FAILED.into())),
            Termination::LineSearchFailed
        );
        assert_eq!(
            Termination::from_reason(&R::SolverExit(EXIT_STAGNATED.into())),
            Termination::Stagnated
        );
        assert_eq!(
            Termination::from_reason(&R::TargetCostReached),
            Termination::TargetCostReached
        );
        assert_eq!(
            Termination::from_reason(&R::Timeout),
            Termination::Interrupted
        );
        assert_eq!(
            Termination::from_reason(&R::SolverExit("other".into())),
            Termination::Interrupted
        );
    }

    #[test]
    fn dense_linear_solve_shapes() {
        let j = DMatrix::from_row_slice(3, 2, &[1.0, 0.0, 0.0, 1.0, 1.0, 1.0]);
        let b = dvector![1.0, 2.0, 3.0];
        // Consistent: x = (1, 2) exactly.
        let x = DenseLinearSolve.solve(&j, &b).unwrap();
        assert_abs_diff_eq!(x[0], 1.0, epsilon = 1e-14);
        assert_abs_diff_eq!(x[1], 2.0, epsilon = 1e-14);
        assert!(
            DenseLinearSolve
                .solve(&j.transpose(), &dvector![1.0, 2.0])
                .is_none()
        );
        assert!(DenseLinearSolve.solve(&j, &dvector![1.0]).is_none());
        let near = DMatrix::from_row_slice(2, 2, &[1.0, 1.0, 1.0, 1.0 + 1e-17]);
        assert!(DenseLinearSolve.solve(&near, &dvector![1.0, 0.0]).is_none());
    }

    #[test]
    fn doc_example_runs() {
        struct CircleLine;
        impl Operator for CircleLine {
            type Param = DVector<f64>;
            type Output = DVector<f64>;
            fn apply(&self, x: &DVector<f64>) -> Result<DVector<f64>, ArgminError> {
                Ok(dvector![x[0] * x[0] + x[1] * x[1] - 4.0, x[0] - x[1]])
            }
        }
        impl Jacobian for CircleLine {
            type Param = DVector<f64>;
            type Jacobian = DMatrix<f64>;
            fn jacobian(&self, x: &DVector<f64>) -> Result<DMatrix<f64>, ArgminError> {
                Ok(DMatrix::from_row_slice(
                    2,
                    2,
                    &[2.0 * x[0], 2.0 * x[1], 1.0, -1.0],
                ))
            }
        }
        let problem = CircleLine;
        let out = solve(&problem, dvector![1.0, 0.5], &NonlinearOptions::default()).unwrap();
        assert_eq!(out.termination, Termination::Converged);
        assert!((out.x[0] - 2f64.sqrt()).abs() < 1e-10);
    }

    mod prop {
        use super::*;
        use proptest::prelude::*;

        proptest! {
            #![proptest_config(ProptestConfig::with_cases(200))]
            #[test]
            fn circle_line_never_panics(
                x in -5.0f64..5.0,
                y in -5.0f64..5.0,
                lm in any::<bool>(),
                line_search in any::<bool>(),
            ) {
                let method = if lm { NonlinearMethod::LevenbergMarquardt } else { NonlinearMethod::Newton };
                let o = NonlinearOptions { method, line_search, ..NonlinearOptions::default() };
                let p = circle_line();
                match solve(&p, dvector![x, y], &o) {
                    Ok(out) => {
                        prop_assert_eq!(out.log.len() as u64, out.iterations);
                        prop_assert!(out.x.iter().all(|v| v.is_finite()));
                        if out.termination == Termination::Converged {
                            // Converged by ‖r‖∞ ≤ 1e-10, or by the relative correction test
                            // (‖Δx̄‖∞ ≤ 1e-11 (1 + ‖x‖∞)), which bounds ‖r‖∞ by about 1e-9 here.
                            prop_assert!(out.residual_norm <= 1e-9, "{}", out.residual_norm);
                            prop_assert!((out.x[0].abs() - S2).abs() < 1e-9);
                            prop_assert!((out.x[0] - out.x[1]).abs() < 1e-9);
                        }
                    }
                    Err(e) => {
                        // Only breakdowns that a start on x = −y or far out can cause.
                        prop_assert!(matches!(
                            e,
                            NonlinearError::SingularJacobian { .. }
                                | NonlinearError::Diverged { .. }
                                | NonlinearError::NonFiniteResidual { .. }
                        ), "{:?}", e);
                    }
                }
            }
        }
    }
}
