//! The indirect method, derived automatically: sensitivity augmentation and Pontryagin's
//! minimum principle.
//!
//! Given a [`Plant`] with `n` states, `m` controls and the indices of `q` parameters η to
//! desensitize, [`HamiltonianSystem`] builds
//!
//! * the augmented state `z = [x, S₁, …, S_q]` (length `N = n(1+q)`), with
//!   `S_j' = f_x S_j + f_{η_j}`. Each `S_j'` is one directional derivative of `f` in the direction
//!   `(x, η) += ε (S_j, e_j)`, evaluated with a dual number, so the sensitivity equations cost one
//!   plant evaluation each and are never written by hand;
//! * the Hamiltonian `H = L + λᵀ F(z, u)`;
//! * the optimal control `u*(t, z, λ)` from `∂H/∂u = 0`: one Newton step when `H` is quadratic in
//!   `u` (control-affine plant, quadratic cost), a pointwise Newton solve otherwise. The strong
//!   Legendre–Clebsch condition `H_uu ≻ 0` is checked at every evaluation;
//! * the Hamiltonian vector field `y' = G(t, y)`, `y = [z, λ]`,
//!   `G = [∂H/∂λ, -∂H/∂z]` evaluated at `u*`;
//! * the Jacobian–vector product `G_y v` for the variational equations of the shooting method. The
//!   control's dependence on `y` enters through the implicit-function theorem,
//!   `u*_y v = -H_uu⁻¹ H_uy v`, obtained by evaluating `∂H/∂u` in dual numbers at the converged
//!   `ū`, which is exact to first order.
//!
//! Derivative orders: `F` contains `f_x`, `G` contains `F_z`, and `G_y` contains `F_zz`, so the
//! plant is evaluated with up to three nested [`num_dual::Dual`] levels. The field of a
//! desensitized system uses the structure of the sensitivity equations (`F_{S_j}` is affine in
//! `S_j`): `n q` plant passes instead of `n(1+q) q` (the `structured` submodule). All buffers are
//! `SmallVec`s with inline storage, so evaluations do not allocate for `2N ≤ 32`.

use crate::linalg::dense::{TINY_PIVOT, lu_factor, lu_solve, positive_definite};
use crate::plant::{Plant, Scalar};
use nalgebra::{DMatrix, DVector};
use num_dual::Dual;
use smallvec::SmallVec;
use std::cell::{Ref, RefCell};

mod fixed;
mod structured;

/// Inline buffer used in the hot evaluation loops.
pub(crate) type Buf<T> = SmallVec<[T; 8]>;

/// Largest scalar (in bytes) whose parameters [`HamiltonianSystem::augmented_dynamics`] lifts
/// on a stack array (`f64`, `Dual<f64>`, `DualSVec<f64, 1 | 2>`); larger ones use a buffer.
const SMALL_SCALAR_BYTES: usize = 32;
/// Most parameters lifted on that stack array.
const SMALL_PARAMETERS: usize = 8;
/// Most states, controls and parameters of the sensitivity passes on stack arrays.
const SMALL_DUALS: usize = 8;
/// Most controls of the stack-array control solve ([`HamiltonianSystem::solve_control_quadratic`]).
const QUADRATIC_CONTROLS: usize = 4;
/// Most plant states of the stack-array control solve.
const QUADRATIC_STATES: usize = 8;

/// Declares a [`Buf`] filled with a value, built in place: the inline storage is never moved
/// (a block expression returning the buffer costs a memcpy of the whole inline array).
macro_rules! buf {
    ($name:ident : $t:ty = [$v:expr; $n:expr]) => {
        let mut $name: Buf<$t> = Buf::new();
        $name.resize($n, $v);
    };
}

/// Declares a [`Buf`] of duals with zero derivative lifted from a slice, built in place.
macro_rules! lift {
    ($name:ident = $v:expr) => {
        let mut $name: Buf<Dual<_>> = Buf::new();
        $name.extend($v.iter().map(|&a| Dual::from_re(a)));
    };
}

/// Failures of the pointwise PMP evaluations.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum PmpError {
    /// `H_uu` is not positive definite at this point, so `∂H/∂u = 0` is not a minimum.
    #[error("the Legendre–Clebsch condition fails at t = {time}: H_uu is not positive definite")]
    LegendreClebsch {
        /// Time of the evaluation.
        time: f64,
    },
    /// The pointwise Newton solve of `∂H/∂u = 0` did not converge.
    #[error(
        "∂H/∂u = 0 not solved at t = {time}: |∂H/∂u| = {residual:e} after {iterations} Newton steps"
    )]
    ControlNotConverged {
        /// Time of the evaluation.
        time: f64,
        /// Last residual max-norm.
        residual: f64,
        /// Newton steps taken.
        iterations: usize,
    },
    /// The plant or the cost produced NaN or infinity.
    #[error("the plant or cost produced a non-finite value at t = {time}")]
    NonFinite {
        /// Time of the evaluation.
        time: f64,
    },
    /// A slice passed to an evaluation does not have the system's dimension, e.g. a `y` that
    /// is not of length `2N`, or a solution of another problem.
    #[error("{what}: expected {expected} values, found {found}")]
    DimensionMismatch {
        /// Which argument.
        what: &'static str,
        /// Required length.
        expected: usize,
        /// Given length.
        found: usize,
    },
}

