//! Plants given as equations: a small expression language, parsed once and evaluated over any
//! AD [`crate::plant::Scalar`], so an [`ExprPlant`] gets its sensitivities, Hamiltonian, `u*`,
//! costates and Jacobians by AD exactly as a plant written in Rust.
//!
//! # The language
//!
//! Numbers (`2`, `0.5`, `1e-3`), the names of the states, controls and parameters, the time `t`
//! and the constant `pi`; `+ - * / ^` (with `^` right-associative and above unary minus:
//! `-x^2 = -(x^2)`), unary minus, parentheses, and the functions
//! `sin cos tan exp log sqrt abs tanh sinh cosh atan` (one argument), `atan2(y, x)`,
//! `min(a, b)`, `max(a, b)`, `pow(a, b)` and `sign(a)` (`log` is the natural logarithm; `sign` is
//! `-1, 0, 1` with zero derivative; `min`, `max` and `abs` take the derivative of the branch
//! taken). Nothing is ever executed: the text is only parsed ([`parse()`]).
//!
//! # How it is evaluated
//!
//! 1. **Parse** ([`mod@parse`]): a recursive-descent parser turns the text into a tree, resolving
//!    every name to a state, control, parameter or `t` and checking every function's argument
//!    count; errors carry the byte offset of the offending token.
//! 2. **Fold** constants: a subtree without variables becomes a number (`g/l` stays symbolic
//!    in the dynamics because parameters are variables there; in the costs, whose
//!    [`crate::plant::Plant`] signature has no parameters, parameters are the file's numbers and
//!    fold away).
//! 3. **Analyse**: the polynomial degree of each expression in the controls is found
//!    structurally (`None` for anything non-polynomial in `u`, such as `sin(u)` or `u/u`), which
//!    sets [`crate::plant::Plant::control_affine`] (every dynamics of degree ≤ 1) and
//!    [`crate::plant::Plant::cost_quadratic_in_control`] (running cost of degree ≤ 2), so the
//!    one-Newton-step `u*` path is used for plants like the pendulum, as for a Rust plant.
//! 4. **Compile** ([`Tape`]): the `n` dynamics together, and each cost on its own, become one
//!    flat program over a register file and an accumulator: common subexpressions shared (also
//!    across the dynamics), constants carried in the instructions that use them, integer powers
//!    up to 8 written as products (bitwise the `f64::powi` value), operands taken from the
//!    previous instruction's result without a trip through memory, registers reused after a
//!    value's last use. Evaluation copies the inputs into an array of registers on the call
//!    stack and runs the instructions in one loop, without recursion or allocation (see
//!    [`tape`] for the details).
//! 5. **Compile to closures** (`closure.rs`), for `f64`, `Dual<f64>` to `Dual<Dual<Dual<f64>>>`
//!    and the one- and two-slot vector duals of the field passes, on each type's first use:
//!    each operation a closure calling its operands' closures, the names read where they are
//!    used, with no interpreter loop, register file or input copy. The closures compute the
//!    tape's values bitwise; every other scalar type, and trees whose subexpressions are shared
//!    much (which the closures would recompute), run on the tape.
//!
//! Measured (`benches/expression_plant.rs`, test case I written both ways, median of criterion
//! runs on the shared 2-core machine): see `docs/problem-files.md` for the numbers.
//!
//! # Limits
//!
//! * Expressions nest at most [`parse::MAX_NESTING`] levels; deeper ones are rejected with
//!   [`ExprErrorKind::TooDeep`]. A plant whose program keeps more than 256 values live at once
//!   (more than 256 inputs and outputs) evaluates on a heap buffer allocated per call (correct,
//!   a little slower); every smaller one on the call stack.
//! * The costs see the parameters as constants (the `Plant` trait's `L(t, x, u)` and `φ(x)`
//!   take no parameters), so a desensitized parameter should not appear in a cost: its
//!   sensitivity would not reach it. The dynamics see the parameters as variables, so
//!   perturbed simulations and sweeps use the perturbed values.
//! * `terminal_cost` is a function of the states only (no `t`, no controls).

mod closure;
pub(crate) mod compile;
pub mod parse;
mod plant;
pub mod tape;

pub use parse::{BinOp, Node, parse};
pub use plant::{Equations, ExprPlant, linear_output};
pub use tape::{MAX_REGISTERS, Tape};

use std::fmt;

/// What a name in an expression stands for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Var {
    /// State `x[i]`.
    State(usize),
    /// Control `u[i]`.
    Control(usize),
    /// Parameter `p[i]`.
    Param(usize),
    /// The time `t`.
    Time,
    /// The friction force `F` of a plant with exact friction ([`crate::friction::ExprFrictionPlant`]).
    Friction,
}

