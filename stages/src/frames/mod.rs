//! frames: the input video or image folder → evenly spaced exact frames at the working resolution.
//!
//! Artifact: `frames/000000.png…` and `frames.json`
//! (`{"width", "height", "frames": [{"file", "source_index", "timestamp", "time"}], "lens", "notes"}`;
//! `lens`: the 35 mm-equivalent focal length the first image's EXIF states, `{"focal_35mm",
//! "source"}`, or null).
//! Decoding is OpenCV's (its wheel bundles FFmpeg), in the `frames` worker.

use d2rf_pipeline::{Stage, StageContext, StageError};
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::common::params::{resolve_params, PlanFiles, StageParams};

pub struct Frames;

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FramesParams {
    /// At most this many frames, spread evenly in time (0: all).
    pub max_frames: u32,
    /// Every n-th frame instead of an even spread (0: off).
    pub stride: u32,
    /// Time range in seconds of the source (for a video).
    pub start_s: Option<f64>,
    pub end_s: Option<f64>,
    /// Downscale so the longer side is at most this many pixels (0: keep the size).
    pub long_side: u32,
    /// A frame in which no pixel differs from the last kept frame by this many grey levels (of
    /// 255; the 0.1 % that differ most aside, at a long side of 160 px after a 3×3 blur) is
    /// dropped: a frozen or repeated frame gives SfM no baseline and training nothing new. The
    /// summary's notes name the dropped frames; 0 keeps every frame. Not applied when a poses file
    /// names the frames.
    pub duplicate_below: f64,
}

impl Default for FramesParams {
    fn default() -> Self {
        FramesParams { max_frames: 32, stride: 0, start_s: None, end_s: None, long_side: 320, duplicate_below: 2.0 }
    }
}

impl StageParams for FramesParams {
    fn validate(&self) -> Result<(), StageError> {
        if !(self.duplicate_below.is_finite() && (0.0..=255.0).contains(&self.duplicate_below)) {
            return Err(StageError::Params(format!("frames.duplicate_below must be in [0, 255] grey levels, got {}", self.duplicate_below)));
        }
        Ok(())
    }
}

impl Stage for Frames {
    fn name(&self) -> &'static str {
        "frames"
    }
    fn version(&self) -> u32 {
        1
    }
    fn inputs(&self) -> &'static [&'static str] {
        &[]
    }
    fn file_inputs(&self) -> &'static [&'static str] {
        &["video", "poses"]
    }
    fn default_params(&self) -> Value {
        FramesParams::default().to_json()
    }
    fn resolve_params(&self, params: &Value, files: &PlanFiles) -> Result<Value, String> {
        resolve_params::<FramesParams>(self.name(), params, files)
    }
    fn python_workers(&self) -> &'static [&'static str] {
        &["frames"]
    }
    fn about(&self) -> &'static str {
        "video or image folder → evenly spaced frames at the working resolution"
    }
    fn run(&self, ctx: &StageContext) -> Result<(), StageError> {
        let params: FramesParams = ctx.params()?;
        if ctx.file("video").is_none() {
            return Err(StageError::Params("frames: no input video or image folder in the plan".into()));
        }
        ctx.run_worker_expect("frames", &serde_json::to_value(params).expect("params serialise"), &WORKER_RESULT)?;
        Ok(())
    }
}

/// `frames.json`, as other stages read it.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FramesIndex {
    pub width: u32,
    pub height: u32,
    pub frames: Vec<FrameRecord>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FrameRecord {
    /// Relative to the artifact, e.g. `frames/000000.png`.
    pub file: String,
    pub source_index: u64,
    pub timestamp: f64,
    /// In [0, 1].
    pub time: f64,
}

impl FramesIndex {
    pub fn read(artifact: &std::path::Path) -> Result<Self, StageError> {
        let path = artifact.join("frames.json");
        let bytes = std::fs::read(&path).map_err(|e| StageError::io(format!("reading {}", path.display()), e))?;
        serde_json::from_slice(&bytes).map_err(|e| StageError::input(&path, format!("invalid frames.json: {e}")))
    }
}

/// What the frames worker must return (its summary).
const WORKER_RESULT: d2rf_pipeline::ResultSchema = d2rf_pipeline::ResultSchema {
    required: &[("frames", d2rf_pipeline::Kind::Integer), ("width", d2rf_pipeline::Kind::Integer), ("height", d2rf_pipeline::Kind::Integer)],
};
