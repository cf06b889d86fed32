//! Forward sensitivities of the event-driven stick–slip plant against central finite
//! differences of the event-driven flow itself (`stick_slip::simulate` at rtol = atol = 1e-12),
//! across each kind of switch: a stick, a breakaway, a direct reversal, none, and a chain.
//!
//! Each case also computes what `S(t_end)` would be with `S` continuous across the switches
//! (the jumps replaced by the identity), to show that the saltation term matters where it
//! should (stick, reversal) and vanishes where the vector field is continuous (breakaway).

use desens::cases::event_sensitivity::{self, EventKind, EventSensitivity};
use desens::cases::flexible_link::{FlexibleLink, PARAMETER_NAMES};
use desens::cases::stick_slip::{self, Mode, StickSlipError, StickSlipOptions};
use desens::integrate::{IntegratorOptions, Method};
use desens::plant::Plant;
use nalgebra::DVector;

/// Tolerance of the comparisons with finite differences (relative, max-norm per column).
const TOLERANCE: f64 = 1e-5;

fn options(breakpoints: &[f64]) -> StickSlipOptions {
    StickSlipOptions {
        integrator: IntegratorOptions {
            rtol: 1e-12,
            atol: 1e-12,
            ..IntegratorOptions::default()
        },
        breakpoints: breakpoints.to_vec(),
        ..StickSlipOptions::default()
    }
}

fn nominal() -> Vec<f64> {
    FlexibleLink::default().nominal_parameters()
}

/// One scenario of the real plant.
struct Case {
    name: &'static str,
    x0: [f64; 4],
    t_end: f64,
    control: fn(f64) -> f64,
    breakpoints: Vec<f64>,
    kinds: Vec<EventKind>,
    wrt: Vec<usize>,
    /// Initial-state components whose column of Φ is checked (a motor starting at rest in a
    /// sliding mode has only a one-sided derivative in θm').
    x0_columns: Vec<usize>,
}

/// The measured agreement of one case.
struct Measured {
    result: EventSensitivity,
    /// Per parameter: ‖FD − S‖∞ / ‖FD‖∞.
    parameter_errors: Vec<f64>,
    /// Per parameter: the same for S without the jumps.
    without_jump_errors: Vec<f64>,
    /// Largest |FD − ∂τ/∂η| / max(|FD|, 1) over the switches and parameters.
    time_error: f64,
    /// Largest ‖FD − Φ e_k‖∞ / ‖FD‖∞ over the checked columns.
    transition_error: f64,
}

fn relative(fd: &DVector<f64>, ad: &DVector<f64>) -> f64 {
    (fd - ad).amax() / fd.amax()
}

