//! Levenberg–Marquardt with Nielsen's damping update (see the [module docs](super)).

use super::*;

/// Relative damping limit: LM stagnates when `μ > LM_MAX_DAMPING · max(1, max diag(JᵀJ))`.
pub const LM_MAX_DAMPING: f64 = 1e16;

/// Hard cap on step trials within one LM iteration (the damping limit normally ends it first).
const LM_MAX_TRIALS: u32 = 200;

/// Step trials on a Broyden-updated matrix before `J` is evaluated afresh.
const BROYDEN_TRIALS: u32 = 2;

/// Gain ratio below which a step does not earn a Broyden update (the model predicted it badly).
const BROYDEN_MIN_GAIN: f64 = 0.25;

/// Levenberg–Marquardt with Nielsen's damping update (see the module docs).
///
/// `LevenbergMarquardt::new().with_tolerance(1e-12)?.with_initial_damping(1e-3)?`.
#[derive(Clone, Debug)]
pub struct LevenbergMarquardt {
    tolerance: f64,
    initial_damping: f64,
    merit_tolerance: f64,
    scaled_damping: bool,
    mu: Option<f64>,
    nu: f64,
    dims: Option<(usize, usize)>,
    deadline: Option<Instant>,
    /// Most consecutive Broyden updates of `J` (0 = evaluate `J` at every iteration).
    broyden: u32,
    /// The updated matrix for the next iteration, and how many updates it carries.
    kept: Option<(DMatrix<f64>, u32)>,
}

impl LevenbergMarquardt {
    /// Default options: tolerance `1e-10`, initial damping `τ = 1e-3`.
    pub fn new() -> Self {
        let d = NonlinearOptions::default();
        LevenbergMarquardt {
            tolerance: d.tolerance,
            initial_damping: d.initial_damping,
            merit_tolerance: d.merit_tolerance,
            scaled_damping: d.scaled_damping,
            mu: None,
            nu: 2.0,
            dims: None,
            deadline: None,
            broyden: d.broyden_updates,
            kept: None,
        }
    }

    /// Convergence threshold on `‖r‖∞`: finite, `> 0`.
    pub fn with_tolerance(mut self, tolerance: f64) -> Result<Self, NonlinearError> {
        self.tolerance = check_tolerance(tolerance)?;
        Ok(self)
    }

    /// `τ` in `μ₀ = τ·max diag(JᵀJ)`: finite, `> 0`.
    pub fn with_initial_damping(mut self, tau: f64) -> Result<Self, NonlinearError> {
        self.initial_damping = check_initial_damping(tau)?;
        Ok(self)
    }

    /// Relative decrease of the merit below which an accepted step ends the run as
    /// [`Termination::Stagnated`] (see [`NonlinearOptions::merit_tolerance`]): finite, in
    /// `[0, 1)`, `0` to disable.
    pub fn with_merit_tolerance(mut self, tolerance: f64) -> Result<Self, NonlinearError> {
        self.merit_tolerance = check_merit_tolerance(tolerance)?;
        Ok(self)
    }

    /// Marquardt's scaled damping `(JᵀJ + μ D) h = −Jᵀr`, `D = I + diag(JᵀJ)`, with
    /// `μ₀ = τ`, instead of `μ I` (see [`NonlinearOptions::scaled_damping`]).
    pub fn with_scaled_damping(mut self, scaled: bool) -> Self {
        self.scaled_damping = scaled;
        self
    }

    /// Wall-clock deadline (see [`NonlinearOptions::deadline`]); `None` for no limit.
    pub fn with_deadline(mut self, deadline: Option<Instant>) -> Self {
        self.deadline = deadline;
        self
    }

    /// At most `updates` consecutive Broyden updates of `J` between evaluations (see
    /// [`NonlinearOptions::broyden_updates`]); 0 evaluates `J` at every iteration.
    pub fn with_broyden_updates(mut self, updates: u32) -> Self {
        self.broyden = updates;
        self
    }

    /// Convergence threshold on `‖r‖∞`.
    pub fn tolerance(&self) -> f64 {
        self.tolerance
    }
}

impl Default for LevenbergMarquardt {
    fn default() -> Self {
        Self::new()
    }
}

impl<O> Solver<O, NonlinearState> for LevenbergMarquardt
where
    O: ResidualSystem,
{
    fn name(&self) -> &str {
        "Levenberg-Marquardt (Nielsen damping)"
    }

    fn init(
        &mut self,
        problem: &mut Problem<O>,
        state: NonlinearState,
    ) -> Result<(NonlinearState, Option<KV>), ArgminError> {
        let (x, r) = initial_point(problem, &state)?;
        self.dims = Some((r.len(), x.len()));
        self.mu = None;
        self.nu = 2.0;
        self.kept = None;
        let kv = initial_kv(&r);
        let cost = merit(&r);
        Ok((state.residuals(r).cost(cost), Some(kv)))
    }

    fn next_iter(
        &mut self,
        problem: &mut Problem<O>,
        state: NonlinearState,
    ) -> Result<(NonlinearState, Option<KV>), ArgminError> {
        let deadline = self.deadline;
        with_deadline(deadline, state, |state| self.iterate(problem, state))
    }

    fn terminate(&mut self, state: &NonlinearState) -> TerminationStatus {
        status_with_deadline(state, self.tolerance, self.deadline)
    }
}

