//! The worker bridge's supervision, with a real interpreter (the system's `python3`, through
//! `D2RF_PYTHON`'s path) running a small worker package written here: a hung worker is killed
//! with its whole process group when its timeout passes or when the binary gets SIGINT, and a
//! result that does not match the stage's schema is an error naming the stage.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use d2rf_pipeline::{
    Graph, Kind, Outcome, Plan, PlanError, Preset, Progress, ProgressSet, PythonEnv, PythonLayout, PythonProvider, ResultSchema, RunRequest,
    Runner, Stage, StageContext, StageError, WorkerBundle, WorkerError, Workspace,
};
use serde_json::{json, Value};

const MAIN: &str = r#"
import importlib, json, sys
req = json.loads(sys.stdin.read())
result = importlib.import_module("d2rf_workers." + sys.argv[1]).run(req)
sys.stdout.write(json.dumps(result) + "\n")
"#;

/// Starts a grandchild (`sleep`) in the worker's group, records both pids, then hangs.
const HANG: &str = r#"
import os, subprocess, time
def run(req):
    child = subprocess.Popen(["sleep", "300"])
    d = req["params"]["pid_dir"]
    with open(os.path.join(d, "pids.tmp"), "w") as f:
        f.write(f"{os.getpid()} {child.pid}")
    os.rename(os.path.join(d, "pids.tmp"), os.path.join(d, "pids"))
    time.sleep(300)
    return {"pairs": 1}
"#;

/// Returns `req["params"]["give"]` as its result.
const ECHO: &str = r#"
def run(req):
    return req["params"]["give"]
"#;

const BUNDLE: WorkerBundle = WorkerBundle {
    requirements: "",
    files: &[("d2rf_workers/__init__.py", ""), ("d2rf_workers/__main__.py", MAIN), ("d2rf_workers/hang.py", HANG), ("d2rf_workers/echo.py", ECHO)],
};

const PAIRS: ResultSchema = ResultSchema { required: &[("pairs", Kind::Integer), ("width", Kind::Integer)] };

fn system_python() -> PathBuf {
    let o = Command::new("python3").args(["-c", "import sys; print(sys.executable)"]).output().expect("python3 on PATH");
    PathBuf::from(String::from_utf8(o.stdout).unwrap().trim())
}

fn layout(home: &Path) -> PythonLayout {
    PythonLayout::resolve(&BUNDLE, home, Some(system_python()))
}

fn env(home: &Path) -> PythonEnv {
    PythonEnv::open(&BUNDLE, layout(home), false, &Progress::hidden()).unwrap()
}

/// Whether process `pid` is gone (or a zombie no one waits for yet).
fn gone(pid: u32) -> bool {
    match fs::read_to_string(format!("/proc/{pid}/stat")) {
        Err(_) => true,
        Ok(stat) => stat.rsplit(')').next().is_some_and(|rest| rest.trim_start().starts_with('Z')),
    }
}

fn wait_gone(pid: u32) -> bool {
    for _ in 0..200 {
        if gone(pid) {
            return true;
        }
        std::thread::sleep(Duration::from_millis(25));
    }
    false
}

fn read_pids(dir: &Path) -> (u32, u32) {
    let text = fs::read_to_string(dir.join("pids")).unwrap();
    let mut it = text.split_whitespace().map(|p| p.parse::<u32>().unwrap());
    (it.next().unwrap(), it.next().unwrap())
}

fn request(params: Value, out: &Path) -> Value {
    json!({"params": params, "inputs": {}, "files": {}, "out_dir": out})
}

#[test]
fn a_hung_worker_is_killed_with_its_process_group_at_its_timeout() {
    let tmp = tempfile::tempdir().unwrap();
    let env = env(&tmp.path().join("home")).with_timeout(Duration::from_secs(2));
    let err = env.run_worker("hang", &request(json!({"pid_dir": tmp.path()}), tmp.path()), &Progress::hidden(), None).unwrap_err();
    assert!(matches!(err, WorkerError::TimedOut { .. }), "{err}");
    let msg = err.to_string();
    assert!(msg.contains("worker 'hang' ran past its timeout of 2 s") && msg.contains("timeout_s"), "{msg}");
    let (worker, grandchild) = read_pids(tmp.path());
    assert!(wait_gone(worker), "the worker {worker} still runs");
    assert!(wait_gone(grandchild), "the worker's child {grandchild} still runs: the group was not killed");
}

