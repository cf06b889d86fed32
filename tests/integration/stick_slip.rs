//! The flexible link on the event-driven plant (exact Coulomb friction with stiction, through
//! the generic `friction::simulate`): closed forms of the Coulomb oscillator, exact rest inside
//! the stiction band, the energy balance with the work outputs, the mode history, and typed
//! errors for bad input.

use desens::cases::flexible_link::{FlexibleLink, peak_residual_vibration};
use desens::friction::FrictionPlant;
use desens::friction::{self, Mode};
use desens::hybrid::{HybridError, HybridOptions, HybridSimulation, Transition};
use desens::integrate::{IntegrationError, IntegratorOptions, Method};
use std::f64::consts::PI;

type Simulation = HybridSimulation<Mode>;

/// The link on the event-driven plant under `u(t)`.
fn simulate(
    p: &[f64],
    x0: &[f64],
    t_start: f64,
    t_end: f64,
    control: impl Fn(f64) -> f64,
    options: &HybridOptions,
) -> Result<Simulation, HybridError> {
    let feed = |t: f64, u: &mut [f64]| u[0] = control(t);
    friction::simulate(
        &FlexibleLink::default(),
        p,
        x0,
        t_start,
        t_end,
        feed,
        options,
    )
}

/// The mode changes.
fn switches(sim: &Simulation) -> Vec<Transition<Mode>> {
    sim.switches().copied().collect()
}

/// `[W_input, W_coulomb, W_viscous]` at every recorded time: the generic outputs are
/// `[∫ F θm', W_input, W_viscous]` with `F` in volts, so `W_coulomb = k n ∫ F θm'`.
fn works(sim: &Simulation, p: &[f64]) -> Vec<[f64; 3]> {
    let kn = p[5] * p[6];
    sim.outputs
        .states
        .iter()
        .map(|w| [w[1], kn * w[0], w[2]])
        .collect()
}

fn nominal() -> Vec<f64> {
    FlexibleLink::default().nominal_parameters()
}

fn tight() -> HybridOptions {
    HybridOptions {
        integrator: IntegratorOptions {
            rtol: 1e-12,
            atol: 1e-12,
            ..IntegratorOptions::default()
        },
        ..HybridOptions::default()
    }
}

/// A link so heavy (m L² ~ 5e14) that the tip never moves: the motor side is the Coulomb
/// oscillator `M θm'' + c θm = -F sign(θm')` with `M = Jm n²`, `F = k n μr` (v = 0).
fn coulomb_oscillator_parameters(mu_r: f64) -> Vec<f64> {
    FlexibleLink::default()
        .parameters_with(&[("m", 1e15), ("v", 0.0), ("mu_r", mu_r)])
        .expect("names")
}

