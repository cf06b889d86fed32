//! The cart with Coulomb friction (issue 11, item 4), planned only through the public generic
//! exact-friction API, and the generated after-stick conditions of both friction plants.

use desens::cases::cart_friction::{CartFriction, FINAL_TIME, RESIDUAL_WINDOW, TARGET};
use desens::cases::flexible_link::FlexibleLink;
use desens::friction::plan::conditions::after_stick_conditions;
use desens::friction::plan::{
    ArcMode, FreeDirection, FrictionPlan, FrictionTask, PlanOptions, plan_nominal, plan_robust,
};
use desens::friction::{self, FrictionPlant};
use desens::hybrid::HybridOptions;
use nalgebra::DVector;

fn task() -> FrictionTask {
    FrictionTask {
        x0: vec![0.0; 4],
        xf: TARGET.to_vec(),
        tf: FINAL_TIME,
        desensitize: vec!["k".into()],
    }
}

fn peak_deflection(plan: &FrictionPlan<CartFriction>, k: f64) -> f64 {
    let cart = CartFriction::default();
    let mut p = cart.nominal_parameters();
    p[0] = k;
    let options = HybridOptions {
        breakpoints: plan.breakpoints(),
        ..HybridOptions::default()
    };
    let sim = friction::apply_plan(
        &cart,
        &p,
        &[0.0; 4],
        0.0,
        plan.tf,
        plan.tf + RESIDUAL_WINDOW,
        |t, u| u.copy_from_slice(plan.control(t).as_slice()),
        &options,
    )
    .expect("event-driven simulation");
    let traj = &sim.trajectory;
    let mut peak: f64 = 0.0;
    for i in 0..=4000 {
        let x = traj.state(plan.tf + RESIDUAL_WINDOW * i as f64 / 4000.0);
        peak = peak.max((x[0] - x[2]).abs());
    }
    peak
}

#[test]
fn cart_nominal_plan_is_exact_on_the_event_driven_plant() {
    let cart = CartFriction::default();
    let nominal = plan_nominal(&cart, &task(), &PlanOptions::default()).expect("nominal");
    // One forward arc over the whole horizon (the free optimum is longer than tf = 3 s).
    let structure = nominal.structure();
    assert_eq!(structure.len(), 1);
    assert_eq!(structure[0].mode, ArcMode::Forward);
    assert!((structure[0].t_end - FINAL_TIME).abs() < 1e-12);
    assert!(nominal.residual_norm < 1e-8);
    assert!(
        (nominal.cost - 0.9192676450).abs() < 1e-7,
        "{}",
        nominal.cost
    );
    // It breaks away at the start (|u(0)| > Fs) and arrives at rest.
    assert!(nominal.control(0.0)[0] > cart.stiction);
    let end = nominal.state(FINAL_TIME);
    assert!((end[0] - 1.0).abs() < 1e-9 && end[1].abs() < 1e-9);
    // Exact on the nominal plant (the event-driven simulator, stiction included) ...
    let peak = peak_deflection(&nominal, 2.0);
    assert!(peak <= 1e-6, "peak at k = 2: {peak:e}");
    // ... and not at all robust: a 20 % stiffness error leaves a real vibration.
    assert!(peak_deflection(&nominal, 2.4) > 1e-3);
}

#[test]
fn generated_conditions_reproduce_the_flexible_links_hand_derived_ones() {
    let link = FlexibleLink::default();
    let c = link.c;
    let xf = [std::f64::consts::FRAC_PI_2, 0.0, 0.0, 0.0];
    let after = after_stick_conditions(&link, &xf, &[2.0], 1.0, &[]).expect("conditions");
    let a = after.matrix();
    assert_eq!(a.nrows(), 3);
    // S ∥ [0, 1, 0, c] is annihilated, and the rows span {S_θm, S_Γ, S_Γ' − c S_θm'}.
    let along = DVector::from_vec(vec![0.0, 1.0, 0.0, c]);
    assert!((&a * &along).amax() < 1e-10 * c);
    for row in [
        [1.0, 0.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.0],
        [0.0, -c, 0.0, 1.0],
    ] {
        let r = DVector::from_vec(row.to_vec());
        let projected = a.transpose() * (&a * &r);
        assert!(
            (projected - &r).amax() < 1e-9 * c,
            "{row:?} not in the row space"
        );
    }
    // Leaving the rest position S_θm free gives the link's robust_vibration conditions.
    let free = [FreeDirection {
        direction: vec![1.0, 0.0, 0.0, 0.0],
        reason: "rest position".into(),
    }];
    let after = after_stick_conditions(&link, &xf, &[2.0], 1.0, &free).expect("conditions");
    let a = after.matrix();
    assert_eq!(a.nrows(), 2);
    assert!((&a * DVector::from_vec(vec![1.0, 0.0, 0.0, 0.0])).amax() < 1e-12);
    assert!((&a * &along).amax() < 1e-10 * c);
    assert_eq!(after.free.len(), 2);
}

