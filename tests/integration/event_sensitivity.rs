//! Forward sensitivities of the event-driven stick–slip plant against central finite
//! differences of the event-driven flow itself (`friction::simulate` of the flexible link at
//! rtol = atol = 1e-12),
//! across each kind of switch: a stick, a breakaway, a direct reversal, none, and a chain.
//!
//! Each case also computes what `S(t_end)` would be with `S` continuous across the switches
//! (the jumps replaced by the identity), to show that the saltation term matters where it
//! should (stick, reversal) and vanishes where the vector field is continuous (breakaway).

use desens::cases::flexible_link::{FlexibleLink, PARAMETER_NAMES};
use desens::friction::FrictionPlant;
use desens::friction::{self, Mode};
use desens::hybrid::{Cause, HybridError, HybridOptions, HybridSensitivity, HybridSimulation};
use desens::integrate::{IntegratorOptions, Method};
use nalgebra::DVector;

type EventSensitivity = HybridSensitivity<Mode>;

/// What kind of switch an event is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum EventKind {
    Stick,
    Reversal,
    Breakaway,
    Breakpoint,
}

fn kind(cause: Cause, from: Mode, to: Mode) -> EventKind {
    match (cause, from, to) {
        (Cause::Breakpoint, _, _) => EventKind::Breakpoint,
        (_, Mode::Stuck, _) => EventKind::Breakaway,
        (_, _, Mode::Stuck) => EventKind::Stick,
        _ => EventKind::Reversal,
    }
}

/// The link's event sensitivities under the control `u(t)`.
fn sensitivities(
    p: &[f64],
    x0: &[f64],
    t_start: f64,
    t_end: f64,
    control: impl Fn(f64) -> f64,
    wrt: &[usize],
    options: &HybridOptions,
) -> Result<EventSensitivity, HybridError> {
    let link = FlexibleLink::default();
    let feed = |t: f64, u: &mut [f64]| u[0] = control(t);
    friction::sensitivities(&link, p, x0, t_start, t_end, feed, wrt, options)
}

/// The link on the event-driven plant under the control `u(t)`.
fn simulate_link(
    p: &[f64],
    x0: &[f64],
    t_end: f64,
    control: fn(f64) -> f64,
    options: &HybridOptions,
) -> HybridSimulation<Mode> {
    let feed = |t: f64, u: &mut [f64]| u[0] = control(t);
    friction::simulate(&FlexibleLink::default(), p, x0, 0.0, t_end, feed, options)
        .expect("simulate")
}

/// Tolerance of the comparisons with finite differences (relative, max-norm per column).
const TOLERANCE: f64 = 1e-5;

