//! Forward sensitivities of the event-driven stick–slip plant of [`crate::cases::stick_slip`],
//! with the jump maps (saltation matrices) at its events.
//!
//! # What is computed
//!
//! For the real plant of test case II (exact Coulomb friction with stiction) and a control
//! `u(t)`, [`sensitivities`] returns the end state `x(t_end)` together with
//!
//! * `S = ∂x(t_end)/∂η`, the sensitivity with respect to the parameters `η` chosen by index
//!   (`wrt`, in the order of [`crate::cases::flexible_link::PARAMETER_NAMES`], `0` = `c`), and
//! * `Φ = ∂x(t_end)/∂x0`, the state transition matrix,
//!
//! and the same quantities just before and just after every mode switch, with the switching
//! time's own derivatives `∂τ/∂η` and `∂τ/∂x0`.
//!
//! # Method
//!
//! This is the generic [`crate::hybrid::sensitivity`] on the link's event-driven friction
//! plant ([`crate::friction::sensitivities`]): the mode history and switching times come from
//! [`stick_slip::simulate`] (run with the same options, so use tight tolerances). Between
//! switches and breakpoints of the control, the augmented state `y = [θm, θm', Γ, Γ', η_wrt…]`
//! (the chosen parameters as constant states) is integrated with the mode's vector field by
//! [`crate::integrate::integrate`], whose diffsol forward sensitivities give the segment's
//! transition matrix `∂y(b)/∂y(a)` (error-controlled like the state). Every Jacobian (`f_x`,
//! `f_η`, the guard's gradient and the reset's Jacobian) is taken by forward-mode AD of the
//! link's [`crate::friction::FrictionPlant`] dynamics; none is written by hand. The matrix
//! `Z = ∂y/∂(x0, η)`, `(4 + q) × (4 + q)`, is carried across the segments and jumps at every
//! switch by the saltation matrix
//!
//! ```text
//! Z⁺ = J Z⁻,   J = R + (f⁺ − R f⁻) ∇g / ġ⁻,   ġ⁻ = ∇g · f⁻ + ∂g/∂t,   ∂τ/∂(x0, η) = −∇g Z⁻ / ġ⁻,
//! ```
//!
//! where `g` is the switching function that fired, `f∓` the augmented fields (parameter rows
//! zero) of the modes before and after, evaluated at the states before and after the reset,
//! and `R = diag(1, 0, 1, 1, 1…)` the Jacobian of the reset `θm' := 0`. Since `∇g` is taken
//! with respect to the augmented state, `∂g/∂η` is included. Derivation: the perturbed solution
//! meets the surface at `τ + δτ`; until then it follows `f⁻`, while the nominal one already
//! follows `f⁺`, so `δx⁺ = R (S⁻ δη + f⁻ δτ) − f⁺ δτ`, with `δτ` from `g(x(τ + δτ)) = 0`.
//!
//! | switch | `g` | jump |
//! |---|---|---|
//! | [`EventKind::Stick`] (sliding `s` → stuck) | `θm'` | `S⁺ = S⁻ − [0, 1, 0, c]ᵀ S⁻_θm'` (the rate cancels) |
//! | [`EventKind::Reversal`] (`s` → `−s`) | `θm'` | `S⁺ = S⁻ + [0, 1, 0, c]ᵀ 2 s μr S⁻_θm' / (d − s μr)` |
//! | [`EventKind::Breakaway`] (stuck → `s`) | `μr ∓ d` | none: `f` is continuous there (`θm''⁺ = (k/(Jm n)) g = 0`), but `∂τ/∂η ≠ 0` |
//! | [`EventKind::Breakpoint`] (a switch at a breakpoint of the control, a fixed time) | — | `J = I`, or the stick map when the motor sticks there |
//!
//! (`d = u − Γ/(k n)` is the net drive, the link's holding force.) In the stuck mode
//! `θm' ≡ 0`, and the `θm'` row of `S` is exactly zero after a stick.
//!
//! The breakaway's `∂g/∂t = u'(τ)` is the one derivative not taken by AD (the control is a
//! plain closure): it is estimated by a five-point difference inside the control's piece
//! (relative error about `1e-12` for a smooth control). It only enters `∂τ/∂η` at
//! breakaways, not `S`, as the field is continuous there.
//!
//! # Differentiability
//!
//! * A motor *stuck* at `t_start` strictly inside the band: a kick `δ` of `θm'` is absorbed in
//!   a time `O(δ)` by a stick, so `Z(t_start)` is the stick map (`∂Γ'/∂θm'(0) = −c`: the link
//!   gives back the kick), the same for either sign of `δ`. [`EventSensitivity::initial_map`].
//! * A motor *at rest but sliding* at `t_start` (`θm' = 0`, `|d| > μr`): a kick against the
//!   direction of motion causes a reversal, one along it does not; `Φ`'s `θm'` column is the
//!   derivative for kicks along the motion.
//! * A grazing switch (`ġ⁻ = 0`) has no derivative: the error is
//!   [`IntegrationError::NonFinite`] at its time. Near-grazing switches give large but finite
//!   sensitivities; [`EventJump::rate`] shows how close.
//! * Events that do not change the mode (a tangential touch of `θm' = 0`) do not appear in the
//!   simulator's switch list; `S` is continuous across them in the limit.
//!
//! [`IntegrationError::NonFinite`]: crate::integrate::IntegrationError::NonFinite
//!
//! ```
//! use desens::cases::event_sensitivity::{self, EventKind};
//! use desens::cases::flexible_link::FlexibleLink;
//! use desens::cases::stick_slip::StickSlipOptions;
//! use desens::integrate::IntegratorOptions;
//! use desens::plant::Plant;
//!
//! // A forward slide against u = -2 that reverses at θm' = 0.
//! let p = FlexibleLink::default().nominal_parameters();
//! let options = StickSlipOptions {
//!     integrator: IntegratorOptions { rtol: 1e-12, atol: 1e-12, ..Default::default() },
//!     ..Default::default()
//! };
//! let result = event_sensitivity::sensitivities(&p, &[0.0, 3.0, 0.0, 0.0], 0.0, 1.0, |_| -2.0, &[0], &options)?;
//! assert_eq!(result.events[0].kind, EventKind::Reversal);
//! let dx_dc = &result.sensitivity; // 4 × 1
//! assert!(dx_dc.iter().all(|v| v.is_finite()));
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use nalgebra::{DMatrix, DVector};

