//! Multiple shooting for the Hamiltonian TPBVP, on diffsol's integrators, driven by the argmin
//! Newton / Levenberg–Marquardt solvers of [`crate::nonlinear`].
//!
//! # Formulation
//!
//! The horizon is split at nodes `t0 = τ₀ < τ₁ < … < τ_K = tf`. The unknowns are the Hamiltonian
//! states `s_k = y(τ_k)`, `k = 0 … K-1`, each of dimension `d = 2N`. With `φ_k(s_k)` the flow of
//! `y' = G(t, y)` over `[τ_k, τ_{k+1}]`, the residual is
//!
//! ```text
//! R(s) = [ r₀(s₀)                 ]   N rows: conditions at t0
//!        [ φ₀(s₀)     - s₁        ]   d rows: continuity
//!        [   …                    ]
//!        [ φ_{K-2}(s_{K-2}) - s_{K-1} ]
//!        [ r_f(φ_{K-1}(s_{K-1}))  ]   N rows: conditions at tf
//! ```
//!
//! a square system of `dK` equations. Single shooting is `K = 1`.
//!
//! # Jacobian and its sparsity
//!
//! `Φ_k = ∂φ_k/∂s_k` comes from the variational equations, integrated by diffsol as forward
//! sensitivities with `G_y v` from automatic differentiation ([`crate::pmp`]). The Jacobian is
//! almost block diagonal (`B₀`, `B_f` are the boundary Jacobians, here for `K = 4`):
//!
//! ```text
//!          s₀      s₁      s₂      s₃
//! r₀    [ B₀                            ]
//! c₀    [ Φ₀     -I                     ]
//! c₁    [         Φ₁     -I             ]
//! c₂    [                 Φ₂     -I     ]
//! r_f   [                        B_f Φ₃ ]
//! ```
//!
//! [`jacobian_pattern`] returns this pattern and is tested against the assembled matrix. The
//! Newton step is solved by [`BandedSolve`], an LU factorisation with partial pivoting
//! restricted to the band, which costs `O(K d³)` instead of the dense `O(K³ d³)`.
//!
//! # Requirements and limitations
//!
//! The vector field must be smooth along each interval (no switching inside an interval). For
//! strongly unstable costate dynamics use more nodes; for stiff plants choose
//! [`crate::integrate::Method::Bdf`] or [`crate::integrate::Method::Esdirk34`].

use crate::integrate::{IntegrationError, IntegratorOptions, VectorField, WorkCounters, integrate};
use crate::nonlinear::{self, NonlinearError, NonlinearOptions};
use crate::plant::Plant;
use crate::pmp::{HamiltonianSystem, PmpError};
use crate::problem::Problem;
use crate::solution::{Knot, Solution, SolveCounters};
use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};
use std::cell::{Cell, RefCell};

/// Failures of the shooting method, found while solving.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ShootingError {
    /// The shooting options are invalid.
    #[error("invalid shooting option {name}: {reason}")]
    InvalidOption {
        /// Option name.
        name: &'static str,
        /// Why it is invalid.
        reason: String,
    },
    /// The guess does not fit the problem.
    #[error("guess: expected {expected} values per node, found {found}")]
    GuessDimension {
        /// Required length.
        expected: usize,
        /// Given length.
        found: usize,
    },
    /// The guess contains NaN or infinity.
    #[error("the guess is not finite at node {node}")]
    GuessNonFinite {
        /// Node index.
        node: usize,
    },
    /// Integration of a shooting interval failed.
    #[error("integration of shooting interval {interval} failed: {source}")]
    Integration {
        /// Interval index.
        interval: usize,
        /// The integrator's error.
        #[source]
        source: IntegrationError,
    },
    /// A pointwise evaluation of the Hamiltonian system failed.
    #[error("shooting interval {interval}: {source}")]
    Pmp {
        /// Interval index.
        interval: usize,
        /// The PMP error.
        #[source]
        source: PmpError,
    },
    /// The nonlinear solver broke down.
    #[error(transparent)]
    Nonlinear(#[from] NonlinearError),
    /// The deadline ([`NonlinearOptions::deadline`]) passed before shooting interval
    /// `interval` was integrated. Inside a Newton run this only ends the run at its last
    /// iterate ([`nonlinear::Termination::TimeLimit`]).
    #[error("the time limit passed before shooting interval {interval} was integrated")]
    TimeLimit {
        /// Interval index.
        interval: usize,
    },
}

/// Placement of the shooting nodes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub enum Nodes {
    /// `K` intervals of equal length.
    Uniform(usize),
    /// Explicit node times, strictly increasing, from `t0` to `tf` inclusive.
    Times(Vec<f64>),
}

/// Largest number of shooting intervals [`ShootingOptions::node_times`] accepts.
pub const MAX_INTERVALS: usize = 100_000;

/// Largest number of shooting unknowns `dK` a solve accepts: the dense shooting Jacobian then
/// takes at most 512 MiB.
pub const MAX_UNKNOWNS: usize = 8192;

/// Options of the multiple-shooting method. Deserialisation is strict about field names and
/// fills missing fields with their defaults; [`MultipleShooting::new`] validates.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ShootingOptions {
    /// Shooting nodes (default: 4 uniform intervals).
    pub nodes: Nodes,
    /// Integrator and tolerances (default: tsit45, rtol = atol = 1e-10).
    pub integrator: IntegratorOptions,
    /// Nonlinear solver (default: Newton with error-oriented damping, tolerance 1e-10).
    pub nonlinear: NonlinearOptions,
    /// Control the integration error of the variational equations too (default `false`: the
    /// Jacobian only steers Newton, the residual is always integrated to full accuracy).
    pub jacobian_error_control: bool,
    /// The coarse-to-fine recipe of [`MultipleShooting::solve`] (default
    /// `Some(FastPath::default())`, see [`FastPath`]); `None` runs Newton at the full
    /// tolerances with Jacobians integrated as accurately as the residuals.
    pub fast_path: Option<FastPath>,
}

impl Default for ShootingOptions {
    fn default() -> Self {
        Self {
            nodes: Nodes::Uniform(4),
            integrator: IntegratorOptions::default(),
            nonlinear: NonlinearOptions::default(),
            jacobian_error_control: false,
            fast_path: Some(FastPath::default()),
        }
    }
}

