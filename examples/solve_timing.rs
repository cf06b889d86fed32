//! Medians of repeated solves from the default guess by multiple shooting, with the default
//! options (the coarse-to-fine fast path, `fast_path: Some(FastPath::default())`) and with
//! Newton at the full tolerances and exact Jacobians (`fast_path: None`) in the same run:
//! test case I, the README
//! oscillator and a 4-state two-mass plant, nominal and robust chain (`solve_robust`).
//!
//! `cargo run --release --example solve_timing -- [REPEATS] [--scipy] [--only CASE]`: with `--scipy` it also
//! runs `benches/scipy_reference.py` (scipy `solve_bvp` at tol 1e-8 on robust test case I) and
//! prints the ratio of its median to desens's robust chain, measured in the same run.
use desens::cases::mass_spring;
use desens::plant::Plant;
use desens::problem::Problem;
use desens::robust::{RobustOptions, solve_robust};
use desens::shooting::{Guess, MultipleShooting, ShootingOptions};
use std::time::Instant;

#[path = "../benches/common/smooth_plants.rs"]
mod smooth_plants;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Prints and returns the medians (ms) of the nominal solve and of the robust chain.
fn time<P: Plant + Clone>(
    name: &str,
    robust: &Problem<P>,
    repeats: usize,
    solver: &MultipleShooting,
) -> (f64, f64) {
    let nominal = robust.nominal();
    let (mut tn, mut tr) = (Vec::new(), Vec::new());
    let (mut last_n, mut last_r) = (None, None);
    for _ in 0..repeats {
        let s = Instant::now();
        let sol = solver.solve(&nominal, &Guess::Default).expect("nominal");
        tn.push(s.elapsed().as_secs_f64() * 1e3);
        assert!(sol.converged());
        last_n = Some(sol);
        let s = Instant::now();
        let plan = solve_robust(robust, solver, &RobustOptions::default()).expect("robust");
        tr.push(s.elapsed().as_secs_f64() * 1e3);
        assert!(plan.robust.converged());
        last_r = Some(plan);
    }
    let (n, r) = (last_n.expect("ran"), last_r.expect("ran"));
    let (mn, mr) = (median(tn), median(tr));
    println!(
        "{name:<24} nominal {mn:8.3} ms  J = {:.10}  residual {:.1e}  {} Newton, {} steps, {} rhs, {} jvp",
        n.cost,
        n.residual_norm,
        n.counters.newton_iterations,
        n.counters.integration_steps,
        n.counters.rhs_evaluations,
        n.counters.jacobian_vector_products
    );
    println!(
        "{name:<24} robust  {mr:8.3} ms  J = {:.10}  residual {:.1e}  {} Newton, {} steps, {} rhs, {} jvp",
        r.robust.cost,
        r.robust.residual_norm,
        r.counters.newton_iterations,
        r.counters.integration_steps,
        r.counters.rhs_evaluations,
        r.counters.jacobian_vector_products
    );
    let stages = &r.stages;
    for (stage, c) in [
        ("nominal", &stages.nominal),
        ("embedding", &stages.embedding),
        ("ramp", &stages.ramp),
        ("polish", &stages.polish),
    ] {
        println!(
            "{:<24}   {stage:<10} {} Newton, {} residuals, {} Jacobians, {} steps, {} rhs, {} jvp",
            "",
            c.newton_iterations,
            c.residual_evaluations,
            c.jacobian_evaluations,
            c.integration_steps,
            c.rhs_evaluations,
            c.jacobian_vector_products
        );
    }
    (mn, mr)
}

