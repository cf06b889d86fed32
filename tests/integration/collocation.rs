//! The collocation method against multiple shooting, closed forms and its own order, and its
//! behaviour on bad input.

use crate::common::{DoubleIntegrator, test_case_one};
use approx::assert_abs_diff_eq;
use desens::collocation::{
    Collocation, CollocationError, CollocationOptions, CollocationReport, CollocationTermination,
    InitialMesh, NodeInsertion,
};
use desens::plant::{Plant, Scalar};
use desens::problem::{Problem, ProblemBuilder};
use desens::shooting::{Guess, MultipleShooting};
use desens::solution::{Solution, Termination};
use nalgebra::DVector;
use std::time::{Duration, Instant};

fn collocation(options: CollocationOptions) -> Collocation {
    Collocation::new(options).expect("valid options")
}

fn solve(
    problem: &Problem<impl Plant>,
    options: CollocationOptions,
) -> (Solution, CollocationReport) {
    collocation(options)
        .solve_with_report(problem, &Guess::Default)
        .expect("collocation solves")
}

fn u0(problem: &Problem<impl Plant>, s: &Solution) -> f64 {
    s.control(problem, problem.t0()).expect("control")[0]
}

/// Solves test case I by both methods from the default guess and compares.
fn agreement(robust: bool, reference_cost: f64, reference_u0: f64) {
    let problem = test_case_one(robust);
    let shooting = MultipleShooting::default()
        .solve(&problem, &Guess::Default)
        .expect("shooting solves");
    assert!(shooting.converged());
    let (sol, report) = solve(&problem, CollocationOptions::default());
    assert_eq!(report.termination, CollocationTermination::Converged);
    assert!(sol.converged());
    let (uc, us) = (u0(&problem, &sol), u0(&problem, &shooting));
    let cost_difference = (sol.cost - shooting.cost).abs() / shooting.cost.abs();
    println!(
        "robust = {robust}: J = {:.12} (shooting {:.12}, rel. diff {cost_difference:.1e}), \
         u*(0) = {uc:.10} (shooting {us:.10}, diff {:.1e}), {} nodes, {} refinements, \
         max RMS residual {:.2e}",
        sol.cost,
        shooting.cost,
        (uc - us).abs(),
        report.mesh_nodes,
        report.mesh_refinements,
        report.max_rms_residual
    );
    assert!(cost_difference < 1e-7);
    assert_abs_diff_eq!(uc, us, epsilon = 1e-6);
    // The references of the issue, to their printed digits.
    assert_abs_diff_eq!(
        sol.cost,
        reference_cost,
        epsilon = 1e-6 * reference_cost.abs()
    );
    assert_abs_diff_eq!(
        uc,
        reference_u0,
        epsilon = 1e-6 * reference_u0.abs().max(1.0)
    );
    // The tolerances asked for hold at the end.
    assert!(report.max_rms_residual <= 1e-8);
    assert!(sol.boundary_residual <= 1e-8);
    assert_eq!(sol.nodes.len(), report.mesh_nodes);
    assert_eq!(
        sol.method,
        format!("collocation (Lobatto IIIA, {} nodes)", report.mesh_nodes)
    );
}

#[test]
fn nominal_test_case_agrees_with_shooting() {
    agreement(false, 0.5806902387, -0.1152866);
}

#[test]
fn robust_test_case_agrees_with_shooting_from_the_default_guess() {
    agreement(true, 69.982408, -26.381912);
}

// ---------------------------------------------------------------------------------------------
// Closed forms
// ---------------------------------------------------------------------------------------------

/// `x' = u`, `L = (x² + u²)/2`: `x'' = x`, a linear TPBVP with exponential solutions.
#[derive(Clone)]
struct Exponential;

