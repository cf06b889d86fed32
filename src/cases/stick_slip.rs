//! The real plant of test case II: the flexible link with exact Coulomb friction and stiction,
//! simulated with events.
//!
//! This is the evaluation plant for residual vibration. It is not differentiable and is never
//! planned on; plans come from the smoothed [`crate::cases::flexible_link`] plant.
//!
//! # Model
//!
//! State `x = [θm, θm', Γ, Γ']`, parameters in the order of
//! [`crate::cases::flexible_link::PARAMETER_NAMES`], and the *net drive* `d = u - Γ/(k n)`
//! [V], the voltage left for the motor once the link's reaction is balanced. The plant is in one
//! of three [`Mode`]s:
//!
//! | mode | dynamics | leaves it when |
//! |---|---|---|
//! | [`Mode::SlidingForward`] (`s = +1`) | `θm'' = -(v/Jm) θm' - Γ/(Jm n²) + (k/(Jm n))(u - μr s)`, `Γ'' = c θm'' - (c/(m L²)) Γ` | `θm' = 0` |
//! | [`Mode::SlidingBackward`] (`s = -1`) | the same | `θm' = 0` |
//! | [`Mode::Stuck`] | `θm' ≡ 0`, `θm'' = 0`, `Γ'' = -(c/(m L²)) Γ` | `d = μr` or `d = -μr` |
//!
//! At `θm' = 0` while sliding, the motor sticks if `|d| ≤ μr` (the drive torque is inside the
//! stiction band) and otherwise slides in the direction of `d` (a reversal when `d` has the
//! opposite sign). A stuck motor breaks away when `d` crosses `±μr`, in the direction of `d`. At
//! the start, and at every breakpoint of the control, the mode is classified from the state:
//! sliding in the direction of `θm'` when `θm' ≠ 0`, and by the same stiction rule otherwise.
//!
//! Alongside the state the simulator integrates three work integrals (as quadrature states, with
//! error control): the input work `∫ k n u θm' dt`, the Coulomb work `∫ k n μr s θm' dt` (the
//! Coulomb torque `k μr s` on the motor shaft times the shaft speed `n θm'`) and the viscous work
//! `∫ v (n θm')² dt`. With `E` the energy of [`FlexibleLink::energy`], the model satisfies
//! `E(t) - E(t₀) = W_input - W_coulomb - W_viscous`; the tests check this balance.
//!
//! # Implementation on diffsol
//!
//! One diffsol problem is built for the whole run, with the mode kept in a `Cell` that the
//! right-hand side, the root function and the reset read. Its root function (two components) is
//! `[θm', 1]` while sliding and `[d - μr, d + μr]` while stuck. The stepping loop calls `step()`:
//!
//! * on `RootFound(t, index)` it moves the solver back to the root with `state_mut_back(t)` (diffsol
//!   reports the root but leaves the state at the end of the step), decides the new mode, sets it,
//!   and calls `apply_reset()`, whose reset operator sets `θm' = 0` exactly and which recomputes
//!   `y'` with the new mode. The state mutation makes diffsol re-initialise its root finder (with
//!   the new mode's root function) and its stop time on the next step;
//! * diffsol detects a root only from a sign change between two nonzero values (or an exact zero
//!   at a step's end). A root function that *starts* at zero, as `d ∓ μr` does when a motor is
//!   stuck exactly on the edge of the band, is therefore checked after every step as well: if
//!   the mode is no longer consistent (`|d| > μr` while stuck, `s θm' < 0` while sliding) the
//!   crossing is located by bisection on the solver's interpolant and handled like a root;
//! * breakpoints of the control (e.g. `tf` of a plan followed by `u = 0`) are stop times. The
//!   control is evaluated inside the current piece only (clamped to one ulp inside its ends), so
//!   each piece sees its own one-sided limit of `u` at a jump, whatever convention the caller's
//!   closure has at the jump itself.
//!
//! A stop time set with `set_stop_time` that coincides (to diffsol's round-off) with the current
//! time is an error in diffsol (`StopTimeAtCurrentTime`); after an event close to a stop, the
//! loop treats that error as "stop reached".
//!
//! # Chattering
//!
//! Stick–slip can chatter (many events in a short time). More than
//! [`StickSlipOptions::max_events_per_window`] events in any window of length
//! [`StickSlipOptions::event_window`] is the typed error [`StickSlipError::Chattering`].
//!
//! # Output
//!
//! A [`StickSlipSimulation`] holds the state [`Trajectory`] (cubic Hermite dense output, the
//! derivatives being the mode's right-hand side; event and breakpoint times appear twice, with
//! the states and derivatives before and after), the work integrals as a second trajectory, and
//! the mode history as a list of [`ModeSwitch`]es.
//!
//! ```
//! use desens::cases::flexible_link::{FlexibleLink, peak_residual_vibration};
//! use desens::cases::stick_slip::{self, Mode, StickSlipOptions};
//!
//! // A voltage pulse on the nominal link, then u = 0.
//! let p = FlexibleLink::default().parameters_with(&[("c", 4.0)])?;
//! let options = StickSlipOptions { breakpoints: vec![0.5], ..Default::default() };
//! let sim = stick_slip::simulate(&p, &[0.0; 4], 0.0, 6.0, |t| if t < 0.5 { 2.0 } else { 0.0 }, &options)?;
//! assert_eq!(sim.initial_mode, Mode::SlidingForward);
//! assert_eq!(sim.final_mode, Mode::Stuck); // the motor ends held by stiction
//! let residual = peak_residual_vibration(&sim.trajectory, 1.0, 4.0);
//! assert!(residual > 0.0); // while the link keeps swinging on it
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::cell::{Cell, RefCell};
use std::collections::VecDeque;
use std::panic::{AssertUnwindSafe, catch_unwind, resume_unwind};

use diffsol::error::OdeSolverError;
use diffsol::{
    DiffsolError, NalgebraLU, NalgebraMat, NalgebraVec, OdeBuilder, OdeEquations, OdeSolverMethod,
    OdeSolverStopReason, VectorCommon,
};
use nalgebra::DVector;
use num_dual::Dual;

use crate::cases::flexible_link::{FlexibleLink, PARAMETER_NAMES, Parameters};
use crate::integrate::{IntegrationError, IntegratorOptions, Method, WorkCounters};
use crate::plant::Scalar;
use crate::pmp::PmpError;
use crate::problem::Problem;
use crate::simulate::Trajectory;
use crate::solution::Solution;

type Mat = NalgebraMat<f64>;
type Lu = NalgebraLU<f64>;

/// Number of integrated states: the plant's 4 and the 3 work integrals.
const DIMENSION: usize = 7;

/// The friction regime of the motor.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum Mode {
    /// `θm' = 0`, held by stiction.
    Stuck,
    /// `θm' > 0`, Coulomb friction `-k μr` on the motor shaft.
    SlidingForward,
    /// `θm' < 0`, Coulomb friction `+k μr` on the motor shaft.
    SlidingBackward,
}

impl Mode {
    /// The friction sign `s` (0 when stuck).
    pub fn sign(self) -> f64 {
        match self {
            Mode::Stuck => 0.0,
            Mode::SlidingForward => 1.0,
            Mode::SlidingBackward => -1.0,
        }
    }

    /// The mode of a motor at rest with net drive `d`: stuck inside the band `|d| ≤ μr`, sliding
    /// in the direction of `d` outside it.
    pub fn at_rest(drive: f64, mu_r: f64) -> Mode {
        if drive.abs() <= mu_r {
            Mode::Stuck
        } else if drive > 0.0 {
            Mode::SlidingForward
        } else {
            Mode::SlidingBackward
        }
    }
}

