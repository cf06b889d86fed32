//! Direct single shooting on the event-driven plant of any [`FrictionPlant`]: plans whose
//! boundary and sensitivity conditions hold on the exact stick–slip simulator itself.
//!
//! The indirect planners of [`super::plan`] need the arc structure of a plan (which arcs slide
//! forward or backward, which rest) before they can write the junction conditions. The direct
//! method does not. The control is a continuous piecewise-linear function on a uniform grid,
//! and every evaluation runs [`super::simulate()`], with stiction, sticking, reversals and
//! breakaway. The structure is then read off the simulation's mode history
//! ([`DirectPlan::structure`]). It serves two purposes:
//!
//! * an **independent check** of the indirect plans: with [`SensitivityConditions::None`] it
//!   solves the nominal exact-friction problem by a different method, and its cost converges to
//!   the indirect `J*` as the grid is refined;
//! * a **route to robust plans whose structure is not known**: the robust plan of the cart of
//!   [`crate::cases::cart_friction`] reverses four times, a structure that the indirect
//!   multi-arc planner does not reach. [`plan_robust`] plans it for any plant: from the
//!   one-mode robust arc of the indirect planner, with the generated after-stick conditions and
//!   a feasibility-first penalty.
//!
//! # Problem
//!
//! With `N` intervals of length `h = tf/N`, nodes `t_i = i h` and hat functions `φ_i`, the
//! control is `u(t) = Σ_i U_i φ_i(t)` (`U_i ∈ ℝ^{n_u}`), and the unknowns are the `U_i`:
//!
//! ```text
//! min  J(U) = ∫₀^tf L(t, x, u) dt
//! s.t. x(tf; η₀) = x_f,     C S_j(tf) = 0  for every desensitized parameter η_j,
//! ```
//!
//! where `x(t; η)` is the event-driven flow from `x0` under `u`, `S_j = ∂x/∂η_j`, and the rows
//! of `C` are the [`SensitivityConditions`] (none, all of `S`, some components, or any linear
//! combinations, such as the after-stick conditions of
//! [`super::plan::conditions::after_stick_conditions`]).
//!
//! # The cost as a sum of squares
//!
//! For a plant whose cost is quadratic in `u` ([`FrictionPlant::cost_quadratic_in_control`]),
//! `L = ½ uᵀ R u + L_r(t, x, u)`, with `R = ∂²L/∂u²` read off `L` by polarisation at
//! `(0, x0)` (exact for a quadratic: `R_ab = L(e_a + e_b) − L(e_a) − L(e_b) + L(0)`). Then
//!
//! ```text
//! ∫ ½ uᵀ R u dt = ½ Uᵀ (M ⊗ R) U,   M_ij = ∫ φ_i φ_j dt   (exact: the mass matrix),
//! ∫ L_r dt ≈ Σ_k w_k L_r(t_k)        (Simpson's rule on the dense output, K intervals),
//! ```
//!
//! and `J = ½‖Lᵀ U‖² + ½ Σ_k w_k ρ_k²` with `M ⊗ R = L Lᵀ` and `ρ_k = √(2 L_r(t_k))` (the plant's
//! `L_r` must be non-negative), or `ρ(t, x)` given by the caller ([`StateResiduals`]) when
//! `L_r = ½|ρ|²` has a smooth square root (the flexible link's `(Γ/c)²/2`). For the cart
//! `L = u²/2`, `R = 1` and `L_r ≡ 0`: the cost is exact.
//!
//! # Sensitivities
//!
//! `S_j(tf)` is the sensitivity of the *real* flow, jumps included:
//!
//! * by central differences of the simulator ([`SensitivityMethod::CentralDifference`],
//!   the default): `S_j ≈ (x(tf; η + h_j e_j) − x(tf; η − h_j e_j)) / (2 h_j)`,
//!   `h_j = step·max(|η_j|, 1)`. Where the plant sticks, the saltation of the stick is in it
//!   automatically, and a final rest absorbs the slip-velocity sensitivity by itself;
//! * or by the event sensitivities of [`super::sensitivities()`] ([`SensitivityMethod::Events`]):
//!   exact at `η₀`, through the saltation matrices of every event.
//!
//! # Method
//!
//! An augmented Lagrangian on the constraints `g(U) = [x(tf) − x_f; C S(tf)]`: the outer loop
//! updates the multiplier estimates `μ ← μ + ρ g` (and raises the penalty `ρ` ten-fold while
//! `‖g‖∞` does not fall by four); the inner loop minimises
//!
//! ```text
//! ½ ‖[√ρ (g + μ/ρ);  Lᵀ U;  √w_k ρ_k]‖²
//! ```
//!
//! by the library's Levenberg–Marquardt ([`crate::nonlinear::LevenbergMarquardt`], with
//! Marquardt's scaled damping `μ (I + diag JᵀJ)`, since the penalty rows dwarf the cost rows,
//! and stopped by its merit tolerance, since the residual does not vanish). The Jacobian of `g`
//! and `ρ` with respect to the grid values is taken by forward differences, one column per grid
//! value, in parallel (rayon); the mass rows are constant. The hat function of node `i` is zero
//! before `t_{i−1}`, so a column's simulations (the nominal one and the `η ± h` ones) restart at
//! `t_{i−1}` from the base point's states there, which every evaluation keeps at the grid nodes,
//! and the cost samples before `t_{i−1}` are the base's: on average half the integration, and
//! the same values up to the simulator's noise (the nodes are breakpoints, where the simulator
//! re-classifies the mode anyway). Between those evaluations the inner LM updates the matrix
//! by Broyden's formula after every well-predicted step, at most
//! [`DirectOptions::broyden_updates`] times in a row, and evaluates it afresh when an updated
//! matrix gives no acceptable step. A trial control whose simulation fails (chattering, an
//! integrator failure) is a rejected step, not an error. The iteration stops when `‖g‖∞` is
//! below [`DirectOptions::tolerance`]; if the multiplier iterations end above it, a few
//! least-norm Gauss–Newton steps on the constraints alone follow
//! ([`DirectOptions::restoration_steps`]). The stop tests feasibility only, not stationarity:
//! the cost is that of a feasible point of the last inner minimisation (for the cart's robust
//! plan within about 1 % of the best found, `docs/cart_friction.md`).

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use argmin::core::{Error as ArgminError, Jacobian, Operator};
use nalgebra::{DMatrix, DVector};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::plan::{AfterStick, ArcSpan, FrictionTask, PlanOptions, plan_robust_one_mode};
use super::{FrictionPlant, Mode};
use crate::hybrid::{HybridError, HybridOptions, HybridSimulation};
use crate::integrate::IntegratorOptions;
use crate::nonlinear::{self, NonlinearError, NonlinearMethod, NonlinearOptions};

/// Which linear conditions `C S_j(tf) = 0` a direct plan imposes on the terminal sensitivity of
/// every desensitized parameter.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum SensitivityConditions {
    /// None: the nominal problem.
    None,
    /// All of `S(tf)`.
    Full,
    /// The listed components of `S(tf)`.
    Components(Vec<usize>),
    /// The rows of `C`, each of length `n` (e.g. [`super::plan::AfterStick::conditions`]).
    Rows(Vec<Vec<f64>>),
}

