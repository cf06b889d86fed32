//! The second evaluator of plant equations: each folded tree compiled to a tree of closures,
//! one per operation, for the scalar types the solvers evaluate most often.
//!
//! # Why two evaluators
//!
//! The register program of [`super::tape`] is general: any scalar, common subexpressions
//! shared across the `n` dynamics. Its cost is the interpreter's: one dispatch, one store and
//! one loop step per instruction, and the inputs copied into the register file on every call.
//! For the small expressions of a typical plant that overhead is most of the work; at `f64`
//! and `Dual<f64>` it made an equation plant 4–6× slower per evaluation than the same plant
//! written in Rust.
//!
//! *Closure compilation* removes the interpreter: every operation becomes a closure that calls
//! its operands' closures and returns its value in registers. There is no register file, no
//! copy of the inputs (a leaf reads `x[i]`, `u[i]` or `p[i]` where it is used) and no dispatch
//! table. An operand that is a name is read inside its parent's closure, by code of its own
//! kind (a state, a control, a parameter); an operation of two names, one of them negated,
//! squared or cubed (`-k*q`, `k*q^3`), is one closure, and so are two operations of a subtree
//! and two names (`(… + u)/m`); an output that is a name is copied. So `(-k*q - k*q^3 + u)/m`
//! is four calls and `v` none. The price is that a subexpression used twice is
//! computed twice, so [`Fast::new`] only takes trees with little sharing (the tape stays the
//! evaluator of the others), and the closures are built per scalar type, on first use, for
//! the types in [`Fast::program`]: `f64`, the nested duals `Dual<f64>` to
//! `Dual<Dual<Dual<f64>>>`, and the vector duals of one and two slots of the field passes.
//!
//! # Same values
//!
//! The closures compute every value by the same floating-point operations as the tape
//! (bitwise the same results, checked by the tests below): a constant operand is applied as
//! `a + c`, `a·c`, `a/c`, `c − a`, `c/a` (with `a − c` as `a + (−c)`); integer powers `|n| ≤ 64`
//! with `|n| ≤ 8` by the products of `powi`'s binary exponentiation, the others by `powi`; other
//! constant exponents by `powf`; the functions by the same routines
//! ([`super::compile::unary`], [`super::compile::binary`], [`super::compile::power`]). Sums and
//! products of two operands commute bitwise, so the tape's canonical operand order does not
//! matter.

use std::any::{Any, TypeId};
use std::sync::{Arc, OnceLock};

use nalgebra::Const;
use num_dual::{Dual, DualVec};

use super::compile::{WithConstant, binary, binary_power, power, unary, with_constant};
use super::parse::{BinOp, Node};
use super::tape::{EXPANDED_POWER, Env, Tape};
use super::{Func, Var};
use crate::plant::Scalar;

