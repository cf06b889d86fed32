//! Test case II (paper section 5): a flexible single link driven by a geared DC motor with
//! Coulomb friction, defined exactly as in `docs/test-cases.md`.
//!
//! Angles are on the link side: `θm` motor, `θt` tip, coupling torque `Γ = c (θm - θt)`. The state
//! is `x = [θm, θm', Γ, Γ']`, the control the motor voltage `u` \[V\], and
//!
//! ```text
//! θm'' = -(v/Jm) θm' - Γ/(Jm n²) + (k/(Jm n)) (u - μr σ(θm')),
//! Γ''  = c θm'' - (c/(m L²)) Γ,
//! L    = u²/2 + (Γ/c₀)²/2        (c₀ = the nominal stiffness, a constant of the plant),
//! x(0) = 0, x(tf) = [π/2, 0, 0, 0], tf = 2 s.
//! ```
//!
//! The friction characteristic `σ` is a [`Friction`] model: the exact `sign(θm')`, or one of two
//! smoothings, `tanh(θm'/ε)` and `θm'/√(θm'² + ε²)`, which tend to `sign` as `ε → 0`. Only the
//! smoothed plants can be planned by the indirect method directly: the exact one has a switching
//! surface `θm' = 0` and, in the real plant, stiction, which [`crate::cases::stick_slip`]
//! simulates with events.
//!
//! Parameters, by name, in this order: `"c"` (link stiffness 5 Nm/rad, the uncertain one),
//! `"mu_r"` (Coulomb friction 0.5 V), `"m"` (tip mass 0.3 kg), `"L"` (link length 0.7 m),
//! `"Jm"` (motor inertia 2e-4 kg m²), `"k"` (motor constant 0.3 Nm/V), `"n"` (gear ratio 50),
//! `"v"` (viscous friction 1e-3 Nm s/rad).
//!
//! ```
//! use desens::cases::flexible_link::{self, Friction};
//!
//! let robust = flexible_link::problem(true, Friction::Tanh { eps: 0.1 })?;
//! assert_eq!(robust.desensitized_names(), vec!["c".to_string()]);
//! # Ok::<(), desens::error::ProblemError>(())
//! ```

pub mod exact;

use crate::error::ProblemError;
use crate::friction::Mode;
use crate::hybrid::{HybridError, HybridOptions, HybridSimulation};
use crate::plant::{Plant, Scalar};
use crate::problem::{Problem, ProblemBuilder};
use crate::simulate::Trajectory;

/// The friction characteristic `σ(θm')` multiplying `μr` in the motor equation.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum Friction {
    /// `tanh(θm'/ε)`, smooth; `ε > 0` [rad/s].
    Tanh {
        /// Velocity scale `ε` of the smoothing.
        eps: f64,
    },
    /// `θm'/√(θm'² + ε²)`, smooth, algebraic; `ε > 0` [rad/s].
    Sqrt {
        /// Velocity scale `ε` of the smoothing.
        eps: f64,
    },
    /// `sign(θm')` (0 at `θm' = 0`), with derivative 0: only meaningful between events, e.g. in
    /// a simulation that stops on `θm' = 0`. The real plant with stiction is
    /// [`crate::cases::stick_slip`].
    Exact,
    /// The exact Coulomb torque on an arc where the motor slides in one direction:
    /// `σ ≡ sign` (`+1` forward, `-1` backward). This is one mode of the exact model, smooth
    /// inside its arc, and what a multi-arc exact-friction plan is solved with. Values inside
    /// `(-1, 1)` scale the friction down, for a homotopy between the modes.
    Sliding {
        /// The direction of motion, `+1` or `-1` (in `[-1, 1]`).
        sign: f64,
    },
    /// The motor held by stiction: `θm'' = 0`, so `Γ'' = -(c/(m L²)) Γ` and `u` has no effect.
    /// The stuck mode of the exact model, for a rest arc of a multi-arc plan.
    Held,
}

