//! Test case II over a range of the link stiffness, c ∈ [3, 7]: the nominal and first-order
//! exact-friction plans against range plans, every one evaluated on the exact stick–slip plant
//! (peak `|Γ|/c` over `[tf, tf + 5 s]`, as the example's sweep) on an 81-point grid. Writes the
//! `range` object of `summary.json`, `range_<name>.csv` (the controls, `t,u`) and the figures
//! `fig_range_insensitivity.svg`, `fig_range_pareto.svg` and `fig_range_controls.svg`.
//!
//! # Range plans on the exact plant: copies by the direct method
//!
//! The range plans are planned on the exact plant, by the direct method of
//! [`desens::friction::direct`] (piecewise-linear control on 60 intervals, every evaluation an
//! event-driven simulation with stiction). That method imposes `x(tf; c₀) = x_f` and linear
//! conditions `C S_j(tf) = 0` on central differences `S_j = (x(tf; η_j + h) − x(tf; η_j − h))/2h`
//! of the plant's parameters. `Copies` gives the link one switch parameter `a_i` per copy,
//! nominal 0, with `c = c₀ + Δ_i` where `a_i > 0` and `c = c₀` otherwise. Its central difference is
//! therefore exactly
//!
//! ```text
//! S_{a_i}(tf) = (x(tf; c₀ + Δ_i) − x(tf; c₀)) / 2h,
//! ```
//!
//! and `S_{a_i}[θm', Γ, Γ'] = 0` (the conditions of the first-order plan, `Desensitize::Vibration`)
//! says that the copy at `c₀ + Δ_i` arrives at rest: motor stopped, link undeflected and still
//! (its final motor angle is free, as the first-order plan leaves `S_θm` free). With copies at
//! `c₀ ± d` this is the hard multi-model plan; for small `d` it is second-order
//! desensitization by finite differences (`(x₊ − x₋)/2d = 0` and `(x₊ − 2x₀ + x₋)/d² = 0`, both
//! `O(d²)`), the ZVD analogue. The spread `d` parametrises a family from the first-order plan
//! (`d → 0`) to copies at the ends of the interval (`d = 2`); the vibration-limited plan is the
//! least-effort member whose worst case meets `V`, the minimax plan the member with the least
//! worst case.
//!
//! The penalty multi-model plan (`multi_model_penalty`) penalises one copy, at `c = 3.5`,
//! instead of imposing its rest (`DirectOptions::soft_conditions`, `½ w |C S|²` in the
//! objective), with the weight `w` chosen by secant steps so that its cost equals the
//! first-order plan's: the range plan to compare at equal effort.

use super::flexible_link::{AnyPlan, sweep_c};
use super::{line_plot, line_plot_log};
use desens::cases::flexible_link::{
    self as link_case, FINAL_TIME, FlexibleLink, peak_residual_vibration,
};
use desens::friction::FrictionPlant;
use desens::friction::direct::{self, DirectPlan, SensitivityConditions, StateResiduals};
use desens::friction::plan::FrictionTask;
use desens::plant::Scalar;
use serde_json::{Value, json};
use std::error::Error;
use std::fmt::Write as _;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

/// The interval of the issue for test case II.
pub const INTERVAL: (f64, f64) = (3.0, 7.0);
/// Grid points of every residual curve.
const GRID: usize = 81;
/// Parameters of the link (`c, μr, m, L, Jm, k, n, v`).
const LINK_PARAMETERS: usize = 8;
/// Relative step of the central differences: `h = 0.25` for the switch parameters (nominal 0),
/// so that the copies' conditions are `2 (x_copy − x_f)`.
const SWITCH_STEP: f64 = 0.25;
/// Control intervals of the copies' direct plans (the direct robust check uses 60; 20 keeps
/// each solve to a few seconds, and every plan is evaluated as it is, on the exact plant).
const COPY_INTERVALS: usize = 20;
/// The penalised copy of the penalty multi-model plan: at `c₀ − 1.5 = 3.5`.
const PENALTY_SHIFT: f64 = -1.5;
/// Control intervals of the penalty plans (the cost is matched to the first-order plan's, so the
/// grid's own cost error, 3e-4 at 20 intervals, matters there).
const PENALTY_INTERVALS: usize = 60;
/// Largest violation of the copies' conditions accepted (their residual after `tf` is of order
/// 1e-2 rad away from the copies, so 1e-8 is far below anything measured).
const COPY_TOLERANCE: f64 = 1e-8;

