//! The banded triangular solves (see the [module docs](super)).

use super::BandedLu;

/// Forward substitution with the row swaps and multipliers of `L` in the order of the
/// elimination, then back substitution with `U`. `b.len()` is checked by the caller.
pub(super) fn solve(lu: &BandedLu, b: &mut [f64]) {
    let (n, kl, ku) = (lu.n, lu.lower, lu.upper);
    let w = lu.width();
    let at = |i: usize, j: usize| i * w + j + kl - i;
    let a = &lu.band;
    for c in 0..n {
        let piv = lu.pivots[c];
        if piv != c {
            b.swap(c, piv);
        }
        let bc = b[c];
        for r in c + 1..(c + kl + 1).min(n) {
            let f = a[at(r, c)];
            if f != 0.0 {
                b[r] -= f * bc;
            }
        }
    }
    for c in (0..n).rev() {
        let col_end = (c + kl + ku + 1).min(n);
        let mut s = b[c];
        for k in c + 1..col_end {
            s -= a[at(c, k)] * b[k];
        }
        b[c] = s / a[at(c, c)];
    }
}
