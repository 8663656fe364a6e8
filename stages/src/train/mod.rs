//! train: the D²RF model of `d2rf-models`, trained on the frames with their poses and priors.
//!
//! Inputs: `frames` (images), `poses` (cameras; only the frames it lists are used), `depth`
//! (disparity), `flow` (forward/backward flow + consistency masks), `masks` (moving regions, for
//! hard-mining rays early on), `analyze` (the decisions, applied to the config: see
//! [`crate::analyze`]). Params: every field of `d2rf_models::TrainConfig` (the preset sets them
//! all; `--set train.iterations=…` overrides one) plus `device`.
//! Checkpoints go to the stage's scratch directory, so an interrupted run resumes.
//! Artifact: `model/` (`model.safetensors`, `model.json`), `train_log.jsonl`, `summary.json`
//! (`lens_source`: `analyze` for the analyze stage's estimate held, `given`, `fitted` or `none`).


use d2rf_models::{Dataset, Device, Frame, TrainConfig};
use d2rf_pipeline::{Stage, StageContext, StageError};
use serde_json::Value;

use crate::analyze::Decisions;
use crate::common::arrays::{read_gray, read_npy2, read_npy3, read_rgb, stem};
use crate::common::pose_files::PosesArtifact;
use crate::depth::DepthArtifact;
use crate::flow::FlowArtifact;
use crate::frames::FramesIndex;
use crate::masks::MasksArtifact;

pub struct Train;

/// The train stage's params: the model's config, flattened, plus the device.
pub fn default_params(preset: &str) -> Value {
    let cfg = TrainConfig::preset(preset).unwrap_or_default();
    let mut v = serde_json::to_value(cfg).expect("configs serialise");
    v["device"] = Value::String("cpu".into());
    v
}

/// The overrides a pipeline preset makes to the train stage: every field of that model preset.
pub fn preset_overrides(preset: &str) -> Vec<(String, Value)> {
    match default_params(preset) {
        Value::Object(m) => m.into_iter().filter(|(k, _)| k != "device").map(|(k, v)| (format!("train.{k}"), v)).collect(),
        _ => unreachable!("a config serialises to an object"),
    }
}

impl Stage for Train {
    fn name(&self) -> &'static str {
        "train"
    }
    fn version(&self) -> u32 {
        6
    }
    fn inputs(&self) -> &'static [&'static str] {
        &["frames", "poses", "depth", "flow", "masks", "analyze"]
    }
    fn default_params(&self) -> Value {
        default_params("fast")
    }
    fn resolve_params(&self, params: &Value, _files: &crate::common::params::PlanFiles) -> Result<Value, String> {
        config(params).map(|_| params.clone())
    }
    fn about(&self) -> &'static str {
        "D²RF training (candle): static/dynamic fields, sparse blur kernel, layered DoF rendering"
    }
    fn run(&self, ctx: &StageContext) -> Result<(), StageError> {
        let (mut cfg, device_name) = config(ctx.params).map_err(StageError::Params)?;
        let decisions = Decisions::read(ctx.input("analyze")?)?;
        let (dataset, positions) = load_dataset(ctx)?;
        let given_lens = cfg.kernel.lens.is_some();
        let applied = decisions.apply(&mut cfg, &positions);
        // Held from the analyze stage's estimate (not the user's `kernel.lens`, not fitted).
        let lens_estimated = !given_lens && cfg.kernel.lens.is_some();
        cfg.validate().map_err(|e| StageError::Params(format!("train with the analyze decisions: {e}")))?;
        let device = device(&device_name)?;
        // With `kernel.lens_fit`, the lens's own run counts too.
        ctx.progress.set_length(cfg.total_steps() as u64);
        let mut on_progress = |p: &d2rf_models::TrainProgress| {
            ctx.progress.set_position(p.step as u64);
            ctx.progress.set_message(format!("{} loss {:.4} psnr {:.2}", p.stage, p.loss, p.psnr));
        };
        // `D2RF_PROFILE=1`: where the steps' time went, in the manifest's run facts (`d2rf bench step`).
        let profiling = std::env::var_os("D2RF_PROFILE").is_some_and(|v| v == "1");
        d2rf_models::profile::enable(profiling);
        let summary = d2rf_models::train(&dataset, &cfg, ctx.scratch_dir, &device, &mut on_progress).map_err(|e| match e {
            // A config the model rejects once it knows the data (e.g. a `kernel.lens` focus list
            // for another frame count) is the user's parameter, not an internal failure.
            d2rf_models::Error::InvalidConfig(m) => StageError::Params(format!("train: {m}")),
            e => StageError::Internal(format!("training: {e}")),
        })?;
        if !summary.completed {
            return Err(StageError::Internal(format!("training stopped at step {} of {} (it resumes from its checkpoint on the next run)", summary.step, summary.iterations)));
        }
        d2rf_models::export(ctx.scratch_dir, &ctx.out_dir.join("model")).map_err(|e| StageError::Internal(format!("exporting the model: {e}")))?;
        let curve = copy_curve(ctx.scratch_dir, ctx.out_dir)?;
        let log = ctx.scratch_dir.join(d2rf_models::LOG_FILE);
        if log.exists() {
            // As an uninterrupted run logs it (no timings, no resumes): the artifact's content.
            let text = std::fs::read_to_string(&log).map_err(|e| StageError::io(format!("reading {}", log.display()), e))?;
            let out = ctx.out_dir.join("train_log.jsonl");
            std::fs::write(&out, d2rf_models::canonical_log(&text)).map_err(|e| StageError::io(format!("writing {}", out.display()), e))?;
        }
        let mut s = serde_json::to_value(&summary).expect("summaries serialise");
        s["frames"] = Value::from(dataset.frames.len());
        s["decisions"] = serde_json::to_value(&decisions.all).expect("decisions serialise");
        s["applied"] = serde_json::to_value(&applied).expect("strings serialise");
        s["lens_source"] = Value::from(if lens_estimated { "analyze" } else if given_lens { "given" } else if summary.lens.is_some() { "fitted" } else { "none" });
        s["device"] = Value::String(device_name);
        // How this build went (timings, resumes, memory) is not the model's content.
        let mut run = serde_json::Map::new();
        if let Some(m) = s.as_object_mut() {
            m.remove("model_dir");
            for k in ["seconds", "seconds_per_step", "lens_fit_seconds", "steps_run", "resumed_from"] {
                if let Some(v) = m.remove(k) {
                    run.insert(k.into(), v);
                }
            }
        }
        run.insert("curve".into(), Value::Array(curve));
        run.insert("peak_rss_mib".into(), peak_rss_mib().map_or(Value::Null, Value::from));
        run.insert("threads".into(), Value::from(rayon::current_num_threads()));
        if profiling {
            run.insert("profile".into(), serde_json::to_value(d2rf_models::profile::take()).expect("profiles serialise"));
            d2rf_models::profile::enable(false);
        }
        crate::write_run_facts(ctx.out_dir, &Value::Object(run))?;
        std::fs::write(ctx.out_dir.join("summary.json"), serde_json::to_vec_pretty(&s).expect("JSON")).map_err(|e| StageError::io("writing summary.json", e))?;
        Ok(())
    }
}

