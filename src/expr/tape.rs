//! The evaluator of plant equations: the folded trees of one plant function (all `n` dynamics
//! at once, or one cost) compiled to a flat program over a register file and an accumulator,
//! run without recursion and without allocating, generically over the AD scalar.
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
//!    (the same IEEE operation); `a*1`, `a/1` and `a - 0` are `a` (exactly, also for the dual
//!    numbers).
//! 3. **Integer powers** `a^n`, `|n| ≤ 8`, become products by binary exponentiation, the
//!    algorithm of the `f64::powi` library routine (compiler-rt's `__powidf2`: `a^3 = a·(a·a)`,
//!    `a^-n = 1/a^n`), so the `f64` value is bitwise that of `powi` and the powers `a²`, `a⁴`
//!    are shared values too. Other constant exponents are one `powi`/`powf` instruction.
//! 4. **Operand forms.** Each arithmetic instruction says in its operation code where its
//!    operands are: a register, the *accumulator* (the previous instruction's result, held in a
//!    local variable, so a chain such as `((a·b)·c + u)/m` never goes through memory), or the
//!    instruction's constant. One `match` on the code per instruction, no test per operand.
//! 5. **Registers.** The inputs an expression reads (states, controls, parameters, `t`, the
//!    friction force) are copied into registers once per evaluation. Every instruction writes
//!    its result to its register; a linear scan assigns the registers, keeping a value's only as
//!    long as a later instruction (or an output) reads it from there, so the file holds the
//!    largest number of simultaneously live values (the outputs stay live to the end).
//!
//! # Evaluation
//!
//! The register file is an array on the call stack of 8, 16, 32, 64 or 256 entries (the
//! smallest that fits; a plant with more than 256 live values, which needs more than 256
//! inputs and outputs, runs on a heap buffer allocated per call). Register indices are masked
//! with the array's length (a no-op: the compiler checked them), which removes the bounds
//! checks from the loop without unsafe code. The transcendental functions and general powers
//! are called out of line, which keeps the loop over the arithmetic small at the deep dual
//! levels, where one `Dual<Dual<Dual<f64>>>` sine expands to hundreds of instructions.

use std::collections::HashMap;

use super::compile::{WithConstant, binary, binary_power, power, unary, with_constant};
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
pub(super) const EXPANDED_POWER: u32 = 8;

/// An arithmetic operation of one or two values, or of a value and a constant.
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

/// An operation of the straight-line program.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Op {
    /// `c`
    Const(f64),
    /// An arithmetic operation of `a` (and `b`).
    Simple(Simple),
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
        }
    }

    /// How many operands the operation reads.
    fn arity(self) -> usize {
        match self {
            Op::Const(_) => 0,
            Op::Simple(Simple::Add | Simple::Sub | Simple::Mul | Simple::Div) => 2,
            Op::Pow | Op::Call2(_) => 2,
            Op::Simple(_) | Op::PowI(_) | Op::PowF(_) | Op::Call1(_) => 1,
        }
    }
}

/// The operation code of an instruction, naming where each operand is: `R` the register `a`
/// (a second one: `b`), `A` the accumulator (the previous instruction's result), `K` the
/// instruction's constant `k`. `AddAR` is `acc + r[b]`, `SubRA` is `r[a] - acc`, `RSubKA` is
/// `k - acc`; the calls read registers.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Code {
    AddRR,
    AddAR,
    AddAA,
    SubRR,
    SubAR,
    SubRA,
    MulRR,
    MulAR,
    MulAA,
    DivRR,
    DivAR,
    DivRA,
    NegR,
    NegA,
    AddKR,
    AddKA,
    MulKR,
    MulKA,
    DivKR,
    DivKA,
    RSubKR,
    RSubKA,
    RDivKR,
    RDivKA,
    /// `k`
    Const,
    /// `r[a]^k`, `k` an integer
    PowI,
    /// `r[a]^k`
    PowF,
    /// `r[a]^r[b]`
    Pow,
    /// `f(r[a])`
    Call1(Func),
    /// `f(r[a], r[b])`
    Call2(Func),
}

/// One instruction: `acc = code(…)`, then `r[d] = acc` (16 bytes).
#[derive(Clone, Copy, Debug, PartialEq)]
struct Ins {
    code: Code,
    d: u16,
    a: u16,
    b: u16,
    k: f64,
}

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
    Op(Op, [u32; 2]),
}