/// `Ok` when `found == expected`, else [`PmpError::DimensionMismatch`].
fn check_length(what: &'static str, expected: usize, found: usize) -> Result<(), PmpError> {
    if found == expected {
        Ok(())
    } else {
        Err(PmpError::DimensionMismatch {
            what,
            expected,
            found,
        })
    }
}

/// Control solution at one point: `ū` and `H_uu⁻¹` there.
#[derive(Clone, Debug)]
struct ControlPoint {
    t: f64,
    y: Buf<f64>,
    u: Buf<f64>,
    huu_inv: Buf<f64>,
}

/// Field Jacobian at one point.
#[derive(Clone, Debug)]
struct JacobianPoint {
    t: f64,
    y: Vec<f64>,
    jac: DMatrix<f64>,
    work: JacobianWork,
}

/// The blocks of the field Jacobian and the products of its assembly, kept with the cached
/// point so that a new Jacobian allocates nothing once the shapes are set.
#[derive(Clone, Debug)]
pub(super) struct JacobianWork {
    pub(super) hzz: DMatrix<f64>,
    pub(super) hzu: DMatrix<f64>,
    pub(super) fz: DMatrix<f64>,
    pub(super) fu: DMatrix<f64>,
    huu_inv: DMatrix<f64>,
    huy: DMatrix<f64>,
    k: DMatrix<f64>,
    fk: DMatrix<f64>,
    hk: DMatrix<f64>,
}

impl JacobianWork {
    fn new() -> Self {
        let e = || DMatrix::zeros(0, 0);
        Self {
            hzz: e(),
            hzu: e(),
            fz: e(),
            fu: e(),
            huu_inv: e(),
            huy: e(),
            k: e(),
            fk: e(),
            hk: e(),
        }
    }
}

/// `a` as an `rows × cols` matrix of zeros, in its own storage when the shape is unchanged.
pub(super) fn zeroed(a: &mut DMatrix<f64>, rows: usize, cols: usize) {
    if a.shape() == (rows, cols) {
        a.fill(0.0);
    } else {
        *a = DMatrix::zeros(rows, cols);
    }
}

/// Automatic desensitization and PMP derivation for a plant.
#[derive(Debug)]
pub struct HamiltonianSystem<P: Plant> {
    plant: P,
    n: usize,
    m: usize,
    parameters: Vec<f64>,
    desensitized: Vec<usize>,
    quadratic: bool,
    cache: RefCell<Option<ControlPoint>>,
    jacobian_cache: RefCell<Option<JacobianPoint>>,
}

impl<P: Plant + Clone> Clone for HamiltonianSystem<P> {
    fn clone(&self) -> Self {
        Self {
            plant: self.plant.clone(),
            n: self.n,
            m: self.m,
            parameters: self.parameters.clone(),
            desensitized: self.desensitized.clone(),
            quadratic: self.quadratic,
            cache: RefCell::new(None),
            jacobian_cache: RefCell::new(None),
        }
    }
}

impl<P: Plant> HamiltonianSystem<P> {
    /// Builds the system for `plant` with parameter values `parameters` and the parameter indices
    /// to desensitize. Dimensions are checked by [`crate::problem::ProblemBuilder`]; this
    /// constructor trusts them.
    pub fn new(plant: P, parameters: Vec<f64>, desensitized: Vec<usize>) -> Self {
        let n = plant.states();
        let m = plant.controls();
        let quadratic = plant.control_affine() && plant.cost_quadratic_in_control();
        Self {
            plant,
            n,
            m,
            parameters,
            desensitized,
            quadratic,
            cache: RefCell::new(None),
            jacobian_cache: RefCell::new(None),
        }
    }

    /// The plant.
    pub fn plant(&self) -> &P {
        &self.plant
    }
    /// Number of plant states `n`.
    pub fn states(&self) -> usize {
        self.n
    }
    /// Number of controls `m`.
    pub fn controls(&self) -> usize {
        self.m
    }
    /// Number of desensitized parameters `q`.
    pub fn desensitized(&self) -> &[usize] {
        &self.desensitized
    }
    /// Parameter values used by the dynamics.
    pub fn parameters(&self) -> &[f64] {
        &self.parameters
    }
    /// Length `N = n(1+q)` of the augmented state `z`.
    pub fn augmented_states(&self) -> usize {
        self.n * (1 + self.desensitized.len())
    }
    /// Length `2N` of the Hamiltonian state `y = [z, λ]`.
    pub fn dimension(&self) -> usize {
        2 * self.augmented_states()
    }
    /// True when `u*` comes from a single Newton step.
    pub fn is_quadratic_in_control(&self) -> bool {
        self.quadratic
    }

