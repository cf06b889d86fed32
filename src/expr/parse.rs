//! The recursive-descent parser: text → [`Node`] tree, names resolved on the way.
//!
//! Grammar (precedence from low to high; `^` is right-associative and binds tighter than unary
//! minus, so `-x^2 = -(x^2)` and `2^-1 = 0.5`):
//!
//! ```text
//! expr    := term (('+' | '-') term)*
//! term    := unary (('*' | '/') unary)*
//! unary   := ('-' | '+') unary | power
//! power   := primary ('^' unary)?
//! primary := number | name | function '(' expr (',' expr)* ')' | '(' expr ')'
//! number  := digits ['.' digits] [('e' | 'E') ['+' | '-'] digits]   (or '.' digits …)
//! name    := (letter | '_') (letter | digit | '_')*
//! ```
//!
//! Nesting (parentheses, unary signs, exponents, call arguments) is limited to
//! [`MAX_NESTING`] levels so that no input can exhaust the parser's stack.

use super::{ExprErrorKind, Func, Var};

/// Deepest nesting the parser accepts.
pub const MAX_NESTING: usize = 48;

/// A binary operator.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BinOp {
    /// `a + b`
    Add,
    /// `a - b`
    Sub,
    /// `a * b`
    Mul,
    /// `a / b`
    Div,
    /// `a ^ b`
    Pow,
}

/// An expression tree with names resolved.
#[derive(Clone, Debug, PartialEq)]
pub enum Node {
    /// A literal.
    Num(f64),
    /// A state, control, parameter or `t`.
    Var(Var),
    /// `-a`
    Neg(Box<Node>),
    /// `a op b`
    Bin(BinOp, Box<Node>, Box<Node>),
    /// `f(a, …)`, the argument count checked.
    Call(Func, Vec<Node>),
}

/// Parses `text`, resolving each name with `resolve` (`Err(cause)` for a name that is not
/// available there). Errors carry the byte offset of the offending token; the caller adds the
/// field and the expression.
pub fn parse(
    text: &str,
    resolve: &dyn Fn(&str) -> Result<Var, ExprErrorKind>,
) -> Result<Node, (usize, ExprErrorKind)> {
    let mut p = Parser {
        text,
        bytes: text.as_bytes(),
        pos: 0,
        depth: 0,
        resolve,
    };
    p.skip_space();
    if p.pos == p.bytes.len() {
        return Err((0, ExprErrorKind::Empty));
    }
    let node = p.expr()?;
    p.skip_space();
    if p.pos < p.bytes.len() {
        return Err((p.pos, ExprErrorKind::Unexpected(p.peek_char())));
    }
    Ok(node)
}

struct Parser<'a> {
    text: &'a str,
    bytes: &'a [u8],
    pos: usize,
    depth: usize,
    resolve: &'a dyn Fn(&str) -> Result<Var, ExprErrorKind>,
}

type Parsed = Result<Node, (usize, ExprErrorKind)>;

