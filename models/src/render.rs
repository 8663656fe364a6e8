//! Volume rendering and layered DoF volume rendering (paper eq. 2–3, 7–8, 13–15, 17).
//!
//! Numerics: transmittance is exp(exclusive cumsum of log(keep + 1e−10)) with keep clamped to
//! ≥ 0 (NSFF's product with 1e−10 inside, computed in log space so it cannot underflow to a 0 that
//! back-propagates NaN); σ·δ is clamped to 1e4 before the exponential so σ = 1e30 or δ = 1e10
//! stay finite; every normalising denominator has an eps (an all-transparent ray is 0/0 otherwise).
//!
//! Shapes: R rays (pixels), K kernel rays per pixel, S samples per ray. The same sample index of
//! the K rays of a pixel is the same layer (all kernel rays share the NDC strata).

use candle_core::Tensor;

use crate::error::Result;

/// Inside the transmittance product (NSFF / D2RF: 1e−10).
pub const TRANSMITTANCE_EPS: f64 = 1e-10;
/// In the layered renderer's normalisation by accumulated opacity (D2RF's blended version: 1e−8).
pub const NORMALISE_EPS: f64 = 1e-8;
/// σ·δ is clamped here; exp(−1e4) is 0 in f32 anyway.
const MAX_OPTICAL_DEPTH: f64 = 1e4;

/// α = 1 − exp(−σδ), sigma and dists of the same shape (…, S).
pub fn alpha_from_density(sigma: &Tensor, dists: &Tensor) -> Result<Tensor> {
    let tau = sigma.broadcast_mul(dists)?.minimum(MAX_OPTICAL_DEPTH)?;
    Ok(tau.neg()?.exp()?.neg()?.affine(1.0, 1.0)?)
}

/// T_i = Π_{j<i} (keep_j + eps) along the last dimension.
pub fn transmittance(keep: &Tensor) -> Result<Tensor> {
    let last = keep.rank() - 1;
    let log_keep = keep.relu()?.affine(1.0, TRANSMITTANCE_EPS)?.log()?;
    let excl = (log_keep.cumsum(last)? - &log_keep)?;
    Ok(excl.exp()?)
}

/// A rendered batch of rays.
#[derive(Debug, Clone)]
pub struct Composite {
    pub rgb: Tensor,     // (R, 3)
    pub weights: Tensor, // (R, S) compositing weights (layered: T_i·A_i)
    pub acc: Tensor,     // (R, 1) Σ weights
}

/// Σ_s w (R, S) · x (R, S, C) -> (R, C)
pub fn weighted_sum(w: &Tensor, x: &Tensor) -> Result<Tensor> {
    Ok(x.broadcast_mul(&w.unsqueeze(2)?)?.sum(1)?)
}

/// Plain volume rendering (eq. 2): alpha (R, S), rgb (R, S, 3). Not normalised.
pub fn volume_render(alpha: &Tensor, rgb: &Tensor) -> Result<Composite> {
    let t = transmittance(&alpha.neg()?.affine(1.0, 1.0)?)?;
    let weights = (t * alpha)?;
    let rgb = weighted_sum(&weights, rgb)?;
    let acc = weights.sum_keepdim(1)?;
    Ok(Composite { rgb, weights, acc })
}

/// The blended render of NSFF: α_dy·b and α_st·(1−b) share one transmittance.
#[derive(Debug, Clone)]
pub struct BlendedComposite {
    pub rgb: Tensor,  // (R, 3)
    pub w_dy: Tensor, // (R, S) T_i·α_dy,i·b_i
    pub w_st: Tensor, // (R, S)
}

/// alpha_* (R, S), rgb_* (R, S, 3), blend (R, S) = the dynamic share b.
pub fn volume_render_blended(alpha_dy: &Tensor, rgb_dy: &Tensor, alpha_st: &Tensor, rgb_st: &Tensor, blend: &Tensor) -> Result<BlendedComposite> {
    let a_dy = (alpha_dy * blend)?;
    let a_st = (alpha_st * blend.neg()?.affine(1.0, 1.0)?)?;
    let keep = (a_dy.neg()?.affine(1.0, 1.0)? * a_st.neg()?.affine(1.0, 1.0)?)?;
    let t = transmittance(&keep)?;
    let w_dy = (&t * a_dy)?;
    let w_st = (&t * a_st)?;
    let rgb = (weighted_sum(&w_dy, rgb_dy)? + weighted_sum(&w_st, rgb_st)?)?;
    Ok(BlendedComposite { rgb, w_dy, w_st })
}

