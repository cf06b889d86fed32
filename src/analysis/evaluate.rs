//! Evaluators: simulate the response to a fixed command with any parameter vector.

use super::AnalysisError;
use super::shaper::ShapedReference;
use crate::integrate::IntegratorOptions;
use crate::plant::Plant;
use crate::problem::Problem;
use crate::simulate::{Trajectory, simulate};
use crate::solution::Solution;
use std::cell::RefCell;

/// Anything that simulates the response of a plant, whose parameters may be off, to one fixed
/// planned command: the smooth feed-forward of [`FeedForward`], or a user simulator (an exact
/// stick–slip plant, a test rig model) that returns a [`Trajectory`].
///
/// The command acts on `[t0, motion_end]`; what happens after `motion_end` (for the paper's
/// evaluation, `u = 0`) is the residual motion the analysis measures.
pub trait Evaluator {
    /// Names of the parameters, in the order [`Evaluator::simulate`] takes them.
    fn parameter_names(&self) -> Vec<String>;
    /// The parameters the command was designed for.
    fn nominal_parameters(&self) -> Vec<f64>;
    /// End of the planned motion `tf`, where the residual window starts.
    fn motion_end(&self) -> f64;
    /// Simulates from the initial state to `t_end` with `parameters`.
    fn simulate(&self, parameters: &[f64], t_end: f64) -> Result<Trajectory, AnalysisError>;

    /// Index of the parameter called `name`.
    fn parameter_index(&self, name: &str) -> Option<usize> {
        self.parameter_names().iter().position(|n| n == name)
    }
}

/// An open-loop control `u(t)` on `[t0, tf]`.
pub trait Command {
    /// Number of controls.
    fn controls(&self) -> usize;
    /// `u(t)` into `u`. At a breakpoint the value to the right of it.
    fn control(&self, t: f64, u: &mut [f64]) -> Result<(), AnalysisError>;
    /// Times in `(t0, tf)` where the command is not smooth; integrations stop there. None by
    /// default.
    fn breakpoints(&self) -> Vec<f64> {
        Vec::new()
    }
}

impl<C: Command + ?Sized> Command for &C {
    fn controls(&self) -> usize {
        (**self).controls()
    }
    fn control(&self, t: f64, u: &mut [f64]) -> Result<(), AnalysisError> {
        (**self).control(t, u)
    }
    fn breakpoints(&self) -> Vec<f64> {
        (**self).breakpoints()
    }
}

/// Any open-loop control given as a closure `u(t)`, with its number of controls and its
/// breakpoints.
#[derive(Clone, Debug)]
pub struct FnCommand<F: Fn(f64, &mut [f64])> {
    /// Number of controls.
    pub controls: usize,
    /// `u(t)` into the slice.
    pub control: F,
    /// Where `u` is not smooth.
    pub breakpoints: Vec<f64>,
}

impl<F: Fn(f64, &mut [f64])> Command for FnCommand<F> {
    fn controls(&self) -> usize {
        self.controls
    }
    fn control(&self, t: f64, u: &mut [f64]) -> Result<(), AnalysisError> {
        (self.control)(t, u);
        Ok(())
    }
    fn breakpoints(&self) -> Vec<f64> {
        self.breakpoints.clone()
    }
}

/// A solved plan's optimal control `u*(t)`, evaluated exactly from its dense output with the
/// problem's Hamiltonian system (so the problem must be the one the plan solves).
///
/// It owns a clone of the problem, whose caches are not `Sync`: clone the command (not share
/// it) to use it on several threads. The plan itself is borrowed (`Solution` is `Sync`).
#[derive(Debug)]
pub struct PlanCommand<'a, P: Plant> {
    problem: Problem<P>,
    plan: &'a Solution,
}

impl<P: Plant + Clone> Clone for PlanCommand<'_, P> {
    fn clone(&self) -> Self {
        Self {
            problem: self.problem.clone(),
            plan: self.plan,
        }
    }
}

impl<'a, P: Plant + Clone> PlanCommand<'a, P> {
    /// The command of `plan`, a solution of `problem`.
    ///
    /// # Errors
    /// [`AnalysisError::DimensionMismatch`] when the plan's Hamiltonian state does not have the
    /// problem's dimension.
    pub fn new(problem: &Problem<P>, plan: &'a Solution) -> Result<Self, AnalysisError> {
        let found = plan.knots.first().map_or(0, |k| k.y.len());
        if found != problem.dimension() {
            return Err(AnalysisError::DimensionMismatch {
                what: "plan (Hamiltonian state)",
                expected: problem.dimension(),
                found,
            });
        }
        Ok(Self {
            problem: problem.clone(),
            plan,
        })
    }
}