impl SensitivityConditions {
    /// The matrix `C` for `n` states (no rows for [`SensitivityConditions::None`]).
    pub fn matrix(&self, n: usize) -> Result<DMatrix<f64>, DirectError> {
        match self {
            SensitivityConditions::None => Ok(DMatrix::zeros(0, n)),
            SensitivityConditions::Full => Ok(DMatrix::identity(n, n)),
            SensitivityConditions::Components(list) => {
                let mut c = DMatrix::zeros(list.len(), n);
                for (r, &i) in list.iter().enumerate() {
                    if i >= n || list[..r].contains(&i) {
                        return Err(DirectError::InvalidTask(format!(
                            "sensitivity component {i} is out of range or repeated ({n} states)"
                        )));
                    }
                    c[(r, i)] = 1.0;
                }
                Ok(c)
            }
            SensitivityConditions::Rows(rows) => {
                let mut c = DMatrix::zeros(rows.len(), n);
                for (r, row) in rows.iter().enumerate() {
                    if row.len() != n || row.iter().any(|v| !v.is_finite()) {
                        return Err(DirectError::InvalidTask(format!(
                            "condition row {r} must hold {n} finite values"
                        )));
                    }
                    for (i, &v) in row.iter().enumerate() {
                        c[(r, i)] = v;
                    }
                }
                Ok(c)
            }
        }
    }
}

/// How `S(tf)` is computed (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum SensitivityMethod {
    /// Central differences of the simulator with the relative step
    /// [`DirectOptions::parameter_step`].
    CentralDifference,
    /// The event sensitivities of [`super::sensitivities()`].
    Events,
}

/// `(t, x, ρ)`: writes `ρ(t, x)` into the slice (see [`StateResiduals`]).
pub type StateResidualFn = Arc<dyn Fn(f64, &[f64], &mut [f64]) + Send + Sync>;

/// The state part of the running cost as squares, `L − ½ uᵀ R u = ½ |ρ(t, x)|²`, for plants
/// whose `√(2 L_r)` is not smooth where it vanishes (see the module docs).
#[derive(Clone)]
pub struct StateResiduals {
    /// Number of components of `ρ`.
    pub count: usize,
    /// `ρ(t, x)` into the slice (length [`Self::count`]).
    pub residuals: StateResidualFn,
}

impl std::fmt::Debug for StateResiduals {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "StateResiduals({})", self.count)
    }
}

/// Options of [`plan`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct DirectOptions {
    /// Intervals of the control grid on `[0, tf]`, 2 to 1000 (default 60).
    pub intervals: usize,
    /// How `S(tf)` is computed (default central differences).
    pub sensitivity: SensitivityMethod,
    /// Relative step `h_j / max(|η_j|, 1)` of the central differences, in `(0, 0.5)`
    /// (default `1e-3`).
    pub parameter_step: f64,
    /// Step in the grid values of the forward-difference Jacobian (default `1e-5`).
    pub control_step: f64,
    /// Simpson intervals for `∫ L_r dt`, even, 2 to 100 000 (default 400).
    pub cost_samples: usize,
    /// Largest constraint violation `‖g‖∞` accepted (default `1e-9`).
    pub tolerance: f64,
    /// First penalty `ρ` (default 100).
    pub initial_penalty: f64,
    /// Levenberg–Marquardt iterations per outer iteration (default 60).
    pub inner_iterations: u64,
    /// Outer (multiplier) iterations (default 12).
    pub outer_iterations: usize,
    /// Relative merit decrease that ends an inner solve (default `1e-13`).
    pub merit_tolerance: f64,
    /// Broyden updates of the Jacobian between finite-difference evaluations in the inner
    /// solves ([`NonlinearOptions::broyden_updates`]; default 6; 0 evaluates a Jacobian, one
    /// column of simulations per grid value, at every iteration). Measured: the link's robust
    /// plan 13 146 → 8 793 simulations, the cart's 62 847 → 15 132 (`docs/performance.md`).
    pub broyden_updates: u32,
    /// Restoration steps when the multiplier iterations end above the tolerance: least-norm
    /// Gauss–Newton steps on the constraints alone, `δ = −Gᵀ(GGᵀ)⁻¹ g` with a backtracking line
    /// search on `‖g‖∞`, `G` by forward differences with a step of `control_step / 100`
    /// (default 8; 0 turns it off). The cost moves by `O(‖g‖)`. Where the event-driven plant
    /// is not smooth (a stick of vanishing length at a reversal, as in the cart's robust plan)
    /// the multiplier iteration can stall at `‖g‖ ≈ 1e-6` near a kink; these steps reach the
    /// tolerance.
    pub restoration_steps: usize,
    /// Restarts from the last iterate, with fresh multipliers and the first penalty, when an
    /// attempt ends above the tolerance (default 1). Near a kink of the event-driven flow
    /// (the cart's robust plan reverses through a stick of 0.1 ms) the multiplier iteration can
    /// stall at `‖g‖ ≈ 1e-8 … 1e-7` depending on the last bits of its start; the second
    /// attempt from that nearly feasible point converges (`docs/cart_friction.md`).
    pub restarts: usize,
    /// The event-driven simulator (default: tsit45, `rtol = atol = 1e-11`); the grid nodes are
    /// added to its breakpoints.
    pub simulation: HybridOptions,
    /// `Some(w)`: the sensitivity conditions are not imposed but penalised, `½ w Σ_j |C S_j(tf)|²`
    /// added to the objective (the reported [`DirectPlan::cost`] stays `J`); only
    /// `x(tf; η₀) = x_f` is a constraint. `w → ∞` gives the hard conditions back, `w = 0` the
    /// nominal plan: a family that trades effort against the conditions continuously (default
    /// `None`, the hard conditions).
    pub soft_conditions: Option<f64>,
}

impl Default for DirectOptions {
    fn default() -> Self {
        Self {
            intervals: 60,
            sensitivity: SensitivityMethod::CentralDifference,
            parameter_step: 1e-3,
            control_step: 1e-5,
            cost_samples: 400,
            tolerance: 1e-9,
            initial_penalty: 100.0,
            inner_iterations: 60,
            outer_iterations: 12,
            merit_tolerance: 1e-13,
            broyden_updates: 6,
            restoration_steps: 8,
            restarts: 1,
            simulation: HybridOptions {
                integrator: IntegratorOptions {
                    rtol: 1e-11,
                    atol: 1e-11,
                    ..IntegratorOptions::default()
                },
                ..HybridOptions::default()
            },
            soft_conditions: None,
        }
    }
}