/// The default fast path of [`MultipleShooting::solve`]: a coarse Newton solve at loose
/// tolerances, then Newton at the requested tolerances from its result, every Newton matrix
/// from variational equations integrated at a loose tolerance of their own.
///
/// # Why it gives the same answer
///
/// Newton only uses the Jacobian to steer. With a Jacobian of relative error `δ` the iteration
/// still converges to the root of the *exact* residual (integrated at
/// [`ShootingOptions::integrator`]), linearly with contraction factor ≈ `δ`; the convergence
/// test and the returned solution are those of the fine stage, so the requested tolerances are
/// met exactly as without the fast path. The coarse stage (integration at
/// [`CoarseStage::integrator_tolerance`]) lands within about that tolerance of the fine root,
/// from where one or two fine steps with a Jacobian at `1e-6` converge to `1e-10`.
///
/// Both stages reuse Newton matrices ([`FastPath::jacobian_reuse`], simplified Newton, see
/// [`crate::nonlinear`]): a matrix whose step contracted by at least `κ` serves the next
/// iteration too, the fine stage starts from the coarse stage's last matrix, and a warm start
/// from a [`Solution`] on the same nodes from that solution's ([`Solution::newton_matrix`]).
/// With a Jacobian of relative error `1e-4 … 1e-6` the contraction is far below `κ`, so most
/// fine iterations cost one residual and no variational integration.
///
/// The coarse stage runs on a cold start ([`Guess::Default`]) only; from a solution or a
/// function of the caller's, Newton starts at the fine stage.
///
/// Should the coarse stage fail or not converge, the fine stage starts from the caller's guess;
/// should the fine stage then fail, Newton runs again from the guess at the full tolerances
/// with accurate Jacobians (the behaviour with `fast_path: None`). The work of every attempt is
/// counted in [`Solution::counters`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FastPath {
    /// `rtol = atol` of the variational equations in the fine stage, positive and finite
    /// (default `1e-6`); never tighter than the residuals' tolerances.
    pub jacobian_tolerance: f64,
    /// The coarse stage; `None` starts Newton at the full tolerances.
    pub coarse: Option<CoarseStage>,
    /// After the fine stage converges, at most two more steps towards `1e-3 ×` the tolerance
    /// (default `true`): with loose Jacobians the first iterate inside the tolerance sits
    /// just inside it, and the polish restores the accuracy of exact Newton (see
    /// `docs/performance.md`). The σ-steps of `solve_robust`'s coarse ramp run without it.
    pub polish: bool,
    /// Jacobian reuse in both stages ([`NonlinearOptions::jacobian_reuse`], which takes
    /// precedence when set): after a full step whose simplified correction contracts by `κ`
    /// the Newton matrix is kept, and the fine stage starts from the coarse stage's last
    /// matrix. Default `Some(0.1)`; `None` evaluates the variational equations at every
    /// iteration.
    pub jacobian_reuse: Option<f64>,
}

impl Default for FastPath {
    fn default() -> Self {
        Self {
            jacobian_tolerance: 1e-6,
            coarse: Some(CoarseStage::default()),
            polish: true,
            jacobian_reuse: Some(0.1),
        }
    }
}

/// Settings of the coarse stage of the [`FastPath`] (same nodes and integration method as the
/// fine stage).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CoarseStage {
    /// `rtol = atol` of the coarse residuals (default `1e-6`). The coarse stage is skipped when
    /// the requested integration is not tighter than this.
    pub integrator_tolerance: f64,
    /// `rtol = atol` of the coarse Newton matrices (default `1e-4`).
    pub jacobian_tolerance: f64,
    /// Convergence threshold of the coarse Newton on `‖r‖∞` (default `1e-5`); the coarse
    /// Newton also stops when its relative correction falls below `100 ×`
    /// [`Self::integrator_tolerance`] (integration noise).
    pub newton_tolerance: f64,
}

impl Default for CoarseStage {
    fn default() -> Self {
        Self {
            integrator_tolerance: 1e-6,
            jacobian_tolerance: 1e-4,
            newton_tolerance: 1e-5,
        }
    }
}

impl FastPath {
    fn validate(&self) -> Result<(), ShootingError> {
        let check = |name: &'static str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(ShootingError::InvalidOption {
                    name,
                    reason: format!("{v} must be positive and finite"),
                })
            }
        };
        check("fast_path.jacobian_tolerance", self.jacobian_tolerance)?;
        if let Some(k) = self.jacobian_reuse
            && !(k > 0.0 && k < 1.0)
        {
            return Err(ShootingError::InvalidOption {
                name: "fast_path.jacobian_reuse",
                reason: format!("{k} must be in (0, 1)"),
            });
        }
        if let Some(c) = &self.coarse {
            check(
                "fast_path.coarse.integrator_tolerance",
                c.integrator_tolerance,
            )?;
            check("fast_path.coarse.jacobian_tolerance", c.jacobian_tolerance)?;
            check("fast_path.coarse.newton_tolerance", c.newton_tolerance)?;
        }
        Ok(())
    }
}

/// `options` with `rtol = atol = max(tolerance, options' own)`.
fn loosened(options: &IntegratorOptions, tolerance: f64) -> IntegratorOptions {
    IntegratorOptions {
        rtol: options.rtol.max(tolerance),
        atol: options.atol.max(tolerance),
        ..options.clone()
    }
}

impl ShootingOptions {
    /// Node times for the horizon `[t0, tf]`.
    pub fn node_times(&self, t0: f64, tf: f64) -> Result<Vec<f64>, ShootingError> {
        match &self.nodes {
            Nodes::Uniform(k) => {
                if *k == 0 {
                    return Err(ShootingError::InvalidOption {
                        name: "nodes",
                        reason: "at least one shooting interval is needed".into(),
                    });
                }
                if *k > MAX_INTERVALS {
                    return Err(ShootingError::InvalidOption {
                        name: "nodes",
                        reason: format!("{k} intervals exceed the limit of {MAX_INTERVALS}"),
                    });
                }
                let h = (tf - t0) / *k as f64;
                Ok((0..=*k)
                    .map(|i| if i == *k { tf } else { t0 + h * i as f64 })
                    .collect())
            }
            Nodes::Times(times) => {
                let ok = times.len() >= 2
                    && times.iter().all(|t| t.is_finite())
                    && times.windows(2).all(|w| w[1] > w[0])
                    && times.first() == Some(&t0)
                    && times.last() == Some(&tf);
                if !ok {
                    return Err(ShootingError::InvalidOption {
                        name: "nodes",
                        reason: format!(
                            "node times must increase strictly from t0 = {t0} to tf = {tf}"
                        ),
                    });
                }
                Ok(times.clone())
            }
        }
    }
}

