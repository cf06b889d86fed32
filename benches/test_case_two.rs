//! Criterion benchmark: test case II (flexible link) with exact Coulomb friction.
//!
//! * `nominal_chain`: the exact nominal plan from the default guess,
//!   `exact::nominal(&ExactOptions::default())`;
//! * `nominal_moving`: the forward arc of fixed duration `tf` (the moving plan; before the
//!   coarse-to-fine chain it was the first stage of `nominal_chain`, now it is its fallback);
//! * `nominal_free_time_from_moving`: the free-duration arc solved from the moving plan (computed
//!   once, outside the timing) with `MultipleShooting::solve` at the default tolerances: the
//!   former second stage of `nominal_chain`, now its fallback;
//! * `chain_coarse` and `chain_fine`: the two parts of the coarse-to-fine chain that `nominal`
//!   runs, rebuilt here with the same settings (see `exact::nominal`): the fixed-duration
//!   arc at `tf/2` by one Newton step and the free-duration arc at loose tolerances; then one
//!   Newton step at the default tolerances from that arc (computed once, outside the timing);
//! * `former_two_stage_chain`: the nominal chain as it was before the coarse-to-fine chain
//!   (`MultipleShooting::solve` of the moving plan from the straight-line guess, then of the
//!   free-duration arc from it), for ratios measured in the same run;
//! * `robust_one_mode_forward_only`: `exact::robust_one_mode`, the forward-only robust
//!   stage (friction `+μr` everywhere, sensitivity-constraint continuation from the nominal plan).
//!   It is the start of the robust chain, not a valid exact-friction plan.
//! * `robust_vibration_chain`: the robust exact-friction plan from the default guess,
//!   `exact::robust_vibration(&ExactOptions::default())` (the nominal chain, then the
//!   σ-ramp of the sensitivity end conditions, coarse to fine);
//! * `robust_coarse` and `robust_fine`: its two robust stages, rebuilt here with the same
//!   settings: the nominal plan (computed once, outside the timing) embedded on 4 intervals and
//!   the σ-ramp there at loose tolerances; then Newton at the default tolerances on σ = 1 from
//!   that plan (computed once), its Jacobians integrated at 1e-6;
//! * `former_ramp_from_nominal`: the σ-ramp as it was before (`robust::ramp_from_nominal` at the
//!   default tolerances, exact Jacobians, from the nominal plan computed once), for ratios
//!   measured in the same run.
//!
//! The whole run takes about 75 s (plots are off, see `criterion_group!` below).
//!
//! Group `cart_friction` (the cart of `cases::cart_friction`, issue 11 item 4):
//! * `nominal_indirect`: `friction::plan::plan_nominal` of the cart from the default guess
//!   (target ≤ 50 ms);
//! * `nominal_direct_30`: the direct method's check of it on the event-driven plant, 30
//!   intervals, from the indirect plan's control (computed once, outside the timing);
//! * `robust_direct_30`: the robust plan by `friction::direct::plan_robust` (the one-mode
//!   robust arc, then the direct method on the event-driven plant, 30 intervals), the whole
//!   computation from the default guess (about 5 s per solve: 10 samples, flat sampling).

use criterion::{Criterion, SamplingMode, criterion_group, criterion_main};
use desens::cases::flexible_link::FlexibleLink;
use desens::cases::flexible_link::exact::{self, ExactOptions, arc_problem};
use desens::friction::plan::ModePlant;

type ArcPlant = ModePlant<FlexibleLink>;
use desens::free_time::Duration;
use desens::integrate::IntegratorOptions;
use desens::problem::Problem;
use desens::robust::{
    BvpSolver, RobustOptions, ShootingWithJacobianIntegrator, ramp_from_nominal,
    ramp_from_nominal_with,
};
use desens::shooting::{Guess, MultipleShooting, Nodes};
use desens::solution::Solution;
use nalgebra::DVector;
use std::hint::black_box;
use std::time::Duration as Time;

/// The integrator of `options` with tolerances at least `tol`.
fn loosened(options: &ExactOptions, tol: f64) -> IntegratorOptions {
    let mut integrator = options.shooting.integrator.clone();
    integrator.rtol = integrator.rtol.max(tol);
    integrator.atol = integrator.atol.max(tol);
    integrator
}

