//! Helpers more than one stage uses; a stage never imports another stage's module for them.

pub mod arrays;
pub mod cameras;
pub mod onnx;
pub mod opencv;
pub mod params;
pub mod pose_files;
pub mod video;