impl DirectOptions {
    /// Checks the options ([`DirectError::InvalidOption`]).
    pub fn validate(&self) -> Result<(), DirectError> {
        let bad =
            |name: &'static str, value: String| Err(DirectError::InvalidOption { name, value });
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if !(2..=1000).contains(&self.intervals) {
            return bad("intervals", self.intervals.to_string());
        }
        if !(positive(self.parameter_step) && self.parameter_step < 0.5) {
            return bad("parameter_step", self.parameter_step.to_string());
        }
        if !positive(self.control_step) {
            return bad("control_step", self.control_step.to_string());
        }
        if self.cost_samples < 2 || self.cost_samples % 2 == 1 || self.cost_samples > 100_000 {
            return bad("cost_samples", self.cost_samples.to_string());
        }
        if !positive(self.tolerance) {
            return bad("tolerance", self.tolerance.to_string());
        }
        if !positive(self.initial_penalty) {
            return bad("initial_penalty", self.initial_penalty.to_string());
        }
        if self.inner_iterations == 0 || self.outer_iterations == 0 {
            return bad(
                "inner_iterations/outer_iterations",
                format!("{}/{}", self.inner_iterations, self.outer_iterations),
            );
        }
        if !(self.merit_tolerance.is_finite() && (0.0..1.0).contains(&self.merit_tolerance)) {
            return bad("merit_tolerance", self.merit_tolerance.to_string());
        }
        if let Some(w) = self.soft_conditions
            && !(w.is_finite() && w >= 0.0)
        {
            return bad("soft_conditions", w.to_string());
        }
        if self.restarts > 100 {
            return bad("restarts", self.restarts.to_string());
        }
        self.simulation
            .validate()
            .map_err(|e| DirectError::InvalidOption {
                name: "simulation",
                value: e.to_string(),
            })
    }
}

/// Failures of [`plan`].
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DirectError {
    /// An option is out of range.
    #[error("invalid option {name} = {value}")]
    InvalidOption {
        /// Its name.
        name: &'static str,
        /// Its value.
        value: String,
    },
    /// The task does not fit the plant (dimensions, parameter names, conditions, cost).
    #[error("invalid task: {0}")]
    InvalidTask(String),
    /// The guess is not finite.
    #[error("invalid guess: {0}")]
    InvalidGuess(String),
    /// The indirect plan that seeds [`plan_robust`] failed.
    #[error("the guess of the robust direct plan: {0}")]
    Guess(#[source] Box<super::plan::FrictionPlanError>),
    /// A simulation of the real plant failed (at the guess or at an accepted iterate).
    #[error(transparent)]
    Simulation(#[from] HybridError),
    /// The inner Levenberg–Marquardt solve failed.
    #[error(transparent)]
    Solver(#[from] NonlinearError),
    /// The constraints were not met; the last iterate is attached.
    #[error(
        "direct plan did not converge: constraint violation {violation:e} after {iterations} iterations"
    )]
    NotConverged {
        /// Largest violation of the constraints.
        violation: f64,
        /// Levenberg–Marquardt iterations done.
        iterations: u64,
        /// The last iterate.
        last: Box<DirectPlan>,
    },
}

/// One arc of a direct plan's structure, from the simulator's mode history.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct DirectArc {
    /// The friction mode.
    pub mode: Mode,
    /// Start \[s\].
    pub t_start: f64,
    /// End \[s\].
    pub t_end: f64,
}

/// A plan of the direct method: a continuous piecewise-linear control on a uniform grid.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct DirectPlan {
    /// End of the horizon \[s\]; `u = 0` after it.
    pub tf: f64,
    /// The control at the grid nodes `t_i = i tf / N`: `controls[i]` is `U_i`.
    pub controls: Vec<Vec<f64>>,
    /// The parameters the plan was made for.
    pub parameters: Vec<f64>,
    /// The desensitized parameters (indices).
    pub desensitize: Vec<usize>,
    /// `J` on the real plant at the nominal parameters.
    pub cost: f64,
    /// `x(tf) − x_f` at the nominal parameters.
    pub terminal_error: Vec<f64>,
    /// `S_j(tf)` of the real plant, one column per desensitized parameter (empty without
    /// sensitivity conditions).
    pub sensitivity: Vec<Vec<f64>>,
    /// The rows of `C`.
    pub conditions: Vec<Vec<f64>>,
    /// Largest violation `‖g‖∞` of the constraints.
    pub violation: f64,
    /// Levenberg–Marquardt iterations.
    pub iterations: u64,
    /// Simulations of the real plant run (sensitivity runs count once).
    pub simulations: usize,
    /// Every arc on `[0, tf]` at the nominal parameters, from the simulator's mode history.
    pub arcs: Vec<DirectArc>,
}

impl DirectPlan {
    /// Number of grid intervals `N`.
    pub fn intervals(&self) -> usize {
        self.controls.len().saturating_sub(1)
    }

    /// The grid nodes, where `u` has kinks.
    pub fn nodes(&self) -> Vec<f64> {
        grid(self.intervals(), self.tf)
    }

    /// The control `u(t)` into `u`: linear between the nodes, `0` outside `[0, tf]`.
    pub fn control_into(&self, t: f64, u: &mut [f64]) {
        let nu = self.controls.first().map_or(0, Vec::len);
        let flat: Vec<f64> = self.controls.iter().flatten().copied().collect();
        interpolate(&flat, nu, self.tf, t, u);
    }

    /// The control `u(t)`.
    pub fn control(&self, t: f64) -> Vec<f64> {
        let mut u = vec![0.0; self.controls.first().map_or(0, Vec::len)];
        self.control_into(t, &mut u);
        u
    }

    /// Applies the plan (and `u = 0` after `tf`) to the event-driven `plant` with
    /// `parameters`, from `x0` at 0 to `t_end` ([`super::apply_plan`], the nodes as
    /// breakpoints).
    pub fn apply<P: FrictionPlant>(
        &self,
        plant: &P,
        parameters: &[f64],
        x0: &[f64],
        t_end: f64,
        options: &HybridOptions,
    ) -> Result<HybridSimulation<Mode>, HybridError> {
        let mut options = options.clone();
        options.breakpoints.extend(self.nodes());
        let nu = self.controls.first().map_or(0, Vec::len);
        let flat: Vec<f64> = self.controls.iter().flatten().copied().collect();
        super::apply_plan(
            plant,
            parameters,
            x0,
            0.0,
            self.tf,
            t_end,
            |t, u| interpolate(&flat, nu, self.tf, t, u),
            &options,
        )
    }

    /// The arc structure with arcs shorter than `min_duration` dropped and neighbours of the
    /// same mode merged.
    pub fn structure(&self, min_duration: f64) -> Vec<DirectArc> {
        let mut merged: Vec<DirectArc> = Vec::with_capacity(self.arcs.len());
        for a in self
            .arcs
            .iter()
            .filter(|a| a.t_end - a.t_start >= min_duration)
        {
            match merged.last_mut() {
                Some(last) if last.mode == a.mode => last.t_end = a.t_end,
                _ => merged.push(*a),
            }
        }
        merged
    }

    /// Number of reversals (a slide followed directly by a slide in the other direction) and
    /// of rests (stuck arcs) of [`Self::structure`]`(min_duration)`.
    pub fn reversals_and_rests(&self, min_duration: f64) -> (usize, usize) {
        let s = self.structure(min_duration);
        let reversals = s
            .windows(2)
            .filter(|w| w[0].mode != Mode::Stuck && w[1].mode != Mode::Stuck)
            .count();
        let rests = s.iter().filter(|a| a.mode == Mode::Stuck).count();
        (reversals, rests)
    }
}

/// The difference step of the restoration's Jacobian, relative to
/// [`DirectOptions::control_step`]. The cart's robust iterate that stalls at `‖g‖ = 6e-7`
/// stays there with the step `1e-5` (the line search fails on the second step: the differences
/// straddle a kink) and reaches `2e-10` in two steps with `1e-7` or `1e-8`.
const RESTORATION_STEP_FACTOR: f64 = 1e-2;

