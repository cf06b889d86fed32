//! The robust terminal conditions after a final stick, generated from the plant.
//!
//! A plan that ends by sticking (the slip velocity reaches `w = 0` with the drive inside the
//! stiction band) crosses the guard `g = w = 0` from the sliding field `f⁻` (`F = s Fc`) to the
//! stuck field `f⁺` (`F = F_h`). A perturbed plant arrives a little earlier or later, so its
//! sensitivities cross the saltation matrix ([`crate::hybrid::saltation`])
//!
//! ```text
//! Ξ = I + (f⁺ − f⁻) e_wᵀ / f⁻_w,      S⁺ = Ξ S⁻ ,
//! ```
//!
//! and the robust condition is `S⁺ = 0`, that is `Ξ S⁻ = 0`, not `S⁻ = 0`. For dynamics affine
//! in the friction force, `f⁺ − f⁻ = (F_h − s Fc) b` and `f⁻_w = (s Fc − F_h) b_w` with
//! `b = ∂f/∂F`, so `Ξ = I − b e_wᵀ / b_w` does not depend on the control before the stick: `Ξ`
//! is a projector of rank `n − 1` that annihilates `b` (the stick absorbs a sensitivity along
//! the direction in which the friction acts, by moving the arrival time). The conditions are the
//! `n − 1` independent rows of `Ξ` ([`independent_rows`]). The fields are evaluated at the final
//! state with the control `u⁻` before the stick on both sides; this assumes that the stuck field
//! at the rest state does not depend on the control (true of both built-in plants, where the
//! stuck body is at rest and the rest of the mechanism does not feel `u`).
//!
//! Some plans must leave more free: the flexible link's robust plan with `Ξ S⁻ = 0` reverses
//! inside the stiction band, so its rest position `S_θm` is left free
//! ([`FreeDirection`]); the conditions become the part of the row space of `Ξ` orthogonal to
//! each free direction `d`, `(I − v vᵀ/vᵀv) A` with `v = A d`.

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

use crate::friction::{FrictionModel, FrictionPlant, WithFriction};
use crate::hybrid::saltation::{EventJacobians, independent_rows};
use crate::plant::Plant;

use super::{ArcMode, FrictionPlanError};

/// A direction of `S(tf)` that a robust plan leaves free, with the reason.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FreeDirection {
    /// The direction in the plant's state space (length `n`).
    pub direction: Vec<f64>,
    /// Why it is free.
    pub reason: String,
}

/// The generated after-stick conditions of a robust plan.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AfterStick {
    /// The saltation matrix `Ξ` of the final stick (`n × n`, row-major).
    pub saltation: Vec<Vec<f64>>,
    /// The conditions `A S⁻ = 0` imposed per desensitized parameter (`r × n`, row-major).
    pub conditions: Vec<Vec<f64>>,
    /// The directions of `S⁻` left free: the one the stick absorbs, then the requested ones.
    pub free: Vec<FreeDirection>,
    /// The conditions generated from `Ξ` and the free directions, before
    /// [`AfterStick::restricted_to`] dropped the redundant ones (`r₀ × n`).
    pub generated: Vec<Vec<f64>>,
    /// Combinations `c` with `cᵀ S(tf⁻) ≡ 0` on every plan of the arc structure (the complement
    /// of the reachable subspace of the sensitivities, [`reachable_sensitivities`]); the
    /// generated conditions in their span are redundant and dropped (`(n − d) × n`).
    pub invariants: Vec<Vec<f64>>,
}

impl AfterStick {
    /// The condition matrix `A`.
    pub fn matrix(&self) -> DMatrix<f64> {
        matrix_of(&self.conditions)
    }