fn options(breakpoints: &[f64]) -> HybridOptions {
    HybridOptions {
        integrator: IntegratorOptions {
            rtol: 1e-12,
            atol: 1e-12,
            ..IntegratorOptions::default()
        },
        breakpoints: breakpoints.to_vec(),
        ..HybridOptions::default()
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
    let result = sensitivities(&p, &case.x0, 0.0, case.t_end, case.control, &case.wrt, &o)
        .expect("sensitivities");
    let name = case.name;
    let kinds: Vec<EventKind> = result
        .events
        .iter()
        .map(|e| kind(e.cause, e.from, e.to))
        .collect();
    assert_eq!(
        kinds, case.kinds,
        "{name}: {:?}",
        result.simulation.transitions
    );
    assert_eq!(result.events.len(), result.simulation.switches().count());
    // the variational integration reproduces the simulator's state
    let state_error = relative(&result.simulation.final_state(), &result.final_state);
    assert!(state_error < 1e-9, "{name}: state {state_error:e}");

    let simulate = |p: &[f64], x0: &[f64]| simulate_link(p, x0, case.t_end, case.control, &o);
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
        assert_eq!(sp.switches().count(), result.events.len(), "{name}: η{i}+");
        assert_eq!(sm.switches().count(), result.events.len(), "{name}: η{i}-");
        let fd = (sp.final_state() - sm.final_state()) / (2.0 * h);
        let ad = result.sensitivity.column(j).into_owned();
        parameter_errors.push(relative(&fd, &ad));
        without_jump_errors.push(relative(&fd, &without.column(j).into_owned()));
        for ((a, b), e) in sp.switches().zip(sm.switches()).zip(&result.events) {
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
            .switches()
            .map(|s| (s.time, s.from, s.to))
            .collect::<Vec<_>>()
    );
    for e in &result.events {
        let jump = (&e.sensitivity_after - &e.sensitivity_before).amax();
        println!(
            "  {:?} at {:.6}: rate {:?}, g(x⁻) = {:.1e}, |S⁺ - S⁻|∞ = {jump:.3e} (|S⁻|∞ = {:.3e}), ∂τ/∂η = {:?}",
            kind(e.cause, e.from, e.to),
            e.time,
            e.rate,
            e.guard_value,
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
        let o = HybridOptions {
            integrator: IntegratorOptions {
                method,
                rtol: 1e-10,
                atol: 1e-10,
                ..IntegratorOptions::default()
            },
            ..HybridOptions::default()
        };
        let other = sensitivities(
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
    let run =
        |p: &[f64], x0: &[f64], wrt: &[usize]| sensitivities(p, x0, 0.0, 1.0, |_| 1.0, wrt, &o);
    for wrt in [&[8][..], &[0, 0], &[1, 3, 1]] {
        assert!(
            matches!(
                run(&p, &[0.0; 4], wrt),
                Err(HybridError::InvalidParameterIndex { .. })
            ),
            "{wrt:?}"
        );
    }
    assert!(matches!(
        run(&p[..7], &[0.0; 4], &[0]),
        Err(HybridError::DimensionMismatch { .. })
    ));
    assert!(matches!(
        run(&p, &[0.0; 3], &[0]),
        Err(HybridError::DimensionMismatch { .. })
    ));
    let mut bad = p.clone();
    bad[0] = -1.0;
    assert!(matches!(
        run(&bad, &[0.0; 4], &[0]),
        Err(HybridError::InvalidParameter { index: 0, .. })
    ));
    assert_eq!(
        run(&p, &[f64::NAN, 0.0, 0.0, 0.0], &[0]).err(),
        Some(HybridError::NonFiniteInitialState)
    );
    assert!(matches!(
        sensitivities(&p, &[0.0; 4], 1.0, 0.0, |_| 1.0, &[0], &o),
        Err(HybridError::InvalidInterval { .. })
    ));
    assert!(matches!(
        sensitivities(
            &p,
            &[0.0; 4],
            0.0,
            1.0,
            |t| if t > 0.5 { f64::NAN } else { 1.0 },
            &[0],
            &o
        ),
        Err(HybridError::NonFiniteControl { .. })
    ));
    // no parameters: only Φ
    let r = run(&p, &[0.0, 1.0, 0.0, 0.0], &[]).expect("Φ only");
    assert_eq!(r.sensitivity.shape(), (4, 0));
    assert_eq!(r.transition.shape(), (4, 4));
}

// ---------------------------------------------------------------------------------------------
// The generic hybrid layer on the cart of `cases::cart_friction`, through the public API only:
// `friction::{simulate, sensitivities}` and a user `HybridPlant`.
// ---------------------------------------------------------------------------------------------

mod cart {
    use desens::cases::cart_friction::CartFriction;
    use desens::friction::{self, FrictionPlant, Mode};
    use desens::hybrid::{self, HybridError, HybridOptions, HybridPlant};
    use desens::integrate::IntegratorOptions;
    use desens::plant::Scalar;
    use nalgebra::DVector;

    fn tight(breakpoints: &[f64]) -> HybridOptions {
        HybridOptions {
            integrator: IntegratorOptions {
                rtol: 1e-12,
                atol: 1e-12,
                ..IntegratorOptions::default()
            },
            breakpoints: breakpoints.to_vec(),
            ..HybridOptions::default()
        }
    }

    /// The cart with stiction `fs` (Coulomb 0.4).
    fn cart(fs: f64) -> (CartFriction, Vec<f64>) {
        let cart = CartFriction {
            stiction: fs,
            ..CartFriction::default()
        };
        let p = cart.nominal_parameters();
        (cart, p)
    }

    /// The cart with the input power `u v_c` as a user power term (a second work output).
    #[derive(Clone)]
    struct PoweredCart(CartFriction);

    impl FrictionPlant for PoweredCart {
        fn state_names(&self) -> Vec<String> {
            self.0.state_names()
        }
        fn control_names(&self) -> Vec<String> {
            self.0.control_names()
        }
        fn parameter_names(&self) -> Vec<String> {
            self.0.parameter_names()
        }
        fn nominal_parameters(&self) -> Vec<f64> {
            self.0.nominal_parameters()
        }
        fn dynamics<T: Scalar>(&self, t: f64, x: &[T], u: &[T], p: &[T], f: T, dx: &mut [T]) {
            self.0.dynamics(t, x, u, p, f, dx)
        }
        fn running_cost<T: Scalar>(&self, t: f64, x: &[T], u: &[T]) -> T {
            self.0.running_cost(t, x, u)
        }
        fn slip_velocity(&self) -> usize {
            1
        }
        fn coulomb<T: Scalar>(&self, p: &[T]) -> T {
            self.0.coulomb(p)
        }
        fn stiction<T: Scalar>(&self, p: &[T]) -> T {
            self.0.stiction(p)
        }
        fn power_terms(&self) -> usize {
            1
        }
        fn power<T: Scalar>(&self, _t: f64, x: &[T], u: &[T], _p: &[T], _f: T, out: &mut [T]) {
            out[0] = u[0] * x[1];
        }
    }

    /// Kinetic and spring energy `M v_c²/2 + m v_p²/2 + k (x_c − x_p)²/2`.
    fn energy(x: &DVector<f64>, p: &[f64]) -> f64 {
        let (k, big_m, m) = (p[0], p[1], p[2]);
        0.5 * big_m * x[1] * x[1] + 0.5 * m * x[3] * x[3] + 0.5 * k * (x[0] - x[2]).powi(2)
    }

    #[test]
    fn cart_energy_balance_through_stick_slip() {
        // A push, a pull, then u = 0: slides, reversals and sticks, with Fs > Fc and Fs = Fc.
        for fs in [0.4, 0.6] {
            let (c, p) = cart(fs);
            let plant = PoweredCart(c);
            let u = |t: f64, u: &mut [f64]| {
                u[0] = if t < 1.0 {
                    1.5 * (3.0 * t).sin()
                } else if t < 2.0 {
                    -0.9
                } else {
                    0.0
                }
            };
            let sim = friction::simulate(&plant, &p, &[0.0; 4], 0.0, 12.0, u, &tight(&[1.0, 2.0]))
                .expect("simulate");
            let switches: Vec<_> = sim.switches().collect();
            assert!(switches.len() >= 3, "Fs = {fs}: {switches:?}");
            assert!(switches.iter().any(|s| s.to == Mode::Stuck));
            assert_eq!(sim.outputs.states[0].len(), 2);
            let mut max_imbalance = 0.0_f64;
            let mut scale = 0.0_f64;
            for (x, w) in sim.trajectory.states.iter().zip(&sim.outputs.states) {
                // E(t) − E(0) = W_in − W_f
                let e = energy(x, &p);
                scale = scale.max(e).max(w[1].abs());
                max_imbalance = max_imbalance.max((e - (w[1] - w[0])).abs());
            }
            let w = sim.outputs.last_state().expect("outputs");
            println!(
                "cart Fs = {fs}: {} switches, W_in = {:.6}, W_f = {:.6}, max |E − W_in + W_f| / scale = {:e}",
                switches.len(),
                w[1],
                w[0],
                max_imbalance / scale
            );
            assert!(w[0] > 0.0, "friction dissipates");
            assert!(max_imbalance / scale < 1e-9, "{:e}", max_imbalance / scale);
        }
    }

    #[test]
    fn a_stuck_cart_inside_the_stiction_band_holds_exactly() {
        // Fs = 0.6 > Fc = 0.4; u = 0.3 and the payload swinging with |u + k x_p| ≤ 0.5 < Fs.
        let (c, p) = cart(0.6);
        let x0 = [0.0, 0.0, 0.1, 0.0];
        let sim = friction::simulate(&c, &p, &x0, 0.0, 5.0, |_, u| u[0] = 0.3, &tight(&[]))
            .expect("simulate");
        assert_eq!(sim.initial_mode, Mode::Stuck);
        assert_eq!(sim.switches().count(), 0);
        let omega = (2.0_f64 / 0.5).sqrt();
        let mut max_error = 0.0_f64;
        for (t, x) in sim.trajectory.times.iter().zip(&sim.trajectory.states) {
            assert_eq!((x[0], x[1]), (0.0, 0.0), "the cart does not move");
            // the payload: m x_p'' = −k x_p, x_p = 0.1 cos ω t
            max_error = max_error.max((x[2] - 0.1 * (omega * t).cos()).abs());
        }
        println!("held cart: payload error {max_error:e}");
        assert!(max_error < 1e-9, "{max_error:e}");
        // no friction work while stuck
        assert_eq!(sim.outputs.last_state().expect("work")[0], 0.0);
        // The same drive with Fs = Fc = 0.4 breaks away when u + k x_p first exceeds 0.4.
        let (c, p) = cart(0.4);
        let sim = friction::simulate(&c, &p, &x0, 0.0, 5.0, |_, u| u[0] = 0.3, &tight(&[]))
            .expect("simulate");
        assert_eq!(sim.initial_mode, Mode::SlidingForward); // F_h = 0.5 > 0.4 at once
    }

    #[test]
    fn breakaway_needs_stiction_and_then_slides_on_coulomb() {
        // u = α t from rest: stuck until u = Fs, then the acceleration jumps to (Fs − Fc)/M.
        let alpha = 0.5;
        for fs in [0.4, 0.6, 0.8] {
            let (c, p) = cart(fs);
            let sim = friction::simulate(
                &c,
                &p,
                &[0.0; 4],
                0.0,
                2.5,
                |t, u| u[0] = alpha * t,
                &tight(&[]),
            )
            .expect("simulate");
            let first = *sim.switches().next().expect("breakaway");
            assert_eq!((first.from, first.to), (Mode::Stuck, Mode::SlidingForward));
            let error = (first.time - fs / alpha).abs();
            // the derivative recorded just after the breakaway (the time appears twice)
            let k = sim
                .trajectory
                .times
                .iter()
                .rposition(|&t| t == first.time)
                .expect("recorded");
            let jump = sim.trajectory.derivatives[k][1];
            println!(
                "Fs = {fs}: breakaway at {} (error {error:e}), v_c' after = {jump:.12}",
                first.time
            );
            assert!(error < 1e-9, "{error:e}");
            assert!((jump - (fs - 0.4) / 1.0).abs() < 1e-9, "{jump}");
            for (t, x) in sim.trajectory.times.iter().zip(&sim.trajectory.states) {
                if *t < first.time {
                    assert_eq!(x.as_slice(), &[0.0; 4]);
                }
            }
        }
    }

    /// One sensitivity scenario on the cart: `S` against central differences of the simulator.
    struct Scenario {
        name: &'static str,
        fs: f64,
        x0: [f64; 4],
        t_end: f64,
        control: fn(f64) -> f64,
        breakpoints: Vec<f64>,
        /// The expected mode changes.
        switches: Vec<(Mode, Mode)>,
        wrt: Vec<usize>,
        /// Whether dropping the jumps must be measurably wrong.
        jumps_matter: bool,
    }

    fn check(s: &Scenario) {
        let (c, p) = cart(s.fs);
        let o = tight(&s.breakpoints);
        let control = s.control;
        let u = |t: f64, u: &mut [f64]| u[0] = control(t);
        let r = friction::sensitivities(&c, &p, &s.x0, 0.0, s.t_end, u, &s.wrt, &o)
            .expect("sensitivities");
        let found: Vec<(Mode, Mode)> = r.simulation.switches().map(|t| (t.from, t.to)).collect();
        assert_eq!(found, s.switches, "{}", s.name);
        let state_error = (r.simulation.final_state() - &r.final_state).amax();
        assert!(state_error < 1e-9, "{}: state {state_error:e}", s.name);
        let without = r.sensitivity_without_jumps();
        let mut worst = 0.0_f64;
        let mut worst_without = 0.0_f64;
        let mut worst_time = 0.0_f64;
        for (j, &i) in s.wrt.iter().enumerate() {
            let h = 1e-5 * p[i];
            let (mut plus, mut minus) = (p.clone(), p.clone());
            plus[i] += h;
            minus[i] -= h;
            let run = |q: &[f64]| {
                friction::simulate(&c, q, &s.x0, 0.0, s.t_end, u, &o).expect("simulate")
            };
            let (a, b) = (run(&plus), run(&minus));
            let fd = (a.final_state() - b.final_state()) / (2.0 * h);
            let ad = r.sensitivity.column(j).into_owned();
            let error = (&fd - &ad).amax() / fd.amax();
            let error_without = (&fd - without.column(j)).amax() / fd.amax();
            // ∂τ/∂η of every state event
            for ((ea, eb), e) in a.switches().zip(b.switches()).zip(&r.events) {
                let fd_tau = (ea.time - eb.time) / (2.0 * h);
                worst_time =
                    worst_time.max((fd_tau - e.time_sensitivity[j]).abs() / fd_tau.abs().max(1.0));
            }
            println!(
                "{} η{i}: |FD − S| / |FD| = {error:.2e}, without jumps {error_without:.2e}",
                s.name
            );
            worst = worst.max(error);
            worst_without = worst_without.max(error_without);
        }
        println!("{}: worst ∂τ/∂η error {worst_time:.2e}", s.name);
        assert!(worst < 1e-5, "{}: {worst:e}", s.name);
        assert!(worst_time < 1e-5, "{}: {worst_time:e}", s.name);
        if s.jumps_matter {
            assert!(worst_without > 1e-2, "{}: {worst_without:e}", s.name);
        }
    }

    #[test]
    fn cart_sensitivities_through_a_stick() {
        // A push that ends at 1 s; the cart coasts to a stop and sticks, the payload swings.
        check(&Scenario {
            name: "stick",
            fs: 0.6,
            x0: [0.0, 0.8, 0.0, 0.8],
            t_end: 3.0,
            control: |_| 0.0,
            breakpoints: vec![],
            switches: vec![(Mode::SlidingForward, Mode::Stuck)],
            wrt: vec![0, 1, 2, 3],
            jumps_matter: true,
        });
    }

    #[test]
    fn cart_sensitivities_through_a_breakaway() {
        // Stuck from rest under a ramp, breaks away when u = Fs (Fs > Fc): ∂τ/∂Fs = 1/α.
        check(&Scenario {
            name: "breakaway",
            fs: 0.6,
            x0: [0.0; 4],
            t_end: 2.0,
            control: |t| 0.5 * t,
            breakpoints: vec![],
            switches: vec![(Mode::Stuck, Mode::SlidingForward)],
            wrt: vec![0, 1, 3, 4],
            jumps_matter: true,
        });
    }

    #[test]
    fn cart_sensitivities_through_a_reversal() {
        // Sliding forward against a strong pull: w reaches 0 with |F_h| > Fs and reverses.
        check(&Scenario {
            name: "reversal",
            fs: 0.5,
            x0: [0.0, 0.6, 0.0, 0.0],
            t_end: 1.2,
            control: |_| -1.5,
            breakpoints: vec![],
            switches: vec![(Mode::SlidingForward, Mode::SlidingBackward)],
            wrt: vec![0, 1, 2, 3],
            jumps_matter: true,
        });
    }

    #[test]
    fn cart_bad_input_is_a_typed_error() {
        let (c, p) = cart(0.6);
        let o = tight(&[]);
        let zero = |_: f64, u: &mut [f64]| u[0] = 0.0;
        let sim = |p: &[f64], x0: &[f64], o: &HybridOptions| {
            friction::simulate(&c, p, x0, 0.0, 3.0, zero, o)
        };
        // chattering: a coasting cart with two events in a window that allows one
        let few = HybridOptions {
            event_window: 100.0,
            max_events_per_window: 1,
            ..o.clone()
        };
        let x0 = [0.0, 0.8, 0.0, 0.8];
        let strong = |t: f64, u: &mut [f64]| u[0] = if t < 1.0 { -1.5 } else { 1.5 };
        match friction::simulate(
            &c,
            &p,
            &x0,
            0.0,
            3.0,
            strong,
            &HybridOptions {
                breakpoints: vec![1.0],
                ..few
            },
        ) {
            Err(HybridError::Chattering { events, .. }) => assert_eq!(events, 2),
            other => panic!("expected chattering, got {other:?}"),
        }
        for bad in [
            HybridOptions {
                event_window: f64::NAN,
                ..o.clone()
            },
            HybridOptions {
                max_events_per_window: 0,
                ..o.clone()
            },
            HybridOptions {
                max_mode_changes: 0,
                ..o.clone()
            },
            HybridOptions {
                breakpoints: vec![f64::INFINITY],
                ..o.clone()
            },
        ] {
            assert!(matches!(
                sim(&p, &x0, &bad),
                Err(HybridError::InvalidOption { .. })
            ));
        }
        assert_eq!(
            sim(&p, &[f64::NAN, 0.0, 0.0, 0.0], &o).err(),
            Some(HybridError::NonFiniteInitialState)
        );
        let mut nan = p.clone();
        nan[0] = f64::NAN;
        assert!(matches!(
            sim(&nan, &x0, &o),
            Err(HybridError::InvalidParameter { index: 0, .. })
        ));
        // stiction below Coulomb
        let mut low = p.clone();
        low[4] = 0.2;
        assert!(matches!(
            sim(&low, &x0, &o),
            Err(HybridError::InvalidFriction { .. })
        ));
        assert!(matches!(
            sim(&p[..4], &x0, &o),
            Err(HybridError::DimensionMismatch {
                expected: 5,
                found: 4,
                ..
            })
        ));
        assert!(matches!(
            friction::simulate(&c, &p, &x0, 1.0, 1.0, zero, &o),
            Err(HybridError::InvalidInterval { .. })
        ));
        match friction::simulate(
            &c,
            &p,
            &x0,
            0.0,
            2.0,
            |t, u| u[0] = if t > 0.5 { f64::NAN } else { 0.0 },
            &o,
        ) {
            Err(HybridError::NonFiniteControl { time }) => assert!(time > 0.5),
            other => panic!("expected NonFiniteControl, got {other:?}"),
        }
        assert!(matches!(
            friction::sensitivities(&c, &p, &x0, 0.0, 1.0, zero, &[5], &o),
            Err(HybridError::InvalidParameterIndex { index: 5, .. })
        ));
        assert!(matches!(
            friction::sensitivities(&c, &p, &x0, 0.0, 1.0, zero, &[0, 0], &o),
            Err(HybridError::InvalidParameterIndex { index: 0, .. })
        ));
        assert!(matches!(
            friction::apply_plan(&c, &p, &x0, 0.0, 2.0, 1.0, zero, &o),
            Err(HybridError::InvalidInterval { .. })
        ));
    }

    #[test]
    fn apply_plan_cuts_the_control_at_tf() {
        // The closure would keep pushing, but u = 0 after tf: the cart stops and sticks.
        let (c, p) = cart(0.4);
        let sim = friction::apply_plan(
            &c,
            &p,
            &[0.0; 4],
            0.0,
            1.0,
            8.0,
            |_, u| u[0] = 1.0,
            &tight(&[]),
        )
        .expect("simulate");
        assert_eq!(sim.initial_mode, Mode::SlidingForward);
        assert_eq!(sim.final_mode, Mode::Stuck);
        assert!(sim.switches().all(|s| s.time > 1.0));
        let x = sim.final_state();
        assert_eq!(x[1], 0.0);
    }

    /// A bouncing ball as a user hybrid plant: one mode, guard `h`, reset `h⁺ = 0, v⁺ = −e v⁻` with
    /// `e` a parameter (so `R_η ≠ 0`), `p = [g, e]`. With `bad_rule` the mode rule sends the
    /// ball into a mode whose guard is violated, forever.
    struct Ball {
        bad_rule: bool,
    }

    #[derive(Clone, Copy, Debug, PartialEq, Eq)]
    enum Flight {
        Up,
        Nowhere,
    }

    impl HybridPlant for Ball {
        type Mode = Flight;
        fn states(&self) -> usize {
            2
        }
        fn controls(&self) -> usize {
            1
        }
        fn parameters(&self) -> usize {
            2
        }
        fn guards(&self) -> usize {
            1
        }
        fn field<T: Scalar>(&self, _m: Flight, _t: f64, x: &[T], _u: &[T], p: &[T], dx: &mut [T]) {
            dx[0] = x[1];
            dx[1] = -p[0];
        }
        fn guard<T: Scalar>(&self, m: Flight, _t: f64, x: &[T], _u: &[T], _p: &[T], g: &mut [T]) {
            g[0] = match m {
                Flight::Up => x[0],
                Flight::Nowhere => T::from(-1.0),
            };
        }
        fn reset<T: Scalar>(
            &self,
            _f: Flight,
            _to: Flight,
            _t: f64,
            x: &[T],
            p: &[T],
            out: &mut [T],
        ) {
            out[0] = T::from(0.0);
            out[1] = -(p[1] * x[1]);
        }
        fn next_mode(
            &self,
            _from: Flight,
            _g: usize,
            _t: f64,
            _x: &[f64],
            _u: &[f64],
            _p: &[f64],
        ) -> Flight {
            if self.bad_rule {
                Flight::Nowhere
            } else {
                Flight::Up
            }
        }
        fn classify(
            &self,
            _c: Option<Flight>,
            _t: f64,
            _x: &[f64],
            _u: &[f64],
            _p: &[f64],
        ) -> Flight {
            Flight::Up
        }
    }

    #[test]
    fn bouncing_ball_sensitivities_match_the_closed_form() {
        let (g, e, h0) = (9.81_f64, 0.8_f64, 1.0_f64);
        let p = [g, e];
        let tau = (2.0 * h0 / g).sqrt();
        let t_end = 1.3 * tau; // after the first bounce, before the second
        let r = hybrid::sensitivities(
            &Ball { bad_rule: false },
            &p,
            &[h0, 0.0],
            0.0,
            t_end,
            |_, u: &mut [f64]| u[0] = 0.0,
            &[0, 1],
            &tight(&[]),
        )
        .expect("sensitivities");
        assert_eq!(r.events.len(), 1);
        assert!(r.simulation.transitions[0].jumped);
        // closed form: h(T) = e g τ (T − τ) − g (T − τ)²/2 with τ = √(2 h0 / g)
        let height = |g: f64, e: f64, h0: f64| {
            let tau = (2.0 * h0 / g).sqrt();
            let d = t_end - tau;
            e * g * tau * d - 0.5 * g * d * d
        };
        let step = 1e-6;
        let fd = [
            (height(g + step, e, h0) - height(g - step, e, h0)) / (2.0 * step),
            (height(g, e + step, h0) - height(g, e - step, h0)) / (2.0 * step),
        ];
        let fd_h0 = (height(g, e, h0 + step) - height(g, e, h0 - step)) / (2.0 * step);
        println!(
            "ball: ∂h/∂(g, e) = {:?} vs {fd:?}; ∂h/∂h0 = {} vs {fd_h0}; ∂τ/∂g = {} vs {}",
            r.sensitivity.row(0),
            r.transition[(0, 0)],
            r.events[0].time_sensitivity[0],
            -tau / (2.0 * g)
        );
        for (j, &fd_j) in fd.iter().enumerate() {
            assert!((r.sensitivity[(0, j)] - fd_j).abs() < 1e-7 * fd_j.abs().max(1.0));
        }
        assert!((r.transition[(0, 0)] - fd_h0).abs() < 1e-7);
        assert!((r.events[0].time_sensitivity[0] + tau / (2.0 * g)).abs() < 1e-8);
        // without the jump (S continuous, no reset Jacobian) the answer is wrong
        assert!((r.sensitivity_without_jumps()[(0, 1)] - fd[1]).abs() > 0.1);
    }

    #[test]
    fn a_mode_rule_that_loops_is_a_typed_error() {
        let result = hybrid::simulate(
            &Ball { bad_rule: true },
            &[9.81, 0.8],
            &[1.0, 0.0],
            0.0,
            1.0,
            |_, u: &mut [f64]| u[0] = 0.0,
            &HybridOptions::default(),
        );
        match result {
            Err(HybridError::ModeLoop { time, changes }) => {
                assert_eq!(changes, 8);
                assert!((time - (2.0_f64 / 9.81).sqrt()).abs() < 1e-8, "{time}");
            }
            other => panic!("expected ModeLoop, got {other:?}"),
        }
    }
}
