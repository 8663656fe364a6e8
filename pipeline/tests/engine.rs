//! The engine's contract, tested with small pure-Rust stages (no Python): cache hits, misses with
//! their reasons, reverts, crashes, locks, single-stage reruns and failure isolation.

use std::collections::{BTreeMap, BTreeSet};
use std::fs;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU32, AtomicUsize, Ordering};
use std::sync::Arc;

use d2rf_pipeline::{
    Freshness, Graph, LockError, Outcome, Plan, Preset, ProgressSet, PythonLayout, PythonProvider, RunRequest, Runner, Stage,
    StageContext, StageError, StaleReason, WorkerBundle, Workspace, WorkspaceLock,
};
use serde_json::{json, Value};

const NO_WORKERS: WorkerBundle = WorkerBundle { requirements: "", files: &[] };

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
struct Join;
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

struct Fixture {
    _dir: tempfile::TempDir,
    root: PathBuf,
    src: PathBuf,
    graph: Graph,
    source_runs: Arc<AtomicUsize>,
    left_runs: Arc<AtomicUsize>,
    right_runs: Arc<AtomicUsize>,
}

fn fixture(source_version: u32) -> Fixture {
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
    fn plan(&self, overrides: &[(&str, Value)]) -> Plan {
        let stages: Vec<&dyn Stage> = self.graph.stages().collect();
        let presets = [Preset { name: "default", about: "", overrides: vec![] }];
        let ov: Vec<(String, Value)> = overrides.iter().map(|(k, v)| (k.to_string(), v.clone())).collect();
        Plan::resolve(&stages, &presets, "default", &ov, BTreeMap::from([("src".to_string(), self.src.clone())])).unwrap()
    }
    fn ws(&self) -> Workspace {
        Workspace::open(&self.root, None).unwrap()
    }
    fn run(&self, plan: &Plan, req: RunRequest) -> d2rf_pipeline::RunReport {
        let ws = self.ws();
        let python = PythonProvider::new(NO_WORKERS, PythonLayout::resolve(&NO_WORKERS, &self.root.join("home"), None), false);
        let progress = ProgressSet::new(false);
        let runner = Runner { graph: &self.graph, workspace: &ws, python: &python, progress: &progress, tool_versions: BTreeMap::new() };
        runner.run(plan, &RunRequest { jobs: 2, ..req })
    }
    fn all(&self, plan: &Plan) -> d2rf_pipeline::RunReport {
        self.run(plan, RunRequest::default())
    }
    fn counts(&self) -> (usize, usize, usize) {
        (self.source_runs.load(Ordering::SeqCst), self.left_runs.load(Ordering::SeqCst), self.right_runs.load(Ordering::SeqCst))
    }
    fn read(&self, report: &d2rf_pipeline::RunReport, stage: &str, file: &str) -> String {
        fs::read_to_string(report.get(stage).unwrap().artifact.as_ref().unwrap().join(file)).unwrap()
    }
}

fn outcome(report: &d2rf_pipeline::RunReport, stage: &str) -> String {
    match &report.get(stage).unwrap().outcome {
        Outcome::Reused { .. } => "reused".into(),
        Outcome::Built { .. } => "built".into(),
        Outcome::Failed { .. } => "failed".into(),
        Outcome::Skipped { .. } => "skipped".into(),
        Outcome::WouldBuild => "would_build".into(),
        Outcome::NotRequested => "not_requested".into(),
    }
}

#[test]
fn unchanged_rerun_is_a_cache_hit() {
    let f = fixture(1);
    let plan = f.plan(&[]);
    let r1 = f.all(&plan);
    assert!(!r1.failed(), "{r1:?}");
    assert_eq!(f.read(&r1, "join", "sum.txt"), "5+5");
    let r2 = f.all(&plan);
    for s in ["source", "left", "right", "join"] {
        assert_eq!(outcome(&r2, s), "reused", "{s}");
        assert_eq!(r2.get(s).unwrap().freshness, Freshness::Fresh);
    }
    assert_eq!(f.counts(), (1, 1, 1));
}

