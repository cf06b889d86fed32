//! Multi-model (ensemble) plans: one control for copies of the plant at sampled parameter
//! values.
//!
//! [`Ensemble`] stacks `1 + N` copies of the plant, `x = [x₀, x₁, …, x_N]`, all driven by the
//! same `u`: copy 0 has the nominal value `η₀` of the uncertain parameter (the *anchor*, which
//! keeps the plant's own terminal conditions: the motion is still done nominally), copy `i`
//! has the sample `ηᵢ` of a [`RangeSpec`] (samples equal to `η₀` are left out, the anchor
//! covers them). The terminal conditions of the sample copies are either
//!
//! * [`EnsembleTerminal::AtRest`]: every copy arrives at the target, `xᵢ(tf) = x_f` (hard);
//! * [`EnsembleTerminal::Penalty`]: free, with the terminal cost
//!   `φ = w · A(E₁, …, E_N)` on their residual energies `Eᵢ = Σ_k q_k (x_{i,k}(tf) − x_f,k)²`,
//!   aggregated by the weighted mean `A = Σ ωᵢ Eᵢ` ([`Aggregate::Mean`]) or the weighted
//!   `p`-norm `A = (Σ ωᵢ Eᵢ^p)^{1/p}` ([`Aggregate::PNorm`]), a smooth maximum (the minimax
//!   plan as `p → ∞`; `p = 8` is within `N^{1/8}` of the max).
//!
//! The running cost `L(t, x₀, u)` is the anchor's; the reported effort
//! ([`EnsemblePlan::cost`]) is the plan's cost without the penalty.
//!
//! # Solution by continuation from the nominal plan
//! Under the nominal control `u₀(t)`, the anchor follows the nominal trajectory with the nominal
//! costate, the sample copies follow their own open-loop responses with zero costates. That is
//! the exact solution of the ensemble problem with penalty weight 0, or with the copies'
//! terminal targets set to the states they reach (`λᵢ ≡ 0` solves `λᵢ' = −f_xᵀ λᵢ`, and the
//! copies do not enter `u*`). [`solve_ensemble`] polishes that embedding with the solver and
//! ramps with [`crate::continuation::continuation`]: the weight `σ w` (penalty), or the targets
//! `(1 − σ) xᵢ^nom(tf) + σ x_f` (at rest), as the robust σ-ramp does for `S(tf)`.
//!
//! Dimensions: the Hamiltonian state has `2 n (1 + N)` components; with the default four
//! shooting intervals and `n = 2`, `N = 5` that is 96 unknowns.

use super::{RangeError, RangeSpec, require_converged, solve_error};
use crate::analysis::{FeedForward, PlanCommand};
use crate::continuation::{ContinuationOptions, ContinuationRecord, continuation};
use crate::integrate::IntegratorOptions;
use crate::plant::{Plant, Scalar};
use crate::pmp::Buf;
use crate::problem::{Boundary, Problem, ProblemBuilder};
use crate::robust::BvpSolver;
use crate::shooting::Guess;
use crate::simulate::simulate;
use crate::solution::Solution;
use nalgebra::DVector;
use serde::{Deserialize, Serialize};

/// How the residual energies of the sample copies are combined.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum Aggregate {
    /// `Σ ωᵢ Eᵢ`, with the sample weights (Gauss–Legendre: the mean over the interval).
    Mean,
    /// `(Σ ωᵢ Eᵢ^p)^{1/p}`, `p ≥ 1`: a smooth maximum over the copies (minimax).
    PNorm(f64),
}

/// A penalty on the residual energy of the sample copies at `tf`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Penalty {
    /// The weight `w ≥ 0` of the penalty in the cost.
    pub weight: f64,
    /// `q_k ≥ 0` of the energy `Σ q_k (x_k − x_f,k)²`, one per plant state (components with a
    /// free terminal condition are not penalised).
    pub rest_weights: Vec<f64>,
    /// How the copies' energies are combined.
    pub aggregate: Aggregate,
}

/// The terminal conditions of the sample copies.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum EnsembleTerminal {
    /// Every copy at the plant's terminal conditions.
    AtRest,
    /// Free, with a penalty on their residual energy.
    Penalty(Penalty),
}