pub use crate::bvp::Guess;

/// Adapter from the Hamiltonian system to the integrator's [`VectorField`], remembering the
/// first pointwise failure (see [`HamiltonianField::take_failure`]) so that it can be reported as
/// a typed error.
pub struct HamiltonianField<'a, P: Plant> {
    pub(crate) system: &'a HamiltonianSystem<P>,
    pub(crate) failure: RefCell<Option<PmpError>>,
}

impl<'a, P: Plant> HamiltonianField<'a, P> {
    /// Wraps a Hamiltonian system as an integrator vector field.
    pub fn new(system: &'a HamiltonianSystem<P>) -> Self {
        Self {
            system,
            failure: RefCell::new(None),
        }
    }
    /// The first pointwise failure since the last call, if any.
    pub fn take_failure(&self) -> Option<PmpError> {
        self.failure.borrow_mut().take()
    }

    fn record(&self, e: PmpError, out: &mut [f64]) {
        out.fill(f64::NAN);
        let mut f = self.failure.borrow_mut();
        if f.is_none() {
            *f = Some(e);
        }
    }
}

impl<P: Plant> VectorField for HamiltonianField<'_, P> {
    fn dimension(&self) -> usize {
        self.system.dimension()
    }
    fn rhs(&self, t: f64, y: &[f64], dy: &mut [f64]) {
        if let Err(e) = self.system.field(t, y, dy) {
            self.record(e, dy);
        }
    }
    fn jacobian_vector(&self, t: f64, y: &[f64], v: &[f64], jv: &mut [f64]) {
        if let Err(e) = self.system.field_jacobian_vector(t, y, v, jv) {
            self.record(e, jv);
        }
    }
}

/// The sparsity pattern of the shooting Jacobian for `K` intervals and a problem whose
/// boundary Jacobians have the given patterns (`true` = structurally nonzero).
pub fn jacobian_pattern(intervals: usize, b0: &DMatrix<f64>, bf: &DMatrix<f64>) -> DMatrix<bool> {
    let d = b0.ncols();
    let half = d / 2;
    let size = d * intervals;
    let mut p = DMatrix::from_element(size, size, false);
    for r in 0..half {
        for c in 0..d {
            p[(r, c)] = b0[(r, c)] != 0.0;
        }
    }
    for k in 0..intervals.saturating_sub(1) {
        let row = half + k * d;
        for r in 0..d {
            for c in 0..d {
                p[(row + r, k * d + c)] = true;
            }
            p[(row + r, (k + 1) * d + r)] = true;
        }
    }
    let row = half + (intervals - 1) * d;
    let col = (intervals - 1) * d;
    for r in 0..half {
        // B_f Φ is dense in the rows where B_f has any entry.
        let any = (0..d).any(|c| bf[(half + r, c)] != 0.0);
        for c in 0..d {
            p[(row + r, col + c)] = any;
        }
    }
    p
}

/// Linear solver for the almost-block-diagonal shooting Jacobian: LU with partial pivoting
/// confined to the band (see [`crate::linalg::banded`]).
pub use crate::linalg::banded::BandedSolve;

/// The shooting residual and Jacobian as an argmin problem.
pub(crate) struct ShootingSystem<'a, P: Plant> {
    problem: &'a Problem<P>,
    field: HamiltonianField<'a, P>,
    nodes: Vec<f64>,
    integrator: IntegratorOptions,
    /// Integrator of the variational equations, when they are integrated separately from the
    /// residual (see [`MultipleShooting::solve_with_jacobian_integrator`]).
    jacobian_integrator: Option<IntegratorOptions>,
    jacobian_error_control: bool,
    work: Cell<WorkCounters>,
    residual_evaluations: Cell<u64>,
    jacobian_evaluations: Cell<u64>,
    failure: RefCell<Option<ShootingError>>,
    /// The unknowns and the recorded flows of the last residual-only evaluation, which
    /// [`Self::build_solution`] reuses when it is asked for the same unknowns (the converged
    /// iterate is normally the last point whose residual Newton evaluated).
    last_flows: RefCell<Option<(DVector<f64>, Vec<crate::integrate::Flow>)>>,
    /// Whether residual-only evaluations record their flows (see `last_flows`).
    record_flows: bool,
    /// The unknowns and the residual of the last residual-only evaluation: a second request
    /// at the same unknowns (the polish of [`polished_newton`] starts from the converged
    /// iterate, whose residual Newton has just computed) is answered without integrating.
    last_residual: RefCell<Option<(DVector<f64>, DVector<f64>)>>,
    /// Checked before each interval's integration ([`ShootingError::TimeLimit`]), from the
    /// second evaluation on.
    deadline: Option<std::time::Instant>,
}

impl<'a, P: Plant> ShootingSystem<'a, P> {
    pub(crate) fn new(
        problem: &'a Problem<P>,
        nodes: Vec<f64>,
        integrator: IntegratorOptions,
        jacobian_error_control: bool,
    ) -> Self {
        Self {
            problem,
            field: HamiltonianField::new(problem.system()),
            nodes,
            integrator,
            jacobian_integrator: None,
            jacobian_error_control,
            work: Cell::new(WorkCounters::default()),
            residual_evaluations: Cell::new(0),
            jacobian_evaluations: Cell::new(0),
            failure: RefCell::new(None),
            last_flows: RefCell::new(None),
            last_residual: RefCell::new(None),
            record_flows: true,
            deadline: None,
        }
    }

    /// Stops evaluations between intervals once `deadline` has passed.
    pub(crate) fn with_deadline(mut self, deadline: Option<std::time::Instant>) -> Self {
        self.deadline = deadline;
        self
    }

    /// Residual evaluations do not record their steps (a stage whose solution is never built).
    pub(crate) fn without_recorded_flows(mut self) -> Self {
        self.record_flows = false;
        self
    }

    /// Integrates the variational equations of Jacobian evaluations with `options` instead of
    /// the residual's integrator. The residual that such an evaluation returns alongside the
    /// Jacobian is then only as accurate as `options`; the Newton solvers never use it (they
    /// take the residual from their residual evaluations).
    pub(crate) fn with_jacobian_integrator(mut self, options: Option<IntegratorOptions>) -> Self {
        self.jacobian_integrator = options;
        self
    }

    pub(crate) fn intervals(&self) -> usize {
        self.nodes.len() - 1
    }

    fn add_work(&self, w: &WorkCounters) {
        let mut total = self.work.get();
        total.add(w);
        self.work.set(total);
    }