    /// Augmented dynamics `F(z, u)`: the plant and its sensitivity equations.
    ///
    /// # Panics
    ///
    /// This and the other generic building blocks ([`Self::hamiltonian`],
    /// [`Self::hamiltonian_control_gradient`], [`Self::hamiltonian_state_gradient`]) run in the
    /// innermost AD loops and index their slices directly: `z` and `lambda` of length `N`, `u`
    /// of length `m`, `out` as documented. Shorter slices panic. The evaluations at a point `y`
    /// ([`Self::optimal_control`], [`Self::field`], [`Self::field_jacobian`], …) check every
    /// length and return [`PmpError::DimensionMismatch`] instead.
    pub fn augmented_dynamics<T: Scalar>(&self, t: f64, z: &[T], u: &[T], out: &mut [T]) {
        // The parameters as `T`: on a stack array for small scalars (the field's `f64` and
        // first-order passes, called for every field evaluation), else in a buffer.
        let np = self.parameters.len();
        if std::mem::size_of::<T>() <= SMALL_SCALAR_BYTES && np <= SMALL_PARAMETERS {
            let mut p = [T::from(0.0); SMALL_PARAMETERS];
            for (d, &a) in p.iter_mut().zip(&self.parameters) {
                *d = T::from(a);
            }
            self.augmented_dynamics_with(t, z, u, &p[..np], out);
        } else {
            let p: Buf<T> = self.parameters.iter().map(|&a| T::from(a)).collect();
            self.augmented_dynamics_with(t, z, u, &p, out);
        }
    }

    /// [`Self::augmented_dynamics`] with the parameters given as `T`.
    fn augmented_dynamics_with<T: Scalar>(&self, t: f64, z: &[T], u: &[T], p: &[T], out: &mut [T]) {
        let n = self.n;
        if self.desensitized.is_empty() {
            out[..n].fill(T::from(0.0));
            self.plant.dynamics(t, &z[..n], u, p, &mut out[..n]);
            return;
        }
        let (m, np) = (u.len(), p.len());
        if n <= SMALL_DUALS && m <= SMALL_DUALS && np <= SMALL_DUALS {
            // Stack arrays: filling inline buffers element by element was 5 % of the robust
            // chain's instructions.
            let zero = Dual::from_re(T::from(0.0));
            let mut ud = [zero; SMALL_DUALS];
            for (d, &a) in ud.iter_mut().zip(u) {
                *d = Dual::from_re(a);
            }
            let mut pd = [zero; SMALL_DUALS];
            for (d, &a) in pd.iter_mut().zip(p) {
                *d = Dual::from_re(a);
            }
            let mut xd = [zero; SMALL_DUALS];
            let mut fd = [zero; SMALL_DUALS];
            self.sensitivity_passes(
                t,
                z,
                &ud[..m],
                &mut pd[..np],
                &mut xd[..n],
                &mut fd[..n],
                out,
            );
            return;
        }
        lift!(ud = u);
        buf!(xd: Dual<T> = [Dual::from_re(T::from(0.0)); n]);
        lift!(pd = p);
        buf!(fd: Dual<T> = [Dual::from_re(T::from(0.0)); n]);
        self.sensitivity_passes(t, z, &ud, &mut pd, &mut xd, &mut fd, out);
    }

    /// The `q` directional passes of [`Self::augmented_dynamics_with`] on the caller's lifted
    /// buffers (`xd`, `fd` of length `n`).
    #[allow(clippy::too_many_arguments)]
    fn sensitivity_passes<T: Scalar>(
        &self,
        t: f64,
        z: &[T],
        ud: &[Dual<T>],
        pd: &mut [Dual<T>],
        xd: &mut [Dual<T>],
        fd: &mut [Dual<T>],
        out: &mut [T],
    ) {
        let n = self.n;
        for (j, &eta) in self.desensitized.iter().enumerate() {
            let s = &z[n * (1 + j)..n * (2 + j)];
            for i in 0..n {
                xd[i] = Dual::new(z[i], s[i]);
            }
            for (k, pk) in pd.iter_mut().enumerate() {
                pk.eps = T::from(if k == eta { 1.0 } else { 0.0 });
            }
            fd.fill(Dual::from_re(T::from(0.0)));
            self.plant.dynamics(t, xd, ud, pd, fd);
            for i in 0..n {
                if j == 0 {
                    out[i] = fd[i].re;
                }
                out[n * (1 + j) + i] = fd[i].eps;
            }
        }
    }

    /// Hamiltonian `H = L + λᵀ F(z, u)`.
    pub fn hamiltonian<T: Scalar>(&self, t: f64, z: &[T], lambda: &[T], u: &[T]) -> T {
        let nz = self.augmented_states();
        buf!(f: T = [T::from(0.0); nz]);
        self.augmented_dynamics(t, z, u, &mut f);
        let mut h = self.plant.running_cost(t, &z[..self.n], u);
        for i in 0..nz {
            h += lambda[i] * f[i];
        }
        h
    }

    /// `∂H/∂u` into `out` (length `m`).
    pub fn hamiltonian_control_gradient<T: Scalar>(
        &self,
        t: f64,
        z: &[T],
        lambda: &[T],
        u: &[T],
        out: &mut [T],
    ) {
        lift!(zd = z);
        lift!(ld = lambda);
        lift!(ud = u);
        for a in 0..self.m {
            ud[a].eps = T::from(1.0);
            out[a] = self.hamiltonian(t, &zd, &ld, &ud).eps;
            ud[a].eps = T::from(0.0);
        }
    }

    /// `∂H/∂z` into `out` (length `N`).
    pub fn hamiltonian_state_gradient<T: Scalar>(
        &self,
        t: f64,
        z: &[T],
        lambda: &[T],
        u: &[T],
        out: &mut [T],
    ) {
        lift!(zd = z);
        lift!(ld = lambda);
        lift!(ud = u);
        for i in 0..self.augmented_states() {
            zd[i].eps = T::from(1.0);
            out[i] = self.hamiltonian(t, &zd, &ld, &ud).eps;
            zd[i].eps = T::from(0.0);
        }
    }

