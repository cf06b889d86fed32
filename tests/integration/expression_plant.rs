//! Plants given as equations ([`desens::expr`]): the paper's test cases written as problem files
//! against the built-in Rust plants, the pendulum of the problem-file docs, AD against finite
//! differences, a table of bad files, random expressions that must never panic, and the CLI.

use desens::expr::{Equations, ExprError, ExprErrorKind, ExprPlant};
use desens::plant::Plant;
use desens::problem_file::{CaseProblem, ProblemFile, Solver};
use desens::robust::{RobustOptions, solve_robust};
use desens::shooting::Guess;
use desens::solution::Solution;
use num_dual::Dual;
use proptest::prelude::*;
use std::path::{Path, PathBuf};
use std::process::Command;

fn example(name: &str) -> ProblemFile {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("examples/problems")
        .join(name);
    ProblemFile::load(&path).expect("the example parses")
}

/// Solves a file's problem: nominal directly, desensitized by the σ-chain.
fn solve(file: &ProblemFile) -> Solution {
    let built = file.build().expect("valid");
    let Solver::Shooting(shooting) = &built.solver else {
        panic!("shooting")
    };
    let robust = !file.desensitize.is_empty();
    macro_rules! go {
        ($p:expr) => {
            if robust {
                solve_robust($p, shooting, &RobustOptions::default())
                    .expect("solves")
                    .robust
            } else {
                shooting.solve($p, &Guess::Default).expect("solves")
            }
        };
    }
    let s = match &built.problem {
        CaseProblem::MassSpring(p) => go!(p),
        CaseProblem::FlexibleLink(p) => go!(p),
        CaseProblem::Equations(p) => go!(p),
    };
    assert!(s.converged(), "{:?}", s.termination);
    s
}

fn relative(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs()
}

#[test]
fn test_case_one_as_equations_gives_the_built_in_costs() {
    let mut expr = example("mass_spring_equations.json");
    let mut rust = ProblemFile::for_case(desens::problem_file::Case::MassSpring);
    let (je, jr) = (solve(&expr).cost, solve(&rust).cost);
    assert!(relative(je, jr) < 1e-10, "nominal {je} vs {jr}");
    assert!((jr - 0.58069024).abs() < 5e-9);
    expr.desensitize = vec!["k".into()];
    rust.desensitize = vec!["k".into()];
    let (je, jr) = (solve(&expr).cost, solve(&rust).cost);
    assert!(relative(je, jr) < 1e-10, "robust {je} vs {jr}");
    assert!((jr - 69.982408).abs() < 5e-6);
}

#[test]
fn test_case_two_smoothed_as_equations_gives_the_built_in_cost() {
    let expr = example("flexible_link_tanh_equations.json");
    let rust = ProblemFile::for_case(desens::problem_file::Case::FlexibleLink);
    let (je, jr) = (solve(&expr).cost, solve(&rust).cost);
    assert!(relative(je, jr) < 1e-10, "nominal {je} vs {jr}");
}

