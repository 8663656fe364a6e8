//! The Python bridge: a managed virtual environment and the worker protocol.
//!
//! * **Environment.** On first need, a venv is created under `$D2RF_HOME/venv-<digest>` (digest
//!   of the pinned requirements), filled with pip (its output drives a progress bar) and marked
//!   complete last (`.d2rf-complete`); an incomplete one is removed and rebuilt. An install lock
//!   keeps two processes from installing at once. `D2RF_PYTHON=/path/to/python` uses an existing
//!   interpreter instead.
//! * **Workers** are embedded in the binary (the caller hands over a [`WorkerBundle`]) and written
//!   to `$D2RF_HOME/workers-<digest>/` so an installed binary works from any directory.
//! * **Protocol** (`stages/python/d2rf_workers/protocol.py` is the other half): `python -m
//!   d2rf_workers <name>`, one JSON request on stdin, JSON progress lines and log lines on stderr,
//!   one JSON result on stdout; on failure `{"error": …, "file": …}` and a non-zero exit.
//!   No shell anywhere: every process gets an argument vector.
//! * **Supervision.** Each worker runs in its own process group with a timeout (default
//!   [`DEFAULT_WORKER_TIMEOUT`], per stage `--set <stage>.timeout_s=…`); on timeout, and on
//!   Ctrl-C / SIGTERM / SIGHUP of the binary, the whole group is killed (so are threads' and
//!   pools' children), and on Linux a worker also dies with the binary (`PR_SET_PDEATHSIG`, for
//!   `kill -9`). A result must be one JSON object (no `error` key) holding the keys the caller's
//!   [`ResultSchema`] requires, of the right types; anything else is an error naming the worker.
//!
//! `bundle` holds what the binary embeds, `env` where the environment lives and how it is set up,
//! `worker` runs one worker under `supervise`, `schema` checks its result and `error` says what
//! went wrong.

use std::time::Duration;

mod bundle;
mod env;
mod error;
mod schema;
mod supervise;
mod worker;

pub use bundle::WorkerBundle;
pub use env::{Interpreter, PythonLayout};
pub use error::WorkerError;
pub use schema::{Kind, ResultSchema};
pub use worker::PythonEnv;

/// How long a worker may run unless the plan says otherwise (`<stage>.timeout_s`): generous,
/// since a paper-sized SfM of a long clip takes hours on a CPU; it only catches hung workers.
pub const DEFAULT_WORKER_TIMEOUT: Duration = Duration::from_secs(12 * 3600);
