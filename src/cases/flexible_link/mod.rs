//! Test case II (paper section 5): a flexible single link driven by a geared DC motor with
//! Coulomb friction, defined exactly as in `docs/test-cases.md`.
//!
//! Angles are on the link side: `θm` motor, `θt` tip, coupling torque `Γ = c (θm - θt)`. The state
//! is `x = [θm, θm', Γ, Γ']`, the control the motor voltage `u` \[V\], and
//!
//! ```text
//! θm'' = -(v/Jm) θm' - Γ/(Jm n²) + (k/(Jm n)) (u - F),     F = μr sign(θm') (the friction),
//! Γ''  = c θm'' - (c/(m L²)) Γ,
//! L    = u²/2 + (Γ/c₀)²/2        (c₀ = the nominal stiffness, a constant of the plant),
//! x(0) = 0, x(tf) = [π/2, 0, 0, 0], tf = 2 s.
//! ```
//!
//! [`FlexibleLink`] is a [`FrictionPlant`]: its dynamics take the friction `F` (in volts, on the
//! motor's input side) as an input, and the generic layer derives the rest. The real plant, with
//! stiction, is the event-driven [`crate::friction::StickSlip`] ([`apply_plan`] evaluates a plan
//! on it); its exact-friction plans are in [`exact`]. A smoothed model `F = μr tanh(θm'/ε)` or
//! `μr θm'/√(θm'² + ε²)` ([`FrictionModel`]) makes it an ordinary smooth [`crate::plant::Plant`],
//! [`SmoothedLink`], for the indirect method directly ([`problem`]) and for the ε-continuation of
//! [`crate::friction::smoothed`].
//!
//! Parameters, by name, in this order: `"c"` (link stiffness 5 Nm/rad, the uncertain one),
//! `"mu_r"` (Coulomb friction 0.5 V), `"m"` (tip mass 0.3 kg), `"L"` (link length 0.7 m),
//! `"Jm"` (motor inertia 2e-4 kg m²), `"k"` (motor constant 0.3 Nm/V), `"n"` (gear ratio 50),
//! `"v"` (viscous friction 1e-3 Nm s/rad).
//!
//! ```
//! use desens::cases::flexible_link;
//! use desens::friction::FrictionModel;
//!
//! let robust = flexible_link::problem(true, FrictionModel::Tanh { eps: 0.1 })?;
//! assert_eq!(robust.desensitized_names(), vec!["c".to_string()]);
//! # Ok::<(), desens::error::ProblemError>(())
//! ```

pub mod exact;

use crate::error::ProblemError;
use crate::friction::{FrictionModel, FrictionPlant, Mode, WithFriction};
use crate::hybrid::{HybridError, HybridOptions, HybridSimulation};
use crate::plant::Scalar;
use crate::problem::{Problem, ProblemBuilder};
use crate::simulate::Trajectory;

/// The flexible-link plant. The fields are the nominal parameter values; `c` is also the
/// constant `c₀` of the running cost.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FlexibleLink {
    /// Link stiffness `c` \[Nm/rad\].
    pub c: f64,
    /// Coulomb friction level `μr` \[V\].
    pub mu_r: f64,
    /// Tip mass `m` \[kg\].
    pub m: f64,
    /// Link length `L` \[m\].
    pub length: f64,
    /// Motor inertia `Jm` \[kg m²\].
    pub jm: f64,
    /// Motor constant `k` \[Nm/V\].
    pub k: f64,
    /// Gear ratio `n`.
    pub n: f64,
    /// Viscous friction `v` \[Nm s/rad\].
    pub v: f64,
}

/// The link with a smoothed (or one exact mode's) friction: an ordinary smooth plant.
pub type SmoothedLink = WithFriction<FlexibleLink>;

impl Default for FlexibleLink {
    fn default() -> Self {
        Self {
            c: 5.0,
            mu_r: 0.5,
            m: 0.3,
            length: 0.7,
            jm: 2e-4,
            k: 0.3,
            n: 50.0,
            v: 1e-3,
        }
    }
}

/// The parameter names, in order.
pub const PARAMETER_NAMES: [&str; 8] = ["c", "mu_r", "m", "L", "Jm", "k", "n", "v"];

/// The horizon of test case II \[s\].
pub const FINAL_TIME: f64 = 2.0;

