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
//! A plan that uses the whole horizon keeps its end time: the arcs are [`super::TimedArc`]s with
//! the real time as a state, continuous across the junctions, so that with `e(1) = tf` they share
//! one Hamiltonian and their durations add up to `tf`; a plan that rests before `tf` has a free
//! end (`H ≡ 0` on every arc). Where the split reverses the parent's mode, the structure is
//! reached by a homotopy from the split parent plan (the friction sign of the reversed arcs and
//! the interior conditions `S_w⁻` ramped together, [`refine_structure`]).
//!
//! Limits: at a reversal the robust plans impose `S_w⁻ = 0` (continuous sensitivities) instead
//! of the exact jump `S_w⁺ = (w'⁺/w'⁻) S_w⁻`, a restriction; for the cart's robust plan, with four
//! reversals, the restricted problem degenerates (`docs/cart_friction.md`).

use nalgebra::{DMatrix, DVector};

use crate::continuation::{
    Attempt, Driver, DriverSettings, Homotopy, Predictor, StepFailure, StepRule, Stop,
};
use crate::free_time::Duration;
use crate::friction::{FrictionModel, FrictionPlant};
use crate::multi_arc::{Junction, MultiArc, MultiArcSolution};
use crate::problem::Problem;
use crate::shooting::Guess;
use crate::solution::{Solution, SolveCounters};

use super::conditions::{AfterStick, SampledArc, acts_on_slip_only, reachable_sensitivities};
use super::single::{arc_problem, arc_problem_with};
use super::{
    ArcMode, ArcSpan, FrictionPlan, FrictionPlanError, FrictionTask, ModePlant, PlanOptions,
    PlannedArc, breakaway_rules, stop_rules, switching_rules,
};
use crate::friction::holding_force;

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

/// One arc of the structure being solved, with its guess: the part `range` of `solution`,
/// whose mode was `from`.
struct Piece {
    mode: ArcMode,
    from: ArcMode,
    solution: Solution,
    range: (f64, f64),
}

/// The guess on `[0, 1]` for the part `[sa, sb]` of a scaled-time arc solution with `n` plant
/// states and `q` desensitized parameters (layout `[x, T, e, S₁ …]` and costates), as an arc in
/// `mode`; `fixed_end`: the plan ends at the horizon, so the arcs share `H = -λ_e`.
pub(crate) fn sub_arc_guess(
    parent: &Solution,
    (sa, sb): (f64, f64),
    n: usize,
    q: usize,
    mode: ArcMode,
    fixed_end: bool,
    w: usize,
) -> impl Fn(f64) -> DVector<f64> + '_ {
    let scale = sb - sa;
    let duration = parent.state(0.0)[n] * scale;
    let base = parent.evaluate(sa);
    let (first, last) = (parent.evaluate(0.0), parent.evaluate(1.0));
    let nz = base.len() / 2;
    // λ_T' = -(H + λ_e) on the parent: g = H + λ_e there.
    let g = first[nz + n] - last[nz + n];
    let lambda_e = base[nz + n + 1] - g;
    let frozen = base[w];
    move |s: f64| {
        let mut y = parent.evaluate(sa + s * scale);
        y[n] = duration;
        if fixed_end {
            // The arcs share one Hamiltonian H = -λ_e, and λ_T ≡ 0 on each.
            y[nz + n] = 0.0;
            y[nz + n + 1] = lambda_e;
        } else {
            // The costate of the duration restarts at 0 on every arc.
            y[nz + n] = (y[nz + n] - base[nz + n]) / scale;
        }
        if mode == ArcMode::Stuck {
            y[w] = frozen;
        }
        for j in 1..=q {
            let b = j * (n + 2);
            y[b + n] = 0.0;
            y[b + n + 1] = 0.0;
            y[nz + b + n] = (y[nz + b + n] - base[nz + b + n]) / scale;
            if mode == ArcMode::Stuck {
                y[b + w] = 0.0;
            }
        }
        y
    }
}

