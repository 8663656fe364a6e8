//! `depth` stage: per-frame disparity (relative inverse depth) at training resolution.
//!
//! Reads `frames` and `sfm` (poses, for the classical path); optional file `depth_model` (ONNX).
//! * `method = onnx` (the default `auto` picks it when `--depth-model` is given): a monocular model
//!   (MiDaS / DPT / Depth-Anything exports) through onnxruntime; pre-processing from `onnx.*`, else the
//!   model's metadata, else MiDaS defaults (long side 384, multiple of 32, ImageNet mean/std, RGB, NCHW;
//!   output = relative inverse depth). Depth-Anything: `onnx.input_size=518, onnx.multiple_of=14`.
//! * `method = classical` (no model): multi-view triangulation of dense DIS flow against the SfM poses
//!   at the frame offsets ±`offsets` (default 1, 2, 4, 8: the far ones give the baseline; those past
//!   `max_parallax_px` of median parallax left out, as an orbiting camera's far views),
//!   forward-backward checked, weighted by parallax² and epipolar residual, fused (gated around the
//!   weighted median), with pixels the multi-view check finds moving left out and filled from their
//!   surroundings, and hole-filled edge-aware from the image; for sideways baselines with enough
//!   parallax, OpenCV SGBM on the pair rectified with the relative pose replaces the triangulation
//!   where it has a value (`stereo`; 3-way SGBM on colour, block 3, the pair padded so the left border
//!   is matched, near-zero matches dropped) and its holes are filled along the rectified rows from the
//!   background side (`stereo_fill`). Each connected moving region is pulled halfway towards one value, a
//!   high percentile of the disparity on the static ring around it (`moving_fill = ring`). The
//!   neighbours' values are fused by a low weighted quantile (`fuse_quantile`: next to depth edges the
//!   flow is biased towards the foreground), the output is median-filtered (`median_px`, not SGBM's
//!   values) and averaged over time with the neighbours' maps carried over by the poses
//!   (`temporal_offsets`, where they agree within `temporal_tolerance`).
//!
//! Writes `depth/000000.npy` (float32 H×W disparity), `confidence/000000.npy` (float32 0..1),
//! `preview/000000.png`, `summary.json`.

use std::path::{Path, PathBuf};

use d2rf_pipeline::{Stage, StageContext, StageError};
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::common::onnx::{check_model_file, default_providers, resolve_method, OnnxParams};
use crate::common::opencv::DisParams;
use crate::common::params::{resolve_params, PlanFiles, StageParams};

