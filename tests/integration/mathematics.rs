//! The mathematics behind the automatic derivation, checked against hand derivations and finite
//! differences.
//!
//! * Test case I (Duffing spring–mass, `x = [q', q]`, `m q'' = -k q - k q³ + u`, `L = u²/2`):
//!   the AD-derived sensitivity equations, Hamiltonian, optimal control and costate equations
//!   reproduce the hand-derived formulas (test-cases.md eq. 19, eq. 22) at random points, for
//!   desensitization w.r.t. `k`, w.r.t. `m` (whose sensitivity equation contains `u`, so `u*`
//!   changes) and w.r.t. both.
//! * The plant Jacobian, the Hamiltonian-field Jacobian (three AD routes) and the flow Jacobian
//!   Φ of the shooting intervals agree with central finite differences.
//! * The multiple-shooting residual, assembled from public pieces exactly as the rustdoc of
//!   `src/shooting.rs` states it, has the Jacobian that `shooting::jacobian_pattern` describes,
//!   and that Jacobian matches finite differences of the residual.

use desens::cases::mass_spring::MassSpring;
use desens::integrate::{IntegratorOptions, VectorField, integrate};
use desens::plant::{Plant, Scalar};
use desens::pmp::HamiltonianSystem;
use desens::problem::{Boundary, Problem, ProblemBuilder};
use desens::shooting::{Guess, MultipleShooting, ShootingOptions, jacobian_pattern};
use nalgebra::{DMatrix, DVector};
use num_dual::Dual64;
use proptest::prelude::*;

// ---------------------------------------------------------------------------------------------
// Helpers
// ---------------------------------------------------------------------------------------------

/// `|a - b| <= tol * max(1, |b|)` for every component, with a readable failure message.
/// Returns the largest relative error seen.
fn assert_close(what: &str, a: &[f64], b: &[f64], tol: f64) -> f64 {
    assert_eq!(a.len(), b.len(), "{what}: lengths differ");
    let mut worst = 0.0_f64;
    for (i, (&x, &y)) in a.iter().zip(b).enumerate() {
        let err = (x - y).abs() / y.abs().max(1.0);
        assert!(
            err <= tol,
            "{what}[{i}]: got {x:e}, expected {y:e}, relative error {err:e} > {tol:e}"
        );
        worst = worst.max(err);
    }
    worst
}

/// Keeps the largest error of a property test over its cases and prints it when it grows, so
/// that `--nocapture` shows the measured margin.
fn track(name: &'static str, err: f64) {
    use std::collections::BTreeMap;
    use std::sync::Mutex;
    static WORST: Mutex<BTreeMap<&'static str, f64>> = Mutex::new(BTreeMap::new());
    let mut map = WORST.lock().unwrap();
    let w = map.entry(name).or_insert(0.0);
    if err > *w {
        *w = err;
        println!("{name}: max error so far {err:.2e}");
    }
}

/// Max over entries of `|a - b| / max(1, max|b|)`.
fn scaled_max_error(a: &DMatrix<f64>, b: &DMatrix<f64>) -> f64 {
    let scale = b.amax().max(1.0);
    (a - b).amax() / scale
}

/// Test case I with parameters `[k, m]`, desensitized w.r.t. `names` (in that order).
fn mass_spring_problem(k: f64, m: f64, names: &[&str]) -> Problem<MassSpring> {
    ProblemBuilder::new(MassSpring::default())
        .horizon(0.0, 2.0)
        .initial_state(&[0.0, 1.0])
        .final_state(&[0.0, 0.0])
        .parameters(&[k, m])
        .desensitize(names)
        .build()
        .expect("test case I builds")
}

/// Hand derivation for test case I, `z = [v, q, S_{η₁}, S_{η₂}, …]` with `v = q'`,
/// `S_η = [∂v/∂η, ∂q/∂η]`, `η ∈ {k, m}`.
///
/// `g = -k q - k q³ + u`, `f = [g/m, v]`, `f_x = [[0, -k(1+3q²)/m], [1, 0]]`,
/// `f_k = [-(q + q³)/m, 0]` (eq. 19), `f_m = [-g/m², 0]`.
struct Hand {
    k: f64,
    m: f64,
    names: Vec<&'static str>,
}

impl Hand {
    /// `F(z, u)`: the plant and, per parameter, `S' = f_x S + f_η`.
    fn dynamics(&self, z: &[f64], u: f64) -> Vec<f64> {
        let (k, m) = (self.k, self.m);
        let (v, q) = (z[0], z[1]);
        let g = -k * q - k * q * q * q + u;
        let mut out = vec![g / m, v];
        for (j, name) in self.names.iter().enumerate() {
            let (sv, sq) = (z[2 + 2 * j], z[3 + 2 * j]);
            let f_eta = match *name {
                // eq. 19: d/dt(∂q'/∂k) = -(q+q³)/m - (k/m)(1+3q²) ∂q/∂k
                "k" => -(q + q * q * q) / m,
                "m" => -g / (m * m),
                _ => unreachable!(),
            };
            out.push(f_eta - (k / m) * (1.0 + 3.0 * q * q) * sq);
            // d/dt(∂q/∂η) = ∂q'/∂η
            out.push(sv);
        }
        out
    }

    /// `H = u²/2 + λᵀ F`.
    fn hamiltonian(&self, z: &[f64], l: &[f64], u: f64) -> f64 {
        let f = self.dynamics(z, u);
        0.5 * u * u + l.iter().zip(&f).map(|(a, b)| a * b).sum::<f64>()
    }

