//! Residual energy `E(x(tf), p)` and its parameter sensitivity, by forward sensitivities or by
//! diffsol's adjoint (see the module docs of [`super`]).

use super::AnalysisError;
use super::evaluate::{Command, FeedForward};
use crate::integrate::{IntegratorOptions, Method, VectorField, WorkCounters, integrate};
use crate::plant::{Plant, Scalar, jacobian_vector};
use crate::pmp::Buf;
use crate::simulate::simulate;
use diffsol::{
    AdjointOdeSolverMethod, DenseMatrix, DiffsolError, NalgebraLU, NalgebraMat, OdeBuilder,
    OdeSolverMethod, OdeSolverState, VectorCommon,
};
use nalgebra::DMatrix;
use num_dual::{Dual, HyperDual};
use serde::{Deserialize, Serialize};
use smallvec::SmallVec;
use std::cell::{Cell, RefCell};
use std::panic::{AssertUnwindSafe, catch_unwind};

type Mat = NalgebraMat<f64>;
type Lu = NalgebraLU<f64>;

/// A residual energy `E(x, p)` of the plant state and its (perturbed) parameters, written once
/// generic over the AD scalar like [`Plant::dynamics`].
pub trait ResidualEnergy {
    /// `E(x, p)`.
    fn residual_energy<T: Scalar>(&self, x: &[T], p: &[T]) -> T;
}

/// How [`FeedForward::energy_sensitivity`] differentiates.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum SensitivityMethod {
    /// Forward sensitivities `S = ∂x/∂η` integrated with the state.
    #[default]
    Forward,
    /// diffsol's adjoint backward pass with checkpointing.
    Adjoint,
}

/// `E(tf)` and `∂E/∂η` at `tf`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EnergySensitivity {
    /// How it was computed.
    pub method: SensitivityMethod,
    /// `E(x(tf), p)`.
    pub energy: f64,
    /// Indices `η` of the parameters differentiated for.
    pub wrt: Vec<usize>,
    /// `dE/dη_j` at `tf`, one per entry of `wrt`.
    pub gradient: Vec<f64>,
    /// `x(tf)`.
    pub final_state: Vec<f64>,
    /// Adjoint only: `λ(t0) = ∂E/∂x(t0)`.
    pub initial_costate: Option<Vec<f64>>,
    /// Evaluations of the plant's dynamics of any scalar type (f64 or dual): the cost measure
    /// for comparing the two methods.
    pub plant_passes: usize,
    /// Accepted steps of the forward integration (forward method only; diffsol does not
    /// expose the adjoint's).
    pub steps: usize,
}

/// `E`, `E_x` and `E_η` by forward-mode AD.
fn energy_derivatives<En: ResidualEnergy>(
    energy: &En,
    x: &[f64],
    p: &[f64],
    wrt: &[usize],
) -> (f64, Vec<f64>, Vec<f64>) {
    let e = energy.residual_energy(x, p);
    let pd: Vec<Dual<f64>> = p.iter().map(|&a| Dual::from_re(a)).collect();
    let e_x = (0..x.len())
        .map(|i| {
            let xd: Vec<Dual<f64>> = x
                .iter()
                .enumerate()
                .map(|(r, &a)| Dual::new(a, if r == i { 1.0 } else { 0.0 }))
                .collect();
            energy.residual_energy(&xd, &pd).eps
        })
        .collect();
    let xd: Vec<Dual<f64>> = x.iter().map(|&a| Dual::from_re(a)).collect();
    let e_p = wrt
        .iter()
        .map(|&j| {
            let pj: Vec<Dual<f64>> = p
                .iter()
                .enumerate()
                .map(|(r, &a)| Dual::new(a, if r == j { 1.0 } else { 0.0 }))
                .collect();
            energy.residual_energy(&xd, &pj).eps
        })
        .collect();
    (e, e_x, e_p)
}