fn measure(case: &Case) -> Measured {
    let p = nominal();
    let o = options(&case.breakpoints);
    let result = event_sensitivity::sensitivities(
        &p,
        &case.x0,
        0.0,
        case.t_end,
        case.control,
        &case.wrt,
        &o,
    )
    .expect("sensitivities");
    let name = case.name;
    let kinds: Vec<EventKind> = result.events.iter().map(|e| e.kind).collect();
    assert_eq!(
        kinds, case.kinds,
        "{name}: {:?}",
        result.simulation.switches
    );
    assert_eq!(result.events.len(), result.simulation.switches.len());
    // the variational integration reproduces the simulator's state
    let state_error = relative(&result.simulation.final_state(), &result.final_state);
    assert!(state_error < 1e-9, "{name}: state {state_error:e}");

    let simulate = |p: &[f64], x0: &[f64]| {
        stick_slip::simulate(p, x0, 0.0, case.t_end, case.control, &o).expect("simulate")
    };
    let without = result.sensitivity_without_jumps();
    let mut parameter_errors = Vec::new();
    let mut without_jump_errors = Vec::new();
    let mut time_error = 0.0_f64;
    for (j, &i) in case.wrt.iter().enumerate() {
        let h = 1e-5 * p[i];
        let (mut plus, mut minus) = (p.clone(), p.clone());
        plus[i] += h;
        minus[i] -= h;
        let (sp, sm) = (simulate(&plus, &case.x0), simulate(&minus, &case.x0));
        assert_eq!(sp.switches.len(), result.events.len(), "{name}: η{i}+");
        assert_eq!(sm.switches.len(), result.events.len(), "{name}: η{i}-");
        let fd = (sp.final_state() - sm.final_state()) / (2.0 * h);
        let ad = result.sensitivity.column(j).into_owned();
        parameter_errors.push(relative(&fd, &ad));
        without_jump_errors.push(relative(&fd, &without.column(j).into_owned()));
        for ((a, b), e) in sp.switches.iter().zip(&sm.switches).zip(&result.events) {
            let fd_tau = (a.time - b.time) / (2.0 * h);
            time_error =
                time_error.max((fd_tau - e.time_sensitivity[j]).abs() / fd_tau.abs().max(1.0));
        }
    }
    let mut transition_error = 0.0_f64;
    for &k in &case.x0_columns {
        let h = 1e-5;
        let (mut plus, mut minus) = (case.x0, case.x0);
        plus[k] += h;
        minus[k] -= h;
        let fd =
            (simulate(&p, &plus).final_state() - simulate(&p, &minus).final_state()) / (2.0 * h);
        transition_error =
            transition_error.max(relative(&fd, &result.transition.column(k).into_owned()));
    }
    println!(
        "{name}: switches {:?}",
        result
            .simulation
            .switches
            .iter()
            .map(|s| (s.time, s.from, s.to))
            .collect::<Vec<_>>()
    );
    for e in &result.events {
        let jump = (&e.sensitivity_after - &e.sensitivity_before).amax();
        println!(
            "  {:?} at {:.6}: rate {:?}, g(x⁻) = {:.1e}, |S⁺ - S⁻|∞ = {jump:.3e} (|S⁻|∞ = {:.3e}), ∂τ/∂η = {:?}",
            e.kind,
            e.time,
            e.rate,
            e.switching_value,
            e.sensitivity_before.amax(),
            e.time_sensitivity.as_slice()
        );
    }
    for (j, &i) in case.wrt.iter().enumerate() {
        println!(
            "  ∂x/∂{} = {:?}: FD rel. error {:.2e}, without the jumps {:.2e}",
            PARAMETER_NAMES[i],
            result.sensitivity.column(j).as_slice(),
            parameter_errors[j],
            without_jump_errors[j]
        );
    }
    println!(
        "  ∂τ/∂η error {time_error:.2e}, Φ columns {:?} error {transition_error:.2e}, final state {state_error:.1e}",
        case.x0_columns
    );
    for &e in &parameter_errors {
        assert!(e < TOLERANCE, "{name}: {parameter_errors:?}");
    }
    assert!(time_error < TOLERANCE, "{name}: ∂τ/∂η {time_error:e}");
    assert!(
        transition_error < TOLERANCE,
        "{name}: Φ {transition_error:e}"
    );
    Measured {
        result,
        parameter_errors,
        without_jump_errors,
        time_error,
        transition_error,
    }
}

/// `[0, 1, 0, c]`: the direction in which a jump of θm'' moves the state's derivative.
fn motor_direction(c: f64) -> DVector<f64> {
    DVector::from_column_slice(&[0.0, 1.0, 0.0, c])
}

#[test]
fn stick_then_the_link_swings_on_the_held_motor() {
    // a voltage pulse, then u = 0: the motor slides forward, sticks at θm' = 0 (the link's
    // pull inside the band) and the link keeps swinging on it
    let m = measure(&Case {
        name: "(a) stick",
        x0: [0.0; 4],
        t_end: 1.25,
        control: |t| if t < 0.5 { 2.0 } else { 0.0 },
        breakpoints: vec![0.5],
        kinds: vec![EventKind::Stick],
        wrt: vec![0, 1],
        x0_columns: vec![0, 2, 3],
    });
    let r = &m.result;
    assert_eq!(r.simulation.final_mode, Mode::Stuck);
    let e = &r.events[0];
    assert_eq!((e.from, e.to), (Mode::SlidingForward, Mode::Stuck));
    // the closed form of the stick jump: S⁺ = S⁻ - [0, 1, 0, c] S⁻_θm', so S⁺_θm' = 0 exactly
    for j in 0..2 {
        let before = e.sensitivity_before.column(j).into_owned();
        let expected = &before - motor_direction(5.0) * before[1];
        let after = e.sensitivity_after.column(j).into_owned();
        assert!((&after - &expected).amax() < 1e-12 * before.amax());
        assert_eq!(after[1], 0.0);
        assert_eq!(r.sensitivity[(1, j)], 0.0);
    }
    assert!(e.sensitivity_before[(1, 0)].abs() > 0.1);
    // the jump matters: without it the sensitivities are off by far more than the tolerance
    for &w in &m.without_jump_errors {
        assert!(w > 1e3 * TOLERANCE, "{:?}", m.without_jump_errors);
    }
}

