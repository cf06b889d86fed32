//! Problem files: the built-in cases described in JSON, loaded and validated into a solvable
//! [`Problem`] with its solver, and saved solutions read back with checks.
//!
//! A [`ProblemFile`] names a built-in [`Case`] and its parameter values, the horizon and the
//! boundary conditions, the parameters to desensitize, and the solver settings. Everything but
//! `plant.case` and `tf` has a default, so the smallest file is
//!
//! ```json
//! { "plant": { "case": "mass-spring" }, "tf": 2.0 }
//! ```
//!
//! and a fuller one
//!
//! ```json
//! {
//!   "plant": { "case": "flexible-link", "parameters": { "c": 4.0 },
//!              "friction": { "tanh": { "eps": 2.0 } } },
//!   "t0": 0.0,
//!   "tf": 2.0,
//!   "initial": [0.0, 0.0, 0.0, 0.0],
//!   "terminal": [1.5707963267948966, 0.0, "free", 0.0],
//!   "desensitize": ["c"],
//!   "solver": { "method": "shooting",
//!               "shooting": { "nodes": { "Uniform": 8 },
//!                             "integrator": { "method": "Tsit45", "rtol": 1e-10 },
//!                             "nonlinear": { "max_iterations": 80 } },
//!               "continuation": { "min_step": 1e-4 } }
//! }
//! ```
//!
//! Reading is strict: unknown fields, wrong types and missing required fields are
//! [`FileError::Parse`] errors that name the file and the path of the field
//! (`solver.shooting.nonlinear.tolerance`), with serde_json's line and column. Building
//! ([`ProblemFile::build`]) then validates the values with [`crate::problem::ProblemBuilder`] and
//! the solvers' option checks, so a file is either a solvable problem or a typed error.
//!
//! A boundary condition is a number (the component is fixed) or the string `"free"`. Parameters
//! are given by name (see [`Case::parameter_names`]); those not given keep their nominal values.
//!
//! [`load_solution`] reads a [`Solution`] saved with [`Solution::to_json`] and checks that its
//! knots are consistent (lengths, finite values, increasing times) before anything evaluates it.

use crate::analysis::Output;
use crate::cases::flexible_link::{self, FlexibleLink, SmoothedLink};
use crate::cases::mass_spring::{self, MassSpring};
use crate::collocation::{Collocation, CollocationOptions, InitialMesh};
use crate::continuation::ContinuationOptions;
use crate::error::{Error, FileError, ProblemError};
use crate::expr::{Equations, ExprError, ExprPlant, linear_output};
use crate::friction::{FrictionEquations, FrictionLevel};
use crate::friction::{FrictionModel, WithFriction};
use crate::integrate::{IntegratorOptions, Method};
use crate::nonlinear::NonlinearOptions;
use crate::plant::Plant;
use crate::problem::{Boundary, Problem, ProblemBuilder};
use crate::robust::RobustOptions;
use crate::shooting::{MultipleShooting, Nodes, ShootingOptions};
use crate::solution::Solution;
use serde::de::{self, Deserializer, Visitor};
use serde::{Deserialize, Serialize, Serializer};
use std::collections::BTreeMap;
use std::fmt;
use std::path::Path;

mod friction;
pub mod route;
pub use friction::{FrictionFileError, FrictionProblem, SavedArc, SavedFrictionPlan};
pub use route::{Route, RoutedPlan};

/// The built-in plants a problem file can name.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum Case {
    /// Test case I, [`crate::cases::mass_spring`]: the Duffing spring–mass.
    MassSpring,
    /// Test case II, [`crate::cases::flexible_link`], with smoothed Coulomb friction.
    FlexibleLink,
}

impl Case {
    /// Every case.
    pub const ALL: [Case; 2] = [Case::MassSpring, Case::FlexibleLink];

    /// The name used in files and on the command line (`"mass-spring"`, `"flexible-link"`).
    pub fn name(self) -> &'static str {
        match self {
            Case::MassSpring => "mass-spring",
            Case::FlexibleLink => "flexible-link",
        }
    }

    /// The plant's parameter names, in the order of its parameter vector.
    pub fn parameter_names(self) -> Vec<String> {
        match self {
            Case::MassSpring => MassSpring::default().parameter_names(),
            Case::FlexibleLink => flexible_link::PARAMETER_NAMES.map(String::from).to_vec(),
        }
    }

    /// The paper's uncertain parameter: `k` for the spring–mass, `c` for the flexible link.
    pub fn uncertain_parameter(self) -> &'static str {
        match self {
            Case::MassSpring => "k",
            Case::FlexibleLink => "c",
        }
    }

    /// The paper's final time (2 s for both cases).
    pub fn final_time(self) -> f64 {
        match self {
            Case::MassSpring => mass_spring::FINAL_TIME,
            Case::FlexibleLink => flexible_link::FINAL_TIME,
        }
    }

    /// The paper's window after `tf` in which residual vibration is measured: 15 s for the
    /// spring–mass, [`flexible_link::RESIDUAL_WINDOW`] for the flexible link.
    pub fn residual_window(self) -> f64 {
        match self {
            Case::MassSpring => 15.0,
            Case::FlexibleLink => flexible_link::RESIDUAL_WINDOW,
        }
    }

    /// The paper's boundary conditions `(x(t0), x(tf))`, all fixed.
    pub fn boundary_states(self) -> (Vec<f64>, Vec<f64>) {
        match self {
            Case::MassSpring => (vec![0.0, 1.0], vec![0.0, 0.0]),
            Case::FlexibleLink => (
                vec![0.0; 4],
                vec![std::f64::consts::FRAC_PI_2, 0.0, 0.0, 0.0],
            ),
        }
    }
}

