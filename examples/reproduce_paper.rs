//! Reproduces the paper's test cases: `cargo run --release --example reproduce_paper`.
//!
//! Writes every summary, CSV and figure under `results/` (or `--out DIR`):
//! `results/mass_spring/` for test case I.

mod common;

use std::time::Instant;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let root = common::out_dir("results");
    let start = Instant::now();
    println!("[1/1] test case I: Duffing spring-mass (nominal, robust, sweep k in [0.3, 1.7])");
    common::mass_spring::run(&root.join("mass_spring"))?;
    println!("done in {:.1} s; results in {}", start.elapsed().as_secs_f64(), root.display());
    Ok(())
}
