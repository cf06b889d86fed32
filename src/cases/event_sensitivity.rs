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
//! The mode history and switching times come from [`stick_slip::simulate`] (run with the same
//! options, so use tight tolerances). Between switches and breakpoints of the control, the
//! augmented state `y = [θm, θm', Γ, Γ', η_wrt…]` (the chosen parameters as constant states)
//! is integrated with the mode's vector field — [`Friction::Sliding`] with the mode's sign, or
//! [`Friction::Held`] — by [`crate::integrate::integrate`], whose diffsol forward sensitivities
//! give the segment's transition matrix `∂y(b)/∂y(a)` (error-controlled like the state). Every
//! Jacobian (`f_x`, `f_η` and the switching function's gradient) is taken by forward-mode AD
//! of [`FlexibleLink`]'s [`Plant::dynamics`]; none is written by hand. The matrix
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
//! | [`EventKind::Breakaway`] (stuck → `s`) | `u(t) − Γ/(k n) − s μr` | none: `f` is continuous there (`θm''⁺ = (k/(Jm n)) g = 0`), but `∂τ/∂η ≠ 0` |
//! | [`EventKind::Breakpoint`] (a switch at a breakpoint of the control, a fixed time) | — | `J = I`, or the stick map when the motor sticks there |
//!
//! (`d = u − Γ/(k n)` is the net drive.) In the stuck mode `θm' ≡ 0`, and the `θm'` row of `S`
//! is exactly zero after a stick. The stuck field [`Friction::Held`] has `θm'` as the rate of
//! `θm`; with that row zero it gives the same variational equations as the simulator's frozen
//! field.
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

use std::cell::Cell;

use nalgebra::{DMatrix, DVector};
use num_dual::Dual;

use crate::cases::flexible_link::{FlexibleLink, Friction, PARAMETER_NAMES};
use crate::cases::stick_slip::{
    self, Mode, ModeSwitch, StickSlipError, StickSlipOptions, StickSlipSimulation,
};
use crate::integrate::{IntegrationError, VectorField, WorkCounters, integrate};
use crate::plant::{Plant, Scalar};

/// Plant states `[θm, θm', Γ, Γ']`.
const STATES: usize = 4;
/// Largest augmented dimension (every parameter chosen).
const MAX_DIMENSION: usize = STATES + PARAMETER_NAMES.len();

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

/// The friction model of a mode.
fn friction(mode: Mode) -> Friction {
    match mode {
        Mode::Stuck => Friction::Held,
        m => Friction::Sliding { sign: m.sign() },
    }
}

/// What the fields share: parameters, the chosen ones, the control.
struct Context<'a, U: Fn(f64) -> f64> {
    parameters: &'a [f64],
    wrt: &'a [usize],
    control: &'a U,
    first_bad_control: Cell<Option<f64>>,
}