/// `[x, S_1 … S_q]' = [f, f_x S_j + f_{η_j}]` along a command, on one piece `[a, b]`.
struct SensitivityField<'a, P: Plant, C: Command> {
    ff: &'a FeedForward<P, C>,
    parameters: &'a [f64],
    wrt: &'a [usize],
    piece: (f64, f64),
    failure: RefCell<Option<AnalysisError>>,
    passes: Cell<usize>,
}

impl<P: Plant, C: Command> SensitivityField<'_, P, C> {
    fn control(&self, t: f64) -> Buf<f64> {
        let mut u: Buf<f64> = SmallVec::from_elem(0.0, self.ff.command().controls());
        if let Err(e) = self
            .ff
            .control_in_piece(self.piece.0, self.piece.1, t, &mut u)
        {
            u.fill(f64::NAN);
            self.failure.borrow_mut().get_or_insert(e);
        }
        u
    }
}

impl<P: Plant, C: Command> VectorField for SensitivityField<'_, P, C> {
    fn dimension(&self) -> usize {
        self.ff.plant().states() * (1 + self.wrt.len())
    }

    fn rhs(&self, t: f64, z: &[f64], dz: &mut [f64]) {
        let n = self.ff.plant().states();
        let plant = self.ff.plant();
        let u = self.control(t);
        let ud: Buf<Dual<f64>> = u.iter().map(|&a| Dual::from_re(a)).collect();
        dz.fill(0.0);
        plant.dynamics(t, &z[..n], &u, self.parameters, &mut dz[..n]);
        self.passes.set(self.passes.get() + 1 + self.wrt.len());
        for (j, &index) in self.wrt.iter().enumerate() {
            let s = &z[n * (1 + j)..n * (2 + j)];
            let xd: Buf<Dual<f64>> = z[..n]
                .iter()
                .zip(s)
                .map(|(&a, &b)| Dual::new(a, b))
                .collect();
            let pd: Buf<Dual<f64>> = self
                .parameters
                .iter()
                .enumerate()
                .map(|(r, &a)| Dual::new(a, if r == index { 1.0 } else { 0.0 }))
                .collect();
            let mut out: Buf<Dual<f64>> = SmallVec::from_elem(Dual::from_re(0.0), n);
            plant.dynamics(t, &xd, &ud, &pd, &mut out);
            for (d, o) in dz[n * (1 + j)..n * (2 + j)].iter_mut().zip(&out) {
                *d = o.eps;
            }
        }
    }

    fn jacobian_vector(&self, t: f64, z: &[f64], v: &[f64], jv: &mut [f64]) {
        // With x(a, b) = x + a v_x + b (S_j + a v_Sj) and η_j + b, the a-derivative of f is
        // f_x v_x and the ab-derivative is d/dz (f_x S_j + f_ηj) · v.
        let n = self.ff.plant().states();
        let plant = self.ff.plant();
        let u = self.control(t);
        jv.fill(0.0);
        self.passes.set(self.passes.get() + self.wrt.len().max(1));
        if self.wrt.is_empty() {
            jacobian_vector(plant, t, &z[..n], &u, self.parameters, v, jv);
            return;
        }
        let uh: Buf<HyperDual<f64>> = u.iter().map(|&a| HyperDual::from_re(a)).collect();
        for (j, &index) in self.wrt.iter().enumerate() {
            let block = n * (1 + j)..n * (2 + j);
            let xh: Buf<HyperDual<f64>> = (0..n)
                .map(|r| HyperDual::new(z[r], v[r], z[block.start + r], v[block.start + r]))
                .collect();
            let ph: Buf<HyperDual<f64>> = self
                .parameters
                .iter()
                .enumerate()
                .map(|(r, &a)| HyperDual::new(a, 0.0, if r == index { 1.0 } else { 0.0 }, 0.0))
                .collect();
            let mut out: Buf<HyperDual<f64>> = SmallVec::from_elem(HyperDual::from_re(0.0), n);
            plant.dynamics(t, &xh, &uh, &ph, &mut out);
            for (r, o) in out.iter().enumerate() {
                jv[r] = o.eps1;
                jv[block.start + r] = o.eps1eps2;
            }
        }
    }
}