/// The functions of the language.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[allow(missing_docs)]
pub enum Func {
    Sin,
    Cos,
    Tan,
    Exp,
    Log,
    Sqrt,
    Abs,
    Tanh,
    Sinh,
    Cosh,
    Atan,
    Atan2,
    Min,
    Max,
    Pow,
    Sign,
}

impl Func {
    /// Every function.
    pub const ALL: [Func; 16] = [
        Func::Sin,
        Func::Cos,
        Func::Tan,
        Func::Exp,
        Func::Log,
        Func::Sqrt,
        Func::Abs,
        Func::Tanh,
        Func::Sinh,
        Func::Cosh,
        Func::Atan,
        Func::Atan2,
        Func::Min,
        Func::Max,
        Func::Pow,
        Func::Sign,
    ];

    /// The name in expressions.
    pub fn name(self) -> &'static str {
        match self {
            Func::Sin => "sin",
            Func::Cos => "cos",
            Func::Tan => "tan",
            Func::Exp => "exp",
            Func::Log => "log",
            Func::Sqrt => "sqrt",
            Func::Abs => "abs",
            Func::Tanh => "tanh",
            Func::Sinh => "sinh",
            Func::Cosh => "cosh",
            Func::Atan => "atan",
            Func::Atan2 => "atan2",
            Func::Min => "min",
            Func::Max => "max",
            Func::Pow => "pow",
            Func::Sign => "sign",
        }
    }

    /// The function called `name`, if any.
    pub fn from_name(name: &str) -> Option<Func> {
        Func::ALL.into_iter().find(|f| f.name() == name)
    }

    /// Number of arguments.
    pub fn arity(self) -> usize {
        match self {
            Func::Atan2 | Func::Min | Func::Max | Func::Pow => 2,
            _ => 1,
        }
    }
}

/// Words that cannot name a state, control or parameter: `t`, `pi` and the function names.
pub fn is_reserved(name: &str) -> bool {
    name == "t" || name == "pi" || Func::from_name(name).is_some()
}

/// Whether `name` is an identifier of the language: `(letter | _)(letter | digit | _)*`, ASCII.
pub fn is_identifier(name: &str) -> bool {
    let mut chars = name.chars();
    matches!(chars.next(), Some(c) if c.is_ascii_alphabetic() || c == '_')
        && chars.all(|c| c.is_ascii_alphanumeric() || c == '_')
}

/// Why an expression is invalid (the cause inside [`ExprError::Expression`]).
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ExprErrorKind {
    /// The expression is empty.
    #[error("empty expression")]
    Empty,
    /// The text ended where an operand was expected.
    #[error("unexpected end of the expression, expected an operand")]
    UnexpectedEnd,
    /// A character that cannot start or continue the expression here.
    #[error("unexpected {}", describe(*.0))]
    Unexpected(Option<char>),
    /// A parenthesis is not closed.
    #[error("the parenthesis at byte {open} is not closed (found {})", describe(*found))]
    Unclosed {
        /// Byte offset of the opening parenthesis.
        open: usize,
        /// What was found instead of `)`.
        found: Option<char>,
    },
    /// A malformed or out-of-range number.
    #[error("malformed or out-of-range number")]
    BadNumber,
    /// A name that is not a state, control, parameter or `t`.
    #[error("unknown name {name:?}; available: {}", available.join(", "))]
    UnknownName {
        /// The name.
        name: String,
        /// The names the expression may use.
        available: Vec<String>,
    },
    /// A name that exists but may not appear in this expression.
    #[error("{name:?} cannot appear here: {reason}")]
    NotAvailable {
        /// The name.
        name: String,
        /// Why.
        reason: &'static str,
    },
    /// A call of an unknown function.
    #[error("unknown function {name:?}; the functions are {}", function_list())]
    UnknownFunction {
        /// The name.
        name: String,
    },
    /// A function name used without an argument list.
    #[error("{name:?} is a function: call it as {name}(…)")]
    FunctionWithoutCall {
        /// The name.
        name: String,
    },
    /// A function called with the wrong number of arguments.
    #[error("{function} takes {expected} argument(s), found {found}")]
    WrongArity {
        /// The function.
        function: String,
        /// Its arity.
        expected: usize,
        /// Arguments given.
        found: usize,
    },
    /// An output that is not a linear combination of the states.
    #[error(
        "not a linear combination of the states (c1*x1 + c2*x2 + …, constant coefficients, no constant term)"
    )]
    NotLinear,
    /// The expression nests too deeply.
    #[error("the expression nests too deeply (limit {limit})")]
    TooDeep {
        /// The limit exceeded.
        limit: usize,
    },
    /// The equations need more registers than an evaluation program can address.
    #[error("the equations are too large to compile (more than {limit} live values)")]
    TooLarge {
        /// The limit exceeded.
        limit: usize,
    },
}

