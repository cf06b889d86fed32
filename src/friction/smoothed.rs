//! Smoothed-friction plans of any [`FrictionPlant`] at small `ε`, by continuation in `ln ε`.
//!
//! A friction plant with a smoothed Coulomb force `F = Fc σ(w)`, `σ = tanh(w/ε)` or
//! `w/√(w² + ε²)` of the slip velocity `w` ([`FrictionModel::Tanh`], [`FrictionModel::Sqrt`]), is
//! an ordinary smooth plant ([`WithFriction`]). It is easy to plan for a large `ε` and hopeless
//! from the default guess for a small one. [`eps_continuation`] gets there as follows (the
//! numbers are those of the flexible link of [`crate::cases::flexible_link`], test case II):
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
//! Linearising the slip equation, a perturbation of `w` decays at the *friction rate*
//! `r(w) = |∂f_w/∂F| Fc σ'(w)` ([`friction_rate`], by AD); for the link's motor
//! `r(θm') = (k μr / (Jm n)) σ'(θm')` and, for tanh, `r(0) = 15/ε` s⁻¹ (1500 s⁻¹ at `ε = 0.01`). Where `|θm'| ≫ ε` the rate vanishes, but where the motor is near rest it
//! dominates every other rate of the plant (viscous `v/Jm = 5`, link `≈ 6.6` rad/s). The
//! Hamiltonian system carries the pair `±r`: the costate `λ_θm'` grows at `r` where the state
//! decays. A shooting interval of length `h` inside a near-rest arc therefore has a transition
//! matrix of size `e^{r h}`, `e^{75}` for `h = 0.05 s` at `ε = 0.01`: Newton cannot work with it.
//! The plans of this problem have long near-rest arcs (about 0.44 s at the start and 0.34 s at
//! the end, see below), so uniform nodes fail. [`adaptive_nodes`] equidistributes
//! `r_base + r(w(t))` with `w` from the predictor, at most `interval_budget` (default 4) per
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
//! # What the link's plans look like (tanh)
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
//! The link's robust plans (desensitized w.r.t. `c`) take the same chain after a σ-ramp at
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
//! use desens::cases::flexible_link::{FINAL_TIME, FlexibleLink, exact};
//! use desens::friction::smoothed::{SmoothedOptions, SmoothingModel, eps_continuation};
//!
//! let task = exact::task(FINAL_TIME, false);
//! let plans = eps_continuation(&FlexibleLink::default(), &task, SmoothingModel::Tanh,
//!     &[0.1, 0.03, 0.01], &SmoothedOptions::default())
//!     .map_err(|e| e.to_string())?;
//! for p in &plans {
//!     assert!(p.solution.boundary_residual <= 1e-8);
//!     println!("ε = {}: J = {:.7}", p.eps, p.cost());
//! }
//! # Ok::<(), String>(())
//! ```

use crate::continuation::{
    Attempt, Driver, DriverSettings, Homotopy, Predictor, StepFailure, StepRule, Stop, secant,
};
use crate::error::{Error, ProblemError};
use crate::friction::plan::FrictionTask;
use crate::friction::{FrictionModel, FrictionPlant, WithFriction, friction_force};
use crate::integrate::IntegratorOptions;
use crate::nonlinear::NonlinearOptions;
use crate::problem::{Boundary, Problem, ProblemBuilder};
use crate::robust::{RobustOptions, ramp_from_nominal};
use crate::shooting::{FastPath, Guess, MultipleShooting, Nodes, ShootingOptions};
use crate::solution::{Solution, SolveCounters};
use num_dual::{Dual, Dual64};

/// Which smoothing of `sign(w)` the plans use.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum SmoothingModel {
    /// `tanh(w/ε)` ([`FrictionModel::Tanh`]).
    Tanh,
    /// `w/√(w² + ε²)` ([`FrictionModel::Sqrt`]).
    Sqrt,
}

