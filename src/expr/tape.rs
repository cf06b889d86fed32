//! The evaluator of plant equations: the folded trees of one plant function (all `n` dynamics
//! at once, or one cost) compiled to a flat three-address program over a register file, run
//! without recursion and without allocating, generically over the AD scalar.
//!
//! # Compilation
//!
//! 1. **Values.** Every subtree becomes one value of a straight-line program (static single
//!    assignment), built bottom-up with *hash-consing*: an operation whose operator and operands
//!    were seen before is the earlier value (common subexpressions, within one expression and
//!    across the `n` dynamics, are computed once). The operands of `+` and `*` are put in a
//!    canonical order first, so `k*q` and `q*k` are one value (bitwise exact: IEEE sums and
//!    products commute, and so do the dual numbers' componentwise sums and product rule).
//! 2. **Constants** fold into the instruction that uses them: `a + c`, `a*c`, `a/c`, `c - a`,
//!    `c/a` carry `c` in the instruction, so a constant is never loaded; `a - c` is `a + (-c)`
//!    (the same IEEE operation).
//! 3. **Integer powers** `a^n`, `|n| ≤ 8`, become products by binary exponentiation, the
//!    algorithm of the `f64::powi` library routine (compiler-rt's `__powidf2`: `a^3 = a·(a·a)`,
//!    `a^-n = 1/a^n`), so the `f64` value is bitwise that of `powi` and the powers `a²`, `a⁴`
//!    are shared values too. Other constant exponents are one `powi`/`powf` instruction.
//! 4. **Registers.** The inputs an expression reads (states, controls, parameters, `t`, the
//!    friction force) are copied into registers once per evaluation; a linear scan then assigns
//!    every value a register, reusing the register of a value after its last use, so the file
//!    holds the largest number of simultaneously live values (the outputs stay live to the end).
//!
//! # Evaluation
//!
//! The register file is an array on the call stack of 8, 16, 32 or 64 entries (the smallest
//! that fits; a larger program, a plant with more than 64 live values, runs on a heap buffer
//! allocated per call). Register indices are masked with the array's length (a no-op: the
//! compiler checked them), which removes the bounds checks from the loop. The transcendental
//! functions and general powers are called out of line, which keeps the loop over the
//! arithmetic small at the deep dual levels, where one `Dual<Dual<Dual<f64>>>` sine expands to
//! hundreds of instructions.

use std::collections::HashMap;

use super::compile::{binary, power, unary};
use super::parse::{BinOp, Node};
use super::{ExprErrorKind, Func, Var};
use crate::plant::Scalar;

/// The values an expression reads.
pub(crate) struct Env<'a, T> {
    pub t: f64,
    pub x: &'a [T],
    pub u: &'a [T],
    pub p: &'a [T],
    /// The friction force (read only by plants with exact friction).
    pub f: T,
}

/// Largest register index a program may use (indices are 16-bit).
pub const MAX_REGISTERS: usize = u16::MAX as usize;

/// Exponents up to this magnitude are expanded into products.
const EXPANDED_POWER: u32 = 8;

/// An arithmetic operation cheap enough to be fused with another (see [`Op::Fused`]).
#[derive(Clone, Copy, Debug, PartialEq)]
enum Simple {
    /// `-a`
    Neg,
    /// `a + b`
    Add,
    /// `a - b`
    Sub,
    /// `a * b`
    Mul,
    /// `a / b`
    Div,
    /// `a + c`
    AddC(f64),
    /// `a * c`
    MulC(f64),
    /// `a / c`
    DivC(f64),
    /// `c - a`
    RSubC(f64),
    /// `c / a`
    RDivC(f64),
}

impl Simple {
    /// Whether the operation reads a second register.
    fn binary(self) -> bool {
        matches!(self, Simple::Add | Simple::Sub | Simple::Mul | Simple::Div)
    }
}