#[test]
fn bad_tasks_are_typed_errors() {
    let cart = CartFriction::default();
    let mut bad = task();
    bad.xf = vec![1.0, 0.5, 1.0, 0.0];
    assert!(plan_nominal(&cart, &bad, &PlanOptions::default()).is_err());
    let mut bad = task();
    bad.tf = -1.0;
    assert!(plan_nominal(&cart, &bad, &PlanOptions::default()).is_err());
    let mut bad = task();
    bad.desensitize.clear();
    assert!(plan_robust(&cart, &bad, &PlanOptions::default()).is_err());
}

/// The sensitivities the cart can reach: while it slides the friction force does not depend on
/// k, so the centre of mass does not either (`M S_xc + m S_xp ≡ 0`, `M S_vc + m S_vp ≡ 0`), and
/// of the three generated after-stick conditions `S_xc = S_xp = S_vp = 0` only two act; a rest
/// breaks the invariants and all three act.
#[test]
fn cart_after_stick_conditions_act_on_the_reachable_sensitivities_only() {
    use desens::friction::plan::conditions::{SampledArc, reachable_sensitivities};
    let cart = CartFriction::default();
    let samples: Vec<(Vec<f64>, Vec<f64>)> = (0..=20)
        .map(|i| {
            let s = i as f64 / 20.0;
            (vec![s, 0.5, 0.8 * s, 0.4], vec![1.0])
        })
        .collect();
    let sliding = [SampledArc {
        mode: ArcMode::Forward,
        samples: samples.clone(),
    }];
    let basis = reachable_sensitivities(&cart, 0, &sliding).expect("subspace");
    assert_eq!(basis.ncols(), 2, "sliding: a 2-dimensional subspace");
    let (big, small) = (cart.cart_mass, cart.payload_mass);
    for c in [[big, 0.0, small, 0.0], [0.0, big, 0.0, small]] {
        let c = DVector::from_vec(c.to_vec());
        assert!(
            (basis.transpose() * &c).amax() < 1e-12,
            "{c:?} is not an invariant"
        );
    }
    let raw = after_stick_conditions(&cart, &TARGET, &[0.0], 1.0, &[]).expect("conditions");
    assert_eq!(raw.matrix().nrows(), 3);
    let restricted = raw.restricted_to(&basis).expect("restricted");
    assert_eq!(restricted.matrix().nrows(), 2);
    assert_eq!(restricted.invariants.len(), 2);
    // The restricted conditions have full rank on the subspace, and every S in the subspace
    // that satisfies them satisfies all three generated ones.
    let on = restricted.matrix() * &basis;
    assert!(on.clone().svd(false, false).singular_values.min() > 1e-6);
    // With a rest in between (stop, stuck, breakaway) the invariants are gone.
    let rest = [
        SampledArc {
            mode: ArcMode::Forward,
            samples: samples.clone(),
        },
        SampledArc {
            mode: ArcMode::Stuck,
            samples: samples
                .iter()
                .map(|(x, u)| (vec![x[0], 0.0, x[2], x[3]], u.clone()))
                .collect(),
        },
        SampledArc {
            mode: ArcMode::Forward,
            samples,
        },
    ];
    let basis = reachable_sensitivities(&cart, 0, &rest).expect("subspace");
    assert_eq!(basis.ncols(), 4);
    let restricted = raw.restricted_to(&basis).expect("restricted");
    assert_eq!(restricted.matrix().nrows(), 3);
    assert!(restricted.invariants.is_empty());
}