    /// `u*` from `∂H/∂u = 0`.
    fn control(&self, l: &[f64]) -> f64 {
        // H_u = u + λ₁/m - Σ_{η=m} λ_{Sv_m}/m² = 0  (H_uu = 1).
        let mut u = -l[0] / self.m; // eq. 22
        for (j, name) in self.names.iter().enumerate() {
            if *name == "m" {
                u += l[2 + 2 * j] / (self.m * self.m);
            }
        }
        u
    }

    /// `∂H/∂z` (independent of `u` for this plant: `g_q` does not contain `u`).
    fn state_gradient(&self, z: &[f64], l: &[f64], _u: f64) -> Vec<f64> {
        let (k, m) = (self.k, self.m);
        let q = z[1];
        let dg_dq = -k * (1.0 + 3.0 * q * q);
        // Plant rows: ∂H/∂v = λ₂; ∂H/∂q = λ₁ g_q/m + Σ_η λ_{Sv,η} ∂(S_v,η')/∂q.
        let hv = l[1];
        let mut hq = l[0] * dg_dq / m;
        let mut rest = Vec::new();
        for (j, name) in self.names.iter().enumerate() {
            let (lsv, lsq) = (l[2 + 2 * j], l[3 + 2 * j]);
            let sq = z[3 + 2 * j];
            let d_feta_dq = match *name {
                "k" => -(1.0 + 3.0 * q * q) / m,
                "m" => -dg_dq / (m * m),
                _ => unreachable!(),
            };
            hq += lsv * (d_feta_dq - (k / m) * 6.0 * q * sq);
            // ∂H/∂S_v = λ_{S_q}; ∂H/∂S_q = -λ_{S_v} k(1+3q²)/m.
            rest.push(lsq);
            rest.push(-lsv * (k / m) * (1.0 + 3.0 * q * q));
        }
        let mut out = vec![hv, hq];
        out.extend(rest);
        out
    }

    /// `G = [F(z, u*), -∂H/∂z(z, λ, u*)]`.
    fn field(&self, y: &[f64]) -> Vec<f64> {
        let nz = y.len() / 2;
        let (z, l) = y.split_at(nz);
        let u = self.control(l);
        let mut out = self.dynamics(z, u);
        out.extend(self.state_gradient(z, l, u).iter().map(|v| -v));
        out
    }
}

/// The Hamiltonian field of a problem as an integrator [`VectorField`] (the same adapter the
/// shooting method uses internally; failures would show as NaN and fail the integration).
struct Field<'a, P: Plant>(&'a HamiltonianSystem<P>);

impl<P: Plant> VectorField for Field<'_, P> {
    fn dimension(&self) -> usize {
        self.0.dimension()
    }
    fn rhs(&self, t: f64, y: &[f64], dy: &mut [f64]) {
        if self.0.field(t, y, dy).is_err() {
            dy.fill(f64::NAN);
        }
    }
    fn jacobian_vector(&self, t: f64, y: &[f64], v: &[f64], jv: &mut [f64]) {
        if self.0.field_jacobian_vector(t, y, v, jv).is_err() {
            jv.fill(f64::NAN);
        }
    }
}

/// Central finite-difference Jacobian of `f: ℝⁿ → ℝᵐ` with step `h·max(1, |x_i|)`.
fn fd_jacobian(
    x: &[f64],
    rows: usize,
    h: f64,
    mut f: impl FnMut(&[f64]) -> Vec<f64>,
) -> DMatrix<f64> {
    let mut jac = DMatrix::zeros(rows, x.len());
    let mut xp = x.to_vec();
    for i in 0..x.len() {
        let hi = h * x[i].abs().max(1.0);
        xp[i] = x[i] + hi;
        let fp = f(&xp);
        xp[i] = x[i] - hi;
        let fm = f(&xp);
        xp[i] = x[i];
        for r in 0..rows {
            jac[(r, i)] = (fp[r] - fm[r]) / (2.0 * hi);
        }
    }
    jac
}

/// A deliberately awkward plant for the AD paths that test case I does not reach: `f` not affine
/// in `u` (so `u*` comes from the pointwise Newton solve and `H_zu ≠ 0`), a running cost that
/// depends on the state, and parameters entering through `sin`.
///
/// `x = [q, v]`, `f = [v, -k sin q - c v³ + u + ε k sin u]`, `L = u²/2 + u⁴/4 + q² v²/2`.
/// With `ε = 0.05`, `H_uu = 1 + 3u² - ε sin u (k λ_v + λ_{S_v})` is positive for moderate costates
/// (e.g. `k ≤ 2`, `|λ_v| ≤ 3`, no desensitization); the robust problem of
/// `non_quadratic_plant_costate_is_the_cost_gradient` stays in that region with tf = 3.
#[derive(Clone)]
struct Awkward {
    eps: f64,
}

const AWKWARD: Awkward = Awkward { eps: 0.05 };

impl Plant for Awkward {
    fn state_names(&self) -> Vec<String> {
        vec!["q".into(), "v".into()]
    }
    fn control_names(&self) -> Vec<String> {
        vec!["u".into()]
    }
    fn parameter_names(&self) -> Vec<String> {
        vec!["k".into(), "c".into()]
    }
    fn nominal_parameters(&self) -> Vec<f64> {
        vec![1.3, 0.4]
    }
    fn dynamics<T: Scalar>(&self, _t: f64, x: &[T], u: &[T], p: &[T], dx: &mut [T]) {
        let (q, v) = (x[0], x[1]);
        let (k, c) = (p[0], p[1]);
        dx[0] = v;
        dx[1] = -k * q.sin() - c * v * v * v + u[0] + k * u[0].sin() * self.eps;
    }
    fn running_cost<T: Scalar>(&self, _t: f64, x: &[T], u: &[T]) -> T {
        u[0] * u[0] * 0.5 + u[0] * u[0] * u[0] * u[0] * 0.25 + x[0] * x[0] * x[1] * x[1] * 0.5
    }
}

