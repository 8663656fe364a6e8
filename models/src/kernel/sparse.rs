//! The learned sparse kernel of the full method, and the fixed disk of the `no-kernel-opt` ablation.

use candle_core::Tensor;

use super::{KernelConfig, KernelRays};
use crate::encoding::{encoded_dim, positional_encoding};
use crate::error::Result;
use crate::params::{Init, Linear, ParamBuilder};

/// The learned kernel of the full method.
pub struct SparseKernel {
    pattern: Tensor, // (F, K, 2)
    embed: Tensor,   // (F, E)
    layers: Vec<Linear>,
    fuse: Linear,
    out: Linear,
    radius: f32,
    pub(super) points: usize,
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
    pub(super) fn forward(&self, frame: usize, pix: &Tensor, width: usize, height: usize, jitter: Option<&Tensor>) -> Result<KernelRays> {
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
    pub(super) points: usize,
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
