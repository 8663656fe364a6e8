//! Each stage's build time, state and cache key, and what this run did with it.

use std::fmt::Write as _;

use serde_json::Value;

use crate::report::html::{escape, table};
use crate::report::svg;
use crate::report::{outcome_text, read_json, Sources};

pub(super) fn stages(src: &Sources) -> Option<String> {
    let mut rows = Vec::new();
    let mut bars = Vec::new();
    let (mut hits, mut built) = (0, 0);
    for stage in &src.stages {
        let report = src.run.and_then(|r| r.get(stage));
        let manifest = src.artifact(stage).and_then(|a| read_json(&a.join("manifest.json")));
        if manifest.is_none() && report.is_none() {
            continue;
        }
        let duration = manifest.as_ref().and_then(|m| m.get("duration_s")).and_then(Value::as_f64);
        let started = manifest.as_ref().and_then(|m| m.get("started")).and_then(Value::as_f64).map(|t| d2rf_pipeline::progress::utc(t as u64)).unwrap_or_default();
        let key = src.ws.pointer(stage).map(|p| p.key.to_string().chars().take(12).collect::<String>()).unwrap_or_else(|| "—".into());
        let (state, outcome) = match report {
            Some(r) => {
                match r.outcome {
                    d2rf_pipeline::Outcome::Reused { .. } => hits += 1,
                    d2rf_pipeline::Outcome::Built { .. } => built += 1,
                    _ => {}
                }
                (r.freshness.to_string(), if src.is_run { outcome_text(&r.outcome) } else { "—".into() })
            }
            None => ("—".into(), "—".into()),
        };
        if let Some(d) = duration {
            let note = match report.map(|r| &r.outcome) {
                Some(d2rf_pipeline::Outcome::Reused { .. }) if src.is_run => "(reused)".to_string(),
                _ => String::new(),
            };
            bars.push((stage.clone(), d, note));
        }
        let mut row = vec![escape(stage), duration.map(|d| format!("{d:.1} s")).unwrap_or_else(|| "—".into()), escape(&started), escape(&state)];
        if src.is_run {
            row.push(escape(&outcome));
        }
        row.push(format!("<code>{}</code>", escape(&key)));
        rows.push(row);
    }
    if rows.is_empty() {
        return None;
    }
    let mut body = String::new();
    if src.is_run {
        let _ = write!(body, "<p>This run: <b>{built}</b> stage(s) built, <b>{hits}</b> reused from the cache.</p>");
    }
    if !bars.is_empty() {
        let _ = write!(body, r#"<div class="plots">{}</div>"#, svg::bars("Build time of each stage's current artifact", "s", &bars));
    }
    let header: &[&str] = if src.is_run { &["stage", "build time", "built at (UTC)", "state", "this run", "cache key"] } else { &["stage", "build time", "built at (UTC)", "state", "cache key"] };
    body.push_str(&table(header, &rows));
    let _ = write!(body, "<p>Logs: <code>{}</code>.</p>", escape(&src.ws.root.join("logs").display().to_string()));
    Some(body)
}
