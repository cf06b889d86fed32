//! Exact-friction planning for any [`FrictionPlant`]: sequences of sliding arcs and rests,
//! solved as multi-arc problems with the switching times as unknowns.
//!
//! With the exact `sign(w)` of the slip velocity `w` the Hamiltonian system is smooth only
//! between the switching surfaces `w = 0`. An extremal is a sequence of arcs, each sliding forward
//! or backward ([`FrictionModel::Sliding`]) or stuck ([`FrictionModel::Stuck`], the holding force
//! of [`crate::friction::holding_force`]); each arc is a [`TimedArc`] problem of
//! [`WithFriction`] whose duration is an unknown, and the arcs are joined by the junction
//! conditions of [`crate::multi_arc`]:
//!
//! * **states** are continuous and the switching condition `w(τ⁻) = 0` holds at a reversal or a
//!   stop (an interior-point constraint, [`Junction::Interior`]);
//! * **costates** are continuous except `λ_w`, which jumps by a free multiplier
//!   (`λ⁺ = λ⁻ - ν ∇g` for `g = w`); `ν` is fixed by `H⁺ = H⁻`, which the free durations give
//!   ([`Junction::Restart`] with the real time `e` continuous, [`TimedArc`]: `H = -λ_e` on every
//!   arc, zero when the end time is free, a shared unknown when the plan ends at `tf`);
//! * **at a stop** (a sliding arc that sticks) of a plant whose friction acts on the slip velocity
//!   alone, the sensitivities cross the stick's saltation matrix, `S_w⁺ = 0` ([`stop_rules`]);
//! * **sensitivities** (robust plans): at every reversal also `S_w(τ⁻) = 0`. The switching time
//!   then does not move with the parameter (`∂τ/∂η = -S_w/w' = 0`), so the saltation term
//!   `(f⁺ - f⁻) ∂τ/∂η` vanishes and `S` is continuous; a breakaway from a rest happens at a time
//!   the control chooses, so everything but the new arc's duration is continuous there;
//! * **after a final stick** the robust condition is not `S⁻ = 0`: the saltation matrix `Ξ` of
//!   the stick maps `S⁻` to `S⁺ = Ξ S⁻` and only `S⁺ = 0` is needed. The conditions are generated
//!   from the plant ([`conditions`]): for dynamics affine in the friction force
//!   `Ξ = I - b eᵀ_w / b_w` with `b = ∂f/∂F`, so `Ξ S⁻ = 0` asks `n - 1` independent linear
//!   conditions ([`crate::hybrid::saltation::independent_rows`]) and leaves the component of `S⁻`
//!   along `b` free ([`crate::problem::Problem::set_sensitivity_linear`]). For the flexible link
//!   they are `S_θm = S_Γ = 0`, `S_Γ' = c S_θm'`; for the cart of
//!   [`crate::cases::cart_friction`] `S_xc = S_xp = S_vp = 0` with `S_vc` free.
//!   [`PlanOptions::free_directions`] leaves further directions of `S(tf)` free (the rest
//!   position, for the link), and the plan reports every free direction with its reason
//!   ([`AfterStick`]).
//!
//! The structure is found automatically ([`structure`]): the planner solves the plan that slides
//! in the first arc's direction all the time, reads where its slip velocity changes sign and where
//! the drive leaves or stays inside the stiction band, and re-solves that structure by multi-arc
//! shooting; rests at the end (a free-duration optimum shorter than the horizon) and in the interior
//! (a reversal whose drive stays inside the band) become stuck arcs. [`FrictionPlan::structure`]
//! reports the arcs found (mode, start, end).
//!
//! The solves run coarse to fine with loose Jacobians ([`CoarseToFine`]): the free-duration arc
//! (or the σ-ramp of the sensitivity conditions, [`crate::robust`]) on 4 intervals with
//! integration at 1e-6, Newton at 1e-4 and Jacobians integrated at 1e-3 to 1e-4, then one Newton
//! polish at the tolerances of [`PlanOptions::shooting`] with Jacobians at 1e-6. That is what
//! makes the link's robust plan take 40 ms instead of 400 ms.

mod arc;
pub mod conditions;
mod single;
pub mod structure;

