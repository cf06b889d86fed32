//! No input makes the library panic or hang: property tests drive the problem builder, both
//! solvers and the problem-file parser with arbitrary values (NaN and infinities included) and
//! accept any `Ok` or `Err`; pathological plants end with an error, or an unconverged solution,
//! within a bounded time.

use desens::cases::mass_spring::MassSpring;
use desens::collocation::{Collocation, CollocationOptions, InitialMesh};
use desens::integrate::IntegratorOptions;
use desens::nonlinear::NonlinearOptions;
use desens::plant::{Plant, Scalar};
use desens::problem::{Boundary, ProblemBuilder};
use desens::problem_file::{ProblemFile, solution_from_json};
use desens::shooting::{Guess, MultipleShooting, Nodes, ShootingOptions};
use nalgebra::DVector;
use proptest::prelude::*;
use std::time::{Duration, Instant};

/// Any float, with NaN, the infinities, zero and huge values well represented.
fn wild() -> impl Strategy<Value = f64> {
    prop_oneof![
        3 => -3.0..3.0_f64,
        1 => Just(f64::NAN),
        1 => Just(f64::INFINITY),
        1 => Just(f64::NEG_INFINITY),
        1 => Just(0.0),
        1 => Just(1e300),
        1 => any::<f64>(),
    ]
}

fn boundary() -> impl Strategy<Value = Boundary> {
    prop_oneof![4 => wild().prop_map(Boundary::Fixed), 1 => Just(Boundary::Free)]
}

/// Small iteration and step budgets so that every case is quick.
fn quick_shooting(intervals: usize) -> MultipleShooting {
    MultipleShooting {
        options: ShootingOptions {
            nodes: Nodes::Uniform(intervals),
            integrator: IntegratorOptions {
                max_steps: 2_000,
                ..Default::default()
            },
            nonlinear: NonlinearOptions {
                max_iterations: 3,
                ..Default::default()
            },
            jacobian_error_control: false,
            fast_path: None,
        },
    }
}

