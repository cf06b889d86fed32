//! Collocation for the Hamiltonian TPBVP: fourth-order Lobatto IIIA on an adaptive mesh, with
//! the residual control and mesh refinement of scipy's `solve_bvp` (Kierzenka & Shampine's
//! `bvp4c` algorithm) and a damped Newton method on the whole discretisation.
//!
//! # Formulation
//!
//! The horizon is divided by a mesh `t0 = t₀ < t₁ < … < t_{M-1} = tf` with steps
//! `h_i = t_{i+1} - t_i`. The unknowns are the Hamiltonian states `y_i ≈ y(t_i)`, `i = 0 … M-1`,
//! each of dimension `d = 2N`. On each interval the solution is approximated by the cubic
//! Hermite polynomial through `(y_i, f_i)` and `(y_{i+1}, f_{i+1})`, `f_i = G(t_i, y_i)`, and that
//! cubic is made to satisfy the differential equation at the midpoint as well. Its midpoint value
//! and the collocation residual are
//!
//! ```text
//! y_{i+½} = (y_i + y_{i+1})/2 - h_i (f_{i+1} - f_i)/8,      f_{i+½} = G(t_i + h_i/2, y_{i+½}),
//! c_i     = y_{i+1} - y_i - h_i (f_i + 4 f_{i+½} + f_{i+1})/6,
//! ```
//!
//! which is the three-stage Lobatto IIIA formula (the trapezoidal-Simpson rule), of order 4 at
//! the mesh points, with a C¹ piecewise-cubic continuous extension. The residual of the global
//! system, in the same row order as [`crate::shooting`], is
//!
//! ```text
//! R(y) = [ r₀(y₀)     ]   N rows: conditions at t0
//!        [ c₀         ]   d rows: collocation on [t₀, t₁]
//!        [   …        ]
//!        [ c_{M-2}    ]
//!        [ r_f(y_{M-1}) ] N rows: conditions at tf
//! ```
//!
//! a square system of `dM` equations (the boundary conditions of a [`Problem`] are separated:
//! the first `N` rows of [`Problem::boundary_residual`] involve only `y(t0)`, the last `N` only
//! `y(tf)`).
//!
//! # Jacobian and its sparsity
//!
//! With `A = G_y(t_i, y_i)`, `B = G_y(t_{i+1}, y_{i+1})` and `C = G_y(t_{i+½}, y_{i+½})`, all from
//! automatic differentiation ([`HamiltonianSystem::field_jacobian`]), the blocks of interval `i`
//! are
//!
//! ```text
//! ∂c_i/∂y_i     = L_i = -I - (h/6) A - (h/3) C - (h²/12) C A,
//! ∂c_i/∂y_{i+1} = R_i =  I - (h/6) B - (h/3) C + (h²/12) C B,
//! ```
//!
//! and the Jacobian is almost block diagonal (`B₀`, `B_f` are the boundary Jacobians of
//! [`Problem::boundary_jacobians`], restricted to their `N` rows; here `M = 4` mesh points):
//!
//! ```text
//!          y₀      y₁      y₂      y₃
//! r₀    [ B₀                            ]
//! c₀    [ L₀      R₀                    ]
//! c₁    [         L₁      R₁            ]
//! c₂    [                 L₂      R₂    ]
//! r_f   [                         B_f   ]
//! ```
//!
//! Entry by entry, for a plant with one state (`N = 1`, `d = 2`) and `M = 3` (as `solve_bvp`
//! draws its own pattern; `b` boundary, `l`/`r` collocation entries, `.` structural zeros):
//!
//! ```text
//!        y₀   y₁   y₂
//! r₀    b b  . .  . .
//! c₀    l l  r r  . .
//! c₀    l l  r r  . .
//! c₁    . .  l l  r r
//! c₁    . .  l l  r r
//! r_f   . .  . .  b b
//! ```
//!
//! [`jacobian_pattern`] returns this pattern; a unit test compares it with the nonzeros of the
//! assembled matrix. Row `r` of a collocation block has nonzeros only in two consecutive column
//! blocks, so the matrix is banded (lower bandwidth `N + d - 1`, upper `2d - N - 1`, the band of
//! the shooting Jacobian). The Newton systems are solved by Gaussian elimination with row
//! partial pivoting by column blocks: the `N + d` rows that can be nonzero in the columns of
//! `y_j` (`N` rows carried over from block `j - 1` and the `d` rows of `c_j`) are reduced
//! together, which is exactly banded partial pivoting, but only the `(N + d) × 2d` panels are
//! stored and touched: `O(M d³)` time, `O(M d²)` memory, never a dense `dM × dM` matrix (a
//! singular Jacobian, i.e. a zero pivot, is a [`CollocationError::SingularJacobian`]). One
//! factorisation serves several solves (simplified Newton steps and the damping test below),
//! which is why this module runs its own damped Newton iteration rather than
//! [`crate::nonlinear::solve_with_linear_solver`], whose [`crate::nonlinear::LinearSolve`]
//! receives a dense matrix and refactorises it at every call.
//!
//! # Newton's method on a fixed mesh
//!
//! The damped Newton method of `solve_bvp`, which is affine invariant: the step `Δ = -J⁻¹R` is
//! accepted with length `α` when the simplified correction at the trial point is small enough,
//! `‖J⁻¹R(y + αΔ)‖₂² < (1 - 2ασ)‖Δ‖₂²` (σ = [`CollocationOptions::armijo`], default 0.2), else `α`
//! is halved (quartered when the trial point cannot be evaluated, e.g. when the Legendre–Clebsch
//! condition fails there). After a full step that contracts (`‖Δ_{k+1}‖ ≤ ½‖Δ_k‖`) the
//! factorised Jacobian is kept and the simplified correction is the next step (as in
//! `BVP_SOLVER` and `solve_bvp`); after a damped or poorly contracting step, or when a step with
//! a kept Jacobian is rejected, `G_y` is evaluated afresh by AD at the current iterate.
//!
//! The AD Jacobians are kept on the mesh where they were evaluated (usually an early, coarse
//! one). On a refined mesh the Newton matrix is first built from them by quadratic
//! interpolation in time on each of their intervals (through the node, midpoint and node
//! values): the iterate there is the previous solution interpolated, so a simplified Newton
//! iteration with this matrix converges in a few steps without the `2M - 1` Jacobian
//! evaluations of a fresh matrix; the rules above fall back to a fresh Jacobian when it does
//! not. The fields `G` at the nodes and in the intervals that a refinement keeps are reused.
//!
//! The iteration stops when the
//! collocation residuals satisfy `|c_i| < ⅔ h_i · 0.05 · tol · (1 + |f_{i+½}|)` component-wise
//! (midpoint residuals `1.5 c_i / h_i` one and a half orders below the tolerance) and the
//! boundary residuals are below the boundary tolerance, or when a full step is below `10⁻¹³`
//! relative to the solution (the discrete solution is then found to rounding error).
//!
//! # Error control and mesh refinement
//!
//! After each Newton solve the residual `r(t) = S'(t) - G(t, S(t))` of the piecewise cubic `S` is
//! estimated on every interval as in `solve_bvp`: scaled component-wise by `1 + |G|`, its RMS
//! over the interval is computed by five-point Lobatto quadrature (`r` vanishes at the mesh
//! points; its midpoint value is `1.5 c_i / h_i`; two more evaluations of `G` per interval at
//! `t_{i+½} ± (h_i/2)√(3/7)`). Intervals whose RMS residual exceeds the tolerance get one new
//! node (midpoint) if it is below `100 tol`, two (at the thirds) otherwise
//! ([`NodeInsertion::SolveBvp`], the default); [`NodeInsertion::Predicted`] instead splits an
//! interval into `⌈(2r/tol)^{1/3}⌉` parts, using the `h³` scaling of the residual, and reaches
//! the final mesh in fewer refinements (on test case I, 25–33 % fewer evaluations of `G`, on a
//! slightly different final mesh). Where two adjacent
//! intervals both have RMS residuals below `removal_threshold · tol` (default 10⁻², 0 disables)
//! their common node is removed while nodes are being added elsewhere: the residual scales as
//! `h³`, so the merged interval stays below `0.08 tol`. The new mesh values come from the cubic
//! interpolant and the Newton method restarts there. The solve ends with
//! [`CollocationTermination::Converged`] when every interval meets the tolerance (and the
//! Newton method has converged, which includes the boundary tolerance), or with
//! [`CollocationTermination::MeshLimit`] / [`CollocationTermination::RefinementLimit`] when the
//! next mesh would exceed [`CollocationOptions::max_mesh_nodes`] or the refinement count is
//! exhausted. Like `solve_bvp`, a Newton solve that does not converge on a mesh is followed by a
//! refinement (its residuals are large); only when no interval asks for new nodes does the solve
//! end with [`CollocationTermination::NewtonStalled`] or
//! [`CollocationTermination::NewtonMaxIterations`]. These outcomes are values, not errors: the
//! returned [`Solution`] carries the last iterate.
//!
//! # Dense output
//!
//! The [`Solution`] has one knot per mesh point with `y_i`, `y' = G(t_i, y_i)` and
//! `y'' = G_y G` (a forward-mode Jacobian–vector product), so its quintic Hermite dense output
//! is C² and interpolates the collocation solution's values and slopes at the mesh points; it
//! is as accurate as the collocation solution itself (`O(h⁴)`) and is used for the cost
//! quadrature. (The method's own continuous extension, the C¹ piecewise cubic `S`, is used
//! internally for the residual estimate and to transfer the solution to a refined mesh.)
//!
//! # Requirements and limitations
//!
//! * The vector field must be smooth on each interval; for problems with switching, place
//!   mesh points at the switches with [`InitialMesh::Times`].
//! * `y'' = G_y G` neglects `∂G/∂t` (exact for autonomous plants); the dense output is then
//!   still `O(h⁴)` at the mesh points but its second derivative is not.
//! * The residual of a cubic is `O(h³)`, so tight tolerances need many mesh points: on test
//!   case I at `tol = 1e-8`, 533 (nominal) and 1785 (robust) although the mesh-point values are
//!   then accurate to about `1e-11`. The work is dominated by the evaluations of `G` (about
//!   `(2 + 2)M` per refinement: a Newton trial point and the residual estimate).
//! * A fresh Newton matrix costs `2M - 1` evaluations of the full field Jacobian; with the
//!   reuse described above this happens mostly on the first, coarse mesh. The method shines
//!   with smooth solutions and good guesses (continuation, warm starts from a solution, whose
//!   mesh is reused when [`CollocationOptions::reuse_guess_mesh`] is set).
//!
//! # References
//!
//! * J. Kierzenka, L. F. Shampine, "A BVP solver based on residual control and the MATLAB PSE",
//!   *ACM TOMS* 27(3), 2001 (`bvp4c`).
//! * scipy's `scipy.integrate.solve_bvp` (residual estimate, refinement rule, damped Newton).
//! * U. Ascher, R. Mattheij, R. Russell, *Numerical Solution of Boundary Value Problems for
//!   Ordinary Differential Equations*, SIAM 1995, §5.1 and §7.3 (Lobatto schemes, almost block
//!   diagonal systems).
//! * J. R. Cash, D. R. Moore, N. Sumarti, "BVP_SOLVER", 2006 (Jacobian reuse after full steps).

