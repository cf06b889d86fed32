//! `desens._desens`: the Python extension module of `desens` (pyo3).
//!
//! A `Problem` is a problem file ([`ProblemFile`], `docs/problem-files.md`) held as data: a
//! built-in case or a plant given as equations, whose derivatives all come by AD in the
//! library. Solving builds the typed problem from it exactly as `desens solve` does, with the
//! GIL released, and returns a `Plan`: the [`Solution`] with the completed problem it solves,
//! so that a plan can rebuild its problem anywhere (after unpickling in another process, say)
//! and evaluate `u*(t)` or feed its control forward to a perturbed plant.
//!
//! Errors: invalid input (a bad file, an unknown parameter, an invalid option) raises
//! `ValueError` with the library's message, which names the field; a file that cannot be read
//! `OSError`; a solve that does not converge `desens.SolveError`, whose `last_iterate` is the
//! last iterate as a `Plan` (or `None` when the solve broke down without one). A panic of the
//! library comes back as pyo3's `PanicException`, never as a crash of the interpreter.

use desens::analysis::{
    AnalysisError, Distribution, Evaluator, FeedForward, MonteCarloOptions, ResidualVibration,
    ResidualWindow, evaluate_points, monte_carlo_points, residual_vibration,
};
use desens::continuation::ContinuationRecord;
use desens::error::{Error, FileError, ProblemError};
use desens::integrate::IntegratorOptions;
use desens::plant::Plant;
use desens::problem_file::{
    BuiltProblem, Case, CaseProblem, ProblemFile, SolverMethod, check_solution, route,
};
use desens::solution::Solution;
use numpy::ndarray::Array2;
use numpy::{
    AllowTypeChange, IntoPyArray, PyArray1, PyArray2, PyArrayLike1, PyArrayLike2, PyArrayMethods,
};
use pyo3::exceptions::{PyOSError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::time::Instant;

pyo3::create_exception!(
    desens,
    SolveError,
    PyRuntimeError,
    "A solve did not converge or broke down numerically. `last_iterate` is the last iterate as \
     a `Plan` (`None` when there is none)."
);

/// Runs `$body` with `$p` bound to the typed problem of any [`CaseProblem`].
macro_rules! on_case {
    ($problem:expr, $p:ident => $body:expr) => {
        match $problem {
            CaseProblem::MassSpring($p) => $body,
            CaseProblem::FlexibleLink($p) => $body,
            CaseProblem::Equations($p) => $body,
        }
    };
}

fn value_error(message: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(message.to_string())
}

/// A library error as the Python exception of its kind.
fn py_error(e: Error) -> PyErr {
    match &e {
        Error::File(FileError::Read { .. }) | Error::Io { .. } => PyOSError::new_err(e.to_string()),
        _ if e.is_input() => value_error(e),
        _ => SolveError::new_err(e.to_string()),
    }
}

fn file_error(e: FileError) -> PyErr {
    py_error(Error::File(e))
}

fn problem_error(e: ProblemError) -> PyErr {
    value_error(e)
}

fn analysis_error(e: AnalysisError) -> PyErr {
    py_error(Error::Analysis(e))
}

/// Everything a plan carries across process boundaries: the problem it solves (every default
/// made explicit, as `solve --out` writes it) and the solve's result.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct PlanState {
    /// The problem as solved.
    problem: ProblemFile,
    /// The plan, or the last iterate when the solve did not converge.
    solution: Solution,
    /// Cost of the nominal plan the robust chain started from.
    nominal_cost: Option<f64>,
    /// Whether the whole chain converged.
    converged: bool,
    /// What did not converge.
    failure: Option<String>,
    /// How the plan was reached.
    route: String,
    /// The σ-continuation path of the robust chain.
    continuation: Vec<ContinuationRecord>,
    /// Wall time of the solve inside the library [s].
    solve_seconds: f64,
}

/// Builds and solves `spec` (no GIL needed).
fn solve_spec(spec: &ProblemFile) -> Result<PlanState, Error> {
    let built: BuiltProblem = spec.build()?;
    let completed = spec.completed()?;
    let start = Instant::now();
    // The route of `desens solve`, from the default guess.
    let planned =
        on_case!(&built.problem, p => route::plan(p, &built.solver, &built.robust, None))?;
    Ok(PlanState {
        problem: completed,
        nominal_cost: planned.nominal.as_ref().map(|n| n.cost),
        solution: planned.solution,
        converged: planned.converged,
        failure: planned.failure,
        route: planned.route.describe().to_string(),
        continuation: planned.path,
        solve_seconds: start.elapsed().as_secs_f64(),
    })
}

