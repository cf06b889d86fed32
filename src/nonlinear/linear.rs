//! The linear solve of a Newton step: the [`LinearSolve`] strategy and its dense default.

use crate::linalg::Factorization;
use crate::linalg::banded::BandedSolve;
use nalgebra::{DMatrix, DVector};

/// Solves the Newton system `J Δ = rhs` (with `rhs = −r`). `J` is `m × n` with `m ≥ n`; for
/// `m > n` the least-squares solution is expected. Return `None` when no reliable solution
/// exists; [`Newton`] then falls back to a regularised step. The result is also rejected
/// (same fallback) if it has the wrong length, is non-finite, or is not a descent direction.
///
/// Closures `Fn(&DMatrix<f64>, &DVector<f64>) -> Option<DVector<f64>>` implement this trait.
///
/// [`Newton`]: super::Newton
pub trait LinearSolve {
    /// Returns `Δ` solving `J Δ = rhs`, or `None`.
    fn solve(&self, j: &DMatrix<f64>, rhs: &DVector<f64>) -> Option<DVector<f64>>;
}

impl<F> LinearSolve for F
where
    F: Fn(&DMatrix<f64>, &DVector<f64>) -> Option<DVector<f64>>,
{
    fn solve(&self, j: &DMatrix<f64>, rhs: &DVector<f64>) -> Option<DVector<f64>> {
        self(j, rhs)
    }
}

/// Default dense strategy: partial-pivoting LU for square `J`, Householder QR least squares for
/// `m > n`. Returns `None` if a pivot (or diagonal entry of `R`) is at most `n·ε·max|pivot|`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct DenseLinearSolve;

fn numerically_singular(diag: impl Iterator<Item = f64>, n: usize) -> bool {
    let (min, max) = diag.fold((f64::INFINITY, 0.0f64), |(lo, hi), d| {
        (lo.min(d.abs()), hi.max(d.abs()))
    });
    !(max.is_finite() && min.is_finite()) || max == 0.0 || min <= (n as f64) * f64::EPSILON * max
}

impl LinearSolve for DenseLinearSolve {
    fn solve(&self, j: &DMatrix<f64>, rhs: &DVector<f64>) -> Option<DVector<f64>> {
        let (m, n) = j.shape();
        if n == 0 || m < n || rhs.len() != m {
            return None;
        }
        if m == n {
            let lu = j.clone().lu();
            let u = lu.u();
            if numerically_singular(u.diagonal().iter().copied(), n) {
                return None;
            }
            lu.solve(rhs)
        } else {
            let qr = j.clone().qr();
            let r = qr.r();
            if numerically_singular(r.diagonal().iter().copied(), n) {
                return None;
            }
            let qtb = qr.q().tr_mul(rhs);
            r.solve_upper_triangular(&qtb)
        }
    }
}

/// The band of `J` is copied into band storage ([`crate::linalg::banded::BandedLu`]),
/// factorised and solved: `O(n (2k_l + k_u))` memory instead of a dense copy. `None` for a
/// non-square `J`, a zero pivot or a non-finite solution.
impl LinearSolve for BandedSolve {
    fn solve(&self, j: &DMatrix<f64>, rhs: &DVector<f64>) -> Option<DVector<f64>> {
        let size = j.nrows();
        if size != j.ncols() || size != rhs.len() {
            return None;
        }
        let mut lu = self.factorization(size);
        lu.assign_dense(j).ok()?;
        lu.factor().ok()?;
        let mut b = rhs.clone();
        lu.solve_in_place(b.as_mut_slice()).ok()?;
        b.iter().all(|v| v.is_finite()).then_some(b)
    }
}
