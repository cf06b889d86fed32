//! Newton's method with line search or error-oriented damping (see the [module docs](super)).

use super::*;

/// Newton's method with backtracking Armijo line search (see the module docs).
///
/// Build it with validated options:
/// `Newton::new().with_tolerance(1e-12)?.with_max_backtracks(30)?.with_min_step(1e-10)?`.
/// Swap the linear solver with [`Newton::with_linear_solver`].
#[derive(Clone, Debug)]
pub struct Newton<L = DenseLinearSolve> {
    tolerance: f64,
    pub(super) max_backtracks: u32,
    pub(super) min_step: f64,
    pub(super) armijo: f64,
    line_search: bool,
    globalization: Globalization,
    correction_tolerance: f64,
    correction_converged: bool,
    divergence_factor: f64,
    pub(super) deadline: Option<Instant>,
    /// [`Newton::solve_factored`]: keep the factorisation below this contraction.
    pub(super) max_contraction: Option<f64>,
    /// [`Newton::solve_factored`]: the step tolerance (0 = off).
    pub(super) step_tolerance: f64,
    linear_solver: L,
    /// `(m, n)`, set by `init`.
    dims: Option<(usize, usize)>,
    initial_residual_norm: f64,
    /// Error-oriented damping memory: `(‖Δx_{k-1}‖, Δx̄_k, λ_{k-1})`.
    previous: Option<(f64, DVector<f64>, f64)>,
    /// The Newton matrix kept for the next iteration (Jacobian reuse, or the caller's
    /// [`Newton::with_initial_jacobian`] once `init` has checked its shape).
    kept: Option<Kept>,
    /// The caller's first Newton matrix, taken by `init`.
    initial_jacobian: Option<DMatrix<f64>>,
    /// The last Newton matrix used, for [`Newton::last_jacobian`].
    last_jacobian: Option<DMatrix<f64>>,
}

/// A Newton matrix kept from an earlier iterate, with the step it gives at the current one
/// when that is already solved (the simplified correction of the accepted step).
#[derive(Clone, Debug)]
struct Kept {
    j: DMatrix<f64>,
    step: Option<DVector<f64>>,
}

impl Newton<DenseLinearSolve> {
    /// Default options: tolerance `1e-10`, 40 backtracks, min step `1e-12`, Armijo `1e-4`,
    /// line search on, divergence factor `1e12`, [`DenseLinearSolve`].
    pub fn new() -> Self {
        let d = NonlinearOptions::default();
        Newton {
            tolerance: d.tolerance,
            max_backtracks: d.max_backtracks,
            min_step: d.min_step,
            armijo: d.armijo,
            line_search: d.line_search,
            globalization: d.globalization,
            correction_tolerance: d.correction_tolerance,
            correction_converged: false,
            divergence_factor: d.divergence_factor,
            deadline: None,
            max_contraction: None,
            step_tolerance: 0.0,
            linear_solver: DenseLinearSolve,
            dims: None,
            initial_residual_norm: f64::NAN,
            previous: None,
            kept: None,
            initial_jacobian: None,
            last_jacobian: None,
        }
    }
}

impl Default for Newton<DenseLinearSolve> {
    fn default() -> Self {
        Self::new()
    }
}

impl<L> Newton<L> {
    /// Convergence threshold on `‖r‖∞`: finite, `> 0`.
    pub fn with_tolerance(mut self, tolerance: f64) -> Result<Self, NonlinearError> {
        self.tolerance = check_tolerance(tolerance)?;
        Ok(self)
    }

    /// Maximum step reductions per line search: `≤ 1000`.
    pub fn with_max_backtracks(mut self, n: u32) -> Result<Self, NonlinearError> {
        self.max_backtracks = check_max_backtracks(n)?;
        Ok(self)
    }

    /// Smallest step length tried: in `(0, 1]`.
    pub fn with_min_step(mut self, alpha: f64) -> Result<Self, NonlinearError> {
        self.min_step = check_min_step(alpha)?;
        Ok(self)
    }

    /// Armijo sufficient-decrease constant `c₁`: in `(0, 1)`.
    pub fn with_armijo(mut self, c1: f64) -> Result<Self, NonlinearError> {
        self.armijo = check_armijo(c1)?;
        Ok(self)
    }

