//! The command-line tool, run as a real binary: exit statuses, one-line errors, output files,
//! warm starts from saved solutions, and the help text.

use serde_json::Value;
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
            "manifest.json",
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
    // A failure goes to DIR/failed/, never over DIR's plan (issue #13).
    let report = json(&out.join("failed/report.json"));
    assert_eq!(report["converged"], false);
    assert_eq!(
        report["termination"],
        "maximum number of iterations reached"
    );
    assert!(!out.join("solution.json").exists());
    let last = json(&out.join("failed/last_iterate.json"));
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

// ---------------------------------------------------------------------------------------------
// Nothing lost, nothing runaway (issue #13): atomic outputs, bounded work, honest failures
// ---------------------------------------------------------------------------------------------

fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8")
}

/// 64-bit FNV-1a, as the manifest records it.
fn fnv1a(bytes: &[u8]) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    format!("{h:016x}")
}

/// Asserts that `dir` is exactly one run: every file listed in its manifest with matching size
/// and hash, nothing else, and problem.json, solution.json and report.json of the same horizon.
/// Returns that run's `tf`.
fn assert_one_complete_run(dir: &Path) -> f64 {
    let manifest = json(&dir.join("manifest.json"));
    let files = manifest["files"].as_object().expect("files");
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .expect("dir")
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .filter(|n| n != "manifest.json")
        .collect();
    names.sort();
    let mut listed: Vec<String> = files.keys().cloned().collect();
    listed.sort();
    assert_eq!(names, listed, "files of another run in {}", dir.display());
    for (name, entry) in files {
        let bytes = std::fs::read(dir.join(name)).expect("listed file");
        assert_eq!(entry["bytes"].as_u64(), Some(bytes.len() as u64), "{name}");
        assert_eq!(
            entry["fnv1a64"].as_str(),
            Some(fnv1a(&bytes).as_str()),
            "{name}"
        );
    }
    let tf = json(&dir.join("problem.json"))["tf"].as_f64().expect("tf");
    assert_eq!(json(&dir.join("solution.json"))["tf"].as_f64(), Some(tf));
    tf
}

/// Hidden temporaries `.NAME.desens-tmp-*` beside `dir`.
fn temporaries(dir: &Path) -> Vec<String> {
    let name = dir
        .file_name()
        .expect("name")
        .to_string_lossy()
        .into_owned();
    std::fs::read_dir(dir.parent().expect("parent"))
        .expect("parent")
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(&format!(".{name}.desens-tmp")))
        .collect()
}

