//! The crate's error type.

/// Everything that can go wrong in the model library.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("tensor operation failed: {0}")]
    Candle(#[from] candle_core::Error),
    #[error("i/o error at {path}: {source}")]
    Io {
        path: std::path::PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("json error: {0}")]
    Json(#[from] serde_json::Error),
    #[error("invalid dataset: {0}")]
    InvalidDataset(String),
    #[error("invalid config: {0}")]
    InvalidConfig(String),
    #[error("checkpoint in {dir} does not match this run: {reason}")]
    IncompatibleCheckpoint { dir: std::path::PathBuf, reason: String },
    #[error("training diverged: {0}")]
    Diverged(String),
    #[error("model directory {dir}: {reason}")]
    BadModel { dir: std::path::PathBuf, reason: String },
}

pub type Result<T> = std::result::Result<T, Error>;

/// A failed atomic write is an i/o error at its path.
impl From<d2rf_pipeline::atomic::AtomicError> for Error {
    fn from(e: d2rf_pipeline::atomic::AtomicError) -> Self {
        Error::Io { path: e.path, source: e.reason }
    }
}

/// Attach a path to an i/o error.
pub(crate) fn io_err(path: impl Into<std::path::PathBuf>) -> impl FnOnce(std::io::Error) -> Error {
    let path = path.into();
    move |source| Error::Io { path, source }
}
