//! The event-driven friction plant's user-facing functions: simulation, sensitivities and the
//! evaluation of open-loop plans (see [`super::hybrid`] for the modes and the stiction rule).

use std::cell::RefCell;

use super::FrictionPlant;
use super::hybrid::{Mode, StickSlip};
use crate::hybrid::{self, HybridError, HybridOptions, HybridSensitivity, HybridSimulation};
use crate::plant::Plant;
use crate::problem::Problem;
use crate::solution::Solution;

/// Simulates the friction `plant` with exact Coulomb friction and stiction (the modes, guards,
/// resets and stiction rule of [`super::hybrid`]) from `x0` over `[t_start, t_end]`, under the
/// control `control(t, u)`, which writes `u(t)` into `u`.
///
/// The outputs ([`HybridSimulation::outputs`]) are the friction work `∫ F w dt` and the plant's
/// power terms. Errors: those of [`hybrid::simulate()`], and
/// [`HybridError::InvalidFriction`] unless `0 ≤ Fc(p) ≤ Fs(p)`.
///
/// ```
/// use desens::cases::cart_friction::CartFriction;
/// use desens::friction::{self, FrictionPlant, Mode};
/// use desens::hybrid::HybridOptions;
///
/// // A cart pushed by 0.3 N (below the stiction level 0.4 N) does not move.
/// let cart = CartFriction::default();
/// let p = cart.nominal_parameters();
/// let sim = friction::simulate(&cart, &p, &[0.0; 4], 0.0, 2.0, |_, u| u[0] = 0.3, &HybridOptions::default())?;
/// assert_eq!(sim.initial_mode, Mode::Stuck);
/// assert_eq!(sim.final_state()[0], 0.0);
/// # Ok::<(), desens::hybrid::HybridError>(())
/// ```
pub fn simulate<P, C>(
    plant: &P,
    parameters: &[f64],
    x0: &[f64],
    t_start: f64,
    t_end: f64,
    control: C,
    options: &HybridOptions,
) -> Result<HybridSimulation<Mode>, HybridError>
where
    P: FrictionPlant,
    C: Fn(f64, &mut [f64]),
{
    hybrid::simulate(
        &StickSlip::new(plant),
        parameters,
        x0,
        t_start,
        t_end,
        control,
        options,
    )
}

/// Forward sensitivities of [`simulate`] (same arguments) with respect to the parameters with
/// the indices `wrt` and to the initial state, through the sticks, breakaways and reversals
/// (see [`crate::hybrid::sensitivity`]).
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
) -> Result<HybridSensitivity<Mode>, HybridError>
where
    P: FrictionPlant,
    C: Fn(f64, &mut [f64]),
{
    hybrid::sensitivities(
        &StickSlip::new(plant),
        parameters,
        x0,
        t_start,
        t_end,
        control,
        wrt,
        options,
    )
}

/// Applies an open-loop plan `control` on `[t0, tf]`, and `u = 0` on `(tf, t_end]`, to the
/// event-driven plant from `x0` at `t0`: the evaluation of a plan on the real plant. `tf` is
/// added to the breakpoints (the control may jump there), and the closure is never asked
/// after `tf`. Errors as [`simulate`], and [`HybridError::InvalidInterval`] unless
/// `t0 < tf ≤ t_end`.
#[allow(clippy::too_many_arguments)]
pub fn apply_plan<P, C>(
    plant: &P,
    parameters: &[f64],
    x0: &[f64],
    t0: f64,
    tf: f64,
    t_end: f64,
    control: C,
    options: &HybridOptions,
) -> Result<HybridSimulation<Mode>, HybridError>
where
    P: FrictionPlant,
    C: Fn(f64, &mut [f64]),
{
    if !(tf > t0 && t_end >= tf) {
        return Err(HybridError::InvalidInterval {
            t_start: t0,
            t_end: tf,
        });
    }
    let mut options = options.clone();
    options.breakpoints.push(tf);
    let feed = |t: f64, u: &mut [f64]| {
        if t <= tf {
            control(t, u);
        } else {
            u.fill(0.0);
        }
    };
    simulate(plant, parameters, x0, t0, t_end, feed, &options)
}

/// Applies a plan's `u*(t)` on `[t0, tf]` and `u = 0` on `(tf, t_end]` to the event-driven
/// friction `plant` with `parameters`, from the plan's initial state (see [`apply_plan`]).
/// `problem` is the problem the plan solves (any plant with the same states and controls, e.g.
/// a smoothed [`super::WithFriction`] model); a failure of its pointwise control is
/// [`HybridError::Plan`].
pub fn feed_forward<P: FrictionPlant, Q: Plant>(
    plant: &P,
    parameters: &[f64],
    problem: &Problem<Q>,
    plan: &Solution,
    t_end: f64,
    options: &HybridOptions,
) -> Result<HybridSimulation<Mode>, HybridError> {
    let x0 = plan.state(plan.t0);
    let failure = RefCell::new(None);
    let control = |t: f64, u: &mut [f64]| match plan.control(problem, t) {
        Ok(v) if v.len() == u.len() => u.copy_from_slice(v.as_slice()),
        Ok(_) => u.fill(f64::NAN),
        Err(e) => {
            failure.borrow_mut().get_or_insert(e);
            u.fill(f64::NAN);
        }
    };
    let result = apply_plan(
        plant,
        parameters,
        x0.as_slice(),
        plan.t0,
        plan.tf,
        t_end,
        control,
        options,
    );
    if let Some(source) = failure.into_inner() {
        return Err(HybridError::Plan { source });
    }
    result
}