    /// `H_uu` (row-major `m × m`) at a point, in `f64`.
    fn hamiltonian_control_hessian(
        &self,
        t: f64,
        z: &[f64],
        lambda: &[f64],
        u: &[f64],
    ) -> Buf<f64> {
        let m = self.m;
        let zd: Buf<Dual<Dual<f64>>> = z.iter().map(|&a| Dual::from_re(Dual::from_re(a))).collect();
        let ld: Buf<Dual<Dual<f64>>> = lambda
            .iter()
            .map(|&a| Dual::from_re(Dual::from_re(a)))
            .collect();
        buf!(hess: f64 = [0.0; m * m]);
        for a in 0..m {
            for b in a..m {
                let ud: Buf<Dual<Dual<f64>>> = (0..m)
                    .map(|c| {
                        Dual::new(
                            Dual::new(u[c], if c == b { 1.0 } else { 0.0 }),
                            Dual::new(if c == a { 1.0 } else { 0.0 }, 0.0),
                        )
                    })
                    .collect();
                let h = self.hamiltonian(t, &zd, &ld, &ud).eps.eps;
                hess[a * m + b] = h;
                hess[b * m + a] = h;
            }
        }
        hess
    }

    /// [`Self::solve_control`] for a control-affine plant with a cost quadratic in `u` and at
    /// most [`QUADRATIC_CONTROLS`] controls and [`QUADRATIC_STATES`] plant states, on stack
    /// arrays: `∂H/∂u` is affine in `u`, so one exact step from `u = 0` solves it,
    /// `u* = −H_uu⁻¹ ∂H/∂u(0)` with `H_uu = L_uu` (no plant evaluation for the Hessian): a
    /// gradient and a Hessian at `u = 0`, the Legendre–Clebsch test, the LU solve (for one
    /// control, the division the LU of a 1 × 1 matrix reduces to). Before session 10 the
    /// general loop took this one step on heap-capable buffers, which were a third of test case
    /// I's instructions; the values are the same bit for bit. Larger quadratic plants take the
    /// general Newton loop, which converges in one step and confirms it with a second gradient.
    /// (A variant of this function over slices, for every size, ran 25 % slower on test case I
    /// and was not kept.)
    fn solve_control_quadratic(&self, t: f64, y: &[f64]) -> Result<ControlPoint, PmpError> {
        const M: usize = QUADRATIC_CONTROLS;
        let nz = self.augmented_states();
        let m = self.m;
        let (z, lambda) = (&y[..nz], &y[nz..2 * nz]);
        let zero = [0.0; M];
        let mut g = [0.0; M];
        if !self.control_gradient_fixed(t, z, lambda, &zero[..m], &mut g[..m]) {
            self.hamiltonian_control_gradient(t, z, lambda, &zero[..m], &mut g[..m]);
        }
        if !g[..m].iter().all(|v| v.is_finite()) {
            return Err(PmpError::NonFinite { time: t });
        }
        let hess = self.cost_control_hessian_small(t, &z[..self.n]);
        if hess[..m * m].iter().any(|h| !h.is_finite()) {
            return Err(PmpError::NonFinite { time: t });
        }
        let mut u = [0.0; M];
        let mut huu_inv = [0.0; M * M];
        if m == 1 {
            let h = hess[0];
            // positive_definite and lu_factor of [h].
            if !(h > 0.0) || h < TINY_PIVOT {
                return Err(PmpError::LegendreClebsch { time: t });
            }
            u[0] = 0.0 + (-g[0]) / h;
            huu_inv[0] = 1.0 / h;
        } else {
            if !positive_definite(&hess[..m * m], m) {
                return Err(PmpError::LegendreClebsch { time: t });
            }
            let mut lu = hess;
            let mut pivots = [0usize; M];
            let mut delta = [0.0; M];
            for a in 0..m {
                delta[a] = -g[a];
            }
            if lu_factor(&mut lu[..m * m], &mut pivots[..m], m).is_err()
                || lu_solve(&lu[..m * m], &pivots[..m], &mut delta[..m], m).is_err()
            {
                return Err(PmpError::LegendreClebsch { time: t });
            }
            for a in 0..m {
                u[a] += delta[a];
            }
            for col in 0..m {
                let mut e = [0.0; M];
                e[col] = 1.0;
                if lu_solve(&lu[..m * m], &pivots[..m], &mut e[..m], m).is_err() {
                    return Err(PmpError::LegendreClebsch { time: t });
                }
                for r in 0..m {
                    huu_inv[r * m + col] = e[r];
                }
            }
        }
        if u[..m].iter().any(|v| !v.is_finite()) {
            return Err(PmpError::NonFinite { time: t });
        }
        Ok(ControlPoint {
            t,
            y: Buf::from_slice(y),
            u: Buf::from_slice(&u[..m]),
            huu_inv: Buf::from_slice(&huu_inv[..m * m]),
        })
    }

