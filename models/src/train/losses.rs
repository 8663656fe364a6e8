//! The D²RF loss of one step (method-notes §3): the photometric terms (blended, dynamic,
//! cross-time and the chain), the scene-flow priors (disocclusion, cycle consistency, L1,
//! smoothness), the blend priors and the data terms (depth, optical flow), summed in that order;
//! a static-only model's loss is its colour, opacity and TV.

use candle_core::Tensor;
use rand::rngs::StdRng;

use crate::camera::sample_depths;
use crate::error::Result;
use crate::kernel::BlurKernel;
use crate::loss::{blend_entropy, masked_mae, masked_mean, masked_mse, ssi_depth_loss, Render};
use crate::render::{volume_render, weighted_sum, Composite};
use crate::scene::{ray_set, to_world, Blended, Evaluated, RaySet, Warped};

use super::batch::{uniform, Batch};
use super::trainer::Trainer;

/// Named scalar loss terms of one step, for the log.
pub(super) type Terms = Vec<(&'static str, Tensor)>;

/// A step's loss: the total, its named terms and the reconstruction MSE reported as PSNR.
pub(super) struct StepLoss {
    pub(super) total: Tensor,
    pub(super) terms: Terms,
    pub(super) mse: Tensor,
}

/// The running total of a step's loss and every term logged on the way, in the order added.
struct LossSum {
    total: Tensor,
    terms: Terms,
}

impl LossSum {
    fn new(name: &'static str, l: Tensor) -> Self {
        Self { terms: vec![(name, l.clone())], total: l }
    }

    fn add(&mut self, name: &'static str, l: Tensor) -> Result<()> {
        self.terms.push((name, l.clone()));
        self.total = (&self.total + l)?;
        Ok(())
    }

    fn add_weighted(&mut self, name: &'static str, l: Tensor, w: f64) -> Result<()> {
        self.terms.push((name, l.clone()));
        self.total = (&self.total + (l * w)?)?;
        Ok(())
    }

    /// Logged always, added only with a positive weight.
    fn add_if_weighted(&mut self, name: &'static str, l: Tensor, w: f64) -> Result<()> {
        if w > 0.0 {
            self.add_weighted(name, l, w)
        } else {
            self.terms.push((name, l));
            Ok(())
        }
    }
}

/// The batch's rays rendered through their pixel centres at the frame's time, and their points
/// moved by the scene flow to the neighbouring times: what every geometric term uses.
struct CentreRenders {
    gt: Tensor,       // (R, 3)
    pix: Tensor,      // (R, 2)
    z: Tensor,        // (R, S)
    rays: RaySet,
    noise: Option<Tensor>,
    ev: Evaluated,
    pts: Tensor,      // (R·S, 3)
    sf_fwd: Tensor,   // (R·S, 3), cut beyond the far cutoff
    sf_bwd: Tensor,
    post: Warped,
    prev: Warped,
    dyn_c: Composite,
    full_c: Tensor,   // (R, 3)
    w_full: Tensor,   // (R, S)
    dynamic_share: Tensor,
    acc: Tensor,
    /// The dynamic share as a constant, for the photometric masks and mixes.
    w_dd: Tensor,
    post_c: Composite,
    prev_c: Composite,
    /// P = Σ w_nbr.detach() (1 − p): where the warped render is trusted, (R, 1).
    p_post: Tensor,
    p_prev: Tensor,
}

/// The renders the photometric terms compare with the frame: through the blur kernel once it
/// is on; with patches, of the supervised pixels only (the first `n_rand` from random pixels,
/// the rest hard-mined).
struct PhotometricRenders {
    gt: Tensor,
    w_dd: Tensor,
    n_rand: usize,
    full: Render,
    dynamic: Render,
    post: Tensor,
    prev: Tensor,
    /// The kernel's alignment loss.
    align: Option<Tensor>,
}

impl Trainer<'_> {
    /// The total loss of one step and its named terms.
    pub(super) fn losses(&self, b: &Batch, step: usize, rng: &mut StdRng) -> Result<StepLoss> {
        if self.model.dynamic.is_none() {
            return self.static_only_losses(b, step, rng);
        }
        use crate::profile::time;
        let c = time("centre renders", || self.centre_renders(b, rng))?;
        let ph = time("kernel renders", || self.photometric_renders(b, step, &c, rng))?;
        let t = std::time::Instant::now();
        let (mut sum, mse) = self.photometric_terms(b, step, &c, &ph)?;
        self.scene_flow_priors(&mut sum, &c)?;
        self.blend_priors(&mut sum, b, &c)?;
        self.data_terms(&mut sum, b, step, &c)?;
        if let Some(a) = ph.align {
            if (step as f64) < self.cfg.weights.align_end * self.cfg.iterations as f64 {
                sum.add_weighted("align", a, self.cfg.weights.align)?;
            }
        }
        crate::profile::since("loss terms", t);
        Ok(StepLoss { total: sum.total, terms: sum.terms, mse })
    }

    /// A static-only model's loss: its colour (through the blur kernel once it is on), opacity
    /// and the planes' TV; nothing moves, so no scene-flow, cross-time or flow term. No depth
    /// term either: in the full model it supervises the dynamic field (as NSFF's), which sees
    /// each time from one view; a static field is fitted by every view at once, and the monocular
    /// depth's errors only pull it off (RESULTS.md, "analyze on the tuning half").
    fn static_only_losses(&self, b: &Batch, step: usize, rng: &mut StdRng) -> Result<StepLoss> {
        let (cfg, dev) = (self.cfg, &self.device);
        let (r, s) = (b.len(), cfg.samples);
        let pf = &self.frames[b.frame];
        let gt = Tensor::from_vec(b.rgb.clone(), (r, 3), dev)?;
        let pix = Tensor::from_vec(b.pix.clone(), (r, 2), dev)?;
        let (near, far) = self.norm.sample_range();
        let z = sample_depths(r, s, near, far, Some(&uniform(rng, r * s)), dev)?;
        let rays = ray_set(&pix, None, self.intr, &pf.c2w, &self.norm, &z)?;
        let noise = self.noise(rng, r * s)?;
        let ev = self.model.evaluate(&rays, pf.t, noise.as_ref())?;
        let centre = volume_render(&ev.alpha_dy, &ev.rgb_dy)?;
        let kernel_on = cfg.kernel_active(step) && self.model.kernel.is_some();
        let (rendered, n_rand, align) = match (&b.patches, &self.model.kernel) {
            (Some(layout), Some(BlurKernel::ThinLens(lens))) => {
                let (full, _) = self.dense_renders(b, layout, lens, &rays, (&centre.rgb, &centre.weights), &centre, rng)?;
                (Render::One(full), layout.supervised.len(), None)
            }
            (_, Some(kernel)) if kernel_on => {
                let (full, _, _, _, align) = self.kernel_renders(kernel, b.frame, &pix, &z, rng, false)?;
                (full, b.n_rand.min(r), align)
            }
            _ => (Render::One(centre.rgb.clone()), b.n_rand.min(r), None),
        };
        let (rgb, gt_rand) = (rendered.head(n_rand)?, gt.narrow(0, 0, n_rand)?);
        let full = rgb.loss(&gt_rand, None)?;
        let mse = match rgb {
            Render::One(_) => full.clone(),
            Render::Pair(..) => masked_mse(&rgb.mean()?, &gt_rand, None)?.detach(),
        };
        let mut sum = LossSum::new("full", full);
        self.opacity_and_tv(&mut sum, &centre.acc)?;
        if let Some(a) = align {
            if (step as f64) < cfg.weights.align_end * cfg.iterations as f64 {
                sum.add_weighted("align", a, cfg.weights.align)?;
            }
        }
        Ok(StepLoss { total: sum.total, terms: sum.terms, mse })
    }

    fn centre_renders(&self, b: &Batch, rng: &mut StdRng) -> Result<CentreRenders> {
        let dev = &self.device;
        let (r, s) = (b.len(), self.cfg.samples);
        let pf = &self.frames[b.frame];
        let gt = Tensor::from_vec(b.rgb.clone(), (r, 3), dev)?;
        let pix = Tensor::from_vec(b.pix.clone(), (r, 2), dev)?;
        let (near, far) = self.norm.sample_range();
        let jitter = uniform(rng, r * s);
        let z = sample_depths(r, s, near, far, Some(&jitter), dev)?;
        let rays = ray_set(&pix, None, self.intr, &pf.c2w, &self.norm, &z)?;
        let noise = self.noise(rng, r * s)?;
        let ev = self.model.evaluate(&rays, pf.t, noise.as_ref())?;
        let pts = rays.flat_pts()?;
        let sf_fwd = self.cut_far_flow(&ev.dy.sf_fwd, &pts)?;
        let sf_bwd = self.cut_far_flow(&ev.dy.sf_bwd, &pts)?;
        let (post, prev) = self.model.evaluate_warped_pair(&rays, (&(&pts + &sf_fwd)?, pf.t_post), (&(&pts + &sf_bwd)?, pf.t_prev), noise.as_ref())?;

        let dyn_c = volume_render(&ev.alpha_dy, &ev.rgb_dy)?;
        let Blended { rgb: full_c, weights: w_full, dynamic_share, acc } = ev.blended(&dyn_c)?;
        let w_dd = dynamic_share.detach();
        let post_c = volume_render(&post.alpha, &post.rgb)?;
        let prev_c = volume_render(&prev.alpha, &prev.rgb)?;
        let prob_fwd = ev.dy.prob_fwd.reshape((r, s))?;
        let prob_bwd = ev.dy.prob_bwd.reshape((r, s))?;
        let p_post = (post_c.weights.detach() * prob_fwd.neg()?.affine(1.0, 1.0)?)?.sum_keepdim(1)?;
        let p_prev = (prev_c.weights.detach() * prob_bwd.neg()?.affine(1.0, 1.0)?)?.sum_keepdim(1)?;
        Ok(CentreRenders { gt, pix, z, rays, noise, ev, pts, sf_fwd, sf_bwd, post, prev, dyn_c, full_c, w_full, dynamic_share, acc, w_dd, post_c, prev_c, p_post, p_prev })
    }

    fn photometric_renders(&self, b: &Batch, step: usize, c: &CentreRenders, rng: &mut StdRng) -> Result<PhotometricRenders> {
        let cfg = self.cfg;
        let r = b.len();
        let kernel_on = cfg.kernel_active(step) && self.model.kernel.is_some();
        let cross = cfg.ablation.uses_cross_time();
        let (gt_ph, w_dd_ph, full_ph, dyn_ph, n_rand) = match &b.patches {
            Some(l) => {
                let at = |x: &Tensor| x.narrow(0, 0, l.supervised.len() + b.n_hard);
                (at(&c.gt)?, at(&c.w_dd)?, at(&c.full_c)?, at(&c.dyn_c.rgb)?, l.supervised.len())
            }
            None => (c.gt.clone(), c.w_dd.clone(), c.full_c.clone(), c.dyn_c.rgb.clone(), b.n_rand.min(r)),
        };
        let (rgb_full, rgb_dy, rgb_post, rgb_prev, align) = match (&b.patches, &self.model.kernel) {
            (Some(layout), Some(BlurKernel::ThinLens(lens))) => {
                let (full, dy) = self.dense_renders(b, layout, lens, &c.rays, (&c.full_c, &c.w_full), &c.dyn_c, rng)?;
                (Render::One(full), Render::One(dy), None, None, None)
            }
            (_, Some(kernel)) if kernel_on => self.kernel_renders(kernel, b.frame, &c.pix, &c.z, rng, cross)?,
            _ => (Render::One(c.full_c.clone()), Render::One(c.dyn_c.rgb.clone()), None, None, None),
        };
        let (rgb_full, rgb_dy) = if kernel_on && !cfg.kernel.dynamic_blur {
            (rgb_full.mix(&full_ph, &w_dd_ph)?, rgb_dy.mix(&dyn_ph, &w_dd_ph)?)
        } else {
            (rgb_full, rgb_dy)
        };
        let (rgb_post, rgb_prev) = match (rgb_post, rgb_prev) {
            (Some(a), Some(b)) => (a, b),
            _ => (c.post_c.rgb.clone(), c.prev_c.rgb.clone()),
        };
        Ok(PhotometricRenders { gt: gt_ph, w_dd: w_dd_ph, n_rand, full: rgb_full, dynamic: rgb_dy, post: rgb_post, prev: rgb_prev, align })
    }

    /// Blended and dynamic colour, cross-time colour with the disocclusion weights, and the chain
    /// term late in training; with the reconstruction MSE the PSNR reports.
    fn photometric_terms(&self, b: &Batch, step: usize, c: &CentreRenders, ph: &PhotometricRenders) -> Result<(LossSum, Tensor)> {
        let cfg = self.cfg;
        let cross = cfg.ablation.uses_cross_time();
        let stage1 = step < cfg.decay_iter;
        let mask_dd = if stage1 { None } else { Some(&c.w_dd) };
        let (rgb_full, gt_rand) = (ph.full.head(ph.n_rand)?, ph.gt.narrow(0, 0, ph.n_rand)?);
        let full = rgb_full.loss(&gt_rand, None)?;
        let mse_report = match rgb_full {
            Render::One(_) => full.clone(),
            Render::Pair(..) => masked_mse(&rgb_full.mean()?, &gt_rand, None)?.detach(),
        };
        let mut sum = LossSum::new("full", full);
        sum.add("dynamic", ph.dynamic.loss(&ph.gt, if stage1 { None } else { Some(&ph.w_dd) })?)?;
        if cross {
            let (mp, mv) = match mask_dd {
                Some(m) => ((&c.p_post * m)?, (&c.p_prev * m)?),
                None => (c.p_post.clone(), c.p_prev.clone()),
            };
            sum.add("cross_time", (masked_mse(&ph.post, &c.gt, Some(&mp))? + masked_mse(&ph.prev, &c.gt, Some(&mv))?)?)?;
        }
        if cross && cfg.chain && step >= 2 * cfg.decay_iter {
            sum.add("chain", self.chain_term(b, step, c)?)?;
        }
        Ok((sum, mse_report))
    }

    /// Warp once more from the neighbour (t±1 → t±2), alternating the direction per step, and
    /// compare that render with the frame where the dynamic field holds.
    fn chain_term(&self, b: &Batch, step: usize, c: &CentreRenders) -> Result<Tensor> {
        let pf = &self.frames[b.frame];
        let backward = step & 1 == 0;
        let (nbr, pts_n, t2) = if backward {
            (&c.prev, (&c.pts + &c.sf_bwd)?, pf.t_pp)
        } else {
            (&c.post, (&c.pts + &c.sf_fwd)?, pf.t_nn)
        };
        let sf2 = if backward { &nbr.dy.sf_bwd } else { &nbr.dy.sf_fwd };
        let pts2 = (&pts_n + self.cut_far_flow(sf2, &pts_n)?)?;
        let far = self.model.evaluate_warped(&c.rays, &pts2, t2, c.noise.as_ref())?;
        let rendered = volume_render(&far.alpha, &far.rgb)?;
        masked_mse(&rendered.rgb, &c.gt, Some(&c.w_dd))
    }

    /// The disocclusion prior, cycle consistency, scene-flow L1 and smoothness.
    fn scene_flow_priors(&self, sum: &mut LossSum, c: &CentreRenders) -> Result<()> {
        let w = &self.cfg.weights;
        let (r, s) = (c.rays.rays(), self.cfg.samples);
        let (ev, sf_fwd, sf_bwd, pts) = (&c.ev, &c.sf_fwd, &c.sf_bwd, &c.pts);
        sum.add_weighted("prob_reg", (ev.dy.prob_fwd.abs()?.mean_all()? + ev.dy.prob_bwd.abs()?.mean_all()?)?, w.prob_reg)?;
        // The neighbour's flow back must undo ours where not disoccluded.
        let l = (masked_mae(sf_fwd, &c.post.dy.sf_bwd.neg()?, Some(&ev.dy.prob_fwd.neg()?.affine(1.0, 1.0)?))?
            + masked_mae(sf_bwd, &c.prev.dy.sf_fwd.neg()?, Some(&ev.dy.prob_bwd.neg()?.affine(1.0, 1.0)?))?)?;
        sum.add_weighted("cycle", l, w.cycle)?;
        // L1, weighted by the dynamic compositing weights.
        let wfg = c.dyn_c.weights.reshape((r * s, 1))?;
        let l = (sf_fwd.broadcast_mul(&wfg)?.abs()?.mean_all()? + sf_bwd.broadcast_mul(&wfg)?.abs()?.mean_all()?)?;
        sum.add_weighted("sf_reg", l, w.sf_reg)?;
        // Smoothness (Euclidean): spatial over the nearest 95 % of samples, temporal over 90 %.
        let e_fwd = self.euclidean_flow(pts, sf_fwd, r, s)?;
        let e_bwd = self.euclidean_flow(pts, sf_bwd, r, s)?;
        let pts_prev = (pts + sf_bwd)?;
        let pts_post = (pts + sf_fwd)?;
        let e_prev_fwd = self.euclidean_flow(&pts_prev, &self.cut_far_flow(&c.prev.dy.sf_fwd, &pts_prev)?, r, s)?;
        let e_post_bwd = self.euclidean_flow(&pts_post, &self.cut_far_flow(&c.post.dy.sf_bwd, &pts_post)?, r, s)?;
        let s95 = ((s as f32 * 0.95).ceil() as usize).clamp(2, s);
        let s90 = ((s as f32 * 0.9).ceil() as usize).clamp(1, s);
        let spatial = |e: &Tensor| -> Result<Tensor> { Ok((e.narrow(1, 1, s95 - 1)? - e.narrow(1, 0, s95 - 1)?)?.abs()?.mean_all()?) };
        let temporal = |a: &Tensor, b: &Tensor| -> Result<Tensor> { Ok((a.narrow(1, 0, s90)? - b.narrow(1, 0, s90)?)?.sqr()?.mean_all()?.affine(0.5, 0.0)?) };
        let l = (spatial(&e_fwd)? + spatial(&e_bwd)? + temporal(&e_fwd, &e_prev_fwd)? + temporal(&e_bwd, &e_post_bwd)?)?;
        sum.add_weighted("smooth", l, w.smooth)
    }

    /// Blend entropy; the dynamic share outside the motion masks and the static share inside
    /// (logged whenever there are masks); opacity; the planes' total variation.
    fn blend_priors(&self, sum: &mut LossSum, b: &Batch, c: &CentreRenders) -> Result<()> {
        let w = &self.cfg.weights;
        if self.model.statics.is_some() {
            sum.add_weighted("entropy", blend_entropy(&c.ev.blend)?, w.entropy)?;
        }
        if let (Some(still), true) = (&b.still, self.model.statics.is_some()) {
            let m = Tensor::from_vec(still.clone(), (b.len(), 1), &self.device)?;
            sum.add_if_weighted("still", masked_mean(&c.dynamic_share, Some(&m))?, w.still)?;
            let l = masked_mean(&c.dynamic_share.neg()?.affine(1.0, 1.0)?, Some(&m.neg()?.affine(1.0, 1.0)?))?;
            sum.add_if_weighted("moving", l, w.moving)?;
        }
        self.opacity_and_tv(sum, &c.acc)
    }

    /// (1 − opacity)² of the centre rays (`acc`, (R, 1)) and the planes' total variation.
    fn opacity_and_tv(&self, sum: &mut LossSum, acc: &Tensor) -> Result<()> {
        let w = &self.cfg.weights;
        if w.opacity > 0.0 {
            sum.add_weighted("opacity", acc.neg()?.affine(1.0, 1.0)?.sqr()?.mean_all()?, w.opacity)?;
        }
        if w.tv > 0.0 {
            if let Some(l) = self.model.roughness()? {
                sum.add_weighted("tv", l, w.tv)?;
            }
        }
        Ok(())
    }

    /// Scale-shift-invariant depth of the renders with weights (R, S) at depths `z` (R, S)
    /// against the batch's disparity, decayed by 10 every `decay_iter` steps.
    fn depth_term(&self, sum: &mut LossSum, b: &Batch, step: usize, weights: &Tensor, z: &Tensor) -> Result<()> {
        let Some(d) = &b.disparity else { return Ok(()) };
        let decay = 10f64.powi((step / self.cfg.decay_iter) as i32);
        let rows = b.depth_rows();
        let disp = Tensor::from_vec(d[rows.clone()].to_vec(), (rows.len(), 1), &self.device)?;
        let depth = weights.mul(z)?.sum_keepdim(1)?.narrow(0, rows.start, rows.len())?;
        sum.add_weighted("depth", ssi_depth_loss(&depth, &disp)?, self.cfg.weights.depth / decay)
    }

    /// The priors from the data: scale-shift-invariant depth and optical flow through the
    /// projected scene flow, decayed by 10 every `decay_iter` steps.
    fn data_terms(&self, sum: &mut LossSum, b: &Batch, step: usize, c: &CentreRenders) -> Result<()> {
        let (w, dev) = (&self.cfg.weights, &self.device);
        let (r, s) = (b.len(), self.cfg.samples);
        let decay = 10f64.powi((step / self.cfg.decay_iter) as i32);
        self.depth_term(sum, b, step, &c.dyn_c.weights, &c.rays.z)?;
        let mut flow_terms = Vec::new();
        for (target, nbr, sf) in [(&b.flow_fwd, b.frame + 1, &c.sf_fwd), (&b.flow_bwd, b.frame.wrapping_sub(1), &c.sf_bwd)] {
            let Some((tgt, mask)) = target else { continue };
            let warped = weighted_sum(&c.dyn_c.weights, &(&c.pts + sf)?.reshape((r, s, 3))?)?; // (R, 3)
            let uv = self.project(&to_world(&warped, &self.norm)?, nbr)?;
            let tgt = Tensor::from_vec(tgt.clone(), (r, 2), dev)?;
            let mask = Tensor::from_vec(mask.clone(), (r, 1), dev)?;
            flow_terms.push(masked_mae(&uv, &tgt, Some(&mask))?);
        }
        if !flow_terms.is_empty() {
            sum.add_weighted("flow", Tensor::stack(&flow_terms, 0)?.sum_all()?, w.flow / decay)?;
        }
        Ok(())
    }
}
