//! [`ExprFrictionPlant`]: plant equations with one exact Coulomb friction force, a
//! [`FrictionPlant`], so that the exact-friction planners ([`crate::friction::plan`]) and the
//! event-driven stick–slip simulation ([`crate::friction::simulate()`]) work on a plant given as
//! text.
//!
//! The friction force is one more symbol of the dynamics (`F` in
//! `"(u - k*(x_c - x_p) - F)/M"`), named by [`FrictionEquations::force`]. The library supplies
//! its value: `±Fc` while sliding, the holding force while stuck (see [`crate::friction`]). The
//! checks made here are those the friction layer relies on:
//!
//! * the force's name is an identifier that names nothing else and is not reserved;
//! * the slip acceleration `f_w` (the dynamics of [`FrictionEquations::slip_velocity`]) contains
//!   the force, and every dynamics is affine in it (structurally: its polynomial degree in `F`
//!   is at most 1, so `F` may be multiplied by parameters and states but not squared or passed
//!   to a function);
//! * the levels are numbers or declared parameters with `Fc > 0` and `Fs ≥ Fc` at the nominal
//!   values (the stiction level defaults to the Coulomb level);
//! * `t` appears nowhere (the planner's arcs run on scaled time) and the force not in the costs.

use super::FrictionPlant;
use crate::expr::compile::degree;
use crate::expr::parse::Node;
use crate::expr::{
    Equations, ExprError, ExprErrorKind, ExprPlant, Var, is_identifier, is_reserved,
};
use crate::plant::{Plant, Scalar};

/// A friction level: a number, or the name of a parameter (so that it may be uncertain).
#[derive(Clone, Debug, PartialEq)]
pub enum FrictionLevel {
    /// A fixed value.
    Value(f64),
    /// A declared parameter.
    Parameter(String),
}

/// The friction block of plant equations.
#[derive(Clone, Debug, PartialEq)]
pub struct FrictionEquations {
    /// The slip-velocity state: the relative velocity of the sliding surfaces.
    pub slip_velocity: String,
    /// The Coulomb level `Fc > 0`, the force while sliding.
    pub coulomb: FrictionLevel,
    /// The stiction level `Fs ≥ Fc`, the largest holding force (default `Fc`).
    pub stiction: Option<FrictionLevel>,
    /// The name of the friction force in the dynamics.
    pub force: String,
}

/// A compiled level: a constant or an index into the parameter vector.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Level {
    Value(f64),
    Parameter(usize),
}

impl Level {
    fn at<T: Scalar>(self, p: &[T]) -> T {
        match self {
            Level::Value(v) => T::from(v),
            Level::Parameter(i) => p.get(i).copied().unwrap_or_else(|| T::from(f64::NAN)),
        }
    }
}

/// Plant equations with exact Coulomb friction and stiction (see the module docs).
///
/// ```
/// use desens::expr::Equations;
/// use desens::friction::{self, ExprFrictionPlant, FrictionEquations, FrictionLevel, FrictionPlant, Mode};
/// use desens::hybrid::HybridOptions;
///
/// // A block on a rail, pushed by u, with Coulomb friction 0.4 and stiction 0.5.
/// let block = ExprFrictionPlant::new(
///     &Equations {
///         states: vec!["x".into(), "v".into()],
///         controls: vec!["u".into()],
///         parameters: vec![("m".into(), 1.0), ("Fs".into(), 0.5)],
///         dynamics: vec!["v".into(), "(u - F)/m".into()],
///         running_cost: "0.5*u^2".into(),
///         terminal_cost: None,
///     },
///     &FrictionEquations {
///         slip_velocity: "v".into(),
///         coulomb: FrictionLevel::Value(0.4),
///         stiction: Some(FrictionLevel::Parameter("Fs".into())),
///         force: "F".into(),
///     },
///     "plant",
/// )?;
/// assert_eq!(block.stiction(&[1.0, 0.5]), 0.5);
/// // Pushed by 0.45 N, below the stiction level: it stays where it is.
/// let sim = friction::simulate(&block, &[1.0, 0.5], &[0.0; 2], 0.0, 1.0, |_, u| u[0] = 0.45,
///                              &HybridOptions::default()).expect("simulates");
/// assert_eq!(sim.initial_mode, Mode::Stuck);
/// assert_eq!(sim.final_state()[0], 0.0);
/// # Ok::<(), desens::expr::ExprError>(())
/// ```
#[derive(Clone, Debug, PartialEq)]
pub struct ExprFrictionPlant {
    plant: ExprPlant,
    friction: FrictionEquations,
    slip: usize,
    coulomb: Level,
    stiction: Level,
}

