//! Exact-friction plans for test case II: sequences of sliding arcs and rest, solved as
//! multi-arc problems with the switching times as unknowns.
//!
//! With the exact `sign(θm')` the Hamiltonian system is smooth only between the switching
//! surfaces `θm' = 0`. An extremal is a sequence of arcs, each sliding forward or backward, with
//! rest (the motor held by stiction) where it stops for good. Each sliding arc is a
//! [`FreeTime`] problem of the plant with [`Friction::Sliding`]; the arcs are joined by the
//! junction conditions of [`crate::multi_arc`]:
//!
//! * **states** are continuous and the switching condition `θm'(τ⁻) = 0` holds;
//! * **costates** are continuous except `λ_θm'`, which jumps by a free multiplier
//!   (`λ⁺ = λ⁻ - ν ∇g` for `g = θm'`); `ν` is fixed by `H⁺ = H⁻`, which the free durations give
//!   (`H ≡ 0` on every arc);
//! * **sensitivities**: the robust plans also ask `∂θm'/∂c (τ⁻) = 0` at every reversal. The
//!   switching time then does not move with `c` (`∂τ/∂c = -S_θm'/θm'' = 0`), so the saltation
//!   term `(f⁺ - f⁻) ∂τ/∂c` vanishes and `S` is continuous. Without it the flow is not even
//!   differentiable in `c` at a reversal, because the optimal `u` jumps there (its costate does),
//!   and the two one-sided saltation matrices differ;
//! * **stuck arcs**: a plan ends when the motor arrives at `x_f` at rest. With `u = 0` the net
//!   drive is `-Γ/(k n) = 0`, inside the stiction band, so the motor stays held for the rest of the
//!   horizon at zero running cost (`L = u²/2 + (Γ/c)²/2 = 0`, `H = 0`). A robust plan only needs
//!   the perturbed plant to arrive at rest with the link relaxed; the arrival time may move.
//!   After the stick, the saltation matrix maps `S⁻` to `S⁺ = S⁻ - f⁻ (S_θm'⁻ / θm''⁻)`, which
//!   vanishes iff `S⁻ ∥ f⁻ = θm''⁻ [0, 1, 0, c]`. The terminal conditions are therefore
//!   `S_θm = S_Γ = 0` and `S_Γ' = c S_θm'` (a linear condition,
//!   [`crate::problem::Problem::set_sensitivity_linear`]), not `S = 0`.
//!
//! [`nominal`] and [`robust`] find the structure by continuation: [`nominal`] solves the
//! forward arc with free duration (the optimum rests after it when the duration is below `tf`);
//! [`robust`] starts from the robust plan that slides forward all the time, splits it where
//! `θm'` changes sign, and ramps the friction of every backward piece from `+μr` (the one-mode
//! solution) to `-μr`, and the reversal sensitivities to zero, splitting again whenever a new
//! sign change of `θm'` appears. The plans are checked on the event-driven plant of
//! [`crate::cases::stick_slip`].
//!
//! Which planner to use:
//!
//! | function | plan | status |
//! |---|---|---|
//! | [`nominal`] | nominal: forward, then rest (`J = 0.3465961743`) | the optimum (confirmed by [`crate::cases::direct_friction`]) |
//! | [`robust_vibration`] | robust: forward, then rest; `S_θm' = S_Γ = S_Γ' = 0` after the stick, `S_θm` free (`J = 0.3722497389`) | **the recommended robust plan** (confirmed by the direct method) |
//! | [`robust_one_mode`] | all four `S(tf) = 0` with forward friction everywhere | reverses inside the stiction band: not a plan for the real plant |
//! | [`robust`] | all four `S(tf) = 0`, friction homotopy from [`robust_one_mode`] | stalls at `λ ≈ 0.23` ([`ExactFrictionError::Stalled`] keeps the last good plan) |
//! | [`nominal_moving`] | nominal, forward over the whole horizon | a local extremal, kept for comparison |

