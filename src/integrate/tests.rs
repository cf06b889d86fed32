//! Tests of [`super::integrate`].

use super::*;
use std::time::{Duration, Instant};

/// y = (x, v), x'' = -x.
struct Oscillator;
impl VectorField for Oscillator {
    fn dimension(&self) -> usize {
        2
    }
    fn rhs(&self, _t: f64, y: &[f64], dy: &mut [f64]) {
        dy[0] = y[1];
        dy[1] = -y[0];
    }
    fn jacobian_vector(&self, _t: f64, _y: &[f64], v: &[f64], jv: &mut [f64]) {
        jv[0] = v[1];
        jv[1] = -v[0];
    }
}

/// Forced, damped Duffing oscillator: x'' = -x - x³ - 0.1 x' + 0.3 cos t.
struct Duffing;
impl VectorField for Duffing {
    fn dimension(&self) -> usize {
        2
    }
    fn rhs(&self, t: f64, y: &[f64], dy: &mut [f64]) {
        dy[0] = y[1];
        dy[1] = -y[0] - y[0].powi(3) - 0.1 * y[1] + 0.3 * t.cos();
    }
    fn jacobian_vector(&self, _t: f64, y: &[f64], v: &[f64], jv: &mut [f64]) {
        jv[0] = v[1];
        jv[1] = -(1.0 + 3.0 * y[0] * y[0]) * v[0] - 0.1 * v[1];
    }
}

/// y' = y², blows up at t = 1 from y(0) = 1.
struct BlowUp;
impl VectorField for BlowUp {
    fn dimension(&self) -> usize {
        1
    }
    fn rhs(&self, _t: f64, y: &[f64], dy: &mut [f64]) {
        dy[0] = y[0] * y[0];
    }
    fn jacobian_vector(&self, _t: f64, y: &[f64], v: &[f64], jv: &mut [f64]) {
        jv[0] = 2.0 * y[0] * v[0];
    }
}

/// y' = -y, but NaN for t > t_nan.
struct NanAfter {
    t_nan: f64,
}
impl VectorField for NanAfter {
    fn dimension(&self) -> usize {
        1
    }
    fn rhs(&self, t: f64, y: &[f64], dy: &mut [f64]) {
        dy[0] = if t > self.t_nan { f64::NAN } else { -y[0] };
    }
    fn jacobian_vector(&self, t: f64, _y: &[f64], v: &[f64], jv: &mut [f64]) {
        jv[0] = if t > self.t_nan { f64::NAN } else { -v[0] };
    }
}

/// y' = -y with a NaN Jacobian.
struct NanJacobian;
impl VectorField for NanJacobian {
    fn dimension(&self) -> usize {
        1
    }
    fn rhs(&self, _t: f64, y: &[f64], dy: &mut [f64]) {
        dy[0] = -y[0];
    }
    fn jacobian_vector(&self, _t: f64, _y: &[f64], _v: &[f64], jv: &mut [f64]) {
        jv[0] = f64::NAN;
    }
}

/// A chain of `n/2` unit masses between fixed walls, linked by unit springs:
/// x_i'' = x_{i-1} - 2 x_i + x_{i+1}. State (x_0.., v_0..).
struct Chain {
    masses: usize,
}
impl Chain {
    fn accel(&self, x: &[f64], a: &mut [f64]) {
        let m = self.masses;
        for i in 0..m {
            let left = if i > 0 { x[i - 1] } else { 0.0 };
            let right = if i + 1 < m { x[i + 1] } else { 0.0 };
            a[i] = left - 2.0 * x[i] + right;
        }
    }
}
impl VectorField for Chain {
    fn dimension(&self) -> usize {
        2 * self.masses
    }
    fn rhs(&self, _t: f64, y: &[f64], dy: &mut [f64]) {
        let m = self.masses;
        let (x, v) = y.split_at(m);
        let (dx, dv) = dy.split_at_mut(m);
        dx.copy_from_slice(v);
        self.accel(x, dv);
    }
    fn jacobian_vector(&self, t: f64, _y: &[f64], v: &[f64], jv: &mut [f64]) {
        // linear field: J v = g(v)
        self.rhs(t, v, jv);
    }
}

