//! What a run reports: each stage's freshness, outcome, key and artifact.

use std::path::PathBuf;

use serde::Serialize;

use crate::cache::CacheKey;
use crate::freshness::Freshness;

/// What happened to one stage.
#[derive(Debug, Clone, Serialize)]
#[serde(tag = "outcome", rename_all = "snake_case")]
pub enum Outcome {
    /// Fresh: its artifact was reused. `after_rebuild_of` names inputs rebuilt in this run whose
    /// content came out the same (early cutoff).
    Reused {
        #[serde(skip_serializing_if = "Vec::is_empty")]
        after_rebuild_of: Vec<String>,
    },
    /// Would be built (dry run).
    WouldBuild,
    Built { seconds: f64 },
    Failed { error: String },
    /// Not run because an input failed or is missing.
    Skipped { because: String },
    /// Not part of this request (`--until`, `stage run`).
    NotRequested,
}

#[derive(Debug, Clone, Serialize)]
pub struct StageReport {
    pub stage: String,
    pub freshness: Freshness,
    #[serde(flatten)]
    pub outcome: Outcome,
    pub key: Option<CacheKey>,
    pub artifact: Option<PathBuf>,
}

#[derive(Debug, Clone, Serialize)]
pub struct RunReport {
    pub stages: Vec<StageReport>,
}

impl RunReport {
    pub fn failed(&self) -> bool {
        self.stages.iter().any(|s| matches!(s.outcome, Outcome::Failed { .. } | Outcome::Skipped { .. }))
    }
    pub fn get(&self, stage: &str) -> Option<&StageReport> {
        self.stages.iter().find(|s| s.stage == stage)
    }
}
