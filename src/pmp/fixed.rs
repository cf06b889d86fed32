//! Fixed-size automatic differentiation of the Hamiltonian field for small dimensions.
//!
//! The generic building blocks of [`super::HamiltonianSystem`] differentiate by one scalar
//! dual pass per direction: `∂H/∂z` costs `N` passes of `H`, and the Hessian blocks of the
//! field Jacobian `N(N+1)/2 + N m` second-order passes plus `N + m` first-order ones. Each pass
//! evaluates the plant (at up to three nested dual levels) and fills its own buffers. This
//! module evaluates the same derivatives with *one* pass each, on vector dual numbers whose
//! derivative parts are fixed-size arrays on the stack (`num_dual::DualSVec`,
//! `num_dual::Dual2SVec`), selected by const-generic dispatch on the dimension:
//!
//! * the field `G = [F, -(L_z + F_zᵀ λ)]` from one pass of `F(z)` and `L(x)` on `DualSVec<K>`
//!   (`K ≥ N` derivative slots, one per component of `z`), accumulating
//!   `H = L + Σᵢ λᵢ Fᵢ` in the same order as [`super::HamiltonianSystem::hamiltonian`], so that
//!   every component is computed by the same floating-point operations as the scalar passes;
//! * the blocks `F_z`, `F_u`, `H_zz`, `H_zu` of the field Jacobian from one pass of `F(z, u)`
//!   and `L(x, u)` on `Dual2SVec<K>` (`K ≥ N + m`: value, gradient and Hessian in `w = (z, u)`),
//!   with `H_ww = L_ww + Σᵢ λᵢ (Fᵢ)_ww`.
//!
//! Padding slots (when `K` exceeds the dimension) carry zero derivatives. Dimensions beyond the
//! largest bucket fall back to the scalar passes, or for the field of a desensitized system to
//! the structured pass of `super::structured` (the field and `H_u` passes beyond `N = 2`,
//! see [`MAX_FIELD`]). The forward-mode product `G_y v` runs the
//! field pass on `DualSVec<Dual64, K>` (the direction in the inner dual).

use super::{ControlPoint, HamiltonianSystem};
use crate::plant::{Plant, Scalar};
use nalgebra::{Const, DMatrix, SMatrix};
use num_dual::{Derivative, Dual, Dual2Vec, DualNum, DualVec};

/// Largest augmented dimension `N` of the fixed-size field pass. Beyond `N = 2` the scalar
/// passes are as fast or faster in CPU time (measured on the robust test case I, `N = 4`: the
/// fixed pass executed fewer instructions but took about 18 % more time, through num-dual's
/// `Option`-wrapped vector derivatives), so only the smallest bucket is compiled: every bucket
/// is a monomorphization of the plant's dynamics per plant, and the build time is the cost.
pub(super) const MAX_FIELD: usize = 2;
/// Largest augmented dimension `N` of the one-control gradient pass on stack arrays.
pub(super) const MAX_SINGLE_CONTROL: usize = 32;
/// Largest `N + m` of the fixed-size Jacobian pass.
pub(super) const MAX_JACOBIAN: usize = 9;

type Grad<B, const K: usize> = DualVec<B, Const<K>>;
type Hess<const K: usize> = Dual2Vec<f64, Const<K>>;

/// `B` lifted with unit derivative in slot `i` of `K`.
#[inline]
fn seed<B: Scalar, const K: usize>(value: B, i: usize) -> Grad<B, K> {
    let mut eps = SMatrix::<B, K, 1>::from_element(B::from(0.0));
    eps[i] = B::from(1.0);
    DualVec::new(value, Derivative::some(eps))
}

/// Slot `i` of a gradient (zero when the derivative part is structurally absent).
#[inline]
fn grad_at<B: Scalar, const K: usize>(x: &Grad<B, K>, i: usize) -> B {
    x.eps.0.as_ref().map_or(B::from(0.0), |e| e[i])
}

impl<P: Plant> HamiltonianSystem<P> {
    /// `G(t, y)` at the control `u` into `out` by one fixed-size pass, on a base scalar `B`
    /// (`f64` for the field, `Dual64` for `G_y v`). Returns `false` (and leaves `out`
    /// untouched) when `N` exceeds [`MAX_FIELD`].
    pub(super) fn field_fixed<B: Scalar>(&self, t: f64, y: &[B], u: &[B], out: &mut [B]) -> bool {
        match self.augmented_states() {
            0..=MAX_FIELD => self.field_k::<B, MAX_FIELD>(t, y, u, out),
            _ => return false,
        }
        true
    }

