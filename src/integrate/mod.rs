//! Integration of smooth vector fields `y' = g(t, y)` with their variational equations.
//!
//! This module wraps the [diffsol](https://docs.rs/diffsol) 0.19 solvers (dense nalgebra
//! matrices, `NalgebraMat<f64>`, with `NalgebraLU<f64>` for the implicit methods) behind one
//! function, [`integrate`], which integrates a [`VectorField`] from `t_start` to exactly `t_end`
//! (using diffsol's stop time, so the end point is a real step, not an interpolation).
//!
//! # Sensitivities
//!
//! Given directions `D` (an `n × q` matrix), [`integrate`] also returns `Φ·D`, where
//! `Φ = ∂y(t_end)/∂y(t_start)` is the state transition matrix. It uses diffsol's *forward
//! sensitivities*: the `q` directions become `q` parameters `p` (all of value 0) of the problem,
//! with initial state `y(t_start; p) = y_start + D p` (so `∂y₀/∂p = D`) and a right-hand side
//! independent of `p` (`∂g/∂p = 0`). The sensitivity equations `S' = (∂g/∂y) S`, `S(t_start) = D`
//! are then integrated alongside the state, using only the field's Jacobian-vector product
//! ([`VectorField::jacobian_vector`], called once per direction per stage). The implicit
//! methods additionally build the dense Jacobian from `n` Jacobian-vector products whenever
//! diffsol refreshes it.
//!
//! Each direction is integrated scaled to unit max-norm and scaled back afterwards (exact, as
//! the variational equations are linear), so the result and the steps taken do not depend on
//! the magnitudes of the columns of `D`. By default the sensitivities take part in the
//! step-size error control, with the same `rtol`/`atol` as the state, `atol` being relative to
//! each (unit-scaled) direction ([`IntegratorOptions::sensitivity_error_control`]).
//!
//! # Accuracy
//!
//! diffsol controls the local error per step, so the global error is larger than `rtol`; how
//! much larger depends on the method's order. On a harmonic oscillator over 2.5 time units with
//! `rtol = atol = 1e-10` the end-point errors are about 2e-11 (Tsit45), 9e-10 (BDF), 3e-8
//! (ESDIRK34) and 7e-8 (TR-BDF2, which also needs ~2800 steps); the last two need
//! `rtol ≈ 1e-12` for 1e-9.
//!
//! # Defaults
//!
//! [`IntegratorOptions::default`]: Tsit45 (explicit Tsitouras 5(4)), `rtol = atol = 1e-10`,
//! at most 100 000 steps (diffsol's own default of 5000 is overridden), sensitivities
//! error-controlled, initial step chosen by diffsol (Hairer–Nørsett–Wanner estimate).
//!
//! # Errors and panics
//!
//! Every failure is an [`IntegrationError`]. Non-finite values produced by the field are
//! detected in the wrapper (diffsol would only see them as failed error tests). The library code
//! has no `unwrap` on fallible results; as a last line of defence, a panic raised *inside
//! diffsol* (for instance from a NaN reaching one of its internal comparisons) is caught and
//! reported as [`IntegrationError::Solver`]. A panic raised by the caller's own [`VectorField`]
//! is propagated unchanged.

use std::fmt;
use std::panic::{AssertUnwindSafe, catch_unwind, resume_unwind};

use diffsol::DiffsolError;
use diffsol::error::OdeSolverError;
use nalgebra::{DMatrix, DVector};

/// The one dispatch of [`Method`] to diffsol's solvers for a problem without sensitivities,
/// shared by [`integrate`] and the event-driven simulator of [`crate::hybrid`]: expands `$body`
/// once per method with `$solver` bound to `problem.<method>()` (a `Result<solver, _>`).
macro_rules! with_solver {
    ($method:expr, $problem:expr, |$solver:ident| $body:expr) => {
        match $method {
            $crate::integrate::Method::Tsit45 => {
                let $solver = $problem.tsit45();
                $body
            }
            $crate::integrate::Method::Bdf => {
                let $solver = $problem.bdf::<diffsol::NalgebraLU<f64>>();
                $body
            }
            $crate::integrate::Method::Esdirk34 => {
                let $solver = $problem.esdirk34::<diffsol::NalgebraLU<f64>>();
                $body
            }
            $crate::integrate::Method::TrBdf2 => {
                let $solver = $problem.tr_bdf2::<diffsol::NalgebraLU<f64>>();
                $body
            }
        }
    };
}
pub(crate) use with_solver;