fn awkward_problem(desensitize: &[&str]) -> Problem<Awkward> {
    ProblemBuilder::new(AWKWARD)
        .horizon(0.0, 1.0)
        .initial_state(&[0.5, 0.0])
        .final_state(&[0.0, 0.0])
        .desensitize(desensitize)
        .build()
        .expect("awkward plant builds")
}

fn vec_in(len: usize, lo: f64, hi: f64) -> impl Strategy<Value = Vec<f64>> {
    prop::collection::vec(lo..hi, len)
}

// ---------------------------------------------------------------------------------------------
// 1. AD-derived equations versus the hand derivation (test case I)
// ---------------------------------------------------------------------------------------------

const DESENSITIZATIONS: [&[&str]; 5] = [&[], &["k"], &["m"], &["k", "m"], &["m", "k"]];

proptest! {
    #![proptest_config(ProptestConfig { cases: 50, failure_persistence: None, rng_seed: proptest::test_runner::RngSeed::Fixed(0x5EED), ..ProptestConfig::default() })]

    /// `augmented_dynamics`, `hamiltonian`, `optimal_control` and `field` reproduce eq. 19,
    /// eq. 22 and the hand-derived costate equations, to 1e-12 relative, at random points,
    /// random `k, m`, and for every choice of desensitized parameters.
    #[test]
    fn hand_derived_equations_of_test_case_one(
        k in 0.3..3.0f64,
        m in 0.5..2.0f64,
        t in 0.0..2.0f64,
        z in vec_in(6, -2.0, 2.0),
        l in vec_in(6, -3.0, 3.0),
        u in -3.0..3.0f64,
    ) {
        for names in DESENSITIZATIONS {
            let problem = mass_spring_problem(k, m, names);
            let system = problem.system();
            let nz = 2 * (1 + names.len());
            prop_assert_eq!(system.augmented_states(), nz);
            prop_assert_eq!(problem.dimension(), 2 * nz);
            let hand = Hand { k, m, names: names.to_vec() };
            let (z, l) = (&z[..nz], &l[..nz]);

            // S' (eq. 19 for k) and the plant rows, at an arbitrary control.
            let mut f = vec![0.0; nz];
            system.augmented_dynamics(t, z, &[u], &mut f);
            track("hand-derived equations (relative)", assert_close(&format!("F {names:?}"), &f, &hand.dynamics(z, u), 1e-12));

            let h = system.hamiltonian(t, z, l, &[u]);
            track("hand-derived equations (relative)", assert_close("H", &[h], &[hand.hamiltonian(z, l, u)], 1e-12));

            let mut hz = vec![0.0; nz];
            system.hamiltonian_state_gradient(t, z, l, &[u], &mut hz);
            track("hand-derived equations (relative)", assert_close(&format!("H_z {names:?}"), &hz, &hand.state_gradient(z, l, u), 1e-12));

            let mut hu = [0.0];
            system.hamiltonian_control_gradient(t, z, l, &[u], &mut hu);
            let hu_hand = u - hand.control(l); // H_uu = 1, so H_u = u - u*
            track("hand-derived equations (relative)", assert_close("H_u", &hu, &[hu_hand], 1e-12));

            // u* (eq. 22: u* = -λ₁/m without an m-sensitivity).
            let y: Vec<f64> = z.iter().chain(l).copied().collect();
            let mut us = [0.0];
            system.optimal_control(t, &y, &mut us).unwrap();
            track("hand-derived equations (relative)", assert_close(&format!("u* {names:?}"), &us, &[hand.control(l)], 1e-12));
            if !names.contains(&"m") {
                track("hand-derived equations (relative)", assert_close("u* = -λ₁/m", &us, &[-l[0] / m], 1e-12));
            }

            // G = [F(z, u*), -∂H/∂z].
            let mut g = vec![0.0; 2 * nz];
            system.field(t, &y, &mut g).unwrap();
            track("hand-derived equations (relative)", assert_close(&format!("G {names:?}"), &g, &hand.field(&y), 1e-12));

            // H at u* and the running cost there.
            let ha = system.hamiltonian_at(t, &y).unwrap();
            track("hand-derived equations (relative)", assert_close("H(u*)", &[ha], &[hand.hamiltonian(z, l, hand.control(l))], 1e-12));
            let lc = system.running_cost_at(t, &y).unwrap();
            let uh = hand.control(l);
            track("hand-derived equations (relative)", assert_close("L(u*)", &[lc], &[0.5 * uh * uh], 1e-12));
        }
    }
}

/// The nominal problem derived from the robust one (`Problem::nominal`) is the plain PMP system
/// of test case I: `λ₁' = -λ₂`, `λ₂' = λ₁ k (1 + 3q²)/m`.
#[test]
fn nominal_costate_equations_by_hand() {
    let robust = mass_spring_problem(1.7, 0.8, &["k"]);
    let nominal = robust.nominal();
    assert_eq!(nominal.dimension(), 4);
    let (k, m) = (1.7, 0.8);
    let y = [0.3, -1.1, 0.7, -2.5];
    let mut g = [0.0; 4];
    nominal.system().field(0.4, &y, &mut g).unwrap();
    let (v, q, l1, l2) = (y[0], y[1], y[2], y[3]);
    let u = -l1 / m;
    let expected = [
        (-k * q - k * q * q * q + u) / m,
        v,
        -l2,
        l1 * k * (1.0 + 3.0 * q * q) / m,
    ];
    assert_close("nominal G", &g, &expected, 1e-14);
}

