//! Multi-arc plans: a sequence of smooth arcs joined at switching times that are unknowns.
//!
//! A plant with a switching surface, such as Coulomb friction `sign(θm')`, is smooth between
//! switches. An extremal is then a sequence of arcs, each in one mode (sliding forward, sliding
//! backward, …), joined where the state meets the surface. [`MultiArc`] solves such a plan by
//! multiple shooting across all arcs at once:
//!
//! * every arc is its own [`Problem`], normally a [`crate::free_time::FreeTime`] problem on the
//!   scaled time `s ∈ [0, 1]` whose duration `T` is a state, so the switching times
//!   `τ_a = T₀ + … + T_{a-1}` are unknowns of the Newton solve;
//! * the first arc's initial conditions and the last arc's terminal conditions are the plan's
//!   boundary conditions;
//! * at each junction, every augmented state component `z_i` and its costate `λ_i` obey one
//!   [`Junction`] rule (two rows each, so the system stays square).
//!
//! The junction rules are the first-order conditions of the multi-arc problem (Bryson & Ho,
//! ch. 3.5, interior-point constraints):
//!
//! * [`Junction::Continuous`]: `z⁺ = z⁻`, `λ⁺ = λ⁻`;
//! * [`Junction::Interior`]: the interior-point constraint `z_i⁻ = v` (the switching surface
//!   `θm' = 0`, or a sensitivity condition there), `z` continuous, and `λ_i` jumps by a free
//!   multiplier, `λ⁺ = λ⁻ - ν e_i`;
//! * [`Junction::Restart`]: the arc parameter `T` starts afresh: `λ_T⁻ = 0` (the previous arc's
//!   duration is optimal) and `λ_T⁺ = 0` (so is the next one's). With `λ_T' = -H` on each arc,
//!   this is `H ≡ 0` on every arc, so `H` is continuous across the junction, which is the
//!   condition that fixes `ν` for a state-dependent switch;
//! * [`Junction::Reset`]: `z_i⁺ = v`, with `λ_i⁻ = 0` (the sensitivity of `T`, identically zero).
//!
//! The residual has the shooting layout of [`crate::shooting`], with the junction rows in the
//! place of a continuity block, so the Jacobian keeps its almost-block-diagonal structure and the
//! same banded LU solves it.

use crate::nonlinear::{self, Termination};
use crate::plant::Plant;
use crate::problem::Problem;
use crate::shooting::ShootingError;
use crate::shooting::{BandedSolve, Guess, ShootingOptions, ShootingSystem};
use crate::solution::{Solution, SolveCounters};
use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

/// The condition on one augmented state component and its costate at a junction of two arcs.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum Junction {
    /// `z⁺ = z⁻` and `λ⁺ = λ⁻`.
    Continuous,
    /// Interior-point constraint `z⁻ = value`, `z` continuous, `λ` jumps freely.
    Interior(f64),
    /// A new arc parameter: `z⁺` free, `λ⁻ = 0` and `λ⁺ = 0`.
    Restart,
    /// `z⁺ = value` and `λ⁻ = 0`.
    Reset(f64),
}

/// One row of a junction: `Σ c z` over entries of `y⁻` and `y⁺`, minus a constant.
struct Row {
    minus: Option<(usize, f64)>,
    plus: Option<(usize, f64)>,
    constant: f64,
}

fn junction_rows(rules: &[Junction]) -> Vec<Row> {
    let nz = rules.len();
    let mut rows = Vec::with_capacity(2 * nz);
    for (i, rule) in rules.iter().enumerate() {
        let (a, b) = match *rule {
            Junction::Continuous => (
                Row {
                    minus: Some((i, -1.0)),
                    plus: Some((i, 1.0)),
                    constant: 0.0,
                },
                Row {
                    minus: Some((nz + i, -1.0)),
                    plus: Some((nz + i, 1.0)),
                    constant: 0.0,
                },
            ),
            Junction::Interior(v) => (
                Row {
                    minus: Some((i, 1.0)),
                    plus: None,
                    constant: v,
                },
                Row {
                    minus: Some((i, -1.0)),
                    plus: Some((i, 1.0)),
                    constant: 0.0,
                },
            ),
            Junction::Restart => (
                Row {
                    minus: Some((nz + i, 1.0)),
                    plus: None,
                    constant: 0.0,
                },
                Row {
                    minus: None,
                    plus: Some((nz + i, 1.0)),
                    constant: 0.0,
                },
            ),
            Junction::Reset(v) => (
                Row {
                    minus: None,
                    plus: Some((i, 1.0)),
                    constant: v,
                },
                Row {
                    minus: Some((nz + i, 1.0)),
                    plus: None,
                    constant: 0.0,
                },
            ),
        };
        rows.push(a);
        rows.push(b);
    }
    rows
}

