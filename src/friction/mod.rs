//! Plants with exact Coulomb friction and stiction, for any mechanism.
//!
//! A [`FrictionPlant`] is written once, like a [`Plant`], except that its dynamics take the
//! friction force `F` as one more input: the user writes Newton's law with `- F` where the
//! friction acts, names the *slip-velocity* state `w` (the relative velocity of the sliding
//! surfaces) and gives the Coulomb level `Fc(p)` and the stiction level `Fs(p) ≥ Fc(p)`, as
//! functions of the parameters so that they may be uncertain themselves.
//!
//! Everything else is derived:
//!
//! * **the modes.** Sliding in direction `s = ±1` is the smooth plant with `F = s Fc`. The stuck
//!   mode is the plant with the *holding force* `F = F_h(t, x, u, p)`, the force that keeps the
//!   surfaces together: the root of `f_w(t, x, u, p, F) = 0`, the slip acceleration. `f` must be
//!   affine in `F` (it is in every Newton–Euler model, since a force enters linearly), so
//!   `F_h = -f_w(F = 0) / (∂f_w/∂F)`, with `∂f_w/∂F` by one forward-mode AD evaluation; the
//!   result is generic over the scalar, so the stuck mode is as differentiable as any plant.
//! * **the stiction rule.** At `w = 0` the plant sticks while `|F_h| ≤ Fs` and otherwise slides
//!   in the direction of `F_h` (the net drive); a stuck plant breaks away when `|F_h|` reaches
//!   `Fs`.
//! * **smoothed models** for planning by continuation: `F = Fc tanh(w/ε)` or
//!   `F = Fc w/√(w² + ε²)` ([`FrictionModel`]).
//!
//! [`WithFriction`] turns a friction plant and one [`FrictionModel`] into an ordinary
//! [`Plant`], so that every solver of the library (shooting, collocation, free-time and multi-arc
//! problems, sensitivities, costates) works on each mode unchanged.
//!
//! The *exact* plant, with events, is [`StickSlip`], a [`crate::hybrid::HybridPlant`] (modes,
//! guards, resets and the stiction rule in [`hybrid`]); [`simulate()`] runs it with dense
//! output, the mode history and the friction work, [`sensitivities()`] gives `∂x/∂η` through
//! the sticks, breakaways and reversals, and [`apply_plan`] / [`feed_forward`] evaluate an
//! open-loop plan on it (`u = 0` after `tf`).
//!
//! # A custom friction plant
//!
//! A block on a rail (mass 1, Coulomb friction 0.4) pulls a payload (mass 0.5) through a spring
//! of stiffness `k`; the friction force `f` enters the dynamics once, with its sign. The
//! library plans with exact friction and replays the plan on the event-driven plant (the same
//! block is in the README; the built-in version is [`crate::cases::cart_friction`]):
//!
//! ```
//! use desens::friction::{self, FrictionPlant};
//! use desens::friction::plan::{ArcMode, FrictionTask, PlanOptions, plan_nominal};
//! use desens::hybrid::HybridOptions;
//! use desens::plant::Scalar;
//!
//! #[derive(Clone)]
//! struct Sled; // a block on a rail pulling a payload through a spring of stiffness k
//!
//! impl FrictionPlant for Sled {
//!     fn state_names(&self) -> Vec<String> { ["x", "v", "y", "w"].map(String::from).to_vec() }
//!     fn control_names(&self) -> Vec<String> { vec!["u".into()] }
//!     fn parameter_names(&self) -> Vec<String> { vec!["k".into()] }
//!     fn nominal_parameters(&self) -> Vec<f64> { vec![2.0] }
//!     fn dynamics<T: Scalar>(&self, _t: f64, x: &[T], u: &[T], p: &[T], f: T, dx: &mut [T]) {
//!         let spring = p[0] * (x[0] - x[2]);
//!         dx[0] = x[1];
//!         dx[1] = u[0] - spring - f; // the friction force enters once, with its sign
//!         dx[2] = x[3];
//!         dx[3] = spring * 2.0;
//!     }
//!     fn running_cost<T: Scalar>(&self, _t: f64, _x: &[T], u: &[T]) -> T { u[0] * u[0] * 0.5 }
//!     fn control_affine(&self) -> bool { true }
//!     fn cost_quadratic_in_control(&self) -> bool { true }
//!     fn slip_velocity(&self) -> usize { 1 }
//!     fn coulomb<T: Scalar>(&self, _p: &[T]) -> T { T::from(0.4) }
//! }
//!
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let task = FrictionTask { x0: vec![0.0; 4], xf: vec![1.0, 0.0, 1.0, 0.0], tf: 3.0,
//!                           desensitize: vec!["k".into()] };
//! let plan = plan_nominal(&Sled, &task, &PlanOptions::default())?;
//! // One forward arc over the whole horizon, then the stick at tf.
//! assert_eq!(plan.structure()[0].mode, ArcMode::Forward);
//! assert!((plan.cost - 0.9192676450).abs() < 1e-6);
//! // Replayed on the event-driven plant (stick–slip, stiction), it ends at rest.
//! let options = HybridOptions { breakpoints: plan.breakpoints(), ..HybridOptions::default() };
//! let sim = friction::apply_plan(&Sled, &[2.0], &[0.0; 4], 0.0, 3.0, 5.0,
//!                                |t, u| u.copy_from_slice(plan.control(t).as_slice()), &options)?;
//! let end = sim.trajectory.state(5.0);
//! assert!((end[0] - 1.0).abs() < 1e-5 && (end[2] - 1.0).abs() < 1e-5);
//! # Ok(())
//! # }
//! ```

use num_dual::Dual;

mod equations;
mod events;
pub mod hybrid;

pub use equations::{ExprFrictionPlant, FrictionEquations, FrictionLevel};
pub use events::{apply_plan, feed_forward, sensitivities, simulate};
pub use hybrid::{Mode, StickSlip};

use crate::plant::{Plant, Scalar};
use crate::pmp::Buf;
use crate::problem::ProblemError;

pub mod direct;
pub mod plan;
pub mod smoothed;

/// A plant whose dynamics contain one Coulomb friction force with stiction.
///
/// Requirements: the dynamics are affine in the friction force `F` and its slip acceleration
/// `∂f_w/∂F` is nonzero (the friction acts on the slip velocity); `Fc(p) > 0` and
/// `Fs(p) ≥ Fc(p)` at the parameter values used. Apart from `F` the requirements of [`Plant`]
/// hold (smooth in `x`, `u` and the desensitized parameters).
pub trait FrictionPlant {
    /// Names of the state components.
    fn state_names(&self) -> Vec<String>;
    /// Names of the controls.
    fn control_names(&self) -> Vec<String>;
    /// Names of the parameters.
    fn parameter_names(&self) -> Vec<String>;
    /// Nominal parameter values, in the order of [`FrictionPlant::parameter_names`].
    fn nominal_parameters(&self) -> Vec<f64>;
    /// The dynamics with the friction force `friction` given: `dx = f(t, x, u, p, F)`; `dx`
    /// arrives filled with zeros.
    fn dynamics<T: Scalar>(&self, t: f64, x: &[T], u: &[T], p: &[T], friction: T, dx: &mut [T]);
    /// The running cost `L(t, x, u)`.
    fn running_cost<T: Scalar>(&self, t: f64, x: &[T], u: &[T]) -> T;
    /// The terminal cost; zero by default.
    fn terminal_cost<T: Scalar>(&self, _x: &[T]) -> T {
        T::from(0.0)
    }
    /// True when `f` is affine in `u` (for every fixed `F`).
    fn control_affine(&self) -> bool {
        false
    }
    /// True when `L` is quadratic (or affine) in `u`.
    fn cost_quadratic_in_control(&self) -> bool {
        false
    }
    /// Index of the slip-velocity state `w` in the state vector.
    fn slip_velocity(&self) -> usize;
    /// The Coulomb friction level `Fc(p) > 0` (the force while sliding).
    fn coulomb<T: Scalar>(&self, p: &[T]) -> T;
    /// The stiction level `Fs(p) ≥ Fc(p)` (the largest holding force); `Fc` by default.
    fn stiction<T: Scalar>(&self, p: &[T]) -> T {
        self.coulomb(p)
    }
    /// Checks the parameter values beyond finiteness (for example positive masses), for the
    /// event-driven simulation and its sensitivities; accepts every finite vector by default.
    /// Report the first bad value as [`crate::hybrid::HybridError::InvalidParameter`].
    fn validate_parameters(&self, _p: &[f64]) -> Result<(), crate::hybrid::HybridError> {
        Ok(())
    }
    /// Number of extra power terms integrated by the event-driven simulation as work outputs
    /// (after the friction work, see [`hybrid`]); none by default.
    fn power_terms(&self) -> usize {
        0
    }
    /// The power terms at `(t, x, u, p)` with the friction force `friction` (e.g. the input
    /// power `u v`), into `out` (length [`FrictionPlant::power_terms`], arriving zeroed).
    fn power<T: Scalar>(
        &self,
        _t: f64,
        _x: &[T],
        _u: &[T],
        _p: &[T],
        _friction: T,
        _out: &mut [T],
    ) {
    }
    /// Number of states.
    fn states(&self) -> usize {
        self.state_names().len()
    }
    /// Number of controls.
    fn controls(&self) -> usize {
        self.control_names().len()
    }
    /// Number of parameters.
    fn parameters(&self) -> usize {
        self.parameter_names().len()
    }
}

/// Which friction force a [`WithFriction`] plant applies.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum FrictionModel {
    /// Sliding: `F = sign · Fc`. `sign` is `+1` (forward, `w > 0`) or `-1` (backward) for the
    /// exact modes; values inside `(-1, 1)` scale the friction down, for a homotopy between
    /// modes.
    Sliding {
        /// The direction of motion, in `[-1, 1]`.
        sign: f64,
    },
    /// Stuck: `F = F_h`, the holding force, so that the slip acceleration vanishes.
    Stuck,
    /// Smoothed: `F = Fc tanh(w/ε)`, `ε > 0`.
    Tanh {
        /// Velocity scale of the smoothing.
        eps: f64,
    },
    /// Smoothed: `F = Fc w / √(w² + ε²)`, `ε > 0`.
    Sqrt {
        /// Velocity scale of the smoothing.
        eps: f64,
    },
}

