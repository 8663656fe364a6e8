//! Training D²RF: the loop, its schedule, the NaN/Inf guard and the summary of a run.
//!
//! The parts, in the order a step meets them: [`batch`] samples the rays, [`losses`] renders
//! them (through [`renders`] once the blur kernel is on) and sums the loss terms, the loop here
//! steps Adam or rolls back, [`log`] records the step, [`checkpoint`] persists the run and
//! [`export`] writes the final model. [`lens_fit`] runs the thin lens's own fit first when
//! `kernel.lens_fit` asks for one; [`trainer`] holds the model and the prepared frames.
//!
//! Layout of `run_dir`:
//! ```text
//! run_dir/checkpoints/step-00000250/{weights.safetensors, optimizer.safetensors, state.json}
//! run_dir/checkpoints/latest          name of the newest complete checkpoint
//! run_dir/train_log.jsonl             one JSON object per line (steps and events)
//! run_dir/model/{model.safetensors, model.json}   the final model (see `TrainedModel::load`)
//! run_dir/lens-fit/                   the lens fit's own run, laid out the same way
//! ```
//! Determinism: every random number of step `i` comes from an RNG seeded by (seed, i), so a run
//! resumed from a checkpoint draws the same batches, jitter and noise as an uninterrupted one.

mod batch;
mod checkpoint;
mod export;
mod lens_fit;
mod log;
mod losses;
mod renders;
mod trainer;

use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::backprop::GradStore;
use candle_core::Device;
use rayon::prelude::*;
use rand::rngs::StdRng;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};

use crate::config::TrainConfig;
use crate::data::Dataset;
use crate::error::{io_err, Error, Result};
use crate::kernel::FixedLens;
use crate::loss::psnr;
use crate::optim::Adam;
use crate::profile;

pub use checkpoint::latest_checkpoint;
pub use export::{export, ModelMeta};
pub use log::canonical_log;
pub use trainer::scene_normalization;

use checkpoint::{load_checkpoint, save_checkpoint, RunState};
use losses::Terms;
use trainer::Trainer;

pub const LOG_FILE: &str = "train_log.jsonl";
pub const CHECKPOINT_DIR: &str = "checkpoints";
pub const MODEL_DIR: &str = "model";
/// `curve_every`'s models, one folder per step (`step-000500/model/`, `point.json`).
pub const CURVE_DIR: &str = "curve";
pub const CURVE_POINT: &str = "point.json";

/// The folder of the curve point at `step` under `dir` (a run directory or a train artifact).
pub fn curve_point_dir(dir: &Path, step: usize) -> PathBuf {
    dir.join(CURVE_DIR).join(format!("step-{step:06}"))
}
/// Where `kernel.lens_fit`'s own run lives inside a run directory.
pub const LENS_FIT_DIR: &str = "lens-fit";
pub const MODEL_WEIGHTS: &str = "model.safetensors";
pub const MODEL_META: &str = "model.json";
/// Bumped when the checkpoint or model format changes.
pub const FORMAT_VERSION: u32 = 2;


/// Reported to the caller's callback every `log_every` steps.
#[derive(Debug, Clone, Serialize)]
pub struct TrainProgress {
    pub step: usize,
    pub iterations: usize,
    pub loss: f32,
    /// PSNR of the (blurred, kernel-rendered once the kernel is on) training reconstruction.
    pub psnr: f32,
    pub lr: f64,
    pub stage: &'static str,
    pub elapsed_s: f64,
}

/// What a `train` call did.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainSummary {
    /// Step reached (== iterations when complete). With a lens fit (`kernel.lens_fit`), steps
    /// and iterations count both runs: the fit's steps first, then the fields' run's.
    pub step: usize,
    pub iterations: usize,
    pub completed: bool,
    /// Step the run resumed from, if a checkpoint was found (counted as `step`).
    pub resumed_from: Option<usize>,
    pub steps_run: usize,
    pub seconds: f64,
    pub seconds_per_step: f64,
    pub final_loss: f32,
    pub final_psnr: f32,
    /// Non-finite losses/gradients caught by the guard (in this call).
    pub nonfinite_events: usize,
    /// Where the final model was written (when completed).
    pub model_dir: Option<PathBuf>,
    /// The thin lens the run learned (None for other kernels and a lens held fixed).
    pub lens: Option<FixedLens>,
    /// Seconds of the lens's own run (`kernel.lens_fit`; included in `seconds`), 0 without one.
    pub lens_fit_seconds: f64,
}


/// Train D²RF on `dataset` in `run_dir` (resuming from its newest checkpoint) and write the
/// final model to `run_dir/model/`; `on_progress` is called every `cfg.log_every` steps. With
/// `kernel.lens_fit`, the thin lens is first fitted by a run of its own and then held fixed
/// while the fields are trained; progress and `stop_after` count the steps of both runs.
pub fn train(dataset: &Dataset, cfg: &TrainConfig, run_dir: &Path, device: &Device, on_progress: &mut dyn FnMut(&TrainProgress)) -> Result<TrainSummary> {
    cfg.validate()?;
    dataset.validate()?;
    match cfg.lens_fit_run() {
        Some(fit_cfg) => lens_fit::train_with_lens_fit(dataset, cfg, fit_cfg, run_dir, device, on_progress),
        None => train_run(dataset, cfg, run_dir, device, on_progress),
    }
}