#[test]
fn results_must_match_the_schema() {
    let tmp = tempfile::tempdir().unwrap();
    let env = env(&tmp.path().join("home"));
    let run = |give: Value| env.run_worker_expect("echo", &request(json!({"give": give}), tmp.path()), &PAIRS, &Progress::hidden(), None);
    let ok = run(json!({"pairs": 3, "width": 64, "extra": "kept"})).unwrap();
    assert_eq!(ok["extra"], "kept");
    let cases = [
        (json!([1, 2]), "expected a JSON object, got [1,2]"),
        (json!(null), "expected a JSON object, got null"),
        (json!({"width": 64}), "missing key 'pairs' (an integer)"),
        (json!({"pairs": "3", "width": 64}), "key 'pairs' should be an integer, got \"3\""),
        (json!({"pairs": 2.5, "width": 64}), "key 'pairs' should be an integer, got 2.5"),
        (json!({"pairs": 3, "width": 64, "error": "half done"}), "it carries an error (\"half done\")"),
    ];
    for (give, problem) in cases {
        let err = run(give.clone()).unwrap_err();
        assert!(matches!(err, WorkerError::BadResult { .. }), "{give}: {err}");
        let msg = err.to_string();
        assert!(msg.contains("worker 'echo' exited 0 but its result does not match") && msg.contains(problem), "{give}: {msg}");
    }
    // Without a schema any object is taken, but not a bare list.
    assert!(env.run_worker("echo", &request(json!({"give": {"x": 1}}), tmp.path()), &Progress::hidden(), None).is_ok());
    assert!(env.run_worker("echo", &request(json!({"give": [1]}), tmp.path()), &Progress::hidden(), None).is_err());
}

/// A Python stage running worker `worker` with its params, expecting [`PAIRS`].
struct PyStage {
    worker: &'static str,
}
impl Stage for PyStage {
    fn name(&self) -> &'static str {
        self.worker
    }
    fn version(&self) -> u32 {
        1
    }
    fn inputs(&self) -> &'static [&'static str] {
        &[]
    }
    fn default_params(&self) -> Value {
        json!({"give": null, "pid_dir": null})
    }
    fn uses_python(&self) -> bool {
        true
    }
    fn about(&self) -> &'static str {
        "test"
    }
    fn run(&self, ctx: &StageContext) -> Result<(), StageError> {
        let r = ctx.run_worker_expect(self.worker, ctx.params, &PAIRS)?;
        fs::write(ctx.out_dir.join("out.json"), r.to_string()).map_err(|e| StageError::io("writing", e))
    }
}

/// A pure-Rust stage (no worker: a timeout does not apply to it).
struct RustStage;
impl Stage for RustStage {
    fn name(&self) -> &'static str {
        "rust"
    }
    fn version(&self) -> u32 {
        1
    }
    fn inputs(&self) -> &'static [&'static str] {
        &[]
    }
    fn default_params(&self) -> Value {
        json!({})
    }
    fn about(&self) -> &'static str {
        "test"
    }
    fn run(&self, _: &StageContext) -> Result<(), StageError> {
        Ok(())
    }
}

fn graph() -> Graph {
    Graph::new(vec![Box::new(PyStage { worker: "hang" }), Box::new(PyStage { worker: "echo" }), Box::new(RustStage)]).unwrap()
}

fn plan(graph: &Graph, overrides: &[(&str, Value)]) -> Result<Plan, PlanError> {
    let stages: Vec<&dyn Stage> = graph.stages().collect();
    let presets = [Preset { name: "default", about: "", overrides: vec![] }];
    let ov: Vec<(String, Value)> = overrides.iter().map(|(k, v)| (k.to_string(), v.clone())).collect();
    Plan::resolve(&stages, &presets, "default", &ov, BTreeMap::new())
}

fn run(root: &Path, graph: &Graph, plan: &Plan, only: &str) -> d2rf_pipeline::RunReport {
    let ws = Workspace::open(&root.join("ws"), None).unwrap();
    let python = PythonProvider::new(BUNDLE, layout(&root.join("home")), false);
    let progress = ProgressSet::new(false);
    let runner = Runner { graph, workspace: &ws, python: &python, progress: &progress, tool_versions: BTreeMap::new() };
    runner.run(plan, &RunRequest { only: Some(only.into()), jobs: 1, ..Default::default() })
}

fn cached(root: &Path, stage: &str) -> usize {
    fs::read_dir(root.join("ws/cache").join(format!("{stage}-v1"))).map(|d| d.count()).unwrap_or(0)
}

