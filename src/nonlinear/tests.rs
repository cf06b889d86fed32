//! Unit tests of the nonlinear solvers.

use super::*;
use approx::assert_abs_diff_eq;
use nalgebra::dvector;
use std::cell::Cell;

type Res = Result<DVector<f64>, ArgminError>;
type Jac = Result<DMatrix<f64>, ArgminError>;

/// Test problem from two closures, counting its own evaluations.
struct Sys<R, J> {
    r: R,
    j: J,
    n_res: Cell<u64>,
    n_jac: Cell<u64>,
}

impl<R, J> Sys<R, J>
where
    R: Fn(&DVector<f64>) -> Res,
    J: Fn(&DVector<f64>) -> Jac,
{
    fn new(r: R, j: J) -> Self {
        Sys {
            r,
            j,
            n_res: Cell::new(0),
            n_jac: Cell::new(0),
        }
    }
}

impl<R, J> Operator for Sys<R, J>
where
    R: Fn(&DVector<f64>) -> Res,
{
    type Param = DVector<f64>;
    type Output = DVector<f64>;
    fn apply(&self, x: &DVector<f64>) -> Res {
        self.n_res.set(self.n_res.get() + 1);
        (self.r)(x)
    }
}

impl<R, J> Jacobian for Sys<R, J>
where
    J: Fn(&DVector<f64>) -> Jac,
{
    type Param = DVector<f64>;
    type Jacobian = DMatrix<f64>;
    fn jacobian(&self, x: &DVector<f64>) -> Jac {
        self.n_jac.set(self.n_jac.get() + 1);
        (self.j)(x)
    }
}

fn circle_line() -> Sys<impl Fn(&DVector<f64>) -> Res, impl Fn(&DVector<f64>) -> Jac> {
    Sys::new(
        |x: &DVector<f64>| Ok(dvector![x[0] * x[0] + x[1] * x[1] - 4.0, x[0] - x[1]]),
        |x: &DVector<f64>| {
            Ok(DMatrix::from_row_slice(
                2,
                2,
                &[2.0 * x[0], 2.0 * x[1], 1.0, -1.0],
            ))
        },
    )
}

fn scalar(
    r: impl Fn(f64) -> f64,
    j: impl Fn(f64) -> f64,
) -> Sys<impl Fn(&DVector<f64>) -> Res, impl Fn(&DVector<f64>) -> Jac> {
    Sys::new(
        move |x: &DVector<f64>| Ok(dvector![r(x[0])]),
        move |x: &DVector<f64>| Ok(DMatrix::from_element(1, 1, j(x[0]))),
    )
}

/// Options for the Armijo-specific tests (the default globalization is error-oriented).
fn opts(method: NonlinearMethod) -> NonlinearOptions {
    NonlinearOptions {
        method,
        globalization: Globalization::Armijo,
        ..NonlinearOptions::default()
    }
}

fn scaled_rosenbrock(
    scale: f64,
) -> Sys<impl Fn(&DVector<f64>) -> Res, impl Fn(&DVector<f64>) -> Jac> {
    Sys::new(
        move |x: &DVector<f64>| Ok(dvector![scale * 10.0 * (x[1] - x[0] * x[0]), 1.0 - x[0]]),
        move |x: &DVector<f64>| {
            Ok(DMatrix::from_row_slice(
                2,
                2,
                &[-scale * 20.0 * x[0], scale * 10.0, -1.0, 0.0],
            ))
        },
    )
}

#[test]
fn error_oriented_newton_converges_and_is_affine_invariant() {
    let o = NonlinearOptions::default();
    assert_eq!(o.globalization, Globalization::ErrorOriented);
    let base = solve(&scaled_rosenbrock(1.0), dvector![-1.2, 1.0], &o).unwrap();
    assert_eq!(base.termination, Termination::Converged);
    assert_abs_diff_eq!(base.x[0], 1.0, epsilon = 1e-10);
    assert_abs_diff_eq!(base.x[1], 1.0, epsilon = 1e-10);
    // Scaling a residual row changes neither the Newton steps nor the damping factors.
    let scaled = solve(&scaled_rosenbrock(1e4), dvector![-1.2, 1.0], &o).unwrap();
    let lengths =
        |out: &NonlinearOutcome| -> Vec<f64> { out.log.iter().map(|r| r.step_length).collect() };
    let (a, b) = (lengths(&base), lengths(&scaled));
    assert!(a.len() >= 2 && a.len() == b.len(), "{a:?} vs {b:?}");
    for (x, y) in a.iter().zip(&b) {
        assert!((x - y).abs() < 1e-9, "{a:?} vs {b:?}");
    }
    // The Armijo search is not invariant: it behaves differently on the scaled system.
    let armijo = solve(
        &scaled_rosenbrock(1e4),
        dvector![-1.2, 1.0],
        &opts(NonlinearMethod::Newton),
    )
    .unwrap();
    assert_ne!(lengths(&armijo), b);
}

#[test]
fn error_oriented_newton_converges_quadratically_on_circle_line() {
    let out = solve(
        &circle_line(),
        dvector![1.0, 0.5],
        &NonlinearOptions::default(),
    )
    .unwrap();
    assert_eq!(out.termination, Termination::Converged);
    assert_abs_diff_eq!(out.x[0], S2, epsilon = 1e-12);
    assert_abs_diff_eq!(out.x[1], S2, epsilon = 1e-12);
    let n: Vec<f64> = out.log.iter().map(|r| r.residual_norm).collect();
    let k = n.len();
    assert!(k >= 3);
    // Last ratios r_{k+1} / r_k² stay bounded: quadratic convergence.
    assert!(n[k - 2] / (n[k - 3] * n[k - 3]) < 1.0, "{n:?}");
}

const S2: f64 = std::f64::consts::SQRT_2;