fn check_wrt(parameters: usize, wrt: &[usize]) -> Result<(), AnalysisError> {
    match wrt.iter().find(|&&j| j >= parameters) {
        Some(&index) => Err(AnalysisError::ParameterIndex { index, parameters }),
        None => Ok(()),
    }
}

fn adjoint_error(stage: &'static str) -> impl Fn(DiffsolError) -> AnalysisError {
    move |e| AnalysisError::Adjoint {
        stage,
        message: e.to_string(),
    }
}

impl<P: Plant, C: Command> FeedForward<P, C> {
    /// `x(tf)` and `S(tf) = ∂x(tf)/∂η` (`n × q`, one column per entry of `wrt`) for the command
    /// fed forward with `parameters`, by forward sensitivities.
    pub fn final_state_sensitivity(
        &self,
        parameters: &[f64],
        wrt: &[usize],
    ) -> Result<(Vec<f64>, DMatrix<f64>, WorkCounters, usize), AnalysisError> {
        let n = self.plant().states();
        if parameters.len() != self.plant().parameters() {
            return Err(AnalysisError::DimensionMismatch {
                what: "parameters",
                expected: self.plant().parameters(),
                found: parameters.len(),
            });
        }
        check_wrt(parameters.len(), wrt)?;
        let q = wrt.len();
        let mut z = vec![0.0; n * (1 + q)];
        z[..n].copy_from_slice(self.initial_state());
        let pieces = self.pieces();
        let mut work = WorkCounters::default();
        let mut passes = 0;
        for w in pieces.windows(2) {
            let field = SensitivityField {
                ff: self,
                parameters,
                wrt,
                piece: (w[0], w[1]),
                failure: RefCell::new(None),
                passes: Cell::new(0),
            };
            let flow = integrate(&field, w[0], w[1], &z, None, false, self.options());
            if let Some(e) = field.failure.into_inner() {
                return Err(e);
            }
            let flow = flow?;
            work.add(&flow.counters);
            passes += field.passes.get();
            z.copy_from_slice(flow.y_end.as_slice());
        }
        let s = DMatrix::from_column_slice(n, q, &z[n..]);
        Ok((z[..n].to_vec(), s, work, passes))
    }

    /// The residual energy `E(x(tf), p)` of the command fed forward with `parameters`, and its
    /// gradient with respect to the parameters `wrt` (indices into `parameters`), by `method`.
    ///
    /// The two methods agree to the integration tolerance (`tests/analysis.rs` checks both
    /// against finite differences). The adjoint needs at least one parameter in `wrt`.
    ///
    /// # Errors
    /// Dimension and index errors, integration failures, command failures, and diffsol's
    /// adjoint errors as [`AnalysisError::Adjoint`].
    pub fn energy_sensitivity<En: ResidualEnergy>(
        &self,
        energy: &En,
        parameters: &[f64],
        wrt: &[usize],
        method: SensitivityMethod,
    ) -> Result<EnergySensitivity, AnalysisError> {
        match method {
            SensitivityMethod::Forward => {
                let (x, s, work, passes) = self.final_state_sensitivity(parameters, wrt)?;
                let (e, e_x, e_p) = energy_derivatives(energy, &x, parameters, wrt);
                let gradient = (0..wrt.len())
                    .map(|j| {
                        e_p[j]
                            + s.column(j)
                                .iter()
                                .zip(&e_x)
                                .map(|(a, b)| a * b)
                                .sum::<f64>()
                    })
                    .collect();
                Ok(EnergySensitivity {
                    method,
                    energy: e,
                    wrt: wrt.to_vec(),
                    gradient,
                    final_state: x,
                    initial_costate: None,
                    plant_passes: passes,
                    steps: work.steps,
                })
            }
            SensitivityMethod::Adjoint => self.energy_sensitivity_adjoint(energy, parameters, wrt),
        }
    }

