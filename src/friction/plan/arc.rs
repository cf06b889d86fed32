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

use crate::free_time::{Duration, FreeTime, scaled_time_problem};
use crate::plant::Plant;
use crate::problem::Problem;
use crate::problem::ProblemError;

/// A plant on scaled time with its duration `T` and the real time `e` appended to the state
/// (`[x, T, e]`): the [`FreeTime`] wrapper with [`crate::free_time::Clock::State`].
pub type TimedArc<P> = FreeTime<P>;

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
    scaled_time_problem(
        FreeTime::with_clock_state(plant),
        duration,
        Some((t_start, end)),
        x0,
        xf,
        desensitize,
    )
}
