//! The Hamiltonian field of a desensitized system from the structure of its sensitivity
//! equations.
//!
//! The augmented state is `z = [x, S₁, …, S_q]` with `S_j' = F_{S_j} = f_x S_j + f_{η_j}`, and
//! `H = L(x, u) + λ_xᵀ f + Σ_j λ_{S_j}ᵀ F_{S_j}`. The generic field
//! ([`super::HamiltonianSystem::hamiltonian_state_gradient`]) differentiates `H` in each of
//! the `N = n(1+q)` components of `z`, and every such pass evaluates all `q` sensitivity
//! equations: `N q` plant passes on `Dual<Dual<f64>>`. The structure gives the same gradient
//! from fewer passes:
//!
//! ```text
//! ∂H/∂S_{j,k} = Σ_i λ_{S_j,i} ∂f_i/∂x_k                       (F_{S_j} is affine in S_j)
//! ∂H/∂x_k     = ∂L/∂x_k + Σ_i λ_{x,i} ∂f_i/∂x_k + Σ_j Σ_i λ_{S_j,i} ∂F_{S_j,i}/∂x_k
//! ```
//!
//! One plant pass on `Dual<Dual<f64>>` per state `k` and parameter `j`, with the inner dual
//! seeded on `x_k` and the outer one in the direction `(x, η) += ε (S_j, e_{η_j})`, returns
//! `f`, `∂f/∂x_k`, `F_{S_j}` and `∂F_{S_j}/∂x_k` together. The field then costs `n q` plant
//! passes (and `n` first-order passes of `L`) instead of `n(1+q) q + q`. The values agree with
//! the generic passes to rounding (the sums are accumulated in another order).

use super::{HamiltonianSystem, JacobianWork, zeroed};
use crate::plant::Plant;
use num_dual::Dual;

/// Largest plant state, control and parameter count of the structured pass (its stack arrays).
pub(super) const MAX_STRUCTURED_STATES: usize = 8;

type D2 = Dual<Dual<f64>>;

impl<P: Plant> HamiltonianSystem<P> {
    /// `G(t, y) = [F, −∂H/∂z]` at the control `u` into `out` by `n q` structured plant passes.
    /// Returns `false` (and leaves `out` untouched) when nothing is desensitized or the plant
    /// has more than [`MAX_STRUCTURED_STATES`] states, controls or parameters.
    pub(super) fn field_structured(&self, t: f64, y: &[f64], u: &[f64], out: &mut [f64]) -> bool {
        let n = self.n;
        let q = self.desensitized.len();
        if q == 0
            || n > MAX_STRUCTURED_STATES
            || self.m > MAX_STRUCTURED_STATES
            || self.parameters.len() > MAX_STRUCTURED_STATES
        {
            return false;
        }
        let nz = self.augmented_states();
        let (z, lambda) = (&y[..nz], &y[nz..2 * nz]);
        let (dz, dl) = out[..2 * nz].split_at_mut(nz);
        let c2 = |a: f64| -> D2 { Dual::from_re(Dual::from_re(a)) };
        const M: usize = MAX_STRUCTURED_STATES;
        let controls = u.len();
        // ∂L/∂x_k: L depends on x and u only. Stack arrays throughout: no buffer to fill.
        {
            let mut xd = [Dual::from_re(0.0); M];
            for (d, &a) in xd.iter_mut().zip(&z[..n]) {
                *d = Dual::from_re(a);
            }
            let mut ud = [Dual::from_re(0.0); M];
            for (d, &a) in ud.iter_mut().zip(u) {
                *d = Dual::from_re(a);
            }
            for k in 0..n {
                xd[k].eps = 1.0;
                dl[k] = self.plant.running_cost(t, &xd[..n], &ud[..controls]).eps;
                xd[k].eps = 0.0;
            }
        }
        let mut ud = [c2(0.0); M];
        for (d, &a) in ud.iter_mut().zip(u) {
            *d = c2(a);
        }
        let np = self.parameters.len();
        let mut pd = [c2(0.0); M];
        for (d, &a) in pd.iter_mut().zip(&self.parameters) {
            *d = c2(a);
        }
        let mut xd = [c2(0.0); M];
        let mut fd = [c2(0.0); M];
        let lambda_x = &lambda[..n];
        for (j, &eta) in self.desensitized.iter().enumerate() {
            let s = &z[n * (1 + j)..n * (2 + j)];
            let lambda_s = &lambda[n * (1 + j)..n * (2 + j)];
            for (k, pk) in pd[..np].iter_mut().enumerate() {
                pk.eps = Dual::from_re(if k == eta { 1.0 } else { 0.0 });
            }
            for k in 0..n {
                for i in 0..n {
                    xd[i] = Dual::new(
                        Dual::new(z[i], if i == k { 1.0 } else { 0.0 }),
                        Dual::from_re(s[i]),
                    );
                }
                fd[..n].fill(c2(0.0));
                self.plant
                    .dynamics(t, &xd[..n], &ud[..controls], &pd[..np], &mut fd[..n]);
                if k == 0 {
                    for i in 0..n {
                        if j == 0 {
                            dz[i] = fd[i].re.re;
                        }
                        dz[n * (1 + j) + i] = fd[i].eps.re;
                    }
                }
                let mut f_x = 0.0;
                let mut f_s = 0.0;
                let mut f_sx = 0.0;
                for i in 0..n {
                    f_x += lambda_x[i] * fd[i].re.eps;
                    f_s += lambda_s[i] * fd[i].re.eps;
                    f_sx += lambda_s[i] * fd[i].eps.eps;
                }
                if j == 0 {
                    dl[k] += f_x;
                }
                dl[k] += f_sx;
                dl[n * (1 + j) + k] = f_s;
            }
        }
        for v in dl.iter_mut() {
            *v = -*v;
        }
        true
    }
}

