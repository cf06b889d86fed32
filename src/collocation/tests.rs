//! Tests of the collocation internals.

use super::system::*;
use super::*;
use crate::cases::mass_spring;

fn leak<T>(v: T) -> &'static T {
    Box::leak(Box::new(v))
}

fn make_system(robust: bool, nodes: usize) -> CollocationSystem<'static, mass_spring::MassSpring> {
    let problem = leak(mass_spring::problem(robust).expect("valid problem"));
    let options = leak(CollocationOptions::default());
    let d = problem.dimension();
    // A non-uniform mesh and a smooth iterate with non-zero costates.
    let t: Vec<f64> = (0..nodes)
        .map(|i| {
            let s = i as f64 / (nodes - 1) as f64;
            2.0 * (s + 0.1 * (std::f64::consts::PI * s).sin())
        })
        .map(|t: f64| t.min(2.0))
        .collect();
    let mut y = Vec::with_capacity(nodes * d);
    for &ti in &t {
        let g = problem.default_guess(ti);
        for k in 0..d {
            y.push(g[k] + 0.1 * ((k + 1) as f64 * ti).cos());
        }
    }
    let mut s = CollocationSystem::new(problem, options, t, y);
    s.evaluate_current().expect("evaluates");
    s
}

fn dense_jacobian(s: &CollocationSystem<'_, mass_spring::MassSpring>) -> DMatrix<f64> {
    s.lu.to_dense()
}

#[test]
fn jacobian_pattern_matches_assembled_nonzeros() {
    for robust in [false, true] {
        let nodes = 5;
        let mut s = make_system(robust, nodes);
        s.evaluate_jacobians().expect("evaluates");
        s.assemble();
        let jac = dense_jacobian(&s);
        let d = s.d;
        let (b0, bf) = s
            .problem
            .boundary_jacobians(&s.current.y[(nodes - 1) * d..]);
        let pattern = jacobian_pattern(nodes, &b0, &bf);
        assert_eq!(pattern.shape(), jac.shape());
        for r in 0..jac.nrows() {
            for c in 0..jac.ncols() {
                if jac[(r, c)] != 0.0 {
                    assert!(pattern[(r, c)], "nonzero outside the pattern at ({r}, {c})");
                }
            }
        }
        // The boundary rows are exactly the pattern; each collocation block is non-trivial
        // and its diagonal (±I + O(h)) is nonzero.
        let half = d / 2;
        for r in (0..half).chain(jac.nrows() - half..jac.nrows()) {
            for c in 0..jac.ncols() {
                assert_eq!(
                    pattern[(r, c)],
                    jac[(r, c)] != 0.0,
                    "boundary row {r}, col {c}"
                );
            }
        }
        for i in 0..nodes - 1 {
            for k in 0..d {
                let r = half + i * d + k;
                assert!(jac[(r, i * d + k)] != 0.0 && jac[(r, (i + 1) * d + k)] != 0.0);
            }
        }
    }
}

#[test]
fn jacobian_matches_finite_differences() {
    for robust in [false, true] {
        let nodes = 4;
        let mut s = make_system(robust, nodes);
        s.evaluate_jacobians().expect("evaluates");
        s.assemble();
        let jac = dense_jacobian(&s);
        let n = s.size();
        let base = s.current.clone();
        let mut fd = DMatrix::zeros(n, n);
        for c in 0..n {
            let eps = 1e-6 * (1.0 + base.y[c].abs());
            let mut plus = base.clone();
            plus.y[c] += eps;
            let mut minus = base.clone();
            minus.y[c] -= eps;
            let mut work = Work::default();
            let mut bc = vec![0.0; s.d];
            for point in [&mut plus, &mut minus] {
                CollocationSystem::evaluate(
                    s.problem,
                    &s.t,
                    &s.h,
                    point,
                    &mut bc,
                    &mut work,
                    &[],
                    &[],
                )
                .expect("evaluates");
            }
            for r in 0..n {
                fd[(r, c)] = (plus.residual[r] - minus.residual[r]) / (2.0 * eps);
            }
        }
        let err = (&jac - &fd).amax();
        assert!(
            err < 1e-7 * (1.0 + jac.amax()),
            "robust = {robust}: |J - FD| = {err:e}"
        );
    }
}

#[test]
fn refinement_reuses_fields_and_carries_jacobians() {
    let mut s = make_system(true, 9);
    s.evaluate_jacobians().expect("evaluates");
    // Refine some intervals by one or two nodes, remove one node, keep the rest.
    let tol = s.options.tolerance;
    let rms = [
        1e3 * tol,
        0.5 * tol,
        2.0 * tol,
        1e-4 * tol,
        1e-4 * tol,
        0.5 * tol,
        0.5 * tol,
        1e4 * tol,
    ];
    let plan = s.refined_mesh(&rms);
    assert_eq!((plan.added, plan.removed), (2 + 1 + 2, 1));
    let t = plan.t.clone();
    assert!(t.windows(2).all(|w| w[1] > w[0]) && t[0] == 0.0 && t[t.len() - 1] == 2.0);
    s.apply_refinement(plan).expect("refines");
    // The partially reused evaluation equals a full one.
    let mut full = s.current.clone();
    let mut work = Work::default();
    let mut bc = vec![0.0; s.d];
    CollocationSystem::evaluate(
        s.problem,
        &s.t,
        &s.h,
        &mut full,
        &mut bc,
        &mut work,
        &[],
        &[],
    )
    .expect("evaluates");
    let err = full
        .residual
        .iter()
        .zip(&s.current.residual)
        .fold(0.0_f64, |a, (x, y)| a.max((x - y).abs()));
    assert!(err < 1e-14, "reused fields differ: {err:e}");
    // Interpolated Jacobians approximate the AD ones at the new points.
    assert!(!s.jacobians.on_current_mesh);
    s.assemble();
    let carried = s.lu.to_dense();
    s.evaluate_jacobians().expect("evaluates");
    s.assemble();
    let fresh = s.lu.to_dense();
    let err = (&carried - &fresh).amax();
    assert!(err < 5e-2 * fresh.amax(), "carried Jacobian error {err:e}");
}

#[test]
fn cubic_hermite_reproduces_cubics() {
    // y = t³ - t on [0.5, 1.5].
    let (a, h) = (0.5, 1.0);
    let y = |t: f64| t * t * t - t;
    let dy = |t: f64| 3.0 * t * t - 1.0;
    for theta in [0.0, 0.2, 0.5, 0.9, 1.0] {
        let mut v = [0.0];
        let mut s = [0.0];
        cubic_hermite(
            theta,
            h,
            &[y(a)],
            &[dy(a)],
            &[y(a + h)],
            &[dy(a + h)],
            &mut v,
            Some(&mut s),
        );
        let t = a + theta * h;
        assert!((v[0] - y(t)).abs() < 1e-14 && (s[0] - dy(t)).abs() < 1e-13);
    }
}