/// `curve_every`'s models along the way (`d2rf bench tradeoff`) copied from the run's scratch
/// into the artifact as `curve/step-NNNNNN/model/` (copied: the scratch keeps them until the
/// artifact is published, for a build killed before that). Returns each point's step and training
/// seconds, a timing for the run facts: the artifact's content is the models alone.
fn copy_curve(scratch: &std::path::Path, out: &std::path::Path) -> Result<Vec<Value>, StageError> {
    let from = scratch.join(d2rf_models::CURVE_DIR);
    let Ok(entries) = std::fs::read_dir(&from) else { return Ok(vec![]) };
    let mut points = Vec::new();
    for e in entries.filter_map(Result::ok) {
        let point = e.path().join(d2rf_models::CURVE_POINT);
        let Some(p) = std::fs::read(&point).ok().and_then(|b| serde_json::from_slice::<Value>(&b).ok()) else { continue };
        let to = out.join(d2rf_models::CURVE_DIR).join(e.file_name()).join(d2rf_models::MODEL_DIR);
        d2rf_pipeline::atomic::copy_tree(&e.path().join(d2rf_models::MODEL_DIR), &to).map_err(|e| StageError::io(format!("{} {}", e.action, e.path.display()), e.reason))?;
        points.push(p);
    }
    points.sort_by_key(|p| p["step"].as_u64());
    Ok(points)
}

/// The train params: the model's config (checked) and the device's name.
fn config(params: &Value) -> Result<(TrainConfig, String), String> {
    let mut params = params.clone();
    let device = params.as_object_mut().and_then(|m| m.remove("device")).and_then(|d| d.as_str().map(str::to_string)).unwrap_or_else(|| "cpu".into());
    let cfg: TrainConfig = d2rf_pipeline::stage::parse_params("train", &params)?;
    cfg.validate().map_err(|e| format!("train: {e}"))?;
    Ok((cfg, device))
}

/// The process's peak resident memory (Linux `VmHWM`), in MiB.
fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let kib: f64 = status.lines().find_map(|l| l.strip_prefix("VmHWM:"))?.trim().trim_end_matches("kB").trim().parse().ok()?;
    Some(kib / 1024.0)
}

/// `cpu`, or `cuda` / `cuda:N` in a build with the `cuda` feature.
pub fn device(name: &str) -> Result<Device, StageError> {
    d2rf_models::select_device(name).map_err(|e| StageError::Params(format!("device {name}: {e} (cuda needs a build with --features cuda)")))
}

