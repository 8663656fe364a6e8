//! A user's ONNX model: its pre-processing settings, the execution providers, the model file check.

use d2rf_pipeline::{StageContext, StageError};
use serde::{Deserialize, Serialize};

use crate::common::params::PlanFiles;

/// Pre-processing of a user's ONNX model. `None` = from the model's metadata (`d2rf.<key>`), else the
/// stage's documented default (see `common/onnx.py`).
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

pub fn default_providers() -> Vec<String> {
    vec!["CPUExecutionProvider".into()]
}

/// Resolves the `method` of a stage that can run a user's model, the plan's file `file`: `auto` is
/// `onnx` when the plan has the file, else `fallback`; `onnx` without it is an error.
pub fn resolve_method(stage: &str, method: &mut String, files: &PlanFiles, file: &str, fallback: &str) -> Result<(), StageError> {
    let model = files.contains_key(file);
    match method.as_str() {
        "auto" => *method = if model { "onnx" } else { fallback }.into(),
        "onnx" if !model => return Err(StageError::Params(format!("{stage}: method=onnx needs a model (--{} FILE.onnx)", file.replace('_', "-")))),
        _ => {}
    }
    Ok(())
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

