//! d2rf's concrete stages, one folder each (`src/<stage>/`: the [`Stage`] impl, its params, its
//! artifact's reader, its Python worker) and the helpers they share ([`common`]). What measures them
//! (synth, eval, the benches) is the crate `d2rf-measure` (`examples/measure/`), which depends on
//! this one.
//!
//! `stages!` is the registry, [`graph`] the pipeline built from it. [`presets`] are named param sets.
//! [`WORKERS`] is the Python worker package embedded in the binary.

use d2rf_pipeline::{Graph, Preset, Progress, PythonEnv, PythonLayout, Stage, WorkerBundle, WorkerError};
use serde_json::json;

pub mod common;

/// The registry: each line names a stage folder's module and its stage, and puts the stage into
/// the pipeline (the engine orders the stages by their inputs). Adding a stage is a folder and a line.
macro_rules! stages {
    ($($module:ident::$stage:ident),* $(,)?) => {
        $(pub mod $module;)*

        /// Every stage of the pipeline, as the registry lists them.
        pub fn all_stages() -> Vec<Box<dyn Stage>> {
            vec![$(Box::new($module::$stage)),*]
        }
    };
}

stages! {
    frames::Frames,
    sfm::Sfm,
    flow::Flow,
    depth::Depth,
    masks::Masks,
    poses::Poses,
    analyze::Analyze,
    train::Train,
    render::Render,
}

/// The Python worker package and its pinned requirements, embedded (see build.rs).
pub const WORKERS: WorkerBundle = WorkerBundle {
    requirements: include_str!("../python/requirements.txt"),
    files: include!(concat!(env!("OUT_DIR"), "/workers.rs")),
};

/// Where each embedded worker file comes from in this checkout (see build.rs).
#[cfg(test)]
pub(crate) const WORKER_SOURCES: &[(&str, &str)] = include!(concat!(env!("OUT_DIR"), "/worker_sources.rs"));

/// Where the workers run, as `D2RF_HOME` and `D2RF_PYTHON` say (no process is started).
pub fn python_layout() -> PythonLayout {
    PythonLayout::resolve(&WORKERS, &PythonLayout::default_home(), PythonLayout::external_from_env())
}

/// The worker environment, created on first need when `install` (tests and benches use this too,
/// so `cargo test` on a fresh machine builds the same pinned environment a user gets).
pub fn open_python(install: bool) -> Result<PythonEnv, WorkerError> {
    PythonEnv::open(&WORKERS, python_layout(), install, &Progress::hidden())
}

/// Writes a build's timings and host facts to `out_dir/run.json`, which the engine moves into the
/// artifact's manifest, outside its content: every other file depends only on the inputs.
pub fn write_run_facts(out_dir: &std::path::Path, facts: &serde_json::Value) -> Result<(), d2rf_pipeline::StageError> {
    let path = out_dir.join(d2rf_pipeline::cache::RUN_FACTS);
    std::fs::write(&path, serde_json::to_vec_pretty(facts).expect("JSON serialises")).map_err(|e| d2rf_pipeline::StageError::io(format!("writing {}", path.display()), e))
}

/// The pipeline's stage graph.
pub fn graph() -> Graph {
    Graph::new(all_stages()).expect("the built-in stage graph is valid")
}

fn frames_overrides(max_frames: u32, long_side: u32) -> Vec<(String, serde_json::Value)> {
    vec![("frames.max_frames".into(), json!(max_frames)), ("frames.long_side".into(), json!(long_side))]
}

/// `preview`: `fast`'s model on fewer, smaller frames, with a coarser plane grid (half a cell
/// per pixel: each ray updates more of it, so it fills in fewer steps), a short lens fit, fewer
/// rays per step and fewer steps, the blend's mask prior (`weights.still`: chosen on the suite's
/// tuning half at this preset; RESULTS.md, "The blend's mask prior"); and shorter videos.
fn preview_overrides() -> Vec<(String, serde_json::Value)> {
    let mut v = [frames_overrides(12, 160), train::preset_overrides("fast")].concat();
    let set = [
        ("train.preset", json!("preview")),
        ("train.kernel.lens_fit.steps", json!(200)),
        ("train.iterations", json!(1500)),
        ("train.kernel_start", json!(100)),
        ("train.decay_iter", json!(400)),
        ("train.planes.cells_per_pixel", json!(0.5)),
        ("train.rays", json!(96)),
        ("train.hard_rays", json!(32)),
        ("train.kernel_rays", json!(96)),
        ("train.late_rays", json!(32)),
        ("train.weights.still", json!(0.1)),
        ("train.checkpoint_every", json!(100)),
        ("train.log_every", json!(10)),
        ("train.snapshot_every", json!(25)),
        ("render.video_frames", json!(12)),
    ];
    v.extend(set.into_iter().map(|(k, x)| (k.to_string(), x)));
    v
}

