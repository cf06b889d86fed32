//! Constant folding, control-degree analysis and compilation of a [`Node`] tree to postfix code
//! for a fixed-size stack machine, evaluated generically over the AD scalar.

use super::parse::{BinOp, Node};
use super::{ExprErrorKind, Func, Var};
use crate::plant::Scalar;

/// Largest evaluation stack an expression may need.
pub const MAX_STACK: usize = 64;

/// One instruction of the stack machine.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Op {
    Const(f64),
    State(usize),
    Control(usize),
    Param(usize),
    Time,
    Neg,
    Add,
    Sub,
    Mul,
    Div,
    Pow,
    /// `a + c`
    AddC(f64),
    /// `a * c`
    MulC(f64),
    /// `a / c`
    DivC(f64),
    /// `c - a`
    RSubC(f64),
    /// `a * a`
    Square,
    PowI(i32),
    PowF(f64),
    Call1(Func),
    Call2(Func),
}

/// A compiled expression: postfix code and the stack depth it needs.
#[derive(Clone, Debug, PartialEq)]
pub struct Program {
    ops: Vec<Op>,
    depth: usize,
}

/// The values an expression reads.
pub(crate) struct Env<'a, T> {
    pub t: f64,
    pub x: &'a [T],
    pub u: &'a [T],
    pub p: &'a [T],
}

fn unary<T: Scalar>(f: Func, a: T) -> T {
    match f {
        Func::Sin => a.sin(),
        Func::Cos => a.cos(),
        Func::Tan => a.tan(),
        Func::Exp => a.exp(),
        Func::Log => a.ln(),
        Func::Sqrt => a.sqrt(),
        Func::Abs => {
            if a.re() < 0.0 {
                -a
            } else {
                a
            }
        }
        Func::Tanh => a.tanh(),
        Func::Sinh => a.sinh(),
        Func::Cosh => a.cosh(),
        Func::Atan => a.atan(),
        Func::Sign => {
            let r = a.re();
            T::from(if r > 0.0 {
                1.0
            } else if r < 0.0 {
                -1.0
            } else if r == 0.0 {
                0.0
            } else {
                f64::NAN
            })
        }
        // Two-argument functions never reach here (arity is checked when parsing).
        Func::Atan2 | Func::Min | Func::Max | Func::Pow => T::from(f64::NAN),
    }
}

fn binary<T: Scalar>(f: Func, a: T, b: T) -> T {
    match f {
        Func::Atan2 => a.atan2(b),
        Func::Min => {
            if b.re() < a.re() {
                b
            } else {
                a
            }
        }
        Func::Max => {
            if b.re() > a.re() {
                b
            } else {
                a
            }
        }
        Func::Pow => power(a, b),
        _ => T::from(f64::NAN),
    }
}

/// `a^b` for a variable exponent: `exp(b ln a)`, with the real power's value. A negative base
/// with an integer exponent is `a^n` (as `f64::powf` gives it), so that the AD value equals the
/// plain value; its derivative in the exponent is taken as 0 there (the power is not real
/// for the neighbouring non-integer exponents).
fn power<T: Scalar>(a: T, b: T) -> T {
    let n = b.re();
    if a.re() < 0.0 && n.is_finite() && n == n.round() {
        if n.abs() <= f64::from(i32::MAX) {
            return a.powi(n as i32);
        }
        // A huge integer exponent: |a|^n with the sign of (-1)^n (every such f64 above 2^53 is
        // even), as `f64::powf` evaluates it.
        let magnitude = (-a).powf(n);
        return if n % 2.0 == 0.0 { magnitude } else { -magnitude };
    }
    a.powd(b)
}

fn arith<T: Scalar>(op: BinOp, a: T, b: T) -> T {
    match op {
        BinOp::Add => a + b,
        BinOp::Sub => a - b,
        BinOp::Mul => a * b,
        BinOp::Div => a / b,
        BinOp::Pow => power(a, b),
    }
}

