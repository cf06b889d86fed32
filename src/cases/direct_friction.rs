//! Direct single shooting on the real plant of test case II: plans whose boundary and
//! sensitivity conditions hold on the event-driven stick–slip simulator itself.
//!
//! The indirect planners of [`crate::cases::exact_friction`] need the arc structure of the plan
//! (which arcs slide, which rest) before they can write the junction conditions. This module
//! does not: the control is a continuous piecewise-linear function on a uniform grid of
//! [`DirectOptions::intervals`] intervals, and each evaluation runs
//! [`crate::cases::stick_slip::simulate`] — stiction, sticking and breakaway included. The
//! structure is then read off the simulation's mode history. It serves two purposes:
//!
//! * an **independent check** of the indirect plans: with [`Desensitize::None`] it solves the
//!   exact-friction nominal problem by a different method (its cost converges to the indirect
//!   `J*` as the grid is refined);
//! * a **second route to the robust exact-friction plan**: from the nominal plan's control it
//!   lands on [`crate::cases::exact_friction::robust_vibration`] without knowing its structure.
//!
//! # Problem
//!
//! ```text
//! min  J(u) = ∫₀^tf u²/2 + (Γ/c₀)²/2 dt
//! s.t. x(tf; c₀) = x_f,   S_i(tf) = ∂x_i(tf)/∂c = 0 for the components i chosen by Desensitize
//! ```
//!
//! `∫ u²/2` is exact for the piecewise-linear `u` (a mass matrix); `∫ (Γ/c₀)²/2` is Simpson's
//! rule on [`DirectOptions::cost_samples`] intervals of the simulation's dense output. `S(tf)` is
//! the central difference of the final states of two more simulations at `c₀ (1 ± h)`. That is
//! the sensitivity of the *real* flow: where the motor sticks, the saltation of the stick event
//! is in it automatically.
//!
//! # Which sensitivities
//!
//! With stiction the motor is held once it stops, so `S_θm' (tf) = 0` by itself. The residual
//! vibration after `tf` depends only on `S_Γ` and `S_Γ'` ([`Desensitize::Vibration`]). Asking
//! `S_θm(tf) = 0` as well ([`Desensitize::Full`], the condition of `docs/test-cases.md`) is
//! much harder on this plant: integrating the motor equation over a forward arc that ends
//! in a stick at `τ(c)` gives, for a plan whose perturbed link arrives at rest,
//!
//! ```text
//! v n² S_θm(tf) = k n (u(τ⁻) - μr) ∂τ/∂c,
//! ```
//!
//! so `S_θm(tf) = 0` needs a stop time that does not move with `c` (all four sensitivities zero
//! before the stick), or cancelling contributions from several stops. `docs/paper-reproduction.md`
//! reports what each choice reaches.
//!
//! # Method
//!
//! The generic direct method of [`crate::friction::direct`] on the link as a
//! [`crate::friction::FrictionPlant`]: an augmented Lagrangian whose inner problems
//! `‖[√ρ (g + μ/ρ); R u; √w Γ/c₀]‖²` (`RᵀR` the mass matrix, `w` Simpson's weights) are solved by
//! the library's Levenberg–Marquardt, with the Jacobian by forward differences in the grid
//! values, one column per grid node, in parallel. This module keeps the link's problem set-up
//! (the target, the state cost `Γ/c₀` as residuals, which sensitivities) and its plan type.

use crate::cases::exact_friction::PlannedArc;
use crate::cases::flexible_link::{FINAL_TIME, FlexibleLink};
use crate::cases::stick_slip::{self, Mode, StickSlipError, StickSlipOptions, StickSlipSimulation};
use crate::error::ProblemError;
use crate::friction::direct;
use crate::friction::plan::FrictionTask;
use crate::integrate::IntegratorOptions;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

const XF: [f64; 4] = [std::f64::consts::FRAC_PI_2, 0.0, 0.0, 0.0];

