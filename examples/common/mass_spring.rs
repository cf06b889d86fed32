//! Test case I (paper section 4): nominal and robust plans for the Duffing spring–mass system,
//! with the residual-vibration sweep, CSV trajectories and SVG figures.

use desens::cases::mass_spring::{self, MassSpring};
use desens::integrate::IntegratorOptions;
use desens::problem::Problem;
use desens::robust::{solve_robust, RobustOptions};
use desens::shooting::{Guess, MultipleShooting};
use desens::simulate::feed_forward;
use desens::solution::Solution;
use serde_json::json;
use std::error::Error;
use std::fmt::Write as _;
use std::path::Path;
use std::time::Instant;

use super::{line_plot, write_sweep_csv};

/// Observation window after tf for the residual vibration [s].
const WINDOW: f64 = 15.0;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn section(plan: &Solution, problem: &Problem<MassSpring>, solve_ms: f64) -> serde_json::Value {
    let u0 = plan.control(problem, plan.t0).map(|u| u[0]).unwrap_or(f64::NAN);
    json!({
        "cost": plan.cost,
        "u0": u0,
        "boundary_residual": plan.boundary_residual,
        "residual_norm": plan.residual_norm,
        "newton_iterations": plan.counters.newton_iterations,
        "solve_ms": solve_ms,
        "lambda0": plan.initial_costate().as_slice(),
        "termination": format!("{:?}", plan.termination),
        "method": plan.method,
        "counters": plan.counters,
    })
}

/// Peak residual vibration at stiffness `k`: simulated max |q| after tf, and the energy amplitude.
fn residual(
    problem: &Problem<MassSpring>,
    plan: &Solution,
    k: f64,
    options: &IntegratorOptions,
) -> Result<(f64, f64, f64), Box<dyn Error>> {
    let plant = problem.plant();
    let tr = feed_forward(problem, plan, &[k, plant.m], plan.tf + WINDOW, options)?;
    let peak = tr.peak_abs(1, plan.tf, plan.tf + WINDOW, 16);
    let xf = tr.state(plan.tf);
    let energy = MassSpring { k, m: plant.m }.energy(xf.as_slice(), k);
    Ok((peak, MassSpring::amplitude_from_energy(energy, k), energy))
}

fn write_csv(
    path: &Path,
    problem: &Problem<MassSpring>,
    plan: &Solution,
) -> Result<(), Box<dyn Error>> {
    let mut text = String::from("t,q,dq,u,dS_dq,S_q,lambda_dq,lambda_q\n");
    let samples = 400;
    for i in 0..=samples {
        let t = plan.t0 + (plan.tf - plan.t0) * i as f64 / samples as f64;
        let y = plan.evaluate(t);
        let u = plan.control(problem, t)?[0];
        let n = plan.states;
        let nz = plan.augmented_states();
        let (s0, s1) = if nz > n { (y[n], y[n + 1]) } else { (0.0, 0.0) };
        writeln!(
            text,
            "{t},{},{},{u},{s0},{s1},{},{}",
            y[1], y[0], y[nz], y[nz + 1]
        )?;
    }
    std::fs::write(path, text)?;
    Ok(())
}

