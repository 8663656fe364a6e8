//! `flow` stage: forward and backward optical flow between consecutive frames, with NSFF's
//! forward-backward consistency masks.
//!
//! Reads the `frames` artifact; optional file `flow_model` (an ONNX model, two images in, flow out).
//! Writes `flow/000000_fwd.npy` (frame 0→1), `flow/000001_bwd.npy` (frame 1→0), H×W×2 float32 pixels
//! at the frames' resolution; `flow/<same>_mask.png` (255 = consistent:
//! `|f + b(x+f)| < α(|f| + |b(x+f)|) + β`); colour-wheel previews in `flow_preview/`; `summary.json`.
//! The work is done by the Python worker `flow` (OpenCV / onnxruntime), pairs in parallel threads.

use d2rf_pipeline::{Stage, StageContext, StageError};
use serde::{Deserialize, Deserializer, Serialize};
use serde_json::Value;

/// OpenCV DIS optical flow settings (OpenCV's names), and an optional full-resolution variational
/// refinement of DIS's result (OpenCV's `VariationalRefinement`, with DIS's `var_*` weights).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct DisParams {
    /// Starting preset the other settings modify: ultrafast | fast | medium.
    pub preset: String,
    /// Finest pyramid level used (0 = full resolution).
    pub finest_scale: u32,
    pub patch_size: u32,
    pub patch_stride: u32,
    /// Gradient-descent iterations per patch.
    pub grad_iters: u32,
    /// Variational refinement iterations per scale (0 = off).
    pub var_iters: u32,
    pub var_alpha: f64,
    pub var_delta: f64,
    pub var_gamma: f64,
    pub mean_normalization: bool,
    pub spatial_propagation: bool,
    /// Fixed-point iterations of the variational refinement run on DIS's flow at the frames' full
    /// resolution (0 = off): DIS stops at `finest_scale`, the refinement then solves the
    /// brightness/gradient-constancy energy where the patches could not.
    pub refine_iters: u32,
    /// SOR iterations per fixed-point iteration of that refinement.
    pub refine_sor_iters: u32,
}

impl Default for DisParams {
    fn default() -> Self {
        DisParams {
            preset: "medium".into(),
            finest_scale: 0,
            patch_size: 8,
            patch_stride: 4,
            grad_iters: 12,
            var_iters: 5,
            var_alpha: 20.0,
            var_delta: 5.0,
            var_gamma: 10.0,
            mean_normalization: true,
            spatial_propagation: true,
            refine_iters: 0,
            refine_sor_iters: 5,
        }
    }
}

impl DisParams {
    /// The flow stage's default: OpenCV's DIS medium (half-resolution patches, stride 3, 25
    /// gradient steps) followed by 10 × 5 iterations of the full-resolution variational refinement,
    /// chosen on the benchmark suite's tuning half (`d2rf bench suite`). Depth and masks keep
    /// `default()`.
    pub fn flow_default() -> Self {
        DisParams { finest_scale: 1, patch_stride: 3, grad_iters: 25, refine_iters: 10, ..DisParams::default() }
    }

    pub fn validate(&self, stage: &str) -> Result<(), StageError> {
        if !["ultrafast", "fast", "medium"].contains(&self.preset.as_str()) {
            return Err(StageError::Params(format!("{stage}: dis.preset must be ultrafast, fast or medium, got {:?}", self.preset)));
        }
        if self.finest_scale > 6 || self.patch_size < 2 || self.patch_size > 64 || self.patch_stride < 1 || self.patch_stride > self.patch_size {
            return Err(StageError::Params(format!(
                "{stage}: dis needs finest_scale ≤ 6, 2 ≤ patch_size ≤ 64 and 1 ≤ patch_stride ≤ patch_size"
            )));
        }
        for (k, v) in [("var_alpha", self.var_alpha), ("var_delta", self.var_delta), ("var_gamma", self.var_gamma)] {
            if !v.is_finite() || v < 0.0 {
                return Err(StageError::Params(format!("{stage}: dis.{k} must be a finite number ≥ 0")));
            }
        }
        Ok(())
    }
}

/// Pre-processing of a user's ONNX model. `None` = from the model's metadata (`d2rf.<key>`), else the
/// stage's documented default (see `vision_onnx.py`).
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct OnnxParams {
    /// Long side of the model input for models with dynamic H/W.
    pub input_size: Option<u32>,
    /// Input H and W are rounded to a multiple of this.
    pub multiple_of: Option<u32>,
    /// Per-channel mean and std applied after `scale`: x = (pixel·scale − mean) / std.
    pub mean: Option<Vec<f64>>,
    pub std: Option<Vec<f64>>,
    pub scale: Option<f64>,
    /// rgb | bgr channel order.
    pub color: Option<String>,
    /// nchw | nhwc (detected from the input shape when absent).
    pub layout: Option<String>,
    /// depth: disparity | depth (depth is inverted); flow: flow; seg: classes.
    pub output: Option<String>,
    /// Which output to use when the model has several.
    pub output_name: Option<String>,
}

