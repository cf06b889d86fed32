//! A table of bad inputs across the library API, the problem file and the command line, each
//! with the specific error it must give.

use desens::analysis::{
    AnalysisError, Output, ResidualWindow, Window, residual_spectrum, residual_vibration,
    with_parameter,
};
use desens::cases::mass_spring::MassSpring;
use desens::collocation::{Collocation, CollocationError, CollocationOptions, InitialMesh};
use desens::continuation::{ContinuationError, ContinuationOptions};
use desens::error::{Error, FileError, ProblemError, ShootingError};
use desens::integrate::IntegratorOptions;
use desens::nonlinear::{NonlinearError, NonlinearOptions};
use desens::pmp::PmpError;
use desens::problem::{Boundary, ProblemBuilder};
use desens::problem_file::{ProblemFile, solution_from_json};
use desens::shooting::{Guess, MultipleShooting, Nodes, ShootingOptions};
use desens::simulate::Trajectory;
use desens::solution::{Solution, SolutionDefect, SolutionError};
use nalgebra::DVector;
use std::process::Command;

/// The spring–mass problem with a twist applied to its builder.
fn build(
    f: impl FnOnce(ProblemBuilder<MassSpring>) -> ProblemBuilder<MassSpring>,
) -> Result<(), ProblemError> {
    let b = ProblemBuilder::new(MassSpring::default())
        .horizon(0.0, 2.0)
        .initial_state(&[0.0, 1.0])
        .final_state(&[0.0, 0.0]);
    f(b).build().map(|_| ())
}

fn shooting(options: ShootingOptions) -> Result<(), ShootingError> {
    MultipleShooting::new(options).map(|_| ())
}

fn parse(text: &str) -> Result<ProblemFile, FileError> {
    ProblemFile::from_json(text, "problem.json")
}

