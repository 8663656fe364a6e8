//! Training configuration: presets, ablations, loss weights and schedules.
//!
//! Every field has a default (the `fast` preset) and serde names, so the pipeline can start from
//! `TrainConfig::preset(name)` and override fields by name from JSON.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::field::{DensityActivation, MlpConfig, PlaneConfig, Representation};
use crate::kernel::{ApertureSampling, KernelConfig, KernelKind, LensFit};

/// The paper's ablations (Table 2) plus the NSFF-like baseline.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Ablation {
    /// The full method.
    #[default]
    Full,
    /// Kernel weights applied to the final rendered colours of the kernel rays (post-hoc).
    NoLayered,
    /// A fixed disk kernel with a learned per-frame bokeh strength instead of the learned kernel.
    NoKernelOpt,
    /// No static field: the dynamic field renders everything.
    NoStatic,
    /// No cross-time photometric loss (eq. 18).
    NoCrossTime,
    /// No blur model at all (NSFF-like baseline).
    NoDefocus,
}

impl Ablation {
    pub fn uses_kernel(self) -> bool {
        !matches!(self, Ablation::NoDefocus)
    }
    pub fn uses_static(self) -> bool {
        !matches!(self, Ablation::NoStatic)
    }
    pub fn uses_cross_time(self) -> bool {
        !matches!(self, Ablation::NoCrossTime)
    }
}

/// Loss weights (D2RF `configs/config.txt`, method-notes §3).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct LossWeights {
    pub depth: f64,
    pub flow: f64,
    pub smooth: f64,
    pub sf_reg: f64,
    pub cycle: f64,
    pub prob_reg: f64,
    pub entropy: f64,
    /// Kernel alignment loss weight, on while `decay_iter < step < align_end · iterations`.
    pub align: f64,
    pub align_end: f64,
    /// (1 − accumulated opacity)² of the centre rays. The layered render is normalised by its
    /// opacity (eq. 8), so a field trained through the kernel from the start can stay partly
    /// transparent and renders dark without the kernel; forward-facing video is opaque
    /// everywhere (the last sample reaches infinity). Not in the paper (0 there).
    pub opacity: f64,
    /// Total variation of the fields' planes (`Field::roughness`; MLPs have none). Not in the paper.
    pub tv: f64,
    /// The blend's dynamic share at the batch's pixels outside the frame's motion mask (the
    /// masks stage's output), kept towards 0: the static scene is the static field's. Not in the
    /// paper (its masks only pick the hard-mined rays); it keeps an expressive dynamic field
    /// (`planes.frame_volume`) from explaining static pixels frame by frame.
    pub still: f64,
    /// Its counterpart inside the masks: 1 − the dynamic share, kept towards 0 (the movers are
    /// the dynamic field's). Not in the paper.
    pub moving: f64,
}

impl Default for LossWeights {
    fn default() -> Self {
        Self { depth: 0.02, flow: 0.01, smooth: 0.1, sf_reg: 0.1, cycle: 1.0, prob_reg: 0.1, entropy: 1e-3, align: 0.1, align_end: 0.8, opacity: 0.0, tv: 0.0, still: 0.0, moving: 0.0 }
    }
}