use crate::nonlinear::{IterationRecord, Termination};
use crate::plant::Plant;
#[cfg(doc)]
use crate::pmp::HamiltonianSystem;
use crate::pmp::PmpError;
use crate::problem::Problem;
use crate::shooting::{Guess, quadrature_cost};
use crate::solution::{Knot, Solution, SolveCounters};
use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};
use smallvec::SmallVec;
use std::fmt;

/// Fraction of the tolerance that the Newton iteration asks of the midpoint residuals.
const NEWTON_RESIDUAL_FRACTION: f64 = 5e-2;
/// A full Newton step below this (relative to `1 + |y|`) ends the iteration at rounding level.
const NEWTON_STEP_TOLERANCE: f64 = 1e-13;
/// A full Newton step whose next correction is larger than this fraction of it triggers a fresh
/// Jacobian (otherwise the factorisation is kept: simplified Newton).
const MAX_CONTRACTION: f64 = 0.5;
/// Largest accepted `max_backtracks` (beyond it the step length underflows anyway).
const MAX_BACKTRACKS_LIMIT: u32 = 60;

/// Largest accepted [`CollocationOptions::max_mesh_nodes`]. The collocation system holds
/// `O(M d²)` Jacobian blocks and a few `M d` vectors for `M` mesh points of dimension `d`; at
/// this cap a problem with `d = 8` already needs about 1.5 GB, so a larger value is a mistake
/// rather than a plan.
pub const MAX_MESH_NODES: usize = 1_000_000;

/// The initial mesh.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub enum InitialMesh {
    /// `K` intervals of equal length.
    Uniform(usize),
    /// Explicit mesh points, strictly increasing, from `t0` to `tf` inclusive.
    Times(Vec<f64>),
}

/// How many nodes are inserted into an interval whose RMS residual `r` exceeds the tolerance.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
pub enum NodeInsertion {
    /// As `solve_bvp` and `bvp4c`: one node (the midpoint) if `r < 100 tol`, two (the thirds)
    /// otherwise.
    SolveBvp,
    /// The interval is split into `k = ⌈(2r/tol)^{1/3}⌉` equal parts (the residual scales as
    /// `h³`, so this aims at half the tolerance), at most `max_per_interval` new nodes and at
    /// least one. Reaches the final mesh in fewer refinements.
    Predicted {
        /// Largest number of nodes inserted into one interval (at least 1).
        max_per_interval: usize,
    },
}

/// Options of the collocation method. Deserialisation fills missing fields with defaults;
/// [`Collocation::new`] validates.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct CollocationOptions {
    /// Tolerance on the RMS relative residual of every interval (`solve_bvp`'s `tol`); finite,
    /// `≥ 100 ε`. Default `1e-8`.
    pub tolerance: f64,
    /// Tolerance on the max-norm of the boundary conditions (`solve_bvp`'s `bc_tol`); `None`
    /// means the same as `tolerance`. Default `None`.
    pub boundary_tolerance: Option<f64>,
    /// Initial mesh (default: 10 uniform intervals).
    pub initial_mesh: InitialMesh,
    /// With a [`Guess::Solution`] on the same horizon, start from its knot times instead of
    /// `initial_mesh` (default `true`): a warm start then begins on a mesh already adapted to
    /// the solution.
    pub reuse_guess_mesh: bool,
    /// How many nodes an interval above the tolerance gets (default: as `solve_bvp`).
    pub insertion: NodeInsertion,
    /// Refine the mesh until the tolerance is met (default `true`). `false` solves the
    /// collocation equations on the initial mesh only (a fixed-mesh solve, e.g. for order
    /// studies; the residual tolerance then only sets the Newton tolerance, and the initial
    /// mesh is the guess's for a warm start with `reuse_guess_mesh`).
    pub adapt_mesh: bool,
    /// Largest number of mesh points, in `[2, MAX_MESH_NODES]` (default 10 000); a refinement
    /// that would exceed it ends the solve with [`CollocationTermination::MeshLimit`].
    pub max_mesh_nodes: usize,
    /// Largest number of mesh refinements (default 30), then
    /// [`CollocationTermination::RefinementLimit`].
    pub max_refinements: usize,
    /// Nodes are removed between two intervals whose RMS residuals are both below
    /// `removal_threshold · tolerance`; in `[0, 0.1]`, `0` disables removal. Default `1e-2`.
    pub removal_threshold: f64,
    /// Newton iterations per mesh (default 20), at least 1.
    pub max_newton_iterations: u64,
    /// Step-length reductions per Newton iteration, `≤ 60` (default 10).
    pub max_backtracks: u32,
    /// Sufficient-decrease constant σ of the damping test, in `(0, 0.5)` (default 0.2).
    pub armijo: f64,
}

impl Default for CollocationOptions {
    fn default() -> Self {
        Self {
            tolerance: 1e-8,
            boundary_tolerance: None,
            initial_mesh: InitialMesh::Uniform(10),
            reuse_guess_mesh: true,
            insertion: NodeInsertion::SolveBvp,
            adapt_mesh: true,
            max_mesh_nodes: 10_000,
            max_refinements: 30,
            removal_threshold: 1e-2,
            max_newton_iterations: 20,
            max_backtracks: 10,
            armijo: 0.2,
        }
    }
}

fn invalid(name: &'static str, reason: String) -> CollocationError {
    CollocationError::InvalidOption { name, reason }
}

impl CollocationOptions {
    /// Checks every option that does not depend on the problem.
    pub fn validate(&self) -> Result<(), CollocationError> {
        if !(self.tolerance.is_finite() && self.tolerance >= 100.0 * f64::EPSILON) {
            return Err(invalid(
                "tolerance",
                format!("{} must be finite and at least 100 ε", self.tolerance),
            ));
        }
        if let Some(b) = self.boundary_tolerance
            && !(b.is_finite() && b > 0.0)
        {
            return Err(invalid(
                "boundary_tolerance",
                format!("{b} must be finite and > 0"),
            ));
        }
        match &self.initial_mesh {
            InitialMesh::Uniform(0) => {
                return Err(invalid(
                    "initial_mesh",
                    "at least one mesh interval is needed".into(),
                ));
            }
            InitialMesh::Uniform(_) => {}
            InitialMesh::Times(times) => {
                if times.len() < 2
                    || times.iter().any(|t| !t.is_finite())
                    || times.windows(2).any(|w| w[1] <= w[0])
                {
                    return Err(invalid(
                        "initial_mesh",
                        "mesh points must be finite and strictly increasing (at least two)".into(),
                    ));
                }
            }
        }
        if self.max_mesh_nodes < 2 {
            return Err(invalid(
                "max_mesh_nodes",
                format!("{} < 2 (one interval needs two nodes)", self.max_mesh_nodes),
            ));
        }
        if self.max_mesh_nodes > MAX_MESH_NODES {
            return Err(invalid(
                "max_mesh_nodes",
                format!(
                    "{} exceeds the limit of {MAX_MESH_NODES}",
                    self.max_mesh_nodes
                ),
            ));
        }
        if !(0.0..=0.1).contains(&self.removal_threshold) {
            return Err(invalid(
                "removal_threshold",
                format!("{} is not in [0, 0.1]", self.removal_threshold),
            ));
        }
        if let NodeInsertion::Predicted {
            max_per_interval: 0,
        } = self.insertion
        {
            return Err(invalid(
                "insertion",
                "max_per_interval must be at least 1".into(),
            ));
        }
        if self.max_newton_iterations == 0 {
            return Err(invalid(
                "max_newton_iterations",
                "at least one Newton iteration is needed".into(),
            ));
        }
        if self.max_backtracks > MAX_BACKTRACKS_LIMIT {
            return Err(invalid(
                "max_backtracks",
                format!("{} > {MAX_BACKTRACKS_LIMIT}", self.max_backtracks),
            ));
        }
        if !(self.armijo > 0.0 && self.armijo < 0.5) {
            return Err(invalid(
                "armijo",
                format!("{} is not in (0, 0.5)", self.armijo),
            ));
        }
        Ok(())
    }

