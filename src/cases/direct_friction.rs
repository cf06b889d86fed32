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
//! An augmented Lagrangian: the outer loop updates the multiplier estimates `μ ← μ + ρ g` (and
//! raises the penalty `ρ` while `|g|` stays large); the inner loop minimises
//! `‖[√ρ (g + μ/ρ); R u; √w Γ/c₀]‖²` (`RᵀR` the mass matrix, `w` Simpson's weights) by
//! Levenberg–Marquardt, with the Jacobian by forward differences in the grid values, one column
//! per grid node, in parallel. The iteration stops when the largest constraint violation is below
//! [`DirectOptions::tolerance`].

use crate::cases::exact_friction::PlannedArc;
use crate::cases::flexible_link::{FINAL_TIME, FlexibleLink};
use crate::cases::stick_slip::{self, Mode, StickSlipError, StickSlipOptions, StickSlipSimulation};
use crate::error::ProblemError;
use crate::integrate::IntegratorOptions;
use nalgebra::{DMatrix, DVector};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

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

impl Desensitize {
    /// The constrained entries of `[x(tf) - x_f, S(tf)]` (8 entries).
    fn active(self) -> [bool; 8] {
        match self {
            Desensitize::None => [true, true, true, true, false, false, false, false],
            Desensitize::Vibration => [true, true, true, true, false, true, true, true],
            Desensitize::Full => [true; 8],
        }
    }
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
    /// Step in the grid values of the forward-difference Jacobian [V] (default `1e-5`).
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
    /// Checks the options ([`DirectError::InvalidOption`]).
    pub fn validate(&self) -> Result<(), DirectError> {
        let bad =
            |name: &'static str, value: String| Err(DirectError::InvalidOption { name, value });
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if !(2..=1000).contains(&self.intervals) {
            return bad("intervals", self.intervals.to_string());
        }
        if !positive(self.tf) {
            return bad("tf", self.tf.to_string());
        }
        if !(positive(self.c_step) && self.c_step < 0.5) {
            return bad("c_step", self.c_step.to_string());
        }
        if !positive(self.control_step) {
            return bad("control_step", self.control_step.to_string());
        }
        if self.cost_samples < 2 || self.cost_samples % 2 == 1 || self.cost_samples > 100_000 {
            return bad("cost_samples", self.cost_samples.to_string());
        }
        if !positive(self.tolerance) {
            return bad("tolerance", self.tolerance.to_string());
        }
        if !positive(self.initial_penalty) {
            return bad("initial_penalty", self.initial_penalty.to_string());
        }
        if self.inner_iterations == 0 || self.outer_iterations == 0 {
            return bad(
                "inner_iterations/outer_iterations",
                format!("{}/{}", self.inner_iterations, self.outer_iterations),
            );
        }
        self.integrator
            .validate()
            .map_err(|e| DirectError::InvalidOption {
                name: "integrator",
                value: e.to_string(),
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
    /// End of the horizon [s]; `u = 0` after it.
    pub tf: f64,
    /// The control at the grid nodes `t_i = i tf / N` [V].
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
        interpolate(&self.controls, self.tf, t)
    }

    /// The grid nodes, where `u` has kinks.
    pub fn nodes(&self) -> Vec<f64> {
        grid(self.controls.len().saturating_sub(1), self.tf)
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

fn grid(intervals: usize, tf: f64) -> Vec<f64> {
    (0..=intervals)
        .map(|i| tf * i as f64 / intervals as f64)
        .collect()
}

fn interpolate(values: &[f64], tf: f64, t: f64) -> f64 {
    let n = values.len().saturating_sub(1);
    if n == 0 || !(0.0..=tf).contains(&t) {
        return 0.0;
    }
    let x = (t / tf * n as f64).clamp(0.0, n as f64);
    let i = (x.floor() as usize).min(n - 1);
    let s = x - i as f64;
    values[i] * (1.0 - s) + values[i + 1] * s
}

/// What one evaluation of a control gives: the 8 terminal quantities and the `Γ` samples.
struct Outputs {
    terminal: DVector<f64>,
    gamma: DVector<f64>,
}

struct Evaluator<'a> {
    options: &'a DirectOptions,
    c0: f64,
    parameters: [Vec<f64>; 3],
    simulator: StickSlipOptions,
}

impl<'a> Evaluator<'a> {
    fn new(options: &'a DirectOptions) -> Result<Self, DirectError> {
        let link = FlexibleLink::default();
        let c0 = link.c;
        let h = options.c_step * c0;
        let parameters = [
            link.parameters_with(&[("c", c0)])?,
            link.parameters_with(&[("c", c0 + h)])?,
            link.parameters_with(&[("c", c0 - h)])?,
        ];
        let simulator = StickSlipOptions {
            integrator: options.integrator.clone(),
            breakpoints: grid(options.intervals, options.tf),
            ..Default::default()
        };
        Ok(Self {
            options,
            c0,
            parameters,
            simulator,
        })
    }

    fn final_state(&self, u: &[f64], which: usize) -> Result<StickSlipSimulation, DirectError> {
        let tf = self.options.tf;
        Ok(stick_slip::simulate(
            &self.parameters[which],
            &[0.0; 4],
            0.0,
            tf,
            |t| interpolate(u, tf, t),
            &self.simulator,
        )?)
    }

    fn outputs(&self, u: &[f64]) -> Result<Outputs, DirectError> {
        let tf = self.options.tf;
        let nominal = self.final_state(u, 0)?;
        let plus = self.final_state(u, 1)?.final_state();
        let minus = self.final_state(u, 2)?.final_state();
        let x = nominal.final_state();
        let h = self.options.c_step * self.c0;
        let mut terminal = DVector::zeros(8);
        for k in 0..4 {
            terminal[k] = x[k] - XF[k];
            terminal[4 + k] = (plus[k] - minus[k]) / (2.0 * h);
        }
        let m = self.options.cost_samples;
        let gamma = DVector::from_fn(m + 1, |j, _| {
            nominal.trajectory.state(tf * j as f64 / m as f64)[2]
        });
        Ok(Outputs { terminal, gamma })
    }
}

/// Simpson weights on `m` (even) intervals of `[0, tf]`.
fn simpson(m: usize, tf: f64) -> DVector<f64> {
    let h = tf / m as f64;
    DVector::from_fn(m + 1, |j, _| {
        h / 3.0
            * if j == 0 || j == m {
                1.0
            } else if j % 2 == 1 {
                4.0
            } else {
                2.0
            }
    })
}

/// The mass matrix of `∫ u² dt` for the hat functions of a uniform grid.
fn mass_matrix(intervals: usize, tf: f64) -> DMatrix<f64> {
    let h = tf / intervals as f64;
    let mut m = DMatrix::zeros(intervals + 1, intervals + 1);
    for i in 0..intervals {
        m[(i, i)] += h / 3.0;
        m[(i + 1, i + 1)] += h / 3.0;
        m[(i, i + 1)] += h / 6.0;
        m[(i + 1, i)] += h / 6.0;
    }
    m
}

/// Plans by direct single shooting on the real plant from the guess `guess(t)` (e.g. the
/// control of an indirect plan). On failure to meet the constraints the last iterate comes back
/// in [`DirectError::NotConverged`].
pub fn plan<G: Fn(f64) -> f64>(
    guess: G,
    options: &DirectOptions,
) -> Result<DirectPlan, DirectError> {
    options.validate()?;
    let n = options.intervals;
    let mut u: Vec<f64> = grid(n, options.tf).into_iter().map(&guess).collect();
    if let Some(i) = u.iter().position(|v| !v.is_finite()) {
        return Err(DirectError::InvalidGuess(format!(
            "u({}) = {} is not finite",
            options.tf * i as f64 / n as f64,
            u[i]
        )));
    }
    let evaluator = Evaluator::new(options)?;
    let active = options.desensitize.active();
    let m = options.cost_samples;
    let c0 = evaluator.c0;
    let weights = simpson(m, options.tf);
    let root_w = weights.map(|w| w.sqrt() / c0);
    let mass = mass_matrix(n, options.tf);
    let r_mass = match mass.clone().cholesky() {
        Some(ch) => ch.l().transpose(),
        None => {
            return Err(DirectError::InvalidOption {
                name: "intervals",
                value: n.to_string(),
            });
        }
    };
    let rows = 8 + (n + 1) + (m + 1);
    let residual = |out: &Outputs, u: &[f64], rho: f64, mu: &DVector<f64>| {
        let mut r = DVector::zeros(rows);
        for k in (0..8).filter(|&k| active[k]) {
            r[k] = rho.sqrt() * (out.terminal[k] + mu[k] / rho);
        }
        let ru = &r_mass * DVector::from_column_slice(u);
        r.rows_mut(8, n + 1).copy_from(&ru);
        for j in 0..=m {
            r[9 + n + j] = root_w[j] * out.gamma[j];
        }
        r
    };
    let violation = |out: &Outputs| {
        (0..8)
            .filter(|&k| active[k])
            .map(|k| out.terminal[k].abs())
            .fold(0.0, f64::max)
    };
    let finish = |u: &[f64], out: &Outputs, iterations: usize, simulations: usize| {
        let ju: f64 = (0..n)
            .map(|i| {
                (u[i] * u[i] + u[i] * u[i + 1] + u[i + 1] * u[i + 1]) * options.tf / n as f64 / 6.0
            })
            .sum();
        let jg: f64 = (0..=m)
            .map(|j| 0.5 * weights[j] * (out.gamma[j] / c0).powi(2))
            .sum();
        let t = &out.terminal;
        DirectPlan {
            tf: options.tf,
            controls: u.to_vec(),
            cost: ju + jg,
            terminal_error: [t[0], t[1], t[2], t[3]],
            sensitivity: [t[4], t[5], t[6], t[7]],
            desensitize: options.desensitize,
            violation: violation(out),
            iterations,
            simulations,
        }
    };

    let mut out = evaluator.outputs(&u)?;
    let mut simulations = 3;
    let mut iterations = 0;
    let mut rho = options.initial_penalty;
    let mut mu = DVector::zeros(8);
    let delta = options.control_step;
    let mut previous = f64::INFINITY;
    for _outer in 0..options.outer_iterations {
        let mut r = residual(&out, &u, rho, &mu);
        let mut nu = 1e-3;
        for _inner in 0..options.inner_iterations {
            iterations += 1;
            let columns: Result<Vec<DVector<f64>>, DirectError> = (0..=n)
                .into_par_iter()
                .map(|i| {
                    let mut up = u.clone();
                    up[i] += delta;
                    let o = evaluator.outputs(&up)?;
                    let mut col = DVector::zeros(8 + m + 1);
                    for k in 0..8 {
                        col[k] = (o.terminal[k] - out.terminal[k]) / delta;
                    }
                    for j in 0..=m {
                        col[8 + j] = (o.gamma[j] - out.gamma[j]) / delta;
                    }
                    Ok(col)
                })
                .collect();
            let columns = columns?;
            simulations += 3 * (n + 1);
            let mut jac = DMatrix::zeros(rows, n + 1);
            for (i, col) in columns.iter().enumerate() {
                for k in (0..8).filter(|&k| active[k]) {
                    jac[(k, i)] = rho.sqrt() * col[k];
                }
                for j in 0..=m {
                    jac[(9 + n + j, i)] = root_w[j] * col[8 + j];
                }
            }
            jac.view_mut((8, 0), (n + 1, n + 1)).copy_from(&r_mass);
            let normal = jac.transpose() * &jac;
            let gradient = jac.transpose() * &r;
            let f0 = r.norm_squared();
            let mut improved = None;
            for _ in 0..20 {
                let mut a = normal.clone();
                for i in 0..=n {
                    a[(i, i)] += nu * (1.0 + normal[(i, i)]);
                }
                let Some(step) = a.lu().solve(&(-&gradient)) else {
                    nu *= 4.0;
                    continue;
                };
                let trial: Vec<f64> = u.iter().zip(step.iter()).map(|(x, d)| x + d).collect();
                let trial_out = evaluator.outputs(&trial)?;
                simulations += 3;
                let rt = residual(&trial_out, &trial, rho, &mu);
                if rt.norm_squared() < f0 {
                    nu = (nu / 3.0).max(1e-12);
                    improved = Some((trial, trial_out, rt));
                    break;
                }
                nu *= 4.0;
            }
            let Some((trial, trial_out, rt)) = improved else {
                break;
            };
            let decrease = f0 - rt.norm_squared();
            u = trial;
            out = trial_out;
            r = rt;
            if decrease < 1e-13 * f0 {
                break;
            }
        }
        let v = violation(&out);
        if v <= options.tolerance {
            return Ok(finish(&u, &out, iterations, simulations));
        }
        for k in (0..8).filter(|&k| active[k]) {
            mu[k] += rho * out.terminal[k];
        }
        // Raise the penalty when the violation did not fall by 4.
        if v > 0.25 * previous && rho < 1e12 {
            rho *= 10.0;
        }
        previous = v;
    }
    let last = finish(&u, &out, iterations, simulations);
    Err(DirectError::NotConverged {
        violation: last.violation,
        iterations,
        last: Box::new(last),
    })
}