/// The least-norm `δ` with `G δ = −g` (`G` of full row rank): `δ = −Gᵀ (G Gᵀ)⁻¹ g`, `None`
/// when `G Gᵀ` is singular.
fn minimum_norm_step(g: &DMatrix<f64>, value: &DVector<f64>) -> Option<DVector<f64>> {
    let ggt = g * g.transpose();
    let y = ggt.cholesky()?.solve(value);
    let step = -(g.transpose() * y);
    step.iter().all(|v| v.is_finite()).then_some(step)
}

/// The nodes `t_i = i tf / N`, `i = 0 … N`, of a uniform control grid.
pub(crate) fn grid(intervals: usize, tf: f64) -> Vec<f64> {
    (0..=intervals)
        .map(|i| tf * i as f64 / intervals as f64)
        .collect()
}

/// `u(t)` from node-major values (`values[i nu + a]` is `u_a(t_i)`), linear between nodes, 0
/// outside `[0, tf]`.
pub(crate) fn interpolate(values: &[f64], nu: usize, tf: f64, t: f64, u: &mut [f64]) {
    let n = (values.len() / nu.max(1)).saturating_sub(1);
    if n == 0 || !(0.0..=tf).contains(&t) {
        u.fill(0.0);
        return;
    }
    let x = (t / tf * n as f64).clamp(0.0, n as f64);
    let i = (x.floor() as usize).min(n - 1);
    let s = x - i as f64;
    for (a, ua) in u.iter_mut().enumerate().take(nu) {
        *ua = values[i * nu + a] * (1.0 - s) + values[(i + 1) * nu + a] * s;
    }
}

/// Simpson weights on `m` (even) intervals of `[0, tf]`.
fn simpson(m: usize, tf: f64) -> Vec<f64> {
    let h = tf / m as f64;
    (0..=m)
        .map(|j| {
            h / 3.0
                * if j == 0 || j == m {
                    1.0
                } else if j % 2 == 1 {
                    4.0
                } else {
                    2.0
                }
        })
        .collect()
}

/// The mass matrix `∫ φ_i φ_j dt` of the hat functions of a uniform grid.
fn mass_matrix(intervals: usize, tf: f64) -> DMatrix<f64> {
    let h = tf / intervals as f64;
    let mut m = DMatrix::zeros(intervals + 1, intervals + 1);
    for i in 0..intervals {
        m[(i, i)] += h / 3.0;
        m[(i + 1, i + 1)] += h / 3.0;
        m[(i, i + 1)] += h / 6.0;
        m[(i + 1, i)] += h / 6.0;
    }
    m
}

/// `R = ∂²L/∂u²` by polarisation at `(0, x0)` (exact when `L` is quadratic in `u`).
fn control_hessian<P: FrictionPlant>(plant: &P, x0: &[f64], nu: usize) -> DMatrix<f64> {
    let cost = |u: &[f64]| -> f64 { plant.running_cost(0.0, x0, u) };
    let unit = |a: usize, b: usize| -> Vec<f64> {
        let mut u = vec![0.0; nu];
        u[a] += 1.0;
        u[b] += 1.0;
        u
    };
    let e = |a: usize| unit(a, a).iter().map(|v| v / 2.0).collect::<Vec<f64>>();
    let zero = cost(&vec![0.0; nu]);
    DMatrix::from_fn(nu, nu, |a, b| {
        cost(&unit(a, b)) - cost(&e(a)) - cost(&e(b)) + zero
    })
}

/// What one evaluation of a control gives.
struct Outputs {
    /// `g = [x(tf) − x_f; vec(C S)]`.
    constraints: DVector<f64>,
    /// `ρ_k` at the Simpson nodes, node-major (unweighted).
    cost: DVector<f64>,
    /// `Σ w_k L_r(t_k)`.
    rest_cost: f64,
    /// `S(tf)`, `n × q` (empty without conditions).
    sensitivity: DMatrix<f64>,
    /// `√w vec(C S)` for penalised conditions (empty when they are imposed).
    soft: DVector<f64>,
    /// The nominal simulation (kept only when asked).
    simulation: Option<HybridSimulation<Mode>>,
    /// `L_r(t_k)` at the Simpson nodes (unweighted).
    rest: Vec<f64>,
    /// The states of every simulation (the nominal one, then `η_j ± h_j` for each desensitized
    /// parameter) at the grid nodes, from which a difference quotient restarts
    /// ([`Evaluator::column_outputs`]); empty when the outputs cannot serve as a base.
    checkpoints: Vec<Vec<DVector<f64>>>,
}

struct Evaluator<'a, P> {
    plant: &'a P,
    x0: Vec<f64>,
    xf: Vec<f64>,
    tf: f64,
    /// The grid nodes `t_i`.
    nodes: Vec<f64>,
    nu: usize,
    parameters: Vec<f64>,
    desensitize: Vec<usize>,
    steps: Vec<f64>,
    conditions: DMatrix<f64>,
    method: SensitivityMethod,
    simulation: HybridOptions,
    samples: Vec<f64>,
    r: DMatrix<f64>,
    residuals: Option<StateResiduals>,
    residual_count: usize,
    weights: Vec<f64>,
    simulations: AtomicUsize,
    /// `Some(w)`: the conditions are penalised ([`DirectOptions::soft_conditions`]).
    soft: Option<f64>,
}

