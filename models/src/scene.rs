//! The scene model: static field, dynamic field and blur kernel, and their evaluation on rays.

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarMap;

use crate::camera::{camera_rays, intervals, ndc_rays, ndc_to_world, points_along, view_dirs, Intrinsics, SceneNormalization};
use crate::config::{Ablation, TrainConfig};
use crate::error::{Error, Result};
use crate::field::{DynamicField, DynamicSample, Representation, StaticField};
use crate::kernel::{BlurKernel, DiskKernel, KernelKind, SparseKernel, ThinLensKernel};
use crate::params::ParamBuilder;
use crate::render::{alpha_from_density, volume_render_blended, Composite};

/// All trainable parts of D²RF. At least one field exists: without the static field
/// (`no-static`) the dynamic one renders everything, without the dynamic field (`static_only`)
/// the static one does.
pub struct SceneModel {
    pub varmap: VarMap,
    pub statics: Option<StaticField>,
    pub dynamic: Option<DynamicField>,
    pub kernel: Option<BlurKernel>,
}

impl SceneModel {
    /// The fields' smoothness penalty ([`crate::field::Field::roughness`]), summed.
    pub fn roughness(&self) -> Result<Option<Tensor>> {
        let st = match &self.statics {
            Some(f) => f.roughness()?,
            None => None,
        };
        let dy = match &self.dynamic {
            Some(f) => f.roughness()?,
            None => None,
        };
        Ok(match (st, dy) {
            (Some(a), Some(b)) => Some((a + b)?),
            (a, b) => a.or(b),
        })
    }

    /// Built in a fixed order from `cfg.seed`, so the same config gives the same initial weights.
    /// `size`: the training images' pixels; `grid`: the span the planes cover, in those pixels
    /// ([`crate::camera::SceneNormalization::grid_size`]).
    pub fn new(cfg: &TrainConfig, frames: usize, size: (usize, usize), grid: (usize, usize), device: &Device) -> Result<Self> {
        let varmap = VarMap::new();
        Self::build(ParamBuilder::new(&varmap, cfg.seed, device), varmap, cfg, frames, size, grid)
    }

    /// The same model for inference only ([`ParamBuilder::frozen`]): load its `varmap`, then
    /// evaluate it without a graph; nothing can be trained through it.
    pub fn frozen(cfg: &TrainConfig, frames: usize, size: (usize, usize), grid: (usize, usize), device: &Device) -> Result<Self> {
        let varmap = VarMap::new();
        Self::build(ParamBuilder::frozen(&varmap, cfg.seed, device), varmap, cfg, frames, size, grid)
    }

    fn build(pb: ParamBuilder, varmap: VarMap, cfg: &TrainConfig, frames: usize, (width, _): (usize, usize), grid: (usize, usize)) -> Result<Self> {
        let planes = cfg.representation == Representation::Planes;
        let res = cfg.planes.resolution(grid.0, grid.1, frames);
        let statics = match (cfg.ablation.uses_static(), planes) {
            (false, _) => None,
            (true, false) => Some(StaticField::mlp(pb.pp("static"), &cfg.static_field, cfg.density, !cfg.static_only)?),
            (true, true) => Some(StaticField::planes(pb.pp("static"), &cfg.planes, res, cfg.density, !cfg.static_only)?),
        };
        let dynamic = match (cfg.static_only, planes) {
            (true, _) => None,
            (false, true) => Some(DynamicField::planes(pb.pp("dynamic"), &cfg.planes, res, cfg.density)?),
            (false, false) => Some(DynamicField::mlp(pb.pp("dynamic"), &cfg.dynamic_field, cfg.density)?),
        };
        let kernel = match cfg.ablation {
            Ablation::NoDefocus => None,
            Ablation::NoKernelOpt => Some(BlurKernel::Disk(DiskKernel::new(pb.pp("kernel"), &cfg.kernel, frames, width)?)),
            _ if cfg.kernel.kind == KernelKind::ThinLens => Some(BlurKernel::ThinLens(ThinLensKernel::new(pb.pp("kernel"), &cfg.kernel, frames, width)?)),
            _ => Some(BlurKernel::Sparse(SparseKernel::new(pb.pp("kernel"), &cfg.kernel, frames, width)?)),
        };
        Ok(Self { varmap, statics, dynamic, kernel })
    }

    /// Every trainable variable with its checkpoint name, sorted by name.
    pub fn named_vars(&self) -> Vec<(String, Var)> {
        let data = self.varmap.data().lock().expect("varmap lock");
        let mut v: Vec<(String, Var)> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }
}

