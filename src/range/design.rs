//! Vibration-limited designs and the cost–robustness front.
//!
//! The penalty weight `w` of an [`EnsembleTerminal::Penalty`] plan trades effort against the
//! copies' residual energy: the effort `J(w)` increases and the residual decreases along the
//! family. Given a tolerable residual `V` and a measure of the worst case over the interval
//! (the user's: [`super::range_residuals`] on a dense grid, or any simulator),
//! [`vibration_limited`] finds the smallest weight, hence the least effort in the family, whose
//! worst case is `≤ V`:
//!
//! 1. from `initial_weight`, multiply the weight by `growth` (each plan warm-started from the
//!    last by [`EnsemblePlan::with_weight`]) until the worst case is `≤ V`;
//! 2. bisect `log w` between the last failing and the first passing weight, `bisections` times;
//! 3. return the passing plan with the smallest weight, checked on the whole grid.
//!
//! This is the analogue of an extra-insensitive (EI) shaper: it does not drive the residual to
//! zero anywhere, it keeps it under `V` on the whole interval. [`pareto_front`] records
//! `(J, worst case)` along a list of weights. The monotonicity of `J(w)` is that of a penalty
//! method (a larger weight never lowers the penalty at the optimum); the worst case is usually,
//! not provably, monotone, which is why every candidate is checked on the grid.

use super::{EnsembleOptions, EnsemblePlan, EnsembleTerminal, RangeError, RangeResiduals};
use crate::plant::Plant;
use crate::robust::BvpSolver;
use serde::{Deserialize, Serialize};

/// One point of the cost–robustness front.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ParetoPoint {
    /// The penalty weight.
    pub weight: f64,
    /// The control effort `J`.
    pub cost: f64,
    /// The worst-case residual over the grid.
    pub worst_case: f64,
    /// Where (parameter value) it occurs.
    pub at: f64,
}

/// Options of [`vibration_limited`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DesignOptions {
    /// Factor of the weight between the bracketing steps (> 1).
    pub growth: f64,
    /// Largest weight tried before giving up.
    pub max_weight: f64,
    /// Bisections of `log w` once bracketed.
    pub bisections: usize,
    /// Continuation and solver options of each weight change.
    pub ensemble: EnsembleOptions,
}

impl Default for DesignOptions {
    fn default() -> Self {
        Self {
            growth: 4.0,
            max_weight: 1e9,
            bisections: 6,
            ensemble: EnsembleOptions::default(),
        }
    }
}

/// The least-effort penalty plan meeting a vibration limit.
#[derive(Clone, Debug)]
pub struct VibrationLimitedPlan<P: Plant> {
    /// The plan.
    pub plan: EnsemblePlan<P>,
    /// Its residual on the grid (every entry `≤ limit`).
    pub residuals: RangeResiduals,
    /// The limit `V`.
    pub limit: f64,
    /// Every plan tried, as front points in the order they were solved.
    pub tried: Vec<ParetoPoint>,
}

fn point<P: Plant + Clone>(plan: &EnsemblePlan<P>, r: &RangeResiduals) -> ParetoPoint {
    let (worst_case, at) = r.worst_case();
    let weight = match &plan.terminal {
        EnsembleTerminal::Penalty(p) => p.weight,
        EnsembleTerminal::AtRest => f64::INFINITY,
    };
    ParetoPoint {
        weight,
        cost: plan.cost,
        worst_case,
        at,
    }
}

/// The front `(J, worst case)` of the penalty plans at `weights` (increasing), each solved by
/// continuation from the previous one, starting from `start` (a penalty plan).
pub fn pareto_front<P, S, M>(
    start: &EnsemblePlan<P>,
    weights: &[f64],
    solver: &S,
    options: &EnsembleOptions,
    measure: M,
) -> Result<Vec<(EnsemblePlan<P>, ParetoPoint)>, RangeError>
where
    P: Plant + Clone,
    S: BvpSolver<Error = crate::error::Error>,
    M: Fn(&EnsemblePlan<P>) -> Result<RangeResiduals, RangeError>,
{
    let mut out: Vec<(EnsemblePlan<P>, ParetoPoint)> = Vec::with_capacity(weights.len());
    for &w in weights {
        let from = out.last().map_or(start, |(p, _)| p);
        let plan = from.with_weight(w, solver, options)?;
        let r = measure(&plan)?;
        let pt = point(&plan, &r);
        out.push((plan, pt));
    }
    Ok(out)
}