/// Which terminal sensitivities `∂x(tf)/∂c` a direct plan sets to zero.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Desensitize {
    /// None: the nominal problem.
    None,
    /// `S_θm'`, `S_Γ`, `S_Γ'`: the residual vibration does not change with `c` to first order.
    Vibration,
    /// All four, `S(tf) = 0`.
    Full,
}

/// Options of [`plan`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct DirectOptions {
    /// Intervals of the control grid on `[0, tf]`, 2 to 1000 (default 60).
    pub intervals: usize,
    /// End of the horizon, positive and finite (default 2 s).
    pub tf: f64,
    /// Which sensitivities to zero (default [`Desensitize::Vibration`]).
    pub desensitize: Desensitize,
    /// Relative step in `c` of the central difference for `S` (default `1e-3`).
    pub c_step: f64,
    /// Step in the grid values of the forward-difference Jacobian \[V\] (default `1e-5`).
    pub control_step: f64,
    /// Simpson intervals for `∫ (Γ/c₀)²/2`, even, at least 2 (default 400).
    pub cost_samples: usize,
    /// Largest constraint violation accepted (default `1e-9`).
    pub tolerance: f64,
    /// First penalty `ρ` (default 100).
    pub initial_penalty: f64,
    /// Levenberg–Marquardt iterations per outer iteration (default 60).
    pub inner_iterations: usize,
    /// Outer (multiplier) iterations (default 12).
    pub outer_iterations: usize,
    /// The simulator's integrator (default tsit45 with `rtol = atol = 1e-11`).
    pub integrator: IntegratorOptions,
}

impl Default for DirectOptions {
    fn default() -> Self {
        Self {
            intervals: 60,
            tf: FINAL_TIME,
            desensitize: Desensitize::Vibration,
            c_step: 1e-3,
            control_step: 1e-5,
            cost_samples: 400,
            tolerance: 1e-9,
            initial_penalty: 100.0,
            inner_iterations: 60,
            outer_iterations: 12,
            integrator: IntegratorOptions {
                rtol: 1e-11,
                atol: 1e-11,
                ..IntegratorOptions::default()
            },
        }
    }
}

impl DirectOptions {
    /// Checks the options ([`DirectError::InvalidOption`]): `tf` here, the rest by the generic
    /// method's [`direct::DirectOptions::validate`] (under this type's names: `c_step`,
    /// `integrator`).
    pub fn validate(&self) -> Result<(), DirectError> {
        if !(self.tf.is_finite() && self.tf > 0.0) {
            return Err(DirectError::InvalidOption {
                name: "tf",
                value: self.tf.to_string(),
            });
        }
        generic_options(self).validate().map_err(|e| match e {
            direct::DirectError::InvalidOption { name, value } => DirectError::InvalidOption {
                name: match name {
                    "parameter_step" => "c_step",
                    "simulation" => "integrator",
                    other => other,
                },
                value,
            },
            other => DirectError::Direct(other),
        })
    }
}

/// Failures of [`plan`].
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DirectError {
    /// An option is out of range.
    #[error("invalid option {name} = {value}")]
    InvalidOption {
        /// Its name.
        name: &'static str,
        /// Its value.
        value: String,
    },
    /// The guess has the wrong length or is not finite.
    #[error("invalid guess: {0}")]
    InvalidGuess(String),
    /// A parameter could not be set.
    #[error(transparent)]
    Problem(#[from] ProblemError),
    /// A simulation of the real plant failed.
    #[error(transparent)]
    Simulation(#[from] StickSlipError),
    /// Any other failure of the generic direct method (its solver).
    #[error(transparent)]
    Direct(direct::DirectError),
    /// The constraints were not met; the last iterate is attached.
    #[error(
        "direct plan did not converge: constraint violation {violation:e} after {iterations} iterations"
    )]
    NotConverged {
        /// Largest violation of the active constraints.
        violation: f64,
        /// Levenberg–Marquardt iterations done.
        iterations: usize,
        /// The last iterate.
        last: Box<DirectPlan>,
    },
}

