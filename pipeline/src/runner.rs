//! Runs a plan: decides each stage's freshness in graph order, reuses fresh artifacts, builds the
//! rest side by side (up to `jobs` at once), and lets a failure stop only what depends on it.

use std::collections::{BTreeMap, BTreeSet};
use std::fs;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;
use std::sync::{mpsc, OnceLock};

use serde::Serialize;
use serde_json::Value;

use crate::cache::{now_s, read_manifest, verify, CacheKey, KeyInputs, Manifest};
use crate::freshness::{explain, Freshness, StaleReason};
use crate::plan::Plan;
use crate::progress::{Progress, ProgressSet};
use crate::python::{PythonEnv, PythonLayout, WorkerBundle};
use crate::stage::{Stage, StageContext, StageError};
use crate::workspace::{Pointer, Workspace};

/// The stages of a pipeline, checked once: unique names, inputs that exist, no cycles.
pub struct Graph {
    stages: Vec<Box<dyn Stage>>,
}

#[derive(Debug, thiserror::Error)]
pub enum GraphError {
    #[error("unknown stage '{name}'; stages: {valid}")]
    UnknownStage { name: String, valid: String },
    #[error("invalid stage graph: {0}")]
    Invalid(String),
}

impl Graph {
    /// `stages` in any order; they are sorted so that every stage follows its inputs.
    pub fn new(stages: Vec<Box<dyn Stage>>) -> Result<Self, GraphError> {
        let names: BTreeSet<&str> = stages.iter().map(|s| s.name()).collect();
        if names.len() != stages.len() {
            return Err(GraphError::Invalid("two stages share a name".into()));
        }
        for s in &stages {
            for i in s.inputs() {
                if !names.contains(i) {
                    return Err(GraphError::Invalid(format!("stage {} needs unknown stage {i}", s.name())));
                }
            }
        }
        let mut pending = stages;
        let mut sorted: Vec<Box<dyn Stage>> = Vec::new();
        while !pending.is_empty() {
            let done: BTreeSet<&str> = sorted.iter().map(|s| s.name()).collect();
            let Some(pos) = pending.iter().position(|s| s.inputs().iter().all(|i| done.contains(i))) else {
                return Err(GraphError::Invalid("the stages' inputs form a cycle".into()));
            };
            sorted.push(pending.remove(pos));
        }
        Ok(Graph { stages: sorted })
    }

    /// In graph order.
    pub fn stages(&self) -> impl Iterator<Item = &dyn Stage> {
        self.stages.iter().map(|s| s.as_ref())
    }

    pub fn get(&self, name: &str) -> Result<&dyn Stage, GraphError> {
        self.stages().find(|s| s.name() == name).ok_or_else(|| GraphError::UnknownStage {
            name: name.to_string(),
            valid: self.stages().map(|s| s.name()).collect::<Vec<_>>().join(", "),
        })
    }

    /// `name` and everything it needs, transitively.
    pub fn ancestors_and_self(&self, name: &str) -> Result<BTreeSet<String>, GraphError> {
        let mut out = BTreeSet::new();
        let mut todo = vec![name.to_string()];
        while let Some(n) = todo.pop() {
            let s = self.get(&n)?;
            if out.insert(n) {
                todo.extend(s.inputs().iter().map(|i| i.to_string()));
            }
        }
        Ok(out)
    }

    /// Stages that need `name`, transitively.
    pub fn dependants(&self, name: &str) -> BTreeSet<String> {
        let mut out = BTreeSet::new();
        for s in self.stages() {
            if s.inputs().iter().any(|i| *i == name || out.contains(*i)) {
                out.insert(s.name().to_string());
            }
        }
        out
    }
}

/// The Python environment, opened on first need and shared by every stage of a run.
pub struct PythonProvider {
    bundle: WorkerBundle,
    layout: PythonLayout,
    install: bool,
    env: OnceLock<Result<PythonEnv, String>>,
}

impl PythonProvider {
    pub fn new(bundle: WorkerBundle, layout: PythonLayout, install: bool) -> Self {
        PythonProvider { bundle, layout, install, env: OnceLock::new() }
    }
    pub fn fingerprint(&self) -> &str {
        &self.layout.fingerprint
    }
    pub fn layout(&self) -> &PythonLayout {
        &self.layout
    }
    /// Opens the environment (installing it if allowed); the same answer for every caller.
    pub fn get(&self, progress: &ProgressSet) -> Result<&PythonEnv, String> {
        self.env
            .get_or_init(|| {
                let bar = if self.layout.is_installed() { Progress::hidden() } else { progress.stage("python") };
                let r = PythonEnv::open(&self.bundle, self.layout.clone(), self.install, &bar).map_err(|e| e.to_string());
                bar.finish();
                r
            })
            .as_ref()
            .map_err(Clone::clone)
    }
}