impl LevenbergMarquardt {
    /// One LM iteration from `state` (see [`Solver::next_iter`]).
    fn iterate<O: ResidualSystem>(
        &mut self,
        problem: &mut Problem<O>,
        state: NonlinearState,
    ) -> Result<(NonlinearState, Option<KV>), ArgminError> {
        let (iteration, dims @ (m, _), x, r) =
            iteration_start(&state, self.dims, "LevenbergMarquardt")?;

        let phi0 = merit(&r);
        let stagnated = |state: NonlinearState, mu: f64| {
            let kv = no_step_kv(&r, Some(mu));
            let state =
                state.terminate_with(TerminationReason::SolverExit(EXIT_STAGNATED.to_owned()));
            Ok((state, Some(kv)))
        };
        // A Broyden-updated matrix first; should it give no acceptable step (or a stationary
        // point of its model), `J` evaluated here and the iteration again.
        loop {
            let (j, updates) = match self.kept.take() {
                Some(kept) => kept,
                None => (eval_jacobian(problem, &x, dims, iteration)?, 0),
            };
            let fresh = updates == 0;
            let a = j.tr_mul(&j);
            let g = j.tr_mul(&r);
            if !(a.iter().all(|e| e.is_finite()) && all_finite(&g)) {
                if !fresh {
                    continue;
                }
                return Err(NonlinearError::NonFiniteJacobian { iteration }.into());
            }
            let a_max = max_diag(&a);
            let mut mu = match self.mu {
                Some(mu) => mu,
                None if self.scaled_damping => self.initial_damping,
                None if a_max > 0.0 => self.initial_damping * a_max,
                None => self.initial_damping,
            };
            let mu_cap = LM_MAX_DAMPING * a_max.max(1.0);

            if inf_norm(&g) == 0.0 {
                if !fresh {
                    continue;
                }
                self.mu = Some(mu);
                return stagnated(state, mu);
            }

            let x_norm = x.norm();
            let mut rejections: u32 = 0;
            let trials = if fresh { LM_MAX_TRIALS } else { BROYDEN_TRIALS };
            for trial in 0..trials {
                if !(mu.is_finite() && mu <= mu_cap) || (trial > 0 && expired(self.deadline)) {
                    break;
                }
                let step = if self.scaled_damping {
                    scaled_solve(&a, &g, mu)
                } else {
                    damped_solve(&a, &g, mu)
                };
                let Some(h) = step else {
                    mu *= self.nu;
                    self.nu *= 2.0;
                    rejections += 1;
                    continue;
                };
                let h_norm = h.norm();
                if h_norm <= f64::EPSILON * (x_norm + f64::EPSILON) {
                    break;
                }
                let xt = &x + &h;
                let rt = eval_residual(problem, &xt, Some(m), iteration)?;
                let damped = if self.scaled_damping {
                    h.component_mul(&a.diagonal().add_scalar(1.0)) * mu
                } else {
                    &h * mu
                };
                let predicted = 0.5 * h.dot(&(damped - &g));
                let rho = if usable(&rt) && predicted > 0.0 {
                    (phi0 - merit(&rt)) / predicted
                } else {
                    f64::NEG_INFINITY
                };
                if rho > 0.0 {
                    let residual_norm = inf_norm(&rt);
                    let used_mu = mu;
                    let t = 2.0 * rho - 1.0;
                    mu *= (1.0f64 / 3.0).max(1.0 - t * t * t);
                    self.nu = 2.0;
                    self.mu = Some(mu);
                    let cost = merit(&rt);
                    let kv = argmin::kv!(
                        "residual_norm" => residual_norm;
                        "merit" => cost;
                        "step_length" => 1.0;
                        "step_norm" => h_norm;
                        "damping" => used_mu;
                        "gain_ratio" => rho;
                        "rejections" => rejections;
                        "broyden" => !fresh;
                    );
                    // Broyden's update J ← J + (Δr − J h) hᵀ / hᵀh keeps the matrix for the
                    // next iteration, after a step its model predicted well.
                    self.kept = (updates < self.broyden && rho >= BROYDEN_MIN_GAIN)
                        .then(|| broyden_update(j, &h, &(&rt - &r)))
                        .filter(|jn| jn.iter().all(|e| e.is_finite()))
                        .map(|jn| (jn, updates + 1));
                    let mut state = state.param(xt).residuals(rt).cost(cost);
                    if phi0 - cost <= self.merit_tolerance * phi0 {
                        if fresh {
                            // A least-squares minimum: the merit no longer decreases.
                            state = state.terminate_with(TerminationReason::SolverExit(
                                EXIT_STAGNATED.to_owned(),
                            ));
                        } else {
                            // Only the updated model says so: ask the real `J` next.
                            self.kept = None;
                        }
                    }
                    return Ok((state, Some(kv)));
                }
                mu *= self.nu;
                self.nu *= 2.0;
                rejections += 1;
            }
            if !fresh {
                continue;
            }
            self.mu = Some(mu);
            return stagnated(state, mu);
        }
    }
}

/// Broyden's rank-one update `J + (y − J h) hᵀ / hᵀh` of `j` for the step `h` and the residual
/// change `y` (the secant condition `J⁺ h = y` with the least change in the Frobenius norm).
fn broyden_update(mut j: DMatrix<f64>, h: &DVector<f64>, y: &DVector<f64>) -> DMatrix<f64> {
    let hh = h.norm_squared();
    if !(hh > 0.0) {
        return j;
    }
    let defect = (y - &j * h) / hh;
    j.ger(1.0, &defect, h, 1.0);
    j
}