#[test]
fn stuck_motor_breaks_away_under_a_ramp() {
    // the link swings on a held motor (Γ(0) = 2) while the voltage ramps up: the net drive
    // u - Γ/(k n) crosses μr at a time that depends on c (through Γ) and on μr
    let m = measure(&Case {
        name: "(b) breakaway",
        x0: [0.0, 0.0, 2.0, 0.0],
        t_end: 1.0,
        control: |t| t,
        breakpoints: vec![],
        kinds: vec![EventKind::Breakaway],
        wrt: vec![0, 1],
        // θm' too: the held start absorbs a kick (Z(0) is the stick map)
        x0_columns: vec![0, 1, 2, 3],
    });
    let r = &m.result;
    assert_eq!(r.simulation.initial_mode, Mode::Stuck);
    let e = &r.events[0];
    assert_eq!((e.from, e.to), (Mode::Stuck, Mode::SlidingForward));
    // θm'' is continuous at a breakaway (zero on both sides), so S does not jump, but the
    // breakaway time moves with the parameters
    let jump = (&e.sensitivity_after - &e.sensitivity_before).amax();
    assert!(jump < 1e-11 * e.sensitivity_before.amax(), "{jump:e}");
    assert!(e.time_sensitivity.amin() > 1e-3, "{:?}", e.time_sensitivity);
    assert_eq!(e.sensitivity_before.row(1).amax(), 0.0);
    // the initial map: a kick of θm' at rest is given back by the link, ∂Γ'/∂θm'(0) = -c
    assert!((r.initial_map[(3, 1)] + 5.0).abs() < 1e-14);
    assert_eq!(r.initial_map[(1, 1)], 0.0);
}

#[test]
fn direct_reversal_through_zero_velocity() {
    // a fast forward slide against u = -1: at θm' = 0 the net drive is beyond -μr, so the
    // motor reverses at once
    let m = measure(&Case {
        name: "(c) reversal",
        x0: [0.0, 40.0, 0.0, 0.0],
        t_end: 1.0,
        control: |_| -1.0,
        breakpoints: vec![],
        kinds: vec![EventKind::Reversal],
        wrt: vec![0, 1],
        x0_columns: vec![0, 1, 2, 3],
    });
    let r = &m.result;
    let e = &r.events[0];
    assert_eq!(
        (e.from, e.to),
        (Mode::SlidingForward, Mode::SlidingBackward)
    );
    // the closed form of the reversal jump (s = +1, d = u - Γ/(k n) < -μr):
    // S⁺ = S⁻ + [0, 1, 0, c] 2 μr S⁻_θm' / (d - μr)
    let d = -1.0 - e.state_before[2] / (0.3 * 50.0);
    assert!(d < -0.5);
    for j in 0..2 {
        let before = e.sensitivity_before.column(j).into_owned();
        let expected = &before + motor_direction(5.0) * (2.0 * 0.5 * before[1] / (d - 0.5));
        let after = e.sensitivity_after.column(j).into_owned();
        assert!((&after - &expected).amax() < 1e-10 * before.amax());
    }
    for &w in &m.without_jump_errors {
        assert!(w > 1e3 * TOLERANCE, "{:?}", m.without_jump_errors);
    }
    // the implicit integrators give the same sensitivities (they use the AD Jacobian-vector
    // products of the augmented field)
    for method in [Method::Bdf, Method::Esdirk34] {
        let o = StickSlipOptions {
            integrator: IntegratorOptions {
                method,
                rtol: 1e-10,
                atol: 1e-10,
                ..IntegratorOptions::default()
            },
            ..StickSlipOptions::default()
        };
        let other = event_sensitivity::sensitivities(
            &nominal(),
            &[0.0, 40.0, 0.0, 0.0],
            0.0,
            1.0,
            |_| -1.0,
            &[0, 1],
            &o,
        )
        .expect("implicit");
        let difference = (&other.sensitivity - &r.sensitivity).amax() / r.sensitivity.amax();
        println!("  {method}: relative difference {difference:.1e}");
        assert!(difference < 1e-5, "{method}: {difference:e}");
    }
}

