//! Test case II (paper section 5): exact-friction plans for the flexible link, evaluated on the
//! event-driven plant with stiction, with the sweeps, CSVs and SVG figures.

use desens::analysis::{Output, Window, residual_spectrum};
use desens::cases::flexible_link::exact::{self, Desensitize, ExactOptions, LinkPlan};
use desens::cases::flexible_link::{
    self as link_case, FlexibleLink, RESIDUAL_WINDOW, peak_residual_vibration,
};
use desens::friction::direct::{DirectArc, DirectError, DirectPlan};
use desens::friction::plan::{ArcMode, ArcSpan};
use desens::friction::smoothed::{SmoothedOptions, SmoothedPlan, SmoothingModel, eps_continuation};
use desens::friction::{self, Mode};
use desens::hybrid::{HybridOptions, HybridSimulation};
use desens::simulate::Trajectory;
use serde_json::{Value, json};
use std::error::Error;
use std::fmt::Write as _;
use std::path::Path;
use std::time::Instant;

use super::{heat_map, line_plot, line_plot_log, write_sweep_csv};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// The failures of this run.
type Failure = Box<dyn Error>;

/// Runs `f` `runs` times; returns the last result and the median wall time [ms].
fn timed<T, E>(runs: usize, mut f: impl FnMut() -> Result<T, E>) -> Result<(T, f64), E> {
    let mut times = Vec::with_capacity(runs);
    let mut last = None;
    for _ in 0..runs.max(1) {
        let start = Instant::now();
        last = Some(f()?);
        times.push(start.elapsed().as_secs_f64() * 1e3);
    }
    Ok((last.expect("ran at least once"), median(times)))
}

fn mode_name(mode: ArcMode) -> &'static str {
    match mode {
        ArcMode::Stuck => "rest",
        ArcMode::Forward => "forward",
        ArcMode::Backward => "backward",
    }
}

/// The planned arc mode of a simulated mode.
fn arc_mode(mode: Mode) -> ArcMode {
    match mode {
        Mode::Stuck => ArcMode::Stuck,
        Mode::SlidingForward => ArcMode::Forward,
        Mode::SlidingBackward => ArcMode::Backward,
    }
}

fn arcs_json(arcs: &[ArcSpan]) -> Value {
    Value::Array(
        arcs.iter()
            .map(|a| json!({"mode": mode_name(a.mode), "t_start": a.t_start, "t_end": a.t_end}))
            .collect(),
    )
}

/// A direct plan's structure as arc spans.
fn spans(arcs: &[DirectArc]) -> Vec<ArcSpan> {
    arcs.iter()
        .map(|a| ArcSpan {
            mode: arc_mode(a.mode),
            t_start: a.t_start,
            t_end: a.t_end,
        })
        .collect()
}

/// The start of the final rest of a structure, if it ends at rest.
fn final_rest(arcs: &[ArcSpan]) -> Option<f64> {
    arcs.last()
        .filter(|a| a.mode == ArcMode::Stuck)
        .map(|a| a.t_start)
}

fn mode_check(plan: &LinkPlan) -> Option<String> {
    plan.check_modes(&FlexibleLink::default(), 400)
        .err()
        .map(|e| e.to_string())
}

fn section(plan: &LinkPlan, solve_ms: f64, runs: usize) -> Value {
    json!({
        "cost": plan.cost,
        "friction": "exact",
        "eps": Value::Null,
        "boundary_residual": plan.residual_norm,
        "newton_iterations": plan.counters.newton_iterations,
        "solve_ms": solve_ms,
        "solve_runs": runs,
        "arcs": arcs_json(&plan.structure()),
        "motion_end": plan.motion_end(),
        "u0": plan.control(0.0)[0],
        "mode_check": mode_check(plan).unwrap_or_else(|| "consistent with stiction".to_string()),
        "counters": plan.counters,
    })
}