pub struct Depth;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct DepthParams {
    /// auto (onnx when `--depth-model` is given, else classical) | onnx | classical.
    pub method: String,
    /// classical, when `offsets` is empty: neighbours at offsets ±1…±neighbors are triangulated against.
    pub neighbors: u32,
    /// classical: the flow method for the correspondences (dis | deepflow | …) and its settings.
    pub flow_method: String,
    pub flow_scale: f64,
    pub dis: DisParams,
    /// classical: assumed flow noise (px), sets the confidence.
    pub flow_sigma_px: f64,
    /// classical: correspondences farther than this from their epipolar line are down-weighted (px).
    pub max_epipolar_px: f64,
    /// classical: edge-aware fill (fast global smoother) strength and colour sigma.
    pub fill_lambda: f64,
    pub fill_sigma: f64,
    /// classical: the neighbours' triangulated values are fused by their weighted `fuse_quantile`
    /// quantile (after the gate around the weighted median); < 0 = the weighted mean. A low quantile:
    /// next to a depth edge the background's flow is pulled towards the foreground's, so the
    /// neighbours' values there are biased near.
    pub fuse_quantile: f64,
    /// classical: median filter of the output disparity over (2r+1)² windows, r = median_px at 192 px
    /// width (scaled with the width); 0 = off. SGBM's values are left as they are.
    pub median_px: f64,
    /// classical: each frame's disparity averaged with those of frames i ± temporal_offsets carried over
    /// with the poses, where they agree within temporal_tolerance (relative); moving pixels keep their
    /// own value, as do SGBM's. Empty = off.
    pub temporal_offsets: Vec<u32>,
    pub temporal_tolerance: f64,
    /// classical: 1 = keep confident triangulated values as they are; 0 = output the smoothed field.
    pub keep_confident: f64,
    /// Neighbour offsets (both sides) triangulated against; empty = 1..=neighbors.
    pub offsets: Vec<u32>,
    /// classical: a neighbour whose median parallax (px of flow the depth induces, at 192 px width,
    /// scaled with the width) exceeds this is left out of the frame, the nearest one on each side
    /// kept: far views of a camera that orbits see the scene from another side and their flow
    /// fails. 0 = no limit.
    pub max_parallax_px: f64,
    /// Leave pixels the multi-view check finds moving out of the triangulation (they are filled).
    pub exclude_moving: bool,
    pub motion_noise_k: f64,
    pub motion_min_px: f64,
    pub motion_refine_lambda: f64,
    /// Fill of moving regions (wider than `fill_lambda`; colour sigma `fill_sigma_moving`). All
    /// lambdas are for a 192-px-wide frame and scale with (width/192)².
    pub fill_lambda_moving: f64,
    pub fill_sigma_moving: f64,
    /// Rectified stereo (OpenCV SGBM on the pair rectified with the relative pose) for neighbours whose
    /// baseline is sideways (|c_x|/|c| ≥ stereo_min_sideways) with a median parallax of at least
    /// stereo_min_disparity_px; where SGBM has a value it replaces the triangulation (confidence
    /// stereo_confidence), its holes keep the triangulation (weighted by stereo_hole_weight).
    pub stereo: bool,
    pub stereo_min_sideways: f64,
    pub stereo_min_disparity_px: f64,
    pub stereo_confidence: f64,
    pub stereo_hole_weight: f64,
    /// SGBM (3-way, colour, P1 = 8·block², P2 = 32·block²) block size and uniqueness ratio (%).
    pub stereo_block: u32,
    pub stereo_uniqueness: f64,
    /// Left-right consistency check on SGBM: drop pixels whose left and right disparities differ by
    /// more than this (px); < 0 = off (measured worse on Motorcycle: the check's holes are filled worse
    /// than SGBM's own values).
    pub stereo_lr_tol_px: f64,
    /// SGBM values below this fraction of the flow's 0.5th-percentile disparity are dropped (spurious
    /// near-zero matches).
    pub stereo_min_disparity_frac: f64,
    /// SGBM holes: background (filled along the rectified rows from the background side of the
    /// occlusion, confidence stereo_fill_confidence) | triangulation (the triangulated values).
    pub stereo_fill: String,
    pub stereo_fill_confidence: f64,
    /// Moving regions: ring (each connected moving region is blended, with weight moving_ring_weight,
    /// towards the moving_ring_percentile-th percentile of the disparity on the moving_ring_px-wide
    /// static ring around it, px at 192 px width) | fgs (the wide edge-aware fill only).
    pub moving_fill: String,
    pub moving_ring_px: f64,
    pub moving_ring_percentile: f64,
    pub moving_ring_weight: f64,
    pub onnx: OnnxParams,
    /// onnxruntime execution providers in order of preference.
    pub providers: Vec<String>,
    /// onnx: frames per inference batch (used when the model's batch dim is dynamic).
    pub batch_size: u32,
    pub previews: bool,
}

impl Default for DepthParams {
    fn default() -> Self {
        DepthParams {
            method: "auto".into(),
            neighbors: 2,
            flow_method: "dis".into(),
            flow_scale: 1.0,
            dis: DisParams::default(),
            flow_sigma_px: 0.5,
            max_epipolar_px: 1.5,
            fill_lambda: 20.0,
            fill_sigma: 8.0,
            fuse_quantile: 0.1,
            median_px: 5.0,
            temporal_offsets: vec![1, 2, 4, 8, 12],
            temporal_tolerance: 0.3,
            keep_confident: 1.0,
            offsets: vec![1, 2, 4, 8],
            max_parallax_px: 8.0,
            exclude_moving: true,
            motion_noise_k: 4.0,
            motion_min_px: 0.3,
            motion_refine_lambda: 200.0,
            fill_lambda_moving: 1000.0,
            fill_sigma_moving: 12.0,
            stereo: true,
            stereo_min_sideways: 0.9,
            stereo_min_disparity_px: 24.0,
            stereo_confidence: 1.0,
            stereo_hole_weight: 1.0,
            stereo_block: 3,
            stereo_uniqueness: 15.0,
            stereo_lr_tol_px: -1.0,
            stereo_min_disparity_frac: 0.5,
            stereo_fill: "background".into(),
            stereo_fill_confidence: 1.0,
            moving_fill: "ring".into(),
            moving_ring_px: 3.0,
            moving_ring_percentile: 90.0,
            moving_ring_weight: 0.5,
            onnx: OnnxParams::default(),
            providers: default_providers(),
            batch_size: 4,
            previews: true,
        }
    }
}