/// Folds every variable-free subtree into a number.
pub(crate) fn fold(node: Node) -> Node {
    match node {
        Node::Num(_) | Node::Var(_) => node,
        Node::Neg(a) => match fold(*a) {
            Node::Num(v) => Node::Num(-v),
            a => Node::Neg(Box::new(a)),
        },
        Node::Bin(op, a, b) => match (fold(*a), fold(*b)) {
            (Node::Num(x), Node::Num(y)) => Node::Num(arith(op, x, y)),
            (a, b) => Node::Bin(op, Box::new(a), Box::new(b)),
        },
        Node::Call(f, args) => {
            let args: Vec<Node> = args.into_iter().map(fold).collect();
            match args.as_slice() {
                [Node::Num(x)] => Node::Num(unary(f, *x)),
                [Node::Num(x), Node::Num(y)] => Node::Num(binary(f, *x, *y)),
                _ => Node::Call(f, args),
            }
        }
    }
}

/// The polynomial degree of `node` in the controls; `None` when it is not a polynomial in them.
pub(crate) fn control_degree(node: &Node) -> Option<u32> {
    match node {
        Node::Num(_) => Some(0),
        Node::Var(Var::Control(_)) => Some(1),
        Node::Var(_) => Some(0),
        Node::Neg(a) => control_degree(a),
        Node::Bin(op, a, b) => {
            let (da, db) = (control_degree(a)?, control_degree(b)?);
            match op {
                BinOp::Add | BinOp::Sub => Some(da.max(db)),
                BinOp::Mul => da.checked_add(db),
                BinOp::Div => (db == 0).then_some(da),
                BinOp::Pow => power_degree(da, db, b),
            }
        }
        Node::Call(f, args) => {
            let degrees: Option<Vec<u32>> = args.iter().map(control_degree).collect();
            let degrees = degrees?;
            if degrees.iter().all(|&d| d == 0) {
                Some(0)
            } else if *f == Func::Pow {
                power_degree(degrees[0], degrees[1], &args[1])
            } else {
                None
            }
        }
    }
}

fn power_degree(base: u32, exponent: u32, exponent_node: &Node) -> Option<u32> {
    if base == 0 && exponent == 0 {
        return Some(0);
    }
    match exponent_node {
        Node::Num(n) if *n >= 0.0 && n.fract() == 0.0 && *n <= 16.0 => base.checked_mul(*n as u32),
        _ => None,
    }
}

/// A constant exponent as an `i32` power when it is a small integer.
fn integer_power(n: f64) -> Option<i32> {
    (n.fract() == 0.0 && n.abs() <= 64.0).then_some(n as i32)
}

struct Emitter {
    ops: Vec<Op>,
    depth: usize,
    max: usize,
}

impl Emitter {
    fn push(&mut self, op: Op) {
        self.ops.push(op);
        self.depth += 1;
        self.max = self.max.max(self.depth);
    }
    /// An instruction that pops `pops` operands and pushes one result.
    fn reduce(&mut self, op: Op, pops: usize) {
        self.ops.push(op);
        self.depth = self.depth + 1 - pops;
    }

    fn emit(&mut self, node: &Node) {
        match node {
            Node::Num(v) => self.push(Op::Const(*v)),
            Node::Var(Var::State(i)) => self.push(Op::State(*i)),
            Node::Var(Var::Control(i)) => self.push(Op::Control(*i)),
            Node::Var(Var::Param(i)) => self.push(Op::Param(*i)),
            Node::Var(Var::Time) => self.push(Op::Time),
            Node::Neg(a) => {
                self.emit(a);
                self.reduce(Op::Neg, 1);
            }
            Node::Bin(op, a, b) => match (op, &**a, &**b) {
                (BinOp::Add, x, Node::Num(c)) | (BinOp::Add, Node::Num(c), x) => {
                    self.emit(x);
                    self.reduce(Op::AddC(*c), 1);
                }
                (BinOp::Sub, x, Node::Num(c)) => {
                    self.emit(x);
                    self.reduce(Op::AddC(-*c), 1);
                }
                (BinOp::Sub, Node::Num(c), x) => {
                    self.emit(x);
                    self.reduce(Op::RSubC(*c), 1);
                }
                (BinOp::Mul, x, Node::Num(c)) | (BinOp::Mul, Node::Num(c), x) => {
                    self.emit(x);
                    self.reduce(Op::MulC(*c), 1);
                }
                (BinOp::Div, x, Node::Num(c)) => {
                    self.emit(x);
                    self.reduce(Op::DivC(*c), 1);
                }
                (BinOp::Pow, x, Node::Num(n)) => {
                    self.emit(x);
                    let op = match integer_power(*n) {
                        Some(2) => Op::Square,
                        Some(k) => Op::PowI(k),
                        None => Op::PowF(*n),
                    };
                    self.reduce(op, 1);
                }
                (op, a, b) => {
                    self.emit(a);
                    self.emit(b);
                    let op = match op {
                        BinOp::Add => Op::Add,
                        BinOp::Sub => Op::Sub,
                        BinOp::Mul => Op::Mul,
                        BinOp::Div => Op::Div,
                        BinOp::Pow => Op::Pow,
                    };
                    self.reduce(op, 2);
                }
            },
            Node::Call(Func::Pow, args) if matches!(args.get(1), Some(Node::Num(_))) => {
                // pow(a, n) is a ^ n.
                self.emit(&Node::Bin(
                    BinOp::Pow,
                    Box::new(args[0].clone()),
                    Box::new(args[1].clone()),
                ));
            }
            Node::Call(f, args) => {
                for a in args {
                    self.emit(a);
                }
                if args.len() == 2 {
                    self.reduce(Op::Call2(*f), 2);
                } else {
                    self.reduce(Op::Call1(*f), 1);
                }
            }
        }
    }
}

