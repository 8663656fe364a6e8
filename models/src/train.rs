//! The training loop: batches, the D²RF losses and schedule, Adam, checkpoints, the NaN/Inf
//! guard, the JSON-lines log and the export of the final model.
//!
//! Layout of `run_dir`:
//! ```text
//! run_dir/checkpoints/step-00000250/{weights.safetensors, optimizer.safetensors, state.json}
//! run_dir/checkpoints/latest          name of the newest complete checkpoint
//! run_dir/train_log.jsonl             one JSON object per line (steps and events)
//! run_dir/model/{model.safetensors, model.json}   the final model (see `TrainedModel::load`)
//! ```
//! Determinism: every random number of step `i` comes from an RNG seeded by (seed, i), so a run
//! resumed from a checkpoint draws the same batches, jitter and noise as an uninterrupted one.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use crate::camera::{mat4_tensor, sample_depths, Camera, Intrinsics, Mat4, NdcSpace, SceneNormalization};
use crate::config::{Ablation, TrainConfig};
use crate::data::Dataset;
use crate::error::{io_err, Error, Result};
use crate::blur::PatchLayout;
use crate::kernel::{BlurKernel, FixedLens, KernelGeometry, ThinLensKernel};
use crate::loss::{blend_entropy, masked_mae, masked_mean, masked_mse, psnr, ssi_depth_loss, Render};
use crate::optim::Adam;
use crate::render::{
    kernel_weighted_renders, kernel_weighted_renders_blended, layered_dof, layered_dof_blended, volume_render, weighted_sum, Composite,
};
use crate::scene::{ray_set, to_world, Blended, Evaluated, RaySet, SceneModel, Warped};

pub const LOG_FILE: &str = "train_log.jsonl";
pub const CHECKPOINT_DIR: &str = "checkpoints";
pub const MODEL_DIR: &str = "model";
/// Where `kernel.lens_fit`'s own run lives inside a run directory.
pub const LENS_FIT_DIR: &str = "lens-fit";
pub const MODEL_WEIGHTS: &str = "model.safetensors";
pub const MODEL_META: &str = "model.json";
/// Bumped when the checkpoint or model format changes.
pub const FORMAT_VERSION: u32 = 2;

/// Reported to the caller's callback every `log_every` steps.
#[derive(Debug, Clone, Serialize)]
pub struct TrainProgress {
    pub step: usize,
    pub iterations: usize,
    pub loss: f32,
    /// PSNR of the (blurred, kernel-rendered once the kernel is on) training reconstruction.
    pub psnr: f32,
    pub lr: f64,
    pub stage: &'static str,
    pub elapsed_s: f64,
}

/// What a `train` call did.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainSummary {
    /// Step reached (== iterations when complete). With a lens fit (`kernel.lens_fit`), steps
    /// and iterations count both runs: the fit's steps first, then the fields' run's.
    pub step: usize,
    pub iterations: usize,
    pub completed: bool,
    /// Step the run resumed from, if a checkpoint was found (counted as `step`).
    pub resumed_from: Option<usize>,
    pub steps_run: usize,
    pub seconds: f64,
    pub seconds_per_step: f64,
    pub final_loss: f32,
    pub final_psnr: f32,
    /// Non-finite losses/gradients caught by the guard (in this call).
    pub nonfinite_events: usize,
    /// Where the final model was written (when completed).
    pub model_dir: Option<PathBuf>,
    /// The thin lens the run learned (None for other kernels and a lens held fixed).
    pub lens: Option<FixedLens>,
    /// Seconds of the lens's own run (`kernel.lens_fit`; included in `seconds`), 0 without one.
    pub lens_fit_seconds: f64,
}

/// What the model directory's `model.json` holds.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ModelMeta {
    pub format_version: u32,
    pub config: TrainConfig,
    pub normalization: SceneNormalization,
    pub width: usize,
    pub height: usize,
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
    /// Training cameras in the user's world frame and their times in [0, 1].
    pub cameras: Vec<Camera>,
    pub times: Vec<f32>,
    pub step: usize,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct CheckpointState {
    format_version: u32,
    step: usize,
    adam_t: usize,
    lr_scale: f64,
    rollbacks: usize,
    seed: u64,
    config: serde_json::Value,
    frames: usize,
    width: usize,
    height: usize,
}

/// The normalisation `train` uses for a dataset (LLFF recentring and scaling; NDC with near 1).
pub fn scene_normalization(dataset: &Dataset) -> SceneNormalization {
    let poses: Vec<Mat4> = dataset.frames.iter().map(|f| f.c2w).collect();
    let ndc = dataset.ndc.then_some(NdcSpace { width: dataset.width as f32, height: dataset.height as f32, fx: dataset.fx, fy: dataset.fy, near: 1.0 });
    let far = dataset.frames.iter().filter_map(|f| f.near_far.map(|b| b[1])).fold(dataset.far, f32::max);
    SceneNormalization::from_poses(&poses, &dataset.nears(), far, ndc)
}

/// Rigid inverse of a camera-to-world matrix.
pub(crate) fn invert_rigid(m: &Mat4) -> Mat4 {
    let mut o = [[0.0f32; 4]; 4];
    for r in 0..3 {
        for c in 0..3 {
            o[r][c] = m[c][r];
        }
        o[r][3] = -(0..3).map(|k| m[k][r] * m[k][3]).sum::<f32>();
    }
    o[3][3] = 1.0;
    o
}

struct PreparedFrame {
    c2w: Tensor,   // (4, 4) normalised
    w2c: Mat4,     // normalised
    t: f32,        // network time in [−1, 1]
    t_prev: f32,
    t_post: f32,
    /// t ± 2 frames (the chain term).
    t_pp: f32,
    t_nn: f32,
    motion_pixels: Vec<u32>,
}

