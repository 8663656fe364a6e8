//! Small pure-Rust stages — `source` reads a plan file, `left` and `right` derive from it, `join`
//! needs both — and the workspace a test runs them in.

use std::collections::{BTreeMap, BTreeSet};
use std::fs;
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use d2rf_pipeline::{
    Graph, Outcome, Plan, Preset, ProgressSet, PythonLayout, PythonProvider, RunRequest, Runner, Stage, StageContext, StageError,
    WorkerBundle, Workspace,
};
use serde_json::{json, Value};

pub const NO_WORKERS: WorkerBundle = WorkerBundle { requirements: "", files: &[] };

/// Reads the plan file `src`, writes it upper-cased (param `upper`) to `out.txt`, and its build
/// time (different on every build) to the run facts.
struct Source {
    version: u32,
    runs: Arc<AtomicUsize>,
}
impl Stage for Source {
    fn name(&self) -> &'static str {
        "source"
    }
    fn version(&self) -> u32 {
        self.version
    }
    fn inputs(&self) -> &'static [&'static str] {
        &[]
    }
    fn file_inputs(&self) -> &'static [&'static str] {
        &["src"]
    }
    fn default_params(&self) -> Value {
        json!({"upper": false})
    }
    fn about(&self) -> &'static str {
        "test source"
    }
    fn describe_change(&self, old: &std::path::Path, new: &std::path::Path) -> Option<String> {
        let read = |d: &std::path::Path| fs::read_to_string(d.join("out.txt")).ok();
        Some(format!("text {} → {}", read(old)?, read(new)?))
    }
    fn run(&self, ctx: &StageContext) -> Result<(), StageError> {
        self.runs.fetch_add(1, Ordering::SeqCst);
        let src = ctx.file("src").unwrap();
        let mut text = fs::read_to_string(src).map_err(|e| StageError::io("reading src", e))?;
        if ctx.params["upper"].as_bool().unwrap() {
            text = text.to_uppercase();
        }
        fs::write(ctx.out_dir.join("out.txt"), text).map_err(|e| StageError::io("writing", e))?;
        let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos();
        fs::write(ctx.out_dir.join(d2rf_pipeline::cache::RUN_FACTS), json!({"built_at_ns": now.to_string()}).to_string()).unwrap();
        Ok(())
    }
}

/// Reads `source/out.txt`, writes its length × `factor`; `fail` makes it fail half-way through.
struct Derived {
    name: &'static str,
    runs: Arc<AtomicUsize>,
}
impl Stage for Derived {
    fn name(&self) -> &'static str {
        self.name
    }
    fn version(&self) -> u32 {
        1
    }
    fn inputs(&self) -> &'static [&'static str] {
        &["source"]
    }
    fn default_params(&self) -> Value {
        json!({"factor": 1, "fail": false, "panic": false})
    }
    fn about(&self) -> &'static str {
        "test derived"
    }
    fn run(&self, ctx: &StageContext) -> Result<(), StageError> {
        self.runs.fetch_add(1, Ordering::SeqCst);
        let text = fs::read_to_string(ctx.input("source")?.join("out.txt")).map_err(|e| StageError::io("reading", e))?;
        let n = text.len() as i64 * ctx.params["factor"].as_i64().unwrap();
        fs::write(ctx.out_dir.join("part1.txt"), "half").map_err(|e| StageError::io("writing", e))?;
        if ctx.params["panic"].as_bool().unwrap() {
            panic!("simulated crash");
        }
        if ctx.params["fail"].as_bool().unwrap() {
            return Err(StageError::input("/some/input.mp4", "simulated failure"));
        }
        fs::write(ctx.out_dir.join("len.txt"), n.to_string()).map_err(|e| StageError::io("writing", e))?;
        Ok(())
    }
}

/// Needs `left` and `right`.
pub struct Join;
impl Stage for Join {
    fn name(&self) -> &'static str {
        "join"
    }
    fn version(&self) -> u32 {
        1
    }
    fn inputs(&self) -> &'static [&'static str] {
        &["left", "right"]
    }
    fn default_params(&self) -> Value {
        json!({})
    }
    fn about(&self) -> &'static str {
        "test join"
    }
    fn run(&self, ctx: &StageContext) -> Result<(), StageError> {
        let a = fs::read_to_string(ctx.input("left")?.join("len.txt")).unwrap();
        let b = fs::read_to_string(ctx.input("right")?.join("len.txt")).unwrap();
        fs::write(ctx.out_dir.join("sum.txt"), format!("{a}+{b}")).unwrap();
        Ok(())
    }
}