impl Friction {
    /// `σ(w)` for the velocity `w = θm'`.
    pub fn sigma<T: Scalar>(&self, w: T) -> T {
        match *self {
            Friction::Tanh { eps } => (w / eps).tanh(),
            Friction::Sqrt { eps } => w / (w * w + eps * eps).sqrt(),
            Friction::Exact => {
                let r = w.re();
                T::from(if r > 0.0 {
                    1.0
                } else if r < 0.0 {
                    -1.0
                } else {
                    0.0
                })
            }
            Friction::Sliding { sign } => T::from(sign),
            Friction::Held => T::from(0.0),
        }
    }

    /// Checks `ε` (finite, positive) or the sliding sign (±1).
    pub fn validate(&self) -> Result<(), ProblemError> {
        match *self {
            Friction::Tanh { eps } | Friction::Sqrt { eps } if !(eps.is_finite() && eps > 0.0) => {
                Err(ProblemError::InvalidParameter {
                    name: "friction eps".into(),
                    value: eps,
                    reason: "must be finite and positive",
                })
            }
            Friction::Sliding { sign } if !(sign.abs() <= 1.0) => {
                Err(ProblemError::InvalidParameter {
                    name: "sliding sign".into(),
                    value: sign,
                    reason: "must lie in [-1, 1]",
                })
            }
            _ => Ok(()),
        }
    }

    /// The smoothing scale `ε`, `None` for the exact and sliding models.
    pub fn eps(&self) -> Option<f64> {
        match *self {
            Friction::Tanh { eps } | Friction::Sqrt { eps } => Some(eps),
            Friction::Exact | Friction::Sliding { .. } | Friction::Held => None,
        }
    }
}

/// The flexible-link plant. The fields are the nominal parameter values; `c` is also the
/// constant `c₀` of the running cost.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FlexibleLink {
    /// Link stiffness `c` [Nm/rad] (nominal 5).
    pub c: f64,
    /// Coulomb friction `μr`, as the balancing voltage \[V\] (nominal 0.5).
    pub mu_r: f64,
    /// Tip mass `m` \[kg\] (nominal 0.3).
    pub m: f64,
    /// Link length `L` \[m\] (nominal 0.7).
    pub length: f64,
    /// Motor inertia `Jm` [kg m²] (nominal 2e-4).
    pub jm: f64,
    /// Motor constant `k` [Nm/V] (nominal 0.3).
    pub k: f64,
    /// Gear ratio `n` (nominal 50).
    pub n: f64,
    /// Viscous friction `v` on the motor shaft [Nm s/rad] (nominal 1e-3).
    pub v: f64,
    /// Friction characteristic `σ`.
    pub friction: Friction,
}

impl Default for FlexibleLink {
    /// The nominal plant of Table 1 with exact friction.
    fn default() -> Self {
        Self::new(Friction::Exact)
    }
}

/// Parameter names, in the order of [`Plant::parameter_names`] and of every parameter vector.
pub const PARAMETER_NAMES: [&str; 8] = ["c", "mu_r", "m", "L", "Jm", "k", "n", "v"];

/// Final time of test case II.
pub const FINAL_TIME: f64 = 2.0;

/// Length of the window `[tf, tf + 5 s]` in which the residual vibration is measured.
pub const RESIDUAL_WINDOW: f64 = 5.0;

/// The parameter vector, unpacked.
pub(crate) struct Parameters<T> {
    pub(crate) c: T,
    pub(crate) mu_r: T,
    pub(crate) m: T,
    pub(crate) length: T,
    pub(crate) jm: T,
    pub(crate) k: T,
    pub(crate) n: T,
    pub(crate) v: T,
}