    fn energy_sensitivity_adjoint<En: ResidualEnergy>(
        &self,
        energy: &En,
        parameters: &[f64],
        wrt: &[usize],
    ) -> Result<EnergySensitivity, AnalysisError> {
        if parameters.len() != self.plant().parameters() {
            return Err(AnalysisError::DimensionMismatch {
                what: "parameters",
                expected: self.plant().parameters(),
                found: parameters.len(),
            });
        }
        check_wrt(parameters.len(), wrt)?;
        if wrt.is_empty() {
            return Err(AnalysisError::InvalidOption {
                name: "wrt (the adjoint needs at least one parameter)",
                value: "[]".into(),
            });
        }
        // Forward pass over the pieces for the states at their starts.
        let pieces = self.pieces();
        let mut starts = vec![self.initial_state().to_vec()];
        let mut passes = 0;
        for w in pieces.windows(2) {
            let failure = RefCell::new(None);
            let count = Cell::new(0usize);
            let control = |t: f64, u: &mut [f64]| {
                count.set(count.get() + 1);
                if let Err(e) = self.control_in_piece(w[0], w[1], t, u) {
                    u.fill(f64::NAN);
                    failure.borrow_mut().get_or_insert(e);
                }
            };
            let x = &starts[starts.len() - 1];
            let tr = simulate(
                self.plant(),
                parameters,
                x,
                w[0],
                w[1],
                control,
                self.options(),
            );
            if let Some(e) = failure.into_inner() {
                return Err(e);
            }
            let tr = tr?;
            passes += count.get();
            let last = tr.last_state().map(|x| x.as_slice().to_vec());
            starts.push(last.unwrap_or_else(|| x.clone()));
        }
        let xf = starts.pop().unwrap_or_default();
        let (e, e_x, e_p) = energy_derivatives(energy, &xf, parameters, wrt);
        // Backward, piece by piece: λ(b) → λ(a) and ∫_a^b λᵀ f_η dt.
        let mut lambda = e_x;
        let mut gradient = e_p;
        for (i, w) in pieces.windows(2).enumerate().rev() {
            let (lambda_a, integral, p) =
                self.adjoint_piece(parameters, wrt, (w[0], w[1]), &starts[i], &lambda)?;
            passes += p;
            lambda = lambda_a;
            for (g, s) in gradient.iter_mut().zip(&integral) {
                *g += s;
            }
        }
        Ok(EnergySensitivity {
            method: SensitivityMethod::Adjoint,
            energy: e,
            wrt: wrt.to_vec(),
            gradient,
            final_state: xf,
            initial_costate: Some(lambda),
            plant_passes: passes,
            steps: 0,
        })
    }