    /// The conditions restricted to the reachable subspace spanned by the columns of `basis`
    /// (`n × d`): `A S = 0` for `S = B c` asks only `rank(A B)` independent conditions; the
    /// imposed conditions become `U_ρᵀ A₀` (`A₀ B = U Σ Vᵀ`, `ρ = rank(A₀ B)`), equivalent to
    /// `A₀ S = 0` on the subspace and independent. The complement of the subspace is recorded
    /// in [`AfterStick::invariants`].
    pub fn restricted_to(&self, basis: &DMatrix<f64>) -> Result<AfterStick, FrictionPlanError> {
        let a0 = matrix_of(&self.generated);
        let n = a0.ncols();
        if basis.nrows() != n {
            return Err(FrictionPlanError::InvalidTask {
                what: "the reachable subspace has the wrong dimension",
            });
        }
        let mut out = self.clone();
        out.conditions = self.generated.clone();
        out.invariants = rows(&left_null_space(basis, n));
        if basis.ncols() == 0 || basis.ncols() == n {
            return Ok(out);
        }
        let c = &a0 * basis;
        let svd = c.clone().svd(true, false);
        let sigma_max = svd.singular_values.iter().copied().fold(0.0, f64::max);
        let Some(u) = svd.u else {
            return Ok(out);
        };
        let keep: Vec<usize> = (0..svd.singular_values.len())
            .filter(|&i| sigma_max > 0.0 && svd.singular_values[i] > 1e-8 * sigma_max)
            .collect();
        if keep.is_empty() {
            return Err(FrictionPlanError::InvalidTask {
                what: "no after-stick condition acts on the reachable sensitivities",
            });
        }
        if keep.len() < a0.nrows() {
            let ut = DMatrix::from_fn(keep.len(), a0.nrows(), |r, i| u[(i, keep[r])]);
            out.conditions = rows(&independent_rows(&(ut * &a0), 1e-10));
        }
        Ok(out)
    }
}

fn matrix_of(rows: &[Vec<f64>]) -> DMatrix<f64> {
    let r = rows.len();
    let n = rows.first().map_or(0, Vec::len);
    DMatrix::from_fn(r, n, |i, j| rows[i][j])
}

/// An orthonormal basis (rows) of the vectors orthogonal to the columns of `basis`.
fn left_null_space(basis: &DMatrix<f64>, n: usize) -> DMatrix<f64> {
    if basis.ncols() == 0 {
        return DMatrix::identity(n, n);
    }
    let full = basis.clone().svd(true, false);
    let Some(u) = full.u else {
        return DMatrix::zeros(0, n);
    };
    // `u` is n × min(n, d): complete it to n columns through the projector.
    let d = full.singular_values.iter().filter(|&&s| s > 1e-10).count();
    if d >= n {
        return DMatrix::zeros(0, n);
    }
    let ud = u.columns(0, d).into_owned();
    let proj = DMatrix::identity(n, n) - &ud * ud.transpose();
    independent_rows(&proj, 1e-8)
}

fn rows(m: &DMatrix<f64>) -> Vec<Vec<f64>> {
    (0..m.nrows())
        .map(|i| m.row(i).iter().copied().collect())
        .collect()
}

