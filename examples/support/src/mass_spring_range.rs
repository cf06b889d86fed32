//! Test case I over a range of the stiffness, k ∈ [0.6, 1.4] (`desens::range`): the nominal and
//! first-order plans against the second-order, multi-model, minimax and vibration-limited plans,
//! each evaluated on an 81-point grid on the real (Duffing) plant. Writes the `range` object of
//! `summary.json` and the figures `fig_range_insensitivity.svg`, `fig_range_pareto.svg` and
//! `fig_range_controls.svg`.

use super::{line_plot, line_plot_log};
use desens::analysis::{FeedForward, Output, ResidualWindow};
use desens::cases::mass_spring::{self, MassSpring};
use desens::integrate::IntegratorOptions;
use desens::plant::Plant;
use desens::problem::Problem;
use desens::range::{
    Aggregate, DesignOptions, EnsembleOptions, EnsemblePlan, EnsembleTerminal, Penalty, RangeError,
    RangeResiduals, RangeSpec, SamplePoints, cost_limited, pareto_front, range_residuals,
    solve_ensemble, solve_second_order, vibration_limited,
};
use desens::robust::RobustOptions;
use desens::shooting::MultipleShooting;
use desens::solution::Solution;
use serde_json::json;
use std::error::Error;
use std::path::Path;
use std::time::Instant;

/// The interval of the issue: ±40 % around the nominal k = 1.
pub const INTERVAL: (f64, f64) = (0.6, 1.4);
/// Grid points of every residual curve.
const GRID: usize = 81;
/// Observation window after `tf` (the same as the paper's sweep).
const WINDOW: f64 = 15.0;

fn window() -> ResidualWindow {
    ResidualWindow {
        output: Output::State(1),
        duration: WINDOW,
    }
}

fn grid() -> Vec<f64> {
    RangeSpec::new("k", INTERVAL.0, INTERVAL.1, SamplePoints::Chebyshev(1)).grid(GRID)
}

fn plan_residuals<P: Plant + Clone + Send + Sync>(
    problem: &Problem<P>,
    plan: &Solution,
) -> Result<RangeResiduals, RangeError> {
    let ev = FeedForward::from_plan(problem, plan, &IntegratorOptions::default())?;
    range_residuals(&ev, 0, &grid(), &window())
}

fn ensemble_residuals(plan: &EnsemblePlan<MassSpring>) -> Result<RangeResiduals, RangeError> {
    let ev = plan.evaluator(&IntegratorOptions::default())?;
    range_residuals(&ev, 0, &grid(), &window())
}

fn weight_of(plan: &EnsemblePlan<MassSpring>) -> f64 {
    match &plan.terminal {
        EnsembleTerminal::Penalty(p) => p.weight,
        EnsembleTerminal::AtRest => f64::INFINITY,
    }
}

/// One entry of `range.plans`.
fn entry(
    name: &str,
    kind: &str,
    cost: f64,
    weight: Option<f64>,
    r: &RangeResiduals,
    note: &str,
) -> serde_json::Value {
    let (worst, at) = r.worst_case();
    json!({
        "name": name,
        "kind": kind,
        "cost": cost,
        "weight": weight,
        "worst_case_residual": worst,
        "worst_case_at": at,
        "grid": r.grid,
        "residuals": r.residuals,
        "note": note,
    })
}

