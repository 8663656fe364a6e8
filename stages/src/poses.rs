//! Camera poses: the `sfm` stage (first, unmasked pass — or an import of given cameras) and the
//! `poses` stage (a second pass with moving regions masked, only when enough of the scene moves).
//!
//! Both write the same artifact: `transforms.json` (nerfstudio, camera-to-world, OpenGL axes, in
//! the world frame of the reconstruction or of the imported file — nothing is normalised here),
//! `poses_bounds.npy` (LLFF N×17, bounds = 5th/95th percentiles of the camera-space depths of the
//! points each frame sees, as NSFF), `points.ply` and `summary.json` (registered fraction, `dropped`
//! frames, mean reprojection error, focal, time, every attempt of the retry ladder). Frames COLMAP
//! could not register are left out of transforms.json: **downstream stages use only the frames
//! transforms.json lists**.
//!
//! The SfM itself is the Python worker `poses` (pycolmap 4.2.1: SIFT on CPU, sequential matching
//! without loop detection, one shared camera, fixed seed, the largest reconstruction, a retry
//! ladder of other settings while registration is below `min_registered`, and a clear error for a
//! clip without parallax). [`Sfm`] imports instead when the plan has the file `poses`
//! (`--poses transforms.json|poses_bounds.npy`).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use d2rf_pipeline::{PythonEnv, Stage, StageContext, StageError};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

use crate::cameras::{CameraFrame, Cameras};

/// The files of a poses artifact.
pub const POSE_FILES: &[&str] = &["transforms.json", "poses_bounds.npy", "points.ply", "summary.json"];

pub struct Sfm;
pub struct Poses;

/// One rung of the retry ladder: overrides of the base settings (unset = base).
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct LadderRung {
    #[serde(skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    /// `sequential` or `exhaustive`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub matching: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub overlap: Option<u32>,
    /// `incremental` or `global` (GLOMAP, pycolmap's global_mapping).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mapper: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_num_features: Option<u32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub peak_threshold: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub feature_min_size: Option<u32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub init_min_tri_angle: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub init_min_num_inliers: Option<u32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub abs_pose_min_num_inliers: Option<u32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub abs_pose_min_inlier_ratio: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub min_num_matches: Option<u32>,
    /// Map every k-th frame first, then register the rest (0/1: off).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub subsample_init: Option<u32>,
    /// Added to `seed` for this rung.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub seed_offset: Option<u64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub filter_min_tri_angle: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub min_model_size: Option<u32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub focal_factor: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub refine_focal: Option<bool>,
}

/// Params of the `sfm` stage (and of the masked pass of `poses`, which reuses them).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct SfmParams {
    /// Shared camera model: SIMPLE_RADIAL (default), PINHOLE or SIMPLE_PINHOLE.
    pub camera_model: String,
    /// Known intrinsics `[fx, fy, cx, cy]` at the frames' resolution: a fixed PINHOLE camera.
    pub intrinsics: Option<[f64; 4]>,
    /// Initial focal as a factor of the longer image side (0.9 ≈ 58° horizontal field of view).
    pub focal_factor: f64,
    /// Refine the focal in bundle adjustment in the first rung (false: keep `focal_factor`'s focal
    /// there; the later, relaxed rungs refine it). Sideways pans leave the focal weakly determined.
    pub refine_focal: bool,
    pub seed: u64,
    /// Sequential matching window (frames).
    pub overlap: u32,
    pub max_num_features: u32,
    /// SIFT peak threshold (lower: more features on blurred frames).
    pub peak_threshold: f64,
    /// Frames are upsampled by an integer factor for SIFT until the longer side reaches this.
    pub feature_min_size: u32,
    /// A rung succeeds when at least this fraction of the frames registers; below it after the last
    /// rung, the stage fails.
    pub min_registered: f64,
    /// Camera path extent / median scene depth below which a reconstruction counts as degenerate
    /// (rotation-only or static camera).
    pub min_baseline_ratio: f64,
    /// Growth of the moving-region masks (pixels) before features are dropped there.
    pub mask_dilate: u32,
    /// Threads of pycolmap (-1: all).
    pub num_threads: i32,
    /// Time limit of one mapping run (None: none).
    pub max_runtime_s: Option<f64>,
    /// The retry ladder (empty: the built-in one, see poses.py DEFAULT_LADDER).
    pub ladder: Vec<LadderRung>,
    /// With `--poses`: triangulate points from the given cameras (for points.ply and the depth bounds
    /// a transforms.json lacks).
    pub triangulate_imported: bool,
}