impl<U: Fn(f64) -> f64> Context<'_, U> {
    fn dimension(&self) -> usize {
        STATES + self.wrt.len()
    }

    /// `u(t)` evaluated strictly inside the control piece `(a, b)`, as the simulator does.
    fn u(&self, piece: (f64, f64), t: f64) -> f64 {
        let (a, b) = piece;
        let te = if t <= a {
            a.next_up().min(b)
        } else if t >= b {
            b.next_down().max(a)
        } else {
            t
        };
        let u = (self.control)(te);
        if !u.is_finite() && self.first_bad_control.get().is_none() {
            self.first_bad_control.set(Some(t));
        }
        u
    }

    /// `u'(t)` by a five-point difference inside the piece `(a, b)` (central where it fits,
    /// one-sided near the ends).
    fn control_rate(&self, piece: (f64, f64), t: f64) -> f64 {
        let (a, b) = piece;
        let h = (1e-3 * t.abs().max(1.0)).min((b - a) / 8.0);
        if h.is_nan() || h <= 0.0 {
            return 0.0;
        }
        let u = |s: f64| self.u(piece, s);
        if t - 2.0 * h >= a && t + 2.0 * h <= b {
            (u(t - 2.0 * h) - 8.0 * u(t - h) + 8.0 * u(t + h) - u(t + 2.0 * h)) / (12.0 * h)
        } else {
            // one-sided, into the longer side (which has room for 4 h)
            let k = if b - t >= t - a { h } else { -h };
            (-25.0 * u(t) + 48.0 * u(t + k) - 36.0 * u(t + 2.0 * k) + 16.0 * u(t + 3.0 * k)
                - 3.0 * u(t + 4.0 * k))
                / (12.0 * k)
        }
    }

    /// The parameter vector with the chosen entries taken from the augmented state.
    fn parameters_of<T: Scalar>(&self, y: &[T]) -> [T; PARAMETER_NAMES.len()] {
        let mut p = [T::from(0.0); PARAMETER_NAMES.len()];
        for (pi, &v) in p.iter_mut().zip(self.parameters) {
            *pi = T::from(v);
        }
        for (j, &i) in self.wrt.iter().enumerate() {
            p[i] = y[STATES + j];
        }
        p
    }

    /// The augmented field of `mode` (parameter rows zero) with the control value `u`.
    fn field<T: Scalar>(&self, mode: Mode, t: f64, u: f64, y: &[T], dy: &mut [T]) {
        let p = self.parameters_of(y);
        dy.fill(T::from(0.0));
        FlexibleLink::new(friction(mode)).dynamics(
            t,
            &y[..STATES],
            &[T::from(u)],
            &p,
            &mut dy[..STATES],
        );
    }

    /// The switching function of `kind` (`exit` is the breakaway direction's sign).
    fn switching<T: Scalar>(&self, kind: EventKind, exit: f64, u: f64, y: &[T]) -> T {
        match kind {
            EventKind::Breakaway => {
                let p = self.parameters_of(y);
                // g = d - s μr with the net drive d = u - Γ/(k n)
                T::from(u) - y[2] / (p[5] * p[6]) - p[1] * exit
            }
            _ => y[1],
        }
    }

    /// `∇g` of the switching function by forward AD, over the augmented state.
    fn switching_gradient(&self, kind: EventKind, exit: f64, u: f64, y: &[f64]) -> DVector<f64> {
        let n = self.dimension();
        DVector::from_fn(n, |k, _| {
            let mut yd = [Dual::from_re(0.0); MAX_DIMENSION];
            for (i, (d, &v)) in yd.iter_mut().zip(y).enumerate() {
                *d = Dual::new(v, if i == k { 1.0 } else { 0.0 });
            }
            self.switching(kind, exit, u, &yd[..n]).eps
        })
    }

    /// The augmented field of `mode` at `(t, y)` as a vector.
    fn field_vector(&self, mode: Mode, piece: (f64, f64), t: f64, y: &[f64]) -> DVector<f64> {
        let mut dy = [0.0; MAX_DIMENSION];
        let n = self.dimension();
        self.field(mode, t, self.u(piece, t), y, &mut dy[..n]);
        DVector::from_column_slice(&dy[..n])
    }

    /// The jump map of a state event at `(t, y⁻)`: `(J, ∂τ/∂y row, ġ⁻, g(y⁻), y⁺)`.
    fn state_jump(
        &self,
        kind: EventKind,
        from: Mode,
        to: Mode,
        piece: (f64, f64),
        t: f64,
        y_minus: &[f64],
    ) -> Result<StateJump, StickSlipError> {
        let n = self.dimension();
        let u = self.u(piece, t);
        let exit = to.sign();
        let mut y_plus = y_minus.to_vec();
        y_plus[1] = 0.0;
        let f_minus = self.field_vector(from, piece, t, y_minus);
        let f_plus = self.field_vector(to, piece, t, &y_plus);
        let gradient = self.switching_gradient(kind, exit, u, y_minus);
        let value = self.switching(kind, exit, u, y_minus);
        let g_t = if kind == EventKind::Breakaway {
            self.control_rate(piece, t)
        } else {
            0.0
        };
        let rate = gradient.dot(&f_minus) + g_t;
        if !(rate.is_finite() && rate != 0.0) {
            // a grazing switch: the flow has no derivative here
            return Err(IntegrationError::NonFinite { time: t }.into());
        }
        let mut reset = DMatrix::identity(n, n);
        reset[(1, 1)] = 0.0;
        let jump_field = &f_plus - &reset * &f_minus;
        let map = &reset + &jump_field * gradient.transpose() / rate;
        let time_row = -gradient / rate;
        if !(map.iter().all(|v| v.is_finite()) && time_row.iter().all(|v| v.is_finite())) {
            return Err(IntegrationError::NonFinite { time: t }.into());
        }
        Ok(StateJump {
            map,
            time_row,
            rate,
            value,
            y_plus,
        })
    }
}

/// The outcome of [`Context::state_jump`].
struct StateJump {
    map: DMatrix<f64>,
    time_row: DVector<f64>,
    rate: f64,
    value: f64,
    y_plus: Vec<f64>,
}

/// One mode's augmented field on one control piece, for the integrator.
struct SegmentField<'c, 'a, U: Fn(f64) -> f64> {
    context: &'c Context<'a, U>,
    mode: Mode,
    piece: (f64, f64),
}

impl<U: Fn(f64) -> f64> VectorField for SegmentField<'_, '_, U> {
    fn dimension(&self) -> usize {
        self.context.dimension()
    }