/// An operation of the program.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Op {
    /// `c`
    Const(f64),
    /// An arithmetic operation of `a` (and `b`).
    Simple(Simple),
    /// `outer(inner(a, b), c)` when `left`, else `outer(c, inner(a, b))`: two operations in
    /// one instruction, evaluated exactly as the two would be (the same IEEE or dual-number
    /// operations in the same order), for an inner value that nothing else reads.
    Fused(Simple, Simple, bool),
    /// `a^k` by `powi` (constant `k` beyond the expanded range)
    PowI(i32),
    /// `a^c` by `powf` (constant non-integer `c`)
    PowF(f64),
    /// `a^b`
    Pow,
    /// `f(a)`
    Call1(Func),
    /// `f(a, b)`
    Call2(Func),
}

impl Op {
    /// A hashable identity of the operator (with its constant's bits).
    fn key(self) -> (u8, u64) {
        let func = |f: Func| Func::ALL.iter().position(|&g| g == f).unwrap_or(0) as u64;
        match self {
            Op::Const(c) => (0, c.to_bits()),
            Op::Simple(Simple::Neg) => (1, 0),
            Op::Simple(Simple::Add) => (2, 0),
            Op::Simple(Simple::Sub) => (3, 0),
            Op::Simple(Simple::Mul) => (4, 0),
            Op::Simple(Simple::Div) => (5, 0),
            Op::Simple(Simple::AddC(c)) => (6, c.to_bits()),
            Op::Simple(Simple::MulC(c)) => (7, c.to_bits()),
            Op::Simple(Simple::DivC(c)) => (8, c.to_bits()),
            Op::Simple(Simple::RSubC(c)) => (9, c.to_bits()),
            Op::Simple(Simple::RDivC(c)) => (10, c.to_bits()),
            Op::PowI(k) => (11, k as u64),
            Op::PowF(c) => (12, c.to_bits()),
            Op::Pow => (13, 0),
            Op::Call1(f) => (14, func(f)),
            Op::Call2(f) => (15, func(f)),
            // Fused operations are made after the values are shared.
            Op::Fused(..) => (16, 0),
        }
    }

    /// How many of the registers `a`, `b`, `c` the operation reads.
    fn arity(self) -> usize {
        match self {
            Op::Const(_) => 0,
            Op::Simple(s) => 1 + usize::from(s.binary()),
            // (`b` and `c` repeat `a` where the inner or outer operation is unary.)
            Op::Fused(..) => 3,
            Op::Pow | Op::Call2(_) => 2,
            Op::PowI(_) | Op::PowF(_) | Op::Call1(_) => 1,
        }
    }
}

/// One instruction: `r[d] = op(r[a], r[b], r[c])`, where an operand flagged in `flags` is
/// instead the previous instruction's result (kept in a local variable, not read back from the
/// register file), and the result is written to `r[d]` only when [`KEEP`] is set (a later
/// instruction or an output reads it from there).
#[derive(Clone, Copy, Debug, PartialEq)]
struct Ins {
    op: Op,
    d: u16,
    a: u16,
    b: u16,
    c: u16,
    flags: u8,
}

/// Operand `a` (`b`, `c`) is the previous instruction's result.
const PREVIOUS_A: u8 = 1;
const PREVIOUS_B: u8 = 2;
const PREVIOUS_C: u8 = 4;
/// The result is stored in its register.
const KEEP: u8 = 8;

/// How many states, controls and parameters a program's inputs hold: they are loaded into
/// registers `0..states`, then the controls, then the parameters.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Layout {
    pub states: usize,
    pub controls: usize,
    pub parameters: usize,
}

/// A compiled plant function: instructions, the inputs to load and the output registers.
#[derive(Clone, Debug, PartialEq)]
pub struct Tape {
    code: Vec<Ins>,
    layout: Layout,
    time: Option<u16>,
    force: Option<u16>,
    outputs: Vec<u16>,
    registers: usize,
}

