//! [`Newton`] on a system that assembles, factorises and solves its own Newton matrix: the
//! [`FactoredSystem`] hook and [`Newton::solve_factored`].
//!
//! The argmin iteration of [`Newton`] receives a dense `J` and hands it to a [`LinearSolve`],
//! which factorises it at every call. A structured system (almost block diagonal, banded) is
//! better served by a factor/solve split: the system keeps the factorisation of
//! `J` in its own storage ([`crate::linalg::Factorization`]), and one factorisation serves
//! several solves. [`Newton::solve_factored`] drives such a system with the options of the same
//! [`Newton`] ([`Newton::with_armijo`], [`Newton::with_max_backtracks`],
//! [`Newton::with_min_step`], [`Newton::with_deadline`], [`Newton::with_jacobian_reuse`],
//! [`Newton::with_step_tolerance`]).
//!
//! # Damping: the natural monotonicity test
//!
//! With `Δ = -J⁻¹r(x)` the step is accepted with length `α` when the simplified correction at
//! the trial point is small enough (Deuflhard's natural level function, the rule of scipy's
//! `solve_bvp`),
//!
//! ```text
//! ‖J⁻¹ r(x + αΔ)‖₂² < (1 - 2ασ) ‖Δ‖₂²,      σ = the Armijo option,
//! ```
//!
//! else `α` is halved, and quartered when the trial point cannot be evaluated
//! ([`FactoredSystem::evaluate_trial`] returns `false`). The test is affine invariant: a
//! scaling of the residual rows does not change it. When no `α` passes within
//! `max_backtracks` reductions (or `α` drops below `min_step`) with a kept, older
//! factorisation, `J` is evaluated afresh at the current iterate and the step is retried; with a
//! fresh one the run ends with [`Termination::LineSearchFailed`].
//!
//! # Jacobian reuse (simplified Newton)
//!
//! With [`Newton::with_jacobian_reuse`]`(Some(κ))`, after a full step (`α = 1`) whose
//! contraction `‖Δ̄‖/‖Δ‖ ≤ κ`, the factorisation is kept and the simplified correction `Δ̄` is
//! the next step (as in `BVP_SOLVER` and `solve_bvp`); after a damped or poorly contracting step
//! the matrix is assembled afresh ([`FactoredSystem::factor`]`(true)`). Without reuse it is
//! assembled afresh after every step.
//!
//! # Termination
//!
//! * [`Termination::Converged`]: the system's own test [`FactoredSystem::converged`] holds
//!   (checked before the first iteration and after each step), or a full step is below the step
//!   tolerance `τ` ([`Newton::with_step_tolerance`]): `|Δ̄_k| ≤ τ(1 + |x_k|)` component-wise
//!   (the discrete solution is found to rounding error).
//! * [`Termination::MaxIterations`]: `max_iterations` steps were accepted.
//! * [`Termination::LineSearchFailed`]: see above.
//! * [`Termination::TimeLimit`]: the deadline passed (checked before every iteration).
//!
//! A non-finite Newton step is the system's error [`FactoredSystem::singular_step`].

use super::*;

/// A square system `r(x) = 0` that holds its current iterate `x`, a trial iterate, and the
/// factorisation of its Newton matrix `J ≈ ∂r/∂x` (see the [module docs](self)).
pub trait FactoredSystem {
    /// The system's error.
    type Error;

    /// The current iterate `x`.
    fn unknowns(&self) -> &[f64];

    /// `r(x)` at the current iterate (it must be evaluated).
    fn residual(&self) -> &[f64];

    /// The system's convergence test at the current iterate.
    fn converged(&self) -> bool;

    /// Assembles and factorises `J`: with the derivatives evaluated afresh at the current
    /// iterate if `fresh`, otherwise the system may reuse older ones. Returns whether `J` is
    /// fresh (evaluated at the current iterate).
    fn factor(&mut self, fresh: bool) -> Result<bool, Self::Error>;

    /// `rhs ← J⁻¹ rhs` with the current factorisation.
    fn solve_in_place(&mut self, rhs: &mut [f64]) -> Result<(), Self::Error>;

    /// Sets the trial iterate to `x + α·step` and evaluates its residual; `false` when the
    /// point cannot be evaluated (the step is then shortened).
    fn evaluate_trial(&mut self, alpha: f64, step: &[f64]) -> bool;

    /// `r` at the trial iterate (after [`FactoredSystem::evaluate_trial`] returned `true`).
    fn trial_residual(&self) -> &[f64];

    /// Makes the trial iterate the current one.
    fn accept_trial(&mut self);

    /// The error for a non-finite Newton step (a numerically singular `J`).
    fn singular_step(&self) -> Self::Error;
}