    /// The boundary tolerance in use.
    pub fn effective_boundary_tolerance(&self) -> f64 {
        self.boundary_tolerance.unwrap_or(self.tolerance)
    }

    /// Mesh points of [`Self::initial_mesh`] for the horizon `[t0, tf]`.
    pub fn mesh_times(&self, t0: f64, tf: f64) -> Result<Vec<f64>, CollocationError> {
        let times = match &self.initial_mesh {
            InitialMesh::Uniform(k) => {
                if *k == 0 {
                    return Err(invalid(
                        "initial_mesh",
                        "at least one mesh interval is needed".into(),
                    ));
                }
                if k.saturating_add(1) > self.max_mesh_nodes {
                    return Err(invalid(
                        "initial_mesh",
                        format!(
                            "{} mesh points exceed max_mesh_nodes = {}",
                            k.saturating_add(1),
                            self.max_mesh_nodes
                        ),
                    ));
                }
                uniform_mesh(t0, tf, *k)
            }
            InitialMesh::Times(times) => {
                let ok = times.len() >= 2
                    && times.iter().all(|t| t.is_finite())
                    && times.windows(2).all(|w| w[1] > w[0])
                    && times.first() == Some(&t0)
                    && times.last() == Some(&tf);
                if !ok {
                    return Err(invalid(
                        "initial_mesh",
                        format!("mesh points must increase strictly from t0 = {t0} to tf = {tf}"),
                    ));
                }
                times.clone()
            }
        };
        if times.len() > self.max_mesh_nodes {
            return Err(invalid(
                "initial_mesh",
                format!(
                    "{} mesh points exceed max_mesh_nodes = {}",
                    times.len(),
                    self.max_mesh_nodes
                ),
            ));
        }
        Ok(times)
    }
}

fn uniform_mesh(t0: f64, tf: f64, intervals: usize) -> Vec<f64> {
    let h = (tf - t0) / intervals as f64;
    (0..=intervals)
        .map(|i| {
            if i == intervals {
                tf
            } else {
                t0 + h * i as f64
            }
        })
        .collect()
}

/// Why a collocation solve stopped (all of these return a [`Solution`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum CollocationTermination {
    /// Every interval meets the residual tolerance and the boundary conditions their tolerance.
    Converged,
    /// The next refinement would exceed [`CollocationOptions::max_mesh_nodes`].
    MeshLimit,
    /// [`CollocationOptions::max_refinements`] refinements were made and the tolerance is still
    /// not met.
    RefinementLimit,
    /// The damped Newton method found no acceptable step on a mesh that needs no refinement.
    NewtonStalled,
    /// The Newton method reached its iteration limit on a mesh that needs no refinement.
    NewtonMaxIterations,
}

impl fmt::Display for CollocationTermination {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Converged => "converged",
            Self::MeshLimit => "mesh-node limit reached",
            Self::RefinementLimit => "refinement limit reached",
            Self::NewtonStalled => "Newton method stalled",
            Self::NewtonMaxIterations => "Newton iteration limit reached",
        })
    }
}

/// The [`Solution::termination`] of a collocation solve: the mesh and refinement limits are
/// reported as [`Termination::MaxIterations`] (a work limit), a stalled Newton method as
/// [`Termination::LineSearchFailed`]. The precise reason is in [`CollocationReport`].
impl From<CollocationTermination> for Termination {
    fn from(t: CollocationTermination) -> Self {
        match t {
            CollocationTermination::Converged => Termination::Converged,
            CollocationTermination::MeshLimit
            | CollocationTermination::RefinementLimit
            | CollocationTermination::NewtonMaxIterations => Termination::MaxIterations,
            CollocationTermination::NewtonStalled => Termination::LineSearchFailed,
        }
    }
}

/// How the Newton method ended on one mesh.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum NewtonStatus {
    /// The Newton tolerances were met.
    Converged,
    /// No acceptable step with a freshly evaluated Jacobian.
    Stalled,
    /// [`CollocationOptions::max_newton_iterations`] reached.
    MaxIterations,
}

/// One Newton solve on one mesh.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MeshStage {
    /// Mesh points.
    pub nodes: usize,
    /// Newton iterations (accepted steps) on this mesh.
    pub newton_iterations: u64,
    /// How the Newton method ended.
    pub newton: NewtonStatus,
    /// Largest RMS relative residual over the intervals after the Newton solve.
    pub max_rms_residual: f64,
    /// Max-norm of the boundary conditions after the Newton solve.
    pub boundary_residual: f64,
    /// Nodes inserted for the next mesh (0 for the last stage).
    pub nodes_added: usize,
    /// Nodes removed for the next mesh (0 for the last stage).
    pub nodes_removed: usize,
}

/// What a collocation solve did, beyond the [`Solution`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CollocationReport {
    /// Why the solve stopped.
    pub termination: CollocationTermination,
    /// Number of mesh refinements (mesh changes).
    pub mesh_refinements: usize,
    /// Mesh points of the final mesh.
    pub mesh_nodes: usize,
    /// Nodes inserted over all refinements.
    pub nodes_added: usize,
    /// Nodes removed over all refinements.
    pub nodes_removed: usize,
    /// RMS relative residual of each interval of the final mesh (`solve_bvp`'s
    /// `rms_residuals`); also stored as [`Solution::interval_defects`].
    pub rms_residuals: Vec<f64>,
    /// Largest of [`Self::rms_residuals`].
    pub max_rms_residual: f64,
    /// Evaluations of the full field Jacobian `G_y`.
    pub field_jacobian_evaluations: u64,
    /// One record per mesh.
    pub stages: Vec<MeshStage>,
}

/// Failures of the collocation method: invalid input and numerical breakdown.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CollocationError {
    /// An option is invalid.
    #[error("invalid collocation option {name}: {reason}")]
    InvalidOption {
        /// Option name.
        name: &'static str,
        /// Why it is invalid.
        reason: String,
    },
    /// The guess does not fit the problem.
    #[error("guess at t = {time}: expected {expected} values, found {found}")]
    GuessDimension {
        /// Time at which the guess was sampled.
        time: f64,
        /// Required length `2N`.
        expected: usize,
        /// Given length.
        found: usize,
    },
    /// The guess contains NaN or infinity.
    #[error("the guess is not finite at t = {time}")]
    GuessNonFinite {
        /// Time at which the guess was sampled.
        time: f64,
    },
    /// A pointwise evaluation of the Hamiltonian system failed at a point that must be valid
    /// (the guess, an interpolated refined mesh, the residual estimate, the dense output).
    #[error("Hamiltonian system evaluation failed at t = {time}: {source}")]
    Pmp {
        /// Time of the evaluation.
        time: f64,
        /// The PMP error.
        #[source]
        source: PmpError,
    },
    /// The cost quadrature on the dense output failed.
    #[error("cost quadrature failed: {source}")]
    CostQuadrature {
        /// The PMP error (it carries the time).
        #[source]
        source: PmpError,
    },
    /// The collocation Jacobian is singular: the Newton method cannot continue.
    #[error(
        "singular collocation Jacobian on a mesh of {mesh_nodes} nodes (pivot {column} of {size})"
    )]
    SingularJacobian {
        /// Mesh points.
        mesh_nodes: usize,
        /// Column of the failed pivot.
        column: usize,
        /// Order of the system.
        size: usize,
    },
}

// ---------------------------------------------------------------------------------------------
// Sparsity pattern
// ---------------------------------------------------------------------------------------------

/// The sparsity pattern of the collocation Jacobian on `mesh_nodes` mesh points for a problem
/// whose boundary Jacobians ([`Problem::boundary_jacobians`]) are `b0`, `bf` (`true` =
/// structurally nonzero): `B₀`'s first `N` rows on `y₀`, a dense `d × 2d` block row per
/// interval, and `B_f`'s last `N` rows on `y_{M-1}`.
pub fn jacobian_pattern(mesh_nodes: usize, b0: &DMatrix<f64>, bf: &DMatrix<f64>) -> DMatrix<bool> {
    let d = b0.ncols();
    let half = d / 2;
    let nodes = mesh_nodes.max(1);
    let size = d * nodes;
    let mut p = DMatrix::from_element(size, size, false);
    for r in 0..half {
        for c in 0..d {
            p[(r, c)] = b0[(r, c)] != 0.0;
        }
    }
    for i in 0..nodes - 1 {
        let row = half + i * d;
        for r in 0..d {
            for c in 0..2 * d {
                p[(row + r, i * d + c)] = true;
            }
        }
    }
    let row = size - half;
    let col = size - d;
    for r in 0..half {
        for c in 0..d {
            p[(row + r, col + c)] = bf[(half + r, c)] != 0.0;
        }
    }
    p
}