/// One compiled operation.
type Closure<T> = Box<dyn Fn(&Env<'_, T>) -> T + Send + Sync>;

/// Largest tree (operations) compiled to closures; larger ones stay on the tape.
const MAX_OPERATIONS: usize = 512;
/// Deepest tree compiled to closures (each level is a nested call).
const MAX_DEPTH: usize = 64;

/// A name read where it is used.
#[derive(Clone, Copy, Debug)]
enum Leaf {
    X(usize),
    U(usize),
    P(usize),
    T,
    F,
}

impl Leaf {
    fn of(node: &Node) -> Option<Leaf> {
        match node {
            Node::Var(Var::State(i)) => Some(Leaf::X(*i)),
            Node::Var(Var::Control(i)) => Some(Leaf::U(*i)),
            Node::Var(Var::Param(i)) => Some(Leaf::P(*i)),
            Node::Var(Var::Time) => Some(Leaf::T),
            Node::Var(Var::Friction) => Some(Leaf::F),
            _ => None,
        }
    }

    /// The value (NaN for an index outside its slice, as on the tape).
    #[inline(always)]
    fn read<T: Scalar>(self, e: &Env<'_, T>) -> T {
        let nan = || T::from(f64::NAN);
        match self {
            Leaf::X(i) => e.x.get(i).copied().unwrap_or_else(nan),
            Leaf::U(i) => e.u.get(i).copied().unwrap_or_else(nan),
            Leaf::P(i) => e.p.get(i).copied().unwrap_or_else(nan),
            Leaf::T => T::from(e.t),
            Leaf::F => e.f,
        }
    }
}

/// `a^n`, `2 ≤ |n| ≤ 8`, by the products of compiler-rt's `__powidf2` (the tape's expansion).
#[inline(always)]
fn product_power<T: Scalar>(a: T, n: i32) -> T {
    let r = binary_power(a, n.unsigned_abs(), |x, y| x * y);
    if n < 0 { T::from(1.0) / r } else { r }
}

/// A closure of one operand `a`: `body(a, env)`, with `a` read in place when it is a name.
fn unary_op<T: Scalar>(
    a: &Node,
    body: impl Fn(T) -> T + Copy + Send + Sync + 'static,
) -> Closure<T> {
    match Leaf::of(a) {
        Some(Leaf::X(i)) => Box::new(move |e| body(Leaf::X(i).read(e))),
        Some(Leaf::U(i)) => Box::new(move |e| body(Leaf::U(i).read(e))),
        Some(Leaf::P(i)) => Box::new(move |e| body(Leaf::P(i).read(e))),
        Some(l) => Box::new(move |e| body(l.read(e))),
        None => {
            let fa = build(a);
            Box::new(move |e| body(fa(e)))
        }
    }
}

/// Which operand of a pair of names is squared or cubed.
#[derive(Clone, Copy, Debug)]
enum Power {
    Left(i32),
    Right(i32),
}

/// `(a, b)` as two names, one of them raised to the power 2 or 3.
fn power_pair(a: &Node, b: &Node) -> Option<(Leaf, Power, Leaf)> {
    let power = |n: &Node| match n {
        Node::Bin(BinOp::Pow, x, e) => match **e {
            Node::Num(k) if k == 2.0 || k == 3.0 => Leaf::of(x).map(|l| (l, k as i32)),
            _ => None,
        },
        _ => None,
    };
    match (power(a), Leaf::of(b), Leaf::of(a), power(b)) {
        (Some((la, k)), Some(lb), _, _) => Some((la, Power::Left(k), lb)),
        (_, _, Some(la), Some((lb, k))) => Some((la, Power::Right(k), lb)),
        _ => None,
    }
}

/// The closure of two names: one closure kind per pair of states, controls and parameters.
fn pair<T: Scalar>(
    la: Leaf,
    lb: Leaf,
    body: impl Fn(T, T) -> T + Copy + Send + Sync + 'static,
) -> Closure<T> {
    macro_rules! pairs {
        ($($A:ident $B:ident),*) => {
            match (la, lb) {
                $((Leaf::$A(i), Leaf::$B(j)) => Box::new(move |e| {
                    body(Leaf::$A(i).read(e), Leaf::$B(j).read(e))
                }),)*
                (la, lb) => Box::new(move |e| body(la.read(e), lb.read(e))),
            }
        };
    }
    pairs!(X X, X U, X P, U X, U U, U P, P X, P U, P P)
}

/// A closure of two operands, each read in place when it is a name (a state, control or
/// parameter next to an operation is read by code of its own kind, without a test).
fn binary_op<T: Scalar>(
    a: &Node,
    b: &Node,
    body: impl Fn(T, T) -> T + Copy + Send + Sync + 'static,
) -> Closure<T> {
    // A name next to a negated name, a square or a cube of a name (`-k*q`, `k*q^3`): the
    // negation or the power inside the pair's closure (the same operations as their own
    // closures would do).
    let cube = |a: T| a * (a * a);
    match (a, b) {
        (Node::Neg(a), b) => {
            if let (Some(la), Some(lb)) = (Leaf::of(a), Leaf::of(b)) {
                return pair(la, lb, move |x: T, y: T| body(-x, y));
            }
        }
        (a, Node::Neg(b)) => {
            if let (Some(la), Some(lb)) = (Leaf::of(a), Leaf::of(b)) {
                return pair(la, lb, move |x: T, y: T| body(x, -y));
            }
        }
        _ => {}
    }
    if let Some((la, power, lb)) = power_pair(a, b) {
        return match power {
            Power::Left(2) => pair(la, lb, move |x: T, y: T| body(x * x, y)),
            Power::Left(_) => pair(la, lb, move |x: T, y: T| body(cube(x), y)),
            Power::Right(2) => pair(la, lb, move |x: T, y: T| body(x, y * y)),
            Power::Right(_) => pair(la, lb, move |x: T, y: T| body(x, cube(y))),
        };
    }
    match (Leaf::of(a), Leaf::of(b)) {
        (Some(la), Some(lb)) => pair(la, lb, body),
        (None, Some(lb)) => {
            // `(f ∘ c) ∘ b` with `c` and `b` names (`(… + u)/m`): both operations in one closure.
            if let Node::Bin(inner, a2, c) = a
                && let (None, Some(lc)) = (Leaf::of(a2), Leaf::of(c))
                && *inner != BinOp::Pow
            {
                return chain(a2, *inner, lc, lb, body);
            }
            let fa = build(a);
            match lb {
                Leaf::X(i) => Box::new(move |e| body(fa(e), Leaf::X(i).read(e))),
                Leaf::U(i) => Box::new(move |e| body(fa(e), Leaf::U(i).read(e))),
                Leaf::P(i) => Box::new(move |e| body(fa(e), Leaf::P(i).read(e))),
                lb => Box::new(move |e| body(fa(e), lb.read(e))),
            }
        }
        (Some(la), None) => {
            let fb = build(b);
            match la {
                Leaf::X(i) => Box::new(move |e| body(Leaf::X(i).read(e), fb(e))),
                Leaf::U(i) => Box::new(move |e| body(Leaf::U(i).read(e), fb(e))),
                Leaf::P(i) => Box::new(move |e| body(Leaf::P(i).read(e), fb(e))),
                la => Box::new(move |e| body(la.read(e), fb(e))),
            }
        }
        (None, None) => {
            let (fa, fb) = (build(a), build(b));
            Box::new(move |e| body(fa(e), fb(e)))
        }
    }
}

/// `body(inner(f, c), b)` for a tree `f` and names `c`, `b`: one closure for two operations.
fn chain<T: Scalar>(
    a: &Node,
    inner: BinOp,
    lc: Leaf,
    lb: Leaf,
    body: impl Fn(T, T) -> T + Copy + Send + Sync + 'static,
) -> Closure<T> {
    let fa = build(a);
    match inner {
        BinOp::Add => Box::new(move |e| body(fa(e) + lc.read(e), lb.read(e))),
        BinOp::Sub => Box::new(move |e| body(fa(e) - lc.read(e), lb.read(e))),
        BinOp::Mul => Box::new(move |e| body(fa(e) * lc.read(e), lb.read(e))),
        BinOp::Div => Box::new(move |e| body(fa(e) / lc.read(e), lb.read(e))),
        BinOp::Pow => Box::new(move |e| body(power(fa(e), lc.read(e)), lb.read(e))),
    }
}

/// The closure of a folded tree.
fn build<T: Scalar>(node: &Node) -> Closure<T> {
    match node {
        Node::Num(c) => {
            let c = *c;
            Box::new(move |_| T::from(c))
        }
        Node::Var(_) => match Leaf::of(node) {
            Some(l) => Box::new(move |e| l.read(e)),
            None => Box::new(|_| T::from(f64::NAN)),
        },
        Node::Neg(a) => match &**a {
            // -(-a) = a, exactly.
            Node::Neg(inner) => build(inner),
            a => unary_op(a, |a: T| -a),
        },
        Node::Bin(op, a, b) => build_binary(*op, a, b),
        Node::Call(Func::Pow, args) if args.len() == 2 => {
            build_binary(BinOp::Pow, &args[0], &args[1])
        }
        Node::Call(f, args) => {
            let f = *f;
            match args.as_slice() {
                [a] => unary_op(a, move |a: T| unary(f, a)),
                [a, b] => binary_op(a, b, move |a: T, b: T| binary(f, a, b)),
                // The parser checks every arity.
                _ => Box::new(|_| T::from(f64::NAN)),
            }
        }
    }
}

fn build_binary<T: Scalar>(op: BinOp, a: &Node, b: &Node) -> Closure<T> {
    if let Some((form, x)) = with_constant(op, a, b) {
        return match form {
            WithConstant::Add(c) => unary_op(x, move |a: T| a + c),
            WithConstant::RSub(c) => unary_op(x, move |a: T| T::from(c) - a),
            // `a·1` and `a/1` are `a` exactly (the tape folds them too).
            WithConstant::Mul(c) | WithConstant::Div(c) if c == 1.0 => build(x),
            WithConstant::Mul(c) => unary_op(x, move |a: T| a * c),
            WithConstant::Div(c) => unary_op(x, move |a: T| a / c),
            WithConstant::RDiv(c) => unary_op(x, move |a: T| T::from(c) / a),
            // powi(a, 0) is 1 for every a (also NaN), and so is num-dual's.
            WithConstant::IntegerPower(0) => Box::new(|_| T::from(1.0)),
            WithConstant::IntegerPower(1) => build(x),
            WithConstant::IntegerPower(2) => unary_op(x, |a: T| a * a),
            WithConstant::IntegerPower(3) => unary_op(x, |a: T| a * (a * a)),
            WithConstant::IntegerPower(k) if k.unsigned_abs() <= EXPANDED_POWER => {
                unary_op(x, move |a: T| product_power(a, k))
            }
            WithConstant::IntegerPower(k) => unary_op(x, move |a: T| a.powi(k)),
            WithConstant::PowF(c) => unary_op(x, move |a: T| a.powf(c)),
        };
    }
    match (op, a, b) {
        (BinOp::Add, a, b) => binary_op(a, b, |a: T, b: T| a + b),
        (BinOp::Sub, a, b) => binary_op(a, b, |a: T, b: T| a - b),
        (BinOp::Mul, a, b) => binary_op(a, b, |a: T, b: T| a * b),
        (BinOp::Div, a, b) => binary_op(a, b, |a: T, b: T| a / b),
        (BinOp::Pow, a, b) => binary_op(a, b, |a: T, b: T| power(a, b)),
    }
}

/// The operations a tree evaluates (names and numbers not counted) and its depth.
fn size(node: &Node) -> (usize, usize) {
    match node {
        Node::Num(_) | Node::Var(_) => (0, 0),
        Node::Neg(a) => {
            let (n, d) = size(a);
            (n + 1, d + 1)
        }
        Node::Bin(_, a, b) => {
            let ((na, da), (nb, db)) = (size(a), size(b));
            (na + nb + 1, da.max(db) + 1)
        }
        Node::Call(_, args) => args
            .iter()
            .map(size)
            .fold((1, 1), |(n, d), (na, da)| (n + na, d.max(da + 1))),
    }
}

/// One output: a name (copied, as `x' = v` is) or a closure.
enum Output<T> {
    Leaf(Leaf),
    Closure(Closure<T>),
}

/// The closures of one plant function (one per output) at one scalar type.
struct Program<T> {
    outputs: Vec<Output<T>>,
}

impl<T: Scalar> Program<T> {
    fn compile(trees: &[Node]) -> Self {
        let output = |tree: &Node| match Leaf::of(tree) {
            Some(leaf) => Output::Leaf(leaf),
            None => Output::Closure(build(tree)),
        };
        Program {
            outputs: trees.iter().map(output).collect(),
        }
    }
}

/// A plant function (its folded trees) compiled to closures for the common scalar types, each
/// on first use. Shared by the clones of a plant.
pub(crate) struct Fast {
    trees: Vec<Node>,
    f64: OnceLock<Program<f64>>,
    dual1: OnceLock<Program<Dual<f64>>>,
    dual2: OnceLock<Program<Dual<Dual<f64>>>>,
    dual3: OnceLock<Program<Dual<Dual<Dual<f64>>>>>,
    grad1: OnceLock<Program<DualVec<f64, Const<1>>>>,
    grad2: OnceLock<Program<DualVec<f64, Const<2>>>>,
}

impl std::fmt::Debug for Fast {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Fast")
            .field("outputs", &self.trees.len())
            .finish_non_exhaustive()
    }
}