/// A plan of the direct method: a piecewise-linear control on a uniform grid.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct DirectPlan {
    /// End of the horizon \[s\]; `u = 0` after it.
    pub tf: f64,
    /// The control at the grid nodes `t_i = i tf / N` \[V\].
    pub controls: Vec<f64>,
    /// `J` on the real plant at the nominal `c`.
    pub cost: f64,
    /// `x(tf) - x_f` at the nominal `c`.
    pub terminal_error: [f64; 4],
    /// `S(tf) = ∂x(tf)/∂c` of the real plant (central differences).
    pub sensitivity: [f64; 4],
    /// Which sensitivities were constrained.
    pub desensitize: Desensitize,
    /// Largest violation of the active constraints.
    pub violation: f64,
    /// Levenberg–Marquardt iterations.
    pub iterations: usize,
    /// Simulations of the real plant run.
    pub simulations: usize,
}

impl DirectPlan {
    /// The control `u(t)`: linear between the grid nodes, `0` after `tf` (and before 0).
    pub fn control(&self, t: f64) -> f64 {
        let mut u = [0.0];
        direct::interpolate(&self.controls, 1, self.tf, t, &mut u);
        u[0]
    }

    /// The grid nodes, where `u` has kinks.
    pub fn nodes(&self) -> Vec<f64> {
        direct::grid(self.controls.len().saturating_sub(1), self.tf)
    }

    /// Applies the plan to the real plant with stiffness `c`, from 0 to `tf + 5 s`.
    pub fn simulate(&self, c: f64) -> Result<StickSlipSimulation, StickSlipError> {
        stick_slip::apply_plan(c, self.tf, self.nodes(), |t| self.control(t))
    }

    /// Peak residual vibration `max |Γ|/c` over `[tf, tf + 5 s]` on the real plant.
    pub fn peak_residual(&self, c: f64) -> Result<f64, DirectError> {
        let sim = self.simulate(c)?;
        Ok(crate::cases::flexible_link::peak_residual_vibration(
            &sim.trajectory,
            self.tf,
            c,
        ))
    }

    /// The arc structure on `[0, tf]` at the nominal `c`, from the simulator's mode history
    /// (arcs shorter than `min_duration` are dropped).
    pub fn structure(&self, min_duration: f64) -> Result<Vec<PlannedArc>, DirectError> {
        let sim = self.simulate(FlexibleLink::default().c)?;
        let mut arcs = Vec::new();
        let mut start = 0.0;
        let mut mode = sim.initial_mode;
        for s in sim.switches.iter().filter(|s| s.time < self.tf) {
            if s.time - start >= min_duration {
                arcs.push(PlannedArc {
                    mode,
                    t_start: start,
                    t_end: s.time,
                });
            }
            start = s.time;
            mode = s.to;
        }
        arcs.push(PlannedArc {
            mode,
            t_start: start,
            t_end: self.tf,
        });
        // Merge neighbours of the same mode left by dropped arcs.
        let mut merged: Vec<PlannedArc> = Vec::with_capacity(arcs.len());
        for a in arcs {
            match merged.last_mut() {
                Some(last) if last.mode == a.mode => last.t_end = a.t_end,
                _ => merged.push(a),
            }
        }
        Ok(merged)
    }

    /// The time the motor stops for good (start of the final rest), if it does before `tf`.
    pub fn motion_end(&self, min_duration: f64) -> Result<Option<f64>, DirectError> {
        let arcs = self.structure(min_duration)?;
        Ok(arcs
            .last()
            .filter(|a| a.mode == Mode::Stuck)
            .map(|a| a.t_start))
    }
}

/// The generic options of this plan.
fn generic_options(options: &DirectOptions) -> direct::DirectOptions {
    let defaults = direct::DirectOptions::default();
    direct::DirectOptions {
        intervals: options.intervals,
        sensitivity: direct::SensitivityMethod::CentralDifference,
        parameter_step: options.c_step,
        control_step: options.control_step,
        cost_samples: options.cost_samples,
        tolerance: options.tolerance,
        initial_penalty: options.initial_penalty,
        inner_iterations: options.inner_iterations as u64,
        outer_iterations: options.outer_iterations,
        merit_tolerance: defaults.merit_tolerance,
        restoration_steps: defaults.restoration_steps,
        simulation: StickSlipOptions {
            integrator: options.integrator.clone(),
            ..defaults.simulation
        },
        soft_conditions: None,
    }
}