/// The after-stick conditions of `plant` arriving at the rest state `xf` with the control `u`
/// while sliding with direction `sign`, leaving `free` directions of `S⁻` free as well.
pub fn after_stick_conditions<P: FrictionPlant + Clone>(
    plant: &P,
    xf: &[f64],
    u: &[f64],
    sign: f64,
    free: &[FreeDirection],
) -> Result<AfterStick, FrictionPlanError> {
    let n = plant.states();
    if xf.len() != n {
        return Err(FrictionPlanError::InvalidTask {
            what: "the final state has the wrong dimension",
        });
    }
    let p = plant.nominal_parameters();
    let field = |model: FrictionModel| -> Result<DVector<f64>, FrictionPlanError> {
        let mode = WithFriction::new(plant.clone(), model)?;
        let mut dx = vec![0.0; n];
        mode.dynamics(0.0, xf, u, &p, &mut dx);
        Ok(DVector::from_vec(dx))
    };
    let w = plant.slip_velocity();
    let jac = EventJacobians {
        field_before: field(FrictionModel::Sliding { sign })?,
        field_after: field(FrictionModel::Stuck)?,
        guard_state: DVector::from_fn(n, |i, _| if i == w { 1.0 } else { 0.0 }),
        guard_time: 0.0,
        reset_state: None,
    };
    let xi = jac.saltation_matrix()?;
    let mut a = independent_rows(&xi, 1e-10);
    // The direction the stick absorbs: the null space of Ξ (∝ ∂f/∂F).
    let absorbed = xi.clone().svd(false, true);
    let mut out_free = Vec::with_capacity(1 + free.len());
    if let Some(v_t) = absorbed.v_t {
        let k = (0..absorbed.singular_values.len())
            .min_by(|&i, &j| absorbed.singular_values[i].total_cmp(&absorbed.singular_values[j]));
        if let Some(k) = k {
            let mut d: Vec<f64> = v_t.row(k).iter().copied().collect();
            // Normalise so that the slip-velocity component is 1 where it is nonzero.
            let scale = if d[w].abs() > 1e-12 { d[w] } else { 1.0 };
            d.iter_mut().for_each(|v| *v /= scale);
            out_free.push(FreeDirection {
                direction: d,
                reason: "absorbed by the final stick: a perturbed plant sticks earlier or later \
                         instead (Ξ annihilates ∂f/∂F)"
                    .into(),
            });
        }
    }
    for f in free {
        if f.direction.len() != n {
            return Err(FrictionPlanError::InvalidTask {
                what: "a free direction has the wrong dimension",
            });
        }
        let d = DVector::from_column_slice(&f.direction);
        let v = &a * d;
        let vv = v.dot(&v);
        if vv > 0.0 {
            let proj = DMatrix::identity(a.nrows(), a.nrows()) - &v * v.transpose() / vv;
            a = independent_rows(&(proj * &a), 1e-10);
        }
        out_free.push(f.clone());
    }
    if a.nrows() == 0 {
        return Err(FrictionPlanError::InvalidTask {
            what: "the free directions leave no after-stick condition",
        });
    }
    Ok(AfterStick {
        saltation: rows(&xi),
        conditions: rows(&a),
        free: out_free,
        generated: rows(&a),
        invariants: Vec::new(),
    })
}

/// `b = ∂f/∂F`, the direction in which the friction force acts, at `(x, u)` and the nominal
/// parameters (the dynamics are affine in `F`).
pub fn friction_direction<P: FrictionPlant>(plant: &P, x: &[f64], u: &[f64]) -> DVector<f64> {
    let n = plant.states();
    let p = plant.nominal_parameters();
    let mut a = vec![0.0; n];
    let mut b = vec![0.0; n];
    plant.dynamics(0.0, x, u, &p, 0.0, &mut a);
    plant.dynamics(0.0, x, u, &p, 1.0, &mut b);
    DVector::from_fn(n, |i, _| b[i] - a[i])
}

/// True when the friction acts on the slip velocity alone at `(x, u)` (`∂f/∂F ∥ e_w`): then a
/// stick's saltation matrix is `I − e_w e_wᵀ`, a reset of `S_w` ([`super::stop_rules`]).
pub fn acts_on_slip_only<P: FrictionPlant>(plant: &P, x: &[f64], u: &[f64]) -> bool {
    let b = friction_direction(plant, x, u);
    let w = plant.slip_velocity();
    let bw = b[w].abs();
    bw > 0.0 && (0..b.len()).all(|i| i == w || b[i].abs() <= 1e-12 * bw)
}

/// One arc of a structure for [`reachable_sensitivities`]: its mode and samples `(x, u)` of a
/// trajectory (a guess is enough: only the span matters).
pub struct SampledArc {
    /// The mode.
    pub mode: ArcMode,
    /// Samples of the state and the control along the arc.
    pub samples: Vec<(Vec<f64>, Vec<f64>)>,
}

