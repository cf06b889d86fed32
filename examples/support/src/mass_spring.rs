//! Test case I (paper section 4): nominal and robust plans for the Duffing spring–mass system,
//! with the residual-vibration sweep, CSV trajectories and SVG figures.

use desens::cases::mass_spring::{self, MassSpring};
use desens::integrate::IntegratorOptions;
use desens::problem::Problem;
use desens::robust::{RobustOptions, solve_robust};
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
    let u0 = plan
        .control(problem, plan.t0)
        .map(|u| u[0])
        .unwrap_or(f64::NAN);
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
            y[1],
            y[0],
            y[nz],
            y[nz + 1]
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

    // The same two problems by collocation (Lobatto IIIA, tolerance 1e-8), timed the same way.
    let collocation = desens::collocation::Collocation::new(Default::default())?;
    let mut colloc_sections = Vec::new();
    for problem in [&nominal_problem, &robust_problem] {
        let mut times = Vec::new();
        let mut last = None;
        for _ in 0..repeats {
            let start = Instant::now();
            let s = collocation.solve(problem, &Guess::Default)?;
            times.push(start.elapsed().as_secs_f64() * 1e3);
            last = Some(s);
        }
        let Some(s) = last else {
            return Err("no collocation solve ran".into());
        };
        let mut value = section(&s, problem, median(times));
        value["mesh_nodes"] = json!(s.nodes.len());
        crate::say!(
            "collocation ({}): J = {:.10}, {} mesh nodes, median {:.3} ms",
            if problem.desensitized_names().is_empty() {
                "nominal"
            } else {
                "robust"
            },
            s.cost,
            s.nodes.len(),
            value["solve_ms"].as_f64().unwrap_or(f64::NAN)
        );
        colloc_sections.push(value);
    }

    crate::say!(
        "nominal: J = {:.10}, u(0) = {:.8}, residual {:.2e}, {} Newton iterations, median {:.3} ms",
        nominal.cost,
        nominal.control(&nominal_problem, 0.0)?[0],
        nominal.residual_norm,
        nominal.counters.newton_iterations,
        median(nominal_ms.clone())
    );
    crate::say!(
        "robust:  J = {:.10}, u(0) = {:.8}, residual {:.2e}, {} Newton iterations over {} σ-steps, median {:.3} ms",
        robust.cost,
        robust.control(&robust_problem, 0.0)?[0],
        robust.residual_norm,
        robust.counters.newton_iterations,
        plan.path.len(),
        median(robust_ms.clone())
    );
    crate::say!(
        "robust (direct from the default guess): J = {:.10}, {:?}, {} iterations",
        direct.cost,
        direct.termination,
        direct.counters.newton_iterations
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
    crate::say!("peak residual: simulation vs energy amplitude agree to {worst_mismatch:.2e}");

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
        "collocation": {"nominal": colloc_sections[0], "robust": colloc_sections[1]},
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
    let mut summary = summary;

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
        &[
            ("nominal", sweep_nominal.clone()),
            ("robust", sweep_robust.clone()),
        ],
    )?;

    // Beyond the first figures: the robustness analysis of `desens::analysis`.
    let extra = analysis::run(
        out,
        &analysis::Plans {
            nominal_problem: &nominal_problem,
            nominal: &nominal,
            robust_problem: &robust_problem,
            robust: &robust,
        },
        &solver,
    )?;
    if let (Some(map), serde_json::Value::Object(extra)) = (summary.as_object_mut(), extra) {
        map.extend(extra);
    }
    // Robust over a range, not only at a point (`desens::range`).
    summary["range"] = super::mass_spring_range::run(
        out,
        &nominal_problem,
        &nominal,
        &robust_problem,
        &robust,
        &solver,
    )?;
    std::fs::write(
        out.join("summary.json"),
        serde_json::to_string_pretty(&summary)?,
    )?;
    crate::say!("wrote {}", out.display());
    Ok(summary)
}

/// The robustness analysis of test case I with `desens::analysis`: figures 3, 4, 7, 8 and 9,
/// and the comparisons beyond the paper (ZV/ZVD shapers, desensitization w.r.t. k and m, Monte
/// Carlo). Everything lands in new fields of `summary.json`.
mod analysis {
    use super::super::{heat_map, line_plot, line_plot_log, write_sweep_csv};
    use super::WINDOW;
    use desens::analysis::{
        AnalysisError, Command, Distribution, Evaluator, FeedForward, MonteCarlo,
        MonteCarloOptions, Output, Progress, ReferenceCommand, ResidualVibration, ResidualWindow,
        SensitivityMethod, ShapedReference, Shaper, Window, insensitivity_band, monte_carlo,
        residual_spectrum, residual_vibration, sweep, sweep_grid,
    };
    use desens::cases::mass_spring::{self, FINAL_TIME, MassSpring};
    use desens::continuation::{ContinuationOptions, continuation};
    use desens::integrate::IntegratorOptions;
    use desens::plant::{Plant, Scalar};
    use desens::problem::Problem;
    use desens::robust::embed_nominal;
    use desens::shooting::{Guess, MultipleShooting, Nodes, ShootingOptions};
    use desens::solution::Solution;
    use serde_json::{Value, json};
    use std::error::Error;
    use std::fmt::Write as _;
    use std::path::Path;
    use std::time::Instant;