impl fmt::Display for Case {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A smoothed friction characteristic for the flexible link (see [`crate::friction::FrictionModel`]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "lowercase", deny_unknown_fields)]
pub enum FrictionSpec {
    /// `tanh(θm'/ε)`.
    Tanh {
        /// Velocity scale `ε > 0`.
        eps: f64,
    },
    /// `θm'/√(θm'² + ε²)`.
    Sqrt {
        /// Velocity scale `ε > 0`.
        eps: f64,
    },
}

impl Default for FrictionSpec {
    /// `tanh(θm'/ε)` with `ε = 2`: of the smoothings tried (`ε = 1, 2`, 10 and 20 shooting
    /// intervals), the only one from which both the nominal solve and the σ-ramp to the robust
    /// plan converge from the default guess. Smaller `ε` need a continuation in `ε`
    /// (`docs/test-cases.md`).
    fn default() -> Self {
        FrictionSpec::Tanh { eps: 2.0 }
    }
}

impl FrictionSpec {
    /// The velocity scale `ε`.
    pub fn eps(&self) -> f64 {
        match *self {
            FrictionSpec::Tanh { eps } | FrictionSpec::Sqrt { eps } => eps,
        }
    }
}

impl From<FrictionSpec> for FrictionModel {
    fn from(f: FrictionSpec) -> Self {
        match f {
            FrictionSpec::Tanh { eps } => FrictionModel::Tanh { eps },
            FrictionSpec::Sqrt { eps } => FrictionModel::Sqrt { eps },
        }
    }
}

/// The `friction` field of a plant: a smoothed model (the flexible link) or an exact friction
/// block (a plant given as equations). Told apart by their keys: `tanh` or `sqrt` is a smoothed
/// model, anything else is read as an exact block.
#[derive(Clone, Debug, PartialEq, Serialize, schemars::JsonSchema)]
#[serde(untagged)]
pub enum PlantFriction {
    /// A smoothed friction model of the flexible link.
    Smoothed(FrictionSpec),
    /// Exact Coulomb friction with stiction in plant equations.
    Exact(ExactFrictionSpec),
}

impl<'de> Deserialize<'de> for PlantFriction {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let value = serde_json::Value::deserialize(d)?;
        let smoothed = value
            .as_object()
            .is_some_and(|m| m.contains_key("tanh") || m.contains_key("sqrt"));
        // Re-read with the path inside the block, so that the message names the field.
        fn inner<T: serde::de::DeserializeOwned, E: de::Error>(
            v: serde_json::Value,
        ) -> Result<T, E> {
            serde_path_to_error::deserialize(v).map_err(|e| {
                let path = e.path().to_string();
                if path == "." {
                    E::custom(e.into_inner())
                } else {
                    E::custom(format_args!("{path}: {}", e.into_inner()))
                }
            })
        }
        if smoothed {
            inner(value).map(PlantFriction::Smoothed)
        } else {
            inner(value).map(PlantFriction::Exact)
        }
    }
}

/// A friction level in a problem file: a number or the name of a declared parameter.
#[derive(Clone, Debug, PartialEq)]
pub struct LevelSpec(pub FrictionLevel);

impl Serialize for LevelSpec {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        match &self.0 {
            FrictionLevel::Value(v) => serializer.serialize_f64(*v),
            FrictionLevel::Parameter(p) => serializer.serialize_str(p),
        }
    }
}

impl<'de> Deserialize<'de> for LevelSpec {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct LevelVisitor;
        impl Visitor<'_> for LevelVisitor {
            type Value = LevelSpec;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a number or the name of a parameter")
            }
            fn visit_f64<E: de::Error>(self, v: f64) -> Result<Self::Value, E> {
                Ok(LevelSpec(FrictionLevel::Value(v)))
            }
            fn visit_i64<E: de::Error>(self, v: i64) -> Result<Self::Value, E> {
                Ok(LevelSpec(FrictionLevel::Value(v as f64)))
            }
            fn visit_u64<E: de::Error>(self, v: u64) -> Result<Self::Value, E> {
                Ok(LevelSpec(FrictionLevel::Value(v as f64)))
            }
            fn visit_str<E: de::Error>(self, v: &str) -> Result<Self::Value, E> {
                Ok(LevelSpec(FrictionLevel::Parameter(v.to_string())))
            }
        }
        deserializer.deserialize_any(LevelVisitor)
    }
}

impl schemars::JsonSchema for LevelSpec {
    fn schema_name() -> std::borrow::Cow<'static, str> {
        "FrictionLevel".into()
    }
    fn json_schema(_: &mut schemars::SchemaGenerator) -> schemars::Schema {
        schemars::json_schema!({
            "description": "A force level [N]: a number, or the name of a declared parameter (so that it may be uncertain).",
            "oneOf": [{ "type": "number" }, { "type": "string" }]
        })
    }
}

/// Exact Coulomb friction with stiction in a plant given as equations (see
/// [`crate::friction::ExprFrictionPlant`]): the dynamics name the friction force `force`; the
/// library applies `±Fc` while the slip velocity is nonzero and the holding force (up to `Fs`)
/// while it is zero. With it `desens solve` plans with exact friction
/// ([`crate::friction::plan`]) and `desens simulate` evaluates plans on the event-driven
/// stick–slip plant.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ExactFrictionSpec {
    /// The slip-velocity state (the relative velocity of the sliding surfaces).
    pub slip_velocity: String,
    /// The Coulomb level `Fc > 0` (the force while sliding): a number or a parameter name.
    pub coulomb: LevelSpec,
    /// The stiction level `Fs ≥ Fc` (the largest holding force): a number or a parameter name
    /// (default: the Coulomb level).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stiction: Option<LevelSpec>,
    /// The name of the friction force in `dynamics` (it must appear in the slip velocity's
    /// dynamics, affinely, and nowhere in the costs).
    pub force: String,
}

