//! Smoothed-friction plans of test case II at small `ε`, by continuation in `ln ε`.
//!
//! The flexible link of [`crate::cases::flexible_link`] with a smoothed Coulomb friction
//! `μr σ(θm')`, `σ = tanh(θm'/ε)` or `θm'/√(θm'² + ε²)`, is easy to plan for `ε ≳ 1` and hopeless
//! from the default guess for `ε ≤ 0.1`. [`eps_continuation`] gets there as follows:
//!
//! 1. solve at `start_eps` (default 10, friction almost viscous) from the default guess; for a
//!    robust chain, ramp the sensitivity constraint in there with
//!    [`crate::robust::ramp_from_nominal`];
//! 2. decrease `ε` geometrically, with an adaptive step in `ln ε` (grown after easy solves,
//!    shrunk after failures), warm starting every solve from the secant predictor through the last
//!    two plans (linear in `ln ε`): the [`crate::continuation::Driver`] in the chart `ln ε`;
//! 3. before every solve, place the shooting nodes for the new `ε` from the predictor
//!    ([`adaptive_nodes`]), and solve by undamped Newton with tight integration tolerances.
//!
//! # Why: stiffness where the motor is near rest
//!
//! Linearising the motor equation, a perturbation of `θm'` decays at the *friction rate*
//! `r(θm') = (k μr / (Jm n)) σ'(θm')` ([`friction_rate`]); for tanh, `r(0) = 15/ε` s⁻¹ (1500 s⁻¹
//! at `ε = 0.01`). Where `|θm'| ≫ ε` the rate vanishes, but where the motor is near rest it
//! dominates every other rate of the plant (viscous `v/Jm = 5`, link `≈ 6.6` rad/s). The
//! Hamiltonian system carries the pair `±r`: the costate `λ_θm'` grows at `r` where the state
//! decays. A shooting interval of length `h` inside a near-rest arc therefore has a transition
//! matrix of size `e^{r h}`, `e^{75}` for `h = 0.05 s` at `ε = 0.01`: Newton cannot work with it.
//! The plans of this problem have long near-rest arcs (about 0.44 s at the start and 0.34 s at
//! the end, see below), so uniform nodes fail. [`adaptive_nodes`] equidistributes
//! `r_base + r(θm'(t))` with `θm'` from the predictor, at most `interval_budget` (default 4) per
//! interval, with `r_base` such that there are never fewer than `base_intervals` (default 40).
//! At `ε = 0.1, 0.03, 0.01` this gives about 70, 140 and 330 intervals, most of them in the
//! near-rest arcs. An explicit integrator (tsit45) is the right one: the growing mode needs the
//! step an accuracy bound gives anyway, so an implicit method buys nothing.
//!
//! # Why undamped Newton and tight tolerances: a soft mode
//!
//! As `ε → 0` the smoothed problem tends to the exact-friction one, in which a motion arc between
//! two rests can be shifted in time at no cost (the plant is time invariant and rest is free).
//! The smoothed Jacobian inherits a near-null direction, the time shift of the moving arc: at
//! `ε = 0.03` its smallest singular value is `1.7e-8`, the next `7e-5`. Integration noise in the
//! residual is amplified along it, so (a) the integration tolerance is `1e-12` (with `1e-10` the
//! residual stalls near `1e-9`), and (b) the error-oriented damping of [`crate::nonlinear`] keeps
//! rejecting the noisy full steps and crawls (30 damped iterations where undamped Newton takes
//! 8–12). A failed step is simply retried with a smaller `ε` step, which is the globalisation.
//!
//! # What the plans look like (tanh)
//!
//! | ε | nominal J | shooting intervals |
//! |---|---|---|
//! | 10 | 0.040464 | 40 |
//! | 1 | 0.222166 | 45 |
//! | 0.1 | 0.3433365 | 70 |
//! | 0.03 | 0.3458140 | 139 |
//! | 0.01 | 0.3463551 | 334 |
//!
//! The nominal plans for `ε ≤ 0.1` are *rest – move – rest*: `|θm'| ≤ ε` on `[0, 0.444]` and
//! `[1.661, 2]` (the arc converges as `ε → 0`), one forward motion in between with a peak speed of
//! 1.50 rad/s and `u` from 0.99 V down to 0. In the near-rest arcs the motor creeps forward at
//! `θm' ≈ 0.9 ε²` (so `|θm'|/ε ≈ 0.9 ε`) under `u ≈ 0.46 ε`, i.e. inside the smoothed "stiction
//! band": the smoothed plan approximates the exact-friction plan that rests, with the rest split
//! between both ends. `J` increases monotonically as `ε` decreases (the friction torque
//! `μr σ(θm')` at a given forward speed grows as `ε` shrinks) and converges like `O(ε)`.
//!
//! # Robust plans: folds near ε ≈ 0.7–0.85
//!
//! The robust plans (desensitized w.r.t. `c`) take the same chain after a σ-ramp at
//! `robust_start_eps`, but do not reach `ε ≤ 0.1`: every branch found folds.
//!
//! * Starting at ε = 3 (the default: σ-ramp J = 0.177134), the chain gives J = 0.223159 at
//!   ε = 2 and 0.375775 at ε = 1, and stalls at ε ≈ 0.698 (J = 0.4960): Newton fails with
//!   residuals ≈ 0.6 for any smaller step, a fold of the branch. The plan there reverses twice
//!   near the end (backward motion on about [1.47, 1.56] s, `u` down to -2.7 V).
//! * Starting at ε = 10 (σ-ramp J = 0.132565) the chain lands on another, costlier branch
//!   (J = 0.35228 at ε = 3, against 0.17713 for the σ-ramp at ε = 3), which folds near
//!   ε ≈ 0.846 (J = 0.4308).
//! * The σ-ramp at ε = 0.1 from the nominal plan stalls at σ ≈ 0.87.
//!
//! Passing these folds needs pseudo-arclength continuation (in ε or σ), which this module does
//! not do; [`SmoothedError::Stalled`] returns the last good plan.
//!
//! ```no_run
//! use desens::cases::smoothed_friction::{SmoothedOptions, SmoothingModel, eps_continuation};
//!
//! let plans = eps_continuation(false, SmoothingModel::Tanh, &[0.1, 0.03, 0.01],
//!     &SmoothedOptions::default())?;
//! for p in &plans {
//!     assert!(p.solution.boundary_residual <= 1e-8);
//!     println!("ε = {}: J = {:.7}", p.eps, p.cost());
//! }
//! # Ok::<(), desens::cases::smoothed_friction::SmoothedError>(())
//! ```