fn opts(method: Method) -> IntegratorOptions {
    IntegratorOptions {
        method,
        ..IntegratorOptions::default()
    }
}

/// Tolerances that give ~1e-9 global accuracy on the test problems: the low-order
/// implicit Runge–Kutta methods accumulate far more global error per unit of rtol.
fn accurate(method: Method) -> IntegratorOptions {
    let tol = match method {
        Method::Tsit45 | Method::Bdf => 1e-10,
        Method::Esdirk34 | Method::TrBdf2 => 1e-12,
    };
    IntegratorOptions {
        method,
        rtol: tol,
        atol: tol,
        ..IntegratorOptions::default()
    }
}

#[test]
fn defaults_and_validation() {
    let o = IntegratorOptions::default();
    assert_eq!(o.method, Method::Tsit45);
    assert_eq!(o.rtol, 1e-10);
    assert_eq!(o.atol, 1e-10);
    assert_eq!(o.max_steps, 100_000);
    assert!(o.sensitivity_error_control);
    assert_eq!(o.initial_step, None);
    assert!(o.validate().is_ok());
    let bad = [
        (
            "rtol",
            IntegratorOptions {
                rtol: 0.0,
                ..o.clone()
            },
        ),
        (
            "rtol",
            IntegratorOptions {
                rtol: f64::NAN,
                ..o.clone()
            },
        ),
        (
            "atol",
            IntegratorOptions {
                atol: -1e-3,
                ..o.clone()
            },
        ),
        (
            "atol",
            IntegratorOptions {
                atol: f64::INFINITY,
                ..o.clone()
            },
        ),
        (
            "max_steps",
            IntegratorOptions {
                max_steps: 0,
                ..o.clone()
            },
        ),
        (
            "initial_step",
            IntegratorOptions {
                initial_step: Some(0.0),
                ..o.clone()
            },
        ),
    ];
    for (name, b) in bad {
        match b.validate() {
            Err(IntegrationError::InvalidOption { name: got, .. }) => assert_eq!(got, name),
            other => panic!("{name}: expected InvalidOption, got {other:?}"),
        }
        // integrate validates too
        assert!(matches!(
            integrate(&Oscillator, 0.0, 1.0, &[1.0, 0.0], None, false, &b),
            Err(IntegrationError::InvalidOption { .. })
        ));
    }
}

#[test]
fn method_names() {
    let names: Vec<String> = Method::ALL.iter().map(|m| m.to_string()).collect();
    assert_eq!(names, ["tsit45", "bdf", "esdirk34", "tr_bdf2"]);
    assert_eq!(method_name(Method::TrBdf2), "tr_bdf2");
    assert_eq!(Method::default(), Method::Tsit45);
    assert!(!Method::Tsit45.is_implicit() && Method::Bdf.is_implicit());
}

#[test]
fn oscillator_state_each_method() {
    let (t0, t1): (f64, f64) = (0.5, 3.0);
    let (a, b) = (0.7, -0.4);
    let tau = t1 - t0;
    let exact = [
        a * tau.cos() + b * tau.sin(),
        -a * tau.sin() + b * tau.cos(),
    ];
    for m in Method::ALL {
        let f = integrate(&Oscillator, t0, t1, &[a, b], None, false, &accurate(m))
            .unwrap_or_else(|e| panic!("{m}: {e}"));
        assert_eq!(f.t_end, t1);
        assert!(f.sensitivity.is_none());
        assert!(f.steps.is_empty());
        assert!(f.counters.steps > 0 && f.counters.rhs_evaluations > f.counters.steps);
        for (i, (&got, &want)) in f.y_end.iter().zip(&exact).enumerate() {
            assert!(
                approx::abs_diff_eq!(got, want, epsilon = 1e-8),
                "{m}: y[{i}] = {got} vs {want} (err {:e})",
                (got - want).abs()
            );
        }
    }
}

