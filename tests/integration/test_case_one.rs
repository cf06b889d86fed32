//! Test case I (Duffing spring–mass, test-cases.md): the plans themselves.
//!
//! * `λ(t0) = ∂J*/∂x0` by central finite differences of re-solves (nominal and robust);
//! * the planned `u*(t)` fed forward to the plant meets `x(tf) = 0`, and for the robust plan the
//!   re-integrated sensitivities meet `S(tf) = 0`;
//! * the robust plan leaves less residual vibration than the nominal one at every perturbed `k`
//!   in `[0.3, 1.7]`, simulated peak and energy amplitude agreeing;
//! * the numbers the README quotes (cross-checked with scipy's `solve_bvp`), and the direct and
//!   the continuation routes to the robust plan agree;
//! * a `Solution` round-trips through JSON and warm-starts the same problem in ≤ 1 iteration.

use crate::common::{TestCaseOnePlans, rel, test_case_one, test_case_one_plans};
use desens::cases::mass_spring::{FINAL_TIME, MassSpring};
use desens::integrate::{IntegratorOptions, VectorField, integrate};
use desens::problem::{Problem, ProblemBuilder};
use desens::shooting::{Guess, MultipleShooting};
use desens::simulate::{feed_forward, simulate};
use desens::solution::Solution;
use num_dual::Dual64;

fn plans() -> &'static TestCaseOnePlans {
    test_case_one_plans()
}

// ---------------------------------------------------------------------------------------------
// 4. λ(t0) = ∂J*/∂x0
// ---------------------------------------------------------------------------------------------

fn case_one_from(x0: [f64; 2], robust: bool) -> Problem<MassSpring> {
    ProblemBuilder::new(MassSpring::default())
        .horizon(0.0, FINAL_TIME)
        .initial_state(&x0)
        .final_state(&[0.0, 0.0])
        .desensitize(if robust { &["k"] } else { &[] })
        .build()
        .unwrap()
}

/// Central differences of the optimal cost under perturbations of the fixed initial state
/// (`h = 1e-5`, warm-started re-solves) reproduce the plant-state components of `λ(t0)`.
#[test]
fn initial_costate_is_the_gradient_of_the_optimal_cost() {
    let solver = MultipleShooting::default();
    let x0 = [0.0, 1.0];
    let h = 1e-5;
    for (robust, base) in [(false, &plans().nominal), (true, &plans().robust_direct)] {
        let l0 = base.initial_costate();
        assert_eq!(l0.len(), if robust { 4 } else { 2 });
        for i in 0..2 {
            let mut xp = x0;
            let mut xm = x0;
            xp[i] += h;
            xm[i] -= h;
            let jp = solver
                .solve(&case_one_from(xp, robust), &Guess::Solution(base))
                .unwrap();
            let jm = solver
                .solve(&case_one_from(xm, robust), &Guess::Solution(base))
                .unwrap();
            assert!(jp.converged() && jm.converged());
            let fd = (jp.cost - jm.cost) / (2.0 * h);
            let err = rel(l0[i], fd);
            println!(
                "{} λ_{i}(t0) = {:.10}, ∂J*/∂x0_{i} by FD = {fd:.10}, rel err {err:.1e}",
                if robust { "robust " } else { "nominal" },
                l0[i]
            );
            assert!(err < 1e-6, "λ_{i}(t0) = {} but ∂J/∂x0 = {fd}", l0[i]);
        }
    }
}

// ---------------------------------------------------------------------------------------------
// 5. Re-simulation of the plans on the nominal plant
// ---------------------------------------------------------------------------------------------

/// The augmented plant `z' = F(z, u_plan(t))` (plant and sensitivity equations) as a vector
/// field, driven by a plan's control.
struct Augmented<'a> {
    problem: &'a Problem<MassSpring>,
    plan: &'a Solution,
}

impl Augmented<'_> {
    fn u(&self, t: f64) -> f64 {
        self.plan.control(self.problem, t).unwrap()[0]
    }
}

impl VectorField for Augmented<'_> {
    fn dimension(&self) -> usize {
        self.problem.system().augmented_states()
    }
    fn rhs(&self, t: f64, y: &[f64], dy: &mut [f64]) {
        self.problem
            .system()
            .augmented_dynamics(t, y, &[self.u(t)], dy);
    }
    fn jacobian_vector(&self, t: f64, y: &[f64], v: &[f64], jv: &mut [f64]) {
        let yd: Vec<Dual64> = y.iter().zip(v).map(|(&a, &b)| Dual64::new(a, b)).collect();
        let mut out = vec![Dual64::from(0.0); y.len()];
        self.problem
            .system()
            .augmented_dynamics(t, &yd, &[Dual64::from(self.u(t))], &mut out);
        for (j, o) in jv.iter_mut().zip(&out) {
            *j = o.eps;
        }
    }
}