/// Sets parameter `name` of `spec`, refusing names the plant does not have.
fn set_parameter(spec: &mut ProblemFile, name: &str, value: f64) -> Result<(), ProblemError> {
    let names = spec.parameter_names();
    if !names.iter().any(|n| n == name) {
        return Err(ProblemError::UnknownParameter {
            name: name.to_string(),
            available: names,
        });
    }
    spec.plant.parameters.insert(name.to_string(), value);
    Ok(())
}

/// A problem: a built-in case or a plant given as equations, its horizon and boundary
/// conditions, the parameters to desensitize and the solver settings, exactly as a problem
/// file (`docs/problem-files.md`). Immutable: the `with_*` methods return new problems.
#[pyclass(module = "desens", name = "Problem", frozen)]
#[derive(Clone)]
struct PyProblem {
    spec: ProblemFile,
}

impl PyProblem {
    fn checked(spec: ProblemFile) -> PyResult<Self> {
        // Validate now, so that a bad problem fails where it is made.
        spec.build().map_err(py_error)?;
        Ok(Self { spec })
    }
}

#[pymethods]
impl PyProblem {
    /// Reads a problem from JSON text (the problem-file format); `origin` names it in errors.
    #[staticmethod]
    #[pyo3(signature = (text, origin = "<dict>"))]
    fn from_json(text: &str, origin: &str) -> PyResult<Self> {
        Self::checked(ProblemFile::from_json(text, origin).map_err(file_error)?)
    }

    /// A problem from a dict of the problem-file schema (`json.dumps` of it, read strictly:
    /// unknown fields, wrong types and NaN are `ValueError`s naming the field).
    #[staticmethod]
    fn from_dict(d: &Bound<'_, PyAny>) -> PyResult<Self> {
        let json = d.py().import("json")?;
        let kwargs = PyDict::new(d.py());
        kwargs.set_item("allow_nan", false)?;
        let text: String = json
            .call_method("dumps", (d,), Some(&kwargs))
            .map_err(|e| value_error(format!("the problem is not JSON data: {e}")))?
            .extract()?;
        Self::from_json(&text, "<dict>")
    }

