//! Banded LU with partial pivoting, stored by its band.
//!
//! A matrix with lower bandwidth `k_l` and upper bandwidth `k_u` has `a_ij = 0` unless
//! `-k_l ≤ j - i ≤ k_u`. Gaussian elimination with row partial pivoting keeps `L` inside the
//! lower band (the pivot of column `c` is searched in rows `c … c + k_l` only) and widens the
//! upper band of `U` to `k_l + k_u` (a row swapped up brings its entries up to `k_l` columns
//! further right). [`BandedLu`] therefore stores, for each row `i`, the `2k_l + k_u + 1`
//! columns `i - k_l … i + k_l + k_u` (LAPACK's `gbtrf` holds the same entries by column):
//! `O(n (2k_l + k_u))` memory, `O(n k_l (k_l + k_u))` flops to factor and `O(n (2k_l + k_u))`
//! to solve, against `n²` and `⅔n³` dense.
//!
//! This is the solver of the multiple-shooting Jacobian ([`crate::shooting`]): with `K`
//! intervals of block size `d = 2N` and the boundary rows split `N` at `t0`, `N` at `tf`, its
//! bandwidths are `k_l = N + d - 1`, `k_u = 2d - N - 1` ([`BandedSolve::for_shooting`]). The
//! elimination performs the same operations in the same order as the dense algorithm on the
//! same matrix, so the result is the dense LU's to the last bit (a unit test compares it with
//! nalgebra's LU). A zero or non-finite pivot is [`LinalgError::Singular`](super::LinalgError);
//! there is no relative pivot test: the Newton method rejects a useless step itself.

mod factor;
mod solve;

use super::{Factorization, LinalgError, check_len};
use nalgebra::DMatrix;

/// The band of a banded matrix: the Newton-step strategy of multiple shooting.
///
/// Build the factorisation with [`BandedSolve::factorization`]; the nonlinear layer uses it
/// through [`crate::nonlinear::LinearSolve`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct BandedSolve {
    /// Lower bandwidth.
    pub lower: usize,
    /// Upper bandwidth.
    pub upper: usize,
}

impl BandedSolve {
    /// The band of the shooting Jacobian with block size `d` (the Hamiltonian dimension).
    pub fn for_shooting(d: usize) -> Self {
        let half = d / 2;
        Self {
            lower: half + d - 1,
            upper: (2 * d).saturating_sub(half + 1),
        }
    }

    /// A zero `n × n` matrix with this band, ready for assembly.
    pub fn factorization(&self, n: usize) -> BandedLu {
        BandedLu::new(n, self.lower, self.upper)
    }
}

/// A banded matrix in band storage and, after [`Factorization::factor`], its LU factors.
#[derive(Clone, Debug, Default)]
pub struct BandedLu {
    n: usize,
    lower: usize,
    upper: usize,
    /// Row-major, `2·lower + upper + 1` entries per row: row `i`, column `j` at
    /// `i·width + (j + lower - i)`.
    band: Vec<f64>,
    /// Pivot row of each column.
    pivots: Vec<usize>,
    factored: bool,
}

impl BandedLu {
    /// A zero `n × n` matrix with lower bandwidth `lower` and upper bandwidth `upper`.
    pub fn new(n: usize, lower: usize, upper: usize) -> Self {
        let mut lu = Self {
            n,
            lower,
            upper,
            ..Self::default()
        };
        lu.band.resize(n * lu.width(), 0.0);
        lu.pivots.resize(n, 0);
        lu
    }

    /// Stored entries per row.
    fn width(&self) -> usize {
        2 * self.lower + self.upper + 1
    }

    /// Index of `(i, j)` in the band storage; `None` outside the stored columns.
    fn index(&self, i: usize, j: usize) -> Option<usize> {
        let offset = (j + self.lower).checked_sub(i)?;
        (i < self.n && j < self.n && offset < self.width()).then(|| i * self.width() + offset)
    }

    /// Sets all entries to zero (keeps the storage), ready for a new assembly.
    pub fn clear(&mut self) {
        self.band.fill(0.0);
        self.factored = false;
    }

    /// Sets entry `(i, j)` of the matrix to be factorised. Entries outside the band
    /// (`j < i - lower` or `j > i + upper`) are [`LinalgError::DimensionMismatch`] (with the
    /// offending column as `found`).
    pub fn set(&mut self, i: usize, j: usize, value: f64) -> Result<(), LinalgError> {
        let inside = j + self.lower >= i && j <= i + self.upper;
        match self.index(i, j) {
            Some(k) if inside => {
                self.band[k] = value;
                self.factored = false;
                Ok(())
            }
            _ => Err(LinalgError::DimensionMismatch {
                expected: (i + self.upper).min(self.n.saturating_sub(1)),
                found: j,
            }),
        }
    }

    /// Copies the band of a dense square matrix (entries outside the band are not read: a
    /// banded matrix has zeros there).
    pub fn assign_dense(&mut self, a: &DMatrix<f64>) -> Result<(), LinalgError> {
        check_len(self.n, a.nrows())?;
        check_len(self.n, a.ncols())?;
        let w = self.width();
        for i in 0..self.n {
            let row = &mut self.band[i * w..(i + 1) * w];
            row.fill(0.0);
            let first = i.saturating_sub(self.lower);
            let last = (i + self.upper + 1).min(self.n);
            for j in first..last {
                row[j + self.lower - i] = a[(i, j)];
            }
        }
        self.factored = false;
        Ok(())
    }
}

