//! Robust over a range (`desens::range`): second-order desensitization, ensemble and minimax
//! plans, budget- and vibration-limited designs, redundant terminal conditions.

use crate::common::test_case_one;
use approx::assert_abs_diff_eq;
use desens::analysis::{Evaluator, FeedForward, Output, ResidualWindow};
use desens::cases::mass_spring::{self, MassSpring};
use desens::integrate::IntegratorOptions;
use desens::plant::{Plant, Scalar};
use desens::problem::{Boundary, Problem, ProblemBuilder};
use desens::range::{
    Aggregate, DesignOptions, EnsembleOptions, EnsemblePlan, EnsembleTerminal, Penalty,
    RangeResiduals, RangeSpec, SamplePoints, cost_limited, range_residuals, reduce_redundant,
    solve_ensemble, solve_robust_reduced, solve_second_order, vibration_limited,
};
use desens::robust::{RobustOptions, solve_robust};
use desens::shooting::{Guess, MultipleShooting};
use desens::simulate::feed_forward;
use desens::solution::Solution;

fn nominal() -> (Problem<MassSpring>, Solution) {
    let base = test_case_one(false);
    let plan = MultipleShooting::default()
        .solve(&base, &Guess::Default)
        .unwrap();
    assert!(plan.converged());
    (base, plan)
}

/// Amplitude of the free oscillation left at `tf` by `plan` on the plant with stiffness `k`.
fn amplitude<P: Plant + Clone>(problem: &Problem<P>, plan: &Solution, k: f64) -> f64 {
    let opts = IntegratorOptions::default();
    let tr = feed_forward(problem, plan, &[k, 1.0], plan.tf, &opts).unwrap();
    let x = tr.state(plan.tf);
    let e = MassSpring { k, m: 1.0 }.energy(&x.as_slice()[..2], k);
    MassSpring::amplitude_from_energy(e, k)
}

fn grid_residuals(
    plan: &EnsemblePlan<MassSpring>,
) -> Result<RangeResiduals, desens::range::RangeError> {
    let ev = plan.evaluator(&IntegratorOptions::default())?;
    let grid = RangeSpec::new("k", 0.6, 1.4, SamplePoints::Chebyshev(1)).grid(81);
    range_residuals(&ev, 0, &grid, &window())
}

fn window() -> ResidualWindow {
    ResidualWindow {
        output: Output::State(1),
        duration: 15.0,
    }
}

#[test]
fn second_order_plan_zeroes_two_derivatives_and_leaves_a_cubic_residual() {
    let base = test_case_one(false);
    let solver = MultipleShooting::default();
    let chain = solve_second_order(&base, "k", &solver, &RobustOptions::default()).unwrap();
    // The first stage is the existing robust plan.
    assert_abs_diff_eq!(chain.first_order.robust.cost, 69.982408, epsilon = 1e-5);
    // The duplicate ∂x/∂k block (∂x/∂k ≡ S, whose S(tf) = 0 is kept) is named as dropped.
    assert_eq!(chain.dropped, ["S[q'/k]", "S[q/k]"]);
    let so = &chain.solution;
    assert!(so.converged());
    let z = so.state(2.0);
    assert!(z.amax() < 1e-8, "x(tf), S(tf) = {z}");
    assert!(so.sensitivity(2.0).amax() < 1e-8);
    assert!(so.cost > chain.first_order.robust.cost);
    // Orders: the first-order residual amplitude is O(h²), the second-order one O(h³).
    let fo_problem = test_case_one(true);
    let fo = &chain.first_order.robust;
    let h = 0.05;
    let (a1, a2) = (
        amplitude(&fo_problem, fo, 1.0 - h),
        amplitude(&fo_problem, fo, 1.0 - 2.0 * h),
    );
    let (b1, b2) = (
        amplitude(&chain.problem, so, 1.0 - h),
        amplitude(&chain.problem, so, 1.0 - 2.0 * h),
    );
    let (order_fo, order_so) = ((a2 / a1).log2(), (b2 / b1).log2());
    assert!(
        (order_fo - 2.0).abs() < 0.35,
        "first-order order {order_fo}"
    );
    assert!(
        (order_so - 3.0).abs() < 0.35,
        "second-order order {order_so}"
    );
    assert!(b1 < a1);
    let (fo_far, so_far) = (
        amplitude(&fo_problem, fo, 0.6),
        amplitude(&chain.problem, so, 0.6),
    );
    eprintln!(
        "first order J = {:.4}, second order J = {:.4}; residual amplitude at k = 0.95: {a1:.3e} / {b1:.3e}, at k = 0.6: {fo_far:.3e} / {so_far:.3e}",
        fo.cost, so.cost
    );
}

