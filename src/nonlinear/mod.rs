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
//! below `min_step`, the regularised step above is tried with the same search before the
//! solver gives up: on a (nearly) rank-deficient `J`, such as a shooting system with redundant
//! boundary conditions whose Jacobian is regular only by integration noise, the null-space
//! component of the LU step is that noise amplified (the step can be of length `10³` where
//! the solution is at distance 1), and the regularised step damps it. Only if that search fails
//! too does the solver stop with [`Termination::LineSearchFailed`] (stagnation).
//! The line search can be switched off to get undamped Newton iterations
//! ([`Newton::with_line_search`]).
//!
//! **Jacobian reuse** ([`NonlinearOptions::jacobian_reuse`]` = Some(κ)`, simplified Newton).
//! Where `J` costs much more than `r` (multiple shooting integrates `2N` variational directions
//! for it), a matrix that still steers well is kept. After a full step `Δ` (`α = 1`, not the
//! regularised fallback) the simplified correction `Δ̄ = −J⁻¹ r(x + Δ)` with the *same* `J` is
//! known (the error-oriented damping has computed it; the Armijo search solves for it). If it
//! contracts, `‖Δ̄‖ ≤ κ‖Δ‖`, the next iteration takes `Δ̄` as its step and evaluates no `J`; the
//! iteration then converges linearly with factor about `κ` instead of quadratically, each step
//! costing one residual instead of a residual and a Jacobian. A kept matrix gets one trial: if
//! its step fails the damping test (or is not a descent direction) `J` is evaluated at the
//! current iterate and the iteration proceeds as plain Newton. The same rule with a first
//! matrix from elsewhere ([`solve_from_jacobian`], [`Newton::with_initial_jacobian`]: a coarse
//! stage's or the previous continuation step's [`NonlinearOutcome::jacobian`]) saves the first
//! evaluation. The root and the convergence test are those of `r`, so reuse changes the path,
//! never the answer.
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
//! `‖h‖₂ ≤ ε(‖x‖₂ + ε)`, or `μ > 10¹⁶·max(1, max diag(JᵀJ))`. With a *merit tolerance*
//! `δ > 0` ([`NonlinearOptions::merit_tolerance`]) it also stops, as `Stagnated`, after an
//! accepted step with `φ(x) − φ(x+h) ≤ δ φ(x)`: the rule for least-squares minimisations whose
//! residual does not vanish at the solution (the direct method of [`crate::friction::direct`]).
//! LM accepts any shape of system, including underdetermined ones.
//!
//! **Broyden updates** ([`NonlinearOptions::broyden_updates`]` = k > 0`). Where `J` costs many
//! residuals (finite differences of a simulator), an accepted step `h` whose gain ratio is at
//! least ¼ updates the matrix by Broyden's rank-one formula, `J ← J + (Δr − J h) hᵀ / hᵀh`
//! (the least change, in the Frobenius norm, that makes the secant condition `J h = Δr` hold),
//! and the next iteration uses it without evaluating `J` (Madsen, Nielsen & Tingleff 2004,
//! §3.4). At most `k` updates follow each other. An updated matrix gets two trial steps; if
//! neither is accepted, or if its model calls the point stationary (`Jᵀr = 0`, or a merit
//! decrease below the merit tolerance), `J` is evaluated at the same point and the iteration
//! proceeds as plain LM. So the stopping tests are always those of a fresh `J`.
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
//! # Layout
//!
//! `mod.rs` holds the problem interface, errors, options, outcome and the driver [`solve`];
//! `newton.rs` [`Newton`], `levenberg_marquardt.rs` [`LevenbergMarquardt`], `linear.rs` the
//! Newton-step strategy [`LinearSolve`] (dense, and banded through [`crate::linalg::banded`]),
//! `observer.rs` the [`IterationLog`] observer, [`factored`] the same [`Newton`] on a system that
//! factorises its own Newton matrix ([`FactoredSystem`], [`Newton::solve_factored`]: the
//! collocation solver's iteration).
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
//! ```
//! use argmin::core::{Error, Jacobian, Operator};
//! use nalgebra::{DMatrix, DVector, dvector};
//! use desens::nonlinear::{solve, NonlinearOptions, Termination};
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
//! let out = solve(&problem, dvector![1.0, 0.5], &NonlinearOptions::default())?;
//! assert_eq!(out.termination, Termination::Converged);
//! assert!((out.x[0] - 2f64.sqrt()).abs() < 1e-10);
//! # Ok::<(), desens::nonlinear::NonlinearError>(())
//! ```

pub mod factored;
mod levenberg_marquardt;
mod linear;
mod newton;
mod observer;
#[cfg(test)]
mod tests;

