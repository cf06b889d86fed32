//! [`ExprPlant`]: a [`Plant`] compiled from [`Equations`].

use super::closure::Compiled;
use super::compile::{control_degree, fold};
use super::parse::{Node, parse};
use super::tape::{Env, Layout, Tape};
use super::{ExprError, ExprErrorKind, Var, is_identifier, is_reserved};
use crate::plant::{Plant, Scalar};

/// A plant as text: names, nominal parameter values and one expression per state.
#[derive(Clone, Debug, PartialEq)]
pub struct Equations {
    /// State names, in the order of the state vector.
    pub states: Vec<String>,
    /// Control names.
    pub controls: Vec<String>,
    /// Parameter names and nominal values, in the order of the parameter vector.
    pub parameters: Vec<(String, f64)>,
    /// `x_i' = f_i(t, x, u, p)`, one per state.
    pub dynamics: Vec<String>,
    /// `L(t, x, u)` (parameters enter as their values).
    pub running_cost: String,
    /// `φ(x(tf))` (states and parameter values only), zero when absent.
    pub terminal_cost: Option<String>,
}

/// A plant compiled from [`Equations`]: every expression parsed once and folded, the `n`
/// dynamics compiled together to one register program ([`Tape`], common subexpressions shared
/// across them) and each cost to its own, evaluated over any AD scalar without allocating.
///
/// ```
/// use desens::expr::{Equations, ExprPlant};
/// use desens::plant::Plant;
///
/// let pendulum = ExprPlant::new(&Equations {
///     states: vec!["th".into(), "w".into()],
///     controls: vec!["u".into()],
///     parameters: vec![("g".into(), 9.81), ("l".into(), 1.0), ("b".into(), 0.1)],
///     dynamics: vec!["w".into(), "-(g/l)*sin(th) - b*w + u".into()],
///     running_cost: "0.5*u^2".into(),
///     terminal_cost: None,
/// }, "plant")?;
/// assert!(pendulum.control_affine() && pendulum.cost_quadratic_in_control());
/// let mut dx = [0.0; 2];
/// pendulum.dynamics(0.0, &[0.5, 0.0], &[1.0], &[9.81, 1.0, 0.1], &mut dx);
/// assert!((dx[1] - (1.0 - 9.81 * 0.5_f64.sin())).abs() < 1e-15);
/// # Ok::<(), desens::expr::ExprError>(())
/// ```
#[derive(Clone, Debug, PartialEq)]
pub struct ExprPlant {
    equations: Equations,
    /// Each function as a tape and, for the common scalar types, as closures
    /// ([`super::closure`]), the evaluator used where they exist.
    dynamics: Compiled,
    trees: Vec<Node>,
    running_cost: Compiled,
    terminal_cost: Option<Compiled>,
    control_affine: bool,
    cost_quadratic: bool,
}

/// Where an expression is and which names it may use.
#[derive(Clone, Copy, PartialEq)]
enum Site {
    Dynamics,
    RunningCost,
    TerminalCost,
}

impl ExprPlant {
    /// Checks the names and compiles every expression. `prefix` names the plant's field in
    /// errors (`"plant"` gives `plant.dynamics[1]`).
    pub fn new(equations: &Equations, prefix: &str) -> Result<Self, ExprError> {
        Self::compile(equations, prefix, None)
    }

    /// [`Self::new`], with `force` (a plant with exact friction) the name of the friction force:
    /// it may appear in the dynamics only, and `t` may not appear at all (the planner's arcs run
    /// on scaled time from 0).
    pub(crate) fn compile(
        equations: &Equations,
        prefix: &str,
        force: Option<&str>,
    ) -> Result<Self, ExprError> {
        check_names(equations, prefix)?;
        if equations.dynamics.len() != equations.states.len() {
            return Err(ExprError::WrongNumberOfDynamics {
                field: format!("{prefix}.dynamics"),
                expected: equations.states.len(),
                found: equations.dynamics.len(),
            });
        }
        let compile = |site: Site, field: String, text: &str| {
            let node = parse(text, &|name| resolve(equations, site, force, name))
                .map_err(|(offset, cause)| ExprError::at(&field, text, offset, cause))?;
            let node = match site {
                Site::Dynamics => node,
                // The costs take no parameters: substitute their values before folding.
                Site::RunningCost | Site::TerminalCost => substitute(node, equations),
            };
            let node = fold(node);
            let degree = control_degree(&node);
            Ok::<_, ExprError>((node, degree))
        };
        let tape = |field: String, text: &str, trees: &[&Node], layout: Layout| {
            let tape = Tape::compile(trees, layout)
                .map_err(|cause| ExprError::at(&field, text, 0, cause))?;
            Ok::<_, ExprError>(Compiled::new(tape, trees))
        };
        let (states, controls) = (equations.states.len(), equations.controls.len());
        let layout = |controls, parameters| Layout {
            states,
            controls,
            parameters,
        };
        let mut trees = Vec::with_capacity(equations.states.len());
        let mut control_affine = true;
        for (i, text) in equations.dynamics.iter().enumerate() {
            let (tree, degree) = compile(Site::Dynamics, format!("{prefix}.dynamics[{i}]"), text)?;
            control_affine &= degree.is_some_and(|d| d <= 1);
            trees.push(tree);
        }
        let dynamics = tape(
            format!("{prefix}.dynamics"),
            &equations.dynamics.join(", "),
            &trees.iter().collect::<Vec<_>>(),
            layout(controls, equations.parameters.len()),
        )?;
        let field = format!("{prefix}.running_cost");
        let (cost, degree) = compile(Site::RunningCost, field.clone(), &equations.running_cost)?;
        let running_cost = tape(
            field,
            &equations.running_cost,
            &[&cost],
            layout(controls, 0),
        )?;
        let terminal_cost = match &equations.terminal_cost {
            Some(text) => {
                let field = format!("{prefix}.terminal_cost");
                let (tree, _) = compile(Site::TerminalCost, field.clone(), text)?;
                Some(tape(field, text, &[&tree], layout(0, 0))?)
            }
            None => None,
        };
        Ok(Self {
            equations: equations.clone(),
            dynamics,
            trees,
            running_cost,
            terminal_cost,
            control_affine,
            cost_quadratic: degree.is_some_and(|d| d <= 2),
        })
    }