    /// Integrates interval `k` from `s`; optionally with Φ.
    pub(crate) fn flow(
        &self,
        k: usize,
        s: &[f64],
        with_jacobian: bool,
        record: bool,
    ) -> Result<crate::integrate::Flow, ShootingError> {
        let d = self.problem.dimension();
        let identity = DMatrix::<f64>::identity(d, d);
        *self.field.failure.borrow_mut() = None;
        // The variational equations only feed the Newton matrix: by default their error is
        // not controlled (the step size follows the state), which saves a third of the work
        // without changing the converged solution.
        let mut options = match (&self.jacobian_integrator, with_jacobian) {
            (Some(j), true) => j.clone(),
            _ => self.integrator.clone(),
        };
        if with_jacobian && !self.jacobian_error_control {
            options.sensitivity_error_control = false;
        }
        let result = integrate(
            &self.field,
            self.nodes[k],
            self.nodes[k + 1],
            s,
            if with_jacobian { Some(&identity) } else { None },
            record,
            &options,
        );
        if let Some(e) = self.field.failure.borrow_mut().take() {
            return Err(ShootingError::Pmp {
                interval: k,
                source: e,
            });
        }
        match result {
            Ok(flow) => {
                self.add_work(&flow.counters);
                Ok(flow)
            }
            Err(source) => Err(ShootingError::Integration {
                interval: k,
                source,
            }),
        }
    }

    /// Residual and, if asked, Jacobian at the unknowns `x`.
    pub(crate) fn evaluate(
        &self,
        x: &DVector<f64>,
        with_jacobian: bool,
    ) -> Result<(DVector<f64>, Option<DMatrix<f64>>), ShootingError> {
        let d = self.problem.dimension();
        let half = d / 2;
        let kk = self.intervals();
        let size = d * kk;
        let mut r = DVector::zeros(size);
        let mut jac = if with_jacobian {
            Some(DMatrix::zeros(size, size))
        } else {
            None
        };
        let mut bc = vec![0.0; d];
        let s0 = x.rows(0, d);
        // A residual-only evaluation records its steps for `build_solution`.
        let record = !with_jacobian && self.record_flows;
        let mut flows = Vec::with_capacity(if record { kk } else { 0 });
        for k in 0..kk {
            // The first evaluation (the initial guess) always completes, so that a solve
            // stopped by the deadline has an iterate to return.
            let first = self.residual_evaluations.get() + self.jacobian_evaluations.get() <= 1;
            if !first && nonlinear::expired(self.deadline) {
                return Err(ShootingError::TimeLimit { interval: k });
            }
            let s = x.rows(k * d, d);
            let flow = self.flow(k, s.as_slice(), with_jacobian, record)?;
            if k + 1 < kk {
                let row = half + k * d;
                let next = x.rows((k + 1) * d, d);
                for i in 0..d {
                    r[row + i] = flow.y_end[i] - next[i];
                }
                if let (Some(j), Some(phi)) = (jac.as_mut(), flow.sensitivity.as_ref()) {
                    j.view_mut((row, k * d), (d, d)).copy_from(phi);
                    for i in 0..d {
                        j[(row + i, (k + 1) * d + i)] = -1.0;
                    }
                }
            } else {
                self.problem
                    .boundary_residual(s0.as_slice(), flow.y_end.as_slice(), &mut bc);
                for i in 0..half {
                    r[i] = bc[i];
                    r[size - half + i] = bc[half + i];
                }
                if let Some(j) = jac.as_mut() {
                    let (b0, bf) = self.problem.boundary_jacobians(flow.y_end.as_slice());
                    j.view_mut((0, 0), (half, d))
                        .copy_from(&b0.view((0, 0), (half, d)));
                    if let Some(phi) = flow.sensitivity.as_ref() {
                        let bphi = bf.view((half, 0), (half, d)) * phi;
                        j.view_mut((size - half, k * d), (half, d)).copy_from(&bphi);
                    }
                }
            }
            if record {
                flows.push(flow);
            }
        }
        if record {
            *self.last_flows.borrow_mut() = Some((x.clone(), flows));
        }
        Ok((r, jac))
    }

    fn store_failure(&self, e: ShootingError) -> argmin::core::Error {
        let msg = e.to_string();
        *self.failure.borrow_mut() = Some(e);
        argmin::core::Error::msg(msg)
    }

    /// Takes the typed failure recorded during the nonlinear solve, if any.
    pub(crate) fn take_failure(&self) -> Option<ShootingError> {
        self.failure.borrow_mut().take()
    }

    /// Builds the dense-output solution from converged node values.
    pub(crate) fn build_solution(
        &self,
        x: &DVector<f64>,
        method: String,
    ) -> Result<Solution, ShootingError> {
        let problem = self.problem;
        let system = problem.system();
        let d = problem.dimension();
        let half = d / 2;
        let kk = self.intervals();
        let m = system.controls();
        let mut knots = Vec::new();
        let mut defects = Vec::with_capacity(kk);
        let mut bc = vec![0.0; d];
        let mut dy = vec![0.0; d];
        let mut ddy = vec![0.0; d];
        let mut u = vec![0.0; m];
        let mut residual_norm = 0.0_f64;
        // The flows of the last residual evaluation, if it was at `x` (same integrator, so the
        // same flows as integrating again).
        let mut cached = self
            .last_flows
            .borrow_mut()
            .take()
            .filter(|(at, _)| at == x)
            .map(|(_, flows)| flows.into_iter());
        for k in 0..kk {
            let s = x.rows(k * d, d);
            let flow = match cached.as_mut().and_then(Iterator::next) {
                Some(flow) => flow,
                None => self.flow(k, s.as_slice(), false, true)?,
            };
            for (t, y) in &flow.steps {
                let pmp = |e| ShootingError::Pmp {
                    interval: k,
                    source: e,
                };
                system.field(*t, y.as_slice(), &mut dy).map_err(pmp)?;
                system
                    .field_jacobian_vector_forward(*t, y.as_slice(), &dy, &mut ddy)
                    .map_err(pmp)?;
                system
                    .optimal_control(*t, y.as_slice(), &mut u)
                    .map_err(pmp)?;
                knots.push(Knot {
                    t: *t,
                    y: y.as_slice().to_vec(),
                    dy: dy.clone(),
                    ddy: ddy.clone(),
                    u: u.clone(),
                });
            }
            if k + 1 < kk {
                let next = x.rows((k + 1) * d, d);
                let defect = (&flow.y_end - next).amax();
                defects.push(defect);
                residual_norm = residual_norm.max(defect);
            } else {
                problem.boundary_residual(x.rows(0, d).as_slice(), flow.y_end.as_slice(), &mut bc);
                defects.push(0.0);
            }
        }
        let boundary = bc.iter().fold(0.0_f64, |a, v| a.max(v.abs()));
        residual_norm = residual_norm.max(boundary);
        let _ = half;
        let mut solution = Solution {
            method,
            states: system.states(),
            controls: m,
            desensitized: problem.desensitized_names(),
            t0: problem.t0(),
            tf: problem.tf(),
            nodes: self.nodes.clone(),
            knots,
            cost: 0.0,
            boundary_residual: boundary,
            interval_defects: defects,
            residual_norm,
            counters: SolveCounters::default(),
            termination: nonlinear::Termination::Converged,
            log: Vec::new(),
            newton_matrix: None,
        };
        solution.cost = quadrature_cost(problem, &solution).map_err(|e| ShootingError::Pmp {
            interval: kk - 1,
            source: e,
        })?;
        Ok(solution)
    }

