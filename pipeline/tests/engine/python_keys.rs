//! A Python stage's key covers the sources its own workers run: editing one worker re-keys its
//! stage only, editing the shared `common/` package re-keys every Python stage.

use std::collections::BTreeMap;

use d2rf_pipeline::{Graph, Plan, Preset, ProgressSet, PythonLayout, PythonProvider, RunRequest, Runner, Stage, StageContext, StageError, WorkerBundle, Workspace};
use serde_json::{json, Value};

/// A Python stage that is only ever decided (dry runs), never run.
struct Py {
    name: &'static str,
    workers: &'static [&'static str],
}
impl Stage for Py {
    fn name(&self) -> &'static str {
        self.name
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
    fn python_workers(&self) -> &'static [&'static str] {
        self.workers
    }
    fn uses_python(&self) -> bool {
        true
    }
    fn about(&self) -> &'static str {
        "test python stage"
    }
    fn run(&self, _: &StageContext) -> Result<(), StageError> {
        unreachable!("only decided")
    }
}

const MAIN: (&str, &str) = ("d2rf_workers/__main__.py", "from .protocol import read_request\n");
const PROTOCOL: (&str, &str) = ("d2rf_workers/protocol.py", "import json\n");
const COMMON: (&str, &str) = ("d2rf_workers/common/io.py", "from ..protocol import log\n");
const A: (&str, &str) = ("d2rf_workers/a.py", "from .common.io import load\nfrom .a_part import fill\n");
const A_PART: (&str, &str) = ("d2rf_workers/a_part.py", "import numpy\n");
const B: (&str, &str) = ("d2rf_workers/b.py", "from .common.io import load\n");

/// Each stage's cache key (dry run) with the worker package `files`: `a` runs worker a, `b`
/// worker b, `all` names no worker (so every source counts).
fn keys(files: &'static [(&'static str, &'static str)]) -> BTreeMap<String, String> {
    let dir = tempfile::tempdir().unwrap();
    let graph = Graph::new(vec![
        Box::new(Py { name: "a", workers: &["a"] }),
        Box::new(Py { name: "b", workers: &["b"] }),
        Box::new(Py { name: "all", workers: &[] }),
    ])
    .unwrap();
    let stages: Vec<&dyn Stage> = graph.stages().collect();
    let presets = [Preset { name: "default", about: "", overrides: vec![] }];
    let plan = Plan::resolve(&stages, &presets, "default", &[], BTreeMap::new()).unwrap();
    let ws = Workspace::open(&dir.path().join("ws"), None).unwrap();
    let bundle = WorkerBundle { requirements: "numpy==2.0.0\n", files };
    let python = PythonProvider::new(bundle, PythonLayout::resolve(&bundle, &dir.path().join("home"), None), false);
    let progress = ProgressSet::new(false);
    let runner = Runner { graph: &graph, workspace: &ws, python: &python, progress: &progress, tool_versions: BTreeMap::new() };
    let report = runner.run(&plan, &RunRequest { dry_run: true, ..Default::default() });
    report.stages.iter().map(|s| (s.stage.clone(), s.key.as_ref().expect("a key").to_string())).collect()
}

/// The stages whose keys differ between two packages.
fn rekeyed(x: &BTreeMap<String, String>, y: &BTreeMap<String, String>) -> Vec<String> {
    x.keys().filter(|s| x[*s] != y[*s]).cloned().collect()
}

#[test]
fn editing_a_worker_rekeys_its_stage_only() {
    let base = keys(&[MAIN, PROTOCOL, COMMON, A, A_PART, B]);
    assert_eq!(base, keys(&[MAIN, PROTOCOL, COMMON, A, A_PART, B]), "keys are stable");
    let a_edited = keys(&[MAIN, PROTOCOL, COMMON, ("d2rf_workers/a.py", "from .common.io import load\nfrom .a_part import fill  # edited\n"), A_PART, B]);
    assert_eq!(rekeyed(&base, &a_edited), ["a", "all"]);
    let a_part_edited = keys(&[MAIN, PROTOCOL, COMMON, A, ("d2rf_workers/a_part.py", "import numpy as np\n"), B]);
    assert_eq!(rekeyed(&base, &a_part_edited), ["a", "all"], "a module of a's folder is a's");
    let b_edited = keys(&[MAIN, PROTOCOL, COMMON, A, A_PART, ("d2rf_workers/b.py", "from .common.io import load, save\n")]);
    assert_eq!(rekeyed(&base, &b_edited), ["all", "b"]);
    let common_edited = keys(&[MAIN, PROTOCOL, ("d2rf_workers/common/io.py", "from ..protocol import log, progress\n"), A, A_PART, B]);
    assert_eq!(rekeyed(&base, &common_edited), ["a", "all", "b"], "common/ is every worker's");
    let protocol_edited = keys(&[MAIN, ("d2rf_workers/protocol.py", "import json, sys\n"), COMMON, A, A_PART, B]);
    assert_eq!(rekeyed(&base, &protocol_edited), ["a", "all", "b"], "the entry point's imports are every worker's");
    let unrelated = keys(&[MAIN, PROTOCOL, COMMON, A, A_PART, B, ("d2rf_workers/bench.py", "")]);
    assert_eq!(rekeyed(&base, &unrelated), ["all"], "a worker no stage runs");
}
