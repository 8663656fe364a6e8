//! Synthetic defocused dynamic scenes with ground truth — the measuring stick.
//!
//! A scene (textured ground plane, back wall, boxes, spheres, cylinders from the OBJ meshes in
//! `examples/meshes/`, two of them moving rigidly) is ray cast with antialiasing from a left camera
//! following a path with real parallax and from a right camera one stereo baseline to its right.
//! The left view is defocused with an occlusion-aware layered gather renderer (paper eqs. 4–6) with
//! a fixed aperture and a focal distance pulled along the scene's depth over the clip, as the
//! paper's dataset is made. Layout of the output folder (a contract other tools rely on):
//!
//! ```text
//! video.mp4                 defocused left view, H.264 yuv420p crf 12 (the input)
//! frames/000000.png …       the same frames as PNG
//! transforms.json           left (training) cameras, nerfstudio convention; file_path = frames/000000.png
//! test_cameras.json         right cameras; file_path = 000000.png (the name a render of it should have)
//! gt/left_sharp/, gt/right_sharp/   sharp views (PNG)
//! gt/depth/000000.npy       float32 H×W z-depth of the left view
//! gt/flow_fwd/000000.npy    float32 H×W×2 (dx, dy) pixels, frame i → i+1 (none for the last frame)
//! gt/flow_bwd/000001.npy    frame i → i−1 (none for the first frame)
//! gt/masks_left/, gt/masks_right/   PNG, 255 = pixel shows a moving object
//! scene.json                every parameter (options, objects, cameras, aperture, focus per frame)
//! ```
//!
//! Everything is a pure function of [`SynthOptions`]: the same options give byte-identical files
//! (except `video.mp4`, which is as deterministic as the ffmpeg build).
//!
//! `options` are what a scene is made from, `setup` the scene, cameras and optics derived from them
//! and each frame's render, `generate` writes the folder above, and `suite` reads the benchmark
//! suite's scene list.

use std::path::PathBuf;

pub mod defocus;
pub mod mesh;
pub mod output;
pub mod photos;
pub mod raster;
pub mod rng;
pub mod scene;
pub mod texture;
mod generate;
mod options;
mod setup;
mod suite;

pub use generate::{generate, generate_from, SynthSummary};
pub use options::{CameraPath, Motion, SynthOptions, TextureKind};
pub use setup::{setup, setup_with, FrameRender, Setup};
pub use suite::{load_suite, BenchScene, BenchSuite, SuiteHalf};

/// Version of the generator: bumped whenever the same options would give different files.
pub const SYNTH_VERSION: u32 = 1;

#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    #[error("invalid synth option: {0}")]
    InvalidOption(String),
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    #[error("cannot write image {}: {source}", path.display())]
    Image { path: PathBuf, source: image::ImageError },
    #[error("cannot write {}: {msg}", path.display())]
    Npy { path: PathBuf, msg: String },
    #[error("mesh {name}: {msg}")]
    Mesh { name: String, msg: String },
    #[error("JSON: {0}")]
    Json(String),
    #[error("{}: {msg}", path.display())]
    Output { path: PathBuf, msg: String },
    #[error("ffmpeg not found: {0}")]
    FfmpegNotFound(String),
    #[error("ffmpeg: {0}")]
    Ffmpeg(String),
    #[error("photo textures: {0}")]
    Photos(String),
}