impl FrictionModel {
    /// Forward sliding, `F = +Fc`.
    pub const FORWARD: FrictionModel = FrictionModel::Sliding { sign: 1.0 };
    /// Backward sliding, `F = -Fc`.
    pub const BACKWARD: FrictionModel = FrictionModel::Sliding { sign: -1.0 };

    /// Checks `ε` (finite, positive) or the sliding sign (in `[-1, 1]`).
    pub fn validate(&self) -> Result<(), ProblemError> {
        match *self {
            FrictionModel::Tanh { eps } | FrictionModel::Sqrt { eps }
                if !(eps.is_finite() && eps > 0.0) =>
            {
                Err(ProblemError::InvalidParameter {
                    name: "friction eps".into(),
                    value: eps,
                    reason: "must be finite and positive",
                })
            }
            FrictionModel::Sliding { sign } if !(sign.abs() <= 1.0) => {
                Err(ProblemError::InvalidParameter {
                    name: "sliding sign".into(),
                    value: sign,
                    reason: "must lie in [-1, 1]",
                })
            }
            _ => Ok(()),
        }
    }
}

/// The holding force `F_h` of the stuck mode: the `F` at which the slip acceleration
/// `f_w(t, x, u, p, F)` vanishes, `F_h = -f_w(F = 0) / (∂f_w/∂F)` (exact for dynamics affine in
/// `F`; the derivative by forward-mode AD). Generic over the scalar. Returns NaN when
/// `∂f_w/∂F = 0` (the friction does not act on the slip velocity).
pub fn holding_force<P: FrictionPlant, T: Scalar>(
    plant: &P,
    t: f64,
    x: &[T],
    u: &[T],
    p: &[T],
) -> T {
    let n = x.len();
    let (xd, ud, pd) = (lift(x), lift(u), lift(p));
    let mut dx: Buf<Dual<T>> = Buf::from_elem(Dual::from_re(T::from(0.0)), n);
    let f = Dual::new(T::from(0.0), T::from(1.0));
    plant.dynamics(t, &xd, &ud, &pd, f, &mut dx);
    let w = plant.slip_velocity();
    let (a, b) = (dx[w].re, dx[w].eps);
    if b.re() == 0.0 {
        return T::from(f64::NAN);
    }
    -a / b
}

