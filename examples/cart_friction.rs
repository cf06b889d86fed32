//! The cart with Coulomb friction pulling a payload through a spring (issue 11, item 4),
//! planned only through the public generic exact-friction API (`desens::friction::plan` for
//! the indirect plans, `desens::friction::direct` for the direct method on the event-driven
//! plant).
//!
//! `cargo run --release --example cart_friction -- --out DIR` (default `results/cart_friction`)
//! writes `summary.json` (nominal and robust plans: cost, median solve time of 5 solves, arc
//! structure, the method that produced each, the after-stick conditions; the direct method's
//! check of the nominal plan; the sweep of the peak spring deflection over `k ∈ [1, 3]` on the
//! event-driven plant), `nominal.csv` and `robust.csv` (`t,u` with both one-sided values at
//! every switching time) and SVG figures.
//!
//! The indirect multi-arc planner does not reach the robust plan (it reverses four times, see
//! `docs/cart_friction.md`). When it fails, the robust plan is the generic robust direct
//! method's (`desens::friction::direct::plan_robust`: from the one-mode robust arc, on the
//! event-driven plant, 30 intervals), and the example says so, on the terminal and in
//! `summary.json` (`robust.method`, `robust.note`); `robust.refined` is the same plan on 60
//! intervals (how far J is from its grid limit).

use desens_examples as common;

use desens::cases::cart_friction::{
    self, CartFriction, FINAL_TIME, direct_nominal, direct_options, direct_robust,
    robust_conditions, task,
};
use desens::friction::direct::{DirectArc, DirectError, DirectPlan};
use desens::friction::plan::{FrictionPlan, PlanOptions, plan_nominal, plan_robust};
use serde_json::json;
use std::error::Error;
use std::fmt::Write as _;
use std::path::Path;
use std::time::Instant;

/// Grid of the direct method's check of the nominal plan.
const CHECK_INTERVALS: usize = 30;
/// Grid of the direct robust plan.
const ROBUST_INTERVALS: usize = 30;

/// The robust plan the example reports: the indirect planner's, or the direct method's.
enum Robust {
    Indirect(FrictionPlan<CartFriction>),
    Direct(DirectPlan),
}

impl Robust {
    fn control(&self, t: f64) -> f64 {
        match self {
            Robust::Indirect(p) => p.control(t)[0],
            Robust::Direct(p) => p.control(t)[0],
        }
    }
    fn control_right(&self, t: f64) -> f64 {
        match self {
            Robust::Indirect(p) => p.control_right(t)[0],
            Robust::Direct(p) => p.control(t)[0],
        }
    }
    /// Where the control may jump or has kinks (for the simulator).
    fn breakpoints(&self) -> Vec<f64> {
        match self {
            Robust::Indirect(p) => p.breakpoints(),
            Robust::Direct(p) => p.nodes(),
        }
    }
    /// The switching times of the arc structure.
    fn switches(&self) -> Vec<f64> {
        match self {
            Robust::Indirect(p) => p.breakpoints(),
            Robust::Direct(p) => arc_ends(&p.structure(1e-3)),
        }
    }
    fn cost(&self) -> f64 {
        match self {
            Robust::Indirect(p) => p.cost,
            Robust::Direct(p) => p.cost,
        }
    }
    fn peak(&self, k: f64) -> Result<f64, Box<dyn Error>> {
        Ok(cart_friction::peak_deflection(
            |t, u| u[0] = self.control(t),
            self.breakpoints(),
            k,
        )?)
    }
}

fn arc_ends(arcs: &[DirectArc]) -> Vec<f64> {
    arcs.iter()
        .map(|a| a.t_end)
        .filter(|&t| t < FINAL_TIME)
        .collect()
}

fn nominal_peak(plan: &FrictionPlan<CartFriction>, k: f64) -> Result<f64, Box<dyn Error>> {
    Ok(cart_friction::peak_deflection(
        |t, u| u.copy_from_slice(plan.control(t).as_slice()),
        plan.breakpoints(),
        k,
    )?)
}

