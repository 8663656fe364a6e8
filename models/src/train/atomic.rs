//! Writes a reader never sees half done: a file through a synced temporary and a rename, a
//! directory filled under a temporary name and renamed over the old one.

use std::fs;
use std::io::Write;
use std::path::Path;

use crate::error::{io_err, Result};

/// Write `bytes` to `path` through a synced temporary file.
pub(super) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension("tmp");
    {
        let mut f = fs::File::create(&tmp).map_err(io_err(&tmp))?;
        f.write_all(bytes).map_err(io_err(&tmp))?;
        f.sync_all().map_err(io_err(&tmp))?;
    }
    fs::rename(&tmp, path).map_err(io_err(path))
}

/// An empty directory at `tmp`, left over contents of an interrupted write removed.
pub(super) fn fresh_dir(tmp: &Path) -> Result<()> {
    if tmp.exists() {
        fs::remove_dir_all(tmp).map_err(io_err(tmp))?;
    }
    fs::create_dir_all(tmp).map_err(io_err(tmp))
}

/// The complete directory `tmp` renamed to `dst`, replacing what was there.
pub(super) fn replace_dir(tmp: &Path, dst: &Path) -> Result<()> {
    if dst.exists() {
        fs::remove_dir_all(dst).map_err(io_err(dst))?;
    }
    fs::rename(tmp, dst).map_err(io_err(dst))
}
