//! Criterion benchmark: test case II (flexible link) with exact Coulomb friction.
//!
//! * `nominal_chain`: the exact nominal plan from the default guess,
//!   `exact_friction::nominal(&ExactOptions::default())` (both stages below);
//! * `nominal_moving`: its first stage alone, the forward arc of fixed duration `tf`;
//! * `nominal_free_time_from_moving`: its second stage alone, the free-duration arc solved from
//!   the moving plan (computed once, outside the timing);
//! * `robust_one_mode_forward_only`: `exact_friction::robust_one_mode`, the forward-only robust
//!   stage (friction `+μr` everywhere, sensitivity-constraint continuation from the nominal plan).
//!   It is the start of the robust chain, not a valid exact-friction plan.

use criterion::{Criterion, criterion_group, criterion_main};
use desens::cases::exact_friction::{self, ExactOptions, arc_problem};
use desens::free_time::Duration;
use desens::shooting::{Guess, MultipleShooting};
use std::hint::black_box;
use std::time::Duration as Time;

fn bench(c: &mut Criterion) {
    let options = ExactOptions::default();
    let mut group = c.benchmark_group("test_case_two_exact");
    group.sample_size(20);
    group.measurement_time(Time::from_secs(4));
    group.bench_function("nominal_chain", |b| {
        b.iter(|| black_box(exact_friction::nominal(&options).expect("solves")))
    });
    group.bench_function("nominal_moving", |b| {
        b.iter(|| black_box(exact_friction::nominal_moving(&options).expect("solves")))
    });
    let moving = exact_friction::nominal_moving(&options).expect("solves");
    let solver = MultipleShooting::new(options.shooting.clone()).expect("valid options");
    let free = arc_problem(1.0, Duration::Free, false).expect("valid problem");
    group.bench_function("nominal_free_time_from_moving", |b| {
        b.iter(|| {
            black_box(
                solver
                    .solve(&free, &Guess::Solution(&moving.arcs[0].solution))
                    .expect("solves"),
            )
        })
    });
    group.finish();

    let mut group = c.benchmark_group("test_case_two_exact_robust");
    group.sample_size(10);
    group.measurement_time(Time::from_secs(10));
    group.bench_function("robust_one_mode_forward_only", |b| {
        b.iter(|| black_box(exact_friction::robust_one_mode(&options).expect("solves")))
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
