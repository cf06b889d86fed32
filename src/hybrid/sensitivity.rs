//! Forward sensitivities of a [`HybridPlant`]'s event-driven flow, through the jumps.
//!
//! # What is computed
//!
//! For a control `u(t)`, [`sensitivities`] returns the end state `x(t_end)` with
//! `S = ∂x(t_end)/∂η` (the parameters chosen by index, `wrt`) and `Φ = ∂x(t_end)/∂x0`, and the
//! same quantities just before and after every event, with the event time's derivatives
//! `∂τ/∂η` and `∂τ/∂x0`.
//!
//! # Method
//!
//! The mode history and event times come from [`simulate`](super::simulate()) (run with the
//! same options, so use tight tolerances). Between events and breakpoints the augmented state
//! `y = [x, η_wrt]` (the chosen parameters as constant states) is integrated with the mode's
//! field by [`crate::integrate::integrate`], whose diffsol forward sensitivities give the
//! segment's transition matrix `∂y(b)/∂y(a)`. The matrix `Z = ∂y/∂(x0, η)`, `(n + q) × (n + q)`,
//! is carried across the segments and jumps at every event by the saltation matrix of
//! [`super::saltation`]:
//!
//! ```text
//! Z⁺ = Ξ Z⁻,   Ξ = R_y + (f⁺ − R_y f⁻) ∇gᵀ / ġ⁻,   ġ⁻ = ∇g · f⁻ + g_t,   ∂τ/∂(x0, η) = −∇gᵀ Z⁻ / ġ⁻,
//! ```
//!
//! where `g` is the guard component that fired, `f∓` the augmented fields (parameter rows
//! zero) of the modes before and after at the states before and after the reset, and `R_y` the
//! reset's Jacobian. Since `∇g` and `R_y` are taken over the augmented state, `∂g/∂η` and
//! `∂R/∂η` are included. Every Jacobian (field, guard, reset) is taken by forward-mode AD of the
//! plant's generic code; none is written by hand. The guard's time rate `g_t` (explicit, and
//! through `u(t)`, a plain closure) is the one derivative taken by a five-point difference in
//! `t` at fixed `x`, inside the control's piece (relative error about `1e-12` for a smooth
//! control).
//!
//! At a switch at a breakpoint of the control (a fixed time), `Z⁺ = R_y Z⁻`, unless the mode
//! entered says with [`HybridPlant::entry_event`] that it absorbs perturbations like a state
//! event (a stuck friction plant); the same rule gives `Z(t_start)`
//! ([`HybridSensitivity::initial_map`]). Events that neither change the mode nor the state (a
//! tangential touch of a guard) are skipped: `S` is continuous across them in the limit.
//!
//! A grazing event (`ġ⁻ = 0`) has no derivative: [`HybridError::Saltation`] at its time.

use std::cell::{Cell, RefCell};

use nalgebra::{DMatrix, DVector};
use num_dual::Dual;

use super::saltation::EventJacobians;
use super::simulate::{Cause, HybridSimulation, check_inputs, simulate};
use super::{HybridError, HybridOptions, HybridPlant};
use crate::integrate::{IntegrationError, VectorField, WorkCounters, integrate};
use crate::plant::Scalar;

/// One event with the sensitivities on both sides.
#[derive(Clone, Debug)]
pub struct EventJump<M> {
    /// Event time `τ`.
    pub time: f64,
    /// The mode before.
    pub from: M,
    /// The mode after.
    pub to: M,
    /// What caused it.
    pub cause: Cause,
    /// `x(τ⁻)` from the variational integration.
    pub state_before: DVector<f64>,
    /// `x(τ⁺)` (after the reset).
    pub state_after: DVector<f64>,
    /// The guard at `x(τ⁻)` (zero up to the tolerances; 0 at breakpoints): how well the
    /// variational integration meets the simulator's event.
    pub guard_value: f64,
    /// `ġ⁻ = ∇g·f⁻ + g_t`, the crossing rate (`None` at breakpoints).
    pub rate: Option<f64>,
    /// The jump map of the augmented sensitivity, `(n + q) × (n + q)`: `Z⁺ = Ξ Z⁻`.
    pub saltation: DMatrix<f64>,
    /// `∂x/∂η` just before (`n × q`).
    pub sensitivity_before: DMatrix<f64>,
    /// `∂x/∂η` just after (`n × q`).
    pub sensitivity_after: DMatrix<f64>,
    /// `∂x/∂x0` just before (`n × n`).
    pub transition_before: DMatrix<f64>,
    /// `∂x/∂x0` just after (`n × n`).
    pub transition_after: DMatrix<f64>,
    /// `∂τ/∂η` (length `q`; zero at breakpoints).
    pub time_sensitivity: DVector<f64>,
    /// `∂τ/∂x0` (length `n`; zero at breakpoints).
    pub time_transition: DVector<f64>,
}

