//! OpenCV settings more than one stage passes to its worker.

use d2rf_pipeline::StageError;
use serde::{Deserialize, Serialize};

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