fn grid() -> Vec<f64> {
    (0..GRID)
        .map(|i| INTERVAL.0 + (INTERVAL.1 - INTERVAL.0) * i as f64 / (GRID - 1) as f64)
        .collect()
}

/// The flexible link with one switch parameter per copy (module docs): `c = c₀ + Σ Δ_i [a_i > 0]`.
#[derive(Clone)]
struct Copies {
    link: FlexibleLink,
    shifts: Vec<f64>,
}

impl Copies {
    fn new(shifts: Vec<f64>) -> Result<Self, Box<dyn Error>> {
        let link = FlexibleLink::default();
        let names = FrictionPlant::parameter_names(&link);
        if names.len() != LINK_PARAMETERS || names[0] != "c" {
            return Err(format!("unexpected link parameters {names:?}").into());
        }
        Ok(Self { link, shifts })
    }

    fn link_parameters<T: Scalar>(&self, p: &[T]) -> [T; LINK_PARAMETERS] {
        let mut q: [T; LINK_PARAMETERS] = std::array::from_fn(|i| p[i]);
        for (i, shift) in self.shifts.iter().enumerate() {
            if p[LINK_PARAMETERS + i].re() > 0.0 {
                q[0] += T::from(*shift);
            }
        }
        q
    }
}

impl FrictionPlant for Copies {
    fn state_names(&self) -> Vec<String> {
        FrictionPlant::state_names(&self.link)
    }
    fn control_names(&self) -> Vec<String> {
        FrictionPlant::control_names(&self.link)
    }
    fn parameter_names(&self) -> Vec<String> {
        let mut names = FrictionPlant::parameter_names(&self.link);
        names.extend((0..self.shifts.len()).map(|i| format!("copy{i}")));
        names
    }
    fn nominal_parameters(&self) -> Vec<f64> {
        let mut p = FrictionPlant::nominal_parameters(&self.link);
        p.extend(std::iter::repeat_n(0.0, self.shifts.len()));
        p
    }
    fn dynamics<T: Scalar>(&self, t: f64, x: &[T], u: &[T], p: &[T], friction: T, dx: &mut [T]) {
        let q = self.link_parameters(p);
        FrictionPlant::dynamics(&self.link, t, x, u, &q, friction, dx);
    }
    fn running_cost<T: Scalar>(&self, t: f64, x: &[T], u: &[T]) -> T {
        FrictionPlant::running_cost(&self.link, t, x, u)
    }
    fn control_affine(&self) -> bool {
        true
    }
    fn cost_quadratic_in_control(&self) -> bool {
        true
    }
    fn slip_velocity(&self) -> usize {
        FrictionPlant::slip_velocity(&self.link)
    }
    fn coulomb<T: Scalar>(&self, p: &[T]) -> T {
        FrictionPlant::coulomb(&self.link, &p[..LINK_PARAMETERS])
    }
    fn stiction<T: Scalar>(&self, p: &[T]) -> T {
        FrictionPlant::stiction(&self.link, &p[..LINK_PARAMETERS])
    }
}

/// A direct plan whose copies at `c₀ + shifts[i]` arrive at rest (`soft: None`) or are
/// penalised with weight `w` (`soft: Some(w)`, [`direct::DirectOptions::soft_conditions`]), on
/// `intervals` control intervals, from the control `guess`.
fn plan_copies(
    shifts: &[f64],
    soft: Option<f64>,
    intervals: usize,
    guess: &dyn Fn(f64) -> f64,
) -> Result<DirectPlan, Box<dyn Error>> {
    let copies = Copies::new(shifts.to_vec())?;
    let c0 = copies.link.c;
    let task = FrictionTask {
        x0: vec![0.0; 4],
        xf: vec![std::f64::consts::FRAC_PI_2, 0.0, 0.0, 0.0],
        tf: FINAL_TIME,
        desensitize: (0..shifts.len()).map(|i| format!("copy{i}")).collect(),
    };
    let residuals = StateResiduals {
        count: 1,
        residuals: Arc::new(move |_t, x, out| out[0] = x[2] / c0),
    };
    let options = direct::DirectOptions {
        parameter_step: SWITCH_STEP,
        intervals,
        tolerance: COPY_TOLERANCE,
        soft_conditions: soft,
        ..direct::DirectOptions::default()
    };
    Ok(direct::plan_with_residuals(
        &copies,
        &task,
        &SensitivityConditions::Components(vec![1, 2, 3]),
        Some(residuals),
        |t, u| u[0] = guess(t),
        &options,
    )?)
}

