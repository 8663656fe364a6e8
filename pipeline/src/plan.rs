//! The run plan: defaults ← preset ← config file ← `--set` overrides, resolved and validated up front.
//!
//! The plan is what runs, what `--dry-run` prints and what is written into the workspace
//! (`plan.json`). Every key is `<stage>.<param>[.<nested>]`; an unknown one is an error that
//! lists the valid keys.

use std::collections::BTreeMap;
use std::path::PathBuf;

use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::stage::Stage;

/// A named set of overrides, e.g. `fast` → `train.iterations = 3000`.
#[derive(Debug, Clone, Default)]
pub struct Preset {
    pub name: &'static str,
    pub about: &'static str,
    pub overrides: Vec<(String, Value)>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    pub preset: String,
    /// Named plan files (`video`, `poses`, `depth_model`, …), absolute paths.
    pub files: BTreeMap<String, PathBuf>,
    /// Resolved params of every stage.
    pub params: BTreeMap<String, Value>,
    /// The overrides as given (config and `--set`), for the record: one entry per key, the last
    /// given (an earlier entry of the same key changes nothing the last one leaves).
    pub overrides: Vec<String>,
    /// Per-stage worker timeouts in seconds (`--set <stage>.timeout_s=…`), for stages that run
    /// Python workers. Not a param: it changes no output, so it stays out of the cache key.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub timeouts: BTreeMap<String, f64>,
}

/// The engine-owned key every Python stage takes besides its params.
pub const TIMEOUT_KEY: &str = "timeout_s";

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PlanError {
    #[error("unknown preset '{name}'; valid presets: {valid}")]
    UnknownPreset { name: String, valid: String },
    #[error("unknown stage '{stage}' in '{key}'; valid stages: {valid}")]
    UnknownStage { key: String, stage: String, valid: String },
    #[error("unknown param '{key}'; valid keys of stage {stage}: {valid}")]
    UnknownKey { key: String, stage: String, valid: String },
    #[error("'{0}' is not of the form stage.key=value")]
    Malformed(String),
    #[error("{key}: expected {expected}, got {got}")]
    WrongType { key: String, expected: &'static str, got: String },
    /// A stage's [`Stage::resolve_params`] refused the value.
    #[error("invalid param {0}")]
    Invalid(String),
}

/// Parses `--set` values: JSON when it parses (numbers, booleans, arrays, quoted strings), else a string.
pub fn parse_value(raw: &str) -> Value {
    serde_json::from_str(raw).unwrap_or_else(|_| Value::String(raw.to_string()))
}

/// Parses `stage.key=value`.
pub fn parse_override(s: &str) -> Result<(String, Value), PlanError> {
    let (k, v) = s.split_once('=').ok_or_else(|| PlanError::Malformed(s.to_string()))?;
    if !k.contains('.') || k.starts_with('.') || k.ends_with('.') {
        return Err(PlanError::Malformed(s.to_string()));
    }
    Ok((k.trim().to_string(), parse_value(v.trim())))
}

impl Plan {
    /// Resolves `preset` then `overrides` (in order) over every stage's defaults.
    pub fn resolve(
        stages: &[&dyn Stage],
        presets: &[Preset],
        preset: &str,
        overrides: &[(String, Value)],
        files: BTreeMap<String, PathBuf>,
    ) -> Result<Plan, PlanError> {
        let mut params: BTreeMap<String, Value> = stages.iter().map(|s| (s.name().to_string(), s.default_params())).collect();
        let chosen = presets.iter().find(|p| p.name == preset).ok_or_else(|| PlanError::UnknownPreset {
            name: preset.to_string(),
            valid: presets.iter().map(|p| p.name).collect::<Vec<_>>().join(", "),
        })?;
        let mut timeouts = BTreeMap::new();
        for (k, v) in chosen.overrides.iter().chain(overrides) {
            if let Some(stage) = timeout_stage(stages, k) {
                timeouts.insert(stage.name().to_string(), check_timeout(stage, k, v)?);
                continue;
            }
            set_key(&mut params, k, v.clone())?;
        }
        for s in stages {
            let resolved = s.resolve_params(&params[s.name()], &files).map_err(PlanError::Invalid)?;
            params.insert(s.name().to_string(), resolved);
        }
        Ok(Plan {
            preset: preset.to_string(),
            files,
            params,
            overrides: overrides
                .iter()
                .enumerate()
                .filter(|(i, (k, _))| !overrides[i + 1..].iter().any(|(later, _)| later == k))
                .map(|(_, (k, v))| format!("{k}={}", crate::cache::canonical_json(v)))
                .collect(),
            timeouts,
        })
    }

    /// The worker timeout of `stage` (the engine's default unless the plan sets one).
    pub fn worker_timeout(&self, stage: &str) -> std::time::Duration {
        self.timeouts
            .get(stage)
            .map(|s| std::time::Duration::from_secs_f64(*s))
            .unwrap_or(crate::python::DEFAULT_WORKER_TIMEOUT)
    }

    /// What differs from `before` (a workspace's previous plan), one line each, in stage order:
    /// `preset fast → preview`, `train.iterations 4000 → 500`, `file poses (none) → /a/b.json`.
    pub fn changes(&self, before: &Plan) -> Vec<String> {
        let mut out = Vec::new();
        if self.preset != before.preset {
            out.push(format!("preset {} → {}", before.preset, self.preset));
        }
        let (old, new) = (flat_params(&before.params), flat_params(&self.params));
        let keys: std::collections::BTreeSet<&String> = old.keys().chain(new.keys()).collect();
        let shown = |v: Option<&String>| v.cloned().unwrap_or_else(|| "(none)".into());
        for k in keys {
            if old.get(k) != new.get(k) {
                out.push(format!("{k} {} → {}", shown(old.get(k)), shown(new.get(k))));
            }
        }
        let names: std::collections::BTreeSet<&String> = before.files.keys().chain(self.files.keys()).collect();
        for n in names {
            let (a, b) = (before.files.get(n), self.files.get(n));
            if a != b {
                let p = |f: Option<&PathBuf>| f.map(|p| p.display().to_string()).unwrap_or_else(|| "(none)".into());
                out.push(format!("file {n} {} → {}", p(a), p(b)));
            }
        }
        out
    }

    /// The params of one stage (`{}` for a stage the plan does not know).
    pub fn stage_params(&self, stage: &str) -> Value {
        self.params.get(stage).cloned().unwrap_or_else(|| Value::Object(Default::default()))
    }
}

/// Every leaf of the params as `stage.key.sub` → its canonical JSON (lists are leaves).
fn flat_params(params: &BTreeMap<String, Value>) -> BTreeMap<String, String> {
    fn walk(prefix: &str, v: &Value, out: &mut BTreeMap<String, String>) {
        match v {
            Value::Object(m) => m.iter().for_each(|(k, v)| walk(&format!("{prefix}.{k}"), v, out)),
            v => {
                out.insert(prefix.to_string(), crate::cache::canonical_json(v));
            }
        }
    }
    let mut out = BTreeMap::new();
    params.iter().for_each(|(stage, v)| walk(stage, v, &mut out));
    out
}

/// The stage of `key` when it is `<stage>.timeout_s` and the stage has no param of that name.
fn timeout_stage<'a>(stages: &[&'a dyn Stage], key: &str) -> Option<&'a dyn Stage> {
    let (stage, rest) = key.split_once('.')?;
    if rest != TIMEOUT_KEY {
        return None;
    }
    stages.iter().copied().find(|s| s.name() == stage && s.default_params().get(TIMEOUT_KEY).is_none())
}

