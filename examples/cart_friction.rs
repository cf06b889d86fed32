//! The cart with Coulomb friction pulling a payload through a spring (issue 11, item 4),
//! planned only through the public generic exact-friction API (`desens::friction::plan`).
//!
//! `cargo run --release --example cart_friction -- --out DIR` (default `results/cart_friction`)
//! writes `summary.json` (nominal and robust plans: cost, median solve time of 5 solves, arc
//! structure, the after-stick conditions and the sensitivities they leave free; the sweep of the
//! peak spring deflection over `k ∈ [1, 3]` on the event-driven plant), `nominal.csv` and
//! `robust.csv` (`t,u` with both one-sided values at every switching time) and SVG figures.

mod common;

use desens::cases::cart_friction::{CartFriction, FINAL_TIME, RESIDUAL_WINDOW, TARGET};
use desens::friction::plan::{FrictionPlan, FrictionTask, PlanOptions, plan_nominal, plan_robust};
use desens::friction::{self, FrictionPlant};
use desens::hybrid::HybridOptions;
use serde_json::json;
use std::error::Error;
use std::fmt::Write as _;
use std::path::Path;
use std::time::Instant;

fn task() -> FrictionTask {
    FrictionTask {
        x0: vec![0.0; 4],
        xf: TARGET.to_vec(),
        tf: FINAL_TIME,
        desensitize: vec!["k".into()],
    }
}

/// Peak spring deflection `|x_c − x_p|` on `[tf, tf + 10 s]` of the plan applied to the
/// event-driven plant with stiffness `k`.
fn peak_deflection(plan: &FrictionPlan<CartFriction>, k: f64) -> Result<f64, Box<dyn Error>> {
    let cart = CartFriction::default();
    let mut p = cart.nominal_parameters();
    p[0] = k;
    let options = HybridOptions {
        breakpoints: plan.breakpoints(),
        ..HybridOptions::default()
    };
    let sim = friction::apply_plan(
        &cart,
        &p,
        &[0.0; 4],
        0.0,
        plan.tf,
        plan.tf + RESIDUAL_WINDOW,
        |t, u| u.copy_from_slice(plan.control(t).as_slice()),
        &options,
    )?;
    let traj = &sim.trajectory;
    let mut peak: f64 = 0.0;
    for (t, x) in traj.times.iter().zip(&traj.states) {
        if *t >= plan.tf {
            peak = peak.max((x[0] - x[2]).abs());
        }
    }
    for i in 0..=4000 {
        let x = traj.state(plan.tf + RESIDUAL_WINDOW * i as f64 / 4000.0);
        peak = peak.max((x[0] - x[2]).abs());
    }
    Ok(peak)
}

fn write_control(path: &Path, plan: &FrictionPlan<CartFriction>) -> Result<(), Box<dyn Error>> {
    let mut times: Vec<f64> = (0..=2000).map(|i| plan.tf * i as f64 / 2000.0).collect();
    let switches: Vec<f64> = plan.breakpoints();
    times.extend(switches.iter().copied());
    times.sort_by(f64::total_cmp);
    let mut text = String::from("t,u\n");
    let mut last = f64::NAN;
    for &t in &times {
        if t == last {
            continue;
        }
        last = t;
        if switches.iter().any(|&s| s == t) {
            writeln!(text, "{t},{}", plan.control(t)[0])?;
            let right = if t >= plan.tf {
                0.0
            } else {
                plan.control_right(t)[0]
            };
            writeln!(text, "{t},{right}")?;
        } else {
            writeln!(text, "{t},{}", plan.control(t)[0])?;
        }
    }
    std::fs::write(path, text)?;
    Ok(())
}

fn median_ms<F: FnMut() -> Result<(), Box<dyn Error>>>(mut f: F) -> Result<f64, Box<dyn Error>> {
    let mut v = Vec::with_capacity(5);
    for _ in 0..5 {
        let t = Instant::now();
        f()?;
        v.push(t.elapsed().as_secs_f64() * 1e3);
    }
    v.sort_by(f64::total_cmp);
    Ok(v[2])
}

