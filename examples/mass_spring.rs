//! Test case I (paper section 4): nominal and robust plans for the Duffing spring–mass system.
//!
//! `cargo run --release --example mass_spring -- --out DIR` (default `results/mass_spring`)
//! writes `summary.json`, CSV trajectories of both plans, the residual-vibration sweep over
//! `k ∈ [0.3, 1.7]` and SVG figures.

use desens_examples as common;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let out = common::out_dir("results/mass_spring");
    common::staged(&out, "mass_spring", common::mass_spring::run)?;
    println!("wrote {}", out.display());
    Ok(())
}