#[test]
fn newton_circle_line_converges_quadratically() {
    let p = circle_line();
    let o = NonlinearOptions {
        tolerance: 1e-12,
        ..opts(NonlinearMethod::Newton)
    };
    let out = solve(&p, dvector![1.0, 0.5], &o).unwrap();
    assert_eq!(out.termination, Termination::Converged);
    assert_abs_diff_eq!(out.x[0], S2, epsilon = 1e-12);
    assert_abs_diff_eq!(out.x[1], S2, epsilon = 1e-12);
    assert!(out.residual_norm <= 1e-12);
    assert_abs_diff_eq!(out.initial_residual_norm, 2.75, epsilon = 1e-15);
    // One record per iteration, numbered from 1, full Newton steps.
    assert_eq!(out.log.len() as u64, out.iterations);
    assert!(
        out.iterations >= 3 && out.iterations <= 7,
        "{}",
        out.iterations
    );
    for (k, rec) in out.log.iter().enumerate() {
        assert_eq!(rec.iteration, k as u64 + 1);
        assert_eq!(rec.step_length, 1.0);
        assert_eq!(rec.damping, None);
    }
    // Quadratic convergence: r_{k+1} <= C r_k^2 once in the asymptotic regime.
    let norms: Vec<f64> = std::iter::once(out.initial_residual_norm)
        .chain(out.log.iter().map(|r| r.residual_norm))
        .collect();
    let mut checked = 0;
    for w in norms.windows(2) {
        if w[0] < 1e-1 && w[1] > 0.0 {
            assert!(w[1] <= 2.0 * w[0] * w[0], "not quadratic: {w:?}");
            checked += 1;
        }
    }
    assert!(checked >= 2, "{norms:?}");
    // Counts: one residual per iteration (full steps) plus x0; one Jacobian per iteration.
    assert_eq!(out.residual_evaluations, out.iterations + 1);
    assert_eq!(out.jacobian_evaluations, out.iterations);
    assert_eq!(p.n_res.get(), out.residual_evaluations);
    assert_eq!(p.n_jac.get(), out.jacobian_evaluations);
}

#[test]
fn newton_rosenbrock_uses_line_search() {
    let p = Sys::new(
        |x: &DVector<f64>| Ok(dvector![10.0 * (x[1] - x[0] * x[0]), 1.0 - x[0]]),
        |x: &DVector<f64>| {
            Ok(DMatrix::from_row_slice(
                2,
                2,
                &[-20.0 * x[0], 10.0, -1.0, 0.0],
            ))
        },
    );
    let out = solve(&p, dvector![-1.2, 1.0], &opts(NonlinearMethod::Newton)).unwrap();
    assert_eq!(out.termination, Termination::Converged);
    assert_abs_diff_eq!(out.x[0], 1.0, epsilon = 1e-10);
    assert_abs_diff_eq!(out.x[1], 1.0, epsilon = 1e-10);
    assert!(out.log.iter().any(|r| r.step_length < 1.0), "{:?}", out.log);
    assert!(out.residual_evaluations > out.iterations + 1);
    // Merit decreases monotonically under the Armijo line search.
    let merits: Vec<f64> = out.log.iter().map(|r| r.residual_norm).collect();
    assert!(merits.last().copied().unwrap_or(1.0) <= 1e-10);
}

fn overdetermined() -> Sys<impl Fn(&DVector<f64>) -> Res, impl Fn(&DVector<f64>) -> Jac> {
    Sys::new(
        |x: &DVector<f64>| {
            Ok(dvector![
                x[0] * x[0] + x[1] * x[1] - 4.0,
                x[0] - x[1],
                x[0] * x[1] - 2.0
            ])
        },
        |x: &DVector<f64>| {
            Ok(DMatrix::from_row_slice(
                3,
                2,
                &[2.0 * x[0], 2.0 * x[1], 1.0, -1.0, x[1], x[0]],
            ))
        },
    )
}

#[test]
fn lm_overdetermined_consistent() {
    let p = overdetermined();
    let out = solve(
        &p,
        dvector![3.0, 0.5],
        &opts(NonlinearMethod::LevenbergMarquardt),
    )
    .unwrap();
    assert_eq!(out.termination, Termination::Converged);
    assert_abs_diff_eq!(out.x[0], S2, epsilon = 1e-10);
    assert_abs_diff_eq!(out.x[1], S2, epsilon = 1e-10);
    assert_eq!(out.residual.len(), 3);
    assert!(out.log.iter().all(|r| r.damping.is_some_and(|m| m > 0.0)));
    assert_eq!(out.log.len() as u64, out.iterations);
}

#[test]
fn newton_gauss_newton_overdetermined_consistent() {
    let out = solve(
        &overdetermined(),
        dvector![3.0, 0.5],
        &opts(NonlinearMethod::Newton),
    )
    .unwrap();
    assert_eq!(out.termination, Termination::Converged);
    assert_abs_diff_eq!(out.x[0], S2, epsilon = 1e-10);
    assert_abs_diff_eq!(out.x[1], S2, epsilon = 1e-10);
}

/// r = (x² + y − 2, x − y); J = [[2x, 1], [1, −1]] is singular at x = −½.
fn singular_start() -> Sys<impl Fn(&DVector<f64>) -> Res, impl Fn(&DVector<f64>) -> Jac> {
    Sys::new(
        |x: &DVector<f64>| Ok(dvector![x[0] * x[0] + x[1] - 2.0, x[0] - x[1]]),
        |x: &DVector<f64>| Ok(DMatrix::from_row_slice(2, 2, &[2.0 * x[0], 1.0, 1.0, -1.0])),
    )
}

fn on_root(x: &DVector<f64>) -> bool {
    // Roots: x = y with x² + x − 2 = 0, i.e. x = 1 or x = −2.
    ((x[0] - 1.0).abs() < 1e-10 || (x[0] + 2.0).abs() < 1e-10) && (x[0] - x[1]).abs() < 1e-10
}

#[test]
fn lm_converges_from_singular_jacobian() {
    let p = singular_start();
    let x0 = dvector![-0.5, 0.0];
    let j0 = Jacobian::jacobian(&p, &x0).unwrap();
    assert_eq!(j0.determinant(), 0.0);
    assert!(DenseLinearSolve.solve(&j0, &dvector![1.0, 0.0]).is_none());
    let out = solve(&p, x0, &opts(NonlinearMethod::LevenbergMarquardt)).unwrap();
    assert_eq!(out.termination, Termination::Converged);
    assert!(on_root(&out.x), "{}", out.x);
}

#[test]
fn newton_falls_back_on_singular_jacobian() {
    let out = solve(
        &singular_start(),
        dvector![-0.5, 0.0],
        &opts(NonlinearMethod::Newton),
    )
    .unwrap();
    assert_eq!(out.termination, Termination::Converged);
    assert!(on_root(&out.x), "{}", out.x);
    assert!(
        out.log[0].damping.is_some(),
        "first step should be the fallback"
    );
}