#[test]
fn oscillator_sensitivity_is_rotation_each_method() {
    let (t0, t1): (f64, f64) = (0.0, 2.5);
    let (c, s) = (t1.cos(), t1.sin());
    let phi = DMatrix::from_row_slice(2, 2, &[c, s, -s, c]);
    let id = DMatrix::<f64>::identity(2, 2);
    for m in Method::ALL {
        let f = integrate(
            &Oscillator,
            t0,
            t1,
            &[1.0, 0.0],
            Some(&id),
            false,
            &accurate(m),
        )
        .unwrap_or_else(|e| panic!("{m}: {e}"));
        let sens = f.sensitivity.expect("sensitivity asked");
        assert_eq!(sens.shape(), (2, 2));
        let err = (&sens - &phi).abs().max();
        assert!(err < 1e-7, "{m}: |Φ - R| = {err:e}\n{sens}");
        assert!(f.counters.jacobian_evaluations > 0);
        // the state is unaffected by asking for sensitivities
        assert!(
            (f.y_end[0] - c).abs() < 1e-8 && (f.y_end[1] + s).abs() < 1e-8,
            "{m}"
        );
    }
}

#[test]
fn sensitivity_of_non_square_directions() {
    let t1: f64 = 1.7;
    let (c, s) = (t1.cos(), t1.sin());
    let phi = DMatrix::from_row_slice(2, 2, &[c, s, -s, c]);
    let d = DMatrix::from_row_slice(2, 3, &[1.0, -2.0, 0.5, 3.0, 0.25, 0.0]);
    for m in Method::ALL {
        let f = integrate(
            &Oscillator,
            0.0,
            t1,
            &[1.0, 1.0],
            Some(&d),
            false,
            &accurate(m),
        )
        .unwrap_or_else(|e| panic!("{m}: {e}"));
        let sens = f.sensitivity.expect("sensitivity");
        let err = (&sens - &phi * &d).abs().max();
        assert!(err < 1e-7, "{m}: err {err:e}");
    }
    // q = 0: an empty n × 0 matrix
    let empty = DMatrix::<f64>::zeros(2, 0);
    let f = integrate(
        &Oscillator,
        0.0,
        1.0,
        &[1.0, 0.0],
        Some(&empty),
        false,
        &opts(Method::Tsit45),
    )
    .expect("q = 0");
    assert_eq!(f.sensitivity.map(|s| s.shape()), Some((2, 0)));
    assert_eq!(f.counters.jacobian_evaluations, 0);
}

#[test]
fn nonlinear_sensitivity_matches_finite_differences() {
    let (t0, t1) = (0.2, 4.0);
    let y0 = [0.8, -0.3];
    let d = DMatrix::from_row_slice(2, 2, &[1.0, 0.3, -0.5, 2.0]);
    for m in Method::ALL {
        let o = IntegratorOptions {
            method: m,
            rtol: 1e-12,
            atol: 1e-12,
            ..IntegratorOptions::default()
        };
        let f = integrate(&Duffing, t0, t1, &y0, Some(&d), false, &o)
            .unwrap_or_else(|e| panic!("{m}: {e}"));
        let sens = f.sensitivity.expect("sensitivity");
        let h = 1e-5;
        for j in 0..2 {
            let plus: Vec<f64> = (0..2).map(|i| y0[i] + h * d[(i, j)]).collect();
            let minus: Vec<f64> = (0..2).map(|i| y0[i] - h * d[(i, j)]).collect();
            let fp = integrate(&Duffing, t0, t1, &plus, None, false, &o).expect("plus");
            let fm = integrate(&Duffing, t0, t1, &minus, None, false, &o).expect("minus");
            let fd = (fp.y_end - fm.y_end) / (2.0 * h);
            for i in 0..2 {
                let err = (sens[(i, j)] - fd[i]).abs();
                assert!(
                    err < 1e-6 * (1.0 + fd[i].abs()),
                    "{m}: S[{i},{j}] = {} vs FD {} (err {err:e})",
                    sens[(i, j)],
                    fd[i]
                );
            }
        }
    }
}

