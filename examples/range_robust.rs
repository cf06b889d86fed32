//! Robust over a range (test case I, `k ∈ [0.6, 1.4]`): nominal, first-order, second-order,
//! multi-model, minimax and vibration-limited plans on one insensitivity-curve figure, the
//! cost–robustness front, and the controls.
//!
//! `cargo run --release --example range_robust -- --out DIR` (default `results/range_robust`)
//! writes `summary.json` (a `range` object: interval, plans with cost, worst-case residual and
//! the residual on an 81-point grid, ratios against the first-order plan), and SVG figures.
//! The residual is the peak `|q|` over 15 s after `tf`, on the Duffing plant fed the plan's
//! control open loop, as in the paper.

use desens::analysis::{FeedForward, Output, ResidualWindow};
use desens::cases::mass_spring::{self, MassSpring};
use desens::integrate::IntegratorOptions;
use desens::plant::Plant;
use desens::problem::Problem;
use desens::range::{
    Aggregate, DesignOptions, EnsembleOptions, EnsemblePlan, EnsembleTerminal, Penalty,
    RangeResiduals, RangeSpec, SamplePoints, cost_limited, pareto_front, range_residuals,
    solve_ensemble, solve_second_order, vibration_limited,
};
use desens::robust::RobustOptions;
use desens::shooting::MultipleShooting;
use desens::solution::Solution;
use plotters::prelude::*;
use serde_json::{Value, json};
use std::error::Error;
use std::path::{Path, PathBuf};
use std::time::Instant;

const LO: f64 = 0.6;
const HI: f64 = 1.4;
const GRID: usize = 81;

fn out_dir() -> PathBuf {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == "--out")
        .and_then(|i| args.get(i + 1))
        .map_or_else(|| PathBuf::from("results/range_robust"), PathBuf::from)
}

fn window() -> ResidualWindow {
    ResidualWindow {
        output: Output::State(1),
        duration: 15.0,
    }
}

fn grid() -> Vec<f64> {
    RangeSpec::new("k", LO, HI, SamplePoints::GaussLegendre(1)).grid(GRID)
}

fn residuals_of<P: Plant + Clone>(
    problem: &Problem<P>,
    plan: &Solution,
) -> Result<RangeResiduals, Box<dyn Error>> {
    let ev = FeedForward::from_plan(problem, plan, &IntegratorOptions::default())?;
    Ok(range_residuals(&ev, 0, &grid(), &window())?)
}

fn ensemble_residuals(
    plan: &EnsemblePlan<MassSpring>,
) -> Result<RangeResiduals, desens::range::RangeError> {
    let ev = plan.evaluator(&IntegratorOptions::default())?;
    range_residuals(&ev, 0, &grid(), &window())
}

fn controls<P: Plant>(problem: &Problem<P>, plan: &Solution, times: &[f64]) -> Vec<f64> {
    times
        .iter()
        .map(|&t| plan.control(problem, t).map_or(f64::NAN, |u| u[0]))
        .collect()
}

struct Entry {
    name: String,
    kind: &'static str,
    cost: f64,
    residuals: RangeResiduals,
    control: Vec<f64>,
}

const COLORS: [RGBColor; 8] = [
    RGBColor(0, 0, 0),
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
    RGBColor(140, 86, 75),
    RGBColor(23, 190, 207),
];

fn plot(
    path: &Path,
    title: &str,
    labels: (&str, &str),
    series: &[(String, Vec<f64>, Vec<f64>)],
    log_y: bool,
) -> Result<(), Box<dyn Error>> {
    let root = SVGBackend::new(path, (900, 560)).into_drawing_area();
    root.fill(&WHITE)?;
    let tr = |y: f64| if log_y { y.max(1e-9).log10() } else { y };
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for (_, xs, ys) in series {
        for (&x, &y) in xs.iter().zip(ys) {
            if x.is_finite() && y.is_finite() {
                x0 = x0.min(x);
                x1 = x1.max(x);
                y0 = y0.min(tr(y));
                y1 = y1.max(tr(y));
            }
        }
    }
    let pad = 0.05 * (y1 - y0).max(1e-9);
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(45)
        .y_label_area_size(70)
        .build_cartesian_2d(x0..x1, (y0 - pad)..(y1 + pad))?;
    let y_desc = if log_y {
        format!("log10 {}", labels.1)
    } else {
        labels.1.to_string()
    };
    chart
        .configure_mesh()
        .x_desc(labels.0)
        .y_desc(y_desc)
        .draw()?;
    for (i, (name, xs, ys)) in series.iter().enumerate() {
        let style = ShapeStyle::from(&COLORS[i % COLORS.len()]).stroke_width(2);
        let points: Vec<(f64, f64)> = xs.iter().zip(ys).map(|(&x, &y)| (x, tr(y))).collect();
        chart
            .draw_series(LineSeries::new(points, style))?
            .label(name.as_str())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], style));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()?;
    root.present()?;
    Ok(())
}