type D3 = Dual<D2>;

/// `v` with first-order parts `a` (inner), `b` (middle) and the direction `e` (outer).
#[inline]
fn d3(v: f64, a: f64, b: f64, e: f64) -> D3 {
    Dual::new(
        Dual::new(Dual::new(v, a), Dual::from_re(b)),
        Dual::from_re(Dual::from_re(e)),
    )
}

/// The second-order parts of one pass in the pair `(a, b)` (a state and a state, or a state
/// and a control), contracted with the costates: `(λ_xᵀ f_ab + λ_{S_j}ᵀ ∂_a∂_b D_j f,
/// λ_{S_j}ᵀ f_ab)`, the first term's `λ_x` part only when `with_x` (once over the parameters).
/// `f_ab` is `v.re.eps.eps`, `∂_a∂_b D_j f` is `v.eps.eps.eps`.
fn contract(fd: &[D3], lambda_x: &[f64], lambda_s: &[f64], with_x: bool) -> (f64, f64) {
    let mut h_x = 0.0;
    let mut h_s = 0.0;
    for ((v, &lx), &ls) in fd.iter().zip(lambda_x).zip(lambda_s) {
        if with_x {
            h_x += lx * v.re.eps.eps;
        }
        h_x += ls * v.eps.eps.eps;
        h_s += ls * v.re.eps.eps;
    }
    (h_x, h_s)
}