/// The mode of the part of a sliding arc that starts at a zero of its slip velocity, at `s`:
/// stuck when the drive there (the holding force) is inside the stiction band, otherwise
/// sliding in the direction the slip velocity takes.
fn mode_after_zero<P: FrictionPlant + Clone>(
    plant: &P,
    problem: &Problem<ModePlant<P>>,
    solution: &Solution,
    s: f64,
    s_mid: f64,
) -> ArcMode {
    let n = plant.states();
    let w = plant.slip_velocity();
    let p = plant.nominal_parameters();
    let fs = plant.stiction(&p);
    let x = solution.state(s).rows(0, n).into_owned();
    if let Ok(u) = solution.control(problem, s) {
        let fh: f64 = holding_force(plant, 0.0, x.as_slice(), u.as_slice(), &p);
        if fh.abs() <= fs {
            return ArcMode::Stuck;
        }
    }
    ArcMode::sliding(solution.state(s_mid)[w])
}

/// The samples of every piece for [`reachable_sensitivities`].
fn sampled(pieces: &[Piece], n: usize, m: usize) -> Vec<SampledArc> {
    pieces
        .iter()
        .map(|p| SampledArc {
            mode: p.mode,
            samples: (0..=40)
                .map(|i| {
                    let s = p.range.0 + (p.range.1 - p.range.0) * i as f64 / 40.0;
                    let y = p.solution.state(s);
                    // The control enters A and g only through the drive; a guess will do.
                    (y.rows(0, n).iter().copied().collect(), vec![0.0; m])
                })
                .collect(),
        })
        .collect()
}

/// The after-stick conditions of `raw` restricted to the sensitivities reachable with the
/// structure of `pieces` (one reachable subspace per desensitized parameter: their union).
pub(crate) fn conditions_for<P: FrictionPlant + Clone>(
    plant: &P,
    task: &FrictionTask,
    raw: &AfterStick,
    arcs: &[SampledArc],
) -> Result<AfterStick, FrictionPlanError> {
    let names = plant.parameter_names();
    let n = plant.states();
    let mut columns: Vec<DVector<f64>> = Vec::new();
    for d in &task.desensitize {
        let Some(j) = names.iter().position(|x| x == d) else {
            return Err(FrictionPlanError::InvalidTask {
                what: "a desensitized parameter is not a parameter of the plant",
            });
        };
        let b = reachable_sensitivities(plant, j, arcs)?;
        columns.extend(b.column_iter().map(|c| c.into_owned()));
    }
    let all = DMatrix::from_fn(n, columns.len(), |i, j| columns[j][i]);
    let basis = if all.ncols() == 0 {
        all
    } else {
        let svd = all.clone().svd(true, false);
        let smax = svd.singular_values.iter().copied().fold(0.0, f64::max);
        let d = svd
            .singular_values
            .iter()
            .filter(|&&v| v > 1e-9 * smax)
            .count();
        svd.u
            .map_or(DMatrix::zeros(n, 0), |u| u.columns(0, d).into_owned())
    };
    raw.restricted_to(&basis)
}