// ---------------------------------------------------------------------------------------------
// 2. Jacobians versus central finite differences
// ---------------------------------------------------------------------------------------------

/// AD Jacobian of `augmented_dynamics` in `(z, u)`, from the generic code evaluated with duals.
fn ad_dynamics_jacobian<P: Plant>(
    system: &HamiltonianSystem<P>,
    t: f64,
    z: &[f64],
    u: &[f64],
) -> DMatrix<f64> {
    let nz = z.len();
    let m = u.len();
    let mut jac = DMatrix::zeros(nz, nz + m);
    for c in 0..nz + m {
        let zd: Vec<Dual64> = (0..nz)
            .map(|i| Dual64::new(z[i], if i == c { 1.0 } else { 0.0 }))
            .collect();
        let ud: Vec<Dual64> = (0..m)
            .map(|i| Dual64::new(u[i], if nz + i == c { 1.0 } else { 0.0 }))
            .collect();
        let mut out = vec![Dual64::from(0.0); nz];
        system.augmented_dynamics(t, &zd, &ud, &mut out);
        for r in 0..nz {
            jac[(r, c)] = out[r].eps;
        }
    }
    jac
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 50, failure_persistence: None, rng_seed: proptest::test_runner::RngSeed::Fixed(0x5EED), ..ProptestConfig::default() })]

    /// The augmented dynamics `F(z, u)`: its AD Jacobian in `(z, u)` matches central FD of the
    /// `f64` evaluation, and the sensitivity rows are `f_x S + f_η` with `f_x`, `f_η` taken by
    /// central FD of the *plant* (not of `F`), for test case I and the awkward plant.
    #[test]
    fn plant_jacobian_matches_finite_differences(
        t in 0.0..2.0f64,
        z in vec_in(6, -1.5, 1.5),
        u in -2.0..2.0f64,
    ) {
        let ms = mass_spring_problem(1.2, 0.9, &["k", "m"]);
        let aw = awkward_problem(&["k", "c"]);
        let check = |name: &str, jac_ad: DMatrix<f64>, jac_fd: DMatrix<f64>| {
            let err = scaled_max_error(&jac_ad, &jac_fd);
            track("plant Jacobian AD vs FD (scaled)", err);
            assert!(err < 1e-8, "{name}: AD vs FD Jacobian error {err:e}\nAD {jac_ad}\nFD {jac_fd}");
        };
        // Test case I.
        {
            let sys = ms.system();
            let nz = sys.augmented_states();
            let mut zu = z[..nz].to_vec();
            zu.push(u);
            let fd = fd_jacobian(&zu, nz, 1e-5, |w| {
                let mut out = vec![0.0; nz];
                sys.augmented_dynamics(t, &w[..nz], &w[nz..], &mut out);
                out
            });
            check("mass-spring F", ad_dynamics_jacobian(sys, t, &z[..nz], &[u]), fd);
        }
        // Awkward plant.
        {
            let sys = aw.system();
            let nz = sys.augmented_states();
            let mut zu = z[..nz].to_vec();
            zu.push(u);
            let fd = fd_jacobian(&zu, nz, 1e-5, |w| {
                let mut out = vec![0.0; nz];
                sys.augmented_dynamics(t, &w[..nz], &w[nz..], &mut out);
                out
            });
            check("awkward F", ad_dynamics_jacobian(sys, t, &z[..nz], &[u]), fd);
        }
        // Sensitivity rows against FD of the plant itself, in x and in each parameter.
        for (name, params) in [
            ("mass-spring", vec![1.2, 0.9]),
            ("awkward", AWKWARD.nominal_parameters()),
        ] {
            let n = 2;
            let x = &z[..n];
            let plant_f = |x: &[f64], p: &[f64]| -> Vec<f64> {
                let mut dx = vec![0.0; n];
                if name == "mass-spring" {
                    ms.system().plant_dynamics(t, x, &[u], p, &mut dx);
                } else {
                    aw.system().plant_dynamics(t, x, &[u], p, &mut dx);
                }
                dx
            };
            let fx = fd_jacobian(x, n, 1e-5, |w| plant_f(w, &params));
            let fp = fd_jacobian(&params, n, 1e-5, |w| plant_f(x, w));
            let mut out = vec![0.0; 3 * n];
            if name == "mass-spring" {
                ms.system().augmented_dynamics(t, &z[..3 * n], &[u], &mut out);
            } else {
                aw.system().augmented_dynamics(t, &z[..3 * n], &[u], &mut out);
            }
            assert_close(&format!("{name} f"), &out[..n], &plant_f(x, &params), 1e-14);
            for j in 0..2 {
                let s = DVector::from_column_slice(&z[n * (1 + j)..n * (2 + j)]);
                let expected = &fx * &s + fp.column(j);
                let err = assert_close(
                    &format!("{name} S_{j}'"),
                    &out[n * (1 + j)..n * (2 + j)],
                    expected.as_slice(),
                    1e-8,
                );
                track("sensitivity rows vs FD of the plant (relative)", err);
            }
        }
    }

    /// `field_jacobian` matches central FD of `field` (with `u*` re-solved at every perturbed
    /// point), and `field_jacobian_vector` and `field_jacobian_vector_forward` (an independent
    /// AD route) agree with `field_jacobian · v`.
    #[test]
    fn field_jacobian_matches_finite_differences(
        t in 0.0..2.0f64,
        z in vec_in(6, -1.5, 1.5),
        l in vec_in(6, -3.0, 3.0),
        v in vec_in(12, -1.0, 1.0),
    ) {
        fn check<P: Plant>(name: &str, sys: &HamiltonianSystem<P>, t: f64, z: &[f64], l: &[f64], v: &[f64]) {
            let nz = sys.augmented_states();
            let d = 2 * nz;
            let y: Vec<f64> = z[..nz].iter().chain(&l[..nz]).copied().collect();
            let jac = sys.field_jacobian(t, &y).unwrap();
            assert_eq!(jac.shape(), (d, d));
            let fd = fd_jacobian(&y, d, 1e-5, |w| {
                let mut g = vec![0.0; d];
                sys.field(t, w, &mut g).unwrap();
                g
            });
            let err = scaled_max_error(&jac, &fd);
            track("field Jacobian vs FD (scaled)", err);
            assert!(err < 1e-8, "{name}: field Jacobian vs FD error {err:e}\nAD {jac}\nFD {fd}");
            // Restore the cached point (the FD loop moved it) and compare the three routes.
            let v = &v[..d];
            let jv = &jac * DVector::from_column_slice(v);
            let mut jv1 = vec![0.0; d];
            let mut jv2 = vec![0.0; d];
            sys.field_jacobian_vector(t, &y, v, &mut jv1).unwrap();
            sys.field_jacobian_vector_forward(t, &y, v, &mut jv2).unwrap();
            let scale = jac.amax().max(1.0);
            let mut worst = 0.0_f64;
            for i in 0..d {
                worst = worst.max((jv1[i] - jv[i]).abs().max((jv2[i] - jv[i]).abs()) / scale);
                assert!((jv1[i] - jv[i]).abs() <= 1e-12 * scale, "{name}: J·v route 1, row {i}: {} vs {}", jv1[i], jv[i]);
                assert!((jv2[i] - jv[i]).abs() <= 1e-12 * scale, "{name}: J·v forward route, row {i}: {} vs {}", jv2[i], jv[i]);
            }
            track("J·v routes vs field_jacobian·v (scaled)", worst);
        }
        for names in DESENSITIZATIONS {
            let p = mass_spring_problem(1.2, 0.9, names);
            check(&format!("mass-spring {names:?}"), p.system(), t, &z, &l, &v);
        }
        for names in [&[][..], &["k"][..], &["k", "c"][..]] {
            let p = awkward_problem(names);
            assert!(!p.system().is_quadratic_in_control());
            check(&format!("awkward {names:?}"), p.system(), t, &z, &l, &v);
        }
    }
}