impl From<&ExactFrictionSpec> for FrictionEquations {
    fn from(s: &ExactFrictionSpec) -> Self {
        FrictionEquations {
            slip_velocity: s.slip_velocity.clone(),
            coulomb: s.coulomb.0.clone(),
            stiction: s.stiction.as_ref().map(|l| l.0.clone()),
            force: s.force.clone(),
        }
    }
}

/// The plant of a problem file: a built-in [`Case`] (`case`, with `parameters` overriding its
/// nominal values), or a plant given as equations (`states`, `controls`, `parameters` declaring
/// every parameter with its nominal value, `dynamics`, `running_cost`, `terminal_cost`; see
/// [`crate::expr`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PlantSpec {
    /// Which built-in plant (absent for a plant given as equations).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub case: Option<Case>,
    /// Equations: the state names, in the order of the state vector.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub states: Vec<String>,
    /// Equations: the control names.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub controls: Vec<String>,
    /// A case: parameter values by name, the others keep their nominal values. Equations: every
    /// parameter with its nominal value (the parameter vector is in name order). A name given
    /// twice is an error.
    #[serde(default, deserialize_with = "unique_keys")]
    #[schemars(with = "BTreeMap<String, f64>")]
    pub parameters: BTreeMap<String, f64>,
    /// Equations: `x_i' = f_i(t, x, u, p)`, one expression per state.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub dynamics: Vec<String>,
    /// Equations: the running cost `L(t, x, u)`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub running_cost: Option<String>,
    /// Equations: the terminal cost `φ(x(tf))` (default 0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub terminal_cost: Option<String>,
    /// Equations: the output whose residual vibration `sweep` and `simulate` measure: a state
    /// name or a linear combination of the states such as `"x_c - x_p"` (default the first
    /// state).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub output: Option<String>,
    /// Friction: a smoothed model for the flexible link (`{"tanh": {"eps": 2}}`, default
    /// [`FrictionSpec::default`]), or, for a plant given as equations, an exact Coulomb friction
    /// force with stiction (`{"slip_velocity": …, "coulomb": …, "stiction": …, "force": …}`,
    /// [`ExactFrictionSpec`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub friction: Option<PlantFriction>,
}

impl PlantSpec {
    /// A built-in case with its nominal parameters.
    pub fn case(case: Case) -> Self {
        Self {
            case: Some(case),
            states: Vec::new(),
            controls: Vec::new(),
            parameters: BTreeMap::new(),
            dynamics: Vec::new(),
            running_cost: None,
            terminal_cost: None,
            output: None,
            friction: match case {
                Case::MassSpring => None,
                Case::FlexibleLink => Some(PlantFriction::Smoothed(FrictionSpec::default())),
            },
        }
    }

    /// The smoothed friction model, if that is what `friction` gives.
    pub fn smoothed_friction(&self) -> Option<FrictionSpec> {
        match &self.friction {
            Some(PlantFriction::Smoothed(f)) => Some(*f),
            _ => None,
        }
    }

    /// The exact friction block, if that is what `friction` gives.
    pub fn exact_friction(&self) -> Option<&ExactFrictionSpec> {
        match &self.friction {
            Some(PlantFriction::Exact(f)) => Some(f),
            _ => None,
        }
    }

    /// `"mass-spring"`, `"flexible-link"`, or `"equations"` for a plant given as equations.
    pub fn label(&self) -> &'static str {
        self.case.map_or("equations", Case::name)
    }

    /// The equations of a plant given as equations, checked for the fields that must or must
    /// not be there ([`ExprError::MissingField`], [`ExprError::NotApplicable`]).
    pub fn equations(&self) -> Result<Equations, ExprError> {
        if self.smoothed_friction().is_some() {
            return Err(ExprError::NotApplicable {
                field: "plant.friction",
                reason: "a smoothed friction model is for the flexible link; a plant given as equations writes a smoothed friction in its dynamics, or gives an exact friction block {\"slip_velocity\", \"coulomb\", \"stiction\", \"force\"}",
            });
        }
        if self.states.is_empty() {
            return Err(ExprError::MissingField {
                field: "plant.states",
            });
        }
        if self.dynamics.is_empty() {
            return Err(ExprError::MissingField {
                field: "plant.dynamics",
            });
        }
        let Some(running_cost) = self.running_cost.clone() else {
            return Err(ExprError::MissingField {
                field: "plant.running_cost",
            });
        };
        Ok(Equations {
            states: self.states.clone(),
            controls: self.controls.clone(),
            parameters: self
                .parameters
                .iter()
                .map(|(n, v)| (n.clone(), *v))
                .collect(),
            dynamics: self.dynamics.clone(),
            running_cost,
            terminal_cost: self.terminal_cost.clone(),
        })
    }

    /// Rejects the equation fields on a built-in case.
    fn check_case_fields(&self) -> Result<(), ExprError> {
        if self.exact_friction().is_some() {
            return Err(ExprError::NotApplicable {
                field: "plant.friction",
                reason: "an exact friction block is for a plant given as equations (the flexible link plans exact friction with `--friction exact`)",
            });
        }
        let given: [(&'static str, bool); 6] = [
            ("plant.states", !self.states.is_empty()),
            ("plant.controls", !self.controls.is_empty()),
            ("plant.dynamics", !self.dynamics.is_empty()),
            ("plant.running_cost", self.running_cost.is_some()),
            ("plant.terminal_cost", self.terminal_cost.is_some()),
            ("plant.output", self.output.is_some()),
        ];
        match given.iter().find(|g| g.1) {
            Some(&(field, _)) => Err(ExprError::NotApplicable {
                field,
                reason: "a built-in case has its own equations: give either plant.case or the plant's equations",
            }),
            None => Ok(()),
        }
    }
}

