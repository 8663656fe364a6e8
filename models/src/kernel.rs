//! The sparse deformable blur kernel (paper eq. 9–10; D2RF's `DSKnet`, method-notes §4).
//!
//! Each pixel's defocus is a weighted set of K rays. The kernel points start from a learned
//! per-frame pattern (tanh-bounded to the kernel radius), a small MLP of the encoded pixel position,
//! point and frame embedding predicts a point offset, a ray-origin shift (the rays pivot through
//! camera depth 1) and a weight logit; weights are a softmax over the K points (Σ g_j = 1).
//!
//! `kind = "thin-lens"` replaces the MLP by the thin-lens model the blur physically follows:
//! kernel rays leave a disk-shaped aperture and pivot through the frame's focus plane, so a
//! point at depth z is spread over a disk of radius c·|near/z − δ_t| pixels (paper eq. 4) — the
//! depth dependence comes from the ray geometry, not from a network. Two kinds of parameter: one
//! aperture (`c`, shared by the clip) and one focus disparity per frame (`δ_t`); where the K
//! aperture points lie in training is [`ApertureSampling`].

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::camera::Intrinsics;
use crate::encoding::{encoded_dim, positional_encoding};
use crate::error::Result;
use crate::params::{Init, Linear, ParamBuilder};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct KernelConfig {
    /// Kernel points (paper: 5).
    pub points: usize,
    /// Kernel radius in pixels at `reference_width` (paper: 10 px at 940).
    pub radius_px: f32,
    pub reference_width: f32,
    /// Gaussian jitter of the points in training, pixels at `reference_width` (code: 0.15).
    pub jitter_px: f32,
    pub hidden: usize,
    pub depth: usize,
    /// Per-frame embedding channels (code: 32).
    pub embed_dim: usize,
    /// The kernel model: `sparse` (the paper's learned points) or `thin-lens`.
    pub kind: KernelKind,
    /// Thin lens: how the aperture points are placed in training.
    pub aperture: ApertureSampling,
    /// `aperture = "dense"`: the side of a patch's supervised square, pixels.
    pub patch: usize,
    /// `aperture = "dense"`: the patch margin (the largest CoC radius + ½), pixels at
    /// `reference_width`.
    pub margin_px: f32,
    /// Photometric terms see the blurred render also where the dynamic field renders (the blend's
    /// dynamic share); off compares those pixels with the pinhole render.
    pub dynamic_blur: bool,
    /// Thin lens: a known lens, held fixed instead of learned (None: learned).
    pub lens: Option<FixedLens>,
    /// Thin lens, learned: fitted first by a run of its own, then held fixed (as `lens`) in the
    /// run that trains the fields.
    pub lens_fit: LensFit,
}

/// The thin lens's own run: the config it trains is the main one with the `paired-centre`
/// aperture of `points` points starting at `radius_px`, total variation `tv` on the planes, no
/// frame volume (the volume takes part of the per-frame defocus and the lens comes out too
/// small), no hard-mined rays (the movers pull it smaller too), the blend kept static outside
/// the motion masks (`still`: else the time-dependent dynamic field takes the static scene's
/// per-frame blur and the focus can stay where it started), `dynamic_blur` and the kernel from
/// step 0, c held at its start for the first `hold` steps; only its lens is kept.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct LensFit {
    /// Steps of that run (0: no run of its own; the lens is learned with the fields).
    pub steps: usize,
    /// Its aperture points (even, ≥ 4: two estimates of the centre and K/2 − 1 points).
    pub points: usize,
    /// Its starting CoC radius, pixels at `reference_width` (its aperture's prior scale).
    pub radius_px: f32,
    /// Its total-variation weight (`weights.tv`).
    pub tv: f64,
    /// Its weight on the blend's dynamic share outside the motion masks (`weights.still`).
    pub still: f64,
    /// Steps at the start of the run that learns the thin lens (the fit's, or the one run where
    /// `steps = 0`) during which c stays at its start (`radius_px`) while the fields and the
    /// focus form: learned from step 0, c follows the early, blurry fields down and climbs back
    /// only part of the way.
    pub hold: usize,
}