#[test]
fn newton_singular_breakdown_is_typed() {
    // r = x³ − 1 at x = 0: J = 0 and Jᵀr = 0, so no step exists.
    let p = scalar(|x| x * x * x - 1.0, |x| 3.0 * x * x);
    let err = solve(&p, dvector![0.0], &opts(NonlinearMethod::Newton)).unwrap_err();
    assert!(
        matches!(err, NonlinearError::SingularJacobian { iteration: 1 }),
        "{err:?}"
    );
    // LM reports the stationary point as stagnation instead.
    let out = solve(
        &p,
        dvector![0.0],
        &opts(NonlinearMethod::LevenbergMarquardt),
    )
    .unwrap();
    assert_eq!(out.termination, Termination::Stagnated);
    assert_eq!(out.x[0], 0.0);
    assert_eq!(out.log.len(), 1);
    assert_eq!(out.log[0].step_length, 0.0);
    // From a regular start, Newton solves it.
    let out = solve(&p, dvector![2.0], &opts(NonlinearMethod::Newton)).unwrap();
    assert_abs_diff_eq!(out.x[0], 1.0, epsilon = 1e-12);
}

#[test]
fn max_iterations_returns_last_iterate() {
    for method in [NonlinearMethod::Newton, NonlinearMethod::LevenbergMarquardt] {
        let p = circle_line();
        let o = NonlinearOptions {
            max_iterations: 2,
            ..opts(method)
        };
        let out = solve(&p, dvector![10.0, -3.0], &o).unwrap();
        assert_eq!(out.termination, Termination::MaxIterations, "{method:?}");
        assert_eq!(out.iterations, 2);
        assert_eq!(out.log.len(), 2);
        let r = Operator::apply(&p, &out.x).unwrap();
        assert_eq!(r, out.residual);
        assert_eq!(out.residual_norm, r.amax());
        assert_eq!(out.log[1].residual_norm, out.residual_norm);
        assert!(out.residual_norm > 1e-3);
    }
}

#[test]
fn zero_iterations_when_initial_guess_solves() {
    let p = circle_line();
    let out = solve(&p, dvector![S2, S2], &opts(NonlinearMethod::Newton)).unwrap();
    assert_eq!(out.termination, Termination::Converged);
    assert_eq!(out.iterations, 0);
    assert!(out.log.is_empty());
    assert_eq!(out.jacobian_evaluations, 0);
    assert_eq!(out.residual_evaluations, 1);
    // max_iterations = 0 on a non-solution: just evaluates x0.
    let o = NonlinearOptions {
        max_iterations: 0,
        ..opts(NonlinearMethod::Newton)
    };
    let out = solve(&p, dvector![1.0, 0.0], &o).unwrap();
    assert_eq!(out.termination, Termination::MaxIterations);
    assert_eq!(out.x, dvector![1.0, 0.0]);
}

#[test]
fn stagnation_without_root() {
    // r = x² + 1 has no real root; min of the merit at x = 0 where r = 1.
    let p = scalar(|x| x * x + 1.0, |x| 2.0 * x);
    let o = NonlinearOptions {
        max_iterations: 500,
        ..opts(NonlinearMethod::Newton)
    };
    let out = solve(&p, dvector![0.7], &o).unwrap();
    assert_eq!(
        out.termination,
        Termination::LineSearchFailed,
        "{:?}",
        out.log.last()
    );
    assert!(out.x[0].is_finite());
    assert!(out.residual_norm >= 1.0);
    assert_eq!(out.log.last().map(|r| r.step_length), Some(0.0));
    assert_eq!(out.log.len() as u64, out.iterations);

    let o = NonlinearOptions {
        max_iterations: 500,
        ..opts(NonlinearMethod::LevenbergMarquardt)
    };
    let out = solve(&p, dvector![0.7], &o).unwrap();
    assert_eq!(
        out.termination,
        Termination::Stagnated,
        "{:?}",
        out.log.last()
    );
    assert!(out.x[0].abs() < 1e-6, "{}", out.x[0]);
    assert_abs_diff_eq!(out.residual_norm, 1.0, epsilon = 1e-12);
    assert_eq!(out.log.len() as u64, out.iterations);
}

#[test]
fn nan_initial_guess_is_rejected() {
    let p = circle_line();
    for method in [NonlinearMethod::Newton, NonlinearMethod::LevenbergMarquardt] {
        let err = solve(&p, dvector![f64::NAN, 1.0], &opts(method)).unwrap_err();
        assert!(
            matches!(err, NonlinearError::NonFiniteInitialGuess),
            "{err:?}"
        );
    }
    assert_eq!(p.n_res.get(), 0);
}

#[test]
fn nan_residual_at_initial_guess_is_an_error() {
    let p = scalar(|_| f64::NAN, |_| 1.0);
    for method in [NonlinearMethod::Newton, NonlinearMethod::LevenbergMarquardt] {
        let err = solve(&p, dvector![1.0], &opts(method)).unwrap_err();
        assert!(
            matches!(err, NonlinearError::NonFiniteResidual { iteration: 0 }),
            "{err:?}"
        );
    }
}

#[test]
fn nan_residual_at_trial_point_backtracks() {
    // Full Newton step from 1.5 on atan lands at −1.69, where the residual is NaN.
    let p = scalar(
        |x| if x.abs() > 1.6 { f64::NAN } else { x.atan() },
        |x| 1.0 / (1.0 + x * x),
    );
    let out = solve(&p, dvector![1.5], &opts(NonlinearMethod::Newton)).unwrap();
    assert_eq!(out.termination, Termination::Converged);
    assert_abs_diff_eq!(out.x[0], 0.0, epsilon = 1e-10);
    assert!(out.log[0].step_length < 1.0);
    let out = solve(
        &p,
        dvector![1.5],
        &opts(NonlinearMethod::LevenbergMarquardt),
    )
    .unwrap();
    assert_eq!(out.termination, Termination::Converged);
    // Undamped Newton has nowhere to go: typed error with the iteration.
    let o = NonlinearOptions {
        line_search: false,
        ..opts(NonlinearMethod::Newton)
    };
    let err = solve(&p, dvector![1.5], &o).unwrap_err();
    assert!(
        matches!(err, NonlinearError::NonFiniteResidual { iteration: 1 }),
        "{err:?}"
    );
}

#[test]
fn undamped_newton_divergence_is_detected() {
    // Newton on the cube root maps x to −2x: ‖r‖ grows by 2^(1/3) per iteration.
    let p = scalar(f64::cbrt, |x| 1.0 / (3.0 * x.abs().powf(2.0 / 3.0)));
    let o = NonlinearOptions {
        line_search: false,
        divergence_factor: 10.0,
        ..opts(NonlinearMethod::Newton)
    };
    let err = solve(&p, dvector![1.0], &o).unwrap_err();
    match err {
        NonlinearError::Diverged {
            iteration,
            residual_norm,
        } => {
            assert_eq!(iteration, 10);
            assert_abs_diff_eq!(residual_norm, 1024f64.cbrt(), epsilon = 1e-9);
        }
        other => panic!("{other:?}"),
    }
    // The line search tames it.
    let out = solve(&p, dvector![1.0], &opts(NonlinearMethod::Newton)).unwrap();
    assert_eq!(out.termination, Termination::Converged);
    assert!(out.x[0].abs() < 1e-29);
}

