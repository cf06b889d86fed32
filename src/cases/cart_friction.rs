//! A second friction plant: a cart with Coulomb friction pulling a payload through a spring.
//!
//! A cart of mass `M` on a rail, with Coulomb friction `Fc` and stiction `Fs`, carries a payload
//! of mass `m` on a spring of stiffness `k` (the uncertain parameter); a force `u` acts on the
//! cart. With the state `x = [x_c, v_c, x_p, v_p]`:
//!
//! ```text
//! M v_c' = u − k (x_c − x_p) − F,      m v_p' = k (x_c − x_p),
//! ```
//!
//! where `F = Fc sign(v_c)` while the cart slides, and the cart is stuck while `v_c = 0` and
//! `|u − k (x_c − x_p)| ≤ Fs`. The task: rest to rest from all zeros to `x_c = x_p = 1 m` in
//! `tf = 3 s`, with `u = 0` after `tf` and the cost `∫ u²/2 dt`. The residual vibration is the
//! peak spring deflection `|x_c − x_p|` on `[tf, tf + 10 s]`, on the event-driven plant.
//!
//! The plant is written once, as a [`FrictionPlant`]; the library derives its modes, holding
//! force, guards, resets and jump maps. The indirect plans come from
//! [`crate::friction::plan`]; [`direct_nominal`] and [`direct_robust`] plan by the generic
//! direct method on the event-driven plant ([`crate::friction::direct`]), and
//! [`peak_deflection`] measures the residual vibration of any open-loop control.

use crate::friction::direct::{
    self, DirectError, DirectOptions, DirectPlan, SensitivityConditions,
};
use crate::friction::plan::conditions::after_stick_conditions;
use crate::friction::plan::{FrictionPlanError, FrictionTask, PlanOptions};
use crate::friction::{self, FrictionPlant};
use crate::hybrid::{HybridError, HybridOptions};
use crate::plant::Scalar;

/// Parameter names, in the order of every parameter vector.
pub const PARAMETER_NAMES: [&str; 5] = ["k", "M", "m", "Fc", "Fs"];

/// The horizon of the task \[s\].
pub const FINAL_TIME: f64 = 3.0;

/// The window after `tf` in which the residual vibration is measured \[s\].
pub const RESIDUAL_WINDOW: f64 = 10.0;

/// The target state `[x_c, v_c, x_p, v_p]`.
pub const TARGET: [f64; 4] = [1.0, 0.0, 1.0, 0.0];

/// The cart–spring–payload plant; the fields are the nominal parameter values.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CartFriction {
    /// Spring stiffness `k` [N/m] (nominal 2).
    pub k: f64,
    /// Cart mass `M` \[kg\] (nominal 1).
    pub cart_mass: f64,
    /// Payload mass `m` \[kg\] (nominal 0.5).
    pub payload_mass: f64,
    /// Coulomb friction on the cart `Fc` \[N\] (nominal 0.4).
    pub coulomb: f64,
    /// Stiction on the cart `Fs` \[N\] (nominal 0.4).
    pub stiction: f64,
}

impl Default for CartFriction {
    fn default() -> Self {
        Self {
            k: 2.0,
            cart_mass: 1.0,
            payload_mass: 0.5,
            coulomb: 0.4,
            stiction: 0.4,
        }
    }
}

impl FrictionPlant for CartFriction {
    fn state_names(&self) -> Vec<String> {
        ["x_c", "v_c", "x_p", "v_p"].map(String::from).to_vec()
    }
    fn control_names(&self) -> Vec<String> {
        vec!["u".into()]
    }
    fn parameter_names(&self) -> Vec<String> {
        PARAMETER_NAMES.map(String::from).to_vec()
    }
    fn nominal_parameters(&self) -> Vec<f64> {
        vec![
            self.k,
            self.cart_mass,
            self.payload_mass,
            self.coulomb,
            self.stiction,
        ]
    }
    fn dynamics<T: Scalar>(&self, _t: f64, x: &[T], u: &[T], p: &[T], friction: T, dx: &mut [T]) {
        let (k, cart, payload) = (p[0], p[1], p[2]);
        let spring = k * (x[0] - x[2]);
        dx[0] = x[1];
        dx[1] = (u[0] - spring - friction) / cart;
        dx[2] = x[3];
        dx[3] = spring / payload;
    }
    fn running_cost<T: Scalar>(&self, _t: f64, _x: &[T], u: &[T]) -> T {
        u[0] * u[0] * 0.5
    }
    fn control_affine(&self) -> bool {
        true
    }
    fn cost_quadratic_in_control(&self) -> bool {
        true
    }
    fn slip_velocity(&self) -> usize {
        1
    }
    fn coulomb<T: Scalar>(&self, p: &[T]) -> T {
        p[3]
    }
    fn stiction<T: Scalar>(&self, p: &[T]) -> T {
        p[4]
    }
}