/// Final state of the plant at stiffness `k` under the plan's control on `[0, tf]`.
fn final_state(
    problem: &Problem<MassSpring>,
    plan: &Solution,
    k: f64,
    opts: &IntegratorOptions,
) -> [f64; 2] {
    let tr = simulate(
        problem.plant(),
        &[k, 1.0],
        &[0.0, 1.0],
        0.0,
        FINAL_TIME,
        |t, u: &mut [f64]| u.copy_from_slice(plan.control(problem, t).unwrap().as_slice()),
        opts,
    )
    .unwrap();
    let x = tr.last_state().unwrap();
    [x[0], x[1]]
}

/// Feeding `u*(t)` forward meets `x(tf) = 0` for both plans; the robust plan's sensitivities,
/// re-integrated with the augmented system and independently by central differences in `k` of
/// the simulated final state, vanish at `tf`, while the nominal plan's do not (and match the
/// `S_nominal(tf)` that `solve_robust` embeds).
#[test]
fn re_simulation_meets_the_boundary_conditions() {
    let p = plans();
    let opts = IntegratorOptions {
        rtol: 1e-12,
        atol: 1e-12,
        ..IntegratorOptions::default()
    };
    let nominal_problem = test_case_one(false);
    let robust_problem = test_case_one(true);
    for (name, problem, plan) in [
        ("nominal", &nominal_problem, &p.nominal),
        ("robust", &robust_problem, &p.chain.robust),
        ("robust (direct)", &robust_problem, &p.robust_direct),
    ] {
        let tr = feed_forward(problem, plan, &[1.0, 1.0], FINAL_TIME, &opts).unwrap();
        let xf = tr.last_state().unwrap();
        assert_eq!(*tr.times.last().unwrap(), FINAL_TIME);
        println!("{name}: simulated x(tf) = [{:.2e}, {:.2e}]", xf[0], xf[1]);
        assert!(xf.amax() < 1e-8, "{name}: x(tf) = {xf:?}");
        // The simulated trajectory follows the plan's own state.
        for i in 0..=8 {
            let t = FINAL_TIME * i as f64 / 8.0;
            let d = (tr.state(t) - plan.state(t)).amax();
            assert!(d < 1e-7, "{name}: |x_sim - x_plan| = {d:e} at t = {t}");
        }
    }

    // Sensitivities by the augmented system, along the robust plan, and along the nominal plan.
    let robust_plan = &p.chain.robust;
    let field = Augmented {
        problem: &robust_problem,
        plan: robust_plan,
    };
    let flow = integrate(
        &field,
        0.0,
        FINAL_TIME,
        &[0.0, 1.0, 0.0, 0.0],
        None,
        true,
        &opts,
    )
    .unwrap();
    let s_tf = [flow.y_end[2], flow.y_end[3]];
    println!(
        "robust: S(tf) by the augmented system = [{:.2e}, {:.2e}]",
        s_tf[0], s_tf[1]
    );
    assert!(
        s_tf[0].abs() < 1e-6 && s_tf[1].abs() < 1e-6,
        "S(tf) = {s_tf:?}"
    );
    for (t, z) in flow.steps.iter().step_by(5) {
        let s_plan = robust_plan.sensitivity(*t);
        let d = (z.rows(2, 2) - &s_plan).amax();
        assert!(d < 1e-6, "S_sim - S_plan = {d:e} at t = {t}");
    }

    // Sensitivities by finite differences in k of the plant simulation, for both plans.
    let hk = 1e-4;
    let fd_sensitivity = |problem: &Problem<MassSpring>, plan: &Solution| -> [f64; 2] {
        let xp = final_state(problem, plan, 1.0 + hk, &opts);
        let xm = final_state(problem, plan, 1.0 - hk, &opts);
        [(xp[0] - xm[0]) / (2.0 * hk), (xp[1] - xm[1]) / (2.0 * hk)]
    };
    let s_robust = fd_sensitivity(&robust_problem, robust_plan);
    let s_nominal = fd_sensitivity(&nominal_problem, &p.nominal);
    println!(
        "FD in k: robust S(tf) = [{:.2e}, {:.2e}], nominal S(tf) = [{:.4}, {:.4}], embedded S_nominal(tf) = {:?}",
        s_robust[0], s_robust[1], s_nominal[0], s_nominal[1], p.chain.nominal_sensitivity
    );
    assert!(
        s_robust[0].abs() < 1e-6 && s_robust[1].abs() < 1e-6,
        "{s_robust:?}"
    );
    assert!(
        s_nominal[0].hypot(s_nominal[1]) > 0.1,
        "the nominal plan should be sensitive to k: {s_nominal:?}"
    );
    for i in 0..2 {
        assert!(
            (s_nominal[i] - p.chain.nominal_sensitivity[i]).abs() < 1e-6,
            "S_nominal(tf) by FD {s_nominal:?} vs embedded {:?}",
            p.chain.nominal_sensitivity
        );
    }
}

