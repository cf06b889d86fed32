//! The arc structure of a plan: read from a solution, and re-solved by multi-arc shooting.
//!
//! A one-mode plan (sliding in one direction all the time, or a smoothed plan) tells where the
//! exact plant changes mode: where its slip velocity `w` changes sign the plant reverses, and
//! where `|w|` stays below a threshold it rests. [`structure_of`] reads that structure from any
//! solution; [`refine_structure`] splits the arcs of a plan at the sign changes of `w` and
//! re-solves the whole sequence by multi-arc shooting ([`crate::multi_arc`]) with the switching
//! times as unknowns, the guesses taken from the parts of the parent arcs, until no arc changes
//! sign any more. The junctions are [`super::switching_rules`] (`w⁻ = 0`, and `S_w⁻ = 0` in
//! robust plans) and, where a rest ends, [`super::breakaway_rules`].
//!
//! Limits: the durations of a multi-arc plan are free (`H ≡ 0` on every arc), so its motion must
//! end before `tf` (a plan whose free optimum is longer than the horizon can only be a one-arc
//! plan); [`super::FrictionPlanError::InvalidTask`] says so otherwise.

use nalgebra::DVector;

use crate::free_time::Duration;
use crate::friction::FrictionPlant;
use crate::multi_arc::{Junction, MultiArc};
use crate::problem::Problem;
use crate::shooting::Guess;
use crate::solution::Solution;

use super::single::arc_problem;
use super::{
    ArcMode, ArcSpan, FrictionPlan, FrictionPlanError, FrictionTask, ModePlant, PlanOptions,
    PlannedArc, breakaway_rules, switching_rules,
};

/// Zeros of the slip velocity `x[w]` strictly inside `(0, 1)` of a scaled-time arc solution, by
/// sampling (2000 points) and bisection.
pub fn velocity_zeros(solution: &Solution, w: usize) -> Vec<f64> {
    let m = 2000;
    let v = |s: f64| solution.state(s)[w];
    let mut zeros = Vec::new();
    // Skip the ends, where w = 0 by the boundary and junction conditions.
    let (lo, hi) = (2, m - 2);
    let mut prev = v(lo as f64 / m as f64);
    for i in lo + 1..=hi {
        let s = i as f64 / m as f64;
        let now = v(s);
        if (now > 0.0) != (prev > 0.0) {
            let (mut a, mut b) = ((i - 1) as f64 / m as f64, s);
            for _ in 0..60 {
                let c = 0.5 * (a + b);
                if (v(c) > 0.0) == (prev > 0.0) {
                    a = c;
                } else {
                    b = c;
                }
            }
            zeros.push(0.5 * (a + b));
        }
        prev = now;
    }
    zeros
}

/// The arc structure of a real-time solution (for example a smoothed-friction plan on
/// `[t0, tf]`): where `|w| ≤ threshold` the plant is taken to rest, elsewhere it slides in the
/// direction of `w`; arcs shorter than `min_duration` are merged into their neighbours; a rest at
/// the start belongs to the first sliding arc and the final rest is not listed.
pub fn structure_of(plan: &Solution, w: usize, threshold: f64, min_duration: f64) -> Vec<ArcSpan> {
    let samples = 4000;
    let (t0, tf) = (plan.t0, plan.tf);
    let mode_at = |t: f64| {
        let v = plan.state(t)[w];
        if v > threshold {
            ArcMode::Forward
        } else if v < -threshold {
            ArcMode::Backward
        } else {
            ArcMode::Stuck
        }
    };
    let mut arcs: Vec<ArcSpan> = Vec::new();
    for i in 0..samples {
        let a = t0 + (tf - t0) * i as f64 / samples as f64;
        let b = t0 + (tf - t0) * (i + 1) as f64 / samples as f64;
        let mode = mode_at(0.5 * (a + b));
        match arcs.last_mut() {
            Some(last) if last.mode == mode => last.t_end = b,
            _ => arcs.push(ArcSpan {
                mode,
                t_start: a,
                t_end: b,
            }),
        }
    }
    let mut merged: Vec<ArcSpan> = Vec::new();
    for a in arcs {
        match merged.last_mut() {
            Some(last) if a.t_end - a.t_start < min_duration || last.mode == a.mode => {
                last.t_end = a.t_end;
            }
            _ => merged.push(a),
        }
    }
    if merged.len() > 1 && merged[0].mode == ArcMode::Stuck {
        let first = merged.remove(0);
        merged[0].t_start = first.t_start;
    }
    while merged.last().is_some_and(|a| a.mode == ArcMode::Stuck) {
        merged.pop();
    }
    merged
}

/// One arc of the structure being solved, with its guess: the part `range` of `solution`.
struct Piece {
    mode: ArcMode,
    solution: Solution,
    range: (f64, f64),
}

/// The guess on `[0, 1]` for the part `[sa, sb]` of a scaled-time arc solution with `n` plant
/// states and `q` desensitized parameters.
fn sub_arc_guess(
    parent: &Solution,
    (sa, sb): (f64, f64),
    n: usize,
    q: usize,
) -> impl Fn(f64) -> DVector<f64> + '_ {
    let scale = sb - sa;
    let duration = parent.state(0.0)[n] * scale;
    let base = parent.evaluate(sa);
    move |s: f64| {
        let mut y = parent.evaluate(sa + s * scale);
        let nz = y.len() / 2;
        y[n] = duration;
        // The costates of the duration and of its sensitivities restart at 0 on every arc.
        y[nz + n] = (y[nz + n] - base[nz + n]) / scale;
        for j in 1..=q {
            let i = j * (n + 1) + n;
            y[i] = 0.0;
            y[nz + i] = (y[nz + i] - base[nz + i]) / scale;
        }
        y
    }
}

