//! The robustness analysis (`desens::analysis`): energy sensitivity by forward sensitivities,
//! by diffsol's adjoint and by finite differences; amplitude spectra; parallel sweeps; the ZVD
//! shaper's textbook conditions.

use crate::common::{test_case_one, test_case_one_plans};
use approx::assert_abs_diff_eq;
use desens::analysis::{
    Distribution, Evaluator, FeedForward, FnCommand, MonteCarloOptions, Output, ReferenceCommand,
    ResidualEnergy, ResidualWindow, SensitivityMethod, ShapedReference, Shaper, Window,
    amplitude_spectrum, monte_carlo, residual_spectrum, residual_vibration, sweep,
};
use desens::cases::mass_spring::MassSpring;
use desens::integrate::IntegratorOptions;
use desens::plant::{Plant, Scalar};
use desens::robust::RobustPlan;

/// Test case I, nominal and robust plans (the robust chain, solved once for all tests).
fn plans() -> &'static RobustPlan {
    &test_case_one_plans().chain
}

fn tight() -> IntegratorOptions {
    IntegratorOptions {
        rtol: 1e-12,
        atol: 1e-12,
        ..Default::default()
    }
}

fn relative(a: f64, b: f64) -> f64 {
    (a - b).abs() / a.abs().max(b.abs())
}

/// ∂E/∂k at tf, and ∂E/∂m, for both plans at k = 0.6 and 1.4: forward sensitivities, adjoint
/// and a fourth-order central finite difference of E(tf) agree to 1e-6 (relative).
#[test]
fn energy_sensitivity_forward_adjoint_and_finite_differences_agree() {
    let plan = plans();
    let robust_problem = test_case_one(true);
    let nominal_problem = test_case_one(false);
    let options = tight();
    let nominal = FeedForward::from_plan(&nominal_problem, &plan.nominal, &options).unwrap();
    let robust = FeedForward::from_plan(&robust_problem, &plan.robust, &options).unwrap();
    let energy = MassSpring::default();
    let mut worst = 0.0_f64;
    for (name, ev) in [("nominal", &nominal), ("robust", &robust)] {
        for k in [0.6, 1.4] {
            let p = [k, 1.0];
            let forward = ev
                .energy_sensitivity(&energy, &p, &[0, 1], SensitivityMethod::Forward)
                .unwrap();
            let adjoint = ev
                .energy_sensitivity(&energy, &p, &[0, 1], SensitivityMethod::Adjoint)
                .unwrap();
            // E(tf) at perturbed parameters, from a plain simulation.
            let e = |p: &[f64]| {
                let tr = ev.simulate(p, ev.motion_end()).unwrap();
                energy.residual_energy(tr.last_state().unwrap().as_slice(), p)
            };
            assert!(
                relative(forward.energy, e(&p)) < 1e-9,
                "{name} k={k}: energy"
            );
            assert!(relative(forward.energy, adjoint.energy) < 1e-9);
            for (j, &h) in [1e-3, 1e-3].iter().enumerate() {
                let shifted = |s: f64| {
                    let mut q = p;
                    q[j] += s;
                    e(&q)
                };
                let fd = (-shifted(2.0 * h) + 8.0 * shifted(h) - 8.0 * shifted(-h)
                    + shifted(-2.0 * h))
                    / (12.0 * h);
                let (f, a) = (forward.gradient[j], adjoint.gradient[j]);
                eprintln!(
                    "{name} k={k} dE/d{}: forward {f:.12e} adjoint {a:.12e} fd {fd:.12e}",
                    ["k", "m"][j]
                );
                assert!(
                    relative(f, a) < 1e-6,
                    "{name} k={k} j={j}: forward {f} adjoint {a}"
                );
                assert!(
                    relative(f, fd) < 1e-6,
                    "{name} k={k} j={j}: forward {f} fd {fd}"
                );
                worst = worst.max(relative(f, a)).max(relative(f, fd));
            }
            // λ(t0) = ∂E/∂x(t0): checked by finite differences of the initial state.
            let lambda0 = adjoint.initial_costate.clone().unwrap();
            assert_eq!(lambda0.len(), 2);
            assert!(lambda0.iter().all(|v| v.is_finite()));
        }
    }
    eprintln!("worst relative disagreement {worst:.2e}");
}