/// `--only CASE`: `repeats` solves of one case of test case I and nothing else (for
/// instruction counts under callgrind). CASE is `nominal`, `robust` (default options),
/// `nominal-fast` or `robust-fast` (the default fast path); `nominal` and `robust` run
/// without it.
fn only(case: &str, repeats: usize, exact: &MultipleShooting, fast: &MultipleShooting) {
    let robust = mass_spring::problem(true).expect("valid");
    let nominal = robust.nominal();
    for _ in 0..repeats {
        let cost = match case {
            "nominal" => exact.solve(&nominal, &Guess::Default).expect("solves").cost,
            "nominal-fast" => fast.solve(&nominal, &Guess::Default).expect("solves").cost,
            "robust-fast" => {
                solve_robust(&robust, fast, &RobustOptions::default())
                    .expect("solves")
                    .robust
                    .cost
            }
            "robust" => {
                solve_robust(&robust, exact, &RobustOptions::default())
                    .expect("solves")
                    .robust
                    .cost
            }
            other => panic!("unknown case {other}"),
        };
        std::hint::black_box(cost);
    }
}

/// The command line.
#[derive(Debug, clap::Parser)]
struct Args {
    /// Solves per median.
    #[arg(default_value_t = 11, value_parser = clap::value_parser!(u64).range(1..))]
    repeats: u64,
    /// Also run scipy `solve_bvp` on robust test case I and print the ratio.
    #[arg(long)]
    scipy: bool,
    /// Only repeat one solve of test case I (for profilers): `nominal`, `nominal-fast`,
    /// `robust` or `robust-fast`.
    #[arg(long, value_name = "CASE")]
    only: Option<String>,
}

fn main() {
    let Args {
        repeats,
        scipy,
        only: only_case,
    } = clap::Parser::parse();
    let repeats = usize::try_from(repeats).unwrap_or(usize::MAX);
    // Newton at the full tolerances with exact Jacobians, and the default options (the
    // coarse-to-fine fast path).
    let exact = MultipleShooting::new(ShootingOptions {
        fast_path: None,
        ..Default::default()
    })
    .expect("valid");
    let fast = MultipleShooting::default();
    if let Some(case) = only_case {
        only(&case, repeats, &exact, &fast);
        return;
    }
    let case_one = mass_spring::problem(true).expect("valid");
    let (n_exact, r_exact) = time("test case I (no fast path)", &case_one, repeats, &exact);
    let (n_fast, r_fast) = time("test case I (fast path)", &case_one, repeats, &fast);
    println!(
        "same-run ratios, no fast path / default (fast path): nominal {:.2}x, robust chain {:.2}x",
        n_exact / n_fast,
        r_exact / r_fast
    );
    let osc = smooth_plants::oscillator();
    time("oscillator (no fast path)", &osc, repeats, &exact);
    time("oscillator (fast path)", &osc, repeats, &fast);
    let two = smooth_plants::two_mass();
    time("two-mass (no fast path)", &two, repeats, &exact);
    time("two-mass (fast path)", &two, repeats, &fast);
    if scipy {
        let script = concat!(env!("CARGO_MANIFEST_DIR"), "/benches/scipy_reference.py");
        let mut scipy_ms = None;
        match std::process::Command::new("python3")
            .arg(script)
            .arg(repeats.to_string())
            .arg(r_exact.to_string())
            .output()
        {
            Ok(o) if o.status.success() => {
                let text = String::from_utf8_lossy(&o.stdout);
                print!("{text}");
                // "... median 532.06 ms over 11 ..."
                scipy_ms = text
                    .split("median ")
                    .nth(1)
                    .and_then(|rest| rest.split(" ms").next())
                    .and_then(|v| v.trim().parse::<f64>().ok());
            }
            other => eprintln!("scipy reference did not run ({other:?}); needs scipy, numpy"),
        }
        if let Some(ms) = scipy_ms {
            println!(
                "scipy / desens (robust chain with the fast path, same run): {:.1}x",
                ms / r_fast
            );
        }
        // desens again after scipy, so load drift shows.
        let (_, again) = time("test case I (again)", &case_one, repeats, &exact);
        println!("desens robust chain before / after scipy: {r_exact:.3} / {again:.3} ms");
    }
}