impl Default for LensFit {
    fn default() -> Self {
        Self { steps: 0, points: 6, radius_px: 30.0, tv: 0.001, still: 0.1, hold: 600 }
    }
}

/// A thin lens given, not learned: the CoC scale c in pixels of the training images and the focus
/// disparity δ_t = near/z_focus ∈ (0, 1) of every frame (see [`ThinLensKernel`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FixedLens {
    pub coc_px: f32,
    pub focus: Vec<f32>,
}

/// Where the thin lens's K aperture points lie in training (at test the kernel is off).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum ApertureSampling {
    /// The centre ray plus K − 1 points at the mid-angles of the annulus sectors outside it.
    #[default]
    Fixed,
    /// The same strata, the points drawn at random each step. The squared error of a K-sample
    /// estimate also penalises its variance, which grows with the aperture: the blur shrinks.
    Random,
    /// Two independent stratified estimates of K/2 random points each over the whole disk; the
    /// loss is the product of their errors, (A − t)(B − t), whose expectation is the squared
    /// error of the disk's true integral: no variance penalty and no aliasing of a fixed
    /// pattern (K even).
    Paired,
    /// Two independent `random` estimates of K/2 points each: each the centre ray plus K/2 − 1
    /// random points in the annulus sectors outside it. The product loss again, and the pinhole
    /// render the test time uses is supervised as in `fixed` (K even).
    PairedCentre,
    /// No kernel rays: the batch is patches of pinhole rays and the disk is integrated over the
    /// pixel grid ([`crate::blur`]).
    Dense,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum KernelKind {
    #[default]
    Sparse,
    ThinLens,
}

/// What a kernel needs to know about the image and the camera.
#[derive(Debug, Clone, Copy)]
pub struct KernelGeometry {
    pub width: usize,
    pub height: usize,
    pub intr: Intrinsics,
    /// Normalised near bound (camera depth; rays pivot through depth 1).
    pub near: f32,
}

impl Default for KernelConfig {
    fn default() -> Self {
        Self { points: 5, radius_px: 10.0, reference_width: 940.0, jitter_px: 0.15, hidden: 64, depth: 4, embed_dim: 32, kind: KernelKind::Sparse, aperture: ApertureSampling::Fixed, patch: 8, margin_px: 28.0, dynamic_blur: true, lens: None, lens_fit: LensFit::default() }
    }
}

impl KernelConfig {
    /// `aperture = "dense"`: the patch margin in pixels of an image `width` pixels wide.
    pub fn margin(&self, width: usize) -> usize {
        (self.margin_px * width as f32 / self.reference_width).ceil().max(1.0) as usize
    }

    /// Radius and jitter scaled to an image `width` pixels wide.
    pub fn scaled(&self, width: usize) -> (f32, f32) {
        let s = width as f32 / self.reference_width;
        (self.radius_px * s, self.jitter_px * s)
    }
}

/// Kernel rays for R pixels.
#[derive(Debug, Clone)]
pub struct KernelRays {
    pub offsets: Tensor, // (R, K, 2) pixel offsets from the pixel centre
    pub shift: Tensor,   // (R, K, 2) ray-origin shift in the camera plane
    pub weights: Tensor, // (R, K), Σ_k = 1
    pub align: Tensor,   // scalar: alignment loss of the reference point 0
}

/// The learned kernel of the full method.
pub struct SparseKernel {
    pattern: Tensor, // (F, K, 2)
    embed: Tensor,   // (F, E)
    layers: Vec<Linear>,
    fuse: Linear,
    out: Linear,
    radius: f32,
    points: usize,
}