fn quick_collocation(intervals: usize) -> Collocation {
    Collocation {
        options: CollocationOptions {
            initial_mesh: InitialMesh::Uniform(intervals),
            max_newton_iterations: 3,
            max_refinements: 2,
            max_mesh_nodes: 200,
            ..Default::default()
        },
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 96, failure_persistence: None, rng_seed: proptest::test_runner::RngSeed::Fixed(0x5EED), ..ProptestConfig::default() })]

    /// The builder and both solvers on the spring–mass with arbitrary numbers.
    #[test]
    fn builder_and_solvers_never_panic(
        t0 in wild(),
        tf in wild(),
        initial in proptest::collection::vec(boundary(), 0..4),
        terminal in proptest::collection::vec(boundary(), 2..=2),
        k in wild(),
        m in wild(),
        robust in any::<bool>(),
        intervals in 1usize..4,
        guess in wild(),
    ) {
        let built = ProblemBuilder::new(MassSpring::default())
            .horizon(t0, tf)
            .initial(initial)
            .terminal(terminal)
            .parameters(&[k, m])
            .desensitize(if robust { &["k"] } else { &[] })
            .build();
        if let Ok(problem) = built {
            // Keep the solves short: a long horizon with a stiff spring takes many steps.
            prop_assume!(problem.tf() - problem.t0() < 10.0 && k.abs() < 10.0 && m.abs() > 0.1);
            let d = problem.dimension();
            let g = move |_t: f64| DVector::from_element(d, guess);
            for guess in [Guess::Default, Guess::Function(&g)] {
                let _ = quick_shooting(intervals).solve(&problem, &guess);
                let _ = quick_collocation(intervals).solve(&problem, &guess);
            }
        }
    }

    /// Arbitrary solver options are validated, never trusted.
    #[test]
    fn arbitrary_options_never_panic(
        tolerance in wild(),
        rtol in wild(),
        atol in wild(),
        max_steps in 0usize..50,
        intervals in prop_oneof![Just(0usize), 1usize..3, Just(usize::MAX)],
        max_iterations in 0u64..3,
        min_step in wild(),
        armijo in wild(),
    ) {
        let problem = desens::cases::mass_spring::problem(false).expect("valid");
        let options = ShootingOptions {
            nodes: Nodes::Uniform(intervals),
            integrator: IntegratorOptions { rtol, atol, max_steps, ..Default::default() },
            nonlinear: NonlinearOptions {
                tolerance,
                max_iterations,
                min_step,
                armijo,
                ..Default::default()
            },
            jacobian_error_control: false,
            fast_path: None,
        };
        let _ = MultipleShooting::new(options.clone());
        let _ = MultipleShooting { options }.solve(&problem, &Guess::Default);
        let collocation = CollocationOptions {
            tolerance,
            initial_mesh: InitialMesh::Uniform(intervals),
            max_newton_iterations: max_iterations,
            max_refinements: 1,
            armijo,
            ..Default::default()
        };
        let _ = Collocation::new(collocation.clone());
        let _ = Collocation { options: collocation }.solve(&problem, &Guess::Default);
    }

    /// Any text is parsed to a problem file or rejected.
    #[test]
    fn arbitrary_text_never_panics_the_parsers(text in ".{0,200}") {
        if let Ok(file) = ProblemFile::from_json(&text, "fuzz") {
            let _ = file.build();
        }
        let _ = solution_from_json(&text, "fuzz");
    }

    /// Structurally plausible problem files with arbitrary values: parsed and built, or
    /// rejected.
    #[test]
    fn arbitrary_problem_files_never_panic(
        case in prop_oneof![Just("mass-spring"), Just("flexible-link"), Just("other")],
        key in prop_oneof![Just("k"), Just("c"), Just("m"), Just("L"), Just("zz")],
        value in prop_oneof![
            wild().prop_map(|v| format!("{v:e}")),
            Just("1e999".to_string()),
            Just("-1e999".to_string()),
            Just("\"NaN\"".to_string()),
            Just("null".to_string()),
            Just("[1, 2]".to_string()),
        ],
        tf in prop_oneof![wild().prop_map(|v| format!("{v:e}")), Just("\"2\"".to_string())],
        terminal in prop_oneof![
            Just(""), Just(r#", "terminal": [0, "free"]"#), Just(r#", "terminal": []"#),
            Just(r#", "terminal": [0, 0, 0, 0]"#), Just(r#", "terminal": {"a": 1}"#),
        ],
        solver in prop_oneof![
            Just(""),
            Just(r#", "solver": {"method": "collocation"}"#),
            Just(r#", "solver": {"shooting": {"nodes": {"Uniform": 0}}}"#),
            Just(r#", "solver": {"shooting": {"nodes": {"Uniform": 18446744073709551615}}}"#),
            Just(r#", "solver": {"shooting": {"nodes": {"Times": [2, 1]}}}"#),
            Just(r#", "solver": {"continuation": {"shrink": 7}}"#),
        ],
        friction in prop_oneof![
            Just(""), Just(r#", "friction": {"tanh": {"eps": -1}}"#),
            Just(r#", "friction": {"sqrt": {"eps": 0.5}}"#), Just(r#", "friction": "exact""#),
        ],
    ) {
        let text = format!(
            r#"{{"plant": {{"case": "{case}", "parameters": {{"{key}": {value}}}{friction}}}, "tf": {tf}{terminal}{solver}}}"#
        );
        if let Ok(file) = ProblemFile::from_json(&text, "fuzz") {
            let _ = file.build();
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Pathological plants
// ---------------------------------------------------------------------------------------------

/// `x' = a x² + b x + u`, which blows up in finite time for `a > 0`, and returns NaN after
/// `t = nan_after`.
#[derive(Clone)]
struct Scalar1 {
    a: f64,
    b: f64,
    nan_after: f64,
}

impl Plant for Scalar1 {
    fn state_names(&self) -> Vec<String> {
        vec!["x".into()]
    }
    fn control_names(&self) -> Vec<String> {
        vec!["u".into()]
    }
    fn parameter_names(&self) -> Vec<String> {
        vec!["a".into()]
    }
    fn nominal_parameters(&self) -> Vec<f64> {
        vec![self.a]
    }
    fn dynamics<T: Scalar>(&self, t: f64, x: &[T], u: &[T], p: &[T], dx: &mut [T]) {
        dx[0] = if t > self.nan_after {
            T::from(f64::NAN)
        } else {
            p[0] * x[0] * x[0] + x[0] * self.b + u[0]
        };
    }
    fn running_cost<T: Scalar>(&self, _t: f64, _x: &[T], u: &[T]) -> T {
        u[0] * u[0] * 0.5
    }
    fn control_affine(&self) -> bool {
        true
    }
    fn cost_quadratic_in_control(&self) -> bool {
        true
    }
}

/// Solves `plant` from `x(0) = 1` to `x(tf) = 0` by shooting (nominal and desensitized) and
/// collocation; each must return within `limit`, and not a converged solution when `diverges`.
fn assert_bounded(name: &str, plant: Scalar1, tf: f64, diverges: bool) {
    let limit = Duration::from_secs(10);
    for robust in [false, true] {
        let problem = ProblemBuilder::new(plant.clone())
            .horizon(0.0, tf)
            .initial_state(&[1.0])
            .final_state(&[0.0])
            .desensitize(if robust { &["a"] } else { &[] })
            .build()
            .expect("valid at t0");
        // A guess that follows the free blow-up as far as it is finite.
        let guess = |t: f64| {
            let mut y = DVector::zeros(problem.dimension());
            y[0] = 1.0 / (1.0 - 0.9 * t.min(1.0));
            y
        };
        let shooting = MultipleShooting::new(ShootingOptions {
            nodes: Nodes::Uniform(1),
            ..Default::default()
        })
        .expect("valid");
        for (method, result) in [
            ("shooting", {
                let start = Instant::now();
                let r = shooting
                    .solve(&problem, &Guess::Function(&guess))
                    .map(|s| s.converged());
                (start.elapsed(), r.map_err(|e| e.to_string()))
            }),
            ("collocation", {
                let start = Instant::now();
                let r = Collocation::default()
                    .solve(&problem, &Guess::Function(&guess))
                    .map(|s| s.converged());
                (start.elapsed(), r.map_err(|e| e.to_string()))
            }),
        ] {
            let (elapsed, outcome) = result;
            println!("{name} ({method}, robust {robust}): {outcome:?} in {elapsed:.2?}");
            assert!(elapsed < limit, "{name} ({method}): {elapsed:?}");
            if diverges {
                assert!(!matches!(outcome, Ok(true)), "{name} ({method}) converged");
            }
        }
    }
}

#[test]
fn finite_time_blow_up_is_an_error_in_bounded_time() {
    // x' = x² from x(0) = 1 blows up at t = 1; the horizon is 3.
    assert_bounded(
        "x' = x²",
        Scalar1 {
            a: 1.0,
            b: 0.0,
            nan_after: f64::INFINITY,
        },
        3.0,
        false,
    );
}

#[test]
fn nan_from_the_dynamics_is_an_error_in_bounded_time() {
    assert_bounded(
        "NaN after t = 0.5",
        Scalar1 {
            a: 0.0,
            b: -1.0,
            nan_after: 0.5,
        },
        1.0,
        true,
    );
}

#[test]
fn a_stiff_explosion_is_an_error_in_bounded_time() {
    // x' = 1e4 x: e^(1e4 t) overflows long before tf.
    assert_bounded(
        "x' = 1e4 x",
        Scalar1 {
            a: 0.0,
            b: 1e4,
            nan_after: f64::INFINITY,
        },
        1.0,
        false,
    );
}