use crate::cases::flexible_link::{self, FlexibleLink, Friction};
use crate::continuation::{
    Attempt, Driver, DriverSettings, Homotopy, Predictor, StepFailure, StepRule, Stop, secant,
};
use crate::error::{Error, ProblemError};
use crate::integrate::IntegratorOptions;
use crate::nonlinear::NonlinearOptions;
use crate::problem::Problem;
use crate::robust::{RobustOptions, ramp_from_nominal};
use crate::shooting::{Guess, MultipleShooting, Nodes, ShootingOptions};
use crate::solution::{Solution, SolveCounters};
use num_dual::Dual64;

/// Which smoothing of `sign(θm')` the plans use.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum SmoothingModel {
    /// `tanh(θm'/ε)` ([`Friction::Tanh`]).
    Tanh,
    /// `θm'/√(θm'² + ε²)` ([`Friction::Sqrt`]).
    Sqrt,
}

impl SmoothingModel {
    /// The friction characteristic of this model at the scale `eps`.
    pub fn friction(self, eps: f64) -> Friction {
        match self {
            SmoothingModel::Tanh => Friction::Tanh { eps },
            SmoothingModel::Sqrt => Friction::Sqrt { eps },
        }
    }
}

/// Options of [`eps_continuation`]; the defaults are the recipe of the module docs.
#[derive(Clone, Debug)]
pub struct SmoothedOptions {
    /// The smoothing scale `ε₀` [rad/s] at which the chain starts from the default guess
    /// (default 10: the friction is then almost viscous and the problem easy).
    pub start_eps: f64,
    /// The `ε` at which a robust chain starts: nominal solve, then the σ-ramp of `S(tf)`
    /// (default 3, see the module docs for why not 10).
    pub robust_start_eps: f64,
    /// Uniform shooting intervals the mesh never goes below (default 40, i.e. 0.05 s).
    pub base_intervals: usize,
    /// Growth exponent allowed per shooting interval: `∫ r dt` over one interval, `r` the
    /// friction rate of [`friction_rate`] (default 4, a growth of `e⁴ ≈ 55`).
    pub interval_budget: f64,
    /// Upper bound on the number of shooting intervals (default 500).
    pub max_intervals: usize,
    /// Integrator (default tsit45, `rtol = atol = 1e-12`).
    pub integrator: IntegratorOptions,
    /// Newton options (default: undamped Newton, at most 20 iterations, tolerance `1e-9` on the
    /// max-norm of the whole shooting residual).
    pub nonlinear: NonlinearOptions,
    /// Newton options of a robust chain (default: error-oriented damped Newton, at most 50
    /// iterations, tolerance `1e-9`).
    pub robust_nonlinear: NonlinearOptions,
    /// First step in `ln ε` (default 0.5).
    pub initial_log_step: f64,
    /// Smallest step in `ln ε` before giving up (default 1e-3).
    pub min_log_step: f64,
    /// Largest step in `ln ε` (default 1.5).
    pub max_log_step: f64,
    /// Step growth after an easy step (default 1.6).
    pub growth: f64,
    /// Step reduction after a failed step (default 0.4).
    pub shrink: f64,
    /// A step with at most this many Newton iterations is easy (default 8).
    pub easy_iterations: u64,
    /// Bound on the number of attempted `ε` steps over the whole chain (default 200).
    pub max_steps: usize,
    /// The σ-ramp of `S(tf)` at `start_eps` of a robust chain (default: the driver's defaults).
    pub robust_ramp: RobustOptions,
    /// Leave `S_θm(tf)` free in a robust chain, so that only the residual vibration
    /// (`S_θm'`, `S_Γ`, `S_Γ'`) is desensitized, as in
    /// [`crate::cases::exact_friction::robust_vibration`] (default false: `S(tf) = 0`).
    pub free_final_position: bool,
}