/// A problem file with `extra` spliced into its top-level object.
fn file_with(extra: &str) -> String {
    format!(r#"{{"plant": {{"case": "mass-spring"}}, "tf": 2.0{extra}}}"#)
}

fn build_file(text: &str) -> Result<(), Error> {
    parse(text).map_err(Error::from)?.build().map(|_| ())
}

/// The CLI's status and stderr.
fn cli(args: &[&str]) -> (Option<i32>, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_desens"))
        .args(args)
        .output()
        .expect("runs");
    (
        o.status.code(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

type Check = Box<dyn Fn() -> Result<(), String>>;

/// The nominal spring–mass plan (a valid solution to break).
fn nominal_plan() -> Result<Solution, String> {
    let p = desens::cases::mass_spring::problem(false).map_err(|e| e.to_string())?;
    MultipleShooting::default()
        .solve(&p, &Guess::Default)
        .map_err(|e| e.to_string())
}

/// `x = [sin t, cos t]` on `[0, 1]`, 11 steps.
fn two_state_trajectory() -> Trajectory {
    let mut tr = Trajectory::default();
    for i in 0..=10 {
        let t = 0.1 * i as f64;
        tr.times.push(t);
        tr.states.push(DVector::from_vec(vec![t.sin(), t.cos()]));
        tr.derivatives
            .push(DVector::from_vec(vec![t.cos(), -t.sin()]));
    }
    tr
}

/// Passes when `outcome` matches; otherwise describes what came instead.
fn expect<T: std::fmt::Debug, E: std::fmt::Debug>(
    outcome: Result<T, E>,
    ok: impl Fn(&E) -> bool,
) -> Result<(), String> {
    match outcome {
        Err(e) if ok(&e) => Ok(()),
        other => Err(format!("got {other:?}")),
    }
}

fn cli_says(args: &'static [&'static str], needle: &'static str) -> Check {
    Box::new(move || {
        let (code, err) = cli(args);
        if code == Some(2) && err.contains(needle) && err.trim_end().lines().count() == 1 {
            Ok(())
        } else {
            Err(format!("status {code:?}, stderr {err:?}"))
        }
    })
}

fn table() -> Vec<(&'static str, Check)> {
    let problem = || desens::cases::mass_spring::problem(true).expect("valid");
    vec![
        // --- problem building -------------------------------------------------------------
        (
            "NaN in the initial state",
            Box::new(|| {
                expect(build(|b| b.initial_state(&[0.0, f64::NAN])), |e| {
                    matches!(
                        e,
                        ProblemError::NonFinite {
                            what: "initial conditions",
                            index: 1
                        }
                    )
                })
            }),
        ),
        (
            "final state of the wrong dimension",
            Box::new(|| {
                expect(build(|b| b.final_state(&[0.0, 0.0, 0.0])), |e| {
                    matches!(
                        e,
                        ProblemError::DimensionMismatch {
                            what: "terminal conditions",
                            expected: 2,
                            found: 3
                        }
                    )
                })
            }),
        ),
        (
            "tf <= t0",
            Box::new(|| {
                expect(build(|b| b.horizon(1.0, 1.0)), |e| {
                    matches!(e, ProblemError::EmptyHorizon { .. })
                        && e.to_string().contains("tf must be greater than t0")
                })
            }),
        ),
        (
            "infinite horizon",
            Box::new(|| {
                expect(build(|b| b.horizon(0.0, f64::INFINITY)), |e| {
                    matches!(
                        e,
                        ProblemError::NonFinite {
                            what: "horizon",
                            ..
                        }
                    )
                })
            }),
        ),
        (
            "unknown parameter to desensitize",
            Box::new(|| {
                expect(
                    build(|b| b.desensitize(&["stiffness"])),
                    |e| matches!(e, ProblemError::UnknownParameter { name, .. } if name == "stiffness"),
                )
            }),
        ),
        (
            "parameter desensitized twice",
            Box::new(|| {
                expect(build(|b| b.desensitize(&["k", "k"])), |e| {
                    matches!(e, ProblemError::DuplicateParameter { .. })
                })
            }),
        ),
        (
            "parameter vector of the wrong length",
            Box::new(|| {
                expect(build(|b| b.parameters(&[1.0])), |e| {
                    matches!(
                        e,
                        ProblemError::DimensionMismatch {
                            what: "parameters",
                            ..
                        }
                    )
                })
            }),
        ),
        (
            "infinite parameter",
            Box::new(|| {
                expect(build(|b| b.parameters(&[1.0, f64::NEG_INFINITY])), |e| {
                    matches!(
                        e,
                        ProblemError::NonFinite {
                            what: "parameters",
                            index: 1
                        }
                    )
                })
            }),
        ),
        (
            "zero mass: the dynamics are not finite",
            Box::new(|| {
                expect(
                    build(|b| b.parameters(&[1.0, 0.0])),
                    |e| matches!(e, ProblemError::NonFinite { what, .. } if what.contains("dynamics")),
                )
            }),
        ),
        (
            "a free initial state given as NaN boundary list",
            Box::new(|| {
                expect(
                    build(|b| b.initial(vec![Boundary::Free, Boundary::Fixed(f64::NAN)])),
                    |e| matches!(e, ProblemError::NonFinite { index: 1, .. }),
                )
            }),
        ),
        // --- solver options ---------------------------------------------------------------
        (
            "nonpositive Newton tolerance",
            Box::new(|| {
                let options = ShootingOptions {
                    nonlinear: NonlinearOptions {
                        tolerance: 0.0,
                        ..Default::default()
                    },
                    ..Default::default()
                };
                expect(shooting(options), |e| {
                    matches!(
                        e,
                        ShootingError::Nonlinear(NonlinearError::InvalidOption {
                            name: "tolerance",
                            ..
                        })
                    )
                })
            }),
        ),
        (
            "zero shooting intervals",
            Box::new(|| {
                let options = ShootingOptions {
                    nodes: Nodes::Uniform(0),
                    ..Default::default()
                };
                expect(shooting(options), |e| {
                    matches!(e, ShootingError::InvalidOption { name: "nodes", .. })
                })
            }),
        ),
        (
            "absurdly many shooting intervals",
            Box::new(move || {
                let solver = MultipleShooting {
                    options: ShootingOptions {
                        nodes: Nodes::Uniform(usize::MAX),
                        ..Default::default()
                    },
                };
                expect(solver.solve(&problem(), &Guess::Default), |e| {
                    matches!(e, ShootingError::InvalidOption { name: "nodes", .. })
                })
            }),
        ),
        (
            "negative integrator tolerance",
            Box::new(|| {
                let options = ShootingOptions {
                    integrator: IntegratorOptions {
                        rtol: -1e-8,
                        ..Default::default()
                    },
                    ..Default::default()
                };
                expect(shooting(options), |e| {
                    matches!(
                        e,
                        ShootingError::InvalidOption {
                            name: "integrator",
                            ..
                        }
                    )
                })
            }),
        ),
        (
            "empty collocation mesh",
            Box::new(|| {
                let options = CollocationOptions {
                    initial_mesh: InitialMesh::Uniform(0),
                    ..Default::default()
                };
                expect(Collocation::new(options), |e| {
                    matches!(
                        e,
                        CollocationError::InvalidOption {
                            name: "initial_mesh",
                            ..
                        }
                    )
                })
            }),
        ),
        (
            "collocation mesh beyond the node limit",
            Box::new(move || {
                let solver = Collocation {
                    options: CollocationOptions {
                        initial_mesh: InitialMesh::Uniform(usize::MAX),
                        ..Default::default()
                    },
                };
                expect(solver.solve(&problem(), &Guess::Default), |e| {
                    matches!(
                        e,
                        CollocationError::InvalidOption {
                            name: "initial_mesh",
                            ..
                        }
                    )
                })
            }),
        ),
        (
            "zero continuation step",
            Box::new(|| {
                let options = ContinuationOptions {
                    min_step: 0.0,
                    ..Default::default()
                };
                expect(options.validate(), |e| {
                    matches!(
                        e,
                        ContinuationError::InvalidOption {
                            name: "min_step",
                            ..
                        }
                    )
                })
            }),
        ),
        (
            "guess of the wrong dimension",
            Box::new(move || {
                let g = |_t: f64| DVector::zeros(3);
                expect(
                    MultipleShooting::default().solve(&problem(), &Guess::Function(&g)),
                    |e| {
                        matches!(
                            e,
                            ShootingError::GuessDimension {
                                expected: 8,
                                found: 3
                            }
                        )
                    },
                )
            }),
        ),
        (
            "guess with an infinity",
            Box::new(move || {
                let g = |_t: f64| DVector::from_element(8, f64::INFINITY);
                expect(
                    Collocation::default().solve(&problem(), &Guess::Function(&g)),
                    |e| matches!(e, CollocationError::GuessNonFinite { .. }),
                )
            }),
        ),
        // --- problem files ----------------------------------------------------------------
        (
            "unknown field in a problem file",
            Box::new(|| {
                expect(parse(&file_with(r#", "colour": "red""#)), |e| {
                    matches!(e, FileError::Parse { path, field, .. }
                        if path == "problem.json" && field == "colour")
                        && e.to_string().contains("unknown field `colour`")
                })
            }),
        ),
        (
            "unknown nested solver option",
            Box::new(|| {
                let text =
                    file_with(r#", "solver": {"shooting": {"nonlinear": {"tolerence": 1}}}"#);
                expect(parse(&text), |e| {
                    matches!(e, FileError::Parse { field, .. }
                        if field.starts_with("solver.shooting.nonlinear"))
                        && e.to_string().contains("tolerence")
                })
            }),
        ),
        (
            "wrong type in a problem file",
            Box::new(|| {
                let text =
                    r#"{"plant": {"case": "mass-spring", "parameters": {"k": "stiff"}}, "tf": 2}"#;
                expect(parse(text), |e| {
                    matches!(e, FileError::Parse { field, .. } if field == "plant.parameters.k")
                        && e.to_string().contains("invalid type")
                })
            }),
        ),
        (
            "missing tf",
            Box::new(|| {
                expect(parse(r#"{"plant": {"case": "mass-spring"}}"#), |e| {
                    e.to_string().contains("missing field `tf`")
                })
            }),
        ),
        (
            "unknown case",
            Box::new(|| {
                expect(
                    parse(r#"{"plant": {"case": "pendulum"}, "tf": 2}"#),
                    |e| matches!(e, FileError::Parse { field, .. } if field == "plant.case"),
                )
            }),
        ),
        (
            "a number out of range (no NaN or infinity in JSON)",
            Box::new(|| {
                expect(
                    parse(r#"{"plant": {"case": "mass-spring"}, "tf": 1e999}"#),
                    |e| matches!(e, FileError::Parse { field, .. } if field == "tf"),
                )
            }),
        ),
        (
            "NaN literal",
            Box::new(|| {
                expect(
                    parse(r#"{"plant": {"case": "mass-spring"}, "tf": NaN}"#),
                    |e| matches!(e, FileError::Parse { .. }),
                )
            }),
        ),
        (
            "a boundary condition that is neither a number nor free",
            Box::new(|| {
                expect(
                    parse(&file_with(r#", "terminal": [0, "loose"]"#)),
                    |e| matches!(e, FileError::Parse { field, .. } if field == "terminal[1]"),
                )
            }),
        ),
        (
            "unknown parameter name in a problem file",
            Box::new(|| {
                let text = r#"{"plant": {"case": "mass-spring", "parameters": {"c": 1}}, "tf": 2}"#;
                expect(
                    build_file(text),
                    |e| matches!(e, Error::Problem(ProblemError::UnknownParameter { name, .. }) if name == "c"),
                )
            }),
        ),
        (
            "friction for the spring-mass",
            Box::new(|| {
                let text = r#"{"plant": {"case": "mass-spring", "friction": {"tanh": {"eps": 0.1}}}, "tf": 2}"#;
                expect(build_file(text), |e| {
                    matches!(
                        e,
                        Error::Problem(ProblemError::NotApplicable {
                            setting: "friction",
                            ..
                        })
                    )
                })
            }),
        ),
        (
            "zero friction smoothing",
            Box::new(|| {
                let text = r#"{"plant": {"case": "flexible-link", "friction": {"sqrt": {"eps": 0}}}, "tf": 2}"#;
                expect(build_file(text), |e| {
                    matches!(e, Error::Problem(ProblemError::InvalidParameter { .. }))
                })
            }),
        ),
        (
            "nonpositive tip mass of the flexible link",
            Box::new(|| {
                let text =
                    r#"{"plant": {"case": "flexible-link", "parameters": {"m": -0.3}}, "tf": 2}"#;
                expect(
                    build_file(text),
                    |e| matches!(e, Error::Problem(ProblemError::InvalidParameter { name, .. }) if name == "m"),
                )
            }),
        ),
        (
            "negative collocation tolerance in a problem file",
            Box::new(|| {
                let text = file_with(
                    r#", "solver": {"method": "collocation", "collocation": {"tolerance": -1}}"#,
                );
                expect(build_file(&text), |e| {
                    matches!(
                        e,
                        Error::Collocation(CollocationError::InvalidOption {
                            name: "tolerance",
                            ..
                        })
                    )
                })
            }),
        ),
        (
            "boundary list of the wrong length in a problem file",
            Box::new(|| {
                expect(build_file(&file_with(r#", "initial": [0]"#)), |e| {
                    matches!(e, Error::Problem(ProblemError::DimensionMismatch { .. }))
                })
            }),
        ),
        (
            "a saved solution with inconsistent knots",
            Box::new(|| {
                let mut s = desens::cases::mass_spring::problem(false)
                    .map_err(|e| e.to_string())
                    .and_then(|p| {
                        MultipleShooting::default()
                            .solve(&p, &Guess::Default)
                            .map_err(|e| e.to_string())
                    })?;
                s.knots[3].dy.pop();
                let text = s.to_json().map_err(|e| e.to_string())?;
                expect(solution_from_json(&text, "plan.json"), |e| {
                    matches!(e, FileError::InvalidSolution { knot: 3, .. })
                })
            }),
        ),
        (
            "a deserialized solution with inconsistent knots (Solution::from_json)",
            Box::new(|| {
                let mut s = nominal_plan()?;
                s.knots[3].ddy.push(0.0);
                let text = s.to_json().map_err(|e| e.to_string())?;
                expect(Solution::from_json(&text), |e| {
                    matches!(e, SolutionError::Invalid(SolutionDefect { knot: 3, .. }))
                })
            }),
        ),
        (
            "a hand-broken solution evaluates to NaN, without panicking",
            Box::new(|| {
                let mut s = nominal_plan()?;
                let t = s.knots[4].t;
                s.knots[4].y.truncate(1);
                s.knots[5].dy.clear();
                let y = s.evaluate(t + 1e-12);
                let ok = y.len() == 4
                    && y.iter().skip(1).any(|v| v.is_nan())
                    && s.state(t).len() == 2
                    && s.costate(t).len() == 2;
                expect(s.validate().map(|()| y.clone()), |e: &SolutionDefect| {
                    ok && e.knot == 4
                })
            }),
        ),
        (
            "the control of a solution of another problem",
            Box::new(move || {
                let s = nominal_plan()?;
                expect(s.control(&problem(), 0.5), |e| {
                    matches!(
                        e,
                        PmpError::DimensionMismatch {
                            expected: 8,
                            found: 4,
                            ..
                        }
                    )
                })
            }),
        ),
        (
            "optimal_control with a y of the wrong length",
            Box::new(move || {
                let p = problem();
                let mut u = [0.0];
                expect(p.system().optimal_control(0.0, &[0.0; 3], &mut u), |e| {
                    matches!(
                        e,
                        PmpError::DimensionMismatch {
                            expected: 8,
                            found: 3,
                            ..
                        }
                    )
                })
            }),
        ),
        (
            "the field with an output slice of the wrong length",
            Box::new(move || {
                let p = problem();
                let mut out = [0.0; 2];
                expect(p.system().field(0.0, &[0.0; 8], &mut out), |e| {
                    matches!(e, PmpError::DimensionMismatch { found: 2, .. })
                })
            }),
        ),
        (
            "boundary residual with short slices",
            Box::new(move || {
                let p = problem();
                let mut out = vec![0.0; 8];
                p.boundary_residual(&[0.0; 8], &[0.0; 3], &mut out);
                let (b0, _) = p.boundary_jacobians(&[0.0; 3]);
                let safe = out.iter().all(|v| v.is_nan()) && b0.iter().all(|v| v.is_nan());
                expect(
                    p.try_boundary_residual(&[0.0; 8], &[0.0; 3], &mut out),
                    |e| {
                        safe && matches!(
                            e,
                            ProblemError::DimensionMismatch {
                                what: "y(tf)",
                                expected: 8,
                                found: 3
                            }
                        )
                    },
                )?;
                expect(p.try_boundary_jacobians(&[0.0; 9]), |e| {
                    matches!(e, ProblemError::DimensionMismatch { found: 9, .. })
                })
            }),
        ),
        (
            "residual vibration of a state the plant does not have",
            Box::new(|| {
                let window = ResidualWindow {
                    output: Output::State(2),
                    duration: 1.0,
                };
                expect(
                    residual_vibration(&two_state_trajectory(), 0.0, &[], &window),
                    |e| {
                        matches!(
                            e,
                            AnalysisError::StateIndex {
                                index: 2,
                                states: 2
                            }
                        )
                    },
                )?;
                expect(
                    residual_spectrum(
                        &two_state_trajectory(),
                        &Output::State(7),
                        &[],
                        0.0,
                        1.0,
                        16,
                        Window::Hann,
                        None,
                    ),
                    |e| {
                        matches!(
                            e,
                            AnalysisError::StateIndex {
                                index: 7,
                                states: 2
                            }
                        )
                    },
                )?;
                let nan = Output::State(9).evaluate(&[1.0, 2.0], &[]);
                expect(if nan.is_nan() { Err(()) } else { Ok(nan) }, |_| true)
            }),
        ),
        (
            "a trajectory with a missing derivative",
            Box::new(|| {
                let mut tr = two_state_trajectory();
                tr.derivatives.pop();
                let window = ResidualWindow {
                    output: Output::State(0),
                    duration: 1.0,
                };
                let state_ok = tr.state(10.0).iter().any(|v| v.is_nan());
                expect(residual_vibration(&tr, 0.0, &[], &window), |e| {
                    state_ok
                        && matches!(
                            e,
                            AnalysisError::DimensionMismatch {
                                expected: 11,
                                found: 10,
                                ..
                            }
                        )
                })
            }),
        ),
        (
            "peak of a component the trajectory does not have is NaN",
            Box::new(|| {
                let tr = two_state_trajectory();
                let peak = tr.peak_abs(2, 0.0, 1.0, 4);
                let fine = tr.peak_abs(0, 0.0, 1.0, 4);
                expect(
                    if peak.is_nan() && fine.is_finite() {
                        Err(())
                    } else {
                        Ok(peak)
                    },
                    |_| true,
                )
            }),
        ),
        (
            "with_parameter at an index out of range",
            Box::new(|| {
                expect(with_parameter(&[1.0, 2.0], 2, 3.0), |e| {
                    matches!(
                        e,
                        AnalysisError::ParameterIndex {
                            index: 2,
                            parameters: 2
                        }
                    )
                })
            }),
        ),
        (
            "an unknown field in integrator options",
            Box::new(|| {
                expect(
                    serde_json::from_str::<IntegratorOptions>(r#"{"rtol": 1e-8, "rtoll": 1}"#),
                    |e| e.to_string().contains("unknown field `rtoll`"),
                )?;
                // Partial objects parse, with the defaults for the rest.
                let s: ShootingOptions =
                    serde_json::from_str(r#"{"jacobian_error_control": true}"#)
                        .map_err(|e| e.to_string())?;
                let c: ContinuationOptions =
                    serde_json::from_str(r#"{"max_steps": 7}"#).map_err(|e| e.to_string())?;
                let i: IntegratorOptions =
                    serde_json::from_str(r#"{"rtol": 1e-8}"#).map_err(|e| e.to_string())?;
                let defaults = s.nodes == Nodes::Uniform(4)
                    && c.min_step == ContinuationOptions::default().min_step
                    && i.atol == IntegratorOptions::default().atol;
                expect(
                    serde_json::from_str::<ContinuationOptions>(r#"{"max_step": 1, "grow": 2}"#),
                    |e| defaults && e.to_string().contains("unknown field `grow`"),
                )
            }),
        ),
        (
            "an absurd collocation mesh limit",
            Box::new(|| {
                expect(
                    Collocation::new(CollocationOptions {
                        max_mesh_nodes: desens::collocation::MAX_MESH_NODES + 1,
                        ..Default::default()
                    }),
                    |e| {
                        matches!(
                            e,
                            CollocationError::InvalidOption {
                                name: "max_mesh_nodes",
                                ..
                            }
                        )
                    },
                )
            }),
        ),
        (
            "a problem file that does not exist",
            Box::new(|| {
                expect(
                    ProblemFile::load(std::path::Path::new("/nonexistent/problem.json")),
                    |e| matches!(e, FileError::Read { .. }),
                )
            }),
        ),
        // --- the command line -------------------------------------------------------------
        (
            "CLI: negative tf",
            cli_says(
                &["solve", "--case", "mass-spring", "--tf", "-1"],
                "tf must be greater than t0",
            ),
        ),
        (
            "CLI: NaN parameter",
            cli_says(
                &["solve", "--case", "mass-spring", "--k", "NaN"],
                "parameter k = NaN is invalid: must be finite",
            ),
        ),
        (
            "CLI: friction for the spring-mass",
            cli_says(
                &["solve", "--case", "mass-spring", "--eps", "0.1"],
                "friction does not apply",
            ),
        ),
        (
            "CLI: zero sweep points",
            cli_says(
                &["sweep", "--case", "mass-spring", "--points", "0"],
                "--points must be from 1 to",
            ),
        ),
        (
            "CLI: sweep of an unknown parameter",
            cli_says(
                &["sweep", "--case", "mass-spring", "--parameter", "q"],
                "unknown parameter \"q\"",
            ),
        ),
        (
            "CLI: a final state of the wrong length",
            cli_says(
                &["solve", "--case", "mass-spring", "--xf", "0,0,0"],
                "terminal conditions: expected 2 values, found 3",
            ),
        ),
        (
            "CLI: nonpositive window",
            cli_says(
                &[
                    "sweep",
                    "--case",
                    "mass-spring",
                    "--window",
                    "0",
                    "--points",
                    "2",
                ],
                "--window must be positive",
            ),
        ),
        (
            "CLI: exact friction for the spring-mass",
            cli_says(
                &["solve", "--case", "mass-spring", "--friction", "exact"],
                "friction does not apply to the mass-spring case",
            ),
        ),
        (
            "CLI: exact friction with a smoothing scale",
            cli_says(
                &[
                    "solve",
                    "--case",
                    "flexible-link",
                    "--friction",
                    "exact",
                    "--eps",
                    "0.1",
                ],
                "--eps is not supported with --friction exact",
            ),
        ),
        (
            "CLI: exact-friction sweep of another parameter",
            cli_says(
                &[
                    "sweep",
                    "--case",
                    "flexible-link",
                    "--friction",
                    "exact",
                    "--parameter",
                    "m",
                ],
                "sweeps the link stiffness c only",
            ),
        ),
        (
            "CLI: unknown solver (clap)",
            Box::new(|| {
                let (code, err) = cli(&["solve", "--case", "mass-spring", "--solver", "bisection"]);
                if code == Some(2) && err.contains("invalid value 'bisection'") {
                    Ok(())
                } else {
                    Err(format!("status {code:?}, stderr {err:?}"))
                }
            }),
        ),
    ]
}

#[test]
fn every_bad_input_gives_its_specific_error() {
    let table = table();
    assert!(table.len() >= 15);
    let failures: Vec<String> = table
        .iter()
        .filter_map(|(name, check)| check().err().map(|why| format!("{name}: {why}")))
        .collect();
    assert!(
        failures.is_empty(),
        "{} of {} cases failed:\n{}",
        failures.len(),
        table.len(),
        failures.join("\n")
    );
}
