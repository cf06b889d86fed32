//! Reproduces the paper's test cases: `cargo run --release --example reproduce_paper`.
//!
//! Writes every summary, CSV and figure under `results/` (or `--out DIR`):
//! `results/mass_spring/` for test case I (figures 2–9 of the paper and the comparisons beyond
//! it, see `docs/paper-reproduction.md`). Test case II is added by the flexible-link example
//! once it exists. Progress goes to stderr, the findings to stdout.

mod common;

use std::time::Instant;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let root = common::out_dir("results");
    let start = Instant::now();
    println!(
        "[1/1] test case I: Duffing spring-mass (plans, sweeps over k and m, spectra, dE/dk, shapers, Monte Carlo)"
    );
    common::mass_spring::run(&root.join("mass_spring"))?;
    println!(
        "      test case I done in {:.1} s",
        start.elapsed().as_secs_f64()
    );
    println!(
        "done in {:.1} s; results in {}",
        start.elapsed().as_secs_f64(),
        root.display()
    );
    Ok(())
}