    /// The problem as a dict of the problem-file schema.
    fn to_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        py.import("json")?
            .call_method1("loads", (self.spec.to_json(),))
    }

    /// Reads a problem file.
    #[staticmethod]
    fn from_file(path: std::path::PathBuf) -> PyResult<Self> {
        Self::checked(ProblemFile::load(&path).map_err(file_error)?)
    }

    /// The paper's problem of a built-in case (`"mass-spring"` or `"flexible-link"`), nominal.
    #[staticmethod]
    fn case(name: &str) -> PyResult<Self> {
        let case = Case::ALL
            .into_iter()
            .find(|c| c.name() == name)
            .ok_or_else(|| {
                value_error(format!(
                    "unknown case {name:?}; the cases are {}",
                    Case::ALL.map(Case::name).join(", ")
                ))
            })?;
        Self::checked(ProblemFile::for_case(case))
    }

    /// The problem as problem-file JSON (pretty-printed).
    fn to_json(&self) -> String {
        self.spec.to_json()
    }

    /// The problem with every default made explicit (parameters, boundary conditions,
    /// friction model), as `desens solve --out` writes it.
    fn completed(&self) -> PyResult<Self> {
        Ok(Self {
            spec: self.spec.completed().map_err(problem_error)?,
        })
    }

    /// `"mass-spring"`, `"flexible-link"` or `"equations"`.
    #[getter]
    fn kind(&self) -> &'static str {
        self.spec.plant.label()
    }

    /// Parameter names, in the order of the parameter vector.
    #[getter]
    fn parameter_names(&self) -> Vec<String> {
        self.spec.parameter_names()
    }

    /// Parameter values by name (the nominal values with the problem's overrides).
    #[getter]
    fn parameters(&self) -> PyResult<BTreeMap<String, f64>> {
        let values = self.spec.parameter_values().map_err(problem_error)?;
        Ok(self
            .spec
            .parameter_names()
            .into_iter()
            .zip(values)
            .collect())
    }

    /// The parameters desensitized by the problem as given.
    #[getter]
    fn desensitize(&self) -> Vec<String> {
        self.spec.desensitize.clone()
    }

    /// The parameter a robust solve desensitizes when the problem names none: the case's
    /// uncertain parameter, or the first of `desensitize` for equations.
    #[getter]
    fn uncertain_parameter(&self) -> Option<String> {
        self.spec.uncertain_parameter()
    }

    /// Initial time.
    #[getter]
    fn t0(&self) -> f64 {
        self.spec.t0
    }

    /// Final time.
    #[getter]
    fn tf(&self) -> f64 {
        self.spec.tf
    }

    /// The window after `tf` in which residual vibration is measured by default [s].
    #[getter]
    fn residual_window(&self) -> f64 {
        self.spec.residual_window()
    }

    /// A copy with parameter values replaced (by name).
    fn with_parameters(&self, values: BTreeMap<String, f64>) -> PyResult<Self> {
        let mut spec = self.spec.clone();
        for (name, value) in values {
            set_parameter(&mut spec, &name, value).map_err(problem_error)?;
        }
        Self::checked(spec)
    }

    /// A copy that desensitizes `names` (an empty list: the nominal problem).
    fn with_desensitize(&self, names: Vec<String>) -> PyResult<Self> {
        let mut spec = self.spec.clone();
        spec.desensitize = names;
        Self::checked(spec)
    }

    /// Solves the problem and returns its `Plan`.
    ///
    /// `robust`: `None` solves the problem as given; `True` desensitizes the problem's
    /// `desensitize`, or its uncertain parameter when it names none; `False` solves the nominal
    /// problem. `desensitize` names the parameters explicitly instead. `method`: `None` for the
    /// problem's own (shooting by default), `"shooting"` or `"collocation"`.
    ///
    /// A desensitized problem solved by shooting goes nominal solve → σ-continuation, as
    /// `desens solve` does. The GIL is released while the library works.
    ///
    /// Raises `desens.SolveError` (with `last_iterate`) when the solve does not converge, unless
    /// `check=False`, which returns the last iterate as a plan with `converged == False`.
    #[pyo3(signature = (robust = None, method = None, desensitize = None, check = true))]
    fn solve(
        &self,
        py: Python<'_>,
        robust: Option<bool>,
        method: Option<&str>,
        desensitize: Option<Vec<String>>,
        check: bool,
    ) -> PyResult<PyPlan> {
        let mut spec = self.spec.clone();
        match (desensitize, robust) {
            (Some(names), _) => spec.desensitize = names,
            (None, Some(false)) => spec.desensitize.clear(),
            (None, Some(true)) if spec.desensitize.is_empty() => {
                let name = spec.uncertain_parameter().ok_or_else(|| {
                    value_error(
                        "robust=True: name the parameters to desensitize (desensitize=[...] or \
                         the problem's desensitize) for a plant given as equations",
                    )
                })?;
                spec.desensitize = vec![name];
            }
            _ => {}
        }
        match method {
            None => {}
            Some("shooting") => spec.solver.method = SolverMethod::Shooting,
            Some("collocation") => spec.solver.method = SolverMethod::Collocation,
            Some(other) => {
                return Err(value_error(format!(
                    "unknown method {other:?}; the methods are \"shooting\" and \"collocation\""
                )));
            }
        }
        let state = py.detach(|| solve_spec(&spec)).map_err(py_error)?;
        let plan = PyPlan { state };
        if check && !plan.state.converged {
            let message = plan
                .state
                .failure
                .clone()
                .unwrap_or_else(|| "the solve did not converge".into());
            let err = SolveError::new_err(message);
            err.value(py).setattr("last_iterate", Py::new(py, plan)?)?;
            return Err(err);
        }
        Ok(plan)
    }

    fn __repr__(&self) -> String {
        let d = if self.spec.desensitize.is_empty() {
            String::from("nominal")
        } else {
            format!("desensitize={:?}", self.spec.desensitize)
        };
        format!(
            "Problem({}, t0={}, tf={}, {d})",
            self.spec.plant.label(),
            self.spec.t0,
            self.spec.tf
        )
    }

    fn __eq__(&self, other: &Self) -> bool {
        self.spec == other.spec
    }

    fn __reduce__<'py>(&self, py: Python<'py>) -> PyResult<(Bound<'py, PyAny>, (String,))> {
        let restore = py.import("desens")?.getattr("_restore_problem")?;
        Ok((restore, (self.spec.to_json(),)))
    }
}

/// Times of a default dense grid: 401 points from `t0` to `tf`.
const GRID: usize = 401;