fn direct_section(
    plan: &DirectPlan,
    desensitize: Desensitize,
    arcs: &[ArcSpan],
    solve_ms: f64,
    runs: usize,
) -> Value {
    json!({
        "cost": plan.cost,
        "friction": "exact",
        "eps": Value::Null,
        "method": "direct single shooting on the event-driven plant (augmented Lagrangian, Levenberg-Marquardt)",
        "desensitize": desensitize,
        "boundary_residual": plan.violation,
        "newton_iterations": plan.iterations,
        "simulations": plan.simulations,
        "solve_ms": solve_ms,
        "solve_runs": runs,
        "arcs": arcs_json(arcs),
        "motion_end": final_rest(arcs),
        "terminal_error": plan.terminal_error,
        "terminal_sensitivity": plan.sensitivity.first(),
        "intervals": plan.intervals(),
        "u0": plan.control(0.0)[0],
    })
}

/// A plan of either method, as the figures and sweeps see it.
#[derive(Clone)]
pub(super) enum AnyPlan {
    /// An indirect (multi-arc PMP) plan.
    Exact(LinkPlan),
    /// A direct plan with its nominal trajectory and the two trajectories at `c (1 ± h)` that
    /// give `S` by central differences.
    Direct {
        plan: Box<DirectPlan>,
        nominal: Trajectory,
        plus: Trajectory,
        minus: Trajectory,
        h: f64,
    },
}

impl AnyPlan {
    pub(super) fn direct(plan: DirectPlan) -> Result<Self, Failure> {
        let c = FlexibleLink::default().c;
        let h = 1e-3 * c;
        let sim = |c| link_case::apply_plan(c, plan.tf, plan.nodes(), |t| plan.control(t)[0]);
        let nominal = sim(c)?.trajectory;
        let plus = sim(c + h)?.trajectory;
        let minus = sim(c - h)?.trajectory;
        Ok(AnyPlan::Direct {
            plan: Box::new(plan),
            nominal,
            plus,
            minus,
            h,
        })
    }

    fn tf(&self) -> f64 {
        match self {
            AnyPlan::Exact(p) => p.tf,
            AnyPlan::Direct { plan, .. } => plan.tf,
        }
    }

    pub(super) fn control(&self, t: f64) -> f64 {
        match self {
            AnyPlan::Exact(p) => p.control(t)[0],
            AnyPlan::Direct { plan, .. } => plan.control(t)[0],
        }
    }

    fn state(&self, t: f64) -> Vec<f64> {
        match self {
            AnyPlan::Exact(p) => p.state(t).as_slice().to_vec(),
            AnyPlan::Direct { nominal, .. } => nominal.state(t).as_slice().to_vec(),
        }
    }

    fn sensitivity(&self, t: f64) -> Vec<f64> {
        match self {
            AnyPlan::Exact(p) => p
                .sensitivity(t)
                .map_or_else(|| vec![0.0; 4], |s| s.as_slice().to_vec()),
            AnyPlan::Direct { plus, minus, h, .. } => {
                let (a, b) = (plus.state(t), minus.state(t));
                (0..4).map(|k| (a[k] - b[k]) / (2.0 * h)).collect()
            }
        }
    }

    fn simulate(&self, c: f64) -> Result<HybridSimulation<Mode>, Failure> {
        let sim = match self {
            AnyPlan::Exact(p) => {
                link_case::apply_plan(c, p.tf, p.breakpoints(), |t| p.control(t)[0])
            }
            AnyPlan::Direct { plan, .. } => {
                link_case::apply_plan(c, plan.tf, plan.nodes(), |t| plan.control(t)[0])
            }
        };
        Ok(sim?)
    }
}

/// Peak residual vibration and `E(tf)` of `plan` on the exact plant with stiffness `c`.
fn evaluate(plan: &AnyPlan, c: f64) -> Result<(f64, f64, HybridSimulation<Mode>), Failure> {
    let sim = plan.simulate(c)?;
    let peak = peak_residual_vibration(&sim.trajectory, plan.tf(), c);
    let p = FlexibleLink::default().parameters_with(&[("c", c)])?;
    let x = sim.trajectory.state(plan.tf());
    let energy = FlexibleLink::default().energy(x.as_slice(), &p);
    Ok((peak, energy, sim))
}

