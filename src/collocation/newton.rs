//! The damped, affine-invariant Newton iteration on a fixed mesh (see the [module docs](super)):
//! the shared [`Newton`] of [`crate::nonlinear`] on the collocation system as a
//! [`FactoredSystem`] (its almost-block-diagonal LU, [`BlockLu`], factorised once for several
//! solves).

use super::system::*;
use super::*;
use crate::linalg::Factorization;
use crate::nonlinear::{FactoredSystem, Newton};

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

    /// The shared Newton with this solve's options: `σ` = [`CollocationOptions::armijo`], the
    /// backtracks and deadline of the options, Jacobian reuse below [`MAX_CONTRACTION`], step
    /// tolerance [`NEWTON_STEP_TOLERANCE`]. The step length is bounded by the backtracks alone
    /// (`0.25^61` at most is far above `min_step`).
    fn newton_solver(&self) -> Result<Newton, CollocationError> {
        let o = self.options;
        let built = Newton::new()
            .with_armijo(o.armijo)
            .and_then(|n| n.with_max_backtracks(o.max_backtracks))
            .and_then(|n| n.with_min_step(f64::MIN_POSITIVE))
            .and_then(|n| n.with_jacobian_reuse(Some(MAX_CONTRACTION)))
            .and_then(|n| n.with_step_tolerance(NEWTON_STEP_TOLERANCE));
        built
            .map(|n| n.with_deadline(o.deadline))
            .map_err(|e| CollocationError::InvalidOption {
                name: "newton",
                reason: e.to_string(),
            })
    }

    /// Damped Newton on the current mesh from the current iterate (which must be evaluated).
    pub(super) fn newton(&mut self) -> Result<(NewtonStatus, u64), CollocationError> {
        self.log.clear();
        let solver = self.newton_solver()?;
        let max_iterations = self.options.max_newton_iterations;
        let outcome = solver.solve_factored(self, max_iterations)?;
        self.log = outcome.log;
        let status = match outcome.termination {
            Termination::Converged => NewtonStatus::Converged,
            Termination::MaxIterations => NewtonStatus::MaxIterations,
            Termination::TimeLimit => NewtonStatus::TimeLimit,
            _ => NewtonStatus::Stalled,
        };
        Ok((status, outcome.iterations))
    }
}

impl<P: Plant> FactoredSystem for CollocationSystem<'_, P> {
    type Error = CollocationError;

    fn unknowns(&self) -> &[f64] {
        &self.current.y
    }

    fn residual(&self) -> &[f64] {
        &self.current.residual
    }

    fn converged(&self) -> bool {
        self.meets_newton_tolerance(&self.current)
    }

    fn factor(&mut self, fresh: bool) -> Result<bool, CollocationError> {
        self.assemble_and_factor(fresh)
    }

    fn solve_in_place(&mut self, rhs: &mut [f64]) -> Result<(), CollocationError> {
        Ok(self.lu.solve_in_place(rhs)?)
    }

    fn evaluate_trial(&mut self, alpha: f64, step: &[f64]) -> bool {
        for ((yt, y), s) in self.trial.y.iter_mut().zip(&self.current.y).zip(step) {
            *yt = y + alpha * s;
        }
        Self::evaluate(
            self.problem,
            &self.t,
            &self.h,
            &mut self.trial,
            &mut self.bc,
            &mut self.work,
            &[],
            &[],
        )
        .is_ok()
    }

    fn trial_residual(&self) -> &[f64] {
        &self.trial.residual
    }

    fn accept_trial(&mut self) {
        std::mem::swap(&mut self.current, &mut self.trial);
        self.work.newton_iterations += 1;
    }

    fn singular_step(&self) -> CollocationError {
        CollocationError::SingularJacobian {
            mesh_nodes: self.nodes(),
            column: 0,
            size: self.size(),
        }
    }
}
