//! Test case II with exact friction, and the machinery it needs: free-time arcs, linear
//! sensitivity conditions and multi-arc shooting with junction conditions.

use crate::common::{DoubleIntegrator, test_case_one};
use approx::assert_abs_diff_eq;
use desens::cases::flexible_link::exact::{self, Desensitize, ExactOptions, LinkPlan};
use desens::cases::flexible_link::{self as link_case, FlexibleLink};
use desens::free_time::{Duration, free_time_problem};
use desens::friction::direct::{DirectError, DirectOptions};
use desens::friction::plan::ArcMode;
use desens::friction::{self, Mode};
use desens::hybrid::{HybridOptions, HybridSimulation};
use desens::integrate::{IntegratorOptions, Method};
use desens::multi_arc::{Junction, MultiArc};
use desens::problem::Boundary;
use desens::shooting::{Guess, MultipleShooting, Nodes, ShootingOptions};
use nalgebra::{DMatrix, DVector};

/// `plan` on the real plant with stiffness `c` (`flexible_link::apply_plan`).
fn simulate(plan: &LinkPlan, c: f64) -> HybridSimulation<Mode> {
    link_case::apply_plan(c, plan.tf, plan.breakpoints(), |t| plan.control(t)[0])
        .expect("simulates")
}

/// The peak residual vibration of `plan` on the real plant with stiffness `c`.
fn peak(plan: &LinkPlan, c: f64) -> f64 {
    link_case::peak_residual(c, plan.tf, plan.breakpoints(), |t| plan.control(t)[0])
        .expect("simulates")
}

fn check(plan: &LinkPlan) {
    plan.check_modes(&FlexibleLink::default(), 400)
        .expect("consistent with stiction");
}

/// Rest-to-rest over `d` with free time: `J(T) = 6 d²/T³ + ρ T`, minimal at
/// `T* = (18 d²/ρ)^(1/4)` with `J* = (4/3) ρ T*`.
fn closed_form(d: f64, rho: f64) -> (f64, f64) {
    let t = (18.0 * d * d / rho).powf(0.25);
    (t, 4.0 / 3.0 * rho * t)
}

/// One free-time rest-to-rest arc over `d` (an arc of a multi-arc plan).
fn free_arc(
    d: f64,
    rho: f64,
) -> desens::problem::Problem<desens::free_time::FreeTime<DoubleIntegrator>> {
    free_time_problem(
        DoubleIntegrator { rho },
        0.0,
        Duration::Free,
        &[0.0, 0.0],
        &[d, 0.0],
        &[],
    )
    .expect("valid")
}

fn line_guess(d: f64, duration: f64) -> impl Fn(f64) -> DVector<f64> {
    move |s: f64| {
        let mut y = DVector::zeros(6);
        y[0] = s * d;
        y[2] = duration;
        y
    }
}

#[test]
fn free_time_matches_the_closed_form_optimal_duration() {
    let (d, rho) = (2.0, 0.3);
    let plant = DoubleIntegrator { rho };
    let problem =
        free_time_problem(plant, 0.0, Duration::Free, &[0.0, 0.0], &[d, 0.0], &[]).expect("valid");
    let guess = line_guess(d, 1.0);
    let s = MultipleShooting::default()
        .solve(&problem, &Guess::Function(&guess))
        .expect("solves");
    assert!(s.converged());
    let (t_star, j_star) = closed_form(d, rho);
    let t = s.state(0.0)[2];
    assert!((t - t_star).abs() < 1e-9 * t_star, "T = {t} vs {t_star}");
    assert!(
        (s.cost - j_star).abs() < 1e-9 * j_star,
        "J = {} vs {j_star}",
        s.cost
    );
    // H ≡ 0 along the extremal: λ_T stays 0, not only at the ends.
    for k in 0..=10 {
        let y = s.evaluate(k as f64 / 10.0);
        assert!(y[5].abs() < 1e-9, "λ_T({}) = {}", k as f64 / 10.0, y[5]);
    }
    // A fixed duration gives the fixed-time cost 6 d²/T³ + ρ T.
    let fixed = free_time_problem(
        DoubleIntegrator { rho },
        0.0,
        Duration::Fixed(1.5),
        &[0.0, 0.0],
        &[d, 0.0],
        &[],
    )
    .expect("valid");
    let guess = line_guess(d, 1.5);
    let s = MultipleShooting::default()
        .solve(&fixed, &Guess::Function(&guess))
        .expect("solves");
    let expected = 6.0 * d * d / 1.5_f64.powi(3) + rho * 1.5;
    assert_abs_diff_eq!(s.cost, expected, epsilon = 1e-9 * expected);
    assert!(matches!(
        free_time_problem(
            DoubleIntegrator { rho },
            0.0,
            Duration::Fixed(-1.0),
            &[0.0, 0.0],
            &[d, 0.0],
            &[]
        ),
        Err(desens::error::ProblemError::InvalidParameter { .. })
    ));
}