    /// The equations the plant was compiled from.
    pub fn equations(&self) -> &Equations {
        &self.equations
    }

    /// The compiled dynamics: one program with one output per state.
    pub fn tape(&self) -> &Tape {
        &self.dynamics.tape
    }

    /// The dynamics with the friction force `force` (read by the programs of a plant compiled
    /// with a friction force, ignored by the others).
    pub(crate) fn dynamics_with_force<T: Scalar>(
        &self,
        t: f64,
        x: &[T],
        u: &[T],
        p: &[T],
        force: T,
        dx: &mut [T],
    ) {
        let env = Env {
            t,
            x,
            u,
            p,
            f: force,
        };
        self.dynamics.eval(&env, dx);
    }

    /// The folded trees of the dynamics (kept for the analyses of [`crate::friction::ExprFrictionPlant`]).
    pub(crate) fn trees(&self) -> &[Node] {
        &self.trees
    }
}

fn check_names(eq: &Equations, prefix: &str) -> Result<(), ExprError> {
    let mut seen: Vec<(&str, String)> = Vec::new();
    let groups = [
        ("states", eq.states.iter().collect::<Vec<_>>()),
        ("controls", eq.controls.iter().collect()),
        ("parameters", eq.parameters.iter().map(|(n, _)| n).collect()),
    ];
    for (group, names) in groups {
        for (i, name) in names.into_iter().enumerate() {
            let field = if group == "parameters" {
                format!("{prefix}.parameters.{name}")
            } else {
                format!("{prefix}.{group}[{i}]")
            };
            if !is_identifier(name) {
                return Err(ExprError::InvalidName {
                    field,
                    name: name.clone(),
                });
            }
            if is_reserved(name) {
                return Err(ExprError::ReservedName {
                    field,
                    name: name.clone(),
                });
            }
            if let Some((_, first)) = seen.iter().find(|(n, _)| *n == name.as_str()) {
                return Err(ExprError::DuplicateName {
                    field,
                    name: name.clone(),
                    first: first.clone(),
                });
            }
            seen.push((name.as_str(), field));
        }
    }
    for (name, value) in &eq.parameters {
        if !value.is_finite() {
            return Err(ExprError::NonFiniteParameter {
                field: format!("{prefix}.parameters.{name}"),
                value: *value,
            });
        }
    }
    Ok(())
}

fn resolve(
    eq: &Equations,
    site: Site,
    force: Option<&str>,
    name: &str,
) -> Result<Var, ExprErrorKind> {
    if force == Some(name) {
        return match site {
            Site::Dynamics => Ok(Var::Friction),
            Site::RunningCost | Site::TerminalCost => Err(ExprErrorKind::NotAvailable {
                name: name.to_string(),
                reason: "the friction force may appear in the dynamics only",
            }),
        };
    }
    if force.is_some() && name == "t" && site != Site::TerminalCost {
        return Err(ExprErrorKind::NotAvailable {
            name: name.to_string(),
            reason: "a plant with exact friction is time-invariant (its arcs are planned on scaled time)",
        });
    }
    let var = if name == "t" {
        Some(Var::Time)
    } else if let Some(i) = eq.states.iter().position(|n| n == name) {
        Some(Var::State(i))
    } else if let Some(i) = eq.controls.iter().position(|n| n == name) {
        Some(Var::Control(i))
    } else {
        eq.parameters
            .iter()
            .position(|(n, _)| n == name)
            .map(Var::Param)
    };
    match (var, site) {
        (Some(Var::Time), Site::TerminalCost) => Err(ExprErrorKind::NotAvailable {
            name: name.to_string(),
            reason: "the terminal cost is a function of the states at tf only",
        }),
        (Some(Var::Control(_)), Site::TerminalCost) => Err(ExprErrorKind::NotAvailable {
            name: name.to_string(),
            reason: "the terminal cost is a function of the states at tf only",
        }),
        (Some(v), _) => Ok(v),
        (None, _) => {
            let mut available: Vec<String> = eq.states.clone();
            if site != Site::TerminalCost {
                available.extend(eq.controls.iter().cloned());
            }
            available.extend(eq.parameters.iter().map(|(n, _)| n.clone()));
            if site == Site::Dynamics {
                available.extend(force.map(String::from));
            }
            if site != Site::TerminalCost && force.is_none() {
                available.push("t".into());
            }
            available.push("pi".into());
            Err(ExprErrorKind::UnknownName {
                name: name.to_string(),
                available,
            })
        }
    }
}

