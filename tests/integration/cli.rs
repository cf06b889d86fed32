//! The command-line tool, run as a real binary: exit statuses, one-line errors, output files,
//! warm starts from saved solutions, and the help text.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::atomic::{AtomicUsize, Ordering};

fn desens(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_desens"))
        .args(args)
        .env_remove("RUST_BACKTRACE")
        .output()
        .expect("the desens binary runs")
}

/// A fresh, not yet existing directory under the target's temporary directory.
fn scratch(name: &str) -> PathBuf {
    static COUNTER: AtomicUsize = AtomicUsize::new(0);
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("cli-{name}-{}-{n}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn json(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).expect("valid JSON")
}

/// Exit status 2, exactly one line on stderr containing `needle`, no backtrace.
fn assert_input_error(o: &Output, needle: &str) {
    let err = stderr(o);
    assert_eq!(o.status.code(), Some(2), "stderr: {err}");
    assert!(err.contains(needle), "{needle:?} not in {err:?}");
    assert_eq!(err.trim_end().lines().count(), 1, "not one line: {err:?}");
    assert!(
        !err.contains("backtrace") && !err.contains("panicked"),
        "{err}"
    );
}

#[test]
fn a_negative_final_time_is_rejected_with_status_2_and_no_output() {
    let out = scratch("tf");
    let o = desens(&[
        "solve",
        "--case",
        "mass-spring",
        "--tf",
        "-1",
        "--out",
        out.to_str().expect("utf-8"),
    ]);
    assert_input_error(&o, "tf must be greater than t0");
    assert!(stdout(&o).is_empty());
    assert!(!out.exists(), "no output directory for a bad input");
}

#[test]
fn solve_writes_the_plan_the_report_and_the_problem() {
    let out = scratch("solve");
    let o = desens(&[
        "solve",
        "--case",
        "mass-spring",
        "--out",
        out.to_str().expect("utf-8"),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(stdout(&o).contains("J = 0.58069"), "{}", stdout(&o));
    let report = json(&out.join("report.json"));
    assert_eq!(report["converged"], true);
    assert!((report["cost"].as_f64().expect("cost") - 0.580_690_24).abs() < 1e-7);
    let csv = std::fs::read_to_string(out.join("trajectory.csv")).expect("csv");
    assert_eq!(csv.lines().count(), 402);
    assert!(csv.starts_with("t,q',q,u\n"));
    // Nothing but the results: no temporary files left behind.
    let mut names: Vec<String> = std::fs::read_dir(&out)
        .expect("dir")
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(
        names,
        [
            "problem.json",
            "report.json",
            "solution.json",
            "trajectory.csv"
        ]
    );
}

#[test]
fn solve_with_exact_friction_plans_a_forward_arc_then_rest() {
    let out = scratch("exact");
    let o = desens(&[
        "solve",
        "--case",
        "flexible-link",
        "--friction",
        "exact",
        "--out",
        out.to_str().expect("utf-8"),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(stdout(&o).contains("J = 0.34659"), "{}", stdout(&o));
    let report = json(&out.join("report.json"));
    assert_eq!(report["converged"], true);
    assert_eq!(report["friction"], "exact");
    // J = 0.34660 to five digits; 0.3465962 to seven, checked to 1e-6 relative.
    let cost = report["cost"].as_f64().expect("cost");
    assert!(
        ((cost - 0.346_596_2) / 0.346_596_2).abs() < 1e-6,
        "J = {cost}"
    );
    assert!(report["residual_norm"].as_f64().expect("residual") < 1e-9);
    assert_eq!(report["mode_check"]["consistent"], true, "{report}");
    let arcs = report["arcs"].as_array().expect("arcs");
    let modes: Vec<&str> = arcs
        .iter()
        .map(|a| a["mode"].as_str().expect("mode"))
        .collect();
    assert_eq!(modes, ["forward", "rest"]);
    assert_eq!(arcs[0]["t_start"], 0.0);
    assert_eq!(arcs[0]["t_end"], arcs[1]["t_start"]);
    assert_eq!(arcs[1]["t_end"], 2.0);
    let csv = std::fs::read_to_string(out.join("trajectory.csv")).expect("csv");
    assert!(
        csv.starts_with("t,θm,θm',Γ,Γ',u\n"),
        "{:?}",
        csv.lines().next()
    );
    assert!(csv.lines().count() >= 402);
}

#[test]
fn a_solve_that_does_not_converge_exits_1_after_writing_the_last_iterate() {
    let out = scratch("noconv");
    let o = desens(&[
        "solve",
        "--case",
        "mass-spring",
        "--max-iterations",
        "1",
        "--out",
        out.to_str().expect("utf-8"),
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("did not converge"), "{}", stderr(&o));
    let report = json(&out.join("report.json"));
    assert_eq!(report["converged"], false);
    assert_eq!(
        report["termination"],
        "maximum number of iterations reached"
    );
    let last = json(&out.join("solution.json"));
    assert_eq!(last["termination"], "MaxIterations");
}

#[test]
fn a_saved_robust_plan_warm_starts_the_same_solve_and_simulates_on_a_perturbed_plant() {
    let first = scratch("robust");
    let o = desens(&[
        "solve",
        "--case",
        "mass-spring",
        "--robust",
        "--out",
        first.to_str().expect("utf-8"),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let report = json(&first.join("report.json"));
    let cost = report["cost"].as_f64().expect("cost");
    assert!((cost - 69.982_408).abs() < 1e-4, "{cost}");
    assert!(first.join("nominal.json").is_file());

    // Reload the problem and the plan: the warm start needs no Newton step.
    let second = scratch("warm");
    let o = desens(&[
        "solve",
        "--problem",
        first.join("problem.json").to_str().expect("utf-8"),
        "--guess",
        first.join("solution.json").to_str().expect("utf-8"),
        "--out",
        second.to_str().expect("utf-8"),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let warm = json(&second.join("report.json"));
    assert_eq!(warm["converged"], true);
    assert!(
        warm["newton_iterations"].as_u64().expect("count") <= 1,
        "{warm}"
    );
    let warm_cost = warm["cost"].as_f64().expect("cost");
    assert!(
        (warm_cost - cost).abs() < 1e-9 * cost,
        "{warm_cost} vs {cost}"
    );

    // The robust plan leaves less residual vibration at k = 1.4 than the nominal one.
    let peak = |plan: &str| -> f64 {
        let dir = scratch("sim");
        let o = desens(&[
            "simulate",
            "--plan",
            first.join(plan).to_str().expect("utf-8"),
            "--perturb",
            "k=1.4",
            "--out",
            dir.to_str().expect("utf-8"),
        ]);
        assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
        json(&dir.join("residual.json"))["peak"]
            .as_f64()
            .expect("peak")
    };
    let (robust, nominal) = (peak("solution.json"), peak("nominal.json"));
    assert!(
        robust < 0.1 * nominal,
        "robust {robust} vs nominal {nominal}"
    );
    assert!((nominal - 0.33).abs() < 0.01, "{nominal}");
}

#[test]
fn sweep_writes_one_row_per_value() {
    let out = scratch("sweep");
    let o = desens(&[
        "sweep",
        "--case",
        "mass-spring",
        "--from",
        "0.6",
        "--to",
        "1.4",
        "--points",
        "5",
        "--out",
        out.to_str().expect("utf-8"),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let csv = std::fs::read_to_string(out.join("sweep.csv")).expect("csv");
    let rows: Vec<Vec<f64>> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(|v| v.parse().expect("number")).collect())
        .collect();
    assert_eq!(rows.len(), 5);
    assert!((rows[2][0] - 1.0).abs() < 1e-12);
    // At the nominal k both plans are at rest; off it the robust plan is better.
    assert!(rows[2][1] < 1e-6 && rows[2][3] < 1e-6);
    for r in [&rows[0], &rows[4]] {
        assert!(r[3] < r[1], "{r:?}");
    }
}

#[test]
fn bad_files_and_bad_arguments_exit_2_with_one_line() {
    let dir = scratch("files");
    std::fs::create_dir_all(&dir).expect("dir");
    let unknown = dir.join("unknown.json");
    std::fs::write(
        &unknown,
        r#"{"plant": {"case": "mass-spring"}, "tf": 2, "solver": {"shooting": {"nodez": 3}}}"#,
    )
    .expect("write");
    assert_input_error(
        &desens(&["solve", "--problem", unknown.to_str().expect("utf-8")]),
        "nodez",
    );
    let wrong = dir.join("wrong.json");
    std::fs::write(&wrong, r#"{"plant": {"case": "mass-spring"}, "tf": "two"}"#).expect("write");
    assert_input_error(
        &desens(&["solve", "--problem", wrong.to_str().expect("utf-8")]),
        "field `tf`",
    );
    assert_input_error(
        &desens(&[
            "solve",
            "--problem",
            dir.join("absent.json").to_str().expect("utf-8"),
        ]),
        "cannot read",
    );
    assert_input_error(
        &desens(&["solve", "--case", "mass-spring", "--param", "stiffness=2"]),
        "unknown parameter \"stiffness\"",
    );
    assert_input_error(&desens(&["solve"]), "--case");
    assert_input_error(
        &desens(&[
            "simulate",
            "--plan",
            unknown.to_str().expect("utf-8"),
            "--case",
            "mass-spring",
        ]),
        "missing field",
    );
    // clap's own usage errors exit 2 as well.
    let o = desens(&["solve", "--solver", "bisection"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("bisection"));
}

/// Every option of every subcommand has a description in `-h`.
#[test]
fn help_documents_every_option() {
    let top = desens(&["--help"]);
    assert_eq!(top.status.code(), Some(0));
    let text = stdout(&top);
    for sub in ["solve", "sweep", "simulate", "reproduce"] {
        assert!(text.contains(sub), "{sub} missing from --help");
        let help = desens(&[sub, "-h"]);
        assert_eq!(help.status.code(), Some(0));
        let help = stdout(&help);
        let mut options = 0;
        for line in help.lines() {
            let trimmed = line.trim_start();
            if !trimmed.starts_with('-') {
                continue;
            }
            options += 1;
            // "-p, --param <NAME=VALUE>  Set a plant parameter …": the description follows
            // two spaces after the flag and its value name.
            let description = trimmed.split("  ").skip(1).find(|s| !s.trim().is_empty());
            assert!(
                description.is_some(),
                "{sub}: undocumented option: {line:?}"
            );
        }
        assert!(options >= 3, "{sub}: {help}");
    }
    let solve = stdout(&desens(&["solve", "--help"]));
    for option in [
        "--case",
        "--problem",
        "--robust",
        "--solver",
        "--out",
        "--tf",
        "--param",
        "--guess",
    ] {
        assert!(solve.contains(option), "{option} missing from solve --help");
    }
}

#[test]
fn reproduce_solves_both_test_cases_and_writes_a_summary() {
    let out = scratch("reproduce");
    let o = desens(&[
        "reproduce",
        "--points",
        "3",
        "--out",
        out.to_str().expect("utf-8"),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let summary = json(&out.join("summary.json"));
    assert_eq!(summary["failures"].as_array().map(Vec::len), Some(0));
    for (case, dir) in [
        ("mass-spring", "mass_spring"),
        ("flexible-link", "flexible_link"),
    ] {
        assert_eq!(summary[case]["robust"]["converged"], true, "{case}");
        for file in [
            "problem.json",
            "nominal.json",
            "robust.json",
            "sweep.csv",
            "sweep.json",
        ] {
            assert!(out.join(dir).join(file).is_file(), "{dir}/{file}");
        }
    }
    // Test case II: both plans have exact friction and are swept on the stick–slip plant.
    let link = &summary["flexible-link"];
    assert_eq!(link["nominal"]["friction"], "exact");
    assert_eq!(link["robust"]["friction"], "exact");
    assert_eq!(link["robust"]["robust"], true);
    let cost = link["robust"]["cost"].as_f64().expect("cost");
    assert!((cost - 0.372_249_74).abs() < 1e-6, "{cost}");
    assert!(out.join("flexible_link/nominal_trajectory.csv").is_file());
    assert!(out.join("flexible_link/robust_trajectory.csv").is_file());
    let csv = std::fs::read_to_string(out.join("flexible_link/sweep.csv")).expect("csv");
    assert!(
        csv.starts_with("c,nominal_exact_peak,robust_exact_peak"),
        "{csv}"
    );
    assert_eq!(csv.lines().count(), 4);
    let cost = summary["mass-spring"]["robust"]["cost"]
        .as_f64()
        .expect("cost");
    assert!((cost - 69.982_408).abs() < 1e-4, "{cost}");
}
