//! Second-order desensitization: the plant augmented with its first sensitivity, as a plant.
//!
//! For an uncertain parameter `η`, [`SecondOrder`] is the plant with state `z = [x, S]`,
//!
//! ```text
//! x' = f(t, x, u, p),        S' = f_x S + f_η,       S = ∂x/∂η,
//! ```
//!
//! where `f_x S + f_η` is the derivative part of **one** evaluation of the user's `f` with the
//! dual numbers `x + ε S`, `p + ε e_η` (generic over the outer scalar, so the library nests its
//! own dual numbers on top for the costates and the shooting Jacobian). Desensitizing the
//! wrapper with respect to `η` adds `∂z/∂η = [S, ∂²x/∂η²]` and the condition
//! `∂²x/∂η²(tf) = 0`; `S(tf) = 0` is a terminal condition on the wrapper's state. The first
//! half of `∂z/∂η` is `S` itself (same initial value, same dynamics), so asking it to vanish
//! at `tf` as well would repeat `S(tf) = 0`: the conditions would be identically dependent and
//! the shooting Jacobian singular (the costates of the two copies of `S` could trade any amount).
//! [`second_order_problem`] therefore leaves that half free at `tf` (zero costate there), which
//! is exactly the independent set [`crate::range::reduce_redundant`] finds. The plan
//! then has a residual that starts at third order in `Δη`: the analogue of a ZVD shaper (zero
//! vibration and zero derivative), which flattens the insensitivity curve around the nominal
//! value at the price of effort.
//!
//! [`solve_second_order`] runs the chain: the first-order robust plan by the σ-ramp of
//! [`crate::robust`]; it *is* the nominal solution of the wrapper (the Hamiltonian state
//! `[x, S, λ_x, λ_S]` is the same vector), which the σ-ramp then carries to
//! `∂²x/∂η²(tf) = 0`.
//!
//! The shooting Jacobian of the second-order problem contains fourth derivatives of the user's
//! `f` in `x` and `η`; `f` must be smooth enough for that. Measured on test case I
//! (`docs/robustness.md`): the residual at `k = 0.6` falls from 0.046 (first order) to about a
//! fifth, at several times the effort.

use super::{RangeError, require_converged, solve_error};
use crate::plant::{Plant, Scalar};
use crate::pmp::Buf;
use crate::problem::{Boundary, Problem, ProblemBuilder};
use crate::robust::{
    BvpSolver, RobustOptions, RobustPlan, ramp_from_nominal_with, solve_robust_with,
};
use crate::shooting::{Guess, MultipleShooting};
use crate::solution::Solution;
use num_dual::Dual;

/// The plant `P` augmented with its sensitivity `S = ∂x/∂η` to parameter `η` (state
/// `[x, S]`, `2n` components); see the module docs.
#[derive(Clone, Debug)]
pub struct SecondOrder<P> {
    plant: P,
    parameter: usize,
    n: usize,
    names: Vec<String>,
}

impl<P: Plant> SecondOrder<P> {
    /// Wraps `plant` with its sensitivity to the parameter called `parameter`.
    pub fn new(plant: P, parameter: &str) -> Result<Self, RangeError> {
        let available = plant.parameter_names();
        let Some(index) = available.iter().position(|p| p == parameter) else {
            return Err(RangeError::UnknownParameter {
                name: parameter.into(),
                available,
            });
        };
        let states = plant.state_names();
        let mut names = states.clone();
        names.extend(states.iter().map(|s| format!("d{s}/d{parameter}")));
        Ok(Self {
            n: states.len(),
            plant,
            parameter: index,
            names,
        })
    }

    /// The wrapped plant.
    pub fn plant(&self) -> &P {
        &self.plant
    }

    /// Index of the sensitivity parameter `η`.
    pub fn parameter(&self) -> usize {
        self.parameter
    }
}