/// A map that rejects a key given twice (serde's maps keep the last silently).
fn unique_keys<'de, D: Deserializer<'de>>(d: D) -> Result<BTreeMap<String, f64>, D::Error> {
    struct UniqueKeys;
    impl<'de> Visitor<'de> for UniqueKeys {
        type Value = BTreeMap<String, f64>;
        fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
            f.write_str("a map from parameter names to numbers")
        }
        fn visit_map<A: de::MapAccess<'de>>(self, mut map: A) -> Result<Self::Value, A::Error> {
            let mut out = BTreeMap::new();
            while let Some(key) = map.next_key::<String>()? {
                if out.contains_key(&key) {
                    return Err(de::Error::custom(format_args!(
                        "duplicate parameter {key:?}"
                    )));
                }
                let value = map.next_value::<f64>()?;
                out.insert(key, value);
            }
            Ok(out)
        }
    }
    d.deserialize_map(UniqueKeys)
}

/// One boundary condition: a number fixes the component, `"free"` leaves it free.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BoundarySpec(pub Boundary);

impl Serialize for BoundarySpec {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        match self.0 {
            Boundary::Fixed(v) => serializer.serialize_f64(v),
            Boundary::Free => serializer.serialize_str("free"),
        }
    }
}

impl<'de> Deserialize<'de> for BoundarySpec {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct BoundaryVisitor;
        impl Visitor<'_> for BoundaryVisitor {
            type Value = BoundarySpec;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a number or \"free\"")
            }
            fn visit_f64<E: de::Error>(self, v: f64) -> Result<Self::Value, E> {
                Ok(BoundarySpec(Boundary::Fixed(v)))
            }
            fn visit_i64<E: de::Error>(self, v: i64) -> Result<Self::Value, E> {
                Ok(BoundarySpec(Boundary::Fixed(v as f64)))
            }
            fn visit_u64<E: de::Error>(self, v: u64) -> Result<Self::Value, E> {
                Ok(BoundarySpec(Boundary::Fixed(v as f64)))
            }
            fn visit_str<E: de::Error>(self, v: &str) -> Result<Self::Value, E> {
                if v == "free" {
                    Ok(BoundarySpec(Boundary::Free))
                } else {
                    Err(E::invalid_value(de::Unexpected::Str(v), &self))
                }
            }
        }
        deserializer.deserialize_any(BoundaryVisitor)
    }
}

impl schemars::JsonSchema for BoundarySpec {
    fn schema_name() -> std::borrow::Cow<'static, str> {
        "Boundary".into()
    }
    fn json_schema(_: &mut schemars::SchemaGenerator) -> schemars::Schema {
        schemars::json_schema!({
            "description": "A number fixes the component; \"free\" leaves it free.",
            "oneOf": [{ "type": "number" }, { "const": "free" }]
        })
    }
}

/// The JSON Schema (draft 2020-12) of a problem file, derived from the serde types
/// ([`ProblemFile`] and everything in it), for editors to validate and complete files.
/// `desens schema` prints it.
pub fn json_schema() -> serde_json::Value {
    schemars::schema_for!(ProblemFile).to_value()
}

impl std::str::FromStr for BoundarySpec {
    type Err = std::num::ParseFloatError;
    /// `"free"` or a number.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if s.trim() == "free" {
            Ok(BoundarySpec(Boundary::Free))
        } else {
            s.trim().parse().map(|v| BoundarySpec(Boundary::Fixed(v)))
        }
    }
}

/// Which method solves the problem.
#[derive(
    Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema,
)]
#[serde(rename_all = "kebab-case")]
pub enum SolverMethod {
    /// [`MultipleShooting`]; a desensitized problem is reached from the nominal one by the
    /// σ-continuation of [`crate::robust::solve_robust`].
    #[default]
    Shooting,
    /// [`Collocation`], solving the (possibly desensitized) problem directly.
    Collocation,
}

/// Integrator settings of a problem file (the fields of [`IntegratorOptions`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct IntegratorSpec {
    /// `"Tsit45"`, `"Bdf"`, `"Esdirk34"` or `"TrBdf2"`.
    pub method: Method,
    /// Relative tolerance.
    pub rtol: f64,
    /// Absolute tolerance.
    pub atol: f64,
    /// Step budget per integration.
    pub max_steps: usize,
    /// Include the sensitivities in the error control.
    pub sensitivity_error_control: bool,
    /// First step size (`null`: estimated).
    pub initial_step: Option<f64>,
}

impl Default for IntegratorSpec {
    fn default() -> Self {
        IntegratorOptions::default().into()
    }
}

impl From<IntegratorOptions> for IntegratorSpec {
    fn from(o: IntegratorOptions) -> Self {
        Self {
            method: o.method,
            rtol: o.rtol,
            atol: o.atol,
            max_steps: o.max_steps,
            sensitivity_error_control: o.sensitivity_error_control,
            initial_step: o.initial_step,
        }
    }
}

impl From<&IntegratorSpec> for IntegratorOptions {
    fn from(s: &IntegratorSpec) -> Self {
        Self {
            method: s.method,
            rtol: s.rtol,
            atol: s.atol,
            max_steps: s.max_steps,
            sensitivity_error_control: s.sensitivity_error_control,
            initial_step: s.initial_step,
        }
    }
}

