//! Dense LU with partial pivoting (see the [module docs](super)).

use crate::linalg::{Factorization, LinalgError, check_len};

/// Pivots below this magnitude count as zero.
pub(crate) const TINY_PIVOT: f64 = 1e-300;

/// Factorises the row-major `k × k` matrix `a` in place (`U` on and above the diagonal, the
/// multipliers of `L` below it) and writes the pivot row of each column into `pivots`
/// (length `k`).
pub fn lu_factor(a: &mut [f64], pivots: &mut [usize], k: usize) -> Result<(), LinalgError> {
    check_len(k * k, a.len())?;
    check_len(k, pivots.len())?;
    for col in 0..k {
        let mut piv = col;
        for r in col + 1..k {
            if a[r * k + col].abs() > a[piv * k + col].abs() {
                piv = r;
            }
        }
        let p = a[piv * k + col];
        if p.abs() < TINY_PIVOT || !p.is_finite() {
            return Err(LinalgError::Singular { column: col });
        }
        pivots[col] = piv;
        if piv != col {
            for c in col..k {
                a.swap(col * k + c, piv * k + c);
            }
        }
        let d = a[col * k + col];
        for r in col + 1..k {
            let factor = a[r * k + col] / d;
            a[r * k + col] = factor;
            if factor != 0.0 {
                for c in col + 1..k {
                    a[r * k + c] -= factor * a[col * k + c];
                }
            }
        }
    }
    Ok(())
}

/// Solves `A x = b` in place with the factors from [`lu_factor`].
pub fn lu_solve(a: &[f64], pivots: &[usize], b: &mut [f64], k: usize) -> Result<(), LinalgError> {
    check_len(k * k, a.len())?;
    check_len(k, pivots.len())?;
    check_len(k, b.len())?;
    for col in 0..k {
        let piv = pivots[col];
        if piv != col {
            b.swap(col, piv);
        }
        let bc = b[col];
        for r in col + 1..k {
            let factor = a[r * k + col];
            if factor != 0.0 {
                b[r] -= factor * bc;
            }
        }
    }
    for col in (0..k).rev() {
        let mut s = b[col];
        for c in col + 1..k {
            s -= a[col * k + c] * b[c];
        }
        b[col] = s / a[col * k + col];
    }
    Ok(())
}

/// A dense `k × k` LU factorisation that owns its storage.
#[derive(Clone, Debug, Default)]
pub struct DenseLu {
    k: usize,
    a: Vec<f64>,
    pivots: Vec<usize>,
    factored: bool,
}

impl DenseLu {
    /// A `k × k` zero matrix.
    pub fn new(k: usize) -> Self {
        Self {
            k,
            a: vec![0.0; k * k],
            pivots: vec![0; k],
            factored: false,
        }
    }

    /// The matrix from a row-major slice of length `k²`.
    pub fn from_row_major(k: usize, a: &[f64]) -> Result<Self, LinalgError> {
        check_len(k * k, a.len())?;
        let mut lu = Self::new(k);
        lu.a.copy_from_slice(a);
        Ok(lu)
    }

    /// Sets entry `(row, col)` of the matrix to be factorised; out-of-range indices are ignored.
    pub fn set(&mut self, row: usize, col: usize, value: f64) {
        if row < self.k && col < self.k {
            self.a[row * self.k + col] = value;
            self.factored = false;
        }
    }
}

impl Factorization for DenseLu {
    fn dim(&self) -> usize {
        self.k
    }

    fn factor(&mut self) -> Result<(), LinalgError> {
        self.factored = false;
        lu_factor(&mut self.a, &mut self.pivots, self.k)?;
        self.factored = true;
        Ok(())
    }