/// The rest-to-rest task, desensitized with respect to `k`.
pub fn task() -> FrictionTask {
    FrictionTask {
        x0: vec![0.0; 4],
        xf: TARGET.to_vec(),
        tf: FINAL_TIME,
        desensitize: vec!["k".into()],
    }
}

/// The robust conditions on `S_k(tf)` for the direct method: the after-stick conditions
/// generated from the saltation matrix of the final stick
/// ([`crate::friction::plan::conditions::after_stick_conditions`]): `Ξ S⁻ = 0` asks
/// `S_xc = S_xp = S_vp = 0` and leaves `S_vc` free (a cart that arrives with a small velocity
/// sticks a little later instead).
pub fn robust_conditions() -> Result<SensitivityConditions, FrictionPlanError> {
    let after = after_stick_conditions(&CartFriction::default(), &TARGET, &[0.0], 1.0, &[])?;
    Ok(SensitivityConditions::Rows(after.conditions))
}

/// The direct method's options for the cart: [`DirectOptions::default`] with `intervals`
/// grid intervals.
pub fn direct_options(intervals: usize) -> DirectOptions {
    DirectOptions {
        intervals,
        ..DirectOptions::default()
    }
}

/// The nominal plan by the direct method on the event-driven plant, from `guess(t)`.
pub fn direct_nominal<G: Fn(f64) -> f64>(
    guess: G,
    options: &DirectOptions,
) -> Result<DirectPlan, DirectError> {
    direct::plan(
        &CartFriction::default(),
        &task(),
        &SensitivityConditions::None,
        |t, u| u[0] = guess(t),
        options,
    )
}

/// The robust plan by the generic robust direct method ([`direct::plan_robust`]): from the
/// one-mode robust arc of the indirect planner, with `x(tf) = x_f` and the generated
/// after-stick conditions ([`robust_conditions`]) on the event-driven plant, on `intervals`
/// grid intervals with [`DirectOptions::robust`].
pub fn direct_robust(intervals: usize) -> Result<direct::RobustDirectPlan, DirectError> {
    direct::plan_robust(
        &CartFriction::default(),
        &task(),
        &PlanOptions::default(),
        None,
        &DirectOptions::robust(intervals),
    )
}

/// Peak spring deflection `max |x_c − x_p|` on `[tf, tf + 10 s]` of the open-loop control
/// `control` (and `u = 0` after `tf`) on the event-driven plant with stiffness `k`, from rest at
/// the origin; `breakpoints` are the times where the control jumps or has kinks. The maximum
/// is taken over the integrator's points and 4001 samples of the dense output.
pub fn peak_deflection<C: Fn(f64, &mut [f64])>(
    control: C,
    breakpoints: Vec<f64>,
    k: f64,
) -> Result<f64, HybridError> {
    let cart = CartFriction {
        k,
        ..CartFriction::default()
    };
    let options = HybridOptions {
        breakpoints,
        ..HybridOptions::default()
    };
    let sim = friction::apply_plan(
        &cart,
        &cart.nominal_parameters(),
        &[0.0; 4],
        0.0,
        FINAL_TIME,
        FINAL_TIME + RESIDUAL_WINDOW,
        control,
        &options,
    )?;
    let traj = &sim.trajectory;
    let mut peak: f64 = 0.0;
    for (t, x) in traj.times.iter().zip(&traj.states) {
        if *t >= FINAL_TIME {
            peak = peak.max((x[0] - x[2]).abs());
        }
    }
    for i in 0..=4000 {
        let x = traj.state(FINAL_TIME + RESIDUAL_WINDOW * i as f64 / 4000.0);
        peak = peak.max((x[0] - x[2]).abs());
    }
    Ok(peak)
}