/// Multiple-shooting settings of a problem file (the fields of [`ShootingOptions`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct ShootingSpec {
    /// `{"Uniform": K}` or `{"Times": [t0, …, tf]}`.
    pub nodes: Nodes,
    /// Integrator.
    pub integrator: IntegratorSpec,
    /// Newton / Levenberg–Marquardt settings.
    pub nonlinear: NonlinearOptions,
    /// Error control of the variational equations too.
    pub jacobian_error_control: bool,
}

impl Default for ShootingSpec {
    fn default() -> Self {
        let o = ShootingOptions::default();
        Self {
            nodes: o.nodes,
            integrator: o.integrator.into(),
            nonlinear: o.nonlinear,
            jacobian_error_control: o.jacobian_error_control,
        }
    }
}

impl From<&ShootingSpec> for ShootingOptions {
    fn from(s: &ShootingSpec) -> Self {
        Self {
            nodes: s.nodes.clone(),
            integrator: (&s.integrator).into(),
            nonlinear: s.nonlinear.clone(),
            jacobian_error_control: s.jacobian_error_control,
            ..Self::default()
        }
    }
}

/// σ-continuation settings of a problem file (the fields of [`ContinuationOptions`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct ContinuationSpec {
    /// First step in σ.
    pub initial_step: f64,
    /// Smallest step before giving up.
    pub min_step: f64,
    /// Largest step.
    pub max_step: f64,
    /// Step growth after an easy success (≥ 1).
    pub growth: f64,
    /// Step reduction after a failure, in (0, 1).
    pub shrink: f64,
    /// Newton iterations that count as easy.
    pub easy_iterations: u64,
    /// Bound on attempted steps.
    pub max_steps: usize,
    /// Secant predictor.
    pub secant_predictor: bool,
}

impl Default for ContinuationSpec {
    fn default() -> Self {
        let o = ContinuationOptions::default();
        Self {
            initial_step: o.initial_step,
            min_step: o.min_step,
            max_step: o.max_step,
            growth: o.growth,
            shrink: o.shrink,
            easy_iterations: o.easy_iterations,
            max_steps: o.max_steps,
            secant_predictor: o.secant_predictor,
        }
    }
}

impl From<&ContinuationSpec> for ContinuationOptions {
    fn from(s: &ContinuationSpec) -> Self {
        Self {
            initial_step: s.initial_step,
            min_step: s.min_step,
            max_step: s.max_step,
            growth: s.growth,
            shrink: s.shrink,
            easy_iterations: s.easy_iterations,
            max_steps: s.max_steps,
            secant_predictor: s.secant_predictor,
            deadline: None,
            progress: None,
        }
    }
}

/// Solver settings of a problem file.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct SolverSpec {
    /// `"shooting"` (default) or `"collocation"`.
    pub method: SolverMethod,
    /// Used when `method` is shooting.
    pub shooting: ShootingSpec,
    /// Used when `method` is collocation (the fields of [`CollocationOptions`]).
    pub collocation: CollocationOptions,
    /// The σ-ramp to the robust plan (shooting with a desensitized problem).
    pub continuation: ContinuationSpec,
    /// Wall-clock limit, in seconds, of a solve, sweep or continuation (default: none). The
    /// `desens` tool turns it into the deadline of every Newton iteration
    /// ([`NonlinearOptions::deadline`], [`CollocationOptions::deadline`]), shooting
    /// integration, continuation step ([`ContinuationOptions::deadline`]) and sweep point,
    /// and ends the run with status 1 and the last iterate written.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub time_limit: Option<f64>,
}

/// A problem file: a built-in plant, its horizon and boundary conditions, the parameters to
/// desensitize and the solver (see the module docs for the format).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ProblemFile {
    /// The plant.
    pub plant: PlantSpec,
    /// Initial time (default 0).
    #[serde(default)]
    pub t0: f64,
    /// Final time (required).
    pub tf: f64,
    /// Conditions on the state at `t0`, one per state (default: the case's; required for a plant
    /// given as equations).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub initial: Option<Vec<BoundarySpec>>,
    /// Conditions on the state at `tf`, one per state (default: the case's; required for a plant
    /// given as equations).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub terminal: Option<Vec<BoundarySpec>>,
    /// Parameters whose sensitivities are driven to zero (default none: the nominal problem).
    #[serde(default)]
    pub desensitize: Vec<String>,
    /// Solver settings.
    #[serde(default)]
    pub solver: SolverSpec,
    /// A plan robust over an interval of one parameter (`desens solve` plans it after the
    /// first-order plan; see [`crate::range::RangeRequest`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub range: Option<crate::range::RangeRequest>,
}

/// A built problem: one of the [`Case`]s or a plant given as equations.
#[derive(Clone, Debug)]
#[allow(
    clippy::large_enum_variant,
    reason = "every variant is a whole problem (hundreds of bytes); one is built per problem file \
              and the CLI, the bindings and the tests match the variants by value"
)]
pub enum CaseProblem {
    /// Test case I.
    MassSpring(Problem<MassSpring>),
    /// Test case II (smoothed friction).
    FlexibleLink(Problem<SmoothedLink>),
    /// A plant given as equations.
    Equations(Problem<ExprPlant>),
}

impl CaseProblem {
    /// Which case (`None` for a plant given as equations).
    pub fn case(&self) -> Option<Case> {
        match self {
            CaseProblem::MassSpring(_) => Some(Case::MassSpring),
            CaseProblem::FlexibleLink(_) => Some(Case::FlexibleLink),
            CaseProblem::Equations(_) => None,
        }
    }
    /// Names of the desensitized parameters.
    pub fn desensitized_names(&self) -> Vec<String> {
        match self {
            CaseProblem::MassSpring(p) => p.desensitized_names(),
            CaseProblem::FlexibleLink(p) => p.desensitized_names(),
            CaseProblem::Equations(p) => p.desensitized_names(),
        }
    }
    /// Dimension `2N` of the Hamiltonian state.
    pub fn dimension(&self) -> usize {
        match self {
            CaseProblem::MassSpring(p) => p.dimension(),
            CaseProblem::FlexibleLink(p) => p.dimension(),
            CaseProblem::Equations(p) => p.dimension(),
        }
    }
}