/// A converged (or last) multi-arc plan: one [`Solution`] per arc, on its own scaled time.
#[derive(Clone, Debug)]
pub struct MultiArcSolution {
    /// The arcs, each on `s ∈ [0, 1]` (for free-time arcs) with dense output.
    pub arcs: Vec<Solution>,
    /// Largest residual entry of the whole system (boundary, continuity and junction rows).
    pub residual_norm: f64,
    /// Largest junction-row residual.
    pub junction_residual: f64,
    /// Work of the solve.
    pub counters: SolveCounters,
    /// Why the Newton iteration stopped.
    pub termination: Termination,
}

impl MultiArcSolution {
    /// True when Newton converged.
    pub fn converged(&self) -> bool {
        self.termination == Termination::Converged
    }
}

/// The multi-arc shooting method; each arc is split into the shooting options' nodes.
#[derive(Clone, Debug, Default)]
pub struct MultiArc {
    /// Nodes per arc (on each arc's own horizon), integrator and Newton settings.
    pub options: ShootingOptions,
}

struct MultiArcSystem<'a, P: Plant> {
    arcs: Vec<ShootingSystem<'a, P>>,
    problems: &'a [Problem<P>],
    junctions: Vec<Vec<Row>>,
    intervals: usize,
    d: usize,
    failure: std::cell::RefCell<Option<ShootingError>>,
}

/// A residual evaluation: `(r, the Jacobian if asked, the largest junction residual)`.
type Evaluation = (DVector<f64>, Option<DMatrix<f64>>, f64);

impl<P: Plant> MultiArcSystem<'_, P> {
    fn size(&self) -> usize {
        self.arcs.len() * self.intervals * self.d
    }

    fn evaluate(&self, x: &DVector<f64>, with_jacobian: bool) -> Result<Evaluation, ShootingError> {
        let d = self.d;
        let half = d / 2;
        let kk = self.intervals;
        let size = self.size();
        let mut r = DVector::zeros(size);
        let mut jac = with_jacobian.then(|| DMatrix::zeros(size, size));
        let mut junction_max = 0.0_f64;
        let mut bc = vec![0.0; d];
        let last = self.arcs.len() - 1;
        for (a, system) in self.arcs.iter().enumerate() {
            let base = a * kk * d;
            for k in 0..kk {
                let col = base + k * d;
                let s = x.rows(col, d);
                let flow = system.flow(k, s.as_slice(), with_jacobian, false)?;
                let row = half + col;
                if k + 1 < kk {
                    for i in 0..d {
                        r[row + i] = flow.y_end[i] - x[col + d + i];
                    }
                    if let (Some(j), Some(phi)) = (jac.as_mut(), flow.sensitivity.as_ref()) {
                        j.view_mut((row, col), (d, d)).copy_from(phi);
                        for i in 0..d {
                            j[(row + i, col + d + i)] = -1.0;
                        }
                    }
                } else if a < last {
                    let next = col + d;
                    for (i, jr) in self.junctions[a].iter().enumerate() {
                        let mut v = -jr.constant;
                        if let Some((m, c)) = jr.minus {
                            v += c * flow.y_end[m];
                        }
                        if let Some((p, c)) = jr.plus {
                            v += c * x[next + p];
                        }
                        r[row + i] = v;
                        junction_max = junction_max.max(v.abs());
                        if let (Some(j), Some(phi)) = (jac.as_mut(), flow.sensitivity.as_ref()) {
                            if let Some((m, c)) = jr.minus {
                                for q in 0..d {
                                    j[(row + i, col + q)] = c * phi[(m, q)];
                                }
                            }
                            if let Some((p, c)) = jr.plus {
                                j[(row + i, next + p)] = c;
                            }
                        }
                    }
                } else {
                    let first = &self.problems[0];
                    let end = &self.problems[last];
                    let y0 = x.rows(0, d);
                    first.boundary_residual(y0.as_slice(), flow.y_end.as_slice(), &mut bc);
                    r.rows_mut(0, half).copy_from_slice(&bc[..half]);
                    end.boundary_residual(y0.as_slice(), flow.y_end.as_slice(), &mut bc);
                    r.rows_mut(size - half, half).copy_from_slice(&bc[half..]);
                    if let Some(j) = jac.as_mut() {
                        let (b0, _) = first.boundary_jacobians(flow.y_end.as_slice());
                        j.view_mut((0, 0), (half, d))
                            .copy_from(&b0.view((0, 0), (half, d)));
                        let (_, bf) = end.boundary_jacobians(flow.y_end.as_slice());
                        if let Some(phi) = flow.sensitivity.as_ref() {
                            let bphi = bf.view((half, 0), (half, d)) * phi;
                            j.view_mut((size - half, col), (half, d)).copy_from(&bphi);
                        }
                    }
                }
            }
        }
        Ok((r, jac, junction_max))
    }

    fn counters(&self) -> SolveCounters {
        let mut c = SolveCounters::default();
        for a in &self.arcs {
            c.add(&a.counters());
        }
        c
    }
}

