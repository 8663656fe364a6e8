//! Given cameras instead of SfM: `--poses FILE` (transforms.json or poses_bounds.npy) matched to the
//! frames, and an NSFF/D²RF scene folder converted into the frames, sfm, depth, flow and masks
//! artifacts' layouts.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use d2rf_pipeline::{PythonEnv, StageContext, StageError};
use serde_json::{json, Value};

use super::SfmParams;
use crate::common::cameras::{CameraFrame, Cameras};
use crate::common::pose_files::write_pose_files;
use crate::frames::FramesIndex;

/// `--poses FILE`: the given cameras, matched to the frames, checked and written as the artifact.
pub(super) fn import_poses(ctx: &StageContext, file: &Path, frames: &FramesIndex, p: &SfmParams) -> Result<(), StageError> {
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
        let mut req = p.worker_params(false);
        req["mode"] = json!("triangulate");
        req["cameras"] = worker_cameras(&cams);
        match ctx.run_worker("sfm", &req) {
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
pub fn match_cameras_to_frames(file: &Path, frames: &FramesIndex) -> Result<(Cameras, &'static str, Option<[u32; 2]>), StageError> {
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
        .map(|(&ci, f)| CameraFrame { file_path: f.file.clone(), c2w: scaled.frames[ci].c2w, time: f.time })
        .collect();
    out.bounds = scaled.bounds.as_ref().map(|b| order.iter().map(|&ci| b[ci]).collect());
    out.validate(file)?;
    Ok((out, how, rescaled_from))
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
    let report = env.run_worker("sfm", &req, progress, None)?;
    let frames_dir = out_root.join("frames");
    let frames = FramesIndex::read(&frames_dir)?;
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