use crate::cases::flexible_link::PARAMETER_NAMES;
use crate::cases::stick_slip::{
    self, Link, Mode, StickSlipError, StickSlipOptions, StickSlipSimulation,
};
use crate::hybrid::Cause;
use crate::integrate::WorkCounters;

/// Plant states `[θm, θm', Γ, Γ']`.
const STATES: usize = 4;

/// What kind of switch an event is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum EventKind {
    /// Sliding → stuck at `θm' = 0` with the net drive inside the band.
    Stick,
    /// Sliding in one direction → the other at `θm' = 0`.
    Reversal,
    /// Stuck → sliding where the net drive crosses `±μr`.
    Breakaway,
    /// A switch at a breakpoint of the control (a fixed time, not a state event).
    Breakpoint,
}

impl EventKind {
    /// The kind of a friction plant's transition.
    pub fn of(cause: Cause, from: Mode, to: Mode) -> EventKind {
        match (cause, from, to) {
            (Cause::Breakpoint, _, _) => EventKind::Breakpoint,
            (_, Mode::Stuck, _) => EventKind::Breakaway,
            (_, _, Mode::Stuck) => EventKind::Stick,
            _ => EventKind::Reversal,
        }
    }
}

/// One switch with the sensitivities on both sides.
#[derive(Clone, Debug)]
pub struct EventJump {
    /// Switching time `τ`.
    pub time: f64,
    /// The mode before.
    pub from: Mode,
    /// The mode after.
    pub to: Mode,
    /// The kind of switch.
    pub kind: EventKind,
    /// `x(τ⁻)` from the variational integration.
    pub state_before: DVector<f64>,
    /// `x(τ⁺)` (after the reset `θm' := 0`).
    pub state_after: DVector<f64>,
    /// The switching function at `x(τ⁻)` (zero up to the tolerances; 0 at breakpoints): how
    /// well the variational integration meets the simulator's event.
    pub switching_value: f64,
    /// `ġ⁻ = ∇g·f⁻ + ∂g/∂t`, the crossing rate (`None` at breakpoints).
    pub rate: Option<f64>,
    /// The jump map `J` of the augmented sensitivity, `(4 + q) × (4 + q)`: `Z⁺ = J Z⁻`.
    pub saltation: DMatrix<f64>,
    /// `∂x/∂η` just before (`4 × q`).
    pub sensitivity_before: DMatrix<f64>,
    /// `∂x/∂η` just after (`4 × q`).
    pub sensitivity_after: DMatrix<f64>,
    /// `∂x/∂x0` just before (`4 × 4`).
    pub transition_before: DMatrix<f64>,
    /// `∂x/∂x0` just after (`4 × 4`).
    pub transition_after: DMatrix<f64>,
    /// `∂τ/∂η` (length `q`; zero at breakpoints).
    pub time_sensitivity: DVector<f64>,
    /// `∂τ/∂x0` (length 4; zero at breakpoints).
    pub time_transition: DVector<f64>,
}

/// A smooth piece of the flow between two switches or breakpoints.
#[derive(Clone, Debug)]
pub struct Segment {
    /// Start.
    pub start: f64,
    /// End.
    pub end: f64,
    /// The mode on it.
    pub mode: Mode,
    /// `∂y(end)/∂y(start)` of the augmented state, `(4 + q) × (4 + q)`.
    pub transition: DMatrix<f64>,
}