/// The code of an operation whose operands are the values `args`, when `previous` is the
/// value the instruction before computed (in the accumulator), with the operands it reads from
/// registers (as values, in the places `a`, `b`) and its constant.
fn select(op: Op, [x, y]: [u32; 2], previous: Option<u32>) -> (Code, [Option<u32>; 2], f64) {
    let acc = |v: u32| previous == Some(v);
    // A one-operand form: from the accumulator or from register `a`.
    let one = |from_acc: Code, from_reg: Code, k: f64| {
        if acc(x) {
            (from_acc, [None, None], k)
        } else {
            (from_reg, [Some(x), None], k)
        }
    };
    // Two operands. `commutes`: `acc ∘ r` also serves `r ∘ acc` (bitwise the same).
    let two = |rr: Code, ar: Code, aa: Option<Code>, ra: Option<Code>| match (acc(x), acc(y)) {
        (true, true) => match aa {
            Some(aa) => (aa, [None, None], 0.0),
            None => (ar, [None, Some(y)], 0.0),
        },
        (true, false) => (ar, [None, Some(y)], 0.0),
        (false, true) => match ra {
            Some(ra) => (ra, [Some(x), None], 0.0),
            None => (ar, [None, Some(x)], 0.0),
        },
        (false, false) => (rr, [Some(x), Some(y)], 0.0),
    };
    match op {
        Op::Const(c) => (Code::Const, [None, None], c),
        Op::Simple(s) => match s {
            Simple::Add => two(Code::AddRR, Code::AddAR, Some(Code::AddAA), None),
            Simple::Mul => two(Code::MulRR, Code::MulAR, Some(Code::MulAA), None),
            Simple::Sub => two(Code::SubRR, Code::SubAR, None, Some(Code::SubRA)),
            Simple::Div => two(Code::DivRR, Code::DivAR, None, Some(Code::DivRA)),
            Simple::Neg => one(Code::NegA, Code::NegR, 0.0),
            Simple::AddC(c) => one(Code::AddKA, Code::AddKR, c),
            Simple::MulC(c) => one(Code::MulKA, Code::MulKR, c),
            Simple::DivC(c) => one(Code::DivKA, Code::DivKR, c),
            Simple::RSubC(c) => one(Code::RSubKA, Code::RSubKR, c),
            Simple::RDivC(c) => one(Code::RDivKA, Code::RDivKR, c),
        },
        Op::PowI(n) => (Code::PowI, [Some(x), None], f64::from(n)),
        Op::PowF(c) => (Code::PowF, [Some(x), None], c),
        Op::Pow => (Code::Pow, [Some(x), Some(y)], 0.0),
        Op::Call1(f) => (Code::Call1(f), [Some(x), None], 0.0),
        Op::Call2(f) => (Code::Call2(f), [Some(x), Some(y)], 0.0),
    }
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
        // `a*1`, `a/1` and `a + (-0)` are `a` exactly (also for NaN and -0, and for the dual
        // numbers, whose parts are scaled by 1 or have -0 added).
        match op {
            Op::Simple(Simple::MulC(c) | Simple::DivC(c)) if c == 1.0 => return a,
            Op::Simple(Simple::AddC(c)) if c == 0.0 && c.is_sign_negative() => return a,
            _ => {}
        }
        let (a, b) = match op {
            Op::Simple(Simple::Add | Simple::Mul) => (a.min(b), a.max(b)),
            _ => (a, b),
        };
        let (tag, bits) = op.key();
        if let Some(&id) = self.ops.get(&(tag, bits, a, b)) {
            return id;
        }
        let id = self.values.len() as u32;
        self.values.push(Value::Op(op, [a, b]));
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
        let r = binary_power(a, n.unsigned_abs(), |x, y| self.simple(Simple::Mul, x, y));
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
        if let Some((form, x)) = with_constant(op, a, b) {
            let x = self.node(x);
            let simple = |s: Simple| Op::Simple(s);
            return match form {
                WithConstant::Add(c) => self.unary(simple(Simple::AddC(c)), x),
                WithConstant::RSub(c) => self.unary(simple(Simple::RSubC(c)), x),
                WithConstant::Mul(c) => self.unary(simple(Simple::MulC(c)), x),
                WithConstant::Div(c) => self.unary(simple(Simple::DivC(c)), x),
                WithConstant::RDiv(c) => self.unary(simple(Simple::RDivC(c)), x),
                WithConstant::IntegerPower(n) => self.integer_power(x, n),
                WithConstant::PowF(c) => self.unary(Op::PowF(c), x),
            };
        }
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

impl Tape {
    /// Compiles folded trees into one program with one output per tree, reading the inputs of
    /// `layout` (and `t` and the friction force, when a tree names them); an error when the
    /// program would need more than [`MAX_REGISTERS`] registers.
    pub(crate) fn compile(trees: &[&Node], layout: Layout) -> Result<Self, ExprErrorKind> {
        let mut builder = Builder::new(layout);
        let outputs: Vec<u32> = trees.iter().map(|t| builder.node(t)).collect();
        let values = builder.values;
        // Only the operations an output depends on are computed.
        let mut needed = vec![false; values.len()];
        for &o in &outputs {
            needed[o as usize] = true;
        }
        for i in (0..values.len()).rev() {
            if let (true, Value::Op(op, args)) = (needed[i], values[i]) {
                for &a in &args[..op.arity()] {
                    needed[a as usize] = true;
                }
            }
        }
        // The instructions in value order, each with its operand form: (value, code, the
        // values it reads from registers, constant).
        let mut program: Vec<(usize, Code, [Option<u32>; 2], f64)> = Vec::new();
        let mut previous = None;
        for (i, v) in values.iter().enumerate() {
            if let (true, Value::Op(op, args)) = (needed[i], *v) {
                let (code, from, k) = select(op, args, previous);
                program.push((i, code, from, k));
                previous = Some(i as u32);
            }
        }
        // The last instruction that reads each value from its register; outputs live to the end.
        let end = program.len();
        let mut last = vec![None::<usize>; values.len()];
        for (j, (_, _, from, _)) in program.iter().enumerate() {
            for &o in from.iter().flatten() {
                last[o as usize] = Some(j);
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
            code: Vec::with_capacity(program.len()),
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
        // The register of an input that nothing reads is free from the start.
        for (i, v) in values.iter().enumerate() {
            if matches!(v, Value::Input(_)) && last[i].is_none() {
                free.push(reg[i]);
            }
        }
        for (j, &(i, code, from, k)) in program.iter().enumerate() {
            // Operands whose last register read this is give their registers back before the
            // result is placed: the instruction reads its operands before it writes.
            if let Some(a) = from[0].filter(|&a| last[a as usize] == Some(j)) {
                free.push(reg[a as usize]);
            }
            if let Some(b) = from[1].filter(|&b| last[b as usize] == Some(j) && from[0] != Some(b))
            {
                free.push(reg[b as usize]);
            }
            let d = allocate(&mut free)?;
            reg[i] = d;
            // A result read only from the accumulator (or not at all) leaves its register free
            // for the next instruction: writing it there is harmless.
            if last[i].is_none() {
                free.push(d);
            }
            let at = |o: Option<u32>| o.map_or(0, |o| reg[o as usize]);
            tape.code.push(Ins {
                code,
                d,
                a: at(from[0]),
                b: at(from[1]),
                k,
            });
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
        let zero = T::from(0.0);
        match self.registers {
            0..=8 => self.run(env, &mut [zero; 8], out),
            9..=16 => self.run(env, &mut [zero; 16], out),
            17..=32 => self.run(env, &mut [zero; 32], out),
            33..=64 => self.run(env, &mut [zero; 64], out),
            65..=256 => self.run(env, &mut [zero; 256], out),
            n => self.run(env, &mut Heap(vec![zero; n]), out),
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
        // The previous instruction's result, read in place of a register where the code says
        // so (no store and reload through memory on a chain of operations).
        let mut acc = T::from(0.0);
        for ins in &self.code {
            let (a, b, k) = (ins.a, ins.b, ins.k);
            acc = match ins.code {
                Code::AddRR => r.get(a) + r.get(b),
                Code::AddAR => acc + r.get(b),
                Code::AddAA => acc + acc,
                Code::SubRR => r.get(a) - r.get(b),
                Code::SubAR => acc - r.get(b),
                Code::SubRA => r.get(a) - acc,
                Code::MulRR => r.get(a) * r.get(b),
                Code::MulAR => acc * r.get(b),
                Code::MulAA => acc * acc,
                Code::DivRR => r.get(a) / r.get(b),
                Code::DivAR => acc / r.get(b),
                Code::DivRA => r.get(a) / acc,
                Code::NegR => -r.get(a),
                Code::NegA => -acc,
                Code::AddKR => r.get(a) + k,
                Code::AddKA => acc + k,
                Code::MulKR => r.get(a) * k,
                Code::MulKA => acc * k,
                Code::DivKR => r.get(a) / k,
                Code::DivKA => acc / k,
                Code::RSubKR => T::from(k) - r.get(a),
                Code::RSubKA => T::from(k) - acc,
                Code::RDivKR => T::from(k) / r.get(a),
                Code::RDivKA => T::from(k) / acc,
                Code::Const => T::from(k),
                Code::PowI => powi(r.get(a), k as i32),
                Code::PowF => powf(r.get(a), k),
                Code::Pow => pow(r.get(a), r.get(b)),
                Code::Call1(f) => call1(f, r.get(a)),
                Code::Call2(f) => call2(f, r.get(a), r.get(b)),
            };
            r.set(ins.d, acc);
        }
        for (o, &s) in out.iter_mut().zip(&self.outputs) {
            *o = r.get(s);
        }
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

/// A file on the heap, for programs with more than 256 live values (checked accesses; the
/// compiler's indices are all in range).
struct Heap<T>(Vec<T>);

impl<T: Scalar> Registers<T> for Heap<T> {
    #[inline(always)]
    fn get(&self, i: u16) -> T {
        self.0.get(i as usize).copied().unwrap_or(T::from(f64::NAN))
    }
    #[inline(always)]
    fn set(&mut self, i: u16, v: T) {
        if let Some(r) = self.0.get_mut(i as usize) {
            *r = v;
        }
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

    use super::super::test_names as vars;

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
        // (-k*x - k*x^3 + u)/k: eight operations (Neg Mul | Mul Mul Mul | Sub Add Div), every
        // one but x*x and the subtraction reading the previous result from the accumulator.
        let t = tape(&["(-k*x - k*x^3 + u)/k"]);
        use Code::*;
        let codes: Vec<Code> = t.code.iter().map(|i| i.code).collect();
        assert_eq!(
            codes,
            [NegR, MulAR, MulRR, MulAR, MulAR, SubRA, AddAR, DivAR]
        );
        // k*x and x*k are one value, added to itself from the accumulator.
        let t = tape(&["k*x + x*k"]);
        assert_eq!(
            t.code.iter().map(|i| i.code).collect::<Vec<_>>(),
            [MulRR, AddAA]
        );
        // sin(x) once for both outputs, cos(x) once, their product once.
        let t = tape(&["sin(x) + cos(x)*sin(x)", "sin(x)*cos(x) - 1"]);
        assert_eq!(t.len(), 5);
        // ((x + x) + x) + x: three instructions; the four inputs' registers, reused.
        let sum = tape(&["x + x + x + x"]);
        assert_eq!((sum.len(), sum.registers()), (3, 4));
        // x^4 = (x*x)*(x*x), x^2 the shared x*x: x*x, its square, the sum.
        let t = tape(&["x^4 + x^2"]);
        assert_eq!(
            t.code.iter().map(|i| i.code).collect::<Vec<_>>(),
            [MulRR, MulAA, AddAR]
        );
        assert_eq!(tape(&["2*3 + 4"]).len(), 1);
        // Multiplying or dividing by 1 and subtracting 0 are no instructions.
        assert_eq!(tape(&["(x*1)/1 - 0"]).len(), 0);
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
        // Many outputs are live to the end: 80 on the largest stack file, 300 on the heap.
        let env = Env {
            t: 0.0,
            x: &[0.5],
            u: &[],
            p: &[],
            f: 0.0,
        };
        for (n, registers) in [(80, 65..=256), (300, 257..=usize::MAX)] {
            let outputs: Vec<String> = (1..=n).map(|i| format!("{i}*x")).collect();
            let refs: Vec<&str> = outputs.iter().map(String::as_str).collect();
            let many = tape(&refs);
            assert!(
                registers.contains(&many.registers()),
                "{}",
                many.registers()
            );
            let mut out = vec![0.0; n];
            many.eval(&env, &mut out);
            for (i, o) in out.iter().enumerate() {
                assert_eq!(*o, (i + 1) as f64 * 0.5);
            }
        }
    }
}