impl Program {
    /// Compiles a (folded) tree; [`ExprErrorKind::TooDeep`] when it needs more than
    /// [`MAX_STACK`] stack entries.
    pub(crate) fn compile(node: &Node) -> Result<Self, ExprErrorKind> {
        let mut e = Emitter {
            ops: Vec::new(),
            depth: 0,
            max: 0,
        };
        e.emit(node);
        if e.max > MAX_STACK {
            return Err(ExprErrorKind::TooDeep { limit: MAX_STACK });
        }
        Ok(Self {
            ops: e.ops,
            depth: e.max,
        })
    }

    /// Number of instructions.
    pub fn len(&self) -> usize {
        self.ops.len()
    }

    /// Whether the program is empty (never, for a compiled expression).
    pub fn is_empty(&self) -> bool {
        self.ops.is_empty()
    }

    /// The stack depth the program needs.
    pub fn stack_depth(&self) -> usize {
        self.depth
    }

    /// Evaluates the program; a name whose index lies outside its slice reads NaN.
    pub(crate) fn eval<T: Scalar>(&self, env: &Env<'_, T>) -> T {
        match self.depth {
            0..=4 => self.run::<T, 4>(env),
            5..=8 => self.run::<T, 8>(env),
            9..=16 => self.run::<T, 16>(env),
            _ => self.run::<T, MAX_STACK>(env),
        }
    }

    #[inline(always)]
    fn run<T: Scalar, const N: usize>(&self, env: &Env<'_, T>) -> T {
        let nan = || T::from(f64::NAN);
        let read = |s: &[T], i: usize| s.get(i).copied().unwrap_or_else(nan);
        let mut stack = [T::from(0.0); N];
        // `top` is the number of live entries; the compiler guaranteed `top <= N` and that
        // every operator finds its operands.
        let mut top = 0usize;
        for op in &self.ops {
            match *op {
                Op::Const(c) => {
                    stack[top] = T::from(c);
                    top += 1;
                }
                Op::State(i) => {
                    stack[top] = read(env.x, i);
                    top += 1;
                }
                Op::Control(i) => {
                    stack[top] = read(env.u, i);
                    top += 1;
                }
                Op::Param(i) => {
                    stack[top] = read(env.p, i);
                    top += 1;
                }
                Op::Time => {
                    stack[top] = T::from(env.t);
                    top += 1;
                }
                Op::Neg => stack[top - 1] = -stack[top - 1],
                Op::AddC(c) => stack[top - 1] += c,
                Op::MulC(c) => stack[top - 1] *= c,
                Op::DivC(c) => stack[top - 1] /= c,
                Op::RSubC(c) => stack[top - 1] = T::from(c) - stack[top - 1],
                Op::Square => stack[top - 1] = stack[top - 1] * stack[top - 1],
                Op::PowI(k) => stack[top - 1] = stack[top - 1].powi(k),
                Op::PowF(n) => stack[top - 1] = stack[top - 1].powf(n),
                Op::Call1(f) => stack[top - 1] = unary(f, stack[top - 1]),
                Op::Add | Op::Sub | Op::Mul | Op::Div | Op::Pow | Op::Call2(_) => {
                    top -= 1;
                    let (a, b) = (stack[top - 1], stack[top]);
                    stack[top - 1] = match *op {
                        Op::Add => a + b,
                        Op::Sub => a - b,
                        Op::Mul => a * b,
                        Op::Div => a / b,
                        Op::Pow => power(a, b),
                        Op::Call2(f) => binary(f, a, b),
                        _ => a,
                    };
                }
            }
        }
        stack[0]
    }
}