/// A value of the straight-line program before register allocation: an input, or an
/// operation of earlier values.
#[derive(Clone, Copy, Debug)]
enum Value {
    Input(Var),
    Op(Op, [u32; 3]),
    /// Fused into the only value that reads it.
    Merged,
}

/// Builds the values of a program from trees, sharing repeated ones.
struct Builder {
    values: Vec<Value>,
    inputs: HashMap<Var, u32>,
    ops: HashMap<(u8, u64, u32, u32), u32>,
}

impl Builder {
    /// A builder whose first values are the inputs of `layout`, in register order.
    fn new(layout: Layout) -> Self {
        let mut b = Builder {
            values: Vec::new(),
            inputs: HashMap::new(),
            ops: HashMap::new(),
        };
        let vars = (0..layout.states)
            .map(Var::State)
            .chain((0..layout.controls).map(Var::Control))
            .chain((0..layout.parameters).map(Var::Param));
        for v in vars {
            b.input(v);
        }
        b
    }

    fn input(&mut self, v: Var) -> u32 {
        if let Some(&id) = self.inputs.get(&v) {
            return id;
        }
        let id = self.values.len() as u32;
        self.values.push(Value::Input(v));
        self.inputs.insert(v, id);
        id
    }

    fn op(&mut self, op: Op, a: u32, b: u32) -> u32 {
        let (a, b) = match op {
            Op::Simple(Simple::Add | Simple::Mul) => (a.min(b), a.max(b)),
            _ => (a, b),
        };
        let (tag, bits) = op.key();
        if let Some(&id) = self.ops.get(&(tag, bits, a, b)) {
            return id;
        }
        let id = self.values.len() as u32;
        self.values.push(Value::Op(op, [a, b, u32::MAX]));
        self.ops.insert((tag, bits, a, b), id);
        id
    }

    fn simple(&mut self, s: Simple, a: u32, b: u32) -> u32 {
        self.op(Op::Simple(s), a, b)
    }

    fn unary(&mut self, op: Op, a: u32) -> u32 {
        self.op(op, a, u32::MAX)
    }

    /// `a^n` for a constant integer `n`.
    fn integer_power(&mut self, a: u32, n: i32) -> u32 {
        if n == 0 {
            // powi(a, 0) is 1 for every a (also NaN), and so is num-dual's.
            return self.constant(1.0);
        }
        if n.unsigned_abs() > EXPANDED_POWER {
            return self.unary(Op::PowI(n), a);
        }
        // compiler-rt's __powidf2: r = 1; loop { if b odd: r *= a; b /= 2; if b == 0 break;
        // a *= a }; return n < 0 ? 1/r : r (with r = 1 * a written as a, which is exact).
        let mut b = n.unsigned_abs();
        let mut base = a;
        let mut r: Option<u32> = None;
        loop {
            if b & 1 == 1 {
                r = Some(match r {
                    None => base,
                    Some(r) => self.simple(Simple::Mul, r, base),
                });
            }
            b >>= 1;
            if b == 0 {
                break;
            }
            base = self.simple(Simple::Mul, base, base);
        }
        let r = r.unwrap_or(base);
        if n < 0 {
            self.unary(Op::Simple(Simple::RDivC(1.0)), r)
        } else {
            r
        }
    }

    fn constant(&mut self, c: f64) -> u32 {
        self.op(Op::Const(c), u32::MAX, u32::MAX)
    }