impl<T: Copy> Parameters<T> {
    /// Unpacks `p` (length 8, checked by the caller).
    pub(crate) fn from_slice(p: &[T]) -> Self {
        Self {
            c: p[0],
            mu_r: p[1],
            m: p[2],
            length: p[3],
            jm: p[4],
            k: p[5],
            n: p[6],
            v: p[7],
        }
    }
}

impl FlexibleLink {
    /// The nominal plant of Table 1 with the friction model `friction`.
    pub fn new(friction: Friction) -> Self {
        Self {
            c: 5.0,
            mu_r: 0.5,
            m: 0.3,
            length: 0.7,
            jm: 2e-4,
            k: 0.3,
            n: 50.0,
            v: 1e-3,
            friction,
        }
    }

    /// The nominal parameter vector with some entries replaced by name, e.g.
    /// `link.parameters_with(&[("c", 4.0)])`.
    pub fn parameters_with(&self, overrides: &[(&str, f64)]) -> Result<Vec<f64>, ProblemError> {
        let mut p = self.nominal_parameters();
        for &(name, value) in overrides {
            let i = PARAMETER_NAMES
                .iter()
                .position(|&s| s == name)
                .ok_or_else(|| ProblemError::UnknownParameter {
                    name: name.to_string(),
                    available: self.parameter_names(),
                })?;
            p[i] = value;
        }
        Ok(p)
    }

    /// Residual energy `E = Jm n² θm'²/2 + m L² θt'²/2 + c (θm - θt)²/2` of the state `x` with the
    /// parameters `p` (in the order of [`PARAMETER_NAMES`]), where `θt' = θm' - Γ'/c` and
    /// `θm - θt = Γ/c`. Generic over the scalar, so `∂E/∂c` follows by AD.
    pub fn energy<T: Scalar>(&self, x: &[T], p: &[T]) -> T {
        let q = Parameters::from_slice(p);
        let (w, gamma, dgamma) = (x[1], x[2], x[3]);
        let tip_rate = w - dgamma / q.c;
        let half = 0.5;
        q.jm * q.n * q.n * w * w * half
            + q.m * q.length * q.length * tip_rate * tip_rate * half
            + gamma * gamma / q.c * half
    }

    /// The motor acceleration `θm''` with the friction term `μr s` given (`s = σ(θm')`, or the
    /// mode's sign in the event-driven simulation).
    pub(crate) fn motor_acceleration<T: Scalar>(q: &Parameters<T>, x: &[T], u: T, s: T) -> T {
        let (w, gamma) = (x[1], x[2]);
        -(q.v / q.jm) * w - gamma / (q.jm * q.n * q.n) + q.k / (q.jm * q.n) * (u - q.mu_r * s)
    }
}

impl Plant for FlexibleLink {
    fn state_names(&self) -> Vec<String> {
        vec!["θm".into(), "θm'".into(), "Γ".into(), "Γ'".into()]
    }
    fn control_names(&self) -> Vec<String> {
        vec!["u".into()]
    }
    fn parameter_names(&self) -> Vec<String> {
        PARAMETER_NAMES.iter().map(|s| s.to_string()).collect()
    }
    fn nominal_parameters(&self) -> Vec<f64> {
        vec![
            self.c,
            self.mu_r,
            self.m,
            self.length,
            self.jm,
            self.k,
            self.n,
            self.v,
        ]
    }
    fn dynamics<T: Scalar>(&self, _t: f64, x: &[T], u: &[T], p: &[T], dx: &mut [T]) {
        let q = Parameters::from_slice(p);
        let acc = if self.friction == Friction::Held {
            T::from(0.0)
        } else {
            Self::motor_acceleration(&q, x, u[0], self.friction.sigma(x[1]))
        };
        dx[0] = x[1];
        dx[1] = acc;
        dx[2] = x[3];
        dx[3] = q.c * acc - q.c / (q.m * q.length * q.length) * x[2];
    }
    fn running_cost<T: Scalar>(&self, _t: f64, x: &[T], u: &[T]) -> T {
        let deflection = x[2] / self.c;
        (u[0] * u[0] + deflection * deflection) * 0.5
    }
    fn control_affine(&self) -> bool {
        true
    }
    fn cost_quadratic_in_control(&self) -> bool {
        true
    }
}

