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
//! # Presets
//!
//! - `smoke`: 2×32 MLPs and a handful of rays and steps, for the tests (seconds).
//! - `fast`: the CPU default — factorised planes with a fused CPU lookup ([`grid`]), which fit
//!   faster than MLPs on a CPU, and a thin lens fitted by a run of its own.
//! - `paper`: the published configuration (8×256 MLPs, 128 samples, 300k steps), for a GPU.
//!
//! Their timings and scores are in `examples/bench/RESULTS.md`, written by `d2rf bench model`.
//! Threads: a step's `shards` run side by side on rayon's pool; candle splits a matrix product
//! over `RAYON_NUM_THREADS` threads, which the `d2rf` binary sets to 1 (see its `threads.rs`).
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
pub mod profile;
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
pub use train::{canonical_log, curve_point_dir, export, latest_checkpoint, scene_normalization, train, ModelMeta, TrainProgress, TrainSummary, CURVE_DIR, CURVE_POINT, LOG_FILE, MODEL_DIR};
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