    /// Divergence factor (see module docs): finite, `> 1`.
    pub fn with_divergence_factor(mut self, factor: f64) -> Result<Self, NonlinearError> {
        self.divergence_factor = check_divergence_factor(factor)?;
        Ok(self)
    }

    /// `false` gives undamped Newton (full steps, no merit check).
    pub fn with_line_search(mut self, on: bool) -> Self {
        self.line_search = on;
        self
    }

    /// Relative correction tolerance of the error-oriented damping (see
    /// [`NonlinearOptions::correction_tolerance`]): finite, `≥ 0`.
    pub fn with_correction_tolerance(mut self, tolerance: f64) -> Result<Self, NonlinearError> {
        if !(tolerance.is_finite() && tolerance >= 0.0) {
            return Err(NonlinearError::InvalidOption {
                name: "correction_tolerance",
                value: tolerance.to_string(),
                reason: "must be finite and non-negative",
            });
        }
        self.correction_tolerance = tolerance;
        Ok(self)
    }

    /// Wall-clock deadline (see [`NonlinearOptions::deadline`]); `None` for no limit.
    pub fn with_deadline(mut self, deadline: Option<Instant>) -> Self {
        self.deadline = deadline;
        self
    }

    /// Chooses the damping strategy used when the line search is on.
    pub fn with_globalization(mut self, globalization: Globalization) -> Self {
        self.globalization = globalization;
        self
    }

    /// Replaces the strategy that solves `J Δ = −r`.
    pub fn with_linear_solver<L2: LinearSolve>(self, linear_solver: L2) -> Newton<L2> {
        Newton {
            tolerance: self.tolerance,
            max_backtracks: self.max_backtracks,
            min_step: self.min_step,
            armijo: self.armijo,
            line_search: self.line_search,
            globalization: self.globalization,
            correction_tolerance: self.correction_tolerance,
            correction_converged: false,
            divergence_factor: self.divergence_factor,
            deadline: self.deadline,
            max_contraction: self.max_contraction,
            step_tolerance: self.step_tolerance,
            linear_solver,
            dims: None,
            initial_residual_norm: f64::NAN,
            previous: None,
            kept: None,
            initial_jacobian: self.initial_jacobian,
            last_jacobian: None,
        }
    }

    /// The Newton matrix of the first iteration: `J` from an earlier solve near `x₀` (a
    /// coarse stage, the previous continuation step) instead of one evaluated at `x₀`. It is
    /// used like a kept matrix of [`Newton::with_jacobian_reuse`]: replaced by a fresh `J`
    /// as soon as a step with it fails the damping test or does not contract. A matrix of
    /// the wrong shape is ignored.
    pub fn with_initial_jacobian(mut self, jacobian: Option<DMatrix<f64>>) -> Self {
        self.initial_jacobian = jacobian;
        self
    }

    /// The Newton matrix of the last iteration (evaluated or kept), after a run; `None`
    /// before the first iteration.
    pub fn last_jacobian(&self) -> Option<&DMatrix<f64>> {
        self.kept
            .as_ref()
            .map(|k| &k.j)
            .or(self.last_jacobian.as_ref())
    }

    /// [`Newton::last_jacobian`], moved out of the solver.
    pub fn take_last_jacobian(&mut self) -> Option<DMatrix<f64>> {
        self.kept.take().map(|k| k.j).or(self.last_jacobian.take())
    }

    /// Convergence threshold on `‖r‖∞`.
    pub fn tolerance(&self) -> f64 {
        self.tolerance
    }
}

/// An accepted line-search point.
struct Accepted {
    alpha: f64,
    x: DVector<f64>,
    r: DVector<f64>,
    backtracks: u32,
}

impl<L: LinearSolve> Newton<L> {
    /// The step from the linear solver, if it is usable as a descent direction.
    fn newton_direction(
        &self,
        j: &DMatrix<f64>,
        r: &DVector<f64>,
        g: &DVector<f64>,
    ) -> Option<DVector<f64>> {
        let dx = self.linear_solver.solve(j, &(-r))?;
        (dx.len() == j.ncols() && all_finite(&dx) && g.dot(&dx) < 0.0).then_some(dx)
    }