/// The flexible link as a [`crate::friction::FrictionPlant`]: the friction force is the
/// Coulomb term `μr s` of the motor equation, in volts (the voltage that balances it), on the
/// slip velocity `θm'`, with stiction equal to Coulomb (`μr`). The `friction` field is ignored:
/// the friction layer picks the force.
impl crate::friction::FrictionPlant for FlexibleLink {
    fn state_names(&self) -> Vec<String> {
        <Self as Plant>::state_names(self)
    }
    fn control_names(&self) -> Vec<String> {
        <Self as Plant>::control_names(self)
    }
    fn parameter_names(&self) -> Vec<String> {
        <Self as Plant>::parameter_names(self)
    }
    fn nominal_parameters(&self) -> Vec<f64> {
        <Self as Plant>::nominal_parameters(self)
    }
    fn dynamics<T: Scalar>(&self, _t: f64, x: &[T], u: &[T], p: &[T], friction: T, dx: &mut [T]) {
        let q = Parameters::from_slice(p);
        let (w, gamma) = (x[1], x[2]);
        let acc =
            -(q.v / q.jm) * w - gamma / (q.jm * q.n * q.n) + q.k / (q.jm * q.n) * (u[0] - friction);
        dx[0] = x[1];
        dx[1] = acc;
        dx[2] = x[3];
        dx[3] = q.c * acc - q.c / (q.m * q.length * q.length) * x[2];
    }
    fn running_cost<T: Scalar>(&self, t: f64, x: &[T], u: &[T]) -> T {
        <Self as Plant>::running_cost(self, t, x, u)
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
        p[1]
    }
    /// `c, m, L, Jm, k, n > 0` and `μr, v ≥ 0`.
    fn validate_parameters(&self, p: &[f64]) -> Result<(), HybridError> {
        match p.iter().enumerate().find(|&(i, &v)| {
            let may_vanish = i == 1 || i == 7;
            !(v > 0.0 || (may_vanish && v == 0.0))
        }) {
            Some((index, &value)) => Err(HybridError::InvalidParameter {
                index,
                value,
                reason: "c, m, L, Jm, k, n must be positive and mu_r, v non-negative",
            }),
            None => Ok(()),
        }
    }
    /// The input power `k n u θm'` and the viscous loss `v n² θm'²` \[W\], after the generic
    /// `∫ F θm'` (with `F` in volts, so the Coulomb work is `k n ∫ F θm'`).
    fn power_terms(&self) -> usize {
        2
    }
    fn power<T: Scalar>(&self, _t: f64, x: &[T], u: &[T], p: &[T], _friction: T, out: &mut [T]) {
        let q = Parameters::from_slice(p);
        let w = x[1];
        out[0] = w * (q.k * q.n) * u[0];
        out[1] = w * w * (q.v * q.n * q.n);
    }
}

/// Applies an open-loop control `u(t)` on `[0, tf]` (`u = 0` after) to the real plant (exact
/// friction with stiction, [`crate::friction::apply_plan`]) with stiffness `c` and the other
/// parameters nominal, from rest, over `[0, tf + RESIDUAL_WINDOW]`: the evaluation of test
/// case II. `breakpoints` are the times where `u` jumps or has kinks (`tf` is added). The
/// outputs are `[∫ F θm', W_input, W_viscous]` ([`FlexibleLink`]'s power terms).
pub fn apply_plan<U: Fn(f64) -> f64>(
    c: f64,
    tf: f64,
    breakpoints: Vec<f64>,
    control: U,
) -> Result<HybridSimulation<Mode>, HybridError> {
    let link = FlexibleLink::default();
    let mut p = link.nominal_parameters();
    p[0] = c;
    let options = HybridOptions {
        breakpoints,
        ..HybridOptions::default()
    };
    let feed = |t: f64, u: &mut [f64]| u[0] = control(t);
    crate::friction::apply_plan(&link, &p, &[0.0; 4], 0.0, tf, tf + RESIDUAL_WINDOW, feed, &options)
}