#[test]
fn a_stage_timeout_comes_from_the_plan_and_stays_out_of_the_cache_key() {
    let tmp = tempfile::tempdir().unwrap();
    let g = graph();
    let p = plan(&g, &[("hang.timeout_s", json!(1.5)), ("hang.pid_dir", json!(tmp.path()))]).unwrap();
    assert_eq!(p.worker_timeout("hang"), Duration::from_millis(1500));
    assert_eq!(p.worker_timeout("echo"), d2rf_pipeline::python::DEFAULT_WORKER_TIMEOUT);
    let report = run(tmp.path(), &g, &p, "hang");
    let Outcome::Failed { error } = &report.get("hang").unwrap().outcome else { panic!("{:?}", report.get("hang")) };
    assert!(error.starts_with("hang: worker 'hang' ran past its timeout of 1.5 s"), "{error}");
    assert_eq!(cached(tmp.path(), "hang"), 0, "a timed-out build is not cached");
    let (worker, grandchild) = read_pids(tmp.path());
    assert!(wait_gone(worker) && wait_gone(grandchild));

    // A bad result fails the stage, naming it; nothing is cached.
    let p = plan(&g, &[("echo.give", json!({"pairs": 1}))]).unwrap();
    let report = run(tmp.path(), &g, &p, "echo");
    let Outcome::Failed { error } = &report.get("echo").unwrap().outcome else { panic!() };
    assert!(error.starts_with("echo: worker 'echo' exited 0 but its result does not match") && error.contains("missing key 'width'"), "{error}");
    assert_eq!(cached(tmp.path(), "echo"), 0);

    // The timeout changes no output: the same key with or without it.
    let good = json!({"pairs": 1, "width": 2});
    let a = run(tmp.path(), &g, &plan(&g, &[("echo.give", good.clone())]).unwrap(), "echo");
    let b = run(tmp.path(), &g, &plan(&g, &[("echo.give", good), ("echo.timeout_s", json!(600))]).unwrap(), "echo");
    assert!(matches!(a.get("echo").unwrap().outcome, Outcome::Built { .. }));
    assert!(matches!(b.get("echo").unwrap().outcome, Outcome::Reused { .. }), "{:?}", b.get("echo"));
    assert_eq!(a.get("echo").unwrap().key, b.get("echo").unwrap().key);

    // Values that cannot be a timeout, and stages without a worker, are refused up front.
    for (key, v, says) in [
        ("echo.timeout_s", json!(0), "expected a positive number of seconds"),
        ("echo.timeout_s", json!("soon"), "expected a positive number of seconds"),
        ("rust.timeout_s", json!(10), "stage rust runs no Python worker"),
    ] {
        let e = plan(&g, &[(key, v)]).unwrap_err();
        assert!(e.to_string().contains(key) && e.to_string().contains(says), "{e}");
    }
}

/// Ctrl-C: the binary's SIGINT kills the worker's group, then the binary ends as the signal says.
/// The "binary" is this test executable re-run as a child on the hidden test below.
#[test]
fn sigint_kills_the_workers_process_group() {
    use std::os::unix::process::CommandExt;
    let tmp = tempfile::tempdir().unwrap();
    let mut cmd = Command::new(std::env::current_exe().unwrap());
    cmd.args(["--exact", "child_runs_a_hung_worker", "--nocapture", "--include-ignored"])
        .env("D2RF_TEST_PID_DIR", tmp.path())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null());
    // A shell runs background jobs with SIGINT ignored, and an ignored signal is inherited (and left
    // alone by the engine, as it should be): give the child the default disposition a terminal has.
    // SAFETY: only async-signal-safe calls between fork and exec.
    unsafe {
        cmd.pre_exec(|| {
            libc::signal(libc::SIGINT, libc::SIG_DFL);
            Ok(())
        });
    }
    let mut child = cmd.spawn().unwrap();
    let mut waited = 0;
    while !tmp.path().join("pids").exists() {
        std::thread::sleep(Duration::from_millis(50));
        waited += 1;
        assert!(waited < 1200, "the child's worker never started");
    }
    let (worker, grandchild) = read_pids(tmp.path());
    // SAFETY: signals the child process this test started.
    unsafe {
        libc::kill(child.id() as i32, libc::SIGINT);
    }
    let mut status = None;
    for _ in 0..600 {
        status = child.try_wait().unwrap();
        if status.is_some() {
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let Some(status) = status else {
        // SAFETY: cleans up the processes this test started before failing.
        unsafe {
            libc::kill(child.id() as i32, libc::SIGKILL);
            libc::kill(-(worker as i32), libc::SIGKILL);
        }
        panic!("the child did not end within 60 s of its SIGINT");
    };
    use std::os::unix::process::ExitStatusExt;
    assert_eq!(status.signal(), Some(libc::SIGINT), "{status}");
    assert!(wait_gone(worker), "the worker {worker} outlived the interrupted binary");
    assert!(wait_gone(grandchild), "the worker's child {grandchild} outlived the interrupted binary");
}

#[test]
#[ignore = "run by sigint_kills_the_workers_process_group as its child"]
fn child_runs_a_hung_worker() {
    let Some(dir) = std::env::var_os("D2RF_TEST_PID_DIR") else { return };
    let dir = PathBuf::from(dir);
    let env = env(&dir.join("home"));
    let _ = env.run_worker("hang", &request(json!({"pid_dir": dir}), &dir), &Progress::hidden(), None);
}
