//! Event-driven simulation of a [`HybridPlant`] on diffsol's root finding and reset.
//!
//! # Method
//!
//! One diffsol problem is built for the whole run, over the state and the quadrature outputs
//! `y = [x, w]` (the outputs are integrated with error control, like the state), with the
//! current mode kept in a `Cell` that the right-hand side, the root function and the reset
//! read. The root function is the current mode's guard vector. The stepping loop calls
//! `step()`:
//!
//! * on `RootFound(t, i)` it moves the solver back to the root with `state_mut_back(t)` (diffsol
//!   reports the root but leaves the state at the end of the step), asks the mode rule
//!   [`HybridPlant::next_mode`], sets the mode and calls `apply_reset()`, whose reset operator is
//!   the plant's [`HybridPlant::reset`] (outputs unchanged) and which recomputes `y'` with the
//!   new mode. The state mutation makes diffsol re-initialise its root finder (with the new
//!   mode's guards) and its stop time on the next step. If the new mode is not admissible at
//!   `x⁺` the rule is asked again (with the most violated guard), at most
//!   [`HybridOptions::max_mode_changes`] times ([`HybridError::ModeLoop`]);
//! * diffsol detects a root only from a sign change between two nonzero values (or an exact zero
//!   at a step's end). A guard that *starts* at zero (a friction plant stuck exactly on the edge
//!   of its stiction band, or sliding away from rest) cannot be seen, so admissibility (every
//!   guard `≥ 0`) is checked after every step as well: a state that left its mode is located by
//!   bisection on the solver's interpolant and handled like a root of its most violated guard;
//! * breakpoints of the control are stop times. The control is evaluated inside the current
//!   piece only (clamped to one ulp inside its ends), so each piece sees its own one-sided limit
//!   of `u` at a jump, whatever convention the caller's closure has at the jump itself. At a
//!   breakpoint the mode is re-classified ([`HybridPlant::classify`]) with the new control.
//!
//! A stop time that coincides (to diffsol's round-off) with the current time is an error in
//! diffsol (`StopTimeAtCurrentTime`); after an event close to a stop, the loop treats that error
//! as "stop reached". Method dispatch and error mapping are those of [`crate::integrate`].
//!
//! # Output
//!
//! A [`HybridSimulation`] holds the state [`Trajectory`] (cubic Hermite dense output, the
//! derivatives being the mode's field; event and breakpoint times appear twice, with the states
//! and derivatives before and after), the outputs as a second trajectory, and the mode history
//! as [`Transition`]s. The control closure writes `u(t)` into its slice argument.

use std::cell::{Cell, RefCell};
use std::collections::VecDeque;
use std::panic::{AssertUnwindSafe, catch_unwind, resume_unwind};

use diffsol::error::OdeSolverError;
use diffsol::{
    DiffsolError, NalgebraMat, NalgebraVec, OdeBuilder, OdeEquations, OdeSolverMethod,
    OdeSolverStopReason, VectorCommon,
};
use nalgebra::DVector;
use num_dual::Dual;

use super::{HybridError, HybridOptions, HybridPlant};
use crate::integrate::{IntegrationError, WorkCounters, map_diffsol_error, with_solver};
use crate::simulate::Trajectory;

type Mat = NalgebraMat<f64>;

/// Why the mode changed (or an event happened).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum Cause {
    /// Guard component `index` of the mode before reached zero (a state event).
    Guard {
        /// The guard component.
        index: usize,
    },
    /// A breakpoint of the control (a fixed time).
    Breakpoint,
}

/// One event of the mode history.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Transition<M> {
    /// When.
    pub time: f64,
    /// The mode before.
    pub from: M,
    /// The mode after (equal to `from` for an event that kept the mode).
    pub to: M,
    /// What caused it.
    pub cause: Cause,
    /// Whether the reset changed the state (by more than the integration tolerance,
    /// `atol + rtol |x|` in some component).
    pub jumped: bool,
}