use nalgebra::DVector;
use serde::{Deserialize, Serialize};

use crate::friction::{FrictionModel, FrictionPlant, WithFriction, holding_force};
use crate::hybrid::saltation::SaltationError;
use crate::multi_arc::Junction;
use crate::problem::Problem;
use crate::problem::ProblemError;
use crate::robust::RobustOptions;
use crate::shooting::ShootingError;
use crate::shooting::{Nodes, ShootingOptions};
use crate::solution::{Solution, SolveCounters};

pub use arc::{TimedArc, timed_arc_problem};
pub use conditions::{AfterStick, FreeDirection};
pub use single::{
    arc_problem_with, plan_nominal, plan_over_horizon, plan_robust, plan_robust_one_mode,
};
pub use structure::{plan_from_structure, structure_of};

/// The friction mode of one arc of a plan.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum ArcMode {
    /// Sliding with `w > 0`, `F = +Fc`.
    Forward,
    /// Sliding with `w < 0`, `F = -Fc`.
    Backward,
    /// Stuck: `w = 0`, `F = F_h`.
    Stuck,
}

impl ArcMode {
    /// `+1`, `-1`, or `0` for a rest.
    pub fn sign(self) -> f64 {
        match self {
            ArcMode::Forward => 1.0,
            ArcMode::Backward => -1.0,
            ArcMode::Stuck => 0.0,
        }
    }

    /// The friction model of the mode.
    pub fn model(self) -> FrictionModel {
        match self {
            ArcMode::Forward => FrictionModel::FORWARD,
            ArcMode::Backward => FrictionModel::BACKWARD,
            ArcMode::Stuck => FrictionModel::Stuck,
        }
    }

    /// The sliding mode in the direction of `v` (`Forward` for `v ≥ 0`).
    pub fn sliding(v: f64) -> ArcMode {
        if v < 0.0 {
            ArcMode::Backward
        } else {
            ArcMode::Forward
        }
    }
}

/// One arc of a plan's structure, in real time.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ArcSpan {
    /// The friction mode on the arc.
    pub mode: ArcMode,
    /// Start time \[s\].
    pub t_start: f64,
    /// End time \[s\].
    pub t_end: f64,
}

/// The plant of one arc: the friction plant in one mode, on scaled time, with the arc's duration
/// and the real time as states ([`TimedArc`]).
pub type ModePlant<P> = TimedArc<WithFriction<P>>;

/// The rest-to-rest task of a friction plan.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FrictionTask {
    /// Initial state (at rest: its slip velocity is 0).
    pub x0: Vec<f64>,
    /// Final state (at rest).
    pub xf: Vec<f64>,
    /// End of the horizon \[s\]; the control is 0 after it.
    pub tf: f64,
    /// Parameters to desensitize in robust plans (names of the plant's parameters).
    pub desensitize: Vec<String>,
}

/// Tolerances of the coarse-to-fine recipe (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct CoarseToFine {
    /// Shooting intervals of the coarse solves (default 4).
    pub intervals: usize,
    /// Integration tolerance of the coarse solves (default 1e-6).
    pub integration: f64,
    /// Newton tolerance of the coarse solves (default 1e-4).
    pub newton: f64,
    /// Jacobian integration tolerance of the coarse free-duration solve (default 1e-4).
    pub jacobian: f64,
    /// Jacobian integration tolerance of the coarse σ-ramp (default 1e-3).
    pub ramp_jacobian: f64,
    /// Jacobian integration tolerance of the fine polish (default 1e-6).
    pub fine_jacobian: f64,
}

impl Default for CoarseToFine {
    fn default() -> Self {
        Self {
            intervals: 4,
            integration: 1e-6,
            newton: 1e-4,
            jacobian: 1e-4,
            ramp_jacobian: 1e-3,
            fine_jacobian: 1e-6,
        }
    }
}