#[test]
fn the_pendulum_converges_nominal_and_robust_from_the_default_guess() {
    let mut file = example("pendulum.json");
    let plant = file.expression_plant().expect("valid");
    assert!(plant.control_affine() && plant.cost_quadratic_in_control());
    assert_eq!(plant.parameter_names(), ["b", "g", "l"]);
    let robust = solve(&file);
    assert_eq!(robust.desensitized, ["l"]);
    let CaseProblem::Equations(robust_problem) = file.problem().expect("valid") else {
        unreachable!()
    };
    file.desensitize.clear();
    let nominal = solve(&file);
    // S(tf) = 0: the terminal state does not move to first order with l. Check by re-simulating
    // each plan's control on pendulums with l = 1 + δ: the nominal plan's end state moves by
    // O(δ), the robust plan's by O(δ²) (halving δ quarters it).
    let CaseProblem::Equations(nominal_problem) = file.problem().expect("valid") else {
        unreachable!()
    };
    let options = desens::integrate::IntegratorOptions {
        rtol: 1e-12,
        atol: 1e-12,
        ..Default::default()
    };
    let target = [std::f64::consts::FRAC_PI_2, 0.0];
    let miss = |problem: &desens::problem::Problem<ExprPlant>, plan: &Solution, delta: f64| {
        let mut p = plant.nominal_parameters();
        p[2] *= 1.0 + delta;
        let tr = desens::simulate::feed_forward(problem, plan, &p, plan.tf, &options)
            .expect("re-simulates");
        let xf = tr.last_state().expect("has a last state").clone();
        (xf[0] - target[0]).hypot(xf[1] - target[1])
    };
    let (delta, half) = (1e-3, 5e-4);
    let (n1, n2) = (
        miss(&nominal_problem, &nominal, delta),
        miss(&nominal_problem, &nominal, half),
    );
    let (r1, r2) = (
        miss(&robust_problem, &robust, delta),
        miss(&robust_problem, &robust, half),
    );
    println!(
        "pendulum, end-state miss at δl = 1e-3 / 5e-4: nominal {n1:.3e} / {n2:.3e}, robust {r1:.3e} / {r2:.3e}"
    );
    assert!(
        miss(&robust_problem, &robust, 0.0) < 1e-8,
        "the plan arrives"
    );
    assert!(
        (n1 / n2 - 2.0).abs() < 0.1,
        "nominal: first order, {n1:e} / {n2:e}"
    );
    assert!(
        (r1 / r2 - 4.0).abs() < 0.4,
        "robust: second order, {r1:e} / {r2:e}"
    );
    assert!(r1 < 0.05 * n1, "robust miss {r1:e} vs nominal {n1:e}");
    assert!(
        nominal.cost < robust.cost,
        "{} {}",
        nominal.cost,
        robust.cost
    );
    // u* = -λ_w for L = u²/2 and f affine in u with unit gain.
    let lambda = nominal.initial_costate();
    let u0 = nominal.control(&nominal_problem, nominal.t0).expect("u*");
    assert!((u0[0] + lambda[1]).abs() < 1e-9, "{u0} {lambda}");
}

#[test]
fn ad_derivatives_of_an_expression_plant_match_finite_differences() {
    let plant = ExprPlant::new(
        &Equations {
            states: vec!["a".into(), "b".into()],
            controls: vec!["u".into()],
            parameters: vec![("k".into(), 1.3)],
            dynamics: vec![
                "sin(a)*cos(b) + tan(a/3) + exp(-b^2) + log(1 + a^2) + sqrt(2 + b) + abs(a - 2) + u*k".into(),
                "tanh(a) + sinh(b/2) + cosh(a/2) + atan(b) + atan2(a, b + 3) + min(a, b) + max(a, 2*b) + pow(1.5 + a^2, b) + sign(a)*u^2 + t*k^3 - a/k".into(),
            ],
            running_cost: "u^2 + a*b".into(),
            terminal_cost: Some("a^2*b".into()),
        },
        "plant",
    )
    .expect("valid");
    assert!(!plant.control_affine());
    let (x, u, p, t) = ([0.4, -0.35], [0.8], [1.3], 0.25);
    let f = |x: &[f64], u: &[f64], p: &[f64]| {
        let mut dx = [0.0; 2];
        plant.dynamics(t, x, u, p, &mut dx);
        dx
    };
    // One direction through (x, u, p) at a time.
    for dir in 0..4 {
        let e = |i: usize| if i == dir { 1.0 } else { 0.0 };
        let xd = [Dual::new(x[0], e(0)), Dual::new(x[1], e(1))];
        let ud = [Dual::new(u[0], e(2))];
        let pd = [Dual::new(p[0], e(3))];
        let mut dx = [Dual::from(0.0); 2];
        plant.dynamics(t, &xd, &ud, &pd, &mut dx);
        let h = 1e-6;
        let shift = |s: f64| {
            let xs = [x[0] + s * e(0), x[1] + s * e(1)];
            f(&xs, &[u[0] + s * e(2)], &[p[0] + s * e(3)])
        };
        let (fp, fm) = (shift(h), shift(-h));
        for i in 0..2 {
            let fd = (fp[i] - fm[i]) / (2.0 * h);
            assert!(
                (dx[i].eps - fd).abs() < 1e-7 * fd.abs().max(1.0),
                "∂f{i}/∂z{dir}: AD {} vs FD {fd}",
                dx[i].eps
            );
        }
    }
    // Second derivative of the running cost in u by nested duals: 2.
    let ud: [Dual<Dual<f64>>; 1] = [Dual::new(Dual::new(0.8, 1.0), Dual::new(1.0, 0.0))];
    let xd: [Dual<Dual<f64>>; 2] = [Dual::from(0.4), Dual::from(-0.35)];
    let l = plant.running_cost(t, &xd, &ud);
    assert!((l.eps.eps - 2.0).abs() < 1e-14);
    assert!((plant.terminal_cost(&x) - 0.16 * -0.35).abs() < 1e-15);
}