/// The window after `tf` over which the residual vibration is measured \[s\].
pub const RESIDUAL_WINDOW: f64 = 5.0;

/// The parameter vector by field.
struct Parameters<T> {
    c: T,
    m: T,
    length: T,
    jm: T,
    k: T,
    n: T,
    v: T,
}

impl<T: Copy> Parameters<T> {
    fn from_slice(p: &[T]) -> Self {
        Self {
            c: p[0],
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
    /// The link with the parameter vector `p`, in the order of [`PARAMETER_NAMES`] (the inverse
    /// of [`FrictionPlant::nominal_parameters`]); another length than 8 is
    /// [`ProblemError::DimensionMismatch`].
    pub fn from_parameters(p: &[f64]) -> Result<Self, ProblemError> {
        if p.len() != PARAMETER_NAMES.len() {
            return Err(ProblemError::DimensionMismatch {
                what: "flexible-link parameters",
                expected: PARAMETER_NAMES.len(),
                found: p.len(),
            });
        }
        // The order is `Parameters::from_slice`'s; μr, which it leaves out, is the Coulomb
        // level that `coulomb` reads at index 1.
        let q = Parameters::from_slice(p);
        Ok(Self {
            c: q.c,
            mu_r: p[1],
            m: q.m,
            length: q.length,
            jm: q.jm,
            k: q.k,
            n: q.n,
            v: q.v,
        })
    }

    /// The nominal parameters with some replaced by name; an unknown name is
    /// [`ProblemError::UnknownParameter`].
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

    /// Mechanical energy `E = Jm n² θm'²/2 + m L² θt'²/2 + Γ²/(2c)` \[J\] (motor side, tip, and
    /// spring), with `θt' = θm' - Γ'/c`. Generic over the scalar.
    pub fn energy<T: Scalar>(&self, x: &[T], p: &[T]) -> T {
        let q = Parameters::from_slice(p);
        let (w, gamma, dgamma) = (x[1], x[2], x[3]);
        let tip_rate = w - dgamma / q.c;
        let half = 0.5;
        q.jm * q.n * q.n * w * w * half
            + q.m * q.length * q.length * tip_rate * tip_rate * half
            + gamma * gamma / q.c * half
    }
}

impl FrictionPlant for FlexibleLink {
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
    crate::friction::apply_plan(
        &link,
        &p,
        &[0.0; 4],
        0.0,
        tf,
        tf + RESIDUAL_WINDOW,
        feed,
        &options,
    )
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

/// The test-case-II problem with the friction `model` (smoothed, or one exact mode): nominal
/// when `robust` is false, desensitized w.r.t. `c` otherwise. A smoothing scale `ε` that is not
/// finite and positive is [`ProblemError::InvalidParameter`].
pub fn problem(robust: bool, model: FrictionModel) -> Result<Problem<SmoothedLink>, ProblemError> {
    problem_with(
        FlexibleLink::default(),
        model,
        FINAL_TIME,
        if robust { &["c"] } else { &[] },
    )
}

/// Test case II with a given plant, friction model, final time and desensitized parameters.
pub fn problem_with(
    plant: FlexibleLink,
    model: FrictionModel,
    tf: f64,
    desensitize: &[&str],
) -> Result<Problem<SmoothedLink>, ProblemError> {
    ProblemBuilder::new(WithFriction::new(plant, model)?)
        .horizon(0.0, tf)
        .initial_state(&[0.0, 0.0, 0.0, 0.0])
        .final_state(&exact::XF)
        .desensitize(desensitize)
        .build()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plant::Plant;
    use num_dual::Dual;

    #[test]
    fn from_parameters_inverts_nominal_parameters_and_checks_the_length() {
        let link = FlexibleLink {
            c: 4.5,
            ..FlexibleLink::default()
        };
        let p = FrictionPlant::nominal_parameters(&link);
        assert_eq!(FlexibleLink::from_parameters(&p), Ok(link));
        assert!(matches!(
            FlexibleLink::from_parameters(&p[..7]),
            Err(ProblemError::DimensionMismatch {
                expected: 8,
                found: 7,
                ..
            })
        ));
    }

    #[test]
    fn dynamics_match_the_test_case_definition() {
        let link = FlexibleLink::default();
        let p = link.nominal_parameters();
        let x = [0.3, 2.0, 0.7, -1.5];
        let u = 1.2;
        let mut dx = [0.0; 4];
        let sliding = WithFriction::new(link, FrictionModel::FORWARD).expect("valid");
        sliding.dynamics(0.0, &x, &[u], &p, &mut dx);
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
        // held: the motor's acceleration vanishes exactly and the link swings on it
        let held = WithFriction::new(FlexibleLink::default(), FrictionModel::Stuck).expect("ok");
        held.dynamics(0.0, &[0.3, 0.0, 0.7, -1.5], &[u], &p, &mut dx);
        assert_eq!(dx[1], 0.0);
        assert!((dx[3] + c / (m * l * l) * 0.7).abs() < 1e-12);
    }

    #[test]
    fn smoothed_models_are_the_test_case_characteristics() {
        let p = FlexibleLink::default().nominal_parameters();
        let (k, jm, n, mu) = (0.3, 2e-4, 50.0, 0.5);
        for w in [-3.0, -0.2, 1e-3, 0.5, 4.0] {
            for eps in [1e-1, 1e-3] {
                for (model, sigma) in [
                    (FrictionModel::Tanh { eps }, (w / eps).tanh()),
                    (FrictionModel::Sqrt { eps }, w / (w * w + eps * eps).sqrt()),
                ] {
                    let plant = WithFriction::new(FlexibleLink::default(), model).expect("ok");
                    let (mut a, mut b) = ([0.0; 4], [0.0; 4]);
                    let x = [0.0, w, 0.0, 0.0];
                    plant.dynamics(0.0, &x, &[0.0], &p, &mut a);
                    let exact = WithFriction::new(FlexibleLink::default(), FrictionModel::FORWARD)
                        .expect("ok");
                    exact.dynamics(0.0, &x, &[0.0], &p, &mut b);
                    // the friction term alone: (k/(Jm n)) μr (sign - σ)
                    let expected = k / (jm * n) * mu * (1.0 - sigma);
                    assert!(((a[1] - b[1]) - expected).abs() < 1e-9 * expected.abs().max(1.0));
                }
            }
        }
        assert!(problem(false, FrictionModel::Tanh { eps: 0.0 }).is_err());
        assert!(problem(false, FrictionModel::Sqrt { eps: f64::NAN }).is_err());
    }

    #[test]
    fn energy_rate_is_input_power_minus_dissipation() {
        // dE/dt = k n u θm' - v n² θm'² - k n μr σ(θm') θm', checked with a dual number along f.
        let eps = 0.05;
        let link =
            WithFriction::new(FlexibleLink::default(), FrictionModel::Tanh { eps }).expect("valid");
        let p = link.plant.parameters_with(&[("c", 3.7)]).expect("c");
        let x = [0.4, -1.3, 0.9, 2.2];
        let u = 0.8;
        let mut dx = [0.0; 4];
        link.dynamics(0.0, &x, &[u], &p, &mut dx);
        let xd: Vec<Dual<f64>> = x.iter().zip(&dx).map(|(&a, &b)| Dual::new(a, b)).collect();
        let pd: Vec<Dual<f64>> = p.iter().map(|&a| Dual::from_re(a)).collect();
        let rate = link.plant.energy(&xd, &pd).eps;
        let (k, n, v, mu) = (0.3, 50.0, 1e-3, 0.5);
        let w = x[1];
        let expected = k * n * u * w - v * n * n * w * w - k * n * mu * (w / eps).tanh() * w;
        assert!(
            (rate - expected).abs() < 1e-12 * expected.abs(),
            "{rate} vs {expected}"
        );
    }

    #[test]
    fn cost_uses_the_nominal_stiffness() {
        let link = FlexibleLink::default();
        let l = link.running_cost(0.0, &[0.0, 0.0, 2.5, 0.0], &[2.0]);
        assert_eq!(l, 0.5 * 4.0 + 0.5 * 0.25);
    }

    #[test]
    fn problems_build_and_parameters_are_named() {
        let p = problem(false, FrictionModel::Tanh { eps: 0.1 }).expect("nominal");
        assert!(p.desensitized_names().is_empty());
        assert_eq!(p.tf(), FINAL_TIME);
        let r = problem(true, FrictionModel::Sqrt { eps: 0.1 }).expect("robust");
        assert_eq!(r.desensitized_names(), vec!["c".to_string()]);
        assert_eq!(r.dimension(), 2 * 8);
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