    fn node(&mut self, node: &Node) -> u32 {
        match node {
            Node::Num(c) => self.constant(*c),
            Node::Var(v) => self.input(*v),
            Node::Neg(a) => match &**a {
                // -(-a) = a, exactly.
                Node::Neg(inner) => self.node(inner),
                a => {
                    let a = self.node(a);
                    self.unary(Op::Simple(Simple::Neg), a)
                }
            },
            Node::Bin(op, a, b) => self.binary(*op, a, b),
            Node::Call(Func::Pow, args) if args.len() == 2 => {
                self.binary(BinOp::Pow, &args[0], &args[1])
            }
            Node::Call(f, args) => match args.as_slice() {
                [a] => {
                    let a = self.node(a);
                    self.unary(Op::Call1(*f), a)
                }
                [a, b] => {
                    let (a, b) = (self.node(a), self.node(b));
                    self.op(Op::Call2(*f), a, b)
                }
                // The parser checks every arity.
                _ => self.constant(f64::NAN),
            },
        }
    }

    fn binary(&mut self, op: BinOp, a: &Node, b: &Node) -> u32 {
        let immediate = |s: Simple, this: &mut Self, x: &Node| {
            let x = this.node(x);
            this.unary(Op::Simple(s), x)
        };
        match (op, a, b) {
            (BinOp::Add, x, Node::Num(c)) | (BinOp::Add, Node::Num(c), x) => {
                immediate(Simple::AddC(*c), self, x)
            }
            (BinOp::Sub, x, Node::Num(c)) => immediate(Simple::AddC(-*c), self, x),
            (BinOp::Sub, Node::Num(c), x) => immediate(Simple::RSubC(*c), self, x),
            (BinOp::Mul, x, Node::Num(c)) | (BinOp::Mul, Node::Num(c), x) => {
                immediate(Simple::MulC(*c), self, x)
            }
            (BinOp::Div, x, Node::Num(c)) => immediate(Simple::DivC(*c), self, x),
            (BinOp::Div, Node::Num(c), x) => immediate(Simple::RDivC(*c), self, x),
            (BinOp::Pow, x, Node::Num(n)) => {
                let x = self.node(x);
                if n.fract() == 0.0 && n.abs() <= 64.0 {
                    self.integer_power(x, *n as i32)
                } else {
                    self.unary(Op::PowF(*n), x)
                }
            }
            (op, a, b) => {
                let (a, b) = (self.node(a), self.node(b));
                let op = match op {
                    BinOp::Add => Op::Simple(Simple::Add),
                    BinOp::Sub => Op::Simple(Simple::Sub),
                    BinOp::Mul => Op::Simple(Simple::Mul),
                    BinOp::Div => Op::Simple(Simple::Div),
                    BinOp::Pow => Op::Pow,
                };
                self.op(op, a, b)
            }
        }
    }

    /// Fuses each simple operation whose only reader is a simple operation into that reader
    /// (the reader's first operand preferred), in program order.
    fn fuse(&mut self, outputs: &[u32]) {
        let mut uses = vec![0usize; self.values.len()];
        for v in &self.values {
            if let Value::Op(op, args) = v {
                for &a in &args[..op.arity()] {
                    uses[a as usize] += 1;
                }
            }
        }
        for &o in outputs {
            uses[o as usize] += 1;
        }
        for i in 0..self.values.len() {
            let Value::Op(Op::Simple(outer), [x, y, _]) = self.values[i] else {
                continue;
            };
            let candidates = if outer.binary() {
                vec![(x, y, true), (y, x, false)]
            } else {
                vec![(x, x, true)]
            };
            for (inner_id, other, left) in candidates {
                let Value::Op(Op::Simple(inner), [a, b, _]) = self.values[inner_id as usize] else {
                    continue;
                };
                if uses[inner_id as usize] != 1 {
                    continue;
                }
                // Fixed places (a, b, c), an operand the operation does not read repeating `a`.
                let b = if inner.binary() { b } else { a };
                let c = if outer.binary() { other } else { a };
                let args = [a, b, c];
                self.values[i] = Value::Op(Op::Fused(inner, outer, left), args);
                self.values[inner_id as usize] = Value::Merged;
                break;
            }
        }
    }
}