/// The penalty plan (copy at `c₀ + PENALTY_SHIFT`) whose cost is `target` (within 2e-4
/// relative, and not above it): secant steps on `log w` from `w = 0.05, 0.07`, at most eight
/// solves. Returns the plan, its weight and the number of solves.
fn penalty_at_cost(
    target: f64,
    guess: &DirectPlan,
) -> Result<(DirectPlan, f64, usize), Box<dyn Error>> {
    let solve = |w: f64| {
        plan_copies(&[PENALTY_SHIFT], Some(w), PENALTY_INTERVALS, &|t| {
            guess.control(t)[0]
        })
    };
    let (mut a, mut b) = (0.05f64.ln(), 0.07f64.ln());
    let (mut ja, mut jb) = (solve(a.exp())?.cost - target, solve(b.exp())?.cost - target);
    let mut solves = 2;
    let mut best: Option<(DirectPlan, f64)> = None;
    while solves < 8 {
        if jb == ja {
            break;
        }
        let c = b - jb * (b - a) / (jb - ja);
        let plan = solve(c.exp())?;
        solves += 1;
        let jc = plan.cost - target;
        if jc <= 0.0 && jc >= -2e-4 * target {
            return Ok((plan, c.exp(), solves));
        }
        if jc <= 0.0 && best.as_ref().is_none_or(|(p, _)| plan.cost > p.cost) {
            best = Some((plan, c.exp()));
        }
        (a, ja, b, jb) = (b, jb, c, jc);
    }
    best.map(|(p, w)| (p, w, solves))
        .ok_or_else(|| format!("no weight found with J <= {target} in {solves} solves").into())
}

/// Peak residuals of `plan` on the grid, and the worst case with where it is.
fn curve(plan: &AnyPlan) -> Result<(Vec<f64>, f64, f64), Box<dyn Error>> {
    let grid = grid();
    let r: Vec<f64> = sweep_c(plan, &grid)?.into_iter().map(|v| v.0).collect();
    let (mut worst, mut at) = (f64::NEG_INFINITY, f64::NAN);
    for (&c, &v) in grid.iter().zip(&r) {
        if v > worst {
            (worst, at) = (v, c);
        }
    }
    Ok((r, worst, at))
}

/// One range plan: its control, cost and residual curve.
#[derive(Clone)]
struct Entry {
    name: String,
    kind: &'static str,
    cost: f64,
    residuals: Vec<f64>,
    worst: f64,
    at: f64,
    note: String,
    control: Vec<f64>,
    extra: Value,
}

impl Entry {
    fn json(&self, first_worst: f64) -> Value {
        let mut v = json!({
            "name": self.name,
            "kind": self.kind,
            "cost": self.cost,
            "worst_case_residual": self.worst,
            "worst_case_at": self.at,
            "worst_case_over_first_order": self.worst / first_worst,
            "grid": grid(),
            "residuals": self.residuals,
            "note": self.note,
        });
        if let (Value::Object(m), Value::Object(extra)) = (&mut v, &self.extra) {
            m.extend(extra.clone());
        }
        v
    }
}

fn control_times() -> Vec<f64> {
    (0..=2000).map(|i| FINAL_TIME * i as f64 / 2000.0).collect()
}

fn entry(
    name: &str,
    kind: &'static str,
    cost: f64,
    plan: &AnyPlan,
    note: String,
    extra: Value,
) -> Result<Entry, Box<dyn Error>> {
    let (residuals, worst, at) = curve(plan)?;
    Ok(Entry {
        name: name.into(),
        kind,
        cost,
        residuals,
        worst,
        at,
        note,
        control: control_times().iter().map(|&t| plan.control(t)).collect(),
        extra,
    })
}