impl SparseKernel {
    pub fn new(pb: ParamBuilder, cfg: &KernelConfig, frames: usize, width: usize) -> Result<Self> {
        let k = cfg.points;
        let pattern = pb.get((frames, k, 2), "pattern", Init::Normal(0.1))?;
        let embed = pb.get((frames, cfg.embed_dim), "embed", Init::Normal(0.1))?;
        let in_dim = encoded_dim(2, 2) * 2 + cfg.embed_dim;
        let mut layers = Vec::new();
        for i in 0..cfg.depth {
            let d_in = if i == 0 { in_dim } else { cfg.hidden };
            layers.push(Linear::new_xavier(pb.pp(&format!("layers.{i}")), d_in, cfg.hidden, 1.0)?);
        }
        let last = if cfg.depth == 0 { in_dim } else { cfg.hidden };
        let fuse = Linear::new_xavier(pb.pp("fuse"), last + in_dim, cfg.hidden, 1.0)?;
        let out = Linear::new_xavier(pb.pp("out"), cfg.hidden, 5, 1.0)?;
        Ok(Self { pattern, embed, layers, fuse, out, radius: cfg.scaled(width).0, points: k })
    }

    /// pix: (R, 2) pixel centres; jitter: (R, K, 2) pixels (training) or None.
    fn forward(&self, frame: usize, pix: &Tensor, width: usize, height: usize, jitter: Option<&Tensor>) -> Result<KernelRays> {
        let r = pix.dim(0)?;
        let k = self.points;
        let base = (self.pattern.get(frame)?.tanh()? * self.radius as f64)?; // (K, 2)
        let mut pos = base.unsqueeze(0)?.broadcast_as((r, k, 2))?.contiguous()?;
        if let Some(j) = jitter {
            pos = (pos + j)?;
        }
        let pos_enc = positional_encoding(&pos.reshape((r * k, 2))?.affine(std::f64::consts::PI / self.radius as f64, 0.0)?, 2)?;
        let two_pi = 2.0 * std::f64::consts::PI;
        let px = pix.narrow(1, 0, 1)?.affine(two_pi / width as f64, -std::f64::consts::PI)?;
        let py = pix.narrow(1, 1, 1)?.affine(two_pi / height as f64, -std::f64::consts::PI)?;
        let pix_enc = positional_encoding(&Tensor::cat(&[px, py], 1)?, 2)?; // (R, 10)
        let c = pix_enc.dim(1)?;
        let pix_enc = pix_enc.unsqueeze(1)?.broadcast_as((r, k, c))?.reshape((r * k, c))?;
        let e = self.embed.dim(1)?;
        let emb = self.embed.get(frame)?.unsqueeze(0)?.broadcast_as((r * k, e))?;
        let input = Tensor::cat(&[pos_enc, emb, pix_enc], 1)?; // (R·K, in)
        let mut h = input.clone();
        for l in &self.layers {
            h = l.forward(&h)?.relu()?;
        }
        let h = self.fuse.forward(&Tensor::cat(&[h, input], 1)?)?.relu()?;
        let out = self.out.forward(&h)?.reshape((r, k, 5))?; // (R, K, 5)
        let shift = (out.narrow(2, 0, 2)? * 0.01)?;
        let dpos = out.narrow(2, 2, 2)?;
        let logits = out.narrow(2, 4, 1)?.squeeze(2)?;
        let weights = candle_nn::ops::softmax(&logits, 1)?;
        let offsets = (pos + dpos)?;
        let align = (offsets.narrow(1, 0, 1)?.abs()?.mean_all()? + (shift.narrow(1, 0, 1)?.abs()?.mean_all()? * 10.0)?)?;
        Ok(KernelRays { offsets, shift, weights, align })
    }
}

/// The `no-kernel-opt` ablation: a fixed disk (centre + ring) with uniform weights whose radius
/// is a learned per-frame bokeh strength, `radius · sigmoid(s_t)`.
pub struct DiskKernel {
    strength: Tensor, // (F, 1)
    radius: f32,
    points: usize,
}