#[test]
fn coulomb_oscillator_loses_2f_over_k_per_half_period() {
    let p = coulomb_oscillator_parameters(0.02);
    let (c, jm, n, k, mu): (f64, f64, f64, f64, f64) = (5.0, 2e-4, 50.0, 0.3, 0.02);
    let (big_m, f) = (jm * n * n, k * n * mu);
    let omega = (c / big_m).sqrt();
    let half_period = PI / omega;
    let drop = 2.0 * f / c; // 0.12 per half period
    let band = f / c; // 0.06
    let a0 = 1.0;
    let x0 = [a0, 0.0, c * a0, 0.0];
    let sim = simulate(&p, &x0, 0.0, 10.0, |_| 0.0, &tight()).expect("simulate");
    assert_eq!(sim.initial_mode, Mode::SlidingBackward);
    // amplitudes 1, 0.88, …, 0.16 reverse; 0.04 < band sticks: 7 reversals and one stick
    let expected_stops = 8;
    assert_eq!(switches(&sim).len(), expected_stops, "{:?}", switches(&sim));
    let mut max_time_error = 0.0_f64;
    let mut max_amplitude_error = 0.0_f64;
    for (j, s) in switches(&sim).into_iter().enumerate() {
        let kk = (j + 1) as f64;
        let t_exact = kk * half_period;
        let amplitude = a0 - kk * drop;
        let theta_exact = if j % 2 == 0 { -amplitude } else { amplitude };
        let x = sim.trajectory.state(s.time + 1e-15);
        max_time_error = max_time_error.max((s.time - t_exact).abs());
        max_amplitude_error = max_amplitude_error.max((x[0] - theta_exact).abs());
        let expected_to = if j + 1 == expected_stops {
            Mode::Stuck
        } else if j % 2 == 0 {
            Mode::SlidingForward
        } else {
            Mode::SlidingBackward
        };
        assert_eq!(s.to, expected_to, "switch {j}");
        if j + 1 < expected_stops {
            assert!(amplitude > band);
        } else {
            assert!(amplitude.abs() <= band);
        }
    }
    println!(
        "Coulomb oscillator: max |t_k - kπ/ω| = {max_time_error:e}, max |θm(t_k) - closed form| = {max_amplitude_error:e}, {} steps",
        sim.counters.steps
    );
    assert!(max_time_error < 1e-8, "{max_time_error:e}");
    assert!(max_amplitude_error < 1e-8, "{max_amplitude_error:e}");
    // between the events: θm = -s F/c + (θk + s F/c) cos(ω (t - t_k)), checked at mid-arc on
    // the dense output
    let t_mid = 2.5 * half_period; // on the arc from t_2 (θ = +0.76), sliding backward,
    let theta2 = a0 - 2.0 * drop; // around the centre s F/c = +F/c
    let exact = band + (theta2 - band) * (omega * (t_mid - 2.0 * half_period)).cos();
    let err_mid = (sim.trajectory.state(t_mid)[0] - exact).abs();
    println!("mid-arc dense-output error {err_mid:e}");
    assert!(err_mid < 1e-7, "{err_mid:e}");
    // stuck for good after the last event, exactly still
    assert_eq!(sim.final_mode, Mode::Stuck);
    let t_stick = switches(&sim).last().copied().expect("stick").time;
    let stuck: Vec<_> = sim
        .trajectory
        .times
        .iter()
        .zip(&sim.trajectory.states)
        .filter(|(t, _)| **t >= t_stick)
        .collect();
    assert!(stuck.len() > 2);
    let theta_stuck = stuck[1].1[0];
    for (_, x) in &stuck[1..] {
        assert_eq!(x[1], 0.0);
        assert_eq!(x[0], theta_stuck);
    }
}

#[test]
fn coulomb_oscillator_with_implicit_methods() {
    // The same closed form, at looser accuracy, through the implicit integrators.
    let p = coulomb_oscillator_parameters(0.02);
    let omega = (5.0_f64 / 0.5).sqrt();
    for method in [Method::Bdf, Method::Esdirk34] {
        let o = HybridOptions {
            integrator: IntegratorOptions {
                method,
                rtol: 1e-10,
                atol: 1e-10,
                ..IntegratorOptions::default()
            },
            ..HybridOptions::default()
        };
        let sim = simulate(&p, &[1.0, 0.0, 5.0, 0.0], 0.0, 10.0, |_| 0.0, &o).expect("simulate");
        assert_eq!(switches(&sim).len(), 8, "{method}");
        let last = switches(&sim).last().copied().expect("stick");
        let err = (last.time - 8.0 * PI / omega).abs();
        let theta = sim.final_state()[0];
        println!(
            "{method}: stick time error {err:e}, final θm {theta} (exact 0.04), {} steps",
            sim.counters.steps
        );
        assert!(err < 1e-5, "{method}: {err:e}");
        assert!((theta - 0.04).abs() < 1e-6, "{method}: {theta}");
    }
}

