//! The run's JSON-lines log (`train_log.jsonl`): one object per logged step and per event.

use std::fs;
use std::io::Write;
use std::path::Path;

use crate::error::{io_err, Result};

use super::checkpoint::RunState;
use super::losses::Terms;
use super::TrainProgress;

/// The log file, opened for appending so a resumed run continues it.
pub(super) struct Log {
    file: fs::File,
}

impl Log {
    pub(super) fn open(path: &Path) -> Result<Self> {
        let file = fs::OpenOptions::new().create(true).append(true).open(path).map_err(io_err(path))?;
        Ok(Self { file })
    }

    /// Append one record; a full disk must not kill a long training, so the log is best effort.
    pub(super) fn write(&mut self, v: serde_json::Value) {
        let _ = writeln!(self.file, "{v}");
    }

    /// A logged step: its progress, every loss term and the learned lens's CoC scale.
    pub(super) fn step(&mut self, p: &TrainProgress, terms: &Terms, coc_px: Option<f32>) {
        let mut rec = serde_json::json!({
            "step": p.step, "loss": p.loss, "psnr": p.psnr, "lr": p.lr, "stage": p.stage, "elapsed_s": p.elapsed_s,
        });
        for (name, t) in terms {
            rec[*name] = serde_json::json!(t.to_scalar::<f32>().unwrap_or(f32::NAN));
        }
        if let Some(c) = coc_px {
            rec["coc_px"] = serde_json::json!(c);
        }
        self.write(rec);
    }

    /// The guard caught something non-finite (`what`) at `step` and did `action`.
    pub(super) fn nonfinite(&mut self, step: usize, what: &str, action: &str, st: &RunState) {
        self.write(serde_json::json!({
            "event": "nonfinite", "step": step, "what": what, "action": action, "lr_scale": st.lr_scale, "rollbacks": st.rollbacks,
        }));
    }
}
