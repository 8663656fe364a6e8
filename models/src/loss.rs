//! Loss terms (paper eq. 16, 18; method-notes §3).

use candle_core::Tensor;

use crate::error::Result;

/// Σ (p − g)² m / (Σ m + 1e−8) with the mask repeated over channels (NSFF's `compute_mse`).
/// pred, gt (R, C); mask (R, 1) or None.
pub fn masked_mse(pred: &Tensor, gt: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
    let d = (pred - gt)?.sqr()?;
    masked_mean(&d, mask)
}

/// Σ |p − g| m / (Σ m + 1e−8) (NSFF's `compute_mae`).
pub fn masked_mae(pred: &Tensor, gt: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
    let d = (pred - gt)?.abs()?;
    masked_mean(&d, mask)
}

/// Mean of x (…, C) weighted by mask (…, 1), repeated over the channels.
pub fn masked_mean(x: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
    match mask {
        None => Ok(x.mean_all()?),
        Some(m) => {
            let m = m.broadcast_as(x.shape())?;
            let num = (x * &m)?.sum_all()?;
            let den = m.sum_all()?.affine(1.0, 1e-8)?;
            Ok((num / den)?)
        }
    }
}

fn median(x: &Tensor) -> Result<f64> {
    let mut v: Vec<f32> = x.flatten_all()?.to_dtype(candle_core::DType::F32)?.to_vec1()?;
    v.sort_by(|a, b| a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal));
    Ok(if v.is_empty() { 0.0 } else { v[(v.len() - 1) / 2] as f64 })
}

/// (x − median) / (mean|x − median| + 1e−8) over the batch; the median is treated as a constant.
pub fn normalise_depth(x: &Tensor) -> Result<Tensor> {
    let c = (x.affine(1.0, -median(x)?))?;
    let s = c.abs()?.mean_all()?.affine(1.0, 1e-8)?;
    Ok(c.broadcast_div(&s)?)
}

/// Scale-shift-invariant depth loss: MSE(norm(depth), norm(−disparity)); NDC depth is affine in
/// −disparity. depth, disparity (R, 1).
pub fn ssi_depth_loss(depth: &Tensor, disparity: &Tensor) -> Result<Tensor> {
    let a = normalise_depth(depth)?;
    let b = normalise_depth(&disparity.neg()?)?;
    Ok((a - b)?.sqr()?.mean_all()?)
}

/// mean(−b·log(b + 1e−8)) of the blend weights.
pub fn blend_entropy(b: &Tensor) -> Result<Tensor> {
    Ok((b * b.affine(1.0, 1e-8)?.log()?)?.neg()?.mean_all()?)
}

/// PSNR of an MSE on [0, 1] images.
pub fn psnr(mse: f32) -> f32 {
    -10.0 * mse.max(1e-12).log10()
}
