//! One writer per workspace: an advisory lock on `<workspace>/.lock`, holding who has it.

use std::fs::{self, File, OpenOptions};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use fs4::fs_std::FileExt;

/// Held while a run writes to the workspace; released on drop (and by the OS if the process dies).
#[derive(Debug)]
pub struct WorkspaceLock {
    file: File,
    path: PathBuf,
}

#[derive(Debug, thiserror::Error)]
pub enum LockError {
    #[error("workspace {workspace} is in use by another d2rf run ({holder}); wait for it to finish, or pass --wait")]
    Held { workspace: PathBuf, holder: String },
    /// The lock file cannot be made or locked (a read-only workspace, a path that is a file).
    #[error("{what} {path}: {reason}")]
    Io { what: &'static str, path: PathBuf, reason: std::io::Error },
}

impl WorkspaceLock {
    /// Takes the lock; `wait = false` fails at once, naming the holder, if another run has it.
    /// `who` is written into the lock file for the next one to read (pid, command).
    pub fn acquire(workspace: &Path, wait: bool, who: &str) -> Result<Self, LockError> {
        let path = workspace.join(".lock");
        let err = |reason| LockError::Io { what: "cannot lock the workspace with", path: path.clone(), reason };
        fs::create_dir_all(workspace).map_err(|reason| LockError::Io { what: "cannot create the workspace", path: workspace.to_path_buf(), reason })?;
        let mut file = OpenOptions::new().read(true).write(true).create(true).truncate(false).open(&path).map_err(err)?;
        if wait {
            file.lock_exclusive().map_err(err)?;
        } else if !file.try_lock_exclusive().map_err(err)? {
            let mut holder = String::new();
            let _ = file.read_to_string(&mut holder);
            let holder = holder.trim();
            return Err(LockError::Held {
                workspace: workspace.to_path_buf(),
                holder: if holder.is_empty() { "unknown holder".into() } else { holder.to_string() },
            });
        }
        file.set_len(0).map_err(err)?;
        file.seek(SeekFrom::Start(0)).map_err(err)?;
        write!(file, "pid {}: {who}", std::process::id()).map_err(err)?;
        file.flush().map_err(err)?;
        Ok(WorkspaceLock { file, path })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Drop for WorkspaceLock {
    fn drop(&mut self) {
        let _ = self.file.set_len(0);
        let _ = FileExt::unlock(&self.file);
    }
}