#[test]
fn unchecked_sensitivities_are_still_close() {
    let id = DMatrix::<f64>::identity(2, 2);
    let t1: f64 = 2.0;
    let phi = DMatrix::from_row_slice(2, 2, &[t1.cos(), t1.sin(), -t1.sin(), t1.cos()]);
    for m in Method::ALL {
        let o = IntegratorOptions {
            sensitivity_error_control: false,
            ..opts(m)
        };
        let f = integrate(&Oscillator, 0.0, t1, &[1.0, 0.0], Some(&id), false, &o)
            .unwrap_or_else(|e| panic!("{m}: {e}"));
        let err = (f.sensitivity.expect("sens") - &phi).abs().max();
        assert!(err < 1e-6, "{m}: err {err:e}");
    }
}

#[test]
fn recorded_steps() {
    let (t0, t1) = (1.0, 7.0);
    let y0 = [0.3, 0.9];
    for m in Method::ALL {
        let o = opts(m);
        let f =
            integrate(&Duffing, t0, t1, &y0, None, true, &o).unwrap_or_else(|e| panic!("{m}: {e}"));
        assert_eq!(f.steps.len(), f.counters.steps + 1, "{m}");
        assert_eq!(f.steps[0].0, t0);
        assert_eq!(f.steps[0].1.as_slice(), &y0);
        let last = f.steps.last().expect("non-empty");
        assert_eq!(last.0, t1);
        assert_eq!(last.1, f.y_end);
        assert!(
            f.steps.windows(2).all(|w| w[0].0 < w[1].0),
            "{m}: not increasing"
        );
        // recording does not change the result
        let g = integrate(&Duffing, t0, t1, &y0, None, false, &o).expect("plain");
        assert_eq!(g.y_end, f.y_end);
        assert_eq!(g.counters, f.counters);
        // and with sensitivities too
        let id = DMatrix::<f64>::identity(2, 2);
        let h = integrate(&Duffing, t0, t1, &y0, Some(&id), true, &o).expect("sens");
        assert_eq!(h.steps.len(), h.counters.steps + 1);
        assert_eq!(h.steps.last().map(|s| s.0), Some(t1));
    }
}

#[test]
fn initial_step_is_accepted() {
    for m in Method::ALL {
        let o = IntegratorOptions {
            initial_step: Some(1e-4),
            ..accurate(m)
        };
        let f = integrate(&Oscillator, 0.0, 1.0, &[1.0, 0.0], None, true, &o)
            .unwrap_or_else(|e| panic!("{m}: {e}"));
        assert!(
            (f.y_end[0] - 1f64.cos()).abs() < 1e-8,
            "{m}: {}",
            f.y_end[0]
        );
        assert!(
            f.steps[1].0 <= 1e-4 * (1.0 + 1e-12),
            "{m}: first step to {}",
            f.steps[1].0
        );
    }
}

#[test]
fn blow_up_fails_in_bounded_time() {
    for m in Method::ALL {
        let start = Instant::now();
        let r = integrate(&BlowUp, 0.0, 2.0, &[1.0], None, false, &opts(m));
        let took = start.elapsed();
        println!("{m}: {r:?} in {took:?}");
        match r {
            Err(
                IntegrationError::TooManySteps { .. }
                | IntegrationError::StepSizeTooSmall { .. }
                | IntegrationError::NonFinite { .. },
            ) => {}
            other => panic!("{m}: expected a failure, got {other:?}"),
        }
        assert!(took < Duration::from_secs(20), "{m}: took {took:?}");
        // with sensitivities as well
        let id = DMatrix::<f64>::identity(1, 1);
        let r = integrate(&BlowUp, 0.0, 2.0, &[1.0], Some(&id), false, &opts(m));
        assert!(
            matches!(
                r,
                Err(IntegrationError::TooManySteps { .. }
                    | IntegrationError::StepSizeTooSmall { .. }
                    | IntegrationError::NonFinite { .. })
            ),
            "{m}: {r:?}"
        );
    }
}