#[test]
fn multi_arc_with_continuous_junctions_reproduces_the_single_arc() {
    let (d, rho) = (2.0, 0.3);
    let arc = || free_arc(d, rho);
    let arcs = vec![arc(), arc()];
    let rules = vec![vec![
        Junction::Continuous,
        Junction::Continuous,
        Junction::Restart,
    ]];
    let g0 = |s: f64| {
        let mut y = DVector::zeros(6);
        y[0] = 0.4 * s * d;
        y[1] = 0.5;
        y[2] = 0.8;
        y
    };
    let g1 = |s: f64| {
        let mut y = DVector::zeros(6);
        y[0] = (0.4 + 0.6 * s) * d;
        y[1] = 0.5;
        y[2] = 1.2;
        y
    };
    let solver = MultiArc::new(ShootingOptions {
        nodes: Nodes::Uniform(3),
        ..Default::default()
    })
    .expect("valid");
    let s = solver
        .solve(&arcs, &rules, &[Guess::Function(&g0), Guess::Function(&g1)])
        .expect("solves");
    assert!(s.converged(), "{:?}", s.termination);
    let (t_star, j_star) = closed_form(d, rho);
    let total: f64 = s.arcs.iter().map(|a| a.state(0.0)[2]).sum();
    let cost: f64 = s.arcs.iter().map(|a| a.cost).sum();
    assert!(
        (total - t_star).abs() < 1e-8 * t_star,
        "{total} vs {t_star}"
    );
    assert!((cost - j_star).abs() < 1e-8 * j_star, "{cost} vs {j_star}");
    assert!(s.junction_residual < 1e-9);
    // Wrong numbers of junction rules are typed errors.
    assert!(
        solver
            .solve(&arcs, &[], &[Guess::Function(&g0), Guess::Function(&g1)])
            .is_err()
    );
    assert!(
        solver
            .solve(
                &arcs,
                &[vec![Junction::Continuous]],
                &[Guess::Function(&g0), Guess::Function(&g1)]
            )
            .is_err()
    );
}

#[test]
fn interior_point_constraints_split_the_motion() {
    // Passing x = d/2 at rest in between: two rest-to-rest motions of d/2, each with its own
    // optimal duration (the Interior rows fix the state, λ jumps freely, H ≡ 0 on both arcs).
    let (d, rho) = (2.0, 0.3);
    let arc = || free_arc(d, rho);
    let rules = vec![vec![
        Junction::Interior(d / 2.0),
        Junction::Interior(0.0),
        Junction::Restart,
    ]];
    let g0 = |s: f64| {
        let mut y = DVector::zeros(6);
        y[0] = 0.5 * s * d;
        y[2] = 1.0;
        y
    };
    let g1 = |s: f64| {
        let mut y = DVector::zeros(6);
        y[0] = (0.5 + 0.5 * s) * d;
        y[2] = 1.0;
        y
    };
    // On an explicit and a stiff integrator.
    let mut last = None;
    for method in [Method::Tsit45, Method::Bdf] {
        let solver = MultiArc::new(ShootingOptions {
            integrator: IntegratorOptions {
                method,
                ..Default::default()
            },
            ..Default::default()
        })
        .expect("valid");
        let s = solver
            .solve(
                &[arc(), arc()],
                &rules,
                &[Guess::Function(&g0), Guess::Function(&g1)],
            )
            .expect("solves");
        assert!(s.converged(), "{method}");
        let (t_half, j_half) = closed_form(d / 2.0, rho);
        for a in &s.arcs {
            let t = a.state(0.0)[2];
            assert!(
                (t - t_half).abs() < 1e-8 * t_half,
                "{method}: {t} vs {t_half}"
            );
            assert!((a.cost - j_half).abs() < 1e-8 * j_half, "{method}");
        }
        last = Some(s);
    }
    let s = last.expect("ran");
    // The costate of v jumps at the junction (the multiplier of v(τ) = 0).
    let jump = s.arcs[1].evaluate(0.0)[4] - s.arcs[0].evaluate(1.0)[4];
    assert!(jump.abs() > 1e-3, "λ_v should jump, jumped by {jump}");
}

