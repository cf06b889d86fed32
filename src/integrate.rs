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

use std::cell::Cell;
use std::fmt;
use std::panic::{AssertUnwindSafe, catch_unwind, resume_unwind};

use diffsol::error::OdeSolverError;
use diffsol::{
    DiffsolError, NalgebraLU, NalgebraMat, NalgebraVec, OdeBuilder, OdeEquations, OdeSolverMethod,
    OdeSolverStopReason, VectorCommon,
};
use nalgebra::{DMatrix, DVector};

type Mat = NalgebraMat<f64>;
type Lu = NalgebraLU<f64>;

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

/// Work and health of the closures given to diffsol.
struct Tally {
    rhs: Cell<usize>,
    jac: Cell<usize>,
    /// Time of the first non-finite value produced by the field.
    first_nonfinite: Cell<Option<f64>>,
    /// True while the caller's field code runs (to tell its panics from diffsol's).
    in_field: Cell<bool>,
    /// Time of the latest field evaluation (reported if diffsol panics).
    last_t: Cell<f64>,
}

impl Tally {
    fn new() -> Self {
        Self {
            rhs: Cell::new(0),
            jac: Cell::new(0),
            first_nonfinite: Cell::new(None),
            in_field: Cell::new(false),
            last_t: Cell::new(f64::NAN),
        }
    }

    #[inline]
    fn note_output(&self, t: f64, out: &[f64]) {
        if self.first_nonfinite.get().is_none() && !out.iter().all(|v| v.is_finite()) {
            self.first_nonfinite.set(Some(t));
        }
    }

    #[inline]
    fn call_rhs<F: VectorField>(&self, field: &F, t: f64, y: &[f64], dy: &mut [f64]) {
        self.rhs.set(self.rhs.get().wrapping_add(1));
        self.last_t.set(t);
        self.in_field.set(true);
        field.rhs(t, y, dy);
        self.in_field.set(false);
        self.note_output(t, dy);
    }

    #[inline]
    fn call_jac<F: VectorField>(&self, field: &F, t: f64, y: &[f64], v: &[f64], jv: &mut [f64]) {
        self.jac.set(self.jac.get().wrapping_add(1));
        self.last_t.set(t);
        self.in_field.set(true);
        field.jacobian_vector(t, y, v, jv);
        self.in_field.set(false);
        self.note_output(t, jv);
    }
}

/// What the stepping loop hands back.
struct Raw {
    y_end: DVector<f64>,
    sensitivity: Option<DMatrix<f64>>,
    steps: Vec<(f64, DVector<f64>)>,
    nsteps: usize,
}

/// Everything [`drive`] needs besides the solver.
struct Job<'t> {
    t_start: f64,
    t_end: f64,
    record: bool,
    max_steps: usize,
    initial_step: Option<f64>,
    with_sens: bool,
    tally: &'t Tally,
}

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

/// Builds a problem without parameters and integrates it.
fn run_plain<F: VectorField>(
    field: &F,
    y_start: &[f64],
    options: &IntegratorOptions,
    job: &Job<'_>,
) -> Result<Raw, IntegrationError> {
    let n = y_start.len();
    let tally = job.tally;
    let mut problem = OdeBuilder::<Mat>::new()
        .t0(job.t_start)
        .rtol(options.rtol)
        .atol([options.atol])
        .rhs_implicit(
            |x: &[f64], _p: &[f64], t: f64, y: &mut [f64]| tally.call_rhs(field, t, x, y),
            |x: &[f64], _p: &[f64], t: f64, v: &[f64], y: &mut [f64]| {
                tally.call_jac(field, t, x, v, y)
            },
        )
        .init(
            |_p: &[f64], _t: f64, y: &mut [f64]| y.copy_from_slice(y_start),
            n,
        )
        .build()
        .map_err(|e| map_error(e, job.t_start, job))?;
    problem.ode_options.max_number_timesteps = job.max_steps;
    let problem = &problem;
    with_solver!(options.method, problem, |solver| drive(solver, job))
}