/// The result of [`simulate`].
#[derive(Clone, Debug)]
pub struct HybridSimulation<M> {
    /// The state with dense output; event and breakpoint times appear twice.
    pub trajectory: Trajectory,
    /// The quadrature outputs at the same times (dimension [`HybridPlant::outputs`]; zero
    /// outputs give empty vectors).
    pub outputs: Trajectory,
    /// The mode at `t_start`.
    pub initial_mode: M,
    /// The mode at `t_end`.
    pub final_mode: M,
    /// Every state event (including those that kept the mode, such as a tangential touch of a
    /// guard) and every switch at a breakpoint, in time order.
    pub transitions: Vec<Transition<M>>,
    /// State events handled (roots of the guards).
    pub events: usize,
    /// Integrator work (`jacobian_evaluations` counts Jacobian–vector products).
    pub counters: WorkCounters,
}

impl<M: Copy + PartialEq> HybridSimulation<M> {
    /// The transitions that changed the mode.
    pub fn switches(&self) -> impl Iterator<Item = &Transition<M>> {
        self.transitions.iter().filter(|s| s.from != s.to)
    }

    /// The mode at time `t` (after the switch, at a switching time).
    pub fn mode_at(&self, t: f64) -> M {
        self.switches()
            .take_while(|s| s.time <= t)
            .last()
            .map_or(self.initial_mode, |s| s.to)
    }

    /// The final state.
    pub fn final_state(&self) -> DVector<f64> {
        self.trajectory
            .last_state()
            .cloned()
            .unwrap_or_else(|| DVector::zeros(0))
    }
}

/// Scratch space of the AD Jacobian–vector product (no allocation per call).
struct Scratch {
    y: Vec<Dual<f64>>,
    out: Vec<Dual<f64>>,
    u: Vec<Dual<f64>>,
    p: Vec<Dual<f64>>,
}

/// Everything the closures given to diffsol share with the stepping loop.
struct Shared<'a, P: HybridPlant, C> {
    plant: &'a P,
    parameters: &'a [f64],
    control: C,
    n: usize,
    /// The modes met so far; the stepping loop (behind `dyn`) knows a mode by its index here.
    modes: RefCell<Vec<P::Mode>>,
    mode: Cell<P::Mode>,
    /// The current piece `[a, b]` of the control.
    piece: Cell<(f64, f64)>,
    /// The mode change the reset operator applies (`None`: identity, at breakpoints).
    reset: Cell<Option<(P::Mode, P::Mode)>>,
    u: RefCell<Vec<f64>>,
    guard_values: RefCell<Vec<f64>>,
    scratch: RefCell<Scratch>,
    rhs_evaluations: Cell<usize>,
    jacobian_evaluations: Cell<usize>,
    first_bad_control: Cell<Option<f64>>,
    first_nonfinite: Cell<Option<f64>>,
    /// True while the caller's control or plant code runs (to tell its panics from diffsol's).
    in_user: Cell<bool>,
    last_t: Cell<f64>,
}

