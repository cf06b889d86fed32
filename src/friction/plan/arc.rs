//! One arc of a friction plan on scaled time, with its duration and the real time as states.
//!
//! An arc of a multi-arc plan runs on `s ∈ [0, 1]` with the time change `t = e(s)`,
//!
//! ```text
//! z = [x, T, e],   dx/ds = T f(e, x, u, p),   dT/ds = 0,   de/ds = T,   L_s = T L(e, x, u).
//! ```
//!
//! `T` is the arc's duration and `e` the real time ("elapsed time"), continuous from one arc to
//! the next. With `H = L + λᵀ f` the costates obey `λ_T' = -(H + λ_e)` and `λ_e' = -T ∂H/∂t`
//! (zero for an autonomous plant). The durations are free at every junction (`λ_T⁻ = λ_T⁺ = 0`,
//! [`crate::multi_arc::Junction::Restart`]), so on every arc `H = -λ_e`:
//!
//! * when the end time is free (a motion that rests before the horizon), `λ_e(1) = 0`, so
//!   `H ≡ 0` on every arc, the free-final-time condition;
//! * when the motion must end at the horizon, `e(1) = tf` replaces it: the arcs share one
//!   Hamiltonian `H = -λ_e`, an unknown, and their durations add up to `tf`.
//!
//! That is the whole difference between a plan that rests before `tf` and one that uses the
//! whole horizon; both are solved by the same multi-arc shooting.
//!
//! The sensitivities of `T` and `e` with respect to a parameter are identically zero (`T` and the
//! switching times are unknowns of the optimisation, not functions of `η`); they are left free at
//! the end so that the robust boundary conditions stay independent.

use crate::error::ProblemError;
use crate::free_time::Duration;
use crate::plant::{Plant, Scalar};
use crate::problem::{Boundary, Problem, ProblemBuilder};

/// A plant on scaled time with its duration `T` and the real time `e` appended to the state
/// (`[x, T, e]`).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TimedArc<P> {
    /// The wrapped plant.
    pub plant: P,
}

impl<P: Plant> TimedArc<P> {
    /// Index of the duration `T` in the state (the clock `e` follows it).
    pub fn duration_index(&self) -> usize {
        self.plant.states()
    }
}

impl<P: Plant> Plant for TimedArc<P> {
    fn state_names(&self) -> Vec<String> {
        let mut names = self.plant.state_names();
        names.push("T".into());
        names.push("t".into());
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
    fn dynamics<T: Scalar>(&self, _s: f64, x: &[T], u: &[T], p: &[T], dx: &mut [T]) {
        let n = x.len() - 2;
        let duration = x[n];
        let t = x[n + 1].re();
        self.plant.dynamics(t, &x[..n], u, p, &mut dx[..n]);
        for d in &mut dx[..n] {
            *d *= duration;
        }
        dx[n] = T::from(0.0);
        dx[n + 1] = duration;
    }
    fn running_cost<T: Scalar>(&self, _s: f64, x: &[T], u: &[T]) -> T {
        let n = x.len() - 2;
        self.plant.running_cost(x[n + 1].re(), &x[..n], u) * x[n]
    }
    fn terminal_cost<T: Scalar>(&self, x: &[T]) -> T {
        self.plant.terminal_cost(&x[..x.len() - 2])
    }
    fn control_affine(&self) -> bool {
        self.plant.control_affine()
    }
    fn cost_quadratic_in_control(&self) -> bool {
        self.plant.cost_quadratic_in_control()
    }
}

/// The arc problem "steer `plant` from `x0` at the time `t_start` to `xf`", on scaled time, with
/// the duration `duration` and, when `end` is given, the end time fixed at `end`; the parameters
/// `desensitize` are desensitized (`S(0) = 0`, and `S_x(1) = 0` for the plant's states, with
/// `S_T` and `S_e` free).
pub fn timed_arc_problem<P: Plant>(
    plant: P,
    t_start: f64,
    duration: Duration,
    end: Option<f64>,
    x0: &[f64],
    xf: &[f64],
    desensitize: &[&str],
) -> Result<Problem<TimedArc<P>>, ProblemError> {
    let start_t = match duration {
        Duration::Free => Boundary::Free,
        Duration::Fixed(t) => {
            if !(t.is_finite() && t > 0.0) {
                return Err(ProblemError::InvalidParameter {
                    name: "duration".into(),
                    value: t,
                    reason: "must be finite and positive",
                });
            }
            Boundary::Fixed(t)
        }
    };
    let mut initial: Vec<Boundary> = x0.iter().map(|&v| Boundary::Fixed(v)).collect();
    initial.push(start_t);
    initial.push(Boundary::Fixed(t_start));
    let mut terminal: Vec<Boundary> = xf.iter().map(|&v| Boundary::Fixed(v)).collect();
    terminal.push(Boundary::Free);
    terminal.push(end.map_or(Boundary::Free, Boundary::Fixed));
    let wrapped = TimedArc { plant };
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
            conditions[j * n + n - 2] = Boundary::Free;
            conditions[j * n + n - 1] = Boundary::Free;
        }
        problem.set_sensitivity_conditions(&conditions)?;
    }
    Ok(problem)
}
