//! Exact-friction plans for test case II, on the generic friction layer: the flexible link's
//! task, its after-stick recipe and its planners, expressed through [`crate::friction::plan`].
//!
//! With the exact `sign(θm')` the Hamiltonian system is smooth only between the switching
//! surfaces `θm' = 0`. An extremal is a sequence of arcs, each sliding forward or backward, with
//! rest (the motor held by stiction) where it stops for good. Each arc is a
//! [`crate::friction::plan::TimedArc`] problem of the link in one friction mode
//! ([`crate::friction::WithFriction`]), the arcs joined by the junction conditions of
//! [`crate::multi_arc`] ([`crate::friction::plan::switching_rules`]):
//!
//! * **states** are continuous and the switching condition `θm'(τ⁻) = 0` holds;
//! * **costates** are continuous except `λ_θm'`, which jumps by a free multiplier
//!   (`λ⁺ = λ⁻ - ν ∇g` for `g = θm'`); `ν` is fixed by `H⁺ = H⁻`, which the free durations give
//!   (`H ≡ 0` on every arc);
//! * **sensitivities**: the robust plans also ask `∂θm'/∂c (τ⁻) = 0` at every reversal. The
//!   switching time then does not move with `c` (`∂τ/∂c = -S_θm'/θm'' = 0`), so the saltation
//!   term `(f⁺ - f⁻) ∂τ/∂c` vanishes and `S` is continuous;
//! * **after the final stick**: a plan ends when the motor arrives at `x_f` at rest. With
//!   `u = 0` the net drive is `-Γ/(k n) = 0`, inside the stiction band, so the motor stays held
//!   for the rest of the horizon at zero running cost. The saltation matrix of the stick maps
//!   `S⁻` to `S⁺ = Ξ S⁻`, and a robust plan only needs `S⁺ = 0`. The conditions are generated
//!   from the plant by AD ([`crate::friction::plan::conditions`]); for the link,
//!   `Ξ = I - b e_θm'ᵀ / b_θm'` with `b = ∂f/∂F ∝ [0, 1, 0, c]`, so `Ξ S⁻ = 0` means
//!   `S_θm = S_Γ = 0` and `S_Γ' = c S_θm'` ([`after_stick`]).
//!
//! What is specific to the link here is the task (`x(0) = 0` to `[π/2, 0, 0, 0]` in
//! `tf = 2 s`, [`task`]), the recipe of its robust plan (the rest position `S_θm` left free,
//! [`rest_position_free`]), and the friction homotopy of [`robust`] (kept for comparison).
//!
//! Which planner to use:
//!
//! | function | plan | status |
//! |---|---|---|
//! | [`nominal`] | nominal: forward, then rest (`J = 0.3465961743`) | the optimum (confirmed by [`crate::cases::direct_friction`]) |
//! | [`robust_vibration`] | robust: forward, then rest; `S_θm' = S_Γ = S_Γ' = 0` after the stick, `S_θm` free (`J = 0.3722497389`) | **the recommended robust plan** (confirmed by the direct method) |
//! | [`robust_one_mode`] | all four `S(tf⁺) = 0` with forward friction everywhere | reverses inside the stiction band: not a plan for the real plant |
//! | [`robust`] | all four `S(tf⁺) = 0`, friction homotopy from [`robust_one_mode`] | stalls at `λ ≈ 0.23` ([`ExactFrictionError::Stalled`] keeps the last good plan) |
//! | [`nominal_moving`] | nominal, forward over the whole horizon | a local extremal, kept for comparison |
//! | [`robust_from_structure`] | robust, with a given arc structure ([`structure_of`] a smoothed plan) | multi-arc shooting from the smoothed plan |
//!
//! [`robust`] starts from [`robust_one_mode`], splits it where `θm'` changes sign, and ramps the
//! friction of every backward piece from `+μr` (the one-mode solution) to `-μr`, and the
//! reversal sensitivities to zero, on the [`crate::continuation::Driver`], splitting again
//! whenever a new sign change of `θm'` appears. The plans are checked on the event-driven plant
//! of [`crate::cases::stick_slip`].

use serde::{Deserialize, Serialize};

use crate::cases::flexible_link::{FINAL_TIME, FlexibleLink, Friction};
use crate::cases::stick_slip::{self, Mode, StickSlipSimulation};
use crate::continuation::{Attempt, Driver, DriverSettings, Homotopy, Predictor, StepRule};
use crate::error::{ProblemError, ShootingError};
use crate::free_time::Duration;
use crate::friction::FrictionModel;
use crate::friction::plan::conditions::after_stick_conditions;
use crate::friction::plan::structure::velocity_zeros;
use crate::friction::plan::{
    self as generic, AfterStick, ArcMode, ArcSpan, CoarseToFine, FreeDirection, FrictionPlan,
    FrictionPlanError, FrictionTask, ModePlant, PlanOptions, breakaway_rules, switching_rules,
};
use crate::multi_arc::{Junction, MultiArc};
use crate::problem::Problem;
use crate::robust::{RobustOptions, ramp_from_nominal};
use crate::shooting::{Guess, MultipleShooting, Nodes, ShootingOptions};
use crate::solution::{Solution, SolveCounters, Termination};
use nalgebra::DVector;

