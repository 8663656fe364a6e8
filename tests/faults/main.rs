//! Fault tests of the `d2rf` binary: a corpus of bad inputs, `kill -9` at seeded random points of a
//! smoke run (training included), a file-size limit (disk full) and NaN/Inf inside inputs.
//!
//! Each prints a `FAULTS …` line with its counts (what `examples/bench/RESULTS.md` quotes):
//! `cargo test --release --test faults -- --nocapture 2>&1 | grep FAULTS`.
//!
//! `inputs` holds the bad-input corpus and NaN/Inf inside inputs, `kills` the `kill -9` run,
//! `disk_full` the file-size limit, `races` writers and shards sharing one cache.

#[path = "../common/mod.rs"]
mod common;

mod disk_full;
mod inputs;
mod kills;
mod races;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde_json::Value;

fn s(p: &Path) -> String {
    p.to_str().unwrap().to_string()
}

/// Complete artifacts in a workspace's cache, per stage.
fn cached(ws: &Path) -> BTreeMap<String, usize> {
    let mut out = BTreeMap::new();
    let Ok(dirs) = std::fs::read_dir(ws.join("cache")) else { return out };
    for d in dirs.flatten() {
        let n = std::fs::read_dir(d.path()).map(|e| e.flatten().filter(|a| a.path().join("manifest.json").exists()).count()).unwrap_or(0);
        if n > 0 {
            out.insert(d.file_name().to_string_lossy().into_owned(), n);
        }
    }
    out
}

/// The demo's nerfstudio cameras, as JSON (for making bad variants of it).
fn demo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/demo")
}

fn manifest_of(dir: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(dir.join("manifest.json")).unwrap()).unwrap()
}