pub use factored::{FactoredOutcome, FactoredSystem};
pub use levenberg_marquardt::{LM_MAX_DAMPING, LevenbergMarquardt};
pub use linear::{DenseLinearSolve, LinearSolve};
pub use newton::Newton;
pub use observer::{IterationLog, ProgressObserver};

use std::cell::RefCell;
use std::fmt;
use std::rc::Rc;
use std::sync::Arc;
use std::time::Instant;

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
/// argmin's [`TerminationReason::SolverExit`] message used by both solvers when
/// [`NonlinearOptions::deadline`] has passed.
pub const EXIT_TIME_LIMIT: &str = "time limit reached";

// ---------------------------------------------------------------------------------------------
// Deadline and progress
// ---------------------------------------------------------------------------------------------

/// The error a problem returns from `apply` or `jacobian` to say "the deadline passed while I
/// was evaluating" (for example between the integrations of two shooting intervals). The
/// solvers then end the run with [`Termination::TimeLimit`] at the last accepted iterate
/// instead of failing. Returned while evaluating the initial guess it is an error
/// ([`NonlinearError::Problem`] with this as its source): there is no iterate yet.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[error("the time limit passed")]
pub struct DeadlinePassed;

/// True once `deadline` has passed.
pub fn expired(deadline: Option<Instant>) -> bool {
    deadline.is_some_and(|d| Instant::now() >= d)
}

/// A progress callback shared by clones of the options that carry it (nonlinear solves,
/// continuations). It is called on the solving thread; rate limiting is the callee's business.
#[derive(Clone)]
pub struct ProgressHook(Arc<dyn Fn(&ProgressEvent) + Send + Sync>);

impl ProgressHook {
    /// Wraps a callback.
    pub fn new(f: impl Fn(&ProgressEvent) + Send + Sync + 'static) -> Self {
        Self(Arc::new(f))
    }

    /// Calls the callback.
    pub fn emit(&self, event: &ProgressEvent) {
        (self.0)(event)
    }
}

impl fmt::Debug for ProgressHook {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("ProgressHook")
    }
}

impl PartialEq for ProgressHook {
    /// Two hooks are equal when they share one callback.
    fn eq(&self, other: &Self) -> bool {
        Arc::ptr_eq(&self.0, &other.0)
    }
}