impl StageParams for DepthParams {
    fn validate(&self) -> Result<(), StageError> {
        let bad = |m: String| Err(StageError::Params(format!("depth: {m}")));
        if !["auto", "onnx", "classical"].contains(&self.method.as_str()) {
            return bad(format!("method must be auto, onnx or classical, got {:?}", self.method));
        }
        if !["dis", "deepflow", "farneback", "rlof", "tvl1"].contains(&self.flow_method.as_str()) {
            return bad(format!("flow_method must be dis, deepflow, farneback, rlof or tvl1, got {:?}", self.flow_method));
        }
        if !(1..=8).contains(&self.neighbors) {
            return bad(format!("neighbors must be in 1..=8, got {}", self.neighbors));
        }
        if !(self.flow_scale.is_finite() && (0.1..=4.0).contains(&self.flow_scale)) {
            return bad(format!("flow_scale must be in [0.1, 4], got {}", self.flow_scale));
        }
        for (k, v) in [("flow_sigma_px", self.flow_sigma_px), ("max_epipolar_px", self.max_epipolar_px), ("fill_lambda", self.fill_lambda), ("fill_sigma", self.fill_sigma)] {
            if !(v.is_finite() && v > 0.0) {
                return bad(format!("{k} must be > 0, got {v}"));
            }
        }
        if self.offsets.len() > 16 || self.offsets.iter().any(|&k| k == 0 || k > 1000) {
            return bad("offsets: at most 16, each in 1..=1000".into());
        }
        for (k, v) in [("motion_noise_k", self.motion_noise_k), ("motion_min_px", self.motion_min_px), ("fill_lambda_moving", self.fill_lambda_moving), ("fill_sigma_moving", self.fill_sigma_moving), ("stereo_min_disparity_px", self.stereo_min_disparity_px)] {
            if !(v.is_finite() && v > 0.0) {
                return bad(format!("{k} must be > 0, got {v}"));
            }
        }
        if !(self.fuse_quantile.is_finite() && self.fuse_quantile <= 1.0) {
            return bad(format!("fuse_quantile must be in [0, 1] (< 0 = weighted mean), got {}", self.fuse_quantile));
        }
        if !(self.max_parallax_px.is_finite() && self.max_parallax_px >= 0.0) {
            return bad(format!("max_parallax_px must be ≥ 0 (0 = no limit), got {}", self.max_parallax_px));
        }
        if !(self.median_px.is_finite() && (0.0..=50.0).contains(&self.median_px)) {
            return bad(format!("median_px must be in [0, 50] (0 = off), got {}", self.median_px));
        }
        if self.temporal_offsets.len() > 16 || self.temporal_offsets.iter().any(|&k| k == 0 || k > 1000) {
            return bad("temporal_offsets: at most 16, each in 1..=1000".into());
        }
        if !(self.temporal_tolerance.is_finite() && self.temporal_tolerance > 0.0) {
            return bad(format!("temporal_tolerance must be > 0, got {}", self.temporal_tolerance));
        }
        if !(self.motion_refine_lambda.is_finite() && self.motion_refine_lambda >= 0.0) {
            return bad("motion_refine_lambda must be ≥ 0".into());
        }
        for (k, v) in [("stereo_min_sideways", self.stereo_min_sideways), ("stereo_confidence", self.stereo_confidence), ("stereo_hole_weight", self.stereo_hole_weight)] {
            if !(0.0..=1.0).contains(&v) {
                return bad(format!("{k} must be in [0, 1], got {v}"));
            }
        }
        if !(self.stereo_block % 2 == 1 && (1..=21).contains(&self.stereo_block)) {
            return bad(format!("stereo_block must be odd in 1..=21, got {}", self.stereo_block));
        }
        if !(self.stereo_uniqueness.is_finite() && (0.0..=100.0).contains(&self.stereo_uniqueness)) {
            return bad("stereo_uniqueness must be in [0, 100]".into());
        }
        if !self.stereo_lr_tol_px.is_finite() {
            return bad("stereo_lr_tol_px must be finite (< 0 = off)".into());
        }
        for (k, v) in [("stereo_min_disparity_frac", self.stereo_min_disparity_frac), ("stereo_fill_confidence", self.stereo_fill_confidence), ("moving_ring_weight", self.moving_ring_weight)] {
            if !(0.0..=1.0).contains(&v) {
                return bad(format!("{k} must be in [0, 1], got {v}"));
            }
        }
        if !["background", "triangulation"].contains(&self.stereo_fill.as_str()) {
            return bad(format!("stereo_fill must be background or triangulation, got {:?}", self.stereo_fill));
        }
        if !["ring", "fgs"].contains(&self.moving_fill.as_str()) {
            return bad(format!("moving_fill must be ring or fgs, got {:?}", self.moving_fill));
        }
        if !(self.moving_ring_px.is_finite() && self.moving_ring_px > 0.0 && (0.0..=100.0).contains(&self.moving_ring_percentile)) {
            return bad("moving_ring_px must be > 0 and moving_ring_percentile in [0, 100]".into());
        }
        if !(0.0..=1.0).contains(&self.keep_confident) {
            return bad("keep_confident must be in [0, 1]".into());
        }
        if self.batch_size == 0 || self.providers.is_empty() {
            return bad("batch_size must be ≥ 1 and providers non-empty".into());
        }
        self.dis.validate("depth")?;
        self.onnx.validate("depth")
    }

