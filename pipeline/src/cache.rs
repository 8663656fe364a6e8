//! Cache keys, manifests and artifacts.
//!
//! An artifact is the directory `cache/<stage>-v<version>/<key>/` holding a stage's files and a
//! `manifest.json`. It is built in `tmp/`, fsynced and renamed into place, and only then does the
//! stage's pointer `current/<stage>.json` move (atomically, by rename). A directory without a
//! complete manifest is never taken for a result.
//!
//! An artifact's content digest covers its files only. Timings and host facts a stage wants to
//! keep go into `run.json` in its build directory ([`RUN_FACTS`]): the engine moves that file into
//! the manifest's `run` field, so a rebuild that reproduces the same files has the same digest and
//! leaves its dependants fresh (early cutoff).
//!
//! Everything that goes into a cache key (keep this table true):
//!
//! | ingredient                         | why                                                        |
//! |------------------------------------|------------------------------------------------------------|
//! | key schema (`KEY_SCHEMA`)          | a change of this very recipe invalidates every key          |
//! | stage name                         | two stages never share an artifact                          |
//! | stage implementation version       | bumped whenever the stage's output would change             |
//! | canonical JSON of resolved params  | sorted keys, so `{a,b}` and `{b,a}` are one key             |
//! | each input artifact's content digest, by input name | upstream *content*, not its key: a forced rebuild that changes bytes makes dependants stale |
//! | each declared plan file's content digest, by name | the video, `--poses`, ONNX models: memoised by path, size, mtime, inode |
//! | Python environment fingerprint (Python stages only) | pinned requirements + the sources the stage's workers run: their modules, `common/` and what they import (+ `D2RF_PYTHON` path) |
//!
//! Not in the key, on purpose: paths of the workspace or of inputs (a moved workspace or a renamed
//! video still hits), timestamps, the d2rf version (a stage's version says when output changes).

use std::collections::BTreeMap;
use std::fs;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::atomic::{fresh_dir, write_atomic, AtomicError};

/// Bump when the recipe in the table above changes.
pub const KEY_SCHEMA: u32 = 1;

/// A hex blake3 digest naming an artifact.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(transparent)]
pub struct CacheKey(pub String);

impl std::fmt::Display for CacheKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

/// The ingredients of one key, exactly as listed in the module's table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KeyInputs {
    pub stage: String,
    pub version: u32,
    pub params: Value,
    /// Input stage name → content digest of its artifact.
    pub inputs: BTreeMap<String, String>,
    /// Plan file name → content digest.
    pub files: BTreeMap<String, String>,
    /// Python environment fingerprint, for Python stages.
    pub python: Option<String>,
}

impl KeyInputs {
    pub fn key(&self) -> CacheKey {
        let mut h = blake3::Hasher::new();
        let mut field = |name: &str, value: &str| {
            h.update(name.as_bytes());
            h.update(&[0]);
            h.update(&(value.len() as u64).to_le_bytes());
            h.update(value.as_bytes());
        };
        field("schema", &KEY_SCHEMA.to_string());
        field("stage", &self.stage);
        field("version", &self.version.to_string());
        field("params", &canonical_json(&self.params));
        for (k, v) in &self.inputs {
            field(&format!("input:{k}"), v);
        }
        for (k, v) in &self.files {
            field(&format!("file:{k}"), v);
        }
        if let Some(p) = &self.python {
            field("python", p);
        }
        CacheKey(h.finalize().to_hex().to_string())
    }
}

/// JSON with object keys sorted at every level: the params' canonical form.
pub fn canonical_json(v: &Value) -> String {
    fn sort(v: &Value) -> Value {
        match v {
            Value::Object(m) => {
                let sorted: BTreeMap<&String, Value> = m.iter().map(|(k, v)| (k, sort(v))).collect();
                Value::Object(sorted.into_iter().map(|(k, v)| (k.clone(), v)).collect())
            }
            Value::Array(a) => Value::Array(a.iter().map(sort).collect()),
            other => other.clone(),
        }
    }
    serde_json::to_string(&sort(v)).expect("JSON values serialise")
}

/// One file of an artifact.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileEntry {
    pub path: String,
    pub size: u64,
    pub blake3: String,
    /// Modification time when sealed (ns since the epoch): a file whose size and mtime still match
    /// is taken as intact without reading it (see [`verify`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mtime_ns: Option<i64>,
}