    /// The two plans of the paper (tf = 2 s).
    pub struct Plans<'a> {
        pub nominal_problem: &'a Problem<MassSpring>,
        pub nominal: &'a Solution,
        pub robust_problem: &'a Problem<MassSpring>,
        pub robust: &'a Solution,
    }

    /// Spectrum of the residual vibration: 120 s after tf (resolution 1/120 Hz), 2048 samples,
    /// Hann window, zero-padded to 8192 points for smooth heat maps, shown up to 0.5 Hz.
    const SPECTRUM_WINDOW: f64 = 120.0;
    const SPECTRUM_SAMPLES: usize = 2048;
    const SPECTRUM_FFT: usize = 8192;
    const SPECTRUM_MAX_HZ: f64 = 0.5;
    /// Horizon of the shaper comparison: a ZVD shaper for ω = 1 rad/s lasts 2π s, so the
    /// shortest common horizon with the paper's 2 s base step is 2 + 2π s.
    const SHAPER_HORIZON: f64 = 2.0 + 2.0 * std::f64::consts::PI;
    /// Monte Carlo: k ~ U[0.6, 1.4] N/m, m = 1 kg, 1000 samples, ChaCha8 seed 2015.
    const MC_SAMPLES: usize = 1000;
    const MC_SEED: u64 = 2015;
    /// An insensitivity band is where the peak residual stays ≤ 5 % of the worst residual of
    /// the nominal plan of the same horizon over the sweep.
    const BAND_FRACTION: f64 = 0.05;
    /// σ reached in turn by the ramp of the k-and-m desensitization.
    const KM_SIGMAS: [f64; 4] = [0.25, 0.5, 0.7, 0.8];

    fn k_values() -> Vec<f64> {
        (0..=140).map(|i| 0.30 + 0.01 * i as f64).collect()
    }

    fn window() -> ResidualWindow {
        ResidualWindow {
            output: Output::State(1),
            duration: WINDOW,
        }
    }

    /// Peak and RMS of q over [tf, tf + 15 s].
    fn residual<E: Evaluator>(ev: &E, p: &[f64]) -> Result<ResidualVibration, AnalysisError> {
        let tf = ev.motion_end();
        let tr = ev.simulate(p, tf + WINDOW)?;
        residual_vibration(&tr, tf, p, &window())
    }

    /// One point of the main sweep over k.
    struct Point {
        residual: ResidualVibration,
        energy: f64,
        de_dk: f64,
        de_dk_adjoint: f64,
        spectrum: Vec<f64>,
        frequencies: Vec<f64>,
    }

    fn point<C: Command>(
        ev: &FeedForward<MassSpring, C>,
        p: &[f64],
    ) -> Result<Point, AnalysisError> {
        let tf = ev.motion_end();
        let tr = ev.simulate(p, tf + SPECTRUM_WINDOW)?;
        let residual = residual_vibration(&tr, tf, p, &window())?;
        let spectrum = residual_spectrum(
            &tr,
            &Output::State(1),
            p,
            tf,
            SPECTRUM_WINDOW,
            SPECTRUM_SAMPLES,
            Window::Hann,
            Some(SPECTRUM_FFT),
        )?;
        let bins = spectrum
            .frequencies
            .iter()
            .take_while(|&&f| f <= SPECTRUM_MAX_HZ)
            .count();
        let energy = MassSpring::default();
        let forward = ev.energy_sensitivity(&energy, p, &[0], SensitivityMethod::Forward)?;
        let adjoint = ev.energy_sensitivity(&energy, p, &[0], SensitivityMethod::Adjoint)?;
        Ok(Point {
            residual,
            energy: forward.energy,
            de_dk: forward.gradient[0],
            de_dk_adjoint: adjoint.gradient[0],
            spectrum: spectrum.amplitudes[..bins].to_vec(),
            frequencies: spectrum.frequencies[..bins].to_vec(),
        })
    }

    fn peaks<E: Evaluator + Clone + Send>(
        ev: &E,
        index: usize,
        values: &[f64],
        label: &str,
    ) -> Result<Vec<f64>, AnalysisError> {
        let progress = Progress::new(label, values.len());
        Ok(sweep(ev, index, values, Some(&progress), residual)?
            .into_iter()
            .map(|r| r.peak)
            .collect())
    }

    /// The static force that holds the nominal Duffing spring at `r`: `k̂ (r + r³)`, `k̂ = 1`.
    fn duffing_static_force(r: f64) -> f64 {
        r + r * r * r
    }

    fn shaped(
        shaper: Shaper,
        horizon: f64,
        options: &IntegratorOptions,
    ) -> Result<FeedForward<MassSpring, ReferenceCommand>, AnalysisError> {
        let reference = ShapedReference::with_duration(shaper, 0.0, 1.0, 0.0, horizon)?;
        let command = ReferenceCommand {
            reference,
            force: duffing_static_force,
        };
        FeedForward::new(
            MassSpring::default(),
            &[1.0, 1.0],
            &[0.0, 1.0],
            0.0,
            horizon,
            command,
            options,
        )
    }

    /// The linearised test-case-I plant `m q'' = -k q + u`, state `[q', q]`, parameters `[k, m]`.
    #[derive(Clone, Debug)]
    struct LinearSpring;

    impl Plant for LinearSpring {
        fn state_names(&self) -> Vec<String> {
            vec!["q'".into(), "q".into()]
        }
        fn control_names(&self) -> Vec<String> {
            vec!["u".into()]
        }
        fn parameter_names(&self) -> Vec<String> {
            vec!["k".into(), "m".into()]
        }
        fn nominal_parameters(&self) -> Vec<f64> {
            vec![1.0, 1.0]
        }
        fn dynamics<T: Scalar>(&self, _t: f64, x: &[T], u: &[T], p: &[T], dx: &mut [T]) {
            dx[0] = (-p[0] * x[1] + u[0]) / p[1];
            dx[1] = x[0];
        }
        fn running_cost<T: Scalar>(&self, _t: f64, _x: &[T], u: &[T]) -> T {
            u[0] * u[0] * 0.5
        }
    }

    fn linear_shaped(
        shaper: Shaper,
        horizon: f64,
        options: &IntegratorOptions,
    ) -> Result<FeedForward<LinearSpring, ReferenceCommand>, AnalysisError> {
        let reference = ShapedReference::with_duration(shaper, 0.0, 1.0, 0.0, horizon)?;
        let command = ReferenceCommand {
            reference,
            force: |r| r,
        };
        FeedForward::new(
            LinearSpring,
            &[1.0, 1.0],
            &[0.0, 1.0],
            0.0,
            horizon,
            command,
            options,
        )
    }

    /// Interior local minima `(k, peak)` of a sweep.
    fn local_minima(values: &[f64], peaks: &[f64]) -> Vec<(f64, f64)> {
        (1..peaks.len().saturating_sub(1))
            .filter(|&i| peaks[i] < peaks[i - 1] && peaks[i] < peaks[i + 1])
            .map(|i| (values[i], peaks[i]))
            .collect()
    }

    fn band_json(band: Option<(f64, f64)>, values: &[f64]) -> Value {
        match band {
            Some((lo, hi)) => json!({
                "low": lo,
                "high": hi,
                "width": hi - lo,
                "reaches_sweep_end": lo <= values[0] || hi >= values[values.len() - 1],
            }),
            None => Value::Null,
        }
    }

    fn mc_json(mc: &MonteCarlo) -> Value {
        json!({
            "mean": mc.mean,
            "std_dev": mc.std_dev,
            "min": mc.min,
            "max": mc.max,
            "percentiles": mc.percentiles.iter().map(|(p, v)| json!({"p": p, "value": v})).collect::<Vec<_>>(),
        })
    }

    fn at(values: &[f64], series: &[f64], k: f64) -> f64 {
        values
            .iter()
            .position(|&v| (v - k).abs() < 1e-9)
            .map_or(f64::NAN, |i| series[i])
    }

    fn write_spectrum_csv(
        path: &Path,
        values: &[f64],
        frequencies: &[f64],
        spectra: &[Vec<f64>],
    ) -> Result<(), Box<dyn Error>> {
        let mut text = String::from("k");
        for f in frequencies {
            write!(text, ",{f}")?;
        }
        text.push('\n');
        for (k, row) in values.iter().zip(spectra) {
            write!(text, "{k}")?;
            for a in row {
                write!(text, ",{a}")?;
            }
            text.push('\n');
        }
        std::fs::write(path, text)?;
        Ok(())
    }

    pub fn run(
        out: &Path,
        plans: &Plans<'_>,
        solver: &MultipleShooting,
    ) -> Result<Value, Box<dyn Error>> {
        let started = Instant::now();
        let options = IntegratorOptions::default();
        let nominal = FeedForward::from_plan(plans.nominal_problem, plans.nominal, &options)?;
        let robust = FeedForward::from_plan(plans.robust_problem, plans.robust, &options)?;
        let values = k_values();
        let tf = FINAL_TIME;

        // Figures 3 and 4: responses at k = 1.4 and 0.6.
        let times: Vec<f64> = (0..=850)
            .map(|i| (tf + WINDOW) * i as f64 / 850.0)
            .collect();
        let mut responses = serde_json::Map::new();
        for (k, name, title) in [
            (
                1.4,
                "fig3_response_k1.4.svg",
                "Test case I: response at k = 1.4 N/m",
            ),
            (
                0.6,
                "fig4_response_k0.6.svg",
                "Test case I: response at k = 0.6 N/m",
            ),
        ] {
            let p = [k, 1.0];
            let tn = nominal.simulate(&p, tf + WINDOW)?;
            let tr = robust.simulate(&p, tf + WINDOW)?;
            let q = |t: &desens::simulate::Trajectory| {
                times.iter().map(|&s| t.state(s)[1]).collect::<Vec<_>>()
            };
            line_plot(
                &out.join(name),
                title,
                "t [s]",
                "q [m]",
                &times,
                &[("nominal", q(&tn)), ("robust", q(&tr))],
            )?;
            responses.insert(
                format!("k={k}"),
                json!({
                    "nominal": residual_vibration(&tn, tf, &p, &window())?,
                    "robust": residual_vibration(&tr, tf, &p, &window())?,
                }),
            );
        }

        // Main sweep over k: residual, spectrum, E(tf) and ∂E/∂k (forward and adjoint).
        let t_sweep = Instant::now();
        let progress = Progress::new("sweep k: residual, spectrum, dE/dk (nominal)", values.len());
        let sweep_nominal = sweep(&nominal, 0, &values, Some(&progress), point)?;
        let progress = Progress::new("sweep k: residual, spectrum, dE/dk (robust)", values.len());
        let sweep_robust = sweep(&robust, 0, &values, Some(&progress), point)?;
        let sweep_s = t_sweep.elapsed().as_secs_f64();
        eprintln!(
            "  [{:.1} s] main sweep done ({sweep_s:.1} s)",
            started.elapsed().as_secs_f64()
        );
        let column = |s: &[Point], f: fn(&Point) -> f64| s.iter().map(f).collect::<Vec<f64>>();
        let peak_n = column(&sweep_nominal, |p| p.residual.peak);
        let peak_r = column(&sweep_robust, |p| p.residual.peak);
        let dedk_n = column(&sweep_nominal, |p| p.de_dk);
        let dedk_r = column(&sweep_robust, |p| p.de_dk);
        // Forward vs adjoint: the largest difference relative to the plan's largest |dE/dk|
        // over the sweep (at k = 1 both are 0 up to the integration error, so a pointwise
        // relative difference means nothing there), and pointwise away from k = 1.
        let mut adjoint_gap = 0.0_f64;
        let mut adjoint_gap_pointwise = 0.0_f64;
        for s in [&sweep_nominal, &sweep_robust] {
            let scale = s.iter().fold(0.0_f64, |a, p| a.max(p.de_dk.abs()));
            for (p, k) in s.iter().zip(&values) {
                let diff = (p.de_dk - p.de_dk_adjoint).abs();
                adjoint_gap = adjoint_gap.max(diff / scale);
                if (k - 1.0).abs() > 0.05 {
                    adjoint_gap_pointwise = adjoint_gap_pointwise.max(diff / p.de_dk.abs());
                }
            }
        }
        let robust_below = values
            .iter()
            .zip(peak_n.iter().zip(&peak_r))
            .filter(|(k, _)| (**k - 1.0).abs() > 1e-9)
            .all(|(_, (n, r))| r < n);
        let sensitivity_below = values
            .iter()
            .zip(dedk_n.iter().zip(&dedk_r))
            .filter(|(k, _)| (**k - 1.0).abs() > 1e-9)
            .all(|(_, (n, r))| r.abs() < n.abs());
        crate::say!(
            "sweep: robust peak < nominal for all k != 1: {robust_below}; |dE/dk| robust < nominal: {sensitivity_below}; forward vs adjoint dE/dk: max difference {adjoint_gap:.1e} of max |dE/dk|, pointwise {adjoint_gap_pointwise:.1e} for |k - 1| > 0.05"
        );
        write_sweep_csv(
            &out.join("energy_sensitivity.csv"),
            "k",
            &values,
            &[
                ("nominal_energy", &column(&sweep_nominal, |p| p.energy)),
                ("robust_energy", &column(&sweep_robust, |p| p.energy)),
                ("nominal_dE_dk", &dedk_n),
                ("robust_dE_dk", &dedk_r),
                (
                    "nominal_dE_dk_adjoint",
                    &column(&sweep_nominal, |p| p.de_dk_adjoint),
                ),
                (
                    "robust_dE_dk_adjoint",
                    &column(&sweep_robust, |p| p.de_dk_adjoint),
                ),
                ("nominal_rms", &column(&sweep_nominal, |p| p.residual.rms)),
                ("robust_rms", &column(&sweep_robust, |p| p.residual.rms)),
            ],
        )?;
        line_plot(
            &out.join("fig7_energy_sensitivity.svg"),
            "Test case I: sensitivity of the residual energy at tf",
            "k [N/m]",
            "dE/dk at tf [J/(N/m)]",
            &values,
            &[("nominal", dedk_n.clone()), ("robust", dedk_r.clone())],
        )?;
        let frequencies = sweep_nominal[0].frequencies.clone();
        let spectra_n: Vec<Vec<f64>> = sweep_nominal.iter().map(|p| p.spectrum.clone()).collect();
        let spectra_r: Vec<Vec<f64>> = sweep_robust.iter().map(|p| p.spectrum.clone()).collect();
        let z_max = spectra_n.iter().flatten().fold(0.0_f64, |a, &b| a.max(b));
        heat_map(
            &out.join("fig8_spectrum_nominal.svg"),
            "Test case I: residual vibration spectrum, nominal plan",
            "k [N/m]",
            "frequency [Hz]",
            "|Q(f)| [m]",
            &values,
            &frequencies,
            &spectra_n,
            z_max,
        )?;
        heat_map(
            &out.join("fig9_spectrum_robust.svg"),
            "Test case I: residual vibration spectrum, robust plan (same colour scale)",
            "k [N/m]",
            "frequency [Hz]",
            "|Q(f)| [m]",
            &values,
            &frequencies,
            &spectra_r,
            z_max,
        )?;
        write_spectrum_csv(
            &out.join("spectrum_nominal.csv"),
            &values,
            &frequencies,
            &spectra_n,
        )?;
        write_spectrum_csv(
            &out.join("spectrum_robust.csv"),
            &values,
            &frequencies,
            &spectra_r,
        )?;
        let spectral_peak = |s: &[Vec<f64>]| -> Vec<Value> {
            s.iter()
                .map(|row| {
                    let (i, a) = row
                        .iter()
                        .enumerate()
                        .skip(1)
                        .fold((0, 0.0_f64), |b, (i, &a)| if a > b.1 { (i, a) } else { b });
                    json!({"frequency_hz": frequencies[i], "amplitude": a})
                })
                .collect()
        };
        let spectrum_dominates = spectra_n
            .iter()
            .zip(&spectra_r)
            .zip(&values)
            .filter(|(_, k)| (**k - 1.0).abs() > 1e-9)
            .all(|((n, r), _)| {
                r.iter().cloned().fold(0.0, f64::max) < n.iter().cloned().fold(0.0, f64::max)
            });

        // Forward vs adjoint: agreement and cost at k = 0.6 and 1.4.
        let energy = MassSpring::default();
        let mut methods = Vec::new();
        for k in [0.6, 1.4] {
            for (name, ev) in [("nominal", &nominal), ("robust", &robust)] {
                let p = [k, 1.0];
                let mut row = serde_json::Map::new();
                for (label, wrt) in [("k", vec![0]), ("k_and_m", vec![0, 1])] {
                    for method in [SensitivityMethod::Forward, SensitivityMethod::Adjoint] {
                        let repeats = 10;
                        let start = Instant::now();
                        let mut result = None;
                        for _ in 0..repeats {
                            result = Some(ev.energy_sensitivity(&energy, &p, &wrt, method)?);
                        }
                        let us = start.elapsed().as_secs_f64() * 1e6 / repeats as f64;
                        let r = result.ok_or("no repeat ran")?;
                        row.insert(
                            format!("{label}_{method:?}").to_lowercase(),
                            json!({"gradient": r.gradient, "energy": r.energy, "plant_passes": r.plant_passes, "time_us": us}),
                        );
                    }
                }
                methods.push(json!({"plan": name, "k": k, "results": row}));
            }
        }

        eprintln!(
            "  [{:.1} s] forward/adjoint timing done",
            started.elapsed().as_secs_f64()
        );
        // Second zero of the robust plan near k = 0.6 (paper, section 4)?
        let minima_n = local_minima(&values, &peak_n);
        let minima_r = local_minima(&values, &peak_r);

        // Two-parameter desensitization w.r.t. k and m (tf = 2 s).
        let t_km = Instant::now();
        // Desensitizing w.r.t. k and m together is (nearly) infeasible: scaling k and m by the
        // same factor is the same as scaling the input gain, so k S_k + m S_m at tf is the
        // linearised response to -u, which for a linear spring cannot vanish on a motion that
        // starts away from the origin. The effort grows without bound as S(tf) → 0, so the
        // target S(tf) = (1 - σ) S_nominal(tf) is ramped in segments up to σ = 0.8 and the cost
        // recorded at each; the σ = 0.8 plan is the one evaluated.
        let km_problem = mass_spring::problem_with(MassSpring::default(), FINAL_TIME, &["k", "m"])?;
        let km_nominal = solver.solve(&km_problem.nominal(), &Guess::Default)?;
        let (mut km_solution, km_s_nominal) = embed_nominal(&km_problem, &km_nominal, solver)?;
        let mut km_sigma = 0.0;
        let mut km_path = Vec::new();
        let mut km_status = "reached".to_string();
        for target in KM_SIGMAS {
            let segment = ContinuationOptions {
                min_step: 0.02,
                max_steps: 30,
                ..Default::default()
            };
            let from = km_sigma;
            let outcome = continuation(&segment, km_solution.clone(), |s: f64, guess: &Guess| {
                let sigma = from + (target - from) * s;
                let mut p = km_problem.clone();
                let goal: Vec<f64> = km_s_nominal.iter().map(|v| (1.0 - sigma) * v).collect();
                p.set_sensitivity_target(&goal).map_err(|e| e.to_string())?;
                solver.solve(&p, guess).map_err(|e| e.to_string())
            });
            match outcome {
                Ok(o) => {
                    km_solution = o.solution;
                    km_sigma = target;
                    km_path.push(json!({
                        "sigma": target,
                        "cost": km_solution.cost,
                        "time_s": t_km.elapsed().as_secs_f64(),
                    }));
                }
                Err(e) => {
                    km_status = format!("stopped before sigma = {target}: {e}");
                    break;
                }
            }
        }
        let km_solve_s = t_km.elapsed().as_secs_f64();
        let km = FeedForward::from_plan(&km_problem, &km_solution, &options)?;
        let m_values: Vec<f64> = (0..=140).map(|i| 0.30 + 0.01 * i as f64).collect();
        let peak_km_k = peaks(&km, 0, &values, "sweep k (robust k, m)")?;
        let peak_n_m = peaks(&nominal, 1, &m_values, "sweep m (nominal)")?;
        let peak_r_m = peaks(&robust, 1, &m_values, "sweep m (robust k)")?;
        let peak_km_m = peaks(&km, 1, &m_values, "sweep m (robust k, m)")?;
        let grid_axis: Vec<f64> = (0..=16).map(|i| 0.6 + 0.05 * i as f64).collect();
        let mut grids = serde_json::Map::new();
        for (name, label) in [
            ("nominal", "grid k x m (nominal)"),
            ("robust_k", "grid k x m (robust k)"),
            ("robust_km", "grid k x m (robust k, m)"),
        ] {
            let progress = Progress::new(label, grid_axis.len() * grid_axis.len());
            let grid = match name {
                "nominal" => sweep_grid(
                    &nominal,
                    (0, &grid_axis),
                    (1, &grid_axis),
                    Some(&progress),
                    residual,
                )?,
                "robust_k" => sweep_grid(
                    &robust,
                    (0, &grid_axis),
                    (1, &grid_axis),
                    Some(&progress),
                    residual,
                )?,
                _ => sweep_grid(
                    &km,
                    (0, &grid_axis),
                    (1, &grid_axis),
                    Some(&progress),
                    residual,
                )?,
            };
            let peaks: Vec<f64> = grid.values.iter().map(|r| r.peak).collect();
            let worst = peaks.iter().cloned().fold(0.0, f64::max);
            let mean = peaks.iter().sum::<f64>() / peaks.len() as f64;
            grids.insert(
                name.into(),
                json!({"worst_peak": worst, "mean_peak": mean, "peaks_row_major_k_by_m": peaks}),
            );
        }
        line_plot_log(
            &out.join("fig_two_parameter_k.svg"),
            "Test case I: desensitized w.r.t. k vs w.r.t. k and m (m = 1 kg)",
            "k [N/m]",
            "max |q| after tf [m]",
            &values,
            &[
                ("nominal", peak_n.clone()),
                ("robust (k)", peak_r.clone()),
                ("robust (k, m)", peak_km_k.clone()),
            ],
            1e-9,
        )?;
        line_plot_log(
            &out.join("fig_two_parameter_m.svg"),
            "Test case I: mass error (k = 1 N/m)",
            "m [kg]",
            "max |q| after tf [m]",
            &m_values,
            &[
                ("nominal", peak_n_m.clone()),
                ("robust (k)", peak_r_m.clone()),
                ("robust (k, m)", peak_km_m.clone()),
            ],
            1e-9,
        )?;
        let km_u0 = km_solution.control(&km_problem, 0.0)?[0];
        crate::say!(
            "robust (k, m): sigma = {km_sigma:.2} ({km_status}); J = {:.6}, u(0) = {:.4}, {:.2} s; J along the ramp: {}",
            km_solution.cost,
            km_u0,
            km_solve_s,
            km_path
                .iter()
                .map(|p| format!(
                    "{}: {:.1}",
                    p["sigma"],
                    p["cost"].as_f64().unwrap_or(f64::NAN)
                ))
                .collect::<Vec<_>>()
                .join(", ")
        );

        eprintln!(
            "  [{:.1} s] two-parameter study done",
            started.elapsed().as_secs_f64()
        );
        // ZV and ZVD shapers vs the optimal plans at the common horizon 2 + 2π s.
        let t_shapers = Instant::now();
        let horizon = SHAPER_HORIZON;
        // Over 2 + 2π s the Duffing problem has several extremals: the σ-ramp from the nominal
        // plan meets a fold near σ = 0.58, while a direct solve of the desensitized problem
        // from the default guess converges (with 8 shooting intervals). Both plans here are
        // direct solves from the default guess.
        let long = MultipleShooting::new(ShootingOptions {
            nodes: Nodes::Uniform(8),
            ..solver.options.clone()
        })?;
        let tc_problem = mass_spring::problem_with(MassSpring::default(), horizon, &["k"])?;
        let tc_nominal_problem = tc_problem.nominal();
        let tc_nominal = long.solve(&tc_nominal_problem, &Guess::Default)?;
        let tc_robust = long.solve(&tc_problem, &Guess::Default)?;
        for (name, s) in [("nominal", &tc_nominal), ("robust", &tc_robust)] {
            if !s.converged() {
                return Err(format!("{name} plan over 2 + 2π s: {:?}", s.termination).into());
            }
        }
        crate::say!(
            "plans over 2 + 2π s: nominal J = {:.6}, robust J = {:.6}",
            tc_nominal.cost,
            tc_robust.cost
        );
        let nominal_tc = FeedForward::from_plan(&tc_nominal_problem, &tc_nominal, &options)?;
        let robust_tc = FeedForward::from_plan(&tc_problem, &tc_robust, &options)?;
        let zv_shaper = Shaper::zv(1.0, 0.0)?;
        let zvd_shaper = Shaper::zvd(1.0, 0.0)?;
        let zv = shaped(zv_shaper.clone(), horizon, &options)?;
        let zvd = shaped(zvd_shaper.clone(), horizon, &options)?;
        let peak_ntc = peaks(&nominal_tc, 0, &values, "sweep k (nominal, 2 + 2π s)")?;
        let peak_rtc = peaks(&robust_tc, 0, &values, "sweep k (robust, 2 + 2π s)")?;
        let peak_zv = peaks(&zv, 0, &values, "sweep k (ZV)")?;
        let peak_zvd = peaks(&zvd, 0, &values, "sweep k (ZVD)")?;
        // The same shaped references on the linearised plant m q'' = -k q + u (u = k̂ r): the
        // shapers' own model, where they are exact at k = 1.
        let linear_zv = linear_shaped(zv_shaper.clone(), horizon, &options)?;
        let linear_zvd = linear_shaped(zvd_shaper.clone(), horizon, &options)?;
        let peak_lzv = peaks(&linear_zv, 0, &values, "sweep k (ZV, linear spring)")?;
        let peak_lzvd = peaks(&linear_zvd, 0, &values, "sweep k (ZVD, linear spring)")?;
        line_plot(
            &out.join("fig_shapers_linearised.svg"),
            "ZV/ZVD references on the linearised plant (force u = k̂ r)",
            "k [N/m]",
            "max |q| after tf [m]",
            &values,
            &[("ZV", peak_lzv.clone()), ("ZVD", peak_lzvd.clone())],
        )?;
        let linear_json = json!({
            "plant": "m q'' = -k q + u, u = k_hat r, k_hat = 1, from q = 1 at rest",
            "zv": {"peak_at_k_1": at(&values, &peak_lzv, 1.0), "peak_at_k_0.9": at(&values, &peak_lzv, 0.9), "peak_at_k_1.1": at(&values, &peak_lzv, 1.1), "peak_at_k_0.6": at(&values, &peak_lzv, 0.6), "peak_at_k_1.4": at(&values, &peak_lzv, 1.4)},
            "zvd": {"peak_at_k_1": at(&values, &peak_lzvd, 1.0), "peak_at_k_0.9": at(&values, &peak_lzvd, 0.9), "peak_at_k_1.1": at(&values, &peak_lzvd, 1.1), "peak_at_k_0.6": at(&values, &peak_lzvd, 0.6), "peak_at_k_1.4": at(&values, &peak_lzvd, 1.4)},
            "values": values,
            "zv_peak": peak_lzv,
            "zvd_peak": peak_lzvd,
        });
        line_plot_log(
            &out.join("fig_shapers_residual.svg"),
            "Test case I: optimal plans and ZV/ZVD shapers, peak residual vs k",
            "k [N/m]",
            "max |q| after tf [m]",
            &values,
            &[
                ("nominal, tf = 2 s", peak_n.clone()),
                ("robust, tf = 2 s", peak_r.clone()),
                ("nominal, tf = 2 + 2π s", peak_ntc.clone()),
                ("robust, tf = 2 + 2π s", peak_rtc.clone()),
                ("ZV, 2 + 2π s", peak_zv.clone()),
                ("ZVD, 2 + 2π s", peak_zvd.clone()),
            ],
            1e-9,
        )?;
        let shapers_s = t_shapers.elapsed().as_secs_f64();

        eprintln!("  [{:.1} s] shapers done", started.elapsed().as_secs_f64());
        // Insensitivity bands and efforts.
        let worst = |s: &[f64]| s.iter().cloned().fold(0.0, f64::max);
        let threshold_2 = BAND_FRACTION * worst(&peak_n);
        let threshold_tc = BAND_FRACTION * worst(&peak_ntc);
        let mut plans_json = serde_json::Map::new();
        let entries: [(&str, f64, &Vec<f64>, f64, f64); 7] = [
            (
                "nominal",
                tf,
                &peak_n,
                threshold_2,
                nominal.control_effort(64)?,
            ),
            (
                "robust_k",
                tf,
                &peak_r,
                threshold_2,
                robust.control_effort(64)?,
            ),
            (
                "robust_k_m",
                tf,
                &peak_km_k,
                threshold_2,
                km.control_effort(64)?,
            ),
            (
                "nominal_2+2pi",
                horizon,
                &peak_ntc,
                threshold_tc,
                nominal_tc.control_effort(64)?,
            ),
            (
                "robust_k_2+2pi",
                horizon,
                &peak_rtc,
                threshold_tc,
                robust_tc.control_effort(64)?,
            ),
            (
                "zv_2+2pi",
                horizon,
                &peak_zv,
                threshold_tc,
                zv.control_effort(64)?,
            ),
            (
                "zvd_2+2pi",
                horizon,
                &peak_zvd,
                threshold_tc,
                zvd.control_effort(64)?,
            ),
        ];
        for (name, duration, peaks, threshold, effort) in entries {
            let band = insensitivity_band(&values, peaks, threshold, 1.0);
            plans_json.insert(
                name.into(),
                json!({
                    "duration_s": duration,
                    "effort": effort,
                    "peak_at_k_1": at(&values, peaks, 1.0),
                    "peak_at_k_0.6": at(&values, peaks, 0.6),
                    "peak_at_k_1.4": at(&values, peaks, 1.4),
                    "worst_peak": worst(peaks),
                    "band_threshold": threshold,
                    "insensitivity_band": band_json(band, &values),
                }),
            );
        }

        // Monte Carlo under k ~ U[0.6, 1.4] (same samples for every plan).
        let t_mc = Instant::now();
        let mc_options = MonteCarloOptions {
            samples: MC_SAMPLES,
            seed: MC_SEED,
            percentiles: vec![50.0, 90.0, 95.0, 99.0],
        };
        let distribution = [(
            0,
            Distribution::Uniform {
                low: 0.6,
                high: 1.4,
            },
        )];
        let mut mc = serde_json::Map::new();
        let mut quantiles = Vec::new();
        macro_rules! mc_run {
            ($name:expr, $ev:expr) => {{
                let progress = Progress::new(format!("Monte Carlo ({})", $name), MC_SAMPLES);
                let r = monte_carlo($ev, &distribution, &mc_options, Some(&progress), |e, p| {
                    residual(e, p).map(|r| r.peak)
                })?;
                mc.insert($name.to_string(), mc_json(&r));
                let mut sorted = r.values.clone();
                sorted.sort_by(f64::total_cmp);
                quantiles.push(($name, sorted));
            }};
        }
        mc_run!("nominal", &nominal);
        mc_run!("robust_k", &robust);
        mc_run!("robust_k_m", &km);
        mc_run!("nominal_2+2pi", &nominal_tc);
        mc_run!("robust_k_2+2pi", &robust_tc);
        mc_run!("zv_2+2pi", &zv);
        mc_run!("zvd_2+2pi", &zvd);
        let mc_s = t_mc.elapsed().as_secs_f64();
        let probability: Vec<f64> = (0..MC_SAMPLES)
            .map(|i| (i as f64 + 0.5) / MC_SAMPLES as f64)
            .collect();
        let series: Vec<(&str, Vec<f64>)> =
            quantiles.iter().map(|(n, s)| (*n, s.clone())).collect();
        line_plot_log(
            &out.join("fig_monte_carlo_quantiles.svg"),
            "Test case I: peak residual under k ~ U[0.6, 1.4] N/m (1000 samples)",
            "probability",
            "quantile of max |q| after tf [m]",
            &probability,
            &series,
            1e-9,
        )?;

        write_sweep_csv(
            &out.join("shapers_sweep.csv"),
            "k",
            &values,
            &[
                ("nominal_tf2", &peak_n),
                ("robust_tf2", &peak_r),
                ("robust_km_tf2", &peak_km_k),
                ("nominal_2pi2", &peak_ntc),
                ("robust_2pi2", &peak_rtc),
                ("zv", &peak_zv),
                ("zvd", &peak_zvd),
            ],
        )?;

        crate::say!(
            "analysis: sweeps {sweep_s:.1} s, shapers {shapers_s:.1} s, Monte Carlo {mc_s:.1} s, total {:.1} s",
            started.elapsed().as_secs_f64()
        );
        Ok(json!({
            "analysis_settings": {
                "residual_window_s": WINDOW,
                "spectrum": {
                    "window_s": SPECTRUM_WINDOW,
                    "samples": SPECTRUM_SAMPLES,
                    "fft_length": SPECTRUM_FFT,
                    "taper": "Hann",
                    "resolution_hz": 1.0 / SPECTRUM_WINDOW,
                    "shown_up_to_hz": SPECTRUM_MAX_HZ,
                },
                "integrator": options,
            },
            "responses": responses,
            "sweep_k_analysis": {
                "values": values,
                "nominal_peak": peak_n,
                "robust_peak": peak_r,
                "nominal_rms": column(&sweep_nominal, |p| p.residual.rms),
                "robust_rms": column(&sweep_robust, |p| p.residual.rms),
                "nominal_energy": column(&sweep_nominal, |p| p.energy),
                "robust_energy": column(&sweep_robust, |p| p.energy),
                "nominal_dE_dk": dedk_n,
                "robust_dE_dk": dedk_r,
                "dE_dk_forward_vs_adjoint_max_difference_over_max_abs": adjoint_gap,
                "dE_dk_forward_vs_adjoint_max_relative_difference_away_from_k_1": adjoint_gap_pointwise,
                "robust_peak_below_nominal_for_all_k_not_1": robust_below,
                "robust_abs_dE_dk_below_nominal_for_all_k_not_1": sensitivity_below,
                "robust_spectrum_peak_below_nominal_for_all_k_not_1": spectrum_dominates,
                "nominal_local_minima": minima_n,
                "robust_local_minima": minima_r,
                "nominal_spectral_peak": spectral_peak(&spectra_n),
                "robust_spectral_peak": spectral_peak(&spectra_r),
                "time_s": sweep_s,
            },
            "sensitivity_methods": methods,
            "two_parameter": {
                "desensitized": ["k", "m"],
                "sigma_reached": km_sigma,
                "path": km_path,
                "target": "S(tf) = (1 - sigma) S_nominal(tf) for S = [dx/dk, dx/dm]",
                "status": km_status,
                "cost": km_solution.cost,
                "u0": km_u0,
                "sensitivity_tf": km_solution.sensitivity(FINAL_TIME).as_slice(),
                "newton_iterations": km_solution.counters.newton_iterations,
                "solve_s": km_solve_s,
                "sweep_k": {"values": values, "peak": peak_km_k},
                "sweep_m": {
                    "values": m_values,
                    "nominal_peak": peak_n_m,
                    "robust_k_peak": peak_r_m,
                    "robust_km_peak": peak_km_m,
                },
                "grid_k_m": {"axis": grid_axis, "plans": grids},
            },
            "shapers": {
                "horizon_s": horizon,
                "design": "linearised plant, omega = sqrt(k/m) = 1 rad/s, undamped",
                "construction": "reference r(t) = sum_i A_i r_b(t - t_i), r_b a quintic rest-to-rest step from 1 to 0 of duration horizon - shaper length; force u = k_hat (r + r^3), k_hat = 1",
                "zv": zv_shaper,
                "zvd": zvd_shaper,
                "nominal_cost": tc_nominal.cost,
                "robust_cost": tc_robust.cost,
                "plans_solved": "directly from the default guess with 8 shooting intervals (the sigma-ramp from the nominal plan stalls at a fold near sigma = 0.58)",
                "infeasible_at_tf_2": "ZV lasts pi s and ZVD 2 pi s at omega = 1 rad/s, both longer than tf = 2 s",
                "on_linearised_plant": linear_json,
            },
            "plans_compared": plans_json,
            "insensitivity_rule": "k band around 1 where max |q| after tf <= 5% of the worst residual of the nominal plan of the same horizon over k in [0.3, 1.7]",
            "monte_carlo": {
                "distribution": "k ~ U[0.6, 1.4] N/m, m = 1 kg",
                "samples": MC_SAMPLES,
                "seed": MC_SEED,
                "rng": "ChaCha8",
                "metric": "max |q| over [tf, tf + 15 s]",
                "plans": mc,
                "time_s": mc_s,
            },
            "analysis_time_s": started.elapsed().as_secs_f64(),
        }))
    }
}