/// Everything that decides a training run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct TrainConfig {
    /// The preset this config started from (informational).
    pub preset: String,
    pub iterations: usize,
    /// The schedule's unit (D2RF's decay_iteration·1000): the kernel switches on, hard mining
    /// stops and the photometric masks start at `decay_iter`; depth and flow weights are divided
    /// by 10 every `decay_iter` steps.
    pub decay_iter: usize,
    /// The step the blur kernel switches on (None: `decay_iter`, as the paper). Earlier gives
    /// the kernel and the sharp field more steps to co-evolve in a short run.
    pub kernel_start: Option<usize>,
    /// Random rays per step while the kernel is off (the warm-up; every step of `no-defocus`).
    pub rays: usize,
    /// Extra rays hard-mined from the motion mask before `decay_iter` (with or without the kernel).
    pub hard_rays: usize,
    /// Rays (pixels) per step once the kernel is on; each has `kernel.points` kernel rays.
    pub kernel_rays: usize,
    /// Rays per step after `2·decay_iter`.
    pub late_rays: usize,
    /// Samples per ray (linear in NDC depth).
    pub samples: usize,
    /// A step's rays as this many independent batches (each its own frame, `1/shards` of every
    /// ray count, its own random stream), whose losses and gradients are computed side by side on
    /// the thread pool and averaged. The result depends on `shards`, never on the thread count.
    pub shards: usize,
    /// Adam learning rate, decayed as lr · 0.1^(step / lr_decay_steps).
    pub lr: f64,
    /// 0 = `iterations` (the paper: 300k of 300k).
    pub lr_decay_steps: usize,
    /// Global gradient-norm clip (0 = off).
    pub grad_clip: f64,
    /// Std of the Gaussian noise on raw density in training (NSFF: 1.0).
    pub raw_noise_std: f64,
    /// Raw density → σ (the paper: ReLU).
    pub density: DensityActivation,
    pub seed: u64,
    pub ablation: Ablation,
    /// One static field and nothing else: no dynamic field, no blend, no cross-time rendering,
    /// no scene-flow or optical-flow losses (for a scene where nothing moves).
    pub static_only: bool,
    /// Which field representation: the paper's MLPs or factorised planes.
    pub representation: Representation,
    /// MLP sizes (representation `mlp`).
    pub static_field: MlpConfig,
    pub dynamic_field: MlpConfig,
    /// Plane sizes (representation `planes`).
    pub planes: PlaneConfig,
    pub kernel: KernelConfig,
    /// Render the cross-time terms through the kernel too (the paper's code); off renders them
    /// from the centre rays (cheaper: 4 instead of 6 field evaluations per kernel sample set).
    pub kernel_cross_time: bool,
    /// After `2·decay_iter`, add the 5-frame chain term: points warped twice (t→t±1→t±2) must
    /// reproduce frame t (NSFF/D2RF `chain_sf`; the direction alternates every step).
    pub chain: bool,
    /// Scene flow is zeroed for samples beyond this NDC depth (D2RF: 0.95).
    pub sf_far_cutoff: f32,
    /// How far the NDC space may widen past the reference camera's frustum, per axis, so that
    /// every training ray stays inside it (1 = the frustum, the paper's; the planes' grid widens
    /// with it, so cost grows with the factor's square). A camera that pans far for its nearest
    /// surface, or one a mover comes at (which brings the near bound in), sees past the
    /// frustum's sides, where a lookup clamps to the grid's edge.
    pub ndc_widening: f32,
    pub weights: LossWeights,
    /// Write a checkpoint every this many steps (and at the end).
    pub checkpoint_every: usize,
    /// Checkpoints kept on disk.
    pub keep_checkpoints: usize,
    /// Log line and progress callback every this many steps.
    pub log_every: usize,
    /// The NaN/Inf guard's in-memory snapshot interval.
    pub snapshot_every: usize,
    /// Learning-rate factor applied after each rollback.
    pub rollback_lr_factor: f64,
    /// Give up after this many rollbacks.
    pub max_rollbacks: usize,
    /// Stop (as if interrupted) after this step, leaving a checkpoint; not part of the schedule.
    pub stop_after: Option<usize>,
    /// Keep the model every this many steps of the fields' run (0: never), under `curve/`, with
    /// the seconds it had trained: `d2rf bench tradeoff`'s novel-view PSNR against time.
    pub curve_every: usize,
    /// Steps whose loss is taken as NaN: drives the non-finite guard in tests. Never serialised,
    /// so no plan or cache key sees it.
    #[serde(skip)]
    pub poison_steps: Vec<usize>,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self::fast()
    }
}

impl TrainConfig {
    /// `smoke` (seconds, tests), `fast` (CPU default), `paper` (the published configuration).
    pub fn preset(name: &str) -> Result<Self> {
        match name {
            "smoke" => Ok(Self::smoke()),
            "fast" => Ok(Self::fast()),
            "paper" => Ok(Self::paper()),
            other => Err(Error::InvalidConfig(format!("unknown preset `{other}` (smoke, fast, paper)"))),
        }
    }