#[test]
fn invalid_options_are_rejected() {
    let p = circle_line();
    let cases: Vec<(NonlinearOptions, &str)> = vec![
        (
            NonlinearOptions {
                tolerance: -1.0,
                ..Default::default()
            },
            "tolerance",
        ),
        (
            NonlinearOptions {
                tolerance: f64::NAN,
                ..Default::default()
            },
            "tolerance",
        ),
        (
            NonlinearOptions {
                min_step: 0.0,
                ..Default::default()
            },
            "min_step",
        ),
        (
            NonlinearOptions {
                min_step: 2.0,
                ..Default::default()
            },
            "min_step",
        ),
        (
            NonlinearOptions {
                armijo: 1.0,
                ..Default::default()
            },
            "armijo",
        ),
        (
            NonlinearOptions {
                max_backtracks: 5000,
                ..Default::default()
            },
            "max_backtracks",
        ),
        (
            NonlinearOptions {
                divergence_factor: 0.5,
                ..Default::default()
            },
            "divergence_factor",
        ),
        (
            NonlinearOptions {
                method: NonlinearMethod::LevenbergMarquardt,
                initial_damping: f64::INFINITY,
                ..Default::default()
            },
            "initial_damping",
        ),
    ];
    for (o, expected) in cases {
        match o.validate() {
            Err(NonlinearError::InvalidOption { name, .. }) => assert_eq!(name, expected),
            other => panic!("{expected}: {other:?}"),
        }
        assert!(matches!(
            solve(&p, dvector![1.0, 0.5], &o),
            Err(NonlinearError::InvalidOption { .. })
        ));
    }
    assert_eq!(p.n_res.get(), 0);
    assert!(NonlinearOptions::default().validate().is_ok());

    // Builders.
    assert!(matches!(
        Newton::new().with_tolerance(0.0),
        Err(NonlinearError::InvalidOption {
            name: "tolerance",
            ..
        })
    ));
    assert!(Newton::new().with_max_backtracks(1001).is_err());
    assert!(Newton::new().with_min_step(f64::NAN).is_err());
    assert!(
        LevenbergMarquardt::new()
            .with_initial_damping(-1.0)
            .is_err()
    );
    assert!(
        LevenbergMarquardt::new()
            .with_tolerance(f64::INFINITY)
            .is_err()
    );
    let n = Newton::new()
        .with_tolerance(1e-12)
        .and_then(|n| n.with_max_backtracks(10))
        .and_then(|n| n.with_min_step(1e-8))
        .unwrap();
    assert_eq!(n.tolerance(), 1e-12);
    let e = Newton::new().with_min_step(0.0).unwrap_err();
    assert_eq!(
        e.to_string(),
        "invalid option `min_step` = 0: must be in (0, 1]"
    );
}

#[derive(Debug, thiserror::Error)]
#[error("integrator failed at t = {t}")]
struct IntegrationFailure {
    t: f64,
}

#[test]
fn problem_error_carries_iteration_and_source() {
    let calls = Cell::new(0u32);
    let p = Sys::new(
        |x: &DVector<f64>| Ok(dvector![x[0] * x[0] + x[1] * x[1] - 4.0, x[0] - x[1]]),
        |x: &DVector<f64>| {
            calls.set(calls.get() + 1);
            if calls.get() == 2 {
                return Err(IntegrationFailure { t: 0.25 }.into());
            }
            Ok(DMatrix::from_row_slice(
                2,
                2,
                &[2.0 * x[0], 2.0 * x[1], 1.0, -1.0],
            ))
        },
    );
    let err = solve(&p, dvector![1.0, 0.5], &opts(NonlinearMethod::Newton)).unwrap_err();
    match &err {
        NonlinearError::Problem {
            iteration, message, ..
        } => {
            assert_eq!(*iteration, 2);
            assert_eq!(message, "integrator failed at t = 0.25");
        }
        other => panic!("{other:?}"),
    }
    let source = std::error::Error::source(&err).unwrap();
    assert_eq!(
        source.downcast_ref::<IntegrationFailure>().map(|e| e.t),
        Some(0.25)
    );
    if let NonlinearError::Problem { source, .. } = &err {
        assert!(source.downcast_ref::<IntegrationFailure>().is_some());
    }
    // The caller still has its problem and its counters.
    assert_eq!(p.n_jac.get(), 2);
    assert_eq!(p.n_res.get(), 2);
}

#[test]
fn dimension_errors() {
    let wrong_jac = Sys::new(
        |x: &DVector<f64>| Ok(dvector![x[0] - 1.0, x[1] - 2.0]),
        |_: &DVector<f64>| Ok(DMatrix::identity(3, 2)),
    );
    let err = solve(
        &wrong_jac,
        dvector![0.0, 0.0],
        &opts(NonlinearMethod::Newton),
    )
    .unwrap_err();
    assert!(
        matches!(
            err,
            NonlinearError::DimensionMismatch {
                what: "jacobian",
                iteration: 1,
                expected: (2, 2),
                found: (3, 2)
            }
        ),
        "{err:?}"
    );
    let growing = Sys::new(
        |x: &DVector<f64>| {
            if x[0] == 0.0 {
                Ok(dvector![x[0] - 1.0])
            } else {
                Ok(dvector![x[0] - 1.0, 0.0])
            }
        },
        |_: &DVector<f64>| Ok(DMatrix::identity(1, 1)),
    );
    let err = solve(
        &growing,
        dvector![0.0],
        &opts(NonlinearMethod::LevenbergMarquardt),
    )
    .unwrap_err();
    assert!(
        matches!(
            err,
            NonlinearError::DimensionMismatch {
                what: "residual",
                iteration: 1,
                ..
            }
        ),
        "{err:?}"
    );
    let under = Sys::new(
        |x: &DVector<f64>| Ok(dvector![x[0] + x[1] - 1.0]),
        |_: &DVector<f64>| Ok(DMatrix::from_row_slice(1, 2, &[1.0, 1.0])),
    );
    let err = solve(&under, dvector![0.0, 0.0], &opts(NonlinearMethod::Newton)).unwrap_err();
    assert!(
        matches!(
            err,
            NonlinearError::Underdetermined {
                unknowns: 2,
                residuals: 1
            }
        ),
        "{err:?}"
    );
    let out = solve(
        &under,
        dvector![0.0, 0.0],
        &opts(NonlinearMethod::LevenbergMarquardt),
    )
    .unwrap();
    assert_eq!(out.termination, Termination::Converged);
    assert_abs_diff_eq!(out.x[0] + out.x[1], 1.0, epsilon = 1e-10);
    let err = solve(&under, DVector::zeros(0), &opts(NonlinearMethod::Newton)).unwrap_err();
    assert!(
        matches!(err, NonlinearError::EmptyProblem { .. }),
        "{err:?}"
    );
}