/// The plan with the arc structure `spans` (for example [`structure_of`] a smoothed plan), solved
/// by multi-arc shooting from the real-time solution `guess` of the same task on the plant's own
/// state (a smoothed plan: `[x, S₁, …, S_q]` and its costates, `q` the task's desensitized
/// parameters, or `q = 0` for a nominal guess). The final arc ends with a free end time (the
/// plan rests after it); reversals and stops get `w⁻ = 0` (and `S_w⁻ = 0`,
/// [`super::switching_rules`]), breakaways from a rest are continuous
/// ([`super::breakaway_rules`]); robust arcs end with the after-stick conditions `after`.
pub fn plan_from_structure<P: FrictionPlant + Clone>(
    plant: &P,
    task: &FrictionTask,
    options: &PlanOptions,
    spans: &[ArcSpan],
    guess: &Solution,
    after: Option<&AfterStick>,
) -> Result<FrictionPlan<P>, FrictionPlanError> {
    let n = plant.states();
    let w = plant.slip_velocity();
    let names: Vec<&str> = if after.is_some() {
        task.desensitize.iter().map(String::as_str).collect()
    } else {
        Vec::new()
    };
    let q = names.len();
    if spans.is_empty() || guess.augmented_states() != n * (1 + q) {
        return Err(FrictionPlanError::InvalidTask {
            what: "a plan from a structure needs at least one arc and a guess with one \
                   sensitivity block per desensitized parameter",
        });
    }
    let problems: Vec<Problem<ModePlant<P>>> = spans
        .iter()
        .map(|a| {
            arc_problem(
                plant,
                a.mode,
                Duration::Free,
                0.0,
                None,
                &task.x0,
                &task.xf,
                &names,
                after,
            )
        })
        .collect::<Result<_, _>>()?;
    let junctions: Vec<Vec<Junction>> = spans
        .windows(2)
        .map(|pair| {
            if pair[0].mode == ArcMode::Stuck {
                breakaway_rules(n, q)
            } else {
                switching_rules(n, w, q)
            }
        })
        .collect();
    let (nz, ny) = ((n + 2) * (1 + q), n * (1 + q));
    let guess_fns: Vec<_> = spans
        .iter()
        .map(|a| {
            let (ta, duration) = (a.t_start, a.t_end - a.t_start);
            let stuck = a.mode == ArcMode::Stuck;
            move |s: f64| {
                let y = guess.evaluate(ta + s * duration);
                let mut z = DVector::zeros(2 * nz);
                for j in 0..=q {
                    for i in 0..n {
                        z[j * (n + 2) + i] = y[j * n + i];
                        z[nz + j * (n + 2) + i] = y[ny + j * n + i];
                    }
                    if stuck {
                        z[j * (n + 2) + w] = 0.0;
                    }
                }
                z[n] = duration;
                z[n + 1] = ta + s * duration;
                z
            }
        })
        .collect();
    let guesses: Vec<Guess> = guess_fns.iter().map(|g| Guess::Function(g)).collect();
    let solver = MultiArc::new(options.multi_arc.clone())?;
    let s = solver.solve(&problems, &junctions, &guesses)?;
    if !s.converged() {
        return Err(FrictionPlanError::NotConverged {
            stage: "multi-arc plan of the given structure",
            residual: s.residual_norm,
        });
    }
    let mut arcs = Vec::with_capacity(spans.len());
    let mut t = 0.0;
    let mut cost = 0.0;
    for ((a, problem), solution) in spans.iter().zip(problems).zip(s.arcs) {
        let duration = solution.state(0.0)[n];
        cost += solution.cost;
        arcs.push(PlannedArc {
            mode: a.mode,
            t_start: t,
            duration,
            problem,
            solution,
        });
        t += duration;
    }
    Ok(FrictionPlan {
        arcs,
        tf: task.tf,
        xf: task.xf.clone(),
        cost,
        residual_norm: s.residual_norm,
        counters: s.counters,
        after_stick: after.cloned(),
    })
}