impl<P: Plant> argmin::core::Operator for MultiArcSystem<'_, P> {
    type Param = DVector<f64>;
    type Output = DVector<f64>;
    fn apply(&self, x: &Self::Param) -> Result<Self::Output, argmin::core::Error> {
        match self.evaluate(x, false) {
            Ok((r, _, _)) => Ok(r),
            Err(e) => {
                *self.failure.borrow_mut() = Some(e);
                Ok(DVector::from_element(x.len(), f64::NAN))
            }
        }
    }
}

impl<P: Plant> argmin::core::Jacobian for MultiArcSystem<'_, P> {
    type Param = DVector<f64>;
    type Jacobian = DMatrix<f64>;
    fn jacobian(&self, x: &Self::Param) -> Result<Self::Jacobian, argmin::core::Error> {
        match self.evaluate(x, true) {
            Ok((_, Some(j), _)) => Ok(j),
            Ok((_, None, _)) => Err(argmin::core::Error::msg("no Jacobian")),
            Err(e) => {
                let msg = e.to_string();
                *self.failure.borrow_mut() = Some(e);
                Err(argmin::core::Error::msg(msg))
            }
        }
    }
}

impl MultiArc {
    /// Multi-arc shooting with the given options (validated).
    pub fn new(options: ShootingOptions) -> Result<Self, ShootingError> {
        options.node_times(0.0, 1.0)?;
        Ok(Self { options })
    }