impl ExprFrictionPlant {
    /// Checks the friction block against the equations and compiles them with the friction
    /// force as a symbol of the dynamics. `prefix` names the plant's field in errors
    /// (`"plant"` gives `plant.friction.force`).
    pub fn new(
        equations: &Equations,
        friction: &FrictionEquations,
        prefix: &str,
    ) -> Result<Self, ExprError> {
        let field = |name: &str| format!("{prefix}.friction.{name}");
        let force = friction.force.as_str();
        if !is_identifier(force) {
            return Err(ExprError::InvalidName {
                field: field("force"),
                name: force.to_string(),
            });
        }
        if is_reserved(force) {
            return Err(ExprError::ReservedName {
                field: field("force"),
                name: force.to_string(),
            });
        }
        let declared = [
            ("states", equations.states.iter().position(|n| n == force)),
            (
                "controls",
                equations.controls.iter().position(|n| n == force),
            ),
        ];
        for (group, found) in declared {
            if let Some(i) = found {
                return Err(ExprError::DuplicateName {
                    field: field("force"),
                    name: force.to_string(),
                    first: format!("{prefix}.{group}[{i}]"),
                });
            }
        }
        if equations.parameters.iter().any(|(n, _)| n == force) {
            return Err(ExprError::DuplicateName {
                field: field("force"),
                name: force.to_string(),
                first: format!("{prefix}.parameters.{force}"),
            });
        }
        let plant = ExprPlant::compile(equations, prefix, Some(force))?;
        let Some(slip) = equations
            .states
            .iter()
            .position(|n| *n == friction.slip_velocity)
        else {
            return Err(ExprError::at(
                &field("slip_velocity"),
                &friction.slip_velocity,
                0,
                ExprErrorKind::UnknownName {
                    name: friction.slip_velocity.clone(),
                    available: equations.states.clone(),
                },
            ));
        };
        let is_force = |v: Var| v == Var::Friction;
        for (i, tree) in plant.trees().iter().enumerate() {
            if degree(tree, &is_force).is_none_or(|d| d > 1) {
                return Err(ExprError::Friction {
                    field: format!("{prefix}.dynamics[{i}]"),
                    reason: format!(
                        "must be affine in the friction force {force:?} (F times a factor without F, plus terms without F)"
                    ),
                });
            }
        }
        if !mentions(&plant.trees()[slip], Var::Friction) {
            return Err(ExprError::Friction {
                field: field("force"),
                reason: format!(
                    "{force:?} does not appear in {prefix}.dynamics[{slip}], the dynamics of the slip velocity {:?}: the friction must act on it",
                    friction.slip_velocity
                ),
            });
        }
        let level = |name: &str, level: &FrictionLevel| -> Result<Level, ExprError> {
            match level {
                FrictionLevel::Value(v) => Ok(Level::Value(*v)),
                FrictionLevel::Parameter(p) => {
                    match equations.parameters.iter().position(|(n, _)| n == p) {
                        Some(i) => Ok(Level::Parameter(i)),
                        None => Err(ExprError::UndeclaredParameter {
                            field: field(name),
                            name: p.clone(),
                            declared: equations.parameters.iter().map(|p| p.0.clone()).collect(),
                        }),
                    }
                }
            }
        };
        let coulomb = level("coulomb", &friction.coulomb)?;
        let stiction = match &friction.stiction {
            Some(s) => level("stiction", s)?,
            None => coulomb,
        };
        let nominal: Vec<f64> = equations.parameters.iter().map(|p| p.1).collect();
        let (fc, fs) = (coulomb.at(&nominal), stiction.at(&nominal));
        if !(fc.is_finite() && fc > 0.0) {
            return Err(ExprError::Friction {
                field: field("coulomb"),
                reason: format!("the Coulomb level must be finite and positive, found {fc}"),
            });
        }
        if !(fs.is_finite() && fs >= fc) {
            return Err(ExprError::Friction {
                field: field("stiction"),
                reason: format!(
                    "the stiction level must be finite and at least the Coulomb level {fc}, found {fs}"
                ),
            });
        }
        Ok(Self {
            plant,
            friction: friction.clone(),
            slip,
            coulomb,
            stiction,
        })
    }

    /// The equations the plant was compiled from.
    pub fn equations(&self) -> &Equations {
        self.plant.equations()
    }

    /// The friction block.
    pub fn friction(&self) -> &FrictionEquations {
        &self.friction
    }
}

/// Whether `var` appears in `node`.
fn mentions(node: &Node, var: Var) -> bool {
    match node {
        Node::Num(_) => false,
        Node::Var(v) => *v == var,
        Node::Neg(a) => mentions(a, var),
        Node::Bin(_, a, b) => mentions(a, var) || mentions(b, var),
        Node::Call(_, args) => args.iter().any(|a| mentions(a, var)),
    }
}

impl FrictionPlant for ExprFrictionPlant {
    fn state_names(&self) -> Vec<String> {
        self.plant.state_names()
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
    fn dynamics<T: Scalar>(&self, t: f64, x: &[T], u: &[T], p: &[T], friction: T, dx: &mut [T]) {
        self.plant.dynamics_with_force(t, x, u, p, friction, dx);
    }
    fn running_cost<T: Scalar>(&self, t: f64, x: &[T], u: &[T]) -> T {
        self.plant.running_cost(t, x, u)
    }
    fn terminal_cost<T: Scalar>(&self, x: &[T]) -> T {
        self.plant.terminal_cost(x)
    }
    fn control_affine(&self) -> bool {
        self.plant.control_affine()
    }
    fn cost_quadratic_in_control(&self) -> bool {
        self.plant.cost_quadratic_in_control()
    }
    fn slip_velocity(&self) -> usize {
        self.slip
    }
    fn coulomb<T: Scalar>(&self, p: &[T]) -> T {
        self.coulomb.at(p)
    }
    fn stiction<T: Scalar>(&self, p: &[T]) -> T {
        self.stiction.at(p)
    }
    fn states(&self) -> usize {
        Plant::states(&self.plant)
    }
    fn controls(&self) -> usize {
        Plant::controls(&self.plant)
    }
    fn parameters(&self) -> usize {
        Plant::parameters(&self.plant)
    }
}