/// The peak residual vibration ([`peak_residual_vibration`]) of `control` applied by
/// [`apply_plan`] to the plant with stiffness `c`.
pub fn peak_residual<U: Fn(f64) -> f64>(
    c: f64,
    tf: f64,
    breakpoints: Vec<f64>,
    control: U,
) -> Result<f64, HybridError> {
    let sim = apply_plan(c, tf, breakpoints, control)?;
    Ok(peak_residual_vibration(&sim.trajectory, tf, c))
}

/// Peak residual vibration `max |θm - θt| = max |Γ|/c` over `[tf, tf + 5 s]` of a simulated
/// trajectory (state `[θm, θm', Γ, Γ']`) of the plant with stiffness `c`, searched on the
/// trajectory's Hermite interpolant with 16 samples per step.
pub fn peak_residual_vibration(trajectory: &Trajectory, tf: f64, c: f64) -> f64 {
    trajectory.peak_abs(2, tf, tf + RESIDUAL_WINDOW, 16) / c
}

/// The test-case-II problem: nominal when `robust` is false, desensitized w.r.t. `c` otherwise,
/// with the friction model `friction`.
///
/// A smoothing scale `ε` that is not finite and positive is rejected as
/// [`ProblemError::InvalidParameter`].
pub fn problem(robust: bool, friction: Friction) -> Result<Problem<FlexibleLink>, ProblemError> {
    problem_with(
        FlexibleLink::new(friction),
        FINAL_TIME,
        if robust { &["c"] } else { &[] },
    )
}

/// Test case II with a given plant, final time and desensitized parameters.
pub fn problem_with(
    plant: FlexibleLink,
    tf: f64,
    desensitize: &[&str],
) -> Result<Problem<FlexibleLink>, ProblemError> {
    plant.friction.validate()?;
    ProblemBuilder::new(plant)
        .horizon(0.0, tf)
        .initial_state(&[0.0, 0.0, 0.0, 0.0])
        .final_state(&[std::f64::consts::FRAC_PI_2, 0.0, 0.0, 0.0])
        .desensitize(desensitize)
        .build()
}

#[cfg(test)]
mod tests {
    use super::*;
    use num_dual::Dual;

    #[test]
    fn dynamics_match_the_test_case_definition() {
        let link = FlexibleLink::new(Friction::Exact);
        let p = link.nominal_parameters();
        let x = [0.3, 2.0, 0.7, -1.5];
        let u = 1.2;
        let mut dx = [0.0; 4];
        link.dynamics(0.0, &x, &[u], &p, &mut dx);
        let (jm, n, k, v, mu, c, m, l) = (2e-4, 50.0, 0.3, 1e-3, 0.5, 5.0, 0.3, 0.7);
        let acc = -(v / jm) * x[1] - x[2] / (jm * n * n) + k / (jm * n) * (u - mu);
        assert_eq!(dx[0], x[1]);
        assert!((dx[1] - acc).abs() < 1e-12 * acc.abs());
        assert_eq!(dx[2], x[3]);
        let gg = c * acc - c / (m * l * l) * x[2];
        assert!((dx[3] - gg).abs() < 1e-12 * gg.abs());
        // the motor equation on the shaft: k u = Jm θ̂m'' + v θ̂m' + k μr sign + Γ/n
        let lhs = k * u;
        let rhs = jm * n * dx[1] + v * n * x[1] + k * mu + x[2] / n;
        assert!((lhs - rhs).abs() < 1e-12);
    }