/// The field Jacobian at hand-picked points has the Hamiltonian structure `G_y = 𝕁 ∇²Ĥ`:
/// `𝕁 G_y` is symmetric, i.e. `G_y` is Hamiltonian (`G_yᵀ 𝕁 + 𝕁 G_y = 0`).
#[test]
fn field_jacobian_is_hamiltonian() {
    let p = awkward_problem(&["k", "c"]);
    let sys = p.system();
    let nz = sys.augmented_states();
    let d = 2 * nz;
    let mut jm = DMatrix::zeros(d, d);
    for i in 0..nz {
        jm[(i, nz + i)] = 1.0;
        jm[(nz + i, i)] = -1.0;
    }
    for seed in 0..5 {
        let y: Vec<f64> = (0..d)
            .map(|i| ((i * 7 + seed * 13) as f64 * 0.731).sin() * 1.3)
            .collect();
        let a = sys.field_jacobian(0.3, &y).unwrap();
        let defect = (a.transpose() * &jm + &jm * &a).amax();
        assert!(
            defect < 1e-12 * a.amax().max(1.0),
            "G_y is not Hamiltonian: defect {defect:e}"
        );
    }
}

// ---------------------------------------------------------------------------------------------
// 2b. The shooting flow Φ and the assembled multiple-shooting Jacobian
// ---------------------------------------------------------------------------------------------

fn tight() -> IntegratorOptions {
    IntegratorOptions {
        rtol: 1e-12,
        atol: 1e-12,
        ..IntegratorOptions::default()
    }
}

/// Φ = ∂y(t1)/∂y(t0) from the variational equations (directions = identity) matches central
/// FD of the integrated flow, along the converged robust test-case-I solution and at a point off
/// it; for the awkward plant too.
#[test]
fn flow_jacobian_matches_finite_differences() {
    let robust = mass_spring_problem(1.0, 1.0, &["k"]);
    let solver = MultipleShooting::default();
    let sol = solver.solve(&robust, &Guess::Default).unwrap();
    assert!(sol.converged());
    let aw = awkward_problem(&["k"]);
    let mut off = sol.evaluate(0.0);
    for (i, v) in off.iter_mut().enumerate() {
        *v += 0.05 * (i as f64 + 1.0).sin();
    }
    let cases = [
        (
            "robust case I on the solution, [0.5, 1.0]",
            flow_and_fd(&robust, 0.5, 1.0, sol.evaluate(0.5).as_slice()),
        ),
        (
            "robust case I off the solution, [0, 0.5]",
            flow_and_fd(&robust, 0.0, 0.5, off.as_slice()),
        ),
        (
            "awkward plant, [0, 1]",
            flow_and_fd(&aw, 0.0, 1.0, &[0.5, 0.0, 0.0, 0.0, -0.3, 0.2, 0.1, 0.05]),
        ),
    ];
    for (name, (phi, fd)) in cases {
        let err = scaled_max_error(&phi, &fd);
        println!(
            "{name}: max |Φ| = {:.3e}, scaled max |Φ - FD| = {err:.2e}",
            phi.amax()
        );
        assert!(
            err < 1e-6,
            "{name}: Φ vs FD error {err:e}\nΦ {phi}\nFD {fd}"
        );
    }
}