/// Per-step data: one frame, R pixels.
struct Batch {
    frame: usize,
    n_rand: usize,
    pix: Vec<f32>, // R·2 pixel centres
    rgb: Vec<f32>, // R·3
    disparity: Option<Vec<f32>>,
    flow_fwd: Option<(Vec<f32>, Vec<f32>)>, // (R·2 target pixel positions, R mask)
    flow_bwd: Option<(Vec<f32>, Vec<f32>)>,
    /// Hard-mined rows: after the `n_rand` random ones, or with patches after the supervised ones.
    n_hard: usize,
    /// 1 for the rows outside the frame's motion mask, 0 inside (None: the frame has no mask).
    still: Option<Vec<f32>>,
    /// Patches blurred on the pixel grid (`kernel.aperture = "dense"`): the rows above are the
    /// supervised pixels, `n_hard` hard-mined pixels (compared unblurred) and random ones (for
    /// the depth term); the layout's margin pixels are rendered for the blur only.
    patches: Option<PatchLayout>,
}

impl Batch {
    fn len(&self) -> usize {
        self.rgb.len() / 3
    }

    /// The rows the scale-shift-invariant depth term sees: its median and spread need pixels
    /// spread over the frame, so with patches only the rows after the supervised ones.
    fn depth_rows(&self) -> std::ops::Range<usize> {
        self.patches.as_ref().map_or(0, |l| l.supervised.len())..self.len()
    }
}

/// Named scalar loss terms of one step, for the log.
type Terms = Vec<(&'static str, Tensor)>;

struct Trainer<'a> {
    cfg: &'a TrainConfig,
    data: &'a Dataset,
    norm: SceneNormalization,
    intr: Intrinsics,
    frames: Vec<PreparedFrame>,
    model: SceneModel,
    device: Device,
}

/// A step's loss: the total, its named terms and the reconstruction MSE reported as PSNR.
struct StepLoss {
    total: Tensor,
    terms: Terms,
    mse: Tensor,
}

fn step_rng(seed: u64, step: usize) -> StdRng {
    // splitmix64 of (seed, step): independent streams per step.
    let mut z = seed ^ (step as u64).wrapping_add(1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    StdRng::seed_from_u64(z ^ (z >> 31))
}

fn stage_name(cfg: &TrainConfig, step: usize) -> &'static str {
    if step < cfg.kernel_start() {
        "warmup"
    } else if step < 2 * cfg.decay_iter {
        "kernel"
    } else {
        "late"
    }
}

fn uniform(rng: &mut StdRng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.gen::<f32>()).collect()
}

impl<'a> Trainer<'a> {
    fn new(data: &'a Dataset, cfg: &'a TrainConfig, device: &Device) -> Result<Self> {
        let norm = scene_normalization(data);
        let n = data.frames.len();
        let times: Vec<f32> = data.frames.iter().map(|f| 2.0 * f.time - 1.0).collect();
        let dt = if n > 1 { (times[n - 1] - times[0]) / (n - 1) as f32 } else { 0.0 };
        let mut frames = Vec::with_capacity(n);
        for (i, f) in data.frames.iter().enumerate() {
            let c2w = norm.normalize_c2w(&f.c2w);
            let motion_pixels = f
                .motion_mask
                .as_ref()
                .map(|m| m.iter().enumerate().filter(|(_, &b)| b).map(|(j, _)| j as u32).collect())
                .unwrap_or_default();
            frames.push(PreparedFrame {
                c2w: mat4_tensor(&c2w, device)?,
                w2c: invert_rigid(&c2w),
                t: times[i],
                t_prev: if i > 0 { times[i - 1] } else { times[i] - dt },
                t_post: if i + 1 < n { times[i + 1] } else { times[i] + dt },
                t_pp: if i > 1 { times[i - 2] } else { times[i] - 2.0 * dt },
                t_nn: if i + 2 < n { times[i + 2] } else { times[i] + 2.0 * dt },
                motion_pixels,
            });
        }
        let model = SceneModel::new(cfg, n, (data.width, data.height), device)?;
        let intr = Intrinsics { fx: data.fx, fy: data.fy, cx: data.cx, cy: data.cy };
        Ok(Self { cfg, data, norm, intr, frames, model, device: device.clone() })
    }

    /// The thin lens being learned: its CoC scale and every frame's focus (None for other
    /// kernels and a lens held fixed).
    fn learned_lens(&self) -> Result<Option<FixedLens>> {
        match &self.model.kernel {
            Some(BlurKernel::ThinLens(k)) if self.cfg.kernel.lens.is_none() => {
                let per_frame = (0..self.frames.len()).map(|f| k.lens(f)).collect::<Result<Vec<_>>>()?;
                Ok(Some(FixedLens { coc_px: per_frame.first().map_or(0.0, |l| l.0), focus: per_frame.iter().map(|l| l.1).collect() }))
            }
            _ => Ok(None),
        }
    }