/// Which diffsol integrator.
#[derive(
    Clone,
    Copy,
    Debug,
    PartialEq,
    Eq,
    Hash,
    serde::Serialize,
    serde::Deserialize,
    Default,
    schemars::JsonSchema,
)]
pub enum Method {
    /// Explicit Tsitouras 5(4) Runge–Kutta (diffsol `tsit45`). Best for non-stiff fields.
    #[default]
    Tsit45,
    /// Variable-order BDF (diffsol `bdf`), with a dense LU.
    Bdf,
    /// ESDIRK 3(4) (diffsol `esdirk34`), with a dense LU.
    Esdirk34,
    /// TR-BDF2 (diffsol `tr_bdf2`), with a dense LU.
    TrBdf2,
}

impl Method {
    /// All methods, in declaration order.
    pub const ALL: [Method; 4] = [
        Method::Tsit45,
        Method::Bdf,
        Method::Esdirk34,
        Method::TrBdf2,
    ];

    /// Whether the method is implicit (needs Jacobians and linear solves).
    pub fn is_implicit(self) -> bool {
        !matches!(self, Method::Tsit45)
    }
}

/// Lower-case name of the method, as diffsol names it (`"tsit45"`, `"bdf"`, `"esdirk34"`,
/// `"tr_bdf2"`).
pub fn method_name(m: Method) -> &'static str {
    match m {
        Method::Tsit45 => "tsit45",
        Method::Bdf => "bdf",
        Method::Esdirk34 => "esdirk34",
        Method::TrBdf2 => "tr_bdf2",
    }
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(method_name(*self))
    }
}

/// Smallest relative tolerance [`IntegratorOptions::validate`] accepts: a few units of the
/// `f64` roundoff (2.2e-16). Tighter requests cannot be met; diffsol then fails with step
/// sizes that underflow, reported as a non-finite value at an undefined time.
pub const MIN_RTOL: f64 = 1e-15;

/// Options of [`integrate`]. Check them with [`IntegratorOptions::validate`] (which
/// [`integrate`] also calls). Deserialisation rejects unknown fields and fills missing ones
/// with their defaults.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IntegratorOptions {
    /// The integrator (default [`Method::Tsit45`]).
    pub method: Method,
    /// Relative tolerance, positive and finite (default `1e-10`).
    pub rtol: f64,
    /// Absolute tolerance, positive and finite (default `1e-10`).
    pub atol: f64,
    /// Maximum number of accepted steps, at least 1 (default `100_000`). Exceeding it gives
    /// [`IntegrationError::TooManySteps`].
    pub max_steps: usize,
    /// Whether the sensitivities take part in the error control, with `rtol`/`atol`
    /// (default `true`). If `false` they are carried along the state's steps unchecked.
    pub sensitivity_error_control: bool,
    /// First step size, positive and finite; `None` (default) lets diffsol estimate it.
    pub initial_step: Option<f64>,
}

impl Default for IntegratorOptions {
    fn default() -> Self {
        Self {
            method: Method::Tsit45,
            rtol: 1e-10,
            atol: 1e-10,
            max_steps: 100_000,
            sensitivity_error_control: true,
            initial_step: None,
        }
    }
}