#[test]
fn a_linear_sensitivity_condition_equals_the_matching_fixed_and_free_conditions() {
    // A = [1 0] on (S_q, S_v): S_q(tf) = 0 and S_v(tf) free, written two ways.
    let mut linear = test_case_one(true);
    linear
        .set_sensitivity_linear(&[0, 1], DMatrix::from_row_slice(1, 2, &[2.0, 0.0]))
        .expect("valid");
    let mut split = test_case_one(true);
    split
        .set_sensitivity_conditions(&[Boundary::Fixed(0.0), Boundary::Free])
        .expect("valid");
    let solver = MultipleShooting::default();
    let a = solver.solve(&linear, &Guess::Default).expect("solves");
    let b = solver.solve(&split, &Guess::Default).expect("solves");
    assert!(a.converged() && b.converged());
    assert!(
        (a.cost - b.cost).abs() < 1e-9 * b.cost,
        "{} vs {}",
        a.cost,
        b.cost
    );
    let (ya, yb) = (a.evaluate(0.0), b.evaluate(0.0));
    assert!((ya - yb).amax() < 1e-7);
    // And it is a real relaxation of S(tf) = 0.
    let full = solver
        .solve(&test_case_one(true), &Guess::Default)
        .expect("solves");
    assert!(b.cost < full.cost);
    // Rank-deficient or badly shaped matrices are errors.
    let mut p = test_case_one(true);
    assert!(
        p.set_sensitivity_linear(&[0, 1], DMatrix::zeros(1, 2))
            .is_err()
    );
    assert!(
        p.set_sensitivity_linear(&[0, 1], DMatrix::from_element(2, 2, 1.0))
            .is_err()
    );
    assert!(
        p.set_sensitivity_linear(&[0, 7], DMatrix::from_element(1, 2, 1.0))
            .is_err()
    );
}

#[test]
fn exact_friction_nominal_plan_moves_then_rests() {
    let options = ExactOptions::default();
    let plan = exact::nominal(&options).expect("solves");
    let structure = plan.structure();
    assert_eq!(structure.len(), 2);
    assert_eq!(structure[0].mode, ArcMode::Forward);
    assert_eq!(structure[1].mode, ArcMode::Stuck);
    let t_star = plan.motion_end();
    assert!(t_star > 1.0 && t_star < 1.5, "T* = {t_star}");
    check(&plan);
    // Independent check of the free-time condition H ≡ 0: the fixed-duration costs around T*
    // lie above J*, and their parabola has its vertex at T*.
    let h = 0.004;
    let costs: Vec<f64> = [-h, 0.0, h]
        .iter()
        .map(|dt| {
            let p = exact::arc_problem(1.0, Duration::Fixed(t_star + dt), false).expect("valid");
            let s = MultipleShooting::new(options.shooting.clone())
                .expect("valid")
                .solve(&p, &Guess::Solution(&plan.arcs[0].solution))
                .expect("solves");
            assert!(s.converged());
            s.cost
        })
        .collect();
    assert_abs_diff_eq!(costs[1], plan.cost, epsilon = 1e-9);
    assert!(costs[0] > plan.cost && costs[2] > plan.cost);
    let vertex =
        t_star - h * (costs[2] - costs[0]) / (2.0 * (costs[2] - 2.0 * costs[1] + costs[0]));
    assert!(
        (vertex - t_star).abs() < 1e-4,
        "vertex {vertex} vs T* {t_star}"
    );
    // The plan that moves all the time is only a local extremal: it costs more.
    let moving = exact::nominal_moving(&options).expect("solves");
    assert!(moving.cost > plan.cost + 0.05);
    check(&moving);
}

