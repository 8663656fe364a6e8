//! d2rf's engine: a cached, resumable DAG runner for stages that write files.
//!
//! It knows stages, params, artifacts and processes — nothing about radiance fields.
//! * [`stage`]: the interface a stage implements.
//! * [`atomic`]: writes a reader never sees half done (files, build directories), for every crate.
//! * [`cache`]: cache keys, artifacts and manifests (the key's ingredients are tabled there).
//! * [`gc`]: cache upkeep (`tmp/` leftovers, unused artifacts, full verification).
//! * [`freshness`]: `Fresh | Stale(reason) | Missing`.
//! * [`plan`]: the validated run plan (presets, config, `--set` overrides, files).
//! * [`runner`]: scheduling stages side by side, failures stopping only dependants.
//! * [`lock`]: one writer per workspace.
//! * [`python`]: the managed Python environment and the worker protocol.
//! * [`progress`]: progress bars.

pub mod progress;
pub mod python;
pub mod stage;

pub use progress::{Progress, ProgressSet};
pub use python::{Kind, PythonEnv, PythonLayout, ResultSchema, WorkerBundle, WorkerError};
pub use stage::{Stage, StageContext, StageError};
pub mod atomic;
pub mod cache;
pub mod freshness;
pub mod gc;
pub mod lock;
pub mod plan;
pub mod runner;
pub mod workspace;

pub use cache::{CacheKey, KeyInputs, Manifest};
pub use freshness::{Freshness, StaleReason};
pub use lock::{LockError, WorkspaceLock};
pub use plan::{Plan, PlanError, Preset};
pub use runner::{Graph, Outcome, PythonProvider, RunReport, RunRequest, Runner, StageReport};
pub use workspace::Workspace;