    fn field_k<B: Scalar, const K: usize>(&self, t: f64, y: &[B], u: &[B], out: &mut [B]) {
        let nz = self.augmented_states();
        let n = self.n;
        let (z, lambda) = (&y[..nz], &y[nz..2 * nz]);
        let zero = Grad::<B, K>::from_re(B::from(0.0));
        let mut zd = [zero; K];
        for (i, (d, &v)) in zd.iter_mut().zip(z).enumerate() {
            *d = seed(v, i);
        }
        let mut ud: super::Buf<Grad<B, K>> = super::Buf::new();
        ud.extend(u.iter().map(|&a| Grad::<B, K>::from_re(a)));
        let mut f = [zero; K];
        self.augmented_dynamics(t, &zd[..nz], &ud, &mut f[..nz]);
        // H = L + Σ λᵢ Fᵢ, accumulated as in `hamiltonian` (λ enters as a constant).
        let mut h = self.plant.running_cost(t, &zd[..n], &ud);
        for i in 0..nz {
            h += Grad::<B, K>::from_re(lambda[i]) * f[i];
        }
        for i in 0..nz {
            out[i] = f[i].re;
            out[nz + i] = -grad_at(&h, i);
        }
    }

    /// `∂H/∂u` at `(t, z, λ, u)` into `out` (length `m`) by one pass on `DualSVec<K>`,
    /// `K ≥ m` (one slot per control). Returns `false` when `m > 4` or `N` exceeds
    /// [`MAX_FIELD`].
    pub(super) fn control_gradient_fixed(
        &self,
        t: f64,
        z: &[f64],
        lambda: &[f64],
        u: &[f64],
        out: &mut [f64],
    ) -> bool {
        if self.augmented_states() > MAX_FIELD {
            if self.m == 1 && self.augmented_states() <= MAX_SINGLE_CONTROL {
                self.control_gradient_single(t, z, lambda, u[0], out);
                return true;
            }
            return false;
        }
        match self.m {
            1 => self.control_gradient_k::<1>(t, z, lambda, u, out),
            2..=4 => self.control_gradient_k::<4>(t, z, lambda, u, out),
            _ => return false,
        }
        true
    }

    /// `∂H/∂u` for one control by one pass on `Dual<f64>` over stack arrays (`N` up to
    /// [`MAX_SINGLE_CONTROL`]), accumulating `H = L + Σᵢ λᵢ Fᵢ` in the order of
    /// [`super::HamiltonianSystem::hamiltonian`]. The scalar dual has no `Option`-wrapped
    /// derivative, so this is the cheapest pass; the plant's `Dual<f64>` dynamics are compiled
    /// for the scalar passes anyway (no new monomorphization).
    fn control_gradient_single(&self, t: f64, z: &[f64], lambda: &[f64], u: f64, out: &mut [f64]) {
        let nz = self.augmented_states();
        let zero = Dual::from_re(0.0);
        let mut zd = [zero; MAX_SINGLE_CONTROL];
        for (d, &v) in zd.iter_mut().zip(z) {
            *d = Dual::from_re(v);
        }
        let ud = [Dual::new(u, 1.0)];
        let mut f = [zero; MAX_SINGLE_CONTROL];
        self.augmented_dynamics(t, &zd[..nz], &ud, &mut f[..nz]);
        let mut h = self.plant.running_cost(t, &zd[..self.n], &ud);
        for i in 0..nz {
            h += f[i] * lambda[i];
        }
        out[0] = h.eps;
    }

    fn control_gradient_k<const K: usize>(
        &self,
        t: f64,
        z: &[f64],
        lambda: &[f64],
        u: &[f64],
        out: &mut [f64],
    ) {
        let nz = self.augmented_states();
        let m = self.m;
        let zero = Grad::<f64, K>::from_re(0.0);
        let mut zd = [zero; MAX_FIELD];
        for (d, &v) in zd.iter_mut().zip(z) {
            *d = Grad::from_re(v);
        }
        let mut ud = [zero; K];
        for (c, (d, &v)) in ud.iter_mut().zip(u).enumerate() {
            *d = seed(v, c);
        }
        let mut f = [zero; MAX_FIELD];
        self.augmented_dynamics(t, &zd[..nz], &ud[..m], &mut f[..nz]);
        let mut h = self.plant.running_cost(t, &zd[..self.n], &ud[..m]);
        for i in 0..nz {
            h += f[i] * lambda[i];
        }
        for (c, o) in out.iter_mut().enumerate().take(m) {
            *o = grad_at(&h, c);
        }
    }