/// The plant of one arc, on scaled time: the link in one friction mode, with the arc's duration
/// and the real time as states (`[θm, θm', Γ, Γ', T, t]`).
pub type ArcPlant = ModePlant<FlexibleLink>;

/// Errors of the exact-friction planners.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ExactFrictionError {
    /// Building an arc problem failed.
    #[error(transparent)]
    Problem(#[from] ProblemError),
    /// A shooting solve failed outright.
    #[error(transparent)]
    Shooting(#[from] ShootingError),
    /// The robust chain (the σ-ramp of the one-mode robust plan) failed.
    #[error("robust one-mode plan: {0}")]
    Robust(#[source] Box<crate::error::Error>),
    /// [`robust_from_structure`] needs at least one arc and a robust smoothed guess.
    #[error(
        "robust plan from a structure: need at least one arc and a robust smoothed guess (8 augmented states), found {arcs} arcs and {augmented_states} augmented states"
    )]
    InvalidStructure {
        /// Arcs given.
        arcs: usize,
        /// Augmented states of the guess.
        augmented_states: usize,
    },
    /// A worker thread panicked.
    #[error("a worker thread of {what} panicked")]
    Panicked {
        /// What the thread computed.
        what: &'static str,
    },
    /// A solve did not converge.
    #[error("{stage} did not converge (residual {residual:e})")]
    NotConverged {
        /// Which solve.
        stage: &'static str,
        /// Its last residual.
        residual: f64,
    },
    /// The homotopy to exact friction stalled; the last converged plan is attached (it is exact
    /// only at `lambda = 1`).
    #[error("friction homotopy stalled at λ = {lambda} (step {step:e})")]
    Stalled {
        /// Homotopy parameter of the last good plan.
        lambda: f64,
        /// Step that failed.
        step: f64,
        /// The last converged plan.
        last_good: Box<ExactPlan>,
    },
    /// Simulating a plan on the exact plant failed.
    #[error(transparent)]
    Simulation(#[from] stick_slip::StickSlipError),
    /// Any other failure of the generic planner.
    #[error(transparent)]
    Plan(FrictionPlanError),
}

impl From<FrictionPlanError> for ExactFrictionError {
    fn from(e: FrictionPlanError) -> Self {
        match e {
            FrictionPlanError::Problem(e) => ExactFrictionError::Problem(e),
            FrictionPlanError::Shooting(e) => ExactFrictionError::Shooting(e),
            FrictionPlanError::Robust(e) => ExactFrictionError::Robust(e),
            FrictionPlanError::NotConverged { stage, residual } => {
                ExactFrictionError::NotConverged { stage, residual }
            }
            other => ExactFrictionError::Plan(other),
        }
    }
}

/// One arc of a plan, in real time.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PlannedArc {
    /// The friction mode on the arc.
    pub mode: Mode,
    /// Start time \[s\].
    pub t_start: f64,
    /// End time \[s\].
    pub t_end: f64,
}

/// A sliding (or rest) arc of a plan with its solution on scaled time `s ∈ [0, 1]`.
#[derive(Clone, Debug)]
pub struct SlidingArc {
    /// Forward, backward or stuck.
    pub mode: Mode,
    /// Start time \[s\].
    pub t_start: f64,
    /// Duration \[s\].
    pub duration: f64,
    /// The arc's problem.
    pub problem: Problem<ArcPlant>,
    /// The arc's solution on scaled time.
    pub solution: Solution,
}

/// An exact-friction plan: sliding arcs, then rest until `tf`.
#[derive(Clone, Debug)]
pub struct ExactPlan {
    /// The arcs in time order.
    pub arcs: Vec<SlidingArc>,
    /// End of the horizon \[s\].
    pub tf: f64,
    /// `J = Σ ∫ L dt` (the rest costs nothing).
    pub cost: f64,
    /// Largest residual of the multi-arc system.
    pub residual_norm: f64,
    /// Work of the whole computation.
    pub counters: SolveCounters,
    /// True when the plan is desensitized w.r.t. `c`.
    pub robust: bool,
}