fn check_timeout(stage: &dyn Stage, key: &str, v: &Value) -> Result<f64, PlanError> {
    if !stage.uses_python() {
        return Err(PlanError::Invalid(format!("{key}: stage {} runs no Python worker; timeouts apply to the stages that do", stage.name())));
    }
    match v.as_f64() {
        Some(s) if s.is_finite() && s > 0.0 => Ok(s),
        _ => Err(PlanError::Invalid(format!("{key}: expected a positive number of seconds, got {v}"))),
    }
}

/// Sets `stage.a.b = v`, checking the key exists and the type matches the default's.
fn set_key(params: &mut BTreeMap<String, Value>, key: &str, v: Value) -> Result<(), PlanError> {
    let mut parts = key.split('.');
    let stage = parts.next().unwrap_or_default();
    let valid_stages = params.keys().cloned().collect::<Vec<_>>().join(", ");
    let root = params.get_mut(stage).ok_or_else(|| PlanError::UnknownStage {
        key: key.to_string(),
        stage: stage.to_string(),
        valid: valid_stages,
    })?;
    let valid_keys = leaf_keys(stage, root).join(", ");
    let mut slot = root;
    for part in parts {
        slot = slot.as_object_mut().and_then(|m| m.get_mut(part)).ok_or_else(|| PlanError::UnknownKey {
            key: key.to_string(),
            stage: stage.to_string(),
            valid: valid_keys.clone(),
        })?;
    }
    *slot = coerce(key, slot, v)?;
    Ok(())
}

/// Checks `v` against the default's type; `null` defaults (optional params) take anything.
fn coerce(key: &str, default: &Value, v: Value) -> Result<Value, PlanError> {
    let expected = match default {
        Value::Null => return Ok(v),
        Value::Bool(_) => "a boolean",
        Value::Number(n) if n.is_f64() => "a number",
        Value::Number(_) => "an integer",
        Value::String(_) => "a string",
        Value::Array(_) => "a list",
        Value::Object(_) => "an object",
    };
    let ok = match (default, &v) {
        (Value::Bool(_), Value::Bool(_)) => true,
        (Value::Number(n), Value::Number(m)) => n.is_f64() || !m.is_f64(),
        (Value::String(_), Value::String(_)) => true,
        (Value::String(_), Value::Number(_) | Value::Bool(_)) => {
            return Ok(Value::String(v.to_string()));
        }
        (Value::Array(_), Value::Array(_)) => true,
        (Value::Object(_), Value::Object(_)) => true,
        _ => false,
    };
    if ok {
        Ok(v)
    } else {
        Err(PlanError::WrongType { key: key.to_string(), expected, got: v.to_string() })
    }
}

fn leaf_keys(prefix: &str, v: &Value) -> Vec<String> {
    match v {
        Value::Object(m) if !m.is_empty() => m.iter().flat_map(|(k, v)| leaf_keys(&format!("{prefix}.{k}"), v)).collect(),
        _ => vec![prefix.to_string()],
    }
}