/// `t,u` on 2001 uniform times and both one-sided values at every switching time.
fn write_control(
    path: &Path,
    left: impl Fn(f64) -> f64,
    right: impl Fn(f64) -> f64,
    switches: &[f64],
) -> Result<(), Box<dyn Error>> {
    let mut times: Vec<f64> = (0..=2000).map(|i| FINAL_TIME * i as f64 / 2000.0).collect();
    times.extend(switches.iter().copied());
    times.sort_by(f64::total_cmp);
    times.dedup();
    let mut text = String::from("t,u\n");
    for &t in &times {
        writeln!(text, "{t},{}", left(t))?;
        if switches.contains(&t) {
            let r = if t >= FINAL_TIME { 0.0 } else { right(t) };
            writeln!(text, "{t},{r}")?;
        }
    }
    std::fs::write(path, text)?;
    Ok(())
}

/// `(ms, f())`: one timed call.
fn timed<T>(f: impl FnOnce() -> T) -> (f64, T) {
    let t = Instant::now();
    let r = f();
    (t.elapsed().as_secs_f64() * 1e3, r)
}

/// The median time of 5 solves and the last result, of which the first, `(ms, result)`, has
/// already run (so a first attempt that decides the path counts among the five).
fn median_after<T, F: FnMut() -> Result<T, Box<dyn Error>>>(
    first: (f64, T),
    mut f: F,
) -> Result<(f64, T), Box<dyn Error>> {
    let (ms, mut last) = first;
    let mut v = vec![ms];
    for _ in 1..5 {
        let (ms, r) = timed(&mut f);
        last = r?;
        v.push(ms);
    }
    v.sort_by(f64::total_cmp);
    Ok((v[2], last))
}

/// The median time of 5 solves and the last result.
fn median_ms<T, F: FnMut() -> Result<T, Box<dyn Error>>>(
    mut f: F,
) -> Result<(f64, T), Box<dyn Error>> {
    let (ms, first) = timed(&mut f);
    median_after((ms, first?), f)
}

fn arcs_json(arcs: &[DirectArc]) -> serde_json::Value {
    json!(
        arcs.iter()
            .map(|a| json!({"mode": a.mode, "t_start": a.t_start, "t_end": a.t_end}))
            .collect::<Vec<_>>()
    )
}

