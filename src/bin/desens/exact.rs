//! `--friction exact`: test case II planned with exact Coulomb friction and stiction by
//! [`desens::cases::flexible_link::exact`] (sliding arcs and rest, solved as multi-arc problems), and
//! judged on the event-driven stick–slip plant.
//!
//! Only the built-in case is supported: the planner builds its own arc problems, so problem
//! files, boundary conditions, parameter overrides and the collocation solver do not apply
//! (they are rejected as bad arguments, status 2). The robust plan desensitizes the residual
//! vibration (`S_θm'`, `S_Γ`, `S_Γ'` zero after the final stick; the final position's
//! sensitivity `S_θm` is reported, not constrained).

use crate::Failure;
use crate::args::{FrictionArg, ProblemArgs};
use crate::commands::prepare_out;
use crate::commands::solve::{json_bytes, write_failed};
use crate::output::plan_csv;
use desens::cases::flexible_link::exact::{self, ExactOptions, LinkPlan};
use desens::cases::flexible_link::{self as link_case, FlexibleLink, RESIDUAL_WINDOW};
use desens::error::Error;
use desens::friction::FrictionPlant;
use desens::friction::plan::{ArcMode, FrictionPlanError};
use desens::integrate::Method;
use desens::shooting::{Nodes, ShootingOptions};
use rayon::prelude::*;
use serde_json::{Value, json};
use std::sync::Mutex;
use std::time::Instant;

/// True when the arguments ask for exact friction.
pub fn requested(args: &ProblemArgs) -> bool {
    args.friction == Some(FrictionArg::Exact)
}

/// The planner's options from the arguments: `--tf`, `--nodes` (intervals of a single arc),
/// `--integrator`, `--tolerance`, `--max-iterations`; everything else is rejected.
pub fn options(args: &ProblemArgs) -> Result<ExactOptions, Failure> {
    let unsupported = |what: &str| {
        Err(Failure::Input(format!(
            "{what} is not supported with --friction exact (it plans the built-in test case II)"
        )))
    };
    if args.problem.is_some() {
        return unsupported("--problem");
    }
    match args.case {
        Some(crate::args::CaseArg::FlexibleLink) => {}
        Some(crate::args::CaseArg::MassSpring) => {
            return Err(Failure::Input(
                "friction does not apply to the mass-spring case".into(),
            ));
        }
        None => {
            return Err(Failure::Input(
                "--friction exact needs --case flexible-link".into(),
            ));
        }
    }
    if args.eps.is_some() {
        return unsupported("--eps");
    }
    if args.solver.is_some() {
        return unsupported("--solver");
    }
    if args.t0.is_some() {
        return unsupported("--t0");
    }
    if !args.params.is_empty() || args.k.is_some() || args.m.is_some() || args.c.is_some() {
        return unsupported("a parameter override");
    }
    if args.x0.is_some() || args.xf.is_some() {
        return unsupported("a boundary condition (--x0, --xf)");
    }
    if args.desensitize.iter().any(|n| n != "c") {
        return unsupported("desensitizing a parameter other than c");
    }
    let mut options = ExactOptions::default();
    if let Some(tf) = args.tf {
        if !(tf.is_finite() && tf > 0.0) {
            return Err(Failure::Input(format!(
                "tf must be greater than t0 (t0 = 0, tf = {tf})"
            )));
        }
        options.tf = tf;
    }
    if let Some(n) = args.nodes {
        options.shooting.nodes = Nodes::Uniform(n);
    }
    // `--time-limit` ends every Newton iteration of every arc and homotopy step.
    let deadline = crate::commands::deadline(args, None)?;
    let tune = |s: &mut ShootingOptions| {
        s.nonlinear.deadline = deadline;
        if let Some(i) = args.integrator {
            s.integrator.method = match i {
                crate::args::IntegratorArg::Tsit45 => Method::Tsit45,
                crate::args::IntegratorArg::Bdf => Method::Bdf,
                crate::args::IntegratorArg::Esdirk34 => Method::Esdirk34,
                crate::args::IntegratorArg::TrBdf2 => Method::TrBdf2,
            };
        }
        if let Some(tol) = args.tolerance {
            s.nonlinear.tolerance = tol;
        }
        if let Some(n) = args.max_iterations {
            s.nonlinear.max_iterations = n;
        }
    };
    tune(&mut options.shooting);
    tune(&mut options.multi_arc);
    // Reject bad solver settings as bad arguments before any work is done.
    for s in [&options.shooting, &options.multi_arc] {
        desens::shooting::MultipleShooting::new(s.clone()).map_err(Error::from)?;
    }
    Ok(options)
}

