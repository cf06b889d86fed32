//! Reproduces the paper's test cases: `cargo run --release --example reproduce_paper`.
//!
//! Writes every summary, CSV and figure under `results/` (or `--out DIR`):
//! `results/mass_spring/` for test case I (figures 2–9 of the paper and the comparisons beyond
//! it) and `results/flexible_link/` for test case II (figures 11–18, planned with exact friction
//! and evaluated on the event-driven plant with stiction); see `docs/paper-reproduction.md`.
//! Progress goes to stderr, the findings to stdout.

use desens_examples as common;

use std::time::Instant;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let run = common::options("results");
    let root = run.out;
    let start = Instant::now();
    println!(
        "[1/2] test case I: Duffing spring-mass (plans, sweeps over k and m, spectra, dE/dk, shapers, Monte Carlo)"
    );
    common::mass_spring::run(&root.join("mass_spring"))?;
    println!(
        "      test case I done in {:.1} s",
        start.elapsed().as_secs_f64()
    );
    let second = Instant::now();
    println!(
        "[2/2] test case II: flexible link with Coulomb friction (exact-friction plans, sweep over c on the stick-slip plant, dE/dc, spectra)"
    );
    common::flexible_link::run(&root.join("flexible_link"), &run.link)?;
    println!(
        "      test case II done in {:.1} s",
        second.elapsed().as_secs_f64()
    );
    println!(
        "done in {:.1} s; results in {}",
        start.elapsed().as_secs_f64(),
        root.display()
    );
    Ok(())
}
