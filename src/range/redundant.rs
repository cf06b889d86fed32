//! Structurally redundant terminal conditions: detect them, drop them, say which.
//!
//! Some sensitivity conditions hold for every control. A plant with a rigid-body mode (two
//! masses joined by a spring, the force on mass 1, `m₁ = m₂`) has `S_{x₁} + S_{x₂} ≡ 0` and
//! `S_{v₁} + S_{v₂} ≡ 0` for the stiffness: the momentum and the centre of mass do not depend
//! on it. The full condition `S(tf) = 0` is then rank-deficient, the shooting Jacobian is
//! singular at every point and Newton fails (`LineSearchFailed`).
//!
//! # Detection
//! Let `y₀ = [z(t0), λ(t0)]` and `Φ = ∂y(tf)/∂y₀` the single-shooting transition matrix
//! (the one-interval shooting Jacobian of [`crate::shooting::MultipleShooting::residual`]).
//! The directions left free by the initial conditions are the costates (and the states with a
//! free initial condition); the terminal condition `zᵢ(tf) = bᵢ` has the Jacobian row
//! `Φ[i, free]`. Rows are normalised and chosen greedily, in order (state conditions first,
//! then sensitivities in the augmented order), by modified Gram–Schmidt with
//! re-orthogonalisation: a row whose distance to the span of the rows kept before it is below
//! `tolerance` is dependent. This is QR with the given order instead of column pivoting, which
//! keeps the earliest conditions (the plant's own ones) and names the later ones as redundant.
//!
//! The test runs at two points: the nominal plan embedded in the augmented problem
//! (`S ≡ 0`, `λ_S ≡ 0`), and the same with every initial costate perturbed. A condition is
//! dropped only when it is dependent at both (structurally, not by accident of one point). The
//! dropped sensitivity conditions become free (`λ_S(tf) = 0`) through
//! [`Problem::set_sensitivity_conditions`]: since they are combinations of the kept ones, the
//! plan still has `S(tf) = 0` on them.
//!
//! Limits: the single-shooting Φ over the whole horizon must be computable (unstable costate
//! dynamics over long horizons make it ill-conditioned); linear conditions set by
//! [`Problem::set_sensitivity_linear`] are not seen through the public API and are not analysed.

use super::{RangeError, require_converged, solve_error};
use crate::error::Error;
use crate::plant::Plant;
use crate::problem::{Boundary, Problem};
use crate::robust::{RobustOptions, RobustPlan, ramp_from_nominal};
use crate::shooting::{Guess, MultipleShooting, Nodes, ShootingOptions};
use crate::solution::Solution;
use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

/// A terminal condition found redundant and dropped.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DroppedCondition {
    /// Index in the augmented state `z = [x, S₁, …, S_q]`.
    pub component: usize,
    /// Its name, `S[state/parameter]`.
    pub name: String,
    /// Its distance to the span of the kept rows at the two test points (normalised rows).
    pub distance: [f64; 2],
}

/// What [`reduce_redundant`] found.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RedundancyReport {
    /// Number of fixed terminal conditions analysed.
    pub conditions: usize,
    /// The rank found (conditions kept).
    pub rank: usize,
    /// The conditions dropped.
    pub dropped: Vec<DroppedCondition>,
    /// Conditions dependent at one test point only (kept).
    pub near_dependent: Vec<String>,
    /// The relative distance below which a row counts as dependent.
    pub tolerance: f64,
}

/// The name of augmented component `i` of `problem`.
fn component_name<P: Plant>(problem: &Problem<P>, i: usize) -> String {
    let states = problem.plant().state_names();
    let n = states.len();
    if i < n {
        return states[i].clone();
    }
    let params = problem.desensitized_names();
    let (j, k) = ((i - n) / n, (i - n) % n);
    format!("S[{}/{}]", states[k], params[j])
}

/// Distances of the normalised rows of `a` to the span of the earlier independent ones.
fn greedy_distances(a: &DMatrix<f64>, tolerance: f64) -> Vec<f64> {
    let mut basis: Vec<DVector<f64>> = Vec::new();
    let mut out = Vec::with_capacity(a.nrows());
    for r in 0..a.nrows() {
        let row = a.row(r).transpose();
        let norm = row.norm();
        if !(norm > 0.0 && norm.is_finite()) {
            out.push(0.0);
            continue;
        }
        let mut v = row / norm;
        for _ in 0..2 {
            for b in &basis {
                let c = b.dot(&v);
                v -= b * c;
            }
        }
        let d = v.norm();
        out.push(d);
        if d > tolerance {
            basis.push(v / d);
        }
    }
    out
}