impl Plant for Exponential {
    fn state_names(&self) -> Vec<String> {
        vec!["x".into()]
    }
    fn control_names(&self) -> Vec<String> {
        vec!["u".into()]
    }
    fn parameter_names(&self) -> Vec<String> {
        vec![]
    }
    fn nominal_parameters(&self) -> Vec<f64> {
        vec![]
    }
    fn dynamics<T: Scalar>(&self, _t: f64, _x: &[T], u: &[T], _p: &[T], dx: &mut [T]) {
        dx[0] = u[0];
    }
    fn running_cost<T: Scalar>(&self, _t: f64, x: &[T], u: &[T]) -> T {
        (x[0] * x[0] + u[0] * u[0]) * 0.5
    }
    fn control_affine(&self) -> bool {
        true
    }
    fn cost_quadratic_in_control(&self) -> bool {
        true
    }
}

const T_EXP: f64 = 2.0;

/// `x = sinh(T - t)/sinh T`, `λ = cosh(T - t)/sinh T`, `J = coth(T)/2`.
fn exponential_exact(t: f64) -> [f64; 2] {
    let s = T_EXP.sinh();
    [(T_EXP - t).sinh() / s, (T_EXP - t).cosh() / s]
}

fn exponential_problem() -> Problem<Exponential> {
    ProblemBuilder::new(Exponential)
        .horizon(0.0, T_EXP)
        .initial_state(&[1.0])
        .final_state(&[0.0])
        .build()
        .expect("valid problem")
}

fn fixed_mesh(intervals: usize) -> CollocationOptions {
    CollocationOptions {
        tolerance: 1e-13,
        initial_mesh: InitialMesh::Uniform(intervals),
        adapt_mesh: false,
        ..Default::default()
    }
}

fn scientific(values: &[f64]) -> String {
    let items: Vec<String> = values.iter().map(|v| format!("{v:.2e}")).collect();
    items.join(", ")
}

fn observed_orders(errors: &[f64]) -> Vec<f64> {
    errors.windows(2).map(|w| (w[0] / w[1]).log2()).collect()
}

#[test]
fn fourth_order_on_uniform_meshes_against_a_closed_form() {
    let problem = exponential_problem();
    let j_exact = 0.5 / T_EXP.tanh();
    let mut nodal = Vec::new();
    let mut cost = Vec::new();
    for k in [4, 8, 16, 32, 64] {
        let (sol, report) = solve(&problem, fixed_mesh(k));
        assert_eq!(report.termination, CollocationTermination::Converged);
        assert_eq!(report.mesh_nodes, k + 1);
        let error = sol
            .knots
            .iter()
            .map(|kn| {
                let e = exponential_exact(kn.t);
                (kn.y[0] - e[0]).abs().max((kn.y[1] - e[1]).abs())
            })
            .fold(0.0, f64::max);
        nodal.push(error);
        cost.push((sol.cost - j_exact).abs());
    }
    let (nodal_orders, cost_orders) = (observed_orders(&nodal), observed_orders(&cost));
    println!(
        "nodal errors [{}], orders {nodal_orders:.3?}",
        scientific(&nodal)
    );
    println!(
        "cost errors [{}], orders {cost_orders:.3?}",
        scientific(&cost)
    );
    for p in nodal_orders.iter().chain(&cost_orders) {
        assert!((p - 4.0).abs() <= 0.3, "observed order {p}");
    }
}

#[test]
fn fourth_order_on_uniform_meshes_for_the_duffing_plant() {
    // The nonlinear test case I (nominal), against a fine-mesh reference.
    let problem = test_case_one(false);
    let reference = u0(&problem, &solve(&problem, fixed_mesh(1024)).0);
    let errors: Vec<f64> = [8, 16, 32, 64]
        .iter()
        .map(|&k| {
            let (sol, report) = solve(&problem, fixed_mesh(k));
            assert_eq!(report.termination, CollocationTermination::Converged);
            (u0(&problem, &sol) - reference).abs()
        })
        .collect();
    let orders = observed_orders(&errors);
    println!(
        "u*(0) errors [{}], orders {orders:.3?}",
        scientific(&errors)
    );
    for p in orders {
        assert!((p - 4.0).abs() <= 0.3, "observed order {p}");
    }
}

