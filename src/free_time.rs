//! Free-duration arcs: a plant on a scaled time `s ∈ [0, 1]` with its duration `T` as a state.
//!
//! A motion whose duration is an unknown of the optimisation (a free final time, or one arc of a
//! multi-arc plan whose switching time is free) is the standard TPBVP after the time change
//! `t = t0 + T s`. [`FreeTime`] wraps any autonomous [`Plant`] so that
//!
//! ```text
//! z = [x, T],   dx/ds = T f(x, u, p),   dT/ds = 0,   L_s = T L(x, u).
//! ```
//!
//! Left free at both ends, `T` gets the transversality conditions `λ_T(0) = λ_T(1) = 0`. Since
//! `λ_T' = -∂H_s/∂T = -H` and the Hamiltonian `H = L + λᵀ f` of an autonomous plant is constant
//! along an extremal, they are the classical free-final-time condition `H ≡ 0`. Everything else
//! (sensitivities, costates, the shooting Jacobian) follows by AD from the wrapped plant as for any
//! other plant, so [`crate::shooting::MultipleShooting`] and [`crate::collocation::Collocation`]
//! solve free-time problems unchanged.
//!
//! The sensitivity of `T` with respect to a parameter is identically zero (T is a constant of the
//! motion, not a function of η); [`free_time_problem`] leaves it free at `s = 1` so that the
//! robust boundary conditions stay independent.
//!
//! The wrapped plant must be autonomous: it is evaluated with the time `t0 + T s` rounded to the
//! real part of `T`, so a plant that reads `t` would miss `∂f/∂T` through `t`.
//!
//! # The real time as a state
//!
//! With [`Clock::State`] the wrapper carries the real time `e` ("elapsed time") as one more
//! state, continuous from one arc of a multi-arc plan to the next:
//!
//! ```text
//! z = [x, T, e],   dx/ds = T f(e, x, u, p),   dT/ds = 0,   de/ds = T,   L_s = T L(e, x, u),
//! ```
//!
//! the arcs of [`crate::friction::plan`] ([`crate::friction::plan::TimedArc`], whose module
//! docs give the costate equations). The plant is then evaluated at the real part of `e`.

use crate::plant::{Plant, Scalar};
use crate::problem::ProblemError;
use crate::problem::{Boundary, Problem, ProblemBuilder};

/// Where the wrapped plant of a [`FreeTime`] reads its time from.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum Clock {
    /// `t = t0 + T s`, with the arc's start `t0`; the state is `[x, T]`.
    Start(f64),
    /// The real time `e` is the last state, `de/ds = T`; the state is `[x, T, e]`.
    State,
}

/// An autonomous plant on the scaled time `s ∈ [0, 1]`, with the duration `T` appended to the
/// state (and, with [`Clock::State`], the real time after it).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FreeTime<P> {
    /// The wrapped plant.
    pub plant: P,
    /// Where the plant's time comes from.
    pub clock: Clock,
}

impl<P: Plant> FreeTime<P> {
    /// Wraps `plant`, with its arc starting at `t0` ([`Clock::Start`]).
    pub fn new(plant: P, t0: f64) -> Self {
        Self {
            plant,
            clock: Clock::Start(t0),
        }
    }

    /// Wraps `plant` with the real time as a state ([`Clock::State`]).
    pub fn with_clock_state(plant: P) -> Self {
        Self {
            plant,
            clock: Clock::State,
        }
    }

    /// Index of the duration `T` in the state (the clock `e`, if any, follows it).
    pub fn duration_index(&self) -> usize {
        self.plant.states()
    }

    /// States after the plant's own: `T`, and `e` with [`Clock::State`].
    fn appended(&self) -> usize {
        match self.clock {
            Clock::Start(_) => 1,
            Clock::State => 2,
        }
    }

    /// The plant's time at `s` in the state `x` (`n` plant states).
    fn time<T: Scalar>(&self, s: f64, x: &[T], n: usize) -> f64 {
        match self.clock {
            Clock::Start(t0) => t0 + s * x[n].re(),
            Clock::State => x[n + 1].re(),
        }
    }
}

