//! `depth` stage: per-frame disparity (relative inverse depth) at training resolution.
//!
//! Reads `frames` and `sfm` (poses, for the classical path); optional file `depth_model` (ONNX).
//! * `method = onnx` (the default `auto` picks it when `--depth-model` is given): a monocular model
//!   (MiDaS / DPT / Depth-Anything exports) through onnxruntime; pre-processing from `onnx.*`, else the
//!   model's metadata, else MiDaS defaults (long side 384, multiple of 32, ImageNet mean/std, RGB, NCHW;
//!   output = relative inverse depth). Depth-Anything: `onnx.input_size=518, onnx.multiple_of=14`.
//! * `method = classical` (no model): multi-view triangulation of dense DIS flow against the SfM poses
//!   at the frame offsets ±`offsets` (default 1, 2, 4, 8: the far ones give the baseline),
//!   forward-backward checked, weighted by parallax² and epipolar residual, fused (gated around the
//!   weighted median), with pixels the multi-view check finds moving left out and filled from their
//!   surroundings, and hole-filled edge-aware from the image; for sideways baselines with enough
//!   parallax, OpenCV SGBM on the pair rectified with the relative pose replaces the triangulation
//!   where it has a value (`stereo`).
//!
//! Writes `depth/000000.npy` (float32 H×W disparity), `confidence/000000.npy` (float32 0..1),
//! `preview/000000.png`, `summary.json`.

use d2rf_pipeline::{Stage, StageContext, StageError};
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::flow::{check_model_file, default_providers, DisParams, OnnxParams};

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
    /// classical: 1 = keep confident triangulated values as they are; 0 = output the smoothed field.
    pub keep_confident: f64,
    /// Neighbour offsets (both sides) triangulated against; empty = 1..=neighbors.
    pub offsets: Vec<u32>,
    /// Leave pixels the multi-view check finds moving out of the triangulation (they are filled).
    pub exclude_moving: bool,
    pub motion_noise_k: f64,
    pub motion_min_px: f64,
    pub motion_refine_lambda: f64,
    /// Fill of moving regions (wider than `fill_lambda`). All lambdas are for a 192-px-wide frame and
    /// scale with (width/192)².
    pub fill_lambda_moving: f64,
    /// Rectified stereo (OpenCV SGBM on the pair rectified with the relative pose) for neighbours whose
    /// baseline is sideways (|c_x|/|c| ≥ stereo_min_sideways) with a median parallax of at least
    /// stereo_min_disparity_px; where SGBM has a value it replaces the triangulation (confidence
    /// stereo_confidence), its holes keep the triangulation (weighted by stereo_hole_weight).
    pub stereo: bool,
    pub stereo_min_sideways: f64,
    pub stereo_min_disparity_px: f64,
    pub stereo_confidence: f64,
    pub stereo_hole_weight: f64,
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
            fill_sigma: 12.0,
            keep_confident: 1.0,
            offsets: vec![1, 2, 4, 8],
            exclude_moving: true,
            motion_noise_k: 4.0,
            motion_min_px: 0.3,
            motion_refine_lambda: 200.0,
            fill_lambda_moving: 1000.0,
            stereo: true,
            stereo_min_sideways: 0.9,
            stereo_min_disparity_px: 24.0,
            stereo_confidence: 1.0,
            stereo_hole_weight: 1.0,
            onnx: OnnxParams::default(),
            providers: default_providers(),
            batch_size: 4,
            previews: true,
        }
    }
}

impl DepthParams {
    pub fn validate(&self) -> Result<(), StageError> {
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
        for (k, v) in [("motion_noise_k", self.motion_noise_k), ("motion_min_px", self.motion_min_px), ("fill_lambda_moving", self.fill_lambda_moving), ("stereo_min_disparity_px", self.stereo_min_disparity_px)] {
            if !(v.is_finite() && v > 0.0) {
                return bad(format!("{k} must be > 0, got {v}"));
            }
        }
        if !(self.motion_refine_lambda.is_finite() && self.motion_refine_lambda >= 0.0) {
            return bad("motion_refine_lambda must be ≥ 0".into());
        }
        for (k, v) in [("stereo_min_sideways", self.stereo_min_sideways), ("stereo_confidence", self.stereo_confidence), ("stereo_hole_weight", self.stereo_hole_weight)] {
            if !(0.0..=1.0).contains(&v) {
                return bad(format!("{k} must be in [0, 1], got {v}"));
            }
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
}

impl Stage for Depth {
    fn name(&self) -> &'static str {
        "depth"
    }
    fn version(&self) -> u32 {
        2
    }
    fn inputs(&self) -> &'static [&'static str] {
        &["frames", "sfm"]
    }
    fn file_inputs(&self) -> &'static [&'static str] {
        &["depth_model"]
    }
    fn default_params(&self) -> Value {
        serde_json::to_value(DepthParams::default()).expect("params serialise")
    }
    fn uses_python(&self) -> bool {
        true
    }
    fn about(&self) -> &'static str {
        "per-frame disparity: a monocular ONNX model, or triangulated flow against the SfM poses"
    }
    fn run(&self, ctx: &StageContext) -> Result<(), StageError> {
        let p: DepthParams = ctx.params()?;
        p.validate()?;
        if p.method == "onnx" && ctx.file("depth_model").is_none() {
            return Err(StageError::Params("depth: method=onnx needs a model (--depth-model FILE.onnx)".into()));
        }
        check_model_file("depth", ctx, "depth_model")?;
        ctx.run_worker("depth", &serde_json::to_value(&p).expect("params serialise"))?;
        Ok(())
    }
}
