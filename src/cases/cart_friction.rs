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
//! force, guards, resets and jump maps.

use crate::friction::FrictionPlant;
use crate::plant::Scalar;

/// Parameter names, in the order of every parameter vector.
pub const PARAMETER_NAMES: [&str; 5] = ["k", "M", "m", "Fc", "Fs"];

/// The horizon of the task [s].
pub const FINAL_TIME: f64 = 3.0;

/// The window after `tf` in which the residual vibration is measured [s].
pub const RESIDUAL_WINDOW: f64 = 10.0;

/// The target state `[x_c, v_c, x_p, v_p]`.
pub const TARGET: [f64; 4] = [1.0, 0.0, 1.0, 0.0];

/// The cart–spring–payload plant; the fields are the nominal parameter values.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CartFriction {
    /// Spring stiffness `k` [N/m] (nominal 2).
    pub k: f64,
    /// Cart mass `M` [kg] (nominal 1).
    pub cart_mass: f64,
    /// Payload mass `m` [kg] (nominal 0.5).
    pub payload_mass: f64,
    /// Coulomb friction on the cart `Fc` [N] (nominal 0.4).
    pub coulomb: f64,
    /// Stiction on the cart `Fs` [N] (nominal 0.4).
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