fn arc_mode(mode: Mode) -> ArcMode {
    match mode {
        Mode::SlidingForward => ArcMode::Forward,
        Mode::SlidingBackward => ArcMode::Backward,
        Mode::Stuck => ArcMode::Stuck,
    }
}

fn link_mode(mode: ArcMode) -> Mode {
    match mode {
        ArcMode::Forward => Mode::SlidingForward,
        ArcMode::Backward => Mode::SlidingBackward,
        ArcMode::Stuck => Mode::Stuck,
    }
}

impl From<FrictionPlan<FlexibleLink>> for ExactPlan {
    fn from(plan: FrictionPlan<FlexibleLink>) -> Self {
        let robust = plan.robust();
        Self {
            arcs: plan
                .arcs
                .into_iter()
                .map(|a| SlidingArc {
                    mode: link_mode(a.mode),
                    t_start: a.t_start,
                    duration: a.duration,
                    problem: a.problem,
                    solution: a.solution,
                })
                .collect(),
            tf: plan.tf,
            cost: plan.cost,
            residual_norm: plan.residual_norm,
            counters: plan.counters,
            robust,
        }
    }
}

impl ExactPlan {
    /// End of the motion (start of the final rest) \[s\].
    pub fn motion_end(&self) -> f64 {
        self.arcs.last().map_or(0.0, |a| a.t_start + a.duration)
    }

    fn locate(&self, t: f64) -> Option<(&SlidingArc, f64)> {
        let a = self.arcs.iter().find(|a| t <= a.t_start + a.duration)?;
        Some((a, ((t - a.t_start) / a.duration).clamp(0.0, 1.0)))
    }

    /// The planned control `u(t)` \[V\]; `0` on the final rest.
    pub fn control(&self, t: f64) -> f64 {
        match self.locate(t) {
            Some((a, s)) => a.solution.control(&a.problem, s).map_or(f64::NAN, |u| u[0]),
            None => 0.0,
        }
    }

    /// The planned state `[θm, θm', Γ, Γ']` at `t`.
    pub fn state(&self, t: f64) -> DVector<f64> {
        match self.locate(t) {
            Some((a, s)) => a.solution.state(s).rows(0, 4).into_owned(),
            None => DVector::from_column_slice(&XF),
        }
    }

    /// The sensitivity `∂x/∂c` at `t` (robust plans; zeros otherwise and on the rest).
    pub fn sensitivity(&self, t: f64) -> DVector<f64> {
        match self.locate(t) {
            Some((a, s)) if self.robust => a.solution.sensitivity(s).rows(0, 4).into_owned(),
            _ => DVector::zeros(4),
        }
    }

    /// The arc structure, with the final rest.
    pub fn structure(&self) -> Vec<PlannedArc> {
        let mut out: Vec<PlannedArc> = self
            .arcs
            .iter()
            .map(|a| PlannedArc {
                mode: a.mode,
                t_start: a.t_start,
                t_end: a.t_start + a.duration,
            })
            .collect();
        let end = self.motion_end();
        if end < self.tf {
            out.push(PlannedArc {
                mode: Mode::Stuck,
                t_start: end,
                t_end: self.tf,
            });
        }
        out
    }

    /// Times where the control may jump (the arc ends).
    pub fn breakpoints(&self) -> Vec<f64> {
        self.arcs.iter().map(|a| a.t_start + a.duration).collect()
    }

    /// The plan as a plan of the generic layer (a copy).
    pub fn to_generic(&self) -> FrictionPlan<FlexibleLink> {
        FrictionPlan {
            arcs: self
                .arcs
                .iter()
                .map(|a| generic::PlannedArc {
                    mode: arc_mode(a.mode),
                    t_start: a.t_start,
                    duration: a.duration,
                    problem: a.problem.clone(),
                    solution: a.solution.clone(),
                })
                .collect(),
            tf: self.tf,
            xf: XF.to_vec(),
            cost: self.cost,
            residual_norm: self.residual_norm,
            counters: self.counters,
            after_stick: None,
        }
    }

    /// Checks that the plan is consistent with the exact plant with stiction
    /// ([`FrictionPlan::check_modes`] on 400 points per arc: the motor breaks away at the start
    /// and at every reversal, the velocity keeps the arc's sign inside every arc, every rest is
    /// held, and so is the final rest), and that the motion ends by `tf`. Returns a description
    /// of the first violation.
    pub fn check_modes(&self) -> Result<(), String> {
        if self.motion_end() > self.tf + 1e-9 {
            return Err(format!(
                "the motion ends at {:.4} s, after tf = {}",
                self.motion_end(),
                self.tf
            ));
        }
        self.to_generic()
            .check_modes(&FlexibleLink::default(), 400)
            .map_err(|e| e.to_string())
    }