/// `manifest.json`: what an artifact is, how it was made and what it holds.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Manifest {
    pub key: CacheKey,
    pub key_inputs: KeyInputs,
    /// Digest over the files' paths and digests: what dependants hash.
    pub content_digest: String,
    pub files: Vec<FileEntry>,
    /// Seconds since the Unix epoch.
    pub started: f64,
    pub duration_s: f64,
    pub tool_versions: BTreeMap<String, String>,
    /// The artifact's `summary.json`, if it has one (a copy, for reading without the files).
    #[serde(default)]
    pub summary: Value,
    /// Timings and host facts the stage wrote to [`RUN_FACTS`]; not part of the content.
    #[serde(default)]
    pub run: Value,
    /// Written last; a manifest without it is not an artifact.
    pub complete: bool,
}

#[derive(Debug, thiserror::Error)]
pub enum CacheError {
    /// The OS's reason is part of the message, not a separate source, so it is printed once.
    #[error("{context}: {reason}")]
    Io { context: String, reason: std::io::Error },
    #[error("{path}: corrupt manifest: {message}")]
    Corrupt { path: PathBuf, message: String },
}

impl From<AtomicError> for CacheError {
    fn from(e: AtomicError) -> Self {
        CacheError::Io { context: format!("{} {}", e.action, e.path.display()), reason: e.reason }
    }
}

pub(crate) fn io(context: impl std::fmt::Display) -> impl FnOnce(std::io::Error) -> CacheError {
    let context = context.to_string();
    move |reason| CacheError::Io { context, reason }
}

pub fn now_s() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0)
}

/// blake3 of a file's bytes, streamed.
pub fn digest_file(path: &Path) -> Result<String, CacheError> {
    let mut f = fs::File::open(path).map_err(io(format!("reading {}", path.display())))?;
    let mut h = blake3::Hasher::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf).map_err(io(format!("reading {}", path.display())))?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(h.finalize().to_hex().to_string())
}

/// Digest of a plan file or folder (a folder of images is a legitimate input): for a folder, the
/// sorted relative paths and the digests of every file below it.
pub fn digest_path(path: &Path) -> Result<String, CacheError> {
    if path.is_dir() {
        let entries = list_files(path)?;
        let mut h = blake3::Hasher::new();
        for e in &entries {
            h.update(e.path.as_bytes());
            h.update(&[0]);
            h.update(e.blake3.as_bytes());
        }
        Ok(h.finalize().to_hex().to_string())
    } else {
        digest_file(path)
    }
}

/// Every regular file below `root`, sorted by relative path, with size and digest.
pub fn list_files(root: &Path) -> Result<Vec<FileEntry>, CacheError> {
    fn walk(root: &Path, dir: &Path, out: &mut Vec<FileEntry>) -> Result<(), CacheError> {
        for entry in fs::read_dir(dir).map_err(io(format!("listing {}", dir.display())))? {
            let entry = entry.map_err(io(format!("listing {}", dir.display())))?;
            let path = entry.path();
            let ty = entry.file_type().map_err(io(format!("reading {}", path.display())))?;
            if ty.is_dir() {
                walk(root, &path, out)?;
            } else if ty.is_file() {
                let rel = path.strip_prefix(root).expect("below root").to_string_lossy().replace('\\', "/");
                if rel == MANIFEST {
                    continue;
                }
                let meta = entry.metadata().map_err(io(format!("reading {}", path.display())))?;
                out.push(FileEntry { path: rel, size: meta.len(), blake3: digest_file(&path)?, mtime_ns: mtime_ns(&meta) });
            }
        }
        Ok(())
    }
    let mut out = Vec::new();
    walk(root, root, &mut out)?;
    out.sort_by(|a, b| a.path.cmp(&b.path));
    Ok(out)
}

fn content_digest(files: &[FileEntry]) -> String {
    let mut h = blake3::Hasher::new();
    for f in files {
        h.update(f.path.as_bytes());
        h.update(&[0]);
        h.update(f.blake3.as_bytes());
        h.update(&[0]);
    }
    h.finalize().to_hex().to_string()
}

pub const MANIFEST: &str = "manifest.json";
/// A build's timings and host facts (JSON), moved into the manifest's `run` field when sealed.
pub const RUN_FACTS: &str = "run.json";

fn mtime_ns(meta: &fs::Metadata) -> Option<i64> {
    let d = meta.modified().ok()?.duration_since(UNIX_EPOCH).ok()?;
    i64::try_from(d.as_nanos()).ok()
}