/// The solver of a problem file, with validated options.
#[derive(Clone, Debug)]
pub enum Solver {
    /// Multiple shooting.
    Shooting(MultipleShooting),
    /// Collocation.
    Collocation(Collocation),
}

/// What [`ProblemFile::build`] returns: everything needed to solve.
#[derive(Clone, Debug)]
pub struct BuiltProblem {
    /// The validated problem.
    pub problem: CaseProblem,
    /// The solver.
    pub solver: Solver,
    /// The σ-ramp settings (validated).
    pub robust: RobustOptions,
}

/// Deserializes `text` as JSON, naming the field of any error.
fn parse_json<T: serde::de::DeserializeOwned>(text: &str, path: &str) -> Result<T, FileError> {
    // A UTF-8 byte-order mark (as some editors write) is not JSON: skip it.
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut deserializer = serde_json::Deserializer::from_str(text);
    let value = serde_path_to_error::deserialize(&mut deserializer).map_err(|e| {
        let field = e.path().to_string();
        FileError::Parse {
            path: path.to_string(),
            field,
            source: e.into_inner(),
        }
    })?;
    deserializer.end().map_err(|source| FileError::Parse {
        path: path.to_string(),
        field: ".".into(),
        source,
    })?;
    Ok(value)
}

/// Largest input file [`ProblemFile::load`] and [`load_solution`] read by default: 256 MiB.
pub const DEFAULT_MAX_INPUT_BYTES: u64 = 256 * 1024 * 1024;

/// Reads a UTF-8 text file of at most `max_bytes` bytes. Reading stops one byte past the cap,
/// so an endless device (`/dev/zero`) or a huge file is refused after `max_bytes` bytes
/// instead of filling the memory. (The JSON readers skip a leading UTF-8 byte-order mark.)
pub fn read_capped(path: &Path, max_bytes: u64) -> Result<String, FileError> {
    use std::io::Read as _;
    let error = |source| FileError::Read {
        path: path.display().to_string(),
        source,
    };
    let file = std::fs::File::open(path).map_err(error)?;
    let mut bytes = Vec::new();
    file.take(max_bytes.saturating_add(1))
        .read_to_end(&mut bytes)
        .map_err(error)?;
    if bytes.len() as u64 > max_bytes {
        return Err(FileError::TooLarge {
            path: path.display().to_string(),
            max_bytes,
        });
    }
    let text = String::from_utf8(bytes).map_err(|e| {
        error(std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!(
                "not UTF-8 text (invalid byte at offset {})",
                e.utf8_error().valid_up_to()
            ),
        ))
    })?;
    Ok(text)
}

impl ProblemFile {
    /// The paper's problem for `case`: nominal parameters, its `tf` and boundary conditions,
    /// nothing desensitized, the default solver (multiple shooting on 4 intervals for the
    /// spring–mass, 20 for the flexible link).
    pub fn for_case(case: Case) -> Self {
        Self {
            plant: PlantSpec::case(case),
            t0: 0.0,
            tf: case.final_time(),
            initial: None,
            terminal: None,
            desensitize: Vec::new(),
            solver: SolverSpec {
                shooting: ShootingSpec {
                    nodes: Nodes::Uniform(match case {
                        Case::MassSpring => 4,
                        // From the default guess shooting needs more than 4 intervals here.
                        Case::FlexibleLink => 20,
                    }),
                    ..Default::default()
                },
                ..Default::default()
            },
            range: None,
        }
    }

    /// Parses a problem file from JSON text; `origin` names it in errors.
    pub fn from_json(text: &str, origin: &str) -> Result<Self, FileError> {
        parse_json(text, origin)
    }

    /// Reads and parses a problem file (no validation of the values: see [`Self::build`]).
    pub fn load(path: &Path) -> Result<Self, FileError> {
        Self::load_capped(path, DEFAULT_MAX_INPUT_BYTES)
    }

    /// Like [`Self::load`], refusing files larger than `max_bytes` ([`read_capped`]).
    pub fn load_capped(path: &Path, max_bytes: u64) -> Result<Self, FileError> {
        Self::from_json(&read_capped(path, max_bytes)?, &path.display().to_string())
    }

    /// Pretty-printed JSON, which [`Self::from_json`] reads back.
    pub fn to_json(&self) -> String {
        // Serializing plain data with string keys cannot fail.
        serde_json::to_string_pretty(self).unwrap_or_default()
    }

    /// The parameter names, in the order of the parameter vector: the case's, or the declared
    /// ones (in name order) of a plant given as equations.
    pub fn parameter_names(&self) -> Vec<String> {
        match self.plant.case {
            Some(case) => case.parameter_names(),
            None => self.plant.parameters.keys().cloned().collect(),
        }
    }

    /// The parameter that `--robust` and `sweep` use when none is named: the case's uncertain
    /// parameter, or the first of `desensitize` for a plant given as equations.
    pub fn uncertain_parameter(&self) -> Option<String> {
        match self.plant.case {
            Some(case) => Some(case.uncertain_parameter().to_string()),
            None => self.desensitize.first().cloned(),
        }
    }

    /// The window after `tf` in which residual vibration is measured: the case's, or five
    /// times the horizon for a plant given as equations.
    pub fn residual_window(&self) -> f64 {
        match self.plant.case {
            Some(case) => case.residual_window(),
            None => 5.0 * (self.tf - self.t0),
        }
    }

