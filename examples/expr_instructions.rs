//! Instruction-count probe for the equation plant (`docs/problem-files.md`, "Speed of an
//! equation plant"): evaluates test case I's dynamics, written in Rust or as equations, `COUNT`
//! times at one scalar level (along explicit Euler steps, as the criterion bench), or runs
//! solves. Run it under callgrind twice with different
//! counts; the difference of the totals divided by the difference of the counts is the cost of
//! one evaluation, free of the set-up:
//!
//! ```text
//! valgrind --tool=callgrind --callgrind-out-file=/dev/null target/release/examples/expr_instructions f64 expr 1000
//! valgrind --tool=callgrind --callgrind-out-file=/dev/null target/release/examples/expr_instructions f64 expr 11000
//! ```
//!
//! Levels: `f64`, `dual1`, `dual2`, `dual3` (nested `Dual`), `grad2` (`DualSVec<f64, 2>`, the
//! field pass of the nominal problem), `gradd2` (`DualSVec<Dual64, 2>`, its `G_y v`), `hess3` and
//! `hess5` (`Dual2SVec<f64, K>`, the field Jacobian's pass, nominal and robust); `nominal` and
//! `robust` run that many solves from the default guess instead.

use clap::Parser;
use desens::cases::mass_spring;
use desens::plant::{Plant, Scalar};
use desens::problem_file::{CaseProblem, ProblemFile};
use desens::robust::{RobustOptions, solve_robust};
use desens::shooting::{Guess, MultipleShooting};
use nalgebra::{Const, SVector};
use num_dual::{Derivative, Dual, Dual2Vec, DualVec};
use std::hint::black_box;

#[derive(Parser)]
struct Args {
    /// f64, dual1, dual2, dual3, grad2, gradd2, hess3, hess5, nominal or robust
    level: String,
    /// rust or expr
    plant: String,
    /// evaluations (or solves)
    count: usize,
}

/// `count` evaluations along explicit Euler steps from a start behind `black_box` (the
/// harness of `benches/expression_plant.rs`).
fn run<P: Plant, T: Scalar>(plant: &P, lift: impl Fn(f64, usize) -> T, count: usize) -> f64 {
    let start = (
        [lift(0.3, 0), lift(-0.7, 1)],
        [lift(0.2, 2)],
        [lift(1.0, 3), lift(1.0, 4)],
    );
    let (x0, u, p) = black_box(&start);
    let mut x = *x0;
    for _ in 0..count {
        let mut dx = [T::from(0.0); 2];
        plant.dynamics(0.0, &x, u, p, &mut dx);
        x[0] += dx[0] * 1e-3;
        x[1] += dx[1] * 1e-3;
    }
    black_box(x[0]).re()
}

fn grad<B: Scalar, const K: usize>(v: B, i: usize) -> DualVec<B, Const<K>> {
    let mut e = SVector::<B, K>::from_element(B::from(0.0));
    if i < K {
        e[i] = B::from(1.0);
    }
    DualVec::new(v, Derivative::some(e))
}

fn hess<const K: usize>(v: f64, i: usize) -> Dual2Vec<f64, Const<K>> {
    let mut e = nalgebra::RowSVector::<f64, K>::zeros();
    if i < K {
        e[i] = 1.0;
    }
    Dual2Vec::new(v, Derivative::some(e), Derivative::none())
}

fn levels<P: Plant>(plant: &P, level: &str, count: usize) -> f64 {
    type D1 = Dual<f64>;
    type D2 = Dual<D1>;
    type D3 = Dual<D2>;
    let d1 = |v: f64, i: usize| D1::new(v, if i == 0 { 1.0 } else { 0.0 });
    let d2 = move |v: f64, i: usize| D2::new(d1(v, i), D1::new(d1(v, i).eps, 0.5));
    let d3 =
        move |v: f64, i: usize| D3::new(d2(v, i), D2::new(D1::new(0.1, 0.0), D1::new(0.2, 0.3)));
    match level {
        "f64" => run(plant, |v, _| v, count),
        "dual1" => run(plant, d1, count),
        "dual2" => run(plant, d2, count),
        "dual3" => run(plant, d3, count),
        "grad2" => run(plant, grad::<f64, 2>, count),
        "gradd2" => run(plant, |v, i| grad::<D1, 2>(d1(v, i), i), count),
        "hess3" => run(plant, hess::<3>, count),
        "hess5" => run(plant, hess::<5>, count),
        other => panic!("unknown level {other}"),
    }
}

fn main() {
    let args = Args::parse();
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/examples/problems/mass_spring_equations.json"
    );
    let mut file = ProblemFile::load(std::path::Path::new(path)).expect("the example file parses");
    if args.level == "robust" {
        file.desensitize = vec!["k".into()];
    }
    let CaseProblem::Equations(expr) = file.problem().expect("valid") else {
        panic!("an equation plant")
    };
    let rust = mass_spring::problem(args.level == "robust").expect("valid");
    let solver = MultipleShooting::default();
    let sum = match (args.level.as_str(), args.plant.as_str()) {
        ("nominal", "rust") => (0..args.count)
            .map(|_| solver.solve(&rust, &Guess::Default).expect("solves").cost)
            .sum(),
        ("nominal", "expr") => (0..args.count)
            .map(|_| solver.solve(&expr, &Guess::Default).expect("solves").cost)
            .sum(),
        ("robust", "rust") => (0..args.count)
            .map(|_| {
                solve_robust(&rust, &solver, &RobustOptions::default())
                    .expect("solves")
                    .robust
                    .cost
            })
            .sum(),
        ("robust", "expr") => (0..args.count)
            .map(|_| {
                solve_robust(&expr, &solver, &RobustOptions::default())
                    .expect("solves")
                    .robust
                    .cost
            })
            .sum(),
        (level, "rust") => levels(rust.plant(), level, args.count),
        (level, "expr") => levels(expr.plant(), level, args.count),
        (_, other) => panic!("unknown plant {other}"),
    };
    println!("{sum}");
}
