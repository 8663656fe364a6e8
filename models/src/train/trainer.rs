//! The model being trained and the dataset prepared for it: frames with their normalised poses
//! and neighbour times, and the geometry every loss term shares (scene-flow cutoff, Euclidean
//! flow, projection into a frame, expected disparity).

use candle_core::{DType, Device, Tensor};
use rand::rngs::StdRng;
use rand_distr::{Distribution, Normal};

use crate::camera::{invert_rigid, mat4_tensor, Intrinsics, Mat4, NdcSpace, SceneNormalization};
use crate::config::TrainConfig;
use crate::data::Dataset;
use crate::error::Result;
use crate::kernel::{BlurKernel, FixedLens};
use crate::scene::{to_world, Evaluated, RaySet, SceneModel, Warped};

/// The normalisation `train` uses for a dataset (LLFF recentring and scaling; NDC with near 1,
/// widened by up to `max_widening` per axis to cover every training camera's rays).
pub fn scene_normalization(dataset: &Dataset, max_widening: f32) -> SceneNormalization {
    let poses: Vec<Mat4> = dataset.frames.iter().map(|f| f.c2w).collect();
    let k = dataset.intrinsics;
    let ndc = dataset.ndc.then_some(NdcSpace { width: dataset.width as f32, height: dataset.height as f32, fx: k.fx, fy: k.fy, near: 1.0 });
    let far = dataset.frames.iter().filter_map(|f| f.near_far.map(|b| b[1])).fold(dataset.far, f32::max);
    let mut norm = SceneNormalization::from_poses(&poses, &dataset.nears(), far, ndc);
    norm.cover_cameras(&poses, k, (dataset.width, dataset.height), max_widening);
    norm
}

/// A training frame as the losses use it: its normalised pose, its network time and its
/// neighbours' (extrapolated past the ends of the clip), and the pixels of its motion mask.
pub(super) struct PreparedFrame {
    pub(super) c2w: Tensor,   // (4, 4) normalised
    pub(super) w2c: Mat4,     // normalised
    pub(super) t: f32,        // network time in [−1, 1]
    pub(super) t_prev: f32,
    pub(super) t_post: f32,
    /// t ± 2 frames (the chain term).
    pub(super) t_pp: f32,
    pub(super) t_nn: f32,
    pub(super) motion_pixels: Vec<u32>,
}

/// The dataset, the config and the model of one training run.
pub(super) struct Trainer<'a> {
    pub(super) cfg: &'a TrainConfig,
    pub(super) data: &'a Dataset,
    pub(super) norm: SceneNormalization,
    pub(super) intr: Intrinsics,
    pub(super) frames: Vec<PreparedFrame>,
    pub(super) model: SceneModel,
    pub(super) device: Device,
}

impl<'a> Trainer<'a> {
    pub(super) fn new(data: &'a Dataset, cfg: &'a TrainConfig, device: &Device) -> Result<Self> {
        let norm = scene_normalization(data, cfg.ndc_widening);
        let n = data.frames.len();
        let times: Vec<f32> = data.frames.iter().map(|f| 2.0 * f.time - 1.0).collect();
        let dt = if n > 1 { (times[n - 1] - times[0]) / (n - 1) as f32 } else { 0.0 };
        let mut frames = Vec::with_capacity(n);
        for (i, f) in data.frames.iter().enumerate() {
            let c2w = norm.normalize_c2w(&f.c2w);
            let motion_pixels = f
                .motion_mask
                .as_ref()
                .map(|m| m.iter().enumerate().filter(|(_, &b)| b).map(|(j, _)| j as u32).collect())
                .unwrap_or_default();
            frames.push(PreparedFrame {
                c2w: mat4_tensor(&c2w, device)?,
                w2c: invert_rigid(&c2w),
                t: times[i],
                t_prev: if i > 0 { times[i - 1] } else { times[i] - dt },
                t_post: if i + 1 < n { times[i + 1] } else { times[i] + dt },
                t_pp: if i > 1 { times[i - 2] } else { times[i] - 2.0 * dt },
                t_nn: if i + 2 < n { times[i + 2] } else { times[i] + 2.0 * dt },
                motion_pixels,
            });
        }
        let model = SceneModel::new(cfg, n, (data.width, data.height), norm.grid_size(data.width, data.height), device)?;
        Ok(Self { cfg, data, norm, intr: data.intrinsics, frames, model, device: device.clone() })
    }