#[test]
fn exact_friction_nominal_plan_leaves_no_residual_on_the_exact_plant() {
    let plan = exact::nominal(&ExactOptions::default()).expect("solves");
    // Acceptance: ≤ 1e-4 rad at c = 5 on the event-driven plant with stiction.
    let peak5 = peak(&plan, 5.0);
    assert!(peak5 <= 1e-4, "peak residual {peak5:e}");
    let sim = simulate(&plan, 5.0);
    // The plant ends held at the target, after exactly one breakaway and one stick.
    assert_eq!(sim.final_mode, Mode::Stuck);
    let xf = sim.final_state();
    assert!(
        (xf[0] - std::f64::consts::FRAC_PI_2).abs() < 1e-6,
        "θm = {}",
        xf[0]
    );
    let stick = sim
        .switches()
        .find(|s| s.to == Mode::Stuck)
        .expect("sticks");
    assert_abs_diff_eq!(stick.time, plan.motion_end(), epsilon = 1e-4);
    // An off-nominal stiffness leaves a vibration that the plan does not remove.
    assert!(peak(&plan, 4.0) > 1e-2);
}

/// The direct method on the real plant, with no sensitivity conditions, is a second,
/// independent solution of the exact-friction nominal problem: same structure, same cost to the
/// accuracy of its control grid, and its cost lies above the indirect optimum.
#[test]
fn direct_shooting_on_the_real_plant_confirms_the_indirect_nominal_plan() {
    let indirect = exact::nominal(&ExactOptions::default()).expect("solves");
    let options = exact::direct_options();
    let guess = |t: f64| indirect.control(t)[0];
    let direct = exact::direct(guess, Desensitize::None, &options).expect("converges");
    assert!(direct.violation <= 1e-9, "violation {:e}", direct.violation);
    let gap = direct.cost - indirect.cost;
    // A piecewise-linear control on 60 intervals cannot beat the optimum, and comes within 2e-5.
    assert!(gap > -1e-9 && gap < 2e-5, "J direct - J indirect = {gap:e}");
    let arcs = direct.structure(1e-3);
    assert_eq!(
        arcs.iter().map(|a| a.mode).collect::<Vec<_>>(),
        vec![Mode::SlidingForward, Mode::Stuck]
    );
    assert!(
        (arcs[1].t_start - indirect.motion_end()).abs() < 2e-3,
        "stops at {} vs {}",
        arcs[1].t_start,
        indirect.motion_end()
    );
}

