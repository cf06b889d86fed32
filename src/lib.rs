//! # desens: robust trajectory planning by desensitized optimal control
//!
//! A control engineer plans a rest-to-rest motion of a nonlinear plant whose parameters are
//! uncertain. `desens` augments the plant with the sensitivities `S = ∂x/∂η` of the uncertain
//! parameters, imposes `S(t0) = S(tf) = 0`, and solves the resulting optimal-control problem by the
//! indirect method (Pontryagin's minimum principle), following Boscariol & Gasparetto (2015).
//! The user writes the dynamics `f` and the cost `L` once; everything else is derived by
//! automatic differentiation.
//!
//! ## Map of the library
//!
//! The modules' import graph has no loops (`tests/integration/architecture.rs` checks it):
//! each layer defines its own error, and [`error`] sits above the layers whose errors it
//! collects.
//!
//! | module | what it is for |
//! |---|---|
//! | [`plant`] | the [`plant::Plant`] trait: dynamics and cost, generic over an AD scalar |
//! | [`bvp`] | what the TPBVP methods share: [`bvp::Guess`], the cost quadrature, the [`bvp::BvpSolver`] trait |
//! | [`pmp`] | automatic sensitivity augmentation, Hamiltonian, `u*`, costates, field Jacobian |
//! | [`problem`] | [`problem::ProblemBuilder`]: horizon, boundary conditions, parameters to desensitize |
//! | [`expr`] | plants given as equations: a parser and a compiled evaluator over the AD scalar ([`expr::ExprPlant`]) |
//! | [`problem_file`] | the built-in cases as JSON problem files (strict serde, errors name the field); checked loading of saved solutions |
//! | [`free_time`] | free-duration arcs: a plant on scaled time with its duration as a state (`H ≡ 0`) |
//! | [`friction`] | plants with exact Coulomb friction and stiction: [`friction::FrictionPlant`], its modes and holding force by AD; stick–slip simulation, event sensitivities and plan evaluation on the event-driven plant ([`friction::simulate`], [`friction::sensitivities`], [`friction::apply_plan`]); exact-friction planning ([`friction::plan`]: multi-arc PMP; [`friction::direct`]: direct shooting on the event-driven plant); smoothed friction by ε-continuation ([`friction::smoothed`]); friction plants given as equations ([`friction::ExprFrictionPlant`]) |
//! | [`hybrid`] | hybrid plants ([`hybrid::HybridPlant`]: modes, guards, resets, the mode rule); event-driven simulation with dense output, mode history and work outputs; sensitivities through the jumps (saltation matrices, `∂τ/∂η`) |
//! | [`integrate`] | diffsol's integrators (tsit45, bdf, esdirk34, tr_bdf2) with forward sensitivities, behind one `dyn` boundary (each diffsol solver is compiled once, whatever the field) |
//! | [`linalg`] | the factor/solve trait and its banded, block-bordered and small dense LU factorisations |
//! | [`nonlinear`] | Newton (line search) and Levenberg–Marquardt as argmin solvers on nalgebra 0.35 |
//! | [`shooting`] | multiple shooting for the TPBVP, with the block-structured Jacobian |
//! | [`multi_arc`] | multi-arc shooting: smooth arcs joined at unknown switching times, with junction conditions |
//! | [`collocation`] | Lobatto IIIA collocation with residual control and mesh refinement (as `solve_bvp`) |
//! | [`continuation`] | adaptive homotopy driver that keeps the last good solution |
//! | [`robust`] | nominal solve, embedding, and the σ-ramp of `S(tf)` to the robust plan |
//! | [`range`] | robust over an interval: second-order desensitization, ensemble (multi-model) and minimax plans, vibration-limited designs, redundant terminal conditions |
//! | [`solution`] | dense output of `x, S, λ, u`, cost, residuals, counters; serde, with structural validation on reading |
//! | [`simulate`] | feed-forward evaluation of a plan on a perturbed plant |
//! | [`analysis`] | robustness analysis: residual vibration, energy sensitivity (forward and adjoint), spectra, parallel sweeps, Monte Carlo, ZV/ZVD shapers |
//! | [`cases`] | the paper's test cases and the cart as ready-made plants; test case II's link is a [`friction::FrictionPlant`] with its recipes on the generic friction layer ([`cases::flexible_link::exact`]) |
//! | `output` (feature `cli`) | all-or-nothing output folders (lock, staging folder, manifest, atomic swap; a failed run goes to `DIR/failed/`), shared by the `desens` tool and the examples |
//! | [`error`] | [`Error`], which collects the layers' own errors with `From`, and the robust chain's [`error::RobustError`] that wraps it |
//!
//! ## Example: a custom plant, planned nominally and robustly
//!
//! ```
//! use desens::plant::{Plant, Scalar};
//! use desens::problem::ProblemBuilder;
//! use desens::shooting::{Guess, MultipleShooting};
//!
//! /// An undamped linear oscillator q'' = -k q + u, state [q, q'].
//! #[derive(Clone)]
//! struct Oscillator;
//!
//! impl Plant for Oscillator {
//!     fn state_names(&self) -> Vec<String> { vec!["q".into(), "v".into()] }
//!     fn control_names(&self) -> Vec<String> { vec!["u".into()] }
//!     fn parameter_names(&self) -> Vec<String> { vec!["k".into()] }
//!     fn nominal_parameters(&self) -> Vec<f64> { vec![4.0] }
//!     fn dynamics<T: Scalar>(&self, _t: f64, x: &[T], u: &[T], p: &[T], dx: &mut [T]) {
//!         dx[0] = x[1];
//!         dx[1] = -p[0] * x[0] + u[0];
//!     }
//!     fn running_cost<T: Scalar>(&self, _t: f64, _x: &[T], u: &[T]) -> T { u[0] * u[0] * 0.5 }
//!     fn control_affine(&self) -> bool { true }
//!     fn cost_quadratic_in_control(&self) -> bool { true }
//! }
//!
//! let robust = ProblemBuilder::new(Oscillator)
//!     .horizon(0.0, 3.0)
//!     .initial_state(&[0.0, 0.0])
//!     .final_state(&[1.0, 0.0])
//!     .desensitize(&["k"])
//!     .build()?;
//! let plan = desens::robust::solve_robust(&robust, &MultipleShooting::default(), &Default::default())?;
//! assert!(plan.robust.converged());
//! assert!(plan.robust.cost > plan.nominal.cost); // robustness costs effort
//! let s_tf = plan.robust.sensitivity(3.0);
//! assert!(s_tf.amax() < 1e-8); // S(tf) = 0
//! # Ok::<(), desens::error::Error>(())
//! ```

#![warn(missing_docs)]
// `!(x <= tol)` is the NaN-safe form of the tolerance checks: a NaN fails every check instead
// of passing it, which `x > tol` would do. Clippy's suggestion (`partial_cmp`) obscures that.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod analysis;
pub mod bvp;
pub mod cases;
pub mod collocation;
pub mod continuation;
pub mod error;
pub mod expr;
pub mod format;
pub mod free_time;
pub mod friction;
pub mod hybrid;
pub mod integrate;
pub mod linalg;
pub mod multi_arc;
pub mod nonlinear;
#[cfg(feature = "cli")]
pub mod output;
pub mod plant;
pub mod pmp;
pub mod problem;
pub mod problem_file;
pub mod range;
pub mod robust;
pub mod shooting;
pub mod simulate;
pub mod solution;

pub use error::Error;
