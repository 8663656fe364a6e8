//! d2rf's concrete stages, each one file implementing the engine's [`Stage`] interface, plus
//! the tools that measure them (`synth`, `eval`, benches).
//!
//! [`graph`] is the pipeline: the stages and their order. [`presets`] are named param sets.
//! [`WORKERS`] is the Python worker package embedded in the binary.

use d2rf_pipeline::{Graph, Preset, Progress, PythonEnv, PythonLayout, Stage, WorkerBundle, WorkerError};
use serde_json::json;

pub mod analyze;
pub mod bench_poses;
pub mod bench_priors;
pub mod bench_suite;
pub mod cameras;
pub mod depth;
pub mod eval;
pub mod flow;
pub mod frames;
pub mod masks;
pub mod poses;
pub mod render;
pub mod synth;
pub mod train;
pub mod video;

/// The Python worker package and its pinned requirements, embedded (see build.rs).
pub const WORKERS: WorkerBundle = WorkerBundle {
    requirements: include_str!("../python/requirements.txt"),
    files: include!(concat!(env!("OUT_DIR"), "/workers.rs")),
};

/// Where the workers run, as `D2RF_HOME` and `D2RF_PYTHON` say (no process is started).
pub fn python_layout() -> PythonLayout {
    PythonLayout::resolve(&WORKERS, &PythonLayout::default_home(), PythonLayout::external_from_env())
}

/// The worker environment, created on first need when `install` (tests and benches use this too,
/// so `cargo test` on a fresh machine builds the same pinned environment a user gets).
pub fn open_python(install: bool) -> Result<PythonEnv, WorkerError> {
    PythonEnv::open(&WORKERS, python_layout(), install, &Progress::hidden())
}

/// A stage's [`Stage::check_params`]: the params parse into `P` (the bad key named) and pass `validate`.
pub(crate) fn check_params<P: serde::de::DeserializeOwned>(stage: &str, params: &serde_json::Value, validate: impl Fn(&P) -> Result<(), d2rf_pipeline::StageError>) -> Result<(), String> {
    let p: P = d2rf_pipeline::stage::parse_params(stage, params)?;
    validate(&p).map_err(|e| match e {
        d2rf_pipeline::StageError::Params(m) => m,
        e => e.to_string(),
    })
}

/// Writes a build's timings and host facts to `out_dir/run.json`, which the engine moves into the
/// artifact's manifest, outside its content: every other file depends only on the inputs.
pub fn write_run_facts(out_dir: &std::path::Path, facts: &serde_json::Value) -> Result<(), d2rf_pipeline::StageError> {
    let path = out_dir.join(d2rf_pipeline::cache::RUN_FACTS);
    std::fs::write(&path, serde_json::to_vec_pretty(facts).expect("JSON serialises")).map_err(|e| d2rf_pipeline::StageError::io(format!("writing {}", path.display()), e))
}

/// Every stage of the pipeline (the engine orders them by their inputs).
pub fn all_stages() -> Vec<Box<dyn Stage>> {
    vec![
        Box::new(frames::Frames),
        Box::new(poses::Sfm),
        Box::new(flow::Flow),
        Box::new(depth::Depth),
        Box::new(masks::Masks),
        Box::new(poses::Poses),
        Box::new(analyze::Analyze),
        Box::new(train::Train),
        Box::new(render::Render),
    ]
}

/// The pipeline's stage graph.
pub fn graph() -> Graph {
    Graph::new(all_stages()).expect("the built-in stage graph is valid")
}

fn frames_overrides(max_frames: u32, long_side: u32) -> Vec<(String, serde_json::Value)> {
    vec![("frames.max_frames".into(), json!(max_frames)), ("frames.long_side".into(), json!(long_side))]
}

/// Named param sets: `smoke` (seconds; for tests only: its render is a meaningless image),
/// `fast` (the CPU default), `paper` (the published configuration, for a GPU).
pub fn presets() -> Vec<Preset> {
    vec![
        Preset { name: "fast", about: "the CPU default: a sharp render in tens of minutes, most of it training", overrides: train::preset_overrides("fast") },
        Preset {
            name: "smoke",
            about: "for tests only: runs every stage in seconds; the render is a meaningless image",
            overrides: [frames_overrides(8, 96), train::preset_overrides("smoke")].concat(),
        },
        Preset {
            name: "paper",
            about: "the published configuration (940×360, 8×256 MLPs, 128 samples): for a GPU",
            overrides: [frames_overrides(0, 940), train::preset_overrides("paper")].concat(),
        },
    ]
}