/// One change of mode.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ModeSwitch {
    /// When.
    pub time: f64,
    /// The mode before.
    pub from: Mode,
    /// The mode after.
    pub to: Mode,
}

/// Options of [`simulate`].
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct StickSlipOptions {
    /// Integrator and tolerances (default: tsit45, `rtol = atol = 1e-10`, at most 100 000
    /// steps in total; `sensitivity_error_control` is not used).
    pub integrator: IntegratorOptions,
    /// Times where the control may jump; the integration stops there and each piece evaluates
    /// the control only inside itself. Times outside `(t_start, t_end)` are ignored (default
    /// none).
    pub breakpoints: Vec<f64>,
    /// Length of the chattering window, positive and finite (default `1e-3`).
    pub event_window: f64,
    /// Most events allowed in any window of length [`Self::event_window`], at least 1
    /// (default 50).
    pub max_events_per_window: usize,
}

impl Default for StickSlipOptions {
    fn default() -> Self {
        Self {
            integrator: IntegratorOptions::default(),
            breakpoints: Vec::new(),
            event_window: 1e-3,
            max_events_per_window: 50,
        }
    }
}

impl StickSlipOptions {
    /// Checks the options; errors are [`StickSlipError::InvalidOption`] and
    /// [`StickSlipError::Integration`] (for the integrator's options).
    pub fn validate(&self) -> Result<(), StickSlipError> {
        self.integrator.validate()?;
        if !(self.event_window.is_finite() && self.event_window > 0.0) {
            return Err(StickSlipError::InvalidOption {
                name: "event_window",
                value: self.event_window.to_string(),
            });
        }
        if self.max_events_per_window == 0 {
            return Err(StickSlipError::InvalidOption {
                name: "max_events_per_window",
                value: "0".to_string(),
            });
        }
        if let Some(t) = self.breakpoints.iter().find(|t| !t.is_finite()) {
            return Err(StickSlipError::InvalidOption {
                name: "breakpoints",
                value: t.to_string(),
            });
        }
        Ok(())
    }
}

/// Failures of [`simulate`] and [`feed_forward`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum StickSlipError {
    /// A parameter is not finite or out of its range (`c, m, L, Jm, k, n > 0`, `μr, v ≥ 0`).
    #[error("invalid parameter {name} = {value}")]
    InvalidParameter {
        /// Its name.
        name: &'static str,
        /// Its value.
        value: f64,
    },
    /// An input has the wrong length.
    #[error("{what}: expected {expected} values, found {found}")]
    DimensionMismatch {
        /// Which input.
        what: &'static str,
        /// Required length.
        expected: usize,
        /// Given length.
        found: usize,
    },
    /// The initial state holds NaN or an infinity.
    #[error("the initial state is not finite")]
    NonFiniteInitialState,
    /// The interval is empty, reversed, not finite, or too short for the solver to resolve.
    #[error("invalid interval: t_start = {t_start}, t_end = {t_end} (need finite t_start < t_end)")]
    InvalidInterval {
        /// Start.
        t_start: f64,
        /// End.
        t_end: f64,
    },
    /// An option is out of range.
    #[error("invalid option {name} = {value}")]
    InvalidOption {
        /// Option name.
        name: &'static str,
        /// Its value.
        value: String,
    },
    /// The control function returned NaN or an infinity.
    #[error("the control is not finite at t = {time}")]
    NonFiniteControl {
        /// First time it was.
        time: f64,
    },
    /// The plan's control could not be evaluated ([`feed_forward`]).
    #[error("the plan's control failed: {source}")]
    Plan {
        /// The pointwise failure.
        #[source]
        source: PmpError,
    },
    /// More than `max_events` events within `window` time units.
    #[error("chattering: {events} events within {window} time units at t = {time}")]
    Chattering {
        /// Time of the event that exceeded the budget.
        time: f64,
        /// Events in the window.
        events: usize,
        /// The window length.
        window: f64,
    },
    /// The integrator failed (step size, step budget, non-finite values, solver failures).
    #[error(transparent)]
    Integration(#[from] IntegrationError),
}

/// The result of an event-driven simulation.
#[derive(Clone, Debug)]
pub struct StickSlipSimulation {
    /// `[θm, θm', Γ, Γ']` with dense output; event and breakpoint times appear twice.
    pub trajectory: Trajectory,
    /// The cumulative works `[W_input, W_coulomb, W_viscous]` [J] at the same times.
    pub work: Trajectory,
    /// The mode at `t_start`.
    pub initial_mode: Mode,
    /// The mode at `t_end`.
    pub final_mode: Mode,
    /// Every change of mode, in time order.
    pub switches: Vec<ModeSwitch>,
    /// Events handled (roots of the switching functions, including those that did not change
    /// the mode, such as a tangential touch of `θm' = 0`).
    pub events: usize,
    /// Integrator work (`jacobian_evaluations` counts Jacobian–vector products).
    pub counters: WorkCounters,
}

impl StickSlipSimulation {
    /// The mode at time `t` (after the switch, at a switching time).
    pub fn mode_at(&self, t: f64) -> Mode {
        self.switches
            .iter()
            .take_while(|s| s.time <= t)
            .last()
            .map_or(self.initial_mode, |s| s.to)
    }

    /// The final state `[θm, θm', Γ, Γ']`.
    pub fn final_state(&self) -> DVector<f64> {
        self.trajectory
            .last_state()
            .cloned()
            .unwrap_or_else(|| DVector::zeros(4))
    }
}

/// The plant with a given parameter vector, in closed form per mode.
struct Model {
    q: Parameters<f64>,
    /// `k n`.
    kn: f64,
    /// `c / (m L²)`.
    link_rate: f64,
}

impl Model {
    fn new(parameters: &[f64]) -> Result<Self, StickSlipError> {
        if parameters.len() != PARAMETER_NAMES.len() {
            return Err(StickSlipError::DimensionMismatch {
                what: "parameters",
                expected: PARAMETER_NAMES.len(),
                found: parameters.len(),
            });
        }
        for (i, (&name, &value)) in PARAMETER_NAMES.iter().zip(parameters).enumerate() {
            // mu_r (1) and v (7) may be zero; everything else must be positive.
            let ok = value.is_finite()
                && if i == 1 || i == 7 {
                    value >= 0.0
                } else {
                    value > 0.0
                };
            if !ok {
                return Err(StickSlipError::InvalidParameter { name, value });
            }
        }
        let q = Parameters::from_slice(parameters);
        let kn = q.k * q.n;
        let link_rate = q.c / (q.m * q.length * q.length);
        Ok(Self { q, kn, link_rate })
    }

    /// Net drive `d = u - Γ/(k n)`.
    fn drive(&self, u: f64, gamma: f64) -> f64 {
        u - gamma / self.kn
    }

    /// The right-hand side of the 7 integrated states in `mode`.
    fn field<T: Scalar>(&self, mode: Mode, u: f64, y: &[T], dy: &mut [T]) {
        let q = &self.q;
        let zero = T::from(0.0);
        match mode {
            Mode::Stuck => {
                dy[0] = zero;
                dy[1] = zero;
                dy[2] = y[3];
                dy[3] = y[2] * (-self.link_rate);
                dy[4] = zero;
                dy[5] = zero;
                dy[6] = zero;
            }
            Mode::SlidingForward | Mode::SlidingBackward => {
                let s = mode.sign();
                let w = y[1];
                let acc = w * (-q.v / q.jm) - y[2] / (q.jm * q.n * q.n)
                    + q.k / (q.jm * q.n) * (u - q.mu_r * s);
                dy[0] = w;
                dy[1] = acc;
                dy[2] = y[3];
                dy[3] = acc * q.c - y[2] * self.link_rate;
                dy[4] = w * (self.kn * u);
                dy[5] = w * (self.kn * q.mu_r * s);
                dy[6] = w * w * (q.v * q.n * q.n);
            }
        }
    }
}