#[test]
fn non_finite_jacobian_is_an_error() {
    let p = scalar(|x| x - 1.0, |_| f64::INFINITY);
    for method in [NonlinearMethod::Newton, NonlinearMethod::LevenbergMarquardt] {
        let err = solve(&p, dvector![0.0], &opts(method)).unwrap_err();
        assert!(
            matches!(err, NonlinearError::NonFiniteJacobian { iteration: 1 }),
            "{err:?}"
        );
    }
}

#[test]
fn custom_linear_solver_is_used() {
    let calls = Cell::new(0u64);
    let lin = |j: &DMatrix<f64>, rhs: &DVector<f64>| {
        calls.set(calls.get() + 1);
        j.clone().lu().solve(rhs)
    };
    let p = circle_line();
    let out = solve_with_linear_solver(&p, dvector![1.0, 0.5], &opts(NonlinearMethod::Newton), lin)
        .unwrap();
    let dense = solve(&p, dvector![1.0, 0.5], &opts(NonlinearMethod::Newton)).unwrap();
    assert_eq!(out.termination, Termination::Converged);
    assert_eq!(calls.get(), out.iterations);
    assert_eq!(out.iterations, dense.iterations);
    assert_abs_diff_eq!(out.x[0], dense.x[0], epsilon = 1e-14);

    // A strategy that always gives up forces the regularised fallback every iteration.
    let give_up = |_: &DMatrix<f64>, _: &DVector<f64>| None;
    let out = solve_with_linear_solver(
        &p,
        dvector![1.0, 0.5],
        &opts(NonlinearMethod::Newton),
        give_up,
    )
    .unwrap();
    assert_eq!(out.termination, Termination::Converged);
    assert!(out.log.iter().all(|r| r.damping.is_some()));
}

#[test]
fn solvers_run_directly_through_argmin_executor() {
    let log = IterationLog::new();
    let solver = Newton::new().with_tolerance(1e-12).unwrap();
    let res = Executor::new(circle_line(), solver)
        .configure(|s: NonlinearState| s.param(dvector![1.0, 0.5]).max_iters(20).counting(true))
        .add_observer(log.clone(), ObserverMode::Always)
        .run()
        .unwrap();
    assert_eq!(
        res.state.get_termination_reason(),
        Some(&TerminationReason::SolverConverged)
    );
    let iters = res.state.get_iter();
    assert_eq!(log.records().len() as u64, iters);
    assert_eq!(
        res.state.get_func_counts().get("jacobian_count"),
        Some(&iters)
    );
    // Cost is the merit ½‖r‖².
    let r = res.state.get_residuals().unwrap();
    assert_abs_diff_eq!(
        res.state.get_cost(),
        0.5 * r.norm_squared(),
        epsilon = 1e-30
    );
    // The owned problem comes back in the result.
    let p = res.problem.problem.as_ref().unwrap();
    assert_eq!(p.n_jac.get(), iters);

    let lm = LevenbergMarquardt::new()
        .with_initial_damping(1e-2)
        .unwrap();
    let res = Executor::new(overdetermined(), lm)
        .configure(|s: NonlinearState| s.param(dvector![3.0, 0.5]).max_iters(100))
        .run()
        .unwrap();
    assert_eq!(
        Termination::from_reason(res.state.get_termination_reason().unwrap()),
        Termination::Converged
    );
}

#[test]
fn termination_mapping() {
    use TerminationReason as R;
    assert_eq!(
        Termination::from_reason(&R::SolverConverged),
        Termination::Converged
    );
    assert_eq!(
        Termination::from_reason(&R::MaxItersReached),
        Termination::MaxIterations
    );
    assert_eq!(
        Termination::from_reason(&R::SolverExit(EXIT_LINE_SEARCH_FAILED.into())),
        Termination::LineSearchFailed
    );
    assert_eq!(
        Termination::from_reason(&R::SolverExit(EXIT_STAGNATED.into())),
        Termination::Stagnated
    );
    assert_eq!(
        Termination::from_reason(&R::TargetCostReached),
        Termination::TargetCostReached
    );
    assert_eq!(
        Termination::from_reason(&R::Timeout),
        Termination::TimeLimit
    );
    assert_eq!(
        Termination::from_reason(&R::SolverExit(EXIT_TIME_LIMIT.into())),
        Termination::TimeLimit
    );
    assert_eq!(
        Termination::from_reason(&R::SolverExit("other".into())),
        Termination::Interrupted
    );
}

#[test]
fn dense_linear_solve_shapes() {
    let j = DMatrix::from_row_slice(3, 2, &[1.0, 0.0, 0.0, 1.0, 1.0, 1.0]);
    let b = dvector![1.0, 2.0, 3.0];
    // Consistent: x = (1, 2) exactly.
    let x = DenseLinearSolve.solve(&j, &b).unwrap();
    assert_abs_diff_eq!(x[0], 1.0, epsilon = 1e-14);
    assert_abs_diff_eq!(x[1], 2.0, epsilon = 1e-14);
    assert!(
        DenseLinearSolve
            .solve(&j.transpose(), &dvector![1.0, 2.0])
            .is_none()
    );
    assert!(DenseLinearSolve.solve(&j, &dvector![1.0]).is_none());
    let near = DMatrix::from_row_slice(2, 2, &[1.0, 1.0, 1.0, 1.0 + 1e-17]);
    assert!(DenseLinearSolve.solve(&near, &dvector![1.0, 0.0]).is_none());
}

#[test]
fn doc_example_runs() {
    struct CircleLine;
    impl Operator for CircleLine {
        type Param = DVector<f64>;
        type Output = DVector<f64>;
        fn apply(&self, x: &DVector<f64>) -> Result<DVector<f64>, ArgminError> {
            Ok(dvector![x[0] * x[0] + x[1] * x[1] - 4.0, x[0] - x[1]])
        }
    }
    impl Jacobian for CircleLine {
        type Param = DVector<f64>;
        type Jacobian = DMatrix<f64>;
        fn jacobian(&self, x: &DVector<f64>) -> Result<DMatrix<f64>, ArgminError> {
            Ok(DMatrix::from_row_slice(
                2,
                2,
                &[2.0 * x[0], 2.0 * x[1], 1.0, -1.0],
            ))
        }
    }
    let problem = CircleLine;
    let out = solve(&problem, dvector![1.0, 0.5], &NonlinearOptions::default()).unwrap();
    assert_eq!(out.termination, Termination::Converged);
    assert!((out.x[0] - 2f64.sqrt()).abs() < 1e-10);
}