    /// Backtracking Armijo line search; `Ok(None)` if no acceptable step was found.
    #[allow(clippy::too_many_arguments)]
    fn backtrack<O: ResidualSystem>(
        &self,
        problem: &mut Problem<O>,
        x: &DVector<f64>,
        dx: &DVector<f64>,
        phi0: f64,
        slope: f64,
        m: usize,
        iteration: u64,
        budget: u32,
    ) -> Result<Option<Accepted>, NonlinearError> {
        let mut alpha = 1.0f64;
        for k in 0..=budget {
            if alpha < self.min_step || (k > 0 && expired(self.deadline)) {
                return Ok(None);
            }
            let xt = x + dx * alpha;
            let rt = eval_residual(problem, &xt, Some(m), iteration)?;
            if usable(&rt) {
                let phit = merit(&rt);
                if phit <= phi0 + self.armijo * alpha * slope {
                    return Ok(Some(Accepted {
                        alpha,
                        x: xt,
                        r: rt,
                        backtracks: k,
                    }));
                }
                // Minimiser of the quadratic through φ(0), φ'(0), φ(α), safeguarded.
                let denom = 2.0 * (phit - phi0 - slope * alpha);
                let aq = -slope * alpha * alpha / denom;
                alpha = if aq.is_finite() {
                    aq.max(0.1 * alpha).min(0.5 * alpha)
                } else {
                    0.5 * alpha
                };
            } else {
                alpha *= 0.25;
            }
        }
        Ok(None)
    }
}

impl<L: LinearSolve> Newton<L> {
    /// Deuflhard's error-oriented damping (NLEQ-ERR, Deuflhard 2004, §3.3); `Ok(None)` if the
    /// damping factor falls below `min_step`.
    #[allow(clippy::too_many_arguments)]
    fn error_oriented<O: ResidualSystem>(
        &mut self,
        problem: &mut Problem<O>,
        j: &DMatrix<f64>,
        x: &DVector<f64>,
        dx: &DVector<f64>,
        m: usize,
        iteration: u64,
        budget: u32,
    ) -> Result<Option<Accepted>, NonlinearError> {
        let dx_norm = dx.norm();
        if !(dx_norm > 0.0) {
            return Ok(None);
        }
        // Prediction from the previous step's Lipschitz estimate.
        let mut lambda = match &self.previous {
            Some((prev_norm, dxbar, prev_lambda)) => {
                let denom = (dxbar - dx).norm() * dx_norm;
                let mu = if denom > 0.0 {
                    prev_norm * dxbar.norm() / denom * prev_lambda
                } else {
                    1.0
                };
                mu.min(1.0).max(self.min_step)
            }
            None => 1.0,
        };
        let mut raised = false;
        for k in 0..=budget {
            if lambda < self.min_step || (k > 0 && expired(self.deadline)) {
                return Ok(None);
            }
            let xt = x + dx * lambda;
            let rt = eval_residual(problem, &xt, Some(m), iteration)?;
            if !usable(&rt) {
                lambda *= 0.25;
                continue;
            }
            let Some(dxbar) = self
                .linear_solver
                .solve(j, &(-&rt))
                .filter(|v| v.len() == dx.len() && all_finite(v))
            else {
                lambda *= 0.5;
                continue;
            };
            let theta = dxbar.norm() / dx_norm;
            let w = (&dxbar - dx * (1.0 - lambda)).norm();
            let mu = if w > 0.0 {
                0.5 * dx_norm * lambda * lambda / w
            } else {
                f64::INFINITY
            };
            if theta >= 1.0 - 0.25 * lambda {
                // Monotonicity fails: reduce, trusting the estimate but at least halving.
                lambda = mu.min(0.5 * lambda).max(0.1 * lambda);
                continue;
            }
            let lambda_new = mu.min(1.0);
            if !raised && lambda < 1.0 && lambda_new >= 4.0 * lambda {
                // The step was too cautious; retry once with the corrected factor.
                raised = true;
                lambda = lambda_new;
                continue;
            }
            if lambda == 1.0
                && self.correction_tolerance > 0.0
                && inf_norm(&dxbar) <= self.correction_tolerance * (1.0 + inf_norm(&xt))
            {
                self.correction_converged = true;
            }
            self.previous = Some((dx_norm, dxbar, lambda));
            return Ok(Some(Accepted {
                alpha: lambda,
                x: xt,
                r: rt,
                backtracks: k,
            }));
        }
        Ok(None)
    }
}