use crate::cases::flexible_link::{FINAL_TIME, FlexibleLink, Friction};
use crate::cases::stick_slip::{self, Mode, StickSlipSimulation};
use crate::continuation::{Attempt, Driver, DriverSettings, Homotopy, Predictor, StepRule};
use crate::error::{ProblemError, ShootingError};
use crate::free_time::{Duration, FreeTime, free_time_problem};
use crate::multi_arc::{Junction, MultiArc};
use crate::problem::{Boundary, Problem};
use crate::robust::{
    BvpSolver, RobustOptions, ShootingWithJacobianIntegrator, ramp_from_nominal,
    ramp_from_nominal_with,
};
use crate::shooting::{Guess, MultipleShooting, Nodes, ShootingOptions};
use crate::solution::{Solution, SolveCounters, Termination};
use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

/// The plant of one sliding arc, on scaled time.
pub type ArcPlant = FreeTime<FlexibleLink>;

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
}

/// One arc of a plan, in real time.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PlannedArc {
    /// The friction mode on the arc.
    pub mode: Mode,
    /// Start time [s].
    pub t_start: f64,
    /// End time [s].
    pub t_end: f64,
}

/// A sliding arc of a plan with its solution on scaled time `s ∈ [0, 1]`.
#[derive(Clone, Debug)]
pub struct SlidingArc {
    /// Forward or backward.
    pub mode: Mode,
    /// Start time [s].
    pub t_start: f64,
    /// Duration [s].
    pub duration: f64,
    /// The arc's problem (its plant has [`Friction::Sliding`]).
    pub problem: Problem<ArcPlant>,
    /// The arc's solution on scaled time.
    pub solution: Solution,
}

/// An exact-friction plan: sliding arcs, then rest until `tf`.
#[derive(Clone, Debug)]
pub struct ExactPlan {
    /// The sliding arcs in time order.
    pub arcs: Vec<SlidingArc>,
    /// End of the horizon [s].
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

impl ExactPlan {
    /// End of the motion (start of the final rest) [s].
    pub fn motion_end(&self) -> f64 {
        self.arcs.last().map_or(0.0, |a| a.t_start + a.duration)
    }

    fn locate(&self, t: f64) -> Option<(&SlidingArc, f64)> {
        let a = self.arcs.iter().find(|a| t <= a.t_start + a.duration)?;
        Some((a, ((t - a.t_start) / a.duration).clamp(0.0, 1.0)))
    }

    /// The planned control `u(t)` [V]; `0` on the final rest.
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
            None => DVector::from_vec(vec![std::f64::consts::FRAC_PI_2, 0.0, 0.0, 0.0]),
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