/// What is wrong with an artifact's files, against its manifest.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{file}: {problem}")]
pub struct Damage {
    /// The file's path inside the artifact.
    pub file: String,
    pub problem: String,
}

/// Checks the files of the artifact in `dir` against `manifest`: every file is there with its
/// size; its digest is compared when `full`, or when its mtime differs from the sealed one.
pub fn verify(dir: &Path, manifest: &Manifest, full: bool) -> Result<(), Damage> {
    for f in &manifest.files {
        let damage = |problem: String| Damage { file: f.path.clone(), problem };
        let path = dir.join(&f.path);
        let meta = fs::metadata(&path).map_err(|e| damage(format!("cannot read it: {e}")))?;
        if meta.len() != f.size {
            return Err(damage(format!("{} bytes, the manifest says {}", meta.len(), f.size)));
        }
        if full || f.mtime_ns.is_none() || mtime_ns(&meta) != f.mtime_ns {
            let digest = digest_file(&path).map_err(|e| damage(e.to_string()))?;
            if digest != f.blake3 {
                return Err(damage("content differs from the manifest's digest".into()));
            }
        }
    }
    Ok(())
}

/// The artifact store: `cache/` (shareable between workspaces) plus a workspace's `tmp/`.
#[derive(Debug, Clone)]
pub struct Store {
    pub cache_root: PathBuf,
    pub tmp_root: PathBuf,
}

impl Store {
    pub fn artifact_dir(&self, stage: &str, version: u32, key: &CacheKey) -> PathBuf {
        self.cache_root.join(format!("{stage}-v{version}")).join(&key.0)
    }

    /// The manifest of a complete artifact, or `None` when there is none (or only a partial one).
    pub fn lookup(&self, stage: &str, version: u32, key: &CacheKey) -> Option<Manifest> {
        read_manifest(&self.artifact_dir(stage, version, key)).ok().flatten()
    }

    /// `tmp/<what>-<pid>`: every entry of `tmp/` names the process that made it, so leftovers of
    /// dead runs can be told from builds in progress ([`crate::gc::clean_tmp`]).
    pub fn tmp_path(&self, what: &str) -> PathBuf {
        self.tmp_root.join(format!("{what}-{}", std::process::id()))
    }

    /// A fresh empty build directory for `stage`.
    pub fn new_build_dir(&self, stage: &str, key: &CacheKey) -> Result<PathBuf, CacheError> {
        let dir = self.tmp_path(&format!("{stage}-{}", &key.0[..16]));
        fresh_dir(&dir)?;
        Ok(dir)
    }

    /// Seals a finished build and publishes it, replacing an artifact of the same key (a forced
    /// rerun, a damaged artifact): [`Store::publish`] with `replace = true`.
    pub fn commit(&self, build_dir: &Path, key_inputs: KeyInputs, started: f64, tool_versions: BTreeMap<String, String>, summary: Value) -> Result<Manifest, CacheError> {
        self.publish(build_dir, key_inputs, started, tool_versions, summary, true).map(|(m, _)| m)
    }