    /// Applies the plan to the exact plant with stiction with link stiffness `c`, from `0` to
    /// `tf + 5 s` (`u = 0` after the motion).
    pub fn simulate(&self, c: f64) -> Result<StickSlipSimulation, ExactFrictionError> {
        Ok(stick_slip::apply_plan(
            c,
            self.tf,
            self.breakpoints(),
            |t| self.control(t),
        )?)
    }

    /// Peak residual vibration `max |Γ|/c` over `[tf, tf + 5 s]` on the exact plant.
    pub fn peak_residual(&self, c: f64) -> Result<f64, ExactFrictionError> {
        let sim = self.simulate(c)?;
        Ok(crate::cases::flexible_link::peak_residual_vibration(
            &sim.trajectory,
            self.tf,
            c,
        ))
    }
}

/// Options of the exact-friction planners.
#[derive(Clone, Debug)]
pub struct ExactOptions {
    /// Shooting settings of a single arc (default 8 uniform intervals, tsit45).
    pub shooting: ShootingOptions,
    /// Shooting settings per arc of a multi-arc solve (default 4 intervals per arc).
    pub multi_arc: ShootingOptions,
    /// End of the horizon (default 2 s).
    pub tf: f64,
    /// Initial homotopy step of [`robust`] (default 0.1).
    pub initial_step: f64,
    /// Smallest homotopy step of [`robust`] before giving up (default 1e-4).
    pub min_step: f64,
    /// Most homotopy steps of [`robust`] (default 200).
    pub max_steps: usize,
    /// Homotopy step below which [`robust`] turns a degenerate reversal into a rest arc
    /// (default 1e-3).
    pub rest_insertion_step: f64,
}

impl Default for ExactOptions {
    fn default() -> Self {
        Self {
            shooting: ShootingOptions {
                nodes: Nodes::Uniform(8),
                ..Default::default()
            },
            multi_arc: ShootingOptions {
                nodes: Nodes::Uniform(4),
                ..Default::default()
            },
            tf: FINAL_TIME,
            initial_step: 0.1,
            min_step: 1e-4,
            max_steps: 200,
            rest_insertion_step: 1e-3,
        }
    }
}

impl ExactOptions {
    /// The generic planner's options: these shooting settings, the default coarse-to-fine
    /// recipe and σ-ramp, forward first, the directions `free` of `S(tf)` left free.
    pub fn plan_options(&self, free: Vec<FreeDirection>) -> PlanOptions {
        PlanOptions {
            shooting: self.shooting.clone(),
            multi_arc: self.multi_arc.clone(),
            coarse: Some(CoarseToFine::default()),
            robust: RobustOptions::default(),
            free_directions: free,
            first_direction: Some(ArcMode::Forward),
            ..PlanOptions::default()
        }
    }
}

const XF: [f64; 4] = [std::f64::consts::FRAC_PI_2, 0.0, 0.0, 0.0];

/// The task of test case II: from rest at 0 to rest at `[π/2, 0, 0, 0]` by `tf`, desensitized
/// w.r.t. `c` when `robust`.
pub fn task(tf: f64, robust: bool) -> FrictionTask {
    FrictionTask {
        x0: vec![0.0; 4],
        xf: XF.to_vec(),
        tf,
        desensitize: if robust { vec!["c".into()] } else { Vec::new() },
    }
}

/// The link's recipe for its robust plan: the rest position `S_θm` is left free.
pub fn rest_position_free() -> FreeDirection {
    FreeDirection {
        direction: vec![1.0, 0.0, 0.0, 0.0],
        reason: "the rest position: with S_θm(tf) = 0 as well, all four sensitivities must \
                 vanish before the stick, and the plan that does so reverses inside the stiction \
                 band, which the real plant cannot follow"
            .into(),
    }
}

/// The after-stick conditions of the link arriving forward at `x_f`, generated by AD
/// ([`after_stick_conditions`]), with the directions `free` left free as well: without them
/// `S_θm = S_Γ = 0` and `S_Γ' = c S_θm'`.
pub fn after_stick(free: &[FreeDirection]) -> Result<AfterStick, ExactFrictionError> {
    Ok(after_stick_conditions(
        &FlexibleLink::default(),
        &XF,
        &[0.0],
        1.0,
        free,
    )?)
}

/// The problem of one sliding arc with friction level `sign` (±1 for the exact modes), desensitized
/// w.r.t. `c` when `robust`, with the after-stick conditions `Ξ S = 0` at its end (see the
/// module docs).
pub fn arc_problem(
    sign: f64,
    duration: Duration,
    robust: bool,
) -> Result<Problem<ArcPlant>, ExactFrictionError> {
    mode_problem(Friction::Sliding { sign }, duration, robust)
}

