//! All-or-nothing output folders, for the `desens` tool and the examples (feature `cli`).
//!
//! A run never writes into its `--out DIR` directly. It
//!
//! 1. **locks** `DIR` before any work ([`Target::prepare`]): an advisory lock (`flock`) on the
//!    hidden file `.NAME.desens-lock` beside `DIR`, so a second run into the same folder is
//!    refused at once (status 2) instead of racing; the kernel drops the lock when a process
//!    dies, whatever killed it. The same step checks that the parent is writable, that `DIR`
//!    (when it exists) holds nothing but files `desens` writes, and removes the temporaries of
//!    runs that were killed;
//! 2. **stages** every file in a fresh hidden folder `.NAME.desens-tmp-PID` beside `DIR`
//!    ([`Staged::stage`]), ending with `manifest.json` (the command, the status, every file
//!    with its size and FNV-1a hash), which `simulate` and `--guess` check;
//! 3. **swaps** the staged folder in ([`Staged::commit`]): with one `renameat2(RENAME_EXCHANGE)`
//!    when `DIR` exists (the old folder lands in the temporary's name and is then removed), with
//!    one `rename` when it does not. A SIGKILL at any moment therefore leaves `DIR` either as it
//!    was or completely new, never a mix, plus at most one temporary that the next run removes.
//!
//! A failed run ([`Staged::commit_failed`]) swaps its folder in as `DIR/failed/` instead, so a
//! converged plan in `DIR` is never replaced by a failure. SIGINT, SIGTERM and SIGHUP are
//! handled ([`install_signal_handlers`]): the staging folder is removed and the process exits
//! with `128 + signal` without touching `DIR`; a signal during the swap waits for it to finish.

use crate::error::FileError;
use serde_json::{Value, json};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// The staging folder of the running process, for the signal handler to remove.
static STAGING: Mutex<Option<PathBuf>> = Mutex::new(None);

/// Names the `desens` tool writes into an output folder; a folder holding anything else is not
/// replaced ([`Target::prepare`]).
pub const KNOWN: &[&str] = &[
    "manifest.json",
    "problem.json",
    "solution.json",
    "last_iterate.json",
    "nominal.json",
    "robust.json",
    "report.json",
    "trajectory.csv",
    "nominal_trajectory.csv",
    "robust_trajectory.csv",
    "sweep.csv",
    "sweep.json",
    "simulation.csv",
    "residual.json",
    "summary.json",
    "failed",
    "mass_spring",
    "flexible_link",
];

/// True for a name in [`KNOWN`].
pub fn known(name: &str) -> bool {
    KNOWN.contains(&name)
}

/// The manifest's file name.
pub const MANIFEST: &str = "manifest.json";

fn write_error(path: &Path, source: std::io::Error) -> FileError {
    FileError::Write {
        path: path.display().to_string(),
        source,
    }
}

fn other(path: &Path, message: String) -> FileError {
    write_error(path, std::io::Error::other(message))
}

/// 64-bit FNV-1a of `bytes`, as 16 hex digits (detects edits and mixed files, not attacks).
pub fn fnv1a(bytes: &[u8]) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    format!("{h:016x}")
}

/// The output folder of a run, locked for the run's lifetime.
pub struct Target {
    dir: PathBuf,
    parent: PathBuf,
    name: String,
    lock_path: PathBuf,
    _lock: File,
}

impl Target {
    /// Locks `dir` for this run and checks that it can be written: its parent is created if
    /// missing and must be writable; an existing `dir` must be a folder holding only files
    /// `desens` writes ([`KNOWN`]). Temporaries of killed runs beside it are removed.
    pub fn prepare(dir: &Path) -> Result<Self, FileError> {
        Self::prepare_with(dir, known)
    }