    pub(crate) fn counters(&self) -> SolveCounters {
        let w = self.work.get();
        SolveCounters {
            newton_iterations: 0,
            residual_evaluations: self.residual_evaluations.get(),
            jacobian_evaluations: self.jacobian_evaluations.get(),
            rhs_evaluations: w.rhs_evaluations as u64,
            jacobian_vector_products: w.jacobian_evaluations as u64,
            integration_steps: w.steps as u64,
            continuation_steps: 0,
        }
    }
}

pub(crate) use crate::bvp::quadrature_cost;

impl<P: Plant> argmin::core::Operator for ShootingSystem<'_, P> {
    type Param = DVector<f64>;
    type Output = DVector<f64>;
    fn apply(&self, x: &Self::Param) -> Result<Self::Output, argmin::core::Error> {
        if let Some((at, r)) = self.last_residual.borrow().as_ref()
            && at == x
        {
            return Ok(r.clone());
        }
        self.residual_evaluations
            .set(self.residual_evaluations.get() + 1);
        match self.evaluate(x, false) {
            Ok((r, _)) => {
                *self.last_residual.borrow_mut() = Some((x.clone(), r.clone()));
                Ok(r)
            }
            Err(ShootingError::TimeLimit { .. }) => Err(nonlinear::DeadlinePassed.into()),
            Err(e) => {
                // An unusable trial point (blow-up, NaN): the line search steps back. The typed
                // failure is kept in case the solve cannot recover.
                let _ = self.store_failure(e);
                Ok(DVector::from_element(x.len(), f64::NAN))
            }
        }
    }
}

impl<P: Plant> argmin::core::Jacobian for ShootingSystem<'_, P> {
    type Param = DVector<f64>;
    type Jacobian = DMatrix<f64>;
    fn jacobian(&self, x: &Self::Param) -> Result<Self::Jacobian, argmin::core::Error> {
        self.jacobian_evaluations
            .set(self.jacobian_evaluations.get() + 1);
        match self.evaluate(x, true) {
            Ok((_, Some(j))) => Ok(j),
            Ok((_, None)) => Err(argmin::core::Error::msg("no Jacobian")),
            Err(ShootingError::TimeLimit { .. }) => Err(nonlinear::DeadlinePassed.into()),
            Err(e) => Err(self.store_failure(e)),
        }
    }
}

/// The multiple-shooting method: options only; the problem and the guess come with each solve.
#[derive(Clone, Debug, Default)]
pub struct MultipleShooting {
    /// Method options.
    pub options: ShootingOptions,
}

impl MultipleShooting {
    /// A solver with validated options.
    pub fn new(options: ShootingOptions) -> Result<Self, ShootingError> {
        options
            .integrator
            .validate()
            .map_err(|e| ShootingError::InvalidOption {
                name: "integrator",
                reason: e.to_string(),
            })?;
        options.nonlinear.validate()?;
        if let Nodes::Uniform(0) = options.nodes {
            return Err(ShootingError::InvalidOption {
                name: "nodes",
                reason: "at least one shooting interval is needed".into(),
            });
        }
        Ok(Self { options })
    }

    /// The shooting unknowns `[s_0, …, s_{K-1}]` (the guess sampled at the nodes).
    pub fn unknowns<P: Plant>(
        &self,
        problem: &Problem<P>,
        guess: &Guess,
    ) -> Result<DVector<f64>, ShootingError> {
        let nodes = self.options.node_times(problem.t0(), problem.tf())?;
        let d = problem.dimension();
        let kk = nodes.len() - 1;
        if d.saturating_mul(kk) > MAX_UNKNOWNS {
            return Err(ShootingError::InvalidOption {
                name: "nodes",
                reason: format!(
                    "{kk} intervals of dimension {d} exceed the limit of {MAX_UNKNOWNS} unknowns \
                     (the shooting Jacobian is dense)"
                ),
            });
        }
        let mut x0 = DVector::zeros(d * kk);
        for (k, &node) in nodes[..kk].iter().enumerate() {
            let g = guess.at(problem, node);
            if g.len() != d {
                return Err(ShootingError::GuessDimension {
                    expected: d,
                    found: g.len(),
                });
            }
            if g.iter().any(|v| !v.is_finite()) {
                return Err(ShootingError::GuessNonFinite { node: k });
            }
            x0.rows_mut(k * d, d).copy_from(&g);
        }
        Ok(x0)
    }

    /// The shooting residual `R(s)` and, if asked, its Jacobian, exactly as the solver sees them.
    pub fn residual<P: Plant>(
        &self,
        problem: &Problem<P>,
        unknowns: &DVector<f64>,
        with_jacobian: bool,
    ) -> Result<(DVector<f64>, Option<DMatrix<f64>>), ShootingError> {
        let nodes = self.options.node_times(problem.t0(), problem.tf())?;
        let expected = problem.dimension() * (nodes.len() - 1);
        if unknowns.len() != expected {
            return Err(ShootingError::GuessDimension {
                expected,
                found: unknowns.len(),
            });
        }
        let system = ShootingSystem::new(
            problem,
            nodes,
            self.options.integrator.clone(),
            self.options.jacobian_error_control,
        );
        system.evaluate(unknowns, with_jacobian)
    }