/// The direct method on the event-driven plant (no arcs, no costates), started from the
/// indirect nominal plan's control, confirms its cost: J on grids of 15, 30 and 60 intervals
/// lies above the indirect optimum and converges to it like h⁴ (the cost error is quadratic in
/// the O(h²) control error): relative gaps 2.3e-5, 1.3e-6, 8.2e-8.
#[test]
fn direct_method_confirms_the_cart_nominal_plan() {
    use desens::friction::Mode;
    use desens::friction::direct::{self, DirectOptions, SensitivityConditions};
    let cart = CartFriction::default();
    let indirect = plan_nominal(&cart, &task(), &PlanOptions::default()).expect("nominal");
    let j_star = indirect.cost;
    let mut gaps = Vec::new();
    for intervals in [15, 30, 60] {
        // 1e-8 m: the simulator's noise (rtol = 1e-11) keeps the multiplier iteration near
        // 1e-9 on the finest grid.
        let options = DirectOptions {
            intervals,
            tolerance: 1e-8,
            ..DirectOptions::default()
        };
        let plan = direct::plan(
            &cart,
            &task(),
            &SensitivityConditions::None,
            |t, u| u[0] = indirect.control(t)[0],
            &options,
        )
        .expect("direct nominal");
        let gap = (plan.cost - j_star) / j_star;
        eprintln!(
            "N = {intervals}: J = {:.10}, relative gap {gap:.3e}, violation {:.1e}, {} LM iterations, {} simulations, structure {:?}",
            plan.cost,
            plan.violation,
            plan.iterations,
            plan.simulations,
            plan.structure(1e-3)
        );
        assert!(plan.violation <= 1e-8, "violation {:e}", plan.violation);
        assert!(gap > -1e-9, "N = {intervals}: below the optimum: {gap:e}");
        // The arcs: one forward slide over the whole horizon, as the indirect plan.
        let arcs = plan.structure(1e-3);
        assert_eq!(arcs[0].mode, Mode::SlidingForward, "{arcs:?}");
        assert!(
            arcs.iter()
                .all(|a| a.mode == Mode::SlidingForward || a.t_start > 2.9),
            "{arcs:?}"
        );
        gaps.push(gap);
    }
    assert!(gaps[0] < 1e-4, "15 intervals: {:e}", gaps[0]);
    assert!(gaps[1] < 1e-5, "30 intervals: {:e}", gaps[1]);
    // Fourth order: halving h divides the gap by about 16.
    assert!(
        gaps[0] > 10.0 * gaps[1] && gaps[1] > 10.0 * gaps[2],
        "{gaps:?}"
    );
}

/// Penalised sensitivity conditions (`DirectOptions::soft_conditions`): `w = 0` gives the
/// nominal plan back, and a larger weight buys a smaller `|S(tf)|` with more effort, on the
/// event-driven cart (15 intervals: w = 0, 1, 10, 100 give J = 0.9193, 0.9211, 1.0107, 1.9786 and
/// |S_k(tf)| = 0.392, 0.382, 0.329, 0.241). Test case II's `multi_model_penalty` range plan is
/// made this way.
#[test]
fn soft_sensitivity_conditions_trade_effort_against_sensitivity() {
    use desens::friction::direct::{self, DirectError, DirectOptions, SensitivityConditions};
    let cart = CartFriction::default();
    let indirect = plan_nominal(&cart, &task(), &PlanOptions::default()).expect("nominal");
    let solve = |soft: Option<f64>, conditions: &SensitivityConditions| {
        let options = DirectOptions {
            intervals: 15,
            tolerance: 1e-7,
            soft_conditions: soft,
            ..DirectOptions::default()
        };
        direct::plan(
            &cart,
            &task(),
            conditions,
            |t, u| u[0] = indirect.control(t)[0],
            &options,
        )
    };
    let nominal = solve(None, &SensitivityConditions::None).expect("direct nominal");
    let s_norm =
        |p: &direct::DirectPlan| p.sensitivity[0].iter().map(|v| v * v).sum::<f64>().sqrt();
    let mut last: Option<(f64, f64)> = None;
    for w in [0.0, 1.0, 10.0, 100.0] {
        let plan = solve(Some(w), &SensitivityConditions::Full).expect("soft plan");
        let (j, s) = (plan.cost, s_norm(&plan));
        eprintln!(
            "w = {w}: J = {j:.8}, |S(tf)| = {s:.4e}, violation {:.1e}",
            plan.violation
        );
        // Only x(tf) = x_f is a constraint.
        assert!(plan.violation <= 1e-7, "violation {:e}", plan.violation);
        match last {
            None => assert!(
                ((j - nominal.cost) / nominal.cost).abs() < 1e-7,
                "w = 0: J = {j} vs nominal {}",
                nominal.cost
            ),
            Some((j0, s0)) => {
                assert!(j > j0 * (1.0 + 1e-6), "w = {w}: J = {j} not above {j0}");
                assert!(
                    s < s0 * (1.0 - 1e-3),
                    "w = {w}: |S| = {s:e} not below {s0:e}"
                );
            }
        }
        last = Some((j, s));
    }
    let bad = DirectOptions {
        soft_conditions: Some(-1.0),
        ..DirectOptions::default()
    };
    assert!(matches!(
        bad.validate(),
        Err(DirectError::InvalidOption {
            name: "soft_conditions",
            ..
        })
    ));
}