impl Default for SmoothedOptions {
    fn default() -> Self {
        Self {
            start_eps: 10.0,
            robust_start_eps: 3.0,
            base_intervals: 40,
            interval_budget: 4.0,
            max_intervals: 500,
            integrator: IntegratorOptions {
                rtol: 1e-12,
                atol: 1e-12,
                ..Default::default()
            },
            nonlinear: NonlinearOptions {
                tolerance: 1e-9,
                max_iterations: 20,
                line_search: false,
                ..Default::default()
            },
            robust_nonlinear: NonlinearOptions {
                tolerance: 1e-9,
                ..Default::default()
            },
            initial_log_step: 0.5,
            min_log_step: 1e-3,
            max_log_step: 1.5,
            growth: 1.6,
            shrink: 0.4,
            easy_iterations: 8,
            max_steps: 200,
            robust_ramp: RobustOptions::default(),
            free_final_position: false,
        }
    }
}

impl SmoothedOptions {
    /// Checks the options of the `ε` chain (the integrator and Newton options are checked by
    /// the shooting solver).
    pub fn validate(&self) -> Result<(), SmoothedError> {
        let bad = |name, value: f64, reason| {
            Err(SmoothedError::InvalidInput {
                name,
                value,
                reason,
            })
        };
        if !(self.start_eps.is_finite() && self.start_eps > 0.0) {
            return bad("start_eps", self.start_eps, "must be finite and positive");
        }
        if !(self.robust_start_eps.is_finite() && self.robust_start_eps > 0.0) {
            return bad(
                "robust_start_eps",
                self.robust_start_eps,
                "must be finite and positive",
            );
        }
        if self.base_intervals == 0 || self.max_intervals < self.base_intervals {
            return bad(
                "base_intervals",
                self.base_intervals as f64,
                "need 1 <= base_intervals <= max_intervals",
            );
        }
        if !(self.interval_budget.is_finite() && self.interval_budget > 0.0) {
            return bad(
                "interval_budget",
                self.interval_budget,
                "must be finite and positive",
            );
        }
        if !(self.min_log_step > 0.0
            && self.initial_log_step >= self.min_log_step
            && self.max_log_step >= self.initial_log_step
            && self.max_log_step.is_finite())
        {
            return bad(
                "initial_log_step",
                self.initial_log_step,
                "need 0 < min_log_step <= initial_log_step <= max_log_step < inf",
            );
        }
        if !(self.growth >= 1.0 && self.growth.is_finite()) {
            return bad("growth", self.growth, "must be finite and at least 1");
        }
        if !(self.shrink > 0.0 && self.shrink < 1.0) {
            return bad("shrink", self.shrink, "must lie in (0, 1)");
        }
        if self.max_steps == 0 {
            return bad("max_steps", 0.0, "must be positive");
        }
        Ok(())
    }
}

/// One accepted step of the `ε`-continuation.
#[derive(Clone, Debug, PartialEq)]
pub struct EpsStep {
    /// `ε` reached.
    pub eps: f64,
    /// Newton iterations it took.
    pub iterations: u64,
    /// Shooting intervals used.
    pub intervals: usize,
    /// Max-norm of the shooting residual there.
    pub residual_norm: f64,
}

