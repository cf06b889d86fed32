//! The block triangular solves (see the [module docs](super)).

use super::BlockLu;
use smallvec::SmallVec;

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Solves `A x = b` in place: `b` in equation order on entry, `x` by mesh point on exit
/// (`b.len()` is checked by the caller).
pub(super) fn solve(this: &BlockLu, b: &mut [f64]) {
    let (d, half, m) = (this.d, this.half, this.blocks);
    let p = this.panel_len();
    let stride = 2 * d;
    let mut z: SmallVec<[f64; 64]> = SmallVec::from_elem(0.0, half + d);
    z[..half].copy_from_slice(&b[..half]);
    for j in 0..m {
        let rows = this.rows(j);
        let start = half + j * d;
        z[half..rows].copy_from_slice(&b[start..start + rows - half]);
        let panel = &this.panels[j * p..(j + 1) * p];
        for k in 0..d {
            let piv = this.pivots[j * d + k];
            if piv != k {
                z.swap(k, piv);
            }
            let zk = z[k];
            if zk != 0.0 {
                for (zr, row) in z[k + 1..rows]
                    .iter_mut()
                    .zip(panel[(k + 1) * stride..].chunks_exact(stride))
                {
                    *zr -= row[k] * zk;
                }
            }
        }
        b[j * d..(j + 1) * d].copy_from_slice(&z[..d]);
        if j + 1 < m {
            z.copy_within(d..d + half, 0);
        }
    }
    for j in (0..m).rev() {
        let panel = &this.panels[j * p..(j + 1) * p];
        let (head, tail) = b.split_at_mut((j + 1) * d);
        let x = &mut head[j * d..];
        if j + 1 < m {
            let next = &tail[..d];
            for (xk, row) in x.iter_mut().zip(panel.chunks_exact(stride)) {
                *xk -= dot(&row[d..], next);
            }
        }
        for k in (0..d).rev() {
            let row = &panel[k * stride..k * stride + d];
            let s = x[k] - dot(&row[k + 1..], &x[k + 1..]);
            x[k] = s / row[k];
        }
    }
}