    /// [`Target::prepare`] with the names an existing `dir` may hold given by `allowed` (an
    /// example's folder holds CSV files and figures, for instance).
    pub fn prepare_with(dir: &Path, allowed: fn(&str) -> bool) -> Result<Self, FileError> {
        if dir.exists() && !dir.is_dir() {
            return Err(other(dir, "exists and is not a directory".to_string()));
        }
        let name = dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .filter(|n| n != "." && n != "..")
            .ok_or_else(|| other(dir, "--out must name a folder (not . or ..)".into()))?;
        let parent = match dir.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        std::fs::create_dir_all(&parent).map_err(|e| write_error(&parent, e))?;
        let lock_path = parent.join(format!(".{name}.desens-lock"));
        let lock = File::options()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&lock_path)
            .map_err(|e| write_error(&lock_path, e))?;
        match lock.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                return Err(other(
                    dir,
                    "another desens run is writing this folder (locked)".into(),
                ));
            }
            Err(std::fs::TryLockError::Error(e)) => return Err(write_error(&lock_path, e)),
        }
        let target = Self {
            dir: dir.to_path_buf(),
            parent,
            name,
            lock_path,
            _lock: lock,
        };
        target.recover()?;
        if target.dir.is_dir() {
            let entries = std::fs::read_dir(&target.dir).map_err(|e| write_error(dir, e))?;
            for entry in entries.flatten() {
                let n = entry.file_name().to_string_lossy().into_owned();
                if !allowed(&n) {
                    return Err(other(
                        dir,
                        format!(
                            "holds {n:?}, which desens did not write; refusing to replace the folder"
                        ),
                    ));
                }
            }
        }
        Ok(target)
    }

    /// Removes the temporaries of killed runs (safe: we hold the lock), and puts back an old
    /// folder that a killed two-rename swap left aside.
    fn recover(&self) -> Result<(), FileError> {
        let tmp = format!(".{}.desens-tmp-", self.name);
        let old = format!(".{}.desens-old-", self.name);
        let Ok(entries) = std::fs::read_dir(&self.parent) else {
            return Ok(());
        };
        for entry in entries.flatten() {
            let n = entry.file_name().to_string_lossy().into_owned();
            let path = entry.path();
            if n.starts_with(&tmp) {
                let _ = std::fs::remove_dir_all(&path);
            } else if n.starts_with(&old) {
                if self.dir.exists() {
                    let _ = std::fs::remove_dir_all(&path);
                } else {
                    std::fs::rename(&path, &self.dir).map_err(|e| write_error(&self.dir, e))?;
                }
            }
        }
        Ok(())
    }

    /// A fresh staging folder for this run's files.
    pub fn staging(&self) -> Result<Staged<'_>, FileError> {
        let path = self
            .parent
            .join(format!(".{}.desens-tmp-{}", self.name, std::process::id()));
        let _ = std::fs::remove_dir_all(&path);
        let mut guard = STAGING.lock().unwrap_or_else(|p| p.into_inner());
        std::fs::create_dir(&path).map_err(|e| write_error(&path, e))?;
        *guard = Some(path.clone());
        Ok(Staged {
            target: self,
            path,
            files: Vec::new(),
            done: false,
        })
    }
}

impl Drop for Target {
    fn drop(&mut self) {
        // The lock is released when the file closes; the file itself is only a name.
        let _ = std::fs::remove_file(&self.lock_path);
    }
}

/// Files staged for one swap into a [`Target`].
pub struct Staged<'a> {
    target: &'a Target,
    path: PathBuf,
    files: Vec<(String, usize, String)>,
    done: bool,
}