/// Σ_k kw_k · x_k: x (R, K, S), kw (R, K) -> (R, S)
fn kernel_sum(x: &Tensor, kw: &Tensor) -> Result<Tensor> {
    Ok(x.broadcast_mul(&kw.unsqueeze(2)?)?.sum(1)?)
}

/// Σ_k kw_k · α_k · c_k: alpha (R, K, S), rgb (R, K, S, 3), kw (R, K) -> (R, S, 3)
fn kernel_sum_rgb(alpha: &Tensor, rgb: &Tensor, kw: &Tensor) -> Result<Tensor> {
    let w = alpha.broadcast_mul(&kw.unsqueeze(2)?)?.unsqueeze(3)?; // (R, K, S, 1)
    Ok(rgb.broadcast_mul(&w)?.sum(1)?)
}

/// Layered DoF volume rendering (eq. 8): layer i gathers A_i = Σ_k w_k α_{k,i} and
/// C_i = Σ_k w_k α_{k,i} c_{k,i}; T_i = Π_{j<i}(1 − A_j); out = Σ T_i C_i / (Σ T_i A_i + eps).
/// alpha (R, K, S), rgb (R, K, S, 3), kw (R, K).
pub fn layered_dof(alpha: &Tensor, rgb: &Tensor, kw: &Tensor) -> Result<Composite> {
    let a = kernel_sum(alpha, kw)?; // (R, S)
    let c = kernel_sum_rgb(alpha, rgb, kw)?; // (R, S, 3)
    let t = transmittance(&a.neg()?.affine(1.0, 1.0)?)?;
    let weights = (&t * &a)?;
    let acc = weights.sum_keepdim(1)?;
    let num = weighted_sum(&t, &c)?;
    let rgb = num.broadcast_div(&acc.affine(1.0, NORMALISE_EPS)?)?;
    Ok(Composite { rgb, weights, acc })
}

/// Layered DoF with static/dynamic blending (eq. 13–15): blend (R, K, S) is the dynamic share b.
pub fn layered_dof_blended(alpha_dy: &Tensor, rgb_dy: &Tensor, alpha_st: &Tensor, rgb_st: &Tensor, blend: &Tensor, kw: &Tensor) -> Result<Composite> {
    let b_dy = (alpha_dy * blend)?;
    let b_st = (alpha_st * blend.neg()?.affine(1.0, 1.0)?)?;
    let a_dy = kernel_sum(&b_dy, kw)?;
    let a_st = kernel_sum(&b_st, kw)?;
    let c = (kernel_sum_rgb(&b_dy, rgb_dy, kw)? + kernel_sum_rgb(&b_st, rgb_st, kw)?)?;
    let keep = (a_dy.neg()?.affine(1.0, 1.0)? * a_st.neg()?.affine(1.0, 1.0)?)?;
    let t = transmittance(&keep)?;
    let weights = (&t * (a_dy + a_st)?)?;
    let acc = weights.sum_keepdim(1)?;
    let rgb = weighted_sum(&t, &c)?.broadcast_div(&acc.affine(1.0, NORMALISE_EPS)?)?;
    Ok(Composite { rgb, weights, acc })
}

fn flatten_kernel(x: &Tensor) -> Result<Tensor> {
    let dims = x.dims();
    let mut d = vec![dims[0] * dims[1]];
    d.extend_from_slice(&dims[2..]);
    Ok(x.reshape(d)?)
}

/// The `no-layered` ablation: render every kernel ray on its own, then Σ_k w_k C_k (post-hoc).
pub fn kernel_weighted_renders(alpha: &Tensor, rgb: &Tensor, kw: &Tensor) -> Result<Tensor> {
    let (r, k, _s) = alpha.dims3()?;
    let c = volume_render(&flatten_kernel(alpha)?, &flatten_kernel(rgb)?)?.rgb.reshape((r, k, 3))?;
    Ok(c.broadcast_mul(&kw.unsqueeze(2)?)?.sum(1)?)
}

/// The `no-layered` ablation for the blended render.
pub fn kernel_weighted_renders_blended(alpha_dy: &Tensor, rgb_dy: &Tensor, alpha_st: &Tensor, rgb_st: &Tensor, blend: &Tensor, kw: &Tensor) -> Result<Tensor> {
    let (r, k, _s) = alpha_dy.dims3()?;
    let c = volume_render_blended(
        &flatten_kernel(alpha_dy)?,
        &flatten_kernel(rgb_dy)?,
        &flatten_kernel(alpha_st)?,
        &flatten_kernel(rgb_st)?,
        &flatten_kernel(blend)?,
    )?
    .rgb
    .reshape((r, k, 3))?;
    Ok(c.broadcast_mul(&kw.unsqueeze(2)?)?.sum(1)?)
}
