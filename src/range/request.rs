//! One range plan from a declarative request: what the `desens` tool and problem files use.
//!
//! A [`RangeRequest`] names the uncertain parameter, its interval, the number of sample points
//! and the kind of plan; [`plan_over_range`] builds that plan from the nominal and first-order
//! plans of the problem, evaluates both (and the range plan) on a dense grid over the interval
//! with the user's residual measure, and returns a [`RangeOutcome`]:
//!
//! | kind | plan |
//! |---|---|
//! | [`RangePlanKind::Minimax`] (default) | smooth maximum (`p = 8`) of the residual energy of copies at the Chebyshev points |
//! | [`RangePlanKind::MultiModel`] | mean residual energy of copies at the Gauss–Legendre points |
//! | [`RangePlanKind::SecondOrder`] | `S(tf) = ∂²x/∂η²(tf) = 0` (the sample points are not used) |
//!
//! For the two penalty kinds the weight is chosen by [`super::cost_limited`] (the most robust
//! plan of the family whose effort does not exceed the first-order plan's), or, with a
//! vibration limit `V`, by [`super::vibration_limited`] (the least-effort plan whose worst case
//! on the grid is `≤ V`).
//!
//! The residual energy of a copy is the squared distance of its terminal state from the
//! target, each fixed terminal state weighted by one half, free ones not at all (a user who
//! knows the plant's energy can call [`super::solve_ensemble`] with their own
//! [`Penalty::rest_weights`]).

use super::{
    Aggregate, DesignOptions, EnsembleOptions, EnsemblePlan, EnsembleTerminal, Penalty, RangeError,
    RangeResiduals, RangeSpec, SamplePoints, cost_limited, range_residuals, solve_ensemble,
    solve_second_order, vibration_limited,
};
use crate::analysis::{FeedForward, ResidualWindow};
use crate::integrate::IntegratorOptions;
use crate::plant::Plant;
use crate::problem::{Boundary, Problem};
use crate::robust::{BvpSolver, RobustOptions};
use crate::solution::Solution;
use serde::{Deserialize, Serialize};

/// Which range plan a [`RangeRequest`] asks for (module docs).
#[derive(
    Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum RangePlanKind {
    /// Smooth maximum over Chebyshev copies.
    #[default]
    Minimax,
    /// Mean over Gauss–Legendre copies.
    MultiModel,
    /// Second-order desensitization.
    SecondOrder,
}

impl RangePlanKind {
    /// The `kind` string of reports (`minimax`, `multi_model`, `second_order`).
    pub fn name(self) -> &'static str {
        match self {
            Self::Minimax => "minimax",
            Self::MultiModel => "multi_model",
            Self::SecondOrder => "second_order",
        }
    }
}

fn default_points() -> usize {
    5
}

fn default_grid() -> usize {
    81
}

/// A range plan as a problem file's `range` object declares it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct RangeRequest {
    /// The uncertain parameter.
    pub parameter: String,
    /// `[lo, hi]`, containing the nominal value.
    pub interval: [f64; 2],
    /// Sample points (copies) of the penalty plans, 1 to 16 (default 5).
    #[serde(default = "default_points")]
    pub points: usize,
    /// The kind of plan (default `minimax`).
    #[serde(default)]
    pub kind: RangePlanKind,
    /// A tolerable worst-case residual `V`: the least-effort plan meeting it instead of the most
    /// robust plan within the first-order effort (penalty kinds only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub limit: Option<f64>,
    /// Points of the evaluation grid over the interval, 2 to 10 000 (default 81).
    #[serde(default = "default_grid")]
    pub grid: usize,
}

impl RangeRequest {
    /// A minimax request with the defaults.
    pub fn new(parameter: &str, lo: f64, hi: f64) -> Self {
        Self {
            parameter: parameter.into(),
            interval: [lo, hi],
            points: default_points(),
            kind: RangePlanKind::default(),
            limit: None,
            grid: default_grid(),
        }
    }

    /// Checks the request against the plant's parameters and their values; returns the
    /// parameter's index.
    pub fn validate(&self, names: &[String], values: &[f64]) -> Result<usize, RangeError> {
        if !(1..=16).contains(&self.points) {
            return Err(RangeError::InvalidOption {
                name: "range points (1 to 16)",
                value: self.points as f64,
            });
        }
        if !(2..=10_000).contains(&self.grid) {
            return Err(RangeError::InvalidOption {
                name: "range grid points (2 to 10000)",
                value: self.grid as f64,
            });
        }
        if let Some(v) = self.limit
            && !(v > 0.0 && v.is_finite())
        {
            return Err(RangeError::InvalidOption {
                name: "range vibration limit",
                value: v,
            });
        }
        self.spec().resolve(names, values)
    }

    fn spec(&self) -> RangeSpec {
        let points = match self.kind {
            RangePlanKind::MultiModel => SamplePoints::GaussLegendre(self.points),
            RangePlanKind::Minimax | RangePlanKind::SecondOrder => {
                SamplePoints::Chebyshev(self.points)
            }
        };
        RangeSpec::new(&self.parameter, self.interval[0], self.interval[1], points)
    }
}