impl Fast {
    /// The closures of `trees`, or `None` when compiling them to closures would lose much of
    /// the tape's sharing (`operations` is the tape's instruction count) or they are large.
    pub(crate) fn new(trees: &[&Node], operations: usize) -> Option<Self> {
        let (mut total, mut depth) = (0, 0);
        for t in trees {
            let (n, d) = size(t);
            total += n;
            depth = depth.max(d);
        }
        // The tape also folds `a*1`, `a/1` and `a - 0`, shares repeated values and expands
        // powers: allow the closures a quarter more operations than the tape, plus two.
        if total > MAX_OPERATIONS || depth > MAX_DEPTH || 4 * total > 5 * operations + 8 {
            return None;
        }
        Some(Fast {
            trees: trees.iter().map(|t| (*t).clone()).collect(),
            f64: OnceLock::new(),
            dual1: OnceLock::new(),
            dual2: OnceLock::new(),
            dual3: OnceLock::new(),
            grad1: OnceLock::new(),
            grad2: OnceLock::new(),
        })
    }

    /// Evaluates the outputs into `out` (a shorter `out` receives the leading ones) and
    /// returns `true`, or returns `false` when `T` is not one of the compiled types.
    #[inline]
    pub(crate) fn eval<T: Scalar>(&self, env: &Env<'_, T>, out: &mut [T]) -> bool {
        match self.program::<T>() {
            Some(program) => {
                for (o, f) in out.iter_mut().zip(&program.outputs) {
                    *o = match f {
                        Output::Leaf(leaf) => leaf.read(env),
                        Output::Closure(f) => f(env),
                    };
                }
                true
            }
            None => false,
        }
    }