/// Splits the arcs of `plan` where their slip velocity changes sign and re-solves the structure
/// by multi-arc shooting, until no arc changes sign (at most
/// [`PlanOptions::max_structure_passes`] re-solves). Where the slip velocity reaches zero with
/// the drive inside the stiction band, the part up to its next zero becomes a rest
/// ([`ArcMode::Stuck`]); otherwise the plant reverses. A plan that uses the whole horizon keeps
/// its end time `tf` (the arcs share one Hamiltonian, [`super::TimedArc`]); one that ends before
/// it keeps a free end (`H ≡ 0`). The robust after-stick conditions of the plan are restricted to
/// the sensitivities reachable with the new structure ([`reachable_sensitivities`]).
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
    let fixed_end = (plan.motion_end() - task.tf).abs() <= 1e-9 * task.tf;
    let end = fixed_end.then_some(task.tf);
    let raw = plan.after_stick.clone();
    let slip_only = acts_on_slip_only(plant, &task.xf, &vec![0.0; plant.controls()]);
    let mut pieces: Vec<Piece> = plan
        .arcs
        .into_iter()
        .map(|a| Piece {
            mode: a.mode,
            from: a.mode,
            solution: a.solution,
            range: (0.0, 1.0),
        })
        .collect();
    // An embedded nominal arc has no sensitivity block: the robust multi-arc needs one.
    if let Some(p) = pieces.first()
        && p.solution.augmented_states() != (n + 2) * (1 + q)
    {
        return Err(FrictionPlanError::InvalidTask {
            what: "a multi-arc robust plan must start from a robust arc solution",
        });
    }
    let solver = MultiArc::new(options.multi_arc.clone())?;
    let mut counters = plan.counters;
    let mut residual = plan.residual_norm;
    let mut after = raw.clone();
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
            let own = arc_problem(
                plant,
                p.mode,
                Duration::Free,
                0.0,
                None,
                &task.x0,
                &task.xf,
                &names,
                raw.as_ref(),
            )?;
            let mut bounds = vec![p.range.0];
            let width = p.range.1 - p.range.0;
            bounds.extend(zeros.iter().map(|z| p.range.0 + z * width));
            bounds.push(p.range.1);
            for k in 0..bounds.len() - 1 {
                let (sa, sb) = (bounds[k], bounds[k + 1]);
                let mid = 0.5 * (sa + sb);
                let mode = if k == 0 {
                    ArcMode::sliding(p.solution.state(mid)[w])
                } else {
                    mode_after_zero(plant, &own, &p.solution, sa, mid)
                };
                split.push(Piece {
                    mode,
                    from: p.mode,
                    solution: p.solution.clone(),
                    range: (sa, sb),
                });
            }
        }
        pieces = split;
        if let Some(raw) = &raw {
            after = Some(conditions_for(
                plant,
                task,
                raw,
                &sampled(&pieces, n, plant.controls()),
            )?);
        }
        let last = pieces.len().saturating_sub(1);
        let problem_of = |i: usize, mode: ArcMode| {
            arc_problem(
                plant,
                mode,
                Duration::Free,
                0.0,
                if i == last { end } else { None },
                &task.x0,
                &task.xf,
                &names,
                after.as_ref(),
            )
        };
        if pieces.iter().all(|p| p.range == (0.0, 1.0)) {
            let mut arcs = Vec::with_capacity(pieces.len());
            let mut t = 0.0;
            let mut cost = 0.0;
            for (i, p) in pieces.into_iter().enumerate() {
                let duration = p.solution.state(0.0)[n];
                cost += p.solution.cost;
                arcs.push(PlannedArc {
                    mode: p.mode,
                    t_start: t,
                    duration,
                    problem: problem_of(i, p.mode)?,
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
                after_stick: after,
            });
        }
        let mut junctions: Vec<Vec<Junction>> = pieces
            .windows(2)
            .map(|pair| match (pair[0].mode, pair[1].mode) {
                (ArcMode::Stuck, _) => breakaway_rules(n, q),
                (_, ArcMode::Stuck) if slip_only => stop_rules(n, w, q),
                _ => switching_rules(n, w, q),
            })
            .collect();
        // The slip-velocity sensitivities of the guess at each junction (S_w⁻ = 0 is ramped in).
        let mut s_w: Vec<Vec<f64>> = pieces
            .iter()
            .map(|p| {
                let y = p.solution.evaluate(p.range.1);
                (1..=q).map(|j| y[j * (n + 2) + w]).collect()
            })
            .collect();
        let guess_fns: Vec<_> = pieces
            .iter()
            .map(|p| sub_arc_guess(&p.solution, p.range, n, q, p.mode, fixed_end, w))
            .collect();
        let guesses: Vec<Guess> = guess_fns.iter().map(|g| Guess::Function(g)).collect();
        let mut modes: Vec<(ArcMode, ArcMode)> = pieces.iter().map(|p| (p.from, p.mode)).collect();
        let problems_at = |h: f64,
                           modes: &[(ArcMode, ArcMode)],
                           junctions: &[Vec<Junction>],
                           s_w: &[Vec<f64>]|
         -> Result<HomotopyProblems<P>, FrictionPlanError> {
            homotopy_problems(
                plant,
                task,
                &names,
                after.as_ref(),
                end,
                (n, w, q),
                h,
                modes,
                junctions,
                s_w,
            )
        };
        let (problems, rules) = problems_at(0.0, &modes, &junctions, &s_w)?;
        let mut s = solver.solve(&problems, &rules, &guesses)?;
        drop(guesses);
        drop(guess_fns);
        counters.add(&s.counters);
        if !s.converged() {
            return Err(FrictionPlanError::NotConverged {
                stage: "multi-arc plan of the split structure",
                residual: s.residual_norm,
            });
        }
        let homotopy = modes
            .iter()
            .any(|&(from, to)| from != to && to != ArcMode::Stuck)
            || s_w.iter().flatten().any(|v| *v != 0.0);
        if homotopy {
            let modes_homotopy = ModeHomotopy {
                problems_at: &problems_at,
                solver: &solver,
                modes,
                junctions,
                s_w,
                n,
                short: 1e-3 * task.tf,
                counters: &mut counters,
            };
            let mut driver = Driver::new(
                modes_homotopy,
                0.0,
                s,
                MODE_HOMOTOPY_STEPS,
                DriverSettings::default(),
            );
            if let Err(stop) = driver.advance_to(1.0) {
                let residual = match stop {
                    Stop::StepTooSmall {
                        last_failure: StepFailure::NotConverged { residual_norm, .. },
                        ..
                    } => residual_norm,
                    _ => f64::INFINITY,
                };
                return Err(FrictionPlanError::NotConverged {
                    stage: "mode homotopy of the split structure",
                    residual,
                });
            }
            let (h, last) = driver.into_parts();
            (modes, junctions, s_w, s) = (h.modes, h.junctions, h.s_w, last);
            // Solve the final structure once more (the end arcs may have been removed at h < 1).
            let (problems, rules) = problems_at(1.0, &modes, &junctions, &s_w)?;
            let guesses: Vec<Guess> = s.arcs.iter().map(Guess::Solution).collect();
            let t = solver.solve(&problems, &rules, &guesses)?;
            counters.add(&t.counters);
            if !t.converged() {
                return Err(FrictionPlanError::NotConverged {
                    stage: "mode homotopy of the split structure",
                    residual: t.residual_norm,
                });
            }
            s = t;
        }
        pieces = modes
            .iter()
            .zip(s.arcs.iter())
            .map(|(&(_, mode), sol)| Piece {
                mode,
                from: mode,
                solution: sol.clone(),
                range: (0.0, 1.0),
            })
            .collect();
        residual = s.residual_norm;
    }
    Err(FrictionPlanError::StructureUnsettled {
        passes: options.max_structure_passes,
    })
}