/// A pendulum file with one field replaced.
fn pendulum_with(field: &str, value: serde_json::Value) -> String {
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/problems/pendulum.json"),
    )
    .expect("reads");
    let mut v: serde_json::Value = serde_json::from_str(&text).expect("json");
    let mut target = &mut v;
    let parts: Vec<&str> = field.split('.').collect();
    for part in &parts[..parts.len() - 1] {
        target = &mut target[*part];
    }
    target[parts[parts.len() - 1]] = value;
    v.to_string()
}

#[test]
fn bad_plant_equations_are_typed_errors_that_name_the_field_and_position() {
    use serde_json::json;
    // (field, replacement, substrings the message must contain)
    let table: Vec<(&str, serde_json::Value, Vec<&str>)> = vec![
        (
            "plant.dynamics",
            json!(["w", "-(g/l)*sin(th) - b*w + uu"]),
            vec!["plant.dynamics[1]", "column 24", "unknown name \"uu\""],
        ),
        (
            "plant.dynamics",
            json!(["w", "-(g/l)*sinn(th)"]),
            vec!["plant.dynamics[1]", "column 8", "unknown function \"sinn\""],
        ),
        (
            "plant.dynamics",
            json!(["w", "-(g/l*sin(th)"]),
            vec!["plant.dynamics[1]", "not closed"],
        ),
        (
            "plant.dynamics",
            json!(["w", "g +* th"]),
            vec!["plant.dynamics[1]", "column 4", "unexpected '*'"],
        ),
        (
            "plant.dynamics",
            json!(["w", "g th"]),
            vec!["plant.dynamics[1]", "column 3", "unexpected 't'"],
        ),
        (
            "plant.dynamics",
            json!(["w", ""]),
            vec!["plant.dynamics[1]", "empty"],
        ),
        (
            "plant.dynamics",
            json!(["w", "atan2(th)"]),
            vec!["atan2 takes 2 argument(s), found 1"],
        ),
        (
            "plant.dynamics",
            json!(["w", "sin + 1"]),
            vec!["is a function"],
        ),
        ("plant.dynamics", json!(["w", "1.2.3"]), vec!["column 4"]),
        (
            "plant.dynamics",
            json!(["w", "θ + 1"]),
            vec!["column 1", "unexpected 'θ'"],
        ),
        (
            "plant.dynamics",
            json!(["w"]),
            vec!["plant.dynamics", "expected 2 expressions", "found 1"],
        ),
        (
            "plant.running_cost",
            json!("0.5*u^2 + q"),
            vec!["plant.running_cost", "unknown name \"q\""],
        ),
        (
            "plant.terminal_cost",
            json!("u^2"),
            vec!["plant.terminal_cost", "cannot appear here"],
        ),
        (
            "plant.states",
            json!(["th", "th"]),
            vec!["plant.states[1]", "already declared as plant.states[0]"],
        ),
        (
            "plant.controls",
            json!(["w"]),
            vec!["plant.controls[0]", "already declared"],
        ),
        (
            "plant.states",
            json!(["t", "w"]),
            vec!["plant.states[0]", "reserved"],
        ),
        (
            "plant.controls",
            json!(["sin"]),
            vec!["plant.controls[0]", "reserved"],
        ),
        (
            "plant.states",
            json!(["th'", "w"]),
            vec!["plant.states[0]", "not a valid name"],
        ),
        (
            "desensitize",
            json!(["L"]),
            vec![
                "desensitize[0]",
                "\"L\" is not a declared parameter",
                "b, g, l",
            ],
        ),
        (
            "plant.output",
            json!("x"),
            vec!["plant.output", "unknown name \"x\""],
        ),
        (
            "plant.case",
            json!("mass-spring"),
            vec!["plant.states", "built-in case"],
        ),
        (
            "plant.dynamics",
            json!(["w", &"(".repeat(200)]),
            vec!["nests too deeply"],
        ),
    ];
    for (field, value, needles) in table {
        let text = pendulum_with(field, value.clone());
        let file = ProblemFile::from_json(&text, "t").expect("parses");
        let err = file
            .build()
            .expect_err(&format!("{field} = {value} must be rejected"));
        let message = err.to_string();
        for needle in needles {
            assert!(
                message.contains(needle),
                "{field} = {value}: {needle:?} not in {message:?}"
            );
        }
        assert!(matches!(err, desens::error::Error::Equations(_)), "{err:?}");
    }
    // Positions: byte offset and 1-based column, counted in characters.
    let err = ExprPlant::new(
        &Equations {
            states: vec!["x".into()],
            controls: vec!["u".into()],
            parameters: vec![],
            dynamics: vec!["/* ü */ x".into()],
            running_cost: "u".into(),
            terminal_cost: None,
        },
        "plant",
    )
    .expect_err("a comment is not an expression");
    assert!(
        matches!(
            err,
            ExprError::Expression {
                offset: 0,
                column: 1,
                cause: ExprErrorKind::Unexpected(Some('/')),
                ..
            }
        ),
        "{err:?}"
    );
    // A parameter given twice is a parse error naming the field.
    let text = r#"{"plant": {"states": ["x"], "controls": ["u"], "parameters": {"a": 1, "a": 2},
        "dynamics": ["u"], "running_cost": "u^2"}, "tf": 1, "initial": [0], "terminal": [1]}"#;
    let err = ProblemFile::from_json(text, "t").expect_err("duplicate key");
    assert!(
        err.to_string().contains("plant.parameters")
            && err.to_string().contains("duplicate parameter \"a\""),
        "{err}"
    );
}

