//! Criterion benchmark: test case I written in Rust ([`desens::cases::mass_spring::MassSpring`])
//! and as equations (`examples/problems/mass_spring_equations.json`, an
//! [`desens::expr::ExprPlant`]), in the same run:
//!
//! * `dynamics_{f64,dual1,dual2,dual3}/{rust,expr}`: 64 evaluations of `f` at `f64`,
//!   `Dual<f64>`, `Dual<Dual<f64>>` and `Dual<Dual<Dual<f64>>>`, along a chain of explicit
//!   Euler steps (each evaluation reads the state the previous one produced, as in an
//!   integrator: the latency of an evaluation). Independent calls measure something else: the
//!   Rust plant, inlined, overlaps consecutive calls in the processor, and `black_box(&x)` on
//!   a slice costs the plant that copies it (the equation plant's environment) a
//!   store-forwarding stall that the indexing Rust plant does not pay (docs/problem-files.md);
//! * `nominal/{rust,expr}`: the nominal plan by multiple shooting from the default guess;
//! * `robust/{rust,expr}`: the robust plan (nominal solve and σ-ramp).

use criterion::{Criterion, criterion_group, criterion_main};
use desens::cases::mass_spring;
use desens::plant::Plant;
use desens::problem_file::{CaseProblem, ProblemFile};
use desens::robust::{RobustOptions, solve_robust};
use desens::shooting::{Guess, MultipleShooting};
use num_dual::Dual;
use std::hint::black_box;

fn expression_file() -> ProblemFile {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/examples/problems/mass_spring_equations.json"
    );
    ProblemFile::load(std::path::Path::new(path)).expect("the example file parses")
}

/// Evaluations per `dynamics_*` iteration.
const STEPS: usize = 64;

/// `f` along `STEPS` explicit Euler steps from `(x, u, p)` (`x ← x + h f(x, u, p)`): each
/// evaluation reads the state the previous one produced, as in an integrator, so the time is
/// the latency of an evaluation, not the throughput of independent ones; the start goes
/// through `black_box` (no constant propagation).
fn along<P: Plant, T: desens::plant::Scalar>(plant: &P, start: &([T; 2], [T; 1], [T; 2])) -> T {
    let (x0, u, p) = black_box(start);
    let mut x = *x0;
    for _ in 0..STEPS {
        let mut dx = [T::from(0.0); 2];
        plant.dynamics(0.0, &x, u, p, &mut dx);
        x[0] += dx[0] * 1e-3;
        x[1] += dx[1] * 1e-3;
    }
    black_box(x[0])
}

fn bench(c: &mut Criterion) {
    let solver = MultipleShooting::default();
    let mut file = expression_file();
    let CaseProblem::Equations(expr_nominal) = file.problem().expect("valid") else {
        unreachable!("an equation plant")
    };
    file.desensitize = vec!["k".into()];
    let CaseProblem::Equations(expr_robust) = file.problem().expect("valid") else {
        unreachable!("an equation plant")
    };
    let rust_nominal = mass_spring::problem(false).expect("valid");
    let rust_robust = mass_spring::problem(true).expect("valid");
    let rust_plant = rust_nominal.plant().clone();
    let expr_plant = expr_nominal.plant().clone();

    let mut group = c.benchmark_group("expression_plant");
    group.sample_size(20);
    // `f` along 64 Euler steps (`dynamics_*` times the chain: divide by 64).
    type D1 = Dual<f64>;
    type D2 = Dual<D1>;
    type D3 = Dual<D2>;
    let lift0 = |v: f64, _d: f64| v;
    let lift1 = |v: f64, d: f64| D1::new(v, d);
    let lift2 = |v: f64, d: f64| D2::new(D1::new(v, d), D1::new(d, 0.5));
    let lift3 = |v: f64, d: f64| D3::new(lift2(v, d), D2::new(D1::new(0.1, d), D1::new(0.2, 0.3)));
    macro_rules! at_level {
        ($name:literal, $t:ty, $lift:expr) => {{
            let start: ([$t; 2], [$t; 1], [$t; 2]) = (
                [$lift(0.3, 1.0), $lift(-0.7, 0.0)],
                [$lift(0.2, 0.0)],
                [$lift(1.0, 0.0), $lift(1.0, 0.0)],
            );
            group.bench_function(concat!($name, "/rust"), |b| {
                b.iter(|| along(&rust_plant, &start))
            });
            group.bench_function(concat!($name, "/expr"), |b| {
                b.iter(|| along(&expr_plant, &start))
            });
        }};
    }
    // `f64` (simulation, the direct method) and the nested dual levels: `Dual<f64>`
    // (sensitivities, Jacobian–vector products), `Dual<Dual<f64>>` (∂H/∂z of a desensitized
    // problem) and `Dual<Dual<Dual<f64>>>` (its Hessian).
    at_level!("dynamics_f64", f64, lift0);
    at_level!("dynamics_dual1", D1, lift1);
    at_level!("dynamics_dual2", D2, lift2);
    at_level!("dynamics_dual3", D3, lift3);
    group.bench_function("nominal/rust", |b| {
        b.iter(|| {
            black_box(
                solver
                    .solve(&rust_nominal, &Guess::Default)
                    .expect("solves"),
            )
        })
    });
    group.bench_function("nominal/expr", |b| {
        b.iter(|| {
            black_box(
                solver
                    .solve(&expr_nominal, &Guess::Default)
                    .expect("solves"),
            )
        })
    });
    let options = RobustOptions::default();
    group.bench_function("robust/rust", |b| {
        b.iter(|| black_box(solve_robust(&rust_robust, &solver, &options).expect("solves")))
    });
    group.bench_function("robust/expr", |b| {
        b.iter(|| black_box(solve_robust(&expr_robust, &solver, &options).expect("solves")))
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