impl<P: Plant> Plant for SecondOrder<P> {
    fn state_names(&self) -> Vec<String> {
        self.names.clone()
    }
    fn control_names(&self) -> Vec<String> {
        self.plant.control_names()
    }
    fn parameter_names(&self) -> Vec<String> {
        self.plant.parameter_names()
    }
    fn nominal_parameters(&self) -> Vec<f64> {
        self.plant.nominal_parameters()
    }
    fn dynamics<T: Scalar>(&self, t: f64, z: &[T], u: &[T], p: &[T], dz: &mut [T]) {
        let n = self.n;
        let zero = T::from(0.0);
        let mut xd: Buf<Dual<T>> = Buf::new();
        xd.extend((0..n).map(|i| Dual::new(z[i], z[n + i])));
        let mut ud: Buf<Dual<T>> = Buf::new();
        ud.extend(u.iter().map(|&a| Dual::from_re(a)));
        let mut pd: Buf<Dual<T>> = Buf::new();
        pd.extend(p.iter().enumerate().map(|(k, &a)| {
            Dual::new(
                a,
                if k == self.parameter {
                    T::from(1.0)
                } else {
                    zero
                },
            )
        }));
        let mut fd: Buf<Dual<T>> = Buf::new();
        fd.resize(n, Dual::from_re(zero));
        self.plant.dynamics(t, &xd, &ud, &pd, &mut fd);
        for i in 0..n {
            dz[i] = fd[i].re;
            dz[n + i] = fd[i].eps;
        }
    }
    fn running_cost<T: Scalar>(&self, t: f64, z: &[T], u: &[T]) -> T {
        self.plant.running_cost(t, &z[..self.n], u)
    }
    fn terminal_cost<T: Scalar>(&self, z: &[T]) -> T {
        self.plant.terminal_cost(&z[..self.n])
    }
    fn control_affine(&self) -> bool {
        self.plant.control_affine()
    }
    fn cost_quadratic_in_control(&self) -> bool {
        self.plant.cost_quadratic_in_control()
    }
}

/// The second-order problem of `base` (whose plant, horizon, boundary conditions and parameter
/// values it takes; its own desensitization is ignored): the [`SecondOrder`] plant with
/// `S(t0) = S(tf) = 0` as state conditions, desensitized with respect to `parameter`, so that
/// `∂²x/∂η²(t0) = ∂²x/∂η²(tf) = 0` too. The duplicate `∂x/∂η` block of the sensitivities is
/// free at `tf` (see the module docs).
pub fn second_order_problem<P: Plant + Clone>(
    base: &Problem<P>,
    parameter: &str,
) -> Result<Problem<SecondOrder<P>>, RangeError> {
    let n = base.system().states();
    let wrapper = SecondOrder::new(base.plant().clone(), parameter)?;
    let extend = |b: &[Boundary]| {
        let mut v = b[..n].to_vec();
        v.extend(std::iter::repeat_n(Boundary::Fixed(0.0), n));
        v
    };
    let mut problem = ProblemBuilder::new(wrapper)
        .horizon(base.t0(), base.tf())
        .initial(extend(base.initial_conditions()))
        .terminal(extend(base.terminal_conditions()))
        .parameters(base.system().parameters())
        .desensitize(&[parameter])
        .build()?;
    // `∂z/∂η = [∂x/∂η, ∂S/∂η]` and `∂x/∂η ≡ S`: only `∂S/∂η = ∂²x/∂η²` gets conditions.
    let mut conditions = vec![Boundary::Free; n];
    conditions.extend(std::iter::repeat_n(Boundary::Fixed(0.0), n));
    problem.set_sensitivity_conditions(&conditions)?;
    Ok(problem)
}

