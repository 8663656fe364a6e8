//! A stage's params: one struct, whose `Default` is the only place its defaults are written.
//!
//! The plan calls [`resolve_params`] (through `Stage::resolve_params`) for every stage before the
//! first one runs: the params parse into the struct (an unknown key or a wrong type is named),
//! every `auto` is replaced by what will run, and `validate` checks the rest. What the plan holds
//! then is what is hashed, shown by `--dry-run` and given to the stage and its worker.

use std::collections::BTreeMap;
use std::path::PathBuf;

use d2rf_pipeline::StageError;
use serde::de::DeserializeOwned;
use serde::Serialize;
use serde_json::Value;

/// The plan's files (`video`, `poses`, `flow_model`, …) by name.
pub type PlanFiles = BTreeMap<String, PathBuf>;

/// A stage's typed params.
pub trait StageParams: Serialize + DeserializeOwned + Default {
    /// Checks ranges and choices; the message names the key.
    fn validate(&self) -> Result<(), StageError>;

    /// Replaces every `auto` by the choice it stands for, given the plan's files.
    fn resolve(&mut self, _files: &PlanFiles) -> Result<(), StageError> {
        Ok(())
    }

    /// The params as the JSON object the plan holds.
    fn to_json(&self) -> Value {
        serde_json::to_value(self).expect("params serialise")
    }
}

/// Parses `params` into `P`, resolves and validates it, and returns `params` with the keys that
/// resolving changed replaced; the other keys stay as given, so their JSON (and the cache key)
/// is what it was.
pub fn resolve_params<P: StageParams>(stage: &str, params: &Value, files: &PlanFiles) -> Result<Value, String> {
    let mut p: P = d2rf_pipeline::stage::parse_params(stage, params)?;
    let before = p.to_json();
    p.resolve(files).map_err(message)?;
    p.validate().map_err(message)?;
    let after = p.to_json();
    let mut out = params.clone();
    if let (Some(out), Some(before), Some(after)) = (out.as_object_mut(), before.as_object(), after.as_object()) {
        for (k, v) in after {
            if before.get(k) != Some(v) {
                out.insert(k.clone(), v.clone());
            }
        }
    }
    Ok(out)
}

fn message(e: StageError) -> String {
    match e {
        StageError::Params(m) => m,
        e => e.to_string(),
    }
}