/// Options of the exact-friction planners.
#[derive(Clone, Debug)]
pub struct PlanOptions {
    /// Shooting settings of a single arc (default 8 uniform intervals).
    pub shooting: ShootingOptions,
    /// Shooting settings per arc of a multi-arc solve (default 4 intervals per arc).
    pub multi_arc: ShootingOptions,
    /// The coarse-to-fine recipe (`None`: every solve at the tolerances of `shooting`).
    pub coarse: Option<CoarseToFine>,
    /// The σ-ramp of the robust plans.
    pub robust: RobustOptions,
    /// Directions of `S(tf)` (per desensitized parameter, length `n`) left free by the robust
    /// after-stick conditions, each with the reason reported in [`AfterStick`].
    pub free_directions: Vec<FreeDirection>,
    /// Direction of the first arc (default: the sign of `xf - x0` along the state integrated by
    /// the slip velocity, forward when that is not decided).
    pub first_direction: Option<ArcMode>,
    /// Most re-solves of the structure (default 4).
    pub max_structure_passes: usize,
}

impl Default for PlanOptions {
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
            coarse: Some(CoarseToFine::default()),
            robust: RobustOptions::default(),
            free_directions: Vec::new(),
            first_direction: None,
            max_structure_passes: 4,
        }
    }
}

