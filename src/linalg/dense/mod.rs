//! Small dense matrices: LU with partial pivoting on row-major slices, and the Cholesky test of
//! positive definiteness.
//!
//! These serve the per-evaluation Newton iteration for the optimal control `u*` in
//! [`crate::pmp`], where `k` is the number of controls (1–4): the functions work on caller
//! storage (stack buffers there), so the hot loop does not allocate. [`DenseLu`] owns its
//! storage and implements [`Factorization`](super::Factorization) for other callers.
//!
//! The elimination is the textbook one (Golub & Van Loan, Alg. 3.4.1): at column `c` the row
//! with the largest `|a_rc|`, `r ≥ c`, is swapped into place (only columns `c…k-1`: the
//! multipliers already stored left of `c` stay with their rows and are applied in the same
//! sequence by the forward substitution), and the multipliers `l_rc = a_rc / a_cc` are stored in
//! the eliminated positions. A pivot below `10⁻³⁰⁰` in magnitude or not finite is
//! [`LinalgError::Singular`](super::LinalgError::Singular).

mod cholesky;
mod lu;

pub use cholesky::positive_definite;
pub(crate) use lu::TINY_PIVOT;
pub use lu::{DenseLu, lu_factor, lu_solve};