    /// Solves `problem` from `guess`. Non-convergence is not an error: the returned solution
    /// carries the last iterate and its [`crate::solution::Termination`].
    pub fn solve<P: Plant>(
        &self,
        problem: &Problem<P>,
        guess: &Guess,
    ) -> Result<Solution, ShootingError> {
        self.solve_inner(problem, guess, None)
    }

    /// Solves as [`Self::solve`], but integrates the variational equations that build the
    /// Newton matrix with `jacobian` (typically looser tolerances than
    /// [`ShootingOptions::integrator`]) in an integration of their own. The residuals, the
    /// convergence test and the returned solution keep the accuracy of
    /// [`ShootingOptions::integrator`]; an approximate Jacobian only slows the convergence from
    /// quadratic to fast linear (the contraction factor is the Jacobian's relative error). On a
    /// warm start that is already converged to within the looser accuracy this saves most of
    /// the cost of the Newton step: one Jacobian evaluation, which integrates `d` directions at
    /// every stage, at the looser tolerance instead of the tight one.
    pub fn solve_with_jacobian_integrator<P: Plant>(
        &self,
        problem: &Problem<P>,
        guess: &Guess,
        jacobian: &IntegratorOptions,
    ) -> Result<Solution, ShootingError> {
        jacobian
            .validate()
            .map_err(|e| ShootingError::InvalidOption {
                name: "jacobian integrator",
                reason: e.to_string(),
            })?;
        self.solve_inner(problem, guess, Some(jacobian.clone()))
    }

    fn solve_inner<P: Plant>(
        &self,
        problem: &Problem<P>,
        guess: &Guess,
        jacobian: Option<IntegratorOptions>,
    ) -> Result<Solution, ShootingError> {
        let nodes = self.options.node_times(problem.t0(), problem.tf())?;
        let x0 = self.unknowns(problem, guess)?;
        // A warm start on the same nodes brings its Newton matrix (used where Jacobians are
        // reused; one of the wrong shape is ignored by Newton).
        let warm = match guess {
            Guess::Solution(s) if s.nodes == nodes => s.newton_matrix.as_deref().cloned(),
            _ => None,
        };
        match (&jacobian, &self.options.fast_path) {
            (None, Some(fast)) => {
                // Only a cold start runs the coarse stage: a warm start (a solution or a
                // function of the caller's) goes straight to the fine stage.
                let cold = matches!(guess, Guess::Default);
                self.solve_fast(problem, nodes, x0, fast, cold, warm)
            }
            _ => {
                let system = self.system(problem, nodes, self.options.integrator.clone(), jacobian);
                let nonlinear = &self.options.nonlinear;
                let warm = warm.filter(|_| nonlinear.jacobian_reuse.is_some());
                let outcome = run_newton(&system, x0, nonlinear, warm)?;
                self.finish(&system, outcome, SolveCounters::default())
            }
        }
    }

    /// A shooting system on `nodes` with the residuals integrated by `integrator` and the
    /// Newton matrices by `jacobian` (by `integrator` if `None`).
    fn system<'a, P: Plant>(
        &self,
        problem: &'a Problem<P>,
        nodes: Vec<f64>,
        integrator: IntegratorOptions,
        jacobian: Option<IntegratorOptions>,
    ) -> ShootingSystem<'a, P> {
        ShootingSystem::new(
            problem,
            nodes,
            integrator,
            self.options.jacobian_error_control,
        )
        .with_jacobian_integrator(jacobian)
        .with_deadline(self.options.nonlinear.deadline)
    }

    /// The Jacobian reuse of this solver's Newton runs: [`NonlinearOptions::jacobian_reuse`],
    /// else the fast path's.
    fn jacobian_reuse(&self) -> Option<f64> {
        let fast = self.options.fast_path.as_ref();
        (self.options.nonlinear.jacobian_reuse).or(fast.and_then(|f| f.jacobian_reuse))
    }

    /// The coarse-to-fine recipe of [`FastPath`].
    fn solve_fast<P: Plant>(
        &self,
        problem: &Problem<P>,
        nodes: Vec<f64>,
        x0: DVector<f64>,
        fast: &FastPath,
        cold: bool,
        warm: Option<DMatrix<f64>>,
    ) -> Result<Solution, ShootingError> {
        fast.validate()?;
        let integrator = &self.options.integrator;
        let nonlinear = &NonlinearOptions {
            jacobian_reuse: self.jacobian_reuse(),
            ..self.options.nonlinear.clone()
        };
        let mut spent = SolveCounters::default();
        let (mut start, mut matrix) = (None, warm.filter(|_| nonlinear.jacobian_reuse.is_some()));
        if let Some(coarse) = fast.coarse.as_ref().filter(|_| cold) {
            let tol = coarse.integrator_tolerance;
            if integrator.rtol < tol || integrator.atol < tol {
                let system = self
                    .system(
                        problem,
                        nodes.clone(),
                        loosened(integrator, tol),
                        Some(loosened(integrator, coarse.jacobian_tolerance)),
                    )
                    .without_recorded_flows();
                let options = NonlinearOptions {
                    tolerance: nonlinear.tolerance.max(coarse.newton_tolerance),
                    correction_tolerance: if nonlinear.correction_tolerance > 0.0 {
                        nonlinear.correction_tolerance.max(100.0 * tol)
                    } else {
                        0.0
                    },
                    ..nonlinear.clone()
                };
                let outcome = run_newton(&system, x0.clone(), &options, None);
                let mut counters = system.counters();
                if let Ok(o) = outcome {
                    counters.newton_iterations = o.iterations;
                    if o.termination == nonlinear::Termination::Converged {
                        start = Some(o.x);
                        // The coarse matrix steers the fine stage's first step.
                        matrix = o.jacobian.filter(|_| nonlinear.jacobian_reuse.is_some());
                    }
                }
                spent.add(&counters);
            }
        }
        let jacobian = loosened(integrator, fast.jacobian_tolerance);
        let loose = jacobian != *integrator;
        let from_coarse = start.is_some();
        let system = self.system(
            problem,
            nodes.clone(),
            integrator.clone(),
            loose.then_some(jacobian),
        );
        let outcome = if loose && fast.polish {
            polished_newton(
                &system,
                start.unwrap_or_else(|| x0.clone()),
                nonlinear,
                matrix,
            )
        } else {
            run_newton(
                &system,
                start.unwrap_or_else(|| x0.clone()),
                nonlinear,
                matrix,
            )
        };
        let converged =
            matches!(&outcome, Ok(o) if o.termination == nonlinear::Termination::Converged);
        if converged || !(loose || from_coarse) {
            return self.finish(&system, outcome?, spent);
        }
        // The fast path did not converge: Newton from the guess at the full tolerances.
        let mut fine = system.counters();
        if let Ok(o) = &outcome {
            fine.newton_iterations = o.iterations;
        }
        spent.add(&fine);
        let system = self.system(problem, nodes, integrator.clone(), None);
        let outcome = run_newton(&system, x0, &self.options.nonlinear, None)?;
        self.finish(&system, outcome, spent)
    }

    /// The solution at the outcome of a Newton run on `system`, with `earlier` work added to
    /// its counters.
    fn finish<P: Plant>(
        &self,
        system: &ShootingSystem<'_, P>,
        outcome: nonlinear::NonlinearOutcome,
        earlier: SolveCounters,
    ) -> Result<Solution, ShootingError> {
        let method = format!(
            "multiple shooting ({}, {} intervals)",
            self.options.integrator.method,
            system.intervals()
        );
        let mut solution = system.build_solution(&outcome.x, method)?;
        let mut counters = system.counters();
        counters.newton_iterations = outcome.iterations;
        counters.add(&earlier);
        solution.counters = counters;
        solution.termination = outcome.termination;
        solution.log = outcome.log;
        solution.newton_matrix = outcome
            .jacobian
            .filter(|_| self.jacobian_reuse().is_some())
            .map(std::sync::Arc::new);
        Ok(solution)
    }
}