/// What to run.
#[derive(Debug, Clone, Default)]
pub struct RunRequest {
    /// Stop after this stage (it and what it needs); `None` runs everything.
    pub until: Option<String>,
    /// Rebuild these even if fresh.
    pub force: BTreeSet<String>,
    /// Run only this stage, from its inputs' current artifacts (`d2rf stage run`).
    pub only: Option<String>,
    /// Decide and report, build nothing.
    pub dry_run: bool,
    /// Stages built at once.
    pub jobs: usize,
    /// Check every reused artifact's file digests, not only sizes and mtimes.
    pub verify: bool,
}

/// What happened to one stage.
#[derive(Debug, Clone, Serialize)]
#[serde(tag = "outcome", rename_all = "snake_case")]
pub enum Outcome {
    /// Fresh: its artifact was reused. `after_rebuild_of` names inputs rebuilt in this run whose
    /// content came out the same (early cutoff).
    Reused {
        #[serde(skip_serializing_if = "Vec::is_empty")]
        after_rebuild_of: Vec<String>,
    },
    /// Would be built (dry run).
    WouldBuild,
    Built { seconds: f64 },
    Failed { error: String },
    /// Not run because an input failed or is missing.
    Skipped { because: String },
    /// Not part of this request (`--until`, `stage run`).
    NotRequested,
}

#[derive(Debug, Clone, Serialize)]
pub struct StageReport {
    pub stage: String,
    pub freshness: Freshness,
    #[serde(flatten)]
    pub outcome: Outcome,
    pub key: Option<CacheKey>,
    pub artifact: Option<PathBuf>,
}

#[derive(Debug, Clone, Serialize)]
pub struct RunReport {
    pub stages: Vec<StageReport>,
}

impl RunReport {
    pub fn failed(&self) -> bool {
        self.stages.iter().any(|s| matches!(s.outcome, Outcome::Failed { .. } | Outcome::Skipped { .. }))
    }
    pub fn get(&self, stage: &str) -> Option<&StageReport> {
        self.stages.iter().find(|s| s.stage == stage)
    }
}

/// Ties a graph to a workspace.
pub struct Runner<'a> {
    pub graph: &'a Graph,
    pub workspace: &'a Workspace,
    pub python: &'a PythonProvider,
    pub progress: &'a ProgressSet,
    /// Recorded in every manifest (e.g. `d2rf` → its version).
    pub tool_versions: BTreeMap<String, String>,
}

enum Decision {
    Ready { freshness: Freshness, key_inputs: KeyInputs, key: CacheKey, existing: Option<Manifest> },
    Blocked(Outcome, Freshness),
}

struct Done {
    stage: String,
    result: Result<Manifest, String>,
    seconds: f64,
}