/// Samples along M rays.
#[derive(Debug, Clone)]
pub struct RaySet {
    pub pts: Tensor,   // (M, S, 3) in NDC (or the normalised world without NDC)
    pub dirs: Tensor,  // (M, 3) unit world directions (the fields' view input)
    pub z: Tensor,     // (M, S) sample depths along the (NDC) ray
    pub dists: Tensor, // (M, S) interval lengths
}

impl RaySet {
    pub fn rays(&self) -> usize {
        self.pts.dim(0).unwrap_or(0)
    }
    pub fn samples(&self) -> usize {
        self.pts.dim(1).unwrap_or(0)
    }
    /// Points flattened to (M·S, 3).
    pub fn flat_pts(&self) -> Result<Tensor> {
        Ok(self.pts.reshape((self.rays() * self.samples(), 3))?)
    }
    /// Directions repeated per sample, (M·S, 3).
    pub fn flat_dirs(&self) -> Result<Tensor> {
        let (m, s) = (self.rays(), self.samples());
        Ok(self.dirs.unsqueeze(1)?.broadcast_as((m, s, 3))?.reshape((m * s, 3))?)
    }
}

/// Rays through `pix` (M, 2) (+ origin `shift`) of a camera with normalised c2w (4, 4), sampled at
/// depths `z` (M, S).
pub fn ray_set(pix: &Tensor, shift: Option<&Tensor>, k: Intrinsics, c2w: &Tensor, norm: &SceneNormalization, z: &Tensor) -> Result<RaySet> {
    let (o, d) = camera_rays(pix, shift, k, c2w)?;
    let dirs = view_dirs(&d)?;
    let (o, d) = match &norm.ndc {
        Some(ndc) => ndc_rays(&o, &d, ndc)?,
        None => (o, d),
    };
    let pts = points_along(&o, &d, z)?;
    let dists = intervals(z, &d)?;
    Ok(RaySet { pts, dirs, z: z.clone(), dists })
}

/// Points of the sampling space → the normalised world (NDC → Euclidean, or identity).
pub fn to_world(pts: &Tensor, norm: &SceneNormalization) -> Result<Tensor> {
    match &norm.ndc {
        Some(ndc) => ndc_to_world(pts, ndc),
        None => Ok(pts.clone()),
    }
}

/// Field outputs on a ray set, reshaped per ray. With one field (`no-static` or `static_only`)
/// its outputs are the `_dy` ones and there is no blend; a static-only model's scene flow and
/// disocclusion weights are zero.
#[derive(Debug, Clone)]
pub struct Evaluated {
    pub rgb_st: Option<Tensor>, // (M, S, 3)
    pub alpha_st: Option<Tensor>, // (M, S)
    pub blend: Tensor,          // (M, S) dynamic share (1 with one field)
    pub rgb_dy: Tensor,         // (M, S, 3)
    pub alpha_dy: Tensor,       // (M, S)
    pub dy: DynamicSample,      // flat (M·S, …)
}

/// The render both fields make together (the blend, eq. 13–15), or the dynamic field's alone
/// where there is no static one.
#[derive(Debug, Clone)]
pub struct Blended {
    pub rgb: Tensor,           // (M, 3)
    pub weights: Tensor,       // (M, S) compositing weights of both fields
    pub dynamic_share: Tensor, // (M, 1) Σ of the dynamic field's weights
    pub acc: Tensor,           // (M, 1) Σ weights
}

impl Evaluated {
    /// The blended render; `dy` is the dynamic field's own (`volume_render` of `alpha_dy`, `rgb_dy`).
    pub fn blended(&self, dy: &Composite) -> Result<Blended> {
        Ok(match (&self.alpha_st, &self.rgb_st) {
            (Some(a_st), Some(c_st)) => {
                let bl = volume_render_blended(&self.alpha_dy, &self.rgb_dy, a_st, c_st, &self.blend)?;
                let w_dy = bl.w_dy.sum_keepdim(1)?;
                let acc = (&w_dy + bl.w_st.sum_keepdim(1)?)?;
                Blended { rgb: bl.rgb, weights: (&bl.w_dy + &bl.w_st)?, dynamic_share: w_dy, acc }
            }
            _ => Blended { rgb: dy.rgb.clone(), weights: dy.weights.clone(), dynamic_share: dy.acc.clone(), acc: dy.acc.clone() },
        })
    }
}

/// Dynamic outputs at warped points, per ray.
#[derive(Debug, Clone)]
pub struct Warped {
    pub rgb: Tensor,   // (M, S, 3)
    pub alpha: Tensor, // (M, S)
    pub dy: DynamicSample,
}

fn time_tensor(n: usize, t: f32, device: &Device) -> Result<Tensor> {
    Ok(Tensor::full(t, (n, 1), device)?)
}