impl Factorization for BandedLu {
    fn dim(&self) -> usize {
        self.n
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
        check_len(self.n, b.len())?;
        solve::solve(self, b);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::DVector;

    /// A banded matrix that needs pivoting (small diagonal).
    fn banded(n: usize, lower: usize, upper: usize) -> DMatrix<f64> {
        DMatrix::from_fn(n, n, |i, j| {
            let o = j as i64 - i as i64;
            if o < -(lower as i64) || o > upper as i64 {
                0.0
            } else if o == 0 {
                1e-3 * (i as f64 + 1.0)
            } else {
                ((3 * i + 7 * j) % 11) as f64 - 5.0
            }
        })
    }

    #[test]
    fn agrees_with_dense_lu_and_reuses_the_factors() {
        let (n, kl, ku) = (13, 3, 2);
        let a = banded(n, kl, ku);
        let mut lu = BandedLu::new(n, kl, ku);
        lu.assign_dense(&a).unwrap();
        lu.factor().unwrap();
        for s in 0..3 {
            let rhs = DVector::from_fn(n, |i, _| ((i + s) as f64).sin());
            let mut x = rhs.as_slice().to_vec();
            lu.solve_in_place(&mut x).unwrap();
            let reference = a.clone().lu().solve(&rhs).unwrap();
            let residual = &a * DVector::from_vec(x.clone()) - &rhs;
            assert!(residual.amax() < 1e-10, "residual {}", residual.amax());
            for (xi, ri) in x.iter().zip(reference.iter()) {
                assert!((xi - ri).abs() < 1e-9 * (1.0 + ri.abs()), "{xi} vs {ri}");
            }
        }
    }

    #[test]
    fn assembly_by_entries_matches_assign_dense() {
        let (n, kl, ku) = (7, 2, 1);
        let a = banded(n, kl, ku);
        let mut by_entry = BandedLu::new(n, kl, ku);
        for i in 0..n {
            for j in 0..n {
                if a[(i, j)] != 0.0 {
                    by_entry.set(i, j, a[(i, j)]).unwrap();
                }
            }
        }
        assert!(by_entry.set(0, 3, 1.0).is_err());
        assert!(by_entry.set(5, 0, 1.0).is_err());
        let mut dense = BandedLu::new(n, kl, ku);
        dense.assign_dense(&a).unwrap();
        assert_eq!(by_entry.band, dense.band);
    }

    #[test]
    fn singular_unfactored_and_wrong_sizes_are_errors() {
        let mut lu = BandedLu::new(3, 1, 1);
        let mut b = [1.0; 3];
        assert_eq!(lu.solve_in_place(&mut b), Err(LinalgError::NotFactored));
        assert_eq!(lu.factor(), Err(LinalgError::Singular { column: 0 }));
        let a = banded(3, 1, 1);
        lu.assign_dense(&a).unwrap();
        lu.factor().unwrap();
        let mut short = [1.0; 2];
        assert!(matches!(
            lu.solve_in_place(&mut short),
            Err(LinalgError::DimensionMismatch {
                expected: 3,
                found: 2
            })
        ));
        assert!(lu.assign_dense(&DMatrix::zeros(2, 2)).is_err());
    }

    /// The dense-storage banded elimination that shooting used before band storage (its
    /// `BandedSolve::solve`, verbatim): the band-stored factorisation must reproduce it to the
    /// last bit, so that no shooting number changes.
    fn previous_dense_banded(
        j: &DMatrix<f64>,
        rhs: &DVector<f64>,
        kl: usize,
        ku: usize,
    ) -> DVector<f64> {
        let size = j.nrows();
        let mut a = j.clone();
        let mut b = rhs.clone();
        for c in 0..size {
            let row_end = (c + kl + 1).min(size);
            let col_end = (c + kl + ku + 1).min(size);
            let mut piv = c;
            let mut best = a[(c, c)].abs();
            for r in c + 1..row_end {
                let v = a[(r, c)].abs();
                if v > best {
                    best = v;
                    piv = r;
                }
            }
            assert!(best > 0.0 && best.is_finite());
            if piv != c {
                for k in c..col_end {
                    a.swap((c, k), (piv, k));
                }
                b.swap_rows(c, piv);
            }
            let pivot = a[(c, c)];
            for r in c + 1..row_end {
                let f = a[(r, c)] / pivot;
                if f != 0.0 {
                    a[(r, c)] = 0.0;
                    for k in c + 1..col_end {
                        let v = a[(c, k)];
                        a[(r, k)] -= f * v;
                    }
                    let v = b[c];
                    b[r] -= f * v;
                }
            }
        }
        for c in (0..size).rev() {
            let col_end = (c + kl + ku + 1).min(size);
            let mut s = b[c];
            for k in c + 1..col_end {
                s -= a[(c, k)] * b[k];
            }
            b[c] = s / a[(c, c)];
        }
        b
    }

    #[test]
    fn bitwise_equal_to_the_previous_dense_storage_elimination() {
        for (n, kl, ku) in [(13, 3, 2), (24, 5, 6), (9, 0, 3), (10, 4, 0)] {
            let a = banded(n, kl, ku);
            let rhs = DVector::from_fn(n, |i, _| (1.0 + i as f64).ln() - 0.7);
            let mut lu = BandedLu::new(n, kl, ku);
            lu.assign_dense(&a).unwrap();
            lu.factor().unwrap();
            let mut x = rhs.as_slice().to_vec();
            lu.solve_in_place(&mut x).unwrap();
            let reference = previous_dense_banded(&a, &rhs, kl, ku);
            assert_eq!(
                x.as_slice(),
                reference.as_slice(),
                "n = {n}, kl = {kl}, ku = {ku}"
            );
        }
    }
}