/// The result of [`Newton::solve_factored`] that did not fail: the system holds the last
/// iterate.
#[derive(Clone, Debug, PartialEq)]
pub struct FactoredOutcome {
    /// Why the iteration stopped: `Converged`, `MaxIterations`, `LineSearchFailed` or
    /// `TimeLimit`.
    pub termination: Termination,
    /// Accepted steps.
    pub iterations: u64,
    /// One record per accepted step.
    pub log: Vec<IterationRecord>,
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn max_abs(v: &[f64]) -> f64 {
    v.iter().fold(0.0_f64, |a, x| a.max(x.abs()))
}

impl<L> Newton<L> {
    /// Keeps the factorisation after a full step whose contraction `‖Δ̄‖/‖Δ‖` is at most
    /// `max_contraction` (in `(0, 1)`), for [`Newton::solve_factored`]; `None` (the default)
    /// assembles `J` afresh after every step.
    pub fn with_jacobian_reuse(
        mut self,
        max_contraction: Option<f64>,
    ) -> Result<Self, NonlinearError> {
        if let Some(k) = max_contraction
            && !(k > 0.0 && k < 1.0)
        {
            return Err(invalid("jacobian_reuse", k, "must be in (0, 1)"));
        }
        self.max_contraction = max_contraction;
        Ok(self)
    }

    /// Step tolerance `τ` of [`Newton::solve_factored`]: a full step with
    /// `|Δ̄| ≤ τ(1 + |x|)` component-wise ends the iteration as converged. Finite, `≥ 0`;
    /// `0` (the default) turns the test off.
    pub fn with_step_tolerance(mut self, tolerance: f64) -> Result<Self, NonlinearError> {
        if !(tolerance.is_finite() && tolerance >= 0.0) {
            return Err(invalid(
                "step_tolerance",
                tolerance,
                "must be finite and non-negative",
            ));
        }
        self.step_tolerance = tolerance;
        Ok(self)
    }

