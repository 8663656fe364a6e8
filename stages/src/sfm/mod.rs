//! `sfm` stage: camera poses, first (unmasked) pass — or an import of given cameras.
//!
//! Writes the poses artifact ([`crate::common::pose_files`]). The SfM itself is the Python worker
//! (`worker.py`; pycolmap 4.2.1: first points tracked by optical flow (`tracks.py`), then SIFT on
//! CPU with sequential matching without loop detection; one shared camera, fixed seed, the
//! largest reconstruction, a retry ladder of other settings while a rung's reconstruction fails
//! its quality gate, and a clear error for a clip without parallax). [`Sfm`]
//! imports instead when the plan has the file `poses` (`--poses transforms.json|poses_bounds.npy`).
//! The `poses` stage runs the same pass again with moving regions masked ([`run_pass`]).

use d2rf_pipeline::{Stage, StageContext, StageError};
use serde_json::{json, Value};

use crate::common::cameras::{CameraFrame, Cameras};
use crate::common::params::{resolve_params, PlanFiles, StageParams};
use crate::common::pose_files::write_pose_files;
use crate::frames::FramesIndex;

mod import;
mod params;

pub use import::{import_nsff, match_cameras_to_frames, NsffImport};
pub use params::{LadderRung, SfmParams};

pub struct Sfm;

impl Stage for Sfm {
    fn name(&self) -> &'static str {
        "sfm"
    }
    fn version(&self) -> u32 {
        3
    }
    fn inputs(&self) -> &'static [&'static str] {
        &["frames"]
    }
    fn file_inputs(&self) -> &'static [&'static str] {
        &["poses"]
    }
    fn default_params(&self) -> Value {
        SfmParams::default().to_json()
    }
    fn resolve_params(&self, params: &Value, files: &PlanFiles) -> Result<Value, String> {
        resolve_params::<SfmParams>(self.name(), params, files)
    }
    fn python_workers(&self) -> &'static [&'static str] {
        &["sfm"]
    }
    fn about(&self) -> &'static str {
        "camera poses, first pass: pycolmap SfM of the frames (or an import of --poses FILE)"
    }
    fn run(&self, ctx: &StageContext) -> Result<(), StageError> {
        let p: SfmParams = ctx.params()?;
        let frames = FramesIndex::read(ctx.input("frames")?)?;
        if let Some(file) = ctx.file("poses") {
            return import::import_poses(ctx, file, &frames, &p);
        }
        run_pass(ctx, &frames, &p, false, json!({}))
    }
}

/// What an SfM pass of the sfm worker must return: the shared camera and the registered frames.
const SFM_RESULT: d2rf_pipeline::ResultSchema = d2rf_pipeline::ResultSchema {
    required: &[("camera", d2rf_pipeline::Kind::Object), ("frames", d2rf_pipeline::Kind::Array)],
};

/// Runs the SfM worker and writes the artifact.
pub(crate) fn run_pass(ctx: &StageContext, frames: &FramesIndex, p: &SfmParams, masked: bool, extra: Value) -> Result<(), StageError> {
    let t0 = std::time::Instant::now();
    let result = ctx.run_worker_expect("sfm", &p.worker_params(masked), &SFM_RESULT)?;
    let cams = cameras_from_worker(&result, frames)?;
    let mut summary = result.get("summary").cloned().unwrap_or_else(|| json!({}));
    summary["params"] = serde_json::to_value(p).expect("params serialise");
    crate::write_run_facts(ctx.out_dir, &json!({"time_s": t0.elapsed().as_secs_f64(), "worker": result.get("run")}))?;
    if let (Some(o), Some(e)) = (summary.as_object_mut(), extra.as_object()) {
        for (k, v) in e {
            o.insert(k.clone(), v.clone());
        }
    }
    write_pose_files(ctx.out_dir, &cams, &summary)
}

/// Builds [`Cameras`] from the worker's result, checking it against the frames.
pub fn cameras_from_worker(result: &Value, frames: &FramesIndex) -> Result<Cameras, StageError> {
    let bad = |m: String| StageError::Internal(format!("poses worker result: {m}"));
    let cam = result.get("camera").ok_or_else(|| bad("no camera".into()))?;
    let f = |k: &str| cam.get(k).and_then(Value::as_f64).ok_or_else(|| bad(format!("camera.{k} missing")));
    let (width, height) = (f("width")? as u32, f("height")? as u32);
    if (width, height) != (frames.width, frames.height) {
        return Err(bad(format!("camera is {width}x{height}, frames are {}x{}", frames.width, frames.height)));
    }
    let list = result.get("frames").and_then(Value::as_array).ok_or_else(|| bad("no frames".into()))?;
    let mut out = Vec::new();
    let mut bounds: Vec<Option<[f64; 2]>> = Vec::new();
    for fr in list {
        let c2w: [[f64; 4]; 4] = serde_json::from_value(fr.get("c2w").cloned().unwrap_or(Value::Null)).map_err(|e| bad(format!("c2w: {e}")))?;
        let file_path = fr.get("file_path").and_then(Value::as_str).ok_or_else(|| bad("file_path".into()))?.to_string();
        let time = fr.get("time").and_then(Value::as_f64).unwrap_or(0.0);
        bounds.push(fr.get("bounds").and_then(|b| serde_json::from_value::<[f64; 2]>(b.clone()).ok()));
        out.push(CameraFrame { file_path, c2w, time });
    }
    // A frame without usable points gets the median bounds of the others.
    let known: Vec<[f64; 2]> = bounds.iter().flatten().copied().collect();
    let fill = if known.is_empty() { None } else { Some([median(known.iter().map(|b| b[0]).collect()), median(known.iter().map(|b| b[1]).collect())]) };
    let bounds = fill.map(|fb| bounds.iter().map(|b| b.unwrap_or(fb)).collect());
    Ok(Cameras { width, height, fx: f("fx")?, fy: f("fy")?, cx: f("cx")?, cy: f("cy")?, k1: cam.get("k1").and_then(Value::as_f64), frames: out, bounds })
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

