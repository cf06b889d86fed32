//! The block elimination (see the [module docs](super)).

use super::BlockLu;
use crate::linalg::LinalgError;
use smallvec::SmallVec;

/// Factorises in place; [`LinalgError::Singular`] at a zero or non-finite pivot. (No relative
/// pivot test: the rows of boundary conditions and of collocation residuals scale differently,
/// and a nearly singular step is rejected by the damping instead.)
pub(super) fn factor(this: &mut BlockLu) -> Result<(), LinalgError> {
    let (d, half, m) = (this.d, this.half, this.blocks);
    let p = this.panel_len();
    let stride = 2 * d;
    let mut pivot_row: SmallVec<[f64; 64]> = SmallVec::from_elem(0.0, stride);
    for j in 0..m {
        let rows = this.rows(j);
        let width = if j + 1 < m { stride } else { d };
        let (done, rest) = this.panels.split_at_mut((j + 1) * p);
        let panel = &mut done[j * p..];
        for k in 0..d {
            let mut piv = k;
            let mut best = panel[k * stride + k].abs();
            for r in k + 1..rows {
                let v = panel[r * stride + k].abs();
                if v > best {
                    best = v;
                    piv = r;
                }
            }
            if !(best > 0.0 && best.is_finite()) {
                return Err(LinalgError::Singular { column: j * d + k });
            }
            this.pivots[j * d + k] = piv;
            if piv != k {
                // The multipliers left of column k stay with their rows (they are applied
                // in sequence by the forward substitution).
                for c in k..width {
                    panel.swap(k * stride + c, piv * stride + c);
                }
            }
            let pivot = &mut pivot_row[..width - k];
            pivot.copy_from_slice(&panel[k * stride + k..k * stride + width]);
            let inv = 1.0 / pivot[0];
            for row in panel[(k + 1) * stride..rows * stride].chunks_exact_mut(stride) {
                let l = row[k] * inv;
                row[k] = l;
                if l != 0.0 {
                    for (a, b) in row[k + 1..width].iter_mut().zip(&pivot[1..]) {
                        *a -= l * b;
                    }
                }
            }
        }
        if j + 1 < m {
            // The rows below the pivots carry over to the next panel's left part.
            let next = &mut rest[..half * stride];
            for (dst, src) in next
                .chunks_exact_mut(stride)
                .zip(panel[d * stride..(d + half) * stride].chunks_exact(stride))
            {
                dst[..d].copy_from_slice(&src[d..]);
            }
        }
    }
    Ok(())
}