/// Runs the range study from the nominal and first-order plans of test case I.
pub fn run(
    out: &Path,
    nominal_problem: &Problem<MassSpring>,
    nominal: &Solution,
    robust_problem: &Problem<MassSpring>,
    robust: &Solution,
    solver: &MultipleShooting,
) -> Result<serde_json::Value, Box<dyn Error>> {
    let started = Instant::now();
    let mut plans = Vec::new();
    let mut curves: Vec<(String, Vec<f64>)> = Vec::new();
    let mut controls: Vec<(String, Vec<f64>)> = Vec::new();
    let times: Vec<f64> = (0..=400).map(|i| 2.0 * i as f64 / 400.0).collect();
    let control_of = |problem: &dyn Fn(f64) -> f64| times.iter().map(|&t| problem(t)).collect();

    let r_nominal = plan_residuals(nominal_problem, nominal)?;
    plans.push(entry(
        "nominal",
        "nominal",
        nominal.cost,
        None,
        &r_nominal,
        "",
    ));
    curves.push(("nominal".into(), r_nominal.residuals.clone()));
    let r_first = plan_residuals(robust_problem, robust)?;
    let first_worst = r_first.worst_case().0;
    plans.push(entry(
        "first_order",
        "first_order",
        robust.cost,
        None,
        &r_first,
        "S(tf) = 0 (the paper's robust plan)",
    ));
    curves.push(("first order".into(), r_first.residuals.clone()));
    controls.push((
        "first order".into(),
        control_of(&|t| robust.control(robust_problem, t).map_or(f64::NAN, |u| u[0])),
    ));

    // Second order: S(tf) = ∂²x/∂k²(tf) = 0.
    let second = solve_second_order(
        &mass_spring::problem(false)?,
        "k",
        solver,
        &RobustOptions::default(),
    )?;
    let r_second = plan_residuals(&second.problem, &second.solution)?;
    plans.push(entry(
        "second_order",
        "second_order",
        second.cost(),
        None,
        &r_second,
        "S(tf) = d2x/dk2(tf) = 0 (the ZVD analogue)",
    ));
    curves.push(("second order".into(), r_second.residuals.clone()));
    controls.push((
        "second order".into(),
        control_of(&|t| {
            second
                .solution
                .control(&second.problem, t)
                .map_or(f64::NAN, |u| u[0])
        }),
    ));

    // Multi-model: the mean residual energy of three Gauss–Legendre copies, the largest weight
    // within the first-order plan's effort.
    let range = |points| RangeSpec::new("k", INTERVAL.0, INTERVAL.1, points);
    let penalty = |weight, aggregate| {
        EnsembleTerminal::Penalty(Penalty {
            weight,
            rest_weights: vec![0.5, 0.5],
            aggregate,
        })
    };
    let options = EnsembleOptions::default();
    let design = DesignOptions::default();
    let multi_start = solve_ensemble(
        nominal_problem,
        nominal,
        &range(SamplePoints::GaussLegendre(3)),
        &penalty(1.0, Aggregate::Mean),
        solver,
        &options,
    )?;
    let multi = cost_limited(&multi_start, robust.cost, solver, &design)?;
    let r_multi = ensemble_residuals(&multi)?;
    plans.push(entry(
        "multi_model",
        "multi_model",
        multi.cost,
        Some(weight_of(&multi)),
        &r_multi,
        "mean residual energy of copies at 3 Gauss-Legendre points, largest weight with J <= the first-order J",
    ));
    curves.push((
        "multi-model (mean, J <= first order)".into(),
        r_multi.residuals.clone(),
    ));

    // Minimax: smooth maximum (p = 8) over Chebyshev copies, the largest weight within the
    // first-order plan's effort.
    let start = solve_ensemble(
        nominal_problem,
        nominal,
        &range(SamplePoints::Chebyshev(3)),
        &penalty(1.0, Aggregate::PNorm(8.0)),
        solver,
        &options,
    )?;
    let minimax = cost_limited(&start, robust.cost, solver, &design)?;
    let r_minimax = ensemble_residuals(&minimax)?;
    let minimax_worst = r_minimax.worst_case().0;
    plans.push(entry(
        "minimax",
        "minimax",
        minimax.cost,
        Some(weight_of(&minimax)),
        &r_minimax,
        "p-norm (p = 8) of the copies' residual energy at 3 Chebyshev points, largest weight with J <= the first-order J",
    ));
    curves.push((
        "minimax (J <= first order)".into(),
        r_minimax.residuals.clone(),
    ));
    controls.push((
        "minimax".into(),
        control_of(&|t| {
            minimax
                .solution
                .control(&minimax.problem, t)
                .map_or(f64::NAN, |u| u[0])
        }),
    ));

    // Vibration-limited: the least-effort plan of the minimax family with worst case ≤ V.
    let limit = 0.5 * first_worst;
    let limited = vibration_limited(&minimax, limit, solver, &design, ensemble_residuals)?;
    plans.push(entry(
        "vibration_limited",
        "vibration_limited",
        limited.plan.cost,
        Some(weight_of(&limited.plan)),
        &limited.residuals,
        &format!("least-effort minimax-family plan with worst case <= V = {limit:.4e} (half the first-order worst case)"),
    ));
    curves.push((
        "vibration-limited (V = first order / 2)".into(),
        limited.residuals.residuals.clone(),
    ));

    // The cost–robustness front of the minimax family.
    let weights: Vec<f64> = (1..=6).map(|e| 10f64.powi(e)).collect();
    let front = pareto_front(&start, &weights, solver, &options, ensemble_residuals)?;
    let front: Vec<_> = front.into_iter().map(|(_, p)| p).collect();

    let grid = grid();
    line_plot_log(
        &out.join("fig_range_insensitivity.svg"),
        "Test case I over k in [0.6, 1.4]: peak residual vs k",
        "k [N/m]",
        "max |q| after tf [m]",
        &grid,
        &curves
            .iter()
            .map(|(n, c)| (n.as_str(), c.clone()))
            .collect::<Vec<_>>(),
        1e-7,
    )?;
    let costs: Vec<f64> = front.iter().map(|p| p.cost).collect();
    let worsts: Vec<f64> = front.iter().map(|p| p.worst_case).collect();
    line_plot(
        &out.join("fig_range_pareto.svg"),
        "Minimax family: worst-case residual over [0.6, 1.4] against effort J",
        "J",
        "worst-case max |q| after tf [m]",
        &costs,
        &[("minimax family", worsts)],
    )?;
    line_plot(
        &out.join("fig_range_controls.svg"),
        "Test case I: controls of the range plans",
        "t [s]",
        "u [N]",
        &times,
        &controls
            .iter()
            .map(|(n, c)| (n.as_str(), c.clone()))
            .collect::<Vec<_>>(),
    )?;
    let seconds = started.elapsed().as_secs_f64();
    crate::say!(
        "range k in [{}, {}]: first order worst {first_worst:.4e} (J = {:.4}); minimax worst {minimax_worst:.4e} (J = {:.4}), ratio {:.3}; {seconds:.1} s",
        INTERVAL.0,
        INTERVAL.1,
        robust.cost,
        minimax.cost,
        minimax_worst / first_worst
    );
    Ok(json!({
        "parameter": "k",
        "interval": [INTERVAL.0, INTERVAL.1],
        "window_s": WINDOW,
        "plans": plans,
        "pareto": front,
        "minimax_over_first_order_worst_case": minimax_worst / first_worst,
        "shapers": "ZV/ZVD shapers last pi and 2 pi s for omega = 1 rad/s, longer than tf = 2 s: they are compared at 2 + 2 pi s in the `shapers` section",
        "seconds": seconds,
    }))
}