/// Φ by the variational equations and by central FD of `integrate`.
fn flow_and_fd<P: Plant>(
    problem: &Problem<P>,
    t0: f64,
    t1: f64,
    y0: &[f64],
) -> (DMatrix<f64>, DMatrix<f64>) {
    let field = Field(problem.system());
    let d = problem.dimension();
    let opts = tight();
    let identity = DMatrix::identity(d, d);
    let flow = integrate(&field, t0, t1, y0, Some(&identity), false, &opts).unwrap();
    let phi = flow.sensitivity.unwrap();
    let fd = fd_jacobian(y0, d, 1e-5, |w| {
        integrate(&field, t0, t1, w, None, false, &opts)
            .unwrap()
            .y_end
            .as_slice()
            .to_vec()
    });
    (phi, fd)
}

/// The multiple-shooting residual `R(s)` and its Jacobian, assembled from public pieces exactly
/// as the rustdoc of `src/shooting.rs` defines them (`r₀`, continuity defects, `r_f`; blocks
/// `B₀`, `Φ_k`, `-I`, `B_f Φ_{K-1}`).
fn shooting_residual<P: Plant>(
    problem: &Problem<P>,
    nodes: &[f64],
    s: &DVector<f64>,
    with_jacobian: bool,
    opts: &IntegratorOptions,
) -> (DVector<f64>, DMatrix<f64>) {
    let d = problem.dimension();
    let half = d / 2;
    let kk = nodes.len() - 1;
    let size = d * kk;
    let field = Field(problem.system());
    let identity = DMatrix::identity(d, d);
    let mut r = DVector::zeros(size);
    let mut jac = DMatrix::zeros(size, size);
    for k in 0..kk {
        let sk = s.rows(k * d, d);
        let flow = integrate(
            &field,
            nodes[k],
            nodes[k + 1],
            sk.as_slice(),
            with_jacobian.then_some(&identity),
            false,
            opts,
        )
        .unwrap();
        if k + 1 < kk {
            let row = half + k * d;
            for i in 0..d {
                r[row + i] = flow.y_end[i] - s[(k + 1) * d + i];
            }
            if with_jacobian {
                jac.view_mut((row, k * d), (d, d))
                    .copy_from(flow.sensitivity.as_ref().unwrap());
                for i in 0..d {
                    jac[(row + i, (k + 1) * d + i)] = -1.0;
                }
            }
        } else {
            let mut bc = vec![0.0; d];
            problem.boundary_residual(s.rows(0, d).as_slice(), flow.y_end.as_slice(), &mut bc);
            for i in 0..half {
                r[i] = bc[i];
                r[size - half + i] = bc[half + i];
            }
            if with_jacobian {
                let (b0, bf) = problem.boundary_jacobians(flow.y_end.as_slice());
                jac.view_mut((0, 0), (half, d))
                    .copy_from(&b0.view((0, 0), (half, d)));
                let bphi = bf.view((half, 0), (half, d)) * flow.sensitivity.as_ref().unwrap();
                jac.view_mut((size - half, k * d), (half, d))
                    .copy_from(&bphi);
            }
        }
    }
    (r, jac)
}

/// A plant with a terminal cost, so that `B_f` has the `-∂²φ/∂x²` block of a free end.
#[derive(Clone)]
struct TerminalCost;

impl Plant for TerminalCost {
    fn state_names(&self) -> Vec<String> {
        vec!["q".into(), "v".into()]
    }
    fn control_names(&self) -> Vec<String> {
        vec!["u".into()]
    }
    fn parameter_names(&self) -> Vec<String> {
        vec!["k".into()]
    }
    fn nominal_parameters(&self) -> Vec<f64> {
        vec![2.0]
    }
    fn dynamics<T: Scalar>(&self, _t: f64, x: &[T], u: &[T], p: &[T], dx: &mut [T]) {
        dx[0] = x[1];
        dx[1] = -p[0] * x[0] - x[0] * x[0] * x[0] * 0.3 + u[0];
    }
    fn running_cost<T: Scalar>(&self, _t: f64, _x: &[T], u: &[T]) -> T {
        u[0] * u[0] * 0.5
    }
    fn terminal_cost<T: Scalar>(&self, x: &[T]) -> T {
        (x[0] - 1.0) * (x[0] - 1.0) * 5.0
            + x[0] * x[0] * x[1] * x[1] * 0.5
            + x[1] * x[1] * x[1] * 0.1
    }
    fn control_affine(&self) -> bool {
        true
    }
    fn cost_quadratic_in_control(&self) -> bool {
        true
    }
}