#[test]
fn double_integrator_rest_to_rest_matches_the_closed_form() {
    let (distance, horizon) = (1.5, 2.0);
    let problem = ProblemBuilder::new(DoubleIntegrator::default())
        .horizon(0.0, horizon)
        .initial_state(&[0.0, 0.0])
        .final_state(&[distance, 0.0])
        .build()
        .expect("valid problem");
    for tolerance in [1e-6, 1e-10] {
        let options = CollocationOptions {
            tolerance,
            ..Default::default()
        };
        let (sol, report) = solve(&problem, options);
        assert_eq!(report.termination, CollocationTermination::Converged);
        assert!(report.max_rms_residual <= tolerance);
        assert!(sol.boundary_residual <= tolerance);
        let j_exact = 6.0 * distance * distance / horizon.powi(3);
        assert!(
            (sol.cost - j_exact).abs() <= 1e-10 * j_exact,
            "J = {}",
            sol.cost
        );
        for i in 0..=20 {
            let t = horizon * i as f64 / 20.0;
            let u_exact = 6.0 * distance / (horizon * horizon) * (1.0 - 2.0 * t / horizon);
            let u = sol.control(&problem, t).expect("control")[0];
            assert!((u - u_exact).abs() <= 1e-9, "u({t}) = {u}, exact {u_exact}");
            let q_exact = distance * (3.0 * (t / horizon).powi(2) - 2.0 * (t / horizon).powi(3));
            assert_abs_diff_eq!(sol.state(t)[0], q_exact, epsilon = 1e-10);
        }
        // Cubic states and linear costates are reproduced exactly: no refinement is needed.
        assert_eq!(report.mesh_refinements, 0);
    }
}

// ---------------------------------------------------------------------------------------------
// Warm starts
// ---------------------------------------------------------------------------------------------

#[test]
fn warm_starts_work_both_ways() {
    for robust in [false, true] {
        let problem = test_case_one(robust);
        let shooting = MultipleShooting::default();
        let cold = shooting.solve(&problem, &Guess::Default).expect("shooting");
        // Shooting → collocation: the guess's knot times are the initial mesh.
        let (from_shooting, report) = collocation(CollocationOptions::default())
            .solve_with_report(&problem, &Guess::Solution(&cold))
            .expect("collocation");
        assert_eq!(report.termination, CollocationTermination::Converged);
        assert_abs_diff_eq!(from_shooting.cost, cold.cost, epsilon = 1e-7 * cold.cost);
        // Collocation → shooting.
        let (coll, _) = solve(&problem, CollocationOptions::default());
        let warm = shooting
            .solve(&problem, &Guess::Solution(&coll))
            .expect("shooting");
        assert!(warm.converged());
        assert_abs_diff_eq!(warm.cost, cold.cost, epsilon = 1e-9 * cold.cost);
        // Collocation → collocation starts on the converged mesh and needs no refinement.
        let (again, report_again) = collocation(CollocationOptions::default())
            .solve_with_report(&problem, &Guess::Solution(&coll))
            .expect("collocation");
        assert_eq!(report_again.mesh_refinements, 0);
        assert!(again.counters.newton_iterations <= 1);
        assert_abs_diff_eq!(again.cost, coll.cost, epsilon = 1e-12 * coll.cost);
        println!(
            "robust = {robust}: shooting from default {} Newton its, from collocation {}; \
             collocation from shooting: {} its, {} refinements, {} → {} nodes; \
             from its own solution: {} its",
            cold.counters.newton_iterations,
            warm.counters.newton_iterations,
            from_shooting.counters.newton_iterations,
            report.mesh_refinements,
            report.stages[0].nodes,
            report.mesh_nodes,
            again.counters.newton_iterations,
        );
        assert!(warm.counters.newton_iterations <= cold.counters.newton_iterations);
    }
}