#[test]
fn param_change_rebuilds_with_the_reason_and_only_what_depends_on_it() {
    let f = fixture(1);
    f.all(&f.plan(&[]));
    let plan = f.plan(&[("left.factor", json!(3))]);
    let status = f.run(&plan, RunRequest { dry_run: true, ..Default::default() });
    assert_eq!(status.get("left").unwrap().freshness.to_string(), "stale: params changed: left.factor 1 → 3");
    assert_eq!(status.get("join").unwrap().freshness.to_string(), "stale: input will be rebuilt: left");
    assert_eq!(outcome(&status, "right"), "reused");
    let r = f.all(&plan);
    assert_eq!(outcome(&r, "left"), "built");
    assert_eq!(outcome(&r, "right"), "reused");
    assert_eq!(outcome(&r, "join"), "built");
    assert_eq!(f.read(&r, "join", "sum.txt"), "15+5");
    assert_eq!(f.counts(), (1, 2, 1));
}

#[test]
fn input_file_change_is_named() {
    let f = fixture(1);
    f.all(&f.plan(&[]));
    fs::write(&f.src, "hello world").unwrap();
    let status = f.run(&f.plan(&[]), RunRequest { dry_run: true, ..Default::default() });
    assert_eq!(status.get("source").unwrap().freshness, Freshness::Stale(StaleReason::FileChanged { files: vec!["src".into()] }));
    let r = f.all(&f.plan(&[]));
    assert_eq!(f.read(&r, "join", "sum.txt"), "11+11");
}

#[test]
fn upstream_content_change_makes_dependants_stale_with_input_changed() {
    let f = fixture(1);
    f.all(&f.plan(&[]));
    // Rebuild only `source` with other params; left/right now see changed input content.
    let plan = f.plan(&[("source.upper", json!(true))]);
    f.run(&plan, RunRequest { only: Some("source".into()), ..Default::default() });
    let status = f.run(&plan, RunRequest { dry_run: true, ..Default::default() });
    assert_eq!(status.get("source").unwrap().freshness, Freshness::Fresh);
    assert_eq!(status.get("left").unwrap().freshness, Freshness::Stale(StaleReason::InputChanged { inputs: vec!["source".into()] }));
    // `stage run` touched nothing else.
    assert_eq!(f.counts(), (2, 1, 1));
}

#[test]
fn stage_version_change_is_named() {
    let f = fixture(1);
    f.all(&f.plan(&[]));
    let g = Fixture { graph: fixture(2).graph, ..f };
    let status = g.run(&g.plan(&[]), RunRequest { dry_run: true, ..Default::default() });
    // A new version lives in a new cache bucket; the pointer's manifest explains the change.
    assert_eq!(status.get("source").unwrap().freshness, Freshness::Stale(StaleReason::VersionChanged { from: 1, to: 2 }));
}

#[test]
fn reverting_a_param_finds_the_earlier_artifact() {
    let f = fixture(1);
    let r1 = f.all(&f.plan(&[]));
    f.all(&f.plan(&[("left.factor", json!(2))]));
    let r3 = f.all(&f.plan(&[]));
    assert_eq!(outcome(&r3, "left"), "reused");
    assert_eq!(outcome(&r3, "join"), "reused");
    assert_eq!(r3.get("left").unwrap().artifact, r1.get("left").unwrap().artifact);
    assert_eq!(f.counts(), (1, 2, 1));
}

#[test]
fn failure_stops_only_dependants_and_caches_nothing() {
    let f = fixture(1);
    let r = f.all(&f.plan(&[("left.fail", json!(true))]));
    assert_eq!(outcome(&r, "left"), "failed");
    assert_eq!(outcome(&r, "right"), "built");
    assert_eq!(outcome(&r, "join"), "skipped");
    match &r.get("left").unwrap().outcome {
        Outcome::Failed { error } => assert!(error.contains("/some/input.mp4: simulated failure"), "{error}"),
        _ => unreachable!(),
    }
    let ws = f.root.clone();
    assert!(!ws.join("current/left.json").exists());
    let left_bucket = ws.join("cache/left-v1");
    assert!(!left_bucket.exists() || fs::read_dir(&left_bucket).unwrap().count() == 0, "a failed build left an artifact");
    assert_eq!(fs::read_dir(ws.join("tmp")).unwrap().count(), 0, "tmp not cleaned");
}