impl Runner<'_> {
    /// Every stage's freshness against `plan`, without building anything (`status`, `--dry-run`).
    pub fn status(&self, plan: &Plan) -> RunReport {
        self.run(plan, &RunRequest { dry_run: true, jobs: 1, ..Default::default() })
    }

    pub fn run(&self, plan: &Plan, req: &RunRequest) -> RunReport {
        let selected: BTreeSet<String> = match (&req.only, &req.until) {
            (Some(only), _) => [only.clone()].into(),
            (None, Some(until)) => self.graph.ancestors_and_self(until).unwrap_or_default(),
            (None, None) => self.graph.stages().map(|s| s.name().to_string()).collect(),
        };
        // Content digests of the artifacts each stage will use, once known.
        let mut digests: BTreeMap<String, String> = BTreeMap::new();
        let mut reports: BTreeMap<String, StageReport> = BTreeMap::new();
        let mut running: BTreeSet<String> = BTreeSet::new();
        // Freshness of the stages being built, as decided before building.
        let mut before: BTreeMap<String, Freshness> = BTreeMap::new();
        let jobs = req.jobs.max(1);
        // Stages built in this run, and inputs found damaged (`stage run`).
        let mut built: BTreeSet<String> = BTreeSet::new();
        let mut damaged: BTreeMap<String, String> = BTreeMap::new();

        if !req.dry_run {
            let removed = crate::gc::clean_tmp(self.workspace);
            if !removed.is_empty() {
                self.progress.println(&format!("removed {} leftover(s) of interrupted runs from tmp/", removed.len()));
            }
        }

        if req.only.is_some() {
            // Inputs come from whatever artifact each upstream stage currently points at.
            for s in self.graph.stages() {
                if selected.contains(s.name()) {
                    continue;
                }
                if let Some((dir, m)) = self.current_manifest(s.name()) {
                    match verify(&dir, &m, req.verify) {
                        Ok(()) => {
                            digests.insert(s.name().to_string(), m.content_digest);
                        }
                        Err(d) => {
                            damaged.insert(s.name().to_string(), d.to_string());
                        }
                    }
                }
            }
        }

        std::thread::scope(|scope| {
            let (tx, rx) = mpsc::channel::<Done>();
            loop {
                // Decide every stage whose inputs are settled.
                for s in self.graph.stages() {
                    let name = s.name().to_string();
                    if reports.contains_key(&name) || running.contains(&name) {
                        continue;
                    }
                    if !selected.contains(&name) {
                        if req.only.is_none() {
                            reports.insert(name.clone(), self.not_requested(s));
                        }
                        continue;
                    }
                    // An input that is decided but has no artifact to offer blocks this stage.
                    let blocked_input = s.inputs().iter().find(|i| {
                        !digests.contains_key(**i) && !running.contains(**i) && (reports.contains_key(**i) || req.only.is_some())
                    });
                    if let Some(i) = blocked_input {
                        let outcome = match reports.get(*i).map(|r| &r.outcome) {
                            Some(Outcome::WouldBuild) => Outcome::WouldBuild,
                            Some(Outcome::Failed { .. }) => Outcome::Skipped { because: format!("input {i} failed") },
                            Some(Outcome::Skipped { .. }) => Outcome::Skipped { because: format!("input {i} was skipped") },
                            _ if damaged.contains_key(*i) => Outcome::Skipped { because: format!("input {i}'s artifact is damaged ({}); rebuild it", damaged[*i]) },
                            _ => Outcome::Skipped { because: format!("input {i} has no artifact; run the pipeline first") },
                        };
                        let freshness = self.pending_freshness(s, i);
                        reports.insert(name.clone(), StageReport { stage: name, freshness, outcome, key: None, artifact: None });
                        continue;
                    }
                    if !s.inputs().iter().all(|i| digests.contains_key(*i)) {
                        continue; // an input is still running
                    }
                    match self.decide(s, plan, &digests, req) {
                        Decision::Blocked(outcome, freshness) => {
                            reports.insert(name.clone(), StageReport { stage: name, freshness, outcome, key: None, artifact: None });
                        }
                        Decision::Ready { freshness, existing: Some(m), key, .. } if freshness.is_fresh() => {
                            let p = Pointer { stage: name.clone(), version: s.version(), key: key.clone() };
                            if !req.dry_run && self.workspace.pointer(&name).as_ref() != Some(&p) {
                                if let Err(e) = self.workspace.set_pointer(&p) {
                                    reports.insert(name.clone(), StageReport { stage: name, freshness, outcome: Outcome::Failed { error: e.to_string() }, key: Some(key), artifact: None });
                                    continue;
                                }
                            }
                            digests.insert(name.clone(), m.content_digest.clone());
                            let artifact = Some(self.workspace.artifact_dir(&p));
                            let after_rebuild_of: Vec<String> = s.inputs().iter().filter(|i| built.contains(**i)).map(|i| i.to_string()).collect();
                            if !after_rebuild_of.is_empty() {
                                self.progress.println(&format!("{name}: reused: inputs unchanged after rebuild of {}", after_rebuild_of.join(", ")));
                            }
                            reports.insert(name.clone(), StageReport { stage: name, freshness, outcome: Outcome::Reused { after_rebuild_of }, key: Some(key), artifact });
                        }
                        Decision::Ready { freshness, key_inputs, key, .. } => {
                            if req.dry_run {
                                reports.insert(name.clone(), StageReport { stage: name, freshness, outcome: Outcome::WouldBuild, key: Some(key), artifact: None });
                                continue;
                            }
                            if running.len() >= jobs {
                                continue;
                            }
                            self.progress.println(&format!("{name}: {freshness} → building"));
                            // A forced or damaged artifact is replaced; otherwise an artifact of
                            // the key that another run publishes meanwhile is adopted.
                            let replace = matches!(freshness, Freshness::Stale(StaleReason::Forced | StaleReason::Damaged { .. }));
                            before.insert(name.clone(), freshness);
                            running.insert(name.clone());
                            let tx = tx.clone();
                            let inputs: BTreeMap<String, PathBuf> = s
                                .inputs()
                                .iter()
                                .filter_map(|i| self.workspace.pointer(i).map(|p| (i.to_string(), self.workspace.artifact_dir(&p))))
                                .collect();
                            let files = declared_files(s, plan);
                            let timeout = plan.worker_timeout(s.name());
                            scope.spawn(move || {
                                let t0 = now_s();
                                let result = self.build(s, key_inputs, inputs, files, timeout, replace);
                                let _ = tx.send(Done { stage: s.name().to_string(), result, seconds: now_s() - t0 });
                            });
                        }
                    }
                }
                if running.is_empty() {
                    break;
                }
                let done = rx.recv().expect("a running stage reports back");
                running.remove(&done.stage);
                let freshness = before.remove(&done.stage).unwrap_or(Freshness::Missing);
                let report = match done.result {
                    Ok(m) => {
                        self.progress.println(&format!("{}: built in {:.1} s", done.stage, done.seconds));
                        digests.insert(done.stage.clone(), m.content_digest.clone());
                        built.insert(done.stage.clone());
                        let p = Pointer { stage: done.stage.clone(), version: m.key_inputs.version, key: m.key.clone() };
                        StageReport { stage: done.stage.clone(), freshness, outcome: Outcome::Built { seconds: done.seconds }, key: Some(m.key), artifact: Some(self.workspace.artifact_dir(&p)) }
                    }
                    Err(error) => {
                        self.progress.println(&format!("{}: FAILED: {error}", done.stage));
                        StageReport { stage: done.stage.clone(), freshness, outcome: Outcome::Failed { error }, key: None, artifact: None }
                    }
                };
                reports.insert(done.stage, report);
            }
        });
        RunReport { stages: self.graph.stages().filter_map(|s| reports.remove(s.name())).collect() }
    }

    /// The directory and manifest of `stage`'s current artifact.
    fn current_manifest(&self, stage: &str) -> Option<(PathBuf, Manifest)> {
        let dir = self.workspace.artifact_dir(&self.workspace.pointer(stage)?);
        let m = read_manifest(&dir).ok().flatten()?;
        Some((dir, m))
    }

    fn not_requested(&self, s: &dyn Stage) -> StageReport {
        let (key, artifact) = match self.workspace.pointer(s.name()) {
            Some(p) => (Some(p.key.clone()), Some(self.workspace.artifact_dir(&p))),
            None => (None, None),
        };
        let freshness = if key.is_some() { Freshness::Unchecked } else { Freshness::Missing };
        StageReport { stage: s.name().to_string(), freshness, outcome: Outcome::NotRequested, key, artifact }
    }

    /// Freshness of a stage whose input `pending` is not settled yet.
    fn pending_freshness(&self, s: &dyn Stage, pending: &str) -> Freshness {
        match self.workspace.pointer(s.name()) {
            Some(_) => Freshness::Stale(StaleReason::InputPending { inputs: vec![pending.to_string()] }),
            None => Freshness::Missing,
        }
    }

    fn key_inputs(&self, s: &dyn Stage, plan: &Plan, digests: &BTreeMap<String, String>) -> Result<KeyInputs, String> {
        let mut files = BTreeMap::new();
        for (name, path) in declared_files(s, plan) {
            let d = self.workspace.file_digest(&path).map_err(|e| e.to_string())?;
            files.insert(name, d);
        }
        Ok(KeyInputs {
            stage: s.name().to_string(),
            version: s.version(),
            params: plan.stage_params(s.name()),
            inputs: s.inputs().iter().map(|i| (i.to_string(), digests[*i].clone())).collect(),
            files,
            python: s.uses_python().then(|| self.python.fingerprint().to_string()),
        })
    }

    fn decide(&self, s: &dyn Stage, plan: &Plan, digests: &BTreeMap<String, String>, req: &RunRequest) -> Decision {
        let key_inputs = match self.key_inputs(s, plan, digests) {
            Ok(k) => k,
            Err(e) => {
                let freshness = if self.workspace.pointer(s.name()).is_some() { Freshness::Stale(StaleReason::FileChanged { files: vec![] }) } else { Freshness::Missing };
                return Decision::Blocked(Outcome::Failed { error: e }, freshness);
            }
        };
        let key = key_inputs.key();
        let mut existing = self.workspace.store.lookup(s.name(), s.version(), &key);
        let dir = self.workspace.store.artifact_dir(s.name(), s.version(), &key);
        let damage = existing.as_ref().and_then(|m| verify(&dir, m, req.verify).err());
        if damage.is_some() {
            existing = None; // reported and rebuilt, never used
        }
        let freshness = if let Some(d) = damage {
            Freshness::Stale(StaleReason::Damaged { problem: d.to_string() })
        } else if req.force.contains(s.name()) {
            Freshness::Stale(StaleReason::Forced)
        } else if existing.is_some() {
            Freshness::Fresh
        } else {
            self.explain_against_current(s.name(), &key_inputs)
        };
        Decision::Ready { freshness, key_inputs, key, existing }
    }

    fn explain_against_current(&self, stage: &str, new: &KeyInputs) -> Freshness {
        let Some(p) = self.workspace.pointer(stage) else { return Freshness::Missing };
        match read_manifest(&self.workspace.artifact_dir(&p)) {
            Ok(Some(old)) => Freshness::Stale(explain(&old.key_inputs, new).unwrap_or(StaleReason::ArtifactGone)),
            _ => Freshness::Stale(StaleReason::ArtifactGone),
        }
    }

    fn build(&self, s: &dyn Stage, key_inputs: KeyInputs, inputs: BTreeMap<String, PathBuf>, files: BTreeMap<String, PathBuf>, timeout: std::time::Duration, replace: bool) -> Result<Manifest, String> {
        let key = key_inputs.key();
        let started = now_s();
        let python = if s.uses_python() { Some(self.python.get(self.progress)?.with_timeout(timeout)) } else { None };
        let out_dir = self.workspace.store.new_build_dir(s.name(), &key).map_err(|e| e.to_string())?;
        let scratch = self.workspace.scratch_dir(s.name(), &key);
        fs::create_dir_all(&scratch).map_err(|e| format!("creating {}: {e}", scratch.display()))?;
        let log_file = self.workspace.log_file(s.name());
        if let Some(d) = log_file.parent() {
            let _ = fs::create_dir_all(d);
        }
        let progress = self.progress.stage(s.name());
        let params = key_inputs.params.clone();
        let ctx = StageContext {
            stage: s.name(),
            out_dir: &out_dir,
            scratch_dir: &scratch,
            params: &params,
            inputs: &inputs,
            files: &files,
            progress: &progress,
            python: python.as_ref(),
            log_file: Some(&log_file),
        };
        let result = catch_unwind(AssertUnwindSafe(|| s.run(&ctx)))
            .unwrap_or_else(|panic| Err(StageError::Internal(format!("the stage panicked: {}", panic_message(&panic)))));
        progress.finish();
        if let Err(e) = result {
            let _ = fs::remove_dir_all(&out_dir); // a failed build leaves nothing that looks like a result
            return Err(format!("{}: {e}", s.name()));
        }
        let summary = fs::read(out_dir.join("summary.json"))
            .ok()
            .and_then(|b| serde_json::from_slice::<Value>(&b).ok())
            .unwrap_or(Value::Null);
        let mut tools = self.tool_versions.clone();
        if let Some(p) = &python {
            tools.insert("python_env".into(), p.layout().fingerprint.clone());
        }
        let (manifest, published) = self.workspace.store.publish(&out_dir, key_inputs, started, tools, summary, replace).map_err(|e| {
            let _ = fs::remove_dir_all(&out_dir);
            format!("{}: {e}", s.name())
        })?;
        if published == crate::cache::Published::Adopted {
            self.progress.println(&format!("{}: another run published this artifact first (shared cache); using theirs", s.name()));
        }
        self.workspace
            .set_pointer(&Pointer { stage: s.name().to_string(), version: s.version(), key: manifest.key.clone() })
            .map_err(|e| format!("{}: {e}", s.name()))?;
        let _ = fs::remove_dir_all(&scratch);
        Ok(manifest)
    }
}

fn declared_files(s: &dyn Stage, plan: &Plan) -> BTreeMap<String, PathBuf> {
    s.file_inputs().iter().filter_map(|f| plan.files.get(*f).map(|p| (f.to_string(), p.clone()))).collect()
}

fn panic_message(p: &Box<dyn std::any::Any + Send>) -> String {
    p.downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".into())
}