impl DiskKernel {
    pub fn new(pb: ParamBuilder, cfg: &KernelConfig, frames: usize, width: usize) -> Result<Self> {
        Ok(Self { strength: pb.get((frames, 1), "strength", Init::Zeros)?, radius: cfg.scaled(width).0, points: cfg.points })
    }

    pub fn forward(&self, frame: usize, pix: &Tensor) -> Result<KernelRays> {
        let r = pix.dim(0)?;
        let k = self.points;
        let dev = pix.device();
        let mut base = vec![0f32; k * 2];
        for i in 1..k {
            let a = 2.0 * std::f32::consts::PI * (i - 1) as f32 / (k - 1) as f32;
            base[i * 2] = a.cos();
            base[i * 2 + 1] = a.sin();
        }
        let base = Tensor::from_vec(base, (1, k, 2), dev)?;
        let s = (candle_nn::ops::sigmoid(&self.strength.get(frame)?)? * self.radius as f64)?.reshape((1, 1, 1))?;
        let offsets = base.broadcast_mul(&s)?.broadcast_as((r, k, 2))?.contiguous()?;
        Ok(KernelRays {
            offsets,
            shift: Tensor::zeros((r, k, 2), candle_core::DType::F32, dev)?,
            weights: Tensor::full(1.0 / k as f32, (r, k), dev)?,
            align: Tensor::zeros((), candle_core::DType::F32, dev)?,
        })
    }
}

/// The thin-lens kernel (`kind = "thin-lens"`). With the CoC scale `c` (pixels, the blur of a
/// point at the near bound focused at infinity) and focus `δ_t` = near/z_focus ∈ (0, 1), an
/// aperture point u (unit disk) gives the kernel ray with origin shift `a·(u_x, −u_y)`,
/// a = c·near/fx, through pixel offset `c·(near − δ_t)·(u_x, fy/fx·u_y)`: it meets the centre
/// ray at the focus depth and is displaced by `c·u·(near/z − δ_t)` pixels at depth z (the y
/// component scaled by fy/fx).
pub struct ThinLensKernel {
    coc: Tensor,   // (1, 1): c = 2·radius·exp(coc)
    focus: Tensor, // (F, 1): δ_t = sigmoid(focus_t)
    radius: f32,
    points: usize,
    paired: bool,
    /// Point 0 of each estimate is the centre ray (all but `paired`).
    centre: bool,
}

impl ThinLensKernel {
    pub fn new(pb: ParamBuilder, cfg: &KernelConfig, frames: usize, width: usize) -> Result<Self> {
        let radius = cfg.scaled(width).0;
        let (coc, focus) = match &cfg.lens {
            // Zeros: focus mid-range and a blur of `radius` pixels at the near bound.
            None => (pb.get((1, 1), "coc", Init::Zeros)?, pb.get((frames, 1), "focus", Init::Zeros)?),
            // Constants in the same parametrisation (no variables: nothing learns them).
            Some(lens) => {
                if lens.focus.len() != frames {
                    return Err(crate::error::Error::InvalidConfig(format!("kernel.lens.focus has {} values for {frames} frames", lens.focus.len())));
                }
                let dev = pb.device();
                let logit: Vec<f32> = lens.focus.iter().map(|&d| (d / (1.0 - d)).ln()).collect();
                (Tensor::new(&[[(lens.coc_px / (2.0 * radius)).ln()]], dev)?, Tensor::from_vec(logit, (frames, 1), dev)?)
            }
        };
        // Two estimates or one; point 0 of each the centre ray (all but `paired`).
        let paired = matches!(cfg.aperture, ApertureSampling::Paired | ApertureSampling::PairedCentre);
        let centre = cfg.aperture != ApertureSampling::Paired;
        Ok(Self { coc, focus, radius, points: cfg.points, paired, centre })
    }