impl<P: FrictionPlant + Sync> Evaluator<'_, P> {
    fn constraint_count(&self) -> usize {
        self.xf.len() + self.hard_conditions()
    }

    /// Rows of `vec(C S)`.
    fn condition_count(&self) -> usize {
        self.conditions.nrows() * self.desensitize.len()
    }

    /// Rows of `vec(C S)` among the constraints.
    fn hard_conditions(&self) -> usize {
        if self.soft.is_some() {
            0
        } else {
            self.condition_count()
        }
    }

    /// Rows of `√w vec(C S)` in the objective.
    fn soft_conditions(&self) -> usize {
        self.condition_count() - self.hard_conditions()
    }

    /// The event-driven simulation under the control values `u` with the parameters `p`, from
    /// `start = (node j, x(t_j))` (or from `x0` at 0) to `tf`.
    fn simulate(
        &self,
        u: &[f64],
        p: &[f64],
        start: Option<(usize, &DVector<f64>)>,
    ) -> Result<HybridSimulation<Mode>, HybridError> {
        self.simulations.fetch_add(1, Ordering::Relaxed);
        let nu = self.nu;
        let tf = self.tf;
        let (t0, x0) = match start {
            Some((j, x)) => (self.nodes[j], x.as_slice()),
            None => (0.0, self.x0.as_slice()),
        };
        super::simulate(
            self.plant,
            p,
            x0,
            t0,
            tf,
            |t, out| interpolate(u, nu, tf, t, out),
            &self.simulation,
        )
    }

    fn node_states(&self, sim: &HybridSimulation<Mode>) -> Vec<DVector<f64>> {
        self.nodes
            .iter()
            .map(|&t| sim.trajectory.state(t))
            .collect()
    }

    fn outputs(&self, u: &[f64], keep: bool) -> Result<Outputs, DirectError> {
        self.outputs_from(u, keep, None)
    }

    /// The outputs at `u`, which differs from the control of `base` only from the grid node
    /// `first` on (a forward difference in the value at node `first + 1`): every simulation
    /// restarts at `t_first` from `base`'s state there, and the cost samples before it are
    /// `base`'s. The state at a breakpoint is where the simulator restarts anyway (the mode is
    /// classified afresh there), so this only saves the integration of `[0, t_first]`. Without
    /// checkpoints in `base` (event sensitivities) everything is simulated from 0.
    fn column_outputs(
        &self,
        u: &[f64],
        base: &Outputs,
        first: usize,
    ) -> Result<Outputs, DirectError> {
        if first == 0 || base.checkpoints.is_empty() {
            return self.outputs(u, false);
        }
        self.outputs_from(u, false, Some((base, first)))
    }

    fn outputs_from(
        &self,
        u: &[f64],
        keep: bool,
        restart: Option<(&Outputs, usize)>,
    ) -> Result<Outputs, DirectError> {
        let n = self.xf.len();
        let q = self.desensitize.len();
        let with_s = self.conditions.nrows() > 0;
        let start = |run: usize| restart.map(|(b, j)| (j, &b.checkpoints[run][j]));
        let mut checkpoints = Vec::new();
        let (nominal, sensitivity) = if with_s && self.method == SensitivityMethod::Events {
            self.simulations.fetch_add(1, Ordering::Relaxed);
            let (nu, tf) = (self.nu, self.tf);
            let s = super::sensitivities(
                self.plant,
                &self.parameters,
                &self.x0,
                0.0,
                tf,
                |t, out| interpolate(u, nu, tf, t, out),
                &self.desensitize,
                &self.simulation,
            )?;
            (s.simulation, s.sensitivity)
        } else {
            let nominal = self.simulate(u, &self.parameters, start(0))?;
            let base = restart.is_none();
            if base {
                checkpoints.push(self.node_states(&nominal));
            }
            let mut s = DMatrix::zeros(n, if with_s { q } else { 0 });
            if with_s {
                for (c, (&j, &h)) in self.desensitize.iter().zip(&self.steps).enumerate() {
                    let mut p = self.parameters.clone();
                    p[j] += h;
                    let plus = self.simulate(u, &p, start(1 + 2 * c))?;
                    p[j] -= 2.0 * h;
                    let minus = self.simulate(u, &p, start(2 + 2 * c))?;
                    if base {
                        checkpoints.push(self.node_states(&plus));
                        checkpoints.push(self.node_states(&minus));
                    }
                    let (plus, minus) = (plus.final_state(), minus.final_state());
                    for i in 0..n {
                        s[(i, c)] = (plus[i] - minus[i]) / (2.0 * h);
                    }
                }
            }
            (nominal, s)
        };
        let x = nominal.final_state();
        let mut constraints = DVector::zeros(self.constraint_count());
        for i in 0..n {
            constraints[i] = x[i] - self.xf[i];
        }
        let mut soft = DVector::zeros(self.soft_conditions());
        if with_s {
            let cs = &self.conditions * &sensitivity;
            let root_w = self.soft.map(f64::sqrt);
            for c in 0..cs.ncols() {
                for r in 0..cs.nrows() {
                    let k = c * cs.nrows() + r;
                    match root_w {
                        None => constraints[n + k] = cs[(r, c)],
                        Some(rw) => soft[k] = rw * cs[(r, c)],
                    }
                }
            }
        }
        let m = self.residual_count;
        let mut cost = DVector::zeros(self.samples.len() * m);
        let mut rest_values = vec![0.0; self.samples.len()];
        let mut rest_cost = 0.0;
        let mut uk = vec![0.0; self.nu];
        // The samples before the restart are the base's.
        let t_restart = restart.map_or(f64::NEG_INFINITY, |(_, j)| self.nodes[j]);
        for (k, &t) in self.samples.iter().enumerate() {
            if let Some((b, _)) = restart
                && t < t_restart
            {
                cost.rows_mut(k * m, m).copy_from(&b.cost.rows(k * m, m));
                rest_values[k] = b.rest[k];
                rest_cost += self.weights[k] * b.rest[k];
                continue;
            }
            let xk = nominal.trajectory.state(t);
            interpolate(u, self.nu, self.tf, t, &mut uk);
            let full = self.plant.running_cost(t, xk.as_slice(), &uk);
            let uv = DVector::from_column_slice(&uk);
            let rest = full - 0.5 * uv.dot(&(&self.r * &uv));
            rest_values[k] = rest;
            rest_cost += self.weights[k] * rest;
            match &self.residuals {
                Some(given) => {
                    let mut out = vec![0.0; m];
                    (given.residuals)(t, xk.as_slice(), &mut out);
                    cost.rows_mut(k * m, m).copy_from_slice(&out);
                }
                None => {
                    if rest < -1e-12 * (1.0 + full.abs()) {
                        return Err(DirectError::InvalidTask(format!(
                            "the running cost less its quadratic control part is negative \
                             ({rest:e} at t = {t}): give the cost as StateResiduals"
                        )));
                    }
                    cost[k] = (2.0 * rest.max(0.0)).sqrt();
                }
            }
        }
        Ok(Outputs {
            constraints,
            cost,
            rest_cost,
            sensitivity,
            soft,
            simulation: keep.then_some(nominal),
            rest: rest_values,
            checkpoints,
        })
    }
}

/// The inner least-squares problem of one outer iteration.
struct Inner<'e, 'a, P> {
    eval: &'e Evaluator<'a, P>,
    rho: f64,
    mu: DVector<f64>,
    r_mass: &'e DMatrix<f64>,
    root_w: &'e [f64],
    delta: f64,
    cache: Mutex<Option<(DVector<f64>, Arc<Outputs>)>>,
}

impl<P: FrictionPlant + Sync> Inner<'_, '_, P> {
    fn rows(&self) -> usize {
        self.eval.constraint_count()
            + self.r_mass.nrows()
            + self.root_w.len() * self.eval.residual_count
            + self.eval.soft_conditions()
    }

    fn residual(&self, out: &Outputs, x: &DVector<f64>) -> DVector<f64> {
        let nc = self.eval.constraint_count();
        let nx = self.r_mass.nrows();
        let m = self.eval.residual_count;
        let mut r = DVector::zeros(self.rows());
        let sr = self.rho.sqrt();
        for k in 0..nc {
            r[k] = sr * (out.constraints[k] + self.mu[k] / self.rho);
        }
        r.rows_mut(nc, nx).copy_from(&(self.r_mass * x));
        for (k, w) in self.root_w.iter().enumerate() {
            for c in 0..m {
                r[nc + nx + k * m + c] = w * out.cost[k * m + c];
            }
        }
        let first_soft = nc + nx + self.root_w.len() * m;
        r.rows_mut(first_soft, out.soft.len()).copy_from(&out.soft);
        r
    }

    fn outputs_at(&self, x: &DVector<f64>) -> Result<Arc<Outputs>, DirectError> {
        if let Ok(guard) = self.cache.lock()
            && let Some((cx, out)) = guard.as_ref()
            && cx == x
        {
            return Ok(out.clone());
        }
        let out = Arc::new(self.eval.outputs(x.as_slice(), false)?);
        if let Ok(mut guard) = self.cache.lock() {
            *guard = Some((x.clone(), out.clone()));
        }
        Ok(out)
    }
}