// ---------------------------------------------------------------------------------------------
// 6. Robustness: residual vibration against the stiffness
// ---------------------------------------------------------------------------------------------

/// Observation window after tf [s].
const WINDOW: f64 = 15.0;

/// Peak residual vibration at stiffness `k`: (max |q| over `[tf, tf + 15 s]` of the simulation,
/// energy amplitude from the state at tf).
fn residual_vibration(problem: &Problem<MassSpring>, plan: &Solution, k: f64) -> (f64, f64) {
    let opts = IntegratorOptions::default();
    let tr = feed_forward(problem, plan, &[k, 1.0], FINAL_TIME + WINDOW, &opts).unwrap();
    assert_eq!(*tr.times.last().unwrap(), FINAL_TIME + WINDOW);
    let peak = tr.peak_abs(1, FINAL_TIME, FINAL_TIME + WINDOW, 16);
    let xf = tr.state(FINAL_TIME);
    let energy = MassSpring { k, m: 1.0 }.energy(xf.as_slice(), k);
    (peak, MassSpring::amplitude_from_energy(energy, k))
}

/// At every `k ∈ [0.3, 1.7]` (step 0.05) other than 1 the robust plan's peak residual vibration
/// is below the nominal plan's; at `k = 1` both are below 1e-7. The simulated peak agrees with
/// the energy amplitude `k (A²/2 + A⁴/4) = E(tf)`.
#[test]
fn robust_plan_reduces_residual_vibration() {
    let p = plans();
    let nominal_problem = test_case_one(false);
    let robust_problem = test_case_one(true);
    let mut worst_amp = 0.0_f64;
    let mut worst_ratio = 0.0_f64;
    for i in 0..=28 {
        let k = 0.3 + 0.05 * i as f64;
        let (pn, an) = residual_vibration(&nominal_problem, &p.nominal, k);
        let (pr, ar) = residual_vibration(&robust_problem, &p.chain.robust, k);
        for (peak, amp) in [(pn, an), (pr, ar)] {
            let d = (peak - amp).abs();
            if amp > 1e-6 {
                worst_amp = worst_amp.max(d / amp);
            }
            assert!(
                d <= 1e-4 * amp + 1e-9,
                "k = {k}: simulated peak {peak:e} vs energy amplitude {amp:e}"
            );
        }
        if i == 14 {
            println!("k = 1: nominal peak {pn:.2e}, robust peak {pr:.2e}");
            assert!(pn < 1e-7 && pr < 1e-7, "k = 1: {pn:e}, {pr:e}");
        } else {
            worst_ratio = worst_ratio.max(pr / pn);
            assert!(
                pr < pn,
                "k = {k:.2}: robust peak {pr:e} >= nominal peak {pn:e}"
            );
        }
        if i % 7 == 0 {
            println!("k = {k:.2}: nominal peak {pn:.4e}, robust peak {pr:.4e}");
        }
    }
    println!(
        "max robust/nominal peak ratio over k ≠ 1: {worst_ratio:.3}; max |peak - A|/A (A > 1e-6) = {worst_amp:.1e}"
    );
}

// ---------------------------------------------------------------------------------------------
// 7. The numbers the README quotes
// ---------------------------------------------------------------------------------------------