    /// The parameter of c (a variable where the lens is learned).
    pub fn coc_param(&self) -> &Tensor {
        &self.coc
    }

    /// The CoC scale c (pixels) and the focus δ_t of `frame`, as (1, 1, 1) tensors.
    fn lens_tensors(&self, frame: usize) -> Result<(Tensor, Tensor)> {
        let c = (self.coc.exp()? * (2.0 * self.radius as f64))?.reshape((1, 1, 1))?;
        let delta = candle_nn::ops::sigmoid(&self.focus.get(frame)?)?.reshape((1, 1, 1))?;
        Ok((c, delta))
    }

    /// The CoC scale c (pixels) and the focus δ_t of `frame`.
    pub fn lens(&self, frame: usize) -> Result<(f32, f32)> {
        let (c, delta) = self.lens_tensors(frame)?;
        Ok((c.flatten_all()?.to_vec1::<f32>()?[0], delta.flatten_all()?.to_vec1::<f32>()?[0]))
    }

    /// The CoC radius c·|disparity − δ_t| (pixels) of points at `disparity` = near/z (any shape).
    pub fn coc_radius(&self, frame: usize, disparity: &Tensor) -> Result<Tensor> {
        let (c, delta) = self.lens_tensors(frame)?;
        let d = disparity.broadcast_sub(&delta.flatten_all()?)?.abs()?;
        Ok(d.broadcast_mul(&c.flatten_all()?)?)
    }

    /// `u`: (R, K, 2) uniform samples in [0, 1) placing each point in its stratum (None: the
    /// strata's mid-points), as `ApertureSampling` describes.
    fn forward(&self, frame: usize, pix: &Tensor, geom: &KernelGeometry, u: Option<&Tensor>) -> Result<KernelRays> {
        let r = pix.dim(0)?;
        let k = self.points;
        let dev = pix.device();
        let u = match u {
            Some(u) => u.clone(),
            None => Tensor::from_vec([0.5f32, 0.5].repeat(r * k), (r, k, 2), dev)?,
        };
        let column = |v: Vec<f32>| Tensor::from_vec(v, (1, k, 1), dev);
        // Each estimate has m points (two estimates when paired); point j is point j mod m of
        // its estimate. Per point: its sector index, the number of sectors, and the inner radius²
        // of its strata.
        let m = if self.paired { (k / 2).max(1) } else { k };
        let (sector, sectors, inner) = if self.centre {
            // Point 0 is the centre ray (it stands for the inner disk of area 1/m, so the pinhole
            // render the test time uses is itself supervised); point i ≥ 1 lies in sector i of
            // the annulus outside it.
            (column((0..k).map(|j| (j % m) as f32 - 1.0).collect())?, (m - 1).max(1), 1.0 / m as f64)
        } else {
            // m sectors over the whole disk.
            (column((0..k).map(|j| (j % m) as f32).collect())?, m, 0.0)
        };
        // Angle 2π(sector + u₀)/sectors, radius area-uniform between inner and 1.
        let theta = u.narrow(2, 0, 1)?.broadcast_add(&sector)?.affine(2.0 * std::f64::consts::PI / sectors as f64, 0.0)?;
        let rho = u.narrow(2, 1, 1)?.affine(1.0 - inner, inner)?.sqrt()?;
        let rho = if self.centre { rho.broadcast_mul(&column((0..k).map(|j| if j % m == 0 { 0.0 } else { 1.0 }).collect())?)? } else { rho };
        let (ux, uy) = ((theta.cos()? * &rho)?, (theta.sin()? * &rho)?); // (R, K, 1) each
        let (c, delta) = self.lens_tensors(frame)?;
        let lever = c.broadcast_mul(&delta.affine(-1.0, geom.near as f64)?)?; // c·(near − δ)
        let offsets = Tensor::cat(&[ux.broadcast_mul(&lever)?, uy.broadcast_mul(&lever)?.affine((geom.intr.fy / geom.intr.fx) as f64, 0.0)?], 2)?;
        let a = c.affine((geom.near / geom.intr.fx) as f64, 0.0)?;
        let shift = Tensor::cat(&[ux.broadcast_mul(&a)?, uy.broadcast_mul(&a)?.neg()?], 2)?;
        Ok(KernelRays {
            offsets,
            shift,
            weights: Tensor::full(1.0 / k as f32, (r, k), dev)?,
            align: Tensor::zeros((), candle_core::DType::F32, dev)?,
        })
    }
}