#[test]
fn motor_inside_the_stiction_band_stays_exactly_still() {
    let p = nominal();
    // from rest with Γ = 0 and |u| < μr: nothing moves at all
    let x0 = [0.3, 0.0, 0.0, 0.0];
    let sim = simulate(&p, &x0, 0.0, 5.0, |_| 0.3, &HybridOptions::default()).expect("simulate");
    assert_eq!(sim.initial_mode, Mode::Stuck);
    assert!(switches(&sim).is_empty());
    for x in &sim.trajectory.states {
        assert_eq!(x.as_slice(), &x0);
    }
    // with the link swinging inside the band (|u| + |Γ|/(k n) ≤ μr for |Γ| ≤ 3)
    let x0 = [-0.2, 0.0, 2.0, 3.0];
    let sim = simulate(&p, &x0, 0.0, 5.0, |_| -0.3, &HybridOptions::default()).expect("simulate");
    assert!(switches(&sim).is_empty());
    let omega2: f64 = 5.0 / (0.3 * 0.49);
    let amplitude = (4.0 + 9.0 / omega2).sqrt();
    assert!(0.3 + amplitude / 15.0 <= 0.5);
    let mut max_gamma_error = 0.0_f64;
    for (t, x) in sim.trajectory.times.iter().zip(&sim.trajectory.states) {
        assert_eq!(x[1], 0.0);
        assert_eq!(x[0], -0.2);
        let w = omega2.sqrt();
        let exact = 2.0 * (w * t).cos() + 3.0 / w * (w * t).sin();
        max_gamma_error = max_gamma_error.max((x[2] - exact).abs());
    }
    println!("held motor: link Γ error {max_gamma_error:e}");
    assert!(max_gamma_error < 1e-8);
}

/// Energy `E` at every recorded point, and the balance `E + W_c + W_v - W_in - E(0)`.
fn energy_check(sim: &Simulation, p: &[f64]) -> (f64, f64, f64) {
    let link = FlexibleLink::default();
    let e0 = link.energy(sim.trajectory.states[0].as_slice(), p);
    let mut max_increase = 0.0_f64;
    let mut max_imbalance = 0.0_f64;
    let mut previous = e0;
    for (x, w) in sim.trajectory.states.iter().zip(works(sim, p)) {
        let e = link.energy(x.as_slice(), p);
        max_increase = max_increase.max(e - previous);
        previous = e;
        max_imbalance = max_imbalance.max((e + w[1] + w[2] - w[0] - e0).abs());
    }
    (e0, max_increase / e0, max_imbalance / e0)
}

#[test]
fn energy_never_increases_and_matches_the_dissipated_work() {
    for (label, p, x0) in [
        ("nominal", nominal(), [0.0, 3.0, 10.0, 0.0]),
        (
            "low friction, c = 2",
            FlexibleLink::default()
                .parameters_with(&[("mu_r", 0.05), ("c", 2.0)])
                .expect("names"),
            [0.5, -2.0, 1.0, 4.0],
        ),
    ] {
        let sim =
            simulate(&p, &x0, 0.0, 20.0, |_| 0.0, &HybridOptions::default()).expect("simulate");
        let (e0, increase, imbalance) = energy_check(&sim, &p);
        let w = *works(&sim, &p).last().expect("work");
        println!(
            "{label}: E0 = {e0:.6}, E_end = {:.6}, W_c = {:.6}, W_v = {:.6}, switches {}, rel. max increase {increase:e}, rel. imbalance {imbalance:e}",
            FlexibleLink::default().energy(sim.final_state().as_slice(), &p),
            w[1],
            w[2],
            switches(&sim).len()
        );
        assert!(switches(&sim).len() >= 3, "{label}: {:?}", switches(&sim));
        assert_eq!(w[0], 0.0);
        assert!(w[1] > 0.0 && w[2] > 0.0);
        assert!(increase < 1e-9, "{label}: {increase:e}");
        assert!(imbalance < 1e-6, "{label}: {imbalance:e}");
    }
}

