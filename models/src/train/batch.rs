//! Ray batch sampling: which frame and which pixels a step trains on, with their colours and
//! priors (disparity, flow targets, motion masks) gathered for those pixels.

use rand::rngs::StdRng;
use rand::Rng;

use crate::blur::PatchLayout;
use crate::camera::pixel_centre;

use super::trainer::Trainer;

/// Per-step data: one frame, R pixels.
pub(super) struct Batch {
    pub(super) frame: usize,
    pub(super) n_rand: usize,
    pub(super) pix: Vec<f32>, // R·2 pixel centres
    pub(super) rgb: Vec<f32>, // R·3
    pub(super) disparity: Option<Vec<f32>>,
    pub(super) flow_fwd: Option<(Vec<f32>, Vec<f32>)>, // (R·2 target pixel positions, R mask)
    pub(super) flow_bwd: Option<(Vec<f32>, Vec<f32>)>,
    /// Hard-mined rows: after the `n_rand` random ones, or with patches after the supervised ones.
    pub(super) n_hard: usize,
    /// 1 for the rows outside the frame's motion mask, 0 inside (None: the frame has no mask).
    pub(super) still: Option<Vec<f32>>,
    /// Patches blurred on the pixel grid (`kernel.aperture = "dense"`): the rows above are the
    /// supervised pixels, `n_hard` hard-mined pixels (compared unblurred) and random ones (for
    /// the depth term); the layout's margin pixels are rendered for the blur only.
    pub(super) patches: Option<PatchLayout>,
}

impl Batch {
    pub(super) fn len(&self) -> usize {
        self.rgb.len() / 3
    }

    /// The rows the scale-shift-invariant depth term sees: its median and spread need pixels
    /// spread over the frame, so with patches only the rows after the supervised ones.
    pub(super) fn depth_rows(&self) -> std::ops::Range<usize> {
        self.patches.as_ref().map_or(0, |l| l.supervised.len())..self.len()
    }
}

/// `n` uniform numbers in [0, 1) (the depth strata's jitter).
pub(super) fn uniform(rng: &mut StdRng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.gen::<f32>()).collect()
}

impl Trainer<'_> {
    /// Shard `shard` of the batch of `step`: a random frame; random pixels (or patches with
    /// `kernel.aperture = "dense"`) then hard-mined ones from the motion mask, in the schedule's
    /// counts divided among the `cfg.shards` shards.
    pub(super) fn sample_batch(&self, step: usize, shard: usize, rng: &mut StdRng) -> Batch {
        let cfg = self.cfg;
        let share = |n: usize| n / cfg.shards + usize::from(shard < n % cfg.shards);
        let (w, h) = (self.data.width, self.data.height);
        let frame = rng.gen_range(0..self.data.frames.len());
        let pf = &self.frames[frame];
        // Without a kernel (warm-up, or `no-defocus`: NSFF keeps its ray count) the warm-up count.
        let n_rand = share(if !cfg.kernel_active(step) {
            cfg.rays
        } else if step < 2 * cfg.decay_iter {
            cfg.kernel_rays
        } else {
            cfg.late_rays
        });
        // Hard mining from the motion masks until `decay_iter`, with or without the kernel.
        let n_hard = if pf.motion_pixels.is_empty() || step >= cfg.decay_iter { 0 } else { share(cfg.hard_rays) };
        let (idx, patches) = if cfg.dense_blur(step) {
            // As many `patch`² squares as the random ray count asks for (at least one); then the
            // hard-mined pixels, scattered over the mover as without patches (with a single hard
            // pixel the depth and flow terms stall); then `rays / 2` random pixels, which the
            // depth term needs spread over the frame.
            let p = cfg.kernel.patch;
            let n_patches = ((n_rand as f64 / (p * p) as f64).round() as usize).max(1);
            let pi = p as i64;
            let patches: Vec<(i64, i64, usize)> = (0..n_patches).map(|_| (rng.gen_range(1 - pi..w as i64), rng.gen_range(1 - pi..h as i64), p)).collect();
            let mut extra: Vec<u32> = (0..n_hard).map(|_| pf.motion_pixels[rng.gen_range(0..pf.motion_pixels.len())]).collect();
            extra.extend((0..(share(cfg.rays) / 2).max(2)).map(|_| rng.gen_range(0..w * h) as u32));
            let layout = PatchLayout::new(w, h, cfg.kernel.margin(w), &patches, extra.len());
            (layout.supervised.iter().chain(&extra).map(|&j| j as usize).collect(), Some(layout))
        } else {
            let mut idx: Vec<usize> = (0..n_rand).map(|_| rng.gen_range(0..w * h)).collect();
            for _ in 0..n_hard {
                idx.push(pf.motion_pixels[rng.gen_range(0..pf.motion_pixels.len())] as usize);
            }
            (idx, None)
        };
        let f = &self.data.frames[frame];
        let mut pix = Vec::with_capacity(idx.len() * 2);
        let mut rgb = Vec::with_capacity(idx.len() * 3);
        for &j in &idx {
            pix.extend(pixel_centre(j, w));
            rgb.extend_from_slice(&f.rgb[j * 3..j * 3 + 3]);
        }
        let disparity = f.disparity.as_ref().map(|d| idx.iter().map(|&j| d[j]).collect());
        let still = f.motion_mask.as_ref().map(|m| idx.iter().map(|&j| if m[j] { 0.0 } else { 1.0 }).collect());
        let flow = |flow: &Option<Vec<f32>>, mask: &Option<Vec<f32>>, exists: bool| {
            if !exists {
                return None;
            }
            flow.as_ref().map(|fl| {
                let mut tgt = Vec::with_capacity(idx.len() * 2);
                let mut m = Vec::with_capacity(idx.len());
                for (r, &j) in idx.iter().enumerate() {
                    tgt.push(pix[r * 2] + fl[j * 2]);
                    tgt.push(pix[r * 2 + 1] + fl[j * 2 + 1]);
                    m.push(mask.as_ref().map(|mm| mm[j]).unwrap_or(1.0));
                }
                (tgt, m)
            })
        };
        let n = self.data.frames.len();
        Batch {
            n_hard,
            frame,
            n_rand,
            flow_fwd: flow(&f.flow_fwd, &f.flow_fwd_mask, frame + 1 < n),
            flow_bwd: flow(&f.flow_bwd, &f.flow_bwd_mask, frame > 0),
            pix,
            rgb,
            disparity,
            still,
            patches,
        }
    }

}
