//! The diffsol side of [`super::integrate`]: the problem built from the caller's field (with the
//! directions as parameters for the sensitivities), the solver dispatch, and the stepping loop.

use std::cell::Cell;

use super::{IntegrationError, IntegratorOptions, Method, VectorField, map_diffsol_error};
use diffsol::{
    DiffsolError, NalgebraLU, NalgebraMat, NalgebraVec, OdeBuilder, OdeEquations, OdeSolverMethod,
    OdeSolverStopReason, VectorCommon,
};
use nalgebra::{DMatrix, DVector};

type Mat = NalgebraMat<f64>;
type Lu = NalgebraLU<f64>;

/// Work and health of the closures given to diffsol.
pub(super) struct Tally {
    pub(super) rhs: Cell<usize>,
    pub(super) jac: Cell<usize>,
    /// Time of the first non-finite value produced by the field.
    pub(super) first_nonfinite: Cell<Option<f64>>,
    /// True while the caller's field code runs (to tell its panics from diffsol's).
    pub(super) in_field: Cell<bool>,
    /// Time of the latest field evaluation (reported if diffsol panics).
    pub(super) last_t: Cell<f64>,
}

impl Tally {
    pub(super) fn new() -> Self {
        Self {
            rhs: Cell::new(0),
            jac: Cell::new(0),
            first_nonfinite: Cell::new(None),
            in_field: Cell::new(false),
            last_t: Cell::new(f64::NAN),
        }
    }

    #[inline]
    fn note_output(&self, t: f64, out: &[f64]) {
        if self.first_nonfinite.get().is_none() && !out.iter().all(|v| v.is_finite()) {
            self.first_nonfinite.set(Some(t));
        }
    }

    #[inline]
    fn call_rhs(&self, field: &dyn VectorField, t: f64, y: &[f64], dy: &mut [f64]) {
        self.rhs.set(self.rhs.get().wrapping_add(1));
        self.last_t.set(t);
        self.in_field.set(true);
        field.rhs(t, y, dy);
        self.in_field.set(false);
        self.note_output(t, dy);
    }

    #[inline]
    fn call_jac(&self, field: &dyn VectorField, t: f64, y: &[f64], v: &[f64], jv: &mut [f64]) {
        self.jac.set(self.jac.get().wrapping_add(1));
        self.last_t.set(t);
        self.in_field.set(true);
        field.jacobian_vector(t, y, v, jv);
        self.in_field.set(false);
        self.note_output(t, jv);
    }
}

/// What the stepping loop hands back.
pub(super) struct Raw {
    pub(super) y_end: DVector<f64>,
    pub(super) sensitivity: Option<DMatrix<f64>>,
    pub(super) steps: Vec<(f64, DVector<f64>)>,
    pub(super) nsteps: usize,
}

/// Everything [`drive`] needs besides the solver.
pub(super) struct Job<'t> {
    pub(super) t_start: f64,
    pub(super) t_end: f64,
    pub(super) record: bool,
    pub(super) max_steps: usize,
    pub(super) initial_step: Option<f64>,
    pub(super) with_sens: bool,
    pub(super) tally: &'t Tally,
}
/// Builds a problem without parameters and integrates it.
pub(super) fn run_plain(
    field: &dyn VectorField,
    y_start: &[f64],
    options: &IntegratorOptions,
    job: &Job<'_>,
) -> Result<Raw, IntegrationError> {
    let n = y_start.len();
    let tally = job.tally;
    let mut problem = OdeBuilder::<Mat>::new()
        .t0(job.t_start)
        .rtol(options.rtol)
        .atol([options.atol])
        .rhs_implicit(
            |x: &[f64], _p: &[f64], t: f64, y: &mut [f64]| tally.call_rhs(field, t, x, y),
            |x: &[f64], _p: &[f64], t: f64, v: &[f64], y: &mut [f64]| {
                tally.call_jac(field, t, x, v, y)
            },
        )
        .init(
            |_p: &[f64], _t: f64, y: &mut [f64]| y.copy_from_slice(y_start),
            n,
        )
        .build()
        .map_err(|e| map_error(e, job.t_start, job))?;
    problem.ode_options.max_number_timesteps = job.max_steps;
    let problem = &problem;
    with_solver!(options.method, problem, |solver| drive(solver, job))
}