/// Splits the arcs of `plan` where their slip velocity changes sign and re-solves the structure
/// by multi-arc shooting, until no arc changes sign (at most
/// [`PlanOptions::max_structure_passes`] re-solves). The plan's after-stick conditions (robust
/// plans) are kept.
pub fn refine_structure<P: FrictionPlant + Clone>(
    plant: &P,
    task: &FrictionTask,
    options: &PlanOptions,
    plan: FrictionPlan<P>,
) -> Result<FrictionPlan<P>, FrictionPlanError> {
    let n = plant.states();
    let w = plant.slip_velocity();
    let names: Vec<&str> = if plan.after_stick.is_some() {
        task.desensitize.iter().map(String::as_str).collect()
    } else {
        Vec::new()
    };
    let q = names.len();
    let mut pieces: Vec<Piece> = plan
        .arcs
        .into_iter()
        .map(|a| Piece {
            mode: a.mode,
            solution: a.solution,
            range: (0.0, 1.0),
        })
        .collect();
    // An embedded nominal arc has no sensitivity block: the robust multi-arc needs one.
    if let Some(p) = pieces.first()
        && p.solution.augmented_states() != (n + 1) * (1 + q)
    {
        return Err(FrictionPlanError::InvalidTask {
            what: "a multi-arc robust plan must start from a robust arc solution",
        });
    }
    let solver = MultiArc::new(options.multi_arc.clone())?;
    let mut counters = plan.counters;
    let mut residual = plan.residual_norm;
    for _pass in 0..=options.max_structure_passes {
        // Split.
        let mut split = Vec::with_capacity(pieces.len());
        for p in pieces {
            let zeros = if p.mode == ArcMode::Stuck {
                Vec::new()
            } else {
                velocity_zeros(&p.solution, w)
            };
            if zeros.is_empty() {
                split.push(p);
                continue;
            }
            let mut bounds = vec![p.range.0];
            let width = p.range.1 - p.range.0;
            bounds.extend(zeros.iter().map(|z| p.range.0 + z * width));
            bounds.push(p.range.1);
            for k in 0..bounds.len() - 1 {
                let (sa, sb) = (bounds[k], bounds[k + 1]);
                let mode = ArcMode::sliding(p.solution.state(0.5 * (sa + sb))[w]);
                split.push(Piece {
                    mode,
                    solution: p.solution.clone(),
                    range: (sa, sb),
                });
            }
        }
        pieces = split;
        if pieces.iter().all(|p| p.range == (0.0, 1.0)) {
            let mut arcs = Vec::with_capacity(pieces.len());
            let mut t = 0.0;
            let mut cost = 0.0;
            for p in pieces {
                let duration = p.solution.state(0.0)[n];
                cost += p.solution.cost;
                arcs.push(PlannedArc {
                    mode: p.mode,
                    t_start: t,
                    duration,
                    problem: arc_problem(
                        plant,
                        p.mode,
                        Duration::Free,
                        &task.x0,
                        &task.xf,
                        &names,
                        plan.after_stick.as_ref(),
                    )?,
                    solution: p.solution,
                });
                t += duration;
            }
            if t > task.tf * (1.0 + 1e-9) {
                return Err(FrictionPlanError::InvalidTask {
                    what: "the multi-arc motion does not fit in the horizon",
                });
            }
            return Ok(FrictionPlan {
                arcs,
                tf: task.tf,
                xf: task.xf.clone(),
                cost,
                residual_norm: residual,
                counters,
                after_stick: plan.after_stick,
            });
        }
        let problems: Vec<Problem<ModePlant<P>>> = pieces
            .iter()
            .map(|p| {
                arc_problem(
                    plant,
                    p.mode,
                    Duration::Free,
                    &task.x0,
                    &task.xf,
                    &names,
                    plan.after_stick.as_ref(),
                )
            })
            .collect::<Result<_, _>>()?;
        let junctions: Vec<Vec<Junction>> = pieces
            .windows(2)
            .map(|pair| {
                if pair[0].mode == ArcMode::Stuck {
                    breakaway_rules(n, q)
                } else {
                    switching_rules(n, w, q)
                }
            })
            .collect();
        let guess_fns: Vec<_> = pieces
            .iter()
            .map(|p| sub_arc_guess(&p.solution, p.range, n, q))
            .collect();
        let guesses: Vec<Guess> = guess_fns.iter().map(|g| Guess::Function(g)).collect();
        let s = solver.solve(&problems, &junctions, &guesses)?;
        drop(guesses);
        drop(guess_fns);
        counters.add(&s.counters);
        if !s.converged() {
            return Err(FrictionPlanError::NotConverged {
                stage: "multi-arc plan of the split structure",
                residual: s.residual_norm,
            });
        }
        residual = s.residual_norm;
        for (p, sol) in pieces.iter_mut().zip(s.arcs) {
            p.solution = sol;
            p.range = (0.0, 1.0);
        }
    }
    Err(FrictionPlanError::StructureUnsettled {
        passes: options.max_structure_passes,
    })
}