// ---------------------------------------------------------------------------------------------
// Almost-block-diagonal LU
// ---------------------------------------------------------------------------------------------

/// LU factorisation with row partial pivoting of the almost-block-diagonal collocation
/// Jacobian, stored by column blocks ("panels").
///
/// Panel `j` holds the rows that can have nonzeros in the columns of `y_j`: the `N` rows
/// carried over from panel `j - 1` (for `j = 0` the conditions at `t0`) and the `d` rows of
/// `c_j` (for the last panel, the `N` conditions at `tf`), each row with its `d` entries on
/// `y_j` (left part) and `d` on `y_{j+1}` (right part). The left part is reduced by Gaussian
/// elimination with partial pivoting over all the panel's rows, which also transforms the
/// right part: the first `d` rows become block row `j` of `U`, the other `N` rows are carried
/// to panel `j + 1`. This is exactly banded Gaussian elimination with partial pivoting (every
/// row a pivot search could choose is in the panel), but only the `(N + d) × 2d` panels are
/// stored and touched.
#[derive(Clone, Debug, Default)]
struct BlockLu {
    d: usize,
    half: usize,
    blocks: usize,
    /// Panels, `(N + d) × 2d` row-major each (the last panel has `d` rows and no right part).
    panels: Vec<f64>,
    /// Pivot row (within the panel) of each column.
    pivots: Vec<usize>,
}

impl BlockLu {
    fn new(d: usize) -> Self {
        Self {
            d,
            half: d / 2,
            ..Self::default()
        }
    }

    fn panel_len(&self) -> usize {
        (self.half + self.d) * 2 * self.d
    }

    /// Sizes the storage for `blocks` column blocks (mesh points). Entries are not meaningful
    /// afterwards: assembly writes every entry that the factorisation reads.
    fn resize(&mut self, blocks: usize) {
        let p = self.panel_len();
        self.blocks = blocks;
        if self.panels.len() != blocks * p {
            // Old contents are dead: clear first so that growing does not copy them.
            self.panels.clear();
            self.panels.resize(blocks * p, 0.0);
        }
        self.pivots.resize(blocks * self.d, 0);
    }

    /// Panel `j` (rows × `2d`, row-major).
    fn panel_mut(&mut self, j: usize) -> &mut [f64] {
        let p = self.panel_len();
        &mut self.panels[j * p..(j + 1) * p]
    }

    /// Rows of panel `j`.
    fn rows(&self, j: usize) -> usize {
        if j + 1 < self.blocks {
            self.half + self.d
        } else {
            self.d
        }
    }

    /// The assembled (unfactorised) matrix in equation order, for tests.
    #[cfg(test)]
    fn to_dense(&self) -> DMatrix<f64> {
        let (d, half, m) = (self.d, self.half, self.blocks);
        let p = self.panel_len();
        let n = d * m;
        let mut a = DMatrix::zeros(n, n);
        for j in 0..m {
            let panel = &self.panels[j * p..(j + 1) * p];
            // Rows of panel j that belong to it before elimination: B₀ for j = 0, then c_j or
            // the conditions at tf.
            let first = if j == 0 { 0 } else { half };
            for r in first..self.rows(j) {
                let row = if r < half {
                    r
                } else {
                    half + j * d + (r - half)
                };
                let width = if j + 1 < m { 2 * d } else { d };
                for c in 0..width {
                    a[(row, j * d + c)] = panel[r * 2 * d + c];
                }
            }
        }
        a
    }

    /// Factorises in place; `Err(column)` at a zero or non-finite pivot. (No relative pivot
    /// test: the rows of boundary conditions and of collocation residuals scale differently,
    /// and a nearly singular step is rejected by the damping instead.)
    fn factor(&mut self) -> Result<(), usize> {
        let (d, half, m) = (self.d, self.half, self.blocks);
        let p = self.panel_len();
        let stride = 2 * d;
        let mut pivot_row: SmallVec<[f64; 64]> = SmallVec::from_elem(0.0, stride);
        for j in 0..m {
            let rows = self.rows(j);
            let width = if j + 1 < m { stride } else { d };
            let (done, rest) = self.panels.split_at_mut((j + 1) * p);
            let panel = &mut done[j * p..];
            for k in 0..d {
                let mut piv = k;
                let mut best = panel[k * stride + k].abs();
                for r in k + 1..rows {
                    let v = panel[r * stride + k].abs();
                    if v > best {
                        best = v;
                        piv = r;
                    }
                }
                if !(best > 0.0 && best.is_finite()) {
                    return Err(j * d + k);
                }
                self.pivots[j * d + k] = piv;
                if piv != k {
                    // The multipliers left of column k stay with their rows (they are applied
                    // in sequence by the forward substitution).
                    for c in k..width {
                        panel.swap(k * stride + c, piv * stride + c);
                    }
                }
                let pivot = &mut pivot_row[..width - k];
                pivot.copy_from_slice(&panel[k * stride + k..k * stride + width]);
                let inv = 1.0 / pivot[0];
                for row in panel[(k + 1) * stride..rows * stride].chunks_exact_mut(stride) {
                    let l = row[k] * inv;
                    row[k] = l;
                    if l != 0.0 {
                        for (a, b) in row[k + 1..width].iter_mut().zip(&pivot[1..]) {
                            *a -= l * b;
                        }
                    }
                }
            }
            if j + 1 < m {
                // The rows below the pivots carry over to the next panel's left part.
                let next = &mut rest[..half * stride];
                for (dst, src) in next
                    .chunks_exact_mut(stride)
                    .zip(panel[d * stride..(d + half) * stride].chunks_exact(stride))
                {
                    dst[..d].copy_from_slice(&src[d..]);
                }
            }
        }
        Ok(())
    }