/// A member of the spread family: copies at `c₀ ± d`.
#[derive(Clone)]
struct Member {
    spread: f64,
    plan: DirectPlan,
    entry: Entry,
    seconds: f64,
}

fn member(
    spread: f64,
    guess: &dyn Fn(f64) -> f64,
    name: &str,
    kind: &'static str,
) -> Result<Member, Box<dyn Error>> {
    let start = Instant::now();
    let plan = plan_copies(&[spread, -spread], None, COPY_INTERVALS, guess)?;
    let seconds = start.elapsed().as_secs_f64();
    let c0 = FlexibleLink::default().c;
    let any = AnyPlan::direct(plan.clone())?;
    let entry = entry(
        name,
        kind,
        plan.cost,
        &any,
        format!(
            "direct method on the exact plant ({COPY_INTERVALS} intervals): copies at c = {:.4} and {:.4} arrive at rest (theta_m', Gamma, Gamma' = 0 at tf), the nominal copy at the target",
            c0 - spread,
            c0 + spread
        ),
        json!({
            "spread": spread,
            "copies": [c0 - spread, c0, c0 + spread],
            "planned_with": "exact friction (direct method, event-driven plant)",
            "violation": plan.violation,
            "iterations": plan.iterations,
            "simulations": plan.simulations,
            "solve_s": seconds,
        }),
    )?;
    crate::say!(
        "range: copies at c0 ± {spread:.4}: J = {:.6}, worst case on [3, 7] {:.4e} at c = {:.2}, violation {:.1e}, {} iterations, {seconds:.1} s",
        plan.cost,
        entry.worst,
        entry.at,
        plan.violation,
        plan.iterations
    );
    Ok(Member {
        spread,
        plan,
        entry,
        seconds,
    })
}

/// The ZV shaper of the stuck-motor link mode applied to the nominal control, on the exact
/// plant: its cost at `c₀` (Simpson on the simulation), final-angle error and residual curve.
fn zv_shaper(nominal: &AnyPlan, motion_end: f64) -> Result<Entry, Box<dyn Error>> {
    let link = FlexibleLink::default();
    let c0 = link.c;
    let omega = (c0 / (link.m * link.length * link.length)).sqrt();
    let delay = std::f64::consts::PI / omega;
    let shaped = |t: f64| {
        let a = if t <= FINAL_TIME {
            nominal.control(t)
        } else {
            0.0
        };
        let b = if t - delay >= 0.0 && t - delay <= FINAL_TIME {
            nominal.control(t - delay)
        } else {
            0.0
        };
        if t > FINAL_TIME { 0.0 } else { 0.5 * (a + b) }
    };
    let breakpoints = vec![delay, motion_end, motion_end + delay];
    let sim = link_case::apply_plan(c0, FINAL_TIME, breakpoints.clone(), shaped)?;
    let m = 2000;
    let mut cost = 0.0;
    for i in 0..=m {
        let t = FINAL_TIME * i as f64 / m as f64;
        let w = if i == 0 || i == m {
            1.0
        } else if i % 2 == 1 {
            4.0
        } else {
            2.0
        };
        let gamma = sim.trajectory.state(t)[2] / c0;
        let u = shaped(t);
        cost += w * 0.5 * (u * u + gamma * gamma);
    }
    cost *= FINAL_TIME / m as f64 / 3.0;
    let angle_error = sim.trajectory.state(FINAL_TIME)[0] - std::f64::consts::FRAC_PI_2;
    let grid = grid();
    let mut residuals = Vec::with_capacity(grid.len());
    for &c in &grid {
        let s = link_case::apply_plan(c, FINAL_TIME, breakpoints.clone(), shaped)?;
        residuals.push(peak_residual_vibration(&s.trajectory, FINAL_TIME, c));
    }
    let (mut worst, mut at) = (f64::NEG_INFINITY, f64::NAN);
    for (&c, &v) in grid.iter().zip(&residuals) {
        if v > worst {
            (worst, at) = (v, c);
        }
    }
    Ok(Entry {
        name: "zv_shaper".into(),
        kind: "shaper",
        cost,
        residuals,
        worst,
        at,
        note: format!(
            "ZV shaper (two impulses 1/2, 1/2, delay pi/omega = {delay:.4} s, omega = sqrt(c/(m L^2)) = {omega:.4} rad/s: the link mode with the motor stuck) applied to the nominal voltage; the motor's Coulomb friction is not shaped, so the shaped plan misses the target angle by {angle_error:.3e} rad at c = 5"
        ),
        control: control_times().iter().map(|&t| shaped(t)).collect(),
        extra: json!({
            "delay_s": delay,
            "omega_rad_s": omega,
            "final_angle_error_c5": angle_error,
            "cost_method": "Simpson on the exact plant's trajectory at c = 5 (2000 intervals)",
        }),
    })
}