/// A smooth piece of the flow between two events or breakpoints.
#[derive(Clone, Debug)]
pub struct Segment<M> {
    /// Start.
    pub start: f64,
    /// End.
    pub end: f64,
    /// The mode on it.
    pub mode: M,
    /// `∂y(end)/∂y(start)` of the augmented state, `(n + q) × (n + q)`.
    pub transition: DMatrix<f64>,
}

/// The result of [`sensitivities`].
#[derive(Clone, Debug)]
pub struct HybridSensitivity<M> {
    /// The event-driven simulation (dense trajectory, mode history, event count).
    pub simulation: HybridSimulation<M>,
    /// The parameter indices of the columns of [`Self::sensitivity`].
    pub wrt: Vec<usize>,
    /// `x(t_end)` from the variational integration (agrees with the simulation's final state to
    /// the tolerances).
    pub final_state: DVector<f64>,
    /// `∂x(t_end)/∂η`, `n × q`.
    pub sensitivity: DMatrix<f64>,
    /// `∂x(t_end)/∂x0`, `n × n`.
    pub transition: DMatrix<f64>,
    /// Every jump in time order.
    pub events: Vec<EventJump<M>>,
    /// The smooth pieces, in time order.
    pub segments: Vec<Segment<M>>,
    /// `Z(t_start)`: the identity, or the entry map of the initial mode.
    pub initial_map: DMatrix<f64>,
    /// Work of the variational integrations (the simulation's is in its own counters).
    pub counters: WorkCounters,
}

impl<M> HybridSensitivity<M> {
    fn states(&self) -> usize {
        self.transition.nrows()
    }

    /// `Z(t_end)` with every jump replaced by the identity (`S` continuous across the events):
    /// what one gets by ignoring the saltation. For diagnostics only.
    pub fn augmented_without_jumps(&self) -> DMatrix<f64> {
        self.segments
            .iter()
            .fold(self.initial_map.clone(), |z, s| &s.transition * z)
    }

    /// `∂x(t_end)/∂η` without the jumps (see [`Self::augmented_without_jumps`]), `n × q`.
    pub fn sensitivity_without_jumps(&self) -> DMatrix<f64> {
        let n = self.states();
        let z = self.augmented_without_jumps();
        z.view((0, n), (n, self.wrt.len())).into_owned()
    }

    /// `∂x(t_end)/∂x0` without the jumps, `n × n`.
    pub fn transition_without_jumps(&self) -> DMatrix<f64> {
        let n = self.states();
        self.augmented_without_jumps()
            .view((0, 0), (n, n))
            .into_owned()
    }
}

/// AD scratch (no allocation in the field's hot loop).
struct Scratch {
    p: Vec<Dual<f64>>,
    y: Vec<Dual<f64>>,
    out: Vec<Dual<f64>>,
    u: Vec<Dual<f64>>,
    pf: Vec<f64>,
}

/// What the fields share: the plant, parameters, the chosen ones, the control.
struct Context<'a, P, C> {
    plant: &'a P,
    parameters: &'a [f64],
    wrt: &'a [usize],
    control: &'a C,
    u: RefCell<Vec<f64>>,
    scratch: RefCell<Scratch>,
    first_bad_control: Cell<Option<f64>>,
}

