//! All-or-nothing output: files are staged as hidden temporary files in the output directory
//! and renamed into place by [`Output::commit`]; dropped uncommitted, the temporaries are
//! removed (and so is the directory, if this run created it and it is empty).

use desens::error::FileError;
use std::path::{Path, PathBuf};

/// A set of files to be written into one directory.
pub struct Output {
    dir: PathBuf,
    /// Directories this run created, outermost first.
    created: Vec<PathBuf>,
    staged: Vec<(PathBuf, PathBuf)>,
    committed: bool,
}

fn write_error(path: &Path, source: std::io::Error) -> FileError {
    FileError::Write {
        path: path.display().to_string(),
        source,
    }
}

impl Output {
    /// Output into `dir`; nothing is created before the first [`Self::stage`].
    pub fn new(dir: &Path) -> Self {
        Self {
            dir: dir.to_path_buf(),
            created: Vec::new(),
            staged: Vec::new(),
            committed: false,
        }
    }

    /// Creates `dir` and its missing ancestors, remembering which.
    fn ensure_dir(&mut self, dir: &Path) -> Result<(), FileError> {
        let mut missing = Vec::new();
        let mut d = dir;
        while !d.as_os_str().is_empty() && !d.exists() {
            missing.push(d.to_path_buf());
            match d.parent() {
                Some(p) => d = p,
                None => break,
            }
        }
        std::fs::create_dir_all(dir).map_err(|e| write_error(dir, e))?;
        self.created.extend(missing.into_iter().rev());
        Ok(())
    }

    /// Writes `contents` to a temporary file that [`Self::commit`] renames to `name` (a path
    /// relative to the output directory).
    pub fn stage(&mut self, name: &str, contents: &[u8]) -> Result<(), FileError> {
        let target = self.dir.join(name);
        let parent = target.parent().unwrap_or(&self.dir).to_path_buf();
        self.ensure_dir(&parent)?;
        let file_name = target
            .file_name()
            .map_or_else(|| name.to_string(), |f| f.to_string_lossy().into_owned());
        let temp = parent.join(format!(".{file_name}.tmp-{}", std::process::id()));
        std::fs::write(&temp, contents).map_err(|e| {
            let _ = std::fs::remove_file(&temp);
            write_error(&target, e)
        })?;
        self.staged.push((temp, target));
        Ok(())
    }

    /// Renames every staged file into place.
    pub fn commit(mut self) -> Result<Vec<PathBuf>, FileError> {
        let mut written = Vec::new();
        while !self.staged.is_empty() {
            let (temp, target) = self.staged.remove(0);
            if let Err(e) = std::fs::rename(&temp, &target) {
                let _ = std::fs::remove_file(&temp);
                return Err(write_error(&target, e));
            }
            written.push(target);
        }
        self.committed = true;
        Ok(written)
    }
}

impl Drop for Output {
    fn drop(&mut self) {
        if self.committed {
            return;
        }
        for (temp, _) in &self.staged {
            let _ = std::fs::remove_file(temp);
        }
        for dir in self.created.iter().rev() {
            // Only succeeds when empty.
            let _ = std::fs::remove_dir(dir);
        }
    }
}