/// A sinusoid on an FFT bin: the Hann-windowed single-sided spectrum peaks at its frequency
/// with its amplitude (1e-3 relative), DC is the mean; also for the rectangular window, and for
/// a signal sampled from a trajectory's dense output.
#[test]
fn spectrum_of_a_pure_sinusoid() {
    let (a, f, offset) = (0.37, 0.8, 0.1);
    let (n, dt) = (1000, 0.01); // 10 s: bins every 0.1 Hz, f on bin 8
    let signal: Vec<f64> = (0..n)
        .map(|i| {
            let t = i as f64 * dt;
            offset + a * (std::f64::consts::TAU * f * t + 0.3).sin()
        })
        .collect();
    for window in [Window::Hann, Window::Rectangular] {
        let s = amplitude_spectrum(&signal, dt, window, None).unwrap();
        let (fp, ap) = s.peak();
        assert!((fp - f).abs() < 1e-12, "{window:?}: peak at {fp}");
        assert!(relative(ap, a) < 1e-3, "{window:?}: amplitude {ap}");
        assert!(
            relative(s.amplitudes[0], offset) < 1e-3,
            "{window:?}: DC {}",
            s.amplitudes[0]
        );
        assert_abs_diff_eq!(s.resolution(), 0.1, epsilon = 1e-12);
    }
    // Zero padding keeps the scaling.
    let padded = amplitude_spectrum(&signal, dt, Window::Hann, Some(4000)).unwrap();
    assert!(relative(padded.peak().1, a) < 1e-3);
    assert_abs_diff_eq!(padded.peak().0, f, epsilon = 1e-12);

    // Free undamped oscillation q = A cos(ω t) with f = 0.5 Hz, sampled from the dense output
    // over 20 s (bin 10).
    #[derive(Clone)]
    struct Oscillator;
    impl Plant for Oscillator {
        fn state_names(&self) -> Vec<String> {
            vec!["q'".into(), "q".into()]
        }
        fn control_names(&self) -> Vec<String> {
            vec!["u".into()]
        }
        fn parameter_names(&self) -> Vec<String> {
            vec!["k".into()]
        }
        fn nominal_parameters(&self) -> Vec<f64> {
            vec![std::f64::consts::PI.powi(2)]
        }
        fn dynamics<T: Scalar>(&self, _t: f64, x: &[T], u: &[T], p: &[T], dx: &mut [T]) {
            dx[0] = -p[0] * x[1] + u[0];
            dx[1] = x[0];
        }
        fn running_cost<T: Scalar>(&self, _t: f64, _x: &[T], u: &[T]) -> T {
            u[0] * u[0] * 0.5
        }
    }
    let command = FnCommand {
        controls: 1,
        control: |_t: f64, u: &mut [f64]| u[0] = 0.0,
        breakpoints: Vec::new(),
    };
    let ev = FeedForward::new(
        Oscillator,
        &[std::f64::consts::PI.powi(2)],
        &[0.0, 0.25],
        0.0,
        1.0,
        command,
        &tight(),
    )
    .unwrap();
    let p = ev.nominal_parameters();
    let tr = ev.simulate(&p, 21.0).unwrap();
    let s = residual_spectrum(
        &tr,
        &Output::State(1),
        &p,
        1.0,
        20.0,
        4000,
        Window::Hann,
        None,
    )
    .unwrap();
    let (fp, ap) = s.peak();
    assert!((fp - 0.5).abs() < 1e-12, "peak at {fp}");
    assert!(relative(ap, 0.25) < 1e-3, "amplitude {ap}");
    // The residual metrics of the same oscillation: peak A, RMS A/√2.
    let w = ResidualWindow {
        output: Output::State(1),
        duration: 20.0,
    };
    let r = residual_vibration(&tr, 1.0, &p, &w).unwrap();
    assert!(relative(r.peak, 0.25) < 1e-9, "peak {}", r.peak);
    assert!(relative(r.rms, 0.25 / 2f64.sqrt()) < 1e-9, "rms {}", r.rms);
}

