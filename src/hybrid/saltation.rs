//! Saltation (jump) matrices: how sensitivities cross an event.
//!
//! At an event the flow leaves the smooth field `f⁻` when the guard `g(t, x, η)` reaches zero
//! at time `τ`, the state jumps by the reset `x⁺ = R(x⁻, η)`, and the flow continues on `f⁺`.
//! Differentiating `g(τ(η), x(τ(η); η), η) = 0` and `x⁺ = R(x(τ⁻; η), η)` gives, for the
//! parameter sensitivities `S = ∂x/∂η`,
//!
//! ```text
//! ∂τ/∂η = −(g_x S⁻ + g_η) / (g_x f⁻ + g_t),
//! S⁺    = R_x S⁻ + R_η + (f⁺ − R_x f⁻) ∂τ/∂η,
//! ```
//!
//! and for the state transition matrix (initial-state sensitivities, `g_η = R_η = 0`) the
//! saltation matrix
//!
//! ```text
//! Ξ = R_x + (f⁺ − R_x f⁻) g_x / (g_x f⁻ + g_t),    Φ⁺ = Ξ Φ⁻ .
//! ```
//!
//! The denominator `ġ = g_x f⁻ + g_t` is the guard's rate at the event; a grazing event
//! (`ġ = 0`) has no saltation matrix and is reported as [`SaltationError::Grazing`].
//!
//! After a final stick of a friction plant, `S⁺ = Ξ S⁻` and the robust condition `S⁺ = 0`
//! becomes the linear condition `Ξ S⁻ = 0` on the sensitivities *before* the event; `Ξ` is
//! singular there (the event absorbs the direction `f⁻`), so it asks fewer conditions than
//! `S⁻ = 0` ([`independent_rows`] extracts an independent set).

use nalgebra::{DMatrix, DVector};

/// Failures of the jump formulas.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum SaltationError {
    /// The guard's rate `ġ = g_x f⁻ + g_t` vanishes: the trajectory grazes the guard.
    #[error("grazing event: the guard's rate is {rate:e}, so the event time is not differentiable")]
    Grazing {
        /// The guard's rate at the event.
        rate: f64,
    },
    /// Inputs of inconsistent dimensions.
    #[error("saltation: {what} has dimension {found}, expected {expected}")]
    Dimension {
        /// Which input.
        what: &'static str,
        /// Expected dimension.
        expected: usize,
        /// Found dimension.
        found: usize,
    },
}

/// The local data of one event: the fields on both sides, the guard's derivatives and the
/// reset's Jacobian (`None` for the identity reset).
#[derive(Clone, Debug)]
pub struct EventJacobians {
    /// `f⁻`, the field before the event, at `x⁻`.
    pub field_before: DVector<f64>,
    /// `f⁺`, the field after the event, at `x⁺`.
    pub field_after: DVector<f64>,
    /// `g_x`, the guard's gradient in the state.
    pub guard_state: DVector<f64>,
    /// `g_t`, the guard's explicit time derivative (0 for autonomous guards).
    pub guard_time: f64,
    /// `R_x`, the reset's Jacobian; `None` means `R = identity`.
    pub reset_state: Option<DMatrix<f64>>,
}

impl EventJacobians {
    fn check(&self) -> Result<usize, SaltationError> {
        let n = self.field_before.len();
        let dims = [
            ("field_after", self.field_after.len()),
            ("guard_state", self.guard_state.len()),
        ];
        for (what, found) in dims {
            if found != n {
                return Err(SaltationError::Dimension {
                    what,
                    expected: n,
                    found,
                });
            }
        }
        if let Some(r) = &self.reset_state
            && (r.nrows() != n || r.ncols() != n)
        {
            return Err(SaltationError::Dimension {
                what: "reset_state",
                expected: n,
                found: r.nrows().max(r.ncols()),
            });
        }
        Ok(n)
    }

