//! A problem with a closed-form solution: the rest-to-rest double integrator.
//!
//! `q'' = u`, state `x = [q, q']`, `L = u²/2`, `q(0) = q'(0) = 0`, `q(T) = d`, `q'(T) = 0`.
//! PMP: `H = u²/2 + λ₁ q' + λ₂ u`, `u* = -λ₂`, `λ₁' = 0`, `λ₂' = -λ₁`, hence
//!
//! ```text
//! u(t) = (6d/T²)(1 - 2t/T),   q(t) = d (3s² - 2s³) with s = t/T,   J = 6 d²/T³,
//! λ₁ = -12 d/T³,   λ₂(t) = -u(t).
//! ```
//!
//! The solver must reproduce these to 1e-9 with the default options, with single shooting
//! (K = 1), with K = 5 nodes, with BDF, and with non-uniform explicit node times.

use crate::common::DoubleIntegrator;
use approx::assert_abs_diff_eq;
use desens::integrate::{IntegratorOptions, Method};
use desens::problem::{Problem, ProblemBuilder};
use desens::shooting::{Guess, MultipleShooting, Nodes, ShootingOptions};

const D: f64 = 1.5;
const T: f64 = 2.0;

fn problem() -> Problem<DoubleIntegrator> {
    ProblemBuilder::new(DoubleIntegrator::default())
        .horizon(0.0, T)
        .initial_state(&[0.0, 0.0])
        .final_state(&[D, 0.0])
        .build()
        .unwrap()
}

fn u_exact(t: f64) -> f64 {
    6.0 * D / (T * T) * (1.0 - 2.0 * t / T)
}

fn q_exact(t: f64) -> f64 {
    let s = t / T;
    D * (3.0 * s * s - 2.0 * s * s * s)
}

fn check(name: &str, options: ShootingOptions, tol: f64) {
    let problem = problem();
    let solver = MultipleShooting::new(options).unwrap();
    let sol = solver.solve(&problem, &Guess::Default).unwrap();
    assert!(sol.converged(), "{name}: {:?}", sol.termination);
    // The TPBVP is linear, so Newton needs one step (a second one at most, for rounding).
    assert!(
        sol.counters.newton_iterations <= 2,
        "{name}: {} Newton iterations for a linear TPBVP",
        sol.counters.newton_iterations
    );
    let j_exact = 6.0 * D * D / (T * T * T);
    let mut worst_u = 0.0_f64;
    let mut worst_x = 0.0_f64;
    for i in 0..=16 {
        let t = T * i as f64 / 16.0;
        let u = sol.control(&problem, t).unwrap()[0];
        worst_u = worst_u.max((u - u_exact(t)).abs());
        let x = sol.state(t);
        let v_exact = D * (6.0 * t / (T * T) - 6.0 * t * t / (T * T * T));
        worst_x = worst_x.max((x[0] - q_exact(t)).abs().max((x[1] - v_exact).abs()));
        let l = sol.costate(t);
        assert!(
            (l[0] + 12.0 * D / (T * T * T)).abs() < tol && (l[1] + u_exact(t)).abs() < tol,
            "{name}: λ({t}) = {l:?}"
        );
    }
    let rel_j = (sol.cost - j_exact).abs() / j_exact;
    println!(
        "{name}: J = {:.12} (exact {j_exact:.12}, rel err {rel_j:.1e}), max |u - u_exact| = {worst_u:.1e}, max |x - x_exact| = {worst_x:.1e}, {} Newton iterations",
        sol.cost, sol.counters.newton_iterations
    );
    assert!(worst_u < tol, "{name}: max |u - u_exact| = {worst_u:e}");
    assert!(worst_x < tol, "{name}: max |x - x_exact| = {worst_x:e}");
    assert!(rel_j < tol, "{name}: J = {} vs {j_exact}", sol.cost);
    // λ(t0) = ∂J*/∂x0 in closed form. For rest-to-rest from (q0, v0) to (d, 0) the optimal cost is
    // J = 6 (d - q0 - v0 T/2)²/T³ + v0²/(2T): ∂J/∂q0 = -12 d/T³, ∂J/∂v0 = -6 d/T² at (0, 0).
    let l0 = sol.initial_costate();
    assert_abs_diff_eq!(l0[0], -12.0 * D / T.powi(3), epsilon = tol);
    assert_abs_diff_eq!(l0[1], -6.0 * D / (T * T), epsilon = tol);
}

#[test]
fn default_options() {
    check("default (K = 4, tsit45)", ShootingOptions::default(), 1e-9);
}

#[test]
fn single_shooting() {
    check(
        "K = 1",
        ShootingOptions {
            nodes: Nodes::Uniform(1),
            ..ShootingOptions::default()
        },
        1e-9,
    );
}

#[test]
fn five_nodes() {
    check(
        "K = 5",
        ShootingOptions {
            nodes: Nodes::Uniform(5),
            ..ShootingOptions::default()
        },
        1e-9,
    );
}

#[test]
fn explicit_nonuniform_nodes() {
    check(
        "nodes [0, 0.1, 0.7, 1.9, 2]",
        ShootingOptions {
            nodes: Nodes::Times(vec![0.0, 0.1, 0.7, 1.9, 2.0]),
            ..ShootingOptions::default()
        },
        1e-9,
    );
}

#[test]
fn bdf() {
    check(
        "BDF, K = 4",
        ShootingOptions {
            integrator: IntegratorOptions {
                method: Method::Bdf,
                ..IntegratorOptions::default()
            },
            ..ShootingOptions::default()
        },
        1e-9,
    );
}

#[test]
fn bdf_single_shooting() {
    check(
        "BDF, K = 1",
        ShootingOptions {
            nodes: Nodes::Uniform(1),
            integrator: IntegratorOptions {
                method: Method::Bdf,
                ..IntegratorOptions::default()
            },
            ..ShootingOptions::default()
        },
        1e-9,
    );
}