impl IntegratorOptions {
    /// Checks: `rtol` finite and at least [`MIN_RTOL`], `atol` positive and finite, `max_steps >= 1`, `initial_step` (if any)
    /// positive and finite. Errors are [`IntegrationError::InvalidOption`].
    pub fn validate(&self) -> Result<(), IntegrationError> {
        fn positive_finite(name: &'static str, v: f64) -> Result<(), IntegrationError> {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(IntegrationError::InvalidOption {
                    name,
                    value: crate::format::num(v),
                })
            }
        }
        positive_finite("rtol", self.rtol)?;
        if self.rtol < MIN_RTOL {
            return Err(IntegrationError::InvalidOption {
                name: "rtol",
                value: format!(
                    "{} (below {MIN_RTOL:e}: f64 cannot resolve it)",
                    crate::format::num(self.rtol)
                ),
            });
        }
        positive_finite("atol", self.atol)?;
        if self.max_steps == 0 {
            return Err(IntegrationError::InvalidOption {
                name: "max_steps",
                value: "0".to_string(),
            });
        }
        if let Some(h) = self.initial_step {
            positive_finite("initial_step", h)?;
        }
        Ok(())
    }
}

/// A smooth vector field `y' = g(t, y)` with its Jacobian-vector product.
pub trait VectorField {
    /// The state dimension `n` (at least 1).
    fn dimension(&self) -> usize;
    /// `g(t, y)` into `dy` (both of length `n`). Non-finite output is allowed: the integration
    /// then fails with [`IntegrationError::NonFinite`] unless the step that produced it is
    /// rejected and the solver recovers with a smaller step.
    fn rhs(&self, t: f64, y: &[f64], dy: &mut [f64]);
    /// `(∂g/∂y)(t, y) · v` into `jv` (all of length `n`).
    fn jacobian_vector(&self, t: f64, y: &[f64], v: &[f64], jv: &mut [f64]);
}

impl<F: VectorField + ?Sized> VectorField for &F {
    fn dimension(&self) -> usize {
        (**self).dimension()
    }
    fn rhs(&self, t: f64, y: &[f64], dy: &mut [f64]) {
        (**self).rhs(t, y, dy)
    }
    fn jacobian_vector(&self, t: f64, y: &[f64], v: &[f64], jv: &mut [f64]) {
        (**self).jacobian_vector(t, y, v, jv)
    }
}

/// Work done by one or more integrations.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct WorkCounters {
    /// Accepted steps (diffsol's `number_of_steps`).
    pub steps: usize,
    /// Calls of [`VectorField::rhs`] (including diffsol's initial-step estimate and rejected
    /// attempts).
    pub rhs_evaluations: usize,
    /// Calls of [`VectorField::jacobian_vector`] (sensitivity right-hand sides, and for the
    /// implicit methods the products that build the dense Jacobian and Newton iterations).
    pub jacobian_evaluations: usize,
}

impl WorkCounters {
    /// Adds `other` to `self`, field by field (saturating).
    pub fn add(&mut self, other: &WorkCounters) {
        self.steps = self.steps.saturating_add(other.steps);
        self.rhs_evaluations = self.rhs_evaluations.saturating_add(other.rhs_evaluations);
        self.jacobian_evaluations = self
            .jacobian_evaluations
            .saturating_add(other.jacobian_evaluations);
    }
}

/// Result of one integration from `t_start` to `t_end`.
#[derive(Clone, Debug)]
pub struct Flow {
    /// The end time (exactly the `t_end` asked for).
    pub t_end: f64,
    /// `y(t_end)`.
    pub y_end: DVector<f64>,
    /// If directions `D` (`n × q`) were given: `Φ·D` (`n × q`), where
    /// `Φ = ∂y(t_end)/∂y(t_start)`.
    pub sensitivity: Option<DMatrix<f64>>,
    /// If recording was asked: every accepted step `(t, y)`, including the start point and the
    /// end point, in increasing `t`; `steps.len() == counters.steps + 1`. Empty otherwise.
    pub steps: Vec<(f64, DVector<f64>)>,
    /// Work done by this integration.
    pub counters: WorkCounters,
}