/// Nominal J = 0.58069023, robust J = 69.982408, u*(0) = -0.1152866 and -26.381912
/// (cross-checked with scipy's `solve_bvp`); the direct robust solve from the default guess and
/// `solve_robust` (continuation) converge to the same plan.
#[test]
fn pinned_numbers_of_test_case_one() {
    let p = plans();
    let nominal_problem = test_case_one(false);
    let robust_problem = test_case_one(true);
    let u0n = p.nominal.control(&nominal_problem, 0.0).unwrap()[0];
    println!(
        "nominal J = {:.10}, u*(0) = {u0n:.10}; robust J = {:.10} (direct {:.10}), u*(0) = {:.10}",
        p.nominal.cost,
        p.chain.robust.cost,
        p.robust_direct.cost,
        p.chain.robust.control(&robust_problem, 0.0).unwrap()[0]
    );
    assert!(rel(p.nominal.cost, 0.58069023) < 1e-7, "{}", p.nominal.cost);
    // The printed values have 7 and 8 significant digits: within half a unit of the last one.
    assert!((u0n - -0.1152866).abs() < 5e-8, "{u0n}");
    assert!(
        (p.chain.nominal.cost - p.nominal.cost).abs() < 1e-12,
        "solve_robust's nominal stage differs"
    );
    for (name, plan) in [
        ("continuation", &p.chain.robust),
        ("direct", &p.robust_direct),
    ] {
        assert!(rel(plan.cost, 69.982408) < 1e-6, "{name}: {}", plan.cost);
        let u0 = plan.control(&robust_problem, 0.0).unwrap()[0];
        assert!((u0 - -26.381912).abs() < 5e-7, "{name}: u*(0) = {u0}");
        assert_eq!(plan.desensitized, vec!["k".to_string()]);
        assert!(plan.boundary_residual < 1e-9);
    }
    // Same plan both ways: cost, u*(t), the whole y(t) including λ_S.
    let (a, b) = (&p.chain.robust, &p.robust_direct);
    assert!(rel(a.cost, b.cost) < 1e-9, "{} vs {}", a.cost, b.cost);
    let mut worst = 0.0_f64;
    for i in 0..=40 {
        let t = FINAL_TIME * i as f64 / 40.0;
        let ua = a.control(&robust_problem, t).unwrap()[0];
        let ub = b.control(&robust_problem, t).unwrap()[0];
        worst = worst.max((ua - ub).abs());
        let dy = (a.evaluate(t) - b.evaluate(t)).amax();
        assert!(dy < 1e-6, "y differs by {dy:e} at t = {t}");
    }
    println!("continuation vs direct: max |Δu| = {worst:.1e}");
    assert!(worst < 1e-7);
    // The robust plan costs far more effort than the nominal one.
    assert!(a.cost > 100.0 * p.nominal.cost);
}

// ---------------------------------------------------------------------------------------------
// 8. Serde
// ---------------------------------------------------------------------------------------------

/// A solution survives JSON, and the reloaded one warm-starts the same problem in at most one
/// Newton iteration to the same cost.
#[test]
fn solution_round_trips_through_json() {
    let p = plans();
    let solver = MultipleShooting::default();
    for (name, problem, plan) in [
        ("nominal", test_case_one(false), &p.nominal),
        ("robust", test_case_one(true), &p.chain.robust),
    ] {
        let text = plan.to_json().unwrap();
        let back = Solution::from_json(&text).unwrap();
        assert_eq!(back.method, plan.method);
        assert_eq!(back.nodes, plan.nodes);
        assert_eq!(back.knots.len(), plan.knots.len());
        assert_eq!(back.termination, plan.termination);
        assert_eq!(back.counters, plan.counters);
        assert_eq!(back.desensitized, plan.desensitized);
        // Values: serde_json parses floats to within an ulp or so unless its float_roundtrip
        // feature is on; allow a relative 1e-15.
        let mut worst = 0.0_f64;
        let mut bitwise = true;
        for (ka, kb) in plan.knots.iter().zip(&back.knots) {
            for (x, y) in
                ka.y.iter()
                    .chain(&ka.dy)
                    .chain(&ka.ddy)
                    .chain(&ka.u)
                    .chain([&ka.t])
                    .zip(
                        kb.y.iter()
                            .chain(&kb.dy)
                            .chain(&kb.ddy)
                            .chain(&kb.u)
                            .chain([&kb.t]),
                    )
            {
                bitwise &= x.to_bits() == y.to_bits();
                worst = worst.max((x - y).abs() / x.abs().max(1e-300));
            }
        }
        println!(
            "{name}: JSON {} bytes, bitwise identical: {bitwise}, max rel change {worst:.1e}",
            text.len()
        );
        assert!(worst <= 1e-15, "{name}: knots changed by {worst:e}");
        assert!(rel(back.cost, plan.cost) <= 1e-15);
        for i in 0..=10 {
            let t = FINAL_TIME * i as f64 / 10.0;
            let d = (back.evaluate(t) - plan.evaluate(t)).amax();
            assert!(
                d <= 1e-12,
                "{name}: dense output differs by {d:e} at t = {t}"
            );
        }
        let again = solver.solve(&problem, &Guess::Solution(&back)).unwrap();
        println!(
            "{name}: warm start from the reloaded solution: {} Newton iterations, J = {:.10}",
            again.counters.newton_iterations, again.cost
        );
        assert!(again.converged());
        assert!(again.counters.newton_iterations <= 1);
        assert!(rel(again.cost, plan.cost) < 1e-10);
    }
}
