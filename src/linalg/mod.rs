//! Direct linear solvers for the structured systems of the planners, with the factorisation
//! apart from the solve.
//!
//! Every solver here implements [`Factorization`]: the matrix is assembled into the solver's own
//! storage, [`Factorization::factor`] reduces it in place once, and
//! [`Factorization::solve_in_place`] then solves `A x = b` for as many right-hand sides as the
//! caller needs (faer's `lu::partial_pivoting::{factor, solve}` split, or diffsol's
//! `LinearSolver::set_linearisation` followed by `solve_in_place`). A Newton method that keeps
//! its Jacobian for several simplified steps pays for one factorisation, not one per step.
//!
//! | solver | matrix | storage | factor | solve |
//! |---|---|---|---|---|
//! | [`dense::DenseLu`] | small dense `k × k` (the control Newton of [`crate::pmp`]) | `k²` | `⅔k³` | `2k²` |
//! | [`banded::BandedLu`] | banded, bandwidths `k_l`, `k_u` (the shooting Jacobian) | `n(2k_l + k_u + 1)` | `O(n k_l (k_l + k_u))` | `O(n (2k_l + k_u))` |
//! | [`block_bordered::BlockLu`] | almost block diagonal with separated boundary rows (collocation) | `M (N + d) 2d` | `O(M d³)` | `O(M d²)` |
//!
//! All three are Gaussian elimination with row partial pivoting, the last two confined to the
//! rows that pivoting can reach: for these matrices that is exactly the dense algorithm's
//! sequence of operations, so the results agree with a dense LU to rounding (the unit tests
//! compare them with nalgebra's LU). [`dense::positive_definite`] is the Cholesky test of the
//! Legendre–Clebsch condition.
//!
//! The layout follows faer's `linalg/lu/`: one directory per factorisation, with the
//! factorisation and the triangular solves in separate files.

pub mod banded;
pub mod block_bordered;
pub mod dense;

/// Errors of the linear solvers.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum LinalgError {
    /// A pivot was zero or not finite: the matrix is singular to working precision (or holds
    /// a NaN/∞).
    #[error("singular matrix: zero or non-finite pivot in column {column}")]
    Singular {
        /// The column (unknown) whose pivot failed.
        column: usize,
    },
    /// [`Factorization::solve_in_place`] was called before a successful
    /// [`Factorization::factor`].
    #[error("solve before a successful factorisation")]
    NotFactored,
    /// A right-hand side (or an assembled matrix) of the wrong size.
    #[error("dimension mismatch: expected {expected}, found {found}")]
    DimensionMismatch {
        /// Expected length.
        expected: usize,
        /// Length found.
        found: usize,
    },
}

/// A square linear system held in a solver's own storage, factorised once and solved many times.
///
/// The matrix is written through the solver's assembly methods (they differ with the
/// structure); [`Factorization::factor`] overwrites it with its factors.
pub trait Factorization {
    /// The number of unknowns `n` of `A x = b`.
    fn dim(&self) -> usize;

    /// Factorises the assembled matrix in place. On `Err` the factors are not usable and
    /// [`Factorization::solve_in_place`] returns [`LinalgError::NotFactored`] until the next
    /// successful factorisation.
    fn factor(&mut self) -> Result<(), LinalgError>;

    /// Overwrites `b` (length [`Factorization::dim`]) with the solution `x` of `A x = b`.
    fn solve_in_place(&self, b: &mut [f64]) -> Result<(), LinalgError>;
}

/// Checks the length of a right-hand side.
fn check_len(expected: usize, found: usize) -> Result<(), LinalgError> {
    if expected == found {
        Ok(())
    } else {
        Err(LinalgError::DimensionMismatch { expected, found })
    }
}