/// A solved plan (or a last iterate): cost and convergence, the dense trajectory as numpy
/// arrays, `u*(t)`, feed-forward simulation on perturbed plants. Pickles (as the JSON of the
/// solution and of the problem it solves), so it can cross process boundaries.
#[pyclass(module = "desens", name = "Plan", frozen)]
#[derive(Clone)]
struct PyPlan {
    state: PlanState,
}

impl PyPlan {
    fn problem_typed(&self) -> PyResult<CaseProblem> {
        self.state.problem.problem().map_err(py_error)
    }

    fn grid(&self) -> Vec<f64> {
        let s = &self.state.solution;
        (0..GRID)
            .map(|i| s.t0 + (s.tf - s.t0) * i as f64 / (GRID - 1) as f64)
            .collect()
    }

    /// `rows × cols` from `f(t)`, called once per time, in order.
    fn rows<'py>(
        py: Python<'py>,
        times: &[f64],
        cols: usize,
        mut f: impl FnMut(f64) -> Vec<f64>,
    ) -> Bound<'py, PyArray2<f64>> {
        let mut flat = Vec::with_capacity(times.len() * cols);
        for &t in times {
            let v = f(t);
            flat.extend((0..cols).map(|i| v.get(i).copied().unwrap_or(f64::NAN)));
        }
        // The shape matches the data by construction.
        Array2::from_shape_vec((times.len(), cols), flat)
            .unwrap_or_else(|_| Array2::from_elem((times.len(), cols), f64::NAN))
            .into_pyarray(py)
    }

    fn controls_at(&self, times: &[f64]) -> PyResult<Vec<Vec<f64>>> {
        let problem = self.problem_typed()?;
        let s = &self.state.solution;
        on_case!(&problem, p => {
            // A last iterate of a failed nominal stage carries the nominal problem's state.
            let nominal;
            let p = if s.dimension() == p.dimension() {
                p
            } else {
                nominal = p.nominal();
                &nominal
            };
            times
                .iter()
                .map(|&t| {
                    s.control(p, t)
                        .map(|u| u.as_slice().to_vec())
                        .map_err(|e| py_error(Error::Pmp(e)))
                })
                .collect()
        })
    }

    /// Residual vibration of the plan on the plant with `parameters`, over `window` after `tf`.
    fn residual(
        &self,
        parameters: &[f64],
        window: &ResidualWindow,
    ) -> Result<(ResidualVibration, desens::simulate::Trajectory), PyErr> {
        let problem = self.problem_typed()?;
        let plan = &self.state.solution;
        on_case!(&problem, p => {
            let ev = FeedForward::from_plan(p, plan, &IntegratorOptions::default())
                .map_err(analysis_error)?;
            let tf = ev.motion_end();
            let trajectory = ev
                .simulate(parameters, tf + window.duration)
                .map_err(analysis_error)?;
            let r = residual_vibration(&trajectory, tf, parameters, window)
                .map_err(analysis_error)?;
            Ok((r, trajectory))
        })
    }

    fn window(&self, horizon: Option<f64>) -> PyResult<ResidualWindow> {
        let duration = horizon.unwrap_or_else(|| self.state.problem.residual_window());
        if !(duration.is_finite() && duration > 0.0) {
            return Err(value_error(format!(
                "horizon must be positive and finite, found {duration}"
            )));
        }
        Ok(ResidualWindow {
            output: self
                .state
                .problem
                .response_output()
                .map_err(|e| py_error(e.into()))?,
            duration,
        })
    }

    /// The parameter vector with `perturb` applied, checked.
    fn perturbed(&self, perturb: &BTreeMap<String, f64>) -> PyResult<Vec<f64>> {
        let mut spec = self.state.problem.clone();
        for (name, value) in perturb {
            set_parameter(&mut spec, name, *value).map_err(problem_error)?;
        }
        spec.parameter_values().map_err(problem_error)
    }

    /// Residual vibration at each parameter vector of `points` (rows of NaN and the message
    /// for points whose simulation fails), on `threads` threads (`None`: rayon's global pool).
    fn evaluate(
        &self,
        points: &[Vec<f64>],
        window: &ResidualWindow,
        threads: Option<usize>,
    ) -> PyResult<Vec<(f64, f64, Option<String>)>> {
        let spec = &self.state.problem;
        let plan = &self.state.solution;
        let run = || -> Result<Vec<(f64, f64, Option<String>)>, Error> {
            // Built on the thread that runs the study (a problem is not `Sync`).
            let problem = spec.problem()?;
            on_case!(&problem, p => {
                let ev = FeedForward::from_plan(p, plan, &IntegratorOptions::default())
                    .map_err(Error::Analysis)?;
                evaluate_points(&ev, points, None, |ev, q| {
                    let tf = ev.motion_end();
                    let point = ev
                        .simulate(q, tf + window.duration)
                        .and_then(|trajectory| residual_vibration(&trajectory, tf, q, window));
                    Ok(match point {
                        Ok(r) if r.peak.is_finite() && r.rms.is_finite() => (r.peak, r.rms, None),
                        Ok(r) => (r.peak, r.rms, Some("non-finite residual vibration".into())),
                        Err(e) => (f64::NAN, f64::NAN, Some(e.to_string())),
                    })
                })
                .map_err(Error::Analysis)
            })
        };
        let result = match threads {
            None => run(),
            Some(n) => rayon::ThreadPoolBuilder::new()
                .num_threads(n.max(1))
                .build()
                .map_err(|e| value_error(format!("threads={n}: {e}")))?
                .install(run),
        };
        result.map_err(py_error)
    }
}