    /// Seals a finished build: digests its files, writes the manifest (complete last), syncs,
    /// and renames it into the cache.
    ///
    /// Writers of one key on a shared cache converge on one artifact: when a complete artifact
    /// of the key is already there (another run published it first) and `replace` is false, this
    /// build is discarded and the one there is returned ([`Published::Adopted`]), so whatever is
    /// built next is built from the artifact that is kept. The rename is atomic; one that loses a
    /// race to another writer's rename finds that writer's artifact and adopts it (or, with
    /// `replace`, moves it aside and tries again). The manifest returned is read back from the
    /// cache after publishing.
    pub fn publish(
        &self,
        build_dir: &Path,
        key_inputs: KeyInputs,
        started: f64,
        tool_versions: BTreeMap<String, String>,
        summary: Value,
        replace: bool,
    ) -> Result<(Manifest, Published), CacheError> {
        let key = key_inputs.key();
        let run_path = build_dir.join(RUN_FACTS);
        let run = match fs::read(&run_path) {
            Ok(bytes) => {
                let run = serde_json::from_slice(&bytes).map_err(|e| CacheError::Corrupt { path: run_path.clone(), message: e.to_string() })?;
                fs::remove_file(&run_path).map_err(io(format!("removing {}", run_path.display())))?;
                run
            }
            Err(_) => Value::Null,
        };
        let files = list_files(build_dir)?;
        for f in &files {
            // Durability before the rename makes the artifact visible.
            if let Ok(file) = fs::File::open(build_dir.join(&f.path)) {
                let _ = file.sync_all();
            }
        }
        let manifest = Manifest {
            key: key.clone(),
            content_digest: content_digest(&files),
            files,
            started,
            duration_s: (now_s() - started).max(0.0),
            tool_versions,
            summary,
            run,
            key_inputs: key_inputs.clone(),
            complete: true,
        };
        let text = serde_json::to_vec_pretty(&manifest).expect("manifests serialise");
        write_atomic(&build_dir.join(MANIFEST), &text)?;
        let dest = self.artifact_dir(&key_inputs.stage, key_inputs.version, &key);
        let parent = dest.parent().expect("artifact dirs have a parent");
        fs::create_dir_all(parent).map_err(io(format!("creating {}", parent.display())))?;
        // A cache on another file system than the workspace's tmp/ (a shared cache on NFS, the
        // workspace on local disk): the build is copied beside the cache first, so the rename
        // that publishes it stays atomic.
        let staged;
        let build_dir = if same_device(build_dir, parent) {
            build_dir
        } else {
            staged = parent.join(format!(".incoming-{}-{}", &key.0[..16], std::process::id()));
            let _ = fs::remove_dir_all(&staged);
            crate::atomic::copy_tree(build_dir, &staged)?;
            let _ = fs::remove_dir_all(build_dir);
            staged.as_path()
        };
        let mut replaced = false;
        for _attempt in 0..8 {
            if dest.exists() {
                match read_manifest(&dest) {
                    Ok(Some(theirs)) if !replace => {
                        let _ = fs::remove_dir_all(build_dir);
                        return Ok((theirs, Published::Adopted));
                    }
                    // Ours replaces it (forced, damaged, or no complete manifest there).
                    _ => {
                        let trash = self.tmp_path(&format!("trash-{}", &key.0[..16]));
                        let _ = fs::remove_dir_all(&trash);
                        match fs::rename(&dest, &trash) {
                            Ok(()) => {
                                replaced = true;
                                let _ = fs::remove_dir_all(&trash);
                            }
                            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                            Err(e) => return Err(io(format!("moving aside {}", dest.display()))(e)),
                        }
                    }
                }
            }
            match fs::rename(build_dir, &dest) {
                Ok(()) => {
                    if let Ok(d) = fs::File::open(parent) {
                        let _ = d.sync_all();
                    }
                    // Read back what the cache holds now.
                    let kept = read_manifest(&dest)?.unwrap_or(manifest);
                    return Ok((kept, if replaced { Published::Replaced } else { Published::New }));
                }
                // Another writer's rename came first (the target is a non-empty directory now).
                Err(_) if dest.exists() && build_dir.exists() => continue,
                Err(e) => return Err(io(format!("moving {} into the cache", build_dir.display()))(e)),
            }
        }
        Err(CacheError::Io {
            context: format!("publishing {}", dest.display()),
            reason: std::io::Error::other("other writers kept replacing it"),
        })
    }
}

#[cfg(unix)]
fn same_device(a: &Path, b: &Path) -> bool {
    use std::os::unix::fs::MetadataExt;
    match (fs::metadata(a), fs::metadata(b)) {
        (Ok(x), Ok(y)) => x.dev() == y.dev(),
        _ => true,
    }
}

#[cfg(not(unix))]
fn same_device(_: &Path, _: &Path) -> bool {
    true
}

/// How [`Store::publish`] placed a build.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Published {
    /// The first artifact of its key.
    New,
    /// It replaced an artifact of its key (forced or damaged).
    Replaced,
    /// Another writer published the key first; this build was discarded for theirs.
    Adopted,
}

/// Reads `dir/manifest.json`: `Ok(None)` when absent or incomplete.
pub fn read_manifest(dir: &Path) -> Result<Option<Manifest>, CacheError> {
    let path = dir.join(MANIFEST);
    let text = match fs::read(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(io(format!("reading {}", path.display()))(e)),
    };
    let m: Manifest = serde_json::from_slice(&text).map_err(|e| CacheError::Corrupt { path: path.clone(), message: e.to_string() })?;
    Ok(m.complete.then_some(m))
}
