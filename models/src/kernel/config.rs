//! What a run configures of its blur kernel, and what a kernel produces.

use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use crate::camera::Intrinsics;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct KernelConfig {
    /// Kernel points (paper: 5).
    pub points: usize,
    /// Kernel radius in pixels at `reference_width` (paper: 10 px at 940).
    pub radius_px: f32,
    pub reference_width: f32,
    /// Gaussian jitter of the points in training, pixels at `reference_width` (code: 0.15).
    pub jitter_px: f32,
    pub hidden: usize,
    pub depth: usize,
    /// Per-frame embedding channels (code: 32).
    pub embed_dim: usize,
    /// The kernel model: `sparse` (the paper's learned points) or `thin-lens`.
    pub kind: KernelKind,
    /// Thin lens: how the aperture points are placed in training.
    pub aperture: ApertureSampling,
    /// `aperture = "dense"`: the side of a patch's supervised square, pixels.
    pub patch: usize,
    /// `aperture = "dense"`: the patch margin (the largest CoC radius + ½), pixels at
    /// `reference_width`.
    pub margin_px: f32,
    /// Photometric terms see the blurred render also where the dynamic field renders (the blend's
    /// dynamic share); off compares those pixels with the pinhole render.
    pub dynamic_blur: bool,
    /// Thin lens: a known lens, held fixed instead of learned (None: learned).
    pub lens: Option<FixedLens>,
    /// Thin lens, learned: fitted first by a run of its own, then held fixed (as `lens`) in the
    /// run that trains the fields.
    pub lens_fit: LensFit,
}

/// The thin lens's own run: the config it trains is the main one with the `paired-centre`
/// aperture of `points` points starting at `radius_px`, total variation `tv` on the planes, no
/// frame volume (the volume takes part of the per-frame defocus and the lens comes out too
/// small), no hard-mined rays (the movers pull it smaller too), the blend kept static outside
/// the motion masks (`still`: else the time-dependent dynamic field takes the static scene's
/// per-frame blur and the focus can stay where it started), `dynamic_blur` and the kernel from
/// step 0, c held at its start for the first `hold` steps; only its lens is kept.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct LensFit {
    /// Steps of that run (0: no run of its own; the lens is learned with the fields).
    pub steps: usize,
    /// Its aperture points (even, ≥ 4: two estimates of the centre and K/2 − 1 points).
    pub points: usize,
    /// Its starting CoC radius, pixels at `reference_width` (its aperture's prior scale).
    pub radius_px: f32,
    /// Its total-variation weight (`weights.tv`).
    pub tv: f64,
    /// Its weight on the blend's dynamic share outside the motion masks (`weights.still`).
    pub still: f64,
    /// Steps at the start of the run that learns the thin lens (the fit's, or the one run where
    /// `steps = 0`) during which c stays at its start (`radius_px`) while the fields and the
    /// focus form: learned from step 0, c follows the early, blurry fields down and climbs back
    /// only part of the way.
    pub hold: usize,
    /// Where the pipeline measured the lens from the frames (the analyze stage's estimate of c
    /// and every frame's focus): hold that lens (no run of its own; the fields' run uses it as
    /// `lens`) rather than start this run's c from it.
    pub hold_estimate: bool,
}

impl Default for LensFit {
    fn default() -> Self {
        Self { steps: 0, points: 6, radius_px: 30.0, tv: 0.001, still: 0.1, hold: 600, hold_estimate: true }
    }
}

/// A thin lens given, not learned: the CoC scale c in pixels of the training images and the focus
/// disparity δ_t = near/z_focus ∈ (0, 1) of every frame (see [`super::ThinLensKernel`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FixedLens {
    pub coc_px: f32,
    pub focus: Vec<f32>,
}

/// Where the thin lens's K aperture points lie in training (at test the kernel is off).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum ApertureSampling {
    /// The centre ray plus K − 1 points at the mid-angles of the annulus sectors outside it.
    #[default]
    Fixed,
    /// The same strata, the points drawn at random each step. The squared error of a K-sample
    /// estimate also penalises its variance, which grows with the aperture: the blur shrinks.
    Random,
    /// Two independent stratified estimates of K/2 random points each over the whole disk; the
    /// loss is the product of their errors, (A − t)(B − t), whose expectation is the squared
    /// error of the disk's true integral: no variance penalty and no aliasing of a fixed
    /// pattern (K even).
    Paired,
    /// Two independent `random` estimates of K/2 points each: each the centre ray plus K/2 − 1
    /// random points in the annulus sectors outside it. The product loss again, and the pinhole
    /// render the test time uses is supervised as in `fixed` (K even).
    PairedCentre,
    /// No kernel rays: the batch is patches of pinhole rays and the disk is integrated over the
    /// pixel grid ([`crate::blur`]).
    Dense,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum KernelKind {
    #[default]
    Sparse,
    ThinLens,
}

/// What a kernel needs to know about the image and the camera.
#[derive(Debug, Clone, Copy)]
pub struct KernelGeometry {
    pub width: usize,
    pub height: usize,
    pub intr: Intrinsics,
    /// Normalised near bound (camera depth; rays pivot through depth 1).
    pub near: f32,
}

impl Default for KernelConfig {
    fn default() -> Self {
        Self { points: 5, radius_px: 10.0, reference_width: 940.0, jitter_px: 0.15, hidden: 64, depth: 4, embed_dim: 32, kind: KernelKind::Sparse, aperture: ApertureSampling::Fixed, patch: 8, margin_px: 28.0, dynamic_blur: true, lens: None, lens_fit: LensFit::default() }
    }
}

impl KernelConfig {
    /// `aperture = "dense"`: the patch margin in pixels of an image `width` pixels wide.
    pub fn margin(&self, width: usize) -> usize {
        (self.margin_px * width as f32 / self.reference_width).ceil().max(1.0) as usize
    }

    /// Radius and jitter scaled to an image `width` pixels wide.
    pub fn scaled(&self, width: usize) -> (f32, f32) {
        let s = width as f32 / self.reference_width;
        (self.radius_px * s, self.jitter_px * s)
    }
}

/// Kernel rays for R pixels.
#[derive(Debug, Clone)]
pub struct KernelRays {
    pub offsets: Tensor, // (R, K, 2) pixel offsets from the pixel centre
    pub shift: Tensor,   // (R, K, 2) ray-origin shift in the camera plane
    pub weights: Tensor, // (R, K), Σ_k = 1
    pub align: Tensor,   // scalar: alignment loss of the reference point 0
}
