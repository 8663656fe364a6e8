//! A trained model: load it and render sharp views at any camera and time (kernel off, as the
//! paper at test time).

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};

use crate::camera::{invert_rigid, mat4_tensor, pixel_centre, sample_depths, Camera};
use crate::error::{io_err, Error, Result};
use crate::kernel::{BlurKernel, KernelGeometry};
use crate::render::{volume_render, weighted_sum};
use crate::scene::{ray_set, to_world, Blended, SceneModel};
use crate::train::{ModelMeta, FORMAT_VERSION, MODEL_DIR, MODEL_META, MODEL_WEIGHTS};

/// Rendered images, row-major, pixel (x, y) at index y·W + x.
#[derive(Debug, Clone)]
pub struct RenderOutput {
    pub width: usize,
    pub height: usize,
    /// Blended (static + dynamic) colour, H·W·3 in [0, 1].
    pub rgb: Vec<f32>,
    /// Depth along the camera's viewing axis in the user's units, H·W.
    pub depth: Vec<f32>,
    /// Static field alone, H·W·3 (black without a static field).
    pub rgb_static: Vec<f32>,
    /// Dynamic field alone, H·W·3.
    pub rgb_dynamic: Vec<f32>,
    /// Dynamic share of the blended render, Σ T α_dy b, H·W.
    pub dynamic_weight: Vec<f32>,
}

pub struct TrainedModel {
    pub meta: ModelMeta,
    model: SceneModel,
    device: Device,
}

impl TrainedModel {
    /// Load `dir/model.safetensors` + `dir/model.json` (`dir` may also be a training run
    /// directory, whose `model/` is used).
    pub fn load(dir: &Path, device: &Device) -> Result<Self> {
        let dir: PathBuf = if dir.join(MODEL_META).exists() { dir.to_path_buf() } else { dir.join(MODEL_DIR) };
        let mp = dir.join(MODEL_META);
        let meta: ModelMeta = serde_json::from_slice(&std::fs::read(&mp).map_err(io_err(&mp))?)?;
        if meta.format_version != FORMAT_VERSION {
            return Err(Error::BadModel { dir, reason: format!("format version {} (this build reads {FORMAT_VERSION})", meta.format_version) });
        }
        let grid = meta.normalization.grid_size(meta.width, meta.height);
        let model = SceneModel::frozen(&meta.config, meta.cameras.len(), (meta.width, meta.height), grid, device)?;
        let mut vm = model.varmap.clone();
        vm.load(dir.join(MODEL_WEIGHTS))?;
        Ok(Self { meta, model, device: device.clone() })
    }

    /// The learned blur kernel of training frame `frame` at pixel centres `pix` (x, y): for each
    /// pixel its K point offsets (pixels) and weights (Σ = 1). None without a kernel (`no-defocus`).
    #[allow(clippy::type_complexity)]
    pub fn kernel_at(&self, frame: usize, pix: &[[f32; 2]]) -> Result<Option<(Vec<Vec<[f32; 2]>>, Vec<Vec<f32>>)>> {
        let Some(kernel) = &self.model.kernel else { return Ok(None) };
        let flat: Vec<f32> = pix.iter().flatten().copied().collect();
        let t = candle_core::Tensor::from_vec(flat, (pix.len(), 2), &self.device)?;
        let m = &self.meta;
        let geom = KernelGeometry { width: m.width, height: m.height, intr: m.intrinsics, near: m.normalization.near };
        let kr = kernel.forward(frame, &t, &geom, None)?;
        let offsets: Vec<Vec<Vec<f32>>> = kr.offsets.to_vec3()?;
        let offsets = offsets.into_iter().map(|p| p.into_iter().map(|o| [o[0], o[1]]).collect()).collect();
        Ok(Some((offsets, kr.weights.to_vec2()?)))
    }

    /// The thin-lens kernel of training frame `frame`: its CoC scale c (pixels of blur of a point
    /// at the near bound focused at infinity) and focus δ (near / focus depth). None for other kernels.
    pub fn lens(&self, frame: usize) -> Result<Option<(f32, f32)>> {
        match &self.model.kernel {
            Some(BlurKernel::ThinLens(k)) => Ok(Some(k.lens(frame)?)),
            _ => Ok(None),
        }
    }