/// The least-effort penalty plan (smallest weight) of the family of `start` whose worst case
/// `measure` is `≤ limit` (module docs). `start` must be a penalty plan with a positive weight,
/// the first weight tried.
pub fn vibration_limited<P, S, M>(
    start: &EnsemblePlan<P>,
    limit: f64,
    solver: &S,
    options: &DesignOptions,
    measure: M,
) -> Result<VibrationLimitedPlan<P>, RangeError>
where
    P: Plant + Clone,
    S: BvpSolver<Error = crate::error::Error>,
    M: Fn(&EnsemblePlan<P>) -> Result<RangeResiduals, RangeError>,
{
    if !(limit > 0.0 && limit.is_finite()) {
        return Err(RangeError::InvalidOption {
            name: "vibration limit",
            value: limit,
        });
    }
    if !(options.growth > 1.0 && options.growth.is_finite()) {
        return Err(RangeError::InvalidOption {
            name: "weight growth",
            value: options.growth,
        });
    }
    let w0 = match &start.terminal {
        EnsembleTerminal::Penalty(p) if p.weight > 0.0 => p.weight,
        EnsembleTerminal::Penalty(p) => {
            return Err(RangeError::InvalidOption {
                name: "initial penalty weight",
                value: p.weight,
            });
        }
        EnsembleTerminal::AtRest => {
            return Err(RangeError::InvalidOption {
                name: "weight of a plan without penalty",
                value: f64::INFINITY,
            });
        }
    };
    let mut tried = Vec::new();
    let r = measure(start)?;
    tried.push(point(start, &r));
    let mut fail = None;
    let mut pass = (start.clone(), r);
    if pass.1.worst_case().0 > limit {
        let mut current = (start.clone(), w0);
        let mut best = tried[0].worst_case;
        loop {
            let w = current.1 * options.growth;
            if w > options.max_weight {
                return Err(RangeError::LimitNotReached {
                    limit,
                    weight: current.1,
                    best,
                });
            }
            let plan = current.0.with_weight(w, solver, &options.ensemble)?;
            let r = measure(&plan)?;
            let pt = point(&plan, &r);
            best = best.min(pt.worst_case);
            tried.push(pt);
            if r.worst_case().0 <= limit {
                fail = Some(current);
                pass = (plan, r);
                break;
            }
            current = (plan, w);
        }
    }
    if let Some(mut low) = fail {
        for _ in 0..options.bisections {
            let w_hi = tried_weight(&pass.0);
            let w = (low.1 * w_hi).sqrt();
            let plan = low.0.with_weight(w, solver, &options.ensemble)?;
            let r = measure(&plan)?;
            tried.push(point(&plan, &r));
            if r.worst_case().0 <= limit {
                pass = (plan, r);
            } else {
                low = (plan, w);
            }
        }
    }
    Ok(VibrationLimitedPlan {
        plan: pass.0,
        residuals: pass.1,
        limit,
        tried,
    })
}

fn tried_weight<P: Plant>(plan: &EnsemblePlan<P>) -> f64 {
    match &plan.terminal {
        EnsembleTerminal::Penalty(p) => p.weight,
        EnsembleTerminal::AtRest => f64::INFINITY,
    }
}

/// The most robust penalty plan of the family of `start` within an effort budget: the largest
/// weight whose effort is `≤ budget`, by bracketing (weights multiplied by `growth` from
/// `start`'s) and `bisections` bisections of `log w`. `start` must be within the budget.
pub fn cost_limited<P, S>(
    start: &EnsemblePlan<P>,
    budget: f64,
    solver: &S,
    options: &DesignOptions,
) -> Result<EnsemblePlan<P>, RangeError>
where
    P: Plant + Clone,
    S: BvpSolver<Error = crate::error::Error>,
{
    if !(budget >= start.cost && budget.is_finite()) {
        return Err(RangeError::InvalidOption {
            name: "effort budget (must be at least the start plan's effort)",
            value: budget,
        });
    }
    let mut low = start.clone();
    let mut high = None;
    while high.is_none() {
        let w = tried_weight(&low) * options.growth;
        if w > options.max_weight {
            return Ok(low);
        }
        let plan = low.with_weight(w, solver, &options.ensemble)?;
        if plan.cost <= budget {
            low = plan;
        } else {
            high = Some(w);
        }
    }
    let mut w_hi = high.unwrap_or(f64::INFINITY);
    for _ in 0..options.bisections {
        let w = (tried_weight(&low) * w_hi).sqrt();
        let plan = low.with_weight(w, solver, &options.ensemble)?;
        if plan.cost <= budget {
            low = plan;
        } else {
            w_hi = w;
        }
    }
    Ok(low)
}