impl<P: Plant> PlanCommand<'_, P> {
    /// The plan.
    pub fn plan(&self) -> &Solution {
        self.plan
    }
    /// The problem the plan solves.
    pub fn problem(&self) -> &Problem<P> {
        &self.problem
    }
}

impl<P: Plant> Command for PlanCommand<'_, P> {
    fn controls(&self) -> usize {
        self.plan.controls
    }
    fn control(&self, t: f64, u: &mut [f64]) -> Result<(), AnalysisError> {
        let v = self.plan.control(&self.problem, t)?;
        u.copy_from_slice(v.as_slice());
        Ok(())
    }
}

/// A reference trajectory `r(t)` turned into a force by a static map, `u = force(r)`, as in
/// reference (input) shaping: `force` is the force that holds the plant at rest at `r`, e.g.
/// `k (r + r³)` for the Duffing spring or `k r` for a linear one.
#[derive(Clone, Debug)]
pub struct ReferenceCommand {
    /// The reference.
    pub reference: ShapedReference,
    /// The static map from reference position to force.
    pub force: fn(f64) -> f64,
}

impl Command for ReferenceCommand {
    fn controls(&self) -> usize {
        1
    }
    fn control(&self, t: f64, u: &mut [f64]) -> Result<(), AnalysisError> {
        u[0] = (self.force)(self.reference.position(t));
        Ok(())
    }
    fn breakpoints(&self) -> Vec<f64> {
        self.reference.breakpoints()
    }
}

/// A [`Command`] fed forward, open loop, to a smooth [`Plant`]: `u(t)` on `[t0, tf]` and `u = 0`
/// after `tf`, from a fixed initial state.
///
/// `[t0, tf]` is integrated piece by piece between the command's breakpoints and `[tf, t_end]`
/// separately, so every kink of `u` falls on a step boundary. It is `Clone` (and `Send` when the
/// plant and command are), which is how [`super::sweep`] gives each thread its own copy.
#[derive(Clone, Debug)]
pub struct FeedForward<P: Plant, C: Command> {
    plant: P,
    nominal: Vec<f64>,
    x0: Vec<f64>,
    t0: f64,
    tf: f64,
    command: C,
    options: IntegratorOptions,
}

impl<'a, P: Plant + Clone> FeedForward<P, PlanCommand<'a, P>> {
    /// The paper's evaluation of `plan`: its `u*(t)` from its initial state, nominal parameters
    /// those of `problem`.
    pub fn from_plan(
        problem: &Problem<P>,
        plan: &'a Solution,
        options: &IntegratorOptions,
    ) -> Result<Self, AnalysisError> {
        let command = PlanCommand::new(problem, plan)?;
        let x0 = plan.state(plan.t0);
        Self::new(
            problem.plant().clone(),
            problem.system().parameters(),
            x0.as_slice(),
            plan.t0,
            plan.tf,
            command,
            options,
        )
    }
}

impl<P: Plant, C: Command> FeedForward<P, C> {
    /// Feeds `command` forward on `[t0, tf]` from `x0`; `nominal` are the parameters it was
    /// designed for.
    ///
    /// # Errors
    /// [`AnalysisError::DimensionMismatch`] for wrong lengths of `nominal`, `x0` or the command's
    /// controls; [`AnalysisError::InvalidOption`] for `tf <= t0` or invalid integrator options.
    pub fn new(
        plant: P,
        nominal: &[f64],
        x0: &[f64],
        t0: f64,
        tf: f64,
        command: C,
        options: &IntegratorOptions,
    ) -> Result<Self, AnalysisError> {
        check_len("nominal parameters", plant.parameters(), nominal.len())?;
        check_len("initial state", plant.states(), x0.len())?;
        check_len("command controls", plant.controls(), command.controls())?;
        if !(t0.is_finite() && tf.is_finite() && tf > t0) {
            return Err(AnalysisError::InvalidOption {
                name: "horizon [t0, tf]",
                value: format!("[{t0}, {tf}]"),
            });
        }
        options.validate()?;
        Ok(Self {
            plant,
            nominal: nominal.to_vec(),
            x0: x0.to_vec(),
            t0,
            tf,
            command,
            options: options.clone(),
        })
    }