impl<P: HybridPlant, C: Fn(f64, &mut [f64])> Shared<'_, P, C> {
    /// `u(t)` into the buffer, evaluated strictly inside the current piece.
    fn eval_u(&self, t: f64) {
        let (a, b) = self.piece.get();
        let te = if t <= a {
            a.next_up().min(b)
        } else if t >= b {
            b.next_down().max(a)
        } else {
            t
        };
        let mut u = self.u.borrow_mut();
        u.fill(0.0);
        self.in_user.set(true);
        (self.control)(te, &mut u);
        self.in_user.set(false);
        if !u.iter().all(|v| v.is_finite()) && self.first_bad_control.get().is_none() {
            self.first_bad_control.set(Some(t));
        }
    }

    fn note(&self, t: f64, out: &[f64]) {
        if self.first_nonfinite.get().is_none() && !out.iter().all(|v| v.is_finite()) {
            self.first_nonfinite.set(Some(t));
        }
    }

    /// The field and output rates of `mode` at `(t, y)`.
    fn field_in(&self, mode: P::Mode, t: f64, y: &[f64], dy: &mut [f64]) {
        self.eval_u(t);
        let u = self.u.borrow();
        let n = self.n;
        dy.fill(0.0);
        let (dx, dw) = dy.split_at_mut(n);
        self.in_user.set(true);
        self.plant.field(mode, t, &y[..n], &u, self.parameters, dx);
        self.plant
            .output_rates(mode, t, &y[..n], &u, self.parameters, dw);
        self.in_user.set(false);
    }

    fn rhs(&self, t: f64, y: &[f64], dy: &mut [f64]) {
        self.rhs_evaluations.set(self.rhs_evaluations.get() + 1);
        self.last_t.set(t);
        self.field_in(self.mode.get(), t, y, dy);
        self.note(t, dy);
    }

    fn jacobian_vector(&self, t: f64, y: &[f64], v: &[f64], jv: &mut [f64]) {
        self.jacobian_evaluations
            .set(self.jacobian_evaluations.get() + 1);
        self.last_t.set(t);
        self.eval_u(t);
        let n = self.n;
        let mode = self.mode.get();
        {
            let u = self.u.borrow();
            let mut s = self.scratch.borrow_mut();
            let Scratch {
                y: yd,
                out,
                u: ud,
                p: pd,
            } = &mut *s;
            for ((d, &a), &b) in yd.iter_mut().zip(y).zip(v) {
                *d = Dual::new(a, b);
            }
            for (d, &a) in ud.iter_mut().zip(u.iter()) {
                *d = Dual::from_re(a);
            }
            out.fill(Dual::from_re(0.0));
            let (dx, dw) = out.split_at_mut(n);
            self.in_user.set(true);
            self.plant.field(mode, t, &yd[..n], ud, pd, dx);
            self.plant.output_rates(mode, t, &yd[..n], ud, pd, dw);
            self.in_user.set(false);
            for (j, o) in jv.iter_mut().zip(out.iter()) {
                *j = o.eps;
            }
        }
        self.note(t, jv);
    }

    /// The guards of the current mode.
    fn root(&self, t: f64, y: &[f64], g: &mut [f64]) {
        self.guards_of(self.mode.get(), t, &y[..self.n], g);
    }

    fn guards_of(&self, mode: P::Mode, t: f64, x: &[f64], g: &mut [f64]) {
        self.eval_u(t);
        let u = self.u.borrow();
        g.fill(1.0);
        self.in_user.set(true);
        self.plant.guard(mode, t, x, &u, self.parameters, g);
        self.in_user.set(false);
    }

    fn reset(&self, t: f64, y: &[f64], out: &mut [f64]) {
        out.copy_from_slice(y);
        if let Some((from, to)) = self.reset.get() {
            let n = self.n;
            self.in_user.set(true);
            self.plant
                .reset(from, to, t, &y[..n], self.parameters, &mut out[..n]);
            self.in_user.set(false);
        }
    }

    /// The most violated guard of `mode` at `(t, x)`: `None` when the mode is admissible (all
    /// guards `≥ 0`; NaN guards count as admissible, the integrator reports them).
    fn violated(&self, mode: P::Mode, t: f64, x: &[f64]) -> Option<usize> {
        let mut g = self.guard_values.borrow_mut();
        self.guards_of(mode, t, x, &mut g);
        let mut worst: Option<(usize, f64)> = None;
        for (i, &v) in g.iter().enumerate() {
            if v < 0.0 && worst.is_none_or(|(_, w)| v < w) {
                worst = Some((i, v));
            }
        }
        worst.map(|(i, _)| i)
    }

    fn next_mode(&self, from: P::Mode, guard: usize, t: f64, x: &[f64]) -> P::Mode {
        self.eval_u(t);
        let u = self.u.borrow();
        self.in_user.set(true);
        let m = self.plant.next_mode(from, guard, t, x, &u, self.parameters);
        self.in_user.set(false);
        m
    }

    fn classify(&self, current: Option<P::Mode>, t: f64, x: &[f64]) -> P::Mode {
        self.eval_u(t);
        let u = self.u.borrow();
        self.in_user.set(true);
        let m = self.plant.classify(current, t, x, &u, self.parameters);
        self.in_user.set(false);
        m
    }
}