/// The robust cart plan (issue 11, item 4) by the generic robust direct method
/// (`friction::direct::plan_robust`): from the one-mode robust arc of the indirect planner, with
/// `x(tf) = x_f` and the generated after-stick conditions on the event-driven plant. Checked on
/// the real plant: exact at the nominal `k`, at most half the nominal plan's residual vibration
/// at `k = 1.6` and `2.4`, and its terminal sensitivity, recomputed independently by the event
/// sensitivities through every jump (not the central differences the method used), meets the
/// conditions far below the nominal plan's.
#[test]
fn robust_direct_plan_of_the_cart_desensitizes_the_real_plant() {
    use desens::cases::cart_friction::{direct_robust, peak_deflection as peak};
    use desens::friction::Mode;
    use desens::integrate::IntegratorOptions;
    let cart = CartFriction::default();
    let nominal = plan_nominal(&cart, &task(), &PlanOptions::default()).expect("nominal");
    let robust = direct_robust(30).expect("robust direct plan");
    let plan = &robust.plan;
    eprintln!(
        "robust direct: J = {:.8} (guess {:.4}, {:?}), violation {:.1e}, {} LM iterations, {} simulations, structure {:?}",
        plan.cost,
        robust.guess_cost,
        robust.guess_structure,
        plan.violation,
        plan.iterations,
        plan.simulations,
        plan.structure(1e-3)
    );
    assert!(plan.violation <= 1e-9, "violation {:e}", plan.violation);
    // The robust plan costs about 20 times the nominal one (18.26 against 0.919).
    assert!(
        plan.cost > 15.0 * nominal.cost && plan.cost < 25.0 * nominal.cost,
        "J = {}",
        plan.cost
    );
    // The structure the direct method found: forward, then four reversals.
    let (reversals, _rests) = plan.reversals_and_rests(1e-3);
    assert_eq!(reversals, 4, "{:?}", plan.structure(1e-3));
    assert_eq!(plan.structure(1e-3)[0].mode, Mode::SlidingForward);
    // Exact on the nominal plant, robust off it.
    let robust_peak =
        |k: f64| peak(|t, u| u[0] = plan.control(t)[0], plan.nodes(), k).expect("simulation");
    let at_nominal = robust_peak(2.0);
    assert!(at_nominal <= 1e-6, "peak at k = 2: {at_nominal:e}");
    for k in [1.6, 2.4] {
        let (r, n) = (robust_peak(k), peak_deflection(&nominal, k));
        eprintln!("k = {k}: peak deflection robust {r:.4e} m, nominal {n:.4e} m");
        assert!(r <= 0.5 * n, "k = {k}: robust {r:e} vs nominal {n:e}");
    }
    // S_k(tf) through the saltation matrices of every event, at tight tolerances.
    let options = HybridOptions {
        breakpoints: plan.nodes(),
        integrator: IntegratorOptions {
            rtol: 1e-12,
            atol: 1e-12,
            ..IntegratorOptions::default()
        },
        ..HybridOptions::default()
    };
    let s = |control: &dyn Fn(f64, &mut [f64])| {
        friction::sensitivities(
            &cart,
            &cart.nominal_parameters(),
            &[0.0; 4],
            0.0,
            FINAL_TIME,
            control,
            &[0],
            &options,
        )
        .expect("event sensitivities")
        .sensitivity
    };
    let robust_s = s(&|t, u| u[0] = plan.control(t)[0]);
    let nominal_s = s(&|t, u| u.copy_from_slice(nominal.control(t).as_slice()));
    let conditions = [0, 2, 3];
    let worst = conditions.map(|i| robust_s[(i, 0)].abs());
    let nominal_worst = conditions.map(|i| nominal_s[(i, 0)].abs());
    eprintln!("S_k(tf): robust {robust_s:?}, nominal {nominal_s:?}");
    for (r, n) in worst.iter().zip(&nominal_worst) {
        assert!(
            *r <= 1e-4 && *r <= 1e-3 * n,
            "S: robust {worst:?}, nominal {nominal_worst:?}"
        );
    }
}