/// The robust exact-friction plan, by the indirect method (one forward arc ending in a stick,
/// vibration sensitivities zero after the stick's saltation), meets the acceptance criteria
/// of test case II on the real plant, and the direct method on the real plant, started from the
/// nominal plan, lands on the same plan.
#[test]
fn robust_plan_meets_the_criteria_and_both_methods_agree() {
    let options = ExactOptions::default();
    let nominal = exact::nominal(&options).expect("solves");
    let robust = exact::robust_vibration(&options).expect("solves");
    assert!(robust.residual_norm <= 1e-8);
    check(&robust);
    assert_eq!(
        robust
            .structure()
            .iter()
            .map(|a| a.mode)
            .collect::<Vec<_>>(),
        vec![ArcMode::Forward, ArcMode::Stuck]
    );
    let peak5 = peak(&robust, 5.0);
    assert!(peak5 <= 1e-3, "c = 5: {peak5:e}");
    for c in [4.0, 6.0] {
        let r = peak(&robust, c);
        let n = peak(&nominal, c);
        assert!(r <= 0.5 * n, "c = {c}: robust {r:e} vs nominal {n:e}");
    }
    // Robustness costs: the plan is dearer than the nominal one, and stops later.
    assert!(robust.cost > nominal.cost + 0.01);
    assert!(robust.motion_end() > nominal.motion_end() && robust.motion_end() < robust.tf);

    let guess = |t: f64| nominal.control(t)[0];
    let direct =
        exact::direct(guess, Desensitize::Vibration, &exact::direct_options()).expect("converges");
    assert_eq!(direct.desensitize, vec![0]);
    assert!(direct.violation <= 1e-9);
    let gap = direct.cost - robust.cost;
    assert!(gap > -1e-9 && gap < 1e-5, "J direct - J indirect = {gap:e}");
    let arcs = direct.structure(1e-3);
    let last = arcs.last().expect("arcs");
    assert_eq!(last.mode, Mode::Stuck, "ends at rest");
    let end = last.t_start;
    assert!(
        (end - robust.motion_end()).abs() < 2e-3,
        "{end} vs {}",
        robust.motion_end()
    );
    // S_θm', S_Γ, S_Γ' of the real plant vanish at tf (central differences, independent of
    // both planners), for both plans; S_θm is not constrained and agrees between them.
    let c = 5.0;
    let h = 1e-3 * c;
    let s_tf = |sim_plus: DVector<f64>, sim_minus: DVector<f64>| {
        (0..4)
            .map(|k| (sim_plus[k] - sim_minus[k]) / (2.0 * h))
            .collect::<Vec<_>>()
    };
    let si = s_tf(
        simulate(&robust, c + h).trajectory.state(robust.tf),
        simulate(&robust, c - h).trajectory.state(robust.tf),
    );
    let sn = s_tf(
        simulate(&nominal, c + h).trajectory.state(nominal.tf),
        simulate(&nominal, c - h).trajectory.state(nominal.tf),
    );
    // The nominal plan's S_Γ(tf) and S_Γ'(tf) are 0.29 and 3.1; the robust plans' are below
    // 1e-5 (the central differences' own error is a few 1e-6).
    assert!(
        sn[2].abs() > 0.1 && sn[3].abs() > 1.0,
        "nominal S(tf) = {sn:?}"
    );
    let sd = &direct.sensitivity[0];
    for (k, &s) in si.iter().enumerate().skip(1) {
        assert!(s.abs() < 1e-5, "indirect S_{k}(tf) = {s:e}");
        assert!(sd[k].abs() < 1e-6, "direct S_{k}(tf) = {:e}", sd[k]);
    }
    assert!((si[0] - sd[0]).abs() < 1e-4, "{} vs {}", si[0], sd[0]);
    // The same S(tf) from the AD jump maps of the event-driven flow (the stick's saltation
    // zeroes S_θm' and moves c S_θm' out of S_Γ'): the conditions the planner imposed before the
    // stick are what the real plant delivers after it.
    let tight = HybridOptions {
        breakpoints: robust.breakpoints(),
        integrator: IntegratorOptions {
            rtol: 1e-12,
            atol: 1e-12,
            ..IntegratorOptions::default()
        },
        ..HybridOptions::default()
    };
    let link = FlexibleLink::default();
    let es = friction::sensitivities(
        &link,
        &desens::friction::FrictionPlant::nominal_parameters(&link),
        &[0.0; 4],
        0.0,
        robust.tf,
        |t, u| u[0] = robust.control(t)[0],
        &[0],
        &tight,
    )
    .expect("differentiates");
    let stick = es.events.last().expect("one stick");
    assert!(stick.time > 1.5 && (stick.time - robust.motion_end()).abs() < 1e-6);
    for (k, &s_fd) in si.iter().enumerate().skip(1) {
        let s = es.sensitivity[(k, 0)];
        assert!(s.abs() < 1e-7, "S_{k}(tf) by the jump maps = {s:e}");
        assert_abs_diff_eq!(s, s_fd, epsilon = 1e-5);
    }
    assert_abs_diff_eq!(es.sensitivity[(0, 0)], si[0], epsilon = 1e-6);
    // Without the jump the link would keep a sensitivity c S_θm' in Γ'.
    let no_jump = es.sensitivity_without_jumps();
    assert!(no_jump[(3, 0)].abs() > 1e-2, "{}", no_jump[(3, 0)]);
}

