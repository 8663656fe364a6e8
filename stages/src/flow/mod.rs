//! `flow` stage: forward and backward optical flow between consecutive frames, with NSFF's
//! forward-backward consistency masks.
//!
//! Reads the `frames` artifact; optional file `flow_model` (an ONNX model, two images in, flow out).
//! Writes `flow/000000_fwd.npy` (frame 0→1), `flow/000001_bwd.npy` (frame 1→0), H×W×2 float32 pixels
//! at the frames' resolution; `flow/<same>_mask.png` (255 = consistent:
//! `|f + b(x+f)| < α(|f| + |b(x+f)|) + β`); colour-wheel previews in `flow_preview/`; `summary.json`.
//! The work is done by the Python worker `flow` (OpenCV / onnxruntime), pairs in parallel threads.

use std::path::{Path, PathBuf};

use d2rf_pipeline::{Stage, StageContext, StageError};
use serde::{Deserialize, Deserializer, Serialize};
use serde_json::Value;

use crate::common::onnx::{check_model_file, default_providers, resolve_method, OnnxParams};
use crate::common::opencv::DisParams;
use crate::common::params::{resolve_params, PlanFiles, StageParams};

pub struct Flow;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct FlowParams {
    /// auto (ONNX if `--flow-model` is given, else dis; the plan resolves it) | onnx | dis |
    /// farneback | deepflow | rlof | tvl1.
    pub method: String,
    /// Classical flow is computed at this scale of the frames and rescaled back (u·W/w, v·H/h).
    pub scale: f64,
    /// DIS settings; the keys given override `flow_dis_default()`.
    #[serde(default = "flow_dis_default", deserialize_with = "flow_dis")]
    pub dis: DisParams,
    /// With `dis`, the clip is first probed: DIS and DeepFlow on `fallback_probe_pairs` pairs spread
    /// over it, each scored by the share of pixels whose forward and backward flows disagree by ≥
    /// `fill_max_error_px`. Where DIS disagrees on ≥ `fallback_ratio` × DeepFlow's share (its patches
    /// find no unique match: weak or repetitive texture), the whole clip takes DeepFlow, about 20 ×
    /// DIS's time, and the summary says why. 0 = never probe. Chosen on the benchmark suite's tuning
    /// half and Middlebury (`d2rf bench suite`): its Motorcycle pair, where DeepFlow loses, is at 1.42.
    pub fallback_ratio: f64,
    pub fallback_probe_pairs: u32,
    /// NSFF's consistency check: |f + b(x+f)| < alpha·(|f| + |b(x+f)|) + beta.
    pub consistency_alpha: f64,
    pub consistency_beta: f64,
    pub onnx: OnnxParams,
    /// onnxruntime execution providers in order of preference (e.g. CUDAExecutionProvider first on a CUDA build).
    pub providers: Vec<String>,
    /// Write colour-wheel previews.
    pub previews: bool,
    /// Replace the flow of pixels that fail the forward-backward check (occluded, out of view) by an
    /// edge-aware fill of the consistent flow around them (fast global smoother guided by the frame).
    /// The saved consistency masks still mark them. `fill_lambda` is for a 192-px-wide frame and
    /// scales with (width/192)².
    pub fill_inconsistent: bool,
    pub fill_lambda: f64,
    pub fill_sigma: f64,
    /// Also filled: the pixels whose forward-backward error |f + b(x+f)| is ≥ this (px), i.e. the fill
    /// replaces the flow everywhere but where both directions agree closely.
    pub fill_max_error_px: f64,
    /// The fill is solved on a grid at most this wide (px; 0 = the frames' size) and interpolated back.
    pub fill_width: u32,
}

/// The flow stage's DIS: OpenCV's DIS medium (half-resolution patches, stride 3, 25 gradient
/// steps, 15 variational iterations per pyramid level: weak and repetitive textures, where the
/// patches find no match, need the smoothness term to fill them in) followed by 10 × 5 iterations
/// of the full-resolution variational refinement, chosen on the benchmark suite's tuning half
/// (`d2rf bench suite`; 25 iterations per level gain a little more, at over 3 × DIS medium's
/// time). Depth and masks keep `DisParams::default()`.
pub fn flow_dis_default() -> DisParams {
    DisParams { finest_scale: 1, patch_stride: 3, grad_iters: 25, var_iters: 15, refine_iters: 10, ..DisParams::default() }
}

