//! The scores of `d2rf eval`, and the benchmarks' plots.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use serde_json::Value;

use super::{pngs, spread};
use crate::report::html::{escape, figure, json_view};
use crate::report::{read_json, Sources, THUMB};

/// Where `d2rf eval -w WS` leaves its scores.
pub fn eval_metrics_path(ws_root: &Path) -> PathBuf {
    ws_root.join("eval").join("metrics.json")
}

pub(super) fn evaluation(src: &Sources) -> Option<String> {
    let m = read_json(&eval_metrics_path(&src.ws.root))?;
    let mut body = String::new();
    if let Some(w) = m.get("warning").and_then(Value::as_str) {
        let _ = write!(body, r#"<p class="note">{}</p>"#, escape(w));
    }
    if let Some(r) = m.get("renders").filter(|r| r.is_object()) {
        if let Some(mean) = r.get("mean") {
            let _ = write!(body, "<h3>Novel views, mean</h3>{}", json_view(mean, 1));
        }
        if let Some(frames) = r.get("frames") {
            let _ = write!(body, "<details><summary>per view</summary>{}</details>", json_view(frames, 1));
        }
        for k in ["missing_renders", "notes"] {
            if let Some(v) = r.get(k).filter(|v| v.as_array().is_some_and(|a| !a.is_empty())) {
                let _ = write!(body, "<h4>{k}</h4>{}", json_view(v, 1));
            }
        }
        // A few renders beside their ground truth.
        if let (Some(renders), Some(gt)) = (r.get("renders").and_then(Value::as_str), r.get("gt").and_then(Value::as_str)) {
            for name in spread(&pngs(Path::new(renders)), 3) {
                body.push_str(r#"<div class="row">"#);
                for (p, c) in [(Path::new(renders).join(&name), format!("render {name}")), (Path::new(gt).join(&name), "ground truth".to_string())] {
                    if let Some(f) = figure(&p, &c, THUMB) {
                        body.push_str(&f);
                    }
                }
                body.push_str("</div>");
            }
        }
    }
    if let Some(run) = m.get("run").filter(|r| r.is_object()) {
        let _ = write!(body, "<h3>The run's priors against ground truth</h3>{}", json_view(run, 1));
    }
    (!body.is_empty()).then_some(body)
}

pub(super) fn plots(src: &Sources) -> Option<String> {
    let dir = src.ws.root.join("plots");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir).ok()?.flatten().map(|e| e.path()).filter(|p| p.extension().is_some_and(|x| x == "svg")).collect();
    files.sort();
    let mut body = String::new();
    for f in files {
        let Ok(bytes) = std::fs::read(&f) else { continue };
        // As an image, so a plot's own markup cannot touch the page.
        let _ = write!(body, r#"<figure><img src="data:image/svg+xml;base64,{}" alt="{n}"><figcaption>{n}</figcaption></figure>"#, crate::report::html::base64(&bytes), n = escape(&f.file_name().unwrap_or_default().to_string_lossy()));
    }
    (!body.is_empty()).then_some(body)
}