/// The terminal-condition rows of the single-shooting Jacobian at `y0`, in the order of
/// `rows`, restricted to the free directions.
fn condition_jacobian<P: Plant>(
    problem: &Problem<P>,
    y0: &DVector<f64>,
    rows: &[usize],
) -> Result<DMatrix<f64>, RangeError> {
    let single = MultipleShooting {
        options: ShootingOptions {
            nodes: Nodes::Uniform(1),
            ..Default::default()
        },
    };
    let (_, jac) = single.residual(problem, y0, true)?;
    let Some(jac) = jac else {
        return Err(RangeError::DimensionMismatch {
            what: "single-shooting Jacobian",
            expected: y0.len(),
            found: 0,
        });
    };
    let nz = problem.dimension() / 2;
    let free: Vec<usize> = problem
        .initial_conditions()
        .iter()
        .enumerate()
        .map(|(i, b)| match b {
            Boundary::Fixed(_) => nz + i,
            Boundary::Free => i,
        })
        .collect();
    Ok(DMatrix::from_fn(rows.len(), free.len(), |r, c| {
        jac[(nz + rows[r], free[c])]
    }))
}

/// Finds the structurally redundant terminal conditions of the desensitized problem `robust`
/// at its converged nominal plan `nominal` (module docs), and returns the problem with the
/// redundant sensitivity conditions made free, and the report. `tolerance` is the relative
/// distance below which a normalised Jacobian row counts as dependent (1e-6 is a good value
/// for integrations at the default 1e-10).
pub fn reduce_redundant<P: Plant + Clone>(
    robust: &Problem<P>,
    nominal: &Solution,
    tolerance: f64,
) -> Result<(Problem<P>, RedundancyReport), RangeError> {
    if !(tolerance > 0.0 && tolerance < 1.0) {
        return Err(RangeError::InvalidOption {
            name: "redundancy tolerance",
            value: tolerance,
        });
    }
    let n = robust.system().states();
    let nz = robust.dimension() / 2;
    if nominal.augmented_states() != n {
        return Err(RangeError::DimensionMismatch {
            what: "nominal plan (states)",
            expected: n,
            found: nominal.augmented_states(),
        });
    }
    let rows: Vec<usize> = (0..nz)
        .filter(|&i| matches!(robust.terminal_conditions()[i], Boundary::Fixed(_)))
        .collect();
    let yn = nominal.evaluate(nominal.t0);
    let mut y0 = DVector::zeros(2 * nz);
    y0.rows_mut(0, n).copy_from(&yn.rows(0, n));
    y0.rows_mut(nz, n).copy_from(&yn.rows(n, n));
    let first = greedy_distances(&condition_jacobian(robust, &y0, &rows)?, tolerance);
    let mut y1 = y0.clone();
    for i in 0..nz {
        let sign = if i % 2 == 0 { 1.0 } else { -1.0 };
        y1[nz + i] += sign * 0.3 * (1.0 + y1[nz + i].abs()) * (1.0 + 0.1 * i as f64);
    }
    let second = greedy_distances(&condition_jacobian(robust, &y1, &rows)?, tolerance);
    let mut dropped = Vec::new();
    let mut near = Vec::new();
    let mut bad_states = Vec::new();
    for (r, &i) in rows.iter().enumerate() {
        let (a, b) = (first[r] <= tolerance, second[r] <= tolerance);
        if a && b {
            if i < n {
                bad_states.push(component_name(robust, i));
            } else {
                dropped.push(DroppedCondition {
                    component: i,
                    name: component_name(robust, i),
                    distance: [first[r], second[r]],
                });
            }
        } else if a || b {
            near.push(component_name(robust, i));
        }
    }
    if !bad_states.is_empty() {
        return Err(RangeError::DependentStateConditions { names: bad_states });
    }
    let mut reduced = robust.clone();
    if !dropped.is_empty() {
        let mut conditions = robust.terminal_conditions()[n..].to_vec();
        for d in &dropped {
            conditions[d.component - n] = Boundary::Free;
        }
        reduced.set_sensitivity_conditions(&conditions)?;
    }
    let report = RedundancyReport {
        conditions: rows.len(),
        rank: rows.len() - dropped.len(),
        dropped,
        near_dependent: near,
        tolerance,
    };
    Ok((reduced, report))
}

/// A robust plan of the reduced problem, with what was dropped.
#[derive(Clone, Debug)]
pub struct ReducedRobustPlan<P: Plant> {
    /// The problem with the redundant conditions free.
    pub problem: Problem<P>,
    /// What was dropped.
    pub report: RedundancyReport,
    /// The chain on the reduced problem.
    pub plan: RobustPlan,
}

/// [`crate::robust::solve_robust`] with the redundant conditions dropped first: the nominal
/// plan from the default guess, [`reduce_redundant`] at it (tolerance 1e-6), then the σ-ramp
/// on the reduced problem.
pub fn solve_robust_reduced<P: Plant + Clone>(
    robust: &Problem<P>,
    solver: &MultipleShooting,
    options: &RobustOptions,
) -> Result<ReducedRobustPlan<P>, RangeError> {
    let nominal = solver
        .solve(&robust.nominal(), &Guess::Default)
        .map_err(|e| solve_error("nominal solve")(Error::from(e)))?;
    let nominal = require_converged("nominal solve", nominal)?;
    let (problem, report) = reduce_redundant(robust, &nominal, 1e-6)?;
    let plan = ramp_from_nominal(&problem, nominal, solver, options)
        .map_err(solve_error("σ-ramp of the reduced problem"))?;
    Ok(ReducedRobustPlan {
        problem,
        report,
        plan,
    })
}