/// `v` lifted to first-order duals with zero derivative, on the stack for up to 8 values (no
/// allocation in the simulator's hot loop, where the holding force is evaluated at every step
/// of a stuck arc and at every guard evaluation).
pub(crate) fn lift<T: Scalar>(v: &[T]) -> Buf<Dual<T>> {
    v.iter().map(|&a| Dual::from_re(a)).collect()
}

/// The friction force that `model` applies at `(t, x, u, p)`.
pub fn friction_force<P: FrictionPlant, T: Scalar>(
    plant: &P,
    model: FrictionModel,
    t: f64,
    x: &[T],
    u: &[T],
    p: &[T],
) -> T {
    let fc = plant.coulomb(p);
    match model {
        FrictionModel::Sliding { sign } => fc * sign,
        FrictionModel::Stuck => holding_force(plant, t, x, u, p),
        FrictionModel::Tanh { eps } => fc * (x[plant.slip_velocity()] / eps).tanh(),
        FrictionModel::Sqrt { eps } => {
            let w = x[plant.slip_velocity()];
            fc * w / (w * w + eps * eps).sqrt()
        }
    }
}

/// A [`FrictionPlant`] with one [`FrictionModel`]: an ordinary, smooth [`Plant`].
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct WithFriction<P> {
    /// The friction plant.
    pub plant: P,
    /// The friction force it applies.
    pub model: FrictionModel,
}