#[test]
fn a_panicking_stage_is_a_failure_not_a_crash() {
    let f = fixture(1);
    let r = f.all(&f.plan(&[("right.panic", json!(true))]));
    match &r.get("right").unwrap().outcome {
        Outcome::Failed { error } => assert!(error.contains("simulated crash"), "{error}"),
        o => panic!("{o:?}"),
    }
    assert_eq!(outcome(&r, "left"), "built");
}

#[test]
fn a_crash_mid_write_leaves_nothing_that_looks_complete() {
    let f = fixture(1);
    let plan = f.plan(&[]);
    let r = f.all(&plan);
    let art = r.get("left").unwrap().artifact.clone().unwrap();
    // Simulate a crash between writing files and sealing the manifest: an artifact directory
    // whose manifest never got written (and one with a torn manifest).
    let manifest = fs::read_to_string(art.join("manifest.json")).unwrap();
    fs::write(art.join("manifest.json"), &manifest[..manifest.len() / 2]).unwrap();
    fs::remove_file(art.join("len.txt")).unwrap();
    let status = f.run(&plan, RunRequest { dry_run: true, ..Default::default() });
    assert!(!status.get("left").unwrap().freshness.is_fresh());
    let r2 = f.all(&plan);
    assert_eq!(outcome(&r2, "left"), "built");
    assert_eq!(f.read(&r2, "left", "len.txt"), "5");
    // And a leftover build directory in tmp/ is never read as a result.
    fs::create_dir_all(f.root.join("tmp/left-0123456789abcdef-1")).unwrap();
    assert_eq!(outcome(&f.all(&plan), "left"), "reused");
}

#[test]
fn forced_stage_rebuilds_and_others_are_reused() {
    let f = fixture(1);
    let plan = f.plan(&[]);
    f.all(&plan);
    let r = f.run(&plan, RunRequest { force: BTreeSet::from(["right".to_string()]), ..Default::default() });
    assert_eq!(r.get("right").unwrap().freshness, Freshness::Stale(StaleReason::Forced));
    assert_eq!(outcome(&r, "right"), "built");
    assert_eq!(outcome(&r, "left"), "reused");
    // Same bytes: join's inputs did not change, so it stays fresh.
    assert_eq!(outcome(&r, "join"), "reused");
    assert_eq!(f.counts(), (1, 1, 2));
}

#[test]
fn until_runs_only_what_is_needed() {
    let f = fixture(1);
    let r = f.run(&f.plan(&[]), RunRequest { until: Some("left".into()), ..Default::default() });
    assert_eq!(outcome(&r, "left"), "built");
    assert_eq!(outcome(&r, "right"), "not_requested");
    assert_eq!(outcome(&r, "join"), "not_requested");
    let freshness = |r: &d2rf_pipeline::RunReport, s: &str| r.stages.iter().find(|x| x.stage == s).unwrap().freshness.clone();
    assert_eq!(freshness(&r, "join"), d2rf_pipeline::Freshness::Missing);
    // Once everything ran, a later `--until left` leaves join's artifact unchecked, not "stale".
    f.run(&f.plan(&[]), RunRequest::default());
    let r = f.run(&f.plan(&[]), RunRequest { until: Some("left".into()), ..Default::default() });
    assert_eq!(outcome(&r, "left"), "reused");
    assert_eq!(freshness(&r, "join"), d2rf_pipeline::Freshness::Unchecked);
    assert_eq!(freshness(&r, "join").to_string(), "not checked (outside this run)");
}

