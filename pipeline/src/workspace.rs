//! A workspace's layout:
//!
//! ```text
//! <workspace>/
//!   plan.json              the resolved run plan of the last run
//!   .lock                  the writer's lock (who holds it)
//!   cache/<stage>-v<N>/<key>/   artifacts (or a shared cache elsewhere: --cache)
//!   current/<stage>.json   which artifact each stage uses now
//!   tmp/                   builds in progress (never read as results)
//!   scratch/<stage>/<key>/ checkpoints of long stages, kept across interruptions
//!   logs/<stage>.log       worker logs
//!   state/digests.json     memo of input files' digests by path, size, mtime, inode
//!   state/cache.json       the shared cache (`--cache`) the workspace uses, when it has one
//! ```

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use serde::{Deserialize, Serialize};

use crate::atomic::write_atomic;
use crate::cache::{self, io, CacheError, CacheKey, Store};
use crate::plan::Plan;

/// Where a workspace records the shared cache it was given (`--cache`).
pub const CACHE_RECORD: &str = "state/cache.json";

/// `current/<stage>.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Pointer {
    pub stage: String,
    pub version: u32,
    pub key: CacheKey,
}

#[derive(Debug)]
pub struct Workspace {
    pub root: PathBuf,
    pub store: Store,
    digests: Mutex<BTreeMap<String, FileStamp>>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct FileStamp {
    size: u64,
    mtime_ns: i128,
    inode: u64,
    digest: String,
}

impl Workspace {
    /// Opens (creating if needed) a workspace; `cache_root` shares artifacts between workspaces.
    /// A cache given once is recorded (`state/cache.json`) and used by every later command on
    /// the workspace that names none (`status`, `stage run`, `render`, `eval`, `export`, …);
    /// giving `<workspace>/cache` goes back to the workspace's own.
    pub fn open(root: &Path, cache_root: Option<&Path>) -> Result<Self, CacheError> {
        fs::create_dir_all(root).map_err(io(format!("creating workspace {}", root.display())))?;
        let root = root.canonicalize().map_err(io(format!("resolving {}", root.display())))?;
        let recorded = root.join(CACHE_RECORD);
        let cache_root = match cache_root {
            Some(c) => {
                fs::create_dir_all(c).map_err(io(format!("creating {}", c.display())))?;
                let c = c.canonicalize().map_err(io(format!("resolving {}", c.display())))?;
                if c == root.join("cache") {
                    if recorded.exists() {
                        fs::remove_file(&recorded).map_err(io(format!("removing {}", recorded.display())))?;
                    }
                } else if Self::recorded_cache(&root).as_ref() != Some(&c) {
                    let text = serde_json::to_vec_pretty(&serde_json::json!({"cache_root": c})).expect("JSON serialises");
                    write_atomic(&recorded, &text)?;
                }
                c
            }
            None => Self::recorded_cache(&root).unwrap_or_else(|| root.join("cache")),
        };
        let store = Store { cache_root, tmp_root: root.join("tmp") };
        let digests = fs::read(root.join("state/digests.json"))
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok())
            .unwrap_or_default();
        Ok(Workspace { root, store, digests: Mutex::new(digests) })
    }

    /// The shared cache recorded in the workspace, if any.
    pub fn recorded_cache(root: &Path) -> Option<PathBuf> {
        let v: serde_json::Value = serde_json::from_slice(&fs::read(root.join(CACHE_RECORD)).ok()?).ok()?;
        v.get("cache_root")?.as_str().map(PathBuf::from)
    }

    /// Whether the artifacts live in a cache other than the workspace's own `cache/`.
    pub fn shared_cache(&self) -> bool {
        self.store.cache_root != self.root.join("cache")
    }

    /// Whether `path` looks like a workspace (has a plan or pointers).
    pub fn exists(path: &Path) -> bool {
        path.join("plan.json").exists() || path.join("current").is_dir()
    }

    pub fn pointer(&self, stage: &str) -> Option<Pointer> {
        let bytes = fs::read(self.root.join("current").join(format!("{stage}.json"))).ok()?;
        serde_json::from_slice(&bytes).ok()
    }

    pub fn set_pointer(&self, p: &Pointer) -> Result<(), CacheError> {
        let path = self.root.join("current").join(format!("{}.json", p.stage));
        Ok(write_atomic(&path, &serde_json::to_vec_pretty(p).expect("pointers serialise"))?)
    }

    pub fn artifact_dir(&self, p: &Pointer) -> PathBuf {
        self.store.artifact_dir(&p.stage, p.version, &p.key)
    }

    pub fn scratch_dir(&self, stage: &str, key: &CacheKey) -> PathBuf {
        self.root.join("scratch").join(stage).join(&key.0[..16])
    }

    /// A stage's log: its builds' progress, its worker's output and how each build ended.
    pub fn log_file(&self, stage: &str) -> PathBuf {
        self.root.join("logs").join(format!("{stage}.log"))
    }

    /// The runs' log: what each run of the workspace decided and built.
    pub fn run_log_file(&self) -> PathBuf {
        self.root.join("logs").join("run.log")
    }

    pub fn read_plan(&self) -> Option<Plan> {
        serde_json::from_slice(&fs::read(self.root.join("plan.json")).ok()?).ok()
    }

    pub fn write_plan(&self, plan: &Plan) -> Result<(), CacheError> {
        Ok(write_atomic(&self.root.join("plan.json"), &serde_json::to_vec_pretty(plan).expect("plans serialise"))?)
    }

    /// Content digest of an input file or folder, memoised by path, size, mtime and inode.
    pub fn file_digest(&self, path: &Path) -> Result<String, CacheError> {
        let meta = fs::metadata(path).map_err(io(format!("reading {}", path.display())))?;
        if meta.is_dir() {
            return cache::digest_path(path);
        }
        let stamp = stamp_of(&meta);
        let key = path.to_string_lossy().into_owned();
        if let Some(s) = self.digests.lock().expect("digest memo").get(&key) {
            if (s.size, s.mtime_ns, s.inode) == stamp {
                return Ok(s.digest.clone());
            }
        }
        let digest = cache::digest_file(path)?;
        let mut memo = self.digests.lock().expect("digest memo");
        memo.insert(key, FileStamp { size: stamp.0, mtime_ns: stamp.1, inode: stamp.2, digest: digest.clone() });
        let _ = write_atomic(&self.root.join("state/digests.json"), &serde_json::to_vec(&*memo).expect("memo serialises"));
        Ok(digest)
    }
}

fn stamp_of(meta: &fs::Metadata) -> (u64, i128, u64) {
    let mtime_ns = meta
        .modified()
        .ok()
        .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
        .map(|d| d.as_nanos() as i128)
        .unwrap_or(0);
    #[cfg(unix)]
    let inode = std::os::unix::fs::MetadataExt::ino(meta);
    #[cfg(not(unix))]
    let inode = 0;
    (meta.len(), mtime_ns, inode)
}