#[test]
fn direct_planner_rejects_bad_input() {
    let defaults = exact::direct_options();
    let bad = [
        DirectOptions {
            intervals: 1,
            ..defaults.clone()
        },
        DirectOptions {
            cost_samples: 3,
            ..defaults.clone()
        },
        DirectOptions {
            parameter_step: f64::NAN,
            ..defaults.clone()
        },
    ];
    let vibration = Desensitize::Vibration;
    for o in &bad {
        assert!(matches!(
            exact::direct(|_| 0.5, vibration, o),
            Err(DirectError::InvalidOption { .. })
        ));
    }
    assert!(matches!(
        exact::direct(|_| f64::NAN, vibration, &defaults),
        Err(DirectError::InvalidGuess(_))
    ));
    // A budget too small to converge returns the last iterate rather than losing it.
    let tight = DirectOptions {
        inner_iterations: 1,
        outer_iterations: 1,
        ..defaults.clone()
    };
    match exact::direct(|t| if t < 1.0 { 0.8 } else { 0.3 }, vibration, &tight) {
        Err(DirectError::NotConverged {
            violation, last, ..
        }) => {
            assert!(violation > 1e-9);
            assert_eq!(last.controls.len(), 61);
            assert!(last.cost.is_finite());
        }
        other => panic!("expected NotConverged, got {other:?}"),
    }
}

/// The link's plans, now planned through the generic layer (`friction::plan` with the
/// after-stick conditions generated by AD), keep the numbers of the hand-derived planner they
/// replace: J to 1e-10, the peak residual on the real plant at c = 5 below 1e-9, and at c = 4 and
/// 6 within 1 % of the hand-derived plans' (nominal 0.15432 / 0.09550, robust 0.02723 / 0.01912).
#[test]
fn link_plans_on_the_generic_layer_keep_their_numbers() {
    let options = ExactOptions::default();
    let nominal = exact::nominal(&options).expect("solves");
    let robust = exact::robust_vibration(&options).expect("solves");
    assert!(
        (nominal.cost - 0.346_596_174_3).abs() < 1e-10,
        "{}",
        nominal.cost
    );
    assert!(
        (robust.cost - 0.372_249_738_9).abs() < 1e-10,
        "{}",
        robust.cost
    );
    assert!(nominal.residual_norm < 1e-9 && robust.residual_norm < 1e-9);
    for plan in [&nominal, &robust] {
        let p5 = peak(plan, 5.0);
        assert!(p5 <= 1e-9, "c = 5: {p5:e}");
    }
    for (plan, c, today) in [
        (&nominal, 4.0, 0.154_315_081_5),
        (&nominal, 6.0, 0.095_498_988_9),
        (&robust, 4.0, 0.027_227_818_3),
        (&robust, 6.0, 0.019_117_270_3),
    ] {
        let pc = peak(plan, c);
        assert!(
            (pc - today).abs() <= 0.01 * today,
            "c = {c}: {pc} vs {today}"
        );
    }
    // The robust plan's conditions are the generated ones: S_Γ = 0 and S_Γ' = c S_θm' before
    // the stick (S_θm free), so that S_θm' = S_Γ = S_Γ' = 0 after it.
    let s = robust.sensitivity(robust.motion_end()).expect("robust");
    assert!(s[2].abs() < 1e-8, "S_Γ = {}", s[2]);
    assert!((s[3] - 5.0 * s[1]).abs() < 1e-8, "{s:?}");
    assert!(s[0].abs() > 1e-4, "S_θm is free: {}", s[0]);
}