#[pymethods]
impl PyPlan {
    /// The cost `J`.
    #[getter]
    fn cost(&self) -> f64 {
        self.state.solution.cost
    }

    /// True when the whole solve (for a robust plan: the chain) converged.
    #[getter]
    fn converged(&self) -> bool {
        self.state.converged
    }

    /// Why the solver stopped (`"converged"`, …).
    #[getter]
    fn termination(&self) -> String {
        self.state.solution.termination.to_string()
    }

    /// What did not converge, or `None`.
    #[getter]
    fn failure(&self) -> Option<String> {
        self.state.failure.clone()
    }

    /// The desensitized parameters (empty for a nominal plan).
    #[getter]
    fn desensitized(&self) -> Vec<String> {
        self.state.solution.desensitized.clone()
    }

    /// The problem this plan solves, every default explicit.
    #[getter]
    fn problem(&self) -> PyProblem {
        PyProblem {
            spec: self.state.problem.clone(),
        }
    }

    /// Initial time.
    #[getter]
    fn t0(&self) -> f64 {
        self.state.solution.t0
    }

    /// Final time.
    #[getter]
    fn tf(&self) -> f64 {
        self.state.solution.tf
    }

    /// The dense grid: 401 times from `t0` to `tf`.
    #[getter]
    fn t<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_vec(py, self.grid())
    }

    /// States on the grid, shape `(401, n)`.
    #[getter]
    fn x<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let s = &self.state.solution;
        Self::rows(py, &self.grid(), s.states, |t| {
            s.state(t).as_slice().to_vec()
        })
    }

    /// Controls `u*(t)` on the grid, shape `(401, m)`.
    #[getter]
    #[allow(non_snake_case)]
    fn u<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let times = self.grid();
        let mut u = self.controls_at(&times)?.into_iter();
        Ok(Self::rows(py, &times, self.state.solution.controls, |_| {
            u.next().unwrap_or_default()
        }))
    }

    /// Sensitivities `S = ∂x/∂η` on the grid, shape `(401, q, n)` (`q` desensitized
    /// parameters).
    #[getter]
    #[allow(non_snake_case)]
    fn S<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let s = &self.state.solution;
        let (n, q) = (s.states, s.desensitized.len());
        let flat = Self::rows(py, &self.grid(), n * q, |t| {
            s.sensitivity(t).as_slice().to_vec()
        });
        flat.reshape([GRID, q, n])
            .map(Bound::into_any)
            .map_err(value_error)
    }

    /// Costates `λ` on the grid, shape `(401, n(1+q))`.
    #[getter]
    fn costates<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let s = &self.state.solution;
        Self::rows(py, &self.grid(), s.augmented_states(), |t| {
            s.costate(t).as_slice().to_vec()
        })
    }

    /// State names.
    #[getter]
    fn state_names(&self) -> PyResult<Vec<String>> {
        let problem = self.problem_typed()?;
        Ok(on_case!(&problem, p => p.plant().state_names()))
    }

    /// Control names.
    #[getter]
    fn control_names(&self) -> PyResult<Vec<String>> {
        let problem = self.problem_typed()?;
        Ok(on_case!(&problem, p => p.plant().control_names()))
    }

    /// `x(t)` at the given times, shape `(len(t), n)`.
    fn state<'py>(
        &self,
        py: Python<'py>,
        t: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let times = times_of(t)?;
        let s = &self.state.solution;
        Ok(Self::rows(py, &times, s.states, |t| {
            s.state(t).as_slice().to_vec()
        }))
    }

    /// `u*(t)` at the given times, computed from the dense `y(t)` by the minimum principle,
    /// shape `(len(t), m)`.
    fn control<'py>(
        &self,
        py: Python<'py>,
        t: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let times = times_of(t)?;
        let u = py.detach(|| self.controls_at(&times))?;
        let mut it = u.into_iter();
        Ok(Self::rows(py, &times, self.state.solution.controls, |_| {
            it.next().unwrap_or_default()
        }))
    }

    /// The report of the solve, as `desens solve` writes it to `report.json` (a dict).
    #[getter]
    fn report<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let s = &self.state.solution;
        let u0 = self
            .controls_at(&[s.t0])
            .ok()
            .and_then(|u| u.into_iter().next())
            .unwrap_or_else(|| vec![f64::NAN; s.controls]);
        let report = serde_json::json!({
            "case": self.state.problem.plant.label(),
            "desensitized": s.desensitized,
            "converged": self.state.converged,
            "failure": self.state.failure,
            "route": self.state.route,
            "method": s.method,
            "termination": s.termination.to_string(),
            "cost": s.cost,
            "u0": u0,
            "residual_norm": s.residual_norm,
            "boundary_residual": s.boundary_residual,
            "lambda0": s.initial_costate().as_slice(),
            "newton_iterations": s.counters.newton_iterations,
            "counters": s.counters,
            "continuation": self.state.continuation,
            "nominal_cost": self.state.nominal_cost,
            "solve_seconds": self.state.solve_seconds,
        });
        json_to_py(py, &report)
    }

    /// The solution as JSON (the `solution.json` of `desens solve --out`).
    fn solution_json(&self) -> PyResult<String> {
        self.state
            .solution
            .to_json()
            .map_err(|e| value_error(format!("cannot serialize the solution: {e}")))
    }

    /// Feeds the plan's control forward, open loop, to the plant with the parameters of
    /// `perturb` (by name) changed, with `u = 0` after `tf`, and measures the residual
    /// vibration of the problem's output over `horizon` seconds after `tf` (default: the
    /// problem's residual window).
    ///
    /// Returns a dict: `t` (integrator steps), `x` (shape `(len(t), n)`), `peak`, `rms`,
    /// `horizon`, `parameters` (the values simulated, by name).
    #[pyo3(signature = (perturb = None, horizon = None))]
    fn simulate<'py>(
        &self,
        py: Python<'py>,
        perturb: Option<BTreeMap<String, f64>>,
        horizon: Option<f64>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let parameters = self.perturbed(&perturb.unwrap_or_default())?;
        let window = self.window(horizon)?;
        let (r, trajectory) = py.detach(|| self.residual(&parameters, &window))?;
        let n = self.state.solution.states;
        let mut states = trajectory.states.iter();
        let x = Self::rows(py, &trajectory.times, n, |_| {
            states
                .next()
                .map(|x| x.as_slice().to_vec())
                .unwrap_or_default()
        });
        let d = PyDict::new(py);
        d.set_item("t", PyArray1::from_vec(py, trajectory.times.clone()))?;
        d.set_item("x", x)?;
        d.set_item("peak", r.peak)?;
        d.set_item("rms", r.rms)?;
        d.set_item("horizon", window.duration)?;
        let names = self.state.problem.parameter_names();
        let values: BTreeMap<String, f64> = names.into_iter().zip(parameters).collect();
        d.set_item("parameters", values)?;
        Ok(d)
    }

    fn __repr__(&self) -> String {
        let s = &self.state.solution;
        format!(
            "Plan({}, {}, cost={}, {})",
            self.state.problem.plant.label(),
            if s.desensitized.is_empty() {
                "nominal".to_string()
            } else {
                format!("desensitized={:?}", s.desensitized)
            },
            s.cost,
            if self.state.converged {
                "converged"
            } else {
                "NOT converged"
            }
        )
    }

    fn __reduce__<'py>(&self, py: Python<'py>) -> PyResult<(Bound<'py, PyAny>, (String,))> {
        let restore = py.import("desens")?.getattr("_restore_plan")?;
        Ok((restore, (plan_to_json(self)?,)))
    }
}