/// The result of [`sensitivities`].
#[derive(Clone, Debug)]
pub struct EventSensitivity {
    /// The event-driven simulation (dense state trajectory, mode history, event count).
    pub simulation: StickSlipSimulation,
    /// The parameter indices of the columns of [`Self::sensitivity`].
    pub wrt: Vec<usize>,
    /// `x(t_end)` from the variational integration (agrees with the simulation's final state to
    /// the tolerances).
    pub final_state: DVector<f64>,
    /// `∂x(t_end)/∂η`, `4 × q`.
    pub sensitivity: DMatrix<f64>,
    /// `∂x(t_end)/∂x0`, `4 × 4`.
    pub transition: DMatrix<f64>,
    /// Every switch in time order, with its jump.
    pub events: Vec<EventJump>,
    /// The smooth pieces, in time order.
    pub segments: Vec<Segment>,
    /// `Z(t_start)`: the identity, or the stick map for a motor stuck at `t_start`.
    pub initial_map: DMatrix<f64>,
    /// Work of the variational integrations (the simulation's is in its own counters).
    pub counters: WorkCounters,
}

impl EventSensitivity {
    /// `Z(t_end) = ∂y(t_end)/∂(x0, η)` with every event's jump replaced by the identity, i.e.
    /// with `S` continuous across the switches: what one gets by ignoring the saltation. For
    /// diagnostics only.
    pub fn augmented_without_jumps(&self) -> DMatrix<f64> {
        self.segments
            .iter()
            .fold(self.initial_map.clone(), |z, s| &s.transition * z)
    }

    /// `∂x(t_end)/∂η` without the jumps (see [`Self::augmented_without_jumps`]), `4 × q`.
    pub fn sensitivity_without_jumps(&self) -> DMatrix<f64> {
        let z = self.augmented_without_jumps();
        let q = self.wrt.len();
        z.view((0, STATES), (STATES, q)).into_owned()
    }

    /// `∂x(t_end)/∂x0` without the jumps, `4 × 4`.
    pub fn transition_without_jumps(&self) -> DMatrix<f64> {
        self.augmented_without_jumps()
            .view((0, 0), (STATES, STATES))
            .into_owned()
    }
}

/// Checks the parameter indices: each below 8, no repeats.
fn check_wrt(wrt: &[usize]) -> Result<(), StickSlipError> {
    let bad = wrt
        .iter()
        .enumerate()
        .any(|(k, &i)| i >= PARAMETER_NAMES.len() || wrt[..k].contains(&i));
    if bad {
        return Err(StickSlipError::InvalidOption {
            name: "wrt",
            value: format!("{wrt:?}"),
        });
    }
    Ok(())
}

/// Forward sensitivities of the event-driven flow of [`stick_slip::simulate`] (same
/// arguments) with respect to the parameters with the indices `wrt` (`0` = `c`, in the order
/// of [`PARAMETER_NAMES`]) and to the initial state, with the jumps at the switches (see the
/// module docs).
///
/// `options` serve both the simulation and the variational integration of each segment
/// (method, tolerances, `sensitivity_error_control`; `max_steps` applies per segment): use
/// tight tolerances, as the switching times are taken from the simulation.
///
/// Errors: everything [`stick_slip::simulate`] reports, [`StickSlipError::InvalidOption`]
/// (`"wrt"`) for an index out of range or repeated, and [`IntegrationError::NonFinite`] (as
/// [`StickSlipError::Integration`]) at a grazing switch, where the flow has no derivative.
///
/// [`IntegrationError::NonFinite`]: crate::integrate::IntegrationError::NonFinite
pub fn sensitivities<U: Fn(f64) -> f64>(
    parameters: &[f64],
    x0: &[f64],
    t_start: f64,
    t_end: f64,
    control: U,
    wrt: &[usize],
    options: &StickSlipOptions,
) -> Result<EventSensitivity, StickSlipError> {
    check_wrt(wrt)?;
    stick_slip::check_parameters(parameters)?;
    let result = crate::friction::sensitivities(
        &Link,
        parameters,
        x0,
        t_start,
        t_end,
        |t, u| u[0] = control(t),
        wrt,
        options,
    )?;
    let events = result
        .events
        .into_iter()
        .map(|e| EventJump {
            time: e.time,
            from: e.from,
            to: e.to,
            kind: EventKind::of(e.cause, e.from, e.to),
            state_before: e.state_before,
            state_after: e.state_after,
            switching_value: e.guard_value,
            rate: e.rate,
            saltation: e.saltation,
            sensitivity_before: e.sensitivity_before,
            sensitivity_after: e.sensitivity_after,
            transition_before: e.transition_before,
            transition_after: e.transition_after,
            time_sensitivity: e.time_sensitivity,
            time_transition: e.time_transition,
        })
        .collect();
    let segments = result
        .segments
        .into_iter()
        .map(|s| Segment {
            start: s.start,
            end: s.end,
            mode: s.mode,
            transition: s.transition,
        })
        .collect();
    Ok(EventSensitivity {
        simulation: StickSlipSimulation::from_generic(result.simulation, parameters),
        wrt: result.wrt,
        final_state: result.final_state,
        sensitivity: result.sensitivity,
        transition: result.transition,
        events,
        segments,
        initial_map: result.initial_map,
        counters: result.counters,
    })
}