#[test]
fn pure_sliding_has_no_jumps() {
    let m = measure(&Case {
        name: "(d) no events",
        x0: [0.0, 2.0, 0.0, 0.0],
        t_end: 1.0,
        control: |_| 2.0,
        breakpoints: vec![],
        kinds: vec![],
        wrt: vec![0, 1],
        x0_columns: vec![0, 1, 2, 3],
    });
    assert_eq!(m.result.segments.len(), 1);
    assert_eq!(m.without_jump_errors, m.parameter_errors);
}

#[test]
fn chain_of_reversal_stick_and_breakaway_for_every_parameter() {
    let m = measure(&Case {
        name: "(e) chain",
        x0: [0.0, 10.0, 0.0, 0.0],
        t_end: 1.0,
        control: |_| -1.0,
        breakpoints: vec![],
        kinds: vec![EventKind::Reversal, EventKind::Stick, EventKind::Breakaway],
        wrt: (0..8).collect(),
        x0_columns: vec![0, 1, 2, 3],
    });
    assert!(m.time_error < TOLERANCE && m.transition_error < TOLERANCE);
    for &w in &m.without_jump_errors {
        assert!(w > 1e2 * TOLERANCE, "{:?}", m.without_jump_errors);
    }
}

#[test]
fn breakaway_at_a_step_of_the_control() {
    // held (net drive inside the band) until the voltage steps beyond the band at a
    // breakpoint: the switch is at a fixed time, so S is continuous there
    let m = measure(&Case {
        name: "(f) step",
        x0: [0.0, 0.0, 2.0, 0.0],
        t_end: 1.0,
        control: |t| if t < 0.3 { 0.3 } else { 1.5 },
        breakpoints: vec![0.3],
        kinds: vec![EventKind::Breakpoint],
        wrt: vec![0, 1],
        x0_columns: vec![0, 1, 2, 3],
    });
    let e = &m.result.events[0];
    assert_eq!(
        (e.time, e.from, e.to),
        (0.3, Mode::Stuck, Mode::SlidingForward)
    );
    assert_eq!(e.sensitivity_after, e.sensitivity_before);
    assert_eq!(e.time_sensitivity.amax(), 0.0);
}

#[test]
fn bad_input_is_a_typed_error() {
    let p = nominal();
    let o = options(&[]);
    let run = |p: &[f64], x0: &[f64], wrt: &[usize]| {
        event_sensitivity::sensitivities(p, x0, 0.0, 1.0, |_| 1.0, wrt, &o)
    };
    for wrt in [&[8][..], &[0, 0], &[1, 3, 1]] {
        assert!(
            matches!(
                run(&p, &[0.0; 4], wrt),
                Err(StickSlipError::InvalidOption { name: "wrt", .. })
            ),
            "{wrt:?}"
        );
    }
    assert!(matches!(
        run(&p[..7], &[0.0; 4], &[0]),
        Err(StickSlipError::DimensionMismatch { .. })
    ));
    assert!(matches!(
        run(&p, &[0.0; 3], &[0]),
        Err(StickSlipError::DimensionMismatch { .. })
    ));
    let mut bad = p.clone();
    bad[0] = -1.0;
    assert!(matches!(
        run(&bad, &[0.0; 4], &[0]),
        Err(StickSlipError::InvalidParameter { name: "c", .. })
    ));
    assert_eq!(
        run(&p, &[f64::NAN, 0.0, 0.0, 0.0], &[0]).err(),
        Some(StickSlipError::NonFiniteInitialState)
    );
    assert!(matches!(
        event_sensitivity::sensitivities(&p, &[0.0; 4], 1.0, 0.0, |_| 1.0, &[0], &o),
        Err(StickSlipError::InvalidInterval { .. })
    ));
    assert!(matches!(
        event_sensitivity::sensitivities(
            &p,
            &[0.0; 4],
            0.0,
            1.0,
            |t| if t > 0.5 { f64::NAN } else { 1.0 },
            &[0],
            &o
        ),
        Err(StickSlipError::NonFiniteControl { .. })
    ));
    // no parameters: only Φ
    let r = run(&p, &[0.0, 1.0, 0.0, 0.0], &[]).expect("Φ only");
    assert_eq!(r.sensitivity.shape(), (4, 0));
    assert_eq!(r.transition.shape(), (4, 4));
}