impl SmoothingModel {
    /// The friction model of this smoothing at the scale `eps`.
    pub fn friction(self, eps: f64) -> FrictionModel {
        match self {
            SmoothingModel::Tanh => FrictionModel::Tanh { eps },
            SmoothingModel::Sqrt => FrictionModel::Sqrt { eps },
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
    /// Uniform shooting intervals the mesh never goes below (default 40; 0.05 s for the link).
    pub base_intervals: usize,
    /// Growth exponent allowed per shooting interval: `∫ r dt` over one interval, `r` the
    /// friction rate of [`friction_rate`] (default 4, a growth of `e⁴ ≈ 55`).
    pub interval_budget: f64,
    /// Upper bound on the number of shooting intervals (default 500).
    pub max_intervals: usize,
    /// Integrator (default tsit45, `rtol = atol = 1e-12`).
    pub integrator: IntegratorOptions,
    /// The shooting solver's fast path (default `None`: Newton matrices from variational
    /// equations at the integrator's tolerance). Along the chain the fast path's loose
    /// Jacobians cost more than they save: the steps converge slowly near the small-`ε`
    /// friction kink, and with loose Jacobians they take more Newton iterations (the link's
    /// nominal chain to `ε = 0.01`: 19.3 s with the default fast path, 14.3 s without,
    /// `docs/performance.md`; with the fast path's Jacobian reuse 14.0 s against 14.6 s
    /// without a fast path, so no gain worth its looser path).
    pub fast_path: Option<FastPath>,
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
    /// State components whose sensitivities `S_i(tf)` a robust chain leaves free (default
    /// none: `S(tf) = 0`). The link's vibration-only plans leave `S_θm` free (`vec![0]`), as
    /// [`crate::cases::flexible_link::exact::robust_vibration`] does.
    pub free_components: Vec<usize>,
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
            fast_path: None,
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
            free_components: Vec::new(),
        }
    }
}

