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

use super::FrictionPlanError;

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
}

impl AfterStick {
    /// The condition matrix `A`.
    pub fn matrix(&self) -> DMatrix<f64> {
        let r = self.conditions.len();
        let n = self.conditions.first().map_or(0, Vec::len);
        DMatrix::from_fn(r, n, |i, j| self.conditions[i][j])
    }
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
    })
}