pub struct Fixture {
    pub _dir: tempfile::TempDir,
    pub root: PathBuf,
    pub src: PathBuf,
    pub graph: Graph,
    pub source_runs: Arc<AtomicUsize>,
    pub left_runs: Arc<AtomicUsize>,
    pub right_runs: Arc<AtomicUsize>,
}

pub fn fixture(source_version: u32) -> Fixture {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ws");
    let src = dir.path().join("input.txt");
    fs::write(&src, "hello").unwrap();
    let (s, l, r) = (Arc::new(AtomicUsize::new(0)), Arc::new(AtomicUsize::new(0)), Arc::new(AtomicUsize::new(0)));
    let graph = Graph::new(vec![
        Box::new(Join),
        Box::new(Derived { name: "right", runs: r.clone() }),
        Box::new(Source { version: source_version, runs: s.clone() }),
        Box::new(Derived { name: "left", runs: l.clone() }),
    ])
    .unwrap();
    Fixture { _dir: dir, root, src, graph, source_runs: s, left_runs: l, right_runs: r }
}

impl Fixture {
    pub fn plan(&self, overrides: &[(&str, Value)]) -> Plan {
        let stages: Vec<&dyn Stage> = self.graph.stages().collect();
        let presets = [Preset { name: "default", about: "", overrides: vec![] }];
        let ov: Vec<(String, Value)> = overrides.iter().map(|(k, v)| (k.to_string(), v.clone())).collect();
        Plan::resolve(&stages, &presets, "default", &ov, BTreeMap::from([("src".to_string(), self.src.clone())])).unwrap()
    }
    pub fn ws(&self) -> Workspace {
        Workspace::open(&self.root, None).unwrap()
    }
    pub fn run(&self, plan: &Plan, req: RunRequest) -> d2rf_pipeline::RunReport {
        let ws = self.ws();
        let python = PythonProvider::new(NO_WORKERS, PythonLayout::resolve(&NO_WORKERS, &self.root.join("home"), None), false);
        let progress = ProgressSet::new(false);
        let runner = Runner { graph: &self.graph, workspace: &ws, python: &python, progress: &progress, tool_versions: BTreeMap::new() };
        runner.run(plan, &RunRequest { jobs: 2, ..req })
    }
    pub fn all(&self, plan: &Plan) -> d2rf_pipeline::RunReport {
        self.run(plan, RunRequest::default())
    }
    pub fn counts(&self) -> (usize, usize, usize) {
        (self.source_runs.load(Ordering::SeqCst), self.left_runs.load(Ordering::SeqCst), self.right_runs.load(Ordering::SeqCst))
    }
    pub fn read(&self, report: &d2rf_pipeline::RunReport, stage: &str, file: &str) -> String {
        fs::read_to_string(report.get(stage).unwrap().artifact.as_ref().unwrap().join(file)).unwrap()
    }
}

pub fn outcome(report: &d2rf_pipeline::RunReport, stage: &str) -> String {
    match &report.get(stage).unwrap().outcome {
        Outcome::Reused { .. } => "reused".into(),
        Outcome::Built { .. } => "built".into(),
        Outcome::Failed { .. } => "failed".into(),
        Outcome::Skipped { .. } => "skipped".into(),
        Outcome::WouldBuild => "would_build".into(),
        Outcome::NotRequested => "not_requested".into(),
    }
}

pub fn manifest(report: &d2rf_pipeline::RunReport, stage: &str) -> d2rf_pipeline::Manifest {
    d2rf_pipeline::cache::read_manifest(report.get(stage).unwrap().artifact.as_ref().unwrap()).unwrap().unwrap()
}

pub fn force(stage: &str) -> RunRequest {
    RunRequest { force: BTreeSet::from([stage.to_string()]), ..Default::default() }
}