impl<L: LinearSolve> Newton<L> {
    /// Jacobian reuse (simplified Newton): after a full Newton step `Δ` whose simplified
    /// correction `Δ̄ = −J⁻¹ r(x + Δ)` contracts, `‖Δ̄‖ ≤ κ‖Δ‖`, the matrix is kept and `Δ̄` is
    /// the next step; otherwise the next iteration evaluates `J` afresh. The error-oriented
    /// damping has computed `Δ̄` already; the other globalizations solve for it here.
    fn keep_or_drop(&mut self, j: DMatrix<f64>, dx: &DVector<f64>, newton: bool, a: &Accepted) {
        let Some(kappa) = self.max_contraction.filter(|_| newton && a.alpha == 1.0) else {
            self.last_jacobian = Some(j);
            return;
        };
        let from_damping = match (self.line_search, self.globalization, &self.previous) {
            (true, Globalization::ErrorOriented, Some((_, dxbar, lambda))) if *lambda == 1.0 => {
                Some(dxbar.clone())
            }
            _ => None,
        };
        let next = from_damping.or_else(|| {
            self.linear_solver
                .solve(&j, &(-&a.r))
                .filter(|v| v.len() == dx.len() && all_finite(v))
        });
        match next {
            Some(step) if step.norm() <= kappa * dx.norm() => {
                self.last_jacobian = None;
                self.kept = Some(Kept {
                    j,
                    step: Some(step),
                });
            }
            _ => self.last_jacobian = Some(j),
        }
    }
}

/// Regularised fallback step `(JᵀJ + μI) Δ = −g`; returns `(Δ, μ)`.
fn regularised_step(j: &DMatrix<f64>, g: &DVector<f64>) -> Option<(DVector<f64>, f64)> {
    if inf_norm(g) == 0.0 || !all_finite(g) {
        return None;
    }
    let a = j.tr_mul(j);
    let scale = max_diag(&a);
    if !(scale.is_finite() && scale > 0.0) {
        return None;
    }
    let mut mu = 1e-10 * scale;
    for _ in 0..5 {
        if let Some(h) = damped_solve(&a, g, mu)
            && g.dot(&h) < 0.0
        {
            return Some((h, mu));
        }
        mu *= 100.0;
    }
    None
}

impl<O, L> Solver<O, NonlinearState> for Newton<L>
where
    O: ResidualSystem,
    L: LinearSolve,
{
    fn name(&self) -> &str {
        "Newton (backtracking Armijo line search)"
    }

    fn init(
        &mut self,
        problem: &mut Problem<O>,
        state: NonlinearState,
    ) -> Result<(NonlinearState, Option<KV>), ArgminError> {
        let (x, r) = initial_point(problem, &state)?;
        let (m, n) = (r.len(), x.len());
        if m < n {
            return Err(NonlinearError::Underdetermined {
                unknowns: n,
                residuals: m,
            }
            .into());
        }
        self.dims = Some((m, n));
        self.previous = None;
        self.last_jacobian = None;
        self.kept = self
            .initial_jacobian
            .take()
            .filter(|j| j.shape() == (m, n) && j.iter().all(|e| e.is_finite()))
            .map(|j| Kept { j, step: None });
        self.correction_converged = false;
        self.initial_residual_norm = inf_norm(&r);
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
        if self.correction_converged {
            return TerminationStatus::Terminated(TerminationReason::SolverConverged);
        }
        status_with_deadline(state, self.tolerance, self.deadline)
    }
}