impl<P: FrictionPlant + Sync> Operator for Inner<'_, '_, P> {
    type Param = DVector<f64>;
    type Output = DVector<f64>;
    fn apply(&self, x: &DVector<f64>) -> Result<DVector<f64>, ArgminError> {
        match self.outputs_at(x) {
            Ok(out) => Ok(self.residual(&out, x)),
            // An unusable trial point (chattering, an integrator failure): LM rejects it.
            Err(DirectError::Simulation(_)) => Ok(DVector::from_element(self.rows(), f64::NAN)),
            Err(e) => Err(e.into()),
        }
    }
}

impl<P: FrictionPlant + Sync> Jacobian for Inner<'_, '_, P> {
    type Param = DVector<f64>;
    type Jacobian = DMatrix<f64>;
    fn jacobian(&self, x: &DVector<f64>) -> Result<DMatrix<f64>, ArgminError> {
        let base = self.outputs_at(x)?;
        let nx = x.len();
        let columns = (0..nx)
            .into_par_iter()
            .map(|i| {
                let mut xp = x.clone();
                xp[i] += self.delta;
                // The control changes from the node before the perturbed one's on.
                let first = (i / self.eval.nu).saturating_sub(1);
                let o = self.eval.column_outputs(xp.as_slice(), &base, first)?;
                Ok((
                    (&o.constraints - &base.constraints) / self.delta,
                    (&o.cost - &base.cost) / self.delta,
                    (&o.soft - &base.soft) / self.delta,
                ))
            })
            .collect::<Result<Vec<(DVector<f64>, DVector<f64>, DVector<f64>)>, DirectError>>()?;
        let nc = self.eval.constraint_count();
        let sr = self.rho.sqrt();
        let m = self.eval.residual_count;
        let mut jac = DMatrix::zeros(self.rows(), nx);
        let first_soft = nc + nx + self.root_w.len() * m;
        for (i, (dg, dc, ds)) in columns.iter().enumerate() {
            for k in 0..nc {
                jac[(k, i)] = sr * dg[k];
            }
            for (k, w) in self.root_w.iter().enumerate() {
                for c in 0..m {
                    jac[(nc + nx + k * m + c, i)] = w * dc[k * m + c];
                }
            }
            for (k, d) in ds.iter().enumerate() {
                jac[(first_soft + k, i)] = *d;
            }
        }
        jac.view_mut((nc, 0), (nx, nx)).copy_from(self.r_mass);
        Ok(jac)
    }
}

/// Plans by direct single shooting on the event-driven `plant` (see the module docs), from the
/// guess `guess(t, u)` (for example the control of an indirect plan), at the plant's nominal
/// parameters. `task.desensitize` names the parameters whose terminal sensitivities obey
/// `conditions`. The state part of the cost is `√(2 L_r)` ([`plan_with_residuals`] to give it).
/// On failure to meet the constraints the last iterate comes back in
/// [`DirectError::NotConverged`].
pub fn plan<P, G>(
    plant: &P,
    task: &FrictionTask,
    conditions: &SensitivityConditions,
    guess: G,
    options: &DirectOptions,
) -> Result<DirectPlan, DirectError>
where
    P: FrictionPlant + Sync,
    G: Fn(f64, &mut [f64]),
{
    plan_with_residuals(plant, task, conditions, None, guess, options)
}

/// [`plan`] with the state part of the running cost given as residuals
/// (`L − ½ uᵀ R u = ½ |ρ(t, x)|²`).
///
/// When the multiplier iterations and the restoration end above the tolerance, the method
/// starts again from its last iterate, with fresh multipliers and the first penalty, up to
/// [`DirectOptions::restarts`] times; the plan's iteration and simulation counts are those of
/// all attempts.
pub fn plan_with_residuals<P, G>(
    plant: &P,
    task: &FrictionTask,
    conditions: &SensitivityConditions,
    residuals: Option<StateResiduals>,
    guess: G,
    options: &DirectOptions,
) -> Result<DirectPlan, DirectError>
where
    P: FrictionPlant + Sync,
    G: Fn(f64, &mut [f64]),
{
    let mut result = plan_attempt(plant, task, conditions, residuals.clone(), guess, options);
    for _ in 0..options.restarts {
        let Err(DirectError::NotConverged { last, .. }) = &result else {
            break;
        };
        let (iterations, simulations) = (last.iterations, last.simulations);
        let from = last.clone();
        result = plan_attempt(
            plant,
            task,
            conditions,
            residuals.clone(),
            |t, u| from.control_into(t, u),
            options,
        );
        match &mut result {
            Ok(plan) => {
                plan.iterations += iterations;
                plan.simulations += simulations;
            }
            Err(DirectError::NotConverged {
                iterations: i,
                last,
                ..
            }) => {
                *i += iterations;
                last.iterations += iterations;
                last.simulations += simulations;
            }
            Err(_) => {}
        }
    }
    result
}

