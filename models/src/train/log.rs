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

/// The log as an uninterrupted run would have written it: what goes into the train artifact, so
/// that its content depends on the inputs only. Timings (`elapsed_s`, `seconds`) and `resume` events are
/// facts of the run, not of the model, and are dropped; what an interrupted run logged after the
/// checkpoint it is resumed from is dropped too (the resumed run logs those steps again, the same
/// way); a fresh `start` (no checkpoint was left) begins the log again; a line cut short by a
/// kill is skipped.
pub fn canonical_log(text: &str) -> String {
    let step_of = |v: &serde_json::Value| v.get("step").and_then(|s| s.as_u64());
    let event_of = |v: &serde_json::Value| v.get("event").and_then(|e| e.as_str()).map(str::to_string);
    let mut out: Vec<serde_json::Value> = Vec::new();
    for line in text.lines() {
        let Ok(mut v) = serde_json::from_str::<serde_json::Value>(line) else { continue };
        match event_of(&v).as_deref() {
            Some("start") => out.clear(),
            Some("resume") => {
                let Some(at) = step_of(&v) else { continue };
                // Logged after the checkpoint of step `at` was saved: the steps past it, the
                // guard's events of loop steps from `at` on (a loop step i logs as step i + 1),
                // the pre-checkpoint check of later checkpoints, and the end of a run that
                // finished (or stopped) before the build was killed.
                let after = |r: &serde_json::Value| {
                    let s = step_of(r).unwrap_or(0);
                    match event_of(r).as_deref() {
                        None => s > at,
                        Some("done" | "stopped") => true,
                        Some("nonfinite") if r.get("what").and_then(|w| w.as_str()) == Some("parameters before checkpoint") => s > at,
                        Some("nonfinite") => s >= at,
                        Some(_) => false,
                    }
                };
                if let Some(cut) = out.iter().position(after) {
                    out.truncate(cut);
                }
                continue;
            }
            _ => {}
        }
        if let Some(m) = v.as_object_mut() {
            m.remove("elapsed_s");
            m.remove("seconds");
        }
        out.push(v);
    }
    let mut s = String::new();
    for v in out {
        s.push_str(&v.to_string());
        s.push('\n');
    }
    s
}

#[cfg(test)]
mod tests {
    use super::canonical_log;

    #[test]
    fn an_interrupted_log_reads_as_the_uninterrupted_one() {
        let start = r#"{"event":"start","config":{}}"#;
        let lines = |xs: &[&str]| xs.iter().map(|x| format!("{x}\n")).collect::<String>();
        let whole = lines(&[start, r#"{"step":1,"loss":0.5,"elapsed_s":0.1}"#, r#"{"step":2,"loss":0.4,"elapsed_s":0.2}"#, r#"{"event":"nonfinite","step":2,"what":"loss NaN"}"#, r#"{"step":3,"loss":0.3,"elapsed_s":0.3}"#, r#"{"event":"done","step":3,"seconds":0.4}"#]);
        // Checkpoint at 2; killed after step 3 was logged, in the middle of a line; resumed at 2.
        let resumed = lines(&[
            start,
            r#"{"step":1,"loss":0.5,"elapsed_s":0.1}"#,
            r#"{"step":2,"loss":0.4,"elapsed_s":0.2}"#,
            r#"{"event":"nonfinite","step":2,"what":"loss NaN"}"#,
            r#"{"step":3,"loss":0.3,"elapsed_s":0.3}"#,
            r#"{"step":4,"lo"#,
            r#"{"event":"resume","step":2}"#,
            r#"{"event":"nonfinite","step":2,"what":"loss NaN"}"#,
            r#"{"step":3,"loss":0.3,"elapsed_s":9.1}"#,
            r#"{"event":"done","step":3,"seconds":0.2}"#,
        ]);
        assert_eq!(canonical_log(&resumed), canonical_log(&whole));
        assert!(!canonical_log(&whole).contains("elapsed_s"));
        assert_eq!(canonical_log(&whole).lines().count(), 6);
        // Killed after the last step's checkpoint and the end of the run, before the model was
        // taken: the resume runs no step and ends the run again.
        let ended = format!("{whole}{}\n{}\n", r#"{"event":"resume","step":3}"#, r#"{"event":"done","step":3,"seconds":0.0}"#);
        assert_eq!(canonical_log(&ended), canonical_log(&whole));
        // No checkpoint was left: the run started again, and so does its log.
        assert_eq!(canonical_log(&format!("{whole}{start}\n{{\"step\":1,\"loss\":0.5}}\n")).lines().count(), 2);
    }
}