    /// The published configuration (method-notes §2): 8×256 MLPs, 128 samples, 1024+512 rays,
    /// then 512 and 384, 300k iterations with decay_iter 32k, lr 5e−4 · 0.1^(step/300k).
    pub fn paper() -> Self {
        Self {
            preset: "paper".into(),
            iterations: 300_000,
            decay_iter: 32_000,
            kernel_start: Some(32_000),
            rays: 1024,
            hard_rays: 512,
            kernel_rays: 512,
            late_rays: 384,
            samples: 128,
            shards: 1,
            lr: 5e-4,
            lr_decay_steps: 0,
            grad_clip: 0.0,
            raw_noise_std: 1.0,
            density: DensityActivation::Relu,
            seed: 0,
            ablation: Ablation::Full,
            static_only: false,
            representation: Representation::Mlp,
            planes: PlaneConfig::default(),
            static_field: MlpConfig::paper(),
            dynamic_field: MlpConfig::paper(),
            kernel: KernelConfig::default(),
            kernel_cross_time: true,
            chain: true,
            sf_far_cutoff: 0.95,
            ndc_widening: 1.0,
            weights: LossWeights::default(),
            checkpoint_every: 5000,
            keep_checkpoints: 2,
            log_every: 100,
            snapshot_every: 500,
            rollback_lr_factor: 0.5,
            max_rollbacks: 10,
            stop_after: None,
            curve_every: 0,
            poison_steps: Vec::new(),
        }
    }

    /// The CPU default: factorised planes at one grid point per pixel (faster to fit than the
    /// paper's MLPs on a CPU), the dynamic field's time planes as one frame volume, few samples,
    /// and enough steps for the deblurred fields to finish sharpening; the depth prior is kept
    /// strong for the first `decay_iter` steps. The blur model is the thin lens (aperture +
    /// per-frame focus): in the pipeline the one the analyze stage measures from the frames, held
    /// (`kernel.lens_fit.hold_estimate`); without a measurement fitted first by a run of its own
    /// (kernel on from step 0, so its fields never learn the blur) and then held; with the opacity
    /// term that keeps the fields opaque;
    /// the fields' run compares its first steps and the pixels the dynamic field renders
    /// unblurred. Why: the paper's schedule with a learned kernel leaves the blur in the fields;
    /// a lens learned with the frame volume comes out too small; without the warm-up and with the
    /// dynamic pixels blurred the static field takes the mover more often.
    pub fn fast() -> Self {
        let field = MlpConfig { depth: 4, width: 64, skip: Some(2), pos_freqs: 8, time_freqs: 4, dir_freqs: 4 };
        Self {
            preset: "fast".into(),
            iterations: 4000,
            decay_iter: 1000,
            rays: 192,
            hard_rays: 64,
            // The fields' run: 300 pinhole steps first (the lens is held, so they cannot teach the
            // fields a wrong blur; the mover forms in the dynamic field as without a kernel).
            kernel_start: Some(300),
            // 192 + 64 hard-mined pixels, as the warm-up of `no-defocus`, each with 5 kernel rays.
            kernel_rays: 192,
            late_rays: 64,
            samples: 24,
            // Two cores' worth of work per step; the same scores as one shard (RESULTS.md, "Where
            // the step's time goes").
            shards: 2,
            lr: 1e-2,
            grad_clip: 10.0,
            raw_noise_std: 1.0,
            representation: Representation::Planes,
            planes: PlaneConfig { frame_volume: true, ..PlaneConfig::default() },
            kernel: KernelConfig { hidden: 32, depth: 2, embed_dim: 16, kind: KernelKind::ThinLens, lens_fit: LensFit { steps: 2000, ..LensFit::default() }, dynamic_blur: false, ..KernelConfig::default() },
            kernel_cross_time: false,
            chain: false,
            static_field: field.clone(),
            dynamic_field: field,
            weights: LossWeights { depth: 0.1, opacity: 0.1, ..LossWeights::default() },
            checkpoint_every: 250,
            log_every: 25,
            snapshot_every: 50,
            ..Self::paper()
        }
    }

    /// Trains in seconds; for tests.
    pub fn smoke() -> Self {
        let field = MlpConfig { depth: 2, width: 32, skip: None, pos_freqs: 4, time_freqs: 2, dir_freqs: 2 };
        Self {
            preset: "smoke".into(),
            iterations: 24,
            decay_iter: 8,
            // The paper's schedule and kernel (the tests cover the warm-up → kernel switch);
            // explicit, as the plan's params take their types from the `fast` defaults.
            kernel_start: Some(8),
            rays: 32,
            hard_rays: 16,
            kernel_rays: 16,
            late_rays: 16,
            samples: 8,
            lr: 1e-3,
            grad_clip: 10.0,
            // The paper's representation, small: the tests that use `smoke` cover the MLP path
            // (they switch to planes where they test those).
            representation: Representation::Mlp,
            weights: LossWeights::default(),
            kernel: KernelConfig { hidden: 16, depth: 1, embed_dim: 4, ..KernelConfig::default() },
            chain: true,
            planes: PlaneConfig { cells_per_pixel: 1.0, depth_resolution: 8, time_resolution: 4, channels: 4, hidden: 16, dir_freqs: 2, ..PlaneConfig::default() },
            static_field: field.clone(),
            dynamic_field: field,
            checkpoint_every: 8,
            log_every: 1,
            snapshot_every: 4,
            ..Self::fast()
        }
    }