impl Default for SfmParams {
    fn default() -> Self {
        SfmParams {
            camera_model: "SIMPLE_RADIAL".into(),
            intrinsics: None,
            focal_factor: 0.9,
            refine_focal: false,
            seed: 0,
            overlap: 15,
            max_num_features: 8192,
            peak_threshold: 0.001,
            feature_min_size: 320,
            min_registered: 0.9,
            min_baseline_ratio: 0.01,
            mask_dilate: 2,
            num_threads: -1,
            max_runtime_s: None,
            ladder: Vec::new(),
            triangulate_imported: true,
        }
    }
}

impl SfmParams {
    fn check(&self) -> Result<(), StageError> {
        let bad = |m: String| Err(StageError::Params(format!("sfm: {m}")));
        if !matches!(self.camera_model.as_str(), "SIMPLE_RADIAL" | "PINHOLE" | "SIMPLE_PINHOLE") {
            return bad(format!("camera_model {} (SIMPLE_RADIAL, PINHOLE or SIMPLE_PINHOLE)", self.camera_model));
        }
        if !(self.min_registered > 0.0 && self.min_registered <= 1.0) {
            return bad(format!("min_registered {} must be in (0, 1]", self.min_registered));
        }
        if !(self.focal_factor.is_finite() && self.focal_factor > 0.05 && self.focal_factor < 20.0) {
            return bad(format!("focal_factor {} must be in (0.05, 20)", self.focal_factor));
        }
        if let Some(i) = self.intrinsics {
            if i.iter().any(|v| !(v.is_finite() && *v > 0.0)) {
                return bad(format!("intrinsics {i:?} must be positive numbers [fx, fy, cx, cy]"));
            }
        }
        for r in &self.ladder {
            if let Some(m) = &r.matching {
                if m != "sequential" && m != "exhaustive" {
                    return bad(format!("ladder matching {m} (sequential or exhaustive)"));
                }
            }
            if let Some(m) = &r.mapper {
                if m != "incremental" && m != "global" {
                    return bad(format!("ladder mapper {m} (incremental or global)"));
                }
            }
        }
        Ok(())
    }

    /// The worker's params (mode sfm).
    fn worker_params(&self, use_masks: bool) -> Value {
        let mut v = serde_json::to_value(self).expect("params serialise");
        v["mode"] = json!("sfm");
        v["use_masks"] = json!(use_masks);
        if self.ladder.is_empty() {
            v.as_object_mut().expect("object").remove("ladder");
        }
        if self.intrinsics.is_some() {
            v["camera_model"] = json!("PINHOLE");
        }
        v
    }
}

/// Params of the `poses` stage.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct PosesParams {
    /// The masked second pass runs only when the masks' `moving_fraction` is at least this; else the
    /// sfm result is reused.
    pub min_moving_fraction: f64,
    /// When the masked pass fails, keep the unmasked result (noted in the summary) instead of failing.
    pub fall_back_to_unmasked: bool,
}

impl Default for PosesParams {
    fn default() -> Self {
        PosesParams { min_moving_fraction: 0.02, fall_back_to_unmasked: true }
    }
}