    /// diffsol's adjoint on one piece `[a, b]` from `x_a`, for the functional `λ_bᵀ x(b)`:
    /// returns `λ(a)`, `∫_a^b λᵀ f_η dt` and the number of plant passes.
    fn adjoint_piece(
        &self,
        parameters: &[f64],
        wrt: &[usize],
        (a, b): (f64, f64),
        x_a: &[f64],
        lambda_b: &[f64],
    ) -> Result<(Vec<f64>, Vec<f64>, usize), AnalysisError> {
        let n = self.plant().states();
        let m = self.command().controls();
        let q = wrt.len();
        let plant = self.plant();
        let options: &IntegratorOptions = self.options();
        let failure: RefCell<Option<AnalysisError>> = RefCell::new(None);
        let passes = Cell::new(0usize);
        let control = |t: f64| -> Buf<f64> {
            let mut u: Buf<f64> = SmallVec::from_elem(0.0, m);
            if let Err(e) = self.control_in_piece(a, b, t, &mut u) {
                u.fill(f64::NAN);
                failure.borrow_mut().get_or_insert(e);
            }
            u
        };
        // The full parameter vector with the differentiated entries taken from diffsol's p.
        let full = |p: &[f64]| -> Buf<f64> {
            let mut v: Buf<f64> = parameters.iter().copied().collect();
            for (k, &j) in wrt.iter().enumerate() {
                v[j] = p[k];
            }
            v
        };
        // Column r of f_x (r < n) or of f_η (r = n + k) at (t, x, p), by one dual pass.
        let column = |t: f64, x: &[f64], p: &[f64], u: &[f64], r: usize, out: &mut [f64]| {
            passes.set(passes.get() + 1);
            let pf = full(p);
            let xd: Buf<Dual<f64>> = x
                .iter()
                .enumerate()
                .map(|(i, &v)| Dual::new(v, if i == r { 1.0 } else { 0.0 }))
                .collect();
            let pd: Buf<Dual<f64>> = pf
                .iter()
                .enumerate()
                .map(|(i, &v)| {
                    let seed = r >= n && wrt[r - n] == i;
                    Dual::new(v, if seed { 1.0 } else { 0.0 })
                })
                .collect();
            let ud: Buf<Dual<f64>> = u.iter().map(|&v| Dual::from_re(v)).collect();
            let mut f: Buf<Dual<f64>> = SmallVec::from_elem(Dual::from_re(0.0), n);
            plant.dynamics(t, &xd, &ud, &pd, &mut f);
            for (o, fi) in out.iter_mut().zip(&f) {
                *o = fi.eps;
            }
        };
        let rhs = |x: &[f64], p: &[f64], t: f64, y: &mut [f64]| {
            passes.set(passes.get() + 1);
            let u = control(t);
            y.fill(0.0);
            plant.dynamics(t, x, &u, &full(p), y);
        };
        let jac = |x: &[f64], p: &[f64], t: f64, v: &[f64], y: &mut [f64]| {
            passes.set(passes.get() + 1);
            let u = control(t);
            let pf = full(p);
            jacobian_vector(plant, t, x, &u, &pf, v, y);
        };
        // diffsol's convention: the adjoint callbacks return minus the transposed products.
        let jac_adjoint = |x: &[f64], p: &[f64], t: f64, v: &[f64], y: &mut [f64]| {
            let u = control(t);
            let mut col: Buf<f64> = SmallVec::from_elem(0.0, n);
            for (i, yi) in y.iter_mut().enumerate().take(n) {
                column(t, x, p, &u, i, &mut col);
                *yi = -col.iter().zip(v).map(|(c, w)| c * w).sum::<f64>();
            }
        };
        let sens_adjoint = |x: &[f64], p: &[f64], t: f64, v: &[f64], y: &mut [f64]| {
            let u = control(t);
            let mut col: Buf<f64> = SmallVec::from_elem(0.0, n);
            for (k, yk) in y.iter_mut().enumerate().take(q) {
                column(t, x, p, &u, n + k, &mut col);
                *yk = -col.iter().zip(v).map(|(c, w)| c * w).sum::<f64>();
            }
        };
        let p0: Vec<f64> = wrt.iter().map(|&j| parameters[j]).collect();
        let callbacks = AdjointCallbacks {
            rhs: &rhs,
            jac: &jac,
            jac_adjoint: &jac_adjoint,
            sens_adjoint: &sens_adjoint,
        };
        let run = || backward_pass(&callbacks, (a, b), x_a, lambda_b, p0, options);
        let outcome = catch_unwind(AssertUnwindSafe(run));
        if let Some(e) = failure.into_inner() {
            return Err(e);
        }
        let (lambda_a, integral) = match outcome {
            Ok(r) => r?,
            Err(payload) => {
                let message = payload
                    .downcast_ref::<&str>()
                    .map(|s| (*s).to_string())
                    .or_else(|| payload.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "unknown panic".into());
                return Err(AnalysisError::Adjoint {
                    stage: "diffsol panicked",
                    message,
                });
            }
        };
        if lambda_a.len() != n || integral.len() != q {
            return Err(AnalysisError::Adjoint {
                stage: "backward pass",
                message: format!(
                    "unexpected adjoint sizes: λ {} (expected {n}), gradient {} (expected {q})",
                    lambda_a.len(),
                    integral.len()
                ),
            });
        }
        Ok((lambda_a, integral, passes.get()))
    }
}

