//! The final model: `model.safetensors` and `model.json` (see `TrainedModel::load`), written
//! into a temporary directory and renamed into place, and copied elsewhere by `export`.

use std::fs;
use std::path::{Path, PathBuf};

use d2rf_pipeline::atomic::{fresh_dir, replace_dir, write_atomic};
use serde::{Deserialize, Serialize};

use crate::camera::{Camera, Intrinsics, SceneNormalization};
use crate::config::TrainConfig;
use crate::error::{io_err, Result};

use super::trainer::Trainer;
use super::{CURVE_POINT, FORMAT_VERSION, MODEL_DIR, MODEL_META, MODEL_WEIGHTS};

/// What the model directory's `model.json` holds.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ModelMeta {
    pub format_version: u32,
    pub config: TrainConfig,
    pub normalization: SceneNormalization,
    pub width: usize,
    pub height: usize,
    /// The training cameras' shared intrinsics (`fx`, `fy`, `cx`, `cy` at the top level).
    #[serde(flatten)]
    pub intrinsics: Intrinsics,
    /// Training cameras in the user's world frame and their times in [0, 1].
    pub cameras: Vec<Camera>,
    pub times: Vec<f32>,
    pub step: usize,
}

/// Write the trained model of `t` at `step` to `run_dir/model/`.
pub(super) fn write_model(run_dir: &Path, t: &Trainer, step: usize) -> Result<PathBuf> {
    write_model_to(&run_dir.join(MODEL_DIR), t, step)
}

/// One point of the training curve (`curve_every`): the model at `step` of the fields' run in
/// `run_dir/curve/step-NNNNNN/model/`, and the seconds that run had trained in `point.json`.
pub(super) fn write_curve_point(run_dir: &Path, t: &Trainer, step: usize, seconds: f64) -> Result<()> {
    let dir = super::curve_point_dir(run_dir, step);
    write_model_to(&dir.join(MODEL_DIR), t, step)?;
    write_atomic(&dir.join(CURVE_POINT), &serde_json::to_vec_pretty(&serde_json::json!({"step": step, "seconds": seconds}))?)?;
    Ok(())
}

fn write_model_to(dir: &Path, t: &Trainer, step: usize) -> Result<PathBuf> {
    let dir = dir.to_path_buf();
    let tmp = dir.with_file_name(".tmp-model");
    fresh_dir(&tmp)?;
    t.model.varmap.save(tmp.join(MODEL_WEIGHTS))?;
    let d = t.data;
    let meta = ModelMeta {
        format_version: FORMAT_VERSION,
        config: t.cfg.clone(),
        normalization: t.norm.clone(),
        width: d.width,
        height: d.height,
        intrinsics: d.intrinsics,
        cameras: d.frames.iter().map(|f| Camera::new(d.width, d.height, d.intrinsics, f.c2w)).collect(),
        times: d.frames.iter().map(|f| f.time).collect(),
        step,
    };
    write_atomic(&tmp.join(MODEL_META), &serde_json::to_vec_pretty(&meta)?)?;
    replace_dir(&tmp, &dir)?;
    Ok(dir)
}

/// Copy the final model of `run_dir` (`model.safetensors`, `model.json`) into `out_dir`.
pub fn export(run_dir: &Path, out_dir: &Path) -> Result<()> {
    let src = run_dir.join(MODEL_DIR);
    fs::create_dir_all(out_dir).map_err(io_err(out_dir))?;
    for f in [MODEL_WEIGHTS, MODEL_META] {
        let from = src.join(f);
        let to = out_dir.join(f);
        let tmp = out_dir.join(format!(".{f}.tmp"));
        fs::copy(&from, &tmp).map_err(io_err(&from))?;
        fs::rename(&tmp, &to).map_err(io_err(&to))?;
    }
    Ok(())
}