    /// Damped Newton on a [`FactoredSystem`] from its current iterate (which must be
    /// evaluated), for at most `max_iterations` accepted steps (see the
    /// [module docs](crate::nonlinear::factored)).
    pub fn solve_factored<S: FactoredSystem>(
        &self,
        system: &mut S,
        max_iterations: u64,
    ) -> Result<FactoredOutcome, S::Error> {
        let mut log = Vec::new();
        let done = |termination, iterations, log| FactoredOutcome {
            termination,
            iterations,
            log,
        };
        if system.converged() {
            return Ok(done(Termination::Converged, 0, log));
        }
        let n = system.unknowns().len();
        let (mut step, mut step_trial) = (vec![0.0; n], vec![0.0; n]);
        let sigma = self.armijo;
        let mut iterations = 0;
        // `factorised`: a factorisation exists; `fresh`: it was evaluated at the current
        // iterate; `have_step`: `step` holds the correction at the current iterate.
        let (mut factorised, mut fresh, mut want_fresh, mut have_step) =
            (false, false, false, false);
        let mut cost = 0.0;
        while iterations < max_iterations {
            if expired(self.deadline) {
                return Ok(done(Termination::TimeLimit, iterations, log));
            }
            if !have_step {
                if !factorised || want_fresh {
                    fresh = system.factor(want_fresh)?;
                    factorised = true;
                    want_fresh = false;
                }
                for (s, r) in step.iter_mut().zip(system.residual()) {
                    *s = -r;
                }
                system.solve_in_place(&mut step)?;
                cost = dot(&step, &step);
                if !cost.is_finite() {
                    return Err(system.singular_step());
                }
                have_step = true;
            }
            let mut alpha = 1.0_f64;
            let mut accepted = None;
            for _ in 0..=self.max_backtracks {
                if alpha < self.min_step {
                    break;
                }
                if !system.evaluate_trial(alpha, &step) {
                    alpha *= 0.25;
                    continue;
                }
                for (s, r) in step_trial.iter_mut().zip(system.trial_residual()) {
                    *s = -r;
                }
                system.solve_in_place(&mut step_trial)?;
                let cost_trial = dot(&step_trial, &step_trial);
                if cost_trial.is_finite() && cost_trial < (1.0 - 2.0 * alpha * sigma) * cost {
                    accepted = Some(cost_trial);
                    break;
                }
                alpha *= 0.5;
            }
            let Some(cost_trial) = accepted else {
                if !fresh {
                    // The matrix is not the current one: assemble it afresh and retry.
                    want_fresh = true;
                    have_step = false;
                    continue;
                }
                return Ok(done(Termination::LineSearchFailed, iterations, log));
            };
            system.accept_trial();
            iterations += 1;
            log.push(IterationRecord {
                iteration: iterations,
                residual_norm: max_abs(system.residual()),
                step_length: alpha,
                step_norm: alpha * cost.sqrt(),
                damping: None,
            });
            let full = alpha == 1.0;
            let tau = self.step_tolerance;
            let tiny_step = full
                && tau > 0.0
                && step_trial
                    .iter()
                    .zip(system.unknowns())
                    .all(|(s, y)| s.abs() <= tau * (1.0 + y.abs()));
            if tiny_step || system.converged() {
                return Ok(done(Termination::Converged, iterations, log));
            }
            let contraction = (cost_trial / cost).sqrt();
            match self.max_contraction {
                Some(kappa) if full && contraction <= kappa => {
                    // Simplified Newton: keep the factorisation; the next step is solved.
                    std::mem::swap(&mut step, &mut step_trial);
                    cost = cost_trial;
                    fresh = false;
                }
                _ => {
                    want_fresh = true;
                    have_step = false;
                }
            }
        }
        Ok(done(Termination::MaxIterations, iterations, log))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `r_i(x) = x_i² − a_i` with a diagonal Newton matrix `2x_i`, counting factorisations.
    struct Squares {
        a: Vec<f64>,
        x: Vec<f64>,
        r: Vec<f64>,
        trial_x: Vec<f64>,
        trial_r: Vec<f64>,
        diagonal: Vec<f64>,
        factorisations: usize,
    }

    impl Squares {
        fn new(a: Vec<f64>, x: Vec<f64>) -> Self {
            let r = x.iter().zip(&a).map(|(x, a)| x * x - a).collect();
            let n = x.len();
            Squares {
                a,
                x,
                r,
                trial_x: vec![0.0; n],
                trial_r: vec![0.0; n],
                diagonal: vec![0.0; n],
                factorisations: 0,
            }
        }
    }

    impl FactoredSystem for Squares {
        type Error = &'static str;
        fn unknowns(&self) -> &[f64] {
            &self.x
        }
        fn residual(&self) -> &[f64] {
            &self.r
        }
        fn converged(&self) -> bool {
            self.r.iter().all(|r| r.abs() < 1e-14)
        }
        fn factor(&mut self, _fresh: bool) -> Result<bool, &'static str> {
            self.factorisations += 1;
            for (d, x) in self.diagonal.iter_mut().zip(&self.x) {
                *d = 2.0 * x;
            }
            Ok(true)
        }
        fn solve_in_place(&mut self, rhs: &mut [f64]) -> Result<(), &'static str> {
            for (b, d) in rhs.iter_mut().zip(&self.diagonal) {
                *b /= d;
            }
            Ok(())
        }
        fn evaluate_trial(&mut self, alpha: f64, step: &[f64]) -> bool {
            for (i, &s) in step.iter().enumerate().take(self.x.len()) {
                self.trial_x[i] = self.x[i] + alpha * s;
                self.trial_r[i] = self.trial_x[i] * self.trial_x[i] - self.a[i];
            }
            true
        }
        fn trial_residual(&self) -> &[f64] {
            &self.trial_r
        }
        fn accept_trial(&mut self) {
            std::mem::swap(&mut self.x, &mut self.trial_x);
            std::mem::swap(&mut self.r, &mut self.trial_r);
        }
        fn singular_step(&self) -> &'static str {
            "singular"
        }
    }

    #[test]
    fn factored_newton_converges_and_reuses_the_factorisation() {
        let mut fresh_each_step = Squares::new(vec![2.0, 9.0], vec![1.0, 2.0]);
        let newton = Newton::new().with_armijo(0.2).unwrap();
        let out = newton.solve_factored(&mut fresh_each_step, 50).unwrap();
        assert_eq!(out.termination, Termination::Converged);
        approx::assert_relative_eq!(fresh_each_step.x[0], 2f64.sqrt(), max_relative = 1e-14);
        approx::assert_relative_eq!(fresh_each_step.x[1], 3.0, max_relative = 1e-14);
        assert_eq!(out.log.len() as u64, out.iterations);
        // Without reuse: one factorisation per step.
        assert_eq!(fresh_each_step.factorisations as u64, out.iterations);

        let mut reused = Squares::new(vec![2.0, 9.0], vec![1.3, 2.9]);
        let newton = newton.with_jacobian_reuse(Some(0.5)).unwrap();
        let out = newton.solve_factored(&mut reused, 50).unwrap();
        assert_eq!(out.termination, Termination::Converged);
        approx::assert_relative_eq!(reused.x[1], 3.0, max_relative = 1e-14);
        // Close to the root every full step contracts: the first factorisation serves all.
        assert!(out.iterations > 1);
        assert_eq!(reused.factorisations, 1);
    }

    #[test]
    fn factored_newton_reports_limits_and_singular_steps() {
        let mut far = Squares::new(vec![2.0], vec![100.0]);
        let newton = Newton::new().with_armijo(0.2).unwrap();
        let out = newton.solve_factored(&mut far, 2).unwrap();
        assert_eq!(out.termination, Termination::MaxIterations);
        assert_eq!(out.iterations, 2);

        let mut singular = Squares::new(vec![2.0], vec![0.0]);
        assert_eq!(newton.solve_factored(&mut singular, 5), Err("singular"));

        assert!(Newton::new().with_jacobian_reuse(Some(1.5)).is_err());
        assert!(Newton::new().with_step_tolerance(-1.0).is_err());
    }
}