/// `dis` given partially: the missing keys come from `flow_dis_default()`, not `default()`.
fn flow_dis<'de, D: Deserializer<'de>>(d: D) -> Result<DisParams, D::Error> {
    use serde::de::Error;
    let mut v = serde_json::to_value(flow_dis_default()).map_err(D::Error::custom)?;
    match Value::deserialize(d)? {
        Value::Null => {}
        Value::Object(given) => {
            for (k, x) in given {
                v[k] = x;
            }
        }
        other => return Err(D::Error::custom(format!("dis must be an object, got {other}"))),
    }
    serde_json::from_value(v).map_err(D::Error::custom)
}

impl Default for FlowParams {
    fn default() -> Self {
        FlowParams {
            method: "auto".into(),
            scale: 1.0,
            dis: flow_dis_default(),
            fallback_ratio: 1.7,
            fallback_probe_pairs: 3,
            consistency_alpha: 0.5,
            consistency_beta: 0.5,
            onnx: OnnxParams::default(),
            providers: default_providers(),
            previews: true,
            fill_inconsistent: true,
            fill_lambda: 5.0,
            fill_sigma: 8.0,
            fill_max_error_px: 0.5,
            fill_width: 256,
        }
    }
}

pub const FLOW_METHODS: &[&str] = &["auto", "onnx", "dis", "farneback", "deepflow", "rlof", "tvl1"];

impl StageParams for FlowParams {
    fn validate(&self) -> Result<(), StageError> {
        if !FLOW_METHODS.contains(&self.method.as_str()) {
            return Err(StageError::Params(format!("flow: method must be one of {}, got {:?}", FLOW_METHODS.join(", "), self.method)));
        }
        if !(self.scale.is_finite() && (0.1..=4.0).contains(&self.scale)) {
            return Err(StageError::Params(format!("flow: scale must be in [0.1, 4], got {}", self.scale)));
        }
        if !(self.consistency_alpha.is_finite() && self.consistency_alpha >= 0.0 && self.consistency_beta.is_finite() && self.consistency_beta >= 0.0) {
            return Err(StageError::Params("flow: consistency_alpha and consistency_beta must be ≥ 0".into()));
        }
        if !(self.fallback_ratio == 0.0 || (self.fallback_ratio.is_finite() && self.fallback_ratio >= 1.0)) {
            return Err(StageError::Params(format!("flow: fallback_ratio must be 0 (no probe) or ≥ 1, got {}", self.fallback_ratio)));
        }
        if !(1..=32).contains(&self.fallback_probe_pairs) {
            return Err(StageError::Params(format!("flow: fallback_probe_pairs must be in 1..=32, got {}", self.fallback_probe_pairs)));
        }
        if self.providers.is_empty() {
            return Err(StageError::Params("flow: providers must name at least one onnxruntime execution provider".into()));
        }
        if !(self.fill_lambda.is_finite() && self.fill_lambda > 0.0 && self.fill_sigma.is_finite() && self.fill_sigma > 0.0) {
            return Err(StageError::Params("flow: fill_lambda and fill_sigma must be > 0".into()));
        }
        if !(self.fill_max_error_px.is_finite() && self.fill_max_error_px > 0.0) {
            return Err(StageError::Params("flow: fill_max_error_px must be > 0".into()));
        }
        if self.fill_width != 0 && self.fill_width < 16 {
            return Err(StageError::Params("flow: fill_width must be 0 (the frames' size) or ≥ 16".into()));
        }
        self.dis.validate("flow")?;
        self.onnx.validate("flow")
    }

    /// `auto`: the ONNX model when the plan has one (`--flow-model`), else DIS.
    fn resolve(&mut self, files: &PlanFiles) -> Result<(), StageError> {
        resolve_method("flow", &mut self.method, files, "flow_model", "dis")
    }
}