/// One run of the augmented Lagrangian of [`plan_with_residuals`] from `guess`.
fn plan_attempt<P, G>(
    plant: &P,
    task: &FrictionTask,
    conditions: &SensitivityConditions,
    residuals: Option<StateResiduals>,
    guess: G,
    options: &DirectOptions,
) -> Result<DirectPlan, DirectError>
where
    P: FrictionPlant + Sync,
    G: Fn(f64, &mut [f64]),
{
    options.validate()?;
    let n = plant.states();
    let nu = plant.controls();
    let names = plant.parameter_names();
    let parameters = plant.nominal_parameters();
    if task.x0.len() != n || task.xf.len() != n {
        return Err(DirectError::InvalidTask(format!(
            "x0 and xf must hold {n} values (found {} and {})",
            task.x0.len(),
            task.xf.len()
        )));
    }
    if task.x0.iter().chain(&task.xf).any(|v| !v.is_finite()) {
        return Err(DirectError::InvalidTask("x0 and xf must be finite".into()));
    }
    if !(task.tf.is_finite() && task.tf > 0.0) {
        return Err(DirectError::InvalidTask(format!(
            "tf = {} must be positive and finite",
            task.tf
        )));
    }
    if nu == 0 || names.len() != parameters.len() {
        return Err(DirectError::InvalidTask(
            "the plant needs a control and one value per parameter name".into(),
        ));
    }
    let c = conditions.matrix(n)?;
    let mut desensitize = Vec::new();
    if c.nrows() > 0 {
        if task.desensitize.is_empty() {
            return Err(DirectError::InvalidTask(
                "sensitivity conditions need a parameter to desensitize".into(),
            ));
        }
        for name in &task.desensitize {
            match names.iter().position(|v| v == name) {
                Some(j) if !desensitize.contains(&j) => desensitize.push(j),
                _ => {
                    return Err(DirectError::InvalidTask(format!(
                        "unknown or repeated parameter {name:?}"
                    )));
                }
            }
        }
    }
    if let Some(r) = &residuals
        && r.count == 0
    {
        return Err(DirectError::InvalidTask(
            "StateResiduals with no component".into(),
        ));
    }
    let intervals = options.intervals;
    let nodes = grid(intervals, task.tf);
    let mut x = DVector::zeros((intervals + 1) * nu);
    let mut ui = vec![0.0; nu];
    for (i, &t) in nodes.iter().enumerate() {
        guess(t, &mut ui);
        if let Some(a) = ui.iter().position(|v| !v.is_finite()) {
            return Err(DirectError::InvalidGuess(format!(
                "u_{a}({t}) = {} is not finite",
                ui[a]
            )));
        }
        x.rows_mut(i * nu, nu).copy_from_slice(&ui);
    }
    let r = if plant.cost_quadratic_in_control() {
        control_hessian(plant, &task.x0, nu)
    } else {
        DMatrix::zeros(nu, nu)
    };
    let mass = mass_matrix(intervals, task.tf);
    let kron = DMatrix::from_fn((intervals + 1) * nu, (intervals + 1) * nu, |i, j| {
        mass[(i / nu, j / nu)] * r[(i % nu, j % nu)]
    });
    let r_mass = if r.iter().all(|v| *v == 0.0) {
        DMatrix::zeros(0, kron.ncols())
    } else {
        match kron.cholesky() {
            Some(ch) => ch.l().transpose(),
            None => {
                return Err(DirectError::InvalidTask(
                    "∂²L/∂u² is not positive definite".into(),
                ));
            }
        }
    };
    let m = options.cost_samples;
    let weights = simpson(m, task.tf);
    let root_w: Vec<f64> = weights.iter().map(|w| w.sqrt()).collect();
    let mut simulation = options.simulation.clone();
    simulation.breakpoints.extend(nodes.iter().copied());
    let residual_count = residuals.as_ref().map_or(1, |r| r.count);
    let evaluator = Evaluator {
        plant,
        x0: task.x0.clone(),
        xf: task.xf.clone(),
        tf: task.tf,
        nodes: nodes.clone(),
        nu,
        steps: desensitize
            .iter()
            .map(|&j| options.parameter_step * parameters[j].abs().max(1.0))
            .collect(),
        parameters,
        desensitize,
        conditions: c,
        method: options.sensitivity,
        simulation,
        samples: grid(m, task.tf),
        r,
        residuals,
        residual_count,
        weights,
        simulations: AtomicUsize::new(0),
        soft: options.soft_conditions,
    };
    let violation = |out: &Outputs| out.constraints.amax();
    let finish = |x: &DVector<f64>, iterations: u64| -> Result<DirectPlan, DirectError> {
        let out = evaluator.outputs(x.as_slice(), true)?;
        let control_cost = 0.5 * (&r_mass * x).norm_squared();
        let nominal = out.simulation.as_ref();
        let mut arcs = Vec::new();
        if let Some(sim) = nominal {
            let mut start = 0.0;
            let mut mode = sim.initial_mode;
            for s in sim.switches().filter(|s| s.time < task.tf) {
                arcs.push(DirectArc {
                    mode,
                    t_start: start,
                    t_end: s.time,
                });
                start = s.time;
                mode = s.to;
            }
            arcs.push(DirectArc {
                mode,
                t_start: start,
                t_end: task.tf,
            });
        }
        let n = evaluator.xf.len();
        Ok(DirectPlan {
            tf: task.tf,
            controls: x.as_slice().chunks(nu).map(<[f64]>::to_vec).collect(),
            parameters: evaluator.parameters.clone(),
            desensitize: evaluator.desensitize.clone(),
            cost: control_cost + out.rest_cost,
            terminal_error: out.constraints.rows(0, n).iter().copied().collect(),
            sensitivity: out
                .sensitivity
                .column_iter()
                .map(|c| c.iter().copied().collect())
                .collect(),
            conditions: evaluator
                .conditions
                .row_iter()
                .map(|c| c.iter().copied().collect())
                .collect(),
            violation: violation(&out),
            iterations,
            simulations: evaluator.simulations.load(Ordering::Relaxed),
            arcs,
        })
    };

    let lm = NonlinearOptions {
        method: NonlinearMethod::LevenbergMarquardt,
        tolerance: f64::MIN_POSITIVE,
        max_iterations: options.inner_iterations,
        merit_tolerance: options.merit_tolerance,
        scaled_damping: true,
        broyden_updates: options.broyden_updates,
        ..NonlinearOptions::default()
    };
    let nc = evaluator.constraint_count();
    let mut out = evaluator.outputs(x.as_slice(), false)?;
    let mut iterations = 0;
    let mut rho = options.initial_penalty;
    let mut mu = DVector::zeros(nc);
    let mut previous = f64::INFINITY;
    for _outer in 0..options.outer_iterations {
        let inner = Inner {
            eval: &evaluator,
            rho,
            mu: mu.clone(),
            r_mass: &r_mass,
            root_w: &root_w,
            delta: options.control_step,
            cache: Mutex::new(Some((x.clone(), Arc::new(out)))),
        };
        let outcome = nonlinear::solve(&inner, x.clone(), &lm).map_err(|e| {
            // A simulation failure inside the solve comes back typed.
            match std::error::Error::source(&e)
                .and_then(|s| s.downcast_ref::<DirectError>())
                .and_then(|d| match d {
                    DirectError::Simulation(h) => Some(h.clone()),
                    _ => None,
                }) {
                Some(h) => DirectError::Simulation(h),
                None => DirectError::Solver(e),
            }
        })?;
        iterations += outcome.iterations;
        x = outcome.x;
        out = match inner.cache.into_inner().ok().flatten() {
            Some((cx, o)) if cx == x => {
                Arc::try_unwrap(o).or_else(|_| evaluator.outputs(x.as_slice(), false))?
            }
            _ => evaluator.outputs(x.as_slice(), false)?,
        };
        let v = violation(&out);
        if v <= options.tolerance {
            return finish(&x, iterations);
        }
        mu += &out.constraints * rho;
        // Raise the penalty when the violation did not fall by 4.
        if v > 0.25 * previous && rho < 1e12 {
            rho *= 10.0;
        }
        previous = v;
    }
    // Restoration: minimum-norm Gauss–Newton steps on the constraints alone.
    let mut restored = out.constraints.amax();
    for _ in 0..options.restoration_steps {
        let inner = Inner {
            eval: &evaluator,
            rho: 1.0,
            mu: DVector::zeros(nc),
            r_mass: &r_mass,
            root_w: &root_w,
            // A finer difference: the Jacobian on the iterate's side of a nearby kink.
            delta: RESTORATION_STEP_FACTOR * options.control_step,
            cache: Mutex::new(Some((x.clone(), Arc::new(out)))),
        };
        let jac = match inner.jacobian(&x) {
            Ok(j) => j,
            // A simulation that fails near the iterate ends the restoration, not the plan.
            Err(e) => match e.downcast::<DirectError>() {
                Ok(DirectError::Simulation(_)) => break,
                Ok(other) => return Err(other),
                Err(e) => return Err(DirectError::InvalidTask(e.to_string())),
            },
        };
        let base = inner
            .cache
            .into_inner()
            .ok()
            .flatten()
            .map(|(_, o)| o)
            .ok_or_else(|| DirectError::InvalidTask("lost the current evaluation".into()))?;
        out = Arc::try_unwrap(base).or_else(|_| evaluator.outputs(x.as_slice(), false))?;
        let g = jac.rows(0, nc).into_owned();
        let Some(step) = minimum_norm_step(&g, &out.constraints) else {
            break;
        };
        let mut alpha = 1.0;
        let mut accepted = None;
        for _ in 0..10 {
            let trial = &x + &step * alpha;
            if let Ok(o) = evaluator.outputs(trial.as_slice(), false)
                && o.constraints.amax() < restored
            {
                accepted = Some((trial, o));
                break;
            }
            alpha *= 0.5;
        }
        let Some((trial, o)) = accepted else {
            break;
        };
        x = trial;
        out = o;
        restored = out.constraints.amax();
        iterations += 1;
        if restored <= options.tolerance {
            return finish(&x, iterations);
        }
    }
    let last = finish(&x, iterations)?;
    Err(DirectError::NotConverged {
        violation: last.violation,
        iterations,
        last: Box::new(last),
    })
}

