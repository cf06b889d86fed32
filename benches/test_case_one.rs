//! Criterion benchmark: test case I solved by multiple shooting from the default guess.
//!
//! * `nominal`: the nominal plan;
//! * `robust_direct`: the desensitized plan straight from the default guess;
//! * `robust_continuation`: nominal solve, embedding and σ-ramp (`robust::solve_robust`).

use criterion::{Criterion, criterion_group, criterion_main};
use desens::cases::mass_spring;
use desens::robust::{RobustOptions, solve_robust};
use desens::shooting::{Guess, MultipleShooting};
use std::hint::black_box;

fn bench(c: &mut Criterion) {
    let solver = MultipleShooting::default();
    let nominal = mass_spring::problem(false).expect("test case I is valid");
    let robust = mass_spring::problem(true).expect("test case I is valid");
    let mut group = c.benchmark_group("test_case_one");
    group.sample_size(20);
    group.bench_function("nominal", |b| {
        b.iter(|| black_box(solver.solve(&nominal, &Guess::Default).expect("solves")))
    });
    group.bench_function("robust_direct", |b| {
        b.iter(|| black_box(solver.solve(&robust, &Guess::Default).expect("solves")))
    });
    let options = RobustOptions::default();
    group.bench_function("robust_continuation", |b| {
        b.iter(|| black_box(solve_robust(&robust, &solver, &options).expect("solves")))
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