#[test]
fn a_failed_solve_over_a_good_folder_keeps_the_plan_and_writes_failed() {
    let out = scratch("keep");
    let o = desens(&[
        "solve",
        "--case",
        "mass-spring",
        "--robust",
        "--out",
        s(&out),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let good = std::fs::read(out.join("solution.json")).expect("plan");
    let o = desens(&[
        "solve",
        "--case",
        "mass-spring",
        "--robust",
        "--max-iterations",
        "1",
        "--out",
        s(&out),
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("failed"), "{}", stderr(&o));
    assert_eq!(
        std::fs::read(out.join("solution.json")).expect("kept"),
        good
    );
    assert!(
        out.join("nominal.json").is_file(),
        "the good run's nominal plan is kept"
    );
    let report = json(&out.join("failed/report.json"));
    assert_eq!(report["converged"], false);
    assert_eq!(json(&out.join("failed/manifest.json"))["status"], "failed");
    assert!(out.join("failed/last_iterate.json").is_file());
    // The good plan still simulates; the last iterate is refused unless asked for.
    let o = desens(&["simulate", "--plan", s(&out.join("solution.json"))]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let last = out.join("failed/last_iterate.json");
    let o = desens(&["simulate", "--plan", s(&last)]);
    assert_input_error(&o, "did not converge");
    let sim = scratch("unconverged-sim");
    let o = desens(&[
        "simulate",
        "--plan",
        s(&last),
        "--case",
        "mass-spring",
        "--robust",
        "--allow-unconverged",
        "--out",
        s(&sim),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert_eq!(json(&sim.join("residual.json"))["converged"], false);
    // A new successful nominal run replaces the whole folder: no stale nominal.json or failed/.
    let o = desens(&["solve", "--case", "mass-spring", "--out", s(&out)]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(!out.join("nominal.json").exists() && !out.join("failed").exists());
    assert_one_complete_run(&out);
    assert!(temporaries(&out).is_empty());
}

#[test]
fn a_directory_in_place_of_an_output_file_does_not_give_a_half_written_folder() {
    let out = scratch("partial");
    let o = desens(&["solve", "--case", "mass-spring", "--out", s(&out)]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    std::fs::remove_file(out.join("trajectory.csv")).expect("rm");
    std::fs::create_dir(out.join("trajectory.csv")).expect("dir in the way");
    let o = desens(&[
        "solve",
        "--case",
        "mass-spring",
        "--tf",
        "2.5",
        "--out",
        s(&out),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert_eq!(assert_one_complete_run(&out), 2.5);
    assert!(out.join("trajectory.csv").is_file());
}

#[test]
fn sigkill_at_random_moments_leaves_the_old_folder_or_the_new_one_never_a_mix() {
    let out = scratch("kill");
    let o = desens(&["solve", "--case", "mass-spring", "--out", s(&out)]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let mut seed: u64 = 0x2545_f491_4f6c_dd1d;
    let mut outcomes = [0usize; 2];
    for i in 0..60 {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        let delay = std::time::Duration::from_micros(seed % 25_000);
        let tf = if i % 2 == 0 { "2.5" } else { "2" };
        let mut child = Command::new(env!("CARGO_BIN_EXE_desens"))
            .args([
                "solve",
                "--case",
                "mass-spring",
                "--tf",
                tf,
                "--out",
                s(&out),
            ])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .expect("spawn");
        std::thread::sleep(delay);
        let _ = child.kill(); // SIGKILL
        let status = child.wait().expect("wait");
        outcomes[usize::from(status.success())] += 1;
        let found = assert_one_complete_run(&out);
        assert!(found == 2.0 || found == 2.5);
        assert!(temporaries(&out).len() <= 1, "{:?}", temporaries(&out));
    }
    // The next run removes what a kill left.
    let o = desens(&["solve", "--case", "mass-spring", "--out", s(&out)]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert_eq!(assert_one_complete_run(&out), 2.0);
    assert!(temporaries(&out).is_empty());
    let name = out
        .file_name()
        .expect("name")
        .to_string_lossy()
        .into_owned();
    assert!(!out.with_file_name(format!(".{name}.desens-lock")).exists());
    eprintln!(
        "kill loop: {} killed, {} finished",
        outcomes[0], outcomes[1]
    );
}

#[test]
fn sigterm_ends_a_run_cleanly_and_keeps_the_folder() {
    let out = scratch("term");
    let o = desens(&["solve", "--case", "mass-spring", "--out", s(&out)]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let before = std::fs::read(out.join("solution.json")).expect("plan");
    let child = Command::new(env!("CARGO_BIN_EXE_desens"))
        .args([
            "sweep",
            "--case",
            "mass-spring",
            "--points",
            "100000",
            "--out",
            s(&out),
        ])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("spawn");
    std::thread::sleep(std::time::Duration::from_millis(500));
    let kill = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .expect("kill");
    assert!(kill.success());
    let o = child.wait_with_output().expect("wait");
    assert_eq!(o.status.code(), Some(143), "{}", stderr(&o));
    assert!(stderr(&o).contains("SIGTERM"), "{}", stderr(&o));
    assert_eq!(
        std::fs::read(out.join("solution.json")).expect("kept"),
        before
    );
    assert!(temporaries(&out).is_empty());
}

#[test]
fn a_second_run_into_a_locked_folder_is_refused_before_solving() {
    let out = scratch("lock");
    std::fs::create_dir_all(out.parent().expect("parent")).expect("parent");
    let name = out
        .file_name()
        .expect("name")
        .to_string_lossy()
        .into_owned();
    let lock = std::fs::File::create(out.with_file_name(format!(".{name}.desens-lock")))
        .expect("lock file");
    lock.try_lock().expect("locked by the test");
    let o = desens(&["solve", "--case", "mass-spring", "--out", s(&out)]);
    assert_input_error(&o, "another desens run");
    assert!(stdout(&o).is_empty(), "refused before solving");
    assert!(!out.exists());
}

#[test]
fn an_unwritable_or_foreign_out_is_refused_before_solving() {
    let base = scratch("unwritable");
    std::fs::create_dir_all(&base).expect("dir");
    let file = base.join("a-file");
    std::fs::write(&file, "x").expect("file");
    let o = desens(&[
        "solve",
        "--case",
        "mass-spring",
        "--out",
        s(&file.join("sub")),
    ]);
    assert_input_error(&o, "--out");
    assert!(stdout(&o).is_empty());
    // A folder with files desens did not write is not replaced.
    let foreign = base.join("home");
    std::fs::create_dir_all(&foreign).expect("dir");
    std::fs::write(foreign.join("thesis.tex"), "precious").expect("file");
    let o = desens(&["solve", "--case", "mass-spring", "--out", s(&foreign)]);
    assert_input_error(&o, "thesis.tex");
    assert_eq!(
        std::fs::read_to_string(foreign.join("thesis.tex")).expect("kept"),
        "precious"
    );
}

#[test]
fn endless_and_oversized_inputs_are_refused_fast() {
    let start = std::time::Instant::now();
    let o = desens(&["solve", "--problem", "/dev/zero"]);
    assert_input_error(&o, "larger than the input limit");
    let o = desens(&[
        "solve",
        "--case",
        "mass-spring",
        "--guess",
        "/dev/zero",
        "--max-input-mib",
        "1",
    ]);
    assert_input_error(&o, "larger than the input limit of 1048576 bytes");
    let o = desens(&["simulate", "--plan", "/dev/zero", "--case", "mass-spring"]);
    assert_input_error(&o, "larger than the input limit");
    assert!(
        start.elapsed().as_secs_f64() < 20.0,
        "{:?}",
        start.elapsed()
    );
}

#[test]
fn huge_counts_are_refused_with_a_clear_error() {
    for args in [
        &["sweep", "--case", "mass-spring", "--points", "1000000000"][..],
        &["reproduce", "--points", "1000000000", "--out", "unused"][..],
    ] {
        let o = desens(args);
        assert_input_error(&o, "--points must be from 1 to 100000");
    }
    let o = desens(&[
        "solve",
        "--case",
        "mass-spring",
        "--max-iterations",
        "1000000000000",
    ]);
    assert_input_error(&o, "--max-iterations");
}

#[test]
fn tampered_and_mixed_plans_are_refused() {
    let out = scratch("tamper");
    let o = desens(&["solve", "--case", "mass-spring", "--out", s(&out)]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    // Edited in place: the manifest catches it.
    let mut plan = json(&out.join("solution.json"));
    plan["tf"] = serde_json::json!(5.0);
    let text = serde_json::to_string(&plan).expect("json");
    std::fs::write(out.join("solution.json"), &text).expect("write");
    let o = desens(&["simulate", "--plan", s(&out.join("solution.json"))]);
    assert_input_error(&o, "manifest");
    // The same plan alone (no manifest): its knots end at 2 but it claims tf = 5.
    let alone = scratch("tamper-alone");
    std::fs::create_dir_all(&alone).expect("dir");
    std::fs::write(alone.join("plan.json"), &text).expect("write");
    let o = desens(&[
        "simulate",
        "--plan",
        s(&alone.join("plan.json")),
        "--case",
        "mass-spring",
    ]);
    assert_input_error(&o, "the knots do not end at tf");
    // A problem.json of another run beside the plan.
    let other = scratch("tamper-other");
    let o = desens(&[
        "solve",
        "--case",
        "mass-spring",
        "--tf",
        "2.5",
        "--out",
        s(&other),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    std::fs::copy(other.join("problem.json"), out.join("problem.json")).expect("copy");
    let o = desens(&["simulate", "--plan", s(&other.join("solution.json"))]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let o = desens(&["simulate", "--plan", s(&out.join("nominal.json"))]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
}

#[test]
fn problem_file_defects_give_clear_messages() {
    let dir = scratch("messages");
    std::fs::create_dir_all(&dir).expect("dir");
    let write = |name: &str, text: &str| {
        let p = dir.join(name);
        std::fs::write(&p, text).expect("write");
        p
    };
    // A BOM is skipped.
    let bom = write(
        "bom.json",
        "\u{feff}{\"plant\": {\"case\": \"mass-spring\"}, \"tf\": 2}",
    );
    let o = desens(&["solve", "--problem", s(&bom)]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    // A continuation that could never advance σ.
    let endless = write(
        "endless.json",
        r#"{"plant": {"case": "mass-spring"}, "tf": 2, "desensitize": ["k"],
            "solver": {"continuation": {"initial_step": 1e-300, "min_step": 1e-300, "growth": 1}}}"#,
    );
    let o = desens(&["solve", "--problem", s(&endless)]);
    assert_input_error(&o, "min_step = 1e-300");
    // A tolerance f64 cannot resolve.
    let rtol = write(
        "rtol.json",
        r#"{"plant": {"case": "mass-spring"}, "tf": 2,
            "solver": {"shooting": {"integrator": {"rtol": 1e-300}}}}"#,
    );
    let o = desens(&["solve", "--problem", s(&rtol)]);
    assert_input_error(&o, "rtol");
    // t0 and tf by name; tiny numbers in exponent form.
    let o = desens(&["solve", "--case", "mass-spring", "--tf", "nan"]);
    assert_input_error(&o, "tf is not finite");
    let o = desens(&[
        "solve",
        "--case",
        "mass-spring",
        "--t0",
        "3",
        "--tf",
        "1e-300",
    ]);
    assert_input_error(&o, "tf = 1e-300");
    assert!(stderr(&o).len() < 200, "{}", stderr(&o));
}

#[test]
fn the_time_limit_ends_a_solve_and_a_sweep_with_status_1_and_the_last_iterate() {
    let out = scratch("time-limit");
    let o = desens(&[
        "solve",
        "--case",
        "mass-spring",
        "--robust",
        "--time-limit",
        "1e-6",
        "--out",
        s(&out),
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("time limit"), "{}", stderr(&o));
    let report = json(&out.join("failed/report.json"));
    assert_eq!(report["converged"], false);
    assert!(
        report["failure"]
            .as_str()
            .expect("failure")
            .contains("time limit")
    );
    assert!(out.join("failed/last_iterate.json").is_file());
    // The same from the problem file's solver block, for a sweep.
    let dir = scratch("time-limit-file");
    std::fs::create_dir_all(&dir).expect("dir");
    let file = dir.join("p.json");
    std::fs::write(
        &file,
        r#"{"plant": {"case": "mass-spring"}, "tf": 2, "solver": {"time_limit": 1e-6}}"#,
    )
    .expect("write");
    let sweep = dir.join("sweep");
    let o = desens(&[
        "sweep",
        "--problem",
        s(&file),
        "--points",
        "50",
        "--out",
        s(&sweep),
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let summary = json(&sweep.join("failed/sweep.json"));
    assert!(
        summary["sweep"]["robust_error"].is_array() || summary["robust"]["failure"].is_string()
    );
    let o = desens(&["solve", "--case", "mass-spring", "--time-limit", "0"]);
    assert_input_error(&o, "time limit");
}

#[test]
fn an_integration_failure_exits_1_with_a_report_and_a_hint() {
    let out = scratch("integration");
    let o = desens(&[
        "solve",
        "--case",
        "mass-spring",
        "--tf",
        "1e300",
        "--out",
        s(&out),
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("--integrator bdf"), "{}", stderr(&o));
    let report = json(&out.join("failed/report.json"));
    assert_eq!(report["converged"], false);
    assert!(
        report["failure"]
            .as_str()
            .expect("failure")
            .contains("integration")
    );
}

#[test]
fn a_sweep_point_that_diverges_is_a_nan_row_not_a_lost_study() {
    let out = scratch("diverging");
    let o = desens(&[
        "sweep",
        "--case",
        "mass-spring",
        "--from",
        "-200",
        "--to",
        "1.4",
        "--points",
        "5",
        "--out",
        s(&out),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let summary = json(&out.join("sweep.json"));
    let errors = summary["sweep"]["nominal_error"]
        .as_array()
        .expect("errors");
    assert_eq!(errors.len(), 5);
    assert!(errors[0].is_string(), "{summary}");
    assert!(errors[4].is_null(), "{summary}");
    let peaks = summary["sweep"]["nominal_peak"].as_array().expect("peaks");
    assert!(peaks[4].as_f64().expect("finite").is_finite());
    assert!(stderr(&o).contains("warning"), "{}", stderr(&o));
}

#[test]
fn the_time_limit_bounds_a_single_long_solve_and_keeps_the_good_plan() {
    // A good plan first.
    let out = scratch("time-limit-inside");
    let o = desens(&[
        "solve",
        "--case",
        "mass-spring",
        "--robust",
        "--out",
        s(&out),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let good = std::fs::read(out.join("solution.json")).expect("good plan");
    // The flexible link desensitized in all eight parameters: a 72-dimensional Hamiltonian
    // system whose Newton matrices take minutes (the σ-ramp ran past 600 s before the limit
    // reached into the solves).
    let mut args = vec!["solve", "--case", "flexible-link", "--robust"];
    for name in ["c", "mu_r", "m", "L", "Jm", "k", "n", "v"] {
        args.extend(["--desensitize", name]);
    }
    args.extend(["--time-limit", "1", "--progress", "--out", s(&out)]);
    let start = std::time::Instant::now();
    let o = desens(&args);
    let wall = start.elapsed().as_secs_f64();
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    // Generous for a loaded machine; without the limit inside the solves this runs for minutes.
    assert!(wall < 15.0, "{wall} s");
    assert!(stderr(&o).contains("time limit"), "{}", stderr(&o));
    let report = json(&out.join("failed/report.json"));
    assert_eq!(report["converged"], false);
    assert_eq!(report["time_limited"], true, "{report}");
    assert!(
        report["failure"]
            .as_str()
            .expect("failure")
            .contains("time limit"),
        "{report}"
    );
    let last = json(&out.join("failed/last_iterate.json"));
    assert!(
        last["knots"].as_array().is_some_and(|k| !k.is_empty()),
        "the last iterate has knots"
    );
    // The good plan is untouched.
    assert_eq!(
        std::fs::read(out.join("solution.json")).expect("still there"),
        good
    );
}

#[test]
fn progress_lines_name_the_stage_live_and_quiet_turns_them_off() {
    let o = desens(&["solve", "--case", "mass-spring", "--robust", "--progress"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let err = stderr(&o);
    assert!(err.contains("desens: nominal solve"), "{err}");
    assert!(
        err.contains("desens: nominal solve: Newton iteration 1, residual"),
        "{err}"
    );
    assert!(
        err.contains("desens: σ-ramp: σ = 1.000000 accepted"),
        "{err}"
    );
    let o = desens(&["solve", "--case", "mass-spring", "--robust", "--quiet"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(!stderr(&o).contains("desens: "), "{}", stderr(&o));
    // Collocation and a nominal solve report too.
    let o = desens(&[
        "solve",
        "--case",
        "mass-spring",
        "--solver",
        "shooting",
        "--progress",
    ]);
    assert!(
        stderr(&o).contains("nominal solve: Newton iteration"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn the_time_limit_also_bounds_the_exact_friction_planner() {
    // The robust exact-friction chain of test case II (several multi-arc homotopy steps) with a
    // limit far below its run time: every Newton iteration of every arc sees the deadline.
    let out = scratch("time-limit-exact");
    let start = std::time::Instant::now();
    let o = desens(&[
        "solve",
        "--case",
        "flexible-link",
        "--friction",
        "exact",
        "--robust",
        "--time-limit",
        "0.001",
        "--out",
        s(&out),
    ]);
    let wall = start.elapsed().as_secs_f64();
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(wall < 15.0, "{wall} s");
    // Nothing but the failure report is written.
    assert!(!out.join("solution.json").exists());
    assert!(out.join("failed/report.json").exists(), "{}", stderr(&o));
}

#[test]
fn solve_with_a_range_plans_minimax_within_the_first_order_effort_and_reports_the_grid() {
    let out = scratch("range");
    let o = desens(&[
        "solve",
        "--case",
        "mass-spring",
        "--range",
        "k=0.6:1.4",
        "--points",
        "3",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(stdout(&o).contains("range plan (minimax over k in [0.6, 1.4])"));
    let report = json(&out.join("report.json"));
    // `--range` alone desensitizes k: the first-order plan is the paper's robust plan.
    assert!((report["cost"].as_f64().unwrap() - 69.982408).abs() < 1e-5);
    let range = &report["range"];
    assert_eq!(range["kind"], "minimax");
    assert_eq!(range["request"]["points"], 3);
    let grid = range["grid"].as_array().unwrap();
    assert_eq!(grid.len(), 81);
    assert_eq!(
        (grid[0].as_f64(), grid[80].as_f64()),
        (Some(0.6), Some(1.4))
    );
    let (cost, first) = (
        range["cost"].as_f64().unwrap(),
        range["first_order_cost"].as_f64().unwrap(),
    );
    assert!(cost <= first + 1e-9, "{cost} vs {first}");
    let ratio = range["worst_case_ratio"].as_f64().unwrap();
    // The first-order plan's worst case over [0.6, 1.4] is 0.046 (at k = 0.6); the range plan's
    // is about 0.73 of it (docs/robustness.md).
    let first_worst = range["first_order_worst_case_residual"].as_f64().unwrap();
    assert!((first_worst - 4.6249e-2).abs() < 1e-4, "{first_worst}");
    assert!(ratio < 0.8, "worst-case ratio {ratio}");
    let control = std::fs::read_to_string(out.join("range_control.csv")).unwrap();
    assert_eq!(control.lines().next(), Some("t,u"));
    assert_eq!(control.lines().count(), 402);
    // A range whose interval misses the nominal value is an input error, before any work.
    let bad = scratch("range-bad");
    let o = desens(&[
        "solve",
        "--case",
        "mass-spring",
        "--range",
        "k=1.2:1.4",
        "--out",
        bad.to_str().unwrap(),
    ]);
    assert_input_error(&o, "nominal value must lie in the interval");
    assert!(!bad.exists());
    let o = desens(&["solve", "--case", "mass-spring", "--points", "3"]);
    assert_input_error(&o, "need a range");
}

/// A plant with a rigid-body mode (two equal masses and a spring, the force on mass 1): the
/// robust chain finds `S[x2/k]` and `S[v2/k]` redundant at the nominal plan, drops them, names
/// them in report.json and on stdout, and the plan still has `S(tf) = 0`.
#[test]
fn solve_names_the_redundant_conditions_it_drops() {
    let dir = scratch("redundant");
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("two_mass.json");
    std::fs::write(
        &file,
        r#"{
  "plant": {
    "states": ["x1", "v1", "x2", "v2"],
    "controls": ["u"],
    "parameters": { "k": 1.0 },
    "dynamics": ["v1", "u - k*(x1 - x2)", "v2", "k*(x1 - x2)"],
    "running_cost": "u^2*0.5",
    "output": "x2"
  },
  "tf": 4.0,
  "initial": [0.0, 0.0, 0.0, 0.0],
  "terminal": [1.0, 0.0, 1.0, 0.0],
  "desensitize": ["k"]
}"#,
    )
    .unwrap();
    let out = dir.join("out");
    let o = desens(&[
        "solve",
        "--problem",
        file.to_str().expect("utf-8"),
        "--out",
        out.to_str().expect("utf-8"),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(
        stdout(&o).contains("redundant terminal conditions dropped: S[x2/k], S[v2/k] (rank 6 of 8"),
        "{}",
        stdout(&o)
    );
    let report = json(&out.join("report.json"));
    assert_eq!(report["converged"], true);
    let r = &report["redundant_conditions"];
    assert_eq!(r["checked"], true);
    assert_eq!(r["dropped"], serde_json::json!(["S[x2/k]", "S[v2/k]"]));
    assert_eq!(
        (r["conditions"].as_u64(), r["rank"].as_u64()),
        (Some(8), Some(6))
    );
    // The dropped conditions still hold: every S(tf) component of the plan vanishes.
    let solution = json(&out.join("solution.json"));
    let last = solution["knots"].as_array().unwrap().last().unwrap()["y"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect::<Vec<_>>();
    let s_tf = &last[4..8];
    assert!(s_tf.iter().all(|v| v.abs() < 1e-8), "{s_tf:?}");
    // A plant without a rigid-body mode: checked, nothing dropped, nothing printed.
    let ms = scratch("redundant-ms");
    let o = desens(&[
        "solve",
        "--case",
        "mass-spring",
        "--robust",
        "--out",
        ms.to_str().expect("utf-8"),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    // (The scratch directory's name, printed with the results, contains "redundant" too.)
    assert!(
        !stdout(&o).contains("redundant terminal conditions"),
        "{}",
        stdout(&o)
    );
    let r = &json(&ms.join("report.json"))["redundant_conditions"];
    // x and S of the two states: four conditions, all independent.
    assert_eq!(
        (r["checked"].as_bool(), r["conditions"].as_u64()),
        (Some(true), Some(4))
    );
    assert_eq!(r["rank"].as_u64(), Some(4));
    assert_eq!(r["dropped"], serde_json::json!([]));
}

/// A check of `value` against the subset of JSON Schema that schemars writes for the problem
/// file (`$ref`, `type`, `properties`, `required`, `additionalProperties`, `items`, `anyOf`,
/// `oneOf`, `enum`, `const`); the first violation, with its path.
fn violation(schema: &Value, root: &Value, value: &Value, path: &str) -> Option<String> {
    if let Some(r) = schema.get("$ref").and_then(Value::as_str) {
        let name = r.trim_start_matches("#/$defs/");
        let target = &root["$defs"][name];
        assert!(!target.is_null(), "dangling $ref {r}");
        return violation(target, root, value, path);
    }
    for key in ["anyOf", "oneOf"] {
        if let Some(branches) = schema.get(key).and_then(Value::as_array) {
            let fits = branches
                .iter()
                .filter(|b| violation(b, root, value, path).is_none())
                .count();
            if fits == 0 || (key == "oneOf" && fits > 1) {
                return Some(format!("{path}: fits {fits} branches of {key}"));
            }
        }
    }
    if let Some(options) = schema.get("enum").and_then(Value::as_array)
        && !options.contains(value)
    {
        return Some(format!("{path}: {value} is not one of {options:?}"));
    }
    if let Some(c) = schema.get("const")
        && c != value
    {
        return Some(format!("{path}: {value} is not {c}"));
    }
    if let Some(types) = schema.get("type") {
        let types: Vec<&str> = match types {
            Value::String(t) => vec![t.as_str()],
            Value::Array(ts) => ts.iter().filter_map(Value::as_str).collect(),
            _ => vec![],
        };
        let is = |t: &str| match t {
            "object" => value.is_object(),
            "array" => value.is_array(),
            "string" => value.is_string(),
            "number" => value.is_number(),
            "integer" => value.is_u64() || value.is_i64(),
            "boolean" => value.is_boolean(),
            "null" => value.is_null(),
            _ => false,
        };
        if !types.iter().any(|t| is(t)) {
            return Some(format!("{path}: {value} is not of type {types:?}"));
        }
    }
    if let (Some(object), Some(properties)) = (value.as_object(), schema.get("properties")) {
        for required in schema["required"].as_array().into_iter().flatten() {
            let name = required.as_str().unwrap_or_default();
            if !object.contains_key(name) {
                return Some(format!("{path}: missing field `{name}`"));
            }
        }
        for (key, v) in object {
            match properties.get(key) {
                Some(s) => {
                    if let Some(e) = violation(s, root, v, &format!("{path}.{key}")) {
                        return Some(e);
                    }
                }
                None if schema.get("additionalProperties") == Some(&Value::Bool(false)) => {
                    return Some(format!("{path}: unknown field `{key}`"));
                }
                None => {}
            }
        }
    }
    if let (Some(items), Some(schema_items)) = (value.as_array(), schema.get("items")) {
        for (i, v) in items.iter().enumerate() {
            if let Some(e) = violation(schema_items, root, v, &format!("{path}[{i}]")) {
                return Some(e);
            }
        }
    }
    None
}

#[test]
fn schema_describes_the_problem_files_the_tool_reads() {
    let out = desens(&["schema"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let schema: Value = serde_json::from_slice(&out.stdout).expect("the schema is JSON");
    for field in [
        "plant",
        "t0",
        "tf",
        "initial",
        "terminal",
        "desensitize",
        "solver",
    ] {
        assert!(
            !schema["properties"][field].is_null(),
            "no `{field}` in the schema"
        );
    }
    // Every shipped problem file (built-in cases, equations, exact friction) fits the schema.
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/problems");
    let mut files = 0;
    for entry in std::fs::read_dir(&dir).expect("examples/problems") {
        let path = entry.expect("entry").path();
        let file: Value =
            serde_json::from_str(&std::fs::read_to_string(&path).expect("readable")).expect("JSON");
        if let Some(e) = violation(&schema, &schema, &file, "") {
            panic!("{} does not fit the schema: {e}", path.display());
        }
        files += 1;
    }
    assert!(files >= 4, "only {files} problem files");
    // And files the tool rejects do not fit it: a misspelt field, a wrong type, a case that
    // does not exist.
    let pendulum: Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("pendulum.json")).expect("pendulum.json"),
    )
    .expect("JSON");
    let bad = |edit: &dyn Fn(&mut Value)| {
        let mut v = pendulum.clone();
        edit(&mut v);
        v
    };
    let cases = [
        (
            bad(&|v| v["plnt"] = v["plant"].clone()),
            "unknown field `plnt`",
        ),
        (bad(&|v| v["tf"] = Value::from("two")), ".tf"),
        (bad(&|v| v["plant"]["states"] = Value::from(3)), ".plant"),
        (
            bad(&|v| v["solver"] = serde_json::json!({"method": "euler"})),
            ".solver",
        ),
    ];
    let scratch = std::env::temp_dir().join(format!("desens-schema-{}", std::process::id()));
    std::fs::create_dir_all(&scratch).expect("scratch dir");
    for (i, (file, expected)) in cases.iter().enumerate() {
        let e = violation(&schema, &schema, file, "").expect("the schema rejects it");
        assert!(e.contains(expected), "{e} (expected {expected})");
        let path = scratch.join(format!("bad{i}.json"));
        std::fs::write(&path, serde_json::to_vec(file).expect("JSON")).expect("write");
        let out = desens(&["solve", path.to_str().expect("utf-8 path")]);
        assert_eq!(out.status.code(), Some(2), "the tool rejects it too: {e}");
    }
    std::fs::remove_dir_all(&scratch).ok();
}