#[test]
fn solution_carries_the_report_counters_and_serialises() {
    let problem = test_case_one(false);
    let (sol, report) = solve(&problem, CollocationOptions::default());
    assert_eq!(sol.knots.len(), sol.nodes.len());
    assert_eq!(sol.interval_defects, report.rms_residuals);
    assert_eq!(report.rms_residuals.len(), report.mesh_nodes - 1);
    assert!(sol.residual_norm.is_finite() && sol.residual_norm < 1e-8);
    let c = sol.counters;
    assert!(c.newton_iterations > 0 && c.residual_evaluations > 0 && c.jacobian_evaluations > 0);
    assert!(c.rhs_evaluations > 2 * report.mesh_nodes as u64);
    assert_eq!(report.stages.len(), report.mesh_refinements + 1);
    let added: usize = report.stages.iter().map(|s| s.nodes_added).sum();
    assert_eq!(added, report.nodes_added);
    // The knots hold G and G_y G.
    let k = &sol.knots[sol.knots.len() / 2];
    let mut g = vec![0.0; k.y.len()];
    problem.system().field(k.t, &k.y, &mut g).expect("field");
    assert_eq!(g, k.dy);
    let back = Solution::from_json(&sol.to_json().expect("serialises")).expect("parses");
    assert_eq!(back.knots, sol.knots);
    let text = serde_json::to_string(&report).expect("serialises");
    let parsed: CollocationReport = serde_json::from_str(&text).expect("parses");
    assert_eq!(parsed, report);
}

#[test]
fn predicted_insertion_reaches_the_same_solution_in_fewer_refinements() {
    let problem = test_case_one(true);
    let (standard, standard_report) = solve(&problem, CollocationOptions::default());
    let (predicted, predicted_report) = solve(
        &problem,
        CollocationOptions {
            insertion: NodeInsertion::Predicted {
                max_per_interval: 8,
            },
            ..Default::default()
        },
    );
    assert_eq!(
        predicted_report.termination,
        CollocationTermination::Converged
    );
    assert!(predicted_report.max_rms_residual <= 1e-8);
    assert_abs_diff_eq!(
        predicted.cost,
        standard.cost,
        epsilon = 1e-9 * standard.cost
    );
    assert!(predicted_report.mesh_refinements < standard_report.mesh_refinements);
    assert!(predicted.counters.rhs_evaluations < standard.counters.rhs_evaluations);
}

// ---------------------------------------------------------------------------------------------
// Failures: values or typed errors, never a hang
// ---------------------------------------------------------------------------------------------

#[test]
fn a_small_node_limit_ends_with_mesh_limit() {
    let problem = test_case_one(true);
    let start = Instant::now();
    let (sol, report) = solve(
        &problem,
        CollocationOptions {
            max_mesh_nodes: 100,
            ..Default::default()
        },
    );
    assert_eq!(report.termination, CollocationTermination::MeshLimit);
    assert_eq!(sol.termination, Termination::MaxIterations);
    assert!(!sol.converged());
    assert!(sol.nodes.len() <= 100);
    assert!(report.max_rms_residual > 1e-8);
    // The last iterate is a usable, finite plan.
    assert!(sol.cost.is_finite());
    assert!(start.elapsed() < Duration::from_secs(5));
}

#[test]
fn a_refinement_limit_ends_with_refinement_limit() {
    let problem = test_case_one(false);
    let (sol, report) = solve(
        &problem,
        CollocationOptions {
            max_refinements: 2,
            ..Default::default()
        },
    );
    assert_eq!(report.termination, CollocationTermination::RefinementLimit);
    assert_eq!(report.mesh_refinements, 2);
    assert!(!sol.converged());
}

#[test]
fn a_bad_guess_gives_a_termination_value_or_a_typed_error_quickly() {
    let problem = test_case_one(true);
    let hostile = |t: f64| DVector::from_fn(8, |i, _| 1e4 * ((i + 1) as f64 * 20.0 * t).sin());
    let start = Instant::now();
    let result = collocation(CollocationOptions {
        max_mesh_nodes: 2000,
        ..Default::default()
    })
    .solve_with_report(&problem, &Guess::Function(&hostile));
    let elapsed = start.elapsed();
    match &result {
        Ok((sol, report)) => {
            println!(
                "hostile guess: {:?} after {} refinements, {} nodes, {:?}",
                report.termination, report.mesh_refinements, report.mesh_nodes, elapsed
            );
            if report.termination == CollocationTermination::Converged {
                assert_abs_diff_eq!(sol.cost, 69.982408, epsilon = 1e-5 * 69.982408);
            }
        }
        Err(e) => println!("hostile guess: error {e} after {elapsed:?}"),
    }
    assert!(elapsed < Duration::from_secs(20), "took {elapsed:?}");
    // A guess that the Hamiltonian system cannot evaluate is a typed error.
    let nan = |_t: f64| DVector::from_element(8, f64::NAN);
    assert!(matches!(
        collocation(CollocationOptions::default()).solve(&problem, &Guess::Function(&nan)),
        Err(CollocationError::GuessNonFinite { .. })
    ));
}