    /// `auto`: the ONNX model when the plan has one (`--depth-model`), else classical.
    fn resolve(&mut self, files: &PlanFiles) -> Result<(), StageError> {
        resolve_method("depth", &mut self.method, files, "depth_model", "classical")
    }
}

/// The depth artifact's files, by frame stem (`000012`): `depth/000012.npy` (H×W float32
/// disparity) and `confidence/000012.npy` (H×W float32 in 0..1).
pub struct DepthArtifact<'a>(pub &'a Path);

impl DepthArtifact<'_> {
    pub fn disparity(&self, stem: &str) -> PathBuf {
        self.0.join(format!("depth/{stem}.npy"))
    }
    pub fn confidence(&self, stem: &str) -> PathBuf {
        self.0.join(format!("confidence/{stem}.npy"))
    }
}

impl Stage for Depth {
    fn name(&self) -> &'static str {
        "depth"
    }
    fn version(&self) -> u32 {
        5
    }
    fn inputs(&self) -> &'static [&'static str] {
        &["frames", "sfm"]
    }
    fn file_inputs(&self) -> &'static [&'static str] {
        &["depth_model"]
    }
    fn default_params(&self) -> Value {
        DepthParams::default().to_json()
    }
    fn resolve_params(&self, params: &Value, files: &PlanFiles) -> Result<Value, String> {
        resolve_params::<DepthParams>(self.name(), params, files)
    }
    fn python_workers(&self) -> &'static [&'static str] {
        &["depth"]
    }
    fn about(&self) -> &'static str {
        "per-frame disparity: a monocular ONNX model, or triangulated flow against the SfM poses"
    }
    fn run(&self, ctx: &StageContext) -> Result<(), StageError> {
        let p: DepthParams = ctx.params()?;
        check_model_file("depth", ctx, "depth_model")?;
        ctx.run_worker_expect("depth", &serde_json::to_value(&p).expect("params serialise"), &WORKER_RESULT)?;
        Ok(())
    }
}
/// What the depth worker must return (its summary).
const WORKER_RESULT: d2rf_pipeline::ResultSchema = d2rf_pipeline::ResultSchema {
    required: &[("method", d2rf_pipeline::Kind::String), ("frames", d2rf_pipeline::Kind::Integer), ("width", d2rf_pipeline::Kind::Integer), ("height", d2rf_pipeline::Kind::Integer)],
};
