//! D²RF (ECCV 2024) in candle: sharp space-time radiance fields from defocused monocular video.
//!
//! The pipeline calls three things:
//! - [`train`] a [`Dataset`] (plain frames, cameras and priors) with a [`TrainConfig`]
//!   (`TrainConfig::preset("smoke" | "fast" | "paper")`, fields overridable by name), resuming
//!   from checkpoints in the run directory; the final model lands in `run_dir/model/`
//!   (copy it elsewhere with [`export`]);
//! - [`TrainedModel::load`] that directory;
//! - [`TrainedModel::render`] any [`Camera`] (user world frame) at any time in [0, 1].
//!
//! Modules, in the order a reader meets them: [`camera`] (rays, NDC, scene normalisation),
//! [`encoding`], [`field`] (the `Field` trait, static and dynamic fields), [`kernel`] (sparse
//! deformable blur kernel), [`render`] (volume and layered DoF rendering), [`loss`], [`config`],
//! [`scene`] (the model and its evaluation on rays), [`optim`], [`train`], [`trained`].

pub mod camera;
pub mod config;
pub mod data;
pub mod encoding;
pub mod error;
pub mod field;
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
pub use field::{Field, MlpConfig};
pub use kernel::KernelConfig;
pub use train::{export, latest_checkpoint, scene_normalization, train, ModelMeta, TrainProgress, TrainSummary, LOG_FILE, MODEL_DIR};
pub use trained::{RenderOutput, TrainedModel};

/// Re-exported so callers need not depend on candle to pick a device.
pub use candle_core::Device;
