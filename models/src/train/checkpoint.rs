//! Checkpoints: written whole into a temporary directory and renamed, named by `latest` once
//! complete, pruned to `keep_checkpoints`; a resume refuses a checkpoint of another format,
//! schedule or dataset shape. Also the NaN/Inf guard's rollback to the last good snapshot.

use std::fs;
use std::path::{Path, PathBuf};

use d2rf_pipeline::atomic::{fresh_dir, replace_dir, write_atomic};
use serde::{Deserialize, Serialize};

use crate::error::{io_err, Error, Result};
use crate::optim::{Adam, Snapshot};

use super::trainer::Trainer;
use super::{CHECKPOINT_DIR, FORMAT_VERSION};

/// A checkpoint's `state.json`: where the run stands and what a resume must match.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct CheckpointState {
    format_version: u32,
    step: usize,
    adam_t: usize,
    lr_scale: f64,
    rollbacks: usize,
    /// The last good step's loss and PSNR (a run resumed at its end reports them).
    #[serde(default)]
    loss: Option<f32>,
    #[serde(default)]
    psnr: Option<f32>,
    seed: u64,
    config: serde_json::Value,
    frames: usize,
    width: usize,
    height: usize,
}

/// Where a run stands: its step, the guard's learning-rate scale and rollback count, and the last
/// good step's loss and PSNR (NaN before the first).
pub(super) struct RunState {
    pub(super) step: usize,
    pub(super) lr_scale: f64,
    pub(super) rollbacks: usize,
    pub(super) loss: f32,
    pub(super) psnr: f32,
}

impl RunState {
    /// The guard's answer to a non-finite loss, gradient or parameter: restore the last good
    /// snapshot and lower the learning rate.
    pub(super) fn roll_back(&mut self, adam: &mut Adam, snapshot: &Snapshot, lr_factor: f64) -> Result<()> {
        self.rollbacks += 1;
        adam.restore(snapshot)?;
        self.lr_scale *= lr_factor;
        Ok(())
    }
}

fn checkpoint_root(run_dir: &Path) -> PathBuf {
    run_dir.join(CHECKPOINT_DIR)
}

/// The newest complete checkpoint directory of a run, if any.
pub fn latest_checkpoint(run_dir: &Path) -> Result<Option<PathBuf>> {
    let latest = checkpoint_root(run_dir).join("latest");
    match fs::read_to_string(&latest) {
        Ok(name) => {
            let dir = checkpoint_root(run_dir).join(name.trim());
            Ok(dir.join("state.json").exists().then_some(dir))
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(Error::Io { path: latest, source: e }),
    }
}

/// Write the weights, the optimiser state and `state.json` of `st.step` and make it `latest`.
pub(super) fn save_checkpoint(run_dir: &Path, t: &Trainer, adam: &Adam, st: &RunState) -> Result<()> {
    let root = checkpoint_root(run_dir);
    fs::create_dir_all(&root).map_err(io_err(&root))?;
    let name = format!("step-{:08}", st.step);
    let tmp = root.join(format!(".tmp-{name}"));
    fresh_dir(&tmp)?;
    t.model.varmap.save(tmp.join("weights.safetensors"))?;
    candle_core::safetensors::save(&adam.state_tensors(), tmp.join("optimizer.safetensors"))?;
    let state = CheckpointState {
        format_version: FORMAT_VERSION,
        step: st.step,
        adam_t: adam.t,
        lr_scale: st.lr_scale,
        rollbacks: st.rollbacks,
        loss: st.loss.is_finite().then_some(st.loss),
        psnr: st.psnr.is_finite().then_some(st.psnr),
        seed: t.cfg.seed,
        config: t.cfg.schedule_identity(),
        frames: t.data.frames.len(),
        width: t.data.width,
        height: t.data.height,
    };
    write_atomic(&tmp.join("state.json"), &serde_json::to_vec_pretty(&state)?)?;
    replace_dir(&tmp, &root.join(&name))?;
    write_atomic(&root.join("latest"), name.as_bytes())?;
    // Prune old checkpoints, newest first kept.
    let mut all: Vec<String> = fs::read_dir(&root)
        .map_err(io_err(&root))?
        .filter_map(|e| e.ok().map(|e| e.file_name().to_string_lossy().into_owned()))
        .filter(|n| n.starts_with("step-"))
        .collect();
    all.sort();
    let keep = t.cfg.keep_checkpoints.max(1);
    if all.len() > keep {
        for old in &all[..all.len() - keep] {
            if *old != name {
                let _ = fs::remove_dir_all(root.join(old));
            }
        }
    }
    Ok(())
}

/// Load the checkpoint in `dir` into the trainer's model and `adam`, after checking it belongs
/// to this run.
pub(super) fn load_checkpoint(dir: &Path, t: &Trainer, adam: &mut Adam) -> Result<RunState> {
    let sp = dir.join("state.json");
    let state: CheckpointState = serde_json::from_slice(&fs::read(&sp).map_err(io_err(&sp))?)?;
    let incompatible = |reason: String| Error::IncompatibleCheckpoint { dir: dir.to_path_buf(), reason };
    if state.format_version != FORMAT_VERSION {
        return Err(incompatible(format!("format version {} (this build writes {FORMAT_VERSION})", state.format_version)));
    }
    if state.config != t.cfg.schedule_identity() {
        return Err(incompatible("the training config differs (start a new run directory or restore the config)".into()));
    }
    if (state.frames, state.width, state.height) != (t.data.frames.len(), t.data.width, t.data.height) {
        return Err(incompatible(format!("dataset shape differs ({} frames {}×{})", state.frames, state.width, state.height)));
    }
    let mut vm = t.model.varmap.clone();
    vm.load(dir.join("weights.safetensors"))?;
    let opt = candle_core::safetensors::load(dir.join("optimizer.safetensors"), &t.device)?;
    adam.load_state(opt, state.adam_t)?;
    Ok(RunState {
        step: state.step,
        lr_scale: state.lr_scale,
        rollbacks: state.rollbacks,
        loss: state.loss.unwrap_or(f32::NAN),
        psnr: state.psnr.unwrap_or(f32::NAN),
    })
}