/// Newton (or LM, per `options`) on `system` from `x0`, with the banded linear solver and
/// Newton's first matrix `jacobian` when given; a failure is the typed failure the system
/// recorded, if any.
fn run_newton<P: Plant>(
    system: &ShootingSystem<'_, P>,
    x0: DVector<f64>,
    options: &NonlinearOptions,
    jacobian: Option<DMatrix<f64>>,
) -> Result<nonlinear::NonlinearOutcome, ShootingError> {
    let linear = BandedSolve::for_shooting(system.problem.dimension());
    nonlinear::solve_from_jacobian(system, x0, options, linear, jacobian)
        .map_err(|e| system.take_failure().unwrap_or(ShootingError::Nonlinear(e)))
}

/// How far below the requested tolerance Newton with approximate (loose) Jacobians iterates.
///
/// Exact Newton converges quadratically: the step that first meets `‖r‖∞ ≤ tolerance` usually
/// lands many orders below it, and quantities derived from the solution (the cost, `λ(t0)`)
/// carry that accuracy. With a Jacobian of relative error `δ` the convergence is linear with
/// factor ≈ `δ` and the first iterate inside the tolerance sits just inside it; a cost of
/// `O(100)` then moves by `O(1e-8)`. One more step (a residual and a loose Jacobian, the
/// cheapest iteration there is) restores the accuracy of exact Newton.
const POLISH_FACTOR: f64 = 1e-3;

/// At most this many polishing steps follow convergence with approximate Jacobians.
const POLISH_STEPS: u64 = 2;

/// Step reductions of a polishing step: a polish that does not contract at once has reached
/// the integration noise, and the converged iterate stands.
const POLISH_BACKTRACKS: u32 = 1;