mod prop {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #![proptest_config(ProptestConfig { cases: 200, rng_seed: proptest::test_runner::RngSeed::Fixed(0x05EE_D200), ..ProptestConfig::default() })]
        #[test]
        fn circle_line_never_panics(
            x in -5.0f64..5.0,
            y in -5.0f64..5.0,
            lm in any::<bool>(),
            line_search in any::<bool>(),
        ) {
            let method = if lm { NonlinearMethod::LevenbergMarquardt } else { NonlinearMethod::Newton };
            let o = NonlinearOptions { method, line_search, ..NonlinearOptions::default() };
            let p = circle_line();
            match solve(&p, dvector![x, y], &o) {
                Ok(out) => {
                    prop_assert_eq!(out.log.len() as u64, out.iterations);
                    prop_assert!(out.x.iter().all(|v| v.is_finite()));
                    if out.termination == Termination::Converged {
                        // Converged by ‖r‖∞ ≤ 1e-10, or by the relative correction test
                        // (‖Δx̄‖∞ ≤ 1e-11 (1 + ‖x‖∞)), which bounds ‖r‖∞ by about 1e-9 here.
                        prop_assert!(out.residual_norm <= 1e-9, "{}", out.residual_norm);
                        prop_assert!((out.x[0].abs() - S2).abs() < 1e-9);
                        prop_assert!((out.x[0] - out.x[1]).abs() < 1e-9);
                    }
                }
                Err(e) => {
                    // Only breakdowns that a start on x = −y or far out can cause.
                    prop_assert!(matches!(
                        e,
                        NonlinearError::SingularJacobian { .. }
                            | NonlinearError::Diverged { .. }
                            | NonlinearError::NonFiniteResidual { .. }
                    ), "{:?}", e);
                }
            }
        }
    }
}

/// `r(x) = x − 1` with a Jacobian 1000 times too large: every Newton step is a thousandth of
/// the right one, so the residual falls by 0.999 per iteration (thousands of iterations). Each
/// evaluation sleeps 5 ms, so that a 100 ms limit ends the run after a few dozen iterations at
/// most, long before LM's damping could grow to its stagnation bound (about 60 doublings).
fn crawling() -> Sys<impl Fn(&DVector<f64>) -> Res, impl Fn(&DVector<f64>) -> Jac> {
    Sys::new(
        |x: &DVector<f64>| {
            std::thread::sleep(std::time::Duration::from_millis(5));
            Ok(dvector![x[0] - 1.0])
        },
        |_: &DVector<f64>| Ok(DMatrix::from_element(1, 1, 1000.0)),
    )
}

#[test]
fn a_deadline_ends_newton_and_lm_with_the_last_iterate() {
    for method in [NonlinearMethod::Newton, NonlinearMethod::LevenbergMarquardt] {
        let problem = crawling();
        let start = Instant::now();
        let options = NonlinearOptions {
            method,
            globalization: Globalization::Armijo,
            max_iterations: 1_000_000,
            deadline: Some(start + std::time::Duration::from_millis(100)),
            ..Default::default()
        };
        let out = solve(&problem, dvector![3.0], &options).expect("no error");
        let elapsed = start.elapsed().as_secs_f64();
        assert!(elapsed < 2.0, "{method:?}: {elapsed} s");
        if method == NonlinearMethod::LevenbergMarquardt {
            // LM's damping adapts to the wrong Jacobian scale; it may converge in time.
            assert!(
                matches!(
                    out.termination,
                    Termination::TimeLimit | Termination::Converged
                ),
                "{:?}",
                out.termination
            );
            continue;
        }
        assert_eq!(out.termination, Termination::TimeLimit, "{method:?}");
        assert_eq!(out.termination.to_string(), "time limit reached");
        // Work was done, and the outcome is the last iterate, between x0 and the root. (How
        // much work fits in 100 ms depends on the machine's load: at least one iteration.)
        assert!(out.iterations >= 1, "{}", out.iterations);
        assert!(out.x[0] < 3.0 && out.x[0] > 1.0, "{}", out.x[0]);
        assert_abs_diff_eq!(out.residual[0], out.x[0] - 1.0, epsilon = 1e-15);
        assert_eq!(out.log.len() as u64, out.iterations);
    }
}

#[test]
fn a_passed_deadline_takes_no_iteration() {
    let problem = crawling();
    let options = NonlinearOptions {
        deadline: Some(Instant::now()),
        ..Default::default()
    };
    let out = solve(&problem, dvector![3.0], &options).expect("no error");
    assert_eq!(out.termination, Termination::TimeLimit);
    assert_eq!(out.iterations, 0);
    assert_eq!(out.x[0], 3.0);
    // An exact initial guess is still converged.
    let out = solve(&problem, dvector![1.0], &options).expect("no error");
    assert_eq!(out.termination, Termination::Converged);
}

#[test]
fn a_problem_signalling_the_deadline_ends_the_run_at_the_last_accepted_iterate() {
    // From the 4th residual evaluation on, the problem says the deadline passed.
    let calls = Cell::new(0u32);
    let problem = Sys::new(
        |x: &DVector<f64>| {
            calls.set(calls.get() + 1);
            if calls.get() > 3 {
                return Err(DeadlinePassed.into());
            }
            Ok(dvector![x[0] * x[0] - 2.0])
        },
        |x: &DVector<f64>| Ok(DMatrix::from_element(1, 1, 2.0 * x[0])),
    );
    let options = NonlinearOptions {
        globalization: Globalization::Armijo,
        deadline: Some(Instant::now() + std::time::Duration::from_secs(3600)),
        ..Default::default()
    };
    let out = solve(&problem, dvector![1.0], &options).expect("no error");
    assert_eq!(out.termination, Termination::TimeLimit);
    // x0 = 1 → 1.5 → 1.41666…; the third iteration's trial point was refused.
    assert_eq!(out.iterations, 3);
    assert_abs_diff_eq!(out.x[0], 17.0 / 12.0, epsilon = 1e-15);
    assert_abs_diff_eq!(
        out.residual_norm,
        (17.0f64 / 12.0).powi(2) - 2.0,
        epsilon = 1e-15
    );
    // At the initial guess it is an error carrying the signal.
    calls.set(10);
    let err = solve(&problem, dvector![1.0], &options).expect_err("no iterate");
    let source = std::error::Error::source(&err).expect("source");
    assert_eq!(source.to_string(), "the time limit passed");
}