/// The problem of one arc with the friction model `friction` ([`Friction::Sliding`],
/// [`Friction::Held`] or a smoothed one), as [`arc_problem`].
pub fn mode_problem(
    friction: Friction,
    duration: Duration,
    robust: bool,
) -> Result<Problem<ArcPlant>, ExactFrictionError> {
    let model = match friction {
        Friction::Sliding { sign } => FrictionModel::Sliding { sign },
        Friction::Held => FrictionModel::Stuck,
        Friction::Tanh { eps } => FrictionModel::Tanh { eps },
        Friction::Sqrt { eps } => FrictionModel::Sqrt { eps },
        Friction::Exact => {
            return Err(ProblemError::InvalidParameter {
                name: "friction".into(),
                value: f64::NAN,
                reason: "an arc needs one mode of the exact friction, not the switching sign",
            }
            .into());
        }
    };
    let after = if robust {
        Some(after_stick(&[])?)
    } else {
        None
    };
    Ok(generic::arc_problem_with(
        &FlexibleLink::default(),
        model,
        duration,
        0.0,
        None,
        &[0.0; 4],
        &XF,
        if robust { &["c"] } else { &[] },
        after.as_ref(),
    )?)
}

/// The arc problem of [`robust_vibration`]: the free-duration forward arc, desensitized w.r.t.
/// `c`, with the after-stick conditions and the rest position left free
/// ([`rest_position_free`]): `S_Γ = 0` and `S_Γ' = c S_θm'` at its end.
pub fn vibration_problem() -> Result<Problem<ArcPlant>, ExactFrictionError> {
    let after = after_stick(&[rest_position_free()])?;
    Ok(generic::arc_problem_with(
        &FlexibleLink::default(),
        FrictionModel::FORWARD,
        Duration::Free,
        0.0,
        None,
        &[0.0; 4],
        &XF,
        &["c"],
        Some(&after),
    )?)
}

/// The nominal plan that slides forward over the whole horizon (a local extremal when the free
/// optimum rests, kept for comparison): [`generic::plan_over_horizon`].
pub fn nominal_moving(options: &ExactOptions) -> Result<ExactPlan, ExactFrictionError> {
    let plan = generic::plan_over_horizon(
        &FlexibleLink::default(),
        &task(options.tf, false),
        &options.plan_options(Vec::new()),
    )?;
    Ok(plan.into())
}

/// The exact-friction nominal plan: one forward arc of free duration `T*` (fixed by `H ≡ 0`),
/// then rest, by [`generic::plan_nominal`] (coarse to fine, `docs/performance.md`, "Test case
/// II, exact friction"). When `T*` exceeds the horizon the arc is solved with `T = tf` instead.
pub fn nominal(options: &ExactOptions) -> Result<ExactPlan, ExactFrictionError> {
    let plan = generic::plan_nominal(
        &FlexibleLink::default(),
        &task(options.tf, false),
        &options.plan_options(Vec::new()),
    )?;
    Ok(plan.into())
}

/// The robust plan that slides forward all the time (friction `+μr` everywhere), with free
/// duration and `Ξ S = 0` at its end: the start of [`robust`]. It is not a plan for the exact
/// plant when its velocity changes sign.
pub fn robust_one_mode(options: &ExactOptions) -> Result<ExactPlan, ExactFrictionError> {
    let solver = MultipleShooting::new(options.shooting.clone())?;
    let robust = arc_problem(1.0, Duration::Free, true)?;
    let nominal_plan = nominal(options)?;
    let s = solver.solve(
        &robust.nominal(),
        &Guess::Solution(&nominal_plan.arcs[0].solution),
    )?;
    let plan = ramp_from_nominal(&robust, s, &solver, &RobustOptions::default())
        .map_err(|e| ExactFrictionError::Robust(Box::new(e)))?;
    let mut counters = nominal_plan.counters;
    counters.add(&plan.counters);
    let duration = plan.robust.state(0.0)[4];
    Ok(ExactPlan {
        cost: plan.robust.cost,
        residual_norm: plan.robust.residual_norm,
        counters,
        arcs: vec![SlidingArc {
            mode: Mode::SlidingForward,
            t_start: 0.0,
            duration,
            problem: robust,
            solution: plan.robust,
        }],
        tf: options.tf,
        robust: true,
    })
}