/// A converged smoothed-friction plan at one `ε`.
#[derive(Clone, Debug)]
pub struct SmoothedPlan {
    /// The smoothing scale `ε` [rad/s].
    pub eps: f64,
    /// The friction model, `model.friction(eps)`.
    pub friction: Friction,
    /// The converged solution (nominal, or desensitized w.r.t. `c`).
    pub solution: Solution,
    /// The problem it solves.
    pub problem: Problem<FlexibleLink>,
    /// The shooting nodes it was solved on.
    pub nodes: Vec<f64>,
    /// Newton iterations of the final solve at this `ε` (for the start of a robust chain, of
    /// the last σ step).
    pub iterations: u64,
    /// The accepted `ε` steps since the previous plan returned (or since the start).
    pub path: Vec<EpsStep>,
    /// Work of the whole chain up to and including this plan, failed attempts included.
    pub counters: SolveCounters,
}

impl SmoothedPlan {
    /// The cost `J`.
    pub fn cost(&self) -> f64 {
        self.solution.cost
    }

    /// The optimal control `u*(t)` \[V\].
    pub fn control(&self, t: f64) -> Result<f64, crate::pmp::PmpError> {
        Ok(self.solution.control(&self.problem, t)?[0])
    }
}

/// Errors of [`eps_continuation`].
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SmoothedError {
    /// A target or an option is out of range.
    #[error("invalid smoothed-friction input {name} = {value}: {reason}")]
    InvalidInput {
        /// What is wrong.
        name: &'static str,
        /// Its value.
        value: f64,
        /// Why.
        reason: &'static str,
    },
    /// Building a problem failed.
    #[error(transparent)]
    Problem(#[from] ProblemError),
    /// The start of the chain (nominal solve, or nominal solve and σ-ramp) failed.
    #[error("start of the chain at ε = {eps} failed: {source}")]
    Start {
        /// The start `ε`.
        eps: f64,
        /// The underlying error (a failed ramp carries its last good solution).
        #[source]
        source: Box<Error>,
    },
    /// A step in `ε` failed with the step at its minimum. Carries the last converged plan and the
    /// plans at the targets already reached.
    #[error(
        "ε-continuation stalled at ε = {}, toward {target} (step in ln ε {step:e} < minimum); last failure: {last_failure}",
        last_good.eps
    )]
    Stalled {
        /// The target `ε` being approached.
        target: f64,
        /// The step in `ln ε` that failed.
        step: f64,
        /// Why the last attempt failed.
        last_failure: StepFailure,
        /// The last converged plan.
        last_good: Box<SmoothedPlan>,
        /// The plans at the targets already reached.
        reached: Vec<SmoothedPlan>,
    },
    /// `max_steps` attempts were used up. Carries the last converged plan and the plans at the
    /// targets already reached.
    #[error("ε-continuation used its {max_steps} steps and stopped at ε = {}", last_good.eps)]
    TooManySteps {
        /// The limit.
        max_steps: usize,
        /// The last converged plan.
        last_good: Box<SmoothedPlan>,
        /// The plans at the targets already reached.
        reached: Vec<SmoothedPlan>,
    },
}

impl SmoothedError {
    /// The last converged plan, when the chain got past its start.
    pub fn last_good(&self) -> Option<&SmoothedPlan> {
        match self {
            SmoothedError::Stalled { last_good, .. }
            | SmoothedError::TooManySteps { last_good, .. } => Some(last_good),
            _ => None,
        }
    }

    /// The plans at the targets reached before the failure (empty when none was).
    pub fn reached(&self) -> &[SmoothedPlan] {
        match self {
            SmoothedError::Stalled { reached, .. }
            | SmoothedError::TooManySteps { reached, .. } => reached,
            _ => &[],
        }
    }
}

/// The friction rate `r(w) = (k μr / (Jm n)) |σ'(w)|` [1/s] of `link` at the motor velocity `w`:
/// the rate at which the friction term damps a perturbation of `θm'` (and the costate `λ_θm'`
/// amplifies one). For tanh, `r(0) = 15/ε` with the nominal parameters.
pub fn friction_rate(link: &FlexibleLink, w: f64) -> f64 {
    let slope = link.friction.sigma(Dual64::new(w, 1.0)).eps;
    (link.k * link.mu_r / (link.jm * link.n) * slope).abs()
}

