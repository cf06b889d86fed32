//! Reproduces the paper's test cases: `cargo run --release --example reproduce_paper`.
//!
//! Writes every summary, CSV and figure under `results/` (or `--out DIR`):
//! `results/mass_spring/` for test case I (figures 2–9 of the paper and the comparisons beyond
//! it) and `results/flexible_link/` for test case II (figures 11–18, planned with exact friction
//! and evaluated on the event-driven plant with stiction); see `docs/paper-reproduction.md`.
//! The two test cases run side by side on two threads; progress goes to stderr as it happens,
//! and the findings of each test case go to stdout, in order, when both are done. The output
//! folder is replaced all at once when both succeed (a failed run's files go to `DIR/failed/`,
//! an interrupted or killed run leaves `DIR` as it was).

use desens_examples as common;

use std::path::Path;
use std::time::Instant;

/// A test case's result: its error as text (so that it can cross the thread), its findings,
/// and its wall time in seconds.
type Outcome = (Result<(), String>, String, f64);

fn timed_capture(
    f: impl FnOnce() -> Result<serde_json::Value, Box<dyn std::error::Error>>,
) -> Outcome {
    let start = Instant::now();
    let (result, findings) = common::capture(f);
    (
        result.map(|_| ()).map_err(|e| e.to_string()),
        findings,
        start.elapsed().as_secs_f64(),
    )
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let run = common::options("results");
    let root = run.out;
    let start = Instant::now();
    // All or nothing: the run writes into a staging folder that replaces `root` only when both
    // test cases succeed (`common::staged`).
    common::staged(&root, "reproduce_paper", |dir| report(dir, &run.link))?;
    println!(
        "done in {:.1} s (the test cases side by side); results in {}",
        start.elapsed().as_secs_f64(),
        root.display()
    );
    Ok(())
}

/// Runs both test cases side by side into `dir` and prints their findings in order.
fn report(
    dir: &Path,
    link: &common::flexible_link::LinkOptions,
) -> Result<(), Box<dyn std::error::Error>> {
    let (one, two) = std::thread::scope(|s| {
        let first =
            s.spawn(|| timed_capture(|| common::mass_spring::run(&dir.join("mass_spring"))));
        let second = timed_capture(|| common::flexible_link::run(&dir.join("flexible_link"), link));
        (first.join(), second)
    });
    let one = one.map_err(|_| "test case I panicked")?;
    let cases = [
        (
            "[1/2] test case I: Duffing spring-mass (plans, sweeps over k and m, spectra, dE/dk, shapers, Monte Carlo)",
            "test case I",
            one,
        ),
        (
            "[2/2] test case II: flexible link with Coulomb friction (exact-friction plans, sweep over c on the stick-slip plant, dE/dc, spectra)",
            "test case II",
            two,
        ),
    ];
    let mut failed = Vec::new();
    for (title, name, (result, findings, seconds)) in cases {
        println!("{title}");
        print!("{findings}");
        match result {
            Ok(()) => println!("      {name} done in {seconds:.1} s"),
            Err(e) => {
                println!("      {name} failed after {seconds:.1} s: {e}");
                failed.push(format!("{name}: {e}"));
            }
        }
    }
    if !failed.is_empty() {
        return Err(failed.join("; ").into());
    }
    Ok(())
}