/// The flow artifact's files, as its consumers find them: by frame stem (`000012`),
/// `flow/000012_fwd.npy` (H×W×2 float32 pixels, frame i → i+1), `flow/000012_bwd.npy` (i → i−1) and
/// beside each its consistency mask `…_mask.png` (255 = forward-backward consistent).
pub struct FlowArtifact<'a>(pub &'a Path);

impl FlowArtifact<'_> {
    pub fn fwd(&self, stem: &str) -> PathBuf {
        self.0.join(format!("flow/{stem}_fwd.npy"))
    }
    pub fn bwd(&self, stem: &str) -> PathBuf {
        self.0.join(format!("flow/{stem}_bwd.npy"))
    }
    pub fn fwd_mask(&self, stem: &str) -> PathBuf {
        self.0.join(format!("flow/{stem}_fwd_mask.png"))
    }
    pub fn bwd_mask(&self, stem: &str) -> PathBuf {
        self.0.join(format!("flow/{stem}_bwd_mask.png"))
    }
}

impl Stage for Flow {
    fn name(&self) -> &'static str {
        "flow"
    }
    fn version(&self) -> u32 {
        6
    }
    fn inputs(&self) -> &'static [&'static str] {
        &["frames"]
    }
    fn file_inputs(&self) -> &'static [&'static str] {
        &["flow_model"]
    }
    fn default_params(&self) -> Value {
        FlowParams::default().to_json()
    }
    fn resolve_params(&self, params: &Value, files: &PlanFiles) -> Result<Value, String> {
        resolve_params::<FlowParams>(self.name(), params, files)
    }
    fn python_workers(&self) -> &'static [&'static str] {
        &["flow"]
    }
    fn about(&self) -> &'static str {
        "forward/backward optical flow between consecutive frames + consistency masks (OpenCV DIS… or an ONNX model)"
    }
    fn run(&self, ctx: &StageContext) -> Result<(), StageError> {
        let p: FlowParams = ctx.params()?;
        check_model_file("flow", ctx, "flow_model")?;
        ctx.run_worker_expect("flow", &serde_json::to_value(&p).expect("params serialise"), &WORKER_RESULT)?;
        Ok(())
    }
}

/// What the flow worker must return (its summary).
const WORKER_RESULT: d2rf_pipeline::ResultSchema = d2rf_pipeline::ResultSchema {
    required: &[("pairs", d2rf_pipeline::Kind::Integer), ("width", d2rf_pipeline::Kind::Integer), ("height", d2rf_pipeline::Kind::Integer)],
};

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn partial_dis_keeps_the_flow_defaults() {
        let p: FlowParams = serde_json::from_value(json!({"dis": {"grad_iters": 8}})).unwrap();
        assert_eq!(p.dis, DisParams { grad_iters: 8, ..flow_dis_default() });
        let p: FlowParams = serde_json::from_value(json!({})).unwrap();
        assert_eq!(p, FlowParams::default());
        let p: FlowParams = serde_json::from_value(json!({"dis": null})).unwrap();
        assert_eq!(p.dis, flow_dis_default());
        assert!(serde_json::from_value::<FlowParams>(json!({"dis": {"magic": 1}})).is_err());
        assert!(serde_json::from_value::<FlowParams>(json!({"dis": 3})).is_err());
        // the flow stage refines DIS medium at full resolution; depth and masks keep plain DIS
        assert_eq!((flow_dis_default().finest_scale, flow_dis_default().var_iters, flow_dis_default().refine_iters), (1, 15, 10));
        assert_eq!(DisParams::default().refine_iters, 0);
    }

    #[test]
    fn fill_params_are_checked() {
        assert!(FlowParams::default().validate().is_ok());
        assert!(FlowParams { fill_max_error_px: 0.0, ..FlowParams::default() }.validate().is_err());
        assert!(FlowParams { fill_width: 8, ..FlowParams::default() }.validate().is_err());
        assert!(FlowParams { fill_width: 0, ..FlowParams::default() }.validate().is_ok());
    }
}