impl Tape {
    /// Compiles folded trees into one program with one output per tree, reading the inputs of
    /// `layout` (and `t` and the friction force, when a tree names them); an error when the
    /// program would need more than [`MAX_REGISTERS`] registers.
    pub(crate) fn compile(trees: &[&Node], layout: Layout) -> Result<Self, ExprErrorKind> {
        let mut builder = Builder::new(layout);
        let outputs: Vec<u32> = trees.iter().map(|t| builder.node(t)).collect();
        builder.fuse(&outputs);
        let values = builder.values;
        // The last instruction (value index) that reads each value; outputs live to the end.
        let end = values.len();
        let mut last = vec![None::<usize>; values.len()];
        for (i, v) in values.iter().enumerate() {
            if let Value::Op(op, args) = v {
                for &o in &args[..op.arity()] {
                    last[o as usize] = Some(i);
                }
            }
        }
        for &o in &outputs {
            last[o as usize] = Some(end);
        }
        let mut reg = vec![0u16; values.len()];
        let mut free: Vec<u16> = Vec::new();
        let mut count = 0usize;
        let mut allocate = |free: &mut Vec<u16>| -> Result<u16, ExprErrorKind> {
            if let Some(r) = free.pop() {
                return Ok(r);
            }
            if count >= MAX_REGISTERS {
                return Err(ExprErrorKind::TooLarge {
                    limit: MAX_REGISTERS,
                });
            }
            count += 1;
            Ok((count - 1) as u16)
        };
        let mut tape = Tape {
            code: Vec::new(),
            layout,
            time: None,
            force: None,
            outputs: Vec::new(),
            registers: 0,
        };
        // Inputs are loaded before the first instruction: the states, controls and parameters
        // into registers 0, 1, … in that order (they are the first values), then `t` and `F`.
        for (i, v) in values.iter().enumerate() {
            if let Value::Input(var) = *v {
                let r = allocate(&mut free)?;
                reg[i] = r;
                match var {
                    Var::Time => tape.time = Some(r),
                    Var::Friction => tape.force = Some(r),
                    Var::State(_) | Var::Control(_) | Var::Param(_) => {}
                }
            }
        }
        // (value, instruction) in program order, and whether anything reads a value from its
        // register (rather than as the previous result).
        let mut emitted: Vec<(usize, usize)> = Vec::new();
        let mut from_register = vec![false; values.len()];
        // The register of an input that nothing reads is free from the start.
        for (i, v) in values.iter().enumerate() {
            if matches!(v, Value::Input(_)) && last[i].is_none() {
                free.push(reg[i]);
            }
        }
        for (i, v) in values.iter().enumerate() {
            let Value::Op(op, args) = *v else { continue };
            let args = &args[..op.arity()];
            // Operands whose last use this is give their registers back before the result is
            // placed: the instruction reads its operands before it writes.
            for (j, &o) in args.iter().enumerate() {
                if last[o as usize] == Some(i) && !args[..j].contains(&o) {
                    free.push(reg[o as usize]);
                }
            }
            let d = allocate(&mut free)?;
            reg[i] = d;
            let r = |j: usize| args.get(j).map_or(0, |&o| reg[o as usize]);
            // An operand that the previous instruction computed is taken from it directly.
            let previous = emitted.last().map(|&(v, _)| v as u32);
            let mut flags = 0;
            for (j, bit) in [PREVIOUS_A, PREVIOUS_B, PREVIOUS_C].into_iter().enumerate() {
                match args.get(j) {
                    Some(&o) if Some(o) == previous => flags |= bit,
                    Some(&o) => from_register[o as usize] = true,
                    None => {}
                }
            }
            emitted.push((i, tape.code.len()));
            tape.code.push(Ins {
                op,
                d,
                a: r(0),
                b: r(1),
                c: r(2),
                flags,
            });
            if last[i].is_none() {
                free.push(d);
            }
        }
        for &o in &outputs {
            from_register[o as usize] = true;
        }
        for &(v, k) in &emitted {
            if from_register[v] {
                tape.code[k].flags |= KEEP;
            }
        }
        tape.outputs = outputs.iter().map(|&o| reg[o as usize]).collect();
        tape.registers = count;
        Ok(tape)
    }