    /// The field Jacobian `G_y` into `jac` (`2N × 2N`) by one fixed-size second-order pass.
    /// Returns `false` when `N + m` exceeds [`MAX_JACOBIAN`].
    pub(super) fn field_jacobian_fixed(
        &self,
        t: f64,
        y: &[f64],
        cp: &ControlPoint,
        jac: &mut DMatrix<f64>,
    ) -> bool {
        match self.augmented_states() + self.m {
            0..=3 => self.field_jacobian_k::<3>(t, y, cp, jac),
            4..=5 => self.field_jacobian_k::<5>(t, y, cp, jac),
            6..=MAX_JACOBIAN => self.field_jacobian_k::<MAX_JACOBIAN>(t, y, cp, jac),
            _ => return false,
        }
        true
    }

    fn field_jacobian_k<const K: usize>(
        &self,
        t: f64,
        y: &[f64],
        cp: &ControlPoint,
        jac: &mut DMatrix<f64>,
    ) {
        let nz = self.augmented_states();
        let m = self.m;
        let n = self.n;
        let d = 2 * nz;
        let (z, lambda) = (&y[..nz], &y[nz..d]);
        let seed2 = |v: f64, i: usize| -> Hess<K> {
            let mut g = SMatrix::<f64, 1, K>::zeros();
            g[i] = 1.0;
            Dual2Vec::new(v, Derivative::some(g), Derivative::none())
        };
        let zero = Hess::<K>::from_re(0.0);
        // w = (z, u): z in slots 0..N, u in slots N..N+m.
        let mut zd = [zero; K];
        for i in 0..nz {
            zd[i] = seed2(z[i], i);
        }
        let mut ud = [zero; K];
        for (c, udc) in ud[..m].iter_mut().enumerate() {
            *udc = seed2(cp.u[c], nz + c);
        }
        let mut f = [zero; K];
        self.augmented_dynamics(t, &zd[..nz], &ud[..m], &mut f[..nz]);
        let mut h = self.plant.running_cost(t, &zd[..n], &ud[..m]);
        for i in 0..nz {
            h += f[i] * lambda[i];
        }
        let g1 = |x: &Hess<K>, i: usize| x.v1.0.as_ref().map_or(0.0, |g| g[i]);
        let hww = |a: usize, b: usize| {
            // Upper triangle, mirrored: the same entry for (a, b) and (b, a).
            let (a, b) = if a <= b { (a, b) } else { (b, a) };
            h.v2.0.as_ref().map_or(0.0, |g| g[(a, b)])
        };
        let fz = |j: usize, i: usize| g1(&f[j], i);
        let fu = |j: usize, c: usize| g1(&f[j], nz + c);
        // u*_y = -k with k = H_uu⁻¹ H_uy (m × d), H_uy = [H_zuᵀ, F_uᵀ].
        let huy = |a: usize, c: usize| {
            if c < nz {
                hww(c, nz + a)
            } else {
                fu(c - nz, a)
            }
        };
        let mut k = [[0.0; 2 * MAX_JACOBIAN]; MAX_JACOBIAN];
        for (a, row) in k.iter_mut().enumerate().take(m) {
            for (c, kc) in row.iter_mut().enumerate().take(d) {
                let mut s = 0.0;
                for b in 0..m {
                    s += cp.huu_inv[a * m + b] * huy(b, c);
                }
                *kc = s;
            }
        }
        if jac.nrows() != d || jac.ncols() != d {
            *jac = DMatrix::zeros(d, d);
        }
        // Rows of z': [F_z, 0] - F_u k.  Rows of λ': -([H_zz, F_zᵀ] - H_zu k).
        for c in 0..d {
            for r in 0..nz {
                let mut fk = 0.0;
                let mut hk = 0.0;
                for (a, ka) in k[..m].iter().enumerate() {
                    fk += fu(r, a) * ka[c];
                    hk += hww(r, nz + a) * ka[c];
                }
                let (top, bottom) = if c < nz {
                    (fz(r, c), hww(r, c))
                } else {
                    (0.0, fz(c - nz, r))
                };
                jac[(r, c)] = top - fk;
                jac[(nz + r, c)] = -(bottom - hk);
            }
        }
    }
}

/// The inner dual of the forward-mode product: `y + ε v`.
pub(super) type Forward = Dual<f64>;

