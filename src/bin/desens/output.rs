//! The tool's output files; the all-or-nothing folders are the library's
//! ([`desens::output`]).

pub use desens::output::*;

/// A plan as CSV: `t`, the states and the controls (`names`: their names), with `values(t)` at
/// 401 uniform times on `[t0, tf]` and at the `breakpoints` before `tf` (in order, without
/// repeats).
pub fn plan_csv(
    names: (Vec<String>, Vec<String>),
    (t0, tf): (f64, f64),
    breakpoints: Vec<f64>,
    values: impl Fn(f64) -> Vec<f64>,
) -> String {
    use std::fmt::Write as _;
    let mut text = String::from("t");
    for name in names.0.iter().chain(&names.1) {
        let _ = write!(text, ",{name}");
    }
    text.push('\n');
    let samples = 400;
    let mut times: Vec<f64> = (0..=samples)
        .map(|i| t0 + (tf - t0) * i as f64 / samples as f64)
        .chain(breakpoints.into_iter().filter(|t| *t < tf))
        .collect();
    times.sort_by(f64::total_cmp);
    times.dedup();
    for t in times {
        let _ = write!(text, "{t}");
        for v in values(t) {
            let _ = write!(text, ",{v}");
        }
        text.push('\n');
    }
    text
}