/// The coarse part of `exact::nominal`: the free-duration arc at loose tolerances.
fn coarse(options: &ExactOptions) -> Solution {
    let mut coarse = options.shooting.clone();
    coarse.nodes = Nodes::Uniform(4);
    coarse.integrator = loosened(options, 1e-6);
    coarse.nonlinear.tolerance = coarse.nonlinear.tolerance.max(1e-4);
    let mut one_step = coarse.clone();
    one_step.nonlinear.max_iterations = 1;
    let jacobian = loosened(options, 1e-4);
    let t = 0.5 * options.tf;
    let fixed = arc_problem(1.0, Duration::Fixed(t), false).expect("valid problem");
    let guess = |s: f64| {
        let mut y = DVector::zeros(fixed.dimension());
        y[0] = s * std::f64::consts::FRAC_PI_2;
        y[4] = t;
        y
    };
    let a = MultipleShooting::new(one_step)
        .expect("valid options")
        .solve_with_jacobian_integrator(&fixed, &Guess::Function(&guess), &jacobian)
        .expect("solves");
    let free = arc_problem(1.0, Duration::Free, false).expect("valid problem");
    let b = MultipleShooting::new(coarse)
        .expect("valid options")
        .solve_with_jacobian_integrator(&free, &Guess::Solution(&a), &jacobian)
        .expect("solves");
    assert!(b.converged());
    b
}

/// The problem of `exact::robust_vibration`: the free-duration forward arc,
/// desensitized w.r.t. `c`, with `S_θm(T)` free (`exact::vibration_problem`).
fn vibration_problem() -> Problem<ArcPlant> {
    exact::vibration_problem().expect("valid problem")
}

/// The coarse part of `exact::robust_vibration`: the nominal plan embedded on 4
/// intervals and the σ-ramp there at loose tolerances (Jacobians at 1e-3).
fn robust_coarse(
    options: &ExactOptions,
    robust: &Problem<ArcPlant>,
    nominal: &Solution,
) -> Solution {
    let mut coarse = options.shooting.clone();
    coarse.nodes = Nodes::Uniform(4);
    coarse.integrator = loosened(options, 1e-6);
    coarse.nonlinear.tolerance = coarse.nonlinear.tolerance.max(1e-4);
    let coarse = MultipleShooting::new(coarse).expect("valid options");
    let steps = ShootingWithJacobianIntegrator {
        shooting: coarse.clone(),
        jacobian: loosened(options, 1e-3),
    };
    let plan = ramp_from_nominal_with(
        robust,
        nominal.clone(),
        &coarse,
        &steps,
        &RobustOptions::default(),
    )
    .expect("ramps");
    assert!(plan.robust.converged());
    plan.robust
}