impl<P: FrictionPlant> WithFriction<P> {
    /// `plant` with the friction `model` (checked by [`FrictionModel::validate`]).
    pub fn new(plant: P, model: FrictionModel) -> Result<Self, ProblemError> {
        model.validate()?;
        Ok(Self { plant, model })
    }
}

impl<P: FrictionPlant> Plant for WithFriction<P> {
    fn state_names(&self) -> Vec<String> {
        self.plant.state_names()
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
    fn dynamics<T: Scalar>(&self, t: f64, x: &[T], u: &[T], p: &[T], dx: &mut [T]) {
        let f = friction_force(&self.plant, self.model, t, x, u, p);
        self.plant.dynamics(t, x, u, p, f, dx);
        if self.model == FrictionModel::Stuck {
            // Exactly zero slip acceleration (the holding force makes it vanish up to round-off).
            dx[self.plant.slip_velocity()] = T::from(0.0);
        }
    }
    fn running_cost<T: Scalar>(&self, t: f64, x: &[T], u: &[T]) -> T {
        self.plant.running_cost(t, x, u)
    }
    fn terminal_cost<T: Scalar>(&self, x: &[T]) -> T {
        self.plant.terminal_cost(x)
    }
    fn control_affine(&self) -> bool {
        // F_h is affine in u when f is, so the stuck mode stays control-affine.
        self.plant.control_affine()
    }
    fn cost_quadratic_in_control(&self) -> bool {
        self.plant.cost_quadratic_in_control()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cases::cart_friction::CartFriction;

    #[test]
    fn holding_force_is_the_net_drive_of_the_cart() {
        let cart = CartFriction::default();
        let p = cart.nominal_parameters();
        let x = [0.3, 0.0, 0.1, 0.2];
        let u = [0.7];
        // M v_c' = u - k (x_c - x_p) - F  ⇒  F_h = u - k (x_c - x_p).
        let fh: f64 = holding_force(&cart, 0.0, &x, &u, &p);
        assert!((fh - (0.7 - 2.0 * (0.3 - 0.1))).abs() < 1e-14, "{fh}");
        let stuck = WithFriction::new(cart, FrictionModel::Stuck).expect("valid model");
        let mut dx = [0.0; 4];
        stuck.dynamics(0.0, &x, &u, &p, &mut dx);
        assert_eq!(dx[1], 0.0);
        // The payload still feels the spring.
        assert!((dx[3] - 2.0 * (0.3 - 0.1) / 0.5).abs() < 1e-14);
    }

    #[test]
    fn holding_force_is_differentiable() {
        let cart = CartFriction::default();
        let p: Vec<Dual<f64>> = cart
            .nominal_parameters()
            .iter()
            .enumerate()
            .map(|(i, &v)| Dual::new(v, if i == 0 { 1.0 } else { 0.0 }))
            .collect();
        let x: Vec<Dual<f64>> = [0.3, 0.0, 0.1, 0.2]
            .iter()
            .map(|&v| Dual::from_re(v))
            .collect();
        let u = [Dual::from_re(0.7)];
        let fh = holding_force(&cart, 0.0, &x, &u, &p);
        // ∂F_h/∂k = -(x_c - x_p).
        assert!((fh.eps + 0.2).abs() < 1e-14, "{}", fh.eps);
    }

    #[test]
    fn bad_models_are_rejected() {
        assert!(FrictionModel::Tanh { eps: 0.0 }.validate().is_err());
        assert!(FrictionModel::Sliding { sign: 1.5 }.validate().is_err());
        assert!(FrictionModel::FORWARD.validate().is_ok());
    }
}