/// The blur model of a run.
pub enum BlurKernel {
    Sparse(SparseKernel),
    Disk(DiskKernel),
    ThinLens(ThinLensKernel),
}

impl BlurKernel {
    pub fn points(&self) -> usize {
        match self {
            BlurKernel::Sparse(k) => k.points,
            BlurKernel::Disk(k) => k.points,
            BlurKernel::ThinLens(k) => k.points,
        }
    }

    /// The K points form two independent estimates (points 0..K/2 and K/2..K; `ApertureSampling::Paired`).
    pub fn paired(&self) -> bool {
        matches!(self, BlurKernel::ThinLens(k) if k.paired)
    }

    /// The training-time randomness of the kernel for R pixels: the sparse kernel's Gaussian
    /// point jitter, the thin lens's aperture samples; None for the fixed disk.
    pub fn training_noise(&self, rng: &mut impl rand::Rng, r: usize, cfg: &KernelConfig, width: usize, device: &Device) -> Result<Option<Tensor>> {
        let k = self.points();
        Ok(match self {
            BlurKernel::Sparse(_) => Some(jitter_tensor(rng, r, k, cfg.scaled(width).1, device)?),
            BlurKernel::ThinLens(_) if matches!(cfg.aperture, ApertureSampling::Fixed | ApertureSampling::Dense) => None,
            BlurKernel::ThinLens(_) => Some(Tensor::from_vec((0..r * k * 2).map(|_| rng.gen::<f32>()).collect::<Vec<_>>(), (r, k, 2), device)?),
            BlurKernel::Disk(_) => None,
        })
    }

    /// Kernel rays for pixel centres `pix` (R, 2) of `frame`; `noise` from `training_noise`
    /// (None: the deterministic kernel).
    pub fn forward(&self, frame: usize, pix: &Tensor, geom: &KernelGeometry, noise: Option<&Tensor>) -> Result<KernelRays> {
        match self {
            BlurKernel::Sparse(k) => k.forward(frame, pix, geom.width, geom.height, noise),
            BlurKernel::Disk(k) => k.forward(frame, pix),
            BlurKernel::ThinLens(k) => k.forward(frame, pix, geom, noise),
        }
    }
}