/// The robust plan that keeps the residual vibration insensitive to `c`: one forward arc of
/// free duration ending in a stick, with the after-stick conditions generated by AD and the rest
/// position `S_θm` left free ([`rest_position_free`]), so that after the stick's saltation
/// `S_θm' = S_Γ = S_Γ' = 0`. By [`generic::plan_robust`]: the σ-ramp of those conditions from
/// the nominal plan, coarse to fine (`docs/performance.md`, "Test case II, exact friction"). It
/// slides forward all the time, so it is a plan for the exact plant with stiction
/// ([`ExactPlan::check_modes`] holds).
///
/// `S_θm(tf) = 0` is left out on purpose: for a plan that ends in a stick it forces all four
/// sensitivities to vanish before the stick (see [`crate::cases::direct_friction`]), and the
/// plan that does so reverses ([`robust_one_mode`]), which the exact plant cannot follow.
pub fn robust_vibration(options: &ExactOptions) -> Result<ExactPlan, ExactFrictionError> {
    let plan = generic::plan_robust(
        &FlexibleLink::default(),
        &task(options.tf, true),
        &options.plan_options(vec![rest_position_free()]),
    )?;
    let result = ExactPlan::from(plan);
    if result.motion_end() > options.tf {
        return Err(ExactFrictionError::NotConverged {
            stage: "robust plan (its motion does not fit in the horizon)",
            residual: result.residual_norm,
        });
    }
    Ok(result)
}

/// The arc structure of a smoothed-friction plan (real time, state `[θm, θm', Γ, Γ', …]`): where
/// `|θm'| ≤ threshold` the motor is taken to rest, elsewhere it slides in the direction of `θm'`
/// ([`generic::structure_of`]). Arcs shorter than `min_duration` are merged into their
/// neighbours. The final rest (from the last sliding arc to `tf`) is not listed.
pub fn structure_of(plan: &Solution, threshold: f64, min_duration: f64) -> Vec<PlannedArc> {
    generic::structure_of(plan, 1, threshold, min_duration)
        .into_iter()
        .map(|a| PlannedArc {
            mode: link_mode(a.mode),
            t_start: a.t_start,
            t_end: a.t_end,
        })
        .collect()
}

/// The robust exact-friction plan with the arc structure `arcs` (as from [`structure_of`] on a
/// smoothed robust plan), solved directly by multi-arc shooting from the smoothed plan `guess`
/// (real time, augmented with the sensitivities w.r.t. `c`), by
/// [`generic::plan_from_structure`] with the after-stick conditions of [`after_stick`].
/// Reversals and stops get `θm' = 0` and `∂θm'/∂c = 0`; breakaways from a rest are continuous.
pub fn robust_from_structure(
    arcs: &[PlannedArc],
    guess: &Solution,
    options: &ExactOptions,
) -> Result<ExactPlan, ExactFrictionError> {
    if arcs.is_empty() || guess.augmented_states() != 8 {
        return Err(ExactFrictionError::InvalidStructure {
            arcs: arcs.len(),
            augmented_states: guess.augmented_states(),
        });
    }
    let spans: Vec<ArcSpan> = arcs
        .iter()
        .map(|a| ArcSpan {
            mode: arc_mode(a.mode),
            t_start: a.t_start,
            t_end: a.t_end,
        })
        .collect();
    let after = after_stick(&[])?;
    let plan = generic::plan_from_structure(
        &FlexibleLink::default(),
        &task(options.tf, true),
        &options.plan_options(Vec::new()),
        &spans,
        guess,
        Some(&after),
    )?;
    Ok(plan.into())
}

/// One piece of the homotopy: an arc with its friction moving from `sign_start` to its mode's
/// sign as the local parameter goes from 0 to 1, and its guess: the part `range` of `solution`.
#[derive(Clone, Debug)]
struct Piece {
    mode: Mode,
    sign_start: f64,
    lambda_start: f64,
    solution: Solution,
    range: (f64, f64),
}

impl Piece {
    fn friction(&self, lambda: f64) -> Friction {
        if self.mode == Mode::Stuck {
            Friction::Held
        } else {
            Friction::Sliding {
                sign: self.sign(lambda),
            }
        }
    }

    fn sign(&self, lambda: f64) -> f64 {
        let end = self.mode.sign();
        let local = if self.lambda_start >= 1.0 {
            1.0
        } else {
            ((lambda - self.lambda_start) / (1.0 - self.lambda_start)).clamp(0.0, 1.0)
        };
        self.sign_start + (end - self.sign_start) * local
    }
}

/// A junction of the homotopy: the reversal sensitivity target moves from `start` to 0.
#[derive(Clone, Copy, Debug)]
struct Reversal {
    start: f64,
    lambda_start: f64,
}

impl Reversal {
    fn target(&self, lambda: f64) -> f64 {
        if self.lambda_start >= 1.0 {
            return 0.0;
        }
        let local = ((lambda - self.lambda_start) / (1.0 - self.lambda_start)).clamp(0.0, 1.0);
        self.start * (1.0 - local)
    }
}

