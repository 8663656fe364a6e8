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
//!
//! `config` holds what a run configures, `sparse` the learned kernel and the disk ablation,
//! `thin_lens` the physical one; [`BlurKernel`] is the one a run uses.

use candle_core::{Device, Tensor};

mod config;
mod sparse;
mod thin_lens;
#[cfg(test)]
mod tests;

pub use config::{ApertureSampling, FixedLens, KernelConfig, KernelGeometry, KernelKind, KernelRays, LensFit};
pub use sparse::{DiskKernel, SparseKernel};
pub use thin_lens::ThinLensKernel;

use crate::error::Result;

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