#[test]
fn energy_balance_with_input_work() {
    // a driven run through stick, slip and reversals: E(t) - E(0) = W_in - W_c - W_v
    let p = nominal();
    let o = HybridOptions {
        breakpoints: vec![1.0],
        ..HybridOptions::default()
    };
    let u = |t: f64| if t < 1.0 { 3.0 * (4.0 * t).sin() } else { 0.0 };
    let sim = simulate(&p, &[0.0; 4], 0.0, 6.0, u, &o).expect("simulate");
    let link = FlexibleLink::default();
    let mut max_imbalance = 0.0_f64;
    let mut scale = 0.0_f64;
    for (x, w) in sim.trajectory.states.iter().zip(works(&sim, &p)) {
        let e = link.energy(x.as_slice(), &p);
        scale = scale.max(e).max(w[0].abs());
        max_imbalance = max_imbalance.max((e + w[1] + w[2] - w[0]).abs());
    }
    println!(
        "driven: {} switches, max |E - W_in + W_c + W_v| / scale = {:e}",
        switches(&sim).len(),
        max_imbalance / scale
    );
    assert!(switches(&sim).len() >= 3);
    assert!(max_imbalance / scale < 1e-6);
}

#[test]
fn mode_history_of_a_ramp_from_rest() {
    // u = α t from rest: held until u = μr (Γ stays 0 while held), then forward; after
    // the ramp is cut at t1 the motor decelerates against friction and the link's pull.
    let p = nominal();
    let alpha = 2.0;
    let t1 = 0.6;
    let o = HybridOptions {
        breakpoints: vec![t1],
        ..tight()
    };
    let sim = simulate(
        &p,
        &[0.0; 4],
        0.0,
        4.0,
        |t| if t < t1 { alpha * t } else { 0.0 },
        &o,
    )
    .expect("simulate");
    assert_eq!(sim.initial_mode, Mode::Stuck);
    let first = switches(&sim)[0];
    println!("ramp switches: {:?}", switches(&sim));
    assert_eq!((first.from, first.to), (Mode::Stuck, Mode::SlidingForward));
    let breakaway_error = (first.time - 0.5 / alpha).abs();
    println!("breakaway time error {breakaway_error:e}");
    assert!(breakaway_error < 1e-9);
    // until the breakaway nothing moves, exactly
    for (t, x) in sim.trajectory.times.iter().zip(&sim.trajectory.states) {
        if *t < first.time {
            assert_eq!(x.as_slice(), &[0.0; 4]);
        }
    }
    // the motor stops while the ramp is cut (u = 0) and is held for good
    let second = switches(&sim)[1];
    assert_eq!(
        (second.from, second.to),
        (Mode::SlidingForward, Mode::Stuck)
    );
    assert!(second.time > t1);
    assert_eq!(switches(&sim).len(), 2);
    assert_eq!(sim.final_mode, Mode::Stuck);
    assert_eq!(sim.mode_at(0.1), Mode::Stuck);
    assert_eq!(sim.mode_at(first.time), Mode::SlidingForward);
    assert_eq!(sim.mode_at(3.9), Mode::Stuck);
}

#[test]
fn breakaway_from_the_edge_of_the_band() {
    // u = μr + β t from rest: stuck at t = 0 (|d| = μr exactly), where diffsol's root
    // function d - μr starts at 0 and cannot see the crossing; the consistency check must
    // release the motor at once. Likewise backwards from d = -μr.
    let p = nominal();
    for (direction, u0) in [
        (Mode::SlidingForward, 0.5_f64),
        (Mode::SlidingBackward, -0.5),
    ] {
        let beta = 2.0 * u0.signum();
        let sim = simulate(&p, &[0.0; 4], 0.0, 0.5, |t| u0 + beta * t, &tight()).expect("simulate");
        assert_eq!(sim.initial_mode, Mode::Stuck);
        println!("edge of the band, {direction:?}: {:?}", switches(&sim));
        let first = switches(&sim)[0];
        assert_eq!((first.from, first.to), (Mode::Stuck, direction));
        assert!(first.time < 1e-12, "{}", first.time);
        assert!(sim.final_state()[0] * u0 > 0.0);
        assert_eq!(sim.final_mode, direction);
    }
}