/// [`run_newton`] for a system with approximate Jacobians: Newton to the requested tolerance,
/// then at most [`POLISH_STEPS`] more steps towards `POLISH_FACTOR × tolerance` from there (a
/// separate run, so a polish that stalls in the integration noise costs two steps at most and
/// never loses the converged iterate).
fn polished_newton<P: Plant>(
    system: &ShootingSystem<'_, P>,
    x0: DVector<f64>,
    options: &NonlinearOptions,
    jacobian: Option<DMatrix<f64>>,
) -> Result<nonlinear::NonlinearOutcome, ShootingError> {
    let first = run_newton(system, x0, options, jacobian)?;
    let target = options.tolerance * POLISH_FACTOR;
    // Within a decade of the polish's target the residual is integration noise already.
    if first.termination != nonlinear::Termination::Converged
        || first.iterations == 0
        || first.residual_norm <= 10.0 * target
    {
        return Ok(first);
    }
    let tight = NonlinearOptions {
        tolerance: target,
        max_iterations: POLISH_STEPS,
        // A polish in the integration noise stops instead of backtracking.
        max_backtracks: options.max_backtracks.min(POLISH_BACKTRACKS),
        ..options.clone()
    };
    let matrix = first
        .jacobian
        .clone()
        .filter(|_| options.jacobian_reuse.is_some());
    let polish = match run_newton(system, first.x.clone(), &tight, matrix) {
        Ok(p) if p.residual_norm <= first.residual_norm => p,
        // A failed or worse polish keeps the converged iterate.
        _ => return Ok(first),
    };
    let mut log = first.log;
    log.extend(polish.log);
    Ok(nonlinear::NonlinearOutcome {
        iterations: first.iterations + polish.iterations,
        residual_evaluations: first.residual_evaluations + polish.residual_evaluations,
        jacobian_evaluations: first.jacobian_evaluations + polish.jacobian_evaluations,
        initial_residual_norm: first.initial_residual_norm,
        termination: nonlinear::Termination::Converged,
        log,
        ..polish
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cases::mass_spring;
    use crate::nonlinear::LinearSolve;

    /// Test case I on the default nodes, with a point of the shooting unknowns away from the
    /// solution.
    fn test_case_one_point(
        robust: bool,
    ) -> (Problem<mass_spring::MassSpring>, Vec<f64>, DVector<f64>) {
        let problem = mass_spring::problem(robust).expect("valid");
        let d = problem.dimension();
        let nodes = ShootingOptions::default()
            .node_times(problem.t0(), problem.tf())
            .expect("valid");
        let kk = nodes.len() - 1;
        let x = DVector::from_fn(d * kk, |i, _| 0.3 * ((i as f64) * 0.7).sin());
        (problem, nodes, x)
    }

    #[test]
    fn banded_solve_matches_dense_lu_on_the_shooting_jacobian() {
        for robust in [false, true] {
            let (problem, nodes, x) = test_case_one_point(robust);
            let d = problem.dimension();
            let system = ShootingSystem::new(&problem, nodes, IntegratorOptions::default(), false);
            let (r, j) = system.evaluate(&x, true).expect("integrates");
            let j = j.expect("jacobian");
            let banded = BandedSolve::for_shooting(d).solve(&j, &r).expect("regular");
            let dense = j.clone().lu().solve(&r).expect("regular");
            let err = (&banded - &dense).amax() / dense.amax();
            assert!(err < 1e-10, "banded vs dense LU differ by {err:e}");
            // The Jacobian has no entry outside the band the solver assumes.
            let band = BandedSolve::for_shooting(d);
            for rr in 0..j.nrows() {
                for cc in 0..j.ncols() {
                    if j[(rr, cc)] != 0.0 {
                        assert!(
                            cc + band.lower >= rr && cc <= rr + band.upper,
                            "({rr},{cc})"
                        );
                    }
                }
            }
        }
    }

    /// Jacobian reuse (the fast path's default) saves variational integrations and lands on
    /// the same plan as a Jacobian at every iteration: test case I, nominal and robust chain.
    #[test]
    fn jacobian_reuse_saves_jacobians_and_keeps_the_plan() {
        use crate::robust::{RobustOptions, solve_robust};
        let reuse = MultipleShooting::default();
        let every = MultipleShooting::new(ShootingOptions {
            fast_path: Some(FastPath {
                jacobian_reuse: None,
                ..FastPath::default()
            }),
            ..ShootingOptions::default()
        })
        .expect("valid");
        let robust = mass_spring::problem(true).expect("valid");
        let nominal = robust.nominal();
        let a = reuse.solve(&nominal, &Guess::Default).expect("solves");
        let b = every.solve(&nominal, &Guess::Default).expect("solves");
        assert!(a.converged() && b.converged());
        assert!(
            (a.cost - b.cost).abs() <= 1e-9 * b.cost,
            "{} vs {}",
            a.cost,
            b.cost
        );
        assert!(a.residual_norm <= 1e-10);
        assert!(
            a.counters.jacobian_evaluations < b.counters.jacobian_evaluations,
            "{} vs {}",
            a.counters.jacobian_evaluations,
            b.counters.jacobian_evaluations
        );
        // The solution brings its last Newton matrix for a warm start.
        let d = a.newton_matrix.as_ref().map(|j| j.shape());
        assert_eq!(d, Some((nominal.dimension() * 4, nominal.dimension() * 4)));
        let warm = reuse.solve(&nominal, &Guess::Solution(&a)).expect("solves");
        assert_eq!(warm.counters.jacobian_evaluations, 0);
        assert!((warm.cost - b.cost).abs() <= 1e-9 * b.cost);
        let options = RobustOptions::default();
        let ra = solve_robust(&robust, &reuse, &options).expect("solves");
        let rb = solve_robust(&robust, &every, &options).expect("solves");
        let (ja, jb) = (ra.robust.cost, rb.robust.cost);
        assert!((ja - jb).abs() <= 1e-9 * jb, "{ja} vs {jb}");
        assert!(ra.robust.residual_norm <= 1e-10);
        let (ka, kb) = (
            ra.counters.jacobian_evaluations,
            rb.counters.jacobian_evaluations,
        );
        assert!(ka < kb, "{ka} vs {kb}");
    }

    /// The residual at the unknowns of the last residual evaluation comes back without an
    /// integration and equal to it; other unknowns are integrated.
    #[test]
    fn a_repeated_residual_is_not_integrated_again() {
        use argmin::core::Operator;
        let (problem, nodes, x) = test_case_one_point(false);
        let system = ShootingSystem::new(&problem, nodes, IntegratorOptions::default(), false);
        let first = system.apply(&x).expect("integrates");
        let steps = system.counters().integration_steps;
        assert!(steps > 0);
        let again = system.apply(&x).expect("cached");
        assert_eq!(first, again);
        assert_eq!(system.counters().integration_steps, steps);
        assert_eq!(system.counters().residual_evaluations, 1);
        let mut y = x.clone();
        y[0] += 1e-3;
        let other = system.apply(&y).expect("integrates");
        assert!(system.counters().integration_steps > steps);
        assert_eq!(system.counters().residual_evaluations, 2);
        assert!((&other - &first).amax() > 0.0);
    }

    #[test]
    fn jacobian_pattern_matches_the_assembled_jacobian() {
        let problem = mass_spring::problem(true).expect("valid");
        let d = problem.dimension();
        let options = ShootingOptions {
            nodes: Nodes::Uniform(3),
            ..Default::default()
        };
        let nodes = options.node_times(0.0, 2.0).expect("valid");
        let system = ShootingSystem::new(&problem, nodes, IntegratorOptions::default(), false);
        let x = DVector::from_fn(3 * d, |i, _| 0.1 + 0.01 * i as f64);
        let (_, j) = system.evaluate(&x, true).expect("integrates");
        let j = j.expect("jacobian");
        let (b0, bf) = problem.boundary_jacobians(&vec![0.0; d]);
        let pattern = jacobian_pattern(3, &b0, &bf);
        let mut structural = 0;
        for r in 0..j.nrows() {
            for c in 0..j.ncols() {
                if j[(r, c)] != 0.0 {
                    assert!(pattern[(r, c)], "nonzero outside the pattern at ({r}, {c})");
                }
                structural += usize::from(pattern[(r, c)]);
            }
        }
        // d/2 + d/2 boundary rows with one entry each (all components fixed) plus the
        // continuity blocks: 2 blocks of d×d Φ and d entries of -I each; the final block
        // B_f Φ is dense in its d/2 rows.
        let half = d / 2;
        assert_eq!(structural, half + 2 * (d * d + d) + half * d);
    }

    #[test]
    fn bad_node_options_are_errors() {
        let bad = ShootingOptions {
            nodes: Nodes::Times(vec![0.0, 1.5, 1.0, 2.0]),
            ..Default::default()
        };
        assert!(matches!(
            bad.node_times(0.0, 2.0),
            Err(ShootingError::InvalidOption { name: "nodes", .. })
        ));
        let zero = ShootingOptions {
            nodes: Nodes::Uniform(0),
            ..Default::default()
        };
        assert!(MultipleShooting::new(zero).is_err());
    }

    #[test]
    fn guess_of_the_wrong_dimension_is_an_error() {
        let problem = mass_spring::problem(true).expect("valid");
        let f = |_t: f64| DVector::zeros(3);
        let err = MultipleShooting::default()
            .solve(&problem, &Guess::Function(&f))
            .expect_err("must fail");
        assert!(matches!(
            err,
            ShootingError::GuessDimension {
                expected: 8,
                found: 3
            }
        ));
        let nan = |_t: f64| DVector::from_element(8, f64::NAN);
        let err = MultipleShooting::default()
            .solve(&problem, &Guess::Function(&nan))
            .expect_err("must fail");
        assert!(matches!(err, ShootingError::GuessNonFinite { node: 0 }));
    }
}
