//! The plan and the graph refuse what cannot run: unknown keys and presets, cycles.

use std::collections::BTreeMap;

use d2rf_pipeline::{Graph, Plan, Preset, Stage};
use serde_json::json;

use crate::fixture::{fixture, Join};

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
fn graph_rejects_cycles_and_unknown_inputs() {
    assert!(Graph::new(vec![Box::new(Join)]).is_err());
}

/// `--dry-run`'s "what this run changes": the params and files that differ from the workspace's
/// plan, one line each; none for the same plan.
#[test]
fn a_plans_changes_name_each_differing_param() {
    let f = fixture(1);
    let before = f.plan(&[]);
    assert!(before.changes(&before).is_empty());
    let mut after = f.plan(&[("left.factor", json!(5))]);
    after.files.insert("video".into(), "/clips/a.mp4".into());
    assert_eq!(after.changes(&before), ["left.factor 1 → 5", "file video (none) → /clips/a.mp4"]);
}

/// A run's log: what it built (`logs/run.log`), and each stage's own log with how its build ended.
#[test]
fn a_run_logs_what_it_built() {
    let f = fixture(1);
    let plan = f.plan(&[]);
    f.all(&plan);
    let ws = f.ws();
    let run = std::fs::read_to_string(ws.run_log_file()).unwrap();
    assert!(run.contains("── run: 4 stage(s) selected"), "{run}");
    assert!(run.contains("left: missing → building") && run.contains("left: built in"), "{run}");
    let left = std::fs::read_to_string(ws.log_file("left")).unwrap();
    assert!(left.contains("── building left v1") && left.contains("── built in"), "{left}");
}