impl<P: Plant> HamiltonianSystem<P> {
    /// The blocks `H_zz`, `H_zu`, `F_z`, `F_u` of the field Jacobian of a desensitized system
    /// from the structure of its sensitivity equations (module docs), into `work`'s buffers;
    /// `false` (and `work` untouched) when nothing is desensitized or the plant has more than
    /// [`MAX_STRUCTURED_STATES`] states, controls or parameters.
    ///
    /// With `D_j f = f_x S_j + f_{η_j}` (the directional derivative in `(S_j, e_{η_j})`):
    ///
    /// ```text
    /// H_{x_a x_b}    = L_ab + λ_xᵀ f_ab + Σ_j λ_{S_j}ᵀ ∂_a∂_b D_j f      H_{S S} = 0
    /// H_{x_a S_j,b}  = λ_{S_j}ᵀ f_ab
    /// H_{x_a u_c}    = L_ac + λ_xᵀ f_ac + Σ_j λ_{S_j}ᵀ ∂_a∂_c D_j f
    /// H_{S_j,a u_c}  = λ_{S_j}ᵀ f_ac
    /// ```
    ///
    /// One plant pass on `Dual<Dual<Dual<f64>>>` per pair `a ≤ b` of states (and per pair of a
    /// state and a control) and parameter `j`, with `x_a` and `x_b` (or `u_c`) in the two inner
    /// levels and the direction in the outer one, gives all of `f_ab` and `∂_a∂_b D_j f`; the
    /// diagonal passes also give the first-order blocks. That is `q (n(n+1)/2 + n m)` passes
    /// where the generic Hessian takes `N(N+1)/2 + N m` passes of `H`, each with `q` plant
    /// passes at the same depth.
    pub(super) fn field_jacobian_blocks_structured(
        &self,
        t: f64,
        y: &[f64],
        u: &[f64],
        work: &mut JacobianWork,
    ) -> bool {
        let n = self.n;
        let m = self.m;
        let q = self.desensitized.len();
        let np = self.parameters.len();
        if q == 0
            || n > MAX_STRUCTURED_STATES
            || m > MAX_STRUCTURED_STATES
            || np > MAX_STRUCTURED_STATES
        {
            return false;
        }
        const M: usize = MAX_STRUCTURED_STATES;
        let nz = self.augmented_states();
        let (z, lambda) = (&y[..nz], &y[nz..2 * nz]);
        let lambda_x = &lambda[..n];
        zeroed(&mut work.hzz, nz, nz);
        zeroed(&mut work.hzu, nz, m);
        zeroed(&mut work.fz, nz, nz);
        zeroed(&mut work.fu, nz, m);
        let JacobianWork {
            hzz, hzu, fz, fu, ..
        } = work;
        // L_ab and L_ac (L depends on x and u only).
        {
            let c2 = |v: f64| -> D2 { Dual::from_re(Dual::from_re(v)) };
            let mut xd = [c2(0.0); M];
            for (d, &v) in xd.iter_mut().zip(&z[..n]) {
                *d = c2(v);
            }
            let mut ud = [c2(0.0); M];
            for (d, &v) in ud.iter_mut().zip(u) {
                *d = c2(v);
            }
            for a in 0..n {
                xd[a].re.eps = 1.0;
                for b in a..n {
                    xd[b].eps.re = 1.0;
                    let l = self.plant.running_cost(t, &xd[..n], &ud[..m]).eps.eps;
                    hzz[(a, b)] += l;
                    if b != a {
                        hzz[(b, a)] += l;
                    }
                    xd[b].eps.re = 0.0;
                }
                for c in 0..m {
                    ud[c].eps.re = 1.0;
                    hzu[(a, c)] += self.plant.running_cost(t, &xd[..n], &ud[..m]).eps.eps;
                    ud[c].eps.re = 0.0;
                }
                xd[a].re.eps = 0.0;
            }
        }
        let mut ud = [d3(0.0, 0.0, 0.0, 0.0); M];
        let mut pd = [d3(0.0, 0.0, 0.0, 0.0); M];
        let mut xd = [d3(0.0, 0.0, 0.0, 0.0); M];
        let mut fd = [d3(0.0, 0.0, 0.0, 0.0); M];
        for (j, &eta) in self.desensitized.iter().enumerate() {
            let s = &z[n * (1 + j)..n * (2 + j)];
            let lambda_s = &lambda[n * (1 + j)..n * (2 + j)];
            let row = n * (1 + j);
            for (k, (d, &v)) in pd.iter_mut().zip(&self.parameters).enumerate() {
                *d = d3(v, 0.0, 0.0, if k == eta { 1.0 } else { 0.0 });
            }
            for (d, &v) in ud.iter_mut().zip(u) {
                *d = d3(v, 0.0, 0.0, 0.0);
            }
            let mut pass = |xa: usize, xb: Option<usize>, uc: Option<usize>, fd: &mut [D3; M]| {
                for i in 0..n {
                    let a = if i == xa { 1.0 } else { 0.0 };
                    let b = if Some(i) == xb { 1.0 } else { 0.0 };
                    xd[i] = d3(z[i], a, b, s[i]);
                }
                if let Some(c) = uc {
                    ud[c].re.eps.re = 1.0;
                }
                fd[..n].fill(d3(0.0, 0.0, 0.0, 0.0));
                self.plant
                    .dynamics(t, &xd[..n], &ud[..m], &pd[..np], &mut fd[..n]);
                if let Some(c) = uc {
                    ud[c].re.eps.re = 0.0;
                }
            };
            for a in 0..n {
                for b in a..n {
                    pass(a, Some(b), None, &mut fd);
                    let (h_x, h_s) = contract(&fd[..n], lambda_x, lambda_s, j == 0);
                    hzz[(a, b)] += h_x;
                    hzz[(row + b, a)] = h_s;
                    hzz[(a, row + b)] = h_s;
                    if b != a {
                        hzz[(b, a)] += h_x;
                        hzz[(row + a, b)] = h_s;
                        hzz[(b, row + a)] = h_s;
                    }
                    if b == a {
                        // First-order blocks: f_{x_a} = v.re.re.eps, ∂_a D_j f = v.eps.re.eps.
                        for i in 0..n {
                            if j == 0 {
                                fz[(i, a)] = fd[i].re.re.eps;
                            }
                            fz[(row + i, a)] = fd[i].eps.re.eps;
                            fz[(row + i, row + a)] = fd[i].re.re.eps;
                        }
                    }
                }
                for c in 0..m {
                    pass(a, None, Some(c), &mut fd);
                    let (h_x, h_s) = contract(&fd[..n], lambda_x, lambda_s, j == 0);
                    hzu[(a, c)] += h_x;
                    hzu[(row + a, c)] = h_s;
                    if a == 0 {
                        // f_{u_c} = v.re.eps.re, ∂_c D_j f = v.eps.eps.re.
                        for i in 0..n {
                            if j == 0 {
                                fu[(i, c)] = fd[i].re.eps.re;
                            }
                            fu[(row + i, c)] = fd[i].eps.eps.re;
                        }
                    }
                }
            }
        }
        true
    }
}