/// Everything the closures given to diffsol share with the stepping loop.
struct Shared<U: Fn(f64) -> f64> {
    model: Model,
    control: U,
    mode: Cell<Mode>,
    /// The current piece `[a, b]` of the control.
    piece: Cell<(f64, f64)>,
    /// Whether the reset operator zeroes `θm'` (at events) or is the identity (at breakpoints).
    zero_velocity: Cell<bool>,
    rhs_evaluations: Cell<usize>,
    jacobian_evaluations: Cell<usize>,
    first_bad_control: Cell<Option<f64>>,
    first_nonfinite: Cell<Option<f64>>,
    /// True while the caller's control runs (to tell its panics from diffsol's).
    in_control: Cell<bool>,
    last_t: Cell<f64>,
}

impl<U: Fn(f64) -> f64> Shared<U> {
    /// `u(t)`, evaluated strictly inside the current piece.
    fn u(&self, t: f64) -> f64 {
        let (a, b) = self.piece.get();
        let te = if t <= a {
            a.next_up().min(b)
        } else if t >= b {
            b.next_down().max(a)
        } else {
            t
        };
        self.in_control.set(true);
        let u = (self.control)(te);
        self.in_control.set(false);
        if !u.is_finite() && self.first_bad_control.get().is_none() {
            self.first_bad_control.set(Some(t));
        }
        u
    }

    fn note(&self, t: f64, out: &[f64]) {
        if self.first_nonfinite.get().is_none() && !out.iter().all(|v| v.is_finite()) {
            self.first_nonfinite.set(Some(t));
        }
    }

    fn rhs(&self, t: f64, y: &[f64], dy: &mut [f64]) {
        self.rhs_evaluations.set(self.rhs_evaluations.get() + 1);
        self.last_t.set(t);
        let u = self.u(t);
        self.model.field(self.mode.get(), u, y, dy);
        self.note(t, dy);
    }

    fn jacobian_vector(&self, t: f64, y: &[f64], v: &[f64], jv: &mut [f64]) {
        self.jacobian_evaluations
            .set(self.jacobian_evaluations.get() + 1);
        self.last_t.set(t);
        let u = self.u(t);
        let mut yd = [Dual::from_re(0.0); DIMENSION];
        for ((d, &a), &b) in yd.iter_mut().zip(y).zip(v) {
            *d = Dual::new(a, b);
        }
        let mut out = [Dual::from_re(0.0); DIMENSION];
        self.model.field(self.mode.get(), u, &yd, &mut out);
        for (j, o) in jv.iter_mut().zip(&out) {
            *j = o.eps;
        }
        self.note(t, jv);
    }

    /// The switching functions of the current mode.
    fn root(&self, t: f64, y: &[f64], g: &mut [f64]) {
        match self.mode.get() {
            Mode::Stuck => {
                let d = self.model.drive(self.u(t), y[2]);
                g[0] = d - self.model.q.mu_r;
                g[1] = d + self.model.q.mu_r;
            }
            Mode::SlidingForward | Mode::SlidingBackward => {
                g[0] = y[1];
                g[1] = 1.0;
            }
        }
    }

    fn reset(&self, y: &[f64], out: &mut [f64]) {
        out.copy_from_slice(y);
        if self.zero_velocity.get() {
            out[1] = 0.0;
        }
    }

    /// Whether the state `y` at `t` is consistent with the current mode.
    fn consistent(&self, t: f64, y: &[f64]) -> bool {
        match self.mode.get() {
            Mode::Stuck => self.model.drive(self.u(t), y[2]).abs() <= self.model.q.mu_r,
            m => m.sign() * y[1] >= 0.0,
        }
    }

    /// The mode at rest at `t` with the state `y`.
    fn mode_at_rest(&self, t: f64, y: &[f64]) -> Mode {
        Mode::at_rest(self.model.drive(self.u(t), y[2]), self.model.q.mu_r)
    }
}

/// Events within the chattering window.
struct ChatterGuard {
    window: f64,
    max_events: usize,
    recent: VecDeque<f64>,
    total: usize,
}

impl ChatterGuard {
    fn record(&mut self, t: f64) -> Result<(), StickSlipError> {
        self.total += 1;
        self.recent.push_back(t);
        while self.recent.front().is_some_and(|&s| s <= t - self.window) {
            self.recent.pop_front();
        }
        if self.recent.len() > self.max_events {
            return Err(StickSlipError::Chattering {
                time: t,
                events: self.recent.len(),
                window: self.window,
            });
        }
        Ok(())
    }
}