/// A range plan and its evaluation next to the first-order plan's.
#[derive(Clone, Debug, Serialize)]
pub struct RangeOutcome {
    /// The request.
    pub request: RangeRequest,
    /// The control effort `J` of the range plan.
    pub cost: f64,
    /// The penalty weight chosen (penalty kinds).
    pub weight: Option<f64>,
    /// The range plan's residual on the grid.
    pub residuals: RangeResiduals,
    /// The first-order plan's effort.
    pub first_order_cost: f64,
    /// The first-order plan's residual on the same grid.
    pub first_order: RangeResiduals,
    /// The range plan's control at 401 times over the horizon: `[t, u…]` rows.
    pub control: Vec<Vec<f64>>,
    /// Terminal conditions dropped as redundant (identical to kept ones), by name: the
    /// duplicate `∂x/∂η` block of the second-order plan ([`super::SecondOrderPlan::dropped`]);
    /// empty for the penalty kinds.
    pub dropped_conditions: Vec<String>,
}

impl RangeOutcome {
    /// Worst case of the range plan over the worst case of the first-order plan.
    pub fn worst_case_ratio(&self) -> f64 {
        self.residuals.worst_case().0 / self.first_order.worst_case().0
    }
}

fn sampled_control(
    t0: f64,
    tf: f64,
    control: impl Fn(f64) -> Option<Vec<f64>>,
    m: usize,
) -> Vec<Vec<f64>> {
    (0..=400)
        .map(|i| {
            let t = t0 + (tf - t0) * i as f64 / 400.0;
            let mut row = vec![t];
            row.extend(control(t).unwrap_or_else(|| vec![f64::NAN; m]));
            row
        })
        .collect()
}

/// Builds the plan of `request` (module docs) for the problem of `first_order_problem`
/// (desensitized with respect to the range parameter) from its nominal plan `nominal` and its
/// first-order plan `first_order`; the residuals are the peaks of `window` after `tf`.
pub fn plan_over_range<P, S>(
    first_order_problem: &Problem<P>,
    nominal: &Solution,
    first_order: &Solution,
    request: &RangeRequest,
    window: &ResidualWindow,
    solver: &S,
) -> Result<RangeOutcome, RangeError>
where
    P: Plant + Clone + Send + Sync,
    S: BvpSolver<Error = crate::error::Error>,
{
    let names = first_order_problem.plant().parameter_names();
    let values = first_order_problem.system().parameters();
    let index = request.validate(&names, values)?;
    let spec = request.spec();
    let grid = spec.grid(request.grid);
    let options = IntegratorOptions::default();
    let first_eval = FeedForward::from_plan(first_order_problem, first_order, &options)?;
    let first = range_residuals(&first_eval, index, &grid, window)?;
    let base = first_order_problem.nominal();
    let m = base.plant().control_names().len();
    let (t0, tf) = (base.t0(), base.tf());
    let finish = |cost, weight, residuals, control, dropped_conditions| RangeOutcome {
        request: request.clone(),
        cost,
        weight,
        residuals,
        first_order_cost: first_order.cost,
        first_order: first.clone(),
        control,
        dropped_conditions,
    };
    if request.kind == RangePlanKind::SecondOrder {
        let chain =
            solve_second_order(&base, &request.parameter, solver, &RobustOptions::default())?;
        let eval = FeedForward::from_plan(&chain.problem, &chain.solution, &options)?;
        let residuals = range_residuals(&eval, index, &grid, window)?;
        let control = sampled_control(
            t0,
            tf,
            |t| {
                chain
                    .solution
                    .control(&chain.problem, t)
                    .ok()
                    .map(|u| u.as_slice().to_vec())
            },
            m,
        );
        return Ok(finish(
            chain.cost(),
            None,
            residuals,
            control,
            chain.dropped.clone(),
        ));
    }
    let fixed = base
        .terminal_conditions()
        .iter()
        .take(base.system().states())
        .filter(|b| matches!(b, Boundary::Fixed(_)))
        .count();
    let n = base.system().states();
    let rest_weights = vec![0.5; n];
    let aggregate = match request.kind {
        RangePlanKind::MultiModel => Aggregate::Mean,
        _ => Aggregate::PNorm(8.0),
    };
    if fixed == 0 {
        return Err(RangeError::InvalidOption {
            name: "fixed terminal states (a range penalty needs at least one)",
            value: 0.0,
        });
    }
    let start = solve_ensemble(
        &base,
        nominal,
        &spec,
        &EnsembleTerminal::Penalty(Penalty {
            weight: 1.0,
            rest_weights,
            aggregate,
        }),
        solver,
        &EnsembleOptions::default(),
    )?;
    let design = DesignOptions::default();
    let measure = |plan: &EnsemblePlan<P>| -> Result<RangeResiduals, RangeError> {
        let ev = plan.evaluator(&options)?;
        range_residuals(&ev, index, &grid, window)
    };
    let plan = match request.limit {
        Some(v) => vibration_limited(&start, v, solver, &design, measure)?.plan,
        None => cost_limited(&start, first_order.cost, solver, &design)?,
    };
    let residuals = measure(&plan)?;
    let weight = match &plan.terminal {
        EnsembleTerminal::Penalty(p) => Some(p.weight),
        EnsembleTerminal::AtRest => None,
    };
    let control = sampled_control(
        t0,
        tf,
        |t| {
            plan.solution
                .control(&plan.problem, t)
                .ok()
                .map(|u| u.as_slice().to_vec())
        },
        m,
    );
    Ok(finish(plan.cost, weight, residuals, control, Vec::new()))
}
