//! Why a stage will or won't run: `Fresh | Stale(reason) | Missing` (or `Unchecked`, outside the
//! run), printed to users.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt;

use serde::Serialize;
use serde_json::Value;

use crate::cache::KeyInputs;

#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "state", content = "reason", rename_all = "lowercase")]
pub enum Freshness {
    /// An artifact for exactly these inputs exists.
    Fresh,
    /// The stage ran before, with other inputs (or was asked to rerun).
    Stale(StaleReason),
    /// The stage never ran in this workspace.
    Missing,
    /// Outside this run (`--until`): it has an artifact, whose freshness was not worked out.
    Unchecked,
}

impl Freshness {
    pub fn is_fresh(&self) -> bool {
        matches!(self, Freshness::Fresh)
    }
}

impl fmt::Display for Freshness {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Freshness::Fresh => f.write_str("fresh"),
            Freshness::Stale(r) => write!(f, "stale: {r}"),
            Freshness::Missing => f.write_str("missing"),
            Freshness::Unchecked => f.write_str("not checked (outside this run)"),
        }
    }
}

/// One changed param: `flow.method dis → farneback`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ParamChange {
    pub key: String,
    pub from: Option<Value>,
    pub to: Option<Value>,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum StaleReason {
    /// `--force` or `stage run --force`.
    Forced,
    VersionChanged { from: u32, to: u32 },
    ParamsChanged { changes: Vec<ParamChange> },
    /// An upstream artifact's content differs from what this stage was built from; `details`
    /// are the upstream stages' own words for what changed ([`crate::Stage::describe_change`]).
    InputChanged {
        inputs: Vec<String>,
        #[serde(default, skip_serializing_if = "Vec::is_empty")]
        details: Vec<String>,
    },
    /// An upstream stage is not fresh; its new content is not known until it runs.
    InputPending { inputs: Vec<String> },
    FileChanged { files: Vec<String> },
    PythonEnvChanged,
    /// The current artifact was deleted from the cache.
    ArtifactGone,
    /// The artifact's files no longer match its manifest (a truncated or altered file).
    Damaged { problem: String },
}

impl fmt::Display for StaleReason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            StaleReason::Forced => f.write_str("forced"),
            StaleReason::VersionChanged { from, to } => write!(f, "stage version changed: {from} → {to}"),
            StaleReason::ParamsChanged { changes } => {
                f.write_str("params changed: ")?;
                let parts: Vec<String> = changes
                    .iter()
                    .map(|c| format!("{} {} → {}", c.key, show(&c.from), show(&c.to)))
                    .collect();
                f.write_str(&parts.join(", "))
            }
            StaleReason::InputChanged { inputs, details } if details.is_empty() => write!(f, "input changed: {}", inputs.join(", ")),
            StaleReason::InputChanged { inputs, details } => write!(f, "input changed: {} ({})", inputs.join(", "), details.join("; ")),
            StaleReason::InputPending { inputs } => write!(f, "input will be rebuilt: {}", inputs.join(", ")),
            StaleReason::FileChanged { files } => write!(f, "file changed: {}", files.join(", ")),
            StaleReason::PythonEnvChanged => f.write_str("its Python worker code or environment changed"),
            StaleReason::ArtifactGone => f.write_str("its artifact was removed from the cache"),
            StaleReason::Damaged { problem } => write!(f, "artifact damaged: {problem}"),
        }
    }
}

fn show(v: &Option<Value>) -> String {
    match v {
        None => "(unset)".into(),
        Some(Value::String(s)) => s.clone(),
        Some(other) => other.to_string(),
    }
}

/// Why `new` differs from `old` (what the current artifact was built from), most telling first.
/// `None` when they are the same recipe.
pub fn explain(old: &KeyInputs, new: &KeyInputs) -> Option<StaleReason> {
    if old.version != new.version {
        return Some(StaleReason::VersionChanged { from: old.version, to: new.version });
    }
    let mut changes = Vec::new();
    diff_params(&new.stage, &old.params, &new.params, &mut changes);
    if !changes.is_empty() {
        return Some(StaleReason::ParamsChanged { changes });
    }
    let files = changed_keys(&old.files, &new.files);
    if !files.is_empty() {
        return Some(StaleReason::FileChanged { files });
    }
    let inputs = changed_keys(&old.inputs, &new.inputs);
    if !inputs.is_empty() {
        return Some(StaleReason::InputChanged { inputs, details: vec![] });
    }
    if old.python != new.python {
        return Some(StaleReason::PythonEnvChanged);
    }
    None
}

fn changed_keys(a: &BTreeMap<String, String>, b: &BTreeMap<String, String>) -> Vec<String> {
    let keys: BTreeSet<&String> = a.keys().chain(b.keys()).collect();
    keys.into_iter().filter(|k| a.get(*k) != b.get(*k)).cloned().collect()
}

fn diff_params(prefix: &str, old: &Value, new: &Value, out: &mut Vec<ParamChange>) {
    match (old, new) {
        (Value::Object(a), Value::Object(b)) => {
            let keys: BTreeSet<&String> = a.keys().chain(b.keys()).collect();
            for k in keys {
                let key = format!("{prefix}.{k}");
                match (a.get(k), b.get(k)) {
                    (Some(x), Some(y)) => diff_params(&key, x, y, out),
                    (x, y) => out.push(ParamChange { key, from: x.cloned(), to: y.cloned() }),
                }
            }
        }
        (a, b) if a != b => out.push(ParamChange { key: prefix.to_string(), from: Some(a.clone()), to: Some(b.clone()) }),
        _ => {}
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn ki(params: Value) -> KeyInputs {
        KeyInputs { stage: "flow".into(), version: 1, params, inputs: BTreeMap::new(), files: BTreeMap::new(), python: None }
    }

    #[test]
    fn param_change_is_named_with_both_values() {
        let r = explain(&ki(json!({"method": "dis", "scale": 1})), &ki(json!({"method": "farneback", "scale": 1}))).unwrap();
        assert_eq!(r.to_string(), "params changed: flow.method dis → farneback");
    }

    #[test]
    fn same_recipe_has_no_reason() {
        assert_eq!(explain(&ki(json!({"a": 1})), &ki(json!({"a": 1}))), None);
    }
}
