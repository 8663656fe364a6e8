//! `frame_count` stage: the example of CONTRIBUTING.md's "Adding a stage", kept compiling and
//! running by `adding_a_stage.rs`. It reads the frames artifact through its reader and writes
//! `count.json`: how many frames, and how many of them fall in the second half of the clip.

use std::path::Path;

use d2rf_pipeline::{Stage, StageContext, StageError};
use d2rf_stages::common::params::{resolve_params, PlanFiles, StageParams};
use d2rf_stages::frames::FramesIndex;
use serde::{Deserialize, Serialize};
use serde_json::Value;

pub struct FrameCount;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct FrameCountParams {
    /// Frames at or after this time (in [0, 1]) count as late.
    pub late_after: f64,
}

impl Default for FrameCountParams {
    fn default() -> Self {
        FrameCountParams { late_after: 0.5 }
    }
}

impl StageParams for FrameCountParams {
    fn validate(&self) -> Result<(), StageError> {
        if !(0.0..=1.0).contains(&self.late_after) {
            return Err(StageError::Params(format!("frame_count: late_after must be in [0, 1], got {}", self.late_after)));
        }
        Ok(())
    }
}

/// The artifact's reader: what consumers of `frame_count` use instead of the file's name.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct FrameCountArtifact {
    pub frames: usize,
    pub late: usize,
}

impl FrameCountArtifact {
    pub const FILE: &'static str = "count.json";

    pub fn read(dir: &Path) -> Result<Self, StageError> {
        let path = dir.join(Self::FILE);
        let bytes = std::fs::read(&path).map_err(|e| StageError::io(format!("reading {}", path.display()), e))?;
        serde_json::from_slice(&bytes).map_err(|e| StageError::Internal(format!("{}: {e}", path.display())))
    }
}

impl Stage for FrameCount {
    fn name(&self) -> &'static str {
        "frame_count"
    }
    fn version(&self) -> u32 {
        1
    }
    fn inputs(&self) -> &'static [&'static str] {
        &["frames"]
    }
    fn default_params(&self) -> Value {
        FrameCountParams::default().to_json()
    }
    fn resolve_params(&self, params: &Value, files: &PlanFiles) -> Result<Value, String> {
        resolve_params::<FrameCountParams>(self.name(), params, files)
    }
    fn about(&self) -> &'static str {
        "counts the frames (an example stage)"
    }
    fn run(&self, ctx: &StageContext) -> Result<(), StageError> {
        let p: FrameCountParams = ctx.params()?;
        let frames = FramesIndex::read(ctx.input("frames")?)?;
        let late = frames.frames.iter().filter(|f| f.time >= p.late_after).count();
        let out = FrameCountArtifact { frames: frames.frames.len(), late };
        let path = ctx.out_dir.join(FrameCountArtifact::FILE);
        std::fs::write(&path, serde_json::to_vec_pretty(&out).expect("JSON")).map_err(|e| StageError::io(format!("writing {}", path.display()), e))
    }
}
