//! The stage interface: what every concrete stage implements.
//!
//! A stage has a name, an implementation version (bump it whenever its output would change),
//! typed params with defaults (serde), named inputs (upstream stages' artifacts and files named in
//! the plan) and a `run` that writes files into the fresh directory it is given — nowhere else.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde_json::Value;

use crate::progress::Progress;
use crate::python::{PythonEnv, ResultSchema, WorkerError};

/// A concrete step of the pipeline.
pub trait Stage: Send + Sync {
    /// Unique name, used in the cache path, `--set NAME.key=…` and the CLI.
    fn name(&self) -> &'static str;
    /// Implementation version; part of the cache key and of the cache directory name.
    fn version(&self) -> u32;
    /// Upstream stages whose artifacts this stage reads (their content digests enter its key).
    fn inputs(&self) -> &'static [&'static str];
    /// Files from the run plan (e.g. `video`, `poses`, `depth_model`) that this stage reads when
    /// present; their content digests enter its key.
    fn file_inputs(&self) -> &'static [&'static str] {
        &[]
    }
    /// The params with their defaults, as a JSON object (usually `to_value(P::default())`).
    fn default_params(&self) -> Value;
    /// The params as they will run: checked (types, ranges; the error names the key) and with
    /// every `auto` replaced by its choice, given the plan's `files`. [`crate::Plan::resolve`] calls
    /// it for every stage before anything runs, so a bad value fails the whole run up front and
    /// the plan (hashed, shown by `--dry-run`) holds what runs.
    fn resolve_params(&self, params: &Value, _files: &BTreeMap<String, PathBuf>) -> Result<Value, String> {
        Ok(params.clone())
    }
    /// The Python workers the stage runs (`python -m d2rf_workers <name>`): the sources they run
    /// enter its key ([`crate::PythonLayout::worker_fingerprint`]), and the stage may run no other.
    fn python_workers(&self) -> &'static [&'static str] {
        &[]
    }
    /// Whether the stage runs Python workers (then the worker environment's fingerprint enters its
    /// key: over its `python_workers`' sources, or every worker's when it names none).
    fn uses_python(&self) -> bool {
        !self.python_workers().is_empty()
    }
    /// One line for `d2rf stage list`.
    fn about(&self) -> &'static str;
    /// What differs between two of this stage's artifacts (`old`, `new`), in a few words for the
    /// stale reason of the stages built from it (`decision changed: blur on → off`); `None`
    /// leaves it at "input changed".
    fn describe_change(&self, _old: &Path, _new: &Path) -> Option<String> {
        None
    }
    /// Builds the artifact into `ctx.out_dir`.
    fn run(&self, ctx: &StageContext) -> Result<(), StageError>;
}

/// What a running stage sees. Everything it may read is named here.
pub struct StageContext<'a> {
    /// The stage's name.
    pub stage: &'a str,
    /// A fresh, empty directory: the artifact being built. Write only here.
    pub out_dir: &'a Path,
    /// A directory that survives failed and interrupted runs of this stage with these exact
    /// inputs and params (same cache key): for checkpoints of long stages. Removed once the
    /// artifact is complete.
    pub scratch_dir: &'a Path,
    /// Resolved params of this stage (a JSON object).
    pub params: &'a Value,
    /// Upstream artifact directories by stage name.
    pub inputs: &'a BTreeMap<String, PathBuf>,
    /// Files of the plan this stage declared and the plan has.
    pub files: &'a BTreeMap<String, PathBuf>,
    /// The stage's progress bar.
    pub progress: &'a Progress,
    /// The Python worker environment (present when the stage `uses_python`).
    pub python: Option<&'a PythonEnv>,
    /// Where worker logs go (the workspace's `logs/<stage>.log`).
    pub log_file: Option<&'a Path>,
}

/// Deserialises `stage`'s params into `P`, naming the offending key on error
/// (`frames.max_frames: invalid value: integer `-5`, expected u32`). `P` fills missing fields
/// with defaults (`#[serde(default)]`), so each key can be tried on its own to find the bad one.
pub fn parse_params<P: DeserializeOwned>(stage: &str, params: &Value) -> Result<P, String> {
    serde_json::from_value(params.clone()).map_err(|e| {
        let bad = params.as_object().and_then(|m| {
            m.iter().find_map(|(k, v)| {
                let alone = Value::Object([(k.clone(), v.clone())].into_iter().collect());
                serde_json::from_value::<P>(alone).err().map(|e| format!("{stage}.{k}: {e}"))
            })
        });
        bad.unwrap_or_else(|| format!("{stage}: {e}"))
    })
}

impl StageContext<'_> {
    /// The params, deserialised into the stage's typed struct ([`parse_params`]).
    pub fn params<T: DeserializeOwned>(&self) -> Result<T, StageError> {
        parse_params(self.stage, self.params).map_err(StageError::Params)
    }

    /// The artifact directory of upstream stage `name` (declared in `inputs`).
    pub fn input(&self, name: &str) -> Result<&Path, StageError> {
        self.inputs
            .get(name)
            .map(PathBuf::as_path)
            .ok_or_else(|| StageError::Internal(format!("stage {} has no input {name}", self.stage)))
    }

    /// A file of the plan, if given.
    pub fn file(&self, name: &str) -> Option<&Path> {
        self.files.get(name).map(PathBuf::as_path)
    }

    /// Runs Python worker `name` with `params` and this stage's inputs, files and out_dir;
    /// its progress lines drive this stage's progress bar. Returns the worker's JSON result.
    pub fn run_worker(&self, name: &str, params: &Value) -> Result<Value, StageError> {
        self.run_worker_expect(name, params, &ResultSchema::ANY_OBJECT)
    }

    /// [`Self::run_worker`], the result checked against `schema` (required keys and their
    /// types); a result that does not match is an error, never taken as the stage's output.
    pub fn run_worker_expect(&self, name: &str, params: &Value, schema: &ResultSchema) -> Result<Value, StageError> {
        let env = self
            .python
            .ok_or_else(|| StageError::Internal(format!("stage {} did not declare uses_python", self.stage)))?;
        let request = serde_json::json!({
            "params": params,
            "inputs": self.inputs,
            "files": self.files,
            "out_dir": self.out_dir,
        });
        Ok(env.run_worker_expect(name, &request, schema, self.progress, self.log_file)?)
    }
}

/// Why a stage failed. The message is shown to the user with the stage's name.
#[derive(Debug, thiserror::Error)]
pub enum StageError {
    /// The user's input is unusable: name the file and the problem.
    #[error("{message}")]
    Input { message: String, file: Option<PathBuf> },
    #[error("invalid params: {0}")]
    Params(String),
    #[error(transparent)]
    Worker(#[from] WorkerError),
    /// The OS's reason is part of the message, not a separate source, so it is printed once.
    #[error("{context}: {reason}")]
    Io { context: String, reason: std::io::Error },
    #[error("internal error: {0}")]
    Internal(String),
}

impl StageError {
    /// A user-input error about `file`.
    pub fn input(file: impl Into<PathBuf>, message: impl std::fmt::Display) -> Self {
        let file = file.into();
        StageError::Input { message: format!("{}: {message}", file.display()), file: Some(file) }
    }

    /// An I/O error with what was being done.
    pub fn io(context: impl std::fmt::Display, source: std::io::Error) -> Self {
        StageError::Io { context: context.to_string(), reason: source }
    }
}