/// One training run of `cfg` (the whole of `train` without `kernel.lens_fit`).
fn train_run(dataset: &Dataset, cfg: &TrainConfig, run_dir: &Path, device: &Device, on_progress: &mut dyn FnMut(&TrainProgress)) -> Result<TrainSummary> {
    std::fs::create_dir_all(run_dir).map_err(io_err(run_dir))?;
    let trainer = Trainer::new(dataset, cfg, device)?;
    let mut adam = Adam::new(trainer.model.named_vars())?;
    let mut st = RunState { step: 0, lr_scale: 1.0, rollbacks: 0, loss: f32::NAN, psnr: f32::NAN };
    let mut resumed_from = None;
    if let Some(dir) = latest_checkpoint(run_dir)? {
        st = load_checkpoint(&dir, &trainer, &mut adam)?;
        resumed_from = Some(st.step);
    }
    let mut log = log::Log::open(&run_dir.join(LOG_FILE))?;
    if let Some(s) = resumed_from {
        log.write(serde_json::json!({"event": "resume", "step": s}));
    } else {
        log.write(serde_json::json!({"event": "start", "config": cfg}));
    }
    let start = Instant::now();
    let mut curve_time = std::time::Duration::ZERO;
    let first_step = st.step;
    let mut snapshot = adam.snapshot()?;
    let mut events = 0usize;
    let stop = cfg.stop_after.unwrap_or(usize::MAX).min(cfg.iterations);
    while st.step < stop {
        let step = st.step;
        let t_step = Instant::now();
        let sg = step_gradients(&trainer, &adam, step)?;
        let loss_v = sg.loss;
        let grads = sg.grads;
        let lr = cfg.lr_at(step) * st.lr_scale;
        match grads {
            Ok((mut g, norm)) => {
                let scale = if cfg.grad_clip > 0.0 && norm > cfg.grad_clip { cfg.grad_clip / norm } else { 1.0 };
                trainer.hold_lens_scale(&mut g, step);
                profile::time("adam", || adam.step(&g, lr, scale / cfg.shards as f64))?;
                st.loss = loss_v;
                st.psnr = psnr(sg.mse);
            }
            Err(what) => {
                events += 1;
                st.roll_back(&mut adam, &snapshot, cfg.rollback_lr_factor)?;
                log.nonfinite(step, &what, "skipped step, rolled back to last good snapshot, lowered lr", &st);
                if st.rollbacks > cfg.max_rollbacks {
                    return Err(Error::Diverged(format!("{} non-finite steps (last at step {step}: {what})", st.rollbacks)));
                }
            }
        }
        profile::since("step", t_step);
        profile::end_step();
        st.step += 1;
        // Only finite parameters become the rollback target (an update can overflow them even
        // when the loss and gradient it came from were finite).
        if every(st.step, cfg.snapshot_every) && st.loss.is_finite() && adam.params_finite()? {
            snapshot = adam.snapshot()?;
        }
        if every(st.step, cfg.log_every) || st.step == stop {
            let progress = TrainProgress {
                step: st.step,
                iterations: cfg.iterations,
                loss: st.loss,
                psnr: st.psnr,
                lr,
                stage: stage_name(cfg, step),
                elapsed_s: start.elapsed().as_secs_f64(),
            };
            log.step(&progress, &sg.terms, trainer.learned_lens()?.map(|l| l.coc_px));
            on_progress(&progress);
        }
        if cfg.curve_every > 0 && every(st.step, cfg.curve_every) && st.step < cfg.iterations && st.loss.is_finite() {
            // Its own time is not the training's.
            let t = Instant::now();
            export::write_curve_point(run_dir, &trainer, st.step, (start.elapsed() - curve_time).as_secs_f64())?;
            curve_time += t.elapsed();
        }
        if every(st.step, cfg.checkpoint_every) || st.step == stop {
            // Never persist non-finite weights: roll back first.
            if !adam.params_finite()? {
                events += 1;
                st.roll_back(&mut adam, &snapshot, cfg.rollback_lr_factor)?;
                log.nonfinite(st.step, "parameters before checkpoint", "rolled back to last good snapshot, lowered lr", &st);
            }
            save_checkpoint(run_dir, &trainer, &adam, &st)?;
        }
    }
    let completed = st.step >= cfg.iterations;
    let model_dir = if completed { Some(export::write_model(run_dir, &trainer, st.step)?) } else { None };
    let lens = trainer.learned_lens()?;
    let steps_run = st.step - first_step;
    let seconds = start.elapsed().as_secs_f64();
    log.write(serde_json::json!({"event": if completed { "done" } else { "stopped" }, "step": st.step, "seconds": seconds, "lens": lens}));
    Ok(TrainSummary {
        step: st.step,
        iterations: cfg.iterations,
        completed,
        resumed_from,
        steps_run,
        seconds,
        seconds_per_step: if steps_run > 0 { seconds / steps_run as f64 } else { 0.0 },
        final_loss: st.loss,
        final_psnr: st.psnr,
        nonfinite_events: events,
        model_dir,
        lens,
        lens_fit_seconds: 0.0,
    })
}

