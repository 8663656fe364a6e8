//! `masks` stage: moving-region masks from flow against the camera's own motion.
//!
//! Reads `frames`, `flow`, `sfm` (poses) and `depth`; optional file `seg_model` (ONNX segmentation).
//! Per frame and neighbour (i±1): the Sampson distance of the flow correspondences to the epipolar
//! geometry of the relative pose (needs no depth), and the residual against the rigid flow induced by the
//! disparity after a robust per-frame fit of its unknown scale and shift; thresholded, max-combined over
//! both neighbours, cleaned morphologically, optionally OR-ed with segmentation classes.
//! Multi-view evidence (`multiview_offsets`, default ±1, 2, 4, 8 frames; the stage computes these
//! flows itself, with the flow stage's classical method: DIS, or the DeepFlow its probe chose): the
//! flow to each neighbour is triangulated against the poses and a static point must give one
//! inverse depth from all of them; motion along the epipolar lines (a sideways object and a
//! sideways camera), which the two-frame checks cannot see, shows up at the far neighbours (see
//! `common/multiview.py`); its threshold grows with the parallax towards each neighbour
//! (`multiview_rel`), as flow errors do, and neighbours past `multiview_max_parallax_px` are left
//! out (an orbiting camera's far views, whose flow fails). The score map is smoothed edge-aware
//! with the frame as the guide (`refine_lambda`, fast global smoother) before the threshold, which
//! snaps the masks to edges.
//! Writes `masks/000000.png` (255 = moving), `colmap_masks/<frame file>.png` (COLMAP's convention:
//! 0 = ignore features, so moving = 0), `preview/000000.png`, `summary.json` (`moving_fraction` = mean
//! fraction of moving pixels).

use std::path::{Path, PathBuf};

use d2rf_pipeline::{Stage, StageContext, StageError};
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::common::onnx::{check_model_file, default_providers};
use crate::common::opencv::DisParams;
use crate::common::params::{resolve_params, PlanFiles, StageParams};

pub struct Masks;

/// Segmentation model settings (with `--seg-model`); `None` = metadata, else defaults (long side 520,
/// multiple of 8, ImageNet mean/std, RGB).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct SegParams {
    pub input_size: Option<u32>,
    pub multiple_of: Option<u32>,
    pub mean: Option<Vec<f64>>,
    pub std: Option<Vec<f64>>,
    pub scale: Option<f64>,
    pub color: Option<String>,
    pub layout: Option<String>,
    pub output_name: Option<String>,
    /// Class indices of an (N,C,H,W) output counted as movable (default: Pascal VOC person = 15).
    pub classes: Vec<i64>,
    /// Probability threshold of a one-channel output.
    pub threshold: f64,
}