/// Copies of a plant at sampled values of one parameter, driven by one control (module docs).
#[derive(Clone, Debug)]
pub struct Ensemble<P> {
    plant: P,
    n: usize,
    index: usize,
    offsets: Vec<f64>,
    weights: Vec<f64>,
    penalty: Option<(f64, Vec<f64>, Aggregate)>,
    target: Vec<f64>,
    names: Vec<String>,
}

impl<P: Plant> Ensemble<P> {
    /// Number of copies `1 + N`, the anchor included.
    pub fn copies(&self) -> usize {
        self.offsets.len()
    }

    /// The parameter value offsets `ηᵢ − η₀` of the copies (0 for the anchor).
    pub fn offsets(&self) -> &[f64] {
        &self.offsets
    }

    /// The weights `ωᵢ` of the copies (0 for the anchor).
    pub fn weights(&self) -> &[f64] {
        &self.weights
    }

    /// The penalty `w · A(E₁, …, E_N)` at the stacked state `x` (0 without a penalty).
    pub fn penalty_value(&self, x: &[f64]) -> f64 {
        self.penalty_generic(x)
    }

    fn penalty_generic<T: Scalar>(&self, x: &[T]) -> T {
        let Some((weight, q, aggregate)) = &self.penalty else {
            return T::from(0.0);
        };
        let n = self.n;
        let mut total = T::from(0.0);
        for c in 1..self.copies() {
            let mut e = T::from(0.0);
            for k in 0..n {
                if q[k] != 0.0 {
                    let d = x[c * n + k] - self.target[k];
                    e += d * d * q[k];
                }
            }
            total += match aggregate {
                Aggregate::Mean => e * self.weights[c],
                Aggregate::PNorm(p) => e.powf(*p) * self.weights[c],
            };
        }
        match aggregate {
            Aggregate::Mean => total * *weight,
            Aggregate::PNorm(p) => total.powf(1.0 / *p) * *weight,
        }
    }
}

impl<P: Plant> Plant for Ensemble<P> {
    fn state_names(&self) -> Vec<String> {
        self.names.clone()
    }
    fn control_names(&self) -> Vec<String> {
        self.plant.control_names()
    }
    fn parameter_names(&self) -> Vec<String> {
        self.plant.parameter_names()
    }
    fn nominal_parameters(&self) -> Vec<f64> {
        self.plant.nominal_parameters()
    }
    fn dynamics<T: Scalar>(&self, t: f64, x: &[T], u: &[T], p: &[T], dx: &mut [T]) {
        let n = self.n;
        let mut pc: Buf<T> = Buf::new();
        pc.extend_from_slice(p);
        for (c, &offset) in self.offsets.iter().enumerate() {
            pc[self.index] = p[self.index] + offset;
            self.plant.dynamics(
                t,
                &x[c * n..(c + 1) * n],
                u,
                &pc,
                &mut dx[c * n..(c + 1) * n],
            );
        }
    }
    fn running_cost<T: Scalar>(&self, t: f64, x: &[T], u: &[T]) -> T {
        self.plant.running_cost(t, &x[..self.n], u)
    }
    fn terminal_cost<T: Scalar>(&self, x: &[T]) -> T {
        self.plant.terminal_cost(&x[..self.n]) + self.penalty_generic(x)
    }
    fn control_affine(&self) -> bool {
        self.plant.control_affine()
    }
    fn cost_quadratic_in_control(&self) -> bool {
        self.plant.cost_quadratic_in_control()
    }
}

/// Options of [`solve_ensemble`].
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnsembleOptions {
    /// Step control of the ramp (weight or targets).
    pub continuation: ContinuationOptions,
}

/// What an ensemble problem is built from (the base problem's pieces and the samples).
#[derive(Clone, Debug)]
struct Setup<P> {
    plant: P,
    t0: f64,
    tf: f64,
    initial: Vec<Boundary>,
    terminal: Vec<Boundary>,
    parameters: Vec<f64>,
    index: usize,
    offsets: Vec<f64>,
    weights: Vec<f64>,
    values: Vec<f64>,
}

