//! The user's side of the library: a plant model written once, generic over the scalar type.
//!
//! A [`Plant`] states its dimensions, its dynamics `x' = f(t, x, u, p)` and its cost
//! `J = φ(x(tf)) + ∫ L(t, x, u) dt`. Every method is generic over a [`Scalar`], a forward-mode
//! automatic-differentiation number from `num-dual` (plain `f64` included). The library evaluates
//! the same code with nested dual numbers to obtain every derivative the indirect method needs:
//! `f_x`, `f_η` for the sensitivity equations, the Hamiltonian gradient for the costates, and the
//! derivatives of those for the shooting Jacobian. No derivative is ever written by hand.
//!
//! ```
//! use desens::plant::{Plant, Scalar};
//!
//! /// A double integrator q'' = u with the state x = [q, q'].
//! struct DoubleIntegrator;
//!
//! impl Plant for DoubleIntegrator {
//!     fn state_names(&self) -> Vec<String> { vec!["q".into(), "q'".into()] }
//!     fn control_names(&self) -> Vec<String> { vec!["u".into()] }
//!     fn parameter_names(&self) -> Vec<String> { vec![] }
//!     fn nominal_parameters(&self) -> Vec<f64> { vec![] }
//!     fn dynamics<T: Scalar>(&self, _t: f64, x: &[T], u: &[T], _p: &[T], dx: &mut [T]) {
//!         dx[0] = x[1];
//!         dx[1] = u[0];
//!     }
//!     fn running_cost<T: Scalar>(&self, _t: f64, _x: &[T], u: &[T]) -> T {
//!         u[0] * u[0] * 0.5
//!     }
//!     fn control_affine(&self) -> bool { true }
//!     fn cost_quadratic_in_control(&self) -> bool { true }
//! }
//! # let _ = DoubleIntegrator.states();
//! ```

use num_dual::DualNum;

/// The scalar type a plant is evaluated with: `f64` or any (nested) `num-dual` number over `f64`.
pub trait Scalar: DualNum<Primitive = f64> + Copy + 'static {}
impl<T: DualNum<Primitive = f64> + Copy + 'static> Scalar for T {}

/// A controlled plant `x' = f(t, x, u, p)` with a Bolza cost.
///
/// Requirements: `f`, `L` and `φ` must be at least three times differentiable in `x`, `u` and the
/// desensitized parameters where the solver integrates (the shooting Jacobian of a desensitized
/// problem contains third derivatives of `f`). Non-smooth terms such as `sign()` are allowed where
/// the caller handles the switching (events) or smooths them.
pub trait Plant {
    /// Names of the state components, one per state (their number is `n`).
    fn state_names(&self) -> Vec<String>;
    /// Names of the control inputs (their number is `m`).
    fn control_names(&self) -> Vec<String>;
    /// Names of the model parameters (their number is `p`); uncertain ones are chosen by name.
    fn parameter_names(&self) -> Vec<String>;
    /// Nominal values of the parameters, in the order of [`Plant::parameter_names`].
    fn nominal_parameters(&self) -> Vec<f64>;

    /// The dynamics `dx = f(t, x, u, p)`; `dx` has length `n` and arrives filled with zeros.
    fn dynamics<T: Scalar>(&self, t: f64, x: &[T], u: &[T], p: &[T], dx: &mut [T]);

    /// The running cost `L(t, x, u)`.
    fn running_cost<T: Scalar>(&self, t: f64, x: &[T], u: &[T]) -> T;

    /// The terminal cost `φ(x(tf))`; zero by default.
    fn terminal_cost<T: Scalar>(&self, _x: &[T]) -> T {
        T::from(0.0)
    }

    /// True when `f` is affine in `u`. Together with [`Plant::cost_quadratic_in_control`] it makes
    /// `H` quadratic in `u`, and `u*` then follows from one Newton step on `∂H/∂u = 0`.
    fn control_affine(&self) -> bool {
        false
    }

    /// True when `L` is quadratic (or affine) in `u`.
    fn cost_quadratic_in_control(&self) -> bool {
        false
    }

    /// Number of states `n`.
    fn states(&self) -> usize {
        self.state_names().len()
    }
    /// Number of controls `m`.
    fn controls(&self) -> usize {
        self.control_names().len()
    }
    /// Number of parameters `p`.
    fn parameters(&self) -> usize {
        self.parameter_names().len()
    }
}

/// The directional derivative of the dynamics in the state, `jv = f_x(t, x, u, p) · v`, by one
/// forward-mode pass of the plant's generic [`Plant::dynamics`] on dual numbers
/// (`x + ε v`, `u` and `p` held fixed).
///
/// This is the Jacobian–vector product that implicit integrators and forward sensitivities
/// need; it costs about two evaluations of `f` and never forms `f_x`. The dual buffers live on
/// the stack for up to 8 states, controls and parameters, so a hot loop does not allocate.
/// `jv` must have `plant.states()` entries (a shorter `jv` receives the leading entries).
pub fn jacobian_vector<P: Plant + ?Sized>(
    plant: &P,
    t: f64,
    x: &[f64],
    u: &[f64],
    p: &[f64],
    v: &[f64],
    jv: &mut [f64],
) {
    use num_dual::Dual;
    type DualBuf = smallvec::SmallVec<[Dual<f64>; 8]>;
    let xd: DualBuf = x.iter().zip(v).map(|(&a, &b)| Dual::new(a, b)).collect();
    let ud: DualBuf = u.iter().map(|&a| Dual::from_re(a)).collect();
    let pd: DualBuf = p.iter().map(|&a| Dual::from_re(a)).collect();
    let mut out: DualBuf = smallvec::SmallVec::from_elem(Dual::from_re(0.0), x.len());
    plant.dynamics(t, &xd, &ud, &pd, &mut out);
    for (j, o) in jv.iter_mut().zip(&out) {
        *j = o.eps;
    }
}