impl SmoothedOptions {
    /// Checks the options of the `ε` chain (the integrator and Newton options are checked by
    /// the shooting solver).
    pub fn validate(&self) -> Result<(), InvalidInput> {
        let bad = |name, value: f64, reason| {
            Err(InvalidInput {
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
pub struct SmoothedPlan<P: FrictionPlant> {
    /// The smoothing scale `ε` (units of the slip velocity).
    pub eps: f64,
    /// The friction model, `model.friction(eps)`.
    pub friction: FrictionModel,
    /// The converged solution (nominal, or desensitized w.r.t. the task's parameters).
    pub solution: Solution,
    /// The problem it solves.
    pub problem: Problem<WithFriction<P>>,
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

impl<P: FrictionPlant> SmoothedPlan<P> {
    /// The cost `J`.
    pub fn cost(&self) -> f64 {
        self.solution.cost
    }

    /// The optimal control `u*(t)`.
    pub fn control(&self, t: f64) -> Result<nalgebra::DVector<f64>, crate::pmp::PmpError> {
        self.solution.control(&self.problem, t)
    }
}

/// A target or an option of [`eps_continuation`] out of range.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("invalid smoothed-friction input {name} = {value}: {reason}")]
pub struct InvalidInput {
    /// What is wrong.
    pub name: &'static str,
    /// Its value.
    pub value: f64,
    /// Why.
    pub reason: &'static str,
}

/// Errors of [`eps_continuation`].
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SmoothedError<P: FrictionPlant + std::fmt::Debug> {
    /// A target or an option is out of range.
    #[error(transparent)]
    InvalidInput(#[from] InvalidInput),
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
        last_good: Box<SmoothedPlan<P>>,
        /// The plans at the targets already reached.
        reached: Vec<SmoothedPlan<P>>,
    },
    /// `max_steps` attempts were used up. Carries the last converged plan and the plans at the
    /// targets already reached.
    #[error("ε-continuation used its {max_steps} steps and stopped at ε = {}", last_good.eps)]
    TooManySteps {
        /// The limit.
        max_steps: usize,
        /// The last converged plan.
        last_good: Box<SmoothedPlan<P>>,
        /// The plans at the targets already reached.
        reached: Vec<SmoothedPlan<P>>,
    },
}

impl<P: FrictionPlant + std::fmt::Debug> SmoothedError<P> {
    /// The last converged plan, when the chain got past its start.
    pub fn last_good(&self) -> Option<&SmoothedPlan<P>> {
        match self {
            SmoothedError::Stalled { last_good, .. }
            | SmoothedError::TooManySteps { last_good, .. } => Some(last_good),
            _ => None,
        }
    }

    /// The plans at the targets reached before the failure (empty when none was).
    pub fn reached(&self) -> &[SmoothedPlan<P>] {
        match self {
            SmoothedError::Stalled { reached, .. }
            | SmoothedError::TooManySteps { reached, .. } => reached,
            _ => &[],
        }
    }
}

/// The friction rate `r = |∂f_w/∂F · ∂F/∂w|` \[1/time\] of `plant` with the friction `model`
/// at the state `x` (the control zero, the nominal parameters), both factors by forward-mode AD:
/// the rate at which the friction term damps a perturbation of the slip velocity `w` (and the
/// costate `λ_w` amplifies one). For the flexible link, `(k μr / (Jm n)) |σ'(θm')|`, and for tanh
/// `r(0) = 15/ε`.
pub fn friction_rate<P: FrictionPlant>(plant: &P, model: FrictionModel, x: &[f64]) -> f64 {
    let w = plant.slip_velocity();
    let p = plant.nominal_parameters();
    let u = vec![0.0; plant.controls()];
    let lift = |v: &[f64]| -> Vec<Dual64> { v.iter().map(|&a| Dual64::from_re(a)).collect() };
    // ∂F/∂w along the slip velocity.
    let xd: Vec<Dual64> = x
        .iter()
        .enumerate()
        .map(|(i, &v)| Dual64::new(v, if i == w { 1.0 } else { 0.0 }))
        .collect();
    let slope = friction_force(plant, model, 0.0, &xd, &lift(&u), &lift(&p)).eps;
    // ∂f_w/∂F at that force.
    let f: f64 = friction_force(plant, model, 0.0, x, &u, &p);
    let mut dx = vec![Dual64::from_re(0.0); x.len()];
    plant.dynamics(
        0.0,
        &lift(x),
        &lift(&u),
        &lift(&p),
        Dual::new(f, 1.0),
        &mut dx,
    );
    (dx[w].eps * slope).abs()
}

/// Shooting nodes on the horizon of `problem` that equidistribute `r_base + r(x(t))`
/// ([`friction_rate`] of the problem's plant and friction model, `x` from `guess`), with
/// `r_base = budget · base_intervals / (tf - t0)`: `⌈∫ (r_base + r) dt / budget⌉` intervals,
/// clamped to `[base_intervals, max_intervals]` (the budget per interval is exceeded when the
/// upper clamp bites). The integral is evaluated by the trapezoidal rule on 8000 points.
pub fn adaptive_nodes<P: FrictionPlant>(
    problem: &Problem<WithFriction<P>>,
    guess: &Guess,
    base_intervals: usize,
    budget: f64,
    max_intervals: usize,
) -> Vec<f64> {
    const FINE: usize = 8000;
    let (t0, tf) = (problem.t0(), problem.tf());
    let plant = problem.plant();
    let n = plant.plant.states();
    let base_intervals = base_intervals.max(1);
    let base = budget * base_intervals as f64 / (tf - t0);
    let h = (tf - t0) / FINE as f64;
    let rate = |t: f64| {
        let y = guess.at(problem, t);
        let r = friction_rate(&plant.plant, plant.model, &y.as_slice()[..n]);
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
        fast_path: options.fast_path.clone(),
        ..Default::default()
    })
}

/// The smoothed problem of `task` with the friction `model`, desensitized when `robust`, with
/// the chain's free sensitivity components.
fn chain_problem<P: FrictionPlant + Clone>(
    plant: &P,
    task: &FrictionTask,
    robust: bool,
    friction: FrictionModel,
    options: &SmoothedOptions,
) -> Result<Problem<WithFriction<P>>, crate::error::ProblemError> {
    let names: Vec<&str> = if robust {
        task.desensitize.iter().map(String::as_str).collect()
    } else {
        Vec::new()
    };
    let mut problem = ProblemBuilder::new(WithFriction::new(plant.clone(), friction)?)
        .horizon(0.0, task.tf)
        .initial_state(&task.x0)
        .final_state(&task.xf)
        .desensitize(&names)
        .build()?;
    if robust && !options.free_components.is_empty() {
        let n = task.xf.len();
        let conditions: Vec<Boundary> = (0..n * names.len())
            .map(|k| {
                if options.free_components.contains(&(k % n)) {
                    Boundary::Free
                } else {
                    Boundary::Fixed(0.0)
                }
            })
            .collect();
        problem.set_sensitivity_conditions(&conditions)?;
    }
    Ok(problem)
}

/// A solve's problem, its nodes and its solution.
type Solved<P> = (Problem<WithFriction<P>>, Vec<f64>, Solution);

/// One solve at `eps` from `guess`, on nodes adapted to the guess.
#[allow(clippy::too_many_arguments)]
fn solve_at<P: FrictionPlant + Clone>(
    plant: &P,
    task: &FrictionTask,
    robust: bool,
    model: SmoothingModel,
    eps: f64,
    guess: &Guess,
    options: &SmoothedOptions,
) -> Result<Solved<P>, Error> {
    let problem = chain_problem(plant, task, robust, model.friction(eps), options)?;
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
fn start<P: FrictionPlant + Clone + std::fmt::Debug>(
    plant: &P,
    task: &FrictionTask,
    robust: bool,
    model: SmoothingModel,
    options: &SmoothedOptions,
) -> Result<SmoothedPlan<P>, SmoothedError<P>> {
    let eps = if robust {
        options.robust_start_eps
    } else {
        options.start_eps
    };
    let fail = |e: Error| SmoothedError::Start {
        eps,
        source: Box::new(e),
    };
    let nominal = chain_problem(plant, task, false, model.friction(eps), options)?;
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
    let problem = chain_problem(plant, task, true, friction, options)?;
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

/// Computes the smoothed-friction plans of `plant` for `task` (nominal, or desensitized w.r.t.
/// [`FrictionTask::desensitize`] when that is not empty: a robust chain) at every `ε` of
/// `targets`, by continuation in `ln ε` from `options.start_eps` (`options.robust_start_eps`
/// for a robust chain) as described in the module docs. `targets` must be finite, positive, strictly decreasing and at most the start `ε`; one plan per target is returned, in the same
/// order, each converged (`‖R‖∞ ≤ options.nonlinear.tolerance`, so its boundary residual is at
/// most that too).
///
/// # Errors
///
/// [`SmoothedError::InvalidInput`] for bad targets or options, [`SmoothedError::Start`] when the
/// solve at the start `ε` fails, and [`SmoothedError::Stalled`] / [`SmoothedError::TooManySteps`]
/// (with the last good plan and the plans already reached) when the continuation gets stuck.
pub fn eps_continuation<P: FrictionPlant + Clone + std::fmt::Debug>(
    plant: &P,
    task: &FrictionTask,
    model: SmoothingModel,
    targets: &[f64],
    options: &SmoothedOptions,
) -> Result<Vec<SmoothedPlan<P>>, SmoothedError<P>> {
    options.validate()?;
    let robust = !task.desensitize.is_empty();
    let mut last = if robust {
        options.robust_start_eps
    } else {
        options.start_eps
    };
    for (i, &t) in targets.iter().enumerate() {
        let ok = t.is_finite() && t > 0.0 && if i == 0 { t <= last } else { t < last };
        if !ok {
            return Err(InvalidInput {
                name: "target eps",
                value: t,
                reason: "targets must be finite, positive, strictly decreasing and at most the start eps",
            }
            .into());
        }
        last = t;
    }
    let current = start(plant, task, robust, model, options)?;
    let chain = EpsChain {
        plant,
        task,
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
struct EpsChain<'a, P: FrictionPlant> {
    plant: &'a P,
    task: &'a FrictionTask,
    robust: bool,
    model: SmoothingModel,
    options: &'a SmoothedOptions,
    counters: SolveCounters,
    /// The accepted steps since the last target reached.
    path: Vec<EpsStep>,
}

impl<P: FrictionPlant + Clone> Homotopy for EpsChain<'_, P> {
    type Point = SmoothedPlan<P>;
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
        predictor: Predictor<'_, SmoothedPlan<P>>,
    ) -> Result<SmoothedPlan<P>, Error> {
        self.counters.continuation_steps += 1;
        let (plant, task) = (self.plant, self.task);
        let (robust, model, options) = (self.robust, self.model, self.options);
        let (problem, nodes, solution) = match predictor {
            Predictor::Secant {
                current,
                previous,
                ratio,
            } => {
                let guess = secant(&current.solution, &previous.solution, ratio);
                solve_at(
                    plant,
                    task,
                    robust,
                    model,
                    eps,
                    &Guess::Function(&guess),
                    options,
                )?
            }
            Predictor::Last(current) => solve_at(
                plant,
                task,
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

    fn assess(&self, plan: &SmoothedPlan<P>) -> Attempt {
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
    use crate::cases::flexible_link::{self, FINAL_TIME, FlexibleLink, exact};

    fn link_chain(
        robust: bool,
        targets: &[f64],
        options: &SmoothedOptions,
    ) -> Result<Vec<SmoothedPlan<FlexibleLink>>, SmoothedError<FlexibleLink>> {
        let task = exact::task(FINAL_TIME, robust);
        eps_continuation(
            &FlexibleLink::default(),
            &task,
            SmoothingModel::Tanh,
            targets,
            options,
        )
    }

    /// `J` of the nominal tanh plans computed independently: 40 uniform shooting intervals,
    /// `rtol = atol = 1e-10`, damped (error-oriented) Newton, a different ε path from ε = 10.
    const J_NOMINAL_TANH_1: f64 = 0.222_166_491_3;
    const J_NOMINAL_TANH_0_1: f64 = 0.343_336_459_6;

    #[test]
    fn nominal_tanh_chain_reaches_eps_0_1_with_the_independent_cost() {
        let plans = link_chain(false, &[1.0, 0.1], &Default::default()).expect("converges");
        assert_eq!(plans.len(), 2);
        assert_eq!(plans[1].eps, 0.1);
        assert_eq!(plans[1].friction, FrictionModel::Tanh { eps: 0.1 });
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
            let u = p.control(t).expect("u")[0];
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
        let plans = link_chain(true, &[10.0], &options).expect("converges");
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
        let model = FrictionModel::Tanh { eps: 0.01 };
        let problem = flexible_link::problem(false, model).expect("valid");
        // At rest on [0, 1), moving fast on [1, 2]: the friction rate is 15/ε = 1500 1/s on the
        // first half, 0 on the second.
        let guess = |t: f64| {
            let mut y = nalgebra::DVector::zeros(8);
            y[1] = if t < 1.0 { 0.0 } else { 1.0 };
            y
        };
        let link = FlexibleLink::default();
        let at = |w: f64| [0.0, w, 0.0, 0.0];
        assert!((friction_rate(&link, model, &at(0.0)) - 1500.0).abs() < 1e-9);
        assert!(friction_rate(&link, model, &at(1.0)) < 1e-30);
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
        let easy = flexible_link::problem(false, FrictionModel::Sqrt { eps: 10.0 }).expect("valid");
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
                    link_chain(false, targets, &o),
                    Err(SmoothedError::InvalidInput(_))
                ),
                "{targets:?}"
            );
        }
        // The robust chain starts at 3, so 5 is out of range for it.
        assert!(matches!(
            link_chain(true, &[5.0], &o),
            Err(SmoothedError::InvalidInput(_))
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
            FrictionModel::Sqrt { eps: 0.5 }
        );
    }
}