impl<P: Plant + Clone> Setup<P> {
    fn new(base: &Problem<P>, range: &RangeSpec) -> Result<Self, RangeError> {
        let n = base.system().states();
        let parameters = base.system().parameters().to_vec();
        let index = range.resolve(base.parameter_names(), &parameters)?;
        let nominal = parameters[index];
        let (values, weights) = range.samples();
        let tol = 1e-12 * nominal.abs().max(1.0);
        let mut offsets = vec![0.0];
        let mut kept = vec![0.0];
        let mut all = vec![nominal];
        for (v, w) in values.iter().zip(&weights) {
            if (v - nominal).abs() > tol {
                offsets.push(v - nominal);
                kept.push(*w);
                all.push(*v);
            }
        }
        let sum: f64 = kept.iter().sum();
        if sum > 0.0 {
            kept.iter_mut().for_each(|w| *w /= sum);
        }
        Ok(Self {
            plant: base.plant().clone(),
            t0: base.t0(),
            tf: base.tf(),
            initial: base.initial_conditions()[..n].to_vec(),
            terminal: base.terminal_conditions()[..n].to_vec(),
            parameters,
            index,
            offsets,
            weights: kept,
            values: all,
        })
    }

    fn n(&self) -> usize {
        self.initial.len()
    }

    fn target(&self) -> Vec<f64> {
        self.terminal
            .iter()
            .map(|b| match b {
                Boundary::Fixed(v) => *v,
                Boundary::Free => 0.0,
            })
            .collect()
    }

    /// The problem with the sample copies' conditions `copy_terminal` (`n` per sample copy).
    fn problem(
        &self,
        penalty: Option<&Penalty>,
        copy_terminal: &[Boundary],
    ) -> Result<Problem<Ensemble<P>>, RangeError> {
        let n = self.n();
        let names = self.plant.state_names();
        let parameter = &self.plant.parameter_names()[self.index];
        let mut state_names = Vec::with_capacity(n * self.offsets.len());
        for v in &self.values {
            state_names.extend(names.iter().map(|s| format!("{s}@{parameter}={v}")));
        }
        let penalty = match penalty {
            Some(p) => {
                if p.rest_weights.len() != n {
                    return Err(RangeError::DimensionMismatch {
                        what: "penalty rest weights",
                        expected: n,
                        found: p.rest_weights.len(),
                    });
                }
                if !(p.weight >= 0.0 && p.weight.is_finite()) {
                    return Err(RangeError::InvalidOption {
                        name: "penalty weight",
                        value: p.weight,
                    });
                }
                if let Some(&q) = p
                    .rest_weights
                    .iter()
                    .find(|q| !(**q >= 0.0 && q.is_finite()))
                {
                    return Err(RangeError::InvalidOption {
                        name: "penalty rest weight",
                        value: q,
                    });
                }
                if let Aggregate::PNorm(e) = p.aggregate
                    && !(e >= 1.0 && e.is_finite())
                {
                    return Err(RangeError::InvalidOption {
                        name: "p-norm exponent",
                        value: e,
                    });
                }
                let q: Vec<f64> = p
                    .rest_weights
                    .iter()
                    .zip(&self.terminal)
                    .map(|(&q, b)| if matches!(b, Boundary::Free) { 0.0 } else { q })
                    .collect();
                Some((p.weight, q, p.aggregate))
            }
            None => None,
        };
        let plant = Ensemble {
            plant: self.plant.clone(),
            n,
            index: self.index,
            offsets: self.offsets.clone(),
            weights: self.weights.clone(),
            penalty,
            target: self.target(),
            names: state_names,
        };
        let mut initial = Vec::with_capacity(n * self.offsets.len());
        for _ in &self.offsets {
            initial.extend_from_slice(&self.initial);
        }
        let mut terminal = self.terminal.clone();
        terminal.extend_from_slice(copy_terminal);
        Ok(ProblemBuilder::new(plant)
            .horizon(self.t0, self.tf)
            .initial(initial)
            .terminal(terminal)
            .parameters(&self.parameters)
            .build()?)
    }
}

/// The ensemble problem of `base` (its plant, horizon, boundary conditions and parameter
/// values; its desensitization is ignored) over `range`, with the sample copies' `terminal`.
pub fn ensemble_problem<P: Plant + Clone>(
    base: &Problem<P>,
    range: &RangeSpec,
    terminal: &EnsembleTerminal,
) -> Result<Problem<Ensemble<P>>, RangeError> {
    let setup = Setup::new(base, range)?;
    let copies = setup.offsets.len() - 1;
    match terminal {
        EnsembleTerminal::AtRest => setup.problem(None, &setup.terminal.repeat(copies)),
        EnsembleTerminal::Penalty(p) => {
            setup.problem(Some(p), &vec![Boundary::Free; setup.n() * copies])
        }
    }
}