    /// The program at `T`, compiled on first use, for the types listed here. The type tests
    /// are constants after monomorphization.
    #[inline]
    fn program<T: Scalar>(&self) -> Option<&Program<T>> {
        macro_rules! slot {
            ($field:ident, $ty:ty) => {
                if TypeId::of::<T>() == TypeId::of::<$ty>() {
                    let p = self
                        .$field
                        .get_or_init(|| Program::<$ty>::compile(&self.trees));
                    return (p as &dyn Any).downcast_ref::<Program<T>>();
                }
            };
        }
        slot!(f64, f64);
        slot!(dual1, Dual<f64>);
        slot!(dual2, Dual<Dual<f64>>);
        slot!(dual3, Dual<Dual<Dual<f64>>>);
        slot!(grad1, DualVec<f64, Const<1>>);
        slot!(grad2, DualVec<f64, Const<2>>);
        None
    }
}

/// The closures of a plant function, when it has them, shared by the plant's clones. Equal
/// whenever the trees they were compiled from are (which the plant compares).
#[derive(Clone, Debug, Default)]
struct Shared(Option<Arc<Fast>>);

impl PartialEq for Shared {
    fn eq(&self, _: &Self) -> bool {
        true
    }
}

impl Shared {
    /// [`Fast::new`], shared.
    fn new(trees: &[&Node], operations: usize) -> Self {
        Shared(Fast::new(trees, operations).map(Arc::new))
    }