/// `f(x, p, t)` into `y`: the right-hand side as diffsol calls it.
type Rhs<'a> = &'a dyn Fn(&[f64], &[f64], f64, &mut [f64]);
/// A product `(·)(x, p, t) v` into `y`, as diffsol calls it.
type Product<'a> = &'a dyn Fn(&[f64], &[f64], f64, &[f64], &mut [f64]);

/// The closures of one adjoint piece, behind `dyn` so that diffsol's adjoint solvers are
/// compiled once, not once per plant and control type.
struct AdjointCallbacks<'a> {
    rhs: Rhs<'a>,
    jac: Product<'a>,
    jac_adjoint: Product<'a>,
    sens_adjoint: Product<'a>,
}

/// diffsol's forward pass with checkpoints and its adjoint backward pass on `[a, b]` from `x_a`
/// for the functional `λ_bᵀ x(b)`: `λ(a)` and `∫_a^b λᵀ f_η dt`.
fn backward_pass(
    cb: &AdjointCallbacks<'_>,
    (a, b): (f64, f64),
    x_a: &[f64],
    lambda_b: &[f64],
    p0: Vec<f64>,
    options: &IntegratorOptions,
) -> Result<(Vec<f64>, Vec<f64>), AnalysisError> {
    let n = x_a.len();
    let mut problem = OdeBuilder::<Mat>::new()
        .t0(a)
        .rtol(options.rtol)
        .atol([options.atol])
        .param_rtol(options.rtol)
        .param_atol([options.atol])
        .p(p0)
        .rhs_adjoint_implicit(
            |x: &[f64], p: &[f64], t: f64, y: &mut [f64]| (cb.rhs)(x, p, t, y),
            |x: &[f64], p: &[f64], t: f64, v: &[f64], y: &mut [f64]| (cb.jac)(x, p, t, v, y),
            |x: &[f64], p: &[f64], t: f64, v: &[f64], y: &mut [f64]| {
                (cb.jac_adjoint)(x, p, t, v, y)
            },
            |x: &[f64], p: &[f64], t: f64, v: &[f64], y: &mut [f64]| {
                (cb.sens_adjoint)(x, p, t, v, y)
            },
        )
        .init_adjoint(
            |_p: &[f64], _t: f64, y: &mut [f64]| y.copy_from_slice(x_a),
            // x(a) does not depend on η.
            |_p: &[f64], _t: f64, _v: &[f64], y: &mut [f64]| y.fill(0.0),
            n,
        )
        .build()
        .map_err(adjoint_error("build"))?;
    problem.ode_options.max_number_timesteps = options.max_steps;
    let dgdu = Mat::from_vec(n, 1, lambda_b.to_vec(), *problem.context());
    macro_rules! backward {
            ($forward:expr, $adjoint:ident $(, $ls:ty)?) => {{
                let mut solver = $forward.map_err(adjoint_error("forward solver"))?;
                let (checkpoints, _, _) = solver
                    .solve_dense_with_checkpointing(&[b], None)
                    .map_err(adjoint_error("forward pass"))?;
                let adjoint = problem
                    .$adjoint $(::<$ls, _>)? (checkpoints, Some(solver), Some(1))
                    .map_err(adjoint_error("adjoint solver"))?;
                let (state, _) = adjoint
                    .solve_adjoint_backwards_pass(&[b], &[&dgdu])
                    .map_err(adjoint_error("backward pass"))?;
                let st = state.as_ref();
                (
                    st.s.inner().as_slice().to_vec(),
                    st.sg.inner().as_slice().to_vec(),
                )
            }};
        }
    let out = match options.method {
        Method::Tsit45 => backward!(problem.tsit45(), tsit45_solver_adjoint),
        Method::Bdf => backward!(problem.bdf::<Lu>(), bdf_solver_adjoint, Lu),
        Method::Esdirk34 => {
            backward!(problem.esdirk34::<Lu>(), esdirk34_solver_adjoint, Lu)
        }
        Method::TrBdf2 => backward!(problem.tr_bdf2::<Lu>(), tr_bdf2_solver_adjoint, Lu),
    };
    Ok(out)
}