    /// `ġ = g_x f⁻ + g_t`.
    pub fn guard_rate(&self) -> f64 {
        self.guard_state.dot(&self.field_before) + self.guard_time
    }

    fn reset(&self, n: usize) -> DMatrix<f64> {
        self.reset_state
            .clone()
            .unwrap_or_else(|| DMatrix::identity(n, n))
    }

    /// The saltation matrix `Ξ = R_x + (f⁺ − R_x f⁻) g_xᵀ / ġ`.
    pub fn saltation_matrix(&self) -> Result<DMatrix<f64>, SaltationError> {
        let n = self.check()?;
        let rate = self.guard_rate();
        if !(rate.abs() > 0.0 && rate.is_finite()) {
            return Err(SaltationError::Grazing { rate });
        }
        let rx = self.reset(n);
        let jump = &self.field_after - &rx * &self.field_before;
        Ok(rx + jump * self.guard_state.transpose() / rate)
    }

    /// The sensitivities after the event and `∂τ/∂η`, from the sensitivities `S⁻` (`n × q`)
    /// before it, the guard's parameter derivatives `g_η` (length `q`, `None` for zero) and the
    /// reset's parameter Jacobian `R_η` (`n × q`, `None` for zero).
    pub fn jump_sensitivities(
        &self,
        before: &DMatrix<f64>,
        guard_parameters: Option<&DVector<f64>>,
        reset_parameters: Option<&DMatrix<f64>>,
    ) -> Result<(DMatrix<f64>, DVector<f64>), SaltationError> {
        let n = self.check()?;
        if before.nrows() != n {
            return Err(SaltationError::Dimension {
                what: "sensitivities before the event",
                expected: n,
                found: before.nrows(),
            });
        }
        let q = before.ncols();
        let rate = self.guard_rate();
        if !(rate.abs() > 0.0 && rate.is_finite()) {
            return Err(SaltationError::Grazing { rate });
        }
        let mut g_s = before.transpose() * &self.guard_state;
        if let Some(ge) = guard_parameters {
            if ge.len() != q {
                return Err(SaltationError::Dimension {
                    what: "guard_parameters",
                    expected: q,
                    found: ge.len(),
                });
            }
            g_s += ge;
        }
        let dtau = -g_s / rate;
        let rx = self.reset(n);
        let mut after = &rx * before;
        if let Some(re) = reset_parameters {
            if re.nrows() != n || re.ncols() != q {
                return Err(SaltationError::Dimension {
                    what: "reset_parameters",
                    expected: n,
                    found: re.nrows(),
                });
            }
            after += re;
        }
        let jump = &self.field_after - &rx * &self.field_before;
        after += jump * dtau.transpose();
        Ok((after, dtau))
    }
}