impl SceneModel {
    /// Both fields at the samples of `rays` at network time `t` ∈ [−1, 1]; `noise` (M·S, 1).
    pub fn evaluate(&self, rays: &RaySet, t: f32, noise: Option<&Tensor>) -> Result<Evaluated> {
        let (m, s) = (rays.rays(), rays.samples());
        let pts = rays.flat_pts()?;
        let dirs = rays.flat_dirs()?;
        let (Some(dynamic), statics) = (&self.dynamic, &self.statics) else {
            return self.evaluate_static_only(rays, &pts, &dirs, noise);
        };
        let dy = dynamic.forward(&pts, &dirs, &time_tensor(m * s, t, pts.device())?, noise)?;
        let alpha_dy = alpha_from_density(&dy.sigma.reshape((m, s))?, &rays.dists)?;
        let rgb_dy = dy.rgb.reshape((m, s, 3))?;
        let (rgb_st, alpha_st, blend) = match statics {
            Some(st) => {
                let out = st.forward(&pts, &dirs, noise)?;
                let a = alpha_from_density(&out.sigma.reshape((m, s))?, &rays.dists)?;
                (Some(out.rgb.reshape((m, s, 3))?), Some(a), out.blend.reshape((m, s))?)
            }
            None => (None, None, Tensor::ones((m, s), DType::F32, pts.device())?),
        };
        Ok(Evaluated { rgb_st, alpha_st, blend, rgb_dy, alpha_dy, dy })
    }

    /// The static field as the only one (`static_only`): still scene flow, nothing disoccluded.
    fn evaluate_static_only(&self, rays: &RaySet, pts: &Tensor, dirs: &Tensor, noise: Option<&Tensor>) -> Result<Evaluated> {
        let (m, s) = (rays.rays(), rays.samples());
        let st = self.statics.as_ref().ok_or_else(|| Error::InvalidConfig("a scene model needs a field".into()))?;
        let out = st.forward(pts, dirs, noise)?;
        let alpha = alpha_from_density(&out.sigma.reshape((m, s))?, &rays.dists)?;
        let still = Tensor::zeros((m * s, 3), DType::F32, pts.device())?;
        let none = Tensor::zeros((m * s, 1), DType::F32, pts.device())?;
        Ok(Evaluated {
            rgb_st: None,
            alpha_st: None,
            blend: Tensor::ones((m, s), DType::F32, pts.device())?,
            rgb_dy: out.rgb.reshape((m, s, 3))?,
            alpha_dy: alpha,
            dy: DynamicSample { rgb: out.rgb, sigma: out.sigma, sf_bwd: still.clone(), sf_fwd: still, prob_bwd: none.clone(), prob_fwd: none },
        })
    }

    /// The dynamic field (an error for a static-only model, which has none to warp).
    fn dynamic_field(&self) -> Result<&DynamicField> {
        self.dynamic.as_ref().ok_or_else(|| Error::InvalidConfig("a static-only model has no dynamic field to evaluate at other times".into()))
    }

    /// The dynamic field at warped points `pts` (M·S, 3) at time `t`, with the intervals of `rays`.
    pub fn evaluate_warped(&self, rays: &RaySet, pts: &Tensor, t: f32, noise: Option<&Tensor>) -> Result<Warped> {
        let (m, s) = (rays.rays(), rays.samples());
        let dirs = rays.flat_dirs()?;
        let dy = self.dynamic_field()?.forward(pts, &dirs, &time_tensor(m * s, t, pts.device())?, noise)?;
        let alpha = alpha_from_density(&dy.sigma.reshape((m, s))?, &rays.dists)?;
        Ok(Warped { rgb: dy.rgb.reshape((m, s, 3))?, alpha, dy })
    }