impl Parser<'_> {
    fn skip_space(&mut self) {
        while self.pos < self.bytes.len() && self.bytes[self.pos].is_ascii_whitespace() {
            self.pos += 1;
        }
    }

    /// The next non-space byte, without consuming it.
    fn peek(&mut self) -> Option<u8> {
        self.skip_space();
        self.bytes.get(self.pos).copied()
    }

    /// The character at the current position (for messages), `None` at the end.
    fn peek_char(&self) -> Option<char> {
        self.text.get(self.pos..).and_then(|s| s.chars().next())
    }

    fn enter(&mut self) -> Result<(), (usize, ExprErrorKind)> {
        self.depth += 1;
        if self.depth > MAX_NESTING {
            Err((self.pos, ExprErrorKind::TooDeep { limit: MAX_NESTING }))
        } else {
            Ok(())
        }
    }

    fn expr(&mut self) -> Parsed {
        let mut left = self.term()?;
        loop {
            let op = match self.peek() {
                Some(b'+') => BinOp::Add,
                Some(b'-') => BinOp::Sub,
                _ => return Ok(left),
            };
            self.pos += 1;
            let right = self.term()?;
            left = Node::Bin(op, Box::new(left), Box::new(right));
        }
    }

    fn term(&mut self) -> Parsed {
        let mut left = self.unary()?;
        loop {
            let op = match self.peek() {
                Some(b'*') => BinOp::Mul,
                Some(b'/') => BinOp::Div,
                _ => return Ok(left),
            };
            self.pos += 1;
            let right = self.unary()?;
            left = Node::Bin(op, Box::new(left), Box::new(right));
        }
    }

    fn unary(&mut self) -> Parsed {
        match self.peek() {
            Some(c @ (b'-' | b'+')) => {
                self.pos += 1;
                self.enter()?;
                let inner = self.unary()?;
                self.depth -= 1;
                Ok(if c == b'-' {
                    Node::Neg(Box::new(inner))
                } else {
                    inner
                })
            }
            _ => self.power(),
        }
    }

    fn power(&mut self) -> Parsed {
        let base = self.primary()?;
        if self.peek() == Some(b'^') {
            self.pos += 1;
            self.enter()?;
            let exponent = self.unary()?;
            self.depth -= 1;
            return Ok(Node::Bin(BinOp::Pow, Box::new(base), Box::new(exponent)));
        }
        Ok(base)
    }

    fn primary(&mut self) -> Parsed {
        match self.peek() {
            None => Err((self.pos, ExprErrorKind::UnexpectedEnd)),
            Some(b'(') => {
                let open = self.pos;
                self.pos += 1;
                self.enter()?;
                let inner = self.expr()?;
                self.depth -= 1;
                if self.peek() != Some(b')') {
                    return Err((
                        self.pos,
                        ExprErrorKind::Unclosed {
                            open,
                            found: self.peek_char(),
                        },
                    ));
                }
                self.pos += 1;
                Ok(inner)
            }
            Some(c) if c.is_ascii_digit() || c == b'.' => self.number(),
            Some(c) if c.is_ascii_alphabetic() || c == b'_' => self.name(),
            Some(_) => Err((self.pos, ExprErrorKind::Unexpected(self.peek_char()))),
        }
    }

    fn digits(&mut self) -> usize {
        let start = self.pos;
        while self.pos < self.bytes.len() && self.bytes[self.pos].is_ascii_digit() {
            self.pos += 1;
        }
        self.pos - start
    }

    fn number(&mut self) -> Parsed {
        let start = self.pos;
        let mut mantissa = self.digits();
        if self.bytes.get(self.pos) == Some(&b'.') {
            self.pos += 1;
            mantissa += self.digits();
        }
        if mantissa == 0 {
            return Err((start, ExprErrorKind::BadNumber));
        }
        if matches!(self.bytes.get(self.pos), Some(b'e' | b'E')) {
            self.pos += 1;
            if matches!(self.bytes.get(self.pos), Some(b'+' | b'-')) {
                self.pos += 1;
            }
            if self.digits() == 0 {
                return Err((start, ExprErrorKind::BadNumber));
            }
        }
        // Only ASCII digits, '.', 'e' and signs were consumed, so the slice is on char bounds.
        let literal = self.text.get(start..self.pos).unwrap_or_default();
        match literal.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(Node::Num(v)),
            _ => Err((start, ExprErrorKind::BadNumber)),
        }
    }

    fn name(&mut self) -> Parsed {
        let start = self.pos;
        while self.pos < self.bytes.len()
            && (self.bytes[self.pos].is_ascii_alphanumeric() || self.bytes[self.pos] == b'_')
        {
            self.pos += 1;
        }
        let name = self.text.get(start..self.pos).unwrap_or_default();
        if self.peek() != Some(b'(') {
            if name == "pi" {
                return Ok(Node::Num(std::f64::consts::PI));
            }
            if let Some(f) = Func::from_name(name) {
                return Err((
                    start,
                    ExprErrorKind::FunctionWithoutCall {
                        name: f.name().to_string(),
                    },
                ));
            }
            return (self.resolve)(name)
                .map(Node::Var)
                .map_err(|cause| (start, cause));
        }
        let Some(func) = Func::from_name(name) else {
            return Err((
                start,
                ExprErrorKind::UnknownFunction {
                    name: name.to_string(),
                },
            ));
        };
        self.pos += 1; // '('
        self.enter()?;
        let mut args = vec![self.expr()?];
        while self.peek() == Some(b',') {
            self.pos += 1;
            args.push(self.expr()?);
        }
        self.depth -= 1;
        if self.peek() != Some(b')') {
            return Err((
                self.pos,
                ExprErrorKind::Unclosed {
                    open: start + name.len(),
                    found: self.peek_char(),
                },
            ));
        }
        self.pos += 1;
        if args.len() != func.arity() {
            return Err((
                start,
                ExprErrorKind::WrongArity {
                    function: func.name().to_string(),
                    expected: func.arity(),
                    found: args.len(),
                },
            ));
        }
        Ok(Node::Call(func, args))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use super::super::test_names as vars;

    #[test]
    fn precedence_and_associativity() {
        let x = || Box::new(Node::Var(Var::State(0)));
        let n = |v| Box::new(Node::Num(v));
        assert_eq!(
            parse("-x^2", &vars),
            Ok(Node::Neg(Box::new(Node::Bin(BinOp::Pow, x(), n(2.0)))))
        );
        assert_eq!(
            parse("2^3^x", &vars),
            Ok(Node::Bin(
                BinOp::Pow,
                n(2.0),
                Box::new(Node::Bin(BinOp::Pow, n(3.0), x()))
            ))
        );
        assert_eq!(
            parse("1 - 2 - x", &vars),
            Ok(Node::Bin(
                BinOp::Sub,
                Box::new(Node::Bin(BinOp::Sub, n(1.0), n(2.0))),
                x()
            ))
        );
        assert_eq!(parse(" 1.5e-3 ", &vars), Ok(Node::Num(1.5e-3)));
        assert_eq!(parse(".5", &vars), Ok(Node::Num(0.5)));
    }

    #[test]
    fn errors_point_at_the_token() {
        assert_eq!(parse("x + ", &vars).map_err(|e| e.0), Err(4));
        assert_eq!(parse("x + zz", &vars).map_err(|e| e.0), Err(4));
        assert_eq!(parse("(x", &vars).map_err(|e| e.0), Err(2));
        assert_eq!(parse("x $ y", &vars).map_err(|e| e.0), Err(2));
        assert_eq!(parse("atan2(x)", &vars).map_err(|e| e.0), Err(0));
        assert_eq!(parse("1e", &vars).map_err(|e| e.0), Err(0));
        assert!(matches!(
            parse(&"(".repeat(100), &vars),
            Err((_, ExprErrorKind::TooDeep { .. }))
        ));
    }
}