fn describe(c: Option<char>) -> String {
    match c {
        Some(c) => format!("{c:?}"),
        None => "the end".to_string(),
    }
}

fn function_list() -> String {
    Func::ALL.map(Func::name).join(" ")
}

/// Invalid plant equations. Every variant names the field of the problem file.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ExprError {
    /// An expression that does not parse or names something unknown.
    #[error("{field}: {expression:?}: at column {column} (byte {offset}): {cause}")]
    Expression {
        /// The field, e.g. `plant.dynamics[1]`.
        field: String,
        /// The expression's text.
        expression: String,
        /// Byte offset of the offending token.
        offset: usize,
        /// 1-based character column of the offending token.
        column: usize,
        /// What is wrong.
        cause: ExprErrorKind,
    },
    /// `dynamics` does not have one expression per state.
    #[error("{field}: expected {expected} expressions (one per state), found {found}")]
    WrongNumberOfDynamics {
        /// The field (`plant.dynamics`).
        field: String,
        /// Number of states.
        expected: usize,
        /// Number of expressions.
        found: usize,
    },
    /// A name declared twice (among states, controls and parameters).
    #[error("{field}: {name:?} is already declared as {first}")]
    DuplicateName {
        /// Where the second declaration is.
        field: String,
        /// The name.
        name: String,
        /// Where it was first declared.
        first: String,
    },
    /// A reserved word (`t`, `pi`, a function name) used as a name.
    #[error("{field}: {name:?} is reserved (t, pi and the function names cannot name a variable)")]
    ReservedName {
        /// The field.
        field: String,
        /// The name.
        name: String,
    },
    /// A name that is not an identifier.
    #[error(
        "{field}: {name:?} is not a valid name (letters, digits and _, not starting with a digit)"
    )]
    InvalidName {
        /// The field.
        field: String,
        /// The name.
        name: String,
    },
    /// A parameter with a non-finite value.
    #[error("{field}: the value {value} is not finite")]
    NonFiniteParameter {
        /// The field.
        field: String,
        /// The value.
        value: f64,
    },
    /// A desensitized parameter that the plant does not declare.
    #[error("{field}: {name:?} is not a declared parameter; declared: {}", declared.join(", "))]
    UndeclaredParameter {
        /// The field, e.g. `desensitize[0]`.
        field: String,
        /// The name.
        name: String,
        /// The declared parameters.
        declared: Vec<String>,
    },
    /// A friction block that does not fit the equations (see [`crate::friction::ExprFrictionPlant`]).
    #[error("{field}: {reason}")]
    Friction {
        /// The field, e.g. `plant.friction.stiction`.
        field: String,
        /// What is wrong.
        reason: String,
    },
    /// A field that an equation plant needs is missing.
    #[error("{field}: required for a plant given as equations")]
    MissingField {
        /// The field.
        field: &'static str,
    },
    /// A field that does not apply to how the plant is given.
    #[error("{field}: {reason}")]
    NotApplicable {
        /// The field.
        field: &'static str,
        /// Why it does not apply.
        reason: &'static str,
    },
}

impl ExprError {
    /// An [`ExprError::Expression`] for `cause` at byte `offset` of `expression`.
    pub fn at(field: &str, expression: &str, offset: usize, cause: ExprErrorKind) -> Self {
        let column = expression
            .get(..offset.min(expression.len()))
            .map_or(offset, |s| s.chars().count())
            + 1;
        ExprError::Expression {
            field: field.to_string(),
            expression: expression.to_string(),
            offset,
            column,
            cause,
        }
    }
}

impl fmt::Display for Var {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Var::State(i) => write!(f, "x[{i}]"),
            Var::Control(i) => write!(f, "u[{i}]"),
            Var::Param(i) => write!(f, "p[{i}]"),
            Var::Time => f.write_str("t"),
            Var::Friction => f.write_str("F"),
        }
    }
}

/// The names the expression tests resolve: `x`, `y` (states 0 and 1), `z` (state 5, outside a
/// two-state slice), `u` (control 0), `k` (parameter 0), `t` and the friction force `F`.
#[cfg(test)]
pub(crate) fn test_names(name: &str) -> Result<Var, ExprErrorKind> {
    match name {
        "x" => Ok(Var::State(0)),
        "y" => Ok(Var::State(1)),
        "z" => Ok(Var::State(5)),
        "u" => Ok(Var::Control(0)),
        "k" => Ok(Var::Param(0)),
        "t" => Ok(Var::Time),
        "F" => Ok(Var::Friction),
        _ => Err(ExprErrorKind::UnknownName {
            name: name.into(),
            available: vec![],
        }),
    }
}