/// Evaluates `plan` at every `c` in `values` on two threads (each with its own copy of the plan,
/// whose AD caches are not shared).
pub(super) fn sweep_c(plan: &AnyPlan, values: &[f64]) -> Result<Vec<(f64, f64)>, Failure> {
    let half = values.len() / 2;
    let (a, b) = values.split_at(half);
    // Errors cross the threads as text.
    let run = |plan: AnyPlan, chunk: &[f64]| -> Result<Vec<(f64, f64)>, String> {
        chunk
            .iter()
            .map(|&c| evaluate(&plan, c).map(|(p, e, _)| (p, e)))
            .collect::<Result<_, _>>()
            .map_err(|e| e.to_string())
    };
    let (ra, rb) = std::thread::scope(|s| {
        let pa = plan.clone();
        let pb = plan.clone();
        let ha = s.spawn(move || run(pa, a));
        let hb = s.spawn(move || run(pb, b));
        (ha.join(), hb.join())
    });
    let mut out = ra.map_err(|_| "a thread of the c sweep panicked")??;
    out.extend(rb.map_err(|_| "a thread of the c sweep panicked")??);
    Ok(out)
}

fn write_plan_csv(path: &Path, plan: &AnyPlan) -> Result<(), Box<dyn Error>> {
    let mut text =
        String::from("t,theta_m,dtheta_m,Gamma,dGamma,u,S_theta_m,S_dtheta_m,S_Gamma,S_dGamma\n");
    for i in 0..=800 {
        let t = plan.tf() * i as f64 / 800.0;
        let x = plan.state(t);
        let s = plan.sensitivity(t);
        writeln!(
            text,
            "{t},{},{},{},{},{},{},{},{},{}",
            x[0],
            x[1],
            x[2],
            x[3],
            plan.control(t),
            s[0],
            s[1],
            s[2],
            s[3]
        )?;
    }
    std::fs::write(path, text)?;
    Ok(())
}

/// What test case II's run includes beyond the default plans, sweeps and figures.
#[derive(Clone, Copy, Debug)]
pub struct LinkOptions {
    /// The robust smoothed-friction ε-chain (several minutes on 2 cores).
    pub smoothed_robust: bool,
    /// The robust direct method with all four `S(tf) = 0` (it does not converge; about 5 s).
    pub full_conditions: bool,
    /// The range study over `c ∈ [3, 7]` ([`super::flexible_link_range`], about 30 s).
    pub range: bool,
}

impl Default for LinkOptions {
    fn default() -> Self {
        Self {
            smoothed_robust: false,
            full_conditions: false,
            range: true,
        }
    }
}

/// The peak residual vibration that a smoothed-friction plan leaves on the exact plant with
/// stiction at stiffness `c` (its control fed forward, `u = 0` after `tf`).
fn smoothed_peak(plan: &SmoothedPlan<FlexibleLink>, c: f64) -> Result<f64, Box<dyn Error>> {
    let p = FlexibleLink::default().parameters_with(&[("c", c)])?;
    let sim = friction::feed_forward(
        &FlexibleLink::default(),
        &p,
        &plan.problem,
        &plan.solution,
        plan.solution.tf + RESIDUAL_WINDOW,
        &HybridOptions::default(),
    )?;
    Ok(peak_residual_vibration(
        &sim.trajectory,
        plan.solution.tf,
        c,
    ))
}