/// The nominal, first-order and second-order plans of one chain.
#[derive(Clone, Debug)]
pub struct SecondOrderPlan<P: Plant> {
    /// The first-order chain (nominal plan, σ-ramp to `S(tf) = 0`).
    pub first_order: RobustPlan,
    /// The second-order problem ([`second_order_problem`]).
    pub problem: Problem<SecondOrder<P>>,
    /// Its solution: `x, S, ∂²x/∂η²` and the costates.
    pub solution: Solution,
    /// The terminal conditions left out as redundant: the `∂x/∂η` block of the wrapper's
    /// sensitivities, identical to its states `S` whose `S(tf) = 0` is kept (`S[S[x/η]/η]` are
    /// kept; `S[x/η]` of the wrapper are these), named `S[state/parameter]`.
    pub dropped: Vec<String>,
}

impl<P: Plant + Clone> SecondOrderPlan<P> {
    /// The control effort `J` of the second-order plan (the wrapper's cost is the plant's).
    pub fn cost(&self) -> f64 {
        self.solution.cost
    }
}

/// Runs the chain of the module docs on `base` (nominal or not; its plant, horizon, boundary
/// conditions and parameter values are used): nominal plan, first-order plan by the σ-ramp,
/// then the second-order plan by a second σ-ramp from the first-order one. Every solve runs on
/// `solver`; the embeddings on `MultipleShooting::default()`'s nodes.
pub fn solve_second_order<P: Plant + Clone, S: BvpSolver<Error = crate::error::Error>>(
    base: &Problem<P>,
    parameter: &str,
    solver: &S,
    options: &RobustOptions,
) -> Result<SecondOrderPlan<P>, RangeError> {
    let n = base.system().states();
    let first = ProblemBuilder::new(base.plant().clone())
        .horizon(base.t0(), base.tf())
        .initial(base.initial_conditions()[..n].to_vec())
        .terminal(base.terminal_conditions()[..n].to_vec())
        .parameters(base.system().parameters())
        .desensitize(&[parameter])
        .build()?;
    let first_order =
        solve_robust_with(&first, solver, options).map_err(solve_error("first-order chain"))?;
    let problem = second_order_problem(base, parameter)?;
    // The first-order plan solves the wrapper's nominal problem: polish it there.
    let nominal = solver
        .solve_bvp(&problem.nominal(), &Guess::Solution(&first_order.robust))
        .map_err(solve_error("second-order embedding"))?;
    let nominal = require_converged("second-order embedding", nominal)?;
    let chain = ramp_from_nominal_with(
        &problem,
        nominal,
        &MultipleShooting::default(),
        solver,
        options,
    )
    .map_err(solve_error("second-order σ-ramp"))?;
    let dropped = problem.plant().state_names()[..n]
        .iter()
        .map(|s| format!("S[{s}/{parameter}]"))
        .collect();
    Ok(SecondOrderPlan {
        first_order,
        problem,
        solution: chain.robust,
        dropped,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cases::mass_spring::MassSpring;

    #[test]
    fn the_wrapped_sensitivity_is_the_derivative_of_f_along_s() {
        let plant = SecondOrder::new(MassSpring::default(), "k").unwrap();
        let z = [0.3, -0.7, 0.2, 0.5];
        let p = [1.3, 0.9];
        let mut dz = [0.0; 4];
        plant.dynamics(0.0, &z, &[0.4], &p, &mut dz);
        // f(x + h S, p + h e_k) by central differences.
        let h = 1e-6;
        let f = |s: f64| {
            let mut d = [0.0; 2];
            let x = [z[0] + s * z[2], z[1] + s * z[3]];
            MassSpring::default().dynamics(0.0, &x, &[0.4], &[p[0] + s, p[1]], &mut d);
            d
        };
        let (a, b) = (f(h), f(-h));
        for i in 0..2 {
            assert!((dz[2 + i] - (a[i] - b[i]) / (2.0 * h)).abs() < 1e-8);
        }
        assert!(matches!(
            SecondOrder::new(MassSpring::default(), "c"),
            Err(RangeError::UnknownParameter { .. })
        ));
    }
}
