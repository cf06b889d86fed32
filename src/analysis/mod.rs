//! Robustness analysis of a plan: feed-forward evaluation on perturbed plants, residual
//! vibration, residual energy and its parameter sensitivity, spectra, sweeps, Monte Carlo, and
//! the classical input shapers the desensitized plans are compared with.
//!
//! | item | what it is for |
//! |---|---|
//! | [`Evaluator`] | "simulate the response to a fixed command with these parameters", for any simulator |
//! | [`FeedForward`] | the smooth-plant evaluator: a [`Command`] fed forward to a [`Plant`](crate::plant::Plant) |
//! | [`PlanCommand`], [`ReferenceCommand`], [`FnCommand`] | commands: a solved plan's `u*(t)`; a shaped reference mapped to a force; any closure |
//! | [`residual_vibration`] | peak and RMS of an [`Output`] over a window after `tf` |
//! | [`ResidualEnergy`], [`FeedForward::energy_sensitivity`] | `E(tf)` and `∂E/∂η` by forward sensitivities or by diffsol's adjoint |
//! | [`amplitude_spectrum`], [`residual_spectrum`] | single-sided amplitude spectrum (Hann window, coherent-gain corrected) |
//! | [`sweep`], [`sweep_grid`], [`monte_carlo`] | parallel (rayon) parameter studies, seeded and reproducible |
//! | [`Shaper`] | ZV and ZVD input shapers (Singer & Seering 1990) |
//!
//! # Evaluation
//!
//! As in the paper, a plan is judged by feeding its control forward, open loop, on `[t0, tf]` to
//! a plant whose parameters are off, with `u = 0` afterwards, and looking at what is left after
//! `tf`. [`FeedForward`] integrates the smooth [`Plant`](crate::plant::Plant) with diffsol
//! piecewise: `[t0, tf]` is cut at the command's breakpoints (where it is not smooth) and
//! `[tf, t_end]` is a separate integration, so that no kink of `u` falls inside a step. Another simulator (the exact
//! stick–slip plant of test case II, say) plugs in by implementing [`Evaluator`]; everything in
//! this module except the energy sensitivity only needs that trait.
//!
//! # Residual energy sensitivity: forward or adjoint
//!
//! For `G(η) = E(x(tf; η), η)`:
//!
//! * **forward**: integrate `x` together with `S = ∂x/∂η`, `S' = f_x S + f_η`, `S(t0) = 0`
//!   (`n(1+q)` equations, every column by one dual-number pass of `f`), then
//!   `∂G/∂η = E_x S(tf) + E_η`;
//! * **adjoint**: integrate `x` forward with diffsol's checkpointing, then diffsol's adjoint
//!   backward pass for the functional `g = E(x(tf))` at the single time `tf`
//!   (`solve_adjoint_backwards_pass(&[tf], &[E_x])`): `λ' = -f_xᵀ λ`, `λ(tf) = E_xᵀ`, and the
//!   parameter gradient `∫ λᵀ f_η dt` accumulated as a quadrature; `∂G/∂η` adds `E_η`.
//!   `f_xᵀ λ` and `f_ηᵀ λ` are assembled from `n` and `q` forward-mode passes.
//!
//! Cost: the forward route integrates `n(1+q)` equations, the adjoint `n` forward plus `n + q`
//! backward, whatever `q`; the adjoint wins when many parameters are wanted for one functional
//! (and the forward route when many functionals are wanted for few parameters). For test case I
//! (`n = 2`, `q = 1 or 2`) the forward route is cheaper; see `docs/paper-reproduction.md` for
//! measured work.

mod energy;
mod evaluate;
mod residual;
mod shaper;
mod spectrum;
mod sweep;

pub use energy::{EnergySensitivity, ResidualEnergy, SensitivityMethod};
pub use evaluate::{Command, Evaluator, FeedForward, FnCommand, PlanCommand, ReferenceCommand};
pub use residual::{Output, ResidualVibration, ResidualWindow, control_effort, residual_vibration};
pub use shaper::{ShapedReference, Shaper};
pub use spectrum::{Spectrum, Window, amplitude_spectrum, residual_spectrum};
pub use sweep::{
    Distribution, Grid, MonteCarlo, MonteCarloOptions, Progress, evaluate_points,
    insensitivity_band, monte_carlo, monte_carlo_points, sweep, sweep_grid, with_parameter,
};

use crate::integrate::IntegrationError;
use crate::pmp::PmpError;

/// Failures of the analysis layer.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum AnalysisError {
    /// A simulation failed.
    #[error(transparent)]
    Integration(#[from] IntegrationError),
    /// A plan's `u*(t)` could not be evaluated.
    #[error("the plan's control failed: {0}")]
    Control(#[from] PmpError),
    /// diffsol's adjoint machinery failed; `stage` says where, `message` is diffsol's.
    #[error("adjoint solve failed in {stage}: {message}")]
    Adjoint {
        /// `"build"`, `"forward pass"`, `"adjoint solver"` or `"backward pass"`.
        stage: &'static str,
        /// diffsol's message.
        message: String,
    },
    /// A parameter index is out of range.
    #[error("parameter index {index} out of range (the evaluator has {parameters} parameters)")]
    ParameterIndex {
        /// The index given.
        index: usize,
        /// Number of parameters.
        parameters: usize,
    },
    /// An [`Output::State`] index is not a state of the plant.
    #[error("output state index {index} out of range (the plant has {states} states)")]
    StateIndex {
        /// The index given.
        index: usize,
        /// Number of states.
        states: usize,
    },
    /// An input has the wrong size.
    #[error("dimension mismatch in {what}: expected {expected}, found {found}")]
    DimensionMismatch {
        /// Which input.
        what: &'static str,
        /// Expected length.
        expected: usize,
        /// Actual length.
        found: usize,
    },
    /// An option or argument is out of range.
    #[error("invalid {name} = {value}")]
    InvalidOption {
        /// Its name.
        name: &'static str,
        /// Its value.
        value: String,
    },
    /// One evaluation of a sweep or Monte Carlo run failed.
    #[error("evaluation {index} (parameters {parameters:?}) failed: {source}")]
    Sample {
        /// Index of the evaluation.
        index: usize,
        /// Its parameter vector.
        parameters: Vec<f64>,
        /// What failed.
        source: Box<AnalysisError>,
    },
}

impl From<crate::simulate::SimulationError> for AnalysisError {
    fn from(e: crate::simulate::SimulationError) -> Self {
        use crate::simulate::SimulationError as S;
        match e {
            S::Integration(e) => AnalysisError::Integration(e),
            S::Control(e) => AnalysisError::Control(e),
            S::DimensionMismatch {
                what,
                expected,
                found,
            } => AnalysisError::DimensionMismatch {
                what,
                expected,
                found,
            },
        }
    }
}