    fn rhs(&self, t: f64, y: &[f64], dy: &mut [f64]) {
        let u = self.context.u(self.piece, t);
        self.context.field(self.mode, t, u, y, dy);
    }

    fn jacobian_vector(&self, t: f64, y: &[f64], v: &[f64], jv: &mut [f64]) {
        let n = self.context.dimension();
        let u = self.context.u(self.piece, t);
        let mut yd = [Dual::from_re(0.0); MAX_DIMENSION];
        for ((d, &a), &b) in yd.iter_mut().zip(y).zip(v) {
            *d = Dual::new(a, b);
        }
        let mut out = [Dual::from_re(0.0); MAX_DIMENSION];
        self.context.field(self.mode, t, u, &yd[..n], &mut out[..n]);
        for (j, o) in jv.iter_mut().zip(&out[..n]) {
            *j = o.eps;
        }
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

/// Integrates one segment: `(y(b), ∂y(b)/∂y(a), counters)`.
fn integrate_segment<U: Fn(f64) -> f64>(
    field: &SegmentField<'_, '_, U>,
    a: f64,
    b: f64,
    y: &[f64],
    options: &StickSlipOptions,
) -> Result<(Vec<f64>, DMatrix<f64>, WorkCounters), StickSlipError> {
    let n = y.len();
    let identity = DMatrix::identity(n, n);
    match integrate(field, a, b, y, Some(&identity), false, &options.integrator) {
        Ok(flow) => {
            let transition = flow
                .sensitivity
                .ok_or(IntegrationError::NonFinite { time: b })?;
            Ok((flow.y_end.as_slice().to_vec(), transition, flow.counters))
        }
        Err(IntegrationError::InvalidInterval { .. }) if b > a => {
            // Too short for the solver (a switch right after another): one Euler step, whose
            // error is O((b - a)²) at a length diffsol cannot resolve.
            let h = b - a;
            let mut dy = vec![0.0; n];
            field.rhs(a, y, &mut dy);
            let y_end: Vec<f64> = y.iter().zip(&dy).map(|(v, d)| v + h * d).collect();
            let mut transition = identity;
            let mut column = vec![0.0; n];
            for k in 0..n {
                let mut e = vec![0.0; n];
                e[k] = 1.0;
                field.jacobian_vector(a, y, &e, &mut column);
                for (i, c) in column.iter().enumerate() {
                    transition[(i, k)] += h * c;
                }
            }
            if !(y_end.iter().all(|v| v.is_finite()) && transition.iter().all(|v| v.is_finite())) {
                return Err(IntegrationError::NonFinite { time: a }.into());
            }
            let counters = WorkCounters {
                steps: 1,
                rhs_evaluations: 1,
                jacobian_evaluations: n,
            };
            Ok((y_end, transition, counters))
        }
        Err(e) => Err(e.into()),
    }
}

/// A boundary of the smooth pieces.
struct Stop {
    time: f64,
    /// A breakpoint of the control is here.
    breakpoint: bool,
    /// The simulator's switch here.
    switch: Option<ModeSwitch>,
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
    let simulation = stick_slip::simulate(parameters, x0, t_start, t_end, &control, options)?;
    let context = Context {
        parameters,
        wrt,
        control: &control,
        first_bad_control: Cell::new(None),
    };
    let result = run(&context, simulation, x0, t_start, t_end, options);
    if let Some(time) = context.first_bad_control.get() {
        return Err(StickSlipError::NonFiniteControl { time });
    }
    result
}

/// The segment-by-segment integration with the jumps.
fn run<U: Fn(f64) -> f64>(
    context: &Context<'_, U>,
    simulation: StickSlipSimulation,
    x0: &[f64],
    t_start: f64,
    t_end: f64,
    options: &StickSlipOptions,
) -> Result<EventSensitivity, StickSlipError> {
    let n = context.dimension();
    let q = context.wrt.len();

    // The boundaries: breakpoints (as the simulator filters them), switches, and t_end.
    let mut breakpoints: Vec<f64> = options
        .breakpoints
        .iter()
        .copied()
        .filter(|&t| t > t_start && t < t_end)
        .collect();
    breakpoints.sort_by(f64::total_cmp);
    breakpoints.dedup();
    let mut stops: Vec<Stop> = breakpoints
        .iter()
        .map(|&time| Stop {
            time,
            breakpoint: true,
            switch: None,
        })
        .collect();
    for s in &simulation.switches {
        if let Some(stop) = stops
            .iter_mut()
            .find(|stop| stop.breakpoint && stop.switch.is_none() && stop.time == s.time)
        {
            stop.switch = Some(*s);
        } else {
            stops.push(Stop {
                time: s.time,
                breakpoint: false,
                switch: Some(*s),
            });
        }
    }
    // stable: a breakpoint sorts before a state event at the same time
    stops.sort_by(|a, b| a.time.total_cmp(&b.time));
    stops.push(Stop {
        time: t_end,
        breakpoint: false,
        switch: None,
    });

    let piece_end = |after: f64| {
        breakpoints
            .iter()
            .copied()
            .find(|&b| b > after)
            .unwrap_or(t_end)
    };
    let mut piece = (t_start, piece_end(t_start));
    let mut mode = simulation.initial_mode;
    let mut y: Vec<f64> = x0.to_vec();
    y.extend(context.wrt.iter().map(|&i| context.parameters[i]));

    // Z(t_start): for a motor held at the start, the stick map (a kick of θm' is absorbed at
    // once), seen from the sliding mode that decelerates.
    let initial_map = if mode == Mode::Stuck {
        let u = context.u(piece, t_start);
        let p = context.parameters;
        let drive = u - y[2] / (p[5] * p[6]);
        let from = if drive >= 0.0 {
            Mode::SlidingBackward
        } else {
            Mode::SlidingForward
        };
        context
            .state_jump(EventKind::Stick, from, Mode::Stuck, piece, t_start, &y)?
            .map
    } else {
        DMatrix::identity(n, n)
    };
    let mut z = initial_map.clone();
    let mut t = t_start;
    let mut events = Vec::new();
    let mut segments = Vec::new();
    let mut counters = WorkCounters::default();
    let top = |z: &DMatrix<f64>| {
        (
            z.view((0, STATES), (STATES, q)).into_owned(),
            z.view((0, 0), (STATES, STATES)).into_owned(),
        )
    };

    for stop in &stops {
        if stop.time > t {
            let field = SegmentField {
                context,
                mode,
                piece,
            };
            let (y_end, transition, work) = integrate_segment(&field, t, stop.time, &y, options)?;
            counters.add(&work);
            z = &transition * &z;
            segments.push(Segment {
                start: t,
                end: stop.time,
                mode,
                transition,
            });
            y = y_end;
            t = stop.time;
        }
        let Some(switch) = stop.switch else {
            if stop.breakpoint {
                piece = (stop.time, piece_end(stop.time));
            }
            continue;
        };
        let from = switch.from;
        let to = switch.to;
        let (sensitivity_before, transition_before) = top(&z);
        let state_before = DVector::from_column_slice(&y[..STATES]);
        let (kind, map, time_row, rate, value) = if stop.breakpoint {
            // the control jumps at a fixed time; u⁺ is the next piece's
            piece = (stop.time, piece_end(stop.time));
            if to == Mode::Stuck && from != Mode::Stuck {
                let jump = context.state_jump(EventKind::Stick, from, to, piece, t, &y)?;
                y = jump.y_plus;
                (
                    EventKind::Breakpoint,
                    jump.map,
                    DVector::zeros(n),
                    None,
                    0.0,
                )
            } else {
                (
                    EventKind::Breakpoint,
                    DMatrix::identity(n, n),
                    DVector::zeros(n),
                    None,
                    0.0,
                )
            }
        } else {
            let kind = match (from, to) {
                (Mode::Stuck, _) => EventKind::Breakaway,
                (_, Mode::Stuck) => EventKind::Stick,
                _ => EventKind::Reversal,
            };
            let jump = context.state_jump(kind, from, to, piece, t, &y)?;
            y = jump.y_plus;
            (kind, jump.map, jump.time_row, Some(jump.rate), jump.value)
        };
        // ∂τ/∂(x0, η) = ∂τ/∂y · Z⁻
        let time_derivative = z.tr_mul(&time_row);
        z = &map * &z;
        let (sensitivity_after, transition_after) = top(&z);
        events.push(EventJump {
            time: t,
            from,
            to,
            kind,
            state_before,
            state_after: DVector::from_column_slice(&y[..STATES]),
            switching_value: value,
            rate,
            saltation: map,
            sensitivity_before,
            sensitivity_after,
            transition_before,
            transition_after,
            time_sensitivity: time_derivative.rows(STATES, q).into_owned(),
            time_transition: time_derivative.rows(0, STATES).into_owned(),
        });
        mode = to;
    }

    let (sensitivity, transition) = top(&z);
    Ok(EventSensitivity {
        simulation,
        wrt: context.wrt.to_vec(),
        final_state: DVector::from_column_slice(&y[..STATES]),
        sensitivity,
        transition,
        events,
        segments,
        initial_map,
        counters,
    })
}