/// Simulates the flexible link with exact Coulomb friction and stiction from `x0 = [θm, θm', Γ,
/// Γ']` over `[t_start, t_end]` under the control `u(t)`, with `parameters` in the order of
/// [`PARAMETER_NAMES`].
///
/// Give the times where `u` jumps as [`StickSlipOptions::breakpoints`]; elsewhere `u` should be
/// smooth (a jump inside a step is still handled, but costs accuracy and steps). The `friction`
/// model of a [`FlexibleLink`] plays no part here: this is the exact plant.
///
/// Errors: invalid input ([`StickSlipError::InvalidParameter`], `DimensionMismatch`,
/// `NonFiniteInitialState`, `InvalidInterval`, `InvalidOption`), a non-finite control, chattering,
/// and integrator failures. Nothing in here panics on bad input; a panic of the caller's
/// control function propagates.
pub fn simulate<U: Fn(f64) -> f64>(
    parameters: &[f64],
    x0: &[f64],
    t_start: f64,
    t_end: f64,
    control: U,
    options: &StickSlipOptions,
) -> Result<StickSlipSimulation, StickSlipError> {
    let model = Model::new(parameters)?;
    if x0.len() != 4 {
        return Err(StickSlipError::DimensionMismatch {
            what: "x0",
            expected: 4,
            found: x0.len(),
        });
    }
    if !x0.iter().all(|v| v.is_finite()) {
        return Err(StickSlipError::NonFiniteInitialState);
    }
    if !(t_start.is_finite() && t_end.is_finite() && t_end > t_start) {
        return Err(StickSlipError::InvalidInterval { t_start, t_end });
    }
    options.validate()?;

    let mut stops: Vec<f64> = options
        .breakpoints
        .iter()
        .copied()
        .filter(|&t| t > t_start && t < t_end)
        .collect();
    stops.sort_by(f64::total_cmp);
    stops.dedup();
    stops.push(t_end);

    let shared = Shared {
        model,
        control,
        mode: Cell::new(Mode::Stuck),
        piece: Cell::new((t_start, stops[0])),
        zero_velocity: Cell::new(false),
        rhs_evaluations: Cell::new(0),
        jacobian_evaluations: Cell::new(0),
        first_bad_control: Cell::new(None),
        first_nonfinite: Cell::new(None),
        in_control: Cell::new(false),
        last_t: Cell::new(t_start),
    };
    let mut y0 = [0.0; DIMENSION];
    y0[..4].copy_from_slice(x0);
    let initial_mode = if y0[1] > 0.0 {
        Mode::SlidingForward
    } else if y0[1] < 0.0 {
        Mode::SlidingBackward
    } else {
        shared.mode_at_rest(t_start, &y0)
    };
    if let Some(time) = shared.first_bad_control.get() {
        return Err(StickSlipError::NonFiniteControl { time });
    }
    shared.mode.set(initial_mode);

    let outcome = catch_unwind(AssertUnwindSafe(|| {
        run_method(&shared, &y0, t_start, &stops, options)
    }));
    let result = match outcome {
        Ok(r) => r,
        Err(payload) => {
            if shared.in_control.get() {
                resume_unwind(payload);
            }
            let message = payload
                .downcast_ref::<&str>()
                .map(|s| (*s).to_string())
                .or_else(|| payload.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".to_string());
            Err(StickSlipError::Integration(IntegrationError::Solver {
                time: shared.last_t.get(),
                message: format!("diffsol panicked: {message}"),
            }))
        }
    };
    // A non-finite control is the root cause of whatever followed.
    if let Some(time) = shared.first_bad_control.get() {
        return Err(StickSlipError::NonFiniteControl { time });
    }
    let mut sim = result?;
    sim.initial_mode = initial_mode;
    sim.counters.rhs_evaluations = shared.rhs_evaluations.get();
    sim.counters.jacobian_evaluations = shared.jacobian_evaluations.get();
    Ok(sim)
}

/// Applies an open-loop control `u(t)` (a plan's, `0` after its `tf`) to the link with
/// stiffness `c` and the other parameters nominal, from rest at `t = 0` over
/// `[0, tf + RESIDUAL_WINDOW]`: the evaluation of test case II. `breakpoints` are the times
/// where `u` jumps or has kinks (`tf` is added). A `c` that is not finite and positive is
/// [`StickSlipError::InvalidParameter`].
pub fn apply_plan<U: Fn(f64) -> f64>(
    c: f64,
    tf: f64,
    mut breakpoints: Vec<f64>,
    control: U,
) -> Result<StickSlipSimulation, StickSlipError> {
    let p = FlexibleLink::default()
        .parameters_with(&[("c", c)])
        .map_err(|_| StickSlipError::InvalidParameter {
            name: "c",
            value: c,
        })?;
    breakpoints.push(tf);
    let options = StickSlipOptions {
        breakpoints,
        ..Default::default()
    };
    simulate(
        &p,
        &[0.0; 4],
        0.0,
        tf + crate::cases::flexible_link::RESIDUAL_WINDOW,
        control,
        &options,
    )
}

/// Applies a plan's `u*(t)` on `[t0, tf]` and `u = 0` on `[tf, t_end]` to the exact plant with
/// `parameters`, from the plan's initial state; `tf` is added to the breakpoints.
pub fn feed_forward(
    problem: &Problem<FlexibleLink>,
    plan: &Solution,
    parameters: &[f64],
    t_end: f64,
    options: &StickSlipOptions,
) -> Result<StickSlipSimulation, StickSlipError> {
    let x0 = plan.state(plan.t0);
    let failure = RefCell::new(None);
    let tf = plan.tf;
    let control = |t: f64| {
        if t > tf {
            return 0.0;
        }
        match plan.control(problem, t) {
            Ok(u) => u[0],
            Err(e) => {
                failure.borrow_mut().get_or_insert(e);
                f64::NAN
            }
        }
    };
    let mut options = options.clone();
    options.breakpoints.push(tf);
    let result = simulate(parameters, x0.as_slice(), plan.t0, t_end, control, &options);
    if let Some(source) = failure.into_inner() {
        return Err(StickSlipError::Plan { source });
    }
    result
}

/// Builds the diffsol problem and runs the chosen method.
fn run_method<U: Fn(f64) -> f64>(
    shared: &Shared<U>,
    y0: &[f64; DIMENSION],
    t_start: f64,
    stops: &[f64],
    options: &StickSlipOptions,
) -> Result<StickSlipSimulation, StickSlipError> {
    let o = &options.integrator;
    let mut problem = OdeBuilder::<Mat>::new()
        .t0(t_start)
        .rtol(o.rtol)
        .atol([o.atol])
        .rhs_implicit(
            |y: &[f64], _p: &[f64], t: f64, dy: &mut [f64]| shared.rhs(t, y, dy),
            |y: &[f64], _p: &[f64], t: f64, v: &[f64], jv: &mut [f64]| {
                shared.jacobian_vector(t, y, v, jv)
            },
        )
        .init(
            |_p: &[f64], _t: f64, y: &mut [f64]| y.copy_from_slice(y0),
            DIMENSION,
        )
        .root(
            |y: &[f64], _p: &[f64], t: f64, g: &mut [f64]| shared.root(t, y, g),
            2,
        )
        .reset(|y: &[f64], _p: &[f64], _t: f64, out: &mut [f64]| shared.reset(y, out))
        .build()
        .map_err(|e| map_error(e, t_start, shared))?;
    problem.ode_options.max_number_timesteps = o.max_steps;
    let problem = &problem;
    let run = Run {
        shared,
        stops,
        guard: ChatterGuard {
            window: options.event_window,
            max_events: options.max_events_per_window,
            recent: VecDeque::new(),
            total: 0,
        },
        max_steps: o.max_steps,
        initial_step: o.initial_step,
        trajectory: Trajectory::default(),
        work: Trajectory::default(),
        switches: Vec::new(),
    };
    match o.method {
        Method::Tsit45 => run.drive(problem.tsit45()),
        Method::Bdf => run.drive(problem.bdf::<Lu>()),
        Method::Esdirk34 => run.drive(problem.esdirk34::<Lu>()),
        Method::TrBdf2 => run.drive(problem.tr_bdf2::<Lu>()),
    }
}

/// The stepping loop's state.
struct Run<'s, U: Fn(f64) -> f64> {
    shared: &'s Shared<U>,
    stops: &'s [f64],
    guard: ChatterGuard,
    max_steps: usize,
    initial_step: Option<f64>,
    trajectory: Trajectory,
    work: Trajectory,
    switches: Vec<ModeSwitch>,
}

fn as_slice(v: &NalgebraVec<f64>) -> &[f64] {
    v.inner().as_slice()
}