    fn solve_in_place(&self, b: &mut [f64]) -> Result<(), LinalgError> {
        if !self.factored {
            return Err(LinalgError::NotFactored);
        }
        lu_solve(&self.a, &self.pivots, b, self.k)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{DMatrix, DVector};

    #[test]
    fn agrees_with_nalgebra_and_reuses_the_factors() {
        // Needs pivoting: a zero leading entry.
        let rows = [0.0, 2.0, 1.0, 3.0, -1.0, 4.0, 1.0, 5.0, -2.0];
        let mut lu = DenseLu::from_row_major(3, &rows).unwrap();
        lu.factor().unwrap();
        let a = DMatrix::from_row_slice(3, 3, &rows);
        for rhs in [[1.0, 2.0, 3.0], [-4.0, 0.5, 7.0]] {
            let mut x = rhs;
            lu.solve_in_place(&mut x).unwrap();
            let reference = a
                .clone()
                .lu()
                .solve(&DVector::from_row_slice(&rhs))
                .unwrap();
            for (xi, ri) in x.iter().zip(reference.iter()) {
                assert!((xi - ri).abs() < 1e-14 * (1.0 + ri.abs()), "{xi} vs {ri}");
            }
        }
    }

    #[test]
    fn singular_and_unfactored_are_errors() {
        let mut lu = DenseLu::from_row_major(2, &[1.0, 2.0, 2.0, 4.0]).unwrap();
        let mut b = [1.0, 1.0];
        assert_eq!(lu.solve_in_place(&mut b), Err(LinalgError::NotFactored));
        assert_eq!(lu.factor(), Err(LinalgError::Singular { column: 1 }));
        assert_eq!(lu.solve_in_place(&mut b), Err(LinalgError::NotFactored));
        assert!(matches!(
            DenseLu::from_row_major(2, &[1.0]),
            Err(LinalgError::DimensionMismatch {
                expected: 4,
                found: 1
            })
        ));
        let mut nan = DenseLu::from_row_major(1, &[f64::NAN]).unwrap();
        assert_eq!(nan.factor(), Err(LinalgError::Singular { column: 0 }));
    }

    /// `pmp`'s previous combined elimination (`solve_small`, verbatim): the factor/solve
    /// split must reproduce it to the last bit, so that no `u*` changes.
    fn previous_solve_small(a: &mut [f64], b: &mut [f64], k: usize) -> bool {
        for col in 0..k {
            let mut piv = col;
            for r in col + 1..k {
                if a[r * k + col].abs() > a[piv * k + col].abs() {
                    piv = r;
                }
            }
            if a[piv * k + col].abs() < 1e-300 || !a[piv * k + col].is_finite() {
                return false;
            }
            if piv != col {
                for c in 0..k {
                    a.swap(col * k + c, piv * k + c);
                }
                b.swap(col, piv);
            }
            let d = a[col * k + col];
            for r in col + 1..k {
                let factor = a[r * k + col] / d;
                if factor != 0.0 {
                    for c in col..k {
                        a[r * k + c] -= factor * a[col * k + c];
                    }
                    b[r] -= factor * b[col];
                }
            }
        }
        for col in (0..k).rev() {
            let mut s = b[col];
            for c in col + 1..k {
                s -= a[col * k + c] * b[c];
            }
            b[col] = s / a[col * k + col];
        }
        true
    }

    #[test]
    fn bitwise_equal_to_the_previous_combined_elimination() {
        for k in 1..=5 {
            let a: Vec<f64> = (0..k * k)
                .map(|i| {
                    ((7 * i + 3) % 11) as f64 - 5.0 + if i % (k + 1) == 0 { 0.01 } else { 0.0 }
                })
                .collect();
            let b: Vec<f64> = (0..k).map(|i| (i as f64 + 0.5).sin()).collect();
            let (mut a_old, mut x_old) = (a.clone(), b.clone());
            assert!(previous_solve_small(&mut a_old, &mut x_old, k));
            let (mut f, mut pivots, mut x) = (a.clone(), vec![0; k], b.clone());
            lu_factor(&mut f, &mut pivots, k).unwrap();
            lu_solve(&f, &pivots, &mut x, k).unwrap();
            assert_eq!(x, x_old, "k = {k}");
        }
    }
}