    /// `L_uu` at `(t, x, u = 0)` on stack arrays (at most [`QUADRATIC_STATES`] states and
    /// [`QUADRATIC_CONTROLS`] controls), row-major `m × m` in the first `m²` entries.
    fn cost_control_hessian_small(
        &self,
        t: f64,
        x: &[f64],
    ) -> [f64; QUADRATIC_CONTROLS * QUADRATIC_CONTROLS] {
        let m = self.m;
        let zero = Dual::from_re(Dual::from_re(0.0));
        let mut xd: [Dual<Dual<f64>>; QUADRATIC_STATES] = [zero; QUADRATIC_STATES];
        for (d, &a) in xd.iter_mut().zip(x) {
            *d = Dual::from_re(Dual::from_re(a));
        }
        let mut ud = [zero; QUADRATIC_CONTROLS];
        let mut hess = [0.0; QUADRATIC_CONTROLS * QUADRATIC_CONTROLS];
        for a in 0..m {
            ud[a].eps.re = 1.0;
            for b in a..m {
                ud[b].re.eps = 1.0;
                let h = self.plant.running_cost(t, &xd[..x.len()], &ud[..m]).eps.eps;
                hess[a * m + b] = h;
                hess[b * m + a] = h;
                ud[b].re.eps = 0.0;
            }
            ud[a].eps.re = 0.0;
        }
        hess
    }