/// A random expression over the names `x y u k t`, all operators and functions, with random
/// spacing and occasional garbage characters.
fn expression() -> impl Strategy<Value = String> {
    let leaf = prop_oneof![
        Just("x".to_string()),
        Just("y".to_string()),
        Just("u".to_string()),
        Just("k".to_string()),
        Just("t".to_string()),
        Just("pi".to_string()),
        (-1e3..1e3f64).prop_map(|v| format!("{v}")),
        Just("0".to_string()),
        Just("1e308".to_string()),
    ];
    leaf.prop_recursive(6, 64, 3, |inner| {
        let funcs = desens::expr::Func::ALL.map(|f| (f.name(), f.arity()));
        prop_oneof![
            (
                inner.clone(),
                prop::sample::select(vec!["+", "-", "*", "/", "^"]),
                inner.clone()
            )
                .prop_map(|(a, op, b)| format!("{a} {op} {b}")),
            inner.clone().prop_map(|a| format!("-({a})")),
            inner.clone().prop_map(|a| format!("({a})")),
            (
                prop::sample::select(funcs.to_vec()),
                inner.clone(),
                inner.clone()
            )
                .prop_map(|((name, arity), a, b)| if arity == 1 {
                    format!("{name}({a})")
                } else {
                    format!("{name}({a}, {b})")
                }),
        ]
    })
}