    #[test]
    fn friction_models() {
        for w in [-3.0, -0.2, 0.0, 1e-3, 0.5, 4.0] {
            let exact = Friction::Exact.sigma(w);
            assert_eq!(exact, if w == 0.0 { 0.0 } else { f64::signum(w) });
            for eps in [1e-1, 1e-3] {
                let t = Friction::Tanh { eps }.sigma(w);
                let s = Friction::Sqrt { eps }.sigma(w);
                assert_eq!(t, (w / eps).tanh());
                assert_eq!(s, w / (w * w + eps * eps).sqrt());
                assert!(t.abs() <= 1.0 && s.abs() <= 1.0);
            }
            // exact friction has zero derivative
            assert_eq!(Friction::Exact.sigma(Dual::new(w, 1.0)).eps, 0.0);
        }
        // the smoothings tend to sign away from 0
        assert!((Friction::Tanh { eps: 1e-3 }.sigma(0.1_f64) - 1.0).abs() < 1e-12);
        assert!((Friction::Sqrt { eps: 1e-3 }.sigma(-0.1_f64) + 1.0).abs() < 1e-4);
    }

    #[test]
    fn energy_rate_is_input_power_minus_dissipation() {
        // dE/dt = k n u θm' - v n² θm'² - k n μr σ(θm') θm', checked with a dual number along f.
        let link = FlexibleLink::new(Friction::Tanh { eps: 0.05 });
        let p = link.parameters_with(&[("c", 3.7)]).expect("c");
        let x = [0.4, -1.3, 0.9, 2.2];
        let u = 0.8;
        let mut dx = [0.0; 4];
        link.dynamics(0.0, &x, &[u], &p, &mut dx);
        let xd: Vec<Dual<f64>> = x.iter().zip(&dx).map(|(&a, &b)| Dual::new(a, b)).collect();
        let pd: Vec<Dual<f64>> = p.iter().map(|&a| Dual::from_re(a)).collect();
        let rate = link.energy(&xd, &pd).eps;
        let (k, n, v, mu) = (0.3, 50.0, 1e-3, 0.5);
        let w = x[1];
        let expected = k * n * u * w - v * n * n * w * w - k * n * mu * link.friction.sigma(w) * w;
        assert!(
            (rate - expected).abs() < 1e-12 * expected.abs(),
            "{rate} vs {expected}"
        );
    }

    #[test]
    fn cost_uses_the_nominal_stiffness() {
        let link = FlexibleLink::new(Friction::Exact);
        let l = link.running_cost(0.0, &[0.0, 0.0, 2.5, 0.0], &[2.0]);
        assert_eq!(l, 0.5 * 4.0 + 0.5 * 0.25);
    }

    #[test]
    fn problems_build_and_parameters_are_named() {
        let p = problem(false, Friction::Tanh { eps: 0.1 }).expect("nominal");
        assert!(p.desensitized_names().is_empty());
        assert_eq!(p.tf(), FINAL_TIME);
        let r = problem(true, Friction::Sqrt { eps: 0.1 }).expect("robust");
        assert_eq!(r.desensitized_names(), vec!["c".to_string()]);
        assert_eq!(r.dimension(), 2 * 8);
        assert!(problem(false, Friction::Tanh { eps: 0.0 }).is_err());
        assert!(problem(false, Friction::Sqrt { eps: f64::NAN }).is_err());
        let link = FlexibleLink::default();
        assert_eq!(link.parameter_names(), PARAMETER_NAMES.map(String::from));
        assert_eq!(
            link.parameters_with(&[("L", 1.0), ("v", 0.0)]).expect("ok"),
            vec![5.0, 0.5, 0.3, 1.0, 2e-4, 0.3, 50.0, 0.0]
        );
        assert!(matches!(
            link.parameters_with(&[("stiffness", 1.0)]),
            Err(ProblemError::UnknownParameter { .. })
        ));
    }
}