/// A solved ensemble plan.
#[derive(Clone, Debug)]
pub struct EnsemblePlan<P: Plant> {
    setup: Setup<P>,
    /// The sample copies' terminal conditions it was solved for.
    pub terminal: EnsembleTerminal,
    /// The ensemble problem.
    pub problem: Problem<Ensemble<P>>,
    /// Its solution (all copies' states and costates).
    pub solution: Solution,
    /// The control effort: the plan's cost without the penalty.
    pub cost: f64,
    /// The penalty term at `tf` (0 for [`EnsembleTerminal::AtRest`]).
    pub penalty: f64,
    /// Accepted continuation steps of the last ramp.
    pub path: Vec<ContinuationRecord>,
}

impl<P: Plant + Clone> EnsemblePlan<P> {
    /// The parameter values of the copies, the anchor first.
    pub fn values(&self) -> &[f64] {
        &self.setup.values
    }

    /// The plan's control fed forward to the plant alone (the anchor's initial state and the
    /// base problem's parameters), for [`super::range_residuals`] and the rest of
    /// [`crate::analysis`].
    pub fn evaluator(
        &self,
        options: &IntegratorOptions,
    ) -> Result<FeedForward<P, PlanCommand<'_, Ensemble<P>>>, RangeError> {
        let command = PlanCommand::new(&self.problem, &self.solution)?;
        let x0 = self.solution.state(self.solution.t0);
        Ok(FeedForward::new(
            self.setup.plant.clone(),
            &self.setup.parameters,
            &x0.as_slice()[..self.setup.n()],
            self.setup.t0,
            self.setup.tf,
            command,
            options,
        )?)
    }

    /// The same penalty plan at another weight, by continuation from this one (geometric in
    /// the weight when both are positive).
    pub fn with_weight<S: BvpSolver<Error = crate::error::Error>>(
        &self,
        weight: f64,
        solver: &S,
        options: &EnsembleOptions,
    ) -> Result<EnsemblePlan<P>, RangeError> {
        let EnsembleTerminal::Penalty(penalty) = &self.terminal else {
            return Err(RangeError::InvalidOption {
                name: "weight of a plan without penalty",
                value: weight,
            });
        };
        let from = penalty.weight;
        let copies = self.setup.offsets.len() - 1;
        let free = vec![Boundary::Free; self.setup.n() * copies];
        let at = |sigma: f64| {
            if from > 0.0 && weight > 0.0 {
                from * (weight / from).powf(sigma)
            } else {
                from + sigma * (weight - from)
            }
        };
        let setup = &self.setup;
        let outcome = continuation(
            &options.continuation,
            self.solution.clone(),
            |sigma, guess| {
                let p = Penalty {
                    weight: at(sigma),
                    ..penalty.clone()
                };
                let problem = setup.problem(Some(&p), &free).map_err(|e| e.to_string())?;
                solver.solve_bvp(&problem, guess).map_err(|e| e.to_string())
            },
        )
        .map_err(|e| RangeError::Continuation {
            stage: "penalty weight ramp",
            source: Box::new(e),
        })?;
        let penalty = Penalty {
            weight,
            ..penalty.clone()
        };
        finish(
            setup.clone(),
            EnsembleTerminal::Penalty(penalty),
            outcome.solution,
            outcome.path,
        )
    }
}

fn finish<P: Plant + Clone>(
    setup: Setup<P>,
    terminal: EnsembleTerminal,
    solution: Solution,
    path: Vec<ContinuationRecord>,
) -> Result<EnsemblePlan<P>, RangeError> {
    let copies = setup.offsets.len() - 1;
    let problem = match &terminal {
        EnsembleTerminal::AtRest => setup.problem(None, &setup.terminal.repeat(copies))?,
        EnsembleTerminal::Penalty(p) => {
            setup.problem(Some(p), &vec![Boundary::Free; setup.n() * copies])?
        }
    };
    let xf = solution.state(solution.tf);
    let penalty = problem.plant().penalty_value(xf.as_slice());
    Ok(EnsemblePlan {
        setup,
        terminal,
        cost: solution.cost - penalty,
        penalty,
        problem,
        solution,
        path,
    })
}