    /// The output whose residual vibration is measured: `q` for the spring–mass, the
    /// deflection `Γ/c` (with the perturbed `c`) for the flexible link, `plant.output` (default
    /// the first state) for a plant given as equations.
    pub fn response_output(&self) -> Result<Output, ExprError> {
        Ok(match self.plant.case {
            Some(Case::MassSpring) => Output::State(1),
            Some(Case::FlexibleLink) => Output::Function(|x, p| x[2] / p[0]),
            None => match &self.plant.output {
                None => Output::State(0),
                Some(name) => match self.plant.states.iter().position(|s| s == name) {
                    Some(i) => Output::State(i),
                    None => {
                        Output::Linear(linear_output(name, &self.plant.states, "plant.output")?)
                    }
                },
            },
        })
    }

    /// The full parameter vector: nominal values with the file's overrides, checked by name and
    /// for finiteness, and the divisors of the dynamics (masses, inertias, lengths, the gear
    /// ratio, the link stiffness) for positivity. For a plant given as equations, the declared
    /// values (checked for finiteness).
    pub fn parameter_values(&self) -> Result<Vec<f64>, ProblemError> {
        let Some(case) = self.plant.case else {
            for (name, &value) in &self.plant.parameters {
                if !value.is_finite() {
                    return Err(ProblemError::InvalidParameter {
                        name: name.clone(),
                        value,
                        reason: "must be finite",
                    });
                }
            }
            return Ok(self.plant.parameters.values().copied().collect());
        };
        let names = case.parameter_names();
        let mut values = match case {
            Case::MassSpring => MassSpring::default().nominal_parameters(),
            Case::FlexibleLink => {
                crate::friction::FrictionPlant::nominal_parameters(&FlexibleLink::default())
            }
        };
        for (name, &value) in &self.plant.parameters {
            let Some(i) = names.iter().position(|n| n == name) else {
                return Err(ProblemError::UnknownParameter {
                    name: name.clone(),
                    available: names.clone(),
                });
            };
            values[i] = value;
        }
        let positive: &[&str] = match case {
            Case::MassSpring => &["m"],
            Case::FlexibleLink => &["c", "m", "L", "Jm", "n"],
        };
        for (name, &value) in names.iter().zip(&values) {
            if !value.is_finite() {
                return Err(ProblemError::InvalidParameter {
                    name: name.clone(),
                    value,
                    reason: "must be finite",
                });
            }
            if positive.contains(&name.as_str()) && value <= 0.0 {
                return Err(ProblemError::InvalidParameter {
                    name: name.clone(),
                    value,
                    reason: "must be positive",
                });
            }
        }
        Ok(values)
    }

    /// The file with every default made explicit: all parameter values, `initial`, `terminal`
    /// and the friction model of the flexible link. `solve --out` writes this, so that the
    /// problem solved can be read back exactly.
    pub fn completed(&self) -> Result<ProblemFile, ProblemError> {
        let mut full = self.clone();
        let values = self.parameter_values()?;
        full.plant.parameters = self.parameter_names().into_iter().zip(values).collect();
        if let Some(case) = self.plant.case {
            let (x0, xf) = case.boundary_states();
            let fixed = |x: Vec<f64>| {
                x.into_iter()
                    .map(|v| BoundarySpec(Boundary::Fixed(v)))
                    .collect::<Vec<_>>()
            };
            full.initial.get_or_insert_with(|| fixed(x0));
            full.terminal.get_or_insert_with(|| fixed(xf));
            if case == Case::FlexibleLink {
                full.plant
                    .friction
                    .get_or_insert_with(|| PlantFriction::Smoothed(FrictionSpec::default()));
            }
        }
        Ok(full)
    }

    fn builder<P: Plant>(&self, plant: P) -> ProblemBuilder<P> {
        let (x0, xf) = self
            .plant
            .case
            .map_or_else(Default::default, Case::boundary_states);
        let fixed = |x: Vec<f64>| x.into_iter().map(Boundary::Fixed).collect::<Vec<_>>();
        let unwrap = |b: &Vec<BoundarySpec>| b.iter().map(|s| s.0).collect::<Vec<_>>();
        let names: Vec<&str> = self.desensitize.iter().map(String::as_str).collect();
        ProblemBuilder::new(plant)
            .horizon(self.t0, self.tf)
            .initial(self.initial.as_ref().map_or_else(|| fixed(x0), unwrap))
            .terminal(self.terminal.as_ref().map_or_else(|| fixed(xf), unwrap))
            .desensitize(&names)
    }

    /// The plant given as equations, compiled, with its `desensitize` and boundary fields
    /// checked against it.
    pub fn expression_plant(&self) -> Result<ExprPlant, ExprError> {
        let plant = ExprPlant::new(&self.plant.equations()?, "plant")?;
        self.response_output()?;
        let declared = plant.parameter_names();
        for (i, name) in self.desensitize.iter().enumerate() {
            if !declared.contains(name) {
                return Err(ExprError::UndeclaredParameter {
                    field: format!("desensitize[{i}]"),
                    name: name.clone(),
                    declared,
                });
            }
        }
        if self.initial.is_none() {
            return Err(ExprError::MissingField { field: "initial" });
        }
        if self.terminal.is_none() {
            return Err(ExprError::MissingField { field: "terminal" });
        }
        Ok(plant)
    }