/// Runs test case I and writes everything into `out`.
pub fn run(out: &Path) -> Result<serde_json::Value, Box<dyn Error>> {
    std::fs::create_dir_all(out)?;
    let solver = MultipleShooting::default();
    let nominal_problem = mass_spring::problem(false)?;
    let robust_problem = mass_spring::problem(true)?;
    let options = RobustOptions::default();

    // Timed solves from the default guess (including continuation for the robust plan).
    let repeats = 11;
    let mut nominal_ms = Vec::new();
    let mut robust_ms = Vec::new();
    let mut nominal = None;
    let mut plan = None;
    for _ in 0..repeats {
        let start = Instant::now();
        let s = solver.solve(&nominal_problem, &Guess::Default)?;
        nominal_ms.push(start.elapsed().as_secs_f64() * 1e3);
        nominal = Some(s);
        let start = Instant::now();
        let p = solve_robust(&robust_problem, &solver, &options)?;
        robust_ms.push(start.elapsed().as_secs_f64() * 1e3);
        plan = Some(p);
    }
    let (Some(nominal), Some(plan)) = (nominal, plan) else {
        return Err("no solve ran".into());
    };
    let robust = plan.robust.clone();
    // The direct robust solve from the default guess, for comparison with the continuation.
    let direct = solver.solve(&robust_problem, &Guess::Default)?;

    println!(
        "nominal: J = {:.10}, u(0) = {:.8}, residual {:.2e}, {} Newton iterations, median {:.3} ms",
        nominal.cost,
        nominal.control(&nominal_problem, 0.0)?[0],
        nominal.residual_norm,
        nominal.counters.newton_iterations,
        median(nominal_ms.clone())
    );
    println!(
        "robust:  J = {:.10}, u(0) = {:.8}, residual {:.2e}, {} Newton iterations over {} σ-steps, median {:.3} ms",
        robust.cost,
        robust.control(&robust_problem, 0.0)?[0],
        robust.residual_norm,
        robust.counters.newton_iterations,
        plan.path.len(),
        median(robust_ms.clone())
    );
    println!(
        "robust (direct from the default guess): J = {:.10}, {:?}, {} iterations",
        direct.cost, direct.termination, direct.counters.newton_iterations
    );

    // Residual-vibration sweep over k.
    let sim = IntegratorOptions::default();
    let values: Vec<f64> = (0..=140).map(|i| 0.30 + 0.01 * i as f64).collect();
    let mut sweep_nominal = Vec::new();
    let mut sweep_robust = Vec::new();
    let mut energy_nominal = Vec::new();
    let mut energy_robust = Vec::new();
    let mut worst_mismatch = 0.0_f64;
    for &k in &values {
        let (pn, an, en) = residual(&nominal_problem, &nominal, k, &sim)?;
        let (pr, ar, er) = residual(&robust_problem, &robust, k, &sim)?;
        worst_mismatch = worst_mismatch.max((pn - an).abs()).max((pr - ar).abs());
        sweep_nominal.push(pn);
        sweep_robust.push(pr);
        energy_nominal.push(en);
        energy_robust.push(er);
    }
    println!("peak residual: simulation vs energy amplitude agree to {worst_mismatch:.2e}");

    write_csv(&out.join("nominal.csv"), &nominal_problem, &nominal)?;
    write_csv(&out.join("robust.csv"), &robust_problem, &robust)?;
    write_sweep_csv(
        &out.join("sweep.csv"),
        "k",
        &values,
        &[("nominal", &sweep_nominal), ("robust", &sweep_robust)],
    )?;

    let summary = json!({
        "nominal": section(&nominal, &nominal_problem, median(nominal_ms)),
        "robust": section(&robust, &robust_problem, median(robust_ms)),
        "robust_direct": section(&direct, &robust_problem, f64::NAN),
        "continuation": plan.path,
        "nominal_sensitivity_tf": plan.nominal_sensitivity,
        "sweep": {
            "parameter": "k",
            "values": values,
            "nominal": sweep_nominal,
            "robust": sweep_robust,
            "nominal_energy": energy_nominal,
            "robust_energy": energy_robust,
            "window_s": WINDOW,
            "peak_vs_energy_amplitude_max_difference": worst_mismatch,
        }
    });
    std::fs::write(out.join("summary.json"), serde_json::to_string_pretty(&summary)?)?;

    // Figures.
    let times: Vec<f64> = (0..=400).map(|i| 2.0 * i as f64 / 400.0).collect();
    let q = |s: &Solution| times.iter().map(|&t| s.state(t)[1]).collect::<Vec<_>>();
    let u = |s: &Solution, p: &Problem<MassSpring>| {
        times
            .iter()
            .map(|&t| s.control(p, t).map(|u| u[0]).unwrap_or(f64::NAN))
            .collect::<Vec<_>>()
    };
    line_plot(
        &out.join("fig2_position.svg"),
        "Test case I: planned position q(t)",
        "t [s]",
        "q [m]",
        &times,
        &[("nominal", q(&nominal)), ("robust", q(&robust))],
    )?;
    line_plot(
        &out.join("fig5_control.svg"),
        "Test case I: control u*(t)",
        "t [s]",
        "u [N]",
        &times,
        &[
            ("nominal", u(&nominal, &nominal_problem)),
            ("robust", u(&robust, &robust_problem)),
        ],
    )?;
    line_plot(
        &out.join("fig6_peak_residual.svg"),
        "Test case I: peak residual vibration vs k",
        "k [N/m]",
        "max |q| after tf [m]",
        &values,
        &[("nominal", sweep_nominal.clone()), ("robust", sweep_robust.clone())],
    )?;
    println!("wrote {}", out.display());
    Ok(summary)
}

