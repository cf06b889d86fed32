//! Criterion benchmark: smooth plants solved by multiple shooting from the default guess, with
//! `fast_path: None` (Newton at the full tolerances, Jacobians as accurate as the residuals)
//! and with the default options (`*_fast_path`: coarse to fine, loose Jacobians) in the same
//! run:
//!
//! * `nominal`: test case I, the nominal plan;
//! * `robust_direct`: the desensitized plan straight from the default guess;
//! * `robust_continuation`: nominal solve, embedding and σ-ramp (`robust::solve_robust`);
//! * `oscillator_*`, `two_mass_*`: the README oscillator (2 states) and a two-mass plant
//!   (4 states), nominal and robust chain.
//!
//! Short run: `cargo bench --bench test_case_one -- --warm-up-time 1 --measurement-time 3`.
//! The ratio against scipy's `solve_bvp` is printed by
//! `cargo run --release --example solve_timing -- 11 --scipy`.

use criterion::{Criterion, criterion_group, criterion_main};
use desens::cases::mass_spring;
use desens::plant::Plant;
use desens::problem::Problem;
use desens::robust::{RobustOptions, solve_robust};
use desens::shooting::{Guess, MultipleShooting, ShootingOptions};
use std::hint::black_box;

#[path = "common/smooth_plants.rs"]
mod smooth_plants;

fn plant_rows<P: Plant + Clone>(
    group: &mut criterion::BenchmarkGroup<'_, criterion::measurement::WallTime>,
    name: &str,
    robust: &Problem<P>,
    solver: &MultipleShooting,
) {
    let nominal = robust.nominal();
    let options = RobustOptions::default();
    group.bench_function(format!("{name}_nominal"), |b| {
        b.iter(|| black_box(solver.solve(&nominal, &Guess::Default).expect("solves")))
    });
    group.bench_function(format!("{name}_robust_continuation"), |b| {
        b.iter(|| black_box(solve_robust(robust, solver, &options).expect("solves")))
    });
}

fn bench(c: &mut Criterion) {
    let solver = MultipleShooting::new(ShootingOptions {
        fast_path: None,
        ..Default::default()
    })
    .expect("valid");
    let fast = MultipleShooting::default();
    let nominal = mass_spring::problem(false).expect("test case I is valid");
    let robust = mass_spring::problem(true).expect("test case I is valid");
    let mut group = c.benchmark_group("test_case_one");
    group.sample_size(20);
    for (suffix, s) in [("", &solver), ("_fast_path", &fast)] {
        group.bench_function(format!("nominal{suffix}"), |b| {
            b.iter(|| black_box(s.solve(&nominal, &Guess::Default).expect("solves")))
        });
        group.bench_function(format!("robust_direct{suffix}"), |b| {
            b.iter(|| black_box(s.solve(&robust, &Guess::Default).expect("solves")))
        });
        let options = RobustOptions::default();
        group.bench_function(format!("robust_continuation{suffix}"), |b| {
            b.iter(|| black_box(solve_robust(&robust, s, &options).expect("solves")))
        });
    }
    plant_rows(
        &mut group,
        "oscillator",
        &smooth_plants::oscillator(),
        &fast,
    );
    plant_rows(&mut group, "two_mass", &smooth_plants::two_mass(), &fast);
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
