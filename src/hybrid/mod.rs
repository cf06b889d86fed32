//! Hybrid plants: smooth modes joined by events (guards and resets).
//!
//! A [`HybridPlant`] is a plant with finitely many *modes* `m`. In each mode the state follows a
//! smooth field, written once and generic over the AD scalar like [`crate::plant::Plant`]:
//!
//! ```text
//! x' = f_m(t, x, u, p)            while every guard of m is positive: g_m,i(t, x, u, p) > 0.
//! ```
//!
//! When a guard component `g_m,i` reaches zero at a time `τ` (an *event*), the plant's *mode
//! rule* picks the next mode `m⁺ = next(m, i, τ, x⁻, u, p)`, the state jumps by the *reset*
//! `x⁺ = R_{m→m⁺}(x⁻, p)` (the identity by default), and the flow continues on `f_{m⁺}`. The
//! rule is also asked at the start and at every breakpoint of the control (a fixed time where
//! `u` may jump), where it classifies the state ([`HybridPlant::classify`]).
//!
//! # Conventions
//!
//! * **Guards are positive inside their mode.** A mode is *admissible* at `(t, x)` when all its
//!   guard components are `≥ 0`. The simulator detects events as sign changes (diffsol's root
//!   finding) and, because a guard that *starts* at zero has no sign change to see, also checks
//!   admissibility after every step: a state that left its mode unseen is located by bisection
//!   on the solver's interpolant and handled like a root. So a guard "that never fires" cannot
//!   be stepped over silently.
//! * **The mode rule must settle.** After a reset the new mode must be admissible; if it is not,
//!   the rule is asked again (with the violated guard), at most
//!   [`HybridOptions::max_mode_changes`] times per event. A rule that keeps cycling is the typed
//!   error [`HybridError::ModeLoop`].
//! * **Chattering** (more than [`HybridOptions::max_events_per_window`] events in a window of
//!   [`HybridOptions::event_window`]) is the typed error [`HybridError::Chattering`].
//!
//! # Modules
//!
//! * [`simulate`](mod@simulate): the event-driven simulator on diffsol's root finding and reset
//!   ([`simulate()`]), with dense output, the mode history and quadrature outputs (work and
//!   energy integrals, [`HybridPlant::output_rates`]).
//! * [`sensitivity`]: forward sensitivities `S = ∂x/∂η` and the transition matrix `Φ = ∂x/∂x0`
//!   through the events, with `∂τ/∂η` at each, from the saltation matrices; every Jacobian
//!   (field, guard, reset) by forward-mode AD ([`sensitivity::sensitivities`]).
//! * [`saltation`]: the jump (saltation) matrices themselves.
//!
//! [`crate::friction`] implements this trait for every [`crate::friction::FrictionPlant`]
//! (modes forward, backward and stuck; the stiction rule).

use std::fmt;

use crate::integrate::{IntegrationError, IntegratorOptions};
use crate::plant::Scalar;
use crate::pmp::PmpError;

pub mod saltation;
pub mod sensitivity;
pub mod simulate;

pub use sensitivity::{EventJump, HybridSensitivity, Segment, sensitivities};
pub use simulate::{Cause, HybridSimulation, Transition, simulate};

/// A plant with modes, guards, resets and a mode rule (see the module docs).
///
/// Dimensions are fixed: `states()` states, `controls()` controls, `parameters()` parameters,
/// `guards()` guard components in every mode (a mode that needs fewer sets the others to a
/// positive constant) and `outputs()` quadrature outputs.
pub trait HybridPlant {
    /// The modes.
    type Mode: Copy + Eq + fmt::Debug;

    /// Number of states `n`.
    fn states(&self) -> usize;
    /// Number of controls.
    fn controls(&self) -> usize;
    /// Number of parameters.
    fn parameters(&self) -> usize;
    /// Number of guard components of every mode (at least 1).
    fn guards(&self) -> usize;

    /// Checks a parameter vector (length already checked); the default accepts any finite one.
    fn validate_parameters(&self, p: &[f64]) -> Result<(), HybridError> {
        match p.iter().position(|v| !v.is_finite()) {
            Some(index) => Err(HybridError::InvalidParameter {
                index,
                value: p[index],
                reason: "must be finite",
            }),
            None => Ok(()),
        }
    }

    /// The smooth field of `mode`: `dx = f_m(t, x, u, p)`; `dx` arrives filled with zeros.
    fn field<T: Scalar>(&self, mode: Self::Mode, t: f64, x: &[T], u: &[T], p: &[T], dx: &mut [T]);

    /// The guard components of `mode`, positive inside the mode; an event fires when one
    /// reaches zero.
    fn guard<T: Scalar>(&self, mode: Self::Mode, t: f64, x: &[T], u: &[T], p: &[T], g: &mut [T]);

    /// The reset `x⁺ = R(x⁻, p)` of an event from `from` to `to` (called with `from == to` for
    /// an event that keeps the mode); the identity by default.
    fn reset<T: Scalar>(
        &self,
        _from: Self::Mode,
        _to: Self::Mode,
        _t: f64,
        x: &[T],
        _p: &[T],
        out: &mut [T],
    ) {
        out.copy_from_slice(x);
    }

    /// The mode rule at an event: the mode after guard `guard` of `from` fired at `(t, x)` (the
    /// state before the reset).
    fn next_mode(
        &self,
        from: Self::Mode,
        guard: usize,
        t: f64,
        x: &[f64],
        u: &[f64],
        p: &[f64],
    ) -> Self::Mode;

