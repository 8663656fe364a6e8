//! Failures of the Python side.

use std::path::PathBuf;

/// Failures of the Python side, each with what the user can do about it.
#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    #[error("no Python interpreter found to create the worker environment ({0}); install Python 3.9+ or set D2RF_PYTHON")]
    NoPython(String),
    #[error("installing the Python environment into {dir} failed: {message}\n{log}")]
    Install { dir: PathBuf, message: String, log: String },
    #[error("the Python environment is not installed ({0}); run `d2rf doctor --install` or any pipeline command")]
    NotInstalled(PathBuf),
    #[error("D2RF_PYTHON={interpreter}: {message}")]
    BadExternal { interpreter: PathBuf, message: String },
    #[error("{message}")]
    Failed { worker: String, message: String, file: Option<PathBuf>, log_tail: String },
    #[error("worker '{worker}' crashed ({status}){}", tail_suffix(.log_tail))]
    Crashed { worker: String, status: String, log_tail: String },
    #[error("worker '{worker}' ran past its timeout of {seconds} s and was killed (with its process group); raise it with --set <stage>.timeout_s=SECONDS{}", tail_suffix(.log_tail))]
    TimedOut { worker: String, seconds: f64, log_tail: String },
    #[error("worker '{worker}' exited 0 but its result does not match what the stage expects: {problem}{}", tail_suffix(.log_tail))]
    BadResult { worker: String, problem: String, log_tail: String },
    #[error("worker '{worker}' is not among the workers the stage declares ({declared}); a stage's cache key covers the sources of its declared workers only")]
    Undeclared { worker: String, declared: String },
    // The OS's reason is part of each message, not a separate source, so it is printed once.
    #[error("could not run worker '{worker}' with {interpreter}: {reason}")]
    Spawn { worker: String, interpreter: PathBuf, reason: std::io::Error },
    #[error("{context}: {reason}")]
    Io { context: String, reason: std::io::Error },
}

fn tail_suffix(tail: &str) -> String {
    if tail.is_empty() {
        String::new()
    } else {
        format!("; its last output:\n{tail}")
    }
}

pub(super) fn io_err(context: impl std::fmt::Display) -> impl FnOnce(std::io::Error) -> WorkerError {
    let context = context.to_string();
    move |reason| WorkerError::Io { context, reason }
}
