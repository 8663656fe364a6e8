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

/// A photometric render of R pixels: one estimate, or two independent estimates of the same
/// expected colour (the thin lens's `ApertureSampling::Paired`).
pub enum Render {
    One(Tensor),
    Pair(Tensor, Tensor),
}

impl Render {
    /// The colour (R, 3): the mean of a pair.
    pub fn mean(&self) -> Result<Tensor> {
        match self {
            Render::One(a) => Ok(a.clone()),
            Render::Pair(a, b) => Ok(((a + b)? * 0.5)?),
        }
    }

    /// The first `n` pixels.
    pub fn head(&self, n: usize) -> Result<Render> {
        Ok(match self {
            Render::One(a) => Render::One(a.narrow(0, 0, n)?),
            Render::Pair(a, b) => Render::Pair(a.narrow(0, 0, n)?, b.narrow(0, 0, n)?),
        })
    }

    /// (1 − w)·self + w·sharp per pixel: w (R, 1) of the pixels compared with the pinhole render.
    pub fn mix(&self, sharp: &Tensor, w: &Tensor) -> Result<Render> {
        let m = |a: &Tensor| -> Result<Tensor> { Ok((a + (sharp - a)?.broadcast_mul(w)?)?) };
        Ok(match self {
            Render::One(a) => Render::One(m(a)?),
            Render::Pair(a, b) => Render::Pair(m(a)?, m(b)?),
        })
    }

    /// The squared error, or for a pair the product of the two errors: its expectation is the
    /// squared error of the estimates' common expectation, without their variance (which the
    /// squared error of a noisy estimate also contains).
    pub fn loss(&self, gt: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
        match self {
            Render::One(a) => masked_mse(a, gt, mask),
            Render::Pair(a, b) => masked_mean(&((a - gt)? * (b - gt)?)?, mask),
        }
    }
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

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// A pair's loss is the mean product of its errors: two estimates straddling the target
    /// score −1 where the squared error of either is 1 and that of their mean is 0.
    #[test]
    fn pair_loss_is_the_product_of_the_errors() {
        let dev = Device::Cpu;
        let gt = Tensor::new(&[[0.5f32, 0.5, 0.5], [0.2, 0.2, 0.2]], &dev).unwrap();
        let a = (&gt + 1.0).unwrap();
        let b = (&gt - 1.0).unwrap();
        let scalar = |t: Tensor| t.to_scalar::<f32>().unwrap();
        assert!((scalar(Render::Pair(a.clone(), b.clone()).loss(&gt, None).unwrap()) + 1.0).abs() < 1e-6);
        assert!((scalar(Render::One(a.clone()).loss(&gt, None).unwrap()) - 1.0).abs() < 1e-6);
        assert!(scalar(masked_mse(&Render::Pair(a.clone(), b.clone()).mean().unwrap(), &gt, None).unwrap()).abs() < 1e-6);
        // Masked: only the second pixel counts, with errors 1 and 0.5.
        let b2 = (&gt + 0.5).unwrap();
        let m = Tensor::new(&[[0f32], [1.0]], &dev).unwrap();
        assert!((scalar(Render::Pair(a, b2).loss(&gt, Some(&m)).unwrap()) - 0.5).abs() < 1e-6);
    }
}