/// A basis (columns, orthonormal) of the subspace that the sensitivities `S = ∂x/∂η` of the
/// parameter with index `parameter` can reach at the end of a plan with the arcs `arcs`.
///
/// On each arc `S' = A S + g` with `A = ∂f/∂x` and `g = ∂f/∂η` of the arc's mode. Starting
/// from `S(0) = 0`, `S` stays in the smallest subspace that contains the previous arc's
/// subspace and every `g`, and is invariant under every `A` (sampled along the arc; both by
/// forward-mode AD); where a sliding arc stops, the stick maps it by its saltation matrix. For
/// a plant that is linear while it slides and whose friction does not depend on `η` (the cart:
/// `(M + m) X'' = u − Fc` for the centre of mass), this subspace is a proper one, and the
/// conditions on its complement are satisfied by every plan.
pub fn reachable_sensitivities<P: FrictionPlant + Clone>(
    plant: &P,
    parameter: usize,
    arcs: &[SampledArc],
) -> Result<DMatrix<f64>, FrictionPlanError> {
    use num_dual::Dual64;
    let n = plant.states();
    let w = plant.slip_velocity();
    let p = plant.nominal_parameters();
    if parameter >= p.len() {
        return Err(FrictionPlanError::InvalidTask {
            what: "the desensitized parameter is out of range",
        });
    }
    let mut basis: Vec<DVector<f64>> = Vec::new();
    let add = |basis: &mut Vec<DVector<f64>>, v: DVector<f64>, scale: f64| -> bool {
        let mut r = v;
        for _ in 0..2 {
            for b in basis.iter() {
                let c = b.dot(&r);
                r -= b * c;
            }
        }
        let norm = r.norm();
        if norm > 1e-9 * scale && basis.len() < r.len() {
            basis.push(r / norm);
            true
        } else {
            false
        }
    };
    let mut previous: Option<ArcMode> = None;
    for arc in arcs {
        if arc.mode == ArcMode::Stuck && previous.is_some_and(|m| m != ArcMode::Stuck) {
            // The stop: S⁺ = Ξ S⁻ with Ξ = I − b e_wᵀ / b_w.
            if let Some((x, u)) = arc.samples.first() {
                let b = friction_direction(plant, x, u);
                let old = std::mem::take(&mut basis);
                for v in old {
                    let moved = &v - &b * (v[w] / b[w]);
                    let s = v.norm();
                    add(&mut basis, moved, s);
                }
            }
        }
        previous = Some(arc.mode);
        let mode = WithFriction::new(plant.clone(), arc.mode.model())?;
        let mut jacobians = Vec::with_capacity(arc.samples.len());
        let mut scale: f64 = 0.0;
        for (x, u) in &arc.samples {
            let ud: Vec<Dual64> = u.iter().map(|&v| Dual64::from_re(v)).collect();
            let mut a = DMatrix::zeros(n, n);
            for j in 0..n {
                let xd: Vec<Dual64> = (0..n)
                    .map(|i| Dual64::new(x[i], if i == j { 1.0 } else { 0.0 }))
                    .collect();
                let pd: Vec<Dual64> = p.iter().map(|&v| Dual64::from_re(v)).collect();
                let mut dx = vec![Dual64::from_re(0.0); n];
                mode.dynamics(0.0, &xd, &ud, &pd, &mut dx);
                for i in 0..n {
                    a[(i, j)] = dx[i].eps;
                }
            }
            let xd: Vec<Dual64> = x.iter().map(|&v| Dual64::from_re(v)).collect();
            let pd: Vec<Dual64> = (0..p.len())
                .map(|i| Dual64::new(p[i], if i == parameter { 1.0 } else { 0.0 }))
                .collect();
            let mut dx = vec![Dual64::from_re(0.0); n];
            mode.dynamics(0.0, &xd, &ud, &pd, &mut dx);
            let g = DVector::from_fn(n, |i, _| dx[i].eps);
            scale = scale.max(g.norm()).max(a.norm());
            jacobians.push((a, g));
        }
        let scale = scale.max(f64::MIN_POSITIVE);
        for (_, g) in &jacobians {
            add(&mut basis, g.clone(), scale);
        }
        loop {
            let mut grew = false;
            for (a, _) in &jacobians {
                for k in 0..basis.len() {
                    let v = a * &basis[k];
                    grew |= add(&mut basis, v, scale);
                }
            }
            if !grew {
                break;
            }
        }
    }
    Ok(DMatrix::from_fn(n, basis.len(), |i, j| basis[j][i]))
}