#[test]
fn nan_field_gives_non_finite() {
    let id = DMatrix::<f64>::identity(1, 1);
    for m in Method::ALL {
        let f = NanAfter { t_nan: 0.5 };
        for dirs in [None, Some(&id)] {
            match integrate(&f, 0.0, 1.0, &[1.0], dirs, false, &opts(m)) {
                Err(IntegrationError::NonFinite { time }) => {
                    assert!(time > 0.5 && time <= 1.0, "{m}: time {time}")
                }
                other => panic!("{m}: expected NonFinite, got {other:?}"),
            }
        }
        // NaN from the start
        let f = NanAfter { t_nan: -1.0 };
        for dirs in [None, Some(&id)] {
            match integrate(&f, 0.0, 1.0, &[1.0], dirs, false, &opts(m)) {
                Err(IntegrationError::NonFinite { time }) => assert_eq!(time, 0.0),
                other => panic!("{m}: expected NonFinite at 0, got {other:?}"),
            }
        }
        // only the Jacobian is non-finite at the start: caught when sensitivities are asked
        match integrate(&NanJacobian, 0.0, 1.0, &[1.0], Some(&id), false, &opts(m)) {
            Err(IntegrationError::NonFinite { time }) => assert_eq!(time, 0.0),
            other => panic!("{m}: expected NonFinite at 0, got {other:?}"),
        }
        // before the NaN region everything is fine
        let f = NanAfter { t_nan: 0.5 };
        let ok = integrate(&f, 0.0, 0.4, &[1.0], None, false, &accurate(m)).expect("fine");
        assert!(
            (ok.y_end[0] - (-0.4f64).exp()).abs() < 1e-8,
            "{m}: {}",
            ok.y_end[0]
        );
    }
}

#[test]
fn bad_inputs_give_specific_errors() {
    let o = IntegratorOptions::default();
    let y = [1.0, 0.0];
    for (a, b) in [
        (1.0, 1.0),
        (1.0, 0.5),
        (f64::NAN, 1.0),
        (0.0, f64::INFINITY),
        (0.0, f64::NAN),
    ] {
        assert!(
            matches!(
                integrate(&Oscillator, a, b, &y, None, false, &o),
                Err(IntegrationError::InvalidInterval { .. })
            ),
            "({a}, {b})"
        );
    }
    // an interval below the solver's time resolution
    assert!(matches!(
        integrate(&Oscillator, 1.0, 1.0 + 1e-16 * 2.0, &y, None, false, &o),
        Err(IntegrationError::InvalidInterval { .. })
    ));
    assert_eq!(
        integrate(&Oscillator, 0.0, 1.0, &[1.0], None, false, &o).err(),
        Some(IntegrationError::DimensionMismatch {
            what: "y_start",
            expected: 2,
            found: 1
        })
    );
    let d3 = DMatrix::<f64>::identity(3, 3);
    assert!(matches!(
        integrate(&Oscillator, 0.0, 1.0, &y, Some(&d3), false, &o),
        Err(IntegrationError::DimensionMismatch {
            expected: 2,
            found: 3,
            ..
        })
    ));
    assert_eq!(
        integrate(&Oscillator, 0.0, 1.0, &[f64::NAN, 0.0], None, false, &o).err(),
        Some(IntegrationError::NonFiniteInput { what: "y_start" })
    );
    let mut dn = DMatrix::<f64>::identity(2, 2);
    dn[(1, 0)] = f64::INFINITY;
    assert_eq!(
        integrate(&Oscillator, 0.0, 1.0, &y, Some(&dn), false, &o).err(),
        Some(IntegrationError::NonFiniteInput { what: "directions" })
    );
    assert_eq!(
        integrate(&Chain { masses: 0 }, 0.0, 1.0, &[], None, false, &o).err(),
        Some(IntegrationError::ZeroDimension)
    );
}