    /// The mode rule at the start (`current = None`) and at a breakpoint of the control
    /// (`current = Some(mode before)`, `u` the value after the breakpoint).
    fn classify(
        &self,
        current: Option<Self::Mode>,
        t: f64,
        x: &[f64],
        u: &[f64],
        p: &[f64],
    ) -> Self::Mode;

    /// Number of quadrature outputs (work or energy integrals); none by default.
    fn outputs(&self) -> usize {
        0
    }

    /// The rates of the quadrature outputs in `mode` (`out` arrives filled with zeros).
    fn output_rates<T: Scalar>(
        &self,
        _mode: Self::Mode,
        _t: f64,
        _x: &[T],
        _u: &[T],
        _p: &[T],
        _out: &mut [T],
    ) {
    }

    /// For sensitivities: how `mode`, entered at a fixed time (at the start, or at a breakpoint
    /// of the control), treats perturbations of the state. `Some((from, guard))`: as the state
    /// event `guard` of mode `from` would (a stuck friction plant absorbs a kick of its slip
    /// velocity at once, as a stick does); `None` (the default): they pass unchanged.
    fn entry_event(
        &self,
        _mode: Self::Mode,
        _t: f64,
        _x: &[f64],
        _u: &[f64],
        _p: &[f64],
    ) -> Option<(Self::Mode, usize)> {
        None
    }
}

/// Options of the event-driven simulation and of the event sensitivities.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct HybridOptions {
    /// Integrator and tolerances (default: tsit45, `rtol = atol = 1e-10`, at most 100 000
    /// steps in total; `sensitivity_error_control` is used by the sensitivities only).
    pub integrator: IntegratorOptions,
    /// Times where the control may jump; the integration stops there and each piece evaluates
    /// the control only inside itself (its one-sided limits). Times outside `(t_start, t_end)`
    /// are ignored (default none).
    pub breakpoints: Vec<f64>,
    /// Length of the chattering window, positive and finite (default `1e-3`).
    pub event_window: f64,
    /// Most events allowed in any window of length [`Self::event_window`], at least 1
    /// (default 50).
    pub max_events_per_window: usize,
    /// Most applications of the mode rule at one event before it counts as a loop, at least 1
    /// (default 8).
    pub max_mode_changes: usize,
}

impl Default for HybridOptions {
    fn default() -> Self {
        Self {
            integrator: IntegratorOptions::default(),
            breakpoints: Vec::new(),
            event_window: 1e-3,
            max_events_per_window: 50,
            max_mode_changes: 8,
        }
    }
}

impl HybridOptions {
    /// Checks the options: [`HybridError::InvalidOption`], or [`HybridError::Integration`] for
    /// the integrator's.
    pub fn validate(&self) -> Result<(), HybridError> {
        self.integrator.validate()?;
        if !(self.event_window.is_finite() && self.event_window > 0.0) {
            return Err(HybridError::InvalidOption {
                name: "event_window",
                value: self.event_window.to_string(),
            });
        }
        if self.max_events_per_window == 0 {
            return Err(HybridError::InvalidOption {
                name: "max_events_per_window",
                value: "0".to_string(),
            });
        }
        if self.max_mode_changes == 0 {
            return Err(HybridError::InvalidOption {
                name: "max_mode_changes",
                value: "0".to_string(),
            });
        }
        if let Some(t) = self.breakpoints.iter().find(|t| !t.is_finite()) {
            return Err(HybridError::InvalidOption {
                name: "breakpoints",
                value: t.to_string(),
            });
        }
        Ok(())
    }
}

/// Failures of the hybrid layer (simulation, sensitivities, the friction functions on it).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum HybridError {
    /// A parameter is not finite or out of its range.
    #[error("invalid parameter #{index} = {value}: {reason}")]
    InvalidParameter {
        /// Its index in the parameter vector.
        index: usize,
        /// Its value.
        value: f64,
        /// What is required.
        reason: &'static str,
    },
    /// The friction levels of a friction plant are out of range (need `0 ≤ Fc ≤ Fs`, finite).
    #[error("invalid friction levels: Coulomb {coulomb}, stiction {stiction} (need 0 <= Fc <= Fs)")]
    InvalidFriction {
        /// `Fc(p)`.
        coulomb: f64,
        /// `Fs(p)`.
        stiction: f64,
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
    /// A plan's control could not be evaluated.
    #[error("the plan's control failed: {source}")]
    Plan {
        /// The pointwise failure.
        #[source]
        source: PmpError,
    },
    /// More than `max_events_per_window` events within `window` time units.
    #[error("chattering: {events} events within {window} time units at t = {time}")]
    Chattering {
        /// Time of the event that exceeded the budget.
        time: f64,
        /// Events in the window.
        events: usize,
        /// The window length.
        window: f64,
    },
    /// The mode rule did not settle on an admissible mode at an event.
    #[error("the mode rule did not settle after {changes} changes at t = {time}")]
    ModeLoop {
        /// Time of the event.
        time: f64,
        /// Applications of the rule.
        changes: usize,
    },
    /// An event's jump is not defined (a grazing event: the guard's rate vanishes).
    #[error("event at t = {time}: {source}")]
    Saltation {
        /// Time of the event.
        time: f64,
        /// The failure of the jump formulas.
        #[source]
        source: saltation::SaltationError,
    },
    /// A parameter index for the sensitivities is out of range or repeated.
    #[error("invalid sensitivity parameter index {index} (of {parameters} parameters, no repeats)")]
    InvalidParameterIndex {
        /// The index.
        index: usize,
        /// Number of parameters.
        parameters: usize,
    },
    /// The integrator failed (step size, step budget, non-finite values, solver failures).
    #[error(transparent)]
    Integration(#[from] IntegrationError),
}