fn write_control_csv(path: &Path, control: &[f64]) -> Result<(), Box<dyn Error>> {
    let mut text = String::from("t,u\n");
    for (t, u) in control_times().iter().zip(control) {
        writeln!(text, "{t},{u}")?;
    }
    std::fs::write(path, text)?;
    Ok(())
}

/// The spreads `d` of the family of copies at `c0 ± d`: √3, 1, 2.
const SPREADS: [f64; 3] = [1.7320508075688772, 1.0, 2.0];

/// The spread family, each member warm-started from the previous one: √3 first (from the
/// first-order plan), then 1 and 2 from it (d = 1 from the first-order plan does not converge
/// on 20 intervals: violation 0.115 after 720 iterations). Returns the members and the spreads
/// that failed, with their errors.
fn spread_family(direct_first_order: &DirectPlan) -> (Vec<Member>, Vec<(f64, String)>) {
    let spreads = SPREADS;
    let mut family: Vec<Member> = Vec::new();
    let mut failures = Vec::new();
    let mut guess: DirectPlan = direct_first_order.clone();
    for &d in &spreads {
        let g = guess.clone();
        match member(
            d,
            &|t| g.control(t)[0],
            &format!("copies_{d:.3}"),
            "multi_model",
        ) {
            Ok(m) => {
                guess = m.plan.clone();
                family.push(m);
            }
            Err(e) => failures.push((d, e.to_string())),
        }
    }
    (family, failures)
}