fn main() -> Result<(), Box<dyn Error>> {
    let out = out_dir();
    std::fs::create_dir_all(&out)?;
    let start = Instant::now();
    let solver = MultipleShooting::default();
    let base = mass_spring::problem(false)?;
    let times: Vec<f64> = (0..=200).map(|i| 2.0 * i as f64 / 200.0).collect();
    let mut entries = Vec::new();

    // Nominal, first-order and second-order plans (one chain).
    let chain = solve_second_order(&base, "k", &solver, &RobustOptions::default())?;
    let nominal = chain.first_order.nominal.clone();
    let first_problem = mass_spring::problem(true)?;
    let first = chain.first_order.robust.clone();
    entries.push(Entry {
        name: "nominal".into(),
        kind: "nominal",
        cost: nominal.cost,
        residuals: residuals_of(&base, &nominal)?,
        control: controls(&base, &nominal, &times),
    });
    entries.push(Entry {
        name: "first_order".into(),
        kind: "first_order",
        cost: first.cost,
        residuals: residuals_of(&first_problem, &first)?,
        control: controls(&first_problem, &first, &times),
    });
    entries.push(Entry {
        name: "second_order".into(),
        kind: "second_order",
        cost: chain.solution.cost,
        residuals: residuals_of(&chain.problem, &chain.solution)?,
        control: controls(&chain.problem, &chain.solution, &times),
    });
    let budget = first.cost;
    let first_worst = entries[1].residuals.worst_case().0;
    eprintln!("chain done {:?}", start.elapsed());

    // Multi-model and minimax penalty plans within the first-order plan's effort.
    let design = DesignOptions::default();
    let ens_options = EnsembleOptions::default();
    let families = [
        (
            "multi_model_gl5",
            "multi_model",
            SamplePoints::GaussLegendre(5),
            Aggregate::Mean,
        ),
        (
            "minimax_cheb5",
            "minimax",
            SamplePoints::Chebyshev(5),
            Aggregate::PNorm(8.0),
        ),
    ];
    let mut minimax_start = None;
    for (name, kind, points, aggregate) in families {
        let range = RangeSpec::new("k", LO, HI, points);
        let penalty = Penalty {
            weight: 1.0,
            rest_weights: vec![0.5, 0.5],
            aggregate,
        };
        let start_plan = solve_ensemble(
            &base,
            &nominal,
            &range,
            &EnsembleTerminal::Penalty(penalty),
            &solver,
            &ens_options,
        )?;
        let plan = cost_limited(&start_plan, budget, &solver, &design)?;
        entries.push(Entry {
            name: name.into(),
            kind,
            cost: plan.cost,
            residuals: ensemble_residuals(&plan)?,
            control: controls(&plan.problem, &plan.solution, &times),
        });
        eprintln!("{name} done {:?}", start.elapsed());
        if kind == "minimax" {
            minimax_start = Some(start_plan);
        }
    }
    // Every copy at rest (hard multi-model), three Gauss points: the midpoint is the anchor.
    let at_rest = solve_ensemble(
        &base,
        &nominal,
        &RangeSpec::new("k", LO, HI, SamplePoints::GaussLegendre(3)),
        &EnsembleTerminal::AtRest,
        &solver,
        &ens_options,
    )?;
    entries.push(Entry {
        name: "multi_model_at_rest_gl3".into(),
        kind: "multi_model",
        cost: at_rest.cost,
        residuals: ensemble_residuals(&at_rest)?,
        control: controls(&at_rest.problem, &at_rest.solution, &times),
    });
    eprintln!("at rest done {:?}", start.elapsed());

    // Vibration-limited: half the first-order plan's worst case, least effort (minimax family).
    let Some(minimax_start) = minimax_start else {
        return Err("no minimax plan".into());
    };
    let limit = 0.5 * first_worst;
    let limited = vibration_limited(&minimax_start, limit, &solver, &design, ensemble_residuals)?;
    entries.push(Entry {
        name: "vibration_limited".into(),
        kind: "vibration_limited",
        cost: limited.plan.cost,
        residuals: limited.residuals.clone(),
        control: controls(&limited.plan.problem, &limited.plan.solution, &times),
    });
    // The front of the minimax family.
    let weights: Vec<f64> = (0..13).map(|i| 10f64.powf(0.5 * i as f64)).collect();
    let front = pareto_front(
        &minimax_start,
        &weights,
        &solver,
        &ens_options,
        ensemble_residuals,
    )?;
    eprintln!("front done {:?}", start.elapsed());

    let plans: Vec<Value> = entries
        .iter()
        .map(|e| {
            let (worst, at) = e.residuals.worst_case();
            json!({
                "name": e.name,
                "kind": e.kind,
                "cost": e.cost,
                "worst_case_residual": worst,
                "worst_case_at": at,
                "cost_ratio_vs_first_order": e.cost / budget,
                "worst_case_ratio_vs_first_order": worst / first_worst,
                "grid": e.residuals.grid,
                "residuals": e.residuals.residuals,
            })
        })
        .collect();
    let summary = json!({
        "range": {
            "parameter": "k",
            "interval": [LO, HI],
            "residual": "peak |q| over 15 s after tf, Duffing plant, open loop",
            "plans": plans,
            "vibration_limit": limit,
            "vibration_limited_weight": limited.plan.terminal,
            "vibration_limited_tried": limited.tried,
            "pareto_front": front.iter().map(|(_, p)| p).collect::<Vec<_>>(),
            "second_order_terminal": {
                "S": chain.solution.state(2.0).as_slice()[2..].to_vec(),
                "d2x_dk2": chain.solution.sensitivity(2.0).as_slice()[2..].to_vec(),
            },
            "shapers": "not applicable: a ZV shaper for ω = 1 rad/s lasts half a period (π s), longer than tf = 2 s",
        },
        "wall_seconds": start.elapsed().as_secs_f64(),
    });
    std::fs::write(
        out.join("summary.json"),
        serde_json::to_string_pretty(&summary)?,
    )?;

    let curves: Vec<(String, Vec<f64>, Vec<f64>)> = entries
        .iter()
        .map(|e| {
            (
                format!("{} (J = {:.2})", e.name, e.cost),
                e.residuals.grid.clone(),
                e.residuals.residuals.clone(),
            )
        })
        .collect();
    plot(
        &out.join("insensitivity_curves.svg"),
        "Peak residual |q| after tf over k in [0.6, 1.4]",
        ("k", "peak residual"),
        &curves,
        true,
    )?;
    let pareto: Vec<(String, Vec<f64>, Vec<f64>)> = vec![(
        "minimax (Chebyshev 5, p = 8)".into(),
        front.iter().map(|(_, p)| p.cost).collect(),
        front.iter().map(|(_, p)| p.worst_case).collect(),
    )];
    plot(
        &out.join("pareto_front.svg"),
        "Effort J against worst-case residual over k in [0.6, 1.4]",
        ("J", "worst-case residual"),
        &pareto,
        true,
    )?;
    let ctrl: Vec<(String, Vec<f64>, Vec<f64>)> = entries
        .iter()
        .map(|e| (e.name.clone(), times.clone(), e.control.clone()))
        .collect();
    plot(
        &out.join("controls.svg"),
        "Controls u(t)",
        ("t [s]", "u [N]"),
        &ctrl,
        false,
    )?;
    for e in &entries {
        let (w, at) = e.residuals.worst_case();
        println!(
            "{:<26} J = {:>10.4}  worst = {:.4e} at k = {:.3}  (x{:.3} of first order)",
            e.name,
            e.cost,
            w,
            at,
            w / first_worst
        );
    }
    for (_, p) in &front {
        println!(
            "front: w = {:.3e}  J = {:.4}  worst = {:.4e}",
            p.weight, p.cost, p.worst_case
        );
    }
    Ok(())
}