/// The penalty with which [`plan_robust`] starts ([`DirectOptions::robust`]).
///
/// The robust plan of a friction plant costs far more than its nominal plan (the cart's 18.2
/// against 0.92), and its guess, the one-mode robust arc, is a plan of a different plant (its
/// slip velocity changes sign without friction changing sign). At the default penalty 100 the
/// inner minimisations trade the sensitivity conditions for cost and walk down to the cheap,
/// non-robust plans (the cart: J = 4.9 with a violation of 6.6e-2 after 145 iterations); from
/// 1e6 they keep the conditions first and the outer loop converges (J = 18.26, violation 1e-10).
pub const ROBUST_PENALTY: f64 = 1e6;

impl DirectOptions {
    /// The options of [`plan_robust`]: the defaults with `intervals` grid intervals and the
    /// first penalty [`ROBUST_PENALTY`].
    pub fn robust(intervals: usize) -> Self {
        Self {
            intervals,
            initial_penalty: ROBUST_PENALTY,
            ..Self::default()
        }
    }
}

/// A robust plan of [`plan_robust`], with where it came from.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RobustDirectPlan {
    /// The plan on the event-driven plant; its [`DirectPlan::arcs`] are the structure found.
    pub plan: DirectPlan,
    /// The generated after-stick conditions imposed on every `S_j(tf)` (all of
    /// [`AfterStick::generated`]: on the real structure, with its rests and reversals, none of
    /// them is redundant in general).
    pub after_stick: AfterStick,
    /// Cost of the guess, the one-mode robust arc of [`plan_robust_one_mode`].
    pub guess_cost: f64,
    /// Structure of that guess (one mode: it is not a plan of the exact plant when its slip
    /// velocity changes sign).
    pub guess_structure: Vec<ArcSpan>,
}

/// The robust exact-friction plan of any [`FrictionPlant`] by the direct method on the
/// event-driven plant, for plans whose arc structure the indirect multi-arc planner cannot
/// reach (reversals, where the exact jump of the sensitivities `S_w⁺ = (w'⁺/w'⁻) S_w⁻` is not
/// among the junction rules of [`super::plan`]).
///
/// 1. The guess: [`plan_robust_one_mode`], the robust arc in the nominal plan's mode (the
///    sensitivity conditions ramped in by the σ-ramp on a plant that never changes friction
///    sign), with `plan_options`.
/// 2. The conditions: the after-stick conditions generated from the saltation matrix of the
///    final stick ([`super::plan::conditions`]), all of [`AfterStick::generated`].
/// 3. The direct method ([`plan()`]) from the guess's control, on the real plant: reversals,
///    rests and breakaways happen where the simulator finds them, so the structure is found, not
///    assumed. Start it with a high penalty ([`DirectOptions::robust`], see
///    [`ROBUST_PENALTY`]).
///
/// The state part of the cost is `residuals` when given ([`plan_with_residuals`]), otherwise
/// `√(2 L_r)` as in [`plan()`]. On failure to meet the constraints the last iterate comes back
/// in [`DirectError::NotConverged`].
pub fn plan_robust<P>(
    plant: &P,
    task: &FrictionTask,
    plan_options: &PlanOptions,
    residuals: Option<StateResiduals>,
    options: &DirectOptions,
) -> Result<RobustDirectPlan, DirectError>
where
    P: FrictionPlant + Clone + Sync,
{
    options.validate()?;
    let one = plan_robust_one_mode(plant, task, plan_options)
        .map_err(|e| DirectError::Guess(Box::new(e)))?;
    let Some(after) = one.after_stick.clone() else {
        return Err(DirectError::InvalidTask(
            "the one-mode robust plan carries no after-stick conditions".into(),
        ));
    };
    let conditions = SensitivityConditions::Rows(after.generated.clone());
    let plan = plan_with_residuals(
        plant,
        task,
        &conditions,
        residuals,
        |t, u| u.copy_from_slice(one.control(t).as_slice()),
        options,
    )?;
    Ok(RobustDirectPlan {
        plan,
        after_stick: after,
        guess_cost: one.cost,
        guess_structure: one.structure(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_mass_matrix_integrates_piecewise_linear_squares_exactly() {
        let (n, tf) = (7, 2.0);
        let values: Vec<f64> = (0..=n).map(|i| ((i * i) as f64 * 0.37).sin()).collect();
        let m = mass_matrix(n, tf);
        let v = DVector::from_column_slice(&values);
        let exact = v.dot(&(&m * &v));
        // Simpson on a refinement that puts every panel inside one interval is exact for u².
        let k = 2 * n * 8;
        let w = simpson(k, tf);
        let mut u = [0.0];
        let quad: f64 = grid(k, tf)
            .iter()
            .zip(&w)
            .map(|(&t, &wk)| {
                interpolate(&values, 1, tf, t, &mut u);
                wk * u[0] * u[0]
            })
            .sum();
        assert!((exact - quad).abs() < 1e-13, "{exact} vs {quad}");
    }

    #[test]
    fn conditions_are_checked() {
        assert_eq!(
            SensitivityConditions::None.matrix(4).expect("ok").nrows(),
            0
        );
        assert_eq!(
            SensitivityConditions::Full.matrix(4).expect("ok").nrows(),
            4
        );
        let c = SensitivityConditions::Components(vec![1, 3])
            .matrix(4)
            .expect("ok");
        assert_eq!(c[(0, 1)], 1.0);
        assert_eq!(c[(1, 3)], 1.0);
        assert!(
            SensitivityConditions::Components(vec![4])
                .matrix(4)
                .is_err()
        );
        assert!(
            SensitivityConditions::Components(vec![1, 1])
                .matrix(4)
                .is_err()
        );
        assert!(
            SensitivityConditions::Rows(vec![vec![1.0, f64::NAN, 0.0, 0.0]])
                .matrix(4)
                .is_err()
        );
    }

    #[test]
    fn bad_options_are_rejected() {
        for o in [
            DirectOptions {
                intervals: 1,
                ..DirectOptions::default()
            },
            DirectOptions {
                cost_samples: 3,
                ..DirectOptions::default()
            },
            DirectOptions {
                parameter_step: 0.7,
                ..DirectOptions::default()
            },
            DirectOptions {
                merit_tolerance: 1.0,
                ..DirectOptions::default()
            },
            DirectOptions {
                restarts: 101,
                ..DirectOptions::default()
            },
        ] {
            assert!(matches!(
                o.validate(),
                Err(DirectError::InvalidOption { .. })
            ));
        }
        assert!(DirectOptions::default().validate().is_ok());
    }
}