    /// The validated problem alone.
    pub fn problem(&self) -> Result<CaseProblem, Error> {
        if self.plant.case.is_none() && self.plant.exact_friction().is_some() {
            // Checks the plant and the task first, so that their errors come before this one.
            if let Err(e @ (Error::Problem(_) | Error::Equations(_))) = self.friction_problem() {
                return Err(e);
            }
            return Err(ExprError::NotApplicable {
                field: "plant.friction",
                reason: "a plant with exact friction is planned arc by arc (ProblemFile::friction_problem): `desens solve` plans it and `desens simulate` evaluates the plan on the event-driven plant; `sweep` does not take it",
            }
            .into());
        }
        let Some(case) = self.plant.case else {
            let plant = self.expression_plant()?;
            return Ok(CaseProblem::Equations(self.builder(plant).build()?));
        };
        self.plant.check_case_fields()?;
        let p = self.parameter_values()?;
        match case {
            Case::MassSpring => {
                if self.plant.friction.is_some() {
                    return Err(ProblemError::NotApplicable {
                        setting: "friction",
                        case: Case::MassSpring.name(),
                    }
                    .into());
                }
                let plant = MassSpring { k: p[0], m: p[1] };
                Ok(CaseProblem::MassSpring(self.builder(plant).build()?))
            }
            Case::FlexibleLink => {
                let model: FrictionModel =
                    self.plant.smoothed_friction().unwrap_or_default().into();
                let plant = WithFriction::new(FlexibleLink::from_parameters(&p)?, model)?;
                Ok(CaseProblem::FlexibleLink(self.builder(plant).build()?))
            }
        }
    }

    /// The validated solver of [`SolverSpec::method`].
    pub fn solver(&self) -> Result<Solver, Error> {
        Ok(match self.solver.method {
            SolverMethod::Shooting => {
                Solver::Shooting(MultipleShooting::new((&self.solver.shooting).into())?)
            }
            SolverMethod::Collocation => {
                Solver::Collocation(Collocation::new(self.solver.collocation.clone())?)
            }
        })
    }

    /// Validates everything and returns the problem, its solver and the robust-chain options.
    pub fn build(&self) -> Result<BuiltProblem, Error> {
        let problem = self.problem()?;
        let solver = self.solver()?;
        let robust = RobustOptions {
            continuation: (&self.solver.continuation).into(),
        };
        robust
            .continuation
            .validate()
            .map_err(|e| Error::Continuation(Box::new(e)))?;
        Ok(BuiltProblem {
            problem,
            solver,
            robust,
        })
    }

    /// Sets the number of shooting intervals and of initial collocation mesh intervals.
    pub fn set_intervals(&mut self, intervals: usize) {
        self.solver.shooting.nodes = Nodes::Uniform(intervals);
        self.solver.collocation.initial_mesh = InitialMesh::Uniform(intervals);
    }
}

/// Reads a solution saved with [`Solution::to_json`] and checks its knots: at least two, every
/// `y`, `y'`, `y''` of the same length `2N = 2n(1+q)`, every `u` of length `m`, finite values,
/// non-decreasing times from `t0` to `tf` ([`check_solution`]). Files over
/// [`DEFAULT_MAX_INPUT_BYTES`] are refused.
pub fn load_solution(path: &Path) -> Result<Solution, FileError> {
    load_solution_capped(path, DEFAULT_MAX_INPUT_BYTES)
}

/// Like [`load_solution`], refusing files larger than `max_bytes` ([`read_capped`]).
pub fn load_solution_capped(path: &Path, max_bytes: u64) -> Result<Solution, FileError> {
    let origin = path.display().to_string();
    solution_from_json(&read_capped(path, max_bytes)?, &origin)
}

/// Like [`load_solution`], from JSON text; `origin` names it in errors.
pub fn solution_from_json(text: &str, origin: &str) -> Result<Solution, FileError> {
    let solution: Solution = parse_json(text, origin)?;
    check_solution(&solution).map_err(|(knot, defect)| FileError::InvalidSolution {
        path: origin.to_string(),
        knot,
        defect,
    })?;
    Ok(solution)
}

/// The structural checks of [`load_solution`] ([`Solution::validate`]): `Err((knot, defect))`
/// for the first defect.
///
/// A saved plan must also *cover* the horizon it claims: its first knot at `t0` and its last
/// at `tf` (to 1e-9 of the horizon). A plan whose knots end at 2 but that claims `tf = 5`
/// would otherwise be evaluated by extrapolation.
pub fn check_solution(s: &Solution) -> Result<(), (usize, &'static str)> {
    s.validate().map_err(|d| (d.knot, d.defect))?;
    let slack = 1e-9 * (s.tf - s.t0);
    let (Some(first), Some(last)) = (s.knots.first(), s.knots.last()) else {
        return Err((0, "fewer than two knots"));
    };
    if (first.t - s.t0).abs() > slack {
        return Err((0, "the knots do not start at t0"));
    }
    if (last.t - s.tf).abs() > slack {
        return Err((s.knots.len() - 1, "the knots do not end at tf"));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_case_round_trips_through_its_file() {
        for case in Case::ALL {
            let file = ProblemFile::for_case(case);
            let back = ProblemFile::from_json(&file.to_json(), "test").expect("parses");
            assert_eq!(back, file);
            let built = back.build().expect("valid");
            assert_eq!(built.problem.case(), Some(case));
        }
    }

    #[test]
    fn boundary_conditions_are_numbers_or_free() {
        let text = r#"{"plant": {"case": "mass-spring"}, "tf": 2, "terminal": [0, "free"]}"#;
        let file = ProblemFile::from_json(text, "t").expect("parses");
        assert_eq!(
            file.terminal,
            Some(vec![
                BoundarySpec(Boundary::Fixed(0.0)),
                BoundarySpec(Boundary::Free)
            ])
        );
        let bad = r#"{"plant": {"case": "mass-spring"}, "tf": 2, "terminal": [0, "loose"]}"#;
        let err = ProblemFile::from_json(bad, "t").expect_err("invalid");
        assert!(err.to_string().contains("terminal[1]"), "{err}");
    }
}
