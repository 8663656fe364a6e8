//! Writes a reader never sees half done, for every crate of the workspace: a file through a synced
//! temporary beside it and a rename, a directory emptied to build into and renamed over the old one,
//! a directory tree copied with its files synced.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

/// What failed, on which path, and the OS's reason. The reason is part of the message, not a
/// separate source, so it is printed once.
#[derive(Debug, thiserror::Error)]
#[error("{action} {}: {reason}", path.display())]
pub struct AtomicError {
    /// What was being done (`writing`, `replacing`, …), in words.
    pub action: &'static str,
    pub path: PathBuf,
    pub reason: std::io::Error,
}

fn fail(action: &'static str, path: &Path) -> impl FnOnce(std::io::Error) -> AtomicError {
    let path = path.to_path_buf();
    move |reason| AtomicError { action, path, reason }
}

/// Writes `bytes` to `path` atomically: a temporary file beside it, fsynced, renamed over.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), AtomicError> {
    let dir = path.parent().unwrap_or(Path::new("."));
    fs::create_dir_all(dir).map_err(fail("creating", dir))?;
    let mut tmp = tempfile::NamedTempFile::new_in(dir).map_err(fail("creating a file in", dir))?;
    tmp.write_all(bytes).map_err(fail("writing", path))?;
    tmp.as_file().sync_all().map_err(fail("syncing", path))?;
    tmp.persist(path).map_err(|e| AtomicError { action: "replacing", path: path.to_path_buf(), reason: e.error })?;
    Ok(())
}

/// An empty directory at `dir`, left over contents of an interrupted build removed.
pub fn fresh_dir(dir: &Path) -> Result<(), AtomicError> {
    if dir.exists() {
        fs::remove_dir_all(dir).map_err(fail("removing", dir))?;
    }
    fs::create_dir_all(dir).map_err(fail("creating", dir))
}

/// The complete directory `tmp` renamed to `dst`, replacing what was there.
pub fn replace_dir(tmp: &Path, dst: &Path) -> Result<(), AtomicError> {
    if dst.exists() {
        fs::remove_dir_all(dst).map_err(fail("removing", dst))?;
    }
    fs::rename(tmp, dst).map_err(fail("replacing", dst))
}

/// Copies the directory tree `from` to `to`, every file synced (links followed).
pub fn copy_tree(from: &Path, to: &Path) -> Result<(), AtomicError> {
    fs::create_dir_all(to).map_err(fail("creating", to))?;
    for e in fs::read_dir(from).map_err(fail("listing", from))? {
        let e = e.map_err(fail("listing", from))?;
        let (src, dst) = (e.path(), to.join(e.file_name()));
        if src.is_dir() {
            copy_tree(&src, &dst)?;
        } else {
            fs::copy(&src, &dst).map_err(fail("copying", &src))?;
            fs::File::open(&dst).and_then(|f| f.sync_all()).map_err(fail("syncing", &dst))?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A write replaces the file whole and leaves nothing beside it; a failed one names the path;
    /// a directory built under a temporary name replaces the old one whole.
    #[test]
    fn writes_replace_whole_and_leave_nothing_beside() {
        let d = tempfile::tempdir().unwrap();
        let f = d.path().join("sub/a.json");
        write_atomic(&f, b"one").unwrap();
        write_atomic(&f, b"two").unwrap();
        assert_eq!(fs::read(&f).unwrap(), b"two");
        assert_eq!(fs::read_dir(d.path().join("sub")).unwrap().count(), 1);
        let e = write_atomic(&f.join("b.json"), b"").unwrap_err();
        assert!(e.to_string().starts_with(&format!("creating {}: ", f.display())), "{e}");
        let (tmp, dst) = (d.path().join(".tmp-dst"), d.path().join("dst"));
        fresh_dir(&dst).unwrap();
        fs::write(dst.join("old"), "old").unwrap();
        fs::create_dir_all(tmp.join("stale")).unwrap();
        fresh_dir(&tmp).unwrap();
        assert_eq!(fs::read_dir(&tmp).unwrap().count(), 0, "an interrupted build's leftovers are removed");
        fs::write(tmp.join("new"), "new").unwrap();
        replace_dir(&tmp, &dst).unwrap();
        assert!(!tmp.exists() && !dst.join("old").exists());
        assert_eq!(fs::read_to_string(dst.join("new")).unwrap(), "new");
    }
}
