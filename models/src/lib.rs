//! D²RF (ECCV 2024) in candle: sharp space-time radiance fields from defocused monocular video.
//!
//! The pipeline calls three things:
//! - [`train()`] a [`Dataset`] (plain frames, cameras and priors) with a [`TrainConfig`]
//!   (`TrainConfig::preset("smoke" | "fast" | "paper")`, fields overridable by name), resuming
//!   from checkpoints in the run directory; the final model lands in `run_dir/model/`
//!   (copy it elsewhere with [`export`]);
//! - [`TrainedModel::load`] that directory;
//! - [`TrainedModel::render`] any [`Camera`] (user world frame) at any time in [0, 1].
//!
//! # Presets (measured on the 2-core dev machine, the demo scene: 24 frames, 192×108)
//!
//! | preset | fields | samples | rays/step (warm-up → kernel) | s/step | steps |
//! |---|---|---|---|---|---|
//! | `smoke` | 2×32 MLPs | 8 | 32+16 → 16×5 | ~0.01 (16×12 px) | 24 |
//! | `fast` | planes, 1 grid point per pixel, 16 channels | 24 | 192+64 → 64×5 | 0.11–0.15 single-threaded | 2000 |
//! | `paper` | 8×256 MLPs, PE 10/10/4 | 128 | 1024+512 → 512×5 | (GPU) | 300k |
//!
//! `fast` was the 4×64 MLP until the plane field got a fused CPU lookup ([`grid`]): on the demo
//! with the pipeline's priors the MLP reached 20.1 dB on the novel right views after 3000 steps in
//! 1607 s; planes reach ~23.4 dB after 2000 steps in ~250 s (`d2rf bench model`, examples/bench/RESULTS.md).
//! On a shared, oversubscribed CPU candle's spinning thread pool costs up to 2× (perf: 40 % in
//! `BarrierGuard::drop`); run with `CANDLE_NUM_THREADS=1 RAYON_NUM_THREADS=1` there (`d2rf bench
//! model` sets them for its side-by-side runs).
//!
//! Modules, in the order a reader meets them: [`camera`] (rays, NDC, scene normalisation),
//! [`encoding`], [`field`] (the `Field` trait, static and dynamic fields), [`grid`] (the plane
//! field's fused lookup), [`kernel`] (sparse
//! deformable blur kernel), [`render`] (volume and layered DoF rendering), [`loss`], [`config`],
//! [`scene`] (the model and its evaluation on rays), [`optim`], [`mod@train`], [`trained`].

pub mod blur;
pub mod camera;
pub mod config;
pub mod data;
pub mod encoding;
pub mod error;
pub mod field;
pub mod grid;
pub mod kernel;
pub mod loss;
pub mod optim;
pub mod params;
pub mod render;
pub mod scene;
pub mod train;
pub mod trained;

pub use camera::{Camera, Mat4, SceneNormalization};
pub use config::{Ablation, LossWeights, TrainConfig};
pub use data::{Dataset, Frame};
pub use error::{Error, Result};
pub use field::{DensityActivation, Field, MlpConfig, PlaneConfig, Representation};
pub use kernel::{FixedLens, KernelConfig, KernelKind, LensFit};
pub use train::{export, latest_checkpoint, scene_normalization, train, ModelMeta, TrainProgress, TrainSummary, LOG_FILE, MODEL_DIR};
pub use trained::{RenderOutput, TrainedModel};

/// Re-exported so callers need not depend on candle to pick a device.
pub use candle_core::Device;

/// `"cpu"`, `"cuda"` (GPU 0) or `"cuda:N"`; CUDA needs the crate's `cuda` feature.
pub fn select_device(name: &str) -> Result<Device> {
    match name {
        "cpu" => Ok(Device::Cpu),
        "cuda" => Ok(Device::new_cuda(0)?),
        other => match other.strip_prefix("cuda:").and_then(|n| n.parse::<usize>().ok()) {
            Some(i) => Ok(Device::new_cuda(i)?),
            None => Err(Error::InvalidConfig(format!("unknown device `{other}` (cpu, cuda, cuda:N)"))),
        },
    }
}
