//! The poses artifact, which the `sfm` and the `poses` stage both write: `transforms.json`
//! (nerfstudio, camera-to-world, OpenGL axes, in the world frame of the reconstruction or of the
//! imported file — nothing is normalised here), `poses_bounds.npy` (LLFF N×17, bounds = 5th/95th
//! percentiles of the camera-space depths of the points each frame sees, as NSFF), `points.ply` and
//! `summary.json` (registered fraction, `dropped` frames, mean reprojection error, focal, time,
//! every attempt of the retry ladder). Frames COLMAP could not register are left out of
//! transforms.json: **downstream stages use only the frames transforms.json lists**.

use std::path::{Path, PathBuf};

use d2rf_pipeline::StageError;
use serde_json::Value;

use crate::common::cameras::Cameras;

/// A poses artifact (of `sfm` or `poses`), as its consumers read it.
pub struct PosesArtifact<'a>(pub &'a Path);

impl PosesArtifact<'_> {
    pub fn transforms(&self) -> PathBuf {
        self.0.join("transforms.json")
    }
    /// The cameras of `transforms.json` (only the frames SfM registered).
    pub fn cameras(&self) -> Result<Cameras, crate::common::cameras::CamerasError> {
        Cameras::read_transforms(&self.transforms())
    }
    pub fn summary(&self) -> Result<Value, StageError> {
        read_json(&self.0.join("summary.json"))
    }
}

/// The files of a poses artifact.
pub const POSE_FILES: &[&str] = &["transforms.json", "poses_bounds.npy", "points.ply", "summary.json"];

/// Writes transforms.json, poses_bounds.npy (when bounds are known) and summary.json into `dir`.
pub fn write_pose_files(dir: &Path, cams: &Cameras, summary: &Value) -> Result<(), StageError> {
    cams.write_transforms(&dir.join("transforms.json")).map_err(internal)?;
    if cams.bounds.is_some() {
        cams.write_poses_bounds(&dir.join("poses_bounds.npy")).map_err(internal)?;
    }
    write_json(&dir.join("summary.json"), summary)
}

fn internal(e: crate::common::cameras::CamerasError) -> StageError {
    StageError::Internal(e.to_string())
}

pub(crate) fn copy_pose_files(from: &Path, to: &Path) -> Result<(), StageError> {
    for f in ["transforms.json", "poses_bounds.npy", "points.ply"] {
        let src = from.join(f);
        if src.exists() {
            std::fs::copy(&src, to.join(f)).map_err(|e| StageError::io(format!("copying {}", src.display()), e))?;
        }
    }
    Ok(())
}

pub(crate) fn read_json(path: &Path) -> Result<Value, StageError> {
    let text = std::fs::read_to_string(path).map_err(|e| StageError::io(format!("reading {}", path.display()), e))?;
    serde_json::from_str(&text).map_err(|e| StageError::Internal(format!("{}: not JSON: {e}", path.display())))
}

pub(crate) fn write_json(path: &Path, v: &Value) -> Result<(), StageError> {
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