/// The frames artifact's `frames.json`, as far as poses need it.
#[derive(Debug, Clone, Deserialize)]
pub struct FramesMeta {
    pub width: u32,
    pub height: u32,
    pub frames: Vec<FrameEntry>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct FrameEntry {
    pub file: String,
    #[serde(default)]
    pub time: Option<f64>,
}

impl FramesMeta {
    /// Reads `dir/frames.json`.
    pub fn read(dir: &Path) -> Result<FramesMeta, StageError> {
        let path = dir.join("frames.json");
        let text = std::fs::read_to_string(&path).map_err(|e| StageError::io(format!("reading {}", path.display()), e))?;
        let mut m: FramesMeta =
            serde_json::from_str(&text).map_err(|e| StageError::Internal(format!("{}: not a frames.json: {e}", path.display())))?;
        let n = m.frames.len();
        for (i, f) in m.frames.iter_mut().enumerate() {
            f.time.get_or_insert(crate::cameras::default_time(i, n));
        }
        Ok(m)
    }
}

impl Stage for Sfm {
    fn name(&self) -> &'static str {
        "sfm"
    }
    fn version(&self) -> u32 {
        1
    }
    fn inputs(&self) -> &'static [&'static str] {
        &["frames"]
    }
    fn file_inputs(&self) -> &'static [&'static str] {
        &["poses"]
    }
    fn default_params(&self) -> Value {
        serde_json::to_value(SfmParams::default()).expect("params serialise")
    }
    fn check_params(&self, params: &Value) -> Result<(), String> {
        crate::check_params(self.name(), params, SfmParams::check)
    }
    fn uses_python(&self) -> bool {
        true
    }
    fn about(&self) -> &'static str {
        "camera poses, first pass: pycolmap SfM of the frames (or an import of --poses FILE)"
    }
    fn run(&self, ctx: &StageContext) -> Result<(), StageError> {
        let p: SfmParams = ctx.params()?;
        p.check()?;
        let frames = FramesMeta::read(ctx.input("frames")?)?;
        if let Some(file) = ctx.file("poses") {
            return import_poses(ctx, file, &frames, &p);
        }
        run_sfm_pass(ctx, &frames, &p, false, json!({}))
    }
}

impl Stage for Poses {
    fn name(&self) -> &'static str {
        "poses"
    }
    fn version(&self) -> u32 {
        1
    }
    fn inputs(&self) -> &'static [&'static str] {
        &["frames", "sfm", "masks"]
    }
    fn default_params(&self) -> Value {
        serde_json::to_value(PosesParams::default()).expect("params serialise")
    }
    fn check_params(&self, params: &Value) -> Result<(), String> {
        crate::check_params::<PosesParams>(self.name(), params, |_| Ok(()))
    }
    fn uses_python(&self) -> bool {
        true
    }
    fn about(&self) -> &'static str {
        "camera poses, second pass: SfM with moving regions masked when enough moves (else the sfm result)"
    }
    fn run(&self, ctx: &StageContext) -> Result<(), StageError> {
        let p: PosesParams = ctx.params()?;
        let sfm_dir = ctx.input("sfm")?;
        let sfm_summary = read_json(&sfm_dir.join("summary.json"))?;
        let moving = moving_fraction(ctx.input("masks")?)?;
        let reuse = |why: &str, extra: Value| -> Result<(), StageError> {
            copy_pose_files(sfm_dir, ctx.out_dir)?;
            let mut s = sfm_summary.clone();
            s["pass"] = json!("reused_sfm");
            s["reused_because"] = json!(why);
            s["moving_fraction"] = json!(moving);
            if let (Some(o), Some(e)) = (s.as_object_mut(), extra.as_object()) {
                for (k, v) in e {
                    o.insert(k.clone(), v.clone());
                }
            }
            write_json(&ctx.out_dir.join("summary.json"), &s)
        };
        if sfm_summary.get("source").and_then(Value::as_str) == Some("import") {
            return reuse("the cameras were given (--poses)", json!({}));
        }
        let Some(mf) = moving else {
            return reuse("the masks artifact has no moving_fraction", json!({}));
        };
        if mf < p.min_moving_fraction {
            return reuse(&format!("moving_fraction {mf:.4} < min_moving_fraction {}", p.min_moving_fraction), json!({}));
        }
        // The masked pass uses exactly the settings of the unmasked one.
        let sp: SfmParams = match sfm_summary.get("params") {
            Some(v) => serde_json::from_value(v.clone())
                .map_err(|e| StageError::Internal(format!("sfm summary.json params: {e}")))?,
            None => SfmParams::default(),
        };
        let frames = FramesMeta::read(ctx.input("frames")?)?;
        match run_sfm_pass(ctx, &frames, &sp, true, json!({"pass": "masked", "moving_fraction": mf})) {
            Ok(()) => Ok(()),
            Err(StageError::Worker(e)) if p.fall_back_to_unmasked => {
                for f in POSE_FILES {
                    let _ = std::fs::remove_file(ctx.out_dir.join(f));
                }
                reuse("the masked pass failed", json!({"masked_pass_error": e.to_string()}))
            }
            Err(e) => Err(e),
        }
    }
}