/// Builds the model's dataset from the artifacts: the frames `poses` lists, in order, with the
/// priors whose neighbours survived (a flow to a dropped frame is dropped too); and each
/// training frame's position in the frames index.
pub fn load_dataset(ctx: &StageContext) -> Result<(Dataset, Vec<usize>), StageError> {
    let frames_dir = ctx.input("frames")?;
    let index = FramesIndex::read(frames_dir)?;
    let poses = PosesArtifact(ctx.input("poses")?);
    let cams = poses.cameras().map_err(|e| StageError::input(&e.path, &e.message))?;
    let (w, h) = (index.width as usize, index.height as usize);
    let cams = if (cams.width as usize, cams.height as usize) != (w, h) {
        cams.rescaled(w as u32, h as u32).map_err(|m| StageError::input(poses.transforms(), m))?
    } else {
        cams
    };
    let frame_pos: std::collections::HashMap<String, usize> = index.frames.iter().enumerate().map(|(i, f)| (stem(&f.file), i)).collect();
    let mut chosen = Vec::new();
    for c in &cams.frames {
        let s = stem(&c.file_path);
        let i = *frame_pos.get(&s).ok_or_else(|| StageError::input(poses.transforms(), format!("camera {} has no frame {s} in the frames artifact", c.file_path)))?;
        chosen.push((i, c));
    }
    if chosen.len() < 2 {
        return Err(StageError::Input { message: format!("train: only {} posed frame(s); at least 2 are needed", chosen.len()), file: None });
    }
    let (depth, flow, masks) = (DepthArtifact(ctx.input("depth")?), FlowArtifact(ctx.input("flow")?), MasksArtifact(ctx.input("masks")?));
    let n_frames = chosen.len();
    let mut frames = Vec::with_capacity(n_frames);
    for (k, (i, cam)) in chosen.iter().enumerate() {
        let name = stem(&index.frames[*i].file);
        let (fw, fh, rgb) = read_rgb(&frames_dir.join(&index.frames[*i].file))?;
        if (fw, fh) != (w, h) {
            return Err(StageError::input(frames_dir.join(&index.frames[*i].file), format!("size {fw}×{fh}, expected {w}×{h}")));
        }
        let c2w = cam.c2w.map(|r| r.map(|v| v as f32));
        let next_is_neighbour = chosen.get(k + 1).is_some_and(|(j, _)| *j == i + 1);
        let prev_is_neighbour = k > 0 && chosen[k - 1].0 + 1 == *i;
        let opt = |p: std::path::PathBuf| p.exists().then_some(p);
        let flow_fwd = match opt(flow.fwd(&name)).filter(|_| next_is_neighbour) {
            Some(p) => Some(read_npy3(&p, w, h)?),
            None => None,
        };
        let flow_bwd = match opt(flow.bwd(&name)).filter(|_| prev_is_neighbour) {
            Some(p) => Some(read_npy3(&p, w, h)?),
            None => None,
        };
        let flow_fwd_mask = match opt(flow.fwd_mask(&name)).filter(|_| flow_fwd.is_some()) {
            Some(p) => Some(read_gray(&p)?),
            None => None,
        };
        let flow_bwd_mask = match opt(flow.bwd_mask(&name)).filter(|_| flow_bwd.is_some()) {
            Some(p) => Some(read_gray(&p)?),
            None => None,
        };
        let disparity = match opt(depth.disparity(&name)) {
            Some(p) => Some(read_npy2(&p, w, h)?),
            None => None,
        };
        let motion_mask = match opt(masks.mask(&name)) {
            Some(p) => Some(read_gray(&p)?.into_iter().map(|v| v > 0.5).collect()),
            None => None,
        };
        let near_far = cams.bounds.as_ref().and_then(|b| b.get(k)).map(|b| [b[0] as f32, b[1] as f32]);
        let time = if n_frames > 1 { k as f32 / (n_frames - 1) as f32 } else { 0.0 };
        let time = if cam.time.is_finite() { cam.time as f32 } else { time };
        frames.push(Frame { rgb, c2w, time, disparity, flow_fwd, flow_bwd, flow_fwd_mask, flow_bwd_mask, motion_mask, near_far });
        ctx.progress.set_message(format!("loading {}/{}", k + 1, n_frames));
    }
    let (near, far) = match &cams.bounds {
        Some(b) if !b.is_empty() => (
            b.iter().map(|x| x[0]).fold(f64::INFINITY, f64::min) as f32,
            b.iter().map(|x| x[1]).fold(0.0, f64::max) as f32,
        ),
        _ => return Err(StageError::input(poses.transforms(), "no scene bounds (poses_bounds.npy) for the cameras")),
    };
    let ds = Dataset::new(w, h, cams.fx as f32, cams.fy as f32, cams.cx as f32, cams.cy as f32, near, far, frames);
    ds.validate().map_err(|e| StageError::Internal(format!("train: {e}")))?;
    Ok((ds, chosen.iter().map(|(i, _)| *i).collect()))
}