/// What a [`ProgressHook`] is told.
#[derive(Clone, Debug, PartialEq)]
#[non_exhaustive]
pub enum ProgressEvent {
    /// A solver stage begins (`"nominal solve"`, `"σ-ramp"`, `"ε-chain"`, …).
    Stage(&'static str),
    /// One nonlinear iteration ended (Newton or Levenberg–Marquardt).
    Iteration(IterationRecord),
    /// A continuation step ended.
    Continuation {
        /// Name of the homotopy parameter (`"σ"`, `"ε"`, …).
        parameter: &'static str,
        /// The value the step aimed at.
        value: f64,
        /// Whether the step was accepted.
        accepted: bool,
        /// Newton iterations of the step's solve.
        iterations: u64,
        /// `‖r‖∞` at the step's solution.
        residual_norm: f64,
    },
}

/// Calls `hook`, if any, with `event`.
pub fn emit(hook: Option<&ProgressHook>, event: ProgressEvent) {
    if let Some(h) = hook {
        h.emit(&event);
    }
}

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
    /// Newton: Jacobian reuse (simplified Newton). `Some(κ)`, `κ` in `(0, 1)`: after a full
    /// step `Δ` whose simplified correction contracts, `‖Δ̄‖ ≤ κ‖Δ‖`, the next iteration keeps
    /// the Newton matrix and takes `Δ̄` as its step, without evaluating `J`; a kept matrix
    /// whose step fails the damping test is replaced by a fresh `J` at once. Worth it where
    /// `J` costs much more than `r` (multiple shooting: the variational equations). `None`
    /// (the default) evaluates `J` at every iteration.
    pub jacobian_reuse: Option<f64>,
    /// LM: at most this many consecutive Broyden updates of `J` between evaluations. After an
    /// accepted step `h` with gain ratio `ρ ≥ ¼`, `J ← J + (Δr − J h) hᵀ / hᵀh` serves the
    /// next iteration; a matrix so updated gets two trial steps, and if neither is accepted
    /// (or its model calls the point stationary) `J` is evaluated afresh at the same point.
    /// Worth it where `J` costs many residuals (the direct method's finite differences). 0
    /// (the default) evaluates `J` at every iteration.
    pub broyden_updates: u32,
    /// LM: `τ` in `μ₀ = τ·max diag(JᵀJ)`, finite and `> 0`. Default `1e-3`.
    pub initial_damping: f64,
    /// LM: also stop ([`Termination::Stagnated`]) after an accepted step that lowered the merit
    /// `½‖r‖²` by at most `merit_tolerance · ½‖r‖²` (relative). This is the stopping rule of a
    /// least-squares *minimisation*, whose residual does not vanish at the solution (the direct
    /// method's cost rows). Finite, in `[0, 1)`; `0` disables it. Default 0.
    pub merit_tolerance: f64,
    /// LM: Marquardt's scaled damping, `(JᵀJ + μ (I + diag JᵀJ)) h = −Jᵀr` with `μ₀ = τ`,
    /// for badly scaled least-squares problems (penalty rows next to cost rows). Default
    /// `false` (`μ I`).
    pub scaled_damping: bool,
    /// Wall-clock deadline, checked before every iteration and between the trial points of a
    /// line search (default `None`, no limit). When it has passed the run ends with
    /// [`Termination::TimeLimit`] and the last accepted iterate; a problem can also end the
    /// current evaluation early by returning [`DeadlinePassed`]. A point in time of this
    /// process: never serialized.
    #[serde(skip)]
    #[schemars(skip)]
    pub deadline: Option<Instant>,
    /// Called after every iteration with its record (default `None`): live progress for long
    /// solves. Never serialized.
    #[serde(skip)]
    #[schemars(skip)]
    pub progress: Option<ProgressHook>,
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
            jacobian_reuse: None,
            broyden_updates: 0,
            initial_damping: 1e-3,
            merit_tolerance: 0.0,
            scaled_damping: false,
            deadline: None,
            progress: None,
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
        check_merit_tolerance(self.merit_tolerance)?;
        if let Some(k) = self.jacobian_reuse
            && !(k > 0.0 && k < 1.0)
        {
            return Err(invalid("jacobian_reuse", k, "must be in (0, 1)"));
        }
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
    /// The wall-clock deadline ([`NonlinearOptions::deadline`], or argmin's timeout) passed
    /// first; the outcome holds the last accepted iterate.
    TimeLimit,
    /// Stopped from outside the solver: argmin interrupt, or an unrecognised exit.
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
            TerminationReason::SolverExit(s) if s == EXIT_TIME_LIMIT => Termination::TimeLimit,
            TerminationReason::Timeout => Termination::TimeLimit,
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
            Termination::TimeLimit => "time limit reached",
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
    /// Newton: the Newton matrix of the last iteration (evaluated or kept), for a later solve
    /// near this one ([`solve_from_jacobian`]); `None` for LM or without iterations.
    pub jacobian: Option<DMatrix<f64>>,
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

fn check_merit_tolerance(v: f64) -> Result<f64, NonlinearError> {
    if v.is_finite() && (0.0..1.0).contains(&v) {
        Ok(v)
    } else {
        Err(invalid(
            "merit_tolerance",
            v,
            "must be finite and in [0, 1)",
        ))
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

/// What one iteration starts from: its number (from 1), `(m, n)` from `init`, the iterate and
/// its residual.
type IterationStart = (u64, (usize, usize), DVector<f64>, DVector<f64>);

/// Reads the [`IterationStart`] from the state. `solver` names the solver in the error when
/// `init` has not run.
fn iteration_start(
    state: &NonlinearState,
    dims: Option<(usize, usize)>,
    solver: &str,
) -> Result<IterationStart, NonlinearError> {
    let dims = dims.ok_or_else(|| internal(&format!("{solver}::next_iter called before init")))?;
    let x = state
        .get_param()
        .cloned()
        .ok_or_else(|| internal("state has no parameter"))?;
    let r = state
        .get_residuals()
        .cloned()
        .ok_or_else(|| internal("state has no residual"))?;
    Ok((state.get_iter() + 1, dims, x, r))
}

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

/// Solves `(A + μ (I + diag A)) h = −g` by Cholesky (Marquardt's scaling); `None` if not SPD or non-finite.
fn scaled_solve(a: &DMatrix<f64>, g: &DVector<f64>, mu: f64) -> Option<DVector<f64>> {
    let mut m = a.clone();
    for i in 0..m.nrows() {
        m[(i, i)] += mu * (1.0 + a[(i, i)]);
    }
    let h = m.cholesky()?.solve(&(-g));
    all_finite(&h).then_some(h)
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

/// Whether a problem error is a [`DeadlinePassed`] signal.
fn is_deadline(e: &ArgminError) -> bool {
    match e.downcast_ref::<NonlinearError>() {
        Some(NonlinearError::Problem { source, .. }) => {
            source.downcast_ref::<DeadlinePassed>().is_some()
        }
        Some(_) => false,
        None => e.downcast_ref::<DeadlinePassed>().is_some(),
    }
}

/// Ends the run at `state` (the last accepted iterate) with [`Termination::TimeLimit`].
fn time_limited(state: NonlinearState, r: &DVector<f64>) -> (NonlinearState, Option<KV>) {
    let kv = no_step_kv(r, None);
    let state = state.terminate_with(TerminationReason::SolverExit(EXIT_TIME_LIMIT.to_owned()));
    (state, Some(kv))
}

/// Runs one iteration `step` on a copy of `state`; a [`DeadlinePassed`] from the problem, or a
/// deadline that passed during the iteration without a step, ends the run at `state`.
fn with_deadline<F>(
    deadline: Option<Instant>,
    state: NonlinearState,
    step: F,
) -> Result<(NonlinearState, Option<KV>), ArgminError>
where
    F: FnOnce(NonlinearState) -> Result<(NonlinearState, Option<KV>), ArgminError>,
{
    let keep = deadline.map(|_| state.clone());
    match (step(state), keep) {
        (Err(e), Some(kept)) if is_deadline(&e) => {
            let r = kept.get_residuals().cloned().unwrap_or_default();
            Ok(time_limited(kept, &r))
        }
        (Ok((s, _)), Some(kept))
            if expired(deadline)
                && matches!(
                    s.get_termination_reason(),
                    Some(TerminationReason::SolverExit(m)) if m == EXIT_LINE_SEARCH_FAILED || m == EXIT_STAGNATED
                ) =>
        {
            // The line search was cut short by the deadline: that is not a stagnation.
            let r = kept.get_residuals().cloned().unwrap_or_default();
            Ok(time_limited(kept, &r))
        }
        (other, _) => other,
    }
}

/// Convergence first, then the deadline.
fn status_with_deadline(
    state: &NonlinearState,
    tolerance: f64,
    deadline: Option<Instant>,
) -> TerminationStatus {
    match converged_status(state, tolerance) {
        TerminationStatus::NotTerminated if expired(deadline) => {
            TerminationStatus::Terminated(TerminationReason::SolverExit(EXIT_TIME_LIMIT.to_owned()))
        }
        other => other,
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
    solve_from_jacobian(problem, x0, options, linear_solver, None)
}

/// Like [`solve_with_linear_solver`], with Newton's first matrix given
/// ([`Newton::with_initial_jacobian`]): the [`NonlinearOutcome::jacobian`] of an earlier solve
/// near `x0`, which saves the first evaluation of `J` when it still steers well. LM ignores it.
pub fn solve_from_jacobian<P: ResidualSystem, L: LinearSolve>(
    problem: &P,
    x0: DVector<f64>,
    options: &NonlinearOptions,
    linear_solver: L,
    jacobian: Option<DMatrix<f64>>,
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
                .with_jacobian_reuse(options.jacobian_reuse)?
                .with_deadline(options.deadline)
                .with_linear_solver(linear_solver)
                .with_initial_jacobian(jacobian);
            let (mut outcome, mut solver) = run(problem, x0, solver, options)?;
            outcome.jacobian = solver.take_last_jacobian();
            Ok(outcome)
        }
        NonlinearMethod::LevenbergMarquardt => {
            let solver = LevenbergMarquardt::new()
                .with_tolerance(options.tolerance)?
                .with_initial_damping(options.initial_damping)?
                .with_merit_tolerance(options.merit_tolerance)?
                .with_scaled_damping(options.scaled_damping)
                .with_broyden_updates(options.broyden_updates)
                .with_deadline(options.deadline);
            Ok(run(problem, x0, solver, options)?.0)
        }
    }
}

fn run<'a, P, S>(
    problem: &'a P,
    x0: DVector<f64>,
    solver: S,
    options: &NonlinearOptions,
) -> Result<(NonlinearOutcome, S), NonlinearError>
where
    P: ResidualSystem,
    S: Solver<ByRef<'a, P>, NonlinearState>,
{
    let log = IterationLog::new();
    let max_iterations = options.max_iterations;
    let mut executor = Executor::new(ByRef(problem), solver)
        .configure(|s| s.param(x0).max_iters(max_iterations).counting(true))
        .ctrlc(false)
        .add_observer(log.clone(), ObserverMode::Always);
    if let Some(hook) = &options.progress {
        executor = executor.add_observer(ProgressObserver::new(hook.clone()), ObserverMode::Always);
    }
    let result = executor.run().map_err(from_argmin_error)?;
    let (state, solver) = (result.state, result.solver);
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
    let outcome = NonlinearOutcome {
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
        jacobian: None,
    };
    Ok((outcome, solver))
}