#[test]
fn small_max_steps_gives_too_many_steps() {
    let id = DMatrix::<f64>::identity(2, 2);
    for m in Method::ALL {
        let o = IntegratorOptions {
            max_steps: 5,
            ..opts(m)
        };
        for dirs in [None, Some(&id)] {
            match integrate(&Oscillator, 0.0, 10.0, &[1.0, 0.0], dirs, false, &o) {
                Err(IntegrationError::TooManySteps { time, max_steps }) => {
                    assert_eq!(max_steps, 5);
                    assert!(time > 0.0 && time < 10.0, "{m}: time {time}");
                }
                other => panic!("{m}: expected TooManySteps, got {other:?}"),
            }
        }
        // diffsol's default cap (5000) is lifted: a long run needing more steps succeeds
        let o = IntegratorOptions {
            rtol: 1e-12,
            atol: 1e-12,
            ..opts(m)
        };
        if m == Method::Tsit45 {
            let f =
                integrate(&Oscillator, 0.0, 300.0, &[1.0, 0.0], None, false, &o).expect("long run");
            assert!(f.counters.steps > 5000, "only {} steps", f.counters.steps);
        }
    }
}

#[test]
fn counters_add() {
    let mut a = WorkCounters {
        steps: 1,
        rhs_evaluations: 2,
        jacobian_evaluations: 3,
    };
    a.add(&WorkCounters {
        steps: 10,
        rhs_evaluations: 20,
        jacobian_evaluations: usize::MAX,
    });
    assert_eq!(
        a,
        WorkCounters {
            steps: 11,
            rhs_evaluations: 22,
            jacobian_evaluations: usize::MAX
        }
    );
}

struct Panicky;
impl VectorField for Panicky {
    fn dimension(&self) -> usize {
        1
    }
    fn rhs(&self, _t: f64, _y: &[f64], _dy: &mut [f64]) {
        panic!("field bug");
    }
    fn jacobian_vector(&self, _t: f64, _y: &[f64], _v: &[f64], _jv: &mut [f64]) {}
}

#[test]
#[should_panic(expected = "field bug")]
fn panics_of_the_field_propagate() {
    let _ = integrate(
        &Panicky,
        0.0,
        1.0,
        &[1.0],
        None,
        false,
        &IntegratorOptions::default(),
    );
}

#[test]
fn chain_of_oscillators_sensitivity_is_linear_flow() {
    // For a linear field, Φ·D equals the flow of D's columns.
    let chain = Chain { masses: 5 };
    let n = chain.dimension();
    let y0: Vec<f64> = (0..n).map(|i| ((i as f64) * 0.37).sin()).collect();
    let id = DMatrix::<f64>::identity(n, n);
    let f = integrate(
        &chain,
        0.0,
        3.0,
        &y0,
        Some(&id),
        false,
        &IntegratorOptions::default(),
    )
    .expect("chain");
    let phi = f.sensitivity.expect("sens");
    let y_lin = &phi * DVector::from_column_slice(&y0);
    assert!((y_lin - &f.y_end).abs().max() < 1e-8);
    for j in [0, 3, n - 1] {
        let col = integrate(
            &chain,
            0.0,
            3.0,
            id.column(j).as_slice(),
            None,
            false,
            &IntegratorOptions::default(),
        )
        .expect("column");
        assert!((phi.column(j) - col.y_end).abs().max() < 1e-8);
    }
}

/// y' = -k y (stiff for large k).
struct Decay {
    k: f64,
}
impl VectorField for Decay {
    fn dimension(&self) -> usize {
        1
    }
    fn rhs(&self, _t: f64, y: &[f64], dy: &mut [f64]) {
        dy[0] = -self.k * y[0];
    }
    fn jacobian_vector(&self, _t: f64, _y: &[f64], v: &[f64], jv: &mut [f64]) {
        jv[0] = -self.k * v[0];
    }
}