/// Errors of the exact-friction planners.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum FrictionPlanError {
    /// Building an arc problem failed.
    #[error(transparent)]
    Problem(#[from] ProblemError),
    /// A shooting solve failed outright.
    #[error(transparent)]
    Shooting(#[from] ShootingError),
    /// The σ-ramp of the robust conditions failed.
    #[error("robust σ-ramp: {0}")]
    Robust(#[source] Box<crate::error::Error>),
    /// The saltation matrix of the final stick could not be formed.
    #[error("after-stick conditions: {0}")]
    Saltation(#[from] SaltationError),
    /// A solve did not converge.
    #[error("{stage} did not converge (residual {residual:e})")]
    NotConverged {
        /// Which solve.
        stage: &'static str,
        /// Its last residual.
        residual: f64,
    },
    /// The task is not a rest-to-rest task of the plant.
    #[error("invalid task: {what}")]
    InvalidTask {
        /// What is wrong.
        what: &'static str,
    },
    /// A plan violates the mode rules of the exact plant.
    #[error("arc {arc} ({mode:?}) is inconsistent with the exact plant at t = {time:.4} s: {what}")]
    Inconsistent {
        /// Index of the arc.
        arc: usize,
        /// Its mode.
        mode: ArcMode,
        /// Where.
        time: f64,
        /// Which rule fails.
        what: &'static str,
    },
    /// The structure did not settle within [`PlanOptions::max_structure_passes`] re-solves.
    #[error("the arc structure did not settle after {passes} passes")]
    StructureUnsettled {
        /// Re-solves made.
        passes: usize,
    },
}

/// A solved arc of a plan, on scaled time `s ∈ [0, 1]`.
#[derive(Clone, Debug)]
pub struct PlannedArc<P: FrictionPlant + Clone> {
    /// The mode of the arc.
    pub mode: ArcMode,
    /// Start time \[s\].
    pub t_start: f64,
    /// Duration \[s\].
    pub duration: f64,
    /// The arc's problem.
    pub problem: Problem<ModePlant<P>>,
    /// The arc's solution on scaled time.
    pub solution: Solution,
}

/// An exact-friction plan: arcs, then rest until `tf`.
#[derive(Clone, Debug)]
pub struct FrictionPlan<P: FrictionPlant + Clone> {
    /// The arcs in time order (the final rest is implicit).
    pub arcs: Vec<PlannedArc<P>>,
    /// End of the horizon \[s\].
    pub tf: f64,
    /// The final (rest) state.
    pub xf: Vec<f64>,
    /// `J = Σ ∫ L dt` (the final rest with `u = 0` costs nothing).
    pub cost: f64,
    /// Largest residual of the final solve.
    pub residual_norm: f64,
    /// Work of the whole computation.
    pub counters: SolveCounters,
    /// The robust after-stick conditions (robust plans).
    pub after_stick: Option<AfterStick>,
}

impl<P: FrictionPlant + Clone> FrictionPlan<P> {
    /// True when the plan is desensitized.
    pub fn robust(&self) -> bool {
        self.after_stick.is_some()
    }

    /// End of the motion (start of the final rest) \[s\].
    pub fn motion_end(&self) -> f64 {
        self.arcs.last().map_or(0.0, |a| a.t_start + a.duration)
    }

    fn locate(&self, t: f64, right: bool) -> Option<(&PlannedArc<P>, f64)> {
        let a = if right {
            self.arcs.iter().find(|a| t < a.t_start + a.duration)?
        } else {
            self.arcs.iter().find(|a| t <= a.t_start + a.duration)?
        };
        Some((a, ((t - a.t_start) / a.duration).clamp(0.0, 1.0)))
    }

    fn control_at(&self, t: f64, right: bool) -> DVector<f64> {
        let m = self
            .arcs
            .first()
            .map_or(1, |a| a.problem.system().controls());
        match self.locate(t, right) {
            Some((a, s)) => a
                .solution
                .control(&a.problem, s)
                .unwrap_or_else(|_| DVector::from_element(m, f64::NAN)),
            None => DVector::zeros(m),
        }
    }

    /// The planned control `u(t)` (left-continuous at the switching times); `0` on the final rest.
    pub fn control(&self, t: f64) -> DVector<f64> {
        self.control_at(t, false)
    }

    /// The right-hand value `u(t⁺)` (differs from [`Self::control`] at switching times).
    pub fn control_right(&self, t: f64) -> DVector<f64> {
        self.control_at(t, true)
    }

    /// The planned state at `t` (the final state on the final rest).
    pub fn state(&self, t: f64) -> DVector<f64> {
        let n = self.xf.len();
        match self.locate(t, false) {
            Some((a, s)) => a.solution.state(s).rows(0, n).into_owned(),
            None => DVector::from_column_slice(&self.xf),
        }
    }

    /// The sensitivities `S(t) = ∂x/∂η` of a robust plan on its arcs (`n·q` values, parameter
    /// by parameter; left-continuous at the switching times). `None` for a nominal plan and on
    /// the final rest, where the stick's saltation has acted (the plan asks `Ξ S⁻ = 0` there,
    /// [`AfterStick`]).
    pub fn sensitivity(&self, t: f64) -> Option<DVector<f64>> {
        if !self.robust() {
            return None;
        }
        let (a, s) = self.locate(t, false)?;
        let (n, z) = (self.xf.len(), a.solution.sensitivity(s));
        let q = z.len() / (n + 2);
        Some(DVector::from_iterator(
            n * q,
            (0..q).flat_map(|j| z.rows(j * (n + 2), n).iter().copied().collect::<Vec<_>>()),
        ))
    }

    /// The arc structure, with the final rest.
    pub fn structure(&self) -> Vec<ArcSpan> {
        let mut out: Vec<ArcSpan> = self
            .arcs
            .iter()
            .map(|a| ArcSpan {
                mode: a.mode,
                t_start: a.t_start,
                t_end: a.t_start + a.duration,
            })
            .collect();
        let end = self.motion_end();
        if end < self.tf {
            out.push(ArcSpan {
                mode: ArcMode::Stuck,
                t_start: end,
                t_end: self.tf,
            });
        }
        out
    }

    /// Times where the control may jump (the arc ends, and `tf`).
    pub fn breakpoints(&self) -> Vec<f64> {
        let mut b: Vec<f64> = self.arcs.iter().map(|a| a.t_start + a.duration).collect();
        if b.last().is_none_or(|&e| e < self.tf) {
            b.push(self.tf);
        }
        b
    }

    /// Checks the plan against the mode rules of the exact plant with stiction (on `samples`
    /// points per arc): every sliding arc starts with the drive beyond the stiction band in its
    /// direction and keeps its slip velocity's sign inside; every stuck arc has its holding force
    /// inside the band; the final rest with `u = 0` is held; the motion ends by `tf`.
    pub fn check_modes(&self, plant: &P, samples: usize) -> Result<(), FrictionPlanError> {
        if let Some(last) = self.arcs.last()
            && self.motion_end() > self.tf + 1e-9
        {
            return Err(FrictionPlanError::Inconsistent {
                arc: self.arcs.len() - 1,
                mode: last.mode,
                time: self.motion_end(),
                what: "the motion ends after tf",
            });
        }
        let p = plant.nominal_parameters();
        let w = plant.slip_velocity();
        let fs = plant.stiction(&p);
        let samples = samples.max(2);
        for (i, a) in self.arcs.iter().enumerate() {
            let n = self.xf.len();
            let at = |s: f64| -> (DVector<f64>, DVector<f64>) {
                let x = a.solution.state(s).rows(0, n).into_owned();
                let u = a
                    .solution
                    .control(&a.problem, s)
                    .unwrap_or_else(|_| DVector::from_element(1, f64::NAN));
                (x, u)
            };
            let fail = |s: f64, what| FrictionPlanError::Inconsistent {
                arc: i,
                mode: a.mode,
                time: a.t_start + s * a.duration,
                what,
            };
            if a.mode == ArcMode::Stuck {
                for j in 0..=samples {
                    let s = j as f64 / samples as f64;
                    let (x, u) = at(s);
                    let fh: f64 = holding_force(plant, 0.0, x.as_slice(), u.as_slice(), &p);
                    if !(fh.abs() <= fs * (1.0 + 1e-9)) {
                        return Err(fail(s, "the holding force leaves the stiction band"));
                    }
                }
                continue;
            }
            let sign = a.mode.sign();
            let (x, u) = at(0.0);
            let fh: f64 = holding_force(plant, 0.0, x.as_slice(), u.as_slice(), &p);
            if !(sign * fh >= fs * (1.0 - 1e-9)) {
                return Err(fail(
                    0.0,
                    "the drive at the start does not leave the stiction band",
                ));
            }
            for j in 1..samples {
                let s = j as f64 / samples as f64;
                if !(sign * a.solution.state(s)[w] > 0.0) {
                    return Err(fail(s, "the slip velocity changes sign inside the arc"));
                }
            }
        }
        let zero = vec![
            0.0;
            self.arcs
                .first()
                .map_or(1, |a| a.problem.system().controls())
        ];
        let fh: f64 = holding_force(plant, 0.0, &self.xf, &zero, &p);
        if !(fh.abs() <= fs) {
            return Err(FrictionPlanError::Inconsistent {
                arc: self.arcs.len(),
                mode: ArcMode::Stuck,
                time: self.motion_end(),
                what: "the final rest with u = 0 is not held by stiction",
            });
        }
        Ok(())
    }
}

/// Junction rules at a reversal or a stop (`w⁻ = 0`, `λ_w` jumps, `T` restarts, the time `e`
/// continues; robust plans also `S_w⁻ = 0` for every desensitized parameter), for `n` plant
/// states and `q` desensitized parameters (augmented state `[x, T, e, S₁ (n + 2), …]`).
pub fn switching_rules(n: usize, w: usize, q: usize) -> Vec<Junction> {
    let mut rules = breakaway_rules(n, q);
    rules[w] = Junction::Interior(0.0);
    for j in 1..=q {
        rules[j * (n + 2) + w] = Junction::Interior(0.0);
    }
    rules
}

/// Junction rules where a sliding arc stops and a rest begins, for a plant whose friction acts
/// on the slip velocity alone (`∂f/∂F ∥ e_w`, as for the cart): `w⁻ = 0`, and in robust plans
/// the saltation of the stick, `S⁺ = (I − e_w e_wᵀ) S⁻`, i.e. `S_w⁺ = 0` with `λ_{S_w}⁻ = 0`
/// ([`Junction::Reset`]), everything else continuous. The stop time moves with the parameter;
/// the stick absorbs it (see [`conditions`]).
pub fn stop_rules(n: usize, w: usize, q: usize) -> Vec<Junction> {
    let mut rules = breakaway_rules(n, q);
    rules[w] = Junction::Interior(0.0);
    for j in 1..=q {
        rules[j * (n + 2) + w] = Junction::Reset(0.0);
    }
    rules
}

/// Junction rules where a rest ends (a breakaway at a time the control chooses): everything
/// continuous except the new arc's duration.
pub fn breakaway_rules(n: usize, q: usize) -> Vec<Junction> {
    let nz = (n + 2) * (1 + q);
    let mut rules = vec![Junction::Continuous; nz];
    rules[n] = Junction::Restart;
    for j in 1..=q {
        rules[j * (n + 2) + n] = Junction::Reset(0.0);
    }
    rules
}