/// Zero-mean Gaussian jitter (R, K, 2) from our own RNG.
fn jitter_tensor(rng: &mut impl rand::Rng, r: usize, k: usize, std: f32, device: &Device) -> Result<Tensor> {
    let d = rand_distr::Normal::new(0.0f32, std.max(1e-12)).expect("valid std");
    let v: Vec<f32> = (0..r * k * 2).map(|_| rand_distr::Distribution::sample(&d, rng)).collect();
    Ok(Tensor::from_vec(v, (r, k, 2), device)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::{camera_rays, mat4_tensor};
    use crate::params::ParamBuilder;
    use candle_nn::VarMap;

    /// Kernel rays of the thin lens meet the centre ray at the focus depth and are displaced by
    /// c·u·(near/z − δ) pixels at depth z (y scaled by fy/fx): the CoC of eq. 4, from the ray geometry alone.
    #[test]
    fn thin_lens_rays_follow_the_coc() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let cfg = KernelConfig { kind: KernelKind::ThinLens, ..KernelConfig::default() };
        let lens = ThinLensKernel::new(ParamBuilder::new(&vm, 0, &dev), &cfg, 3, 940).unwrap();
        let intr = Intrinsics { fx: 500.0, fy: 480.0, cx: 470.0, cy: 180.0 };
        let geom = KernelGeometry { width: 940, height: 360, intr, near: 0.8 };
        let (c, delta) = lens.lens(1).unwrap();
        assert!((c - 20.0).abs() < 1e-4 && (delta - 0.5).abs() < 1e-6, "init: c = 2·radius, δ = ½ ({c}, {delta})");
        let pix = Tensor::new(&[[300.5f32, 100.5]], &dev).unwrap();
        let u = Tensor::new(&[[[0.1f32, 0.7], [0.3, 0.2], [0.5, 0.9], [0.7, 0.4], [0.9, 1.0]]], &dev).unwrap();
        let kr = lens.forward(1, &pix, &geom, Some(&u)).unwrap();
        let kpix = pix.unsqueeze(1).unwrap().broadcast_add(&kr.offsets).unwrap().reshape((5, 2)).unwrap();
        let eye = mat4_tensor(&[[1., 0., 0., 0.], [0., 1., 0., 0.], [0., 0., 1., 0.], [0., 0., 0., 1.]], &dev).unwrap();
        let (o, d) = camera_rays(&kpix, Some(&kr.shift.reshape((5, 2)).unwrap()), intr, &eye).unwrap();
        let (o, d): (Vec<Vec<f32>>, Vec<Vec<f32>>) = (o.to_vec2().unwrap(), d.to_vec2().unwrap());
        let uv: Vec<Vec<f32>> = u.squeeze(0).unwrap().to_vec2().unwrap();
        for z in [0.8f32, 1.6, 3.0, 50.0] {
            for k in 0..5 {
                // The point at camera depth z (the camera looks down −z), projected back.
                let t = (-z - o[k][2]) / d[k][2];
                let p: Vec<f32> = (0..3).map(|i| o[k][i] + t * d[k][i]).collect();
                let (x, y) = (intr.cx + intr.fx * p[0] / z, intr.cy - intr.fy * p[1] / z);
                let theta = 2.0 * std::f32::consts::PI * (k as f32 - 1.0 + uv[k][0]) / 4.0;
                let rho = if k == 0 { 0.0 } else { (0.2 + 0.8 * uv[k][1]).sqrt() };
                let coc = c * (geom.near / z - delta);
                // Pixels that are not square see the aperture's disk as an ellipse (fy/fx).
                let (ex, ey) = (300.5 + coc * rho * theta.cos(), 100.5 + coc * intr.fy / intr.fx * rho * theta.sin());
                assert!((x - ex).abs() < 2e-3 && (y - ey).abs() < 2e-3, "z {z} point {k}: ({x}, {y}) vs ({ex}, {ey})");
            }
        }
        let w: Vec<Vec<f32>> = kr.weights.to_vec2().unwrap();
        assert!(w[0].iter().all(|&x| (x - 0.2).abs() < 1e-6));
    }

    /// The training-time kernel offsets (n pixels × 6 points × 2) of a thin lens with a paired
    /// `aperture`, drawn from `seed`, and the CoC radius at the near bound (the disk they fill).
    fn paired_offsets(aperture: ApertureSampling, n: usize, seed: u64) -> (Vec<Vec<Vec<f32>>>, f32) {
        use rand::SeedableRng;
        let dev = Device::Cpu;
        let cfg = KernelConfig { kind: KernelKind::ThinLens, points: 6, aperture, ..KernelConfig::default() };
        let kernel = BlurKernel::ThinLens(ThinLensKernel::new(ParamBuilder::new(&VarMap::new(), 0, &dev), &cfg, 2, 940).unwrap());
        assert!(kernel.paired());
        let geom = KernelGeometry { width: 940, height: 360, intr: Intrinsics { fx: 500.0, fy: 500.0, cx: 470.0, cy: 180.0 }, near: 0.8 };
        let BlurKernel::ThinLens(lens) = &kernel else { unreachable!() };
        let (c, delta) = lens.lens(0).unwrap();
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let noise = kernel.training_noise(&mut rng, n, &cfg, 940, &dev).unwrap().expect("random points");
        let kr = kernel.forward(0, &Tensor::zeros((n, 2), candle_core::DType::F32, &dev).unwrap(), &geom, Some(&noise)).unwrap();
        (kr.offsets.to_vec3().unwrap(), c * (geom.near - delta))
    }

    /// Paired aperture points: two sets of K/2 stratified points, each set on its own a uniform
    /// sample of the whole disk (mean offset 0, mean squared radius ½ of the CoC²), none outside it.
    #[test]
    fn paired_aperture_points_sample_the_whole_disk_twice() {
        let n = 4000;
        let (off, coc) = paired_offsets(ApertureSampling::Paired, n, 3);
        for set in [0..3, 3..6] {
            let (mut mx, mut my, mut r2) = (0f64, 0f64, 0f64);
            for o in &off {
                for p in &o[set.clone()] {
                    let d = ((p[0] / coc).powi(2) + (p[1] / coc).powi(2)) as f64;
                    assert!(d <= 1.0 + 1e-5, "a point outside the disk: {d}");
                    mx += p[0] as f64 / coc as f64;
                    my += p[1] as f64 / coc as f64;
                    r2 += d;
                }
            }
            let m = (n * 3) as f64;
            assert!((mx / m).abs() < 0.02 && (my / m).abs() < 0.02, "mean offset ({}, {})", mx / m, my / m);
            assert!((r2 / m - 0.5).abs() < 0.02, "mean squared radius {}", r2 / m);
        }
    }

    /// Paired with the centre: each set of K/2 is the centre ray (offset 0) and K/2 − 1 random
    /// points in its annulus sectors (radius² between 2/K and 1 of the CoC²), the two sets
    /// drawn independently.
    #[test]
    fn paired_centre_sets_hold_the_centre_and_annulus_points() {
        let (off, coc) = paired_offsets(ApertureSampling::PairedCentre, 500, 5);
        let r2 = |p: &[f32]| ((p[0] / coc).powi(2) + (p[1] / coc).powi(2)) as f64;
        for o in &off {
            assert!(r2(&o[0]) < 1e-10 && r2(&o[3]) < 1e-10, "the centre ray heads each set");
            for p in [&o[1], &o[2], &o[4], &o[5]] {
                assert!((1.0 / 3.0 - 1e-4..=1.0 + 1e-4).contains(&r2(p)), "an annulus point at radius² {}", r2(p));
            }
        }
        assert!(off.iter().any(|o| (o[1][0] - o[4][0]).abs() > 1e-3), "the two sets are drawn independently");
    }

    /// A given lens is used as given (c and every δ_t) and creates no variables; a focus list of
    /// the wrong length is an error.
    #[test]
    fn a_fixed_lens_is_not_learned() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let lens = FixedLens { coc_px: 8.5, focus: vec![0.8, 0.35] };
        let cfg = KernelConfig { kind: KernelKind::ThinLens, lens: Some(lens.clone()), ..KernelConfig::default() };
        let kernel = ThinLensKernel::new(ParamBuilder::new(&vm, 0, &dev), &cfg, 2, 192).unwrap();
        assert!(vm.all_vars().is_empty());
        for (t, want) in [0.8f32, 0.35].into_iter().enumerate() {
            let (c, delta) = kernel.lens(t).unwrap();
            assert!((c - 8.5).abs() < 1e-4 && (delta - want).abs() < 1e-5, "frame {t}: {c} {delta}");
        }
        assert!(ThinLensKernel::new(ParamBuilder::new(&VarMap::new(), 0, &dev), &cfg, 3, 192).is_err());
    }
}