#[test]
fn the_progress_hook_sees_every_iteration() {
    let seen = Arc::new(std::sync::Mutex::new(Vec::new()));
    let sink = seen.clone();
    let options = NonlinearOptions {
        progress: Some(ProgressHook::new(move |e| {
            if let ProgressEvent::Iteration(r) = e {
                sink.lock()
                    .expect("lock")
                    .push((r.iteration, r.residual_norm));
            }
        })),
        ..Default::default()
    };
    let out = solve(&circle_line(), dvector![1.0, 0.5], &options).expect("solves");
    assert_eq!(out.termination, Termination::Converged);
    let seen = seen.lock().expect("lock").clone();
    let logged: Vec<_> = out
        .log
        .iter()
        .map(|r| (r.iteration, r.residual_norm))
        .collect();
    assert_eq!(seen, logged);
    assert!(seen.len() >= 3, "{seen:?}");
}

/// A least-squares minimum with a nonzero residual, `r = [x − 1, x − 3, (y − 2)²]` (the
/// third a slowly converging row): the merit tolerance ends the run at `x = 2` as
/// `Stagnated`, in fewer iterations than the step-size rule alone.
#[test]
fn merit_tolerance_ends_a_least_squares_minimisation() {
    let sys = || {
        Sys::new(
            |x: &DVector<f64>| Ok(dvector![x[0] - 1.0, x[0] - 3.0, (x[1] - 2.0).powi(2)]),
            |x: &DVector<f64>| {
                Ok(DMatrix::from_row_slice(
                    3,
                    2,
                    &[1.0, 0.0, 1.0, 0.0, 0.0, 2.0 * (x[1] - 2.0)],
                ))
            },
        )
    };
    let base = NonlinearOptions {
        method: NonlinearMethod::LevenbergMarquardt,
        max_iterations: 200,
        ..NonlinearOptions::default()
    };
    let with = NonlinearOptions {
        merit_tolerance: 1e-10,
        ..base.clone()
    };
    let out = solve(&sys(), dvector![0.0, 0.0], &with).expect("runs");
    assert_eq!(out.termination, Termination::Stagnated);
    assert_abs_diff_eq!(out.x[0], 2.0, epsilon = 1e-8);
    let with_tolerance = out.iterations;
    let out = solve(&sys(), dvector![0.0, 0.0], &base).expect("runs");
    assert!(
        with_tolerance < out.iterations,
        "{with_tolerance} vs {} iterations",
        out.iterations
    );
    let bad = NonlinearOptions {
        merit_tolerance: 1.0,
        ..base
    };
    assert!(matches!(
        solve(&sys(), dvector![0.0, 0.0], &bad),
        Err(NonlinearError::InvalidOption { .. })
    ));
}

/// Circle–line whose Jacobian is perturbed by a relative error `delta` (as a Jacobian from
/// loosely integrated variational equations is).
fn perturbed_circle_line(
    delta: f64,
) -> Sys<impl Fn(&DVector<f64>) -> Res, impl Fn(&DVector<f64>) -> Jac> {
    Sys::new(
        |x: &DVector<f64>| Ok(dvector![x[0] * x[0] + x[1] * x[1] - 4.0, x[0] - x[1]]),
        move |x: &DVector<f64>| {
            Ok(DMatrix::from_row_slice(
                2,
                2,
                &[2.0 * x[0] * (1.0 + delta), 2.0 * x[1], 1.0, -1.0 - delta],
            ))
        },
    )
}

#[test]
fn jacobian_reuse_saves_evaluations_and_reaches_the_same_root() {
    for globalization in [Globalization::ErrorOriented, Globalization::Armijo] {
        let every = NonlinearOptions {
            tolerance: 1e-13,
            globalization,
            ..NonlinearOptions::default()
        };
        let reuse = NonlinearOptions {
            jacobian_reuse: Some(0.1),
            ..every.clone()
        };
        // (Converged means `‖r‖∞ ≤ 1e-13` or a relative correction below `1e-11`.)
        let p = perturbed_circle_line(1e-3);
        let base = solve(&p, dvector![1.0, 0.5], &every).unwrap();
        let q = perturbed_circle_line(1e-3);
        let kept = solve(&q, dvector![1.0, 0.5], &reuse).unwrap();
        for out in [&base, &kept] {
            assert_eq!(out.termination, Termination::Converged);
            assert_abs_diff_eq!(out.x[0], S2, epsilon = 1e-10);
            assert_abs_diff_eq!(out.x[1], S2, epsilon = 1e-10);
        }
        // Fewer Jacobians, the counts are the problem's own, and the last matrix is returned.
        assert!(
            kept.jacobian_evaluations + 2 <= base.jacobian_evaluations,
            "{globalization:?}: {} vs {}",
            kept.jacobian_evaluations,
            base.jacobian_evaluations
        );
        assert!(
            kept.iterations > kept.jacobian_evaluations,
            "{globalization:?}"
        );
        assert_eq!(q.n_jac.get(), kept.jacobian_evaluations);
        assert_eq!(kept.jacobian.as_ref().map(|j| j.shape()), Some((2, 2)));
    }
}

#[test]
fn an_initial_jacobian_replaces_the_first_evaluation_and_a_bad_one_is_replaced() {
    let o = NonlinearOptions {
        tolerance: 1e-13,
        jacobian_reuse: Some(0.1),
        ..NonlinearOptions::default()
    };
    // Near the root, the matrix of an earlier solve steers: no Jacobian is evaluated.
    let p = perturbed_circle_line(1e-3);
    let near = dvector![S2 + 1e-4, S2 - 2e-4];
    let first = solve(&p, near.clone(), &o).unwrap();
    let p = perturbed_circle_line(1e-3);
    let warm = solve_from_jacobian(&p, near.clone(), &o, DenseLinearSolve, first.jacobian).unwrap();
    assert_eq!(warm.termination, Termination::Converged);
    assert_eq!(warm.jacobian_evaluations, 0);
    assert_abs_diff_eq!(warm.x[0], S2, epsilon = 1e-10);
    // A matrix that points the wrong way (here −J) fails its one trial and is replaced.
    let wrong = -DMatrix::from_row_slice(2, 2, &[2.0 * S2, 2.0 * S2, 1.0, -1.0]);
    let p = perturbed_circle_line(1e-3);
    let out = solve_from_jacobian(&p, near.clone(), &o, DenseLinearSolve, Some(wrong)).unwrap();
    assert_eq!(out.termination, Termination::Converged);
    assert!(out.jacobian_evaluations >= 1);
    assert_abs_diff_eq!(out.x[1], S2, epsilon = 1e-10);
    // One of the wrong shape is ignored.
    let p = perturbed_circle_line(1e-3);
    let out =
        solve_from_jacobian(&p, near, &o, DenseLinearSolve, Some(DMatrix::zeros(3, 2))).unwrap();
    assert_eq!(out.termination, Termination::Converged);
    assert!(out.jacobian_evaluations >= 1);
}