    /// Number of instructions (the loads of the inputs not counted).
    pub fn len(&self) -> usize {
        self.code.len()
    }

    /// Whether the program has no instruction (its outputs are inputs or nothing).
    pub fn is_empty(&self) -> bool {
        self.code.is_empty()
    }

    /// Number of registers: the most values live at once, inputs included.
    pub fn registers(&self) -> usize {
        self.registers
    }

    /// Evaluates the program into `out` (one entry per output; a shorter `out` receives the
    /// leading ones). A name whose index lies outside its slice reads NaN.
    pub(crate) fn eval<T: Scalar>(&self, env: &Env<'_, T>, out: &mut [T]) {
        match self.registers {
            0..=8 => self.run(env, &mut [T::from(0.0); 8], out),
            9..=16 => self.run(env, &mut [T::from(0.0); 16], out),
            17..=32 => self.run(env, &mut [T::from(0.0); 32], out),
            33..=64 => self.run(env, &mut [T::from(0.0); 64], out),
            n => self.run(env, &mut Heap(vec![T::from(0.0); n]), out),
        }
    }

    /// Evaluates a program with one output.
    pub(crate) fn eval_one<T: Scalar>(&self, env: &Env<'_, T>) -> T {
        let mut out = [T::from(0.0)];
        self.eval(env, &mut out);
        out[0]
    }

    #[inline(always)]
    fn run<T: Scalar, R: Registers<T>>(&self, env: &Env<'_, T>, r: &mut R, out: &mut [T]) {
        let Layout {
            states,
            controls,
            parameters,
        } = self.layout;
        r.load(0, states, env.x);
        r.load(states, controls, env.u);
        r.load(states + controls, parameters, env.p);
        if let Some(d) = self.time {
            r.set(d, T::from(env.t));
        }
        if let Some(d) = self.force {
            r.set(d, env.f);
        }
        // The previous instruction's result, read in place of a register where it is an
        // operand (no store and reload through memory on a chain of operations).
        let mut previous = T::from(0.0);
        for ins in &self.code {
            let f = ins.flags;
            let operand = |bit: u8, i: u16| if f & bit != 0 { previous } else { r.get(i) };
            let a = operand(PREVIOUS_A, ins.a);
            let v = match ins.op {
                Op::Simple(s) => simple(s, a, operand(PREVIOUS_B, ins.b)),
                Op::Fused(inner, outer, left) => {
                    let t = simple(inner, a, operand(PREVIOUS_B, ins.b));
                    let c = operand(PREVIOUS_C, ins.c);
                    if left {
                        simple(outer, t, c)
                    } else {
                        simple(outer, c, t)
                    }
                }
                Op::Const(c) => T::from(c),
                Op::PowI(k) => powi(a, k),
                Op::PowF(c) => powf(a, c),
                Op::Pow => pow(a, operand(PREVIOUS_B, ins.b)),
                Op::Call1(f) => call1(f, a),
                Op::Call2(f) => call2(f, a, operand(PREVIOUS_B, ins.b)),
            };
            if f & KEEP != 0 {
                r.set(ins.d, v);
            }
            previous = v;
        }
        for (o, &s) in out.iter_mut().zip(&self.outputs) {
            *o = r.get(s);
        }
    }
}

#[inline(always)]
fn simple<T: Scalar>(s: Simple, a: T, b: T) -> T {
    match s {
        Simple::Neg => -a,
        Simple::Add => a + b,
        Simple::Sub => a - b,
        Simple::Mul => a * b,
        Simple::Div => a / b,
        Simple::AddC(c) => a + c,
        Simple::MulC(c) => a * c,
        Simple::DivC(c) => a / c,
        Simple::RSubC(c) => T::from(c) - a,
        Simple::RDivC(c) => T::from(c) / a,
    }
}

