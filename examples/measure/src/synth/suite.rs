//! The benchmark suite's file: named scenes, each a set of synth options.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::{SynthError, SynthOptions};

/// A benchmark suite (`examples/bench/suite.json`): named scenes, each a set of [`SynthOptions`].
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BenchSuite {
    pub version: u32,
    #[serde(default)]
    pub description: String,
    pub scenes: Vec<BenchScene>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BenchScene {
    pub name: String,
    /// Which half of the suite: defaults are chosen on `tuning` and reported on both.
    pub half: SuiteHalf,
    #[serde(default)]
    pub description: String,
    pub options: SynthOptions,
}

/// The suite's halves: `tuning` scenes choose the defaults, `check` scenes (other seeds, other
/// photographs) report them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SuiteHalf {
    Tuning,
    Check,
}

/// Reads and validates a suite file.
pub fn load_suite(path: &Path) -> Result<BenchSuite, SynthError> {
    let text = std::fs::read_to_string(path).map_err(|source| SynthError::Io { path: path.into(), source })?;
    let suite: BenchSuite = serde_json::from_str(&text)
        .map_err(|e| SynthError::Output { path: path.into(), msg: format!("not a valid suite: {e}") })?;
    let mut names = std::collections::BTreeSet::new();
    for sc in &suite.scenes {
        if !names.insert(sc.name.as_str()) {
            return Err(SynthError::Output { path: path.into(), msg: format!("scene name {} twice", sc.name) });
        }
        if sc.name.is_empty() || !sc.name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_') {
            return Err(SynthError::Output {
                path: path.into(),
                msg: format!("scene name {:?} must be non-empty [A-Za-z0-9_-]", sc.name),
            });
        }
        sc.options.validate().map_err(|e| SynthError::Output { path: path.into(), msg: format!("scene {}: {e}", sc.name) })?;
    }
    Ok(suite)
}