#[test]
fn extreme_inputs_return_without_panicking() {
    let id2 = DMatrix::<f64>::identity(2, 2);
    let huge_d = DMatrix::<f64>::identity(2, 2) * 1e200;
    let id1 = DMatrix::<f64>::identity(1, 1);
    for m in Method::ALL {
        let o = IntegratorOptions {
            max_steps: 20_000,
            ..opts(m)
        };
        let cases: Vec<(&str, Result<Flow, IntegrationError>)> = vec![
            (
                "huge y",
                integrate(
                    &Oscillator,
                    0.0,
                    1.0,
                    &[1e300, 1e300],
                    Some(&id2),
                    false,
                    &o,
                ),
            ),
            (
                "tiny y",
                integrate(&Oscillator, 0.0, 1.0, &[1e-300, 0.0], Some(&id2), false, &o),
            ),
            (
                "huge directions",
                integrate(&Oscillator, 0.0, 1.0, &[1.0, 0.0], Some(&huge_d), false, &o),
            ),
            (
                "late start",
                integrate(
                    &Oscillator,
                    1e15,
                    1e15 + 1.0,
                    &[1.0, 0.0],
                    Some(&id2),
                    false,
                    &o,
                ),
            ),
            (
                "short interval",
                integrate(
                    &Oscillator,
                    1.0,
                    1.0 + 1e-13,
                    &[1.0, 0.0],
                    Some(&id2),
                    false,
                    &o,
                ),
            ),
            (
                "long interval",
                integrate(&Oscillator, -1e10, 1e10, &[1.0, 0.0], None, false, &o),
            ),
            (
                "stiff",
                integrate(&Decay { k: 1e8 }, 0.0, 1.0, &[1.0], Some(&id1), false, &o),
            ),
            (
                "growth",
                integrate(
                    &Decay { k: -50.0 },
                    0.0,
                    20.0,
                    &[1.0],
                    Some(&id1),
                    false,
                    &o,
                ),
            ),
            (
                "loose tol",
                integrate(
                    &Duffing,
                    0.0,
                    5.0,
                    &[1.0, 0.0],
                    Some(&id2),
                    false,
                    &IntegratorOptions {
                        rtol: 0.5,
                        atol: 0.5,
                        ..o.clone()
                    },
                ),
            ),
            (
                "big initial step",
                integrate(
                    &Duffing,
                    0.0,
                    5.0,
                    &[1.0, 0.0],
                    Some(&id2),
                    false,
                    &IntegratorOptions {
                        initial_step: Some(1e6),
                        ..o.clone()
                    },
                ),
            ),
        ];
        for (name, r) in cases {
            match &r {
                Ok(f) => {
                    assert!(f.y_end.iter().all(|v| v.is_finite()), "{m} {name}");
                    println!(
                        "{m:>8} {name:<16}: ok, {} steps, y_end[0] = {:e}",
                        f.counters.steps, f.y_end[0]
                    );
                }
                Err(e) => println!("{m:>8} {name:<16}: {e:?}"),
            }
        }
    }
}

#[test]
fn sensitivity_is_invariant_to_direction_scale() {
    let d = DMatrix::from_row_slice(2, 2, &[1.0, 0.5, -0.25, 1.0]);
    for m in Method::ALL {
        let base = integrate(&Duffing, 0.0, 2.0, &[1.0, 0.0], Some(&d), false, &opts(m))
            .unwrap_or_else(|e| panic!("{m}: {e}"));
        let s0 = base.sensitivity.expect("sens");
        for sc in [1e-120, 1e-8, 1e8, 1e150] {
            // columns scaled differently
            let mut ds = d.clone();
            ds.column_mut(0).scale_mut(sc);
            ds.column_mut(1).scale_mut(1.0 / sc);
            let f = integrate(&Duffing, 0.0, 2.0, &[1.0, 0.0], Some(&ds), false, &opts(m))
                .unwrap_or_else(|e| panic!("{m} {sc:e}: {e}"));
            assert_eq!(f.counters.steps, base.counters.steps, "{m} {sc:e}");
            let s = f.sensitivity.expect("sens");
            for i in 0..2 {
                assert!(approx::relative_eq!(
                    s[(i, 0)] / sc,
                    s0[(i, 0)],
                    max_relative = 1e-12
                ));
                assert!(approx::relative_eq!(
                    s[(i, 1)] * sc,
                    s0[(i, 1)],
                    max_relative = 1e-12
                ));
            }
        }
        // a zero direction gives a zero column
        let mut dz = d.clone();
        dz.column_mut(1).fill(0.0);
        let f = integrate(&Duffing, 0.0, 2.0, &[1.0, 0.0], Some(&dz), false, &opts(m))
            .expect("zero column");
        assert!(
            f.sensitivity
                .expect("sens")
                .column(1)
                .iter()
                .all(|&v| v == 0.0)
        );
    }
}