fn random_plant(text: &str) -> Result<ExprPlant, ExprError> {
    ExprPlant::new(
        &Equations {
            states: vec!["x".into(), "y".into()],
            controls: vec!["u".into()],
            parameters: vec![("k".into(), 2.0)],
            dynamics: vec![text.into(), "u".into()],
            running_cost: text.replace('k', "2"),
            terminal_cost: None,
        },
        "plant",
    )
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 300, rng_seed: proptest::test_runner::RngSeed::Fixed(0x05EE_D300), ..ProptestConfig::default() })]

    #[test]
    fn random_expressions_never_panic(text in expression(), cut in 0usize..200, junk in "[ -~]{0,3}") {
        // The whole expression, a prefix of it, and garbage spliced in.
        let mut variants = vec![text.clone()];
        let at = text.char_indices().map(|(i, _)| i).nth(cut).unwrap_or(text.len());
        variants.push(text[..at].to_string());
        variants.push(format!("{}{junk}{}", &text[..at], &text[at..]));
        for v in variants {
            if let Ok(plant) = random_plant(&v) {
                let mut dx = [0.0; 2];
                plant.dynamics(0.3, &[0.5, -1.5], &[0.25], &[2.0], &mut dx);
                let mut dd: [Dual<Dual<f64>>; 2] = [Dual::from(0.0); 2];
                let xd: [Dual<Dual<f64>>; 2] = [Dual::new(Dual::new(0.5, 1.0), Dual::new(1.0, 0.0)), Dual::from(-1.5)];
                plant.dynamics(0.3, &xd, &[Dual::from(0.25)], &[Dual::from(2.0)], &mut dd);
                // The AD value is the plain value.
                // Bit-equal except where the dual evaluates a power through exp(y ln x): to round-off.
                let (a, b) = (dd[0].re.re, dx[0]);
                prop_assert!(
                    a == b || (a.is_nan() && b.is_nan()) || (a - b).abs() <= 1e-12 * b.abs().max(1.0),
                    "AD value {a} vs plain {b}"
                );
                let _ = plant.running_cost(0.3, &xd, &[Dual::from(0.25)]);
            }
        }
    }

    #[test]
    fn random_bytes_never_panic_the_parser(text in "\\PC{0,40}") {
        let _ = random_plant(&text);
    }
}

fn desens_cli(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_desens"))
        .args(args)
        .env_remove("RUST_BACKTRACE")
        .output()
        .expect("the desens binary runs")
}

fn scratch(name: &str) -> PathBuf {
    let dir =
        Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("expr-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

#[test]
fn the_cli_solves_an_equation_file_and_writes_the_complete_problem() {
    let out = scratch("pendulum");
    let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/problems/pendulum.json");
    let o = desens_cli(&[
        "solve",
        "--problem",
        file.to_str().expect("utf-8"),
        "--out",
        out.to_str().expect("utf-8"),
    ]);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let back = ProblemFile::load(&out.join("problem.json")).expect("reads back");
    assert_eq!(
        back,
        ProblemFile::load(&file)
            .expect("parses")
            .completed()
            .expect("valid")
    );
    // simulate finds problem.json beside the plan and perturbs by name.
    let o = desens_cli(&[
        "simulate",
        "--plan",
        out.join("solution.json").to_str().expect("utf-8"),
        "--perturb",
        "l=1.1",
    ]);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(String::from_utf8_lossy(&o.stdout).contains("l = 1.1"));

    // A built-in case: every default written out.
    let out = scratch("case");
    let o = desens_cli(&[
        "solve",
        "--case",
        "mass-spring",
        "--out",
        out.to_str().expect("utf-8"),
    ]);
    assert_eq!(o.status.code(), Some(0));
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("problem.json")).expect("written"))
            .expect("json");
    assert_eq!(v["initial"], serde_json::json!([0.0, 1.0]));
    assert_eq!(v["terminal"], serde_json::json!([0.0, 0.0]));
    assert_eq!(
        v["plant"]["parameters"],
        serde_json::json!({"k": 1.0, "m": 1.0})
    );
}