impl Staged<'_> {
    /// Writes `contents` as `name` (a path relative to the output folder).
    pub fn stage(&mut self, name: &str, contents: &[u8]) -> Result<(), FileError> {
        let path = self.path.join(name);
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).map_err(|e| write_error(parent, e))?;
        }
        std::fs::write(&path, contents).map_err(|e| write_error(&self.target.dir.join(name), e))?;
        self.files
            .push((name.to_string(), contents.len(), fnv1a(contents)));
        Ok(())
    }

    /// The staging folder itself, for writers that need a path (figures, CSV helpers): what
    /// they write there is recorded by [`Staged::commit_tree`].
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Records every file under the staging folder that [`Staged::stage`] did not write (the
    /// files written through [`Staged::path`]), then swaps the folder in as
    /// [`Staged::commit`] does.
    pub fn commit_tree(mut self, command: &str, status: &str) -> Result<PathBuf, FileError> {
        self.record_tree()?;
        self.commit(command, status)
    }

    /// [`Staged::commit_failed`] for a folder written through [`Staged::path`].
    pub fn commit_tree_failed(mut self, command: &str) -> Result<PathBuf, FileError> {
        self.record_tree()?;
        self.commit_failed(command)
    }

    fn record_tree(&mut self) -> Result<(), FileError> {
        let mut pending = vec![self.path.clone()];
        let mut found = Vec::new();
        while let Some(dir) = pending.pop() {
            let entries = std::fs::read_dir(&dir).map_err(|e| write_error(&dir, e))?;
            for entry in entries.flatten() {
                let path = entry.path();
                if path.is_dir() {
                    pending.push(path);
                } else if let Ok(relative) = path.strip_prefix(&self.path) {
                    let name = relative.to_string_lossy().into_owned();
                    if name != MANIFEST && !self.files.iter().any(|(n, _, _)| *n == name) {
                        let bytes = std::fs::read(&path).map_err(|e| write_error(&path, e))?;
                        found.push((name, bytes.len(), fnv1a(&bytes)));
                    }
                }
            }
        }
        found.sort();
        self.files.extend(found);
        Ok(())
    }

    fn write_manifest(&mut self, command: &str, status: &str) -> Result<(), FileError> {
        let files: serde_json::Map<String, Value> = self
            .files
            .iter()
            .map(|(n, len, hash)| (n.clone(), json!({"bytes": len, "fnv1a64": hash})))
            .collect();
        let manifest = json!({
            "tool": format!("desens {}", env!("CARGO_PKG_VERSION")),
            "command": command,
            "status": status,
            "pid": std::process::id(),
            "files": files,
        });
        let bytes = serde_json::to_vec_pretty(&manifest).unwrap_or_default();
        let path = self.path.join(MANIFEST);
        std::fs::write(&path, bytes).map_err(|e| write_error(&path, e))?;
        // The files reach the disk before the folder is swapped in.
        if let Ok(f) = File::open(&path) {
            let _ = f.sync_all();
        }
        Ok(())
    }

    /// Swaps the staged folder in as the output folder (status `"converged"` or `"ok"` in the
    /// manifest).
    pub fn commit(mut self, command: &str, status: &str) -> Result<PathBuf, FileError> {
        self.write_manifest(command, status)?;
        let dir = self.target.dir.clone();
        self.swap_into(&dir)?;
        Ok(dir)
    }

    /// Swaps the staged folder in as `DIR/failed/`, leaving the rest of `DIR` as it was.
    pub fn commit_failed(mut self, command: &str) -> Result<PathBuf, FileError> {
        self.write_manifest(command, "failed")?;
        let dir = self.target.dir.clone();
        if !dir.exists() {
            std::fs::create_dir(&dir).map_err(|e| write_error(&dir, e))?;
        }
        let failed = dir.join("failed");
        self.swap_into(&failed)?;
        Ok(failed)
    }

    fn swap_into(&mut self, dest: &Path) -> Result<(), FileError> {
        let mut guard = STAGING.lock().unwrap_or_else(|p| p.into_inner());
        let result = if dest.exists() {
            exchange(&self.path, dest).or_else(|_| {
                // Filesystems without RENAME_EXCHANGE: two renames; `recover` puts the old
                // folder back if a kill falls between them.
                let aside = self.target.parent.join(format!(
                    ".{}.desens-old-{}",
                    self.target.name,
                    std::process::id()
                ));
                std::fs::rename(dest, &aside)?;
                std::fs::rename(&self.path, dest)?;
                std::fs::rename(&aside, &self.path)
            })
        } else {
            std::fs::rename(&self.path, dest)
        };
        result.map_err(|e| write_error(dest, e))?;
        // What is at the staging path now is the old folder (or nothing).
        let _ = std::fs::remove_dir_all(&self.path);
        *guard = None;
        self.done = true;
        Ok(())
    }
}

impl Drop for Staged<'_> {
    fn drop(&mut self) {
        if !self.done {
            let mut guard = STAGING.lock().unwrap_or_else(|p| p.into_inner());
            let _ = std::fs::remove_dir_all(&self.path);
            *guard = None;
        }
    }
}