/// What the stepping loop needs of [`Shared`], with the modes known by index (see
/// [`Shared::modes`]): the loop and diffsol's solvers behind it are compiled once, not once per
/// plant and control type.
trait Callbacks {
    fn n(&self) -> usize;
    fn guards(&self) -> usize;
    fn rhs(&self, t: f64, y: &[f64], dy: &mut [f64]);
    fn jacobian_vector(&self, t: f64, y: &[f64], v: &[f64], jv: &mut [f64]);
    fn root(&self, t: f64, y: &[f64], g: &mut [f64]);
    fn reset(&self, t: f64, y: &[f64], out: &mut [f64]);
    /// The current mode's field and output rates.
    fn field_now(&self, t: f64, y: &[f64], dy: &mut [f64]);
    fn mode(&self) -> usize;
    fn set_mode(&self, mode: usize);
    /// The mode change the next reset applies (`None`: identity).
    fn set_reset(&self, change: Option<(usize, usize)>);
    fn piece(&self) -> (f64, f64);
    fn set_piece(&self, piece: (f64, f64));
    fn violated(&self, mode: usize, t: f64, x: &[f64]) -> Option<usize>;
    fn next_mode(&self, from: usize, guard: usize, t: f64, x: &[f64]) -> usize;
    fn classify(&self, current: usize, t: f64, x: &[f64]) -> usize;
    fn first_nonfinite(&self) -> Option<f64>;
    fn fail(
        &self,
        e: DiffsolError,
        time: f64,
        max_steps: usize,
        interval: (f64, f64),
    ) -> HybridError;
}

impl<P: HybridPlant, C: Fn(f64, &mut [f64])> Shared<'_, P, C> {
    /// The index of `mode` in the table (added when new).
    fn index_of(&self, mode: P::Mode) -> usize {
        let mut modes = self.modes.borrow_mut();
        match modes.iter().position(|&m| m == mode) {
            Some(i) => i,
            None => {
                modes.push(mode);
                modes.len() - 1
            }
        }
    }

    /// The mode of index `i` (an index from [`Self::index_of`]).
    fn mode_of(&self, i: usize) -> P::Mode {
        let modes = self.modes.borrow();
        modes.get(i).copied().unwrap_or(modes[0])
    }
}

impl<P: HybridPlant, C: Fn(f64, &mut [f64])> Callbacks for Shared<'_, P, C> {
    fn n(&self) -> usize {
        self.n
    }
    fn guards(&self) -> usize {
        self.plant.guards()
    }
    fn rhs(&self, t: f64, y: &[f64], dy: &mut [f64]) {
        Shared::rhs(self, t, y, dy)
    }
    fn jacobian_vector(&self, t: f64, y: &[f64], v: &[f64], jv: &mut [f64]) {
        Shared::jacobian_vector(self, t, y, v, jv)
    }
    fn root(&self, t: f64, y: &[f64], g: &mut [f64]) {
        Shared::root(self, t, y, g)
    }
    fn reset(&self, t: f64, y: &[f64], out: &mut [f64]) {
        Shared::reset(self, t, y, out)
    }
    fn field_now(&self, t: f64, y: &[f64], dy: &mut [f64]) {
        self.field_in(self.mode.get(), t, y, dy)
    }
    fn mode(&self) -> usize {
        self.index_of(self.mode.get())
    }
    fn set_mode(&self, mode: usize) {
        self.mode.set(self.mode_of(mode));
    }
    fn set_reset(&self, change: Option<(usize, usize)>) {
        self.reset
            .set(change.map(|(from, to)| (self.mode_of(from), self.mode_of(to))));
    }
    fn piece(&self) -> (f64, f64) {
        self.piece.get()
    }
    fn set_piece(&self, piece: (f64, f64)) {
        self.piece.set(piece);
    }
    fn violated(&self, mode: usize, t: f64, x: &[f64]) -> Option<usize> {
        Shared::violated(self, self.mode_of(mode), t, x)
    }
    fn next_mode(&self, from: usize, guard: usize, t: f64, x: &[f64]) -> usize {
        let to = Shared::next_mode(self, self.mode_of(from), guard, t, x);
        self.index_of(to)
    }
    fn classify(&self, current: usize, t: f64, x: &[f64]) -> usize {
        let to = Shared::classify(self, Some(self.mode_of(current)), t, x);
        self.index_of(to)
    }
    fn first_nonfinite(&self) -> Option<f64> {
        self.first_nonfinite.get()
    }
    fn fail(
        &self,
        e: DiffsolError,
        time: f64,
        max_steps: usize,
        interval: (f64, f64),
    ) -> HybridError {
        map_error(e, time, self, max_steps, interval)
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
    fn record(&mut self, t: f64) -> Result<(), HybridError> {
        self.total += 1;
        self.recent.push_back(t);
        while self.recent.front().is_some_and(|&s| s <= t - self.window) {
            self.recent.pop_front();
        }
        if self.recent.len() > self.max_events {
            return Err(HybridError::Chattering {
                time: t,
                events: self.recent.len(),
                window: self.window,
            });
        }
        Ok(())
    }
}