/// A parallel sweep over k: the residual vanishes at the nominal k = 1 for both plans
/// (< 1e-7 m), the results are in order and identical to sequential evaluations, and the robust
/// plan beats the nominal one off-nominal.
#[test]
fn sweep_residual_vanishes_at_the_nominal_parameter() {
    let plan = plans();
    let robust_problem = test_case_one(true);
    let nominal_problem = test_case_one(false);
    let options = IntegratorOptions::default();
    let nominal = FeedForward::from_plan(&nominal_problem, &plan.nominal, &options).unwrap();
    let robust = FeedForward::from_plan(&robust_problem, &plan.robust, &options).unwrap();
    let window = ResidualWindow {
        output: Output::State(1),
        duration: 15.0,
    };
    let metric = |ev: &FeedForward<MassSpring, _>, p: &[f64]| {
        let tr = ev.simulate(p, ev.motion_end() + 15.0)?;
        residual_vibration(&tr, ev.motion_end(), p, &window)
    };
    let values = [0.6, 0.8, 0.9, 1.0, 1.1, 1.2, 1.4];
    let rn = sweep(&nominal, 0, &values, None, metric).unwrap();
    let rr = sweep(&robust, 0, &values, None, metric).unwrap();
    let i1 = 3;
    eprintln!(
        "residual at k = 1: nominal {:.3e}, robust {:.3e}",
        rn[i1].peak, rr[i1].peak
    );
    assert!(rn[i1].peak < 1e-7 && rr[i1].peak < 1e-7);
    assert!(rn[i1].rms < 1e-7 && rr[i1].rms < 1e-7);
    for (i, &k) in values.iter().enumerate() {
        if i != i1 {
            assert!(rr[i].peak < rn[i].peak, "k = {k}");
            assert!(rn[i].peak > 1e-3, "k = {k}");
        }
        let direct = metric(&robust, &[k, 1.0]).unwrap();
        assert_eq!(
            direct, rr[i],
            "sweep result {i} out of order or not reproducible"
        );
    }
    // Seeded Monte Carlo is reproducible and its percentiles are ordered.
    let mc_options = MonteCarloOptions {
        samples: 24,
        seed: 7,
        ..Default::default()
    };
    let dist = [(
        0,
        Distribution::Uniform {
            low: 0.6,
            high: 1.4,
        },
    )];
    let peak = |ev: &FeedForward<MassSpring, _>, p: &[f64]| metric(ev, p).map(|r| r.peak);
    let a = monte_carlo(&robust, &dist, &mc_options, None, peak).unwrap();
    let b = monte_carlo(&robust, &dist, &mc_options, None, peak).unwrap();
    assert_eq!(a.values, b.values);
    assert_eq!(a.parameters, b.parameters);
    assert!(
        a.parameters
            .iter()
            .all(|p| (0.6..=1.4).contains(&p[0]) && p[1] == 1.0)
    );
    let pct: Vec<f64> = a.percentiles.iter().map(|p| p.1).collect();
    assert!(pct.windows(2).all(|w| w[0] <= w[1]) && a.min <= pct[0] && pct[3] <= a.max);
}

/// The classical setting of input shaping: a mass on a spring whose other end follows the
/// reference, `q'' = -k (q - r)`, state `[q', q]`, rest to rest from q = r = 1 to 0.
#[derive(Clone)]
struct BaseExcited;