fn bench(c: &mut Criterion) {
    let options = ExactOptions::default();
    let solver = MultipleShooting::new(options.shooting.clone()).expect("valid options");
    let free = arc_problem(1.0, Duration::Free, false).expect("valid problem");
    let mut group = c.benchmark_group("test_case_two_exact");
    group.sample_size(20);
    group.warm_up_time(Time::from_secs(1));
    group.measurement_time(Time::from_secs(4));
    group.bench_function("nominal_chain", |b| {
        b.iter(|| black_box(exact::nominal(&options).expect("solves")))
    });
    group.bench_function("nominal_moving", |b| {
        b.iter(|| black_box(exact::nominal_moving(&options).expect("solves")))
    });
    let moving = exact::nominal_moving(&options).expect("solves");
    group.bench_function("nominal_free_time_from_moving", |b| {
        b.iter(|| {
            black_box(
                solver
                    .solve(&free, &Guess::Solution(&moving.arcs[0].solution))
                    .expect("solves"),
            )
        })
    });
    let fixed = arc_problem(1.0, Duration::Fixed(options.tf), false).expect("valid problem");
    let line = |s: f64| {
        let mut y = DVector::zeros(fixed.dimension());
        y[0] = s * std::f64::consts::FRAC_PI_2;
        y[4] = options.tf;
        y
    };
    group.bench_function("former_two_stage_chain", |b| {
        b.iter(|| {
            let moving = solver
                .solve(&fixed, &Guess::Function(&line))
                .expect("solves");
            let s = solver
                .solve(&free, &Guess::Solution(&moving))
                .expect("solves");
            assert!(s.converged());
            black_box(s)
        })
    });
    group.bench_function("chain_coarse", |b| b.iter(|| black_box(coarse(&options))));
    let warm = coarse(&options);
    let fine_jacobian = loosened(&options, 1e-6);
    group.bench_function("chain_fine", |b| {
        b.iter(|| {
            let s = solver
                .solve_with_jacobian_integrator(&free, &Guess::Solution(&warm), &fine_jacobian)
                .expect("solves");
            assert!(s.converged());
            black_box(s)
        })
    });
    group.finish();

    let mut group = c.benchmark_group("test_case_two_exact_robust");
    group.sample_size(10);
    group.warm_up_time(Time::from_secs(1));
    group.measurement_time(Time::from_secs(8));
    group.bench_function("robust_one_mode_forward_only", |b| {
        b.iter(|| black_box(exact::robust_one_mode(&options).expect("solves")))
    });
    group.finish();

    let mut group = c.benchmark_group("test_case_two_exact_robust_vibration");
    group.sample_size(10);
    group.warm_up_time(Time::from_secs(1));
    group.measurement_time(Time::from_secs(3));
    group.bench_function("robust_vibration_chain", |b| {
        b.iter(|| black_box(exact::robust_vibration(&options).expect("solves")))
    });
    let nominal = exact::nominal(&options).expect("solves");
    let robust = vibration_problem();
    group.bench_function("robust_coarse", |b| {
        b.iter(|| black_box(robust_coarse(&options, &robust, &nominal.arcs[0].solution)))
    });
    let warm = robust_coarse(&options, &robust, &nominal.arcs[0].solution);
    let fine = ShootingWithJacobianIntegrator {
        shooting: solver.clone(),
        jacobian: loosened(&options, 1e-6),
    };
    group.bench_function("robust_fine", |b| {
        b.iter(|| {
            let s = fine
                .solve_bvp(&robust, &Guess::Solution(&warm))
                .expect("solves");
            assert!(s.converged());
            black_box(s)
        })
    });
    group.sampling_mode(SamplingMode::Flat);
    group.bench_function("former_ramp_from_nominal", |b| {
        b.iter(|| {
            let s = solver
                .solve(
                    &robust.nominal(),
                    &Guess::Solution(&nominal.arcs[0].solution),
                )
                .expect("solves");
            let plan =
                ramp_from_nominal(&robust, s, &solver, &RobustOptions::default()).expect("ramps");
            assert!(plan.robust.converged());
            black_box(plan)
        })
    });
    group.finish();
}

fn cart(c: &mut Criterion) {
    use desens::cases::cart_friction::{
        CartFriction, direct_nominal, direct_options, direct_robust, task,
    };
    use desens::friction::plan::{PlanOptions, plan_nominal};
    let cart = CartFriction::default();
    let options = PlanOptions::default();
    let mut group = c.benchmark_group("cart_friction");
    group.sample_size(10);
    group.warm_up_time(Time::from_secs(1));
    group.measurement_time(Time::from_secs(3));
    group.bench_function("nominal_indirect", |b| {
        b.iter(|| black_box(plan_nominal(&cart, &task(), &options).expect("solves")))
    });
    let nominal = plan_nominal(&cart, &task(), &options).expect("solves");
    let direct = direct_options(30);
    group.bench_function("nominal_direct_30", |b| {
        b.iter(|| black_box(direct_nominal(|t| nominal.control(t)[0], &direct).expect("converges")))
    });
    group.sampling_mode(SamplingMode::Flat);
    group.bench_function("robust_direct_30", |b| {
        b.iter(|| black_box(direct_robust(30).expect("converges")))
    });
    group.finish();
}

criterion_group! {
    name = benches;
    // The HTML plots (plotters backend) took about 4 s per benchmark, half of the run; the
    // medians are in `target/criterion/*/*/new/estimates.json` without them.
    config = Criterion::default().without_plots();
    targets = bench, cart
}
criterion_main!(benches);