/// Index of `S_θm'` in an arc's augmented state `[x, T, t, S_x, S_T, S_t]`.
const S_VELOCITY: usize = 7;

/// The junction rules of a reversal whose sensitivity target is `target`
/// ([`switching_rules`] with `S_θm'⁻ = target`).
fn junction_rules(target: f64) -> Vec<Junction> {
    let mut rules = switching_rules(4, 1, 1);
    rules[S_VELOCITY] = Junction::Interior(target);
    rules
}

fn assemble(
    pieces: &[Piece],
    lambda: f64,
    tf: f64,
    residual_norm: f64,
    counters: SolveCounters,
) -> Result<ExactPlan, ExactFrictionError> {
    let mut arcs = Vec::with_capacity(pieces.len());
    let mut t = 0.0;
    let mut cost = 0.0;
    for p in pieces {
        let duration = p.solution.state(0.0)[4];
        cost += p.solution.cost;
        arcs.push(SlidingArc {
            mode: p.mode,
            t_start: t,
            duration,
            problem: mode_problem(p.friction(lambda), Duration::Free, true)?,
            solution: p.solution.clone(),
        });
        t += duration;
    }
    Ok(ExactPlan {
        arcs,
        tf,
        cost,
        residual_norm,
        counters,
        robust: true,
    })
}

/// Splits every piece whose velocity changes sign inside it (at λ) and inserts the reversal
/// junctions, in time order.
fn split_pieces(
    pieces: Vec<Piece>,
    reversals: Vec<Reversal>,
    lambda: f64,
) -> (Vec<Piece>, Vec<Reversal>) {
    let mut out = Vec::with_capacity(pieces.len());
    let mut junctions = Vec::with_capacity(reversals.len());
    for (i, p) in pieces.into_iter().enumerate() {
        let zeros = if p.mode == Mode::Stuck {
            Vec::new()
        } else {
            velocity_zeros(&p.solution, 1)
        };
        if zeros.is_empty() {
            out.push(p);
        } else {
            let sign_now = p.sign(lambda);
            let mut bounds = vec![0.0];
            bounds.extend(zeros.iter().copied());
            bounds.push(1.0);
            for k in 0..bounds.len() - 1 {
                let (sa, sb) = (bounds[k], bounds[k + 1]);
                let mode = if p.solution.state(0.5 * (sa + sb))[1] > 0.0 {
                    Mode::SlidingForward
                } else {
                    Mode::SlidingBackward
                };
                out.push(Piece {
                    mode,
                    sign_start: sign_now,
                    lambda_start: lambda,
                    solution: p.solution.clone(),
                    range: (sa, sb),
                });
                if k + 2 < bounds.len() {
                    junctions.push(Reversal {
                        start: p.solution.evaluate(sb)[S_VELOCITY],
                        lambda_start: lambda,
                    });
                }
            }
        }
        if let Some(r) = reversals.get(i) {
            junctions.push(*r);
        }
    }
    (out, junctions)
}

/// The exact-friction robust plan, by the structure-adaptive friction homotopy described in the
/// module docs, on the [`crate::continuation::Driver`]. On failure,
/// [`ExactFrictionError::Stalled`] carries the last converged plan.
pub fn robust(options: &ExactOptions) -> Result<ExactPlan, ExactFrictionError> {
    let start = robust_one_mode(options)?;
    let solver = MultiArc::new(options.multi_arc.clone())?;
    let first = Structure {
        pieces: vec![Piece {
            mode: Mode::SlidingForward,
            sign_start: 1.0,
            lambda_start: 0.0,
            solution: start.arcs[0].solution.clone(),
            range: (0.0, 1.0),
        }],
        reversals: Vec::new(),
        residual: start.residual_norm,
        attempt: None,
    };
    let homotopy = FrictionHomotopy {
        solver: &solver,
        counters: start.counters,
        initial_step: options.initial_step,
        rest_insertion_step: options.rest_insertion_step,
        inserted_rest: false,
    };
    let rule = StepRule {
        initial: options.initial_step,
        min: options.min_step,
        max: 0.25,
        growth: 1.5,
        shrink: 0.5,
        easy_iterations: None,
        max_steps: options.max_steps,
    };
    let mut driver = Driver::new(homotopy, 0.0, first, rule, DriverSettings::default());
    let stopped = driver.advance_to(1.0);
    let (lambda, step) = (driver.value(), driver.step());
    let (homotopy, last) = driver.into_parts();
    let counters = homotopy.counters;
    match stopped {
        Ok(()) => assemble(&last.pieces, 1.0, options.tf, last.residual, counters),
        Err(_) => Err(ExactFrictionError::Stalled {
            lambda,
            step,
            last_good: Box::new(assemble(
                &last.pieces,
                lambda,
                options.tf,
                last.residual,
                counters,
            )?),
        }),
    }
}