/// Atomically exchanges two paths (Linux `renameat2(RENAME_EXCHANGE)`).
#[cfg(target_os = "linux")]
fn exchange(a: &Path, b: &Path) -> std::io::Result<()> {
    use std::ffi::CString;
    use std::os::unix::ffi::OsStrExt;
    let ca = CString::new(a.as_os_str().as_bytes()).map_err(std::io::Error::other)?;
    let cb = CString::new(b.as_os_str().as_bytes()).map_err(std::io::Error::other)?;
    // SAFETY: both arguments are valid NUL-terminated paths that outlive the call.
    let rc = unsafe {
        libc::renameat2(
            libc::AT_FDCWD,
            ca.as_ptr(),
            libc::AT_FDCWD,
            cb.as_ptr(),
            libc::RENAME_EXCHANGE,
        )
    };
    if rc == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

#[cfg(not(target_os = "linux"))]
fn exchange(_a: &Path, _b: &Path) -> std::io::Result<()> {
    Err(std::io::Error::from(std::io::ErrorKind::Unsupported))
}

/// Handles SIGINT, SIGTERM and SIGHUP on a thread of their own: the staging folder (if any) is
/// removed, a line goes to stderr and the process exits with `128 + signal`. A swap in
/// progress finishes first (it holds the staging lock).
pub fn install_signal_handlers() {
    use signal_hook::consts::{SIGHUP, SIGINT, SIGTERM};
    let Ok(mut signals) = signal_hook::iterator::Signals::new([SIGINT, SIGTERM, SIGHUP]) else {
        return;
    };
    std::thread::spawn(move || {
        if let Some(signal) = signals.forever().next() {
            let mut guard = STAGING.lock().unwrap_or_else(|p| p.into_inner());
            if let Some(path) = guard.take() {
                let _ = std::fs::remove_dir_all(path);
            }
            let name = match signal {
                SIGINT => "SIGINT",
                SIGTERM => "SIGTERM",
                _ => "SIGHUP",
            };
            eprintln!("desens: interrupted by {name}; the output folder was left as it was");
            // The lock file is only a name; the lock dies with the process.
            std::process::exit(128 + signal);
        }
    });
}

/// Checks a saved file against the manifest of its folder, when there is one: the file must be
/// listed with the same size and hash. Returns the manifest's status (`None` without a
/// manifest).
pub fn check_manifest(file: &Path) -> Result<Option<String>, FileError> {
    let Some(dir) = file.parent() else {
        return Ok(None);
    };
    let dir = if dir.as_os_str().is_empty() {
        Path::new(".")
    } else {
        dir
    };
    let manifest_path = dir.join(MANIFEST);
    if !manifest_path.is_file() {
        return Ok(None);
    }
    let text = crate::problem_file::read_capped(
        &manifest_path,
        crate::problem_file::DEFAULT_MAX_INPUT_BYTES,
    )?;
    let bad = |defect: &'static str| FileError::InvalidSolution {
        path: file.display().to_string(),
        knot: 0,
        defect,
    };
    let manifest: Value = serde_json::from_str(&text)
        .map_err(|_| bad("its folder's manifest.json is not valid JSON"))?;
    let name = file
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let Some(entry) = manifest["files"].get(&name) else {
        return Err(bad(
            "it is not listed in its folder's manifest.json (a file of another run?)",
        ));
    };
    let bytes = std::fs::read(file).map_err(|source| FileError::Read {
        path: file.display().to_string(),
        source,
    })?;
    if entry["bytes"].as_u64() != Some(bytes.len() as u64)
        || entry["fnv1a64"].as_str() != Some(fnv1a(&bytes).as_str())
    {
        return Err(bad(
            "it differs from what its folder's manifest.json records (edited, or mixed with another run)",
        ));
    }
    Ok(manifest["status"].as_str().map(str::to_string))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("desens-output-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("scratch folder");
        dir
    }

    fn csv_or_known(name: &str) -> bool {
        known(name) || name.ends_with(".csv")
    }

    /// A folder written through `Staged::path` replaces the old one at once, with every file in
    /// its manifest; a failed run goes to `DIR/failed/` and leaves the good files; a folder
    /// holding a file the policy does not allow is refused.
    #[test]
    fn tree_commits_replace_failures_keep_and_foreign_folders_are_refused() {
        let root = scratch("tree");
        let out = root.join("results");
        let target = Target::prepare_with(&out, csv_or_known).expect("prepare");
        let staging = target.staging().expect("staging");
        std::fs::create_dir_all(staging.path().join("mass_spring")).expect("subfolder");
        std::fs::write(staging.path().join("mass_spring/a.csv"), "t,u\n0,1\n").expect("write");
        std::fs::write(staging.path().join("b.csv"), "x\n").expect("write");
        staging.commit_tree("test", "ok").expect("commit");
        let manifest: Value =
            serde_json::from_str(&std::fs::read_to_string(out.join(MANIFEST)).expect("manifest"))
                .expect("json");
        assert_eq!(manifest["files"]["mass_spring/a.csv"]["bytes"], 8);
        assert_eq!(manifest["files"]["b.csv"]["bytes"], 2);
        assert_eq!(manifest["status"], "ok");

        // A failed second run: its files go to failed/, the good plan stays.
        let staging = target.staging().expect("staging");
        std::fs::write(staging.path().join("b.csv"), "partial").expect("write");
        let failed = staging.commit_tree_failed("test").expect("commit failed");
        assert_eq!(failed, out.join("failed"));
        assert_eq!(
            std::fs::read_to_string(out.join("b.csv")).expect("kept"),
            "x\n"
        );
        assert_eq!(
            std::fs::read_to_string(failed.join("b.csv")).expect("failed"),
            "partial"
        );
        drop(target);

        // A folder with a file the policy does not know is not replaced.
        std::fs::write(out.join("notes.txt"), "mine").expect("write");
        let refused = Target::prepare_with(&out, csv_or_known);
        assert!(
            refused
                .err()
                .is_some_and(|e| e.to_string().contains("notes.txt"))
        );
        let _ = std::fs::remove_dir_all(&root);
    }
}
