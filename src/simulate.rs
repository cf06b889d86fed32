//! Feed-forward evaluation: apply a planned control to the plant with perturbed parameters.
//!
//! [`simulate`] integrates `x' = f(t, x, u(t), p)` for any control function and parameter
//! vector, with diffsol and AD Jacobians. [`feed_forward`] applies a plan's `u*(t)` on
//! `[t0, tf]` and `u = 0` afterwards, as in the paper's evaluation of residual vibration; the
//! two pieces are integrated separately so that the kink of `u` at `tf` falls on a step
//! boundary. A [`Trajectory`] has cubic Hermite dense output and peak search.

use crate::integrate::{IntegrationError, IntegratorOptions, VectorField, integrate};
use crate::plant::{Plant, jacobian_vector};
use crate::pmp::Buf;
use crate::pmp::PmpError;
use crate::problem::Problem;
use crate::solution::Solution;
use nalgebra::DVector;
use smallvec::SmallVec;
use std::cell::RefCell;

/// Failures of a simulation (the layer below [`crate::analysis`]).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum SimulationError {
    /// The integration failed.
    #[error(transparent)]
    Integration(#[from] IntegrationError),
    /// A plan's `u*(t)` could not be evaluated.
    #[error("the plan's control failed: {0}")]
    Control(#[from] PmpError),
    /// A trajectory with inconsistent lengths.
    #[error("dimension mismatch in {what}: expected {expected}, found {found}")]
    DimensionMismatch {
        /// Which input.
        what: &'static str,
        /// Expected length.
        expected: usize,
        /// Actual length.
        found: usize,
    },
}

/// The plant in closed form with a given control function, as a vector field.
struct PlantField<'a, P: Plant, U: Fn(f64, &mut [f64])> {
    plant: &'a P,
    parameters: &'a [f64],
    control: U,
    n: usize,
    m: usize,
    u: RefCell<Buf<f64>>,
}

impl<P: Plant, U: Fn(f64, &mut [f64])> VectorField for PlantField<'_, P, U> {
    fn dimension(&self) -> usize {
        self.n
    }
    fn rhs(&self, t: f64, y: &[f64], dy: &mut [f64]) {
        let mut u = self.u.borrow_mut();
        (self.control)(t, &mut u);
        dy.fill(0.0);
        self.plant.dynamics(t, y, &u, self.parameters, dy);
    }
    fn jacobian_vector(&self, t: f64, y: &[f64], v: &[f64], jv: &mut [f64]) {
        let mut u = self.u.borrow_mut();
        (self.control)(t, &mut u);
        jacobian_vector(self.plant, t, y, &u, self.parameters, v, jv);
    }
}

/// A simulated trajectory with dense output.
#[derive(Clone, Debug, Default)]
pub struct Trajectory {
    /// Step times, increasing (a time may repeat where two pieces join).
    pub times: Vec<f64>,
    /// States at the step times.
    pub states: Vec<DVector<f64>>,
    /// State derivatives at the step times.
    pub derivatives: Vec<DVector<f64>>,
}

impl Trajectory {
    /// Appends another trajectory that starts where this one ends.
    pub fn append(&mut self, other: Trajectory) {
        self.times.extend(other.times);
        self.states.extend(other.states);
        self.derivatives.extend(other.derivatives);
    }

    /// Checks that every step time has a state and a derivative, all of one length `n`, and
    /// returns `n` (0 for an empty trajectory). Errors are
    /// [`SimulationError::DimensionMismatch`].
    pub fn validate(&self) -> Result<usize, SimulationError> {
        let k = self.times.len();
        let mismatch = |what, expected, found| {
            Err(SimulationError::DimensionMismatch {
                what,
                expected,
                found,
            })
        };
        if self.states.len() != k {
            return mismatch("trajectory states (one per time)", k, self.states.len());
        }
        if self.derivatives.len() != k {
            return mismatch(
                "trajectory derivatives (one per time)",
                k,
                self.derivatives.len(),
            );
        }
        let n = self.states.first().map_or(0, |x| x.len());
        for v in self.states.iter().chain(&self.derivatives) {
            if v.len() != n {
                return mismatch("trajectory state dimension", n, v.len());
            }
        }
        Ok(n)
    }

    /// Final state.
    pub fn last_state(&self) -> Option<&DVector<f64>> {
        self.states.last()
    }

    /// State at `t` by cubic Hermite interpolation (clamped to the time span). An empty
    /// trajectory gives an empty vector; on an inconsistent one (see [`Self::validate`]) the
    /// entries whose data are missing are NaN.
    pub fn state(&self, t: f64) -> DVector<f64> {
        let k = self.times.len();
        if k == 0 {
            return DVector::zeros(0);
        }
        if k == 1 {
            return self
                .states
                .first()
                .cloned()
                .unwrap_or_else(|| DVector::zeros(0));
        }
        let upper = self.times.partition_point(|&s| s <= t);
        let mut i = upper.saturating_sub(1).min(k - 2);
        while i > 0 && self.times[i + 1] <= self.times[i] {
            i -= 1;
        }
        self.hermite(i, t)
    }

