//! LU with partial pivoting of almost-block-diagonal matrices with separated boundary rows, the
//! collocation Jacobian of [`crate::collocation`].
//!
//! The matrix has `M` column blocks of width `d = 2N` (the unknowns `y_j` at the mesh points)
//! and the row order `[r₀ (N rows); c₀ (d); …; c_{M-2} (d); r_f (N)]`, where `r₀` involves
//! only `y₀`, `r_f` only `y_{M-1}`, and `c_j` only `y_j`, `y_{j+1}`. The solver stores it by
//! column blocks ("panels", see [`BlockLu`]) and eliminates panel by panel: `O(M d³)` time and
//! `O(M d²)` memory, never a dense `dM × dM` matrix. This is banded elimination with partial
//! pivoting ([`super::banded`]) restricted to the `(N + d) × 2d` panels, which is all a pivot
//! search can reach.

mod factor;
mod solve;

use super::{Factorization, LinalgError, check_len};
use nalgebra::DMatrix;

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
pub struct BlockLu {
    d: usize,
    half: usize,
    blocks: usize,
    /// Panels, `(N + d) × 2d` row-major each (the last panel has `d` rows and no right part).
    panels: Vec<f64>,
    /// Pivot row (within the panel) of each column.
    pivots: Vec<usize>,
    factored: bool,
}

impl BlockLu {
    /// An empty factorisation for Hamiltonian dimension `d` (`N = d/2` boundary rows at each
    /// end); size it with [`BlockLu::resize`].
    pub fn new(d: usize) -> Self {
        Self {
            d,
            half: d / 2,
            ..Self::default()
        }
    }

    /// Entries of one panel, `(N + d) · 2d`.
    pub fn panel_len(&self) -> usize {
        (self.half + self.d) * 2 * self.d
    }

    /// Sizes the storage for `blocks` column blocks (mesh points). Entries are not meaningful
    /// afterwards: assembly writes every entry that the factorisation reads.
    pub fn resize(&mut self, blocks: usize) {
        let p = self.panel_len();
        self.blocks = blocks;
        if self.panels.len() != blocks * p {
            // Old contents are dead: clear first so that growing does not copy them.
            self.panels.clear();
            self.panels.resize(blocks * p, 0.0);
        }
        self.factored = false;
        self.pivots.resize(blocks * self.d, 0);
    }

    /// Panel `j` (rows × `2d`, row-major).
    pub fn panel_mut(&mut self, j: usize) -> &mut [f64] {
        let p = self.panel_len();
        self.factored = false;
        &mut self.panels[j * p..(j + 1) * p]
    }

    /// Rows of panel `j`.
    pub fn rows(&self, j: usize) -> usize {
        if j + 1 < self.blocks {
            self.half + self.d
        } else {
            self.d
        }
    }

    /// The assembled (unfactorised) matrix in equation order (for tests and diagnostics; it is
    /// dense, `dM × dM`).
    pub fn to_dense(&self) -> DMatrix<f64> {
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
}

impl Factorization for BlockLu {
    fn dim(&self) -> usize {
        self.d * self.blocks
    }

    fn factor(&mut self) -> Result<(), LinalgError> {
        self.factored = false;
        factor::factor(self)?;
        self.factored = true;
        Ok(())
    }

    fn solve_in_place(&self, b: &mut [f64]) -> Result<(), LinalgError> {
        if !self.factored {
            return Err(LinalgError::NotFactored);
        }
        check_len(self.dim(), b.len())?;
        solve::solve(self, b);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::DVector;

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
            lu.solve_in_place(&mut x).unwrap();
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
        assert_eq!(lu.factor(), Err(LinalgError::Singular { column: 3 }));
    }
}