    /// [`Fast::eval`]; `false` without closures.
    #[inline]
    fn eval<T: Scalar>(&self, env: &Env<'_, T>, out: &mut [T]) -> bool {
        self.0.as_ref().is_some_and(|f| f.eval(env, out))
    }
}

/// One plant function compiled both ways: its closures where they exist for the scalar type,
/// its tape otherwise.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Compiled {
    pub tape: Tape,
    fast: Shared,
}

impl Compiled {
    /// The closures of `trees` next to their compiled `tape`.
    pub(crate) fn new(tape: Tape, trees: &[&Node]) -> Self {
        let fast = Shared::new(trees, tape.len());
        Compiled { tape, fast }
    }

    /// Evaluates the function into `out` (see [`Tape::eval`]).
    #[inline]
    pub(crate) fn eval<T: Scalar>(&self, env: &Env<'_, T>, out: &mut [T]) {
        if !self.fast.eval(env, out) {
            self.tape.eval(env, out);
        }
    }

    /// Evaluates a function with one output.
    #[inline]
    pub(crate) fn eval_one<T: Scalar>(&self, env: &Env<'_, T>) -> T {
        let mut out = [T::from(0.0)];
        self.eval(env, &mut out);
        out[0]
    }
}

#[cfg(test)]
mod tests {
    use super::super::compile::fold;
    use super::super::parse::parse;
    use super::super::tape::{Layout, Tape};
    use super::*;
    use nalgebra::SVector;
    use num_dual::Derivative;

    use super::super::test_names as vars;

    const LAYOUT: Layout = Layout {
        states: 2,
        controls: 1,
        parameters: 1,
    };

    const EXPRESSIONS: [&str; 23] = [
        "-(k/2)*sin(x) - 0.1*x + u",
        "x^2 + x^3 + x^0.5 + 2^x",
        "(-k*x - k*x^3 + u)/k",
        "1 - x - 2",
        "atan2(u, x) + min(x, u) + max(x, u)",
        "pow(x, u) + pow(x, 3) + pow(u, 2)",
        "sign(u) + sign(0) + abs(u)",
        "exp(x) * log(x) / sqrt(x)",
        "tanh(x) + sinh(x) + cosh(x) + atan(x) + tan(x)",
        "t * x - -u + F",
        "2 / x + 3 * 4 - 5 / u",
        "-x^2 + --y",
        "2^-1 + pi",
        "x^-3 + u^7 + x^0 + x^12 + y^5 + x^1 - u^-8 + x^65",
        "(x*1)/1 - 0 + k*x*y*u",
        "(x + y)*(x - y)/(u + k)",
        "cos(x)^2 + sin(x)^2 + (x + y)^3 + (x*u)^-2",
        "-(x + y) - -(u)",
        "y",
        "u",
        "k*t",
        "(sin(x) - u)*y + (exp(x)/u)/y",
        "((x + y)*u) - k + (x*y)^u",
    ];