    /// The thin lens being learned: its CoC scale and every frame's focus (None for other
    /// kernels and a lens held fixed).
    pub(super) fn learned_lens(&self) -> Result<Option<FixedLens>> {
        match &self.model.kernel {
            Some(BlurKernel::ThinLens(k)) if self.cfg.kernel.lens.is_none() => {
                let per_frame = (0..self.frames.len()).map(|f| k.lens(f)).collect::<Result<Vec<_>>>()?;
                Ok(Some(FixedLens { coc_px: per_frame.first().map_or(0.0, |l| l.0), focus: per_frame.iter().map(|l| l.1).collect() }))
            }
            _ => Ok(None),
        }
    }

    /// Gaussian noise (n, 1) added to the raw densities in training; None when `raw_noise_std` is 0.
    pub(super) fn noise(&self, rng: &mut StdRng, n: usize) -> Result<Option<Tensor>> {
        if self.cfg.raw_noise_std <= 0.0 {
            return Ok(None);
        }
        let d = Normal::new(0.0f32, self.cfg.raw_noise_std as f32).expect("valid std");
        let v: Vec<f32> = (0..n).map(|_| d.sample(rng)).collect();
        Ok(Some(Tensor::from_vec(v, (n, 1), &self.device)?))
    }

    /// Scene flow zeroed beyond the NDC depth cutoff: sf (M·S, 3), pts (M·S, 3).
    pub(super) fn cut_far_flow(&self, sf: &Tensor, pts: &Tensor) -> Result<Tensor> {
        if self.norm.ndc.is_none() {
            return Ok(sf.clone());
        }
        let keep = pts.narrow(1, 2, 1)?.le(self.cfg.sf_far_cutoff as f64)?.to_dtype(DType::F32)?;
        Ok(sf.broadcast_mul(&keep)?)
    }

    /// Scene flow in the normalised Euclidean world: to_world(x + sf) − to_world(x), (M, S, 3).
    pub(super) fn euclidean_flow(&self, pts: &Tensor, sf: &Tensor, m: usize, s: usize) -> Result<Tensor> {
        let a = to_world(&(pts + sf)?, &self.norm)?;
        let b = to_world(pts, &self.norm)?;
        Ok((a - b)?.reshape((m, s, 3))?)
    }

    /// Project normalised-world points (R, 3) into frame `j`: pixel coordinates (R, 2).
    pub(super) fn project(&self, pts: &Tensor, j: usize) -> Result<Tensor> {
        let w2c = mat4_tensor(&self.frames[j].w2c, &self.device)?;
        let rot_t = w2c.narrow(0, 0, 3)?.narrow(1, 0, 3)?.t()?;
        let trans = w2c.narrow(0, 0, 3)?.narrow(1, 3, 1)?.t()?;
        let cam = pts.matmul(&rot_t)?.broadcast_add(&trans)?;
        let depth = cam.narrow(1, 2, 1)?.neg()?.maximum(1e-3)?; // −Z, kept positive
        let u = (cam.narrow(1, 0, 1)? / &depth)?.affine(self.intr.fx as f64, self.intr.cx as f64)?;
        let v = (cam.narrow(1, 1, 1)? / &depth)?.affine(-self.intr.fy as f64, self.intr.cy as f64)?;
        Ok(Tensor::cat(&[u, v], 1)?)
    }

    /// Expected disparity near/z of renders with per-sample weights w (R, S) at sample depths z
    /// (R, S): NDC depth t is 1 − ndc_near/z; the thin lens measures disparity from `norm.near`.
    pub(super) fn disparity(&self, w: &Tensor, z: &Tensor) -> Result<Tensor> {
        let d = match &self.norm.ndc {
            Some(ndc) => z.affine(-(self.norm.near / ndc.near) as f64, (self.norm.near / ndc.near) as f64)?,
            None => z.recip()?.affine(self.norm.near as f64, 0.0)?,
        };
        Ok((w * d)?.sum_keepdim(1)?)
    }

    /// `rays` evaluated at the neighbouring times, moved there by their own scene flow.
    pub(super) fn warped_pair(&self, rays: &RaySet, ev: &Evaluated, pf: &PreparedFrame, noise: Option<&Tensor>) -> Result<(Warped, Warped)> {
        let pts = rays.flat_pts()?;
        let fwd = self.cut_far_flow(&ev.dy.sf_fwd, &pts)?;
        let bwd = self.cut_far_flow(&ev.dy.sf_bwd, &pts)?;
        self.model.evaluate_warped_pair(rays, (&(&pts + fwd)?, pf.t_post), (&(&pts + bwd)?, pf.t_prev), noise)
    }
}