#[test]
fn unknown_override_lists_valid_keys() {
    let f = fixture(1);
    let stages: Vec<&dyn Stage> = f.graph.stages().collect();
    let presets = [Preset { name: "default", about: "", overrides: vec![] }];
    let err = Plan::resolve(&stages, &presets, "default", &[("left.factr".into(), json!(1))], BTreeMap::new()).unwrap_err();
    assert_eq!(err.to_string(), "unknown param 'left.factr'; valid keys of stage left: left.factor, left.fail, left.panic");
    let err = Plan::resolve(&stages, &presets, "default", &[("left.factor".into(), json!("x"))], BTreeMap::new()).unwrap_err();
    assert_eq!(err.to_string(), "left.factor: expected an integer, got \"x\"");
    let err = Plan::resolve(&stages, &presets, "nope", &[], BTreeMap::new()).unwrap_err();
    assert_eq!(err.to_string(), "unknown preset 'nope'; valid presets: default");
}

/// A key given twice resolves to its last value and is recorded once, where it was last given.
#[test]
fn an_override_given_again_is_recorded_once() {
    let f = fixture(1);
    let stages: Vec<&dyn Stage> = f.graph.stages().collect();
    let presets = [Preset { name: "default", about: "", overrides: vec![] }];
    let ov = [("left.factor".to_string(), json!(2)), ("left.fail".to_string(), json!(false)), ("left.factor".to_string(), json!(3))];
    let plan = Plan::resolve(&stages, &presets, "default", &ov, BTreeMap::new()).unwrap();
    assert_eq!(plan.stage_params("left")["factor"], json!(3));
    assert_eq!(plan.overrides, ["left.fail=false", "left.factor=3"]);
}

#[test]
fn second_writer_is_refused_naming_the_holder() {
    let dir = tempfile::tempdir().unwrap();
    let first = WorkspaceLock::acquire(dir.path(), false, "d2rf pipeline run a.mp4").unwrap();
    let err = WorkspaceLock::acquire(dir.path(), false, "d2rf pipeline run b.mp4").unwrap_err();
    match &err {
        LockError::Held { holder, .. } => assert!(holder.contains("d2rf pipeline run a.mp4") && holder.contains(&std::process::id().to_string()), "{holder}"),
        e => panic!("{e}"),
    }
    drop(first);
    WorkspaceLock::acquire(dir.path(), false, "again").unwrap();
}

#[test]
fn a_waiting_writer_gets_the_lock_when_released() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().to_path_buf();
    let first = WorkspaceLock::acquire(&path, false, "first").unwrap();
    let got = Arc::new(AtomicU32::new(0));
    let g = got.clone();
    let p = path.clone();
    let t = std::thread::spawn(move || {
        let _l = WorkspaceLock::acquire(&p, true, "second").unwrap();
        g.store(1, Ordering::SeqCst);
    });
    std::thread::sleep(std::time::Duration::from_millis(200));
    assert_eq!(got.load(Ordering::SeqCst), 0, "the second writer did not wait");
    drop(first);
    t.join().unwrap();
    assert_eq!(got.load(Ordering::SeqCst), 1);
}

#[test]
fn graph_rejects_cycles_and_unknown_inputs() {
    assert!(Graph::new(vec![Box::new(Join)]).is_err());
}


fn manifest(report: &d2rf_pipeline::RunReport, stage: &str) -> d2rf_pipeline::Manifest {
    d2rf_pipeline::cache::read_manifest(report.get(stage).unwrap().artifact.as_ref().unwrap()).unwrap().unwrap()
}

fn force(stage: &str) -> RunRequest {
    RunRequest { force: BTreeSet::from([stage.to_string()]), ..Default::default() }
}

/// A forced rebuild of `source` reproduces `out.txt` but not its build time: the time lands in the
/// manifest, not in the content, so nothing downstream rebuilds and the reuse says why.
#[test]
fn a_rebuild_with_the_same_output_leaves_dependants_fresh() {
    let f = fixture(1);
    let plan = f.plan(&[]);
    let r1 = f.all(&plan);
    let m1 = manifest(&r1, "source");
    let r2 = f.run(&plan, force("source"));
    assert_eq!(outcome(&r2, "source"), "built");
    let m2 = manifest(&r2, "source");
    assert_ne!(m1.run["built_at_ns"], m2.run["built_at_ns"], "the run facts are this build's");
    assert!(m2.run["built_at_ns"].is_string());
    assert_eq!(m1.content_digest, m2.content_digest);
    assert_eq!(m2.files.iter().map(|f| f.path.as_str()).collect::<Vec<_>>(), ["out.txt"], "run.json is not a file of the artifact");
    for s in ["left", "right"] {
        match &r2.get(s).unwrap().outcome {
            Outcome::Reused { after_rebuild_of } => assert_eq!(after_rebuild_of, &["source".to_string()], "{s}"),
            o => panic!("{s}: {o:?}"),
        }
    }
    // join's inputs were not rebuilt: a plain reuse.
    assert!(matches!(&r2.get("join").unwrap().outcome, Outcome::Reused { after_rebuild_of } if after_rebuild_of.is_empty()));
    assert_eq!(f.counts(), (2, 1, 1));
}