/// `S(tf) = ∂x(tf)/∂c` of the real plant by central differences with the relative step
/// `c_step` (for a plan whose conditions did not need it).
fn central_sensitivity(
    plan: &direct::DirectPlan,
    options: &DirectOptions,
) -> Result<[f64; 4], DirectError> {
    let link = FlexibleLink::default();
    let c0 = link.c;
    let h = options.c_step * c0;
    let simulator = StickSlipOptions {
        integrator: options.integrator.clone(),
        ..Default::default()
    };
    let end = |c: f64| -> Result<Vec<f64>, DirectError> {
        let p = link.parameters_with(&[("c", c)])?;
        let sim = plan
            .apply(&link, &p, &[0.0; 4], plan.tf, &simulator)
            .map_err(StickSlipError::from)?;
        Ok(sim.final_state().iter().copied().collect())
    };
    let (plus, minus) = (end(c0 + h)?, end(c0 - h)?);
    Ok(std::array::from_fn(|k| (plus[k] - minus[k]) / (2.0 * h)))
}

fn convert(plan: direct::DirectPlan, options: &DirectOptions) -> Result<DirectPlan, DirectError> {
    let sensitivity = match plan.sensitivity.first() {
        Some(s) if s.len() == 4 => [s[0], s[1], s[2], s[3]],
        _ => central_sensitivity(&plan, options)?,
    };
    let e = &plan.terminal_error;
    Ok(DirectPlan {
        tf: plan.tf,
        controls: plan.controls.iter().map(|u| u[0]).collect(),
        cost: plan.cost,
        terminal_error: [e[0], e[1], e[2], e[3]],
        sensitivity,
        desensitize: options.desensitize,
        violation: plan.violation,
        iterations: plan.iterations as usize,
        simulations: plan.simulations,
    })
}

/// Plans by direct single shooting on the real plant from the guess `guess(t)` (e.g. the
/// control of an indirect plan). On failure to meet the constraints the last iterate comes back
/// in [`DirectError::NotConverged`].
pub fn plan<G: Fn(f64) -> f64>(
    guess: G,
    options: &DirectOptions,
) -> Result<DirectPlan, DirectError> {
    options.validate()?;
    let link = FlexibleLink::default();
    let c0 = link.c;
    let task = FrictionTask {
        x0: vec![0.0; 4],
        xf: XF.to_vec(),
        tf: options.tf,
        desensitize: vec!["c".into()],
    };
    let conditions = match options.desensitize {
        Desensitize::None => direct::SensitivityConditions::None,
        Desensitize::Vibration => direct::SensitivityConditions::Components(vec![1, 2, 3]),
        Desensitize::Full => direct::SensitivityConditions::Full,
    };
    // The state part of the cost, (Γ/c₀)²/2, as the signed residual Γ/c₀.
    let residuals = direct::StateResiduals {
        count: 1,
        residuals: Arc::new(move |_t, x, out| out[0] = x[2] / c0),
    };
    let generic = generic_options(options);
    match direct::plan_with_residuals(
        &link,
        &task,
        &conditions,
        Some(residuals),
        |t, u| u[0] = guess(t),
        &generic,
    ) {
        Ok(p) => convert(p, options),
        Err(direct::DirectError::NotConverged {
            violation,
            iterations,
            last,
        }) => Err(DirectError::NotConverged {
            violation,
            iterations: iterations as usize,
            last: Box::new(convert(*last, options)?),
        }),
        Err(direct::DirectError::InvalidGuess(g)) => Err(DirectError::InvalidGuess(g)),
        Err(direct::DirectError::InvalidOption { name, value }) => {
            Err(DirectError::InvalidOption { name, value })
        }
        Err(direct::DirectError::Simulation(h)) => Err(DirectError::Simulation(h.into())),
        Err(other) => Err(DirectError::Direct(other)),
    }
}