fn plan_to_json(plan: &PyPlan) -> PyResult<String> {
    serde_json::to_string(&plan.state).map_err(|e| value_error(format!("cannot serialize: {e}")))
}

/// The JSON of a pickled plan back to a plan, checked (the problem builds, the solution's
/// knots are consistent and fit the problem).
#[pyfunction]
fn _plan_from_json(text: &str) -> PyResult<PyPlan> {
    let state: PlanState =
        serde_json::from_str(text).map_err(|e| value_error(format!("not a pickled plan: {e}")))?;
    check_solution(&state.solution).map_err(|(knot, defect)| {
        value_error(format!("not a pickled plan: knot {knot}: {defect}"))
    })?;
    let problem = state.problem.problem().map_err(py_error)?;
    let (n, m) = on_case!(&problem, p => (p.plant().states(), p.plant().controls()));
    if state.solution.states != n || state.solution.controls != m {
        return Err(value_error(
            "not a pickled plan: the solution does not fit its problem",
        ));
    }
    Ok(PyPlan { state })
}

/// Times given as a number or as a 1-D array-like of numbers.
fn times_of(t: &Bound<'_, PyAny>) -> PyResult<Vec<f64>> {
    if let Ok(v) = t.extract::<f64>() {
        return Ok(vec![v]);
    }
    let array: PyArrayLike1<'_, f64, AllowTypeChange> = t.extract()?;
    Ok(array.as_slice()?.to_vec())
}