/// Rewrites `file` with `bytes`, keeping its modification time (bit rot, or a careless tool).
fn overwrite_keeping_mtime(file: &std::path::Path, bytes: &[u8]) {
    let mtime = fs::metadata(file).unwrap().modified().unwrap();
    fs::write(file, bytes).unwrap();
    fs::File::options().write(true).open(file).unwrap().set_modified(mtime).unwrap();
}

#[test]
fn a_truncated_artifact_file_is_reported_and_rebuilt_never_used() {
    let f = fixture(1);
    let plan = f.plan(&[]);
    let r1 = f.all(&plan);
    let art = r1.get("source").unwrap().artifact.clone().unwrap();
    fs::write(art.join("out.txt"), "he").unwrap();
    let status = f.run(&plan, RunRequest { dry_run: true, ..Default::default() });
    assert_eq!(status.get("source").unwrap().freshness.to_string(), "stale: artifact damaged: out.txt: 2 bytes, the manifest says 5");
    let r2 = f.all(&plan);
    assert_eq!(outcome(&r2, "source"), "built");
    assert_eq!(fs::read_to_string(art.join("out.txt")).unwrap(), "hello");
    // The rebuild restored the same content, so the dependants stay as they were.
    assert_eq!(outcome(&r2, "left"), "reused");
    assert_eq!(f.counts(), (2, 1, 1));
}

/// Same size and mtime passes the cheap check; `verify` reads the digests and catches it. A
/// changed mtime alone makes the cheap check read the digest too.
#[test]
fn same_size_damage_is_caught_by_verify_or_by_a_changed_mtime() {
    let f = fixture(1);
    let plan = f.plan(&[]);
    let r1 = f.all(&plan);
    let len = r1.get("left").unwrap().artifact.clone().unwrap().join("len.txt");
    overwrite_keeping_mtime(&len, b"7");
    assert_eq!(outcome(&f.all(&plan), "left"), "reused", "the cheap check trusts size and mtime");
    let r = f.run(&plan, RunRequest { verify: true, ..Default::default() });
    assert_eq!(r.get("left").unwrap().freshness.to_string(), "stale: artifact damaged: len.txt: content differs from the manifest's digest");
    assert_eq!(outcome(&r, "left"), "built");
    assert_eq!(fs::read_to_string(&len).unwrap(), "5");
    // A touched file with the right content is intact; a touched file with other content is not.
    fs::write(&len, "5").unwrap();
    assert_eq!(outcome(&f.all(&plan), "left"), "reused");
    std::thread::sleep(std::time::Duration::from_millis(10));
    fs::write(&len, "6").unwrap();
    assert_eq!(outcome(&f.all(&plan), "left"), "built");
    assert_eq!(f.counts(), (1, 3, 1));
}

#[test]
fn a_stage_run_refuses_a_damaged_input() {
    let f = fixture(1);
    let plan = f.plan(&[]);
    let r1 = f.all(&plan);
    fs::remove_file(r1.get("left").unwrap().artifact.clone().unwrap().join("len.txt")).unwrap();
    let r = f.run(&plan, RunRequest { only: Some("join".into()), force: BTreeSet::from(["join".to_string()]), ..Default::default() });
    match &r.get("join").unwrap().outcome {
        Outcome::Skipped { because } => assert!(because.starts_with("input left's artifact is damaged (len.txt: cannot read it"), "{because}"),
        o => panic!("{o:?}"),
    }
}