impl<U: Fn(f64) -> f64> Run<'_, U> {
    /// Appends the point `(t, y)` with the current mode's derivative.
    fn record(&mut self, t: f64, y: &[f64]) {
        let mut dy = [0.0; DIMENSION];
        self.shared.rhs(t, y, &mut dy);
        self.trajectory.times.push(t);
        self.trajectory
            .states
            .push(DVector::from_column_slice(&y[..4]));
        self.trajectory
            .derivatives
            .push(DVector::from_column_slice(&dy[..4]));
        self.work.times.push(t);
        self.work.states.push(DVector::from_column_slice(&y[4..]));
        self.work
            .derivatives
            .push(DVector::from_column_slice(&dy[4..]));
    }

    fn switch_to(&mut self, t: f64, to: Mode) {
        let from = self.shared.mode.get();
        if from != to {
            self.switches.push(ModeSwitch { time: t, from, to });
            self.shared.mode.set(to);
        }
    }

    /// Arms the stop time; `Ok(true)` when the solver is already there.
    fn arm<'a, Eqn, S>(&self, solver: &mut S, stop: f64) -> Result<bool, StickSlipError>
    where
        Eqn: OdeEquations<T = f64, V = NalgebraVec<f64>> + 'a,
        S: OdeSolverMethod<'a, Eqn>,
    {
        match solver.set_stop_time(stop) {
            Ok(()) => Ok(false),
            Err(DiffsolError::OdeSolverError(OdeSolverError::StopTimeAtCurrentTime)) => Ok(true),
            Err(e) => Err(map_error(e, solver.state().t, self.shared)),
        }
    }

    /// Handles an event at the solver's current time (already moved back to it): records the
    /// state before, decides and sets the new mode, applies the reset (`θm' = 0`) and records
    /// the state after. `stuck_exit` is the breakaway direction when it is known from the root
    /// index.
    fn event<'a, Eqn, S>(
        &mut self,
        solver: &mut S,
        stuck_exit: Option<Mode>,
    ) -> Result<(), StickSlipError>
    where
        Eqn: OdeEquations<T = f64, V = NalgebraVec<f64>> + 'a,
        S: OdeSolverMethod<'a, Eqn>,
    {
        let t = solver.state().t;
        let y: Vec<f64> = as_slice(solver.state().y).to_vec();
        self.record(t, &y);
        self.guard.record(t)?;
        let to = match self.shared.mode.get() {
            Mode::Stuck => stuck_exit.unwrap_or_else(|| {
                let d = self.shared.model.drive(self.shared.u(t), y[2]);
                if d >= 0.0 {
                    Mode::SlidingForward
                } else {
                    Mode::SlidingBackward
                }
            }),
            _ => self.shared.mode_at_rest(t, &y),
        };
        self.switch_to(t, to);
        self.shared.zero_velocity.set(true);
        solver
            .apply_reset()
            .map_err(|e| map_error(e, t, self.shared))?;
        self.shared.zero_velocity.set(false);
        let y: Vec<f64> = as_slice(solver.state().y).to_vec();
        self.record(t, &y);
        Ok(())
    }

    /// The first time in `(lo, hi]` at which the state leaves the current mode, by bisection on
    /// the solver's interpolant (`hi` is known to be outside).
    fn locate<'a, Eqn, S>(
        &self,
        solver: &S,
        mut lo: f64,
        mut hi: f64,
    ) -> Result<f64, StickSlipError>
    where
        Eqn: OdeEquations<T = f64, V = NalgebraVec<f64>> + 'a,
        S: OdeSolverMethod<'a, Eqn>,
    {
        let tolerance = 4.0 * f64::EPSILON * (lo.abs().max(hi.abs()) + (hi - lo));
        for _ in 0..200 {
            let mid = 0.5 * (lo + hi);
            if hi - lo <= tolerance || mid <= lo || mid >= hi {
                break;
            }
            let y = solver
                .interpolate(mid)
                .map_err(|e| map_error(e, mid, self.shared))?;
            if self.shared.consistent(mid, as_slice(&y)) {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        Ok(hi)
    }

    fn drive<'a, Eqn, S>(
        mut self,
        solver: Result<S, DiffsolError>,
    ) -> Result<StickSlipSimulation, StickSlipError>
    where
        Eqn: OdeEquations<T = f64, V = NalgebraVec<f64>> + 'a,
        S: OdeSolverMethod<'a, Eqn>,
    {
        let shared = self.shared;
        let t_start = shared.piece.get().0;
        let mut solver = solver.map_err(|e| map_error(e, t_start, shared))?;
        if !as_slice(solver.state().dy).iter().all(|v| v.is_finite()) {
            return Err(IntegrationError::NonFinite { time: t_start }.into());
        }
        if let Some(h) = self.initial_step {
            *solver.state_mut().h = h;
        }
        let y: Vec<f64> = as_slice(solver.state().y).to_vec();
        self.record(t_start, &y);

        let mut stop_index = 0;
        if self.arm(&mut solver, self.stops[0])? {
            return Err(StickSlipError::InvalidInterval {
                t_start,
                t_end: self.stops[self.stops.len() - 1],
            });
        }
        let mut at_stop = false;
        // diffsol enforces max_steps for its own steps; this bounds the calls of step() that
        // return without progress, and the events.
        let call_limit = self.max_steps.saturating_mul(4).saturating_add(16);
        let mut calls = 0usize;
        loop {
            calls += 1;
            if calls > call_limit {
                return Err(IntegrationError::TooManySteps {
                    time: solver.state().t,
                    max_steps: self.max_steps,
                }
                .into());
            }
            let reason = if at_stop {
                at_stop = false;
                OdeSolverStopReason::TstopReached
            } else {
                let t_prev = solver.state().t;
                let reason = solver
                    .step()
                    .map_err(|e| map_error(e, solver.state().t, shared))?;
                if !as_slice(solver.state().y).iter().all(|v| v.is_finite()) {
                    let time = shared.first_nonfinite.get().unwrap_or(solver.state().t);
                    return Err(IntegrationError::NonFinite { time }.into());
                }
                if let OdeSolverStopReason::InternalTimestep | OdeSolverStopReason::TstopReached =
                    reason
                {
                    let t = solver.state().t;
                    if !shared.consistent(t, as_slice(solver.state().y)) {
                        // A crossing diffsol could not see (its switching function started at
                        // zero): locate it and handle it as an event.
                        let t_event = self.locate(&solver, t_prev, t)?;
                        solver
                            .state_mut_back(t_event)
                            .map_err(|e| map_error(e, t_event, shared))?;
                        self.event(&mut solver, None)?;
                        at_stop = self.arm(&mut solver, self.stops[stop_index])?;
                        continue;
                    }
                }
                reason
            };
            match reason {
                OdeSolverStopReason::InternalTimestep => {
                    let t = solver.state().t;
                    let y: Vec<f64> = as_slice(solver.state().y).to_vec();
                    self.record(t, &y);
                }
                OdeSolverStopReason::RootFound(t_root, index) => {
                    solver
                        .state_mut_back(t_root)
                        .map_err(|e| map_error(e, t_root, shared))?;
                    let exit = if index == 0 {
                        Mode::SlidingForward
                    } else {
                        Mode::SlidingBackward
                    };
                    self.event(&mut solver, Some(exit))?;
                    at_stop = self.arm(&mut solver, self.stops[stop_index])?;
                }
                OdeSolverStopReason::TstopReached => {
                    let t = solver.state().t;
                    let y: Vec<f64> = as_slice(solver.state().y).to_vec();
                    self.record(t, &y);
                    if stop_index + 1 == self.stops.len() {
                        break;
                    }
                    // A breakpoint: the next piece of the control starts here.
                    stop_index += 1;
                    shared.piece.set((t, self.stops[stop_index]));
                    if y[1] == 0.0 {
                        let to = shared.mode_at_rest(t, &y);
                        self.switch_to(t, to);
                    }
                    solver.apply_reset().map_err(|e| map_error(e, t, shared))?;
                    self.record(t, &y);
                    at_stop = self.arm(&mut solver, self.stops[stop_index])?;
                }
            }
        }
        let steps = solver.get_statistics().number_of_steps;
        Ok(StickSlipSimulation {
            trajectory: self.trajectory,
            work: self.work,
            initial_mode: Mode::Stuck,
            final_mode: shared.mode.get(),
            switches: self.switches,
            events: self.guard.total,
            counters: WorkCounters {
                steps,
                rhs_evaluations: 0,
                jacobian_evaluations: 0,
            },
        })
    }
}

