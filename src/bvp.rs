//! What every TPBVP method shares: the initial [`Guess`], the cost quadrature on a dense-output
//! [`Solution`] ([`quadrature_cost`]), and the [`BvpSolver`] trait that the robust chain and
//! the continuation drivers run on.
//!
//! This module sits below the methods ([`crate::shooting`], [`crate::collocation`],
//! [`crate::multi_arc`]) and above [`crate::problem`] and [`crate::solution`], so that no
//! method depends on another. The old paths `crate::shooting::Guess` and
//! `crate::robust::BvpSolver` re-export these items.
//!
//! # The cost quadrature
//!
//! `J = φ(x(tf)) + ∫ L(t, x, u*(t, x, λ)) dt` is evaluated on the solution's dense output, with
//! five-point Gauss–Legendre quadrature (order 10) on every segment between consecutive knots.
//! The dense output is the quintic Hermite interpolant of the knots, so the quadrature error is
//! that of the interpolant: `O(h⁶)` per segment for shooting's knots (which are on the exact
//! trajectory), `O(h⁴)` for collocation's (the collocation solution's own error).

use crate::plant::Plant;
use crate::pmp::PmpError;
use crate::problem::Problem;
use crate::solution::{GAUSS5, Solution};
use nalgebra::DVector;

/// An initial guess for a solve.
pub enum Guess<'a> {
    /// The problem's default guess: straight lines between the fixed boundary values, zero
    /// sensitivities and costates ([`Problem::default_guess`]).
    Default,
    /// A previous solution of the same dimension (warm start).
    Solution(&'a Solution),
    /// Any function of time returning `y = [z, λ]`.
    Function(&'a dyn Fn(f64) -> DVector<f64>),
}

impl Guess<'_> {
    /// Value of the guess at `t`.
    pub fn at<P: Plant>(&self, problem: &Problem<P>, t: f64) -> DVector<f64> {
        match self {
            Guess::Default => problem.default_guess(t),
            Guess::Solution(s) => s.evaluate(t),
            Guess::Function(f) => f(t),
        }
    }
}

/// `J = φ(x(tf)) + ∫ L dt` by five-point Gauss–Legendre quadrature on every dense-output
/// segment of `solution` (see the module docs). Fails where `u*` cannot be evaluated on the
/// dense output.
pub fn quadrature_cost<P: Plant>(
    problem: &Problem<P>,
    solution: &Solution,
) -> Result<f64, PmpError> {
    let system = problem.system();
    let mut total = 0.0;
    for w in solution.knots.windows(2) {
        let (a, b) = (w[0].t, w[1].t);
        if b <= a {
            continue;
        }
        let half = 0.5 * (b - a);
        let mid = 0.5 * (a + b);
        for (xi, wi) in GAUSS5 {
            let t = mid + half * xi;
            let y = solution.evaluate(t);
            total += half * wi * system.running_cost_at(t, y.as_slice())?;
        }
    }
    let xf = solution.state(solution.tf);
    Ok(total + system.terminal_cost(xf.as_slice()))
}

/// A TPBVP method the robust chain can run on: multiple shooting or collocation. Both take the
/// same [`Problem`] and [`Guess`], and return a [`Solution`] that warm-starts either of them.
///
/// The error type is the method's own; the built-in methods and the chain of
/// [`crate::robust::solve_robust_with`] use [`crate::error::Error`] (an associated type keeps
/// this module below the error collector, which sits above every method).
pub trait BvpSolver {
    /// The error of a failed solve (invalid input or an evaluation failure; non-convergence is
    /// a solution with its termination, not an error).
    type Error: std::error::Error + 'static;

    /// Solves `problem` from `guess`; non-convergence is a solution with its termination.
    fn solve_bvp<P: Plant>(
        &self,
        problem: &Problem<P>,
        guess: &Guess,
    ) -> Result<Solution, Self::Error>;
}