/// Checks the common inputs of a simulation; returns the sorted stop times (breakpoints inside
/// the interval, then `t_end`).
pub(crate) fn check_inputs<P: HybridPlant>(
    plant: &P,
    parameters: &[f64],
    x0: &[f64],
    t_start: f64,
    t_end: f64,
    options: &HybridOptions,
) -> Result<Vec<f64>, HybridError> {
    if parameters.len() != plant.parameters() {
        return Err(HybridError::DimensionMismatch {
            what: "parameters",
            expected: plant.parameters(),
            found: parameters.len(),
        });
    }
    plant.validate_parameters(parameters)?;
    if x0.len() != plant.states() {
        return Err(HybridError::DimensionMismatch {
            what: "x0",
            expected: plant.states(),
            found: x0.len(),
        });
    }
    if plant.guards() == 0 {
        return Err(HybridError::DimensionMismatch {
            what: "guards",
            expected: 1,
            found: 0,
        });
    }
    if !x0.iter().all(|v| v.is_finite()) {
        return Err(HybridError::NonFiniteInitialState);
    }
    if !(t_start.is_finite() && t_end.is_finite() && t_end > t_start) {
        return Err(HybridError::InvalidInterval { t_start, t_end });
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
    Ok(stops)
}

/// Simulates the hybrid `plant` with `parameters` from `x0` over `[t_start, t_end]` under the
/// control `control(t, u)` (which writes `u(t)`, `controls()` values, into `u`).
///
/// Give the times where `u` jumps as [`HybridOptions::breakpoints`]; elsewhere `u` should be
/// smooth (a jump inside a step is still handled, but costs accuracy and steps).
///
/// Errors: invalid input ([`HybridError::InvalidParameter`], `DimensionMismatch`,
/// `NonFiniteInitialState`, `InvalidInterval`, `InvalidOption`), a non-finite control,
/// chattering, a mode rule that loops, and integrator failures. Nothing in here panics on bad
/// input; a panic of the caller's control or plant code propagates.
pub fn simulate<P, C>(
    plant: &P,
    parameters: &[f64],
    x0: &[f64],
    t_start: f64,
    t_end: f64,
    control: C,
    options: &HybridOptions,
) -> Result<HybridSimulation<P::Mode>, HybridError>
where
    P: HybridPlant,
    C: Fn(f64, &mut [f64]),
{
    let stops = check_inputs(plant, parameters, x0, t_start, t_end, options)?;
    let n = plant.states();
    let dimension = n + plant.outputs();
    let lift = |v: &[f64]| -> Vec<Dual<f64>> { v.iter().map(|&a| Dual::from_re(a)).collect() };
    let mut y0 = vec![0.0; dimension];
    y0[..n].copy_from_slice(x0);
    let placeholder = {
        // Any mode, replaced by the classification below before anything reads it.
        let u0 = vec![0.0; plant.controls()];
        plant.classify(None, t_start, x0, &u0, parameters)
    };
    let shared = Shared {
        plant,
        parameters,
        control,
        n,
        modes: RefCell::new(vec![placeholder]),
        mode: Cell::new(placeholder),
        piece: Cell::new((t_start, stops[0])),
        reset: Cell::new(None),
        u: RefCell::new(vec![0.0; plant.controls()]),
        guard_values: RefCell::new(vec![0.0; plant.guards()]),
        scratch: RefCell::new(Scratch {
            y: vec![Dual::from_re(0.0); dimension],
            out: vec![Dual::from_re(0.0); dimension],
            u: vec![Dual::from_re(0.0); plant.controls()],
            p: lift(parameters),
        }),
        rhs_evaluations: Cell::new(0),
        jacobian_evaluations: Cell::new(0),
        first_bad_control: Cell::new(None),
        first_nonfinite: Cell::new(None),
        in_user: Cell::new(false),
        last_t: Cell::new(t_start),
    };
    let initial_mode = shared.classify(None, t_start, x0);
    if let Some(time) = shared.first_bad_control.get() {
        return Err(HybridError::NonFiniteControl { time });
    }
    shared.mode.set(initial_mode);

    let outcome = catch_unwind(AssertUnwindSafe(|| {
        run_method(&shared, &y0, t_start, &stops, options)
    }));
    // The loop's mode indices back to modes.
    let outcome = outcome.map(|r| {
        r.map(|sim| HybridSimulation {
            trajectory: sim.trajectory,
            outputs: sim.outputs,
            initial_mode: shared.mode_of(sim.initial_mode),
            final_mode: shared.mode_of(sim.final_mode),
            transitions: sim
                .transitions
                .into_iter()
                .map(|tr| Transition {
                    time: tr.time,
                    from: shared.mode_of(tr.from),
                    to: shared.mode_of(tr.to),
                    cause: tr.cause,
                    jumped: tr.jumped,
                })
                .collect(),
            events: sim.events,
            counters: sim.counters,
        })
    });
    let result = match outcome {
        Ok(r) => r,
        Err(payload) => {
            if shared.in_user.get() {
                resume_unwind(payload);
            }
            let message = payload
                .downcast_ref::<&str>()
                .map(|s| (*s).to_string())
                .or_else(|| payload.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".to_string());
            Err(HybridError::Integration(IntegrationError::Solver {
                time: shared.last_t.get(),
                message: format!("diffsol panicked: {message}"),
            }))
        }
    };
    // A non-finite control is the root cause of whatever followed.
    if let Some(time) = shared.first_bad_control.get() {
        return Err(HybridError::NonFiniteControl { time });
    }
    let mut sim = result?;
    sim.initial_mode = initial_mode;
    sim.counters.rhs_evaluations = shared.rhs_evaluations.get();
    sim.counters.jacobian_evaluations = shared.jacobian_evaluations.get();
    Ok(sim)
}

/// Builds the diffsol problem and runs the chosen method.
fn run_method(
    shared: &dyn Callbacks,
    y0: &[f64],
    t_start: f64,
    stops: &[f64],
    options: &HybridOptions,
) -> Result<HybridSimulation<usize>, HybridError> {
    let o = &options.integrator;
    let interval = (t_start, stops[stops.len() - 1]);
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
            y0.len(),
        )
        .root(
            |y: &[f64], _p: &[f64], t: f64, g: &mut [f64]| shared.root(t, y, g),
            shared.guards(),
        )
        .reset(|y: &[f64], _p: &[f64], t: f64, out: &mut [f64]| shared.reset(t, y, out))
        .build()
        .map_err(|e| shared.fail(e, t_start, o.max_steps, interval))?;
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
        max_mode_changes: options.max_mode_changes,
        initial_step: o.initial_step,
        interval,
        tolerances: (o.rtol, o.atol),
        trajectory: Trajectory::default(),
        outputs: Trajectory::default(),
        transitions: Vec::new(),
        dy: vec![0.0; y0.len()],
    };
    with_solver!(o.method, problem, |solver| run.drive(solver))
}