    /// Checks that the plan is consistent with the exact plant with stiction: the motor breaks
    /// away at the start (net drive beyond the band), every reversal leaves in the new direction
    /// (net drive beyond the band on the far side), the velocity keeps the arc's sign inside
    /// every arc, and the final rest is held. Returns a description of the first violation.
    pub fn check_modes(&self) -> Result<(), String> {
        let link = FlexibleLink::default();
        let (mu, kn) = (link.mu_r, link.k * link.n);
        for (i, a) in self.arcs.iter().enumerate() {
            let sign = a.mode.sign();
            if a.mode == Mode::Stuck {
                for j in 0..=400 {
                    let s = j as f64 / 400.0;
                    let x = a.solution.state(s);
                    let u = a
                        .solution
                        .control(&a.problem, s)
                        .map_err(|e| e.to_string())?[0];
                    let drive = u - x[2] / kn;
                    if drive.abs() > mu || x[1].abs() > 1e-9 {
                        return Err(format!(
                            "rest arc {i} is not held at t = {:.4} (net drive {drive:.4} V, θm' = {:.3e})",
                            a.t_start + s * a.duration,
                            x[1]
                        ));
                    }
                }
                continue;
            }
            let x = a.solution.state(0.0);
            let u = a
                .solution
                .control(&a.problem, 0.0)
                .map_err(|e| e.to_string())?[0];
            let drive = u - x[2] / kn;
            if sign * drive <= mu {
                return Err(format!(
                    "arc {i} ({:?}) starts with net drive {drive:.4} V inside the band ±{mu}",
                    a.mode
                ));
            }
            for j in 1..400 {
                let s = j as f64 / 400.0;
                let w = a.solution.state(s)[1];
                if sign * w <= 0.0 {
                    return Err(format!(
                        "arc {i} ({:?}) has θm' = {w:.3e} at t = {:.4}",
                        a.mode,
                        a.t_start + s * a.duration
                    ));
                }
            }
        }
        if self.motion_end() > self.tf + 1e-9 {
            return Err(format!(
                "the motion ends at {:.4} s, after tf = {}",
                self.motion_end(),
                self.tf
            ));
        }
        if let Some(a) = self.arcs.last() {
            let x = a.solution.state(1.0);
            if (x[2] / kn).abs() > mu {
                return Err("the final rest is not held by stiction".into());
            }
        }
        Ok(())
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
    /// Initial homotopy step (default 0.1).
    pub initial_step: f64,
    /// Smallest homotopy step before giving up (default 1e-4).
    pub min_step: f64,
    /// Most homotopy steps (default 200).
    pub max_steps: usize,
    /// Homotopy step below which a degenerate reversal is turned into a rest arc (default 1e-3).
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

const XF: [f64; 4] = [std::f64::consts::FRAC_PI_2, 0.0, 0.0, 0.0];

/// The problem of one sliding arc with friction level `sign` (±1 for the exact modes), desensitized
/// w.r.t. `c` when `robust`, with the relaxed arrival condition `S ∥ f` (see the module docs).
pub fn arc_problem(
    sign: f64,
    duration: Duration,
    robust: bool,
) -> Result<Problem<ArcPlant>, ProblemError> {
    mode_problem(Friction::Sliding { sign }, duration, robust)
}

/// The problem of one arc with the friction model `friction` ([`Friction::Sliding`] or
/// [`Friction::Held`]), as [`arc_problem`].
pub fn mode_problem(
    friction: Friction,
    duration: Duration,
    robust: bool,
) -> Result<Problem<ArcPlant>, ProblemError> {
    let link = FlexibleLink::new(friction);
    let c = link.c;
    let mut p = free_time_problem(
        link,
        0.0,
        duration,
        &[0.0; 4],
        &XF,
        if robust { &["c"] } else { &[] },
    )?;
    if robust {
        p.set_sensitivity_linear(&[1, 3], DMatrix::from_row_slice(1, 2, &[-c, 1.0]))?;
    }
    Ok(p)
}

fn one_arc_plan(
    problem: Problem<ArcPlant>,
    solution: Solution,
    tf: f64,
    robust: bool,
    counters: SolveCounters,
) -> ExactPlan {
    let duration = solution.state(0.0)[4];
    ExactPlan {
        cost: solution.cost,
        residual_norm: solution.residual_norm,
        counters,
        arcs: vec![SlidingArc {
            mode: Mode::SlidingForward,
            t_start: 0.0,
            duration,
            problem,
            solution,
        }],
        tf,
        robust,
    }
}

fn straight_line_guess(duration: f64, d: usize) -> impl Fn(f64) -> DVector<f64> {
    move |s: f64| {
        let mut y = DVector::zeros(d);
        y[0] = s * XF[0];
        y[4] = duration;
        y
    }
}

/// The nominal plan that slides forward over the whole horizon (a local extremal when the free
/// optimum rests, kept for comparison).
///
/// With its duration fixed the arc is linear in the states and costates except for `λ_T`, so
/// Newton converges in two steps from any guess; their Jacobians are integrated at 1e-6 (the
/// residuals and the plan keep the tolerances of [`ExactOptions::shooting`]), which makes each
/// Jacobian about four times cheaper without changing the plan.
pub fn nominal_moving(options: &ExactOptions) -> Result<ExactPlan, ExactFrictionError> {
    let solver = MultipleShooting::new(options.shooting.clone())?;
    let problem = arc_problem(1.0, Duration::Fixed(options.tf), false)?;
    let guess = straight_line_guess(options.tf, problem.dimension());
    let mut jacobian = options.shooting.integrator.clone();
    jacobian.rtol = jacobian.rtol.max(1e-6);
    jacobian.atol = jacobian.atol.max(1e-6);
    let s = solver.solve_with_jacobian_integrator(&problem, &Guess::Function(&guess), &jacobian)?;
    if !s.converged() {
        return Err(ExactFrictionError::NotConverged {
            stage: "nominal moving plan",
            residual: s.residual_norm,
        });
    }
    let counters = s.counters;
    Ok(one_arc_plan(problem, s, options.tf, false, counters))
}

/// The exact-friction nominal plan: one forward arc of free duration `T*` (fixed by `H ≡ 0`),
/// then rest. When `T*` exceeds the horizon the arc is solved with `T = tf` instead.
///
/// The free-duration arc is reached coarse to fine (`docs/performance.md`, "Test case II,
/// exact friction"): the arc of fixed duration `tf/2` from a straight-line guess, by one
/// Newton step (it is linear in the states and costates apart from `λ_T`); the free-duration arc
/// from it at loose tolerances (integration 1e-6, Newton 1e-4, 4 intervals, Jacobians integrated
/// at 1e-4); and from that, one Newton step with [`ExactOptions::shooting`], its Jacobian
/// integrated at 1e-6. The residuals, the convergence test and the plan have the tolerances of
/// [`ExactOptions::shooting`] throughout. Should the coarse solves fail, the arc is solved from
/// the moving plan ([`nominal_moving`]) instead.
pub fn nominal(options: &ExactOptions) -> Result<ExactPlan, ExactFrictionError> {
    const COARSE_TOLERANCE: f64 = 1e-6;
    const COARSE_NEWTON_TOLERANCE: f64 = 1e-4;
    const COARSE_JACOBIAN_TOLERANCE: f64 = 1e-4;
    const FINE_JACOBIAN_TOLERANCE: f64 = 1e-6;
    let solver = MultipleShooting::new(options.shooting.clone())?;
    let problem = arc_problem(1.0, Duration::Free, false)?;
    let loosened = |tol: f64| {
        let mut integrator = options.shooting.integrator.clone();
        integrator.rtol = integrator.rtol.max(tol);
        integrator.atol = integrator.atol.max(tol);
        integrator
    };
    let mut counters = SolveCounters::default();
    let mut coarse = options.shooting.clone();
    coarse.nodes = Nodes::Uniform(4);
    coarse.integrator = loosened(COARSE_TOLERANCE);
    coarse.nonlinear.tolerance = coarse.nonlinear.tolerance.max(COARSE_NEWTON_TOLERANCE);
    let mut one_step = coarse.clone();
    one_step.nonlinear.max_iterations = one_step.nonlinear.max_iterations.min(1);
    let coarse_jacobian = loosened(COARSE_JACOBIAN_TOLERANCE);
    let t_guess = 0.5 * options.tf;
    let fixed = arc_problem(1.0, Duration::Fixed(t_guess), false)?;
    let guess = straight_line_guess(t_guess, fixed.dimension());
    let mut warm = None;
    if let Ok(a) = MultipleShooting::new(one_step)?.solve_with_jacobian_integrator(
        &fixed,
        &Guess::Function(&guess),
        &coarse_jacobian,
    ) {
        counters.add(&a.counters);
        if let Ok(b) = MultipleShooting::new(coarse)?.solve_with_jacobian_integrator(
            &problem,
            &Guess::Solution(&a),
            &coarse_jacobian,
        ) {
            counters.add(&b.counters);
            warm = b.converged().then_some(b);
        }
    }
    let mut fine = None;
    if let Some(b) = &warm
        && let Ok(s) = solver.solve_with_jacobian_integrator(
            &problem,
            &Guess::Solution(b),
            &loosened(FINE_JACOBIAN_TOLERANCE),
        )
    {
        counters.add(&s.counters);
        fine = s.converged().then_some(s);
    }
    let s = match fine {
        Some(s) => s,
        None => {
            // Start from the moving plan, whose duration is the horizon.
            let moving = nominal_moving(options)?;
            counters.add(&moving.counters);
            let s = solver.solve(&problem, &Guess::Solution(&moving.arcs[0].solution))?;
            counters.add(&s.counters);
            s
        }
    };
    if !s.converged() {
        return Err(ExactFrictionError::NotConverged {
            stage: "nominal free-time plan",
            residual: s.residual_norm,
        });
    }
    if s.state(0.0)[4] > options.tf {
        return nominal_moving(options);
    }
    Ok(one_arc_plan(problem, s, options.tf, false, counters))
}

/// The robust plan that slides forward all the time (friction `+μr` everywhere), with free
/// duration: the start of [`robust`]. It is not a plan for the exact plant when its velocity
/// changes sign.
pub fn robust_one_mode(options: &ExactOptions) -> Result<ExactPlan, ExactFrictionError> {
    let solver = MultipleShooting::new(options.shooting.clone())?;
    let robust = arc_problem(1.0, Duration::Free, true)?;
    let nominal_plan = nominal(options)?;
    let nominal_problem = robust.nominal();
    let s = solver.solve(
        &nominal_problem,
        &Guess::Solution(&nominal_plan.arcs[0].solution),
    )?;
    let plan = ramp_from_nominal(&robust, s, &solver, &RobustOptions::default())
        .map_err(|e| ExactFrictionError::Robust(Box::new(e)))?;
    let mut counters = nominal_plan.counters;
    counters.add(&plan.counters);
    Ok(one_arc_plan(
        robust,
        plan.robust,
        options.tf,
        true,
        counters,
    ))
}

/// The robust plan that keeps the residual vibration insensitive to `c`: one forward arc of
/// free duration ending in a stick, with `S_Γ = 0` and `S_Γ' = c S_θm'` at the arrival (so
/// that, after the stick's saltation, `S_θm' = S_Γ = S_Γ' = 0`), and `S_θm` free. It is reached
/// by the σ-ramp of those conditions from the nominal plan and slides forward all the time, so
/// it is a plan for the exact plant with stiction ([`ExactPlan::check_modes`] holds).
///
/// `S_θm(tf) = 0` is left out on purpose: for a plan that ends in a stick it forces all four
/// sensitivities to vanish before the stick (see [`crate::cases::direct_friction`]), and the
/// plan that does so reverses ([`robust_one_mode`]), which the exact plant cannot follow.
///
/// The ramp runs coarse to fine (`docs/performance.md`, "Test case II, exact friction"): the
/// nominal plan embedded on 4 intervals, the σ-ramp there at loose tolerances (integration 1e-6,
/// Newton 1e-4, Jacobians integrated at 1e-3; the first step, σ = 1, succeeds), then Newton at
/// the tolerances of [`ExactOptions::shooting`] on σ = 1 from that plan, its Jacobians
/// integrated at 1e-6 (one step). Should either fail, the σ-ramp runs at the tolerances of
/// [`ExactOptions::shooting`] (Jacobians at 1e-6) from the nominal plan instead.
pub fn robust_vibration(options: &ExactOptions) -> Result<ExactPlan, ExactFrictionError> {
    const COARSE_TOLERANCE: f64 = 1e-6;
    const COARSE_NEWTON_TOLERANCE: f64 = 1e-4;
    const COARSE_JACOBIAN_TOLERANCE: f64 = 1e-3;
    const FINE_JACOBIAN_TOLERANCE: f64 = 1e-6;
    let solver = MultipleShooting::new(options.shooting.clone())?;
    let mut robust = arc_problem(1.0, Duration::Free, true)?;
    robust.set_sensitivity_conditions(&[
        Boundary::Free,
        Boundary::Free,
        Boundary::Fixed(0.0),
        Boundary::Free,
        Boundary::Free,
    ])?;
    let nominal_plan = nominal(options)?;
    let mut counters = nominal_plan.counters;
    // A free-duration plan already solves the robust problem's nominal problem on the nodes of
    // `solver`; the moving plan (the horizon is shorter than `T*`) is re-solved with free `T`.
    let s = if nominal_plan.motion_end() < options.tf {
        let mut s = nominal_plan.arcs[0].solution.clone();
        s.counters = SolveCounters::default();
        s
    } else {
        solver.solve(
            &robust.nominal(),
            &Guess::Solution(&nominal_plan.arcs[0].solution),
        )?
    };
    let loosened = |tol: f64| {
        let mut integrator = options.shooting.integrator.clone();
        integrator.rtol = integrator.rtol.max(tol);
        integrator.atol = integrator.atol.max(tol);
        integrator
    };
    let mut coarse = options.shooting.clone();
    coarse.nodes = Nodes::Uniform(4);
    coarse.integrator = loosened(COARSE_TOLERANCE);
    coarse.nonlinear.tolerance = coarse.nonlinear.tolerance.max(COARSE_NEWTON_TOLERANCE);
    let coarse = MultipleShooting::new(coarse)?;
    let coarse_steps = ShootingWithJacobianIntegrator {
        shooting: coarse.clone(),
        jacobian: loosened(COARSE_JACOBIAN_TOLERANCE),
    };
    let fine_steps = ShootingWithJacobianIntegrator {
        shooting: solver,
        jacobian: loosened(FINE_JACOBIAN_TOLERANCE),
    };
    let mut target = robust.clone();
    target.set_sensitivity_target(&vec![
        0.0;
        target.system().augmented_states()
            - target.system().states()
    ])?;
    let mut fine = None;
    if let Ok(c) = ramp_from_nominal_with(
        &robust,
        s.clone(),
        &coarse,
        &coarse_steps,
        &RobustOptions::default(),
    ) {
        counters.add(&c.counters);
        if let Ok(f) = fine_steps.solve_bvp(&target, &Guess::Solution(&c.robust)) {
            counters.add(&f.counters);
            fine = f.converged().then_some(f);
        }
    }
    let solution = match fine {
        Some(f) => f,
        None => {
            let plan = ramp_from_nominal_with(
                &robust,
                s,
                &fine_steps.shooting,
                &fine_steps,
                &RobustOptions::default(),
            )
            .map_err(|e| ExactFrictionError::Robust(Box::new(e)))?;
            counters.add(&plan.counters);
            plan.robust
        }
    };
    let result = one_arc_plan(robust, solution, options.tf, true, counters);
    if result.motion_end() > options.tf {
        return Err(ExactFrictionError::NotConverged {
            stage: "robust plan (its motion does not fit in the horizon)",
            residual: result.residual_norm,
        });
    }
    Ok(result)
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

fn junction_rules(target: f64) -> Vec<Junction> {
    vec![
        Junction::Continuous,
        Junction::Interior(0.0),
        Junction::Continuous,
        Junction::Continuous,
        Junction::Restart,
        Junction::Continuous,
        Junction::Interior(target),
        Junction::Continuous,
        Junction::Continuous,
        Junction::Reset(0.0),
    ]
}

/// Junction rules where a rest arc ends: a breakaway at a time the control chooses, so
/// everything is continuous except the new arc's duration.
fn exit_rules() -> Vec<Junction> {
    let mut rules = vec![Junction::Continuous; 10];
    rules[4] = Junction::Restart;
    rules[9] = Junction::Reset(0.0);
    rules
}

/// Zeros of `θm'` strictly inside `(0, 1)` of a scaled-time solution, by sampling and bisection.
fn velocity_zeros(solution: &Solution) -> Vec<f64> {
    let m = 2000;
    let w = |s: f64| solution.state(s)[1];
    let mut zeros = Vec::new();
    // Skip the ends, where θm' = 0 by the boundary and junction conditions.
    let (lo, hi) = (2, m - 2);
    let mut prev = w(lo as f64 / m as f64);
    for i in lo + 1..=hi {
        let s = i as f64 / m as f64;
        let v = w(s);
        if (v > 0.0) != (prev > 0.0) {
            let (mut a, mut b) = ((i - 1) as f64 / m as f64, s);
            for _ in 0..60 {
                let c = 0.5 * (a + b);
                if (w(c) > 0.0) == (prev > 0.0) {
                    a = c;
                } else {
                    b = c;
                }
            }
            zeros.push(0.5 * (a + b));
        }
        prev = v;
    }
    zeros
}

/// The guess on `[0, 1]` for the part `[sa, sb]` of a scaled-time robust arc solution.
fn sub_arc_guess(parent: &Solution, (sa, sb): (f64, f64)) -> impl Fn(f64) -> DVector<f64> + '_ {
    let scale = sb - sa;
    let duration = parent.state(0.0)[4] * scale;
    let base = parent.evaluate(sa);
    move |s: f64| {
        let mut y = parent.evaluate(sa + s * scale);
        let nz = y.len() / 2;
        y[4] = duration;
        // The costates of the duration and of its sensitivity restart at 0 on every arc.
        y[nz + 4] = (y[nz + 4] - base[nz + 4]) / scale;
        y[9] = 0.0;
        y[nz + 9] = (y[nz + 9] - base[nz + 9]) / scale;
        y
    }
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
            velocity_zeros(&p.solution)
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
                        start: p.solution.evaluate(sb)[6],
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
    type Error = crate::friction::plan::FrictionPlanError;

    fn parameter(&self) -> &'static str {
        "λ"
    }

    fn solve(
        &mut self,
        next: f64,
        predictor: Predictor<'_, Structure>,
    ) -> Result<Structure, crate::friction::plan::FrictionPlanError> {
        let current = predictor.current();
        let pieces = &current.pieces;
        let arcs: Vec<Problem<ArcPlant>> = pieces
            .iter()
            .map(|p| mode_problem(p.friction(next), Duration::Free, true))
            .collect::<Result<_, _>>()?;
        let junctions: Vec<Vec<Junction>> = current
            .reversals
            .iter()
            .zip(pieces)
            .map(|(r, p)| {
                if p.mode == Mode::Stuck {
                    exit_rules()
                } else {
                    junction_rules(r.target(next))
                }
            })
            .collect();
        let guess_fns: Vec<_> = pieces
            .iter()
            .map(|p| sub_arc_guess(&p.solution, p.range))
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

/// The arc structure of a smoothed-friction plan (real time, state `[θm, θm', Γ, Γ', …]`): where
/// `|θm'| ≤ threshold` the motor is taken to rest, elsewhere it slides in the direction of `θm'`.
/// Arcs shorter than `min_duration` are merged into their neighbours. The final rest (from the
/// last sliding arc to `tf`) is not listed.
pub fn structure_of(plan: &Solution, threshold: f64, min_duration: f64) -> Vec<PlannedArc> {
    let samples = 4000;
    let (t0, tf) = (plan.t0, plan.tf);
    let mode_at = |t: f64| {
        let w = plan.state(t)[1];
        if w > threshold {
            Mode::SlidingForward
        } else if w < -threshold {
            Mode::SlidingBackward
        } else {
            Mode::Stuck
        }
    };
    let mut arcs: Vec<PlannedArc> = Vec::new();
    for i in 0..samples {
        let (a, b) = (
            t0 + (tf - t0) * i as f64 / samples as f64,
            t0 + (tf - t0) * (i + 1) as f64 / samples as f64,
        );
        let mode = mode_at(0.5 * (a + b));
        match arcs.last_mut() {
            Some(last) if last.mode == mode => last.t_end = b,
            _ => arcs.push(PlannedArc {
                mode,
                t_start: a,
                t_end: b,
            }),
        }
    }
    // Merge short arcs into the previous one (or the next, for the first).
    let mut merged: Vec<PlannedArc> = Vec::new();
    for a in arcs {
        match merged.last_mut() {
            Some(last) if a.t_end - a.t_start < min_duration || last.mode == a.mode => {
                last.t_end = a.t_end;
            }
            _ => merged.push(a),
        }
    }
    // The start at rest belongs to the first sliding arc; a final rest is implicit.
    if merged.len() > 1 && merged[0].mode == Mode::Stuck {
        let first = merged.remove(0);
        merged[0].t_start = first.t_start;
    }
    while merged.last().is_some_and(|a| a.mode == Mode::Stuck) {
        merged.pop();
    }
    merged
}

/// The robust exact-friction plan with the arc structure `arcs` (as from [`structure_of`] on a
/// smoothed robust plan), solved directly by multi-arc shooting from the smoothed plan `guess`
/// (real time, augmented with the sensitivities w.r.t. `c`). Reversals and stops get
/// `θm' = 0` and `∂θm'/∂c = 0`; breakaways from a rest are continuous.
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
    let problems: Vec<Problem<ArcPlant>> = arcs
        .iter()
        .map(|a| {
            let friction = if a.mode == Mode::Stuck {
                Friction::Held
            } else {
                Friction::Sliding {
                    sign: a.mode.sign(),
                }
            };
            mode_problem(friction, Duration::Free, true)
        })
        .collect::<Result<_, _>>()?;
    let junctions: Vec<Vec<Junction>> = arcs
        .windows(2)
        .map(|w| {
            if w[0].mode == Mode::Stuck {
                exit_rules()
            } else {
                junction_rules(0.0)
            }
        })
        .collect();
    let guess_fns: Vec<_> = arcs
        .iter()
        .map(|a| {
            let (ta, duration) = (a.t_start, a.t_end - a.t_start);
            let stuck = a.mode == Mode::Stuck;
            move |s: f64| {
                let y = guess.evaluate(ta + s * duration);
                let mut z = DVector::zeros(20);
                for i in 0..4 {
                    z[i] = y[i];
                    z[5 + i] = y[4 + i];
                    z[10 + i] = y[8 + i];
                    z[15 + i] = y[12 + i];
                }
                if stuck {
                    z[1] = 0.0;
                    z[6] = 0.0;
                }
                z[4] = duration;
                z
            }
        })
        .collect();
    let guesses: Vec<Guess> = guess_fns.iter().map(|g| Guess::Function(g)).collect();
    let solver = MultiArc::new(options.multi_arc.clone())?;
    let s = solver.solve(&problems, &junctions, &guesses)?;
    if !s.converged() {
        return Err(ExactFrictionError::NotConverged {
            stage: "robust multi-arc plan from the smoothed structure",
            residual: s.residual_norm,
        });
    }
    let mut plan_arcs = Vec::with_capacity(arcs.len());
    let mut t = 0.0;
    let mut cost = 0.0;
    for ((a, problem), solution) in arcs.iter().zip(problems).zip(s.arcs) {
        let duration = solution.state(0.0)[4];
        cost += solution.cost;
        plan_arcs.push(SlidingArc {
            mode: a.mode,
            t_start: t,
            duration,
            problem,
            solution,
        });
        t += duration;
    }
    Ok(ExactPlan {
        arcs: plan_arcs,
        tf: options.tf,
        cost,
        residual_norm: s.residual_norm,
        counters: s.counters,
        robust: true,
    })
}