    /// The cubic Hermite interpolant on step `i` (`i + 1 < times.len()`), NaN where data are
    /// missing.
    fn hermite(&self, i: usize, t: f64) -> DVector<f64> {
        let n = self.states.get(i).map_or(0, |x| x.len());
        let at = |v: &[DVector<f64>], j: usize, r: usize| {
            v.get(j).and_then(|x| x.get(r)).copied().unwrap_or(f64::NAN)
        };
        let (ta, tb) = (self.times[i], self.times[i + 1]);
        let h = tb - ta;
        if !(h > 0.0) {
            return DVector::from_fn(n, |r, _| at(&self.states, i, r));
        }
        let s = ((t - ta) / h).clamp(0.0, 1.0);
        let (s2, s3) = (s * s, s * s * s);
        let h00 = 2.0 * s3 - 3.0 * s2 + 1.0;
        let h10 = s3 - 2.0 * s2 + s;
        let h01 = -2.0 * s3 + 3.0 * s2;
        let h11 = s3 - s2;
        DVector::from_fn(n, |r, _| {
            h00 * at(&self.states, i, r)
                + h10 * h * at(&self.derivatives, i, r)
                + h01 * at(&self.states, i + 1, r)
                + h11 * h * at(&self.derivatives, i + 1, r)
        })
    }

    /// `max |x_c(t)|` over `[t_from, t_to]`, searched on the Hermite interpolant with
    /// `samples` points per step (0 when no step meets the interval).
    ///
    /// A `component` that is not a state of the trajectory gives NaN, as does a NaN on the
    /// interpolant inside the interval.
    pub fn peak_abs(&self, component: usize, t_from: f64, t_to: f64, samples: usize) -> f64 {
        let n = self.states.first().map_or(0, |x| x.len());
        if component >= n {
            return f64::NAN;
        }
        let mut peak = 0.0_f64;
        let samples = samples.max(1);
        for i in 0..self.times.len().saturating_sub(1) {
            let (ta, tb) = (self.times[i], self.times[i + 1]);
            if tb <= ta || tb < t_from || ta > t_to {
                continue;
            }
            for j in 0..=samples {
                let t = ta + (tb - ta) * j as f64 / samples as f64;
                if t >= t_from && t <= t_to {
                    let v = self
                        .hermite(i, t)
                        .get(component)
                        .copied()
                        .unwrap_or(f64::NAN);
                    if v.is_nan() {
                        return f64::NAN;
                    }
                    peak = peak.max(v.abs());
                }
            }
        }
        peak
    }
}

/// Integrates the plant from `x0` over `[t0, t1]` under the control `control(t, u)`.
pub fn simulate<P: Plant, U: Fn(f64, &mut [f64])>(
    plant: &P,
    parameters: &[f64],
    x0: &[f64],
    t0: f64,
    t1: f64,
    control: U,
    options: &IntegratorOptions,
) -> Result<Trajectory, IntegrationError> {
    let field = PlantField {
        plant,
        parameters,
        control,
        n: plant.states(),
        m: plant.controls(),
        u: RefCell::new(SmallVec::from_elem(0.0, plant.controls())),
    };
    let _ = field.m;
    let flow = integrate(&field, t0, t1, x0, None, true, options)?;
    let mut trajectory = Trajectory::default();
    let mut dx = vec![0.0; field.n];
    for (t, x) in flow.steps {
        field.rhs(t, x.as_slice(), &mut dx);
        trajectory.times.push(t);
        trajectory.states.push(x);
        trajectory.derivatives.push(DVector::from_column_slice(&dx));
    }
    Ok(trajectory)
}

/// Applies the plan's `u*(t)` on `[t0, tf]` and `u = 0` on `[tf, t_end]` to the plant with
/// `parameters`, from the plan's initial state.
pub fn feed_forward<P: Plant>(
    problem: &Problem<P>,
    plan: &Solution,
    parameters: &[f64],
    t_end: f64,
    options: &IntegratorOptions,
) -> Result<Trajectory, SimulationError> {
    let plant = problem.plant();
    let x0 = plan.state(plan.t0);
    let failure = RefCell::new(None);
    let control = |t: f64, u: &mut [f64]| match plan.control(problem, t) {
        Ok(v) => u.copy_from_slice(v.as_slice()),
        Err(e) => {
            u.fill(f64::NAN);
            failure.borrow_mut().get_or_insert(e);
        }
    };
    let first = simulate(
        plant,
        parameters,
        x0.as_slice(),
        plan.t0,
        plan.tf,
        control,
        options,
    );
    if let Some(e) = failure.borrow_mut().take() {
        return Err(e.into());
    }
    let mut trajectory = first?;
    if t_end > plan.tf {
        let xf = trajectory
            .last_state()
            .cloned()
            .unwrap_or_else(|| x0.clone());
        let rest = simulate(
            plant,
            parameters,
            xf.as_slice(),
            plan.tf,
            t_end,
            |_, u: &mut [f64]| u.fill(0.0),
            options,
        )?;
        trajectory.append(rest);
    }
    Ok(trajectory)
}