impl<P: HybridPlant, C: Fn(f64, &mut [f64])> Context<'_, P, C> {
    fn states(&self) -> usize {
        self.plant.states()
    }

    fn dimension(&self) -> usize {
        self.plant.states() + self.wrt.len()
    }

    /// `u(t)` evaluated strictly inside the control piece `(a, b)`, as the simulator does.
    fn eval_u(&self, piece: (f64, f64), t: f64) -> Vec<f64> {
        let mut u = self.u.borrow_mut();
        self.fill_u(piece, t, &mut u);
        u.clone()
    }

    fn fill_u(&self, piece: (f64, f64), t: f64, u: &mut [f64]) {
        let (a, b) = piece;
        let te = if t <= a {
            a.next_up().min(b)
        } else if t >= b {
            b.next_down().max(a)
        } else {
            t
        };
        u.fill(0.0);
        (self.control)(te, u);
        if !u.iter().all(|v| v.is_finite()) && self.first_bad_control.get().is_none() {
            self.first_bad_control.set(Some(t));
        }
    }

    /// The parameter vector with the chosen entries taken from the augmented state.
    fn parameters_of<T: Scalar>(&self, y: &[T]) -> Vec<T> {
        let n = self.states();
        let mut p: Vec<T> = self.parameters.iter().map(|&v| T::from(v)).collect();
        for (j, &i) in self.wrt.iter().enumerate() {
            p[i] = y[n + j];
        }
        p
    }

    /// The augmented field of `mode` (parameter rows zero) with the control value `u`.
    fn field<T: Scalar>(&self, mode: P::Mode, t: f64, u: &[T], p: &[T], y: &[T], dy: &mut [T]) {
        let n = self.states();
        dy.fill(T::from(0.0));
        self.plant.field(mode, t, &y[..n], u, p, &mut dy[..n]);
    }

    fn field_vector(&self, mode: P::Mode, piece: (f64, f64), t: f64, y: &[f64]) -> DVector<f64> {
        let u = self.eval_u(piece, t);
        let p = self.parameters_of(y);
        let mut dy = vec![0.0; self.dimension()];
        self.field(mode, t, &u, &p, y, &mut dy);
        DVector::from_vec(dy)
    }

    /// Guard component `index` of `mode` at `(t, y)` with the control value `u`.
    fn guard<T: Scalar>(&self, mode: P::Mode, index: usize, t: f64, u: &[T], y: &[T]) -> T {
        let n = self.states();
        let p = self.parameters_of(y);
        let mut g = vec![T::from(1.0); self.plant.guards()];
        self.plant.guard(mode, t, &y[..n], u, &p, &mut g);
        g[index]
    }

    /// `∇g` over the augmented state, by forward AD.
    fn guard_gradient(
        &self,
        mode: P::Mode,
        index: usize,
        t: f64,
        u: &[f64],
        y: &[f64],
    ) -> DVector<f64> {
        let ud: Vec<Dual<f64>> = u.iter().map(|&v| Dual::from_re(v)).collect();
        DVector::from_fn(y.len(), |k, _| {
            let yd: Vec<Dual<f64>> = y
                .iter()
                .enumerate()
                .map(|(i, &v)| Dual::new(v, if i == k { 1.0 } else { 0.0 }))
                .collect();
            self.guard(mode, index, t, &ud, &yd).eps
        })
    }

    /// The guard's rate in time at fixed `y` (explicit and through `u`), by a five-point
    /// difference inside the piece (central where it fits, one-sided near the ends).
    fn guard_time_rate(
        &self,
        mode: P::Mode,
        index: usize,
        piece: (f64, f64),
        t: f64,
        y: &[f64],
    ) -> f64 {
        let (a, b) = piece;
        let h = (1e-3 * t.abs().max(1.0)).min((b - a) / 8.0);
        if h.is_nan() || h <= 0.0 {
            return 0.0;
        }
        let g = |s: f64| {
            let u = self.eval_u(piece, s);
            self.guard(mode, index, s, &u, y)
        };
        if t - 2.0 * h >= a && t + 2.0 * h <= b {
            (g(t - 2.0 * h) - 8.0 * g(t - h) + 8.0 * g(t + h) - g(t + 2.0 * h)) / (12.0 * h)
        } else {
            let k = if b - t >= t - a { h } else { -h };
            (-25.0 * g(t) + 48.0 * g(t + k) - 36.0 * g(t + 2.0 * k) + 16.0 * g(t + 3.0 * k)
                - 3.0 * g(t + 4.0 * k))
                / (12.0 * k)
        }
    }

    /// The reset of `from → to` on the augmented state (parameters unchanged) and its
    /// Jacobian, by forward AD.
    fn reset(&self, from: P::Mode, to: P::Mode, t: f64, y: &[f64]) -> (Vec<f64>, DMatrix<f64>) {
        let n = self.states();
        let m = y.len();
        let mut jac = DMatrix::identity(m, m);
        let mut y_plus = y.to_vec();
        for k in 0..m {
            let yd: Vec<Dual<f64>> = y
                .iter()
                .enumerate()
                .map(|(i, &v)| Dual::new(v, if i == k { 1.0 } else { 0.0 }))
                .collect();
            let pd = self.parameters_of(&yd);
            let mut out = vec![Dual::from_re(0.0); n];
            self.plant.reset(from, to, t, &yd[..n], &pd, &mut out);
            for i in 0..n {
                jac[(i, k)] = out[i].eps;
                y_plus[i] = out[i].re;
            }
        }
        (y_plus, jac)
    }

    /// The jump of a state event of guard `index` of `from` into `to` at `(t, y⁻)`.
    #[allow(clippy::too_many_arguments)]
    fn state_jump(
        &self,
        from: P::Mode,
        to: P::Mode,
        index: usize,
        piece: (f64, f64),
        t: f64,
        y_minus: &[f64],
        with_time_rate: bool,
    ) -> Result<StateJump, HybridError> {
        let u = self.eval_u(piece, t);
        let (y_plus, reset) = self.reset(from, to, t, y_minus);
        let f_minus = self.field_vector(from, piece, t, y_minus);
        let f_plus = self.field_vector(to, piece, t, &y_plus);
        let gradient = self.guard_gradient(from, index, t, &u, y_minus);
        let value = self.guard(from, index, t, &u, y_minus);
        let guard_time = if with_time_rate {
            self.guard_time_rate(from, index, piece, t, y_minus)
        } else {
            0.0
        };
        let jacobians = EventJacobians {
            field_before: f_minus,
            field_after: f_plus,
            guard_state: gradient.clone(),
            guard_time,
            reset_state: Some(reset),
        };
        let rate = jacobians.guard_rate();
        let map = jacobians
            .saltation_matrix()
            .map_err(|source| HybridError::Saltation { time: t, source })?;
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
struct SegmentField<'c, 'a, P: HybridPlant, C> {
    context: &'c Context<'a, P, C>,
    mode: P::Mode,
    piece: (f64, f64),
}

impl<P: HybridPlant, C: Fn(f64, &mut [f64])> VectorField for SegmentField<'_, '_, P, C> {
    fn dimension(&self) -> usize {
        self.context.dimension()
    }

    fn rhs(&self, t: f64, y: &[f64], dy: &mut [f64]) {
        let c = self.context;
        let n = c.states();
        let mut u = c.u.borrow_mut();
        c.fill_u(self.piece, t, &mut u);
        let mut s = c.scratch.borrow_mut();
        s.pf.copy_from_slice(c.parameters);
        for (j, &i) in c.wrt.iter().enumerate() {
            s.pf[i] = y[n + j];
        }
        dy.fill(0.0);
        c.plant
            .field(self.mode, t, &y[..n], &u, &s.pf, &mut dy[..n]);
    }

    fn jacobian_vector(&self, t: f64, y: &[f64], v: &[f64], jv: &mut [f64]) {
        let c = self.context;
        let n = c.states();
        let mut u = c.u.borrow_mut();
        c.fill_u(self.piece, t, &mut u);
        let mut s = c.scratch.borrow_mut();
        let Scratch {
            p,
            y: yd,
            out,
            u: ud,
            ..
        } = &mut *s;
        for ((d, &a), &b) in yd.iter_mut().zip(y).zip(v) {
            *d = Dual::new(a, b);
        }
        for (d, &a) in p.iter_mut().zip(c.parameters) {
            *d = Dual::from_re(a);
        }
        for (j, &i) in c.wrt.iter().enumerate() {
            p[i] = yd[n + j];
        }
        for (d, &a) in ud.iter_mut().zip(u.iter()) {
            *d = Dual::from_re(a);
        }
        out.fill(Dual::from_re(0.0));
        c.plant.field(self.mode, t, &yd[..n], ud, p, &mut out[..n]);
        for (j, o) in jv.iter_mut().zip(out.iter()) {
            *j = o.eps;
        }
    }
}

/// Integrates one segment: `(y(b), ∂y(b)/∂y(a), counters)`.
fn integrate_segment<P: HybridPlant, C: Fn(f64, &mut [f64])>(
    field: &SegmentField<'_, '_, P, C>,
    a: f64,
    b: f64,
    y: &[f64],
    options: &HybridOptions,
) -> Result<(Vec<f64>, DMatrix<f64>, WorkCounters), HybridError> {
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
            // Too short for the solver (an event right after another): one Euler step, whose
            // error is O((b - a)²) at a length diffsol cannot resolve.
            let h = b - a;
            let mut dy = vec![0.0; n];
            field.rhs(a, y, &mut dy);
            let y_end: Vec<f64> = y.iter().zip(&dy).map(|(v, d)| v + h * d).collect();
            let mut transition = identity;
            let mut column = vec![0.0; n];
            let mut e = vec![0.0; n];
            for k in 0..n {
                e.fill(0.0);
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

/// Checks the parameter indices: each in range, no repeats.
fn check_wrt(wrt: &[usize], parameters: usize) -> Result<(), HybridError> {
    for (k, &index) in wrt.iter().enumerate() {
        if index >= parameters || wrt[..k].contains(&index) {
            return Err(HybridError::InvalidParameterIndex { index, parameters });
        }
    }
    Ok(())
}

/// A boundary of the smooth pieces.
struct Stop<M> {
    time: f64,
    /// A breakpoint of the control is here.
    breakpoint: bool,
    /// The simulator's transition here, if any.
    transition: Option<super::Transition<M>>,
}

/// Forward sensitivities of the event-driven flow of [`simulate`](super::simulate()) (same
/// arguments) with respect to the parameters with the indices `wrt` and to the initial state,
/// with the jumps at the events (see the module docs).
///
/// `options` serve both the simulation and the variational integration of each segment
/// (method, tolerances, `sensitivity_error_control`; `max_steps` applies per segment): use
/// tight tolerances, as the event times are taken from the simulation.
///
/// Errors: everything [`simulate`](super::simulate()) reports,
/// [`HybridError::InvalidParameterIndex`] for an index out of range or repeated, and
/// [`HybridError::Saltation`] at a grazing event, where the flow has no derivative.
#[allow(clippy::too_many_arguments)]
pub fn sensitivities<P, C>(
    plant: &P,
    parameters: &[f64],
    x0: &[f64],
    t_start: f64,
    t_end: f64,
    control: C,
    wrt: &[usize],
    options: &HybridOptions,
) -> Result<HybridSensitivity<P::Mode>, HybridError>
where
    P: HybridPlant,
    C: Fn(f64, &mut [f64]),
{
    let breakpoints = check_inputs(plant, parameters, x0, t_start, t_end, options)?;
    check_wrt(wrt, plant.parameters())?;
    let simulation = simulate(plant, parameters, x0, t_start, t_end, &control, options)?;
    let dimension = plant.states() + wrt.len();
    let context = Context {
        plant,
        parameters,
        wrt,
        control: &control,
        u: RefCell::new(vec![0.0; plant.controls()]),
        scratch: RefCell::new(Scratch {
            p: vec![Dual::from_re(0.0); parameters.len()],
            y: vec![Dual::from_re(0.0); dimension],
            out: vec![Dual::from_re(0.0); dimension],
            u: vec![Dual::from_re(0.0); plant.controls()],
            pf: parameters.to_vec(),
        }),
        first_bad_control: Cell::new(None),
    };
    let breakpoints = &breakpoints[..breakpoints.len() - 1];
    let result = run(
        &context,
        simulation,
        x0,
        t_start,
        t_end,
        breakpoints,
        options,
    );
    if let Some(time) = context.first_bad_control.get() {
        return Err(HybridError::NonFiniteControl { time });
    }
    result
}

/// The segment-by-segment integration with the jumps.
fn run<P: HybridPlant, C: Fn(f64, &mut [f64])>(
    context: &Context<'_, P, C>,
    simulation: HybridSimulation<P::Mode>,
    x0: &[f64],
    t_start: f64,
    t_end: f64,
    breakpoints: &[f64],
    options: &HybridOptions,
) -> Result<HybridSensitivity<P::Mode>, HybridError> {
    let n = context.states();
    let m = context.dimension();
    let q = context.wrt.len();

    let mut stops: Vec<Stop<P::Mode>> = breakpoints
        .iter()
        .map(|&time| Stop {
            time,
            breakpoint: true,
            transition: None,
        })
        .collect();
    for s in &simulation.transitions {
        let relevant = s.from != s.to || s.jumped;
        if !relevant {
            continue;
        }
        match s.cause {
            Cause::Breakpoint => {
                if let Some(stop) = stops.iter_mut().find(|stop| {
                    stop.breakpoint && stop.transition.is_none() && stop.time == s.time
                }) {
                    stop.transition = Some(*s);
                }
            }
            Cause::Guard { .. } => stops.push(Stop {
                time: s.time,
                breakpoint: false,
                transition: Some(*s),
            }),
        }
    }
    // stable: a breakpoint sorts before a state event at the same time
    stops.sort_by(|a, b| a.time.total_cmp(&b.time));
    stops.push(Stop {
        time: t_end,
        breakpoint: false,
        transition: None,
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

    let entry_map = |mode: P::Mode, piece: (f64, f64), t: f64, y: &[f64]| {
        let u = context.eval_u(piece, t);
        match context
            .plant
            .entry_event(mode, t, &y[..n], &u, context.parameters)
        {
            Some((via, index)) => context
                .state_jump(via, mode, index, piece, t, y, false)
                .map(|j| Some((j.map, j.y_plus))),
            None => Ok(None),
        }
    };
    let initial_map = match entry_map(mode, piece, t_start, &y)? {
        Some((map, _)) => map,
        None => DMatrix::identity(m, m),
    };
    let mut z = initial_map.clone();
    let mut t = t_start;
    let mut events = Vec::new();
    let mut segments = Vec::new();
    let mut counters = WorkCounters::default();
    let top = |z: &DMatrix<f64>| {
        (
            z.view((0, n), (n, q)).into_owned(),
            z.view((0, 0), (n, n)).into_owned(),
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
        if stop.breakpoint {
            piece = (stop.time, piece_end(stop.time));
        }
        let Some(transition) = stop.transition else {
            continue;
        };
        let (from, to) = (transition.from, transition.to);
        let (sensitivity_before, transition_before) = top(&z);
        let state_before = DVector::from_column_slice(&y[..n]);
        let (map, time_row, rate, value) = match transition.cause {
            Cause::Breakpoint => match entry_map(to, piece, t, &y)? {
                Some((map, y_plus)) => {
                    y = y_plus;
                    (map, DVector::zeros(m), None, 0.0)
                }
                None => {
                    let (y_plus, reset) = context.reset(from, to, t, &y);
                    y = y_plus;
                    (reset, DVector::zeros(m), None, 0.0)
                }
            },
            Cause::Guard { index } => {
                let jump = context.state_jump(from, to, index, piece, t, &y, true)?;
                y = jump.y_plus;
                (jump.map, jump.time_row, Some(jump.rate), jump.value)
            }
        };
        // ∂τ/∂(x0, η) = ∂τ/∂y · Z⁻
        let time_derivative = z.tr_mul(&time_row);
        z = &map * &z;
        let (sensitivity_after, transition_after) = top(&z);
        events.push(EventJump {
            time: t,
            from,
            to,
            cause: transition.cause,
            state_before,
            state_after: DVector::from_column_slice(&y[..n]),
            guard_value: value,
            rate,
            saltation: map,
            sensitivity_before,
            sensitivity_after,
            transition_before,
            transition_after,
            time_sensitivity: time_derivative.rows(n, q).into_owned(),
            time_transition: time_derivative.rows(0, n).into_owned(),
        });
        mode = to;
    }

    let (sensitivity, transition) = top(&z);
    Ok(HybridSensitivity {
        simulation,
        wrt: context.wrt.to_vec(),
        final_state: DVector::from_column_slice(&y[..n]),
        sensitivity,
        transition,
        events,
        segments,
        initial_map,
        counters,
    })
}