/// `moving_fraction` of a masks artifact's summary.json (None when absent).
fn moving_fraction(masks_dir: &Path) -> Result<Option<f64>, StageError> {
    let path = masks_dir.join("summary.json");
    if !path.exists() {
        return Ok(None);
    }
    Ok(read_json(&path)?.get("moving_fraction").and_then(Value::as_f64))
}

/// Runs the SfM worker and writes the artifact.
/// What an SfM pass of the poses worker must return: the shared camera and the registered frames.
const SFM_RESULT: d2rf_pipeline::ResultSchema = d2rf_pipeline::ResultSchema {
    required: &[("camera", d2rf_pipeline::Kind::Object), ("frames", d2rf_pipeline::Kind::Array)],
};

fn run_sfm_pass(ctx: &StageContext, frames: &FramesMeta, p: &SfmParams, masked: bool, extra: Value) -> Result<(), StageError> {
    let t0 = std::time::Instant::now();
    let result = ctx.run_worker_expect("poses", &p.worker_params(masked), &SFM_RESULT)?;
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
pub fn cameras_from_worker(result: &Value, frames: &FramesMeta) -> Result<Cameras, StageError> {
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

/// Writes transforms.json, poses_bounds.npy (when bounds are known) and summary.json into `dir`.
pub fn write_pose_files(dir: &Path, cams: &Cameras, summary: &Value) -> Result<(), StageError> {
    cams.write_transforms(&dir.join("transforms.json")).map_err(internal)?;
    if cams.bounds.is_some() {
        cams.write_poses_bounds(&dir.join("poses_bounds.npy")).map_err(internal)?;
    }
    write_json(&dir.join("summary.json"), summary)
}

fn internal(e: crate::cameras::CamerasError) -> StageError {
    StageError::Internal(e.to_string())
}

/// `--poses FILE`: the given cameras, matched to the frames, checked and written as the artifact.
fn import_poses(ctx: &StageContext, file: &Path, frames: &FramesMeta, p: &SfmParams) -> Result<(), StageError> {
    let t0 = std::time::Instant::now();
    let (mut cams, how, rescaled_from) = match_cameras_to_frames(file, frames)?;
    let mut summary = json!({
        "source": "import",
        "matched_by": how,
        "rescaled_from": rescaled_from,
        "registered": cams.frames.len(),
        "frames": frames.frames.len(),
        "registered_fraction": 1.0,
        "dropped": [],
        "focal_px": [cams.fx, cams.fy],
    });
    if p.triangulate_imported {
        let req = json!({"mode": "triangulate", "cameras": worker_cameras(&cams),
                         "feature_min_size": p.feature_min_size, "peak_threshold": p.peak_threshold,
                         "max_num_features": p.max_num_features, "overlap": p.overlap,
                         "num_threads": p.num_threads});
        match ctx.run_worker("poses", &req) {
            Ok(r) => {
                let b: Option<Vec<Option<[f64; 2]>>> = r.get("bounds").and_then(|b| serde_json::from_value(b.clone()).ok());
                if let Some(b) = b.filter(|b| b.len() == cams.frames.len() && b.iter().all(Option::is_some)) {
                    if cams.bounds.is_none() {
                        cams.bounds = Some(b.into_iter().flatten().collect());
                        summary["bounds_from"] = json!("triangulated points");
                    }
                }
                summary["points"] = r.get("points").cloned().unwrap_or(Value::Null);
                summary["mean_reprojection_error_px"] = r.get("mean_reprojection_error_px").cloned().unwrap_or(Value::Null);
            }
            Err(e) => summary["triangulation_error"] = json!(e.to_string()),
        }
    }
    if cams.bounds.is_some() && summary.get("bounds_from").is_none() {
        summary["bounds_from"] = json!("the poses file");
    }
    if cams.bounds.is_none() {
        summary["note"] = json!("no depth bounds (the file has none and triangulation failed): poses_bounds.npy not written");
    }
    crate::write_run_facts(ctx.out_dir, &json!({"time_s": t0.elapsed().as_secs_f64(), "file": file}))?;
    write_pose_files(ctx.out_dir, &cams, &summary)
}

fn worker_cameras(c: &Cameras) -> Value {
    json!({"width": c.width, "height": c.height, "fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy, "k1": c.k1,
           "frames": c.frames.iter().map(|f| json!({"file_path": f.file_path, "c2w": f.c2w, "time": f.time})).collect::<Vec<_>>()})
}

/// Reads a poses file and matches its cameras to the frames: by file name when every frame's name
/// (without extension) is among the cameras', else by order. Checks the count and the image size
/// (intrinsics rescaled for a uniform scale). Returns the cameras (with the frames' file paths and
/// times), how they were matched and the original size when rescaled.
pub fn match_cameras_to_frames(file: &Path, frames: &FramesMeta) -> Result<(Cameras, &'static str, Option<[u32; 2]>), StageError> {
    let cams = Cameras::read_any(file)?;
    let (nc, nf) = (cams.frames.len(), frames.frames.len());
    if nc != nf {
        return Err(StageError::input(
            file,
            format!(
                "has {nc} cameras but the video gave {nf} frames; the poses file must have one camera per extracted frame \
                 (set frames.max_frames / frames.stride so the frames match, or give a file for these {nf} frames)"
            ),
        ));
    }
    let stem = |p: &str| Path::new(p).file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    let by_name: BTreeMap<String, usize> = cams.frames.iter().enumerate().map(|(i, f)| (stem(&f.file_path), i)).collect();
    let named: Option<Vec<usize>> = if by_name.len() == nc { frames.frames.iter().map(|f| by_name.get(&stem(&f.file)).copied()).collect() } else { None };
    let (order, how): (Vec<usize>, &'static str) = match named {
        Some(o) => (o, "name"),
        None => ((0..nc).collect(), "order"),
    };
    let rescaled_from = if (cams.width, cams.height) != (frames.width, frames.height) { Some([cams.width, cams.height]) } else { None };
    let scaled = cams.rescaled(frames.width, frames.height).map_err(|m| StageError::input(file, m))?;
    let mut out = scaled.clone();
    out.frames = order
        .iter()
        .zip(&frames.frames)
        .map(|(&ci, f)| CameraFrame { file_path: f.file.clone(), c2w: scaled.frames[ci].c2w, time: f.time.unwrap_or(0.0) })
        .collect();
    out.bounds = scaled.bounds.as_ref().map(|b| order.iter().map(|&ci| b[ci]).collect());
    out.validate(file)?;
    Ok((out, how, rescaled_from))
}

fn copy_pose_files(from: &Path, to: &Path) -> Result<(), StageError> {
    for f in ["transforms.json", "poses_bounds.npy", "points.ply"] {
        let src = from.join(f);
        if src.exists() {
            std::fs::copy(&src, to.join(f)).map_err(|e| StageError::io(format!("copying {}", src.display()), e))?;
        }
    }
    Ok(())
}

fn read_json(path: &Path) -> Result<Value, StageError> {
    let text = std::fs::read_to_string(path).map_err(|e| StageError::io(format!("reading {}", path.display()), e))?;
    serde_json::from_str(&text).map_err(|e| StageError::Internal(format!("{}: not JSON: {e}", path.display())))
}

fn write_json(path: &Path, v: &Value) -> Result<(), StageError> {
    let mut text = serde_json::to_string_pretty(v).expect("JSON serialises");
    text.push('\n');
    std::fs::write(path, text).map_err(|e| StageError::io(format!("writing {}", path.display()), e))
}

/// Exports a poses artifact (sfm or poses) as `transforms.json` and `poses_bounds.npy` (+
/// `points.ply`) into `out_dir`. Returns the files written.
pub fn export_poses(artifact_dir: &Path, out_dir: &Path) -> Result<Vec<PathBuf>, StageError> {
    let cams = Cameras::read_transforms(&artifact_dir.join("transforms.json"))?;
    std::fs::create_dir_all(out_dir).map_err(|e| StageError::io(format!("creating {}", out_dir.display()), e))?;
    let mut written = vec![out_dir.join("transforms.json")];
    cams.write_transforms(&written[0])?;
    if cams.bounds.is_some() {
        let p = out_dir.join("poses_bounds.npy");
        cams.write_poses_bounds(&p)?;
        written.push(p);
    }
    let ply = artifact_dir.join("points.ply");
    if ply.exists() {
        let p = out_dir.join("points.ply");
        std::fs::copy(&ply, &p).map_err(|e| StageError::io(format!("copying {}", ply.display()), e))?;
        written.push(p);
    }
    Ok(written)
}

/// Where [`import_nsff`] put each artifact's files.
#[derive(Debug, Clone)]
pub struct NsffImport {
    pub frames: PathBuf,
    pub sfm: PathBuf,
    pub depth: Option<PathBuf>,
    pub flow: Option<PathBuf>,
    pub masks: Option<PathBuf>,
    /// The worker's report (which folders were used, counts).
    pub report: Value,
}

/// Converts an NSFF/D²RF preprocessed scene folder (`images*/`, `poses_bounds.npy`, `disp/` or
/// `dpt/`, `flow_i1/*_fwd.npz|_bwd.npz`, `motion_masks/`) into the layouts of the frames, sfm, depth,
/// flow and masks artifacts under `out_root/<stage>/`. The images and dense maps are converted by
/// the `poses` worker (mode `import_nsff`); the cameras are read from `poses_bounds.npy` here
/// (focal rescaled to the images used).
pub fn import_nsff(env: &PythonEnv, scene_dir: &Path, out_root: &Path, progress: &d2rf_pipeline::Progress) -> Result<NsffImport, StageError> {
    let pb = scene_dir.join("poses_bounds.npy");
    if !pb.exists() {
        return Err(StageError::input(&pb, "no such file: an NSFF scene folder has poses_bounds.npy"));
    }
    let req = json!({"params": {"mode": "import_nsff", "scene_dir": scene_dir}, "inputs": {}, "files": {}, "out_dir": out_root});
    let report = env.run_worker("poses", &req, progress, None)?;
    let frames_dir = out_root.join("frames");
    let frames = FramesMeta::read(&frames_dir)?;
    // The worker wrote the rows of the imported frames (D²RF interleaves left/right views).
    let selected = report.get("poses_bounds").and_then(Value::as_str).map(PathBuf::from).unwrap_or_else(|| pb.clone());
    let (cams, how, rescaled_from) = match_cameras_to_frames(&selected, &frames)?;
    let sfm = out_root.join("sfm");
    std::fs::create_dir_all(&sfm).map_err(|e| StageError::io(format!("creating {}", sfm.display()), e))?;
    let summary = json!({"source": "import", "file": pb, "matched_by": how, "rescaled_from": rescaled_from,
                         "registered": cams.frames.len(), "frames": frames.frames.len(), "registered_fraction": 1.0,
                         "dropped": [], "focal_px": [cams.fx, cams.fy], "bounds_from": "the poses file"});
    write_pose_files(&sfm, &cams, &summary)?;
    let opt = |k: &str| report.get(k).and_then(Value::as_str).map(PathBuf::from);
    Ok(NsffImport { frames: frames_dir, sfm, depth: opt("depth"), flow: opt("flow"), masks: opt("masks"), report })
}