/// One step's mean loss over its `cfg.shards` batches and the sum of their gradients (with the
/// norm of their mean), or what was not finite.
struct StepGradients {
    loss: f32,
    mse: f32,
    terms: Terms,
    grads: std::result::Result<(GradStore, f64), String>,
}

/// The shards of `step` side by side on the thread pool (one shard: on this thread), each its own
/// batch, loss and backward pass; then their gradients summed in shard order.
fn step_gradients(trainer: &Trainer, adam: &Adam, step: usize) -> Result<StepGradients> {
    let cfg = trainer.cfg;
    let shard = |s: usize| -> Result<(f32, f32, Terms, Option<GradStore>)> {
        let mut rng = shard_rng(cfg.seed, step, s);
        let batch = profile::time("sampling", || trainer.sample_batch(step, s, &mut rng));
        let l = profile::time("forward", || trainer.losses(&batch, step, &mut rng))?;
        let v = if cfg.poison_steps.contains(&step) { f32::NAN } else { l.total.to_scalar::<f32>()? };
        let g = if v.is_finite() { Some(profile::time("backward", || crate::grid::backward(&l.total))?) } else { None };
        Ok((v, l.mse.to_scalar::<f32>()?, l.terms, g))
    };
    let parts = if cfg.shards == 1 { vec![shard(0)?] } else { (0..cfg.shards).into_par_iter().map(shard).collect::<Result<Vec<_>>>()? };
    let n = parts.len() as f32;
    let loss = parts.iter().map(|p| p.0).sum::<f32>() / n;
    let mse = parts.iter().map(|p| p.1).sum::<f32>() / n;
    let mut terms = parts[0].2.clone();
    for (i, (_, t)) in terms.iter_mut().enumerate() {
        for p in &parts[1..] {
            *t = (&*t + &p.2[i].1)?;
        }
        *t = (&*t / n as f64)?;
    }
    let merge = std::time::Instant::now();
    let mut stores = parts.into_iter().map(|p| p.3);
    let grads = match stores.next().flatten() {
        None => Err(format!("loss {loss}")),
        Some(mut sum) => {
            for g in stores {
                let Some(g) = g else { return Ok(StepGradients { loss, mse, terms, grads: Err(format!("loss {loss}")) }) };
                adam.accumulate(&mut sum, &g)?;
            }
            let norm = adam.grad_norm(&sum)? / n as f64;
            profile::since("gradient sum and norm", merge);
            if norm.is_finite() { Ok((sum, norm)) } else { Err(format!("gradient norm {norm}")) }
        }
    };
    Ok(StepGradients { loss, mse, terms, grads })
}

/// The RNG of shard `shard` of `step` (shard 0: the step's own stream).
fn shard_rng(seed: u64, step: usize, shard: usize) -> StdRng {
    step_rng(seed ^ (shard as u64).wrapping_mul(0xD1B5_4A32_D192_ED03), step)
}

/// The RNG of `step`: splitmix64 of (seed, step), an independent stream per step.
fn step_rng(seed: u64, step: usize) -> StdRng {
    let mut z = seed ^ (step as u64).wrapping_add(1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    StdRng::seed_from_u64(z ^ (z >> 31))
}

/// The schedule's stage at `step`, for the log and the progress.
fn stage_name(cfg: &TrainConfig, step: usize) -> &'static str {
    if step < cfg.kernel_start() {
        "warmup"
    } else if step < 2 * cfg.decay_iter {
        "kernel"
    } else {
        "late"
    }
}

/// `step` is a multiple of `n` (n = 0 counts as 1).
#[allow(unknown_lints, clippy::manual_is_multiple_of)] // is_multiple_of needs Rust 1.87; MSRV is 1.85
fn every(step: usize, n: usize) -> bool {
    step % n.max(1) == 0
}


/// Gradient norm of every trainable variable after one loss evaluation at `step` (no update).
/// For tests and diagnostics: a variable at 0 is disconnected from the loss.
#[doc(hidden)]
pub fn gradient_norms(dataset: &Dataset, cfg: &TrainConfig, step: usize, device: &Device) -> Result<Vec<(String, f64)>> {
    cfg.validate()?;
    dataset.validate()?;
    let trainer = Trainer::new(dataset, cfg, device)?;
    let grads = match step_gradients(&trainer, &Adam::new(trainer.model.named_vars())?, step)?.grads {
        Ok((g, _)) => g,
        Err(what) => return Err(Error::Diverged(what)),
    };
    let mut out = Vec::new();
    for (name, var) in trainer.model.named_vars() {
        let n = match grads.get(var.as_tensor()) {
            Some(g) => (g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64).sqrt(),
            None => 0.0,
        };
        out.push((name, n));
    }
    Ok(out)
}
