//! The photometric renders through the blur kernel: kernel rays rendered with layered DoF
//! (or post hoc for `no-layered`), and patches blurred on the pixel grid for the dense thin lens.

use candle_core::Tensor;
use rand::rngs::StdRng;

use crate::blur::PatchLayout;
use crate::camera::{pixel_centre, sample_depths};
use crate::config::Ablation;
use crate::error::Result;
use crate::kernel::{BlurKernel, KernelGeometry, ThinLensKernel};
use crate::loss::Render;
use crate::render::{kernel_weighted_renders, kernel_weighted_renders_blended, layered_dof, layered_dof_blended, volume_render, Composite};
use crate::scene::{ray_set, Blended, RaySet};

use super::batch::{uniform, Batch};
use super::trainer::Trainer;

/// Kernel points `from..from + n` of every pixel, as one estimate with weights `kw` (R, n).
struct PointSet {
    kw: Tensor,
    from: usize,
    n: usize,
}

impl Trainer<'_> {
    /// Kernel-ray renders (layered DoF, or post-hoc for `no-layered`): full, dynamic and — with
    /// `kernel_cross_time` — warped; plus the alignment loss.
    #[allow(clippy::type_complexity)]
    pub(super) fn kernel_renders(
        &self,
        kernel: &BlurKernel,
        frame: usize,
        pix: &Tensor,
        z: &Tensor,
        rng: &mut StdRng,
        cross: bool,
    ) -> Result<(Render, Render, Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let cfg = self.cfg;
        let pf = &self.frames[frame];
        let r = pix.dim(0)?;
        let s = cfg.samples;
        let k = kernel.points();
        let noise = kernel.training_noise(rng, r, &cfg.kernel, self.data.width, &self.device)?;
        let geom = KernelGeometry { width: self.data.width, height: self.data.height, intr: self.intr, near: self.norm.near };
        let kr = kernel.forward(frame, pix, &geom, noise.as_ref())?;
        let kpix = pix.unsqueeze(1)?.broadcast_add(&kr.offsets)?.reshape((r * k, 2))?;
        let shift = kr.shift.reshape((r * k, 2))?;
        // All kernel rays of a pixel share its strata: the same sample index is the same layer.
        let kz = z.unsqueeze(1)?.broadcast_as((r, k, s))?.reshape((r * k, s))?;
        let rays = ray_set(&kpix, Some(&shift), self.intr, &pf.c2w, &self.norm, &kz)?;
        let noise = self.noise(rng, r * k * s)?;
        let ev = self.model.evaluate(&rays, pf.t, noise.as_ref())?;
        let per = |x: &Tensor| -> Result<Tensor> {
            let mut d = vec![r, k];
            d.extend_from_slice(&x.dims()[1..]);
            Ok(x.reshape(d)?)
        };
        let layered = cfg.ablation != Ablation::NoLayered;
        // The kernel points [from, from + n) as one estimate: all K keep their weights (Σ = 1),
        // a part's are renormalised.
        let set = |from: usize, n: usize| -> Result<PointSet> {
            let kw = if n == k {
                kr.weights.clone()
            } else {
                let kw = kr.weights.narrow(1, from, n)?;
                kw.broadcast_div(&kw.sum_keepdim(1)?)?
            };
            Ok(PointSet { kw, from, n })
        };
        let sets = if kernel.paired() { vec![set(0, k / 2)?, set(k / 2, k - k / 2)?] } else { vec![set(0, k)?] };
        let pick = |x: &Tensor, st: &PointSet| -> Result<Tensor> { Ok(per(x)?.narrow(1, st.from, st.n)?) };
        let single = |alpha: &Tensor, rgb: &Tensor, st: &PointSet| -> Result<Tensor> {
            let (a, c) = (pick(alpha, st)?, pick(rgb, st)?);
            if layered {
                Ok(layered_dof(&a, &c, &st.kw)?.rgb)
            } else {
                kernel_weighted_renders(&a, &c, &st.kw)
            }
        };
        let full_of = |st: &PointSet| -> Result<Tensor> {
            match (&ev.alpha_st, &ev.rgb_st) {
                (Some(a_st), Some(c_st)) => {
                    let (a_dy, c_dy, a_st, c_st, bl) = (pick(&ev.alpha_dy, st)?, pick(&ev.rgb_dy, st)?, pick(a_st, st)?, pick(c_st, st)?, pick(&ev.blend, st)?);
                    if layered {
                        Ok(layered_dof_blended(&a_dy, &c_dy, &a_st, &c_st, &bl, &st.kw)?.rgb)
                    } else {
                        kernel_weighted_renders_blended(&a_dy, &c_dy, &a_st, &c_st, &bl, &st.kw)
                    }
                }
                _ => single(&ev.alpha_dy, &ev.rgb_dy, st),
            }
        };
        let estimates = |f: &dyn Fn(&PointSet) -> Result<Tensor>| -> Result<Render> {
            let v = sets.iter().map(f).collect::<Result<Vec<_>>>()?;
            Ok(match <[Tensor; 2]>::try_from(v) {
                Ok([a, b]) => Render::Pair(a, b),
                Err(mut v) => Render::One(v.remove(0)),
            })
        };
        let full = estimates(&full_of)?;
        let dy = estimates(&|st| single(&ev.alpha_dy, &ev.rgb_dy, st))?;
        let (post, prev) = if cross && cfg.kernel_cross_time {
            let w = self.warped_pair(&rays, &ev, pf, noise.as_ref())?;
            let all = set(0, k)?;
            (Some(single(&w.0.alpha, &w.0.rgb, &all)?), Some(single(&w.1.alpha, &w.1.rgb, &all)?))
        } else {
            (None, None)
        };
        Ok((full, dy, post, prev, Some(kr.align)))
    }

    /// `kernel.aperture = "dense"`: the supervised pixels' blended and dynamic renders blurred
    /// with each pixel's CoC over the patches (the margin rays rendered here for colour and
    /// depth), followed by the hard-mined rows unblurred.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn dense_renders(
        &self,
        b: &Batch,
        layout: &PatchLayout,
        lens: &ThinLensKernel,
        centre: &RaySet,
        (full_c, w_full): (&Tensor, &Tensor),
        dyn_c: &Composite,
        rng: &mut StdRng,
    ) -> Result<(Tensor, Tensor)> {
        let (dev, s, pf) = (&self.device, self.cfg.samples, &self.frames[b.frame]);
        let (near, far) = self.norm.sample_range();
        let nm = layout.margin_pixels.len();
        let centres = layout.margin_pixels.iter().flat_map(|&j| pixel_centre(j as usize, self.data.width)).collect();
        let mpix = Tensor::from_vec(centres, (nm, 2), dev)?;
        let mz = sample_depths(nm, s, near, far, Some(&uniform(rng, nm * s)), dev)?;
        let mrays = ray_set(&mpix, None, self.intr, &pf.c2w, &self.norm, &mz)?;
        let mev = self.model.evaluate(&mrays, pf.t, self.noise(rng, nm * s)?.as_ref())?;
        let mdyn = volume_render(&mev.alpha_dy, &mev.rgb_dy)?;
        let Blended { rgb: m_full, weights: m_wfull, .. } = mev.blended(&mdyn)?;
        // The CoC of each pixel's expected depth (the blur does not move the geometry).
        let n = layout.supervised.len();
        let blur = |rgb: (&Tensor, &Tensor), w: (&Tensor, &Tensor)| -> Result<Tensor> {
            let disp = Tensor::cat(&[self.disparity(w.0, &centre.z)?, self.disparity(w.1, &mz)?], 0)?;
            let radius = lens.coc_radius(b.frame, &disp.detach())?;
            let blurred = layout.blur(&Tensor::cat(&[rgb.0, rgb.1], 0)?, &radius)?;
            Ok(Tensor::cat(&[&blurred, &rgb.0.narrow(0, n, b.n_hard)?], 0)?)
        };
        Ok((blur((full_c, &m_full), (w_full, &m_wfull))?, blur((&dyn_c.rgb, &mdyn.rgb), (&dyn_c.weights, &mdyn.weights))?))
    }
}