/// The stepping loop's state.
struct Run<'s> {
    shared: &'s dyn Callbacks,
    stops: &'s [f64],
    guard: ChatterGuard,
    max_steps: usize,
    max_mode_changes: usize,
    initial_step: Option<f64>,
    interval: (f64, f64),
    /// `(rtol, atol)`.
    tolerances: (f64, f64),
    trajectory: Trajectory,
    outputs: Trajectory,
    transitions: Vec<Transition<usize>>,
    dy: Vec<f64>,
}

fn as_slice(v: &NalgebraVec<f64>) -> &[f64] {
    v.inner().as_slice()
}

fn map_error<P: HybridPlant, C>(
    e: DiffsolError,
    time: f64,
    shared: &Shared<'_, P, C>,
    max_steps: usize,
    interval: (f64, f64),
) -> HybridError {
    if let Some(time) = shared.first_bad_control.get() {
        return HybridError::NonFiniteControl { time };
    }
    map_diffsol_error(e, time, shared.first_nonfinite.get(), max_steps, interval).into()
}

impl Run<'_> {
    /// Whether a reset moved the state by more than the integration tolerance
    /// (`|x⁺ − x⁻| > atol + rtol |x⁻|` in some component).
    fn jumped(&self, before: &[f64], after: &[f64]) -> bool {
        let (rtol, atol) = self.tolerances;
        before
            .iter()
            .zip(after)
            .any(|(&a, &b)| (b - a).abs() > atol + rtol * a.abs())
    }

    fn fail(&self, e: DiffsolError, time: f64) -> HybridError {
        self.shared.fail(e, time, self.max_steps, self.interval)
    }

    /// Appends the point `(t, y)` with the current mode's derivative.
    fn record(&mut self, t: f64, y: &[f64]) {
        let n = self.shared.n();
        let mut dy = std::mem::take(&mut self.dy);
        self.shared.field_now(t, y, &mut dy);
        self.trajectory.times.push(t);
        self.trajectory
            .states
            .push(DVector::from_column_slice(&y[..n]));
        self.trajectory
            .derivatives
            .push(DVector::from_column_slice(&dy[..n]));
        self.outputs.times.push(t);
        self.outputs
            .states
            .push(DVector::from_column_slice(&y[n..]));
        self.outputs
            .derivatives
            .push(DVector::from_column_slice(&dy[n..]));
        self.dy = dy;
    }

    /// Arms the stop time; `Ok(true)` when the solver is already there.
    fn arm<'a, Eqn, S>(&self, solver: &mut S, stop: f64) -> Result<bool, HybridError>
    where
        Eqn: OdeEquations<T = f64, V = NalgebraVec<f64>> + 'a,
        S: OdeSolverMethod<'a, Eqn>,
    {
        match solver.set_stop_time(stop) {
            Ok(()) => Ok(false),
            Err(DiffsolError::OdeSolverError(OdeSolverError::StopTimeAtCurrentTime)) => Ok(true),
            Err(e) => Err(self.fail(e, solver.state().t)),
        }
    }

    /// Handles a state event of guard `index` at the solver's current time (already moved back
    /// to it): records the state before, applies the mode rule and the reset until the mode is
    /// admissible, and records the state after.
    fn event<'a, Eqn, S>(&mut self, solver: &mut S, index: usize) -> Result<(), HybridError>
    where
        Eqn: OdeEquations<T = f64, V = NalgebraVec<f64>> + 'a,
        S: OdeSolverMethod<'a, Eqn>,
    {
        let shared = self.shared;
        let n = shared.n();
        let t = solver.state().t;
        let y: Vec<f64> = as_slice(solver.state().y).to_vec();
        self.record(t, &y);
        self.guard.record(t)?;
        let mut from = shared.mode();
        let mut guard = index;
        let mut x_before = y[..n].to_vec();
        for _ in 0..self.max_mode_changes {
            let to = shared.next_mode(from, guard, t, &x_before);
            shared.set_mode(to);
            shared.set_reset(Some((from, to)));
            solver.apply_reset().map_err(|e| self.fail(e, t))?;
            shared.set_reset(None);
            let x_after = &as_slice(solver.state().y)[..n];
            let jumped = self.jumped(&x_before, x_after);
            self.transitions.push(Transition {
                time: t,
                from,
                to,
                cause: Cause::Guard { index: guard },
                jumped,
            });
            match shared.violated(to, t, x_after) {
                None => {
                    let y: Vec<f64> = as_slice(solver.state().y).to_vec();
                    self.record(t, &y);
                    return Ok(());
                }
                Some(i) => {
                    from = to;
                    guard = i;
                    x_before = x_after.to_vec();
                }
            }
        }
        Err(HybridError::ModeLoop {
            time: t,
            changes: self.max_mode_changes,
        })
    }

    /// The first time in `(lo, hi]` at which the state leaves the current mode, by bisection on
    /// the solver's interpolant (`hi` is known to be outside).
    fn locate<'a, Eqn, S>(&self, solver: &S, mut lo: f64, mut hi: f64) -> Result<f64, HybridError>
    where
        Eqn: OdeEquations<T = f64, V = NalgebraVec<f64>> + 'a,
        S: OdeSolverMethod<'a, Eqn>,
    {
        let shared = self.shared;
        let tolerance = 4.0 * f64::EPSILON * (lo.abs().max(hi.abs()) + (hi - lo));
        for _ in 0..200 {
            let mid = 0.5 * (lo + hi);
            if hi - lo <= tolerance || mid <= lo || mid >= hi {
                break;
            }
            let y = solver.interpolate(mid).map_err(|e| self.fail(e, mid))?;
            if shared
                .violated(shared.mode(), mid, &as_slice(&y)[..shared.n()])
                .is_none()
            {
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
    ) -> Result<HybridSimulation<usize>, HybridError>
    where
        Eqn: OdeEquations<T = f64, V = NalgebraVec<f64>> + 'a,
        S: OdeSolverMethod<'a, Eqn>,
    {
        let shared = self.shared;
        let n = shared.n();
        let t_start = shared.piece().0;
        let mut solver = solver.map_err(|e| self.fail(e, t_start))?;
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
            return Err(HybridError::InvalidInterval {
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
                let reason = solver.step().map_err(|e| self.fail(e, solver.state().t))?;
                if !as_slice(solver.state().y).iter().all(|v| v.is_finite()) {
                    let time = shared.first_nonfinite().unwrap_or(solver.state().t);
                    return Err(IntegrationError::NonFinite { time }.into());
                }
                if let OdeSolverStopReason::InternalTimestep | OdeSolverStopReason::TstopReached =
                    reason
                {
                    let t = solver.state().t;
                    let mode = shared.mode();
                    if shared
                        .violated(mode, t, &as_slice(solver.state().y)[..n])
                        .is_some()
                    {
                        // A crossing diffsol could not see (its guard started at zero):
                        // locate it and handle it as an event of the guard violated there.
                        let t_event = self.locate(&solver, t_prev, t)?;
                        let y_event = solver
                            .interpolate(t_event)
                            .map_err(|e| self.fail(e, t_event))?;
                        let index = shared
                            .violated(mode, t_event, &as_slice(&y_event)[..n])
                            .unwrap_or(0);
                        solver
                            .state_mut_back(t_event)
                            .map_err(|e| self.fail(e, t_event))?;
                        self.event(&mut solver, index)?;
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
                        .map_err(|e| self.fail(e, t_root))?;
                    self.event(&mut solver, index)?;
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
                    shared.set_piece((t, self.stops[stop_index]));
                    let from = shared.mode();
                    let to = shared.classify(from, t, &y[..n]);
                    if to != from {
                        shared.set_mode(to);
                        shared.set_reset(Some((from, to)));
                    }
                    solver.apply_reset().map_err(|e| self.fail(e, t))?;
                    shared.set_reset(None);
                    let y_after: Vec<f64> = as_slice(solver.state().y).to_vec();
                    if to != from {
                        self.transitions.push(Transition {
                            time: t,
                            from,
                            to,
                            cause: Cause::Breakpoint,
                            jumped: self.jumped(&y[..n], &y_after[..n]),
                        });
                    }
                    self.record(t, &y_after);
                    at_stop = self.arm(&mut solver, self.stops[stop_index])?;
                }
            }
        }
        let steps = solver.get_statistics().number_of_steps;
        Ok(HybridSimulation {
            trajectory: self.trajectory,
            outputs: self.outputs,
            initial_mode: shared.mode(),
            final_mode: shared.mode(),
            transitions: self.transitions,
            events: self.guard.total,
            counters: WorkCounters {
                steps,
                rhs_evaluations: 0,
                jacobian_evaluations: 0,
            },
        })
    }
}
