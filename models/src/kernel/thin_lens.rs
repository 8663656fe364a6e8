//! The thin-lens kernel: the blur a physical lens makes, from an aperture and a focus per frame.

use candle_core::Tensor;

use super::{ApertureSampling, KernelConfig, KernelGeometry, KernelRays};
use crate::error::Result;
use crate::params::{Init, ParamBuilder};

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
    pub(super) points: usize,
    pub(super) paired: bool,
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
    pub(super) fn forward(&self, frame: usize, pix: &Tensor, geom: &KernelGeometry, u: Option<&Tensor>) -> Result<KernelRays> {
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