impl<P: Plant> Plant for FreeTime<P> {
    fn state_names(&self) -> Vec<String> {
        let mut names = self.plant.state_names();
        names.push("T".into());
        if self.clock == Clock::State {
            names.push("t".into());
        }
        names
    }
    fn control_names(&self) -> Vec<String> {
        self.plant.control_names()
    }
    fn parameter_names(&self) -> Vec<String> {
        self.plant.parameter_names()
    }
    fn nominal_parameters(&self) -> Vec<f64> {
        self.plant.nominal_parameters()
    }
    fn dynamics<T: Scalar>(&self, s: f64, x: &[T], u: &[T], p: &[T], dx: &mut [T]) {
        let n = x.len() - self.appended();
        let duration = x[n];
        let t = self.time(s, x, n);
        self.plant.dynamics(t, &x[..n], u, p, &mut dx[..n]);
        for d in &mut dx[..n] {
            *d *= duration;
        }
        dx[n] = T::from(0.0);
        if self.clock == Clock::State {
            dx[n + 1] = duration;
        }
    }
    fn running_cost<T: Scalar>(&self, s: f64, x: &[T], u: &[T]) -> T {
        let n = x.len() - self.appended();
        self.plant.running_cost(self.time(s, x, n), &x[..n], u) * x[n]
    }
    fn terminal_cost<T: Scalar>(&self, x: &[T]) -> T {
        self.plant.terminal_cost(&x[..x.len() - self.appended()])
    }
    fn control_affine(&self) -> bool {
        self.plant.control_affine()
    }
    fn cost_quadratic_in_control(&self) -> bool {
        self.plant.cost_quadratic_in_control()
    }
}

/// The duration of a free-time arc.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum Duration {
    /// `T` is an unknown, fixed by `H ≡ 0`.
    Free,
    /// `T` is given.
    Fixed(f64),
}

impl Duration {
    /// The initial condition on `T`: free, or fixed at a finite positive duration.
    pub fn boundary(self) -> Result<Boundary, ProblemError> {
        match self {
            Duration::Free => Ok(Boundary::Free),
            Duration::Fixed(t) if t.is_finite() && t > 0.0 => Ok(Boundary::Fixed(t)),
            Duration::Fixed(t) => Err(ProblemError::InvalidParameter {
                name: "duration".into(),
                value: t,
                reason: "must be finite and positive",
            }),
        }
    }
}

/// The problem "steer `plant` from `x0` to `xf` on `[t0, t0 + T]`", on the scaled horizon
/// `[0, 1]`, with the parameters `desensitize` desensitized (`S(0) = S(T) = 0` for the plant's
/// states; the sensitivity of `T` itself is left free at the end).
pub fn free_time_problem<P: Plant>(
    plant: P,
    t0: f64,
    duration: Duration,
    x0: &[f64],
    xf: &[f64],
    desensitize: &[&str],
) -> Result<Problem<FreeTime<P>>, ProblemError> {
    scaled_time_problem(
        FreeTime::new(plant, t0),
        duration,
        None,
        x0,
        xf,
        desensitize,
    )
}

/// The problem of a wrapped plant on `s ∈ [0, 1]`: `x(0) = x0`, `x(1) = xf`, `T` as `duration`
/// says and free at the end, and for [`Clock::State`] the clock's `(start, end)` conditions
/// (`clock`; `end = None` leaves it free). Desensitized: `S(0) = 0`, and `S_x(1) = 0` for the
/// plant's states, with `S_T` (and `S_e`) free at the end: they are identically zero.
pub(crate) fn scaled_time_problem<P: Plant>(
    wrapped: FreeTime<P>,
    duration: Duration,
    clock: Option<(f64, Option<f64>)>,
    x0: &[f64],
    xf: &[f64],
    desensitize: &[&str],
) -> Result<Problem<FreeTime<P>>, ProblemError> {
    let mut initial: Vec<Boundary> = x0.iter().map(|&v| Boundary::Fixed(v)).collect();
    initial.push(duration.boundary()?);
    let mut terminal: Vec<Boundary> = xf.iter().map(|&v| Boundary::Fixed(v)).collect();
    terminal.push(Boundary::Free);
    if let Some((start, end)) = clock {
        initial.push(Boundary::Fixed(start));
        terminal.push(end.map_or(Boundary::Free, Boundary::Fixed));
    }
    let appended = wrapped.appended();
    let n = wrapped.states();
    let mut problem = ProblemBuilder::new(wrapped)
        .horizon(0.0, 1.0)
        .initial(initial)
        .terminal(terminal)
        .desensitize(desensitize)
        .build()?;
    let q = desensitize.len();
    if q > 0 {
        let mut conditions = vec![Boundary::Fixed(0.0); n * q];
        for j in 0..q {
            for c in &mut conditions[j * n + n - appended..(j + 1) * n] {
                *c = Boundary::Free;
            }
        }
        problem.set_sensitivity_conditions(&conditions)?;
    }
    Ok(problem)
}
