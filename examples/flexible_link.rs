//! Test case II (paper section 5): exact-friction plans for the flexible link.
//!
//! `cargo run --release --example flexible_link -- --out DIR` (default `results/flexible_link`)
//! writes `summary.json`, CSV trajectories and controls of every plan, the residual-vibration
//! sweep over `c ∈ [1, 9]` on the exact plant with stiction, `∂E/∂c`, spectra, SVG figures and
//! the range study over `c ∈ [3, 7]` (`--no-link-range` leaves it out). `--smoothed-robust`
//! adds the robust smoothed-friction ε-chain (slow: 6–11 min on 2 cores).

use desens_examples as common;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let run = common::options("results/flexible_link");
    common::staged(&run.out, "flexible_link", |dir| {
        common::flexible_link::run(dir, &run.link)
    })?;
    println!("wrote {}", run.out.display());
    Ok(())
}