    /// The fields that decide the numbers a run produces (what a checkpoint must match).
    pub(crate) fn schedule_identity(&self) -> serde_json::Value {
        let mut c = self.clone();
        c.stop_after = None;
        c.checkpoint_every = 0;
        c.keep_checkpoints = 0;
        c.log_every = 0;
        c.max_rollbacks = 0;
        serde_json::to_value(c).expect("config serialises")
    }

    pub fn validate(&self) -> Result<()> {
        let bad = |m: &str| Err(Error::InvalidConfig(m.to_string()));
        if self.iterations == 0 {
            return bad("iterations must be > 0");
        }
        if !(self.ndc_widening >= 1.0 && self.ndc_widening <= 4.0) {
            return bad("ndc_widening must be in [1, 4]");
        }
        if self.samples < 2 {
            return bad("samples must be >= 2");
        }
        if self.rays == 0 || self.kernel_rays == 0 || self.late_rays == 0 {
            return bad("ray counts must be > 0");
        }
        if self.shards == 0 || self.shards > self.rays.min(self.kernel_rays).min(self.late_rays) {
            return bad("shards must be ≥ 1 and at most the smallest ray count");
        }
        if self.decay_iter == 0 {
            return bad("decay_iter must be > 0");
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return bad("lr must be positive and finite");
        }
        if self.kernel.points == 0 {
            return bad("kernel.points must be > 0");
        }
        if self.kernel.aperture != ApertureSampling::Fixed && self.kernel.kind != KernelKind::ThinLens {
            return bad("kernel.aperture random, paired, paired-centre or dense needs kernel.kind thin-lens");
        }
        if self.kernel.aperture == ApertureSampling::Paired && (self.kernel.points < 2 || self.kernel.points % 2 == 1) {
            return bad("kernel.aperture paired needs an even number of kernel.points (two estimates of K/2)");
        }
        // Two estimates, each the centre ray and K/2 − 1 more points.
        let paired_centre_points = |k: usize| !(k < 4 || k % 2 == 1);
        if self.kernel.aperture == ApertureSampling::PairedCentre && !paired_centre_points(self.kernel.points) {
            return bad("kernel.aperture paired-centre needs an even number of kernel.points ≥ 4 (two estimates of the centre and K/2 − 1 points)");
        }
        if let Some(lens) = &self.kernel.lens {
            if self.kernel.kind != KernelKind::ThinLens {
                return bad("kernel.lens needs kernel.kind thin-lens");
            }
            if !(lens.coc_px.is_finite() && lens.coc_px > 0.0) || lens.focus.iter().any(|d| !(*d > 0.0 && *d < 1.0)) {
                return bad("kernel.lens: coc_px must be > 0 and every focus in (0, 1)");
            }
        }
        if self.kernel.lens_fit.steps > 0 {
            if !paired_centre_points(self.kernel.lens_fit.points) {
                return bad("kernel.lens_fit.points must be even and ≥ 4 (two estimates of the centre and K/2 − 1 points)");
            }
            let f = &self.kernel.lens_fit;
            if !(f.radius_px > 0.0 && f.radius_px.is_finite()) || !(f.tv >= 0.0 && f.tv.is_finite()) || !(f.still >= 0.0 && f.still.is_finite()) {
                return bad("kernel.lens_fit: radius_px must be > 0, tv and still ≥ 0");
            }
        }
        if self.kernel.aperture == ApertureSampling::Dense && (self.kernel.patch == 0 || !(self.kernel.margin_px > 0.0 && self.kernel.margin_px.is_finite())) {
            return bad("kernel.aperture dense needs kernel.patch > 0 and a positive kernel.margin_px");
        }
        if self.static_only && !self.ablation.uses_static() {
            return bad("static_only needs the static field (not the no-static ablation)");
        }
        if self.static_field.depth == 0 || self.dynamic_field.depth == 0 {
            return bad("field depth must be > 0");
        }
        Ok(())
    }