/// Errors of [`integrate`] and [`IntegratorOptions::validate`].
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum IntegrationError {
    /// The interval is empty, reversed, or not finite, or too short for diffsol to resolve
    /// (shorter than about `100 ε (|t_end| + h)`, e.g. a length-1 interval at `t ≈ 1e15`).
    #[error(
        "invalid integration interval: t_start = {t_start:e}, t_end = {t_end:e} (need finite t_start < t_end)"
    )]
    InvalidInterval {
        /// Start of the interval.
        t_start: f64,
        /// End of the interval.
        t_end: f64,
    },
    /// The field has dimension 0.
    #[error("the vector field has dimension 0")]
    ZeroDimension,
    /// An input has the wrong size.
    #[error("dimension mismatch in {what}: expected {expected}, found {found}")]
    DimensionMismatch {
        /// The input.
        what: &'static str,
        /// Its expected length.
        expected: usize,
        /// Its length.
        found: usize,
    },
    /// An input (`y_start` or `directions`) holds NaN or an infinity.
    #[error("non-finite value in input {what}")]
    NonFiniteInput {
        /// The input.
        what: &'static str,
    },
    /// The field produced NaN or an infinity (at `time`, the first time it did) and the
    /// integration could not proceed, or the end state is not finite.
    #[error("the vector field produced a non-finite value at t = {time}")]
    NonFinite {
        /// The time of the first non-finite value.
        time: f64,
    },
    /// The step size fell below diffsol's minimum.
    #[error("step size too small at t = {time}")]
    StepSizeTooSmall {
        /// The solver's time.
        time: f64,
    },
    /// The step budget ran out.
    #[error("maximum number of steps ({max_steps}) reached at t = {time}")]
    TooManySteps {
        /// The solver's time.
        time: f64,
        /// The step budget.
        max_steps: usize,
    },
    /// An option is out of range.
    #[error("invalid option {name} = {value}")]
    InvalidOption {
        /// The option.
        name: &'static str,
        /// Its value, formatted.
        value: String,
    },
    /// Any other diffsol failure (repeated error-test or Newton failures, …), with diffsol's
    /// message; `time` is the solver's time when it failed.
    #[error("solver failure at t = {time}: {message}")]
    Solver {
        /// The solver's time.
        time: f64,
        /// diffsol's message.
        message: String,
    },
}

mod driver;

use driver::{Job, Tally, run_plain, run_sens};

/// Integrates `y' = g(t, y)` from `t_start` to exactly `t_end`, starting at `y_start`.
///
/// If `directions` (`n × q`) is given, also returns `Φ·D` in [`Flow::sensitivity`] (see the
/// module docs); `q = 0` is allowed and gives an `n × 0` matrix. If `record_steps`, every
/// accepted step is returned in [`Flow::steps`].
///
/// # Errors
/// [`IntegrationError::InvalidOption`] (options), [`IntegrationError::InvalidInterval`]
/// (`t_end <= t_start`, non-finite times, or an interval too short for the solver),
/// [`IntegrationError::ZeroDimension`], [`IntegrationError::DimensionMismatch`]
/// (`y_start.len()` or `directions.nrows()` differ from the field's dimension),
/// [`IntegrationError::NonFiniteInput`], and during the integration
/// [`IntegrationError::NonFinite`], [`IntegrationError::StepSizeTooSmall`],
/// [`IntegrationError::TooManySteps`], [`IntegrationError::Solver`].
pub fn integrate<F: VectorField>(
    field: &F,
    t_start: f64,
    t_end: f64,
    y_start: &[f64],
    directions: Option<&DMatrix<f64>>,
    record_steps: bool,
    options: &IntegratorOptions,
) -> Result<Flow, IntegrationError> {
    integrate_dyn(
        field,
        t_start,
        t_end,
        y_start,
        directions,
        record_steps,
        options,
    )
}

