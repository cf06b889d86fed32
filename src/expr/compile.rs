//! Constant folding and control-degree analysis of a [`Node`] tree, and the functions of the
//! language over any AD scalar (the evaluator itself is [`super::tape`]).

use super::parse::{BinOp, Node};
use super::{Func, Var};
use crate::plant::Scalar;

pub(super) fn unary<T: Scalar>(f: Func, a: T) -> T {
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
        Func::Tanh => {
            // num-dual's tanh is sinh/cosh, NaN once they overflow (|a| > 710); beyond 20 the
            // value is ±1 and the derivatives vanish to double precision, so there it is
            // (1 - e)/(1 + e) with e = exp(-2|a|) ≤ 4e-18, which cannot overflow.
            let r = a.re();
            if r.abs() > 20.0 {
                let s = if r < 0.0 { -1.0 } else { 1.0 };
                let e = (a * (-2.0 * s)).exp();
                ((-e + 1.0) / (e + 1.0)) * s
            } else {
                a.tanh()
            }
        }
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

pub(super) fn binary<T: Scalar>(f: Func, a: T, b: T) -> T {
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

/// A binary operation with a constant operand, as both evaluators apply it: the constant is
/// carried by the operation (`a − c` as `a + (−c)`, the same IEEE operation), an integral
/// exponent `|n| ≤ 64` is an integer power, any other constant exponent a `powf`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) enum WithConstant {
    /// `a + c`
    Add(f64),
    /// `c − a`
    RSub(f64),
    /// `a · c`
    Mul(f64),
    /// `a / c`
    Div(f64),
    /// `c / a`
    RDiv(f64),
    /// `a^n`, an integer
    IntegerPower(i32),
    /// `a^c`
    PowF(f64),
}

/// `a op b` as an operation of one tree with a constant, or `None` when neither operand is a
/// number (the number on either side of `+` and `·`, on the right of `^`).
pub(super) fn with_constant<'a>(
    op: BinOp,
    a: &'a Node,
    b: &'a Node,
) -> Option<(WithConstant, &'a Node)> {
    Some(match (op, a, b) {
        (BinOp::Add, x, Node::Num(c)) | (BinOp::Add, Node::Num(c), x) => (WithConstant::Add(*c), x),
        (BinOp::Sub, x, Node::Num(c)) => (WithConstant::Add(-*c), x),
        (BinOp::Sub, Node::Num(c), x) => (WithConstant::RSub(*c), x),
        (BinOp::Mul, x, Node::Num(c)) | (BinOp::Mul, Node::Num(c), x) => (WithConstant::Mul(*c), x),
        (BinOp::Div, x, Node::Num(c)) => (WithConstant::Div(*c), x),
        (BinOp::Div, Node::Num(c), x) => (WithConstant::RDiv(*c), x),
        (BinOp::Pow, x, Node::Num(n)) if n.fract() == 0.0 && n.abs() <= 64.0 => {
            (WithConstant::IntegerPower(*n as i32), x)
        }
        (BinOp::Pow, x, Node::Num(n)) => (WithConstant::PowF(*n), x),
        _ => return None,
    })
}

/// `a^n`, `n ≥ 1`, by the products of compiler-rt's `__powidf2` (the algorithm of the
/// `f64::powi` library routine): `r = 1; loop { if n odd: r *= a; n /= 2; if n == 0 break;
/// a *= a }`, with the first `1 * a` written as `a` (exact). `mul` multiplies two of the
/// caller's values (numbers, or the tape's values), so the tape and the closures expand powers
/// into the same products.
pub(super) fn binary_power<V: Copy>(a: V, n: u32, mut mul: impl FnMut(V, V) -> V) -> V {
    let (mut b, mut base) = (n, a);
    let mut r: Option<V> = None;
    loop {
        if b & 1 == 1 {
            r = Some(match r {
                None => base,
                Some(r) => mul(r, base),
            });
        }
        b >>= 1;
        if b == 0 {
            break;
        }
        base = mul(base, base);
    }
    r.unwrap_or(base)
}

/// `a^b` for a variable exponent: `exp(b ln a)`, with the real power's value. A negative base
/// with an integer exponent is `a^n` (as `f64::powf` gives it), so that the AD value equals the
/// plain value; its derivative in the exponent is taken as 0 there (the power is not real
/// for the neighbouring non-integer exponents).
pub(super) fn power<T: Scalar>(a: T, b: T) -> T {
    let n = b.re();
    if a.re() < 0.0 && n.is_finite() && n == n.round() {
        if n.abs() <= f64::from(i32::MAX) {
            return a.powi(n as i32);
        }
        // A huge integer exponent: |a|^n with the sign of (-1)^n (every such f64 above 2^53 is
        // even), as `f64::powf` evaluates it.
        let magnitude = (-a).powf(n);
        return if n % 2.0 == 0.0 {
            magnitude
        } else {
            -magnitude
        };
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
    degree(node, &|v| matches!(v, Var::Control(_)))
}

/// The polynomial degree of `node` in the variables `of` selects; `None` when it is not a
/// polynomial in them.
pub(crate) fn degree(node: &Node, of: &dyn Fn(Var) -> bool) -> Option<u32> {
    match node {
        Node::Num(_) => Some(0),
        Node::Var(v) => Some(u32::from(of(*v))),
        Node::Neg(a) => degree(a, of),
        Node::Bin(op, a, b) => {
            let (da, db) = (degree(a, of)?, degree(b, of)?);
            match op {
                BinOp::Add | BinOp::Sub => Some(da.max(db)),
                BinOp::Mul => da.checked_add(db),
                BinOp::Div => (db == 0).then_some(da),
                BinOp::Pow => power_degree(da, db, b),
            }
        }
        Node::Call(f, args) => {
            let degrees: Option<Vec<u32>> = args.iter().map(|a| degree(a, of)).collect();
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

#[cfg(test)]
mod tests {
    use super::super::parse::parse;
    use super::*;

    use super::super::test_names as vars;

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
}
