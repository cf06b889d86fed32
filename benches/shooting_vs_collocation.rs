//! Criterion benchmark: multiple shooting against collocation at matched accuracy.
//!
//! For each case a tight reference cost `J_ref` is computed first (collocation at tolerance
//! 1e-11 and shooting at rtol = atol = 1e-12 must agree). Each method is then run at the loosest
//! tolerance of its ladder whose cost error `|J - J_ref| / J_ref` is below `TARGET`, so both are
//! timed at the same accuracy. The chosen tolerances, the errors and the work counters are
//! printed beside the timings.

use criterion::{Criterion, criterion_group, criterion_main};
use desens::cases::mass_spring::{self, MassSpring};
use desens::collocation::{Collocation, CollocationOptions};
use desens::integrate::IntegratorOptions;
use desens::problem::Problem;
use desens::shooting::{Guess, MultipleShooting, ShootingOptions};
use desens::solution::Solution;
use std::hint::black_box;

/// Required relative accuracy of the cost.
const TARGET: f64 = 1e-8;

fn shooting(tol: f64) -> MultipleShooting {
    let options = ShootingOptions {
        integrator: IntegratorOptions {
            rtol: tol,
            atol: tol,
            ..Default::default()
        },
        ..Default::default()
    };
    MultipleShooting::new(options).expect("valid options")
}

fn collocation(tol: f64) -> Collocation {
    Collocation::new(CollocationOptions {
        tolerance: tol,
        ..Default::default()
    })
    .expect("valid options")
}

fn describe(name: &str, s: &Solution, j_ref: f64) -> f64 {
    let err = (s.cost - j_ref).abs() / j_ref.abs();
    println!(
        "  {name:<34} J = {:.12}  rel. error {err:.1e}  nodes {:>4}  Newton {:>2}  rhs {:>7}  jvp {:>7}  steps {:>6}",
        s.cost,
        s.nodes.len(),
        s.counters.newton_iterations,
        s.counters.rhs_evaluations,
        s.counters.jacobian_vector_products,
        s.counters.integration_steps,
    );
    err
}

/// The loosest tolerance of `ladder` whose solve meets the target.
fn matched<F: Fn(f64) -> Option<Solution>>(
    name: &str,
    ladder: &[f64],
    j_ref: f64,
    solve: F,
) -> f64 {
    for &tol in ladder {
        if let Some(s) = solve(tol)
            && describe(&format!("{name} tol {tol:.0e}"), &s, j_ref) <= TARGET
        {
            return tol;
        }
    }
    *ladder.last().expect("non-empty ladder")
}

fn case(c: &mut Criterion, label: &str, problem: &Problem<MassSpring>) {
    let reference = collocation(1e-11)
        .solve(problem, &Guess::Default)
        .expect("reference solves");
    let check = shooting(1e-12)
        .solve(problem, &Guess::Default)
        .expect("reference solves");
    let j_ref = reference.cost;
    println!(
        "\n{label}: J_ref = {j_ref:.13} (collocation 1e-11); shooting at 1e-12 differs by {:.1e}",
        (check.cost - j_ref).abs() / j_ref
    );
    let shoot_tol = matched(
        "shooting",
        &[1e-6, 1e-7, 1e-8, 1e-9, 1e-10, 1e-11],
        j_ref,
        |t| shooting(t).solve(problem, &Guess::Default).ok(),
    );
    let coll_tol = matched(
        "collocation",
        &[1e-5, 1e-6, 1e-7, 1e-8, 1e-9, 1e-10],
        j_ref,
        |t| collocation(t).solve(problem, &Guess::Default).ok(),
    );
    let shoot = shooting(shoot_tol);
    let coll = collocation(coll_tol);
    let mut group = c.benchmark_group(format!("shooting_vs_collocation/{label}"));
    group.sample_size(20);
    group.bench_function(format!("shooting_tol_{shoot_tol:.0e}"), |b| {
        b.iter(|| black_box(shoot.solve(problem, &Guess::Default).expect("solves")))
    });
    group.bench_function(format!("collocation_tol_{coll_tol:.0e}"), |b| {
        b.iter(|| black_box(coll.solve(problem, &Guess::Default).expect("solves")))
    });
    // The fixed-tolerance targets: collocation at 1e-8.
    let coll_default = collocation(1e-8);
    group.bench_function("collocation_tol_1e-8", |b| {
        b.iter(|| {
            black_box(
                coll_default
                    .solve(problem, &Guess::Default)
                    .expect("solves"),
            )
        })
    });
    group.finish();
}

fn bench(c: &mut Criterion) {
    let nominal = mass_spring::problem(false).expect("valid");
    let robust = mass_spring::problem(true).expect("valid");
    case(c, "test_case_one_nominal", &nominal);
    case(c, "test_case_one_robust", &robust);
}

criterion_group!(benches, bench);
criterion_main!(benches);
