//! CONTRIBUTING.md's "Adding a stage", done: the folder `stage_example/` and one line added to the
//! registry make a stage the plan knows (defaults, `--set`, a bad value refused up front), that the
//! graph orders after its input and that runs on that input's artifact.

mod stage_example;

use std::collections::BTreeMap;
use std::path::PathBuf;

use d2rf_pipeline::{Graph, Plan, PlanError, Progress, Stage, StageContext};
use serde_json::{json, Value};
use stage_example::{FrameCount, FrameCountArtifact};

fn registry() -> Vec<Box<dyn Stage>> {
    let mut stages = d2rf_stages::all_stages();
    stages.push(Box::new(FrameCount)); // the one line
    stages
}

fn plan(overrides: &[(&str, Value)]) -> Result<Plan, PlanError> {
    let graph = Graph::new(registry()).expect("the registry with the new stage is a valid graph");
    let stages: Vec<&dyn Stage> = graph.stages().collect();
    let ov: Vec<(String, Value)> = overrides.iter().map(|(k, v)| (k.to_string(), v.clone())).collect();
    Plan::resolve(&stages, &d2rf_stages::presets(), "smoke", &ov, BTreeMap::new())
}

#[test]
fn the_new_stage_is_in_the_graph_and_the_plan() {
    let graph = Graph::new(registry()).unwrap();
    assert_eq!(graph.ancestors_and_self("frame_count").unwrap().into_iter().collect::<Vec<_>>(), ["frame_count", "frames"]);
    assert!(graph.dependants("frames").contains("frame_count"));
    assert_eq!(plan(&[]).unwrap().stage_params("frame_count"), json!({"late_after": 0.5}));
    assert_eq!(plan(&[("frame_count.late_after", json!(0.25))]).unwrap().stage_params("frame_count"), json!({"late_after": 0.25}));
    let e = plan(&[("frame_count.late_after", json!(2.0))]).unwrap_err();
    assert!(e.to_string().contains("late_after must be in [0, 1]"), "{e}");
    assert!(matches!(plan(&[("frame_count.early", json!(1))]), Err(PlanError::UnknownKey { .. })));
}

#[test]
fn the_new_stage_runs_on_its_input_and_its_reader_reads_the_result() {
    let tmp = tempfile::tempdir().unwrap();
    let frames = tmp.path().join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    let records: Vec<Value> = (0..5).map(|i| json!({"file": format!("frames/{i:06}.png"), "source_index": i, "timestamp": i as f64 / 30.0, "time": i as f64 / 4.0})).collect();
    std::fs::write(frames.join("frames.json"), json!({"width": 8, "height": 4, "frames": records}).to_string()).unwrap();
    let (out, scratch) = (tmp.path().join("out"), tmp.path().join("scratch"));
    std::fs::create_dir_all(&out).unwrap();
    std::fs::create_dir_all(&scratch).unwrap();
    let params = plan(&[]).unwrap().stage_params("frame_count");
    let inputs = BTreeMap::from([("frames".to_string(), frames)]);
    let files: BTreeMap<String, PathBuf> = BTreeMap::new();
    let progress = Progress::hidden();
    let ctx = StageContext { stage: "frame_count", out_dir: &out, scratch_dir: &scratch, params: &params, inputs: &inputs, files: &files, progress: &progress, python: None, log_file: None };
    FrameCount.run(&ctx).unwrap();
    assert_eq!(FrameCountArtifact::read(&out).unwrap(), FrameCountArtifact { frames: 5, late: 3 });
}