/// Builds the problem with the directions as parameters and integrates it with forward
/// sensitivities.
fn run_sens<F: VectorField>(
    field: &F,
    y_start: &[f64],
    d: &DMatrix<f64>,
    options: &IntegratorOptions,
    job: &Job<'_>,
) -> Result<Raw, IntegrationError> {
    let n = y_start.len();
    let q = d.ncols();
    let tally = job.tally;
    // Integrate unit-scaled directions (max-abs 1 per column) and scale back afterwards: the
    // variational equations are linear, so this is exact, and it makes the sensitivity error
    // control (and diffsol's step-size selection) independent of the directions' magnitudes.
    let scales: Vec<f64> = d
        .column_iter()
        .map(|c| {
            let m = c.amax();
            if m > 0.0 { m } else { 1.0 }
        })
        .collect();
    let mut unit = d.clone();
    for (mut c, &sc) in unit.column_iter_mut().zip(&scales) {
        c /= sc;
    }
    let d = &unit;
    let builder = OdeBuilder::<Mat>::new()
        .t0(job.t_start)
        .rtol(options.rtol)
        .atol([options.atol])
        .p(std::iter::repeat_n(0.0, q))
        .rhs_sens_implicit(
            |x: &[f64], _p: &[f64], t: f64, y: &mut [f64]| tally.call_rhs(field, t, x, y),
            |x: &[f64], _p: &[f64], t: f64, v: &[f64], y: &mut [f64]| {
                tally.call_jac(field, t, x, v, y)
            },
            // ∂g/∂p = 0: the directions only enter through the initial state.
            |_x: &[f64], _p: &[f64], _t: f64, _v: &[f64], y: &mut [f64]| y.fill(0.0),
        )
        .init_sens(
            // y(t_start; p) = y_start + D p
            |p: &[f64], _t: f64, y: &mut [f64]| {
                y.copy_from_slice(y_start);
                gemv_add(d, p, y);
            },
            // (∂y₀/∂p) v = D v
            |_p: &[f64], _t: f64, v: &[f64], y: &mut [f64]| {
                y.fill(0.0);
                gemv_add(d, v, y);
            },
            n,
        );
    let builder = if options.sensitivity_error_control {
        builder.sens_rtol(options.rtol).sens_atol([options.atol])
    } else {
        builder.turn_off_sensitivities_error_control()
    };
    let mut problem = builder
        .build()
        .map_err(|e| map_error(e, job.t_start, job))?;
    problem.ode_options.max_number_timesteps = job.max_steps;
    let problem = &problem;
    let mut raw = match options.method {
        Method::Tsit45 => drive(problem.tsit45_sens(), job),
        Method::Bdf => drive(problem.bdf_sens::<Lu>(), job),
        Method::Esdirk34 => drive(problem.esdirk34_sens::<Lu>(), job),
        Method::TrBdf2 => drive(problem.tr_bdf2_sens::<Lu>(), job),
    }?;
    if let Some(s) = raw.sensitivity.as_mut() {
        for (mut c, &sc) in s.column_iter_mut().zip(&scales) {
            c *= sc;
        }
        if !s.iter().all(|v| v.is_finite()) {
            // Φ·D itself overflows.
            return Err(IntegrationError::NonFinite { time: job.t_end });
        }
    }
    Ok(raw)
}

/// `y += D v` (lengths are guaranteed by diffsol: `v` has `q`, `y` has `n` entries).
#[inline]
fn gemv_add(d: &DMatrix<f64>, v: &[f64], y: &mut [f64]) {
    for (j, &vj) in v.iter().enumerate().take(d.ncols()) {
        if vj != 0.0 {
            for (yi, &dij) in y.iter_mut().zip(d.column(j).iter()) {
                *yi += dij * vj;
            }
        }
    }
}

fn column_of(v: &NalgebraVec<f64>) -> DVector<f64> {
    // A NalgebraVec with one batch lane is an n × 1 column-major matrix.
    DVector::from_column_slice(v.inner().as_slice())
}

/// Steps a freshly built solver to `job.t_end`.
fn drive<'a, Eqn, S>(
    solver: Result<S, DiffsolError>,
    job: &Job<'_>,
) -> Result<Raw, IntegrationError>
where
    Eqn: OdeEquations<T = f64, V = NalgebraVec<f64>> + 'a,
    S: OdeSolverMethod<'a, Eqn>,
{
    let tally = job.tally;
    let mut solver = solver.map_err(|e| map_error(e, job.t_start, job))?;
    // Building the solver evaluated g(t_start, y_start) into dy (and (∂g/∂y)·D into ds): a
    // field that is already non-finite there cannot be integrated. (A non-finite value at
    // diffsol's trial point for the initial step size is not fatal by itself.)
    {
        let st = solver.state();
        let all_finite = |v: &NalgebraVec<f64>| v.inner().iter().all(|x| x.is_finite());
        if !all_finite(st.dy) || (job.with_sens && !all_finite(st.ds)) {
            return Err(IntegrationError::NonFinite { time: job.t_start });
        }
    }
    if let Some(h) = job.initial_step {
        *solver.state_mut().h = h;
    }
    solver
        .set_stop_time(job.t_end)
        .map_err(|e| map_error(e, solver.state().t, job))?;

    let mut steps = Vec::new();
    if job.record {
        steps.push((job.t_start, column_of(solver.state().y)));
    }
    // diffsol enforces max_steps itself; this bound only guards against a step() that keeps
    // returning Ok without progress.
    let guard = job.max_steps.saturating_add(2);
    let mut calls = 0usize;
    loop {
        calls += 1;
        if calls > guard {
            return Err(IntegrationError::TooManySteps {
                time: solver.state().t,
                max_steps: job.max_steps,
            });
        }
        match solver.step() {
            Ok(OdeSolverStopReason::TstopReached) => {
                if job.record {
                    steps.push((job.t_end, column_of(solver.state().y)));
                }
                break;
            }
            Ok(OdeSolverStopReason::InternalTimestep) => {
                if job.record {
                    let st = solver.state();
                    steps.push((st.t, column_of(st.y)));
                }
            }
            Ok(OdeSolverStopReason::RootFound(t, _)) => {
                // No root function is given, so this cannot happen; report rather than loop.
                return Err(IntegrationError::Solver {
                    time: t,
                    message: "unexpected root found".to_string(),
                });
            }
            Err(e) => return Err(map_error(e, solver.state().t, job)),
        }
    }

    let state = solver.state();
    let y_end = column_of(state.y);
    let sensitivity = if job.with_sens {
        // The sensitivities are one batch lane per parameter: an n × q column-major matrix.
        Some(state.s.inner().clone())
    } else {
        None
    };
    let finite = y_end.iter().all(|v| v.is_finite())
        && sensitivity
            .as_ref()
            .is_none_or(|s| s.iter().all(|v| v.is_finite()));
    if !finite {
        return Err(IntegrationError::NonFinite {
            time: tally.first_nonfinite.get().unwrap_or(job.t_end),
        });
    }
    let nsteps = solver.get_statistics().number_of_steps;
    Ok(Raw {
        y_end,
        sensitivity,
        steps,
        nsteps,
    })
}