impl Default for SegParams {
    fn default() -> Self {
        SegParams {
            input_size: None,
            multiple_of: None,
            mean: None,
            std: None,
            scale: None,
            color: None,
            layout: None,
            output_name: None,
            classes: vec![15],
            threshold: 0.5,
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct MasksParams {
    /// poses: relative poses from the sfm artifact (default); flow: epipolar geometry estimated from
    /// the flow itself (MAGSAC), no rigid-flow term. Frames without a pose always use flow.
    pub geometry: String,
    /// Sampson distance (px) counted as one unit of motion evidence: the floor of the threshold, which
    /// is max(epipolar_px, noise_k · robust spread of the frame's Sampson distances).
    pub epipolar_px: f64,
    pub noise_k: f64,
    /// Flow that triangulates behind the camera or much nearer than the SfM near bound is motion.
    pub range_check: bool,
    /// Use the depth-induced rigid flow (catches motion along epipolar lines).
    pub rigid: bool,
    /// Rigid-flow residual threshold: rigid_px + rigid_rel · (depth-induced parallax in px).
    pub rigid_px: f64,
    pub rigid_rel: f64,
    /// Morphology (disk radii in px) and the smallest kept component (fraction of the image).
    pub open_radius: u32,
    pub close_radius: u32,
    pub dilate_radius: u32,
    pub min_area: f64,
    pub fill_holes: bool,
    pub seg: SegParams,
    pub providers: Vec<String>,
    pub previews: bool,
    /// Frame offsets (both sides) of the multi-view evidence; empty = off.
    pub multiview_offsets: Vec<u32>,
    /// Multi-view disagreement threshold: max(multiview_min_px, multiview_noise_k · robust spread)
    /// + multiview_rel · the parallax (px) towards the neighbour.
    pub multiview_noise_k: f64,
    pub multiview_min_px: f64,
    pub multiview_rel: f64,
    /// A neighbour whose median parallax (px at 192 px width, scaled with the width) exceeds this is
    /// left out of the multi-view evidence, the nearest one on each side kept (as the depth stage's
    /// `max_parallax_px`: the far views of an orbiting camera, whose flow fails). 0 = no limit.
    pub multiview_max_parallax_px: f64,
    /// DIS settings of the multi-view flows.
    pub dis: DisParams,
    /// Also use the two-frame evidence on the flow artifact (Sampson, range, rigid residual).
    pub pair_evidence: bool,
    /// Edge-aware smoothing of the score map before the threshold (0 = off): FGS lambda and sigma.
    pub refine_lambda: f64,
    pub refine_sigma: f64,
}

impl Default for MasksParams {
    fn default() -> Self {
        MasksParams {
            geometry: "poses".into(),
            epipolar_px: 0.4,
            noise_k: 4.0,
            range_check: true,
            rigid: true,
            rigid_px: 1.5,
            rigid_rel: 0.3,
            open_radius: 1,
            close_radius: 2,
            dilate_radius: 0,
            min_area: 0.002,
            fill_holes: true,
            seg: SegParams::default(),
            providers: default_providers(),
            previews: true,
            multiview_offsets: vec![1, 2, 4, 8],
            multiview_noise_k: 4.0,
            multiview_min_px: 0.3,
            multiview_rel: 0.1,
            multiview_max_parallax_px: 0.0,
            dis: DisParams::default(),
            pair_evidence: true,
            refine_lambda: 200.0,
            refine_sigma: 8.0,
        }
    }
}

impl StageParams for MasksParams {
    fn validate(&self) -> Result<(), StageError> {
        let bad = |m: String| Err(StageError::Params(format!("masks: {m}")));
        if self.geometry != "poses" && self.geometry != "flow" {
            return bad(format!("geometry must be poses or flow, got {:?}", self.geometry));
        }
        for (k, v) in [("epipolar_px", self.epipolar_px), ("rigid_px", self.rigid_px)] {
            if !(v.is_finite() && v > 0.0) {
                return bad(format!("{k} must be > 0, got {v}"));
            }
        }
        if !(self.rigid_rel.is_finite() && self.rigid_rel >= 0.0 && self.noise_k.is_finite() && self.noise_k >= 0.0) {
            return bad("rigid_rel and noise_k must be ≥ 0".into());
        }
        if !(0.0..1.0).contains(&self.min_area) {
            return bad("min_area must be in [0, 1)".into());
        }
        if self.open_radius > 32 || self.close_radius > 32 || self.dilate_radius > 32 {
            return bad("morphology radii must be ≤ 32".into());
        }
        if !(0.0..=1.0).contains(&self.seg.threshold) || self.providers.is_empty() {
            return bad("seg.threshold must be in [0, 1] and providers non-empty".into());
        }
        if self.multiview_offsets.len() > 16 || self.multiview_offsets.iter().any(|&k| k == 0 || k > 1000) {
            return bad("multiview_offsets: at most 16 offsets, each in 1..=1000".into());
        }
        for (k, v) in [("multiview_noise_k", self.multiview_noise_k), ("multiview_min_px", self.multiview_min_px), ("refine_sigma", self.refine_sigma)] {
            if !(v.is_finite() && v > 0.0) {
                return bad(format!("{k} must be > 0, got {v}"));
            }
        }
        for (k, v) in [("refine_lambda", self.refine_lambda), ("multiview_rel", self.multiview_rel), ("multiview_max_parallax_px", self.multiview_max_parallax_px)] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(format!("{k} must be ≥ 0, got {v}"));
            }
        }
        self.dis.validate("masks")?;
        Ok(())
    }
}

/// The masks artifact, by frame stem (`000012`): `masks/000012.png` (255 = moving) and
/// `summary.json`'s `moving_fraction` (the mean fraction of moving pixels).
pub struct MasksArtifact<'a>(pub &'a Path);

impl MasksArtifact<'_> {
    pub fn mask(&self, stem: &str) -> PathBuf {
        self.0.join(format!("masks/{stem}.png"))
    }

    /// `moving_fraction` of the summary (None when the artifact has no summary or no such field).
    pub fn moving_fraction(&self) -> Result<Option<f64>, StageError> {
        let path = self.0.join("summary.json");
        if !path.exists() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&path).map_err(|e| StageError::io(format!("reading {}", path.display()), e))?;
        let v: Value = serde_json::from_str(&text).map_err(|e| StageError::Internal(format!("{}: not JSON: {e}", path.display())))?;
        Ok(v.get("moving_fraction").and_then(Value::as_f64))
    }
}

impl Stage for Masks {
    fn name(&self) -> &'static str {
        "masks"
    }
    fn version(&self) -> u32 {
        4
    }
    fn inputs(&self) -> &'static [&'static str] {
        &["frames", "flow", "sfm", "depth"]
    }
    fn file_inputs(&self) -> &'static [&'static str] {
        &["seg_model"]
    }
    fn default_params(&self) -> Value {
        MasksParams::default().to_json()
    }
    fn resolve_params(&self, params: &Value, files: &PlanFiles) -> Result<Value, String> {
        resolve_params::<MasksParams>(self.name(), params, files)
    }
    fn python_workers(&self) -> &'static [&'static str] {
        &["masks"]
    }
    fn about(&self) -> &'static str {
        "moving-region masks: flow against the camera's motion (epipolar + rigid flow), cleaned; COLMAP copies"
    }
    fn run(&self, ctx: &StageContext) -> Result<(), StageError> {
        let p: MasksParams = ctx.params()?;
        check_model_file("masks", ctx, "seg_model")?;
        ctx.run_worker_expect("masks", &serde_json::to_value(&p).expect("params serialise"), &WORKER_RESULT)?;
        Ok(())
    }
}

/// What the masks worker must return (its summary).
const WORKER_RESULT: d2rf_pipeline::ResultSchema = d2rf_pipeline::ResultSchema {
    required: &[("frames", d2rf_pipeline::Kind::Integer), ("width", d2rf_pipeline::Kind::Integer), ("height", d2rf_pipeline::Kind::Integer), ("moving_fraction", d2rf_pipeline::Kind::Number)],
};