    /// Solves `A x = b` in place: `b` in equation order on entry, `x` by mesh point on exit.
    fn solve_in_place(&self, b: &mut [f64]) {
        let (d, half, m) = (self.d, self.half, self.blocks);
        let p = self.panel_len();
        let stride = 2 * d;
        let mut z: SmallVec<[f64; 64]> = SmallVec::from_elem(0.0, half + d);
        z[..half].copy_from_slice(&b[..half]);
        for j in 0..m {
            let rows = self.rows(j);
            let start = half + j * d;
            z[half..rows].copy_from_slice(&b[start..start + rows - half]);
            let panel = &self.panels[j * p..(j + 1) * p];
            for k in 0..d {
                let piv = self.pivots[j * d + k];
                if piv != k {
                    z.swap(k, piv);
                }
                let zk = z[k];
                if zk != 0.0 {
                    for (zr, row) in z[k + 1..rows]
                        .iter_mut()
                        .zip(panel[(k + 1) * stride..].chunks_exact(stride))
                    {
                        *zr -= row[k] * zk;
                    }
                }
            }
            b[j * d..(j + 1) * d].copy_from_slice(&z[..d]);
            if j + 1 < m {
                z.copy_within(d..d + half, 0);
            }
        }
        for j in (0..m).rev() {
            let panel = &self.panels[j * p..(j + 1) * p];
            let (head, tail) = b.split_at_mut((j + 1) * d);
            let x = &mut head[j * d..];
            if j + 1 < m {
                let next = &tail[..d];
                for (xk, row) in x.iter_mut().zip(panel.chunks_exact(stride)) {
                    *xk -= dot(&row[d..], next);
                }
            }
            for k in (0..d).rev() {
                let row = &panel[k * stride..k * stride + d];
                let s = x[k] - dot(&row[k + 1..], &x[k + 1..]);
                x[k] = s / row[k];
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// The discretised system
// ---------------------------------------------------------------------------------------------

/// Work counters of one solve.
#[derive(Clone, Copy, Debug, Default)]
struct Work {
    newton_iterations: u64,
    residual_evaluations: u64,
    jacobian_evaluations: u64,
    rhs_evaluations: u64,
    field_jacobians: u64,
    jacobian_vector_products: u64,
}

/// Values of the discretisation at one iterate: `y`, `f = G(y)` at the nodes, the midpoint
/// values and fields, and the global residual.
#[derive(Clone, Debug, Default)]
struct Iterate {
    y: Vec<f64>,
    f: Vec<f64>,
    y_mid: Vec<f64>,
    f_mid: Vec<f64>,
    residual: Vec<f64>,
}

impl Iterate {
    /// Sizes the buffers for `nodes` mesh points; their contents are dead afterwards.
    fn resize(&mut self, nodes: usize, d: usize) {
        for v in [
            &mut self.y,
            &mut self.f,
            &mut self.y_mid,
            &mut self.f_mid,
            &mut self.residual,
        ] {
            v.clear();
        }
        self.y.resize(nodes * d, 0.0);
        self.f.resize(nodes * d, 0.0);
        self.y_mid.resize((nodes - 1) * d, 0.0);
        self.f_mid.resize((nodes - 1) * d, 0.0);
        self.residual.resize(nodes * d, 0.0);
    }
}

/// Value and time-derivative of the cubic Hermite interpolant on `[t_i, t_i + h]` at `θ ∈ [0, 1]`.
#[allow(clippy::too_many_arguments)]
fn cubic_hermite(
    theta: f64,
    h: f64,
    y0: &[f64],
    f0: &[f64],
    y1: &[f64],
    f1: &[f64],
    value: &mut [f64],
    derivative: Option<&mut [f64]>,
) {
    let (s, s2, s3) = (theta, theta * theta, theta * theta * theta);
    let h00 = 2.0 * s3 - 3.0 * s2 + 1.0;
    let h10 = s3 - 2.0 * s2 + s;
    let h01 = -2.0 * s3 + 3.0 * s2;
    let h11 = s3 - s2;
    for k in 0..value.len() {
        value[k] = h00 * y0[k] + h * h10 * f0[k] + h01 * y1[k] + h * h11 * f1[k];
    }
    if let Some(dv) = derivative {
        let d00 = 6.0 * s2 - 6.0 * s;
        let d10 = 3.0 * s2 - 4.0 * s + 1.0;
        let d01 = -d00;
        let d11 = 3.0 * s2 - 2.0 * s;
        for k in 0..dv.len() {
            dv[k] = (d00 * y0[k] + d01 * y1[k]) / h + d10 * f0[k] + d11 * f1[k];
        }
    }
}

/// The collocation system of a problem on one mesh, with its workspaces.
struct CollocationSystem<'a, P: Plant> {
    problem: &'a Problem<P>,
    options: &'a CollocationOptions,
    d: usize,
    half: usize,
    t: Vec<f64>,
    h: Vec<f64>,
    current: Iterate,
    trial: Iterate,
    step: Vec<f64>,
    step_trial: Vec<f64>,
    bc: Vec<f64>,
    lu: BlockLu,
    /// `G_y` from the last AD evaluation, on the mesh where it was evaluated.
    jacobians: JacobianSource,
    /// Scratch `d × d` blocks `A`, `B`, `C` of one interval.
    block_a: Vec<f64>,
    block_b: Vec<f64>,
    block_c: Vec<f64>,
    block_ca: Vec<f64>,
    block_cb: Vec<f64>,
    work: Work,
    log: Vec<IterationRecord>,
}

/// The field Jacobians `G_y` (`d × d` column-major each) at the nodes and midpoints of the mesh
/// on which they were last evaluated by AD. On that mesh they are used as they are; on a
/// refined mesh they are interpolated in time (quadratically on each source interval through
/// its node, midpoint and node values), which gives the simplified-Newton matrix.
#[derive(Clone, Debug, Default)]
struct JacobianSource {
    t: Vec<f64>,
    nodes: Vec<f64>,
    midpoints: Vec<f64>,
    /// The source mesh is the current mesh.
    on_current_mesh: bool,
}

impl JacobianSource {
    fn is_empty(&self) -> bool {
        self.t.len() < 2
    }

    /// `G_y` at time `time` into `out`; `cursor` is the source interval to start the search
    /// from (times are visited in increasing order).
    fn interpolate(&self, time: f64, cursor: &mut usize, out: &mut [f64]) {
        let dd = out.len();
        let last = self.t.len() - 2;
        while *cursor < last && time > self.t[*cursor + 1] {
            *cursor += 1;
        }
        let i = *cursor;
        let theta = (time - self.t[i]) / (self.t[i + 1] - self.t[i]);
        let a = &self.nodes[i * dd..(i + 1) * dd];
        let mid = &self.midpoints[i * dd..(i + 1) * dd];
        let b = &self.nodes[(i + 1) * dd..(i + 2) * dd];
        let l0 = 2.0 * (theta - 0.5) * (theta - 1.0);
        let lm = -4.0 * theta * (theta - 1.0);
        let l1 = 2.0 * theta * (theta - 0.5);
        for (((o, x), y), z) in out.iter_mut().zip(a).zip(mid).zip(b) {
            *o = l0 * x + lm * y + l1 * z;
        }
    }
}

/// A planned refinement of the mesh.
#[derive(Clone, Debug)]
struct Refinement {
    t: Vec<f64>,
    y: Vec<f64>,
    /// For each new node, its index on the previous mesh if it was a node there.
    old_node: Vec<Option<usize>>,
    /// For each new interval, its index on the previous mesh if it was an interval there.
    old_interval: Vec<Option<usize>>,
    added: usize,
    removed: usize,
}

impl<'a, P: Plant> CollocationSystem<'a, P> {
    fn new(
        problem: &'a Problem<P>,
        options: &'a CollocationOptions,
        t: Vec<f64>,
        y: Vec<f64>,
    ) -> Self {
        let d = problem.dimension();
        let half = d / 2;
        let mut s = Self {
            problem,
            options,
            d,
            half,
            t: Vec::new(),
            h: Vec::new(),
            current: Iterate::default(),
            trial: Iterate::default(),
            step: Vec::new(),
            step_trial: Vec::new(),
            bc: vec![0.0; d],
            lu: BlockLu::new(d),
            jacobians: JacobianSource::default(),
            block_a: vec![0.0; d * d],
            block_b: vec![0.0; d * d],
            block_c: vec![0.0; d * d],
            block_ca: vec![0.0; d * d],
            block_cb: vec![0.0; d * d],
            work: Work::default(),
            log: Vec::new(),
        };
        s.set_mesh(t, y);
        let m = s.nodes();
        s.trial.resize(m, d);
        s
    }

    fn nodes(&self) -> usize {
        self.t.len()
    }

    fn size(&self) -> usize {
        self.nodes() * self.d
    }

    /// Installs a new mesh with values `y` (length `M d`). The trial iterate is not resized (a refinement still reads the old values from it).
    fn set_mesh(&mut self, t: Vec<f64>, y: Vec<f64>) {
        let (m, d) = (t.len(), self.d);
        self.h.clear();
        self.h.extend(t.windows(2).map(|w| w[1] - w[0]));
        self.t = t;
        self.current.resize(m, d);
        self.current.y.copy_from_slice(&y);
        self.step.resize(m * d, 0.0);
        self.step_trial.resize(m * d, 0.0);
        self.jacobians.on_current_mesh = false;
    }

    /// Evaluates `f`, the midpoint values and the residual of `it.y`; `Err((t, e))` at the
    /// first failed evaluation of the field. Nodes with `known_nodes[i]` already hold their
    /// `f`, intervals with `known_midpoints[i]` their midpoint value and field (empty slices:
    /// nothing known).
    #[allow(clippy::too_many_arguments)]
    fn evaluate(
        problem: &Problem<P>,
        t: &[f64],
        h: &[f64],
        it: &mut Iterate,
        bc: &mut [f64],
        work: &mut Work,
        known_nodes: &[bool],
        known_midpoints: &[bool],
    ) -> Result<(), (f64, PmpError)> {
        let system = problem.system();
        let d = problem.dimension();
        let half = d / 2;
        let m = t.len();
        work.residual_evaluations += 1;
        for (i, &ti) in t.iter().enumerate() {
            if known_nodes.get(i) == Some(&true) {
                continue;
            }
            work.rhs_evaluations += 1;
            system
                .field(ti, &it.y[i * d..(i + 1) * d], &mut it.f[i * d..(i + 1) * d])
                .map_err(|e| (ti, e))?;
        }
        for i in 0..m - 1 {
            let hi = h[i];
            let (y0, y1) = (&it.y[i * d..(i + 1) * d], &it.y[(i + 1) * d..(i + 2) * d]);
            let (f0, f1) = (&it.f[i * d..(i + 1) * d], &it.f[(i + 1) * d..(i + 2) * d]);
            let fm = &mut it.f_mid[i * d..(i + 1) * d];
            if known_midpoints.get(i) != Some(&true) {
                let ym = &mut it.y_mid[i * d..(i + 1) * d];
                for k in 0..d {
                    ym[k] = 0.5 * (y0[k] + y1[k]) - 0.125 * hi * (f1[k] - f0[k]);
                }
                let tm = t[i] + 0.5 * hi;
                work.rhs_evaluations += 1;
                system.field(tm, ym, fm).map_err(|e| (tm, e))?;
            }
            let row = &mut it.residual[half + i * d..half + (i + 1) * d];
            for k in 0..d {
                row[k] = y1[k] - y0[k] - hi / 6.0 * (f0[k] + 4.0 * fm[k] + f1[k]);
            }
        }
        problem.boundary_residual(&it.y[..d], &it.y[(m - 1) * d..], bc);
        it.residual[..half].copy_from_slice(&bc[..half]);
        let n = m * d;
        it.residual[n - half..].copy_from_slice(&bc[half..]);
        if it.residual.iter().any(|v| !v.is_finite()) {
            return Err((t[m - 1], PmpError::NonFinite { time: t[m - 1] }));
        }
        Ok(())
    }

    fn evaluate_current(&mut self) -> Result<(), CollocationError> {
        Self::evaluate(
            self.problem,
            &self.t,
            &self.h,
            &mut self.current,
            &mut self.bc,
            &mut self.work,
            &[],
            &[],
        )
        .map_err(|(time, source)| CollocationError::Pmp { time, source })
    }

    /// Evaluates `G_y` by AD at the nodes and midpoints of the current iterate; the current
    /// mesh becomes the Jacobian source.
    fn evaluate_jacobians(&mut self) -> Result<(), CollocationError> {
        let (d, m) = (self.d, self.nodes());
        let dd = d * d;
        let system = self.problem.system();
        let source = &mut self.jacobians;
        source.t.clear();
        source.t.extend_from_slice(&self.t);
        source.nodes.resize(m * dd, 0.0);
        source.midpoints.resize((m - 1) * dd, 0.0);
        for i in 0..m {
            let time = self.t[i];
            self.work.field_jacobians += 1;
            let j = system
                .field_jacobian(time, &self.current.y[i * d..(i + 1) * d])
                .map_err(|source| CollocationError::Pmp { time, source })?;
            source.nodes[i * dd..(i + 1) * dd].copy_from_slice(j.as_slice());
        }
        for i in 0..m - 1 {
            let time = self.t[i] + 0.5 * self.h[i];
            self.work.field_jacobians += 1;
            let j = system
                .field_jacobian(time, &self.current.y_mid[i * d..(i + 1) * d])
                .map_err(|source| CollocationError::Pmp { time, source })?;
            source.midpoints[i * dd..(i + 1) * dd].copy_from_slice(j.as_slice());
        }
        source.on_current_mesh = true;
        Ok(())
    }

    /// Writes the collocation Jacobian built from the Jacobian source into the block storage.
    fn assemble(&mut self) {
        let (d, half, m) = (self.d, self.half, self.nodes());
        let dd = d * d;
        let stride = 2 * d;
        self.lu.resize(m);
        self.work.jacobian_evaluations += 1;
        let (b0, bf) = self
            .problem
            .boundary_jacobians(&self.current.y[(m - 1) * d..]);
        let first = self.lu.panel_mut(0);
        for r in 0..half {
            for c in 0..d {
                first[r * stride + c] = b0[(r, c)];
            }
        }
        let source = &self.jacobians;
        let direct = source.on_current_mesh;
        let mut cursor = 0;
        if direct {
            self.block_b.copy_from_slice(&source.nodes[..dd]);
        } else {
            source.interpolate(self.t[0], &mut cursor, &mut self.block_b);
        }
        for i in 0..m - 1 {
            let hi = self.h[i];
            std::mem::swap(&mut self.block_a, &mut self.block_b);
            if direct {
                self.block_b
                    .copy_from_slice(&source.nodes[(i + 1) * dd..(i + 2) * dd]);
                self.block_c
                    .copy_from_slice(&source.midpoints[i * dd..(i + 1) * dd]);
            } else {
                source.interpolate(self.t[i] + 0.5 * hi, &mut cursor, &mut self.block_c);
                source.interpolate(self.t[i + 1], &mut cursor, &mut self.block_b);
            }
            // Column-major d × d blocks: A (node i), B (node i+1), C (midpoint).
            let (a, b, c) = (&self.block_a, &self.block_b, &self.block_c);
            multiply(c, a, &mut self.block_ca, d);
            multiply(c, b, &mut self.block_cb, d);
            let (ca, cb) = (&self.block_ca, &self.block_cb);
            let (h6, h3, h12) = (hi / 6.0, hi / 3.0, hi * hi / 12.0);
            // Rows N … N+d of panel i: [L_i  R_i]; the carried rows' right part starts at zero.
            let panel = self.lu.panel_mut(i);
            for row in panel[..half * stride].chunks_exact_mut(stride) {
                row[d..].fill(0.0);
            }
            for (r, row) in panel[half * stride..].chunks_exact_mut(stride).enumerate() {
                for col in 0..d {
                    let k = col * d + r;
                    let delta = if r == col { 1.0 } else { 0.0 };
                    row[col] = -delta - h6 * a[k] - h3 * c[k] - h12 * ca[k];
                    row[d + col] = delta - h6 * b[k] - h3 * c[k] + h12 * cb[k];
                }
            }
        }
        let last = self.lu.panel_mut(m - 1);
        for r in 0..half {
            for c in 0..d {
                last[(half + r) * stride + c] = bf[(half + r, c)];
            }
        }
    }

    /// Assembles and factorises the Jacobian, with `G_y` evaluated afresh at the current
    /// iterate if `fresh` (or if there is no Jacobian source yet); returns whether it was.
    fn assemble_and_factor(&mut self, fresh: bool) -> Result<bool, CollocationError> {
        let fresh = fresh || self.jacobians.is_empty();
        if fresh {
            self.evaluate_jacobians()?;
        }
        self.assemble();
        let (mesh_nodes, size) = (self.nodes(), self.size());
        self.lu
            .factor()
            .map_err(|column| CollocationError::SingularJacobian {
                mesh_nodes,
                column,
                size,
            })?;
        Ok(fresh)
    }

    /// The Newton tolerances at an iterate.
    fn meets_newton_tolerance(&self, it: &Iterate) -> bool {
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
    fn newton(&mut self) -> Result<(NewtonStatus, u64), CollocationError> {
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
            if !have_step {
                if !factorised || want_fresh {
                    fresh = self.assemble_and_factor(want_fresh)?;
                    factorised = true;
                    want_fresh = false;
                }
                for (s, r) in self.step.iter_mut().zip(&self.current.residual) {
                    *s = -r;
                }
                self.lu.solve_in_place(&mut self.step);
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
                self.lu.solve_in_place(&mut self.step_trial);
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

    /// RMS relative residual of every interval at the current (evaluated) iterate.
    fn rms_residuals(&mut self) -> Result<Vec<f64>, CollocationError> {
        let (d, half, m) = (self.d, self.half, self.nodes());
        let system = self.problem.system();
        let offset = 0.5 * (3.0_f64 / 7.0).sqrt();
        let mut value = vec![0.0; d];
        let mut slope = vec![0.0; d];
        let mut field = vec![0.0; d];
        let mut out = Vec::with_capacity(m - 1);
        for i in 0..m - 1 {
            let hi = self.h[i];
            let it = &self.current;
            let (y0, y1) = (&it.y[i * d..(i + 1) * d], &it.y[(i + 1) * d..(i + 2) * d]);
            let (f0, f1) = (&it.f[i * d..(i + 1) * d], &it.f[(i + 1) * d..(i + 2) * d]);
            let col = &it.residual[half + i * d..half + (i + 1) * d];
            let fm = &it.f_mid[i * d..(i + 1) * d];
            let mut mid = 0.0;
            for k in 0..d {
                let r = 1.5 * col[k] / hi / (1.0 + fm[k].abs());
                mid += r * r;
            }
            let mut sides = 0.0;
            for theta in [0.5 - offset, 0.5 + offset] {
                cubic_hermite(theta, hi, y0, f0, y1, f1, &mut value, Some(&mut slope));
                let time = self.t[i] + theta * hi;
                self.work.rhs_evaluations += 1;
                system
                    .field(time, &value, &mut field)
                    .map_err(|source| CollocationError::Pmp { time, source })?;
                for k in 0..d {
                    let r = (slope[k] - field[k]) / (1.0 + field[k].abs());
                    sides += r * r;
                }
            }
            out.push((0.5 * (32.0 / 45.0 * mid + 49.0 / 90.0 * sides)).sqrt());
        }
        Ok(out)
    }

    /// Plans the next mesh from the RMS residuals.
    fn refined_mesh(&self, rms: &[f64]) -> Refinement {
        let (d, m) = (self.d, self.nodes());
        let tol = self.options.tolerance;
        let low = self.options.removal_threshold * tol;
        // Interior nodes to remove: both neighbouring intervals far below the tolerance, and
        // no two removals in a row (each merges a pair of intervals).
        let mut remove = vec![false; m];
        if low > 0.0 {
            let mut j = 1;
            while j + 1 < m {
                if rms[j - 1] < low && rms[j] < low {
                    remove[j] = true;
                    j += 2;
                } else {
                    j += 1;
                }
            }
        }
        let capacity = m + 2 * rms.len();
        let mut plan = Refinement {
            t: Vec::with_capacity(capacity),
            y: Vec::with_capacity(capacity * d),
            old_node: Vec::with_capacity(capacity),
            old_interval: Vec::with_capacity(capacity),
            added: 0,
            removed: 0,
        };
        let mut value = vec![0.0; d];
        let it = &self.current;
        for i in 0..m {
            if remove[i] {
                plan.removed += 1;
            } else {
                plan.t.push(self.t[i]);
                plan.y.extend_from_slice(&it.y[i * d..(i + 1) * d]);
                plan.old_node.push(Some(i));
            }
            if i + 1 == m {
                break;
            }
            let parts = match self.options.insertion {
                NodeInsertion::SolveBvp => {
                    if rms[i] >= 100.0 * tol {
                        3
                    } else if rms[i] > tol {
                        2
                    } else {
                        1
                    }
                }
                NodeInsertion::Predicted { max_per_interval } => {
                    if rms[i] > tol {
                        // The residual scales as h³: aim at half the tolerance.
                        let k = (2.0 * rms[i] / tol).cbrt().ceil();
                        (k as usize).clamp(2, max_per_interval + 1)
                    } else {
                        1
                    }
                }
            };
            let hi = self.h[i];
            for p in 1..parts {
                let theta = p as f64 / parts as f64;
                cubic_hermite(
                    theta,
                    hi,
                    &it.y[i * d..(i + 1) * d],
                    &it.f[i * d..(i + 1) * d],
                    &it.y[(i + 1) * d..(i + 2) * d],
                    &it.f[(i + 1) * d..(i + 2) * d],
                    &mut value,
                    None,
                );
                plan.t.push(self.t[i] + theta * hi);
                plan.y.extend_from_slice(&value);
                plan.old_node.push(None);
                plan.added += 1;
            }
        }
        plan.old_interval
            .extend(plan.old_node.windows(2).map(|w| match (w[0], w[1]) {
                (Some(a), Some(b)) if b == a + 1 => Some(a),
                _ => None,
            }));
        plan
    }

    /// Moves to a refined mesh: values from the cubic interpolant, fields reused where the
    /// nodes or intervals are unchanged. The Jacobian source stays (it is interpolated).
    fn apply_refinement(&mut self, plan: Refinement) -> Result<(), CollocationError> {
        let d = self.d;
        // The old values move to the trial iterate, whose memory the new mesh then reuses.
        std::mem::swap(&mut self.current, &mut self.trial);
        let Refinement {
            t,
            y,
            old_node,
            old_interval,
            ..
        } = plan;
        self.set_mesh(t, y);
        let m = self.nodes();
        let old = &self.trial;
        let known_nodes: Vec<bool> = old_node.iter().map(Option::is_some).collect();
        for (k, o) in old_node.iter().enumerate() {
            if let Some(i) = *o {
                self.current.f[k * d..(k + 1) * d].copy_from_slice(&old.f[i * d..(i + 1) * d]);
            }
        }
        let known_midpoints: Vec<bool> = old_interval.iter().map(Option::is_some).collect();
        for (k, o) in old_interval.iter().enumerate() {
            if let Some(i) = *o {
                self.current.y_mid[k * d..(k + 1) * d]
                    .copy_from_slice(&old.y_mid[i * d..(i + 1) * d]);
                self.current.f_mid[k * d..(k + 1) * d]
                    .copy_from_slice(&old.f_mid[i * d..(i + 1) * d]);
            }
        }
        Self::evaluate(
            self.problem,
            &self.t,
            &self.h,
            &mut self.current,
            &mut self.bc,
            &mut self.work,
            &known_nodes,
            &known_midpoints,
        )
        .map_err(|(time, source)| CollocationError::Pmp { time, source })?;
        self.trial.resize(m, d);
        Ok(())
    }

    /// Dense-output solution at the current iterate.
    fn build_solution(&mut self, method: String) -> Result<Solution, CollocationError> {
        let problem = self.problem;
        let system = problem.system();
        let (d, m) = (self.d, self.nodes());
        let controls = system.controls();
        let mut knots = Vec::with_capacity(m);
        for i in 0..m {
            let time = self.t[i];
            let y = &self.current.y[i * d..(i + 1) * d];
            let dy = self.current.f[i * d..(i + 1) * d].to_vec();
            let mut ddy = vec![0.0; d];
            let mut u = vec![0.0; controls];
            let pmp = |source| CollocationError::Pmp { time, source };
            self.work.jacobian_vector_products += 1;
            system
                .field_jacobian_vector_forward(time, y, &dy, &mut ddy)
                .map_err(pmp)?;
            system.optimal_control(time, y, &mut u).map_err(pmp)?;
            knots.push(Knot {
                t: time,
                y: y.to_vec(),
                dy,
                ddy,
                u,
            });
        }
        let n = self.size();
        let half = self.half;
        let residual = &self.current.residual;
        let boundary = max_abs(&residual[..half]).max(max_abs(&residual[n - half..]));
        let mut solution = Solution {
            method,
            states: system.states(),
            controls,
            desensitized: problem.desensitized_names(),
            t0: problem.t0(),
            tf: problem.tf(),
            nodes: self.t.clone(),
            knots,
            cost: 0.0,
            boundary_residual: boundary,
            interval_defects: Vec::new(),
            residual_norm: max_abs(residual),
            counters: SolveCounters::default(),
            termination: Termination::Converged,
            log: self.log.clone(),
        };
        solution.cost = quadrature_cost(problem, &solution)
            .map_err(|source| CollocationError::CostQuadrature { source })?;
        Ok(solution)
    }
}

/// `out = x y` for column-major `d × d` matrices.
fn multiply(x: &[f64], y: &[f64], out: &mut [f64], d: usize) {
    for (out_col, y_col) in out.chunks_exact_mut(d).zip(y.chunks_exact(d)) {
        out_col.fill(0.0);
        for (x_col, &ykc) in x.chunks_exact(d).zip(y_col) {
            for (o, xv) in out_col.iter_mut().zip(x_col) {
                *o += xv * ykc;
            }
        }
    }
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn max_abs(v: &[f64]) -> f64 {
    v.iter().fold(0.0_f64, |a, x| a.max(x.abs()))
}

// ---------------------------------------------------------------------------------------------
// The method
// ---------------------------------------------------------------------------------------------

/// The collocation method: options only; the problem and the guess come with each solve.
#[derive(Clone, Debug, Default)]
pub struct Collocation {
    /// Method options.
    pub options: CollocationOptions,
}

impl Collocation {
    /// A solver with validated options.
    pub fn new(options: CollocationOptions) -> Result<Self, CollocationError> {
        options.validate()?;
        Ok(Self { options })
    }

    /// Solves `problem` from `guess`. Non-convergence is not an error: the returned solution
    /// carries the last iterate and its [`crate::solution::Termination`]
    /// (see [`Self::solve_with_report`] for the collocation-specific outcome).
    pub fn solve<P: Plant>(
        &self,
        problem: &Problem<P>,
        guess: &Guess,
    ) -> Result<Solution, CollocationError> {
        self.solve_with_report(problem, guess).map(|(s, _)| s)
    }

    /// The initial mesh: the guess's knot times for a warm start on the same horizon (when
    /// [`CollocationOptions::reuse_guess_mesh`] is set), else [`CollocationOptions::initial_mesh`].
    fn initial_mesh<P: Plant>(
        &self,
        problem: &Problem<P>,
        guess: &Guess,
    ) -> Result<Vec<f64>, CollocationError> {
        let (t0, tf) = (problem.t0(), problem.tf());
        if let (true, Guess::Solution(s)) = (self.options.reuse_guess_mesh, guess)
            && s.t0 == t0
            && s.tf == tf
        {
            let gap = 1e-12 * (tf - t0);
            let mut times: Vec<f64> = Vec::with_capacity(s.knots.len());
            for k in &s.knots {
                let t = k.t;
                if t.is_finite()
                    && t > t0 + gap
                    && t < tf - gap
                    && times.last().is_none_or(|&last| t > last + gap)
                {
                    times.push(t);
                }
            }
            if times.len() + 2 <= self.options.max_mesh_nodes {
                times.insert(0, t0);
                times.push(tf);
                return Ok(times);
            }
        }
        self.options.mesh_times(t0, tf)
    }

    /// Like [`Self::solve`], and also returns what the mesh refinement did.
    pub fn solve_with_report<P: Plant>(
        &self,
        problem: &Problem<P>,
        guess: &Guess,
    ) -> Result<(Solution, CollocationReport), CollocationError> {
        let options = &self.options;
        options.validate()?;
        let d = problem.dimension();
        let mesh = self.initial_mesh(problem, guess)?;
        let mut y = Vec::with_capacity(mesh.len() * d);
        for &time in &mesh {
            let g = guess.at(problem, time);
            if g.len() != d {
                return Err(CollocationError::GuessDimension {
                    time,
                    expected: d,
                    found: g.len(),
                });
            }
            if g.iter().any(|v| !v.is_finite()) {
                return Err(CollocationError::GuessNonFinite { time });
            }
            y.extend_from_slice(g.as_slice());
        }
        let mut system = CollocationSystem::new(problem, options, mesh, y);
        system.evaluate_current()?;
        let mut stages = Vec::new();
        let (mut refinements, mut total_added, mut total_removed) = (0, 0, 0);
        let (termination, rms) = loop {
            let (newton, iterations) = system.newton()?;
            let rms = system.rms_residuals()?;
            let n = system.size();
            let residual = &system.current.residual;
            let boundary =
                max_abs(&residual[..system.half]).max(max_abs(&residual[n - system.half..]));
            let mut stage = MeshStage {
                nodes: system.nodes(),
                newton_iterations: iterations,
                newton,
                max_rms_residual: max_abs(&rms),
                boundary_residual: boundary,
                nodes_added: 0,
                nodes_removed: 0,
            };
            let newton_end = match newton {
                NewtonStatus::Converged => CollocationTermination::Converged,
                NewtonStatus::Stalled => CollocationTermination::NewtonStalled,
                NewtonStatus::MaxIterations => CollocationTermination::NewtonMaxIterations,
            };
            if !options.adapt_mesh {
                stages.push(stage);
                break (newton_end, rms);
            }
            let plan = system.refined_mesh(&rms);
            let (added, removed) = (plan.added, plan.removed);
            if added == 0 {
                stages.push(stage);
                break (newton_end, rms);
            }
            if refinements >= options.max_refinements {
                stages.push(stage);
                break (CollocationTermination::RefinementLimit, rms);
            }
            if plan.t.len() > options.max_mesh_nodes {
                stages.push(stage);
                break (CollocationTermination::MeshLimit, rms);
            }
            stage.nodes_added = added;
            stage.nodes_removed = removed;
            stages.push(stage);
            refinements += 1;
            total_added += added;
            total_removed += removed;
            system.apply_refinement(plan)?;
        };
        let method = format!("collocation (Lobatto IIIA, {} nodes)", system.nodes());
        let mut solution = system.build_solution(method)?;
        let w = system.work;
        solution.counters = SolveCounters {
            newton_iterations: w.newton_iterations,
            residual_evaluations: w.residual_evaluations,
            jacobian_evaluations: w.jacobian_evaluations,
            rhs_evaluations: w.rhs_evaluations,
            jacobian_vector_products: w.jacobian_vector_products,
            integration_steps: 0,
            continuation_steps: 0,
        };
        solution.termination = termination.into();
        solution.interval_defects = rms.clone();
        let report = CollocationReport {
            termination,
            mesh_refinements: refinements,
            mesh_nodes: system.nodes(),
            nodes_added: total_added,
            nodes_removed: total_removed,
            max_rms_residual: max_abs(&rms),
            rms_residuals: rms,
            field_jacobian_evaluations: w.field_jacobians,
            stages,
        };
        Ok((solution, report))
    }
}

// ---------------------------------------------------------------------------------------------
// Tests of the internals
// ---------------------------------------------------------------------------------------------

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cases::mass_spring;
    use nalgebra::DVector;

    fn leak<T>(v: T) -> &'static T {
        Box::leak(Box::new(v))
    }

    fn make_system(
        robust: bool,
        nodes: usize,
    ) -> CollocationSystem<'static, mass_spring::MassSpring> {
        let problem = leak(mass_spring::problem(robust).expect("valid problem"));
        let options = leak(CollocationOptions::default());
        let d = problem.dimension();
        // A non-uniform mesh and a smooth iterate with non-zero costates.
        let t: Vec<f64> = (0..nodes)
            .map(|i| {
                let s = i as f64 / (nodes - 1) as f64;
                2.0 * (s + 0.1 * (std::f64::consts::PI * s).sin())
            })
            .map(|t: f64| t.min(2.0))
            .collect();
        let mut y = Vec::with_capacity(nodes * d);
        for &ti in &t {
            let g = problem.default_guess(ti);
            for k in 0..d {
                y.push(g[k] + 0.1 * ((k + 1) as f64 * ti).cos());
            }
        }
        let mut s = CollocationSystem::new(problem, options, t, y);
        s.evaluate_current().expect("evaluates");
        s
    }

    fn dense_jacobian(s: &CollocationSystem<'_, mass_spring::MassSpring>) -> DMatrix<f64> {
        s.lu.to_dense()
    }

    #[test]
    fn jacobian_pattern_matches_assembled_nonzeros() {
        for robust in [false, true] {
            let nodes = 5;
            let mut s = make_system(robust, nodes);
            s.evaluate_jacobians().expect("evaluates");
            s.assemble();
            let jac = dense_jacobian(&s);
            let d = s.d;
            let (b0, bf) = s
                .problem
                .boundary_jacobians(&s.current.y[(nodes - 1) * d..]);
            let pattern = jacobian_pattern(nodes, &b0, &bf);
            assert_eq!(pattern.shape(), jac.shape());
            for r in 0..jac.nrows() {
                for c in 0..jac.ncols() {
                    if jac[(r, c)] != 0.0 {
                        assert!(pattern[(r, c)], "nonzero outside the pattern at ({r}, {c})");
                    }
                }
            }
            // The boundary rows are exactly the pattern; each collocation block is non-trivial
            // and its diagonal (±I + O(h)) is nonzero.
            let half = d / 2;
            for r in (0..half).chain(jac.nrows() - half..jac.nrows()) {
                for c in 0..jac.ncols() {
                    assert_eq!(
                        pattern[(r, c)],
                        jac[(r, c)] != 0.0,
                        "boundary row {r}, col {c}"
                    );
                }
            }
            for i in 0..nodes - 1 {
                for k in 0..d {
                    let r = half + i * d + k;
                    assert!(jac[(r, i * d + k)] != 0.0 && jac[(r, (i + 1) * d + k)] != 0.0);
                }
            }
        }
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        for robust in [false, true] {
            let nodes = 4;
            let mut s = make_system(robust, nodes);
            s.evaluate_jacobians().expect("evaluates");
            s.assemble();
            let jac = dense_jacobian(&s);
            let n = s.size();
            let base = s.current.clone();
            let mut fd = DMatrix::zeros(n, n);
            for c in 0..n {
                let eps = 1e-6 * (1.0 + base.y[c].abs());
                let mut plus = base.clone();
                plus.y[c] += eps;
                let mut minus = base.clone();
                minus.y[c] -= eps;
                let mut work = Work::default();
                let mut bc = vec![0.0; s.d];
                for point in [&mut plus, &mut minus] {
                    CollocationSystem::evaluate(
                        s.problem,
                        &s.t,
                        &s.h,
                        point,
                        &mut bc,
                        &mut work,
                        &[],
                        &[],
                    )
                    .expect("evaluates");
                }
                for r in 0..n {
                    fd[(r, c)] = (plus.residual[r] - minus.residual[r]) / (2.0 * eps);
                }
            }
            let err = (&jac - &fd).amax();
            assert!(
                err < 1e-7 * (1.0 + jac.amax()),
                "robust = {robust}: |J - FD| = {err:e}"
            );
        }
    }

    #[test]
    fn block_lu_solves_like_dense_lu() {
        // Random almost-block-diagonal matrices in the collocation layout, with weak diagonals
        // so that rows are interchanged (also across the carried rows).
        let mut state = 12345_u64;
        let mut rand = move || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 11) as f64 / (1u64 << 53) as f64) - 0.5
        };
        for &(d, m) in &[(2, 1), (2, 2), (4, 5), (8, 7), (6, 3)] {
            let half = d / 2;
            let mut lu = BlockLu::new(d);
            lu.resize(m);
            for j in 0..m {
                let rows = lu.rows(j);
                let has_right = j + 1 < m;
                let panel = lu.panel_mut(j);
                for r in 0..rows {
                    for c in 0..d {
                        panel[r * 2 * d + c] = rand() + if r == c + half { 0.01 } else { 0.0 };
                        if has_right {
                            panel[r * 2 * d + d + c] = if r < half { 0.0 } else { rand() };
                        }
                    }
                }
            }
            let dense = lu.to_dense();
            let b = DVector::from_fn(m * d, |_, _| rand());
            lu.factor().expect("nonsingular");
            let mut x = b.as_slice().to_vec();
            lu.solve_in_place(&mut x);
            let reference = dense.clone().lu().solve(&b).expect("nonsingular");
            let err = (DVector::from_vec(x) - &reference).amax();
            assert!(
                err < 1e-9 * (1.0 + reference.amax()),
                "d = {d}, M = {m}: {err:e}"
            );
        }
        // A singular matrix is reported with its column.
        let mut lu = BlockLu::new(2);
        lu.resize(2);
        lu.panel_mut(0).copy_from_slice(&[
            1.0, 0.0, 0.0, 0.0, // B₀
            0.0, 0.0, 1.0, 0.0, // c₀
            0.0, 1.0, 0.0, 1.0,
        ]);
        lu.panel_mut(1)[4..6].copy_from_slice(&[0.0, 0.0]); // B_f
        assert_eq!(lu.factor(), Err(3));
    }

    #[test]
    fn refinement_reuses_fields_and_carries_jacobians() {
        let mut s = make_system(true, 9);
        s.evaluate_jacobians().expect("evaluates");
        // Refine some intervals by one or two nodes, remove one node, keep the rest.
        let tol = s.options.tolerance;
        let rms = [
            1e3 * tol,
            0.5 * tol,
            2.0 * tol,
            1e-4 * tol,
            1e-4 * tol,
            0.5 * tol,
            0.5 * tol,
            1e4 * tol,
        ];
        let plan = s.refined_mesh(&rms);
        assert_eq!((plan.added, plan.removed), (2 + 1 + 2, 1));
        let t = plan.t.clone();
        assert!(t.windows(2).all(|w| w[1] > w[0]) && t[0] == 0.0 && t[t.len() - 1] == 2.0);
        s.apply_refinement(plan).expect("refines");
        // The partially reused evaluation equals a full one.
        let mut full = s.current.clone();
        let mut work = Work::default();
        let mut bc = vec![0.0; s.d];
        CollocationSystem::evaluate(
            s.problem,
            &s.t,
            &s.h,
            &mut full,
            &mut bc,
            &mut work,
            &[],
            &[],
        )
        .expect("evaluates");
        let err = full
            .residual
            .iter()
            .zip(&s.current.residual)
            .fold(0.0_f64, |a, (x, y)| a.max((x - y).abs()));
        assert!(err < 1e-14, "reused fields differ: {err:e}");
        // Interpolated Jacobians approximate the AD ones at the new points.
        assert!(!s.jacobians.on_current_mesh);
        s.assemble();
        let carried = s.lu.to_dense();
        s.evaluate_jacobians().expect("evaluates");
        s.assemble();
        let fresh = s.lu.to_dense();
        let err = (&carried - &fresh).amax();
        assert!(err < 5e-2 * fresh.amax(), "carried Jacobian error {err:e}");
    }

    #[test]
    fn cubic_hermite_reproduces_cubics() {
        // y = t³ - t on [0.5, 1.5].
        let (a, h) = (0.5, 1.0);
        let y = |t: f64| t * t * t - t;
        let dy = |t: f64| 3.0 * t * t - 1.0;
        for theta in [0.0, 0.2, 0.5, 0.9, 1.0] {
            let mut v = [0.0];
            let mut s = [0.0];
            cubic_hermite(
                theta,
                h,
                &[y(a)],
                &[dy(a)],
                &[y(a + h)],
                &[dy(a + h)],
                &mut v,
                Some(&mut s),
            );
            let t = a + theta * h;
            assert!((v[0] - y(t)).abs() < 1e-14 && (s[0] - dy(t)).abs() < 1e-13);
        }
    }
}