    /// The i-th training camera (user frame) and its time.
    pub fn training_view(&self, i: usize) -> Option<(Camera, f32)> {
        Some((self.meta.cameras.get(i)?.clone(), *self.meta.times.get(i)?))
    }

    /// Render `camera` (user world frame) at `time` ∈ [0, 1], `chunk` rays at a time (memory is
    /// bounded by chunk · samples, not by the resolution).
    pub fn render(&self, camera: &Camera, time: f32, chunk: usize) -> Result<RenderOutput> {
        let (w, h) = (camera.width, camera.height);
        let n = w * h;
        let chunk = chunk.max(1);
        let norm = &self.meta.normalization;
        let c2w_n = norm.normalize_c2w(&camera.c2w);
        let c2w = mat4_tensor(&c2w_n, &self.device)?;
        let w2c = mat4_tensor(&invert_rigid(&c2w_n), &self.device)?;
        let intr = camera.intrinsics();
        let s = self.meta.config.samples;
        let (near, far) = norm.sample_range();
        let t = 2.0 * time.clamp(0.0, 1.0) - 1.0;
        let mut out = RenderOutput {
            width: w,
            height: h,
            rgb: Vec::with_capacity(n * 3),
            depth: Vec::with_capacity(n),
            rgb_static: Vec::with_capacity(n * 3),
            rgb_dynamic: Vec::with_capacity(n * 3),
            dynamic_weight: Vec::with_capacity(n),
        };
        let mut start = 0;
        while start < n {
            let m = chunk.min(n - start);
            let mut pix = Vec::with_capacity(m * 2);
            for j in start..start + m {
                pix.extend(pixel_centre(j, w));
            }
            let pix = Tensor::from_vec(pix, (m, 2), &self.device)?;
            let z = sample_depths(m, s, near, far, None, &self.device)?;
            let rays = ray_set(&pix, None, intr, &c2w, norm, &z)?;
            let ev = self.model.evaluate(&rays, t, None)?;
            let dy = volume_render(&ev.alpha_dy, &ev.rgb_dy)?;
            let Blended { rgb, weights, dynamic_share: wdy, .. } = ev.blended(&dy)?;
            // A static-only model's one field is the static render, with no dynamic share.
            let static_only = self.model.dynamic.is_none();
            let rgb_st = match (&ev.alpha_st, &ev.rgb_st) {
                (Some(a), Some(c)) => volume_render(a, c)?.rgb,
                _ if static_only => dy.rgb.clone(),
                _ => dy.rgb.zeros_like()?,
            };
            let (rgb_dy, wdy) = if static_only { (dy.rgb.zeros_like()?, wdy.zeros_like()?) } else { (dy.rgb.clone(), wdy) };
            // Depth: the expected sample point, back to the world, along the camera's −z axis.
            let acc = weights.sum_keepdim(1)?.affine(1.0, 1e-10)?;
            let p = weighted_sum(&weights, &rays.pts)?.broadcast_div(&acc)?; // (m, 3)
            let pw = to_world(&p, norm)?;
            let rot_t = w2c.narrow(0, 0, 3)?.narrow(1, 0, 3)?.t()?;
            let tr = w2c.narrow(0, 0, 3)?.narrow(1, 3, 1)?.t()?;
            let cam = pw.matmul(&rot_t)?.broadcast_add(&tr)?;
            let depth = cam.narrow(1, 2, 1)?.neg()?.affine(1.0 / norm.scale, 0.0)?;
            out.rgb.extend(rgb.clamp(0f32, 1f32)?.flatten_all()?.to_vec1::<f32>()?);
            out.depth.extend(depth.flatten_all()?.to_vec1::<f32>()?);
            out.rgb_static.extend(rgb_st.clamp(0f32, 1f32)?.flatten_all()?.to_vec1::<f32>()?);
            out.rgb_dynamic.extend(rgb_dy.clamp(0f32, 1f32)?.flatten_all()?.to_vec1::<f32>()?);
            out.dynamic_weight.extend(wdy.flatten_all()?.to_vec1::<f32>()?);
            start += m;
        }
        Ok(out)
    }
}