/// Builds the problem with the directions as parameters and integrates it with forward
/// sensitivities.
pub(super) fn run_sens(
    field: &dyn VectorField,
    y_start: &[f64],
    d: &DMatrix<f64>,
    options: &IntegratorOptions,
    job: &Job<'_>,
) -> Result<Raw, IntegrationError> {
    let n = y_start.len();
    let q = d.ncols();
    let tally = job.tally;
    // Integrate unit-scaled directions (max-abs 1 per column) and scale back afterwards: the
    // variational equations are linear, so this is exact, and it makes the sensitivity error
    // control (and diffsol's step-size selection) independent of the directions' magnitudes.
    let scales: Vec<f64> = d
        .column_iter()
        .map(|c| {
            let m = c.amax();
            if m > 0.0 { m } else { 1.0 }
        })
        .collect();
    let mut unit = d.clone();
    for (mut c, &sc) in unit.column_iter_mut().zip(&scales) {
        c /= sc;
    }
    let d = &unit;
    let builder = OdeBuilder::<Mat>::new()
        .t0(job.t_start)
        .rtol(options.rtol)
        .atol([options.atol])
        .p(std::iter::repeat_n(0.0, q))
        .rhs_sens_implicit(
            |x: &[f64], _p: &[f64], t: f64, y: &mut [f64]| tally.call_rhs(field, t, x, y),
            |x: &[f64], _p: &[f64], t: f64, v: &[f64], y: &mut [f64]| {
                tally.call_jac(field, t, x, v, y)
            },
            // ∂g/∂p = 0: the directions only enter through the initial state.
            |_x: &[f64], _p: &[f64], _t: f64, _v: &[f64], y: &mut [f64]| y.fill(0.0),
        )
        .init_sens(
            // y(t_start; p) = y_start + D p
            |p: &[f64], _t: f64, y: &mut [f64]| {
                y.copy_from_slice(y_start);
                gemv_add(d, p, y);
            },
            // (∂y₀/∂p) v = D v
            |_p: &[f64], _t: f64, v: &[f64], y: &mut [f64]| {
                y.fill(0.0);
                gemv_add(d, v, y);
            },
            n,
        );
    let builder = if options.sensitivity_error_control {
        builder.sens_rtol(options.rtol).sens_atol([options.atol])
    } else {
        builder.turn_off_sensitivities_error_control()
    };
    let mut problem = builder
        .build()
        .map_err(|e| map_error(e, job.t_start, job))?;
    problem.ode_options.max_number_timesteps = job.max_steps;
    let problem = &problem;
    let mut raw = match options.method {
        Method::Tsit45 => drive(problem.tsit45_sens(), job),
        Method::Bdf => drive(problem.bdf_sens::<Lu>(), job),
        Method::Esdirk34 => drive(problem.esdirk34_sens::<Lu>(), job),
        Method::TrBdf2 => drive(problem.tr_bdf2_sens::<Lu>(), job),
    }?;
    if let Some(s) = raw.sensitivity.as_mut() {
        for (mut c, &sc) in s.column_iter_mut().zip(&scales) {
            c *= sc;
        }
        if !s.iter().all(|v| v.is_finite()) {
            // Φ·D itself overflows.
            return Err(IntegrationError::NonFinite { time: job.t_end });
        }
    }
    Ok(raw)
}

/// `y += D v` (lengths are guaranteed by diffsol: `v` has `q`, `y` has `n` entries).
#[inline]
fn gemv_add(d: &DMatrix<f64>, v: &[f64], y: &mut [f64]) {
    for (j, &vj) in v.iter().enumerate().take(d.ncols()) {
        if vj != 0.0 {
            for (yi, &dij) in y.iter_mut().zip(d.column(j).iter()) {
                *yi += dij * vj;
            }
        }
    }
}