    /// The plant.
    pub fn plant(&self) -> &P {
        &self.plant
    }
    /// The command.
    pub fn command(&self) -> &C {
        &self.command
    }
    /// The initial state.
    pub fn initial_state(&self) -> &[f64] {
        &self.x0
    }
    /// Start of the motion `t0`.
    pub fn motion_start(&self) -> f64 {
        self.t0
    }
    /// Integrator options used by every simulation.
    pub fn options(&self) -> &IntegratorOptions {
        &self.options
    }

    /// `t0`, the breakpoints inside `(t0, tf)` in increasing order, and `tf`.
    pub(crate) fn pieces(&self) -> Vec<f64> {
        let mut times = vec![self.t0];
        let mut inner: Vec<f64> = self
            .command
            .breakpoints()
            .into_iter()
            .filter(|&t| t.is_finite() && t > self.t0 && t < self.tf)
            .collect();
        inner.sort_by(f64::total_cmp);
        for t in inner {
            // Skip breakpoints too close to the previous one to be integrated over.
            if let Some(&last) = times.last()
                && t - last > 1e-12 * (1.0 + t.abs())
            {
                times.push(t);
            }
        }
        if self.tf - times[times.len() - 1] <= 1e-12 * (1.0 + self.tf.abs()) {
            times.pop();
        }
        times.push(self.tf);
        times
    }

    /// Evaluates the command inside the piece `[a, b]`: at `b` itself the value from the left.
    pub(crate) fn control_in_piece(
        &self,
        a: f64,
        b: f64,
        t: f64,
        u: &mut [f64],
    ) -> Result<(), AnalysisError> {
        let left_of_b = b - 1e-13 * b.abs().max(1.0);
        let s = if t >= left_of_b {
            left_of_b.max(a)
        } else {
            t.max(a)
        };
        self.command.control(s, u)
    }

    /// Control effort `∫ u² / 2 dt` over `[t0, tf]` (5-point Gauss–Legendre on `intervals`
    /// equal sub-intervals of every piece).
    pub fn control_effort(&self, intervals: usize) -> Result<f64, AnalysisError> {
        let pieces = self.pieces();
        let mut u = vec![0.0; self.command.controls()];
        let mut total = 0.0;
        let intervals = intervals.max(1);
        for w in pieces.windows(2) {
            let (a, b) = (w[0], w[1]);
            let h = (b - a) / intervals as f64;
            for i in 0..intervals {
                let mid = a + (i as f64 + 0.5) * h;
                for &(x, wt) in &crate::solution::GAUSS5 {
                    let t = mid + 0.5 * h * x;
                    self.control_in_piece(a, b, t, &mut u)?;
                    total += 0.5 * h * wt * 0.5 * u.iter().map(|v| v * v).sum::<f64>();
                }
            }
        }
        Ok(total)
    }
}

fn check_len(what: &'static str, expected: usize, found: usize) -> Result<(), AnalysisError> {
    if expected == found {
        Ok(())
    } else {
        Err(AnalysisError::DimensionMismatch {
            what,
            expected,
            found,
        })
    }
}

impl<P: Plant, C: Command> Evaluator for FeedForward<P, C> {
    fn parameter_names(&self) -> Vec<String> {
        self.plant.parameter_names()
    }
    fn nominal_parameters(&self) -> Vec<f64> {
        self.nominal.clone()
    }
    fn motion_end(&self) -> f64 {
        self.tf
    }
    fn simulate(&self, parameters: &[f64], t_end: f64) -> Result<Trajectory, AnalysisError> {
        check_len("parameters", self.nominal.len(), parameters.len())?;
        let pieces = self.pieces();
        let mut trajectory = Trajectory::default();
        let mut x = self.x0.clone();
        let stop = t_end.min(self.tf);
        for w in pieces.windows(2) {
            let (a, b) = (w[0], w[1].min(stop));
            if b <= a {
                break;
            }
            let failure = RefCell::new(None);
            let control = |t: f64, u: &mut [f64]| {
                if let Err(e) = self.control_in_piece(a, w[1], t, u) {
                    u.fill(f64::NAN);
                    failure.borrow_mut().get_or_insert(e);
                }
            };
            let piece = simulate(&self.plant, parameters, &x, a, b, control, &self.options);
            if let Some(e) = failure.into_inner() {
                return Err(e);
            }
            let piece = piece?;
            if let Some(last) = piece.last_state() {
                x.copy_from_slice(last.as_slice());
            }
            trajectory.append(piece);
        }
        if t_end > self.tf {
            let rest = simulate(
                &self.plant,
                parameters,
                &x,
                self.tf,
                t_end,
                |_, u: &mut [f64]| u.fill(0.0),
                &self.options,
            )?;
            trajectory.append(rest);
        }
        Ok(trajectory)
    }
}