    /// Solves the plan whose arcs are `arcs` (all of the same augmented dimension), joined by
    /// `junctions[a]` between arc `a` and `a + 1` (one rule per augmented state component), from
    /// one guess per arc.
    pub fn solve<P: Plant>(
        &self,
        arcs: &[Problem<P>],
        junctions: &[Vec<Junction>],
        guesses: &[Guess],
    ) -> Result<MultiArcSolution, ShootingError> {
        let Some(first) = arcs.first() else {
            return Err(ShootingError::InvalidOption {
                name: "arcs",
                reason: "a multi-arc plan needs at least one arc".into(),
            });
        };
        let d = first.dimension();
        if let Some(a) = arcs.iter().position(|p| p.dimension() != d) {
            return Err(ShootingError::InvalidOption {
                name: "arcs",
                reason: format!(
                    "arc {a} has dimension {}, arc 0 has {d}",
                    arcs[a].dimension()
                ),
            });
        }
        if junctions.len() + 1 != arcs.len() || guesses.len() != arcs.len() {
            return Err(ShootingError::InvalidOption {
                name: "junctions",
                reason: format!(
                    "{} arcs need {} junctions and {} guesses, found {} and {}",
                    arcs.len(),
                    arcs.len() - 1,
                    arcs.len(),
                    junctions.len(),
                    guesses.len()
                ),
            });
        }
        if let Some(j) = junctions.iter().position(|j| j.len() != d / 2) {
            return Err(ShootingError::InvalidOption {
                name: "junctions",
                reason: format!(
                    "junction {j} has {} rules for {} augmented states",
                    junctions[j].len(),
                    d / 2
                ),
            });
        }
        let mut systems = Vec::with_capacity(arcs.len());
        let mut x0 = Vec::new();
        let mut intervals = 0;
        for (problem, guess) in arcs.iter().zip(guesses) {
            let nodes = self.options.node_times(problem.t0(), problem.tf())?;
            intervals = nodes.len() - 1;
            for (k, &t) in nodes[..intervals].iter().enumerate() {
                let y = guess.at(problem, t);
                if y.len() != d {
                    return Err(ShootingError::GuessDimension {
                        expected: d,
                        found: y.len(),
                    });
                }
                if !y.iter().all(|v| v.is_finite()) {
                    return Err(ShootingError::GuessNonFinite { node: k });
                }
                x0.extend(y.iter());
            }
            systems.push(ShootingSystem::new(
                problem,
                nodes,
                self.options.integrator.clone(),
                self.options.jacobian_error_control,
            ));
        }
        let system = MultiArcSystem {
            arcs: systems,
            problems: arcs,
            junctions: junctions.iter().map(|j| junction_rows(j)).collect(),
            intervals,
            d,
            failure: std::cell::RefCell::new(None),
        };
        let result = nonlinear::solve_with_linear_solver(
            &system,
            DVector::from_vec(x0),
            &self.options.nonlinear,
            BandedSolve::for_shooting(d),
        );
        let outcome = match result {
            Ok(o) => o,
            Err(e) => {
                return Err(system
                    .failure
                    .borrow_mut()
                    .take()
                    .unwrap_or(ShootingError::Nonlinear(e)));
            }
        };
        let (r, _, junction_residual) = system.evaluate(&outcome.x, false)?;
        let mut solutions = Vec::with_capacity(arcs.len());
        let block = intervals * d;
        for (a, s) in system.arcs.iter().enumerate() {
            let xa = outcome.x.rows(a * block, block).into_owned();
            let method = format!(
                "multi-arc shooting, arc {a} ({}, {intervals} intervals)",
                self.options.integrator.method
            );
            solutions.push(s.build_solution(&xa, method)?);
        }
        let mut counters = system.counters();
        counters.newton_iterations = outcome.iterations;
        for s in &mut solutions {
            s.termination = outcome.termination;
        }
        Ok(MultiArcSolution {
            arcs: solutions,
            residual_norm: r.amax(),
            junction_residual,
            counters,
            termination: outcome.termination,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cases::flexible_link::exact::arc_problem;
    use crate::free_time::Duration;
    use crate::integrate::IntegratorOptions;

    #[test]
    fn multi_arc_jacobian_matches_finite_differences() {
        // Two robust sliding arcs (forward, then backward) joined by a reversal.
        let arcs = [
            arc_problem(1.0, Duration::Free, true).expect("valid"),
            arc_problem(-1.0, Duration::Free, true).expect("valid"),
        ];
        let d = arcs[0].dimension();
        let mut rules = vec![Junction::Continuous; d / 2];
        rules[1] = Junction::Interior(0.0);
        rules[4] = Junction::Restart;
        rules[6] = Junction::Interior(0.01);
        rules[9] = Junction::Reset(0.0);
        let intervals = 2;
        let nodes: Vec<f64> = vec![0.0, 0.5, 1.0];
        let options = IntegratorOptions {
            rtol: 1e-12,
            atol: 1e-12,
            ..Default::default()
        };
        let system = MultiArcSystem {
            arcs: arcs
                .iter()
                .map(|p| ShootingSystem::new(p, nodes.clone(), options.clone(), true))
                .collect(),
            problems: &arcs,
            junctions: vec![junction_rows(&rules)],
            intervals,
            d,
            failure: std::cell::RefCell::new(None),
        };
        let size = system.size();
        let x = DVector::from_fn(size, |i, _| {
            let base = 0.05 * ((i as f64) * 0.37).sin();
            // durations (state 4 of every node) must stay positive
            if i % d == 4 { 0.8 + base } else { base }
        });
        let (r, j, _) = system.evaluate(&x, true).expect("integrates");
        let j = j.expect("jacobian");
        let mut worst = 0.0_f64;
        for c in 0..size {
            let h = 1e-6 * (1.0 + x[c].abs());
            let mut xp = x.clone();
            xp[c] += h;
            let mut xm = x.clone();
            xm[c] -= h;
            let (rp, _, _) = system.evaluate(&xp, false).expect("integrates");
            let (rm, _, _) = system.evaluate(&xm, false).expect("integrates");
            let fd = (rp - rm) / (2.0 * h);
            worst = worst.max((fd - j.column(c)).amax() / (1.0 + j.column(c).amax()));
        }
        assert!(r.iter().all(|v| v.is_finite()));
        assert!(worst < 1e-6, "Jacobian vs central differences: {worst:e}");
    }
}