/// Maps a diffsol error raised at solver time `time`.
fn map_error<U: Fn(f64) -> f64>(e: DiffsolError, time: f64, shared: &Shared<U>) -> StickSlipError {
    if let Some(time) = shared.first_bad_control.get() {
        return StickSlipError::NonFiniteControl { time };
    }
    let nonfinite = shared.first_nonfinite.get();
    let e = match e {
        DiffsolError::OdeSolverError(OdeSolverError::TooManyTimesteps { time, num_steps }) => {
            IntegrationError::TooManySteps {
                time,
                max_steps: num_steps,
            }
        }
        _ if nonfinite.is_some() => IntegrationError::NonFinite {
            time: nonfinite.unwrap_or(time),
        },
        DiffsolError::OdeSolverError(OdeSolverError::StepSizeTooSmall { time }) => {
            IntegrationError::StepSizeTooSmall { time }
        }
        other => IntegrationError::Solver {
            time,
            message: other.to_string(),
        },
    };
    e.into()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cases::flexible_link::{Friction, peak_residual_vibration};
    use crate::plant::Plant;
    use std::f64::consts::PI;

    fn nominal() -> Vec<f64> {
        FlexibleLink::default().nominal_parameters()
    }

    fn tight() -> StickSlipOptions {
        StickSlipOptions {
            integrator: IntegratorOptions {
                rtol: 1e-12,
                atol: 1e-12,
                ..IntegratorOptions::default()
            },
            ..StickSlipOptions::default()
        }
    }

    /// A link so heavy (m L² ~ 5e14) that the tip never moves: the motor side is the Coulomb
    /// oscillator `M θm'' + c θm = -F sign(θm')` with `M = Jm n²`, `F = k n μr` (v = 0).
    fn coulomb_oscillator_parameters(mu_r: f64) -> Vec<f64> {
        FlexibleLink::default()
            .parameters_with(&[("m", 1e15), ("v", 0.0), ("mu_r", mu_r)])
            .expect("names")
    }

    #[test]
    fn coulomb_oscillator_loses_2f_over_k_per_half_period() {
        let p = coulomb_oscillator_parameters(0.02);
        let (c, jm, n, k, mu): (f64, f64, f64, f64, f64) = (5.0, 2e-4, 50.0, 0.3, 0.02);
        let (big_m, f) = (jm * n * n, k * n * mu);
        let omega = (c / big_m).sqrt();
        let half_period = PI / omega;
        let drop = 2.0 * f / c; // 0.12 per half period
        let band = f / c; // 0.06
        let a0 = 1.0;
        let x0 = [a0, 0.0, c * a0, 0.0];
        let sim = simulate(&p, &x0, 0.0, 10.0, |_| 0.0, &tight()).expect("simulate");
        assert_eq!(sim.initial_mode, Mode::SlidingBackward);
        // amplitudes 1, 0.88, …, 0.16 reverse; 0.04 < band sticks: 7 reversals and one stick
        let expected_stops = 8;
        assert_eq!(sim.switches.len(), expected_stops, "{:?}", sim.switches);
        let mut max_time_error = 0.0_f64;
        let mut max_amplitude_error = 0.0_f64;
        for (j, s) in sim.switches.iter().enumerate() {
            let kk = (j + 1) as f64;
            let t_exact = kk * half_period;
            let amplitude = a0 - kk * drop;
            let theta_exact = if j % 2 == 0 { -amplitude } else { amplitude };
            let x = sim.trajectory.state(s.time + 1e-15);
            max_time_error = max_time_error.max((s.time - t_exact).abs());
            max_amplitude_error = max_amplitude_error.max((x[0] - theta_exact).abs());
            let expected_to = if j + 1 == expected_stops {
                Mode::Stuck
            } else if j % 2 == 0 {
                Mode::SlidingForward
            } else {
                Mode::SlidingBackward
            };
            assert_eq!(s.to, expected_to, "switch {j}");
            if j + 1 < expected_stops {
                assert!(amplitude > band);
            } else {
                assert!(amplitude.abs() <= band);
            }
        }
        println!(
            "Coulomb oscillator: max |t_k - kπ/ω| = {max_time_error:e}, max |θm(t_k) - closed form| = {max_amplitude_error:e}, {} steps",
            sim.counters.steps
        );
        assert!(max_time_error < 1e-8, "{max_time_error:e}");
        assert!(max_amplitude_error < 1e-8, "{max_amplitude_error:e}");
        // between the events: θm = -s F/c + (θk + s F/c) cos(ω (t - t_k)), checked at mid-arc on
        // the dense output
        let t_mid = 2.5 * half_period; // on the arc from t_2 (θ = +0.76), sliding backward,
        let theta2 = a0 - 2.0 * drop; // around the centre s F/c = +F/c
        let exact = band + (theta2 - band) * (omega * (t_mid - 2.0 * half_period)).cos();
        let err_mid = (sim.trajectory.state(t_mid)[0] - exact).abs();
        println!("mid-arc dense-output error {err_mid:e}");
        assert!(err_mid < 1e-7, "{err_mid:e}");
        // stuck for good after the last event, exactly still
        assert_eq!(sim.final_mode, Mode::Stuck);
        let t_stick = sim.switches.last().expect("stick").time;
        let stuck: Vec<_> = sim
            .trajectory
            .times
            .iter()
            .zip(&sim.trajectory.states)
            .filter(|(t, _)| **t >= t_stick)
            .collect();
        assert!(stuck.len() > 2);
        let theta_stuck = stuck[1].1[0];
        for (_, x) in &stuck[1..] {
            assert_eq!(x[1], 0.0);
            assert_eq!(x[0], theta_stuck);
        }
    }

    #[test]
    fn coulomb_oscillator_with_implicit_methods() {
        // The same closed form, at looser accuracy, through the implicit integrators.
        let p = coulomb_oscillator_parameters(0.02);
        let omega = (5.0_f64 / 0.5).sqrt();
        for method in [Method::Bdf, Method::Esdirk34] {
            let o = StickSlipOptions {
                integrator: IntegratorOptions {
                    method,
                    rtol: 1e-10,
                    atol: 1e-10,
                    ..IntegratorOptions::default()
                },
                ..StickSlipOptions::default()
            };
            let sim =
                simulate(&p, &[1.0, 0.0, 5.0, 0.0], 0.0, 10.0, |_| 0.0, &o).expect("simulate");
            assert_eq!(sim.switches.len(), 8, "{method}");
            let last = sim.switches.last().expect("stick");
            let err = (last.time - 8.0 * PI / omega).abs();
            let theta = sim.final_state()[0];
            println!(
                "{method}: stick time error {err:e}, final θm {theta} (exact 0.04), {} steps",
                sim.counters.steps
            );
            assert!(err < 1e-5, "{method}: {err:e}");
            assert!((theta - 0.04).abs() < 1e-6, "{method}: {theta}");
        }
    }

    #[test]
    fn motor_inside_the_stiction_band_stays_exactly_still() {
        let p = nominal();
        // from rest with Γ = 0 and |u| < μr: nothing moves at all
        let x0 = [0.3, 0.0, 0.0, 0.0];
        let sim =
            simulate(&p, &x0, 0.0, 5.0, |_| 0.3, &StickSlipOptions::default()).expect("simulate");
        assert_eq!(sim.initial_mode, Mode::Stuck);
        assert!(sim.switches.is_empty());
        for x in &sim.trajectory.states {
            assert_eq!(x.as_slice(), &x0);
        }
        // with the link swinging inside the band (|u| + |Γ|/(k n) ≤ μr for |Γ| ≤ 3)
        let x0 = [-0.2, 0.0, 2.0, 3.0];
        let sim =
            simulate(&p, &x0, 0.0, 5.0, |_| -0.3, &StickSlipOptions::default()).expect("simulate");
        assert!(sim.switches.is_empty());
        let omega2: f64 = 5.0 / (0.3 * 0.49);
        let amplitude = (4.0 + 9.0 / omega2).sqrt();
        assert!(0.3 + amplitude / 15.0 <= 0.5);
        let mut max_gamma_error = 0.0_f64;
        for (t, x) in sim.trajectory.times.iter().zip(&sim.trajectory.states) {
            assert_eq!(x[1], 0.0);
            assert_eq!(x[0], -0.2);
            let w = omega2.sqrt();
            let exact = 2.0 * (w * t).cos() + 3.0 / w * (w * t).sin();
            max_gamma_error = max_gamma_error.max((x[2] - exact).abs());
        }
        println!("held motor: link Γ error {max_gamma_error:e}");
        assert!(max_gamma_error < 1e-8);
    }

    /// Energy `E` at every recorded point, and the balance `E + W_c + W_v - W_in - E(0)`.
    fn energy_check(sim: &StickSlipSimulation, p: &[f64]) -> (f64, f64, f64) {
        let link = FlexibleLink::new(Friction::Exact);
        let e0 = link.energy(sim.trajectory.states[0].as_slice(), p);
        let mut max_increase = 0.0_f64;
        let mut max_imbalance = 0.0_f64;
        let mut previous = e0;
        for (x, w) in sim.trajectory.states.iter().zip(&sim.work.states) {
            let e = link.energy(x.as_slice(), p);
            max_increase = max_increase.max(e - previous);
            previous = e;
            max_imbalance = max_imbalance.max((e + w[1] + w[2] - w[0] - e0).abs());
        }
        (e0, max_increase / e0, max_imbalance / e0)
    }

    #[test]
    fn energy_never_increases_and_matches_the_dissipated_work() {
        for (label, p, x0) in [
            ("nominal", nominal(), [0.0, 3.0, 10.0, 0.0]),
            (
                "low friction, c = 2",
                FlexibleLink::default()
                    .parameters_with(&[("mu_r", 0.05), ("c", 2.0)])
                    .expect("names"),
                [0.5, -2.0, 1.0, 4.0],
            ),
        ] {
            let sim = simulate(&p, &x0, 0.0, 20.0, |_| 0.0, &StickSlipOptions::default())
                .expect("simulate");
            let (e0, increase, imbalance) = energy_check(&sim, &p);
            let w = sim.work.last_state().expect("work");
            println!(
                "{label}: E0 = {e0:.6}, E_end = {:.6}, W_c = {:.6}, W_v = {:.6}, switches {}, rel. max increase {increase:e}, rel. imbalance {imbalance:e}",
                FlexibleLink::default().energy(sim.final_state().as_slice(), &p),
                w[1],
                w[2],
                sim.switches.len()
            );
            assert!(sim.switches.len() >= 3, "{label}: {:?}", sim.switches);
            assert_eq!(w[0], 0.0);
            assert!(w[1] > 0.0 && w[2] > 0.0);
            assert!(increase < 1e-9, "{label}: {increase:e}");
            assert!(imbalance < 1e-6, "{label}: {imbalance:e}");
        }
    }

    #[test]
    fn energy_balance_with_input_work() {
        // a driven run through stick, slip and reversals: E(t) - E(0) = W_in - W_c - W_v
        let p = nominal();
        let o = StickSlipOptions {
            breakpoints: vec![1.0],
            ..StickSlipOptions::default()
        };
        let u = |t: f64| if t < 1.0 { 3.0 * (4.0 * t).sin() } else { 0.0 };
        let sim = simulate(&p, &[0.0; 4], 0.0, 6.0, u, &o).expect("simulate");
        let link = FlexibleLink::default();
        let mut max_imbalance = 0.0_f64;
        let mut scale = 0.0_f64;
        for (x, w) in sim.trajectory.states.iter().zip(&sim.work.states) {
            let e = link.energy(x.as_slice(), &p);
            scale = scale.max(e).max(w[0].abs());
            max_imbalance = max_imbalance.max((e + w[1] + w[2] - w[0]).abs());
        }
        println!(
            "driven: {} switches, max |E - W_in + W_c + W_v| / scale = {:e}",
            sim.switches.len(),
            max_imbalance / scale
        );
        assert!(sim.switches.len() >= 3);
        assert!(max_imbalance / scale < 1e-6);
    }

    #[test]
    fn mode_history_of_a_ramp_from_rest() {
        // u = α t from rest: held until u = μr (Γ stays 0 while held), then forward; after
        // the ramp is cut at t1 the motor decelerates against friction and the link's pull.
        let p = nominal();
        let alpha = 2.0;
        let t1 = 0.6;
        let o = StickSlipOptions {
            breakpoints: vec![t1],
            ..tight()
        };
        let sim = simulate(
            &p,
            &[0.0; 4],
            0.0,
            4.0,
            |t| if t < t1 { alpha * t } else { 0.0 },
            &o,
        )
        .expect("simulate");
        assert_eq!(sim.initial_mode, Mode::Stuck);
        let first = sim.switches[0];
        println!("ramp switches: {:?}", sim.switches);
        assert_eq!((first.from, first.to), (Mode::Stuck, Mode::SlidingForward));
        let breakaway_error = (first.time - 0.5 / alpha).abs();
        println!("breakaway time error {breakaway_error:e}");
        assert!(breakaway_error < 1e-9);
        // until the breakaway nothing moves, exactly
        for (t, x) in sim.trajectory.times.iter().zip(&sim.trajectory.states) {
            if *t < first.time {
                assert_eq!(x.as_slice(), &[0.0; 4]);
            }
        }
        // the motor stops while the ramp is cut (u = 0) and is held for good
        let second = sim.switches[1];
        assert_eq!(
            (second.from, second.to),
            (Mode::SlidingForward, Mode::Stuck)
        );
        assert!(second.time > t1);
        assert_eq!(sim.switches.len(), 2);
        assert_eq!(sim.final_mode, Mode::Stuck);
        assert_eq!(sim.mode_at(0.1), Mode::Stuck);
        assert_eq!(sim.mode_at(first.time), Mode::SlidingForward);
        assert_eq!(sim.mode_at(3.9), Mode::Stuck);
    }

    #[test]
    fn breakaway_from_the_edge_of_the_band() {
        // u = μr + β t from rest: stuck at t = 0 (|d| = μr exactly), where diffsol's root
        // function d - μr starts at 0 and cannot see the crossing; the consistency check must
        // release the motor at once. Likewise backwards from d = -μr.
        let p = nominal();
        for (direction, u0) in [
            (Mode::SlidingForward, 0.5_f64),
            (Mode::SlidingBackward, -0.5),
        ] {
            let beta = 2.0 * u0.signum();
            let sim =
                simulate(&p, &[0.0; 4], 0.0, 0.5, |t| u0 + beta * t, &tight()).expect("simulate");
            assert_eq!(sim.initial_mode, Mode::Stuck);
            println!("edge of the band, {direction:?}: {:?}", sim.switches);
            let first = sim.switches[0];
            assert_eq!((first.from, first.to), (Mode::Stuck, direction));
            assert!(first.time < 1e-12, "{}", first.time);
            assert!(sim.final_state()[0] * u0 > 0.0);
            assert_eq!(sim.final_mode, direction);
        }
    }

    #[test]
    fn breakpoint_breakaway_and_reversal() {
        // Held in the band, then a step of u beyond μr at a breakpoint breaks the motor away at
        // exactly that time; a negative step later reverses it.
        let p = nominal();
        let o = StickSlipOptions {
            breakpoints: vec![1.0, 2.0],
            ..StickSlipOptions::default()
        };
        let u = |t: f64| {
            if t < 1.0 {
                0.4
            } else if t < 2.0 {
                1.5
            } else {
                -3.0
            }
        };
        let sim = simulate(&p, &[0.0; 4], 0.0, 3.0, u, &o).expect("simulate");
        println!("step switches: {:?}", sim.switches);
        assert_eq!(sim.initial_mode, Mode::Stuck);
        assert_eq!(
            sim.switches[0],
            ModeSwitch {
                time: 1.0,
                from: Mode::Stuck,
                to: Mode::SlidingForward
            }
        );
        let reversal = sim
            .switches
            .iter()
            .find(|s| s.to == Mode::SlidingBackward)
            .expect("reversal");
        assert_eq!(reversal.from, Mode::SlidingForward);
        assert!(reversal.time > 2.0);
    }

    #[test]
    fn chattering_budget_is_a_typed_error() {
        let p = coulomb_oscillator_parameters(0.02);
        let o = StickSlipOptions {
            event_window: 100.0,
            max_events_per_window: 3,
            ..StickSlipOptions::default()
        };
        match simulate(&p, &[1.0, 0.0, 5.0, 0.0], 0.0, 10.0, |_| 0.0, &o) {
            Err(StickSlipError::Chattering { events, .. }) => assert_eq!(events, 4),
            other => panic!("expected chattering, got {other:?}"),
        }
    }

    #[test]
    fn bad_inputs_are_errors() {
        let p = nominal();
        let o = StickSlipOptions::default();
        let x0 = [0.0; 4];
        let zero = |_: f64| 0.0;
        let mut bad = p.clone();
        bad[0] = f64::NAN;
        assert!(matches!(
            simulate(&bad, &x0, 0.0, 1.0, zero, &o),
            Err(StickSlipError::InvalidParameter { name: "c", .. })
        ));
        let mut bad = p.clone();
        bad[4] = 0.0;
        assert!(matches!(
            simulate(&bad, &x0, 0.0, 1.0, zero, &o),
            Err(StickSlipError::InvalidParameter { name: "Jm", .. })
        ));
        let mut bad = p.clone();
        bad[1] = -0.1;
        assert!(matches!(
            simulate(&bad, &x0, 0.0, 1.0, zero, &o),
            Err(StickSlipError::InvalidParameter { name: "mu_r", .. })
        ));
        let mut bad = p.clone();
        bad[4] = 1e-320; // 1/Jm overflows: an error, not a panic
        assert!(simulate(&bad, &[0.0, 1.0, 0.0, 0.0], 0.0, 1.0, zero, &o).is_err());
        assert!(matches!(
            simulate(&p[..7], &x0, 0.0, 1.0, zero, &o),
            Err(StickSlipError::DimensionMismatch {
                expected: 8,
                found: 7,
                ..
            })
        ));
        assert!(matches!(
            simulate(&p, &x0[..3], 0.0, 1.0, zero, &o),
            Err(StickSlipError::DimensionMismatch { expected: 4, .. })
        ));
        assert_eq!(
            simulate(&p, &[0.0, f64::INFINITY, 0.0, 0.0], 0.0, 1.0, zero, &o).err(),
            Some(StickSlipError::NonFiniteInitialState)
        );
        for (a, b) in [
            (1.0, 1.0),
            (1.0, 0.0),
            (f64::NAN, 1.0),
            (0.0, f64::INFINITY),
        ] {
            assert!(
                matches!(
                    simulate(&p, &x0, a, b, zero, &o),
                    Err(StickSlipError::InvalidInterval { .. })
                ),
                "({a}, {b})"
            );
        }
        // too short to resolve
        assert!(matches!(
            simulate(&p, &x0, 1.0, 1.0 + 2e-16, zero, &o),
            Err(StickSlipError::InvalidInterval { .. })
        ));
        for bad_options in [
            StickSlipOptions {
                event_window: 0.0,
                ..o.clone()
            },
            StickSlipOptions {
                max_events_per_window: 0,
                ..o.clone()
            },
            StickSlipOptions {
                breakpoints: vec![f64::NAN],
                ..o.clone()
            },
        ] {
            assert!(matches!(
                simulate(&p, &x0, 0.0, 1.0, zero, &bad_options),
                Err(StickSlipError::InvalidOption { .. })
            ));
        }
        let bad_rtol = StickSlipOptions {
            integrator: IntegratorOptions {
                rtol: -1.0,
                ..IntegratorOptions::default()
            },
            ..o.clone()
        };
        assert!(matches!(
            simulate(&p, &x0, 0.0, 1.0, zero, &bad_rtol),
            Err(StickSlipError::Integration(
                IntegrationError::InvalidOption { .. }
            ))
        ));
        // a control that turns NaN
        match simulate(
            &p,
            &x0,
            0.0,
            1.0,
            |t| if t > 0.5 { f64::NAN } else { 2.0 },
            &o,
        ) {
            Err(StickSlipError::NonFiniteControl { time }) => assert!(time > 0.5, "{time}"),
            other => panic!("expected NonFiniteControl, got {other:?}"),
        }
        assert!(matches!(
            simulate(&p, &x0, 0.0, 1.0, |_| f64::NAN, &o),
            Err(StickSlipError::NonFiniteControl { time: 0.0 })
        ));
        // a step budget that runs out
        let few = StickSlipOptions {
            integrator: IntegratorOptions {
                max_steps: 10,
                ..IntegratorOptions::default()
            },
            ..o.clone()
        };
        assert!(matches!(
            simulate(&p, &[0.0, 5.0, 0.0, 0.0], 0.0, 10.0, zero, &few),
            Err(StickSlipError::Integration(
                IntegrationError::TooManySteps { .. }
            ))
        ));
    }

    #[test]
    fn any_parameters_run() {
        // a sweep over the stiffness and the friction, with a pulse then u = 0
        let o = StickSlipOptions {
            breakpoints: vec![0.5],
            ..StickSlipOptions::default()
        };
        let link = FlexibleLink::default();
        for c in [0.5, 1.0, 3.0, 5.0, 9.0, 100.0] {
            for mu_r in [0.0, 0.1, 0.5, 2.0] {
                for m in [0.01, 0.3, 10.0] {
                    let p = link
                        .parameters_with(&[("c", c), ("mu_r", mu_r), ("m", m)])
                        .expect("names");
                    let sim = simulate(
                        &p,
                        &[0.0; 4],
                        0.0,
                        7.0,
                        |t| if t < 0.5 { 2.5 } else { 0.0 },
                        &o,
                    )
                    .unwrap_or_else(|e| panic!("c = {c}, μr = {mu_r}, m = {m}: {e}"));
                    let peak = peak_residual_vibration(&sim.trajectory, 2.0, c);
                    assert!(peak.is_finite());
                    let (_, increase, _) = energy_check_after(&sim, &p, 0.5);
                    assert!(
                        increase < 1e-8,
                        "c = {c}, μr = {mu_r}, m = {m}: {increase:e}"
                    );
                }
            }
        }
    }

    /// Largest relative energy increase after `t_from` (u = 0 there).
    fn energy_check_after(sim: &StickSlipSimulation, p: &[f64], t_from: f64) -> (f64, f64, f64) {
        let link = FlexibleLink::default();
        let mut previous = f64::NAN;
        let mut e_ref = 0.0_f64;
        let mut max_increase = 0.0_f64;
        for (t, x) in sim.trajectory.times.iter().zip(&sim.trajectory.states) {
            if *t < t_from {
                continue;
            }
            let e = link.energy(x.as_slice(), p);
            if previous.is_nan() {
                e_ref = e.max(1e-300);
            } else {
                max_increase = max_increase.max(e - previous);
            }
            previous = e;
        }
        (e_ref, max_increase / e_ref, 0.0)
    }
}
