//! Training's loss and PSNR over the steps, and the thin lens it found.

use std::fmt::Write as _;
use std::path::Path;

use serde_json::Value;

use crate::report::html::{escape, json_view, number, table};
use crate::report::svg::{LineChart, Marker, Series};
use crate::report::{read_json, Sources};

/// The per-step records of a training log: (step, loss, psnr, phase), and its other events.
fn read_log(path: &Path) -> Option<(Vec<(f64, f64, f64, String)>, Vec<(f64, String)>)> {
    let text = std::fs::read_to_string(path).ok()?;
    let mut steps = Vec::new();
    let mut events = Vec::new();
    for line in text.lines() {
        let Ok(v) = serde_json::from_str::<Value>(line) else { continue };
        if let Some(e) = v.get("event").and_then(Value::as_str) {
            if e != "start" && e != "done" {
                events.push((v.get("step").and_then(Value::as_f64).unwrap_or(0.0), e.to_string()));
            }
            continue;
        }
        let (Some(step), Some(loss)) = (v.get("step").and_then(Value::as_f64), v.get("loss").and_then(Value::as_f64)) else { continue };
        steps.push((step, loss, v.get("psnr").and_then(Value::as_f64).unwrap_or(f64::NAN), v.get("stage").and_then(Value::as_str).unwrap_or("").to_string()));
    }
    Some((steps, events))
}

pub(super) fn training(src: &Sources) -> Option<String> {
    let train = src.artifact("train")?;
    let (steps, events) = read_log(&train.join("train_log.jsonl")).unwrap_or_default();
    // The lens's own run (when `kernel.lens_fit` ran one) lives in the stage's scratch area.
    let fit = src.ws.pointer("train").map(|p| src.ws.scratch_dir("train", &p.key).join("lens-fit").join("train_log.jsonl")).and_then(|p| read_log(&p)).map(|l| l.0).unwrap_or_default();
    let offset = fit.last().map_or(0.0, |s| s.0);
    let mut markers: Vec<Marker> = Vec::new();
    if !fit.is_empty() {
        markers.push(Marker { x: offset, label: "fields".into() });
    }
    for w in steps.windows(2) {
        if w[0].3 != w[1].3 {
            markers.push(Marker { x: w[1].0 + offset, label: w[1].3.clone() });
        }
    }
    for (s, e) in &events {
        markers.push(Marker { x: s + offset, label: e.clone() });
    }
    let series = |col: usize, color_fit: &'static str, color: &'static str| {
        let pick = |r: &(f64, f64, f64, String)| if col == 1 { r.1 } else { r.2 };
        let mut v = Vec::new();
        if !fit.is_empty() {
            v.push(Series::line("lens fit", color_fit, fit.iter().map(|r| (r.0, pick(r))).collect()));
        }
        v.push(Series::line("fields", color, steps.iter().map(|r| (r.0 + offset, pick(r))).collect()));
        v
    };
    let mut body = String::new();
    if !steps.is_empty() {
        let loss = LineChart { title: "Training loss", x_label: "step", y_label: "loss (log)", log_y: true, series: series(1, "#999", "#c0392b"), markers: markers.iter().map(|m| Marker { x: m.x, label: m.label.clone() }).collect() };
        let psnr = LineChart { title: "Training PSNR (blurred input, sampled rays)", x_label: "step", y_label: "PSNR dB", log_y: false, series: series(2, "#999", "#2471a3"), markers };
        let _ = write!(body, r#"<div class="plots">{}{}</div>"#, loss.to_svg(), psnr.to_svg());
    }
    if let Some(s) = read_json(&train.join("summary.json")).and_then(|s| s.as_object().cloned()) {
        let keep = ["iterations", "steps_run", "resumed_from", "seconds", "seconds_per_step", "lens_fit_seconds", "final_loss", "final_psnr", "nonfinite_events", "peak_rss_mib", "frames", "device"];
        let rows: Vec<Vec<String>> = keep.iter().filter_map(|k| s.get(*k).map(|v| vec![escape(k), json_view(v, 0)])).collect();
        body.push_str(&table(&["training", ""], &rows));
    }
    if let Some(cfg) = read_json(&train.join("model/model.json")).and_then(|m| m.get("config").cloned()) {
        let pick = ["preset", "representation", "iterations", "rays", "samples", "lr", "ablation"];
        let line: Vec<String> = pick.iter().filter_map(|k| cfg.get(*k).map(|v| format!("{k} <b>{}</b>", json_view(v, 0)))).collect();
        let _ = write!(body, "<p>Model: {}.</p>", line.join(" · "));
    }
    (!body.is_empty()).then_some(body)
}

pub(super) fn lens(src: &Sources) -> Option<String> {
    let train = src.artifact("train")?;
    let summary = read_json(&train.join("summary.json"));
    let learned = summary.as_ref().and_then(|s| s.get("lens").cloned()).filter(|l| !l.is_null());
    let estimated = summary.as_ref().is_some_and(|s| s["lens_source"] == "analyze");
    let (lens, how) = match learned {
        Some(l) => (l, "fitted"),
        None => {
            let held = read_json(&train.join("model/model.json"))?.pointer("/config/kernel/lens").cloned().filter(|l| !l.is_null())?;
            (held, if estimated { "measured from the frames' blur against their depth (the analyze stage) and held" } else { "given (held fixed)" })
        }
    };
    let coc = lens.get("coc_px").and_then(Value::as_f64)?;
    let focus: Vec<f64> = lens.get("focus").and_then(Value::as_array).map(|a| a.iter().filter_map(Value::as_f64).collect()).unwrap_or_default();
    let mut body = format!("<p>Thin lens, {how}: circle-of-confusion scale <b>{}</b> px (in the training frames' pixels); the focus is the disparity in focus, near/z ∈ (0, 1), per frame.</p>", number(coc));
    if focus.len() > 1 {
        let chart = LineChart {
            title: "Focus per frame",
            x_label: "frame",
            y_label: "focus disparity",
            log_y: false,
            series: vec![Series::line("focus", "#8e44ad", focus.iter().enumerate().map(|(i, f)| (i as f64, *f)).collect())],
            markers: vec![],
        };
        let _ = write!(body, r#"<div class="plots">{}</div>"#, chart.to_svg());
    } else if let Some(f) = focus.first() {
        let _ = write!(body, "<p>Focus: {} (one for every frame).</p>", number(*f));
    }
    Some(body)
}