impl OnnxParams {
    pub fn validate(&self, stage: &str) -> Result<(), StageError> {
        let bad = |m: &str| Err(StageError::Params(format!("{stage}: onnx.{m}")));
        for (k, v) in [("mean", &self.mean), ("std", &self.std)] {
            if let Some(v) = v {
                if v.len() != 3 && v.len() != 1 || v.iter().any(|x| !x.is_finite()) {
                    return bad(&format!("{k} must be 1 or 3 finite numbers"));
                }
            }
        }
        if self.std.as_ref().is_some_and(|s| s.contains(&0.0)) {
            return bad("std must not contain 0");
        }
        if let Some(c) = &self.color {
            if c != "rgb" && c != "bgr" {
                return bad("color must be rgb or bgr");
            }
        }
        if let Some(l) = &self.layout {
            if l != "nchw" && l != "nhwc" {
                return bad("layout must be nchw or nhwc");
            }
        }
        if self.input_size.is_some_and(|s| !(8..=8192).contains(&s)) || self.multiple_of == Some(0) {
            return bad("input_size must be in 8..=8192 and multiple_of ≥ 1");
        }
        Ok(())
    }
}

pub(crate) fn default_providers() -> Vec<String> {
    vec!["CPUExecutionProvider".into()]
}

pub struct Flow;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct FlowParams {
    /// auto (ONNX if `--flow-model` is given, else dis) | onnx | dis | farneback | deepflow | rlof | tvl1.
    pub method: String,
    /// Classical flow is computed at this scale of the frames and rescaled back (u·W/w, v·H/h).
    pub scale: f64,
    /// DIS settings; the keys given override `DisParams::flow_default()`.
    #[serde(default = "DisParams::flow_default", deserialize_with = "flow_dis")]
    pub dis: DisParams,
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

/// `dis` given partially: the missing keys come from `DisParams::flow_default()`, not `default()`.
fn flow_dis<'de, D: Deserializer<'de>>(d: D) -> Result<DisParams, D::Error> {
    use serde::de::Error;
    let mut v = serde_json::to_value(DisParams::flow_default()).map_err(D::Error::custom)?;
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
            dis: DisParams::flow_default(),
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

impl FlowParams {
    pub fn validate(&self) -> Result<(), StageError> {
        if !FLOW_METHODS.contains(&self.method.as_str()) {
            return Err(StageError::Params(format!("flow: method must be one of {}, got {:?}", FLOW_METHODS.join(", "), self.method)));
        }
        if !(self.scale.is_finite() && (0.1..=4.0).contains(&self.scale)) {
            return Err(StageError::Params(format!("flow: scale must be in [0.1, 4], got {}", self.scale)));
        }
        if !(self.consistency_alpha.is_finite() && self.consistency_alpha >= 0.0 && self.consistency_beta.is_finite() && self.consistency_beta >= 0.0) {
            return Err(StageError::Params("flow: consistency_alpha and consistency_beta must be ≥ 0".into()));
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
}

/// Checks that a given model file exists and is readable before starting Python.
pub(crate) fn check_model_file(stage: &str, ctx: &StageContext, key: &str) -> Result<(), StageError> {
    if let Some(p) = ctx.file(key) {
        match std::fs::metadata(p) {
            Ok(m) if m.is_file() => {}
            Ok(_) => return Err(StageError::input(p, format!("{stage}: the {key} is not a file"))),
            Err(e) => return Err(StageError::input(p, format!("{stage}: cannot read the {key}: {e}"))),
        }
    }
    Ok(())
}

impl Stage for Flow {
    fn name(&self) -> &'static str {
        "flow"
    }
    fn version(&self) -> u32 {
        4
    }
    fn inputs(&self) -> &'static [&'static str] {
        &["frames"]
    }
    fn file_inputs(&self) -> &'static [&'static str] {
        &["flow_model"]
    }
    fn default_params(&self) -> Value {
        serde_json::to_value(FlowParams::default()).expect("params serialise")
    }
    fn check_params(&self, params: &Value) -> Result<(), String> {
        crate::check_params(self.name(), params, FlowParams::validate)
    }
    fn uses_python(&self) -> bool {
        true
    }
    fn about(&self) -> &'static str {
        "forward/backward optical flow between consecutive frames + consistency masks (OpenCV DIS… or an ONNX model)"
    }
    fn run(&self, ctx: &StageContext) -> Result<(), StageError> {
        let p: FlowParams = ctx.params()?;
        p.validate()?;
        if p.method == "onnx" && ctx.file("flow_model").is_none() {
            return Err(StageError::Params("flow: method=onnx needs a model (--flow-model FILE.onnx)".into()));
        }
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
        assert_eq!(p.dis, DisParams { grad_iters: 8, ..DisParams::flow_default() });
        let p: FlowParams = serde_json::from_value(json!({})).unwrap();
        assert_eq!(p, FlowParams::default());
        let p: FlowParams = serde_json::from_value(json!({"dis": null})).unwrap();
        assert_eq!(p.dis, DisParams::flow_default());
        assert!(serde_json::from_value::<FlowParams>(json!({"dis": {"magic": 1}})).is_err());
        assert!(serde_json::from_value::<FlowParams>(json!({"dis": 3})).is_err());
        // the flow stage refines DIS medium at full resolution; depth and masks keep plain DIS
        assert_eq!((DisParams::flow_default().finest_scale, DisParams::flow_default().refine_iters), (1, 10));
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