/// The arc problems and junction rules of the mode homotopy at `h ∈ [0, 1]`: an arc that
/// reverses the mode of its parent slides with the friction sign `s_from + h (s_to − s_from)`,
/// and the interior conditions are `S_w⁻ = (1 − h) S_w,guess` (`h = 0`: the split parent plan
/// itself, an exact solution; `h = 1`: the structure).
#[allow(clippy::too_many_arguments)]
fn homotopy_problems<P: FrictionPlant + Clone>(
    plant: &P,
    task: &FrictionTask,
    names: &[&str],
    after: Option<&AfterStick>,
    end: Option<f64>,
    (n, w, q): (usize, usize, usize),
    h: f64,
    modes: &[(ArcMode, ArcMode)],
    junctions: &[Vec<Junction>],
    s_w: &[Vec<f64>],
) -> Result<HomotopyProblems<P>, FrictionPlanError> {
    let last = modes.len().saturating_sub(1);
    let problems = modes
        .iter()
        .enumerate()
        .map(|(i, &(from, to))| {
            let model = if to != ArcMode::Stuck && from != ArcMode::Stuck {
                FrictionModel::Sliding {
                    sign: from.sign() + h * (to.sign() - from.sign()),
                }
            } else {
                to.model()
            };
            arc_problem_with(
                plant,
                model,
                Duration::Free,
                0.0,
                if i == last { end } else { None },
                &task.x0,
                &task.xf,
                names,
                after,
            )
        })
        .collect::<Result<Vec<_>, _>>()?;
    let mut rules = junctions.to_vec();
    for (i, r) in rules.iter_mut().enumerate() {
        for j in 1..=q {
            if let Junction::Interior(_) = r[j * (n + 2) + w] {
                r[j * (n + 2) + w] = Junction::Interior((1.0 - h) * s_w[i][j - 1]);
            }
        }
    }
    Ok((problems, rules))
}

