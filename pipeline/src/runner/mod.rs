//! Runs a plan: decides each stage's freshness in graph order, reuses fresh artifacts, builds the
//! rest side by side (up to `jobs` at once), and lets a failure stop only what depends on it.
//!
//! `graph` checks and orders the stages, `decide` tells each one's freshness from its cache key,
//! `build` builds one, and `report` is what a run says happened.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::sync::{mpsc, OnceLock};

use crate::cache::{now_s, verify, CacheKey, KeyInputs, Manifest};
use crate::freshness::{Freshness, StaleReason};
use crate::plan::Plan;
use crate::progress::{LogFile, Progress, ProgressSet};
use crate::python::{PythonEnv, PythonLayout, WorkerBundle};
use crate::workspace::{Pointer, Workspace};

mod build;
mod decide;
mod graph;
mod report;

pub use graph::{Graph, GraphError};
pub use report::{Outcome, RunReport, StageReport};

use decide::declared_files;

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
    /// What enters the key of a stage running `workers` ([`PythonLayout::worker_fingerprint`]).
    pub fn fingerprint(&self, workers: &[&str]) -> String {
        self.layout.worker_fingerprint(&self.bundle, workers)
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

        // What the run says goes to the terminal and to `logs/run.log` (a dry run writes nothing).
        let run_log = (!req.dry_run).then(|| LogFile::append(&self.workspace.run_log_file()));
        let say = |line: &str| {
            self.progress.println(line);
            if let Some(log) = &run_log {
                log.line(line);
            }
        };
        if let Some(log) = &run_log {
            let what = req.only.as_ref().map(|s| format!("stage run {s}")).or_else(|| req.until.as_ref().map(|u| format!("run until {u}"))).unwrap_or_else(|| "run".into());
            log.line(&format!("── {what}: {} stage(s) selected", selected.len()));
        }
        if !req.dry_run {
            let removed = crate::gc::clean_tmp(self.workspace);
            if !removed.is_empty() {
                say(&format!("removed {} leftover(s) of interrupted runs from tmp/", removed.len()));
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
                                say(&format!("{name}: reused: inputs unchanged after rebuild of {}", after_rebuild_of.join(", ")));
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
                            say(&format!("{name}: {freshness} → building"));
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
                        say(&format!("{}: built in {:.1} s", done.stage, done.seconds));
                        digests.insert(done.stage.clone(), m.content_digest.clone());
                        built.insert(done.stage.clone());
                        let p = Pointer { stage: done.stage.clone(), version: m.key_inputs.version, key: m.key.clone() };
                        StageReport { stage: done.stage.clone(), freshness, outcome: Outcome::Built { seconds: done.seconds }, key: Some(m.key), artifact: Some(self.workspace.artifact_dir(&p)) }
                    }
                    Err(error) => {
                        say(&format!("{}: FAILED: {error}", done.stage));
                        StageReport { stage: done.stage.clone(), freshness, outcome: Outcome::Failed { error }, key: None, artifact: None }
                    }
                };
                reports.insert(done.stage, report);
            }
        });
        RunReport { stages: self.graph.stages().filter_map(|s| reports.remove(s.name())).collect() }
    }
}