/// Maps a diffsol error raised at solver time `time`.
fn map_error(e: DiffsolError, time: f64, job: &Job<'_>) -> IntegrationError {
    map_diffsol_error(
        e,
        time,
        job.tally.first_nonfinite.get(),
        job.max_steps,
        (job.t_start, job.t_end),
    )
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
mod tests {
    use super::*;
    use std::time::{Duration, Instant};

    /// y = (x, v), x'' = -x.
    struct Oscillator;
    impl VectorField for Oscillator {
        fn dimension(&self) -> usize {
            2
        }
        fn rhs(&self, _t: f64, y: &[f64], dy: &mut [f64]) {
            dy[0] = y[1];
            dy[1] = -y[0];
        }
        fn jacobian_vector(&self, _t: f64, _y: &[f64], v: &[f64], jv: &mut [f64]) {
            jv[0] = v[1];
            jv[1] = -v[0];
        }
    }

    /// Forced, damped Duffing oscillator: x'' = -x - x³ - 0.1 x' + 0.3 cos t.
    struct Duffing;
    impl VectorField for Duffing {
        fn dimension(&self) -> usize {
            2
        }
        fn rhs(&self, t: f64, y: &[f64], dy: &mut [f64]) {
            dy[0] = y[1];
            dy[1] = -y[0] - y[0].powi(3) - 0.1 * y[1] + 0.3 * t.cos();
        }
        fn jacobian_vector(&self, _t: f64, y: &[f64], v: &[f64], jv: &mut [f64]) {
            jv[0] = v[1];
            jv[1] = -(1.0 + 3.0 * y[0] * y[0]) * v[0] - 0.1 * v[1];
        }
    }

    /// y' = y², blows up at t = 1 from y(0) = 1.
    struct BlowUp;
    impl VectorField for BlowUp {
        fn dimension(&self) -> usize {
            1
        }
        fn rhs(&self, _t: f64, y: &[f64], dy: &mut [f64]) {
            dy[0] = y[0] * y[0];
        }
        fn jacobian_vector(&self, _t: f64, y: &[f64], v: &[f64], jv: &mut [f64]) {
            jv[0] = 2.0 * y[0] * v[0];
        }
    }

    /// y' = -y, but NaN for t > t_nan.
    struct NanAfter {
        t_nan: f64,
    }
    impl VectorField for NanAfter {
        fn dimension(&self) -> usize {
            1
        }
        fn rhs(&self, t: f64, y: &[f64], dy: &mut [f64]) {
            dy[0] = if t > self.t_nan { f64::NAN } else { -y[0] };
        }
        fn jacobian_vector(&self, t: f64, _y: &[f64], v: &[f64], jv: &mut [f64]) {
            jv[0] = if t > self.t_nan { f64::NAN } else { -v[0] };
        }
    }

    /// y' = -y with a NaN Jacobian.
    struct NanJacobian;
    impl VectorField for NanJacobian {
        fn dimension(&self) -> usize {
            1
        }
        fn rhs(&self, _t: f64, y: &[f64], dy: &mut [f64]) {
            dy[0] = -y[0];
        }
        fn jacobian_vector(&self, _t: f64, _y: &[f64], _v: &[f64], jv: &mut [f64]) {
            jv[0] = f64::NAN;
        }
    }

    /// A chain of `n/2` unit masses between fixed walls, linked by unit springs:
    /// x_i'' = x_{i-1} - 2 x_i + x_{i+1}. State (x_0.., v_0..).
    struct Chain {
        masses: usize,
    }
    impl Chain {
        fn accel(&self, x: &[f64], a: &mut [f64]) {
            let m = self.masses;
            for i in 0..m {
                let left = if i > 0 { x[i - 1] } else { 0.0 };
                let right = if i + 1 < m { x[i + 1] } else { 0.0 };
                a[i] = left - 2.0 * x[i] + right;
            }
        }
    }
    impl VectorField for Chain {
        fn dimension(&self) -> usize {
            2 * self.masses
        }
        fn rhs(&self, _t: f64, y: &[f64], dy: &mut [f64]) {
            let m = self.masses;
            let (x, v) = y.split_at(m);
            let (dx, dv) = dy.split_at_mut(m);
            dx.copy_from_slice(v);
            self.accel(x, dv);
        }
        fn jacobian_vector(&self, t: f64, _y: &[f64], v: &[f64], jv: &mut [f64]) {
            // linear field: J v = g(v)
            self.rhs(t, v, jv);
        }
    }

    fn opts(method: Method) -> IntegratorOptions {
        IntegratorOptions {
            method,
            ..IntegratorOptions::default()
        }
    }

    /// Tolerances that give ~1e-9 global accuracy on the test problems: the low-order
    /// implicit Runge–Kutta methods accumulate far more global error per unit of rtol.
    fn accurate(method: Method) -> IntegratorOptions {
        let tol = match method {
            Method::Tsit45 | Method::Bdf => 1e-10,
            Method::Esdirk34 | Method::TrBdf2 => 1e-12,
        };
        IntegratorOptions {
            method,
            rtol: tol,
            atol: tol,
            ..IntegratorOptions::default()
        }
    }

    #[test]
    fn defaults_and_validation() {
        let o = IntegratorOptions::default();
        assert_eq!(o.method, Method::Tsit45);
        assert_eq!(o.rtol, 1e-10);
        assert_eq!(o.atol, 1e-10);
        assert_eq!(o.max_steps, 100_000);
        assert!(o.sensitivity_error_control);
        assert_eq!(o.initial_step, None);
        assert!(o.validate().is_ok());
        let bad = [
            (
                "rtol",
                IntegratorOptions {
                    rtol: 0.0,
                    ..o.clone()
                },
            ),
            (
                "rtol",
                IntegratorOptions {
                    rtol: f64::NAN,
                    ..o.clone()
                },
            ),
            (
                "atol",
                IntegratorOptions {
                    atol: -1e-3,
                    ..o.clone()
                },
            ),
            (
                "atol",
                IntegratorOptions {
                    atol: f64::INFINITY,
                    ..o.clone()
                },
            ),
            (
                "max_steps",
                IntegratorOptions {
                    max_steps: 0,
                    ..o.clone()
                },
            ),
            (
                "initial_step",
                IntegratorOptions {
                    initial_step: Some(0.0),
                    ..o.clone()
                },
            ),
        ];
        for (name, b) in bad {
            match b.validate() {
                Err(IntegrationError::InvalidOption { name: got, .. }) => assert_eq!(got, name),
                other => panic!("{name}: expected InvalidOption, got {other:?}"),
            }
            // integrate validates too
            assert!(matches!(
                integrate(&Oscillator, 0.0, 1.0, &[1.0, 0.0], None, false, &b),
                Err(IntegrationError::InvalidOption { .. })
            ));
        }
    }

    #[test]
    fn method_names() {
        let names: Vec<String> = Method::ALL.iter().map(|m| m.to_string()).collect();
        assert_eq!(names, ["tsit45", "bdf", "esdirk34", "tr_bdf2"]);
        assert_eq!(method_name(Method::TrBdf2), "tr_bdf2");
        assert_eq!(Method::default(), Method::Tsit45);
        assert!(!Method::Tsit45.is_implicit() && Method::Bdf.is_implicit());
    }

    #[test]
    fn oscillator_state_each_method() {
        let (t0, t1): (f64, f64) = (0.5, 3.0);
        let (a, b) = (0.7, -0.4);
        let tau = t1 - t0;
        let exact = [
            a * tau.cos() + b * tau.sin(),
            -a * tau.sin() + b * tau.cos(),
        ];
        for m in Method::ALL {
            let f = integrate(&Oscillator, t0, t1, &[a, b], None, false, &accurate(m))
                .unwrap_or_else(|e| panic!("{m}: {e}"));
            assert_eq!(f.t_end, t1);
            assert!(f.sensitivity.is_none());
            assert!(f.steps.is_empty());
            assert!(f.counters.steps > 0 && f.counters.rhs_evaluations > f.counters.steps);
            for (i, (&got, &want)) in f.y_end.iter().zip(&exact).enumerate() {
                assert!(
                    approx::abs_diff_eq!(got, want, epsilon = 1e-8),
                    "{m}: y[{i}] = {got} vs {want} (err {:e})",
                    (got - want).abs()
                );
            }
        }
    }

    #[test]
    fn oscillator_sensitivity_is_rotation_each_method() {
        let (t0, t1): (f64, f64) = (0.0, 2.5);
        let (c, s) = (t1.cos(), t1.sin());
        let phi = DMatrix::from_row_slice(2, 2, &[c, s, -s, c]);
        let id = DMatrix::<f64>::identity(2, 2);
        for m in Method::ALL {
            let f = integrate(
                &Oscillator,
                t0,
                t1,
                &[1.0, 0.0],
                Some(&id),
                false,
                &accurate(m),
            )
            .unwrap_or_else(|e| panic!("{m}: {e}"));
            let sens = f.sensitivity.expect("sensitivity asked");
            assert_eq!(sens.shape(), (2, 2));
            let err = (&sens - &phi).abs().max();
            assert!(err < 1e-7, "{m}: |Φ - R| = {err:e}\n{sens}");
            assert!(f.counters.jacobian_evaluations > 0);
            // the state is unaffected by asking for sensitivities
            assert!(
                (f.y_end[0] - c).abs() < 1e-8 && (f.y_end[1] + s).abs() < 1e-8,
                "{m}"
            );
        }
    }

    #[test]
    fn sensitivity_of_non_square_directions() {
        let t1: f64 = 1.7;
        let (c, s) = (t1.cos(), t1.sin());
        let phi = DMatrix::from_row_slice(2, 2, &[c, s, -s, c]);
        let d = DMatrix::from_row_slice(2, 3, &[1.0, -2.0, 0.5, 3.0, 0.25, 0.0]);
        for m in Method::ALL {
            let f = integrate(
                &Oscillator,
                0.0,
                t1,
                &[1.0, 1.0],
                Some(&d),
                false,
                &accurate(m),
            )
            .unwrap_or_else(|e| panic!("{m}: {e}"));
            let sens = f.sensitivity.expect("sensitivity");
            let err = (&sens - &phi * &d).abs().max();
            assert!(err < 1e-7, "{m}: err {err:e}");
        }
        // q = 0: an empty n × 0 matrix
        let empty = DMatrix::<f64>::zeros(2, 0);
        let f = integrate(
            &Oscillator,
            0.0,
            1.0,
            &[1.0, 0.0],
            Some(&empty),
            false,
            &opts(Method::Tsit45),
        )
        .expect("q = 0");
        assert_eq!(f.sensitivity.map(|s| s.shape()), Some((2, 0)));
        assert_eq!(f.counters.jacobian_evaluations, 0);
    }

    #[test]
    fn nonlinear_sensitivity_matches_finite_differences() {
        let (t0, t1) = (0.2, 4.0);
        let y0 = [0.8, -0.3];
        let d = DMatrix::from_row_slice(2, 2, &[1.0, 0.3, -0.5, 2.0]);
        for m in Method::ALL {
            let o = IntegratorOptions {
                method: m,
                rtol: 1e-12,
                atol: 1e-12,
                ..IntegratorOptions::default()
            };
            let f = integrate(&Duffing, t0, t1, &y0, Some(&d), false, &o)
                .unwrap_or_else(|e| panic!("{m}: {e}"));
            let sens = f.sensitivity.expect("sensitivity");
            let h = 1e-5;
            for j in 0..2 {
                let plus: Vec<f64> = (0..2).map(|i| y0[i] + h * d[(i, j)]).collect();
                let minus: Vec<f64> = (0..2).map(|i| y0[i] - h * d[(i, j)]).collect();
                let fp = integrate(&Duffing, t0, t1, &plus, None, false, &o).expect("plus");
                let fm = integrate(&Duffing, t0, t1, &minus, None, false, &o).expect("minus");
                let fd = (fp.y_end - fm.y_end) / (2.0 * h);
                for i in 0..2 {
                    let err = (sens[(i, j)] - fd[i]).abs();
                    assert!(
                        err < 1e-6 * (1.0 + fd[i].abs()),
                        "{m}: S[{i},{j}] = {} vs FD {} (err {err:e})",
                        sens[(i, j)],
                        fd[i]
                    );
                }
            }
        }
    }

    #[test]
    fn unchecked_sensitivities_are_still_close() {
        let id = DMatrix::<f64>::identity(2, 2);
        let t1: f64 = 2.0;
        let phi = DMatrix::from_row_slice(2, 2, &[t1.cos(), t1.sin(), -t1.sin(), t1.cos()]);
        for m in Method::ALL {
            let o = IntegratorOptions {
                sensitivity_error_control: false,
                ..opts(m)
            };
            let f = integrate(&Oscillator, 0.0, t1, &[1.0, 0.0], Some(&id), false, &o)
                .unwrap_or_else(|e| panic!("{m}: {e}"));
            let err = (f.sensitivity.expect("sens") - &phi).abs().max();
            assert!(err < 1e-6, "{m}: err {err:e}");
        }
    }

    #[test]
    fn recorded_steps() {
        let (t0, t1) = (1.0, 7.0);
        let y0 = [0.3, 0.9];
        for m in Method::ALL {
            let o = opts(m);
            let f = integrate(&Duffing, t0, t1, &y0, None, true, &o)
                .unwrap_or_else(|e| panic!("{m}: {e}"));
            assert_eq!(f.steps.len(), f.counters.steps + 1, "{m}");
            assert_eq!(f.steps[0].0, t0);
            assert_eq!(f.steps[0].1.as_slice(), &y0);
            let last = f.steps.last().expect("non-empty");
            assert_eq!(last.0, t1);
            assert_eq!(last.1, f.y_end);
            assert!(
                f.steps.windows(2).all(|w| w[0].0 < w[1].0),
                "{m}: not increasing"
            );
            // recording does not change the result
            let g = integrate(&Duffing, t0, t1, &y0, None, false, &o).expect("plain");
            assert_eq!(g.y_end, f.y_end);
            assert_eq!(g.counters, f.counters);
            // and with sensitivities too
            let id = DMatrix::<f64>::identity(2, 2);
            let h = integrate(&Duffing, t0, t1, &y0, Some(&id), true, &o).expect("sens");
            assert_eq!(h.steps.len(), h.counters.steps + 1);
            assert_eq!(h.steps.last().map(|s| s.0), Some(t1));
        }
    }

    #[test]
    fn initial_step_is_accepted() {
        for m in Method::ALL {
            let o = IntegratorOptions {
                initial_step: Some(1e-4),
                ..accurate(m)
            };
            let f = integrate(&Oscillator, 0.0, 1.0, &[1.0, 0.0], None, true, &o)
                .unwrap_or_else(|e| panic!("{m}: {e}"));
            assert!(
                (f.y_end[0] - 1f64.cos()).abs() < 1e-8,
                "{m}: {}",
                f.y_end[0]
            );
            assert!(
                f.steps[1].0 <= 1e-4 * (1.0 + 1e-12),
                "{m}: first step to {}",
                f.steps[1].0
            );
        }
    }

    #[test]
    fn blow_up_fails_in_bounded_time() {
        for m in Method::ALL {
            let start = Instant::now();
            let r = integrate(&BlowUp, 0.0, 2.0, &[1.0], None, false, &opts(m));
            let took = start.elapsed();
            println!("{m}: {r:?} in {took:?}");
            match r {
                Err(
                    IntegrationError::TooManySteps { .. }
                    | IntegrationError::StepSizeTooSmall { .. }
                    | IntegrationError::NonFinite { .. },
                ) => {}
                other => panic!("{m}: expected a failure, got {other:?}"),
            }
            assert!(took < Duration::from_secs(20), "{m}: took {took:?}");
            // with sensitivities as well
            let id = DMatrix::<f64>::identity(1, 1);
            let r = integrate(&BlowUp, 0.0, 2.0, &[1.0], Some(&id), false, &opts(m));
            assert!(
                matches!(
                    r,
                    Err(IntegrationError::TooManySteps { .. }
                        | IntegrationError::StepSizeTooSmall { .. }
                        | IntegrationError::NonFinite { .. })
                ),
                "{m}: {r:?}"
            );
        }
    }

    #[test]
    fn nan_field_gives_non_finite() {
        let id = DMatrix::<f64>::identity(1, 1);
        for m in Method::ALL {
            let f = NanAfter { t_nan: 0.5 };
            for dirs in [None, Some(&id)] {
                match integrate(&f, 0.0, 1.0, &[1.0], dirs, false, &opts(m)) {
                    Err(IntegrationError::NonFinite { time }) => {
                        assert!(time > 0.5 && time <= 1.0, "{m}: time {time}")
                    }
                    other => panic!("{m}: expected NonFinite, got {other:?}"),
                }
            }
            // NaN from the start
            let f = NanAfter { t_nan: -1.0 };
            for dirs in [None, Some(&id)] {
                match integrate(&f, 0.0, 1.0, &[1.0], dirs, false, &opts(m)) {
                    Err(IntegrationError::NonFinite { time }) => assert_eq!(time, 0.0),
                    other => panic!("{m}: expected NonFinite at 0, got {other:?}"),
                }
            }
            // only the Jacobian is non-finite at the start: caught when sensitivities are asked
            match integrate(&NanJacobian, 0.0, 1.0, &[1.0], Some(&id), false, &opts(m)) {
                Err(IntegrationError::NonFinite { time }) => assert_eq!(time, 0.0),
                other => panic!("{m}: expected NonFinite at 0, got {other:?}"),
            }
            // before the NaN region everything is fine
            let f = NanAfter { t_nan: 0.5 };
            let ok = integrate(&f, 0.0, 0.4, &[1.0], None, false, &accurate(m)).expect("fine");
            assert!(
                (ok.y_end[0] - (-0.4f64).exp()).abs() < 1e-8,
                "{m}: {}",
                ok.y_end[0]
            );
        }
    }

    #[test]
    fn bad_inputs_give_specific_errors() {
        let o = IntegratorOptions::default();
        let y = [1.0, 0.0];
        for (a, b) in [
            (1.0, 1.0),
            (1.0, 0.5),
            (f64::NAN, 1.0),
            (0.0, f64::INFINITY),
            (0.0, f64::NAN),
        ] {
            assert!(
                matches!(
                    integrate(&Oscillator, a, b, &y, None, false, &o),
                    Err(IntegrationError::InvalidInterval { .. })
                ),
                "({a}, {b})"
            );
        }
        // an interval below the solver's time resolution
        assert!(matches!(
            integrate(&Oscillator, 1.0, 1.0 + 1e-16 * 2.0, &y, None, false, &o),
            Err(IntegrationError::InvalidInterval { .. })
        ));
        assert_eq!(
            integrate(&Oscillator, 0.0, 1.0, &[1.0], None, false, &o).err(),
            Some(IntegrationError::DimensionMismatch {
                what: "y_start",
                expected: 2,
                found: 1
            })
        );
        let d3 = DMatrix::<f64>::identity(3, 3);
        assert!(matches!(
            integrate(&Oscillator, 0.0, 1.0, &y, Some(&d3), false, &o),
            Err(IntegrationError::DimensionMismatch {
                expected: 2,
                found: 3,
                ..
            })
        ));
        assert_eq!(
            integrate(&Oscillator, 0.0, 1.0, &[f64::NAN, 0.0], None, false, &o).err(),
            Some(IntegrationError::NonFiniteInput { what: "y_start" })
        );
        let mut dn = DMatrix::<f64>::identity(2, 2);
        dn[(1, 0)] = f64::INFINITY;
        assert_eq!(
            integrate(&Oscillator, 0.0, 1.0, &y, Some(&dn), false, &o).err(),
            Some(IntegrationError::NonFiniteInput { what: "directions" })
        );
        assert_eq!(
            integrate(&Chain { masses: 0 }, 0.0, 1.0, &[], None, false, &o).err(),
            Some(IntegrationError::ZeroDimension)
        );
    }

    #[test]
    fn small_max_steps_gives_too_many_steps() {
        let id = DMatrix::<f64>::identity(2, 2);
        for m in Method::ALL {
            let o = IntegratorOptions {
                max_steps: 5,
                ..opts(m)
            };
            for dirs in [None, Some(&id)] {
                match integrate(&Oscillator, 0.0, 10.0, &[1.0, 0.0], dirs, false, &o) {
                    Err(IntegrationError::TooManySteps { time, max_steps }) => {
                        assert_eq!(max_steps, 5);
                        assert!(time > 0.0 && time < 10.0, "{m}: time {time}");
                    }
                    other => panic!("{m}: expected TooManySteps, got {other:?}"),
                }
            }
            // diffsol's default cap (5000) is lifted: a long run needing more steps succeeds
            let o = IntegratorOptions {
                rtol: 1e-12,
                atol: 1e-12,
                ..opts(m)
            };
            if m == Method::Tsit45 {
                let f = integrate(&Oscillator, 0.0, 300.0, &[1.0, 0.0], None, false, &o)
                    .expect("long run");
                assert!(f.counters.steps > 5000, "only {} steps", f.counters.steps);
            }
        }
    }

    #[test]
    fn counters_add() {
        let mut a = WorkCounters {
            steps: 1,
            rhs_evaluations: 2,
            jacobian_evaluations: 3,
        };
        a.add(&WorkCounters {
            steps: 10,
            rhs_evaluations: 20,
            jacobian_evaluations: usize::MAX,
        });
        assert_eq!(
            a,
            WorkCounters {
                steps: 11,
                rhs_evaluations: 22,
                jacobian_evaluations: usize::MAX
            }
        );
    }

    struct Panicky;
    impl VectorField for Panicky {
        fn dimension(&self) -> usize {
            1
        }
        fn rhs(&self, _t: f64, _y: &[f64], _dy: &mut [f64]) {
            panic!("field bug");
        }
        fn jacobian_vector(&self, _t: f64, _y: &[f64], _v: &[f64], _jv: &mut [f64]) {}
    }

    #[test]
    #[should_panic(expected = "field bug")]
    fn panics_of_the_field_propagate() {
        let _ = integrate(
            &Panicky,
            0.0,
            1.0,
            &[1.0],
            None,
            false,
            &IntegratorOptions::default(),
        );
    }

    #[test]
    fn chain_of_oscillators_sensitivity_is_linear_flow() {
        // For a linear field, Φ·D equals the flow of D's columns.
        let chain = Chain { masses: 5 };
        let n = chain.dimension();
        let y0: Vec<f64> = (0..n).map(|i| ((i as f64) * 0.37).sin()).collect();
        let id = DMatrix::<f64>::identity(n, n);
        let f = integrate(
            &chain,
            0.0,
            3.0,
            &y0,
            Some(&id),
            false,
            &IntegratorOptions::default(),
        )
        .expect("chain");
        let phi = f.sensitivity.expect("sens");
        let y_lin = &phi * DVector::from_column_slice(&y0);
        assert!((y_lin - &f.y_end).abs().max() < 1e-8);
        for j in [0, 3, n - 1] {
            let col = integrate(
                &chain,
                0.0,
                3.0,
                id.column(j).as_slice(),
                None,
                false,
                &IntegratorOptions::default(),
            )
            .expect("column");
            assert!((phi.column(j) - col.y_end).abs().max() < 1e-8);
        }
    }

    /// y' = -k y (stiff for large k).
    struct Decay {
        k: f64,
    }
    impl VectorField for Decay {
        fn dimension(&self) -> usize {
            1
        }
        fn rhs(&self, _t: f64, y: &[f64], dy: &mut [f64]) {
            dy[0] = -self.k * y[0];
        }
        fn jacobian_vector(&self, _t: f64, _y: &[f64], v: &[f64], jv: &mut [f64]) {
            jv[0] = -self.k * v[0];
        }
    }

    #[test]
    fn extreme_inputs_return_without_panicking() {
        let id2 = DMatrix::<f64>::identity(2, 2);
        let huge_d = DMatrix::<f64>::identity(2, 2) * 1e200;
        let id1 = DMatrix::<f64>::identity(1, 1);
        for m in Method::ALL {
            let o = IntegratorOptions {
                max_steps: 20_000,
                ..opts(m)
            };
            let cases: Vec<(&str, Result<Flow, IntegrationError>)> = vec![
                (
                    "huge y",
                    integrate(
                        &Oscillator,
                        0.0,
                        1.0,
                        &[1e300, 1e300],
                        Some(&id2),
                        false,
                        &o,
                    ),
                ),
                (
                    "tiny y",
                    integrate(&Oscillator, 0.0, 1.0, &[1e-300, 0.0], Some(&id2), false, &o),
                ),
                (
                    "huge directions",
                    integrate(&Oscillator, 0.0, 1.0, &[1.0, 0.0], Some(&huge_d), false, &o),
                ),
                (
                    "late start",
                    integrate(
                        &Oscillator,
                        1e15,
                        1e15 + 1.0,
                        &[1.0, 0.0],
                        Some(&id2),
                        false,
                        &o,
                    ),
                ),
                (
                    "short interval",
                    integrate(
                        &Oscillator,
                        1.0,
                        1.0 + 1e-13,
                        &[1.0, 0.0],
                        Some(&id2),
                        false,
                        &o,
                    ),
                ),
                (
                    "long interval",
                    integrate(&Oscillator, -1e10, 1e10, &[1.0, 0.0], None, false, &o),
                ),
                (
                    "stiff",
                    integrate(&Decay { k: 1e8 }, 0.0, 1.0, &[1.0], Some(&id1), false, &o),
                ),
                (
                    "growth",
                    integrate(
                        &Decay { k: -50.0 },
                        0.0,
                        20.0,
                        &[1.0],
                        Some(&id1),
                        false,
                        &o,
                    ),
                ),
                (
                    "loose tol",
                    integrate(
                        &Duffing,
                        0.0,
                        5.0,
                        &[1.0, 0.0],
                        Some(&id2),
                        false,
                        &IntegratorOptions {
                            rtol: 0.5,
                            atol: 0.5,
                            ..o.clone()
                        },
                    ),
                ),
                (
                    "big initial step",
                    integrate(
                        &Duffing,
                        0.0,
                        5.0,
                        &[1.0, 0.0],
                        Some(&id2),
                        false,
                        &IntegratorOptions {
                            initial_step: Some(1e6),
                            ..o.clone()
                        },
                    ),
                ),
            ];
            for (name, r) in cases {
                match &r {
                    Ok(f) => {
                        assert!(f.y_end.iter().all(|v| v.is_finite()), "{m} {name}");
                        println!(
                            "{m:>8} {name:<16}: ok, {} steps, y_end[0] = {:e}",
                            f.counters.steps, f.y_end[0]
                        );
                    }
                    Err(e) => println!("{m:>8} {name:<16}: {e:?}"),
                }
            }
        }
    }

    #[test]
    fn sensitivity_is_invariant_to_direction_scale() {
        let d = DMatrix::from_row_slice(2, 2, &[1.0, 0.5, -0.25, 1.0]);
        for m in Method::ALL {
            let base = integrate(&Duffing, 0.0, 2.0, &[1.0, 0.0], Some(&d), false, &opts(m))
                .unwrap_or_else(|e| panic!("{m}: {e}"));
            let s0 = base.sensitivity.expect("sens");
            for sc in [1e-120, 1e-8, 1e8, 1e150] {
                // columns scaled differently
                let mut ds = d.clone();
                ds.column_mut(0).scale_mut(sc);
                ds.column_mut(1).scale_mut(1.0 / sc);
                let f = integrate(&Duffing, 0.0, 2.0, &[1.0, 0.0], Some(&ds), false, &opts(m))
                    .unwrap_or_else(|e| panic!("{m} {sc:e}: {e}"));
                assert_eq!(f.counters.steps, base.counters.steps, "{m} {sc:e}");
                let s = f.sensitivity.expect("sens");
                for i in 0..2 {
                    assert!(approx::relative_eq!(
                        s[(i, 0)] / sc,
                        s0[(i, 0)],
                        max_relative = 1e-12
                    ));
                    assert!(approx::relative_eq!(
                        s[(i, 1)] * sc,
                        s0[(i, 1)],
                        max_relative = 1e-12
                    ));
                }
            }
            // a zero direction gives a zero column
            let mut dz = d.clone();
            dz.column_mut(1).fill(0.0);
            let f = integrate(&Duffing, 0.0, 2.0, &[1.0, 0.0], Some(&dz), false, &opts(m))
                .expect("zero column");
            assert!(
                f.sensitivity
                    .expect("sens")
                    .column(1)
                    .iter()
                    .all(|&v| v == 0.0)
            );
        }
    }
}