/// Replaces every parameter by its value.
fn substitute(node: super::Node, eq: &Equations) -> super::Node {
    use super::Node;
    match node {
        Node::Var(Var::Param(i)) => Node::Num(eq.parameters.get(i).map_or(f64::NAN, |p| p.1)),
        Node::Num(_) | Node::Var(_) => node,
        Node::Neg(a) => Node::Neg(Box::new(substitute(*a, eq))),
        Node::Bin(op, a, b) => Node::Bin(
            op,
            Box::new(substitute(*a, eq)),
            Box::new(substitute(*b, eq)),
        ),
        Node::Call(f, args) => Node::Call(f, args.into_iter().map(|a| substitute(a, eq)).collect()),
    }
}

impl Plant for ExprPlant {
    fn state_names(&self) -> Vec<String> {
        self.equations.states.clone()
    }
    fn control_names(&self) -> Vec<String> {
        self.equations.controls.clone()
    }
    fn parameter_names(&self) -> Vec<String> {
        self.equations
            .parameters
            .iter()
            .map(|(n, _)| n.clone())
            .collect()
    }
    fn nominal_parameters(&self) -> Vec<f64> {
        self.equations.parameters.iter().map(|p| p.1).collect()
    }
    fn dynamics<T: Scalar>(&self, t: f64, x: &[T], u: &[T], p: &[T], dx: &mut [T]) {
        self.dynamics_with_force(t, x, u, p, T::from(0.0), dx);
    }
    fn running_cost<T: Scalar>(&self, t: f64, x: &[T], u: &[T]) -> T {
        self.running_cost.eval_one(&Env {
            t,
            x,
            u,
            p: &[],
            f: T::from(0.0),
        })
    }
    fn terminal_cost<T: Scalar>(&self, x: &[T]) -> T {
        match &self.terminal_cost {
            Some(program) => program.eval_one(&Env {
                t: 0.0,
                x,
                u: &[],
                p: &[],
                f: T::from(0.0),
            }),
            None => T::from(0.0),
        }
    }
    fn control_affine(&self) -> bool {
        self.control_affine
    }
    fn cost_quadratic_in_control(&self) -> bool {
        self.cost_quadratic
    }
    fn states(&self) -> usize {
        self.equations.states.len()
    }
    fn controls(&self) -> usize {
        self.equations.controls.len()
    }
    fn parameters(&self) -> usize {
        self.equations.parameters.len()
    }
}

/// The weights `c` of an output `y = cᵀ x` written as an expression of the states, e.g.
/// `"x_c - x_p"` or `"0.5*(q1 + q2)"`: a linear combination with constant coefficients (no
/// controls, parameters, `t` or constant term). `field` names it in errors.
pub fn linear_output(text: &str, states: &[String], field: &str) -> Result<Vec<f64>, ExprError> {
    let resolve = |name: &str| match states.iter().position(|s| s == name) {
        Some(i) => Ok(Var::State(i)),
        None => Err(ExprErrorKind::UnknownName {
            name: name.to_string(),
            available: states.iter().cloned().chain(["pi".to_string()]).collect(),
        }),
    };
    let node =
        fold(parse(text, &resolve).map_err(|(o, cause)| ExprError::at(field, text, o, cause))?);
    if super::compile::degree(&node, &|_| true).is_none_or(|d| d > 1) {
        return Err(ExprError::at(field, text, 0, ExprErrorKind::NotLinear));
    }
    let n = states.len();
    let layout = Layout {
        states: n,
        controls: 0,
        parameters: 0,
    };
    let program =
        Tape::compile(&[&node], layout).map_err(|cause| ExprError::at(field, text, 0, cause))?;
    let at = |x: &[f64]| {
        program.eval_one(&Env {
            t: 0.0,
            x,
            u: &[],
            p: &[],
            f: 0.0,
        })
    };
    let mut x = vec![0.0; n];
    let offset = at(&x);
    if offset != 0.0 {
        return Err(ExprError::at(field, text, 0, ExprErrorKind::NotLinear));
    }
    let mut weights = Vec::with_capacity(n);
    for i in 0..n {
        x[i] = 1.0;
        weights.push(at(&x));
        x[i] = 0.0;
    }
    if weights.iter().any(|w| !w.is_finite()) {
        return Err(ExprError::at(field, text, 0, ExprErrorKind::NotLinear));
    }
    Ok(weights)
}