    /// The optimal control `u*(t, y)` with `H_uu⁻¹`, cached for the last point.
    fn control_point(&self, t: f64, y: &[f64]) -> Result<Ref<'_, ControlPoint>, PmpError> {
        // Every public evaluation at a point `y` comes through here (or through the Jacobian
        // cache, which only holds points that came through here).
        check_length("y = [z, λ]", self.dimension(), y.len())?;
        let hit =
            matches!(self.cache.borrow().as_ref(), Some(cp) if cp.t == t && cp.y.as_slice() == y);
        if !hit {
            let cp = self.solve_control(t, y)?;
            *self.cache.borrow_mut() = Some(cp);
        }
        Ref::filter_map(self.cache.borrow(), |c| c.as_ref())
            .map_err(|_| PmpError::NonFinite { time: t })
    }

    fn solve_control(&self, t: f64, y: &[f64]) -> Result<ControlPoint, PmpError> {
        if self.quadratic && self.m <= QUADRATIC_CONTROLS && self.n <= QUADRATIC_STATES {
            return self.solve_control_quadratic(t, y);
        }
        let nz = self.augmented_states();
        let m = self.m;
        let (z, lambda) = (&y[..nz], &y[nz..2 * nz]);
        buf!(u: f64 = [0.0; m]);
        buf!(g: f64 = [0.0; m]);
        let max_steps = 30;
        let mut residual = f64::INFINITY;
        let mut hess: Buf<f64> = SmallVec::new();
        // The LU factors of `hess`, when the last Newton step factored the final `hess`.
        let mut factored: Option<(Buf<f64>, Buf<usize>)> = None;
        for step in 0..=max_steps {
            if !self.control_gradient_fixed(t, z, lambda, &u, &mut g) {
                self.hamiltonian_control_gradient(t, z, lambda, &u, &mut g);
            }
            residual = g.iter().fold(0.0_f64, |acc, v| acc.max(v.abs()));
            if !residual.is_finite() {
                return Err(PmpError::NonFinite { time: t });
            }
            let scale = 1.0 + u.iter().fold(0.0_f64, |acc, v| acc.max(v.abs()));
            hess = self.hamiltonian_control_hessian(t, z, lambda, &u);
            if hess.iter().any(|h| !h.is_finite()) {
                return Err(PmpError::NonFinite { time: t });
            }
            if !positive_definite(&hess, m) {
                return Err(PmpError::LegendreClebsch { time: t });
            }
            if step == max_steps || (step > 0 && residual <= 1e-13 * scale) {
                break;
            }
            let mut a = hess.clone();
            let mut delta: Buf<f64> = g.iter().map(|v| -v).collect();
            buf!(pivots: usize = [0; m]);
            if lu_factor(&mut a, &mut pivots, m).is_err()
                || lu_solve(&a, &pivots, &mut delta, m).is_err()
            {
                return Err(PmpError::LegendreClebsch { time: t });
            }
            factored = Some((a, pivots));
            let dmax = delta.iter().fold(0.0_f64, |acc, v| acc.max(v.abs()));
            for a in 0..m {
                u[a] += delta[a];
            }
            if dmax <= 1e-14 * scale {
                break;
            }
            // The next step evaluates a new Hessian.
            factored = None;
        }
        if residual > 1e-8 * (1.0 + u.iter().fold(0.0_f64, |a, v| a.max(v.abs()))) {
            return Err(PmpError::ControlNotConverged {
                time: t,
                residual,
                iterations: max_steps,
            });
        }
        // H_uu⁻¹ column by column.
        buf!(huu_inv: f64 = [0.0; m * m]);
        let (lu, pivots) = match factored {
            Some(f) => f,
            None => {
                let mut lu = hess.clone();
                buf!(pivots: usize = [0; m]);
                if lu_factor(&mut lu, &mut pivots, m).is_err() {
                    return Err(PmpError::LegendreClebsch { time: t });
                }
                (lu, pivots)
            }
        };
        for col in 0..m {
            buf!(e: f64 = [0.0; m]);
            e[col] = 1.0;
            if lu_solve(&lu, &pivots, &mut e, m).is_err() {
                return Err(PmpError::LegendreClebsch { time: t });
            }
            for r in 0..m {
                huu_inv[r * m + col] = e[r];
            }
        }
        if u.iter().any(|v| !v.is_finite()) {
            return Err(PmpError::NonFinite { time: t });
        }
        Ok(ControlPoint {
            t,
            y: y.iter().copied().collect(),
            u,
            huu_inv,
        })
    }

    /// The optimal control `u*(t, y)` into `u` (length `m`).
    ///
    /// Errors: [`PmpError::DimensionMismatch`] when `y` is not of length `2N` or `u` not of
    /// length `m`; otherwise the failures of the pointwise solve of `∂H/∂u = 0`.
    pub fn optimal_control(&self, t: f64, y: &[f64], u: &mut [f64]) -> Result<(), PmpError> {
        check_length("u", self.m, u.len())?;
        let cp = self.control_point(t, y)?;
        u.copy_from_slice(&cp.u);
        Ok(())
    }

    /// `G(t, y)` for a given control (generic; used with dual numbers for the Jacobian).
    fn field_with_control<T: Scalar>(&self, t: f64, y: &[T], u: &[T], out: &mut [T]) {
        let nz = self.augmented_states();
        let (z, lambda) = (&y[..nz], &y[nz..2 * nz]);
        let (dz, dl) = out.split_at_mut(nz);
        self.augmented_dynamics(t, z, u, dz);
        self.hamiltonian_state_gradient(t, z, lambda, u, &mut dl[..nz]);
        for v in dl.iter_mut() {
            *v = -*v;
        }
    }

    /// The Hamiltonian vector field `y' = G(t, y) = [∂H/∂λ, -∂H/∂z]` at `u*(t, y)`.
    ///
    /// `y` and `out` must have length `2N` ([`PmpError::DimensionMismatch`] otherwise).
    pub fn field(&self, t: f64, y: &[f64], out: &mut [f64]) -> Result<(), PmpError> {
        check_length("G(t, y)", self.dimension(), out.len())?;
        let cp = self.control_point(t, y)?;
        if !self.field_fixed(t, y, &cp.u, out) && !self.field_structured(t, y, &cp.u, out) {
            self.field_with_control(t, y, &cp.u, out);
        }
        if out.iter().any(|v| !v.is_finite()) {
            return Err(PmpError::NonFinite { time: t });
        }
        Ok(())
    }

    /// `G_y(t, y) v` by one forward-mode pass through the whole field (a second, independent
    /// AD route to the same quantity as [`Self::field_jacobian_vector`]; used to cross-check it).
    pub fn field_jacobian_vector_forward(
        &self,
        t: f64,
        y: &[f64],
        v: &[f64],
        out: &mut [f64],
    ) -> Result<(), PmpError> {
        check_length("v", self.dimension(), v.len())?;
        check_length("G_y v", self.dimension(), out.len())?;
        let cp = self.control_point(t, y)?;
        let nz = self.augmented_states();
        let m = self.m;
        let yd: Buf<Dual<f64>> = y.iter().zip(v).map(|(&a, &b)| Dual::new(a, b)).collect();
        // u*(y + εv) = ū - H_uu⁻¹ H_u(y + εv, ū) to first order in ε.
        let ubar: Buf<Dual<f64>> = cp.u.iter().map(|&a| Dual::from_re(a)).collect();
        buf!(hu: Dual<f64> = [Dual::from_re(0.0); m]);
        self.hamiltonian_control_gradient(t, &yd[..nz], &yd[nz..], &ubar, &mut hu);
        let mut ud = ubar.clone();
        for a in 0..m {
            let mut du = 0.0;
            for b in 0..m {
                du -= cp.huu_inv[a * m + b] * hu[b].eps;
            }
            ud[a].eps = du;
        }
        buf!(od: Dual<f64> = [Dual::from_re(0.0); 2 * nz]);
        if !self.field_fixed(t, &yd, &ud, &mut od) {
            self.field_with_control(t, &yd, &ud, &mut od);
        }
        for (o, d) in out.iter_mut().zip(&od) {
            *o = d.eps;
        }
        if out.iter().any(|v| !v.is_finite()) {
            return Err(PmpError::NonFinite { time: t });
        }
        Ok(())
    }

    /// The Jacobian–vector product `G_y(t, y) v`, from the cached Jacobian at `(t, y)`.
    pub fn field_jacobian_vector(
        &self,
        t: f64,
        y: &[f64],
        v: &[f64],
        out: &mut [f64],
    ) -> Result<(), PmpError> {
        check_length("v", self.dimension(), v.len())?;
        check_length("G_y v", self.dimension(), out.len())?;
        self.ensure_jacobian(t, y)?;
        let cache = self.jacobian_cache.borrow();
        let Some(jp) = cache.as_ref() else {
            return Err(PmpError::NonFinite { time: t });
        };
        // Column by column (the storage order); each entry accumulates over the columns in
        // the same order as a row-by-row dot product.
        let d = jp.jac.nrows();
        let out = &mut out[..d];
        out.fill(0.0);
        for (col, &vc) in jp.jac.as_slice().chunks_exact(d).zip(v) {
            for (o, &a) in out.iter_mut().zip(col) {
                *o += a * vc;
            }
        }
        Ok(())
    }

    /// The full Jacobian `G_y` (2N × 2N) of the Hamiltonian vector field.
    ///
    /// `G = 𝕁 ∇Ĥ` with the reduced Hamiltonian `Ĥ(y) = H(y, u*(y))` and `𝕁 = [[0, I], [-I, 0]]`,
    /// so `G_y = 𝕁 (H_yy - H_yu H_uu⁻¹ H_uy)`. The Hessian blocks come from second-order duals:
    /// `H_zz` (`N(N+1)/2` passes), `H_zu`, and `F_z`, `F_u` (first-order passes; `H_λλ = 0`).
    pub fn field_jacobian(&self, t: f64, y: &[f64]) -> Result<DMatrix<f64>, PmpError> {
        self.ensure_jacobian(t, y)?;
        let cache = self.jacobian_cache.borrow();
        cache
            .as_ref()
            .map(|jp| jp.jac.clone())
            .ok_or(PmpError::NonFinite { time: t })
    }

    fn ensure_jacobian(&self, t: f64, y: &[f64]) -> Result<(), PmpError> {
        check_length("y = [z, λ]", self.dimension(), y.len())?;
        if let Some(jp) = self.jacobian_cache.borrow().as_ref()
            && jp.t == t
            && jp.y.as_slice() == y
        {
            return Ok(());
        }
        let cp = self.control_point(t, y)?;
        let mut cache = self.jacobian_cache.borrow_mut();
        // The cached point's buffers are reused: no allocation per evaluation.
        let jp = cache.get_or_insert_with(|| JacobianPoint {
            t: f64::NAN,
            y: Vec::new(),
            jac: DMatrix::zeros(0, 0),
            work: JacobianWork::new(),
        });
        // Invalid (t = NaN never matches) until the new Jacobian is complete and finite.
        jp.t = f64::NAN;
        // A desensitized system: the structured blocks (faster than the fixed-size pass too,
        // docs/performance.md); otherwise the fixed-size pass, then the scalar passes.
        if self.field_jacobian_blocks_structured(t, y, &cp.u, &mut jp.work) {
            self.assemble_field_jacobian(&cp, &mut jp.work, &mut jp.jac);
        } else if !self.field_jacobian_fixed(t, y, &cp, &mut jp.jac) {
            self.compute_field_jacobian(t, y, &cp, &mut jp.work, &mut jp.jac);
        }
        if jp.jac.iter().any(|v| !v.is_finite()) {
            return Err(PmpError::NonFinite { time: t });
        }
        jp.t = t;
        jp.y.clear();
        jp.y.extend_from_slice(y);
        Ok(())
    }

    /// The field Jacobian by the generic scalar passes, into `jac`.
    fn compute_field_jacobian(
        &self,
        t: f64,
        y: &[f64],
        cp: &ControlPoint,
        work: &mut JacobianWork,
        jac: &mut DMatrix<f64>,
    ) {
        let nz = self.augmented_states();
        let m = self.m;
        let d = 2 * nz;
        let (z, lambda) = (&y[..nz], &y[nz..d]);
        type D2 = Dual<Dual<f64>>;
        let c2 = |a: f64| -> D2 { Dual::from_re(Dual::from_re(a)) };
        // Second-order blocks H_zz and H_zu.
        let mut zdd: Buf<D2> = Buf::new();
        zdd.extend(z.iter().map(|&a| c2(a)));
        let mut ldd: Buf<D2> = Buf::new();
        ldd.extend(lambda.iter().map(|&a| c2(a)));
        let mut udd: Buf<D2> = Buf::new();
        udd.extend(cp.u.iter().map(|&a| c2(a)));
        let mut hzz = DMatrix::<f64>::zeros(nz, nz);
        for a in 0..nz {
            zdd[a].eps.re = 1.0;
            for b in a..nz {
                zdd[b].re.eps = 1.0;
                let h = self.hamiltonian(t, &zdd, &ldd, &udd).eps.eps;
                hzz[(a, b)] = h;
                hzz[(b, a)] = h;
                zdd[b].re.eps = 0.0;
            }
            zdd[a].eps.re = 0.0;
        }
        let mut hzu = DMatrix::<f64>::zeros(nz, m);
        for a in 0..nz {
            zdd[a].eps.re = 1.0;
            for c in 0..m {
                udd[c].re.eps = 1.0;
                hzu[(a, c)] = self.hamiltonian(t, &zdd, &ldd, &udd).eps.eps;
                udd[c].re.eps = 0.0;
            }
            zdd[a].eps.re = 0.0;
        }
        // First-order blocks F_z and F_u.
        lift!(zd = z);
        lift!(ud = &cp.u);
        buf!(fd: Dual<f64> = [Dual::from_re(0.0); nz]);
        let mut fz = DMatrix::<f64>::zeros(nz, nz);
        for i in 0..nz {
            zd[i].eps = 1.0;
            self.augmented_dynamics(t, &zd, &ud, &mut fd);
            for j in 0..nz {
                fz[(j, i)] = fd[j].eps;
            }
            zd[i].eps = 0.0;
        }
        let mut fu = DMatrix::<f64>::zeros(nz, m);
        for c in 0..m {
            ud[c].eps = 1.0;
            self.augmented_dynamics(t, &zd, &ud, &mut fd);
            for j in 0..nz {
                fu[(j, c)] = fd[j].eps;
            }
            ud[c].eps = 0.0;
        }
        (work.hzz, work.hzu, work.fz, work.fu) = (hzz, hzu, fz, fu);
        self.assemble_field_jacobian(cp, work, jac);
    }

    /// `G_y = 𝕁 (H_yy − H_yu H_uu⁻¹ H_uy)` into `jac` from the blocks `H_zz`, `H_zu`, `F_z`,
    /// `F_u` in `work` at the control point `cp`, on `work`'s buffers.
    fn assemble_field_jacobian(
        &self,
        cp: &ControlPoint,
        work: &mut JacobianWork,
        jac: &mut DMatrix<f64>,
    ) {
        let nz = self.augmented_states();
        let m = self.m;
        let d = 2 * nz;
        let JacobianWork {
            hzz,
            hzu,
            fz,
            fu,
            huu_inv,
            huy,
            k,
            fk,
            hk,
        } = work;
        zeroed(huu_inv, m, m);
        for (i, &v) in cp.huu_inv.iter().enumerate() {
            huu_inv[(i / m, i % m)] = v;
        }
        // H_uy = [H_zuᵀ, F_uᵀ] (m × d).
        zeroed(huy, m, d);
        huy.view_mut((0, 0), (m, nz)).tr_copy_from(hzu);
        huy.view_mut((0, nz), (m, nz)).tr_copy_from(fu);
        zeroed(k, m, d);
        huu_inv.mul_to(huy, k); // u*_y = -k
        zeroed(jac, d, d);
        // Rows of z': [F_z, 0] - F_u k.
        jac.view_mut((0, 0), (nz, nz)).copy_from(fz);
        zeroed(fk, nz, d);
        fu.mul_to(k, fk);
        let mut top = jac.view_mut((0, 0), (nz, d));
        top -= &*fk;
        // Rows of λ': -([H_zz, F_zᵀ] - H_zu k).
        zeroed(hk, nz, d);
        hzu.mul_to(k, hk);
        for r in 0..nz {
            for c in 0..nz {
                jac[(nz + r, c)] = -(hzz[(r, c)] - hk[(r, c)]);
                jac[(nz + r, nz + c)] = -(fz[(c, r)] - hk[(r, nz + c)]);
            }
        }
    }

    /// Running cost `L(t, x, u*(t, y))` at a Hamiltonian state (`y` of length `2N`).
    pub fn running_cost_at(&self, t: f64, y: &[f64]) -> Result<f64, PmpError> {
        let cp = self.control_point(t, y)?;
        Ok(self.plant.running_cost(t, &y[..self.n], &cp.u))
    }

    /// Value of `H` at `(t, y, u*(t, y))`.
    pub fn hamiltonian_at(&self, t: f64, y: &[f64]) -> Result<f64, PmpError> {
        let cp = self.control_point(t, y)?;
        let nz = self.augmented_states();
        Ok(self.hamiltonian(t, &y[..nz], &y[nz..], &cp.u))
    }

    /// Terminal cost `φ(x)`.
    pub fn terminal_cost(&self, x: &[f64]) -> f64 {
        self.plant.terminal_cost(x)
    }

    /// Gradient `∂φ/∂x` (length n). An `x` not of length `n` gives a gradient of NaN.
    pub fn terminal_gradient(&self, x: &[f64]) -> DVector<f64> {
        if x.len() != self.n {
            return DVector::from_element(self.n, f64::NAN);
        }
        lift!(xd = x);
        let mut g = DVector::zeros(self.n);
        for i in 0..self.n {
            xd[i].eps = 1.0;
            g[i] = self.plant.terminal_cost(&xd).eps;
            xd[i].eps = 0.0;
        }
        g
    }

    /// Hessian `∂²φ/∂x²` (n × n). An `x` not of length `n` gives a Hessian of NaN.
    pub fn terminal_hessian(&self, x: &[f64]) -> DMatrix<f64> {
        let n = self.n;
        if x.len() != n {
            return DMatrix::from_element(n, n, f64::NAN);
        }
        let mut h = DMatrix::zeros(n, n);
        for a in 0..n {
            for b in a..n {
                let xd: Buf<Dual<Dual<f64>>> = (0..n)
                    .map(|c| {
                        Dual::new(
                            Dual::new(x[c], if c == b { 1.0 } else { 0.0 }),
                            Dual::new(if c == a { 1.0 } else { 0.0 }, 0.0),
                        )
                    })
                    .collect();
                let v = self.plant.terminal_cost(&xd).eps.eps;
                h[(a, b)] = v;
                h[(b, a)] = v;
            }
        }
        h
    }

    /// The plant's own dynamics at given parameter values (for simulation). Slices of the
    /// wrong length (`x`, `dx` of length `n`, `u` of length `m`, `p` one value per plant
    /// parameter) leave `dx` filled with NaN instead of calling the plant.
    pub fn plant_dynamics(&self, t: f64, x: &[f64], u: &[f64], p: &[f64], dx: &mut [f64]) {
        if x.len() != self.n
            || dx.len() != self.n
            || u.len() != self.m
            || p.len() != self.parameters.len()
        {
            dx.fill(f64::NAN);
            return;
        }
        dx.fill(0.0);
        self.plant.dynamics(t, x, u, p, dx);
    }
}