/// Steps of the mode homotopy: from `h = 0` (the split parent plan) by a quarter, growing by
/// half after every accepted step up to a half, halved after a failure, down to `1e-2`.
const MODE_HOMOTOPY_STEPS: StepRule = StepRule {
    initial: 0.25,
    min: 1e-2,
    max: 0.5,
    growth: 1.5,
    shrink: 0.5,
    easy_iterations: None,
    max_steps: crate::continuation::MAX_CONTINUATION_STEPS,
};

/// The arc problems of the mode homotopy at one `h` and their junction rules.
type HomotopyProblems<P> = (Vec<Problem<ModePlant<P>>>, Vec<Vec<Junction>>);

/// The arc problems and junction rules of the mode homotopy at `h` (see [`homotopy_problems`]).
type ProblemsAt<'a, P> = dyn Fn(
        f64,
        &[(ArcMode, ArcMode)],
        &[Vec<Junction>],
        &[Vec<f64>],
    ) -> Result<HomotopyProblems<P>, FrictionPlanError>
    + 'a;

/// The mode homotopy of a split structure as a [`Homotopy`]: every step a multi-arc solve from
/// the last plan; an end arc whose duration collapses leaves the structure.
struct ModeHomotopy<'a, 'c, P: FrictionPlant + Clone> {
    problems_at: &'a ProblemsAt<'a, P>,
    solver: &'a MultiArc,
    modes: Vec<(ArcMode, ArcMode)>,
    junctions: Vec<Vec<Junction>>,
    s_w: Vec<Vec<f64>>,
    /// Plant states (the duration's index in the arc state).
    n: usize,
    /// Durations below this remove an end arc.
    short: f64,
    counters: &'c mut SolveCounters,
}

impl<P: FrictionPlant + Clone> Homotopy for ModeHomotopy<'_, '_, P> {
    type Point = MultiArcSolution;
    type Error = FrictionPlanError;

    fn parameter(&self) -> &'static str {
        "h"
    }

    fn solve(
        &mut self,
        h: f64,
        predictor: Predictor<'_, MultiArcSolution>,
    ) -> Result<MultiArcSolution, FrictionPlanError> {
        let (problems, rules) = (self.problems_at)(h, &self.modes, &self.junctions, &self.s_w)?;
        let guesses: Vec<Guess> = predictor
            .current()
            .arcs
            .iter()
            .map(Guess::Solution)
            .collect();
        let mut s = self.solver.solve(&problems, &rules, &guesses)?;
        self.counters.add(&s.counters);
        if s.converged() {
            // An end arc whose duration collapses leaves the structure: the plan starts (or
            // ends) in the next arc's mode.
            let n = self.n;
            while s.arcs.len() > 1 && s.arcs[0].state(0.0)[n] < self.short {
                s.arcs.remove(0);
                self.modes.remove(0);
                self.junctions.remove(0);
                self.s_w.remove(0);
            }
            while s.arcs.len() > 1 && s.arcs[s.arcs.len() - 1].state(0.0)[n] < self.short {
                s.arcs.pop();
                self.modes.pop();
                self.junctions.pop();
                self.s_w.pop();
            }
        }
        Ok(s)
    }

    fn assess(&self, s: &MultiArcSolution) -> Attempt {
        Attempt {
            converged: s.converged(),
            iterations: s.counters.newton_iterations,
            residual_norm: s.residual_norm,
            termination: s.termination,
        }
    }
}