/// A planner error as a failure: invalid input is status 2, the rest status 1.
fn failure(e: FrictionPlanError) -> Failure {
    match e {
        FrictionPlanError::Problem(p) => p.into(),
        FrictionPlanError::Shooting(s) => Error::Shooting(s).into(),
        other => Failure::Solve(other.to_string()),
    }
}

/// An exact-friction plan and how it was reached.
pub struct Outcome {
    /// The plan (for a stalled robust homotopy, its last good plan).
    pub plan: LinkPlan,
    /// Whether the planner finished.
    pub converged: bool,
    /// Why not, when it did not.
    pub failure: Option<String>,
    /// Which planner produced it.
    pub label: &'static str,
    /// Wall time [s].
    pub seconds: f64,
}

/// Plans nominally ([`exact::nominal`]) or robustly ([`exact::robust_vibration`]).
pub fn plan(options: &ExactOptions, robust: bool) -> Result<Outcome, Failure> {
    let start = Instant::now();
    if !robust {
        let plan = exact::nominal(options).map_err(failure)?;
        return Ok(Outcome {
            plan,
            converged: true,
            failure: None,
            label: "nominal, exact friction (one forward arc of free duration, then rest)",
            seconds: start.elapsed().as_secs_f64(),
        });
    }
    let label = "robust w.r.t. c, exact friction (one forward arc ending in a stick; S_θm', S_Γ, S_Γ' = 0 after it)";
    let plan = exact::robust_vibration(options).map_err(failure)?;
    Ok(Outcome {
        plan,
        converged: true,
        failure: None,
        label,
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// The report's name of a friction mode.
pub fn mode_name(mode: ArcMode) -> &'static str {
    match mode {
        ArcMode::Forward => "forward",
        ArcMode::Backward => "backward",
        ArcMode::Stuck => "rest",
    }
}

/// The plan checked against the mode rules of the exact plant (400 samples per arc).
fn check_modes(plan: &LinkPlan) -> Result<(), String> {
    plan.check_modes(&FlexibleLink::default(), 400)
        .map_err(|e| e.to_string())
}

/// The arc structure as JSON: `[{mode, t_start, t_end}]`, with the final rest.
fn arcs(plan: &LinkPlan) -> Value {
    plan.structure()
        .iter()
        .map(|a| json!({"mode": mode_name(a.mode), "t_start": a.t_start, "t_end": a.t_end}))
        .collect()
}

/// The report of an exact-friction plan.
pub fn report(outcome: &Outcome) -> Value {
    let plan = &outcome.plan;
    let check = check_modes(plan);
    json!({
        "case": "flexible-link",
        "friction": "exact",
        "plan": outcome.label,
        "robust": plan.robust(),
        "converged": outcome.converged,
        "failure": outcome.failure,
        "cost": plan.cost,
        "residual_norm": plan.residual_norm,
        "tf": plan.tf,
        "motion_end": plan.motion_end(),
        "arcs": arcs(plan),
        "mode_check": {
            "consistent": check.is_ok(),
            "violation": check.err(),
        },
        "u0": plan.control(0.0)[0],
        "counters": plan.counters,
        "solve_seconds": outcome.seconds,
    })
}

/// The plan sampled at 401 uniform times and at the arc ends: `t`, the states, `u`.
pub fn trajectory_csv(plan: &LinkPlan) -> String {
    let link = FlexibleLink::default();
    let names = (link.state_names(), link.control_names());
    plan_csv(names, (0.0, plan.tf), plan.breakpoints(), |t| {
        plan.state(t)
            .iter()
            .copied()
            .chain([plan.control(t)[0]])
            .collect()
    })
}

/// One line about a plan: cost, arcs, residual, mode check.
pub fn summary_line(outcome: &Outcome) -> String {
    let plan = &outcome.plan;
    let arcs: Vec<String> = plan
        .structure()
        .iter()
        .map(|a| format!("{} [{:.4}, {:.4}]", mode_name(a.mode), a.t_start, a.t_end))
        .collect();
    format!(
        "{}: {} — J = {:.10}, arcs {}, residual {:.2e}, mode check {}, {:.3} s",
        outcome.label,
        if outcome.converged {
            "converged"
        } else {
            "NOT converged"
        },
        plan.cost,
        arcs.join(", "),
        plan.residual_norm,
        match check_modes(plan) {
            Ok(()) => "passed".to_string(),
            Err(v) => format!("FAILED ({v})"),
        },
        outcome.seconds
    )
}

/// `solve --friction exact`: report.json and trajectory.csv.
pub fn solve(args: &crate::args::SolveArgs) -> Result<(), Failure> {
    if args.guess.is_some() {
        return Err(Failure::Input(
            "--guess is not supported with --friction exact".into(),
        ));
    }
    let options = options(&args.problem)?;
    let robust = args.problem.robust || !args.problem.desensitize.is_empty();
    let target = prepare_out(args.out.as_deref())?;
    let outcome = match plan(&options, robust) {
        Ok(o) => o,
        Err(Failure::Solve(m)) => {
            let report = json!({"case": "flexible-link", "friction": "exact", "robust": robust, "converged": false, "failure": m});
            return Err(match &target {
                Some(t) => write_failed(t, "solve", &[("report.json", json_bytes(&report))], m),
                None => Failure::Solve(m),
            });
        }
        Err(f) => return Err(f),
    };
    println!("{}", summary_line(&outcome));
    let failure = match check_modes(&outcome.plan) {
        _ if !outcome.converged => outcome.failure.clone(),
        Err(v) => Some(format!(
            "the plan is not consistent with the exact plant: {v}"
        )),
        Ok(()) => None,
    };
    let files = [
        ("report.json", json_bytes(&report(&outcome))),
        ("trajectory.csv", trajectory_csv(&outcome.plan).into_bytes()),
    ];
    match (failure, &target) {
        (None, Some(t)) => {
            let mut out = t.staging()?;
            for (name, bytes) in &files {
                out.stage(name, bytes)?;
            }
            let dir = out.commit("solve", "converged")?;
            println!("results in {}", dir.display());
            Ok(())
        }
        (None, None) => Ok(()),
        (Some(f), Some(t)) => Err(write_failed(t, "solve", &files, f)),
        (Some(f), None) => Err(Failure::Solve(f)),
    }
}

/// Peak residual vibration `max |Γ|/c` over `[tf, tf + 5 s]` on the stick–slip plant for every
/// value of `c`, in parallel (each job clones the plan: its problems hold caches).
pub fn sweep_peaks(plan: &LinkPlan, values: &[f64]) -> Result<Vec<f64>, Failure> {
    // The plan is not `Sync`; each job clones it from a template behind a mutex.
    let template = Mutex::new(plan.clone());
    values
        .par_iter()
        .map_init(
            || {
                template
                    .lock()
                    .unwrap_or_else(std::sync::PoisonError::into_inner)
                    .clone()
            },
            |p, &c| {
                let control = |t: f64| p.control(t)[0];
                link_case::peak_residual(c, p.tf, p.breakpoints(), control).map_err(|e| {
                    Failure::Solve(format!(
                        "simulation on the stick–slip plant with c = {c}: {e}"
                    ))
                })
            },
        )
        .collect()
}

/// The window of the exact-friction residual: fixed at the case's 5 s.
pub fn check_window(window: Option<f64>) -> Result<(), Failure> {
    match window {
        Some(w) if w != RESIDUAL_WINDOW => Err(Failure::Input(format!(
            "--window is fixed at {RESIDUAL_WINDOW} s with --friction exact, found {w}"
        ))),
        _ => Ok(()),
    }
}