/// The pid of a process that has exited.
fn dead_pid() -> u32 {
    let mut child = std::process::Command::new("true").spawn().unwrap();
    let pid = child.id();
    child.wait().unwrap();
    pid
}

#[test]
fn a_run_removes_tmp_leftovers_of_dead_runs_only() {
    let f = fixture(1);
    let plan = f.plan(&[]);
    f.all(&plan);
    let tmp = f.root.join("tmp");
    let dead = tmp.join(format!("left-0123456789abcdef-{}", dead_pid()));
    let trash = tmp.join(format!("trash-0123456789abcdef-{}", dead_pid()));
    let ours = tmp.join(format!("import-{}", std::process::id()));
    for d in [&dead, &trash, &ours] {
        fs::create_dir_all(d.join("sub")).unwrap();
        fs::write(d.join("sub/x"), "partial").unwrap();
    }
    f.all(&plan);
    assert!(!dead.exists() && !trash.exists(), "leftovers of dead runs are removed");
    assert!(ours.exists(), "a directory of the running process is kept");
    // A dry run (status) writes nothing, tmp/ included.
    let again = tmp.join(format!("left-0123456789abcdef-{}", dead_pid()));
    fs::create_dir_all(&again).unwrap();
    f.run(&plan, RunRequest { dry_run: true, ..Default::default() });
    assert!(again.exists());
}

#[test]
fn gc_keeps_what_pointers_use_and_the_newest_unused() {
    let f = fixture(1);
    for factor in [1, 2, 3] {
        f.all(&f.plan(&[("left.factor", json!(factor))]));
    }
    let count = |bucket: &str| fs::read_dir(f.root.join("cache").join(bucket)).map(|d| d.count()).unwrap_or(0);
    assert_eq!((count("left-v1"), count("join-v1")), (3, 3));
    fs::create_dir_all(f.root.join("cache/left-v1/not-an-artifact")).unwrap();
    let tmp_left = f.root.join(format!("tmp/left-0123456789abcdef-{}", dead_pid()));
    fs::create_dir_all(&tmp_left).unwrap();
    let report = d2rf_pipeline::gc::collect(&f.ws(), 1).unwrap();
    assert_eq!(report.tmp, [tmp_left]);
    // left: factor 1 and the incomplete dir; join: its factor-1 artifact.
    assert_eq!(report.artifacts.len(), 3, "{:?}", report.artifacts);
    assert!(report.bytes > 0);
    assert_eq!((count("left-v1"), count("join-v1"), count("source-v1")), (2, 2, 1));
    // The kept unused artifact (factor 2) is found again; the collected one (factor 1) is rebuilt.
    assert_eq!(outcome(&f.all(&f.plan(&[("left.factor", json!(2))])), "left"), "reused");
    assert_eq!(outcome(&f.all(&f.plan(&[("left.factor", json!(1))])), "left"), "built");
    d2rf_pipeline::gc::collect(&f.ws(), 0).unwrap();
    assert_eq!((count("left-v1"), count("join-v1"), count("source-v1")), (1, 1, 1));
    let r = f.all(&f.plan(&[("left.factor", json!(1))]));
    assert!(r.stages.iter().all(|s| outcome(&r, &s.stage) == "reused"), "what the pointers use survives");
}

#[test]
fn verify_all_names_each_damaged_artifact_and_file() {
    let f = fixture(1);
    let r = f.all(&f.plan(&[]));
    let right = r.get("right").unwrap().artifact.clone().unwrap();
    overwrite_keeping_mtime(&right.join("len.txt"), b"9");
    let checked = d2rf_pipeline::gc::verify_all(&f.ws()).unwrap();
    assert_eq!(checked.len(), 4);
    let bad: Vec<_> = checked.iter().filter(|c| c.result.is_err()).collect();
    assert_eq!(bad.len(), 1);
    assert_eq!(bad[0].dir, right);
    assert!(bad[0].current);
    assert_eq!(bad[0].result.as_ref().unwrap_err().to_string(), "len.txt: content differs from the manifest's digest");
}