impl<L: LinearSolve> Newton<L> {
    /// One Newton iteration from `state` (see [`Solver::next_iter`]).
    fn iterate<O: ResidualSystem>(
        &mut self,
        problem: &mut Problem<O>,
        state: NonlinearState,
    ) -> Result<(NonlinearState, Option<KV>), ArgminError> {
        let (iteration, dims @ (m, _), x, r) = iteration_start(&state, self.dims, "Newton")?;
        let phi0 = merit(&r);
        // A kept matrix first; should its step fail, `J` evaluated here and the step again.
        let (j, dx, damping, accepted) = loop {
            let fresh = self.kept.is_none();
            let (j, dx, damping, slope) = match self.kept.take() {
                Some(Kept { j, step }) => {
                    let step = step.or_else(|| {
                        self.linear_solver
                            .solve(&j, &(-&r))
                            .filter(|v| v.len() == j.ncols() && all_finite(v))
                    });
                    let slope = step.as_ref().map(|dx| j.tr_mul(&r).dot(dx));
                    match (step, slope) {
                        // Only a descent direction of the merit is tried.
                        (Some(dx), Some(slope)) if slope < 0.0 => (j, dx, None, slope),
                        _ => {
                            self.previous = None;
                            continue;
                        }
                    }
                }
                None => {
                    let j = eval_jacobian(problem, &x, dims, iteration)?;
                    let g = j.tr_mul(&r);
                    let (dx, damping) = match self.newton_direction(&j, &r, &g) {
                        Some(dx) => (dx, None),
                        None => {
                            let (dx, mu) = regularised_step(&j, &g)
                                .ok_or(NonlinearError::SingularJacobian { iteration })?;
                            (dx, Some(mu))
                        }
                    };
                    let slope = g.dot(&dx);
                    (j, dx, damping, slope)
                }
            };
            // A kept matrix gets one trial: a step that needs damping asks for a fresh `J`.
            let budget = if fresh { self.max_backtracks } else { 0 };
            let found = if self.line_search {
                // A regularised fallback step is not a Newton step, so the error-oriented test
                // (built on simplified Newton corrections) does not apply to it.
                let globalization = if damping.is_some() {
                    Globalization::Armijo
                } else {
                    self.globalization
                };
                match globalization {
                    Globalization::Armijo => {
                        self.backtrack(problem, &x, &dx, phi0, slope, m, iteration, budget)?
                    }
                    Globalization::ErrorOriented => {
                        self.error_oriented(problem, &j, &x, &dx, m, iteration, budget)?
                    }
                }
            } else {
                let xt = &x + &dx;
                let rt = eval_residual(problem, &xt, Some(m), iteration)?;
                if !usable(&rt) {
                    if !fresh {
                        continue;
                    }
                    return Err(NonlinearError::NonFiniteResidual { iteration }.into());
                }
                Some(Accepted {
                    alpha: 1.0,
                    x: xt,
                    r: rt,
                    backtracks: 0,
                })
            };
            match found {
                Some(a) => break (j, dx, damping, a),
                // The kept matrix is too far from the current one: evaluate `J` and retry.
                None if !fresh => {
                    self.previous = None;
                    continue;
                }
                None => {
                    // No damping makes the Newton step acceptable. On a (nearly) rank-deficient
                    // `J`, such as redundant boundary conditions, its null-space component is
                    // rounding noise and can be huge: the regularised step damps it, and is
                    // tried before the iteration gives up.
                    if damping.is_none() {
                        let g = j.tr_mul(&r);
                        if let Some((dx, mu)) = regularised_step(&j, &g) {
                            let slope = g.dot(&dx);
                            let budget = self.max_backtracks;
                            if let Some(a) =
                                self.backtrack(problem, &x, &dx, phi0, slope, m, iteration, budget)?
                            {
                                self.previous = None;
                                break (j, dx, Some(mu), a);
                            }
                        }
                    }
                    self.last_jacobian = Some(j);
                    let kv = no_step_kv(&r, damping);
                    let state = state.terminate_with(TerminationReason::SolverExit(
                        EXIT_LINE_SEARCH_FAILED.to_owned(),
                    ));
                    return Ok((state, Some(kv)));
                }
            }
        };
        self.keep_or_drop(j, &dx, damping.is_none(), &accepted);

        let residual_norm = inf_norm(&accepted.r);
        if residual_norm > self.divergence_factor * self.initial_residual_norm {
            return Err(NonlinearError::Diverged {
                iteration,
                residual_norm,
            }
            .into());
        }
        let step_norm = (&accepted.x - &x).norm();
        let cost = merit(&accepted.r);
        let mut kv = argmin::kv!(
            "residual_norm" => residual_norm;
            "merit" => cost;
            "step_length" => accepted.alpha;
            "step_norm" => step_norm;
            "backtracks" => accepted.backtracks;
            "fallback" => damping.is_some();
        );
        if let Some(mu) = damping {
            kv.insert("damping", KvValue::Float(mu));
        }
        let state = state.param(accepted.x).residuals(accepted.r).cost(cost);
        Ok((state, Some(kv)))
    }
}
