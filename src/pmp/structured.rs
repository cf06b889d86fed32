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

use super::HamiltonianSystem;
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
