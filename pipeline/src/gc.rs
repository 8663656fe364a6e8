//! Cache upkeep: leftovers of dead runs in `tmp/`, artifacts no pointer uses, and a full check of
//! every artifact's files against its manifest.
//!
//! Callers hold the workspace lock. With a shared cache (`--cache`) other workspaces' pointers are
//! not seen here, so [`collect`] is meant for a workspace's own `cache/`.

use std::collections::{BTreeMap, BTreeSet};
use std::fs;
use std::path::{Path, PathBuf};

use crate::cache::{io, read_manifest, verify, CacheError, Damage, Manifest};
use crate::workspace::Workspace;

/// Whether process `pid` is running (on systems without `/proc`, every other process counts as
/// running, so nothing of it is removed).
fn alive(pid: u32) -> bool {
    if pid == std::process::id() {
        return true;
    }
    let proc = Path::new("/proc");
    !proc.join("self").exists() || proc.join(pid.to_string()).exists()
}

/// The process that made a `tmp/` entry: the number after its last `-` ([`crate::cache::Store::tmp_path`]).
fn owner(name: &str) -> Option<u32> {
    name.rsplit_once('-')?.1.parse().ok()
}

/// Removes the entries of `tmp/` whose owning process is no longer running; returns them.
pub fn clean_tmp(ws: &Workspace) -> Vec<PathBuf> {
    let Ok(entries) = fs::read_dir(&ws.store.tmp_root) else { return Vec::new() };
    let mut removed = Vec::new();
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if owner(&name).is_some_and(|pid| !alive(pid)) {
            let path = e.path();
            let gone = if path.is_dir() { fs::remove_dir_all(&path) } else { fs::remove_file(&path) };
            if gone.is_ok() {
                removed.push(path);
            }
        }
    }
    removed.sort();
    removed
}

/// What [`collect`] removed.
#[derive(Debug, Default)]
pub struct GcReport {
    /// Leftovers of dead runs in `tmp/`.
    pub tmp: Vec<PathBuf>,
    /// Artifact directories (and incomplete directories in the cache).
    pub artifacts: Vec<PathBuf>,
    /// Bytes freed.
    pub bytes: u64,
    /// The cache is shared with other workspaces (`--cache`): their pointers are not seen
    /// here, so no artifact was removed.
    pub shared_cache_kept: bool,
}

/// One artifact directory of the cache: `<cache>/<stage>-v<N>/<key>/`.
struct Entry {
    stage: String,
    dir: PathBuf,
    current: bool,
    manifest: Result<Option<Manifest>, CacheError>,
}

fn entries(ws: &Workspace) -> Result<Vec<Entry>, CacheError> {
    let root = &ws.store.cache_root;
    let current: BTreeSet<PathBuf> = match fs::read_dir(ws.root.join("current")) {
        Ok(rd) => rd
            .flatten()
            .filter_map(|e| e.path().file_stem().and_then(|s| ws.pointer(&s.to_string_lossy())))
            .map(|p| ws.artifact_dir(&p))
            .collect(),
        Err(_) => BTreeSet::new(),
    };
    let mut out = Vec::new();
    let buckets = match fs::read_dir(root) {
        Ok(rd) => rd,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(out),
        Err(e) => return Err(io(format!("listing {}", root.display()))(e)),
    };
    for bucket in buckets.flatten() {
        let name = bucket.file_name().to_string_lossy().into_owned();
        let Some((stage, _version)) = name.rsplit_once("-v") else { continue };
        if !bucket.path().is_dir() {
            continue;
        }
        for a in fs::read_dir(bucket.path()).map_err(io(format!("listing {}", bucket.path().display())))?.flatten() {
            let dir = a.path();
            if dir.is_dir() {
                out.push(Entry { stage: stage.to_string(), current: current.contains(&dir), manifest: read_manifest(&dir), dir });
            }
        }
    }
    out.sort_by(|a, b| a.dir.cmp(&b.dir));
    Ok(out)
}

fn dir_size(path: &Path) -> u64 {
    let Ok(rd) = fs::read_dir(path) else { return 0 };
    rd.flatten()
        .map(|e| match e.file_type() {
            Ok(t) if t.is_dir() => dir_size(&e.path()),
            _ => e.metadata().map(|m| m.len()).unwrap_or(0),
        })
        .sum()
}

/// Removes `tmp/` leftovers of dead runs, incomplete directories in the cache, and artifacts no
/// `current/` pointer uses except the `keep` newest of each stage (so a reverted param can still
/// find them).
pub fn collect(ws: &Workspace, keep: usize) -> Result<GcReport, CacheError> {
    let mut report = GcReport { tmp: clean_tmp(ws), ..Default::default() };
    if ws.shared_cache() {
        // Another workspace's current artifact looks unused from here.
        report.shared_cache_kept = true;
        return Ok(report);
    }
    let mut unused: BTreeMap<String, Vec<(f64, PathBuf)>> = BTreeMap::new();
    for e in entries(ws)? {
        match e.manifest {
            Ok(Some(m)) if !e.current => unused.entry(e.stage).or_default().push((m.started, e.dir)),
            Ok(Some(_)) => {}
            // Never a result: no complete manifest.
            _ if !e.current => unused.entry(e.stage).or_default().push((f64::NEG_INFINITY, e.dir)),
            _ => {}
        }
    }
    for (_, mut dirs) in unused {
        dirs.sort_by(|a, b| b.0.total_cmp(&a.0));
        let mut kept = 0;
        for (started, dir) in dirs {
            if started.is_finite() && kept < keep {
                kept += 1;
                continue;
            }
            let size = dir_size(&dir);
            fs::remove_dir_all(&dir).map_err(io(format!("removing {}", dir.display())))?;
            report.bytes += size;
            if let Some(bucket) = dir.parent() {
                let _ = fs::remove_dir(bucket); // only when empty
            }
            report.artifacts.push(dir);
        }
    }
    Ok(report)
}

/// One artifact's full check.
#[derive(Debug)]
pub struct Checked {
    pub dir: PathBuf,
    /// A `current/` pointer uses it.
    pub current: bool,
    pub result: Result<(), Damage>,
}

/// Checks every artifact in the cache: each file's size and full digest against its manifest.
pub fn verify_all(ws: &Workspace) -> Result<Vec<Checked>, CacheError> {
    Ok(entries(ws)?
        .into_iter()
        .map(|e| {
            let result = match &e.manifest {
                Ok(Some(m)) => verify(&e.dir, m, true),
                Ok(None) => Err(Damage { file: crate::cache::MANIFEST.into(), problem: "missing or incomplete".into() }),
                Err(err) => Err(Damage { file: crate::cache::MANIFEST.into(), problem: err.to_string() }),
            };
            Checked { dir: e.dir, current: e.current, result }
        })
        .collect())
}
