//! Building one stage: a fresh build directory, the stage run (a panic is a failure), the artifact
//! published and the stage's pointer moved to it.

use std::collections::BTreeMap;
use std::fs;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;

use serde_json::Value;

use super::Runner;
use crate::cache::{now_s, KeyInputs, Manifest};
use crate::progress::LogFile;
use crate::stage::{Stage, StageContext, StageError};
use crate::workspace::Pointer;

impl Runner<'_> {
    pub(super) fn build(&self, s: &dyn Stage, key_inputs: KeyInputs, inputs: BTreeMap<String, PathBuf>, files: BTreeMap<String, PathBuf>, timeout: std::time::Duration, replace: bool) -> Result<Manifest, String> {
        let key = key_inputs.key();
        let started = now_s();
        let python = if s.uses_python() { Some(self.python.get(self.progress)?.with_timeout(timeout).for_workers(s.python_workers())) } else { None };
        let out_dir = self.workspace.store.new_build_dir(s.name(), &key).map_err(|e| e.to_string())?;
        let scratch = self.workspace.scratch_dir(s.name(), &key);
        fs::create_dir_all(&scratch).map_err(|e| format!("creating {}: {e}", scratch.display()))?;
        let log_file = self.workspace.log_file(s.name());
        let log = LogFile::append(&log_file);
        log.line(&format!("── building {} v{} (key {})", s.name(), s.version(), &key.0[..16]));
        let progress = self.progress.stage(s.name()).logging_to(log.clone());
        let params = key_inputs.params.clone();
        let ctx = StageContext {
            stage: s.name(),
            out_dir: &out_dir,
            scratch_dir: &scratch,
            params: &params,
            inputs: &inputs,
            files: &files,
            progress: &progress,
            python: python.as_ref(),
            log_file: Some(&log_file),
        };
        let result = catch_unwind(AssertUnwindSafe(|| s.run(&ctx)))
            .unwrap_or_else(|panic| Err(StageError::Internal(format!("the stage panicked: {}", panic_message(&panic)))));
        progress.finish();
        if let Err(e) = result {
            log.line(&format!("── FAILED after {:.1} s: {e}", now_s() - started));
            let _ = fs::remove_dir_all(&out_dir); // a failed build leaves nothing that looks like a result
            return Err(format!("{}: {e}", s.name()));
        }
        log.line(&format!("── built in {:.1} s", now_s() - started));
        let summary = fs::read(out_dir.join("summary.json"))
            .ok()
            .and_then(|b| serde_json::from_slice::<Value>(&b).ok())
            .unwrap_or(Value::Null);
        let mut tools = self.tool_versions.clone();
        if let Some(p) = &python {
            tools.insert("python_env".into(), p.layout().fingerprint.clone());
        }
        let (manifest, published) = self.workspace.store.publish(&out_dir, key_inputs, started, tools, summary, replace).map_err(|e| {
            let _ = fs::remove_dir_all(&out_dir);
            format!("{}: {e}", s.name())
        })?;
        if published == crate::cache::Published::Adopted {
            self.progress.println(&format!("{}: another run published this artifact first (shared cache); using theirs", s.name()));
        }
        self.workspace
            .set_pointer(&Pointer { stage: s.name().to_string(), version: s.version(), key: manifest.key.clone() })
            .map_err(|e| format!("{}: {e}", s.name()))?;
        let _ = fs::remove_dir_all(&scratch);
        Ok(manifest)
    }
}

fn panic_message(p: &Box<dyn std::any::Any + Send>) -> String {
    p.downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".into())
}