// The calls that expand to much code at the deep dual levels stay out of the loop.
#[inline(never)]
fn powi<T: Scalar>(a: T, k: i32) -> T {
    a.powi(k)
}

#[inline(never)]
fn powf<T: Scalar>(a: T, c: f64) -> T {
    a.powf(c)
}

#[inline(never)]
fn pow<T: Scalar>(a: T, b: T) -> T {
    power(a, b)
}

#[inline(never)]
fn call1<T: Scalar>(f: Func, a: T) -> T {
    unary(f, a)
}

#[inline(never)]
fn call2<T: Scalar>(f: Func, a: T, b: T) -> T {
    binary(f, a, b)
}

/// A register file.
trait Registers<T: Scalar> {
    fn get(&self, i: u16) -> T;
    fn set(&mut self, i: u16, v: T);
    /// `count` values of `src` into registers `first..`, NaN for those `src` lacks.
    fn load(&mut self, first: usize, count: usize, src: &[T]);
}

/// The body of [`Registers::load`] over a slice of registers.
#[inline(always)]
fn load_into<T: Scalar>(regs: &mut [T], src: &[T]) {
    let n = regs.len().min(src.len());
    regs[..n].copy_from_slice(&src[..n]);
    regs[n..].fill(T::from(f64::NAN));
}

/// A file on the call stack. `N` is a power of two and the compiler checked every index
/// against the register count, so masking with `N - 1` changes no index; it lets the optimiser
/// drop the bounds checks.
impl<T: Scalar, const N: usize> Registers<T> for [T; N] {
    #[inline(always)]
    fn get(&self, i: u16) -> T {
        self[i as usize & (N - 1)]
    }
    #[inline(always)]
    fn set(&mut self, i: u16, v: T) {
        self[i as usize & (N - 1)] = v;
    }
    #[inline(always)]
    fn load(&mut self, first: usize, count: usize, src: &[T]) {
        // Element by element through the mask: no bounds checks, and no call of `memcpy`
        // (which a plain copy loop becomes) for a handful of values.
        match src.get(..count) {
            Some(src) => {
                for (i, v) in src.iter().enumerate() {
                    self[(first + i) & (N - 1)] = *v;
                }
            }
            None => {
                if let Some(regs) = self.get_mut(first..first + count) {
                    load_into(regs, src);
                }
            }
        }
    }
}

/// A file on the heap, for programs with more than 64 live values.
struct Heap<T>(Vec<T>);

