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

use crate::error::ProblemError;
use crate::plant::{Plant, Scalar};
use crate::problem::{Boundary, Problem, ProblemBuilder};

/// An autonomous plant on the scaled time `s ∈ [0, 1]`, with the duration `T` appended to the state.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FreeTime<P> {
    /// The wrapped plant.
    pub plant: P,
    /// The time at `s = 0` (only passed on to the plant's `t` argument).
    pub t0: f64,
}

impl<P: Plant> FreeTime<P> {
    /// Wraps `plant`, with its arc starting at `t0`.
    pub fn new(plant: P, t0: f64) -> Self {
        Self { plant, t0 }
    }

    /// Index of the duration `T` in the state.
    pub fn duration_index(&self) -> usize {
        self.plant.states()
    }
}

impl<P: Plant> Plant for FreeTime<P> {
    fn state_names(&self) -> Vec<String> {
        let mut names = self.plant.state_names();
        names.push("T".into());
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
        let n = x.len() - 1;
        let duration = x[n];
        let t = self.t0 + s * duration.re();
        self.plant.dynamics(t, &x[..n], u, p, &mut dx[..n]);
        for d in &mut dx[..n] {
            *d *= duration;
        }
        dx[n] = T::from(0.0);
    }
    fn running_cost<T: Scalar>(&self, s: f64, x: &[T], u: &[T]) -> T {
        let n = x.len() - 1;
        let t = self.t0 + s * x[n].re();
        self.plant.running_cost(t, &x[..n], u) * x[n]
    }
    fn terminal_cost<T: Scalar>(&self, x: &[T]) -> T {
        self.plant.terminal_cost(&x[..x.len() - 1])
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
    let mut terminal: Vec<Boundary> = xf.iter().map(|&v| Boundary::Fixed(v)).collect();
    terminal.push(Boundary::Free);
    let wrapped = FreeTime::new(plant, t0);
    let n = wrapped.states();
    let mut problem = ProblemBuilder::new(wrapped)
        .horizon(0.0, 1.0)
        .initial(initial)
        .terminal(terminal)
        .desensitize(desensitize)
        .build()?;
    // S_T ≡ 0: its terminal condition would repeat the initial one.
    let q = desensitize.len();
    let mut conditions = vec![Boundary::Fixed(0.0); n * q];
    for j in 0..q {
        conditions[j * n + n - 1] = Boundary::Free;
    }
    problem.set_sensitivity_conditions(&conditions)?;
    Ok(problem)
}