/// Named param sets: `preview` (a first look in minutes), `fast` (the CPU default), `paper` (the
/// published configuration, for a GPU), `smoke` (seconds; for tests only: its render is a
/// meaningless image).
pub fn presets() -> Vec<Preset> {
    vec![
        Preset { name: "fast", about: "the CPU default: a sharp render in tens of minutes, most of it training", overrides: train::preset_overrides("fast") },
        Preset { name: "preview", about: "a first look in about 2 minutes: 12 frames at long side 160, a coarser grid, a short lens fit and 1500 field steps; softer than fast", overrides: preview_overrides() },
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

#[cfg(test)]
mod tests {
    /// The Python this build embeds (and runs as the stage's worker) is this checkout's. Two clones
    /// building into one CARGO_TARGET_DIR share the build script's output (cargo's unit hashes do not
    /// depend on the checkout's path) and its `rerun-if-changed` paths name the other clone's files,
    /// so a binary could embed the other clone's workers: a pipeline run then computes what the
    /// other checkout's workers compute, unlike a bench run from the sources.
    #[test]
    fn embedded_workers_are_this_checkouts() {
        let root = env!("CARGO_MANIFEST_DIR");
        let mut stale = vec![];
        for (rel, text) in super::WORKERS.files {
            let source = super::WORKER_SOURCES.iter().find(|(r, _)| r == rel).map(|(_, s)| *s).unwrap_or_default();
            let disk = std::fs::read_to_string(source).unwrap_or_default();
            if !source.starts_with(root) || disk != *text {
                stale.push(*rel);
            }
        }
        assert!(stale.is_empty(), "the embedded {stale:?} differ from {root} (stale build script output: `cargo clean -p d2rf-stages`)");
    }

    /// Every Python stage names the workers it runs, each a module of the embedded package, and
    /// its key covers what those run: its own folder's Python, `common/` and the protocol, not
    /// another stage's worker (poses runs sfm's). So editing `flow/worker.py` re-keys flow (and,
    /// through flow's artifact, what is built from it) but not depth.
    #[test]
    fn each_python_stage_is_keyed_on_its_own_workers() {
        use d2rf_pipeline::WorkerBundle;
        let stage = |name: &str| super::all_stages().into_iter().find(|s| s.name() == name).unwrap();
        for s in super::all_stages().iter().filter(|s| s.uses_python()) {
            assert!(!s.python_workers().is_empty(), "{} names no worker", s.name());
            for w in s.python_workers() {
                assert!(super::WORKERS.files.iter().any(|(p, _)| *p == format!("d2rf_workers/{w}.py")), "{}: no worker {w}", s.name());
            }
        }
        let files = |name: &str| super::WORKERS.worker_files(stage(name).python_workers());
        let (flow, depth) = (files("flow"), files("depth"));
        for shared in ["d2rf_workers/__main__.py", "d2rf_workers/protocol.py", "d2rf_workers/common/io.py"] {
            assert!(flow.contains(shared) && depth.contains(shared), "{shared}");
        }
        assert!(flow.contains("d2rf_workers/flow.py") && !flow.contains("d2rf_workers/depth.py"));
        assert!(depth.contains("d2rf_workers/depth.py") && !depth.contains("d2rf_workers/flow.py"));
        assert!(files("sfm").contains("d2rf_workers/sfm_quality.py"));
        assert_eq!(files("poses"), files("sfm"));
        assert!(!flow.iter().any(|p| p.contains("bench_priors") || p.contains("synth_photos")), "{flow:?}");

        // The fingerprint in the key: flow's worker edited, only flow's changes.
        let edited: Vec<(&'static str, &'static str)> = super::WORKERS
            .files
            .iter()
            .map(|&(p, t)| if p == "d2rf_workers/flow.py" { (p, &*Box::leak(format!("{t}\n# edited\n").into_boxed_str())) } else { (p, t) })
            .collect();
        let edited = WorkerBundle { requirements: super::WORKERS.requirements, files: Box::leak(edited.into_boxed_slice()) };
        let home = std::path::Path::new("/nonexistent");
        let fingerprint = |b: &WorkerBundle, name: &str| d2rf_pipeline::PythonLayout::resolve(b, home, None).worker_fingerprint(b, stage(name).python_workers());
        let changed: Vec<&str> = ["frames", "sfm", "flow", "depth", "masks", "poses"].into_iter().filter(|s| fingerprint(&super::WORKERS, s) != fingerprint(&edited, s)).collect();
        assert_eq!(changed, ["flow"]);
    }
}