#[test]
fn breakpoint_breakaway_and_reversal() {
    // Held in the band, then a step of u beyond μr at a breakpoint breaks the motor away at
    // exactly that time; a negative step later reverses it.
    let p = nominal();
    let o = HybridOptions {
        breakpoints: vec![1.0, 2.0],
        ..HybridOptions::default()
    };
    let u = |t: f64| {
        if t < 1.0 {
            0.4
        } else if t < 2.0 {
            1.5
        } else {
            -3.0
        }
    };
    let sim = simulate(&p, &[0.0; 4], 0.0, 3.0, u, &o).expect("simulate");
    println!("step switches: {:?}", switches(&sim));
    assert_eq!(sim.initial_mode, Mode::Stuck);
    let first = switches(&sim)[0];
    assert_eq!(
        (first.time, first.from, first.to),
        (1.0, Mode::Stuck, Mode::SlidingForward)
    );
    let reversal = switches(&sim)
        .into_iter()
        .find(|s| s.to == Mode::SlidingBackward)
        .expect("reversal");
    assert_eq!(reversal.from, Mode::SlidingForward);
    assert!(reversal.time > 2.0);
}

#[test]
fn chattering_budget_is_a_typed_error() {
    let p = coulomb_oscillator_parameters(0.02);
    let o = HybridOptions {
        event_window: 100.0,
        max_events_per_window: 3,
        ..HybridOptions::default()
    };
    match simulate(&p, &[1.0, 0.0, 5.0, 0.0], 0.0, 10.0, |_| 0.0, &o) {
        Err(HybridError::Chattering { events, .. }) => assert_eq!(events, 4),
        other => panic!("expected chattering, got {other:?}"),
    }
}

#[test]
fn bad_inputs_are_errors() {
    let p = nominal();
    let o = HybridOptions::default();
    let x0 = [0.0; 4];
    let zero = |_: f64| 0.0;
    let mut bad = p.clone();
    bad[0] = f64::NAN;
    assert!(matches!(
        simulate(&bad, &x0, 0.0, 1.0, zero, &o),
        Err(HybridError::InvalidParameter { index: 0, .. })
    ));
    let mut bad = p.clone();
    bad[4] = 0.0;
    assert!(matches!(
        simulate(&bad, &x0, 0.0, 1.0, zero, &o),
        Err(HybridError::InvalidParameter { index: 4, .. })
    ));
    let mut bad = p.clone();
    bad[1] = -0.1;
    assert!(matches!(
        simulate(&bad, &x0, 0.0, 1.0, zero, &o),
        Err(HybridError::InvalidParameter { index: 1, .. })
    ));
    let mut bad = p.clone();
    bad[4] = 1e-320; // 1/Jm overflows: an error, not a panic
    assert!(simulate(&bad, &[0.0, 1.0, 0.0, 0.0], 0.0, 1.0, zero, &o).is_err());
    assert!(matches!(
        simulate(&p[..7], &x0, 0.0, 1.0, zero, &o),
        Err(HybridError::DimensionMismatch {
            expected: 8,
            found: 7,
            ..
        })
    ));
    assert!(matches!(
        simulate(&p, &x0[..3], 0.0, 1.0, zero, &o),
        Err(HybridError::DimensionMismatch { expected: 4, .. })
    ));
    assert_eq!(
        simulate(&p, &[0.0, f64::INFINITY, 0.0, 0.0], 0.0, 1.0, zero, &o).err(),
        Some(HybridError::NonFiniteInitialState)
    );
    for (a, b) in [
        (1.0, 1.0),
        (1.0, 0.0),
        (f64::NAN, 1.0),
        (0.0, f64::INFINITY),
    ] {
        assert!(
            matches!(
                simulate(&p, &x0, a, b, zero, &o),
                Err(HybridError::InvalidInterval { .. })
            ),
            "({a}, {b})"
        );
    }
    // too short to resolve
    assert!(matches!(
        simulate(&p, &x0, 1.0, 1.0 + 2e-16, zero, &o),
        Err(HybridError::InvalidInterval { .. })
    ));
    for bad_options in [
        HybridOptions {
            event_window: 0.0,
            ..o.clone()
        },
        HybridOptions {
            max_events_per_window: 0,
            ..o.clone()
        },
        HybridOptions {
            breakpoints: vec![f64::NAN],
            ..o.clone()
        },
    ] {
        assert!(matches!(
            simulate(&p, &x0, 0.0, 1.0, zero, &bad_options),
            Err(HybridError::InvalidOption { .. })
        ));
    }
    let bad_rtol = HybridOptions {
        integrator: IntegratorOptions {
            rtol: -1.0,
            ..IntegratorOptions::default()
        },
        ..o.clone()
    };
    assert!(matches!(
        simulate(&p, &x0, 0.0, 1.0, zero, &bad_rtol),
        Err(HybridError::Integration(
            IntegrationError::InvalidOption { .. }
        ))
    ));
    // a control that turns NaN
    match simulate(
        &p,
        &x0,
        0.0,
        1.0,
        |t| if t > 0.5 { f64::NAN } else { 2.0 },
        &o,
    ) {
        Err(HybridError::NonFiniteControl { time }) => assert!(time > 0.5, "{time}"),
        other => panic!("expected NonFiniteControl, got {other:?}"),
    }
    assert!(matches!(
        simulate(&p, &x0, 0.0, 1.0, |_| f64::NAN, &o),
        Err(HybridError::NonFiniteControl { time: 0.0 })
    ));
    // a step budget that runs out
    let few = HybridOptions {
        integrator: IntegratorOptions {
            max_steps: 10,
            ..IntegratorOptions::default()
        },
        ..o.clone()
    };
    assert!(matches!(
        simulate(&p, &[0.0, 5.0, 0.0, 0.0], 0.0, 10.0, zero, &few),
        Err(HybridError::Integration(
            IntegrationError::TooManySteps { .. }
        ))
    ));
}

