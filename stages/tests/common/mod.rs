//! What the stages' integration tests share: the real worker environment and a way to run one
//! stage directly (outside the engine) into a folder.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use d2rf_pipeline::{Progress, PythonEnv, Stage, StageContext, StageError};
use serde_json::Value;

/// The worker environment the binary uses (`$D2RF_PYTHON`, or the managed one, created on first need).
pub fn worker_env() -> &'static PythonEnv {
    static ENV: OnceLock<PythonEnv> = OnceLock::new();
    ENV.get_or_init(|| d2rf_stages::open_python(true).expect("the worker environment"))
}

/// Runs `stage` with `params` (merged over its defaults), `inputs` and `files` into `out`.
pub fn run_stage(env: &PythonEnv, stage: &dyn Stage, params: Value, inputs: &[(&str, &Path)], files: &[(&str, &Path)], out: &Path) -> Result<(), StageError> {
    let mut p = stage.default_params();
    if let (Some(obj), Some(over)) = (p.as_object_mut(), params.as_object()) {
        for (k, v) in over {
            obj.insert(k.clone(), v.clone());
        }
    }
    let files: BTreeMap<String, PathBuf> = files.iter().map(|(k, v)| (k.to_string(), v.to_path_buf())).collect();
    // As the plan does before a run: `auto` resolved, the params checked.
    let p = stage.resolve_params(&p, &files).map_err(StageError::Params)?;
    std::fs::create_dir_all(out).unwrap();
    let scratch = out.with_extension("scratch");
    std::fs::create_dir_all(&scratch).unwrap();
    let inputs: BTreeMap<String, PathBuf> = inputs.iter().map(|(k, v)| (k.to_string(), v.to_path_buf())).collect();
    let progress = Progress::hidden();
    let ctx = StageContext {
        stage: stage.name(),
        out_dir: out,
        scratch_dir: &scratch,
        params: &p,
        inputs: &inputs,
        files: &files,
        progress: &progress,
        python: Some(env),
        log_file: None,
    };
    stage.run(&ctx)
}