/// Shooting nodes on the horizon of `problem` that equidistribute `r_base + r(θm'(t))`
/// ([`friction_rate`] of the problem's plant, `θm'` from `guess`), with
/// `r_base = budget · base_intervals / (tf - t0)`: `⌈∫ (r_base + r) dt / budget⌉` intervals,
/// clamped to `[base_intervals, max_intervals]` (the budget per interval is exceeded when the
/// upper clamp bites). The integral is evaluated by the trapezoidal rule on 8000 points.
pub fn adaptive_nodes(
    problem: &Problem<FlexibleLink>,
    guess: &Guess,
    base_intervals: usize,
    budget: f64,
    max_intervals: usize,
) -> Vec<f64> {
    const FINE: usize = 8000;
    let (t0, tf) = (problem.t0(), problem.tf());
    let link = problem.plant();
    let base_intervals = base_intervals.max(1);
    let base = budget * base_intervals as f64 / (tf - t0);
    let h = (tf - t0) / FINE as f64;
    let rate = |t: f64| {
        let w = guess.at(problem, t)[1];
        let r = friction_rate(link, w);
        base + if r.is_finite() { r } else { 0.0 }
    };
    let mut cumulative = Vec::with_capacity(FINE + 1);
    cumulative.push(0.0);
    let mut previous = rate(t0);
    for i in 1..=FINE {
        let r = rate(t0 + h * i as f64);
        let last = cumulative[i - 1];
        cumulative.push(last + 0.5 * h * (previous + r));
        previous = r;
    }
    let total = cumulative[FINE];
    let k =
        ((total / budget).ceil() as usize).clamp(base_intervals, max_intervals.max(base_intervals));
    let mut nodes = Vec::with_capacity(k + 1);
    nodes.push(t0);
    let mut j = 0;
    for i in 1..k {
        let target = total * i as f64 / k as f64;
        while j + 1 < FINE && cumulative[j + 1] < target {
            j += 1;
        }
        let width = cumulative[j + 1] - cumulative[j];
        let frac = if width > 0.0 {
            ((target - cumulative[j]) / width).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let t = t0 + h * (j as f64 + frac);
        if t > nodes[nodes.len() - 1] && t < tf {
            nodes.push(t);
        }
    }
    nodes.push(tf);
    nodes
}

fn solver_on(
    nodes: &[f64],
    robust: bool,
    options: &SmoothedOptions,
) -> Result<MultipleShooting, crate::error::ShootingError> {
    MultipleShooting::new(ShootingOptions {
        nodes: Nodes::Times(nodes.to_vec()),
        integrator: options.integrator.clone(),
        nonlinear: if robust {
            options.robust_nonlinear.clone()
        } else {
            options.nonlinear.clone()
        },
        ..Default::default()
    })
}

/// One solve at `eps` from `guess`, on nodes adapted to the guess.
/// The problem of one step of a chain, with the chain's sensitivity conditions.
fn chain_problem(
    robust: bool,
    friction: Friction,
    options: &SmoothedOptions,
) -> Result<Problem<FlexibleLink>, crate::error::ProblemError> {
    let mut problem = flexible_link::problem(robust, friction)?;
    if robust && options.free_final_position {
        use crate::problem::Boundary;
        problem.set_sensitivity_conditions(&[
            Boundary::Free,
            Boundary::Fixed(0.0),
            Boundary::Fixed(0.0),
            Boundary::Fixed(0.0),
        ])?;
    }
    Ok(problem)
}

fn solve_at(
    robust: bool,
    model: SmoothingModel,
    eps: f64,
    guess: &Guess,
    options: &SmoothedOptions,
) -> Result<(Problem<FlexibleLink>, Vec<f64>, Solution), Error> {
    let problem = chain_problem(robust, model.friction(eps), options)?;
    let nodes = adaptive_nodes(
        &problem,
        guess,
        options.base_intervals,
        options.interval_budget,
        options.max_intervals,
    );
    let solver = solver_on(&nodes, robust, options)?;
    let solution = solver.solve(&problem, guess)?;
    Ok((problem, nodes, solution))
}

/// The plan at `start_eps`: nominal from the default guess, then for a robust chain the σ-ramp.
fn start(
    robust: bool,
    model: SmoothingModel,
    options: &SmoothedOptions,
) -> Result<SmoothedPlan, SmoothedError> {
    let eps = if robust {
        options.robust_start_eps
    } else {
        options.start_eps
    };
    let fail = |e: Error| SmoothedError::Start {
        eps,
        source: Box::new(e),
    };
    let nominal = flexible_link::problem(false, model.friction(eps))?;
    let nodes = adaptive_nodes(
        &nominal,
        &Guess::Default,
        options.base_intervals,
        options.interval_budget,
        options.max_intervals,
    );
    let solver = solver_on(&nodes, robust, options).map_err(|e| fail(e.into()))?;
    let solution = solver
        .solve(&nominal, &Guess::Default)
        .map_err(|e| fail(e.into()))?;
    if !solution.converged() {
        return Err(fail(Error::NotConverged {
            stage: "nominal solve at start_eps",
            termination: solution.termination,
            residual_norm: solution.residual_norm,
            last: Box::new(solution),
        }));
    }
    let friction = model.friction(eps);
    if !robust {
        return Ok(SmoothedPlan {
            eps,
            friction,
            iterations: solution.counters.newton_iterations,
            counters: solution.counters,
            solution,
            problem: nominal,
            nodes,
            path: Vec::new(),
        });
    }
    let problem = chain_problem(true, friction, options)?;
    let plan =
        ramp_from_nominal(&problem, solution, &solver, &options.robust_ramp).map_err(fail)?;
    Ok(SmoothedPlan {
        eps,
        friction,
        iterations: plan.path.last().map_or(0, |r| r.iterations),
        counters: plan.counters,
        solution: plan.robust,
        problem,
        nodes,
        path: Vec::new(),
    })
}

/// Computes the smoothed-friction plans of test case II (nominal, or desensitized w.r.t. the
/// stiffness `c` when `robust`) at every `ε` of `targets`, by continuation in `ln ε` from
/// `options.start_eps` (`options.robust_start_eps` when `robust`) as described in the module
/// docs. `targets` must be finite, positive, strictly decreasing and at most the start `ε`; one plan per target is returned, in the same
/// order, each converged (`‖R‖∞ ≤ options.nonlinear.tolerance`, so its boundary residual is at
/// most that too).
///
/// # Errors
///
/// [`SmoothedError::InvalidInput`] for bad targets or options, [`SmoothedError::Start`] when the
/// solve at the start `ε` fails, and [`SmoothedError::Stalled`] / [`SmoothedError::TooManySteps`]
/// (with the last good plan and the plans already reached) when the continuation gets stuck.
pub fn eps_continuation(
    robust: bool,
    model: SmoothingModel,
    targets: &[f64],
    options: &SmoothedOptions,
) -> Result<Vec<SmoothedPlan>, SmoothedError> {
    options.validate()?;
    let mut last = if robust {
        options.robust_start_eps
    } else {
        options.start_eps
    };
    for (i, &t) in targets.iter().enumerate() {
        let ok = t.is_finite() && t > 0.0 && if i == 0 { t <= last } else { t < last };
        if !ok {
            return Err(SmoothedError::InvalidInput {
                name: "target eps",
                value: t,
                reason: "targets must be finite, positive, strictly decreasing and at most the start eps",
            });
        }
        last = t;
    }
    let current = start(robust, model, options)?;
    let chain = EpsChain {
        robust,
        model,
        options,
        counters: current.counters,
        path: Vec::new(),
    };
    let rule = StepRule {
        initial: options.initial_log_step,
        min: options.min_log_step,
        max: options.max_log_step,
        growth: options.growth,
        shrink: options.shrink,
        easy_iterations: Some(options.easy_iterations),
        max_steps: options.max_steps,
    };
    let settings = DriverSettings {
        secant: true,
        ..Default::default()
    };
    let mut driver = Driver::new(chain, current.eps, current, rule, settings);
    let mut reached = Vec::with_capacity(targets.len());
    for &target in targets {
        match driver.advance_to(target) {
            Ok(()) => {
                let mut plan = driver.current().clone();
                plan.path = std::mem::take(&mut driver.homotopy.path);
                reached.push(plan);
            }
            Err(Stop::StepTooSmall {
                step, last_failure, ..
            }) => {
                let (chain, mut last_good) = driver.into_parts();
                last_good.path = chain.path;
                return Err(SmoothedError::Stalled {
                    target,
                    step,
                    last_failure,
                    last_good: Box::new(last_good),
                    reached,
                });
            }
            // No deadline is set: the step budget is the only other way to stop.
            Err(_) => {
                return Err(SmoothedError::TooManySteps {
                    max_steps: options.max_steps,
                    last_good: Box::new(driver.into_current()),
                    reached,
                });
            }
        }
    }
    Ok(reached)
}

/// The `ε` chain as a [`Homotopy`] in the chart `ln ε`: every solve on nodes adapted to its
/// predictor, the work of the whole chain counted.
struct EpsChain<'a> {
    robust: bool,
    model: SmoothingModel,
    options: &'a SmoothedOptions,
    counters: SolveCounters,
    /// The accepted steps since the last target reached.
    path: Vec<EpsStep>,
}