/// The assembled shooting Jacobian equals central FD of the assembled residual (so the
/// boundary Jacobians, Φ and the block layout are consistent), its nonzeros lie inside
/// `jacobian_pattern`, and the pattern has the structural count of the rustdoc's block picture:
/// `N` (rows of `B₀`, one entry each) + `(K-1)(d² + d)` (`Φ_k` and `-I`) + `N·d` (`B_f Φ`).
/// Finally, Newton from a perturbed solution converges quadratically, which an inexact
/// Jacobian inside the solver would destroy.
#[test]
fn shooting_jacobian_structure_and_finite_differences() {
    let solver = MultipleShooting::default();
    // Robust test case I, K = 4, and a free-end problem with a terminal cost, K = 3.
    let robust = mass_spring_problem(1.0, 1.0, &["k"]);
    let free_end = ProblemBuilder::new(TerminalCost)
        .horizon(0.0, 1.5)
        .initial(vec![Boundary::Fixed(0.2), Boundary::Free])
        .terminal(vec![Boundary::Free, Boundary::Free])
        .desensitize(&["k"])
        .build()
        .unwrap();
    let opts = tight();
    let (e1, c1) = run_shooting_check(&robust, &solver, 4, &opts);
    let (e2, c2) = run_shooting_check(&free_end, &solver, 3, &opts);
    println!(
        "shooting Jacobian vs FD: robust case I {e1:.2e} (pattern count {c1}), free end {e2:.2e} (pattern count {c2})"
    );
    // N = 4, d = 8, K = 4: 4 + 3·72 + 32.
    assert_eq!(c1, 4 + 3 * (64 + 8) + 4 * 8);
    assert_eq!(c2, 4 + 2 * (64 + 8) + 4 * 8);

    // A synthetic B_f with an empty row: that row of the last block stays structurally zero.
    let d = 4;
    let b0 = DMatrix::<f64>::identity(d, d);
    let mut bf = DMatrix::<f64>::zeros(d, d);
    bf[(2, 0)] = 1.0; // only the first terminal row is present
    let p = jacobian_pattern(2, &b0, &bf);
    assert_eq!(p.shape(), (8, 8));
    let count = p.iter().filter(|&&b| b).count();
    assert_eq!(count, 2 + (16 + 4) + 4);
    assert!(p.row(6).iter().any(|&b| b) && !p.row(7).iter().any(|&b| b));
}

/// Returns (scaled max |J - FD|, pattern nonzero count) and asserts the checks described above.
fn run_shooting_check<P: Plant>(
    problem: &Problem<P>,
    solver: &MultipleShooting,
    kk: usize,
    opts: &IntegratorOptions,
) -> (f64, usize) {
    let shooting = MultipleShooting::new(ShootingOptions {
        nodes: desens::shooting::Nodes::Uniform(kk),
        ..solver.options.clone()
    })
    .unwrap();
    let sol = shooting.solve(problem, &Guess::Default).unwrap();
    assert!(sol.converged(), "the check problem must solve");
    let nodes = shooting
        .options
        .node_times(problem.t0(), problem.tf())
        .unwrap();
    let d = problem.dimension();
    // A point near, not at, the solution.
    let mut s = DVector::zeros(d * kk);
    for (k, &tk) in nodes.iter().enumerate().take(kk) {
        s.rows_mut(k * d, d).copy_from(&sol.evaluate(tk));
    }
    for (i, v) in s.iter_mut().enumerate() {
        *v += 1e-2 * ((i as f64) * 0.37).cos();
    }
    let (r, jac) = shooting_residual(problem, &nodes, &s, true, opts);
    assert!(r.amax() > 1e-4, "the test point should not be a solution");
    let fd = fd_jacobian(s.as_slice(), d * kk, 1e-5, |w| {
        shooting_residual(problem, &nodes, &DVector::from_column_slice(w), false, opts)
            .0
            .as_slice()
            .to_vec()
    });
    let err = scaled_max_error(&jac, &fd);
    assert!(err < 1e-6, "shooting Jacobian vs FD error {err:e}");

    // The pattern covers the assembled matrix and nothing structurally absent is nonzero.
    let yf = sol.evaluate(problem.tf());
    let (b0, bf) = problem.boundary_jacobians(yf.as_slice());
    let pattern = jacobian_pattern(kk, &b0, &bf);
    assert_eq!(pattern.shape(), (d * kk, d * kk));
    for r in 0..d * kk {
        for c in 0..d * kk {
            if jac[(r, c)] != 0.0 {
                assert!(
                    pattern[(r, c)],
                    "nonzero J[{r},{c}] = {} outside the pattern",
                    jac[(r, c)]
                );
            }
        }
    }
    // Every dense block of the pattern is actually dense here (no structurally wasted entries
    // except the unit blocks, which are exactly the pattern's diagonal -I and B₀ entries).
    let pattern_count = pattern.iter().filter(|&&b| b).count();
    let nonzero = jac.iter().filter(|&&v| v != 0.0).count();
    assert!(
        nonzero as f64 >= 0.95 * pattern_count as f64,
        "pattern {pattern_count} is much larger than the nonzeros {nonzero}"
    );

    // Quadratic convergence of the solver's own Newton from a perturbed solution.
    let perturbed = |t: f64| {
        let mut y = sol.evaluate(t);
        for (i, v) in y.iter_mut().enumerate() {
            *v += 1e-3 * (1.0 + i as f64 + t).sin();
        }
        y
    };
    let again = shooting
        .solve(problem, &Guess::Function(&perturbed))
        .unwrap();
    assert!(again.converged());
    let norms: Vec<f64> = again.log.iter().map(|r| r.residual_norm).collect();
    println!("Newton residual norms from a 1e-3 perturbation: {norms:?}");
    assert!(again.counters.newton_iterations <= 4, "{norms:?}");
    for w in norms.windows(2) {
        // r_{k+1} <= C r_k² with a generous C, whenever r_k is well above the noise floor.
        if w[0] > 1e-7 {
            assert!(
                w[1] <= 1e3 * w[0] * w[0] + 1e-10,
                "not quadratic: {norms:?}"
            );
        }
    }
    (err, pattern_count)
}