/// Runs the range study from the exact nominal plan, the first-order (vibration-robust) plan
/// and its direct-method twin (the warm start of the copies' family).
pub(super) fn run(
    out: &Path,
    nominal: &AnyPlan,
    nominal_cost: f64,
    motion_end: f64,
    first_order: &AnyPlan,
    first_order_cost: f64,
    direct_first_order: &DirectPlan,
) -> Result<Value, Box<dyn Error>> {
    let started = Instant::now();
    let mut entries = vec![
        entry(
            "nominal",
            "nominal",
            nominal_cost,
            nominal,
            "exact friction, free duration (flexible_link::exact::nominal)".into(),
            json!({"planned_with": "exact friction (indirect)"}),
        )?,
        entry(
            "first_order",
            "first_order",
            first_order_cost,
            first_order,
            "S_theta_m', S_Gamma, S_Gamma' = 0 at tf (flexible_link::exact::robust_vibration, the paper's robust plan)".into(),
            json!({"planned_with": "exact friction (indirect)"}),
        )?,
    ];
    let first_worst = entries[1].worst;
    let mut omitted: Vec<Value> = Vec::new();

    // The penalty multi-model plan at the first-order plan's cost: one copy at c = 3.5 (on the
    // side where the first-order plan's residual is worst) penalised, ½ w |C S_copy|², with w
    // found by the secant method on log w so that J(w) = J_first-order (J rises with w).
    // The penalty plan and the spread family are independent: the penalty plan is solved on a
    // thread of its own while the family is solved here.
    let (penalty, family) = std::thread::scope(|s| {
        let penalty = s.spawn(|| {
            penalty_at_cost(first_order_cost, direct_first_order).map_err(|e| e.to_string())
        });
        let family = spread_family(direct_first_order);
        (penalty.join(), family)
    });
    let (family, family_failures) = family;
    let penalty = penalty.map_err(|_| "the penalty plan's thread panicked")?;
    match penalty {
        Ok((plan, w, solves)) => {
            let any = AnyPlan::direct(plan.clone())?;
            let c0 = FlexibleLink::default().c;
            let e = entry(
                "multi_model_penalty",
                "multi_model",
                plan.cost,
                &any,
                format!(
                    "direct method on the exact plant ({PENALTY_INTERVALS} intervals): the nominal copy at the target, the copy at c = {:.2} penalised with weight w = {w:.5} (its C S, theta_m', Gamma, Gamma' at tf, in the cost as w/2 |C S|^2), w chosen so that J equals the first-order plan's",
                    c0 + PENALTY_SHIFT
                ),
                json!({
                    "copies": [c0, c0 + PENALTY_SHIFT],
                    "weight": w,
                    "solves": solves,
                    "planned_with": "exact friction (direct method, event-driven plant)",
                    "violation": plan.violation,
                    "iterations": plan.iterations,
                }),
            )?;
            crate::say!(
                "range: penalty copy at c = {:.2}, w = {w:.5}: J = {:.6} (first order {first_order_cost:.6}), worst case {:.4e} at c = {:.2} ({:.3} x first order), {solves} solves",
                c0 + PENALTY_SHIFT,
                plan.cost,
                e.worst,
                e.at,
                e.worst / first_worst
            );
            entries.push(e);
        }
        Err(e) => {
            crate::say!("range: penalty multi-model plan failed: {e}");
            omitted.push(json!({"plan": "multi_model_penalty", "reason": e.to_string()}));
        }
    }
    for (d, e) in family_failures {
        crate::say!("range: copies at c0 ± {d:.4} failed: {e}");
        omitted.push(json!({"plan": format!("copies at c0 ± {d}"), "reason": e}));
    }
    let family_json: Vec<Value> = family
        .iter()
        .map(|m| {
            json!({
                "spread": m.spread,
                "cost": m.plan.cost,
                "worst_case": m.entry.worst,
                "worst_case_at": m.entry.at,
                "solve_s": m.seconds,
            })
        })
        .collect();
    let take = |d: f64, name: &str, kind: &'static str, note: &str| {
        family
            .iter()
            .find(|m| (m.spread - d).abs() < 1e-12)
            .map(|m| {
                let mut e = Entry {
                    name: name.into(),
                    kind,
                    note: format!("{}; {note}", m.entry.note),
                    cost: m.entry.cost,
                    residuals: m.entry.residuals.clone(),
                    worst: m.entry.worst,
                    at: m.entry.at,
                    control: m.entry.control.clone(),
                    extra: m.entry.extra.clone(),
                };
                e.extra["spread"] = json!(d);
                e
            })
    };
    omitted.push(json!({
        "kind": "second_order",
        "reason": "second order by finite differences (copies at c0 ± 0.5 at rest, which zeroes (x+ - x-)/2d and (x+ - 2 x0 + x-)/d^2) did not converge: from the first-order plan the direct method (60 intervals) stalled at a violation of 6.6e-2 after 43 Levenberg-Marquardt iterations (measured once, 2026-12-21); the AD second-order plan of desens::range needs a smooth plant",
    }));
    match take(
        3f64.sqrt(),
        "multi_model",
        "multi_model",
        "copies at the 3 Chebyshev points of [3, 7] (5 and 5 ± sqrt 3), all at rest",
    ) {
        Some(e) => entries.push(e),
        None => omitted.push(json!({"kind": "multi_model", "reason": "the copies at the Chebyshev points did not converge"})),
    }
    // Minimax within the family: the member with the least worst case.
    if let Some(best) = family
        .iter()
        .min_by(|a, b| a.entry.worst.total_cmp(&b.entry.worst))
    {
        let mut e = take(best.spread, "minimax", "minimax", "the member of the copies family (d in {1, sqrt 3, 2}) with the least worst case on the grid: minimax over the family, not over every control").ok_or("family member")?;
        e.extra["family"] = json!(SPREADS);
        entries.push(e);
    }

    // Vibration-limited: the least-effort member whose worst case is at most V (half the
    // first-order worst case).
    let limit = 0.5 * first_worst;
    let limited: Option<Member> = family
        .iter()
        .filter(|m| m.entry.worst <= limit)
        .min_by(|a, b| a.plan.cost.total_cmp(&b.plan.cost))
        .cloned();
    match limited {
        Some(m) => {
            let mut e = m.entry;
            e.name = "vibration_limited".into();
            e.kind = "vibration_limited";
            e.note = format!(
                "{}; the least-effort member of the copies family (d in {{1, sqrt 3, 2}}, spread d = {:.4}) with worst case <= V = {limit:.4e} (half the first-order worst case) on the whole grid",
                e.note, m.spread
            );
            e.extra["limit"] = json!(limit);
            e.extra["meets_limit"] = json!(e.worst <= limit);
            entries.push(e);
        }
        None => omitted.push(json!({
            "kind": "vibration_limited",
            "reason": format!("no member of the copies family reaches V = {limit:.4e} (half the first-order worst case)"),
        })),
    }

    // The ZV shaper fits the horizon (1.218 s of motion + pi/omega); ZVD does not.
    match zv_shaper(nominal, motion_end) {
        Ok(e) => entries.push(e),
        Err(e) => {
            omitted.push(json!({"kind": "shaper", "name": "zv_shaper", "reason": e.to_string()}))
        }
    }
    let link = FlexibleLink::default();
    let zvd = motion_end
        + 2.0 * std::f64::consts::PI / (link.c / (link.m * link.length * link.length)).sqrt();
    omitted.push(json!({
        "kind": "shaper",
        "name": "zvd_shaper",
        "reason": format!("a ZVD shaper lasts 2 pi/omega = {:.3} s: the shaped nominal motion would end at {zvd:.3} s, after tf = 2 s", zvd - motion_end),
    }));
    omitted.push(json!({
        "kind": "minimax",
        "name": "penalty minimax / multi-model (desens::range)",
        "reason": "the penalty and p-norm plans of desens::range need a smooth plant; on smoothed friction the range plans would carry the smoothing mismatch (the tanh eps = 0.1 nominal plan leaves 8e-3 rad at c = 5 on the exact plant) and the smoothed robust chains take minutes, so test case II uses hard copies on the exact plant",
    }));

    // CSVs and figures.
    for e in &entries {
        write_control_csv(&out.join(format!("range_{}.csv", e.name)), &e.control)?;
    }
    let grid = grid();
    let curves: Vec<(&str, Vec<f64>)> = entries
        .iter()
        .map(|e| (e.name.as_str(), e.residuals.clone()))
        .collect();
    line_plot_log(
        &out.join("fig_range_insensitivity.svg"),
        "Test case II over c in [3, 7]: peak residual on the exact plant vs c",
        "c [Nm/rad]",
        "max |θm - θt| after tf [rad]",
        &grid,
        &curves,
        1e-10,
    )?;
    let mut front: Vec<(f64, f64)> = vec![(first_order_cost, first_worst)];
    front.extend(family.iter().map(|m| (m.plan.cost, m.entry.worst)));
    front.sort_by(|a, b| a.0.total_cmp(&b.0));
    line_plot(
        &out.join("fig_range_pareto.svg"),
        "Copies family (first order, d = 1 … 2): worst-case residual on [3, 7] against J",
        "J",
        "worst-case max |θm - θt| after tf [rad]",
        &front.iter().map(|p| p.0).collect::<Vec<_>>(),
        &[("copies family", front.iter().map(|p| p.1).collect())],
    )?;
    let times = control_times();
    line_plot(
        &out.join("fig_range_controls.svg"),
        "Test case II: controls of the range plans",
        "t [s]",
        "u [V]",
        &times,
        &entries
            .iter()
            .map(|e| (e.name.as_str(), e.control.clone()))
            .collect::<Vec<_>>(),
    )?;

    let seconds = started.elapsed().as_secs_f64();
    for e in &entries {
        crate::say!(
            "range c in [3, 7], {}: J = {:.6}, worst case {:.4e} at c = {:.2} ({:.3} x first order)",
            e.name,
            e.cost,
            e.worst,
            e.at,
            e.worst / first_worst
        );
    }
    crate::say!("range study: {seconds:.1} s");
    Ok(json!({
        "parameter": "c",
        "interval": [INTERVAL.0, INTERVAL.1],
        "window_s": desens::cases::flexible_link::RESIDUAL_WINDOW,
        "plant": "exact Coulomb friction with stiction (event-driven), every plan",
        "plans": entries.iter().map(|e| e.json(first_worst)).collect::<Vec<_>>(),
        "pareto": family_json,
        "first_order_worst_case": first_worst,
        "omitted": omitted,
        "seconds": seconds,
    }))
}
