//! The Cholesky test of positive definiteness (see the [module docs](super)).

use smallvec::SmallVec;

/// `true` if the symmetric row-major `k × k` matrix `a` (only its lower triangle is read) is
/// positive definite: the Cholesky factorisation `A = L Lᵀ` runs to the end with positive
/// pivots. `false` also for a NaN entry, or when `a` is shorter than `k²`.
pub fn positive_definite(a: &[f64], k: usize) -> bool {
    if a.len() < k * k {
        return false;
    }
    let mut l: SmallVec<[f64; 16]> = SmallVec::from_elem(0.0, k * k);
    for i in 0..k {
        for j in 0..=i {
            let mut s = a[i * k + j];
            for p in 0..j {
                s -= l[i * k + p] * l[j * k + p];
            }
            if i == j {
                if !(s > 0.0) {
                    return false;
                }
                l[i * k + i] = s.sqrt();
            } else {
                l[i * k + j] = s / l[j * k + j];
            }
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn definite_indefinite_and_nan() {
        assert!(positive_definite(&[4.0, 1.0, 1.0, 3.0], 2));
        assert!(!positive_definite(&[1.0, 2.0, 2.0, 1.0], 2)); // eigenvalues 3, -1
        assert!(!positive_definite(&[f64::NAN], 1));
        assert!(!positive_definite(&[1.0], 2));
        assert!(positive_definite(&[], 0));
    }
}