    /// The config of the thin lens's own run (`kernel.lens_fit`), or None where this run fits no
    /// lens first: no steps asked, a lens given, or no learned thin lens in the model (the
    /// `no-defocus` and `no-kernel-opt` ablations, the sparse kernel). The fit keeps the
    /// ablation, the schedule's shape and the seed; its learning rate decays over its own steps.
    pub fn lens_fit_run(&self) -> Option<TrainConfig> {
        let fit = &self.kernel.lens_fit;
        let learns_lens = self.kernel.kind == KernelKind::ThinLens && self.kernel.lens.is_none() && self.ablation.uses_kernel() && self.ablation != Ablation::NoKernelOpt;
        if fit.steps == 0 || !learns_lens {
            return None;
        }
        let mut c = self.clone();
        c.iterations = fit.steps;
        c.lr_decay_steps = 0;
        c.stop_after = None;
        c.kernel.aperture = ApertureSampling::PairedCentre;
        c.kernel.points = fit.points;
        c.kernel.radius_px = fit.radius_px;
        c.kernel.lens_fit.steps = 0;
        c.curve_every = 0;
        c.weights.tv = fit.tv;
        c.weights.still = fit.still;
        c.planes.frame_volume = false;
        // No hard-mined rays: the movers they over-represent sit off the fit's focus wherever
        // its dynamic geometry is off, and pull the lens towards less blur.
        // Every pixel is compared through the lens, the dynamic field's too.
        c.hard_rays = 0;
        c.kernel.dynamic_blur = true;
        c.kernel_start = Some(0);
        Some(c)
    }

    /// Steps `train` runs in all: the lens fit's (`lens_fit_run`) and this run's.
    pub fn total_steps(&self) -> usize {
        self.iterations + self.lens_fit_run().map_or(0, |f| f.iterations)
    }

    /// The learning rate at `step` (before any rollback factor).
    pub fn lr_at(&self, step: usize) -> f64 {
        let period = if self.lr_decay_steps == 0 { self.iterations } else { self.lr_decay_steps };
        self.lr * 0.1f64.powf(step as f64 / period.max(1) as f64)
    }

    /// Whether the batch at `step` is patches blurred on the pixel grid (`kernel.aperture =
    /// "dense"`; the `no-layered` and `no-kernel-opt` ablations keep their kernel rays).
    pub fn dense_blur(&self, step: usize) -> bool {
        self.kernel_active(step)
            && self.kernel.kind == KernelKind::ThinLens
            && self.kernel.aperture == ApertureSampling::Dense
            && !matches!(self.ablation, Ablation::NoLayered | Ablation::NoKernelOpt)
    }

    /// The step the blur kernel switches on.
    pub fn kernel_start(&self) -> usize {
        self.kernel_start.unwrap_or(self.decay_iter)
    }

    /// Whether the blur kernel is used at `step`.
    pub fn kernel_active(&self, step: usize) -> bool {
        self.ablation.uses_kernel() && step >= self.kernel_start()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernel::FixedLens;

    /// `fast`'s lens fit is its own config with the fit's settings; nothing is fitted where the
    /// lens is given or the model has none to learn.
    #[test]
    fn the_lens_fit_run_of_fast() {
        let fast = TrainConfig::fast();
        let fit = fast.lens_fit_run().expect("fast fits its lens first");
        assert_eq!((fit.iterations, fit.kernel.points, fit.kernel.aperture), (2000, 6, ApertureSampling::PairedCentre));
        assert_eq!((fit.hard_rays, fit.kernel_start, fit.planes.frame_volume, fit.kernel.dynamic_blur), (0, Some(0), false, true));
        assert_eq!((fit.weights.tv, fit.weights.still, fit.kernel.lens_fit.steps, fit.kernel.lens_fit.hold), (0.001, 0.1, 0, 600));
        assert_eq!((fit.seed, fit.samples, fit.decay_iter), (fast.seed, fast.samples, fast.decay_iter));
        assert_eq!(fast.total_steps(), fast.iterations + 2000);
        let held = TrainConfig { kernel: KernelConfig { lens: Some(FixedLens { coc_px: 8.0, focus: vec![0.5] }), ..fast.kernel.clone() }, ..fast.clone() };
        assert!(held.lens_fit_run().is_none() && held.total_steps() == fast.iterations);
        assert!(TrainConfig { ablation: Ablation::NoDefocus, ..fast.clone() }.lens_fit_run().is_none());
        assert!(TrainConfig { ablation: Ablation::NoKernelOpt, ..fast }.lens_fit_run().is_none());
    }
}
