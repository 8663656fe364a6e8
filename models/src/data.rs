//! The training data, as plain Rust types (no files of the pipeline).

use crate::camera::{Intrinsics, Mat4};
use crate::error::{Error, Result};

/// One video frame with its camera and optional priors. Images are row-major, pixel (x, y) at
/// index y·W + x.
#[derive(Debug, Clone, Default)]
pub struct Frame {
    /// H·W·3 in [0, 1].
    pub rgb: Vec<f32>,
    /// Camera-to-world, OpenGL axes, in the user's world frame.
    pub c2w: Mat4,
    /// Normalised time in [0, 1] (first frame 0, last frame 1).
    pub time: f32,
    /// Monocular disparity (H·W), any scale and shift.
    pub disparity: Option<Vec<f32>>,
    /// Optical flow to frame i+1 in pixels (H·W·2, (dx, dy)).
    pub flow_fwd: Option<Vec<f32>>,
    /// Optical flow to frame i−1 in pixels.
    pub flow_bwd: Option<Vec<f32>>,
    /// Flow validity (H·W, 0..1); all valid when absent.
    pub flow_fwd_mask: Option<Vec<f32>>,
    pub flow_bwd_mask: Option<Vec<f32>>,
    /// Moving pixels (H·W); used only to hard-mine rays early in training.
    pub motion_mask: Option<Vec<bool>>,
    /// This camera's near/far scene bounds, if known (LLFF per-image bounds).
    pub near_far: Option<[f32; 2]>,
}

/// A video: shared pinhole intrinsics, scene bounds, frames in time order.
#[derive(Debug, Clone, Default)]
pub struct Dataset {
    pub width: usize,
    pub height: usize,
    /// The pinhole intrinsics every frame shares.
    pub intrinsics: Intrinsics,
    /// Scene depth bounds (camera space, user units) over all cameras.
    pub near: f32,
    pub far: f32,
    pub frames: Vec<Frame>,
    /// Forward-facing scene: sample in NDC (the paper's setting). Default true via `new`.
    pub ndc: bool,
}

impl Dataset {
    /// A forward-facing (NDC) dataset.
    #[allow(clippy::too_many_arguments)]
    pub fn new(width: usize, height: usize, fx: f32, fy: f32, cx: f32, cy: f32, near: f32, far: f32, frames: Vec<Frame>) -> Self {
        Self { width, height, intrinsics: Intrinsics { fx, fy, cx, cy }, near, far, frames, ndc: true }
    }

    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::InvalidDataset(m));
        if self.width == 0 || self.height == 0 {
            return bad("empty image size".into());
        }
        if self.frames.is_empty() {
            return bad("no frames".into());
        }
        let Intrinsics { fx, fy, .. } = self.intrinsics;
        if !(fx > 0.0 && fy > 0.0) {
            return bad(format!("focal lengths must be positive (fx {fx}, fy {fy})"));
        }
        if !(self.near > 0.0 && self.far > self.near) {
            return bad(format!("need 0 < near < far (near {}, far {})", self.near, self.far));
        }
        let n = self.width * self.height;
        let mut last_t = f32::NEG_INFINITY;
        for (i, f) in self.frames.iter().enumerate() {
            if f.rgb.len() != n * 3 {
                return bad(format!("frame {i}: rgb has {} values, want {}", f.rgb.len(), n * 3));
            }
            if f.rgb.iter().any(|v| !v.is_finite()) {
                return bad(format!("frame {i}: non-finite rgb"));
            }
            if f.c2w.iter().flatten().any(|v| !v.is_finite()) {
                return bad(format!("frame {i}: non-finite pose"));
            }
            if !(f.time.is_finite() && f.time >= last_t) {
                return bad(format!("frame {i}: times must be finite and non-decreasing"));
            }
            last_t = f.time;
            let check = |name: &str, len: Option<usize>, want: usize| -> Result<()> {
                match len {
                    Some(l) if l != want => Err(Error::InvalidDataset(format!("frame {i}: {name} has {l} values, want {want}"))),
                    _ => Ok(()),
                }
            };
            check("disparity", f.disparity.as_ref().map(|v| v.len()), n)?;
            check("flow_fwd", f.flow_fwd.as_ref().map(|v| v.len()), n * 2)?;
            check("flow_bwd", f.flow_bwd.as_ref().map(|v| v.len()), n * 2)?;
            check("flow_fwd_mask", f.flow_fwd_mask.as_ref().map(|v| v.len()), n)?;
            check("flow_bwd_mask", f.flow_bwd_mask.as_ref().map(|v| v.len()), n)?;
            check("motion_mask", f.motion_mask.as_ref().map(|v| v.len()), n)?;
        }
        Ok(())
    }

    /// Per-camera near bounds (the frame's own, or the scene's).
    pub fn nears(&self) -> Vec<f32> {
        self.frames.iter().map(|f| f.near_far.map(|b| b[0]).unwrap_or(self.near)).collect()
    }
}