#[test]
fn any_parameters_run() {
    // a sweep over the stiffness and the friction, with a pulse then u = 0
    let o = HybridOptions {
        breakpoints: vec![0.5],
        ..HybridOptions::default()
    };
    let link = FlexibleLink::default();
    for c in [0.5, 1.0, 3.0, 5.0, 9.0, 100.0] {
        for mu_r in [0.0, 0.1, 0.5, 2.0] {
            for m in [0.01, 0.3, 10.0] {
                let p = link
                    .parameters_with(&[("c", c), ("mu_r", mu_r), ("m", m)])
                    .expect("names");
                let sim = simulate(
                    &p,
                    &[0.0; 4],
                    0.0,
                    7.0,
                    |t| if t < 0.5 { 2.5 } else { 0.0 },
                    &o,
                )
                .unwrap_or_else(|e| panic!("c = {c}, μr = {mu_r}, m = {m}: {e}"));
                let peak = peak_residual_vibration(&sim.trajectory, 2.0, c);
                assert!(peak.is_finite());
                let (_, increase, _) = energy_check_after(&sim, &p, 0.5);
                assert!(
                    increase < 1e-8,
                    "c = {c}, μr = {mu_r}, m = {m}: {increase:e}"
                );
            }
        }
    }
}

/// Largest relative energy increase after `t_from` (u = 0 there).
fn energy_check_after(sim: &Simulation, p: &[f64], t_from: f64) -> (f64, f64, f64) {
    let link = FlexibleLink::default();
    let mut previous = f64::NAN;
    let mut e_ref = 0.0_f64;
    let mut max_increase = 0.0_f64;
    for (t, x) in sim.trajectory.times.iter().zip(&sim.trajectory.states) {
        if *t < t_from {
            continue;
        }
        let e = link.energy(x.as_slice(), p);
        if previous.is_nan() {
            e_ref = e.max(1e-300);
        } else {
            max_increase = max_increase.max(e - previous);
        }
        previous = e;
    }
    (e_ref, max_increase / e_ref, 0.0)
}
