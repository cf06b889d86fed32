//! The banded elimination (see the [module docs](super)).

use super::BandedLu;
use crate::linalg::LinalgError;

/// LU with partial pivoting confined to the band, in place.
pub(super) fn factor(lu: &mut BandedLu) -> Result<(), LinalgError> {
    let (n, kl, ku) = (lu.n, lu.lower, lu.upper);
    let w = lu.width();
    // Entry (i, j) sits at i·w + j + kl - i.
    let at = |i: usize, j: usize| i * w + j + kl - i;
    let a = &mut lu.band;
    for c in 0..n {
        let row_end = (c + kl + 1).min(n);
        let col_end = (c + kl + ku + 1).min(n);
        let mut piv = c;
        let mut best = a[at(c, c)].abs();
        for r in c + 1..row_end {
            let v = a[at(r, c)].abs();
            if v > best {
                best = v;
                piv = r;
            }
        }
        if !(best > 0.0 && best.is_finite()) {
            return Err(LinalgError::Singular { column: c });
        }
        lu.pivots[c] = piv;
        if piv != c {
            for k in c..col_end {
                a.swap(at(c, k), at(piv, k));
            }
        }
        let pivot = a[at(c, c)];
        for r in c + 1..row_end {
            let f = a[at(r, c)] / pivot;
            a[at(r, c)] = f;
            if f != 0.0 {
                for k in c + 1..col_end {
                    let v = a[at(c, k)];
                    a[at(r, k)] -= f * v;
                }
            }
        }
    }
    Ok(())
}
