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
//! singular Jacobian, i.e. a zero pivot, is a [`CollocationError::SingularJacobian`]; the
//! solver is [`crate::linalg::block_bordered::BlockLu`]). One
//! factorisation serves several solves (simplified Newton steps and the damping test below),
//! which is why this module drives the shared [`crate::nonlinear::Newton`] through its
//! factor/solve hook ([`crate::nonlinear::FactoredSystem`],
//! [`crate::nonlinear::Newton::solve_factored`]) rather than [`crate::nonlinear::solve_with_linear_solver`], whose
//! [`crate::nonlinear::LinearSolve`] receives a dense matrix and refactorises it at every call.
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
//! # Layout
//!
//! `mod.rs` holds the options, outcomes, errors and the driver [`Collocation::solve`];
//! `system.rs` the discretised system on one mesh (residual, Jacobian blocks, dense output);
//! `newton.rs` the collocation system as a [`crate::nonlinear::FactoredSystem`] of the shared
//! Newton; `mesh.rs` the residual estimate and refinement; the
//! almost-block-diagonal LU is [`crate::linalg::block_bordered`].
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

mod mesh;
mod newton;
mod system;
#[cfg(test)]
mod tests;

use system::{CollocationSystem, max_abs};

use crate::bvp::{Guess, quadrature_cost};
use crate::linalg::Factorization;
use crate::linalg::block_bordered::BlockLu;
use crate::nonlinear::{IterationRecord, Termination};
use crate::plant::Plant;
#[cfg(doc)]
use crate::pmp::HamiltonianSystem;
use crate::pmp::PmpError;
use crate::problem::Problem;
use crate::solution::{Knot, Solution, SolveCounters};
use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};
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
    /// Wall-clock deadline, checked before every Newton iteration (default `None`, no limit);
    /// when it has passed the solve ends with [`CollocationTermination::TimeLimit`] at the last
    /// iterate. A point in time of this process: never serialized.
    #[serde(skip)]
    #[schemars(skip)]
    pub deadline: Option<std::time::Instant>,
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
            deadline: None,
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
    /// [`CollocationOptions::deadline`] passed.
    TimeLimit,
}

impl fmt::Display for CollocationTermination {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Converged => "converged",
            Self::MeshLimit => "mesh-node limit reached",
            Self::RefinementLimit => "refinement limit reached",
            Self::NewtonStalled => "Newton method stalled",
            Self::NewtonMaxIterations => "Newton iteration limit reached",
            Self::TimeLimit => "time limit reached",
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
            CollocationTermination::TimeLimit => Termination::TimeLimit,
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
    /// [`CollocationOptions::deadline`] passed.
    TimeLimit,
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
    /// The linear solver failed otherwise (a system of the wrong size: an internal
    /// inconsistency, reported rather than panicking).
    #[error("collocation linear solve: {0}")]
    Linear(#[from] crate::linalg::LinalgError),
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
                NewtonStatus::TimeLimit => CollocationTermination::TimeLimit,
            };
            if !options.adapt_mesh || newton == NewtonStatus::TimeLimit {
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