/// A `serde_json::Value` as Python objects (through the `json` module).
fn json_to_py<'py>(py: Python<'py>, value: &serde_json::Value) -> PyResult<Bound<'py, PyAny>> {
    let text = serde_json::to_string(value).map_err(|e| value_error(e.to_string()))?;
    py.import("json")?.call_method1("loads", (text,))
}

/// The index of parameter `name` in `plan`'s problem, or `ValueError`.
fn parameter_index(plan: &PyPlan, name: &str) -> PyResult<usize> {
    let names = plan.state.problem.parameter_names();
    names.iter().position(|n| n == name).ok_or_else(|| {
        problem_error(ProblemError::UnknownParameter {
            name: name.to_string(),
            available: names.clone(),
        })
    })
}

/// Peak (`metric="peak"`) or RMS residual vibration of `plan` on the plant with parameter
/// `name` set to each of `values`, in parallel (rayon; `threads` for a pool of that size).
/// A point whose simulation fails is NaN. Each value is checked as a parameter value first
/// (`ValueError`).
#[pyfunction]
#[pyo3(signature = (plan, name, values, horizon = None, metric = "peak", threads = None))]
fn sweep<'py>(
    py: Python<'py>,
    plan: &PyPlan,
    name: &str,
    values: PyArrayLike1<'py, f64, AllowTypeChange>,
    horizon: Option<f64>,
    metric: &str,
    threads: Option<usize>,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let rows = sweep_rows(py, plan, name, values, horizon, threads)?;
    let pick: fn(&(f64, f64, Option<String>)) -> f64 = match metric {
        "peak" => |r| r.0,
        "rms" => |r| r.1,
        other => {
            return Err(value_error(format!(
                "unknown metric {other:?}; the metrics are \"peak\" and \"rms\""
            )));
        }
    };
    Ok(PyArray1::from_vec(py, rows.iter().map(pick).collect()))
}

/// The rows of a sweep: `(peak, rms, error)` per value (`error` is `None` or the message of the
/// failed simulation, whose peak and RMS are NaN).
#[pyfunction]
#[pyo3(signature = (plan, name, values, horizon = None, threads = None))]
fn sweep_rows<'py>(
    py: Python<'py>,
    plan: &PyPlan,
    name: &str,
    values: PyArrayLike1<'py, f64, AllowTypeChange>,
    horizon: Option<f64>,
    threads: Option<usize>,
) -> PyResult<Vec<(f64, f64, Option<String>)>> {
    let points = points_of_sweep(plan, name, values.as_slice()?)?;
    let window = plan.window(horizon)?;
    py.detach(|| plan.evaluate(&points, &window, threads))
}

/// The parameter vectors of a sweep: the plan's parameters with `name` set to each value, each
/// checked as a parameter value.
fn points_of_sweep(plan: &PyPlan, name: &str, values: &[f64]) -> PyResult<Vec<Vec<f64>>> {
    parameter_index(plan, name)?;
    values
        .iter()
        .map(|&v| {
            let mut perturb = BTreeMap::new();
            perturb.insert(name.to_string(), v);
            plan.perturbed(&perturb)
        })
        .collect()
}