fn main() -> Result<(), Box<dyn Error>> {
    let out = common::out_dir("results/cart_friction");
    std::fs::create_dir_all(&out)?;
    let cart = CartFriction::default();
    let options = PlanOptions::default();
    let nominal = plan_nominal(&cart, &task(), &options)?;
    // No free direction is requested: the planner restricts the generated after-stick
    // conditions to the sensitivities the arc structure can reach (see below).
    let robust_options = PlanOptions::default();
    let robust = plan_robust(&cart, &task(), &robust_options);
    let nominal_ms = median_ms(|| {
        plan_nominal(&cart, &task(), &options)?;
        Ok(())
    })?;
    let robust_ms = match &robust {
        Ok(_) => Some(median_ms(|| {
            plan_robust(&cart, &task(), &robust_options)?;
            Ok(())
        })?),
        Err(e) => {
            println!("robust plan failed: {e}");
            None
        }
    };
    let robust = robust.ok();
    let values: Vec<f64> = (0..=40).map(|i| 1.0 + 2.0 * i as f64 / 40.0).collect();
    let mut sweep_nominal = Vec::with_capacity(values.len());
    let mut sweep_robust = Vec::with_capacity(values.len());
    for &k in &values {
        sweep_nominal.push(peak_deflection(&nominal, k)?);
        if let Some(r) = &robust {
            sweep_robust.push(peak_deflection(r, k)?);
        }
    }
    println!(
        "nominal: J = {:.10}, {nominal_ms:.1} ms, structure {:?}",
        nominal.cost,
        nominal.structure()
    );
    if let (Some(robust), Some(ms)) = (&robust, robust_ms) {
        println!(
            "robust:  J = {:.10}, {ms:.1} ms, structure {:?}",
            robust.cost,
            robust.structure()
        );
    }
    if let Some(after) = robust.as_ref().and_then(|r| r.after_stick.as_ref()) {
        for f in &after.free {
            println!(
                "robust plan leaves S(tf) free along {:?}: {}",
                f.direction, f.reason
            );
        }
        for c in &after.invariants {
            println!(
                "c·S(tf) ≡ 0 for c = {c:?} on every plan of this structure: while the cart \
                 slides, the friction ±Fc does not depend on k, so neither does the centre of \
                 mass ((M + m) X'' = u − Fc); the generated condition along it is redundant and \
                 dropped"
            );
        }
    }
    for k in [1.6, 2.0, 2.4] {
        println!(
            "k = {k}: peak deflection nominal {:.3e} m",
            peak_deflection(&nominal, k)?
        );
        if let Some(r) = &robust {
            println!(
                "k = {k}: peak deflection robust {:.3e} m",
                peak_deflection(r, k)?
            );
        }
    }
    let plan_json = |plan: &FrictionPlan<CartFriction>, ms: f64| {
        json!({
            "cost": plan.cost,
            "solve_ms": ms,
            "residual_norm": plan.residual_norm,
            "structure": plan.structure(),
            "after_stick": plan.after_stick,
        })
    };
    let summary = json!({
        "nominal": plan_json(&nominal, nominal_ms),
        "robust": match (&robust, robust_ms) {
            (Some(r), Some(ms)) => plan_json(r, ms),
            _ => json!({"error": "the σ-ramp of the generated after-stick conditions did not converge"}),
        },
        "sweep": {"parameter": "k", "values": values, "nominal": sweep_nominal, "robust": sweep_robust},
    });
    std::fs::write(
        out.join("summary.json"),
        serde_json::to_string_pretty(&summary)?,
    )?;
    write_control(&out.join("nominal.csv"), &nominal)?;
    if let Some(r) = &robust {
        write_control(&out.join("robust.csv"), r)?;
    }
    let t: Vec<f64> = (0..=600).map(|i| FINAL_TIME * i as f64 / 600.0).collect();
    common::line_plot(
        &out.join("controls.svg"),
        "Cart with Coulomb friction: planned force",
        "t [s]",
        "u [N]",
        &t,
        &[(
            "nominal",
            t.iter().map(|&s| nominal.control(s)[0]).collect(),
        )],
    )?;
    common::line_plot_log(
        &out.join("sweep.svg"),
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
    println!("wrote {}", out.display());
    Ok(())
}