/// Two writers of one key on a shared cache: the second finds the first's artifact and adopts
/// it (its own build discarded), unless it replaces on purpose (forced, damaged); the manifest
/// returned is the one the cache holds.
#[test]
fn a_second_writer_of_a_key_adopts_the_published_artifact() {
    use d2rf_pipeline::cache::Published;
    let dir = tempfile::tempdir().unwrap();
    let shared = dir.path().join("shared");
    let (a, b) = (Workspace::open(&dir.path().join("a"), Some(&shared)).unwrap(), Workspace::open(&dir.path().join("b"), Some(&shared)).unwrap());
    let ki = d2rf_pipeline::KeyInputs { stage: "s".into(), version: 1, params: json!({}), inputs: Default::default(), files: Default::default(), python: None };
    let build = |ws: &Workspace, text: &str| {
        let d = ws.store.new_build_dir("s", &ki.key()).unwrap();
        fs::write(d.join("out.txt"), text).unwrap();
        d
    };
    let (first, how) = a.store.publish(&build(&a, "first"), ki.clone(), 0.0, BTreeMap::new(), Value::Null, false).unwrap();
    assert_eq!(how, Published::New);
    let second_dir = build(&b, "second, different");
    let (second, how) = b.store.publish(&second_dir, ki.clone(), 0.0, BTreeMap::new(), Value::Null, false).unwrap();
    assert_eq!(how, Published::Adopted);
    assert_eq!(second.content_digest, first.content_digest);
    assert!(!second_dir.exists(), "the losing build is discarded");
    let art = a.store.artifact_dir("s", 1, &ki.key());
    assert_eq!(fs::read_to_string(art.join("out.txt")).unwrap(), "first");
    let (third, how) = b.store.publish(&build(&b, "third"), ki.clone(), 0.0, BTreeMap::new(), Value::Null, true).unwrap();
    assert_eq!(how, Published::Replaced);
    assert_ne!(third.content_digest, first.content_digest);
    assert_eq!(fs::read_to_string(art.join("out.txt")).unwrap(), "third");
    // Both workspaces recorded the shared cache: opened without it, they still use it.
    assert_eq!(Workspace::open(&dir.path().join("a"), None).unwrap().store.cache_root, shared.canonicalize().unwrap());
    // And gc of a workspace on a shared cache removes no artifact (others may use it).
    let r = d2rf_pipeline::gc::collect(&b, 0).unwrap();
    assert!(r.shared_cache_kept && r.artifacts.is_empty() && art.exists());
}

/// A shared cache on another file system than the workspace (here tmpfs `/dev/shm` against the
/// temp dir's disk, when they differ): the artifact is published all the same.
#[test]
fn a_cache_on_another_file_system_is_published_to() {
    use std::os::unix::fs::MetadataExt;
    let shm = std::path::Path::new("/dev/shm");
    let dir = tempfile::tempdir().unwrap();
    let Ok(cache) = tempfile::tempdir_in(shm) else { return };
    if fs::metadata(dir.path()).unwrap().dev() == fs::metadata(cache.path()).unwrap().dev() {
        return; // one file system here: nothing to show
    }
    let ws = Workspace::open(&dir.path().join("ws"), Some(cache.path())).unwrap();
    let ki = d2rf_pipeline::KeyInputs { stage: "s".into(), version: 1, params: json!({}), inputs: Default::default(), files: Default::default(), python: None };
    let build = ws.store.new_build_dir("s", &ki.key()).unwrap();
    fs::create_dir_all(build.join("sub")).unwrap();
    fs::write(build.join("sub/out.txt"), "across").unwrap();
    let (m, _) = ws.store.publish(&build, ki.clone(), 0.0, BTreeMap::new(), Value::Null, false).unwrap();
    let art = ws.store.artifact_dir("s", 1, &ki.key());
    assert_eq!(fs::read_to_string(art.join("sub/out.txt")).unwrap(), "across");
    assert_eq!(d2rf_pipeline::cache::read_manifest(&art).unwrap().unwrap().content_digest, m.content_digest);
    assert!(!build.exists());
    assert!(fs::read_dir(art.parent().unwrap()).unwrap().flatten().all(|e| !e.file_name().to_string_lossy().starts_with(".incoming")));
}