#[test]
fn a_bad_expression_exits_2_before_anything_is_written() {
    let dir = scratch("bad");
    std::fs::create_dir_all(&dir).expect("mkdir");
    let file = dir.join("bad.json");
    std::fs::write(
        &file,
        pendulum_with(
            "plant.dynamics",
            serde_json::json!(["w", "-(g/l)*sin(th) + uu"]),
        ),
    )
    .expect("write");
    let out = dir.join("out");
    let o = desens_cli(&[
        "solve",
        "--problem",
        file.to_str().expect("utf-8"),
        "--out",
        out.to_str().expect("utf-8"),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("plant.dynamics[1]") && err.contains("column 18"),
        "{err}"
    );
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert!(!out.exists());
}

/// The cart–spring–payload plant of `desens::cases::cart_friction` as a problem file with an
/// exact friction block.
fn cart_problem() -> desens::problem_file::FrictionProblem {
    example("cart_friction.json")
        .friction_problem()
        .expect("valid")
        .expect("an exact friction block")
}

/// Peak spring deflection `|x_c - x_p|` over 10 s after tf on the event-driven plant with `k`.
fn cart_peak(
    problem: &desens::problem_file::FrictionProblem,
    plan: &desens::friction::plan::FrictionPlan<desens::friction::ExprFrictionPlant>,
    k: f64,
) -> f64 {
    use desens::analysis::{Output, ResidualWindow};
    let file = example("cart_friction.json");
    let names = file.parameter_names();
    let mut p = file.parameter_values().expect("valid");
    p[names.iter().position(|n| n == "k").expect("k")] = k;
    let window = ResidualWindow {
        output: file.response_output().expect("valid"),
        duration: 10.0,
    };
    assert!(
        matches!(&window.output, Output::Linear(c) if c == &[1.0, 0.0, -1.0, 0.0]),
        "{:?}",
        window.output
    );
    problem
        .evaluate(plan, &p, &window)
        .expect("simulates")
        .0
        .peak
}

#[test]
fn the_cart_with_exact_friction_as_a_file_plans_like_the_built_in_case() {
    use desens::friction::plan::ArcMode;
    use desens::problem_file::SavedFrictionPlan;
    let problem = cart_problem();
    let plan = problem.plan().expect("plans");
    // The built-in case's nominal J (tests/integration/cart_friction.rs), to 1e-8 relative.
    assert!(
        relative(plan.cost, 0.9192676450) < 1e-8,
        "J = {:.12}",
        plan.cost
    );
    let structure = plan.structure();
    assert_eq!(structure.len(), 1);
    assert_eq!(structure[0].mode, ArcMode::Forward);
    assert!(plan.residual_norm < 1e-8);
    // Exact on the event-driven plant at the nominal k = 2, a real vibration at k = 2.4.
    let peak = cart_peak(&problem, &plan, 2.0);
    assert!(peak <= 1e-6, "peak at k = 2: {peak:e}");
    assert!(cart_peak(&problem, &plan, 2.4) > 1e-3);
    // A saved plan restores to the same control and the same residual.
    let saved = SavedFrictionPlan::new(&plan, &problem.task.desensitize);
    let text = serde_json::to_string(&saved).expect("serializes");
    let back: SavedFrictionPlan = serde_json::from_str(&text).expect("reads");
    let restored = problem.restore(&back).expect("restores");
    for t in [0.0, 0.7, 1.9, 2.999] {
        assert_eq!(restored.control(t), plan.control(t), "u({t})");
    }
    assert_eq!(
        cart_peak(&problem, &restored, 2.4),
        cart_peak(&problem, &plan, 2.4)
    );
}

#[test]
fn bad_friction_blocks_are_typed_errors_that_name_the_field() {
    use serde_json::json;
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/problems/cart_friction.json"),
    )
    .expect("reads");
    let base: serde_json::Value = serde_json::from_str(&text).expect("json");
    let with = |path: &[&str], value: serde_json::Value| {
        let mut v = base.clone();
        let mut target = &mut v;
        for part in &path[..path.len() - 1] {
            target = &mut target[*part];
        }
        target[path[path.len() - 1]] = value;
        v.to_string()
    };
    let f = |key| ["plant", "friction", key];
    let dynamics = |row: &str| json!(["v_c", row, "v_p", "k*(x_c - x_p)/m"]);
    let table: Vec<(String, Vec<&str>)> = vec![
        (
            with(&f("slip_velocity"), json!("v")),
            vec![
                "plant.friction.slip_velocity",
                "unknown name \"v\"",
                "x_c, v_c, x_p, v_p",
            ],
        ),
        (
            with(&f("stiction"), json!(0.3)),
            vec![
                "plant.friction.stiction",
                "at least the Coulomb level 0.4",
                "0.3",
            ],
        ),
        (
            with(&f("coulomb"), json!("mu")),
            vec![
                "plant.friction.coulomb",
                "\"mu\" is not a declared parameter",
            ],
        ),
        (
            with(&f("coulomb"), json!(0.0)),
            vec!["plant.friction.coulomb", "finite and positive"],
        ),
        (
            with(&f("force"), json!("k")),
            vec![
                "plant.friction.force",
                "already declared as plant.parameters.k",
            ],
        ),
        (
            with(&f("force"), json!("v_p")),
            vec![
                "plant.friction.force",
                "already declared as plant.states[3]",
            ],
        ),
        (
            with(&f("force"), json!("sign")),
            vec!["plant.friction.force", "reserved"],
        ),
        (
            with(&f("force"), json!("Ff")),
            vec!["plant.dynamics[1]", "unknown name \"F\"", "Ff"],
        ),
        (
            with(&["plant", "dynamics"], dynamics("(u - k*(x_c - x_p))/M")),
            vec![
                "plant.friction.force",
                "does not appear in plant.dynamics[1]",
            ],
        ),
        (
            with(
                &["plant", "dynamics"],
                dynamics("(u - k*(x_c - x_p) - F^2)/M"),
            ),
            vec!["plant.dynamics[1]", "affine in the friction force"],
        ),
        (
            with(
                &["plant", "dynamics"],
                dynamics("(u - k*(x_c - x_p) - tanh(F))/M"),
            ),
            vec!["plant.dynamics[1]", "affine in the friction force"],
        ),
        (
            with(
                &["plant", "dynamics"],
                dynamics("(u*sin(t) - k*(x_c - x_p) - F)/M"),
            ),
            vec![
                "plant.dynamics[1]",
                "\"t\" cannot appear here",
                "time-invariant",
            ],
        ),
        (
            with(&["plant", "running_cost"], json!("0.5*u^2 + F")),
            vec!["plant.running_cost", "in the dynamics only"],
        ),
        (
            with(&["terminal"], json!([1.0, 0.0, "free", 0.0])),
            vec!["terminal[2]", "rest to rest"],
        ),
        (
            with(&["terminal"], json!([1.0, 0.5, 1.0, 0.0])),
            vec!["terminal[1]", "slip velocity must be 0"],
        ),
        (with(&["t0"], json!(1.0)), vec!["t0", "starts at t0 = 0"]),
        (
            with(&["desensitize"], json!(["K"])),
            vec!["desensitize[0]", "\"K\" is not a declared parameter"],
        ),
        (
            with(&["plant", "output"], json!("x_c*x_p")),
            vec!["plant.output", "not a linear combination"],
        ),
    ];
    for (text, needles) in table {
        let file = ProblemFile::from_json(&text, "t").expect("parses");
        let err = file
            .friction_problem()
            .expect_err(&format!("{text} must be rejected"));
        assert!(err.is_input(), "{err:?}");
        let message = err.to_string();
        for needle in needles {
            assert!(message.contains(needle), "{needle:?} not in {message:?}");
        }
        // The one-problem path refuses the file as well, with the same message first.
        let err = file.build().expect_err("rejected");
        assert!(err.to_string().contains(&message), "{err}");
    }
    // Parse errors inside the block name the key.
    let text = with(
        &["plant", "friction"],
        json!({"slip_velocity": "v_c", "coulomb": "Fc", "force": "F", "level": 1}),
    );
    let err = ProblemFile::from_json(&text, "t").expect_err("unknown key");
    assert!(
        err.to_string().contains("plant.friction")
            && err.to_string().contains("unknown field `level`"),
        "{err}"
    );
    let text = with(
        &["plant", "friction"],
        json!({"slip_velocity": "v_c", "coulomb": [0.4], "force": "F"}),
    );
    let err = ProblemFile::from_json(&text, "t").expect_err("bad level");
    assert!(
        err.to_string().contains("coulomb")
            && err
                .to_string()
                .contains("a number or the name of a parameter"),
        "{err}"
    );
    // A smoothed model is still the flexible link's; an exact block is not a case's.
    let text = with(&["plant", "friction"], json!({"tanh": {"eps": 1.0}}));
    let err = ProblemFile::from_json(&text, "t")
        .expect("parses")
        .build()
        .expect_err("not for equations");
    assert!(err.to_string().contains("plant.friction"), "{err}");
    let text = r#"{"plant": {"case": "mass-spring", "friction": {"slip_velocity": "v", "coulomb": 1, "force": "F"}}, "tf": 2}"#;
    let err = ProblemFile::from_json(text, "t")
        .expect("parses")
        .build()
        .expect_err("not for a case");
    assert!(
        err.to_string().contains("plant.friction")
            && err.to_string().contains("exact friction block"),
        "{err}"
    );
}