#[cfg(test)]
mod tests {
    use super::super::parse::parse;
    use super::*;

    fn vars(name: &str) -> Result<Var, ExprErrorKind> {
        match name {
            "x" => Ok(Var::State(0)),
            "u" => Ok(Var::Control(0)),
            "k" => Ok(Var::Param(0)),
            "t" => Ok(Var::Time),
            _ => Err(ExprErrorKind::UnknownName {
                name: name.into(),
                available: vec![],
            }),
        }
    }

    fn value(text: &str, x: f64, u: f64) -> f64 {
        let node = fold(parse(text, &vars).expect("parses"));
        let env = Env {
            t: 0.5,
            x: &[x],
            u: &[u],
            p: &[3.0],
        };
        Program::compile(&node).expect("compiles").eval(&env)
    }

    #[test]
    fn evaluates_like_rust() {
        let (x, u) = (0.7_f64, -1.3_f64);
        let cases: [(&str, f64); 14] = [
            (
                "-(k/2)*sin(x) - 0.1*x + u",
                -(3.0 / 2.0) * x.sin() - 0.1 * x + u,
            ),
            (
                "x^2 + x^3 + x^0.5 + 2^x",
                x * x + x.powi(3) + x.sqrt() + 2f64.powf(x),
            ),
            (
                "(-k*x - k*x^3 + u)/k",
                (-3.0 * x - 3.0 * x.powi(3) + u) / 3.0,
            ),
            ("1 - x - 2", 1.0 - x - 2.0),
            ("atan2(u, x) + min(x, u) + max(x, u)", u.atan2(x) + u + x),
            ("pow(x, u) + pow(x, 3)", x.powf(u) + x.powi(3)),
            ("sign(u) + sign(0) + abs(u)", -1.0 + 0.0 + 1.3),
            ("exp(x) * log(x) / sqrt(x)", x.exp() * x.ln() / x.sqrt()),
            (
                "tanh(x) + sinh(x) + cosh(x) + atan(x) + tan(x)",
                x.tanh() + x.sinh() + x.cosh() + x.atan() + x.tan(),
            ),
            ("t * x - -u", 0.5 * x + u),
            ("2 / x + 3 * 4", 2.0 / x + 12.0),
            ("-x^2", -(x * x)),
            ("2^-1 + pi", 0.5 + std::f64::consts::PI),
            ("cos(x)^2 + sin(x)^2", 1.0),
        ];
        for (text, expected) in cases {
            let v = value(text, x, u);
            assert!(
                (v - expected).abs() <= 1e-14 * expected.abs().max(1.0),
                "{text}: {v} vs {expected}"
            );
        }
    }

    #[test]
    fn control_degree_is_structural() {
        let d = |s: &str| control_degree(&fold(parse(s, &vars).expect("parses")));
        assert_eq!(d("x + k*u"), Some(1));
        assert_eq!(d("(u - x)/k"), Some(1));
        assert_eq!(d("0.5*u^2 + x*u"), Some(2));
        assert_eq!(d("pow(u, 2)"), Some(2));
        assert_eq!(d("u*u*u"), Some(3));
        assert_eq!(d("sin(u)"), None);
        assert_eq!(d("x/u"), None);
        assert_eq!(d("sin(x)*exp(t)"), Some(0));
        assert_eq!(d("u^x"), None);
    }

    #[test]
    fn stack_depth_is_exact() {
        let p = |s: &str| Program::compile(&fold(parse(s, &vars).expect("parses"))).expect("ok");
        assert_eq!(p("x + x + x + x").stack_depth(), 2);
        assert_eq!(p("x*(x*(x*(x + 1)))").stack_depth(), 4);
        assert_eq!(p("2*3 + 4").len(), 1);
    }
}