impl Homotopy for EpsChain<'_> {
    type Point = SmoothedPlan;
    type Error = Error;

    fn parameter(&self) -> &'static str {
        "ε"
    }

    fn coordinate(&self, eps: f64) -> f64 {
        eps.ln()
    }

    fn value(&self, log_eps: f64) -> f64 {
        log_eps.exp()
    }

    fn solve(
        &mut self,
        eps: f64,
        predictor: Predictor<'_, SmoothedPlan>,
    ) -> Result<SmoothedPlan, Error> {
        self.counters.continuation_steps += 1;
        let (robust, model, options) = (self.robust, self.model, self.options);
        let (problem, nodes, solution) = match predictor {
            Predictor::Secant {
                current,
                previous,
                ratio,
            } => {
                let guess = secant(&current.solution, &previous.solution, ratio);
                solve_at(robust, model, eps, &Guess::Function(&guess), options)?
            }
            Predictor::Last(current) => solve_at(
                robust,
                model,
                eps,
                &Guess::Solution(&current.solution),
                options,
            )?,
        };
        self.counters.add(&solution.counters);
        let iterations = solution.counters.newton_iterations;
        if solution.converged() {
            self.path.push(EpsStep {
                eps,
                iterations,
                intervals: nodes.len() - 1,
                residual_norm: solution.residual_norm,
            });
        }
        Ok(SmoothedPlan {
            eps,
            friction: model.friction(eps),
            solution,
            problem,
            nodes,
            iterations,
            path: Vec::new(),
            counters: self.counters,
        })
    }

    fn assess(&self, plan: &SmoothedPlan) -> Attempt {
        Attempt {
            converged: plan.solution.converged(),
            iterations: plan.iterations,
            residual_norm: plan.solution.residual_norm,
            termination: plan.solution.termination,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `J` of the nominal tanh plans computed independently: 40 uniform shooting intervals,
    /// `rtol = atol = 1e-10`, damped (error-oriented) Newton, a different ε path from ε = 10.
    const J_NOMINAL_TANH_1: f64 = 0.222_166_491_3;
    const J_NOMINAL_TANH_0_1: f64 = 0.343_336_459_6;

    #[test]
    fn nominal_tanh_chain_reaches_eps_0_1_with_the_independent_cost() {
        let plans = eps_continuation(
            false,
            SmoothingModel::Tanh,
            &[1.0, 0.1],
            &Default::default(),
        )
        .expect("converges");
        assert_eq!(plans.len(), 2);
        assert_eq!(plans[1].eps, 0.1);
        assert_eq!(plans[1].friction, Friction::Tanh { eps: 0.1 });
        for (plan, j) in plans.iter().zip([J_NOMINAL_TANH_1, J_NOMINAL_TANH_0_1]) {
            assert!(plan.solution.converged());
            assert!(plan.solution.boundary_residual <= 1e-8);
            assert!(plan.solution.residual_norm <= 1e-8);
            let rel = (plan.cost() - j).abs() / j;
            assert!(rel < 1e-6, "J({}) = {} vs {j}", plan.eps, plan.cost());
            assert!(!plan.path.is_empty());
            assert_eq!(plan.path.last().map(|s| s.eps), Some(plan.eps));
        }
        // Stronger friction, higher cost.
        assert!(plans[0].cost() < plans[1].cost());
        // Rest - move - rest: near rest (|θm'| ≤ ε) at 0.2 s and 1.9 s, moving at 1 s, with a
        // small holding voltage in the rests.
        let p = &plans[1];
        for t in [0.2, 1.9] {
            let w = p.solution.state(t)[1];
            assert!(w > 0.0 && w < 0.1 * p.eps, "θm'({t}) = {w}");
            let u = p.control(t).expect("u");
            assert!(u > 0.0 && u < p.eps, "u({t}) = {u}");
        }
        assert!(p.solution.state(1.0)[1] > 1.4);
        // The mesh is refined in the near-rest arcs: there the intervals are less than half as
        // long as in the moving arc (at ε = 0.1: 0.017 s against 0.05 s).
        let spacing = |a: f64, b: f64| {
            let h: Vec<f64> = p
                .nodes
                .windows(2)
                .filter(|w| w[0] >= a && w[1] <= b)
                .map(|w| w[1] - w[0])
                .collect();
            (
                h.iter().cloned().fold(f64::INFINITY, f64::min),
                h.iter().cloned().fold(0.0, f64::max),
            )
        };
        assert!(
            spacing(0.0, 0.4).1 < 0.5 * spacing(0.6, 1.4).0,
            "{:?}",
            p.nodes
        );
        assert!(
            p.nodes.len() > 60 && p.nodes.len() <= 101,
            "{}",
            p.nodes.len()
        );
    }

    #[test]
    fn robust_start_ramps_in_the_sensitivity_constraint() {
        let options = SmoothedOptions {
            robust_start_eps: 10.0,
            ..Default::default()
        };
        let plans =
            eps_continuation(true, SmoothingModel::Tanh, &[10.0], &options).expect("converges");
        let plan = &plans[0];
        assert!(plan.solution.boundary_residual <= 1e-8);
        assert_eq!(plan.problem.desensitized_names(), vec!["c".to_string()]);
        assert!(plan.solution.sensitivity(2.0).amax() <= 1e-8);
        // Known value (σ-ramp on 40 uniform intervals, rtol 1e-10): J ≈ 0.1326; this chain
        // gives 0.1325649190. The nominal plan at ε = 10 costs 0.0404641487.
        assert!(
            (plan.cost() - 0.132_564_919).abs() < 1e-6 * 0.1326,
            "{}",
            plan.cost()
        );
        assert!(plan.cost() > 3.0 * 0.040_464_148_7);
    }

    #[test]
    fn adaptive_nodes_equidistribute_the_friction_rate() {
        let problem = flexible_link::problem(false, Friction::Tanh { eps: 0.01 }).expect("valid");
        // At rest on [0, 1), moving fast on [1, 2]: the friction rate is 15/ε = 1500 1/s on the
        // first half, 0 on the second.
        let guess = |t: f64| {
            let mut y = nalgebra::DVector::zeros(8);
            y[1] = if t < 1.0 { 0.0 } else { 1.0 };
            y
        };
        let link = problem.plant();
        assert!((friction_rate(link, 0.0) - 1500.0).abs() < 1e-9);
        assert!(friction_rate(link, 1.0) < 1e-30);
        let nodes = adaptive_nodes(&problem, &Guess::Function(&guess), 40, 4.0, 1000);
        // ∫ (r_base + r) dt = 4·40 + 1500 ⇒ ⌈1660/4⌉ = 415 intervals.
        assert!((nodes.len() as i64 - 416).abs() <= 1, "{}", nodes.len());
        assert_eq!(nodes[0], 0.0);
        assert_eq!(*nodes.last().expect("nodes"), 2.0);
        assert!(nodes.windows(2).all(|w| w[1] > w[0]));
        let first = nodes.iter().filter(|&&t| t < 1.0).count();
        // (80 + 1500)/4 = 395 intervals in the first half, 80/4 = 20 in the second.
        assert!((first as i64 - 395).abs() <= 2, "{first}");
        // The upper clamp.
        let capped = adaptive_nodes(&problem, &Guess::Function(&guess), 40, 4.0, 100);
        assert_eq!(capped.len(), 101);
        // A large ε gives about the base mesh: the default guess is at rest (θm' = 0), where
        // r = 15/ε = 1.5, so ⌈(160 + 2·1.5)/4⌉ = 41 intervals.
        let easy = flexible_link::problem(false, Friction::Sqrt { eps: 10.0 }).expect("valid");
        assert_eq!(
            adaptive_nodes(&easy, &Guess::Default, 40, 4.0, 1000).len(),
            42
        );
    }

    #[test]
    fn bad_targets_and_options_are_rejected() {
        let o = SmoothedOptions::default();
        for targets in [&[0.1, 0.3][..], &[20.0], &[0.1, 0.1], &[-0.1], &[f64::NAN]] {
            assert!(
                matches!(
                    eps_continuation(false, SmoothingModel::Tanh, targets, &o),
                    Err(SmoothedError::InvalidInput { .. })
                ),
                "{targets:?}"
            );
        }
        // The robust chain starts at 3, so 5 is out of range for it.
        assert!(matches!(
            eps_continuation(true, SmoothingModel::Tanh, &[5.0], &o),
            Err(SmoothedError::InvalidInput { .. })
        ));
        let bad = SmoothedOptions {
            shrink: 1.0,
            ..Default::default()
        };
        assert!(bad.validate().is_err());
        let bad = SmoothedOptions {
            min_log_step: 0.0,
            ..Default::default()
        };
        assert!(bad.validate().is_err());
        assert!(o.validate().is_ok());
        assert_eq!(
            SmoothingModel::Sqrt.friction(0.5),
            Friction::Sqrt { eps: 0.5 }
        );
    }
}