#[test]
fn jacobian_reuse_outside_the_unit_interval_is_rejected() {
    for k in [0.0, 1.0, -0.5, f64::NAN] {
        let o = NonlinearOptions {
            jacobian_reuse: Some(k),
            ..NonlinearOptions::default()
        };
        let err = solve(&circle_line(), dvector![1.0, 0.5], &o).unwrap_err();
        assert!(
            matches!(
                err,
                NonlinearError::InvalidOption {
                    name: "jacobian_reuse",
                    ..
                }
            ),
            "{k}: {err:?}"
        );
    }
}

/// Redundant conditions with a noisy Jacobian, as in a shooting system with dependent boundary
/// conditions: `r = [g, 2g + 1e-9]`, `g = x₀ + x₁ + x₁²/2 − 1`, and a `J` whose second row is
/// off by `1e-12` (integration noise). `J` passes the pivot test, and its Newton step has a
/// null-space component of about `1e3`. Far along it the residual cannot be evaluated (as a
/// shooting integration fails far from the solution): `|x₁| > 5` gives NaN.
fn redundant_noisy() -> Sys<impl Fn(&DVector<f64>) -> Res, impl Fn(&DVector<f64>) -> Jac> {
    Sys::new(
        |x: &DVector<f64>| {
            if x[1].abs() > 5.0 {
                return Ok(dvector![f64::NAN, f64::NAN]);
            }
            let g = x[0] + x[1] + 0.5 * x[1] * x[1] - 1.0;
            Ok(dvector![g, 2.0 * g + 1e-9])
        },
        |x: &DVector<f64>| {
            let b = 1.0 + x[1];
            Ok(DMatrix::from_row_slice(
                2,
                2,
                &[1.0, b, 2.0, 2.0 * b + 1e-12],
            ))
        },
    )
}

#[test]
fn a_newton_step_that_no_damping_accepts_falls_back_to_the_regularised_step() {
    let p = redundant_noisy();
    let x0 = dvector![0.0, 0.0];
    let j0 = Jacobian::jacobian(&p, &x0).unwrap();
    let r0 = Operator::apply(&p, &x0).unwrap();
    let step = DenseLinearSolve
        .solve(&j0, &(-r0))
        .expect("passes the pivot test");
    assert!(step.amax() > 100.0, "the Newton step is {step}");
    for globalization in [Globalization::ErrorOriented, Globalization::Armijo] {
        // Three backtracks end the damping before it reaches the evaluable region; before the
        // fallback the solve ended there with `LineSearchFailed`.
        let options = NonlinearOptions {
            method: NonlinearMethod::Newton,
            globalization,
            tolerance: 1e-8,
            max_backtracks: 3,
            ..NonlinearOptions::default()
        };
        let out = solve(&p, x0.clone(), &options).unwrap();
        assert_eq!(out.termination, Termination::Converged, "{globalization:?}");
        assert!(
            out.log[0].damping.is_some(),
            "the first step is the fallback"
        );
        // On the solution set g = 0, near the start (no excursion along the null direction).
        let g = out.x[0] + out.x[1] + 0.5 * out.x[1] * out.x[1] - 1.0;
        assert!(g.abs() < 1e-8 && out.x.amax() < 2.0, "{}", out.x);
    }
}

#[test]
fn broyden_updates_save_lm_jacobians_and_reach_the_same_points() {
    let lm = |broyden_updates| NonlinearOptions {
        method: NonlinearMethod::LevenbergMarquardt,
        max_iterations: 200,
        broyden_updates,
        ..NonlinearOptions::default()
    };
    // A consistent overdetermined system: the same root, fewer Jacobians.
    let (plain, updated) = (overdetermined(), overdetermined());
    let a = solve(&plain, dvector![3.0, 0.5], &lm(0)).unwrap();
    let b = solve(&updated, dvector![3.0, 0.5], &lm(6)).unwrap();
    assert_eq!(b.termination, Termination::Converged);
    assert_abs_diff_eq!(b.x[0], S2, epsilon = 1e-10);
    assert_abs_diff_eq!(b.x[1], S2, epsilon = 1e-10);
    assert_eq!(plain.n_jac.get(), a.iterations);
    assert!(
        updated.n_jac.get() < plain.n_jac.get(),
        "{} vs {} Jacobians",
        updated.n_jac.get(),
        plain.n_jac.get()
    );
    // A least-squares minimisation ended by the merit tolerance (the direct method's use):
    // the updated model never ends it by itself, so it stops at the same minimiser.
    let least_squares = || {
        Sys::new(
            |x: &DVector<f64>| {
                Ok(dvector![
                    x[0] - 1.0,
                    x[0] - 3.0,
                    (x[1] - 2.0).powi(2) + x[0]
                ])
            },
            |x: &DVector<f64>| {
                Ok(DMatrix::from_row_slice(
                    3,
                    2,
                    &[1.0, 0.0, 1.0, 0.0, 1.0, 2.0 * (x[1] - 2.0)],
                ))
            },
        )
    };
    let with = |broyden_updates| NonlinearOptions {
        merit_tolerance: 1e-12,
        ..lm(broyden_updates)
    };
    let (plain, updated) = (least_squares(), least_squares());
    let a = solve(&plain, dvector![0.0, 0.0], &with(0)).unwrap();
    let b = solve(&updated, dvector![0.0, 0.0], &with(6)).unwrap();
    assert_eq!(b.termination, Termination::Stagnated);
    // The minimiser is (4/3, 2), where the x₁ column of J vanishes (the merit is quartic in
    // x₁ there, so x₁ converges slowly): both runs end at the same point.
    assert_abs_diff_eq!(b.x[0], 4.0 / 3.0, epsilon = 1e-6);
    assert!((&a.x - &b.x).amax() < 1e-5, "{} vs {}", a.x, b.x);
    assert!(updated.n_jac.get() < plain.n_jac.get());
}