/// An independent set of rows of `a` that spans its row space: the rows of `Vᵀ` of the SVD
/// `a = U Σ Vᵀ` whose singular values exceed `tolerance · σ_max` (an orthonormal basis; the
/// conditions `a s = 0` and `basis s = 0` have the same solutions).
pub fn independent_rows(a: &DMatrix<f64>, tolerance: f64) -> DMatrix<f64> {
    let svd = a.clone().svd(false, true);
    let sigma_max = svd.singular_values.iter().copied().fold(0.0, f64::max);
    let Some(v_t) = svd.v_t else {
        return DMatrix::zeros(0, a.ncols());
    };
    let keep: Vec<usize> = (0..svd.singular_values.len())
        .filter(|&i| svd.singular_values[i] > tolerance * sigma_max && sigma_max > 0.0)
        .collect();
    DMatrix::from_fn(keep.len(), a.ncols(), |r, c| v_t[(keep[r], c)])
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A bouncing ball: x = [h, v], guard h = 0, reset v⁺ = −e v⁻, field [v, −g].
    fn ball(h0: f64, v0: f64, e: f64) -> (f64, [f64; 2]) {
        // First impact of h0 + v0 t − g t²/2 = 0.
        let g = 9.81;
        let tau = (v0 + (v0 * v0 + 2.0 * g * h0).sqrt()) / g;
        let v_minus = v0 - g * tau;
        // Evaluate the state a fixed time T after the start, past the impact.
        let t_end = tau + 0.05;
        let v_plus = -e * v_minus;
        let dt = t_end - tau;
        (t_end, [v_plus * dt - 0.5 * g * dt * dt, v_plus - g * dt])
    }

    #[test]
    fn saltation_matrix_of_a_bounce_matches_finite_differences() {
        let (g, e) = (9.81_f64, 0.8_f64);
        let (h0, v0) = (1.0_f64, 0.5_f64);
        let tau = (v0 + (v0 * v0 + 2.0 * g * h0).sqrt()) / g;
        let v_minus = v0 - g * tau;
        let jac = EventJacobians {
            field_before: DVector::from_vec(vec![v_minus, -g]),
            field_after: DVector::from_vec(vec![-e * v_minus, -g]),
            guard_state: DVector::from_vec(vec![1.0, 0.0]),
            guard_time: 0.0,
            reset_state: Some(DMatrix::from_row_slice(2, 2, &[1.0, 0.0, 0.0, -e])),
        };
        let xi = jac.saltation_matrix().expect("not grazing");
        // Φ = Φ_after · Ξ · Φ_before, with the flows of the field [v, −g] (Φ = [[1, t], [0, 1]]).
        let (t_end, _) = ball(h0, v0, e);
        let phi = |t: f64| DMatrix::from_row_slice(2, 2, &[1.0, t, 0.0, 1.0]);
        let total = phi(t_end - tau) * xi * phi(tau);
        let step = 1e-6;
        for j in 0..2 {
            let mut plus = [h0, v0];
            let mut minus = [h0, v0];
            plus[j] += step;
            minus[j] -= step;
            // Final state at the same t_end (recomputed impact).
            let end = |s: [f64; 2]| {
                let tau = (s[1] + (s[1] * s[1] + 2.0 * g * s[0]).sqrt()) / g;
                let vp = -e * (s[1] - g * tau);
                let dt = t_end - tau;
                [vp * dt - 0.5 * g * dt * dt, vp - g * dt]
            };
            let (a, b) = (end(plus), end(minus));
            for i in 0..2 {
                let fd = (a[i] - b[i]) / (2.0 * step);
                assert!(
                    (fd - total[(i, j)]).abs() < 1e-6,
                    "{i},{j}: {fd} vs {}",
                    total[(i, j)]
                );
            }
        }
        // Without the saltation term the answer is wrong.
        let naive = phi(t_end - tau) * jac.reset_state.clone().expect("set") * phi(tau);
        assert!((naive - total).amax() > 0.1);
    }

    #[test]
    fn grazing_is_an_error() {
        let jac = EventJacobians {
            field_before: DVector::from_vec(vec![0.0, 1.0]),
            field_after: DVector::from_vec(vec![0.0, 1.0]),
            guard_state: DVector::from_vec(vec![1.0, 0.0]),
            guard_time: 0.0,
            reset_state: None,
        };
        assert!(matches!(
            jac.saltation_matrix(),
            Err(SaltationError::Grazing { .. })
        ));
    }

    #[test]
    fn independent_rows_drop_dependent_conditions() {
        let a = DMatrix::from_row_slice(3, 3, &[1.0, 1.0, 0.0, 2.0, 2.0, 0.0, 0.0, 0.0, 1.0]);
        let basis = independent_rows(&a, 1e-12);
        assert_eq!(basis.nrows(), 2);
        // The null space is unchanged: [1, −1, 0] is annihilated by both.
        let s = DVector::from_vec(vec![1.0, -1.0, 0.0]);
        assert!((&basis * &s).amax() < 1e-14);
    }
}