/// Runs test case II and writes everything into `out`.
pub fn run(out: &Path, link: &LinkOptions) -> Result<Value, Box<dyn Error>> {
    std::fs::create_dir_all(out)?;
    let options = ExactOptions::default();
    let runs = 5;
    let clock = Instant::now();
    // The smoothed-friction ε-chains need none of the exact plans: they run on a thread of
    // their own while the exact plans are solved, and are reported in their place below.
    let targets = [0.1, 0.03, 0.01];
    let smoothed_robust = link.smoothed_robust;
    let tf = options.tf;
    let chains = std::thread::spawn(move || {
        let start = Instant::now();
        let nominal = eps_continuation(
            &FlexibleLink::default(),
            &exact::task(tf, false),
            SmoothingModel::Tanh,
            &targets,
            &SmoothedOptions::default(),
        );
        let nominal_s = start.elapsed().as_secs_f64();
        // The robust chain (vibration desensitized, S_θm(tf) free, as the exact robust plan)
        // is slow: opt in with --smoothed-robust.
        let robust = smoothed_robust.then(|| {
            let start = Instant::now();
            let smoothed_options = SmoothedOptions {
                free_components: vec![0],
                ..SmoothedOptions::default()
            };
            let chain = eps_continuation(
                &FlexibleLink::default(),
                &exact::task(tf, true),
                SmoothingModel::Tanh,
                &targets,
                &smoothed_options,
            );
            (chain, start.elapsed().as_secs_f64())
        });
        ((nominal, nominal_s), robust)
    });

    eprintln!(
        "  [II {:5.1} s] exact-friction nominal plans",
        clock.elapsed().as_secs_f64()
    );
    let (nominal, nominal_ms) = timed(runs, || exact::nominal(&options))?;
    let (moving, moving_ms) = timed(runs, || exact::nominal_moving(&options))?;
    crate::say!(
        "nominal (exact friction, {:?}): J = {:.10}, motion ends at {:.4} s, residual {:.1e}, median {:.1} ms",
        nominal
            .structure()
            .iter()
            .map(|a| mode_name(a.mode))
            .collect::<Vec<_>>(),
        nominal.cost,
        nominal.motion_end(),
        nominal.residual_norm,
        nominal_ms
    );
    crate::say!(
        "nominal moving all the time (local extremal): J = {:.10}",
        moving.cost
    );

    eprintln!(
        "  [II {:5.1} s] exact-friction robust plan (vibration desensitized, indirect)",
        clock.elapsed().as_secs_f64()
    );
    let (robust, robust_ms) = timed(runs, || exact::robust_vibration(&options))?;
    crate::say!(
        "robust (exact friction, {:?}): J = {:.10}, motion ends at {:.4} s, residual {:.1e}, S(T-) = {:.3?}, median {:.1} ms",
        robust
            .structure()
            .iter()
            .map(|a| mode_name(a.mode))
            .collect::<Vec<_>>(),
        robust.cost,
        robust.motion_end(),
        robust.residual_norm,
        robust
            .sensitivity(robust.motion_end())
            .unwrap_or_default()
            .as_slice(),
        robust_ms
    );
    // All four S(tf⁺) = 0: the robust direct method from the one-mode robust arc, on 30
    // intervals. It does not converge (docs/method.md §8 derives why); the last iterate is kept.
    // Opt in with --link-full-conditions (5 s).
    eprintln!(
        "  [II {:5.1} s] robust plan with S(tf) = 0 (robust direct method on the real plant)",
        clock.elapsed().as_secs_f64()
    );
    let start = Instant::now();
    let robust_attempt = link
        .full_conditions
        .then(|| exact::full_conditions(&options, 30));
    let robust_full_ms = start.elapsed().as_secs_f64() * 1e3;
    let direct_json = |plan: &DirectPlan| {
        json!({
            "cost": plan.cost,
            "violation": plan.violation,
            "terminal_sensitivity": plan.sensitivity.first(),
            "arcs": arcs_json(&spans(&plan.structure(1e-4))),
        })
    };
    let method = "direct on the event-driven plant (friction::direct::plan_robust), 30 intervals";
    let (robust_full, robust_status) = match robust_attempt {
        None => {
            crate::say!(
                "robust with all four S(tf) = 0: not run (--link-full-conditions runs it; it does not converge, docs/method.md §8)"
            );
            (
                None,
                json!({"status": "not run by default (--link-full-conditions); it does not converge, docs/method.md §8", "method": method}),
            )
        }
        Some(Ok(r)) => {
            crate::say!(
                "robust with all four S(tf) = 0: J = {:.6}, violation {:.1e}",
                r.plan.cost,
                r.plan.violation
            );
            let status = json!({"status": "converged", "method": method, "solve_ms": robust_full_ms, "plan": direct_json(&r.plan)});
            (Some(r.plan), status)
        }
        Some(Err(DirectError::NotConverged {
            violation, last, ..
        })) => {
            crate::say!(
                "robust with all four S(tf) = 0 does not converge: violation {violation:.1e} (last iterate J = {:.6}, S(tf) = {:?})",
                last.cost,
                last.sensitivity.first()
            );
            let status = json!({
                "status": "not converged",
                "method": method,
                "violation": violation,
                "solve_ms": robust_full_ms,
                "last_iterate": direct_json(&last),
            });
            (None, status)
        }
        Some(Err(e)) => {
            crate::say!("robust plan with all four S(tf) = 0 failed: {e}");
            (
                None,
                json!({"status": "failed", "method": method, "error": e.to_string()}),
            )
        }
    };
    let (one_mode, one_mode_ms) = timed(1, || exact::robust_one_mode(&options))?;

    // The robust plan on the real plant by direct single shooting, from the nominal plan.
    eprintln!(
        "  [II {:5.1} s] robust plan by direct shooting on the real plant (S_θm', S_Γ, S_Γ' = 0 at tf)",
        clock.elapsed().as_secs_f64()
    );
    let direct_options = exact::direct_options();
    let mut direct_times = Vec::new();
    let mut direct_last = None;
    let guess = |t: f64| nominal.control(t)[0];
    // One timed solve: the check takes seconds, and `solve_runs` records the count.
    let direct_runs = 1;
    for _ in 0..direct_runs {
        let start = Instant::now();
        let p = exact::direct(guess, Desensitize::Vibration, &direct_options)?;
        direct_times.push(start.elapsed().as_secs_f64() * 1e3);
        direct_last = Some(p);
    }
    let direct_robust = direct_last.ok_or("no direct run")?;
    crate::say!(
        "robust by direct shooting vs indirect: J difference {:.1e}",
        direct_robust.cost - robust.cost
    );
    let direct_ms = median(direct_times);
    let direct_arcs = spans(&direct_robust.structure(1e-3));
    crate::say!(
        "robust (direct, exact plant, {:?}): J = {:.10}, violation {:.1e}, S(tf) = {:.2?}, {} LM iterations, {} simulations, {:.0} ms",
        direct_arcs
            .iter()
            .map(|a| mode_name(a.mode))
            .collect::<Vec<_>>(),
        direct_robust.cost,
        direct_robust.violation,
        direct_robust.sensitivity.first(),
        direct_robust.iterations,
        direct_robust.simulations,
        direct_ms
    );
    // The same method without sensitivity conditions: an independent check of the nominal plan.
    let start = Instant::now();
    let direct_nominal = exact::direct(guess, Desensitize::None, &direct_options)?;
    let direct_nominal_ms = start.elapsed().as_secs_f64() * 1e3;
    let direct_nominal_end = final_rest(&spans(&direct_nominal.structure(1e-3)));
    crate::say!(
        "nominal by direct shooting (check): J = {:.10} (indirect {:.10}, difference {:.1e}), motion ends at {:?} s",
        direct_nominal.cost,
        nominal.cost,
        direct_nominal.cost - nominal.cost,
        direct_nominal_end
    );

    // Sweep of the peak residual vibration over c on the exact plant.
    eprintln!(
        "  [II {:5.1} s] sweep over c on the exact plant with stiction",
        clock.elapsed().as_secs_f64()
    );
    let values: Vec<f64> = (0..=80).map(|i| 1.0 + 0.1 * i as f64).collect();
    let mut plans: Vec<(&str, AnyPlan)> = vec![
        ("nominal", AnyPlan::Exact(nominal.clone())),
        ("moving", AnyPlan::Exact(moving.clone())),
        ("robust", AnyPlan::Exact(robust.clone())),
        ("robust direct", AnyPlan::direct(direct_robust.clone())?),
    ];
    if let Some(r) = &robust_full {
        plans.push(("robust full", AnyPlan::direct(r.clone())?));
    }
    plans.push(("robust one-mode", AnyPlan::Exact(one_mode.clone())));
    let mut peaks = Vec::new();
    let mut energies = Vec::new();
    for (_, plan) in &plans {
        let r = sweep_c(plan, &values)?;
        peaks.push(r.iter().map(|v| v.0).collect::<Vec<_>>());
        energies.push(r.iter().map(|v| v.1).collect::<Vec<_>>());
    }
    let robust_index = plans.iter().position(|(n, _)| *n == "robust");
    let at = |series: &[f64], c: f64| {
        let i = values
            .iter()
            .position(|&v| (v - c).abs() < 1e-9)
            .expect("c on the grid");
        series[i]
    };
    for ((name, _), p) in plans.iter().zip(&peaks) {
        crate::say!(
            "peak residual on the exact plant, {name}: c=4 {:.3e}, c=5 {:.3e}, c=6 {:.3e} rad",
            at(p, 4.0),
            at(p, 5.0),
            at(p, 6.0)
        );
    }

    // ∂E/∂c at tf by central differences on the exact plant, c ∈ [2, 8].
    let grad_values: Vec<f64> = (0..=60).map(|i| 2.0 + 0.1 * i as f64).collect();
    let mut gradients = Vec::new();
    for (_, plan) in &plans {
        let h = 1e-4;
        let plus: Vec<f64> = grad_values.iter().map(|c| c + h).collect();
        let minus: Vec<f64> = grad_values.iter().map(|c| c - h).collect();
        let ep = sweep_c(plan, &plus)?;
        let em = sweep_c(plan, &minus)?;
        gradients.push(
            ep.iter()
                .zip(&em)
                .map(|(a, b)| (a.1 - b.1) / (2.0 * h))
                .collect::<Vec<_>>(),
        );
    }

    // Spectra of the residual deflection Γ/c over [tf, tf + 5 s] against c ∈ [2, 8].
    let spectrum_c: Vec<f64> = (0..=24).map(|i| 2.0 + 0.25 * i as f64).collect();
    let mut spectra: Vec<Vec<Vec<f64>>> = Vec::new();
    let mut frequencies = Vec::new();
    for (_, plan) in &plans {
        let mut rows = Vec::new();
        for &c in &spectrum_c {
            let (_, _, sim) = evaluate(plan, c)?;
            let p = FlexibleLink::default().parameters_with(&[("c", c)])?;
            let s = residual_spectrum(
                &sim.trajectory,
                &Output::Function(|x, p| x[2] / p[0]),
                &p,
                plan.tf(),
                RESIDUAL_WINDOW,
                1000,
                Window::Hann,
                Some(8192),
            )?;
            let bins = s.frequencies.iter().take_while(|&&f| f <= 3.0).count();
            frequencies = s.frequencies[..bins].to_vec();
            rows.push(s.amplitudes[..bins].to_vec());
        }
        spectra.push(rows);
    }

    eprintln!(
        "  [II {:5.1} s] dE/dc, spectra and figures",
        clock.elapsed().as_secs_f64()
    );
    // CSVs.
    for (name, plan) in &plans {
        write_plan_csv(&out.join(format!("{}.csv", name.replace(' ', "_"))), plan)?;
    }
    let columns: Vec<(&str, &Vec<f64>)> = plans.iter().map(|(n, _)| *n).zip(peaks.iter()).collect();
    write_sweep_csv(&out.join("sweep_c.csv"), "c", &values, &columns)?;
    let gcols: Vec<(&str, &Vec<f64>)> = plans
        .iter()
        .map(|(n, _)| *n)
        .zip(gradients.iter())
        .collect();
    write_sweep_csv(&out.join("dE_dc.csv"), "c", &grad_values, &gcols)?;

    // Figures.
    let times: Vec<f64> = (0..=800).map(|i| options.tf * i as f64 / 800.0).collect();
    let series = |f: &dyn Fn(&AnyPlan, f64) -> f64| -> Vec<(&str, Vec<f64>)> {
        plans
            .iter()
            .map(|(n, p)| (*n, times.iter().map(|&t| f(p, t)).collect()))
            .collect()
    };
    line_plot(
        &out.join("fig11_motor_angle.svg"),
        "Test case II: planned motor angle θm(t)",
        "t [s]",
        "θm [rad]",
        &times,
        &series(&|p, t| p.state(t)[0]),
    )?;
    line_plot(
        &out.join("fig11_motor_velocity.svg"),
        "Test case II: planned motor velocity θm'(t) (arcs: sign changes and rest)",
        "t [s]",
        "θm' [rad/s]",
        &times,
        &series(&|p, t| p.state(t)[1]),
    )?;
    line_plot(
        &out.join("fig12_control.svg"),
        "Test case II: control u*(t) (0 on the final rest)",
        "t [s]",
        "u [V]",
        &times,
        &series(&|p, t| p.control(t)),
    )?;
    let late: Vec<f64> = (0..=1400).map(|i| 7.0 * i as f64 / 1400.0).collect();
    for c in [4.0, 5.0, 6.0] {
        let mut s = Vec::new();
        for (name, plan) in &plans {
            let sim = plan.simulate(c)?;
            s.push((
                *name,
                late.iter()
                    .map(|&t| sim.trajectory.state(t)[2] / c)
                    .collect::<Vec<_>>(),
            ));
        }
        line_plot(
            &out.join(format!("fig13_deflection_c{c}.svg")),
            &format!("Test case II: deflection θm - θt on the exact plant, c = {c} Nm/rad"),
            "t [s]",
            "θm - θt [rad]",
            &late,
            &s,
        )?;
    }
    let peak_series: Vec<(&str, Vec<f64>)> = plans
        .iter()
        .map(|(n, _)| *n)
        .zip(peaks.iter().cloned())
        .collect();
    line_plot(
        &out.join("fig15_peak_residual.svg"),
        "Test case II: peak residual vibration on the exact plant vs c",
        "c [Nm/rad]",
        "max |θm - θt| on [tf, tf + 5 s] [rad]",
        &values,
        &peak_series,
    )?;
    line_plot_log(
        &out.join("fig15_peak_residual_log.svg"),
        "Test case II: peak residual vibration (log scale)",
        "c [Nm/rad]",
        "max |θm - θt| [rad]",
        &values,
        &peak_series,
        1e-10,
    )?;
    let grad_series: Vec<(&str, Vec<f64>)> = plans
        .iter()
        .map(|(n, _)| *n)
        .zip(gradients.iter().cloned())
        .collect();
    line_plot(
        &out.join("fig16_dE_dc.svg"),
        "Test case II: ∂E/∂c at tf on the exact plant (central differences)",
        "c [Nm/rad]",
        "∂E/∂c [J/(Nm/rad)]",
        &grad_values,
        &grad_series,
    )?;
    let z_max = spectra
        .iter()
        .flatten()
        .flatten()
        .fold(0.0_f64, |a, &b| a.max(b));
    for ((name, _), rows) in plans.iter().zip(&spectra) {
        heat_map(
            &out.join(format!("fig17_spectrum_{}.svg", name.replace(' ', "_"))),
            &format!("Test case II: residual spectrum, {name} plan"),
            "c [Nm/rad]",
            "frequency [Hz]",
            "|θm - θt| amplitude [rad]",
            &spectrum_c,
            &frequencies,
            rows,
            z_max,
        )?;
    }

    // Robust over c ∈ [3, 7]: range plans on the exact plant (docs/robustness.md), unless the
    // run leaves them out (`--no-link-range`).
    let range = if link.range {
        eprintln!(
            "  [II {:5.1} s] range plans over c in [3, 7] (direct method, copies on the exact plant)",
            clock.elapsed().as_secs_f64()
        );
        super::flexible_link_range::run(
            out,
            &AnyPlan::Exact(nominal.clone()),
            nominal.cost,
            nominal.motion_end(),
            &AnyPlan::Exact(robust.clone()),
            robust.cost,
            &direct_robust,
        )?
    } else {
        json!({
            "interval": [3.0, 7.0],
            "skipped": "left out by --no-link-range (see docs/robustness.md)",
        })
    };

    // Smoothed-friction nominal plans by ε-continuation, each applied to the exact plant.
    eprintln!(
        "  [II {:5.1} s] smoothed-friction nominal plans (tanh, ε-continuation 10 → 0.01)",
        clock.elapsed().as_secs_f64()
    );
    let ((nominal_chain, nominal_chain_s), robust_chain) = chains
        .join()
        .map_err(|_| "the smoothed-friction thread panicked")?;
    let mut smoothed = Vec::new();
    match nominal_chain {
        Ok(plans) => {
            for plan in &plans {
                let peak = smoothed_peak(plan, 5.0)?;
                crate::say!(
                    "smoothed nominal ε = {}: J = {:.10} ({} intervals, residual {:.1e}); on the exact plant at c = 5 it leaves {:.3e} rad",
                    plan.eps,
                    plan.cost(),
                    plan.nodes.len() - 1,
                    plan.solution.boundary_residual,
                    peak
                );
                smoothed.push(json!({
                    "eps": plan.eps,
                    "friction": "tanh",
                    "nominal_cost": plan.cost(),
                    "nominal_boundary_residual": plan.solution.boundary_residual,
                    "nominal_intervals": plan.nodes.len() - 1,
                    "nominal_newton_iterations": plan.iterations,
                    "nominal_peak_residual_exact_plant_c5": peak,
                    "robust_cost": Value::Null,
                    "robust_status": "not run by default (6-11 min on 2 cores); run the example with --smoothed-robust",
                }));
            }
        }
        Err(e) => crate::say!("smoothed ε-continuation failed: {e}"),
    }
    // The robust smoothed chain (vibration desensitized, S_θm(tf) free, as the exact robust
    // plan) is slow: opt in with --smoothed-robust.
    let chains_s = nominal_chain_s + robust_chain.as_ref().map_or(0.0, |(_, s)| *s);
    if let Some((robust_chain, robust_chain_s)) = robust_chain {
        eprintln!(
            "  [II {:5.1} s] smoothed-friction robust plans (tanh, S_θm(tf) free, ε-continuation 3 → 0.01)",
            clock.elapsed().as_secs_f64()
        );
        match robust_chain {
            Ok(plans) => {
                for (plan, entry) in plans.iter().zip(smoothed.iter_mut()) {
                    let mut peaks = Vec::new();
                    for c in [4.0, 5.0, 6.0] {
                        peaks.push(smoothed_peak(plan, c)?);
                    }
                    crate::say!(
                        "smoothed robust ε = {}: J = {:.10} ({} intervals, residual {:.1e}); on the exact plant at c = 4 / 5 / 6 it leaves {:.3e} / {:.3e} / {:.3e} rad",
                        plan.eps,
                        plan.cost(),
                        plan.nodes.len() - 1,
                        plan.solution.boundary_residual,
                        peaks[0],
                        peaks[1],
                        peaks[2]
                    );
                    entry["robust_cost"] = json!(plan.cost());
                    entry["robust_status"] =
                        json!("converged (S_θm', S_Γ, S_Γ' = 0 at tf; S_θm free)");
                    entry["robust_boundary_residual"] = json!(plan.solution.boundary_residual);
                    entry["robust_intervals"] = json!(plan.nodes.len() - 1);
                    entry["robust_peak_residual_exact_plant_c4_c5_c6"] = json!(peaks);
                }
            }
            Err(e) => crate::say!("smoothed robust ε-continuation failed: {e}"),
        }
        crate::say!("smoothed robust chain: {robust_chain_s:.0} s");
    }
    // The chains' own solve time (they ran beside the exact plans).
    let smoothed_ms = chains_s * 1e3;

    let mut summary = json!({
        "nominal": section(&nominal, nominal_ms, runs),
        "robust": section(&robust, robust_ms, runs),
        "robust_direct_check": direct_section(
            &direct_robust,
            Desensitize::Vibration,
            &direct_arcs,
            direct_ms,
            direct_runs,
        ),
        "robust_full_conditions": robust_status,
        "nominal_direct_check": {
            "cost": direct_nominal.cost,
            "indirect_cost": nominal.cost,
            "difference": direct_nominal.cost - nominal.cost,
            "motion_end": direct_nominal_end,
            "intervals": direct_options.intervals,
            "violation": direct_nominal.violation,
            "solve_ms": direct_nominal_ms,
        },
        "nominal_moving": section(&moving, moving_ms, runs),
        "robust_one_mode": section(&one_mode, one_mode_ms, 1),
        "smoothed": smoothed,
        "smoothed_ms": smoothed_ms,
        "sweep": {
            "parameter": "c",
            "values": values,
            "window_s": RESIDUAL_WINDOW,
            "plant": "exact Coulomb friction with stiction (event-driven)",
        },
        "dE_dc": {"values": grad_values, "method": "central differences, h = 1e-4, on the exact plant"},
        "spectrum": {"c": spectrum_c, "frequencies_hz": frequencies},
    });
    for (i, (name, _)) in plans.iter().enumerate() {
        summary["sweep"][name] = json!(peaks[i]);
        summary["dE_dc"][name] = json!(gradients[i]);
    }
    summary["range"] = range;
    summary["acceptance"] = json!({
        "nominal_peak_c5": at(&peaks[0], 5.0),
        "nominal_peak_c5_ok": at(&peaks[0], 5.0) <= 1e-4,
        "robust_peak_c5": robust_index.map(|i| at(&peaks[i], 5.0)),
        "robust_over_nominal_c4": robust_index.map(|i| at(&peaks[i], 4.0) / at(&peaks[0], 4.0)),
        "robust_over_nominal_c6": robust_index.map(|i| at(&peaks[i], 6.0) / at(&peaks[0], 6.0)),
    });
    std::fs::write(
        out.join("summary.json"),
        serde_json::to_string_pretty(&summary)?,
    )?;
    crate::say!("wrote {}", out.display());
    Ok(summary)
}