/// A point of the friction homotopy: the arc structure with its solutions.
#[derive(Clone, Debug)]
struct Structure {
    pieces: Vec<Piece>,
    reversals: Vec<Reversal>,
    residual: f64,
    /// How the solve that produced it ended (`None` for the start).
    attempt: Option<Attempt>,
}

/// The friction homotopy of [`robust`]: the friction of every reversed piece from its parent's
/// sign to its own, the reversal sensitivities to zero; the structure split wherever a new sign
/// change of `θm'` appears ([`Homotopy::restructure`]) and, once, the shortest interior sliding
/// piece turned into a rest when the step has shrunk below
/// [`ExactOptions::rest_insertion_step`] ([`Homotopy::rescue`]).
struct FrictionHomotopy<'a> {
    solver: &'a MultiArc,
    counters: SolveCounters,
    initial_step: f64,
    rest_insertion_step: f64,
    inserted_rest: bool,
}

impl Homotopy for FrictionHomotopy<'_> {
    type Point = Structure;
    type Error = FrictionPlanError;

    fn parameter(&self) -> &'static str {
        "λ"
    }

    fn solve(
        &mut self,
        next: f64,
        predictor: Predictor<'_, Structure>,
    ) -> Result<Structure, FrictionPlanError> {
        let current = predictor.current();
        let pieces = &current.pieces;
        let arcs: Vec<Problem<ArcPlant>> = pieces
            .iter()
            .map(|p| {
                mode_problem(p.friction(next), Duration::Free, true).map_err(|e| match e {
                    ExactFrictionError::Problem(e) => FrictionPlanError::Problem(e),
                    _ => FrictionPlanError::InvalidTask {
                        what: "an arc problem of the friction homotopy",
                    },
                })
            })
            .collect::<Result<_, _>>()?;
        let junctions: Vec<Vec<Junction>> = current
            .reversals
            .iter()
            .zip(pieces)
            .map(|(r, p)| {
                if p.mode == Mode::Stuck {
                    breakaway_rules(4, 1)
                } else {
                    junction_rules(r.target(next))
                }
            })
            .collect();
        let guess_fns: Vec<_> = pieces
            .iter()
            .map(|p| {
                generic::structure::sub_arc_guess(
                    &p.solution,
                    p.range,
                    4,
                    1,
                    ArcMode::Forward,
                    false,
                    1,
                )
            })
            .collect();
        let guesses: Vec<Guess> = guess_fns.iter().map(|g| Guess::Function(g)).collect();
        let s = self.solver.solve(&arcs, &junctions, &guesses)?;
        self.counters.add(&s.counters);
        let mut out = current.clone();
        out.attempt = Some(Attempt {
            converged: s.converged(),
            iterations: s.counters.newton_iterations,
            residual_norm: s.residual_norm,
            termination: s.termination,
        });
        if s.converged() {
            out.residual = s.residual_norm;
            self.counters.continuation_steps += 1;
            for (p, sol) in out.pieces.iter_mut().zip(s.arcs) {
                p.solution = sol;
                p.range = (0.0, 1.0);
            }
        }
        Ok(out)
    }

    fn assess(&self, point: &Structure) -> Attempt {
        point.attempt.unwrap_or(Attempt {
            converged: true,
            iterations: 0,
            residual_norm: point.residual,
            termination: Termination::Converged,
        })
    }

    fn restructure(&mut self, lambda: f64, point: &mut Structure) -> bool {
        let pieces = std::mem::take(&mut point.pieces);
        let reversals = std::mem::take(&mut point.reversals);
        (point.pieces, point.reversals) = split_pieces(pieces, reversals, lambda);
        !point.pieces.iter().all(|p| p.range == (0.0, 1.0))
    }

    fn rescue(&mut self, lambda: f64, step: f64, point: &mut Structure) -> Option<f64> {
        if step >= self.rest_insertion_step || self.inserted_rest {
            return None;
        }
        // The homotopy stalls where a reversal degenerates: the motor should stop and be
        // held instead. Turn the shortest interior sliding piece into a rest arc.
        let pieces = &mut point.pieces;
        let interior = (1..pieces.len().saturating_sub(1))
            .filter(|&i| pieces[i].mode != Mode::Stuck)
            .min_by(|&a, &b| {
                let da = pieces[a].solution.state(0.0)[4];
                let db = pieces[b].solution.state(0.0)[4];
                da.total_cmp(&db)
            })?;
        pieces[interior].mode = Mode::Stuck;
        pieces[interior].lambda_start = lambda;
        self.inserted_rest = true;
        Some(self.initial_step)
    }
}