    fn sample_batch(&self, step: usize, rng: &mut StdRng) -> Batch {
        let cfg = self.cfg;
        let (w, h) = (self.data.width, self.data.height);
        let frame = rng.gen_range(0..self.data.frames.len());
        let pf = &self.frames[frame];
        // Without a kernel (warm-up, or `no-defocus`: NSFF keeps its ray count) the warm-up count.
        let n_rand = if !cfg.kernel_active(step) {
            cfg.rays
        } else if step < 2 * cfg.decay_iter {
            cfg.kernel_rays
        } else {
            cfg.late_rays
        };
        // Hard mining from the motion masks until `decay_iter`, with or without the kernel.
        let n_hard = if pf.motion_pixels.is_empty() || step >= cfg.decay_iter { 0 } else { cfg.hard_rays };
        let (idx, patches) = if cfg.dense_blur(step) {
            // As many `patch`² squares as the random ray count asks for (at least one); then the
            // hard-mined pixels, scattered over the mover as without patches (they matter: with
            // one hard pixel the depth and flow terms stall — README "Measured"); then `rays / 2`
            // random pixels, which the depth term needs spread over the frame.
            let p = cfg.kernel.patch;
            let n_patches = ((n_rand as f64 / (p * p) as f64).round() as usize).max(1);
            let pi = p as i64;
            let patches: Vec<(i64, i64, usize)> = (0..n_patches).map(|_| (rng.gen_range(1 - pi..w as i64), rng.gen_range(1 - pi..h as i64), p)).collect();
            let mut extra: Vec<u32> = (0..n_hard).map(|_| pf.motion_pixels[rng.gen_range(0..pf.motion_pixels.len())]).collect();
            extra.extend((0..(cfg.rays / 2).max(2)).map(|_| rng.gen_range(0..w * h) as u32));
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

    fn noise(&self, rng: &mut StdRng, n: usize) -> Result<Option<Tensor>> {
        if self.cfg.raw_noise_std <= 0.0 {
            return Ok(None);
        }
        let d = Normal::new(0.0f32, self.cfg.raw_noise_std as f32).expect("valid std");
        let v: Vec<f32> = (0..n).map(|_| d.sample(rng)).collect();
        Ok(Some(Tensor::from_vec(v, (n, 1), &self.device)?))
    }

    /// Scene flow zeroed beyond the NDC depth cutoff: sf (M·S, 3), pts (M·S, 3).
    fn cut_far_flow(&self, sf: &Tensor, pts: &Tensor) -> Result<Tensor> {
        if self.norm.ndc.is_none() {
            return Ok(sf.clone());
        }
        let keep = pts.narrow(1, 2, 1)?.le(self.cfg.sf_far_cutoff as f64)?.to_dtype(DType::F32)?;
        Ok(sf.broadcast_mul(&keep)?)
    }

    /// Scene flow in the normalised Euclidean world: to_world(x + sf) − to_world(x), (M, S, 3).
    fn euclidean_flow(&self, pts: &Tensor, sf: &Tensor, m: usize, s: usize) -> Result<Tensor> {
        let a = to_world(&(pts + sf)?, &self.norm)?;
        let b = to_world(pts, &self.norm)?;
        Ok((a - b)?.reshape((m, s, 3))?)
    }

    /// Project normalised-world points (R, 3) into frame `j`: pixel coordinates (R, 2).
    fn project(&self, pts: &Tensor, j: usize) -> Result<Tensor> {
        let w2c = mat4_tensor(&self.frames[j].w2c, &self.device)?;
        let rot_t = w2c.narrow(0, 0, 3)?.narrow(1, 0, 3)?.t()?;
        let trans = w2c.narrow(0, 0, 3)?.narrow(1, 3, 1)?.t()?;
        let cam = pts.matmul(&rot_t)?.broadcast_add(&trans)?;
        let depth = cam.narrow(1, 2, 1)?.neg()?.maximum(1e-3)?; // −Z, kept positive
        let u = (cam.narrow(1, 0, 1)? / &depth)?.affine(self.intr.fx as f64, self.intr.cx as f64)?;
        let v = (cam.narrow(1, 1, 1)? / &depth)?.affine(-self.intr.fy as f64, self.intr.cy as f64)?;
        Ok(Tensor::cat(&[u, v], 1)?)
    }

    /// The total loss of one step and its named terms.
    fn losses(&self, b: &Batch, step: usize, rng: &mut StdRng) -> Result<StepLoss> {
        let cfg = self.cfg;
        let dev = &self.device;
        let r = b.len();
        let s = cfg.samples;
        let pf = &self.frames[b.frame];
        let gt = Tensor::from_vec(b.rgb.clone(), (r, 3), dev)?;
        let pix = Tensor::from_vec(b.pix.clone(), (r, 2), dev)?;
        let (near, far) = self.norm.sample_range();
        let jitter = uniform(rng, r * s);
        let z = sample_depths(r, s, near, far, Some(&jitter), dev)?;
        let mut terms: Terms = Vec::new();

        // ---- Centre rays: the ordinary render every geometric term uses.
        let centre = ray_set(&pix, None, self.intr, &pf.c2w, &self.norm, &z)?;
        let noise = self.noise(rng, r * s)?;
        let ev = self.model.evaluate(&centre, pf.t, noise.as_ref())?;
        let pts = centre.flat_pts()?;
        let sf_fwd = self.cut_far_flow(&ev.dy.sf_fwd, &pts)?; // (R·S, 3)
        let sf_bwd = self.cut_far_flow(&ev.dy.sf_bwd, &pts)?;
        let (post, prev) = self.model.evaluate_warped_pair(&centre, (&(&pts + &sf_fwd)?, pf.t_post), (&(&pts + &sf_bwd)?, pf.t_prev), noise.as_ref())?;

        let dyn_c = volume_render(&ev.alpha_dy, &ev.rgb_dy)?;
        let Blended { rgb: full_c, weights: w_full, dynamic_share, acc } = ev.blended(&dyn_c)?;
        // The photometric masks and mixes take the dynamic share as a constant.
        let w_dd = dynamic_share.detach();
        let post_c = volume_render(&post.alpha, &post.rgb)?;
        let prev_c = volume_render(&prev.alpha, &prev.rgb)?;
        let prob_fwd = ev.dy.prob_fwd.reshape((r, s))?;
        let prob_bwd = ev.dy.prob_bwd.reshape((r, s))?;
        // P = Σ w_nbr.detach() (1 − p): where the warped render is trusted.
        let p_post = (post_c.weights.detach() * prob_fwd.neg()?.affine(1.0, 1.0)?)?.sum_keepdim(1)?;
        let p_prev = (prev_c.weights.detach() * prob_bwd.neg()?.affine(1.0, 1.0)?)?.sum_keepdim(1)?;

        // ---- Photometric renders: through the blur kernel once it is on; with patches, of the
        // supervised pixels only (the first `n_rand` from random pixels, the rest hard-mined).
        let kernel_on = cfg.kernel_active(step) && self.model.kernel.is_some();
        let cross = cfg.ablation.uses_cross_time();
        let (gt_ph, w_dd_ph, full_ph, dyn_ph, n_rand) = match &b.patches {
            Some(l) => {
                let at = |x: &Tensor| x.narrow(0, 0, l.supervised.len() + b.n_hard);
                (at(&gt)?, at(&w_dd)?, at(&full_c)?, at(&dyn_c.rgb)?, l.supervised.len())
            }
            None => (gt.clone(), w_dd.clone(), full_c.clone(), dyn_c.rgb.clone(), b.n_rand.min(r)),
        };
        let (rgb_full, rgb_dy, rgb_post, rgb_prev, align) = match (&b.patches, &self.model.kernel) {
            (Some(layout), Some(BlurKernel::ThinLens(lens))) => {
                let (full, dy) = self.dense_renders(b, layout, lens, &centre, (&full_c, &w_full), &dyn_c, rng)?;
                (Render::One(full), Render::One(dy), None, None, None)
            }
            (_, Some(kernel)) if kernel_on => self.kernel_renders(kernel, b.frame, &pix, &z, rng, cross)?,
            _ => (Render::One(full_c.clone()), Render::One(dyn_c.rgb.clone()), None, None, None),
        };
        let (rgb_full, rgb_dy) = if kernel_on && !cfg.kernel.dynamic_blur {
            (rgb_full.mix(&full_ph, &w_dd_ph)?, rgb_dy.mix(&dyn_ph, &w_dd_ph)?)
        } else {
            (rgb_full, rgb_dy)
        };
        let (rgb_post, rgb_prev) = match (rgb_post, rgb_prev) {
            (Some(a), Some(b)) => (a, b),
            _ => (post_c.rgb.clone(), prev_c.rgb.clone()),
        };

        let stage1 = step < cfg.decay_iter;
        let mask_dd = if stage1 { None } else { Some(&w_dd) };
        let (rgb_full, gt_rand) = (rgb_full.head(n_rand)?, gt_ph.narrow(0, 0, n_rand)?);
        let full = rgb_full.loss(&gt_rand, None)?;
        let mse_report = match rgb_full {
            Render::One(_) => full.clone(),
            Render::Pair(..) => masked_mse(&rgb_full.mean()?, &gt_rand, None)?.detach(),
        };
        terms.push(("full", full.clone()));
        let mut total = full;
        let l_dy = rgb_dy.loss(&gt_ph, if stage1 { None } else { Some(&w_dd_ph) })?;
        terms.push(("dynamic", l_dy.clone()));
        total = (total + l_dy)?;
        if cross {
            let (mp, mv) = match mask_dd {
                Some(m) => ((&p_post * m)?, (&p_prev * m)?),
                None => (p_post.clone(), p_prev.clone()),
            };
            let l = (masked_mse(&rgb_post, &gt, Some(&mp))? + masked_mse(&rgb_prev, &gt, Some(&mv))?)?;
            terms.push(("cross_time", l.clone()));
            total = (total + l)?;
        }
        if cross && cfg.chain && step >= 2 * cfg.decay_iter {
            // Warp once more from the neighbour (t±1 → t±2), alternating the direction per step.
            let backward = step & 1 == 0;
            let (nbr, pts_n, t2) = if backward {
                (&prev, (&pts + &sf_bwd)?, pf.t_pp)
            } else {
                (&post, (&pts + &sf_fwd)?, pf.t_nn)
            };
            let sf2 = if backward { &nbr.dy.sf_bwd } else { &nbr.dy.sf_fwd };
            let pts2 = (&pts_n + self.cut_far_flow(sf2, &pts_n)?)?;
            let far = self.model.evaluate_warped(&centre, &pts2, t2, noise.as_ref())?;
            let c = volume_render(&far.alpha, &far.rgb)?;
            let l = masked_mse(&c.rgb, &gt, Some(&w_dd))?;
            terms.push(("chain", l.clone()));
            total = (total + l)?;
        }
        let w = &cfg.weights;
        // Disocclusion prior.
        let l = (ev.dy.prob_fwd.abs()?.mean_all()? + ev.dy.prob_bwd.abs()?.mean_all()?)?;
        terms.push(("prob_reg", l.clone()));
        total = (total + (l * w.prob_reg)?)?;
        // Cycle consistency: the neighbour's flow back must undo ours where not disoccluded.
        let l = (masked_mae(&sf_fwd, &post.dy.sf_bwd.neg()?, Some(&ev.dy.prob_fwd.neg()?.affine(1.0, 1.0)?))?
            + masked_mae(&sf_bwd, &prev.dy.sf_fwd.neg()?, Some(&ev.dy.prob_bwd.neg()?.affine(1.0, 1.0)?))?)?;
        terms.push(("cycle", l.clone()));
        total = (total + (l * w.cycle)?)?;
        // Scene-flow L1, weighted by the dynamic compositing weights.
        let wfg = dyn_c.weights.reshape((r * s, 1))?;
        let l = (sf_fwd.broadcast_mul(&wfg)?.abs()?.mean_all()? + sf_bwd.broadcast_mul(&wfg)?.abs()?.mean_all()?)?;
        terms.push(("sf_reg", l.clone()));
        total = (total + (l * w.sf_reg)?)?;
        // Smoothness (Euclidean): spatial over the nearest 95 % of samples, temporal over 90 %.
        let e_fwd = self.euclidean_flow(&pts, &sf_fwd, r, s)?;
        let e_bwd = self.euclidean_flow(&pts, &sf_bwd, r, s)?;
        let pts_prev = (&pts + &sf_bwd)?;
        let pts_post = (&pts + &sf_fwd)?;
        let e_prev_fwd = self.euclidean_flow(&pts_prev, &self.cut_far_flow(&prev.dy.sf_fwd, &pts_prev)?, r, s)?;
        let e_post_bwd = self.euclidean_flow(&pts_post, &self.cut_far_flow(&post.dy.sf_bwd, &pts_post)?, r, s)?;
        let s95 = ((s as f32 * 0.95).ceil() as usize).clamp(2, s);
        let s90 = ((s as f32 * 0.9).ceil() as usize).clamp(1, s);
        let spatial = |e: &Tensor| -> Result<Tensor> { Ok((e.narrow(1, 1, s95 - 1)? - e.narrow(1, 0, s95 - 1)?)?.abs()?.mean_all()?) };
        let temporal = |a: &Tensor, b: &Tensor| -> Result<Tensor> { Ok((a.narrow(1, 0, s90)? - b.narrow(1, 0, s90)?)?.sqr()?.mean_all()?.affine(0.5, 0.0)?) };
        let l = (spatial(&e_fwd)? + spatial(&e_bwd)? + temporal(&e_fwd, &e_prev_fwd)? + temporal(&e_bwd, &e_post_bwd)?)?;
        terms.push(("smooth", l.clone()));
        total = (total + (l * w.smooth)?)?;
        // Blend entropy.
        if self.model.statics.is_some() {
            let l = blend_entropy(&ev.blend)?;
            terms.push(("entropy", l.clone()));
            total = (total + (l * w.entropy)?)?;
        }
        // The dynamic share outside the motion masks and the static share inside: logged
        // whenever there are masks.
        if let (Some(still), true) = (&b.still, self.model.statics.is_some()) {
            let m = Tensor::from_vec(still.clone(), (r, 1), dev)?;
            let l = masked_mean(&dynamic_share, Some(&m))?;
            terms.push(("still", l.clone()));
            if w.still > 0.0 {
                total = (total + (l * w.still)?)?;
            }
            let l = masked_mean(&dynamic_share.neg()?.affine(1.0, 1.0)?, Some(&m.neg()?.affine(1.0, 1.0)?))?;
            terms.push(("moving", l.clone()));
            if w.moving > 0.0 {
                total = (total + (l * w.moving)?)?;
            }
        }
        if w.opacity > 0.0 {
            let l = acc.neg()?.affine(1.0, 1.0)?.sqr()?.mean_all()?;
            terms.push(("opacity", l.clone()));
            total = (total + (l * w.opacity)?)?;
        }
        if w.tv > 0.0 {
            if let Some(l) = self.model.roughness()? {
                terms.push(("tv", l.clone()));
                total = (total + (l * w.tv)?)?;
            }
        }
        // Data terms, decayed by 10 every decay_iter steps.
        let decay = 10f64.powi((step / cfg.decay_iter) as i32);
        if let Some(d) = &b.disparity {
            let rows = b.depth_rows();
            let disp = Tensor::from_vec(d[rows.clone()].to_vec(), (rows.len(), 1), dev)?;
            let depth = dyn_c.weights.mul(&centre.z)?.sum_keepdim(1)?.narrow(0, rows.start, rows.len())?;
            let l = ssi_depth_loss(&depth, &disp)?;
            terms.push(("depth", l.clone()));
            total = (total + (l * (w.depth / decay))?)?;
        }
        let mut flow_terms = Vec::new();
        for (target, nbr, sf) in [(&b.flow_fwd, b.frame + 1, &sf_fwd), (&b.flow_bwd, b.frame.wrapping_sub(1), &sf_bwd)] {
            let Some((tgt, mask)) = target else { continue };
            let warped = weighted_sum(&dyn_c.weights, &(&pts + sf)?.reshape((r, s, 3))?)?; // (R, 3)
            let uv = self.project(&to_world(&warped, &self.norm)?, nbr)?;
            let tgt = Tensor::from_vec(tgt.clone(), (r, 2), dev)?;
            let mask = Tensor::from_vec(mask.clone(), (r, 1), dev)?;
            flow_terms.push(masked_mae(&uv, &tgt, Some(&mask))?);
        }
        if !flow_terms.is_empty() {
            let l = Tensor::stack(&flow_terms, 0)?.sum_all()?;
            terms.push(("flow", l.clone()));
            total = (total + (l * (w.flow / decay))?)?;
        }
        if let Some(a) = align {
            if (step as f64) < w.align_end * cfg.iterations as f64 {
                terms.push(("align", a.clone()));
                total = (total + (a * w.align)?)?;
            }
        }
        Ok(StepLoss { total, terms, mse: mse_report })
    }

    /// Kernel-ray renders (layered DoF, or post-hoc for `no-layered`): full, dynamic and — with
    /// `kernel_cross_time` — warped; plus the alignment loss.
    #[allow(clippy::type_complexity)]
    fn kernel_renders(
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
        let geom = KernelGeometry { width: self.data.width, height: self.data.height, fx: self.data.fx, fy: self.data.fy, near: self.norm.near };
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
    fn dense_renders(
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

    /// Expected disparity near/z of renders with per-sample weights w (R, S) at sample depths z
    /// (R, S): NDC depth t is 1 − ndc_near/z; the thin lens measures disparity from `norm.near`.
    fn disparity(&self, w: &Tensor, z: &Tensor) -> Result<Tensor> {
        let d = match &self.norm.ndc {
            Some(ndc) => z.affine(-(self.norm.near / ndc.near) as f64, (self.norm.near / ndc.near) as f64)?,
            None => z.recip()?.affine(self.norm.near as f64, 0.0)?,
        };
        Ok((w * d)?.sum_keepdim(1)?)
    }

    fn warped_pair(&self, rays: &RaySet, ev: &Evaluated, pf: &PreparedFrame, noise: Option<&Tensor>) -> Result<(Warped, Warped)> {
        let pts = rays.flat_pts()?;
        let fwd = self.cut_far_flow(&ev.dy.sf_fwd, &pts)?;
        let bwd = self.cut_far_flow(&ev.dy.sf_bwd, &pts)?;
        self.model.evaluate_warped_pair(rays, (&(&pts + fwd)?, pf.t_post), (&(&pts + bwd)?, pf.t_prev), noise)
    }
}

/// The centre of pixel `j` (row-major, `w` wide) in pixel coordinates.
pub(crate) fn pixel_centre(j: usize, w: usize) -> [f32; 2] {
    [(j % w) as f32 + 0.5, (j / w) as f32 + 0.5]
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension("tmp");
    {
        let mut f = fs::File::create(&tmp).map_err(io_err(&tmp))?;
        f.write_all(bytes).map_err(io_err(&tmp))?;
        f.sync_all().map_err(io_err(&tmp))?;
    }
    fs::rename(&tmp, path).map_err(io_err(path))
}

fn checkpoint_root(run_dir: &Path) -> PathBuf {
    run_dir.join(CHECKPOINT_DIR)
}

/// The newest complete checkpoint directory of a run, if any.
pub fn latest_checkpoint(run_dir: &Path) -> Result<Option<PathBuf>> {
    let latest = checkpoint_root(run_dir).join("latest");
    match fs::read_to_string(&latest) {
        Ok(name) => {
            let dir = checkpoint_root(run_dir).join(name.trim());
            Ok(dir.join("state.json").exists().then_some(dir))
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(Error::Io { path: latest, source: e }),
    }
}

/// Kernel points `from..from + n` of every pixel, as one estimate with weights `kw` (R, n).
struct PointSet {
    kw: Tensor,
    from: usize,
    n: usize,
}

struct RunState {
    step: usize,
    lr_scale: f64,
    rollbacks: usize,
}

fn save_checkpoint(run_dir: &Path, t: &Trainer, adam: &Adam, st: &RunState) -> Result<()> {
    let root = checkpoint_root(run_dir);
    fs::create_dir_all(&root).map_err(io_err(&root))?;
    let name = format!("step-{:08}", st.step);
    let tmp = root.join(format!(".tmp-{name}"));
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(io_err(&tmp))?;
    }
    fs::create_dir_all(&tmp).map_err(io_err(&tmp))?;
    t.model.varmap.save(tmp.join("weights.safetensors"))?;
    candle_core::safetensors::save(&adam.state_tensors(), tmp.join("optimizer.safetensors"))?;
    let state = CheckpointState {
        format_version: FORMAT_VERSION,
        step: st.step,
        adam_t: adam.t,
        lr_scale: st.lr_scale,
        rollbacks: st.rollbacks,
        seed: t.cfg.seed,
        config: t.cfg.schedule_identity(),
        frames: t.data.frames.len(),
        width: t.data.width,
        height: t.data.height,
    };
    write_atomic(&tmp.join("state.json"), &serde_json::to_vec_pretty(&state)?)?;
    let dst = root.join(&name);
    if dst.exists() {
        fs::remove_dir_all(&dst).map_err(io_err(&dst))?;
    }
    fs::rename(&tmp, &dst).map_err(io_err(&dst))?;
    write_atomic(&root.join("latest"), name.as_bytes())?;
    // Prune old checkpoints, newest first kept.
    let mut all: Vec<String> = fs::read_dir(&root)
        .map_err(io_err(&root))?
        .filter_map(|e| e.ok().map(|e| e.file_name().to_string_lossy().into_owned()))
        .filter(|n| n.starts_with("step-"))
        .collect();
    all.sort();
    let keep = t.cfg.keep_checkpoints.max(1);
    if all.len() > keep {
        for old in &all[..all.len() - keep] {
            if *old != name {
                let _ = fs::remove_dir_all(root.join(old));
            }
        }
    }
    Ok(())
}

fn load_checkpoint(dir: &Path, t: &Trainer, adam: &mut Adam) -> Result<RunState> {
    let sp = dir.join("state.json");
    let state: CheckpointState = serde_json::from_slice(&fs::read(&sp).map_err(io_err(&sp))?)?;
    let incompatible = |reason: String| Error::IncompatibleCheckpoint { dir: dir.to_path_buf(), reason };
    if state.format_version != FORMAT_VERSION {
        return Err(incompatible(format!("format version {} (this build writes {FORMAT_VERSION})", state.format_version)));
    }
    if state.config != t.cfg.schedule_identity() {
        return Err(incompatible("the training config differs (start a new run directory or restore the config)".into()));
    }
    if (state.frames, state.width, state.height) != (t.data.frames.len(), t.data.width, t.data.height) {
        return Err(incompatible(format!("dataset shape differs ({} frames {}×{})", state.frames, state.width, state.height)));
    }
    let mut vm = t.model.varmap.clone();
    vm.load(dir.join("weights.safetensors"))?;
    let opt = candle_core::safetensors::load(dir.join("optimizer.safetensors"), &t.device)?;
    adam.load_state(opt, state.adam_t)?;
    Ok(RunState { step: state.step, lr_scale: state.lr_scale, rollbacks: state.rollbacks })
}

struct Log {
    file: fs::File,
}

impl Log {
    fn open(path: &Path) -> Result<Self> {
        let file = fs::OpenOptions::new().create(true).append(true).open(path).map_err(io_err(path))?;
        Ok(Self { file })
    }
    fn write(&mut self, v: serde_json::Value) {
        // A full disk must not kill a long training: the log is best effort.
        let _ = writeln!(self.file, "{v}");
    }
}

/// Train D²RF on `dataset` in `run_dir` (resuming from its newest checkpoint) and write the
/// final model to `run_dir/model/`; `on_progress` is called every `cfg.log_every` steps. With
/// `kernel.lens_fit`, the thin lens is first fitted by a run of its own (under `run_dir/lens-fit`,
/// resumable too) and then held fixed while the fields are trained; progress and `stop_after`
/// count the steps of both runs.
pub fn train(dataset: &Dataset, cfg: &TrainConfig, run_dir: &Path, device: &Device, on_progress: &mut dyn FnMut(&TrainProgress)) -> Result<TrainSummary> {
    cfg.validate()?;
    dataset.validate()?;
    let Some(mut fit_cfg) = cfg.lens_fit_run() else {
        return train_run(dataset, cfg, run_dir, device, on_progress);
    };
    let fit_steps = fit_cfg.iterations;
    let total = cfg.total_steps();
    let stop = cfg.stop_after.unwrap_or(usize::MAX).min(total);
    fit_cfg.stop_after = Some(stop.min(fit_steps));
    let fit = train_run(dataset, &fit_cfg, &run_dir.join(LENS_FIT_DIR), device, &mut |p| on_progress(&TrainProgress { iterations: total, stage: "lens", ..p.clone() }))?;
    let lens = match (&fit.lens, fit.completed) {
        (Some(lens), true) => lens.clone(),
        _ => return Ok(TrainSummary { iterations: total, model_dir: None, lens_fit_seconds: fit.seconds, ..fit }),
    };
    let mut main = cfg.clone();
    main.kernel.lens = Some(lens.clone());
    main.kernel.lens_fit.steps = 0;
    main.stop_after = Some(stop - fit_steps);
    let mut s = train_run(dataset, &main, run_dir, device, &mut |p| on_progress(&TrainProgress { step: p.step + fit_steps, iterations: total, ..p.clone() }))?;
    // Steps count over both runs, as the progress does: the fit's, then the fields' run's.
    s.step += fit_steps;
    s.iterations = total;
    s.resumed_from = s.resumed_from.map(|r| r + fit_steps).or(fit.resumed_from);
    s.lens = Some(lens);
    s.lens_fit_seconds = fit.seconds;
    s.seconds += fit.seconds;
    s.steps_run += fit.steps_run;
    s.seconds_per_step = if s.steps_run > 0 { s.seconds / s.steps_run as f64 } else { 0.0 };
    s.nonfinite_events += fit.nonfinite_events;
    Ok(s)
}

/// One training run of `cfg` (the whole of `train` without `kernel.lens_fit`).
fn train_run(dataset: &Dataset, cfg: &TrainConfig, run_dir: &Path, device: &Device, on_progress: &mut dyn FnMut(&TrainProgress)) -> Result<TrainSummary> {
    fs::create_dir_all(run_dir).map_err(io_err(run_dir))?;
    let trainer = Trainer::new(dataset, cfg, device)?;
    let mut adam = Adam::new(trainer.model.named_vars())?;
    let mut st = RunState { step: 0, lr_scale: 1.0, rollbacks: 0 };
    let mut resumed_from = None;
    if let Some(dir) = latest_checkpoint(run_dir)? {
        st = load_checkpoint(&dir, &trainer, &mut adam)?;
        resumed_from = Some(st.step);
    }
    let mut log = Log::open(&run_dir.join(LOG_FILE))?;
    if let Some(s) = resumed_from {
        log.write(serde_json::json!({"event": "resume", "step": s}));
    } else {
        log.write(serde_json::json!({"event": "start", "config": cfg}));
    }
    let start = Instant::now();
    let first_step = st.step;
    let mut snapshot = adam.snapshot()?;
    let mut events = 0usize;
    let (mut last_loss, mut last_psnr) = (f32::NAN, f32::NAN);
    let stop = cfg.stop_after.unwrap_or(usize::MAX).min(cfg.iterations);
    // Per-step timings on stderr (forward, backward, update) for profiling.
    let profile = std::env::var_os("D2RF_PROFILE_STEPS").is_some();
    while st.step < stop {
        let step = st.step;
        let mut rng = step_rng(cfg.seed, step);
        let batch = trainer.sample_batch(step, &mut rng);
        let t_fwd = Instant::now();
        let losses = trainer.losses(&batch, step, &mut rng)?;
        let loss_v = losses.total.to_scalar::<f32>()?;
        let t_fwd = t_fwd.elapsed().as_secs_f64();
        let t_bwd = Instant::now();
        let mut bad: Option<String> = None;
        let mut grads = None;
        if !loss_v.is_finite() {
            bad = Some(format!("loss {loss_v}"));
        } else {
            let g = losses.total.backward()?;
            let norm = adam.grad_norm(&g)?;
            if !norm.is_finite() {
                bad = Some(format!("gradient norm {norm}"));
            } else {
                grads = Some((g, norm));
            }
        }
        let t_bwd = t_bwd.elapsed().as_secs_f64();
        let t_opt = Instant::now();
        let lr = cfg.lr_at(step) * st.lr_scale;
        match grads {
            Some((mut g, norm)) if bad.is_none() => {
                let scale = if cfg.grad_clip > 0.0 && norm > cfg.grad_clip { cfg.grad_clip / norm } else { 1.0 };
                if let (Some(BlurKernel::ThinLens(k)), true) = (&trainer.model.kernel, step < cfg.kernel.lens_fit.hold) {
                    // `kernel.lens_fit.hold`: no update for c yet (a held lens has no variable).
                    g.remove(k.coc_param());
                }
                adam.step(&g, lr, scale)?;
                last_loss = loss_v;
                last_psnr = psnr(losses.mse.to_scalar::<f32>()?);
            }
            _ => {
                let what = bad.unwrap_or_default();
                events += 1;
                st.rollbacks += 1;
                adam.restore(&snapshot)?;
                st.lr_scale *= cfg.rollback_lr_factor;
                log.write(serde_json::json!({
                    "event": "nonfinite", "step": step, "what": what,
                    "action": "skipped step, rolled back to last good snapshot, lowered lr",
                    "lr_scale": st.lr_scale, "rollbacks": st.rollbacks,
                }));
                if st.rollbacks > cfg.max_rollbacks {
                    return Err(Error::Diverged(format!("{} non-finite steps (last at step {step}: {what})", st.rollbacks)));
                }
            }
        }
        if profile {
            eprintln!("step {step}: forward {t_fwd:.3}s backward {t_bwd:.3}s update {:.3}s", t_opt.elapsed().as_secs_f64());
        }
        st.step += 1;
        // Only finite parameters become the rollback target (an update can overflow them even
        // when the loss and gradient it came from were finite).
        if every(st.step, cfg.snapshot_every) && last_loss.is_finite() && adam.params_finite()? {
            snapshot = adam.snapshot()?;
        }
        if every(st.step, cfg.log_every) || st.step == stop {
            let mut rec = serde_json::json!({
                "step": st.step, "loss": last_loss, "psnr": last_psnr, "lr": lr,
                "stage": stage_name(cfg, step), "elapsed_s": start.elapsed().as_secs_f64(),
            });
            for (name, t) in &losses.terms {
                rec[*name] = serde_json::json!(t.to_scalar::<f32>().unwrap_or(f32::NAN));
            }
            if let Some(lens) = trainer.learned_lens()? {
                rec["coc_px"] = serde_json::json!(lens.coc_px);
            }
            log.write(rec);
            on_progress(&TrainProgress {
                step: st.step,
                iterations: cfg.iterations,
                loss: last_loss,
                psnr: last_psnr,
                lr,
                stage: stage_name(cfg, step),
                elapsed_s: start.elapsed().as_secs_f64(),
            });
        }
        if every(st.step, cfg.checkpoint_every) || st.step == stop {
            // Never persist non-finite weights: roll back first.
            if !adam.params_finite()? {
                events += 1;
                st.rollbacks += 1;
                adam.restore(&snapshot)?;
                st.lr_scale *= cfg.rollback_lr_factor;
                log.write(serde_json::json!({
                    "event": "nonfinite", "step": st.step, "what": "parameters before checkpoint",
                    "action": "rolled back to last good snapshot, lowered lr", "lr_scale": st.lr_scale, "rollbacks": st.rollbacks,
                }));
            }
            save_checkpoint(run_dir, &trainer, &adam, &st)?;
        }
    }
    let completed = st.step >= cfg.iterations;
    let model_dir = if completed { Some(write_model(run_dir, &trainer, st.step)?) } else { None };
    let lens = trainer.learned_lens()?;
    let steps_run = st.step - first_step;
    let seconds = start.elapsed().as_secs_f64();
    log.write(serde_json::json!({"event": if completed { "done" } else { "stopped" }, "step": st.step, "seconds": seconds, "lens": lens}));
    Ok(TrainSummary {
        step: st.step,
        iterations: cfg.iterations,
        completed,
        resumed_from,
        steps_run,
        seconds,
        seconds_per_step: if steps_run > 0 { seconds / steps_run as f64 } else { 0.0 },
        final_loss: last_loss,
        final_psnr: last_psnr,
        nonfinite_events: events,
        model_dir,
        lens,
        lens_fit_seconds: 0.0,
    })
}

/// `step` is a multiple of `n` (n = 0 counts as 1).
#[allow(unknown_lints, clippy::manual_is_multiple_of)] // is_multiple_of needs Rust 1.87; MSRV is 1.85
fn every(step: usize, n: usize) -> bool {
    step % n.max(1) == 0
}

fn write_model(run_dir: &Path, t: &Trainer, step: usize) -> Result<PathBuf> {
    let dir = run_dir.join(MODEL_DIR);
    let tmp = run_dir.join(".tmp-model");
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(io_err(&tmp))?;
    }
    fs::create_dir_all(&tmp).map_err(io_err(&tmp))?;
    t.model.varmap.save(tmp.join(MODEL_WEIGHTS))?;
    let d = t.data;
    let meta = ModelMeta {
        format_version: FORMAT_VERSION,
        config: t.cfg.clone(),
        normalization: t.norm.clone(),
        width: d.width,
        height: d.height,
        fx: d.fx,
        fy: d.fy,
        cx: d.cx,
        cy: d.cy,
        cameras: d.frames.iter().map(|f| Camera { width: d.width, height: d.height, fx: d.fx, fy: d.fy, cx: d.cx, cy: d.cy, c2w: f.c2w }).collect(),
        times: d.frames.iter().map(|f| f.time).collect(),
        step,
    };
    write_atomic(&tmp.join(MODEL_META), &serde_json::to_vec_pretty(&meta)?)?;
    if dir.exists() {
        fs::remove_dir_all(&dir).map_err(io_err(&dir))?;
    }
    fs::rename(&tmp, &dir).map_err(io_err(&dir))?;
    Ok(dir)
}

/// Copy the final model of `run_dir` (`model.safetensors`, `model.json`) into `out_dir`.
pub fn export(run_dir: &Path, out_dir: &Path) -> Result<()> {
    let src = run_dir.join(MODEL_DIR);
    fs::create_dir_all(out_dir).map_err(io_err(out_dir))?;
    for f in [MODEL_WEIGHTS, MODEL_META] {
        let from = src.join(f);
        let to = out_dir.join(f);
        let tmp = out_dir.join(format!(".{f}.tmp"));
        fs::copy(&from, &tmp).map_err(io_err(&from))?;
        fs::rename(&tmp, &to).map_err(io_err(&to))?;
    }
    Ok(())
}

/// Gradient norm of every trainable variable after one loss evaluation at `step` (no update).
/// For tests and diagnostics: a variable at 0 is disconnected from the loss.
#[doc(hidden)]
pub fn gradient_norms(dataset: &Dataset, cfg: &TrainConfig, step: usize, device: &Device) -> Result<Vec<(String, f64)>> {
    cfg.validate()?;
    dataset.validate()?;
    let trainer = Trainer::new(dataset, cfg, device)?;
    let mut rng = step_rng(cfg.seed, step);
    let batch = trainer.sample_batch(step, &mut rng);
    let grads = trainer.losses(&batch, step, &mut rng)?.total.backward()?;
    let mut out = Vec::new();
    for (name, var) in trainer.model.named_vars() {
        let n = match grads.get(var.as_tensor()) {
            Some(g) => (g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64).sqrt(),
            None => 0.0,
        };
        out.push((name, n));
    }
    Ok(out)
}