/// The parameter vectors (rows) that `sweep(plan, name, values)` evaluates, checked.
#[pyfunction]
fn sweep_points<'py>(
    py: Python<'py>,
    plan: &PyPlan,
    name: &str,
    values: PyArrayLike1<'py, f64, AllowTypeChange>,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let points = points_of_sweep(plan, name, values.as_slice()?)?;
    let cols = plan.state.problem.parameter_names().len();
    Ok(point_rows(py, &points, cols))
}

/// The parameter vectors `points` as the rows of a `(points, cols)` array.
fn point_rows<'py>(py: Python<'py>, points: &[Vec<f64>], cols: usize) -> Bound<'py, PyArray2<f64>> {
    let index: Vec<f64> = (0..points.len()).map(|i| i as f64).collect();
    PyPlan::rows(py, &index, cols, |i| points[i as usize].clone())
}

/// Residual vibration rows `(peak, rms, error)` at each parameter vector (row) of `points`.
#[pyfunction]
#[pyo3(signature = (plan, points, horizon = None, threads = None))]
fn evaluate_rows<'py>(
    py: Python<'py>,
    plan: &PyPlan,
    points: PyArrayLike2<'py, f64, AllowTypeChange>,
    horizon: Option<f64>,
    threads: Option<usize>,
) -> PyResult<Vec<(f64, f64, Option<String>)>> {
    let array = points.as_array();
    let points: Vec<Vec<f64>> = array.rows().into_iter().map(|r| r.to_vec()).collect();
    let window = plan.window(horizon)?;
    py.detach(|| plan.evaluate(&points, &window, threads))
}

/// The Monte Carlo samples of the library's `monte_carlo`: `n` parameter vectors (rows), the
/// plan's parameters with each of `distributions` — `(name, "uniform", low, high)` or `(name,
/// "normal", mean, std_dev)`, drawn in the order given — from a ChaCha8 stream seeded with
/// `seed`.
#[pyfunction]
fn monte_carlo_samples<'py>(
    py: Python<'py>,
    plan: &PyPlan,
    distributions: Vec<(String, String, f64, f64)>,
    n: usize,
    seed: u64,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let mut draws = Vec::with_capacity(distributions.len());
    for (name, kind, a, b) in &distributions {
        let index = parameter_index(plan, name)?;
        let d = match kind.as_str() {
            "uniform" => Distribution::Uniform { low: *a, high: *b },
            "normal" => Distribution::Normal {
                mean: *a,
                std_dev: *b,
            },
            other => {
                return Err(value_error(format!(
                    "{name}: unknown distribution {other:?}; the distributions are \"uniform\" \
                     (low, high) and \"normal\" (mean, std_dev)"
                )));
            }
        };
        draws.push((index, d));
    }
    let nominal = plan
        .state
        .problem
        .parameter_values()
        .map_err(problem_error)?;
    let options = MonteCarloOptions {
        samples: n,
        seed,
        ..Default::default()
    };
    let points = monte_carlo_points(&nominal, &draws, &options).map_err(analysis_error)?;
    Ok(point_rows(py, &points, nominal.len()))
}

/// Names of the built-in cases.
#[pyfunction]
fn case_names() -> Vec<&'static str> {
    Case::ALL.map(Case::name).to_vec()
}

/// The JSON Schema of a problem file (as a dict).
#[pyfunction]
fn schema<'py>(py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
    json_to_py(py, &desens::problem_file::json_schema())
}

/// The extension module.
#[pymodule]
fn _desens(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyProblem>()?;
    m.add_class::<PyPlan>()?;
    m.add("SolveError", m.py().get_type::<SolveError>())?;
    m.add_function(wrap_pyfunction!(sweep, m)?)?;
    m.add_function(wrap_pyfunction!(sweep_rows, m)?)?;
    m.add_function(wrap_pyfunction!(evaluate_rows, m)?)?;
    m.add_function(wrap_pyfunction!(sweep_points, m)?)?;
    m.add_function(wrap_pyfunction!(monte_carlo_samples, m)?)?;
    m.add_function(wrap_pyfunction!(_plan_from_json, m)?)?;
    m.add_function(wrap_pyfunction!(case_names, m)?)?;
    m.add_function(wrap_pyfunction!(schema, m)?)?;
    Ok(())
}