/// Solves the ensemble plan of `base` over `range` by continuation from the converged nominal
/// plan `nominal` of `base.nominal()` (module docs). Every solve runs on `solver`.
pub fn solve_ensemble<P: Plant + Clone, S: BvpSolver<Error = crate::error::Error>>(
    base: &Problem<P>,
    nominal: &Solution,
    range: &RangeSpec,
    terminal: &EnsembleTerminal,
    solver: &S,
    options: &EnsembleOptions,
) -> Result<EnsemblePlan<P>, RangeError> {
    let setup = Setup::new(base, range)?;
    let nominal_problem = base.nominal();
    let n = setup.n();
    if nominal.augmented_states() != n {
        return Err(RangeError::DimensionMismatch {
            what: "nominal plan (states)",
            expected: n,
            found: nominal.augmented_states(),
        });
    }
    let nominal = require_converged("nominal plan", nominal.clone())?;
    // The copies' open-loop responses to the nominal control.
    let x0 = nominal.state(nominal.t0);
    let control = |t: f64, u: &mut [f64]| match nominal.control(&nominal_problem, t) {
        Ok(v) => u.copy_from_slice(v.as_slice()),
        Err(_) => u.fill(f64::NAN),
    };
    let options_int = IntegratorOptions::default();
    let mut responses = Vec::with_capacity(setup.offsets.len());
    for &offset in &setup.offsets[1..] {
        let mut p = setup.parameters.clone();
        p[setup.index] += offset;
        let tr = simulate(
            &setup.plant,
            &p,
            x0.as_slice(),
            setup.t0,
            setup.tf,
            control,
            &options_int,
        )
        .map_err(|e| RangeError::Analysis(e.into()))?;
        responses.push(tr);
    }
    let copies = responses.len();
    let nz = n * (1 + copies);
    let embedding = |t: f64| {
        let y0 = nominal.evaluate(t);
        let mut y = DVector::zeros(2 * nz);
        y.rows_mut(0, n).copy_from(&y0.rows(0, n));
        y.rows_mut(nz, n).copy_from(&y0.rows(n, n));
        for (c, tr) in responses.iter().enumerate() {
            y.rows_mut((c + 1) * n, n).copy_from(&tr.state(t));
        }
        y
    };
    let reached: Vec<Boundary> = responses
        .iter()
        .flat_map(|tr| {
            let xf = tr.state(setup.tf);
            (0..n)
                .map(|k| match setup.terminal[k] {
                    Boundary::Fixed(_) => Boundary::Fixed(xf[k]),
                    Boundary::Free => Boundary::Free,
                })
                .collect::<Vec<_>>()
        })
        .collect();
    let target = setup.target();
    let free = vec![Boundary::Free; n * copies];
    let problem_at = |sigma: f64| -> Result<Problem<Ensemble<P>>, RangeError> {
        match terminal {
            EnsembleTerminal::AtRest => {
                let bc: Vec<Boundary> = reached
                    .iter()
                    .enumerate()
                    .map(|(i, b)| match b {
                        Boundary::Fixed(v) => {
                            Boundary::Fixed((1.0 - sigma) * v + sigma * target[i % n])
                        }
                        Boundary::Free => Boundary::Free,
                    })
                    .collect();
                setup.problem(None, &bc)
            }
            EnsembleTerminal::Penalty(p) => {
                let p = Penalty {
                    weight: sigma * p.weight,
                    ..p.clone()
                };
                setup.problem(Some(&p), &free)
            }
        }
    };
    let start = solver
        .solve_bvp(&problem_at(0.0)?, &Guess::Function(&embedding))
        .map_err(solve_error("ensemble embedding"))?;
    let start = require_converged("ensemble embedding", start)?;
    let outcome = continuation(&options.continuation, start, |sigma, guess| {
        let problem = problem_at(sigma).map_err(|e| e.to_string())?;
        solver.solve_bvp(&problem, guess).map_err(|e| e.to_string())
    })
    .map_err(|e| RangeError::Continuation {
        stage: "ensemble ramp",
        source: Box::new(e),
    })?;
    finish(setup, terminal.clone(), outcome.solution, outcome.path)
}