/// A free end with a terminal cost: the solved problem satisfies the transversality condition
/// `λ(tf) = ∂φ/∂x(tf)` (checked against FD of `φ`), a free initial component has `λ(t0) = 0`,
/// the cost includes `φ(x(tf))`, and `λ(t0)` of the fixed component is `∂J*/∂x0` by central FD
/// of re-solves.
#[test]
fn transversality_and_terminal_cost() {
    let build = |q0: f64| {
        ProblemBuilder::new(TerminalCost)
            .horizon(0.0, 1.5)
            .initial(vec![Boundary::Fixed(q0), Boundary::Free])
            .terminal(vec![Boundary::Free, Boundary::Free])
            .build()
            .unwrap()
    };
    let solver = MultipleShooting::default();
    let problem = build(0.2);
    let sol = solver.solve(&problem, &Guess::Default).unwrap();
    assert!(sol.converged());
    let xf = sol.state(1.5);
    let phi = |x: &[f64]| vec![TerminalCost.terminal_cost(x)];
    let grad = fd_jacobian(xf.as_slice(), 1, 1e-6, phi);
    let lf = sol.costate(1.5);
    println!(
        "λ(tf) = {:?}, ∂φ/∂x by FD = {:?}",
        lf.as_slice(),
        grad.as_slice()
    );
    assert!(grad.amax() > 0.1, "the terminal cost should matter");
    assert_close("λ(tf) = ∂φ/∂x", lf.as_slice(), grad.as_slice(), 1e-8);
    let l0 = sol.initial_costate();
    assert!(
        l0[1].abs() < 1e-9,
        "free initial velocity: λ_v(t0) = {}",
        l0[1]
    );
    // The cost is ∫ L + φ: recompute ∫ u²/2 by Simpson on the dense output.
    let n = 3000;
    let mut integral = 0.0;
    for i in 0..=n {
        let t = 1.5 * i as f64 / n as f64;
        let w = if i == 0 || i == n {
            1.0
        } else if i % 2 == 1 {
            4.0
        } else {
            2.0
        };
        let u = sol.control(&problem, t).unwrap()[0];
        integral += w * 0.5 * u * u;
    }
    integral *= 1.5 / n as f64 / 3.0;
    let expected = integral + TerminalCost.terminal_cost(xf.as_slice());
    assert_close("J = ∫L + φ", &[sol.cost], &[expected], 1e-9);
    // λ_q(t0) = ∂J*/∂q0.
    let h = 1e-5;
    let jp = solver
        .solve(&build(0.2 + h), &Guess::Solution(&sol))
        .unwrap();
    let jm = solver
        .solve(&build(0.2 - h), &Guess::Solution(&sol))
        .unwrap();
    let fd = (jp.cost - jm.cost) / (2.0 * h);
    println!("λ_q(t0) = {:.10}, ∂J*/∂q0 by FD = {fd:.10}", l0[0]);
    assert_close("λ_q(t0) = ∂J*/∂q0", &[l0[0]], &[fd], 1e-6);
}

/// End to end on the non-quadratic path (`u*` by pointwise Newton, state-dependent `L`):
/// the awkward plant, nominal (tf = 1) and desensitized w.r.t. `k` (tf = 3, through
/// `solve_robust`), solves, and `λ(t0) = ∂J*/∂x0` by central FD of re-solves.
#[test]
fn non_quadratic_plant_costate_is_the_cost_gradient() {
    let solver = MultipleShooting::default();
    for names in [&[][..], &["k"][..]] {
        let build = |x0: [f64; 2]| {
            ProblemBuilder::new(AWKWARD)
                .horizon(0.0, if names.is_empty() { 1.0 } else { 3.0 })
                .initial_state(&x0)
                .final_state(&[0.0, 0.0])
                .desensitize(names)
                .build()
                .unwrap()
        };
        let x0 = [0.2, 0.0];
        // The desensitized problem goes through the σ-continuation of `solve_robust`.
        let started = std::time::Instant::now();
        let sol = if names.is_empty() {
            solver.solve(&build(x0), &Guess::Default).unwrap()
        } else {
            desens::robust::solve_robust(&build(x0), &solver, &Default::default())
                .unwrap()
                .robust
        };
        assert!(sol.converged(), "{names:?}: {:?}", sol.termination);
        println!(
            "awkward {names:?}: solved in {:?}, λ(t0) = {:?}",
            started.elapsed(),
            sol.initial_costate().as_slice()
        );
        let l0 = sol.initial_costate();
        let h = 1e-5;
        for i in 0..2 {
            let (mut xp, mut xm) = (x0, x0);
            xp[i] += h;
            xm[i] -= h;
            let jp = solver.solve(&build(xp), &Guess::Solution(&sol)).unwrap();
            let jm = solver.solve(&build(xm), &Guess::Solution(&sol)).unwrap();
            assert!(jp.converged() && jm.converged());
            let fd = (jp.cost - jm.cost) / (2.0 * h);
            println!(
                "awkward {names:?}: J = {:.8}, λ_{i}(t0) = {:.10}, FD = {fd:.10}",
                sol.cost, l0[i]
            );
            assert_close(
                &format!("awkward {names:?} λ_{i}(t0)"),
                &[l0[i]],
                &[fd],
                1e-6,
            );
        }
    }
}