    /// The dynamic field at two warped point sets (each M·S, 3) at times `t_a` and `t_b`, as one
    /// field evaluation (one pass over each grid or weight matrix instead of two); same results
    /// as two [`SceneModel::evaluate_warped`] calls.
    pub fn evaluate_warped_pair(&self, rays: &RaySet, (pts_a, t_a): (&Tensor, f32), (pts_b, t_b): (&Tensor, f32), noise: Option<&Tensor>) -> Result<(Warped, Warped)> {
        let (m, s) = (rays.rays(), rays.samples());
        let n = m * s;
        let dev = pts_a.device();
        let dirs = rays.flat_dirs()?;
        let time = Tensor::cat(&[time_tensor(n, t_a, dev)?, time_tensor(n, t_b, dev)?], 0)?;
        let noise = match noise {
            Some(z) => Some(Tensor::cat(&[z, z], 0)?),
            None => None,
        };
        let dy = self.dynamic_field()?.forward(&Tensor::cat(&[pts_a, pts_b], 0)?, &Tensor::cat(&[&dirs, &dirs], 0)?, &time, noise.as_ref())?;
        let part = |i: usize| -> Result<Warped> {
            let cut = |x: &Tensor| x.narrow(0, i * n, n);
            let dy = DynamicSample {
                rgb: cut(&dy.rgb)?,
                sigma: cut(&dy.sigma)?,
                sf_bwd: cut(&dy.sf_bwd)?,
                sf_fwd: cut(&dy.sf_fwd)?,
                prob_bwd: cut(&dy.prob_bwd)?,
                prob_fwd: cut(&dy.prob_fwd)?,
            };
            let alpha = alpha_from_density(&dy.sigma.reshape((m, s))?, &rays.dists)?;
            Ok(Warped { rgb: dy.rgb.reshape((m, s, 3))?, alpha, dy })
        };
        Ok((part(0)?, part(1)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::field::Representation;

    /// A frozen model loaded from a trainable one's weights evaluates the same, and records no
    /// graph (so a render keeps no intermediates alive).
    #[test]
    fn a_frozen_model_evaluates_like_the_trainable_one_without_a_graph() {
        let dev = Device::Cpu;
        let cfg = TrainConfig { representation: Representation::Planes, ..TrainConfig::preset("smoke").unwrap() };
        let model = SceneModel::new(&cfg, 4, (16, 12), (16, 12), &dev).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("w.safetensors");
        model.varmap.save(&file).unwrap();
        let frozen = SceneModel::frozen(&TrainConfig { seed: cfg.seed + 1, ..cfg.clone() }, 4, (16, 12), (16, 12), &dev).unwrap();
        let mut vm = frozen.varmap.clone();
        vm.load(&file).unwrap();
        let (m, s) = (5, 6);
        let pts = Tensor::rand(-1f32, 1.0, (m, s, 3), &dev).unwrap();
        let dirs = Tensor::rand(-1f32, 1.0, (m, 3), &dev).unwrap();
        let z = Tensor::rand(0f32, 1.0, (m, s), &dev).unwrap();
        let rays = RaySet { pts, dirs, z: z.clone(), dists: z };
        let (a, b) = (model.evaluate(&rays, 0.25, None).unwrap(), frozen.evaluate(&rays, 0.25, None).unwrap());
        assert!(a.rgb_dy.track_op() && !b.rgb_dy.track_op() && !b.alpha_dy.track_op());
        let d = (&a.rgb_dy - &b.rgb_dy).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(d == 0.0, "the loaded weights differ by {d}");
    }

    /// One batched evaluation of two warped point sets equals two separate evaluations.
    #[test]
    fn warped_pair_equals_two_warped_evaluations() {
        let dev = Device::Cpu;
        for representation in [Representation::Mlp, Representation::Planes] {
            let cfg = TrainConfig { representation, ..TrainConfig::preset("smoke").unwrap() };
            let model = SceneModel::new(&cfg, 4, (16, 12), (16, 12), &dev).unwrap();
            let (m, s) = (5, 6);
            let pts = Tensor::rand(-1f32, 1.0, (m, s, 3), &dev).unwrap();
            let dirs = Tensor::rand(-1f32, 1.0, (m, 3), &dev).unwrap();
            let z = Tensor::rand(0f32, 1.0, (m, s), &dev).unwrap();
            let rays = RaySet { pts, dirs, z: z.clone(), dists: z };
            let a = Tensor::rand(-1f32, 1.0, (m * s, 3), &dev).unwrap();
            let b = Tensor::rand(-1f32, 1.0, (m * s, 3), &dev).unwrap();
            let noise = Tensor::rand(0f32, 1.0, (m * s, 1), &dev).unwrap();
            let (pa, pb) = model.evaluate_warped_pair(&rays, (&a, -0.5), (&b, 0.25), Some(&noise)).unwrap();
            let qa = model.evaluate_warped(&rays, &a, -0.5, Some(&noise)).unwrap();
            let qb = model.evaluate_warped(&rays, &b, 0.25, Some(&noise)).unwrap();
            for (x, y) in [(&pa.rgb, &qa.rgb), (&pa.alpha, &qa.alpha), (&pb.rgb, &qb.rgb), (&pb.alpha, &qb.alpha), (&pb.dy.sf_fwd, &qb.dy.sf_fwd), (&pa.dy.prob_bwd, &qa.dy.prob_bwd)] {
                let d = (x - y).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
                assert!(d < 1e-5, "{representation:?}: differs by {d}");
            }
        }
    }
}