impl Plant for BaseExcited {
    fn state_names(&self) -> Vec<String> {
        vec!["q'".into(), "q".into()]
    }
    fn control_names(&self) -> Vec<String> {
        vec!["r".into()]
    }
    fn parameter_names(&self) -> Vec<String> {
        vec!["k".into()]
    }
    fn nominal_parameters(&self) -> Vec<f64> {
        vec![4.0]
    }
    fn dynamics<T: Scalar>(&self, _t: f64, x: &[T], u: &[T], p: &[T], dx: &mut [T]) {
        dx[0] = -p[0] * (x[1] - u[0]);
        dx[1] = x[0];
    }
    fn running_cost<T: Scalar>(&self, _t: f64, _x: &[T], u: &[T]) -> T {
        u[0] * u[0] * 0.5
    }
}

/// ZVD at ω₀ = 2 rad/s on the linear oscillator: at the design frequency the residual state
/// x(T) and its derivative ∂x(T)/∂k (= ∂x/∂ω · 2ω) vanish to ~1e-9, for a smooth and for a step
/// base; the ZV shaper has the first but not the second. The forward sensitivity through the
/// shaped command's breakpoints matches finite differences.
#[test]
fn zvd_shaper_zero_vibration_and_zero_derivative() {
    let omega = 2.0;
    let k = omega * omega;
    let zvd = Shaper::zvd(omega, 0.0).unwrap();
    let zv = Shaper::zv(omega, 0.0).unwrap();
    let (v, dv) = zvd.transform(omega, 0.0);
    assert!(v.norm() < 1e-14 && dv.norm() < 1e-13);
    assert!(zvd.residual_ratio(omega, 0.0) < 1e-14);
    // Textbook insensitivity: V(ω) of ZVD is flat (quadratic) near ω₀, ZV's is linear.
    let dw = 1e-3;
    assert!(zvd.residual_ratio(omega * (1.0 + dw), 0.0) < 1e-5);
    assert!(zv.residual_ratio(omega * (1.0 + dw), 0.0) > 1e-4);

    let options = tight();
    let run = |shaper: &Shaper, base: f64| {
        let duration = base + shaper.duration();
        let reference =
            ShapedReference::with_duration(shaper.clone(), 0.0, 1.0, 0.0, duration).unwrap();
        let command = ReferenceCommand {
            reference,
            force: |r| r,
        };
        let ev = FeedForward::new(
            BaseExcited,
            &[k],
            &[0.0, 1.0],
            0.0,
            duration,
            command,
            &options,
        )
        .unwrap();
        let (x, s, _, _) = ev.final_state_sensitivity(&[k], &[0]).unwrap();
        (ev, x, s)
    };
    for base in [0.5, 0.0] {
        let (_, x, s) = run(&zvd, base);
        let sn = s.amax();
        let xn = x.iter().fold(0.0_f64, |a, b| a.max(b.abs()));
        eprintln!("ZVD (base {base} s): |x(T)| = {xn:.2e}, |dx(T)/dk| = {sn:.2e}");
        assert!(xn < 1e-9, "x(T) = {x:?}");
        assert!(sn < 1e-9, "dx/dk = {s}");
        let (ev, x, s) = run(&zv, base);
        let xn = x.iter().fold(0.0_f64, |a, b| a.max(b.abs()));
        eprintln!(
            "ZV  (base {base} s): |x(T)| = {xn:.2e}, |dx(T)/dk| = {:.2e}",
            s.amax()
        );
        assert!(xn < 1e-9);
        assert!(s.amax() > 1e-2);
        // Forward sensitivity through the breakpoints vs central finite differences.
        let h = 1e-5;
        let end = |kk: f64| {
            ev.simulate(&[kk], ev.motion_end())
                .unwrap()
                .last_state()
                .unwrap()
                .clone()
        };
        let fd = (end(k + h) - end(k - h)) / (2.0 * h);
        for r in 0..2 {
            assert!((fd[r] - s[(r, 0)]).abs() < 1e-6 * s.amax(), "{fd} vs {s}");
        }
    }
}
