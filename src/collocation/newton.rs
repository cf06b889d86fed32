//! The damped, affine-invariant Newton iteration on a fixed mesh (see the [module docs](super)).

use super::system::*;
use super::*;
use crate::linalg::Factorization;

impl<P: Plant> CollocationSystem<'_, P> {
    /// The Newton tolerances at an iterate.
    pub(super) fn meets_newton_tolerance(&self, it: &Iterate) -> bool {
        let (d, half) = (self.d, self.half);
        let n = self.size();
        let bc_tol = self.options.effective_boundary_tolerance();
        // Written with `all(… < …)` so that NaN fails.
        if !it.residual[..half]
            .iter()
            .chain(&it.residual[n - half..])
            .all(|v| v.abs() < bc_tol)
        {
            return false;
        }
        let scale = 2.0 / 3.0 * NEWTON_RESIDUAL_FRACTION * self.options.tolerance;
        for (i, &hi) in self.h.iter().enumerate() {
            let tol = scale * hi;
            let row = &it.residual[half + i * d..half + (i + 1) * d];
            let fm = &it.f_mid[i * d..(i + 1) * d];
            if !row
                .iter()
                .zip(fm)
                .all(|(r, f)| r.abs() < tol * (1.0 + f.abs()))
            {
                return false;
            }
        }
        true
    }

    /// Damped Newton on the current mesh from the current iterate (which must be evaluated).
    pub(super) fn newton(&mut self) -> Result<(NewtonStatus, u64), CollocationError> {
        self.log.clear();
        if self.meets_newton_tolerance(&self.current) {
            return Ok((NewtonStatus::Converged, 0));
        }
        let sigma = self.options.armijo;
        let mut iterations = 0;
        // `factorised`: the LU belongs to this mesh; `fresh`: its G_y were evaluated at the
        // current iterate; `have_step`: `step` holds the correction at the current iterate.
        let (mut factorised, mut fresh, mut want_fresh, mut have_step) =
            (false, false, false, false);
        let mut cost = 0.0;
        while iterations < self.options.max_newton_iterations {
            if crate::nonlinear::expired(self.options.deadline) {
                return Ok((NewtonStatus::TimeLimit, iterations));
            }
            if !have_step {
                if !factorised || want_fresh {
                    fresh = self.assemble_and_factor(want_fresh)?;
                    factorised = true;
                    want_fresh = false;
                }
                for (s, r) in self.step.iter_mut().zip(&self.current.residual) {
                    *s = -r;
                }
                self.lu.solve_in_place(&mut self.step)?;
                cost = dot(&self.step, &self.step);
                if !cost.is_finite() {
                    return Err(CollocationError::SingularJacobian {
                        mesh_nodes: self.nodes(),
                        column: 0,
                        size: self.size(),
                    });
                }
                have_step = true;
            }
            let mut alpha = 1.0_f64;
            let mut accepted = None;
            for _ in 0..=self.options.max_backtracks {
                for ((yt, y), s) in self.trial.y.iter_mut().zip(&self.current.y).zip(&self.step) {
                    *yt = y + alpha * s;
                }
                let ok = Self::evaluate(
                    self.problem,
                    &self.t,
                    &self.h,
                    &mut self.trial,
                    &mut self.bc,
                    &mut self.work,
                    &[],
                    &[],
                )
                .is_ok();
                if !ok {
                    alpha *= 0.25;
                    continue;
                }
                for (s, r) in self.step_trial.iter_mut().zip(&self.trial.residual) {
                    *s = -r;
                }
                self.lu.solve_in_place(&mut self.step_trial)?;
                let cost_trial = dot(&self.step_trial, &self.step_trial);
                if cost_trial.is_finite() && cost_trial < (1.0 - 2.0 * alpha * sigma) * cost {
                    accepted = Some(cost_trial);
                    break;
                }
                alpha *= 0.5;
            }
            let Some(cost_trial) = accepted else {
                if !fresh {
                    // The Jacobian is not the current one: evaluate it afresh and retry.
                    want_fresh = true;
                    have_step = false;
                    continue;
                }
                return Ok((NewtonStatus::Stalled, iterations));
            };
            std::mem::swap(&mut self.current, &mut self.trial);
            iterations += 1;
            self.work.newton_iterations += 1;
            self.log.push(IterationRecord {
                iteration: iterations,
                residual_norm: max_abs(&self.current.residual),
                step_length: alpha,
                step_norm: alpha * cost.sqrt(),
                damping: None,
            });
            let full = alpha == 1.0;
            let tiny_step = full
                && self
                    .step_trial
                    .iter()
                    .zip(&self.current.y)
                    .all(|(s, y)| s.abs() <= NEWTON_STEP_TOLERANCE * (1.0 + y.abs()));
            if tiny_step || self.meets_newton_tolerance(&self.current) {
                return Ok((NewtonStatus::Converged, iterations));
            }
            let contraction = (cost_trial / cost).sqrt();
            if full && contraction <= MAX_CONTRACTION {
                // Simplified Newton: keep the factorisation; the next step is already solved.
                std::mem::swap(&mut self.step, &mut self.step_trial);
                cost = cost_trial;
                fresh = false;
            } else {
                want_fresh = true;
                have_step = false;
            }
        }
        Ok((NewtonStatus::MaxIterations, iterations))
    }
}