/// The generic robust direct method on the second friction plant, the flexible link of test
/// case II, with its own recipe (the rest position `S_θm` free) and its state cost `(Γ/c)²/2` as
/// residuals: a direct method on the event-driven plant against the indirect robust plan
/// (`J = 0.3722497389`), through the same public function as the cart's.
#[test]
fn robust_direct_plan_of_the_flexible_link_matches_its_indirect_plan() {
    use desens::cases::flexible_link::exact::{
        ExactOptions, rest_position_free, task as link_task,
    };
    use desens::cases::flexible_link::{FINAL_TIME as LINK_TF, FlexibleLink};
    use desens::friction::direct::{self, DirectOptions, StateResiduals};
    use std::sync::Arc;
    let link = FlexibleLink::default();
    let c0 = link.c;
    let residuals = StateResiduals {
        count: 1,
        residuals: Arc::new(move |_t, x, out| out[0] = x[2] / c0),
    };
    let plan_options = ExactOptions::default().plan_options(vec![rest_position_free()]);
    let robust = direct::plan_robust(
        &link,
        &link_task(LINK_TF, true),
        &plan_options,
        Some(residuals),
        &DirectOptions::robust(60),
    )
    .expect("robust direct plan of the link");
    let plan = &robust.plan;
    let j_indirect = 0.3722497389;
    let gap = (plan.cost - j_indirect) / j_indirect;
    eprintln!(
        "link robust direct: J = {:.10} (indirect {j_indirect}, relative {gap:.2e}; guess {:.10}), violation {:.1e}, {} LM iterations, {} simulations, conditions {:?}, structure {:?}",
        plan.cost,
        robust.guess_cost,
        plan.violation,
        plan.iterations,
        plan.simulations,
        robust.after_stick.generated,
        plan.structure(1e-3)
    );
    assert!(plan.violation <= 1e-9, "violation {:e}", plan.violation);
    assert!(
        gap.abs() < 1e-4,
        "J = {} vs indirect {j_indirect}",
        plan.cost
    );
    // The guess is the indirect robust plan itself (one forward arc, then rest).
    assert!(((robust.guess_cost - j_indirect) / j_indirect).abs() < 1e-8);
    // After the stick the vibration sensitivities vanish on the real plant.
    let s = &plan.sensitivity[0];
    assert!(
        s[1].abs() < 1e-8 && s[2].abs() < 1e-8 && s[3].abs() < 1e-8,
        "S(tf) = {s:?}"
    );
}

/// The generic ε-continuation of `friction::smoothed` on the second friction plant: the cart's
/// smoothed nominal plans tend to its exact-friction nominal plan as ε → 0 (`J` converges like
/// O(ε) to 0.9192676450, from below: the smoothed friction is weaker), and the plan at the
/// smallest ε, replayed on the event-driven plant, brings the cart and payload close to rest at
/// the target.
#[test]
fn smoothed_chain_of_the_cart_tends_to_its_exact_plan() {
    use desens::friction::smoothed::{SmoothedOptions, SmoothingModel, eps_continuation};
    let cart = CartFriction::default();
    let nominal_task = FrictionTask {
        desensitize: Vec::new(),
        ..task()
    };
    let targets = [0.1, 0.03, 0.01];
    let plans = eps_continuation(
        &cart,
        &nominal_task,
        SmoothingModel::Tanh,
        &targets,
        &SmoothedOptions::default(),
    )
    .expect("the chain reaches ε = 0.01");
    let exact = plan_nominal(&cart, &task(), &PlanOptions::default())
        .expect("exact")
        .cost;
    let gaps: Vec<f64> = plans.iter().map(|p| exact - p.cost()).collect();
    for (p, g) in plans.iter().zip(&gaps) {
        eprintln!(
            "cart smoothed ε = {}: J = {:.10} (exact {exact:.10}, gap {g:.3e}), {} intervals",
            p.eps,
            p.cost(),
            p.nodes.len() - 1
        );
        assert!(p.solution.boundary_residual <= 1e-8);
    }
    assert!(gaps.iter().all(|&g| g > 0.0), "{gaps:?}");
    assert!(gaps[0] > gaps[1] && gaps[1] > gaps[2], "{gaps:?}");
    // O(ε): the gap shrinks about as ε does (ratio 0.1/0.01 = 10 over the chain).
    let order = (gaps[0] / gaps[2]).ln() / (targets[0] / targets[2]).ln();
    assert!(order > 0.7 && order < 1.3, "observed order {order}");
    let last = plans.last().expect("plans");
    let options = HybridOptions::default();
    let p = cart.nominal_parameters();
    let sim = friction::feed_forward(
        &cart,
        &p,
        &last.problem,
        &last.solution,
        FINAL_TIME + 1.0,
        &options,
    )
    .expect("replays");
    let end = sim.trajectory.state(FINAL_TIME);
    let miss = (0..4)
        .map(|i| (end[i] - TARGET[i]).abs())
        .fold(0.0, f64::max);
    eprintln!("cart smoothed ε = 0.01 on the event-driven plant: |x(tf) - xf| = {miss:.3e}");
    assert!(miss < 1e-2, "{miss}");
}