#[test]
fn ensemble_copies_are_the_plant_fed_the_plan_and_the_anchor_arrives() {
    let (base, nom) = nominal();
    let range = RangeSpec::new("k", 0.6, 1.4, SamplePoints::GaussLegendre(3));
    let penalty = Penalty {
        weight: 100.0,
        rest_weights: vec![0.5, 0.5],
        aggregate: Aggregate::Mean,
    };
    let solver = MultipleShooting::default();
    let plan = solve_ensemble(
        &base,
        &nom,
        &range,
        &EnsembleTerminal::Penalty(penalty),
        &solver,
        &EnsembleOptions::default(),
    )
    .unwrap();
    assert!(plan.solution.converged());
    // The midpoint coincides with the anchor and is left out.
    assert_eq!(plan.values().len(), 3);
    let xf = plan.solution.state(2.0);
    assert!(xf.rows(0, 2).amax() < 1e-8);
    assert!(plan.cost > nom.cost && plan.penalty > 0.0);
    // Re-simulation of the plant alone at each copy's k.
    let ev = plan.evaluator(&IntegratorOptions::default()).unwrap();
    for (c, &k) in plan.values().iter().enumerate() {
        let tr = ev.simulate(&[k, 1.0], 2.0).unwrap();
        let x = tr.state(2.0);
        for i in 0..2 {
            assert!((x[i] - xf[2 * c + i]).abs() < 1e-6, "copy {c}: {x} vs {xf}");
        }
        if c > 0 {
            assert!(amplitude(&plan.problem, &plan.solution, k) < amplitude(&base, &nom, k));
        }
    }
}

#[test]
fn at_rest_ensemble_brings_every_copy_to_rest() {
    // Over test case I's 2 s (a third of a period) three copies at rest cost so much effort
    // (costates of order 1e5) that the ramp stalls at the integration noise; over 4 s the hard
    // ensemble is well posed (docs/robustness.md).
    let base = mass_spring::problem_with(MassSpring::default(), 4.0, &[]).unwrap();
    let nom = MultipleShooting::default()
        .solve(&base, &Guess::Default)
        .unwrap();
    let range = RangeSpec::new("k", 0.8, 1.2, SamplePoints::GaussLegendre(2));
    let plan = solve_ensemble(
        &base,
        &nom,
        &range,
        &EnsembleTerminal::AtRest,
        &MultipleShooting::default(),
        &EnsembleOptions::default(),
    )
    .unwrap();
    let ev = plan.evaluator(&IntegratorOptions::default()).unwrap();
    assert_eq!(plan.values().len(), 3);
    for &k in plan.values() {
        // Re-simulation of the plant alone, at each copy's stiffness.
        let x = ev.simulate(&[k, 1.0], 4.0).unwrap().state(4.0);
        assert!(x.amax() < 1e-6, "k = {k}: {x}");
    }
    assert_eq!(plan.penalty, 0.0);
    // Zero residual at three stiffnesses costs more than the nominal plan, and the residual
    // between and beyond the copies is far below the nominal plan's.
    assert!(plan.cost > 2.0 * nom.cost, "{} vs {}", plan.cost, nom.cost);
    for k in [0.85, 0.95, 1.05, 1.15] {
        let robust = amplitude(&plan.problem, &plan.solution, k);
        let nominal = amplitude(&base, &nom, k);
        assert!(robust < 0.1 * nominal, "k = {k}: {robust} vs {nominal}");
    }
}

#[test]
fn within_the_first_order_budget_the_minimax_plan_has_a_smaller_worst_case() {
    let (base, nom) = nominal();
    let solver = MultipleShooting::default();
    let first_problem = test_case_one(true);
    let first = solve_robust(&first_problem, &solver, &RobustOptions::default())
        .unwrap()
        .robust;
    let ev = FeedForward::from_plan(&first_problem, &first, &IntegratorOptions::default()).unwrap();
    let grid = RangeSpec::new("k", 0.6, 1.4, SamplePoints::Chebyshev(1)).grid(81);
    let first_worst = range_residuals(&ev, 0, &grid, &window())
        .unwrap()
        .worst_case()
        .0;
    let start = solve_ensemble(
        &base,
        &nom,
        &RangeSpec::new("k", 0.6, 1.4, SamplePoints::Chebyshev(3)),
        &EnsembleTerminal::Penalty(Penalty {
            weight: 1.0,
            rest_weights: vec![0.5, 0.5],
            aggregate: Aggregate::PNorm(8.0),
        }),
        &solver,
        &EnsembleOptions::default(),
    )
    .unwrap();
    // Three bisections of log w (the default is six) keep the test short.
    let design = DesignOptions {
        bisections: 3,
        ..DesignOptions::default()
    };
    let plan = cost_limited(&start, first.cost, &solver, &design).unwrap();
    assert!(plan.cost <= first.cost);
    let worst = grid_residuals(&plan).unwrap().worst_case().0;
    eprintln!(
        "first order: J = {:.4}, worst {first_worst:.4e}; minimax within that budget: J = {:.4}, worst {worst:.4e} (ratio {:.3})",
        first.cost,
        plan.cost,
        worst / first_worst
    );
    assert!(
        worst < 0.8 * first_worst,
        "{worst} vs first order {first_worst}"
    );
    // A vibration-limited plan meets its limit on the whole grid.
    let limit = 0.5 * first_worst;
    // (Started from the budget-limited plan, whose weight is close: fewer bracketing steps.)
    let limited = vibration_limited(&plan, limit, &solver, &design, grid_residuals).unwrap();
    assert!(limited.residuals.residuals.iter().all(|&r| r <= limit));
    eprintln!(
        "vibration-limited V = {limit:.4e}: J = {:.4}, worst {:.4e}",
        limited.plan.cost,
        limited.residuals.worst_case().0
    );
    assert_eq!(limited.residuals.grid.len(), 81);
}