/// `DualNum` is implemented for the nested forward type (compile-time check).
const _: fn() = || {
    fn is_scalar<T: Scalar + DualNum>() {}
    is_scalar::<Grad<Forward, 4>>();
};

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plant::Scalar;

    /// A plant with two controls, a non-quadratic cost and two desensitized parameters, so that
    /// the dispatch pads (`N + m = 8 → 9`, `N = 6 → 8`) and `H_uu` is a full 2 × 2 matrix.
    #[derive(Clone)]
    struct TwoInput;

    impl Plant for TwoInput {
        fn state_names(&self) -> Vec<String> {
            vec!["a".into(), "b".into()]
        }
        fn control_names(&self) -> Vec<String> {
            vec!["u".into(), "w".into()]
        }
        fn parameter_names(&self) -> Vec<String> {
            vec!["k".into(), "c".into()]
        }
        fn nominal_parameters(&self) -> Vec<f64> {
            vec![1.3, 0.4]
        }
        fn dynamics<T: Scalar>(&self, _t: f64, x: &[T], u: &[T], p: &[T], dx: &mut [T]) {
            dx[0] = x[1] + u[1] * x[0].sin() * p[1];
            dx[1] = -p[0] * x[0] - p[1] * x[1] * x[1] * x[1] / (x[0] * x[0] + 2.0) + u[0];
        }
        fn running_cost<T: Scalar>(&self, _t: f64, x: &[T], u: &[T]) -> T {
            u[0] * u[0] * 0.5 + u[1] * u[1] * 0.7 + (u[0] * u[1]) * 0.1 + x[0] * x[0] * x[1] * 0.01
        }
    }

    fn point(d: usize, shift: f64) -> Vec<f64> {
        (0..d)
            .map(|i| 0.3 * ((i as f64) * 0.9 + shift).sin())
            .collect()
    }

    fn rel(a: &[f64], b: &[f64]) -> f64 {
        let scale = b.iter().fold(1e-300_f64, |m, v| m.max(v.abs()));
        a.iter()
            .zip(b)
            .fold(0.0_f64, |m, (x, y)| m.max((x - y).abs()))
            / scale
    }

    /// The fixed-size passes agree with the scalar passes (field, Jacobian and forward `G_y v`),
    /// for every dispatch bucket that these systems reach.
    fn check<P: Plant + Clone>(system: &HamiltonianSystem<P>) {
        let d = system.dimension();
        for shift in [0.0, 1.7] {
            let y = point(d, shift);
            let v = point(d, shift + 0.4);
            let t = 0.3;
            let cp = system.solve_control(t, &y).expect("regular point");
            let nz = system.augmented_states();
            // The fixed field and `H_u` passes exist for `N ≤ MAX_FIELD` only.
            let small = nz <= MAX_FIELD;
            let mut fixed = vec![0.0; d];
            assert_eq!(system.field_fixed(t, &y, &cp.u, &mut fixed), small);
            if small {
                let mut scalar = vec![0.0; d];
                system.field_with_control(t, &y, &cp.u, &mut scalar);
                let e = rel(&fixed, &scalar);
                assert!(e < 1e-14, "field differs by {e:e}");
            }

            // The structured pass of a desensitized system, against the generic passes.
            let mut structured = vec![0.0; d];
            let desensitized = !system.desensitized().is_empty();
            assert_eq!(
                system.field_structured(t, &y, &cp.u, &mut structured),
                desensitized
            );
            if desensitized {
                let mut scalar = vec![0.0; d];
                system.field_with_control(t, &y, &cp.u, &mut scalar);
                let e = rel(&structured, &scalar);
                assert!(e < 1e-13, "structured field differs by {e:e}");
                let costates = scalar[nz..].iter().fold(0.0_f64, |m, v| m.max(v.abs()));
                assert!(costates > 1e-3, "the costate field is not trivial");
            }

            // Away from u* (where ∂H/∂u vanishes).
            let u: Vec<f64> = cp.u.iter().map(|v| v + 0.3).collect();
            let mut g_fixed = vec![0.0; system.controls()];
            // … and the one-control pass up to `N = MAX_SINGLE_CONTROL`.
            let gradient_pass = small || (system.controls() == 1 && nz <= MAX_SINGLE_CONTROL);
            assert_eq!(
                system.control_gradient_fixed(t, &y[..nz], &y[nz..], &u, &mut g_fixed),
                gradient_pass
            );
            if gradient_pass {
                let mut g_scalar = vec![0.0; system.controls()];
                system.hamiltonian_control_gradient(t, &y[..nz], &y[nz..], &u, &mut g_scalar);
                assert!(
                    g_scalar.iter().any(|g| g.abs() > 1e-3),
                    "H_u is not trivial"
                );
                let e = rel(&g_fixed, &g_scalar);
                assert!(e < 1e-14, "H_u differs by {e:e}");
            }

            let mut jac = DMatrix::zeros(0, 0);
            assert!(system.field_jacobian_fixed(t, &y, &cp, &mut jac));
            let mut work = super::super::JacobianWork::new();
            let mut reference = DMatrix::zeros(0, 0);
            system.compute_field_jacobian(t, &y, &cp, &mut work, &mut reference);
            // The structured blocks of a desensitized system, assembled (twice on the same
            // buffers: the second assembly reuses them).
            let structured_pass = system.field_jacobian_blocks_structured(t, &y, &cp.u, &mut work);
            assert_eq!(structured_pass, desensitized);
            if structured_pass {
                let mut structured = DMatrix::zeros(0, 0);
                for _ in 0..2 {
                    system.field_jacobian_blocks_structured(t, &y, &cp.u, &mut work);
                    system.assemble_field_jacobian(&cp, &mut work, &mut structured);
                    let e = rel(structured.as_slice(), reference.as_slice());
                    assert!(e < 1e-13, "structured Jacobian differs by {e:e}");
                }
            }
            let e = rel(jac.as_slice(), reference.as_slice());
            assert!(e < 1e-13, "Jacobian differs by {e:e}");
            assert!(reference.amax() > 1e-3, "the Jacobian is not trivial");

            // Forward mode through the fixed pass against the Jacobian's product.
            let mut forward = vec![0.0; d];
            system
                .field_jacobian_vector_forward(t, &y, &v, &mut forward)
                .expect("evaluates");
            let product = &reference * nalgebra::DVector::from_column_slice(&v);
            let e = rel(&forward, product.as_slice());
            assert!(e < 1e-12, "G_y v differs by {e:e}");
        }
    }

    #[test]
    fn fixed_size_passes_match_the_scalar_passes() {
        let plant = TwoInput;
        let p = plant.nominal_parameters();
        // N = 2, m = 2 (field bucket 2, Jacobian bucket 5); N = 4 and N = 6 (scalar field
        // passes, Jacobian bucket 9).
        for desensitized in [vec![], vec![0], vec![0, 1]] {
            let system = HamiltonianSystem::new(plant.clone(), p.clone(), desensitized);
            check(&system);
        }
        // Test case I, nominal and robust (m = 1: buckets 3 and 5).
        for robust in [false, true] {
            let problem = crate::cases::mass_spring::problem(robust).expect("valid");
            check(problem.system());
        }
        // The smoothed flexible link, n = 4 with a friction term (structured pass, N = 8).
        let model = crate::friction::FrictionModel::Tanh { eps: 0.1 };
        let link = crate::cases::flexible_link::problem(true, model).expect("valid");
        check(link.system());
    }

    #[test]
    fn dimensions_beyond_the_buckets_fall_back() {
        // N = 2 · (1 + 8) = 18 > MAX_FIELD and N + m > MAX_JACOBIAN: both fixed passes decline.
        #[derive(Clone)]
        struct Wide;
        impl Plant for Wide {
            fn state_names(&self) -> Vec<String> {
                vec!["a".into(), "b".into()]
            }
            fn control_names(&self) -> Vec<String> {
                vec!["u".into()]
            }
            fn parameter_names(&self) -> Vec<String> {
                (0..8).map(|i| format!("p{i}")).collect()
            }
            fn nominal_parameters(&self) -> Vec<f64> {
                vec![1.0; 8]
            }
            fn dynamics<T: Scalar>(&self, _t: f64, x: &[T], u: &[T], p: &[T], dx: &mut [T]) {
                let s = p.iter().fold(T::from(0.0), |a, &b| a + b);
                dx[0] = x[1];
                dx[1] = -s * x[0] + u[0];
            }
            fn running_cost<T: Scalar>(&self, _t: f64, _x: &[T], u: &[T]) -> T {
                u[0] * u[0] * 0.5
            }
        }
        let system = HamiltonianSystem::new(Wide, vec![1.0; 8], (0..8).collect());
        let d = system.dimension();
        let y = point(d, 0.2);
        let cp = system.solve_control(0.0, &y).expect("regular");
        let mut out = vec![0.0; d];
        assert!(!system.field_fixed(0.0, &y, &cp.u, &mut out));
        assert!(out.iter().all(|&v| v == 0.0));
        let mut jac = DMatrix::zeros(0, 0);
        assert!(!system.field_jacobian_fixed(0.0, &y, &cp, &mut jac));
        // The public evaluations still work (scalar passes).
        system.field(0.0, &y, &mut out).expect("evaluates");
        assert!(out.iter().any(|&v| v != 0.0));
    }
}
