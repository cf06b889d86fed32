//! Step control of the continuation driver.
//!
//! The driver moves the homotopy parameter in its *coordinate* `c = χ(λ)` (the chart of
//! [`super::Homotopy::coordinate`]: `σ` itself for the sensitivity ramp, `ln ε` for a smoothing
//! scale), by steps `h`:
//!
//! ```text
//! c_{k+1} = c_k ± h_k                      (clipped to the end of the segment),
//! h_{k+1} = min(g h_k, h_max)              after an accepted step that was easy,
//! h_{k+1} = ρ h_k                          after a rejected one,
//! ```
//!
//! with the growth `g ≥ 1` and the shrink factor `ρ ∈ (0, 1)`. A step is *easy* when its solve
//! took at most [`StepRule::easy_iterations`] Newton iterations (`None`: every accepted step is).
//! The homotopy stalls when `h` falls below `h_min`, or when more than
//! [`StepRule::max_steps`] steps were attempted.

use serde::{Deserialize, Serialize};

/// The step rule: adaptive steps in the homotopy coordinate (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct StepRule {
    /// First step.
    pub initial: f64,
    /// Smallest step before giving up.
    pub min: f64,
    /// Largest step.
    pub max: f64,
    /// Factor applied to the step after an easy accepted step (`≥ 1`).
    pub growth: f64,
    /// Factor applied to the step after a rejected step (in `(0, 1)`).
    pub shrink: f64,
    /// An accepted step with at most this many Newton iterations is easy (`None`: every
    /// accepted step is).
    pub easy_iterations: Option<u64>,
    /// Bound on the number of attempted steps (accepted or not) over the driver's life.
    pub max_steps: usize,
}

impl StepRule {
    /// The step after an accepted step that took `iterations` Newton iterations.
    pub fn after_success(&self, step: f64, iterations: u64) -> f64 {
        if self.easy_iterations.is_none_or(|easy| iterations <= easy) {
            (step * self.growth).min(self.max)
        } else {
            step
        }
    }

    /// The step after a rejected step.
    pub fn after_failure(&self, step: f64) -> f64 {
        step * self.shrink
    }
}