fn main() -> Result<(), Box<dyn Error>> {
    let out = common::out_dir("results/cart_friction");
    let cart = CartFriction::default();
    let options = PlanOptions::default();
    let (nominal_ms, nominal) = median_ms(|| Ok(plan_nominal(&cart, &task(), &options)?))?;
    println!(
        "nominal (indirect): J = {:.10}, {nominal_ms:.1} ms (median of 5), structure {:?}",
        nominal.cost,
        nominal.structure()
    );

    // The direct method on the event-driven plant: an independent check of the nominal plan.
    let check_options = direct_options(CHECK_INTERVALS);
    let (check_ms, check) =
        median_ms(|| Ok(direct_nominal(|t| nominal.control(t)[0], &check_options)?))?;
    let relative = (check.cost - nominal.cost) / nominal.cost;
    println!(
        "nominal (direct, {CHECK_INTERVALS} intervals): J = {:.10}, relative difference to the \
         indirect plan {relative:.2e}, {check_ms:.0} ms (median of 5)",
        check.cost
    );

    // The robust plan: the indirect planner first; the generic robust direct method when it
    // fails (from the one-mode robust arc, on the event-driven plant).
    let mut refined = None;
    let (first_ms, first) = timed(|| plan_robust(&cart, &task(), &options));
    let (robust, robust_ms, method, note) = match first {
        Ok(first) => {
            let (ms, plan) = median_after((first_ms, first), || {
                Ok(plan_robust(&cart, &task(), &options)?)
            })?;
            (Robust::Indirect(plan), ms, "indirect", None)
        }
        Err(e) => {
            let note = format!(
                "the indirect multi-arc planner failed ({e}): its junction rules impose \
                 S_w = 0 at a reversal instead of the exact jump S_w+ = (w'+/w'-) S_w- \
                 (docs/cart_friction.md); the robust plan is the direct method's on the \
                 event-driven plant ({ROBUST_INTERVALS} intervals, from the one-mode robust \
                 arc, x(tf) = x_f and the generated after-stick conditions on S_k(tf))"
            );
            println!("robust: {note}");
            let (first_ms, first) = timed(|| direct_robust(ROBUST_INTERVALS));
            match first {
                Ok(first) => {
                    println!(
                        "robust (direct): guess = the one-mode robust arc, J = {:.4}, \
                         structure {:?}",
                        first.guess_cost, first.guess_structure
                    );
                    let (ms, plan) =
                        median_after((first_ms, first), || Ok(direct_robust(ROBUST_INTERVALS)?))?;
                    // The same plan on a grid twice as fine: how far J is from the limit.
                    match direct_robust(2 * ROBUST_INTERVALS) {
                        Ok(fine) => refined = Some(fine.plan),
                        // Its last iterate, with its violation, still tells the trend of J.
                        Err(DirectError::NotConverged { last, .. }) => refined = Some(*last),
                        Err(e) => println!("robust (direct, refined grid): {e}"),
                    }
                    (Robust::Direct(plan.plan), ms, "direct", Some(note))
                }
                Err(DirectError::NotConverged {
                    violation, last, ..
                }) => {
                    let note = format!(
                        "{note}; the direct method did not converge either (constraint \
                         violation {violation:.2e}): the robust plan reported is its last \
                         iterate, NOT a valid robust plan"
                    );
                    println!("robust: {note}");
                    (
                        Robust::Direct(*last),
                        f64::NAN,
                        "direct (not converged)",
                        Some(note),
                    )
                }
                Err(e) => return Err(e.into()),
            }
        }
    };
    let robust_structure = match &robust {
        Robust::Indirect(p) => json!(p.structure()),
        Robust::Direct(p) => arcs_json(&p.structure(1e-3)),
    };
    println!(
        "robust ({method}): J = {:.10}, {robust_ms:.0} ms (median of 5), structure {robust_structure}",
        robust.cost()
    );
    if let Robust::Direct(p) = &robust {
        let (reversals, rests) = p.reversals_and_rests(1e-3);
        println!(
            "robust (direct): {reversals} reversals, {rests} rests, violation {:.1e}, S_k(tf) = {:?}, {} LM iterations, {} simulations",
            p.violation, p.sensitivity, p.iterations, p.simulations
        );
    }
    if let Robust::Indirect(p) = &robust
        && let Some(after) = &p.after_stick
    {
        for f in &after.free {
            println!(
                "robust plan leaves S(tf) free along {:?}: {}",
                f.direction, f.reason
            );
        }
    }
    println!(
        "after-stick conditions on S_k(tf) (generated from the saltation of the final stick): \
         {:?}; S_vc is left free: the stick absorbs it (a cart that arrives with a small \
         velocity sticks a little later instead)",
        robust_conditions()?
    );

    let values: Vec<f64> = (0..=40).map(|i| 1.0 + 2.0 * i as f64 / 40.0).collect();
    let mut sweep_nominal = Vec::with_capacity(values.len());
    let mut sweep_robust = Vec::with_capacity(values.len());
    for &k in &values {
        sweep_nominal.push(nominal_peak(&nominal, k)?);
        sweep_robust.push(robust.peak(k)?);
    }
    for k in [1.6, 2.0, 2.4] {
        let (n, r) = (nominal_peak(&nominal, k)?, robust.peak(k)?);
        println!(
            "k = {k}: peak deflection on [tf, tf + 10 s]: nominal {n:.3e} m, robust {r:.3e} m \
             (ratio {:.3})",
            r / n
        );
    }

    let mut robust_json = json!({
        "cost": robust.cost(),
        "solve_ms": robust_ms,
        "structure": robust_structure,
        "method": method,
    });
    if let Some(note) = &note {
        robust_json["note"] = json!(note);
    }
    if let Robust::Direct(p) = &robust {
        let (reversals, rests) = p.reversals_and_rests(1e-3);
        robust_json["intervals"] = json!(p.intervals());
        robust_json["violation"] = json!(p.violation);
        robust_json["sensitivity"] = json!(p.sensitivity);
        robust_json["conditions"] = json!(p.conditions);
        robust_json["reversals"] = json!(reversals);
        robust_json["rests"] = json!(rests);
    }
    if let Some(fine) = &refined {
        let peaks = [1.6, 2.0, 2.4].map(|k| {
            cart_friction::peak_deflection(|t, u| u[0] = fine.control(t)[0], fine.nodes(), k)
        });
        let [a, b, c] = peaks;
        let peaks = [a?, b?, c?];
        println!(
            "robust (direct, {} intervals): J = {:.10} (relative change {:.2e}), violation \
             {:.1e}, peaks at k = 1.6 / 2.0 / 2.4: {:.3e} / {:.3e} / {:.3e} m",
            fine.intervals(),
            fine.cost,
            (fine.cost - robust.cost()) / robust.cost(),
            fine.violation,
            peaks[0],
            peaks[1],
            peaks[2]
        );
        robust_json["refined"] = json!({
            "intervals": fine.intervals(),
            "cost": fine.cost,
            "violation": fine.violation,
            "structure": arcs_json(&fine.structure(1e-3)),
            "peaks": {"k": [1.6, 2.0, 2.4], "deflection": peaks},
        });
    }
    let summary = json!({
        "nominal": {
            "cost": nominal.cost,
            "solve_ms": nominal_ms,
            "residual_norm": nominal.residual_norm,
            "structure": nominal.structure(),
            "method": "indirect",
        },
        "robust": robust_json,
        "direct": {
            "intervals": CHECK_INTERVALS,
            "cost": check.cost,
            "relative_difference": relative,
            "solve_ms": check_ms,
            "structure": arcs_json(&check.structure(1e-3)),
        },
        "sweep": {"parameter": "k", "values": values, "nominal": sweep_nominal, "robust": sweep_robust},
    });
    // All or nothing: the files are written into a staging folder that replaces `out` at once.
    common::staged(&out, "cart_friction", |dir| {
        std::fs::write(
            dir.join("summary.json"),
            serde_json::to_string_pretty(&summary)?,
        )?;
        write_control(
            &dir.join("nominal.csv"),
            |t| nominal.control(t)[0],
            |t| nominal.control_right(t)[0],
            &nominal.breakpoints(),
        )?;
        write_control(
            &dir.join("robust.csv"),
            |t| robust.control(t),
            |t| robust.control_right(t),
            &robust.switches(),
        )?;
        let t: Vec<f64> = (0..=600).map(|i| FINAL_TIME * i as f64 / 600.0).collect();
        common::line_plot(
            &dir.join("controls.svg"),
            "Cart with Coulomb friction: planned force",
            "t [s]",
            "u [N]",
            &t,
            &[
                (
                    "nominal",
                    t.iter().map(|&s| nominal.control(s)[0]).collect(),
                ),
                (
                    &format!("robust ({method})"),
                    t.iter().map(|&s| robust.control(s)).collect(),
                ),
            ],
        )?;
        common::line_plot_log(
            &dir.join("sweep.svg"),
            "Peak spring deflection on [tf, tf + 10 s] (event-driven plant)",
            "k [N/m]",
            "max |x_c - x_p| [m]",
            &values,
            &[
                ("nominal", sweep_nominal.clone()),
                ("robust", sweep_robust.clone()),
            ],
            1e-12,
        )?;
        Ok(())
    })?;
    println!("wrote {}", out.display());
    Ok(())
}