impl<T: Scalar> Registers<T> for Heap<T> {
    #[inline(always)]
    fn get(&self, i: u16) -> T {
        self.0[i as usize]
    }
    #[inline(always)]
    fn set(&mut self, i: u16, v: T) {
        self.0[i as usize] = v;
    }
    #[inline(always)]
    fn load(&mut self, first: usize, count: usize, src: &[T]) {
        if let Some(regs) = self.0.get_mut(first..first + count) {
            load_into(regs, src);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::compile::fold;
    use super::super::parse::parse;
    use super::*;

    fn vars(name: &str) -> Result<Var, ExprErrorKind> {
        match name {
            "x" => Ok(Var::State(0)),
            "y" => Ok(Var::State(1)),
            "u" => Ok(Var::Control(0)),
            "k" => Ok(Var::Param(0)),
            "t" => Ok(Var::Time),
            _ => Err(ExprErrorKind::UnknownName {
                name: name.into(),
                available: vec![],
            }),
        }
    }

    fn tape(texts: &[&str]) -> Tape {
        let trees: Vec<Node> = texts
            .iter()
            .map(|s| fold(parse(s, &vars).expect("parses")))
            .collect();
        Tape::compile(&trees.iter().collect::<Vec<_>>(), LAYOUT).expect("compiles")
    }

    const LAYOUT: Layout = Layout {
        states: 2,
        controls: 1,
        parameters: 1,
    };

    fn value(text: &str, x: f64, u: f64) -> f64 {
        let env = Env {
            t: 0.5,
            x: &[x, 0.25],
            u: &[u],
            p: &[3.0],
            f: 0.0,
        };
        tape(&[text]).eval_one(&env)
    }

    #[test]
    fn evaluates_like_rust() {
        let (x, u) = (0.7_f64, -1.3_f64);
        let cases: [(&str, f64); 17] = [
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
            ("tanh(-807.5 + x) + tanh(30*x)", -1.0 + 1.0),
            (
                "x^-3 + u^7 + x^0 + x^12",
                1.0 / x.powi(3) + u.powi(7) + 1.0 + x.powi(12),
            ),
            ("--x + y*y - y^2", x),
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
    fn integer_powers_are_bitwise_powi() {
        for x in [0.7_f64, -1.3, 3.1e5, -2.5e-7, 1.0 + 1e-12] {
            for n in -8..=8 {
                let v = value(&format!("x^{n}"), x, 0.0);
                assert_eq!(v.to_bits(), x.powi(n).to_bits(), "{x}^{n}");
            }
        }
    }

    #[test]
    fn shares_subexpressions_and_reuses_registers() {
        // (-k*x - k*x^3 + u)/k: eight operations (Neg Mul | Mul Mul Mul | Sub Add Div) in
        // four fused instructions: (-k)*x, (x*x)*x, a - k*b, (c + u)/k.
        assert_eq!(tape(&["(-k*x - k*x^3 + u)/k"]).len(), 4);
        // k*x and x*k are one value, read twice (so not fused).
        assert_eq!(tape(&["k*x + x*k"]).len(), 2);
        // sin(x) once for both outputs, cos(x) once, their product once.
        let t = tape(&["sin(x) + cos(x)*sin(x)", "sin(x)*cos(x) - 1"]);
        assert_eq!(t.len(), 5);
        // ((x + x) + x) + x: two instructions; the four inputs' registers, reused.
        let sum = tape(&["x + x + x + x"]);
        assert_eq!((sum.len(), sum.registers()), (2, 4));
        // x^4 = (x*x)*(x*x), x^2 the shared x*x: x*x, then (x2*x2) + x2 fused.
        assert_eq!(tape(&["x^4 + x^2"]).len(), 2);
        assert_eq!(tape(&["2*3 + 4"]).len(), 1);
        // An output that is an input needs no instruction.
        assert!(tape(&["y"]).is_empty());
    }

    #[test]
    fn many_live_values_run_on_the_heap() {
        // A long sum needs few registers: each term is computed just before it is added.
        let terms: Vec<String> = (1..=100).map(|i| format!("sin({i}*x)")).collect();
        let text = format!("({})", terms.join(") + ("));
        let wide = tape(&[text.as_str()]);
        let expected: f64 = (1..=100).map(|i| (f64::from(i) * 0.7).sin()).sum();
        let v = value(&text, 0.7, 0.0);
        assert!(wide.registers() <= 6, "{}", wide.registers());
        assert!((v - expected).abs() < 1e-12);
        // Many outputs are live to the end.
        let outputs: Vec<String> = (1..=80).map(|i| format!("{i}*x")).collect();
        let refs: Vec<&str> = outputs.iter().map(String::as_str).collect();
        let many = tape(&refs);
        assert!(many.registers() > 64);
        let mut out = vec![0.0; 80];
        let env = Env {
            t: 0.0,
            x: &[0.5],
            u: &[],
            p: &[],
            f: 0.0,
        };
        many.eval(&env, &mut out);
        for (i, o) in out.iter().enumerate() {
            assert_eq!(*o, (i + 1) as f64 * 0.5);
        }
    }
}