#[test]
fn invalid_input_is_a_typed_error() {
    let problem = test_case_one(true);
    let nominal = test_case_one(false);
    let nominal_solution = solve(&nominal, CollocationOptions::default()).0;
    assert!(matches!(
        collocation(CollocationOptions::default())
            .solve(&problem, &Guess::Solution(&nominal_solution)),
        Err(CollocationError::GuessDimension {
            expected: 8,
            found: 4,
            ..
        })
    ));
    let bad_options = [
        CollocationOptions {
            tolerance: 0.0,
            ..Default::default()
        },
        CollocationOptions {
            tolerance: f64::NAN,
            ..Default::default()
        },
        CollocationOptions {
            boundary_tolerance: Some(-1.0),
            ..Default::default()
        },
        CollocationOptions {
            initial_mesh: InitialMesh::Uniform(0),
            ..Default::default()
        },
        CollocationOptions {
            initial_mesh: InitialMesh::Times(vec![0.0, 1.0, 0.5, 2.0]),
            ..Default::default()
        },
        CollocationOptions {
            max_mesh_nodes: 1,
            ..Default::default()
        },
        CollocationOptions {
            max_newton_iterations: 0,
            ..Default::default()
        },
        CollocationOptions {
            armijo: 0.5,
            ..Default::default()
        },
        CollocationOptions {
            removal_threshold: 0.5,
            ..Default::default()
        },
        CollocationOptions {
            insertion: NodeInsertion::Predicted {
                max_per_interval: 0,
            },
            ..Default::default()
        },
    ];
    for options in bad_options {
        assert!(
            matches!(
                Collocation::new(options.clone()),
                Err(CollocationError::InvalidOption { .. })
            ),
            "{options:?} accepted"
        );
    }
    // Mesh points that do not span the horizon are rejected at solve time.
    let c = collocation(CollocationOptions {
        initial_mesh: InitialMesh::Times(vec![0.0, 1.0, 3.0]),
        ..Default::default()
    });
    assert!(matches!(
        c.solve(&problem, &Guess::Default),
        Err(CollocationError::InvalidOption {
            name: "initial_mesh",
            ..
        })
    ));
}

#[test]
fn the_robust_chain_runs_on_collocation_and_agrees_with_shooting() {
    use desens::robust::{RobustOptions, solve_robust, solve_robust_with};
    let problem = test_case_one(true);
    let options = RobustOptions::default();
    let by_shooting =
        solve_robust(&problem, &MultipleShooting::default(), &options).expect("solves");
    let by_collocation = solve_robust_with(
        &problem,
        &collocation(CollocationOptions::default()),
        &options,
    )
    .expect("solves");
    assert!(by_collocation.robust.converged());
    assert!(by_collocation.robust.method.contains("collocation"));
    let (a, b) = (by_shooting.robust.cost, by_collocation.robust.cost);
    assert!(
        (a - b).abs() < 1e-7 * a,
        "J: shooting {a} vs collocation {b}"
    );
    let (ua, ub) = (
        u0(&problem, &by_shooting.robust),
        u0(&problem, &by_collocation.robust),
    );
    assert!((ua - ub).abs() < 1e-6 * ua.abs(), "u0: {ua} vs {ub}");
    // The chain went through the σ-ramp, not a direct solve.
    assert!(!by_collocation.path.is_empty());
}