/// Two equal masses joined by a spring, the force on mass 1: a rigid-body mode.
#[derive(Clone, Debug)]
struct TwoMass;

impl Plant for TwoMass {
    fn state_names(&self) -> Vec<String> {
        ["x1", "v1", "x2", "v2"].map(String::from).to_vec()
    }
    fn control_names(&self) -> Vec<String> {
        vec!["u".into()]
    }
    fn parameter_names(&self) -> Vec<String> {
        vec!["k".into()]
    }
    fn nominal_parameters(&self) -> Vec<f64> {
        vec![1.0]
    }
    fn dynamics<T: Scalar>(&self, _t: f64, x: &[T], u: &[T], p: &[T], dx: &mut [T]) {
        let spring = p[0] * (x[0] - x[2]);
        dx[0] = x[1];
        dx[1] = u[0] - spring;
        dx[2] = x[3];
        dx[3] = spring;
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

fn two_mass() -> Problem<TwoMass> {
    ProblemBuilder::new(TwoMass)
        .horizon(0.0, 4.0)
        .initial_state(&[0.0; 4])
        .final_state(&[1.0, 0.0, 1.0, 0.0])
        .desensitize(&["k"])
        .build()
        .unwrap()
}

#[test]
fn redundant_sensitivity_conditions_are_named_dropped_and_the_solve_converges_directly() {
    let robust = two_mass();
    let solver = MultipleShooting::default();
    let reduced = solve_robust_reduced(&robust, &solver, &RobustOptions::default()).unwrap();
    let names: Vec<&str> = reduced
        .report
        .dropped
        .iter()
        .map(|d| d.name.as_str())
        .collect();
    assert_eq!(names, ["S[x2/k]", "S[v2/k]"]);
    assert_eq!((reduced.report.conditions, reduced.report.rank), (8, 6));
    let plan = &reduced.plan.robust;
    assert!(plan.converged());
    // Every sensitivity vanishes at tf, the dropped ones included.
    assert!(plan.sensitivity(4.0).amax() < 1e-8);
    // The same plan as the hand-picked independent set, and directly from the default guess.
    let mut by_hand = two_mass();
    let mut bc = vec![Boundary::Fixed(0.0); 4];
    bc[2] = Boundary::Free;
    bc[3] = Boundary::Free;
    by_hand.set_sensitivity_conditions(&bc).unwrap();
    let hand = solver.solve(&by_hand, &Guess::Default).unwrap();
    let direct_reduced = solver.solve(&reduced.problem, &Guess::Default).unwrap();
    assert!(hand.converged() && direct_reduced.converged());
    assert_abs_diff_eq!(hand.cost, plan.cost, epsilon = 1e-8 * plan.cost);
    assert_abs_diff_eq!(direct_reduced.cost, plan.cost, epsilon = 1e-8 * plan.cost);
    for &t in &[0.0, 1.3, 2.9] {
        let (a, b) = (plan.evaluate(t), hand.evaluate(t));
        assert!((a.rows(0, 8) - b.rows(0, 8)).amax() < 1e-6);
    }
    // The full, rank-deficient problem (every condition kept) also converges directly from the
    // default guess, to the same plan.
    let full = solver.solve(&robust, &Guess::Default).unwrap();
    assert!(full.converged(), "{}", full.termination);
    assert!((full.cost - plan.cost).abs() < 1e-8 * plan.cost);
    // Without a rigid-body mode nothing is dropped.
    let ms = test_case_one(true);
    let (_, nom) = nominal();
    let (_, report) = reduce_redundant(&ms, &nom, 1e-6).unwrap();
    assert!(report.dropped.is_empty() && report.rank == report.conditions);
}