/// [`integrate`] behind one `dyn` boundary: diffsol's solvers are generic over the problem's
/// closures, and through a `&dyn VectorField` those closures are one type for every field, so
/// each solver is compiled once (in this crate) instead of once per field type and per
/// downstream crate. The virtual call costs nothing next to a field evaluation.
#[inline(never)]
fn integrate_dyn(
    field: &dyn VectorField,
    t_start: f64,
    t_end: f64,
    y_start: &[f64],
    directions: Option<&DMatrix<f64>>,
    record_steps: bool,
    options: &IntegratorOptions,
) -> Result<Flow, IntegrationError> {
    options.validate()?;
    if !(t_start.is_finite() && t_end.is_finite() && t_end > t_start) {
        return Err(IntegrationError::InvalidInterval { t_start, t_end });
    }
    let n = field.dimension();
    if n == 0 {
        return Err(IntegrationError::ZeroDimension);
    }
    if y_start.len() != n {
        return Err(IntegrationError::DimensionMismatch {
            what: "y_start",
            expected: n,
            found: y_start.len(),
        });
    }
    if !y_start.iter().all(|v| v.is_finite()) {
        return Err(IntegrationError::NonFiniteInput { what: "y_start" });
    }
    if let Some(d) = directions {
        if d.nrows() != n {
            return Err(IntegrationError::DimensionMismatch {
                what: "directions (rows)",
                expected: n,
                found: d.nrows(),
            });
        }
        if !d.iter().all(|v| v.is_finite()) {
            return Err(IntegrationError::NonFiniteInput { what: "directions" });
        }
    }
    // diffsol cannot have zero parameters in a sensitivity problem (a zero batch count), so
    // q = 0 runs the plain problem and returns an empty n × 0 sensitivity.
    let sens_dirs = directions.filter(|d| d.ncols() > 0);

    let tally = Tally::new();
    let job = Job {
        t_start,
        t_end,
        record: record_steps,
        max_steps: options.max_steps,
        initial_step: options.initial_step,
        with_sens: sens_dirs.is_some(),
        tally: &tally,
    };

    let outcome = catch_unwind(AssertUnwindSafe(|| match sens_dirs {
        Some(d) => run_sens(field, y_start, d, options, &job),
        None => run_plain(field, y_start, options, &job),
    }));
    let raw = match outcome {
        Ok(r) => r?,
        Err(payload) => {
            if tally.in_field.get() {
                // The caller's own field panicked: not ours to swallow.
                resume_unwind(payload);
            }
            let message = payload
                .downcast_ref::<&str>()
                .map(|s| (*s).to_string())
                .or_else(|| payload.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".to_string());
            let last_t = tally.last_t.get();
            return Err(IntegrationError::Solver {
                time: if last_t.is_nan() { t_start } else { last_t },
                message: format!("diffsol panicked: {message}"),
            });
        }
    };

    let sensitivity = match (directions, raw.sensitivity) {
        (Some(_), Some(s)) => Some(s),
        (Some(d), None) => Some(DMatrix::zeros(d.nrows(), 0)),
        (None, _) => None,
    };
    Ok(Flow {
        t_end,
        y_end: raw.y_end,
        sensitivity,
        steps: raw.steps,
        counters: WorkCounters {
            steps: raw.nsteps,
            rhs_evaluations: tally.rhs.get(),
            jacobian_evaluations: tally.jac.get(),
        },
    })
}
/// The one mapping of diffsol's errors to [`IntegrationError`], shared by [`integrate`] and the
/// event-driven simulator of [`crate::hybrid`]: `first_nonfinite` is the first time the field
/// produced a non-finite value (the likely cause of any failure), `max_steps` the step budget
/// and `interval` the integration interval (reported for a stop time at or before the current
/// time).
pub(crate) fn map_diffsol_error(
    e: DiffsolError,
    time: f64,
    first_nonfinite: Option<f64>,
    max_steps: usize,
    interval: (f64, f64),
) -> IntegrationError {
    match e {
        DiffsolError::OdeSolverError(OdeSolverError::TooManyTimesteps { time, .. }) => {
            IntegrationError::TooManySteps { time, max_steps }
        }
        DiffsolError::OdeSolverError(
            OdeSolverError::StopTimeAtCurrentTime
            | OdeSolverError::StopTimeBeforeCurrentTime { .. },
        ) => IntegrationError::InvalidInterval {
            t_start: interval.0,
            t_end: interval.1,
        },
        // A non-finite value from the field is the likely cause of any other failure.
        _ if first_nonfinite.is_some() => IntegrationError::NonFinite {
            time: first_nonfinite.unwrap_or(time),
        },
        DiffsolError::OdeSolverError(OdeSolverError::StepSizeTooSmall { time }) => {
            IntegrationError::StepSizeTooSmall { time }
        }
        other => IntegrationError::Solver {
            time,
            message: other.to_string(),
        },
    }
}

#[cfg(test)]
mod tests;