    /// The tape and the closures at `T`, on the same inputs: every output bitwise equal.
    fn agree<T: Scalar>(lift: impl Fn(f64, usize) -> T) {
        let x = [lift(0.7, 0), lift(0.25, 1)];
        let u = [lift(-1.3, 2)];
        let p = [lift(3.0, 3)];
        let env = Env {
            t: 0.5,
            x: &x,
            u: &u,
            p: &p,
            f: lift(0.125, 4),
        };
        for text in EXPRESSIONS {
            let tree = fold(parse(text, &vars).expect("parses"));
            let tape = Tape::compile(&[&tree], LAYOUT).expect("compiles");
            let fast = Fast::new(&[&tree], tape.len()).expect("small enough");
            let mut a = [T::from(0.0)];
            let mut b = [T::from(0.0)];
            tape.eval(&env, &mut a);
            assert!(fast.eval(&env, &mut b), "{text}: a compiled type");
            let (a, b) = (format!("{:?}", a[0]), format!("{:?}", b[0]));
            assert_eq!(a, b, "{text}");
        }
    }

    #[test]
    fn closures_compute_the_tapes_values_bitwise() {
        agree(|v, _| v);
        agree(|v, i| Dual::new(v, if i == 0 { 1.0 } else { 0.5 }));
        agree(|v, i| {
            Dual::new(
                Dual::new(v, if i == 1 { 1.0 } else { 0.0 }),
                Dual::new(0.25 * v, 0.5),
            )
        });
        agree(|v, i| {
            let d2 = |w: f64| Dual::new(Dual::new(w, 0.5), Dual::new(0.25, -w));
            Dual::new(d2(v), d2(if i == 2 { 1.0 } else { 0.1 }))
        });
        agree(|v, i| {
            DualVec::<f64, Const<2>>::new(
                v,
                Derivative::some(SVector::from([f64::from(i as u8), 0.5])),
            )
        });
        agree(|v, _| DualVec::<f64, Const<1>>::new(v, Derivative::some(SVector::from([1.0]))));
    }

    #[test]
    fn other_types_and_shared_trees_stay_on_the_tape() {
        let tree = fold(parse("x*u + k", &vars).expect("parses"));
        let fast = Fast::new(&[&tree], 2).expect("small enough");
        let x = [0.5; 2];
        let env = Env {
            t: 0.0,
            x: &x,
            u: &[2.0],
            p: &[1.0],
            f: 0.0,
        };
        let mut out = [0.0_f64];
        assert!(fast.eval(&env, &mut out));
        assert_eq!(out[0], 2.0);
        // A name whose index lies outside its slice reads NaN.
        let outside = fold(parse("z + 1", &vars).expect("parses"));
        let fast = Fast::new(&[&outside], 1).expect("small enough");
        assert!(fast.eval(&env, &mut out));
        assert!(out[0].is_nan());
        // A type without closures (a three-slot vector dual) reports it.
        type G3 = DualVec<f64, Const<3>>;
        let g = |v: f64| G3::new(v, Derivative::none());
        let (xg, ug, pg) = ([g(0.5), g(0.5)], [g(2.0)], [g(1.0)]);
        let env3 = Env {
            t: 0.0,
            x: &xg,
            u: &ug,
            p: &pg,
            f: g(0.0),
        };
        let mut out3 = [g(0.0)];
        assert!(!fast.eval(&env3, &mut out3));
        // sin(x) and cos(x) three times each: the tape computes them once.
        let text = "sin(x)*cos(x) + sin(x)*cos(x)*u + sin(x) - cos(x)";
        let shared = fold(parse(text, &vars).expect("parses"));
        let tape = Tape::compile(&[&shared], LAYOUT).expect("compiles");
        assert!(Fast::new(&[&shared], tape.len()).is_none());
    }
}