fn column_of(v: &NalgebraVec<f64>) -> DVector<f64> {
    // A NalgebraVec with one batch lane is an n × 1 column-major matrix.
    DVector::from_column_slice(v.inner().as_slice())
}

/// Steps a freshly built solver to `job.t_end`.
fn drive<'a, Eqn, S>(
    solver: Result<S, DiffsolError>,
    job: &Job<'_>,
) -> Result<Raw, IntegrationError>
where
    Eqn: OdeEquations<T = f64, V = NalgebraVec<f64>> + 'a,
    S: OdeSolverMethod<'a, Eqn>,
{
    let tally = job.tally;
    let mut solver = solver.map_err(|e| map_error(e, job.t_start, job))?;
    // Building the solver evaluated g(t_start, y_start) into dy (and (∂g/∂y)·D into ds): a
    // field that is already non-finite there cannot be integrated. (A non-finite value at
    // diffsol's trial point for the initial step size is not fatal by itself.)
    {
        let st = solver.state();
        let all_finite = |v: &NalgebraVec<f64>| v.inner().iter().all(|x| x.is_finite());
        if !all_finite(st.dy) || (job.with_sens && !all_finite(st.ds)) {
            return Err(IntegrationError::NonFinite { time: job.t_start });
        }
    }
    if let Some(h) = job.initial_step {
        *solver.state_mut().h = h;
    }
    solver
        .set_stop_time(job.t_end)
        .map_err(|e| map_error(e, solver.state().t, job))?;

    let mut steps = Vec::new();
    if job.record {
        steps.push((job.t_start, column_of(solver.state().y)));
    }
    // diffsol enforces max_steps itself; this bound only guards against a step() that keeps
    // returning Ok without progress.
    let guard = job.max_steps.saturating_add(2);
    let mut calls = 0usize;
    loop {
        calls += 1;
        if calls > guard {
            return Err(IntegrationError::TooManySteps {
                time: solver.state().t,
                max_steps: job.max_steps,
            });
        }
        match solver.step() {
            Ok(OdeSolverStopReason::TstopReached) => {
                if job.record {
                    steps.push((job.t_end, column_of(solver.state().y)));
                }
                break;
            }
            Ok(OdeSolverStopReason::InternalTimestep) => {
                if job.record {
                    let st = solver.state();
                    steps.push((st.t, column_of(st.y)));
                }
            }
            Ok(OdeSolverStopReason::RootFound(t, _)) => {
                // No root function is given, so this cannot happen; report rather than loop.
                return Err(IntegrationError::Solver {
                    time: t,
                    message: "unexpected root found".to_string(),
                });
            }
            Err(e) => return Err(map_error(e, solver.state().t, job)),
        }
    }

    let state = solver.state();
    let y_end = column_of(state.y);
    let sensitivity = if job.with_sens {
        // The sensitivities are one batch lane per parameter: an n × q column-major matrix.
        Some(state.s.inner().clone())
    } else {
        None
    };
    let finite = y_end.iter().all(|v| v.is_finite())
        && sensitivity
            .as_ref()
            .is_none_or(|s| s.iter().all(|v| v.is_finite()));
    if !finite {
        return Err(IntegrationError::NonFinite {
            time: tally.first_nonfinite.get().unwrap_or(job.t_end),
        });
    }
    let nsteps = solver.get_statistics().number_of_steps;
    Ok(Raw {
        y_end,
        sensitivity,
        steps,
        nsteps,
    })
}

/// Maps a diffsol error raised at solver time `time`.
fn map_error(e: DiffsolError, time: f64, job: &Job<'_>) -> IntegrationError {
    map_diffsol_error(
        e,
        time,
        job.tally.first_nonfinite.get(),
        job.max_steps,
        (job.t_start, job.t_end),
    )
}