#[test]
fn the_cli_plans_the_cart_with_exact_friction_and_simulates_it_on_the_event_driven_plant() {
    let out = scratch("cart");
    let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/problems/cart_friction.json");
    let o = desens_cli(&[
        "solve",
        "--problem",
        file.to_str().expect("utf-8"),
        "--out",
        out.to_str().expect("utf-8"),
    ]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(stdout.contains("J = 0.91926764"), "{stdout}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).expect("written"))
            .expect("json");
    assert!(relative(report["cost"].as_f64().expect("cost"), 0.9192676450) < 1e-8);
    assert_eq!(report["arcs"][0]["mode"], "forward");
    let back = ProblemFile::load(&out.join("problem.json")).expect("reads back");
    assert_eq!(back.plant.parameters.len(), 5);
    assert!(back.plant.exact_friction().is_some());
    let plan = out.join("friction_plan.json");
    let simulate = |extra: &[&str]| {
        let mut args = vec![
            "simulate",
            "--plan",
            plan.to_str().expect("utf-8"),
            "--window",
            "10",
        ];
        args.extend_from_slice(extra);
        desens_cli(&args)
    };
    let peak = |o: &std::process::Output| -> f64 {
        let s = String::from_utf8_lossy(&o.stdout).to_string();
        let at = s.find("peak ").unwrap_or_else(|| panic!("{s}")) + 5;
        s[at..]
            .split(',')
            .next()
            .expect("number")
            .trim()
            .parse()
            .expect("a number")
    };
    let o = simulate(&[]);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(peak(&o) <= 1e-6, "{}", String::from_utf8_lossy(&o.stdout));
    let o = simulate(&["--perturb", "k=2.4"]);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(peak(&o) > 1e-3);
    let o = simulate(&["--perturb", "q=1"]);
    assert_eq!(o.status.code(), Some(2));
    // sweep does not take an exact-friction plant: status 2, one line naming the field.
    let o = desens_cli(&[
        "sweep",
        "--problem",
        file.to_str().expect("utf-8"),
        "--parameter",
        "k",
        "--points",
        "3",
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("plant.friction"), "{err}");
    // A bad friction block exits 2 before anything is written.
    let dir = scratch("cart-bad");
    std::fs::create_dir_all(&dir).expect("mkdir");
    let bad = dir.join("bad.json");
    let text = std::fs::read_to_string(&file)
        .expect("reads")
        .replace("\"Fs\": 0.4", "\"Fs\": 0.2");
    std::fs::write(&bad, text).expect("write");
    let target = dir.join("out");
    let o = desens_cli(&[
        "solve",
        "--problem",
        bad.to_str().expect("utf-8"),
        "--out",
        target.to_str().expect("utf-8"),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("plant.friction.stiction"), "{err}");
    assert!(!target.exists());
}
