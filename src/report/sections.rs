//! The report's sections, one function each; a function returns `None` when its data are not in
//! the workspace, so a section appears as soon as a stage produces what it shows.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use serde_json::Value;

use super::html::{escape, figure, json_view, number, table};
use super::svg::{self, CameraMark, LineChart, Marker, Series};
use super::{outcome_text, read_json, Sources, THUMB};

/// (id, heading, HTML body) of every section that has data, in reading order.
pub fn all(src: &Sources) -> Vec<(String, String, String)> {
    let makers: [(&str, &str, fn(&Sources) -> Option<String>); 10] = [
        ("renders", "Input frames and sharp renders", renders),
        ("videos", "Videos", videos),
        ("cameras", "Cameras and sparse points", cameras),
        ("priors", "Depth, flow and motion masks", priors),
        ("analysis", "Scene analysis: decisions", analysis),
        ("training", "Training", training),
        ("lens", "The lens found", lens),
        ("eval", "Evaluation", evaluation),
        ("plots", "Plots", plots),
        ("stages", "Stages: times and cache", stages),
    ];
    makers.iter().filter_map(|(id, heading, make)| make(src).map(|body| (id.to_string(), heading.to_string(), body))).collect()
}

/// The sorted file names (PNG) of a folder.
fn pngs(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir).map(|r| r.flatten().map(|e| e.file_name().to_string_lossy().into_owned()).filter(|n| n.ends_with(".png")).collect()).unwrap_or_default();
    v.sort();
    v
}

/// Up to `n` evenly spaced items, first and last included.
fn spread<T: Clone>(items: &[T], n: usize) -> Vec<T> {
    if items.len() <= n {
        return items.to_vec();
    }
    (0..n).map(|i| items[i * (items.len() - 1) / (n - 1).max(1)].clone()).collect()
}

fn renders(src: &Sources) -> Option<String> {
    let render = src.artifact("render")?;
    let frames = src.artifact("frames");
    let names = spread(&pngs(&render.join("renders")), 4);
    if names.is_empty() {
        return None;
    }
    let mut body = String::from("<p>The defocused input frame, the sharp render at its camera (the blur kernel off), the render's depth, and the static and dynamic fields' parts.</p>");
    for name in &names {
        body.push_str(r#"<div class="row">"#);
        let cells = [
            (frames.as_ref().map(|f| f.join("frames").join(name)), format!("input {name}")),
            (Some(render.join("renders").join(name)), "sharp render".to_string()),
            (Some(render.join("depth").join(name)), "depth".to_string()),
            (Some(render.join("static").join(name)), "static".to_string()),
            (Some(render.join("dynamic").join(name)), "dynamic".to_string()),
        ];
        for (path, caption) in cells {
            if let Some(f) = path.and_then(|p| figure(&p, &caption, THUMB)) {
                body.push_str(&f);
            }
        }
        body.push_str("</div>");
    }
    Some(body)
}

fn videos(src: &Sources) -> Option<String> {
    let render = src.artifact("render")?;
    let mut body = String::new();
    let mut links = Vec::new();
    for (file, frames, about) in [("spiral.mp4", "spiral_frames", "a spiral around the mean camera at a fixed time"), ("time_sweep.mp4", "time_sweep_frames", "the middle camera over the clip's time")] {
        let target = if render.join(file).exists() { Some(file) } else if render.join(frames).is_dir() { Some(frames) } else { None };
        let Some(target) = target else { continue };
        let href = crate::results::relative_to(&src.page_dir, &src.results_dir.join(target));
        links.push(format!(r#"<li><a href="{h}">{t}</a>: {about}</li>"#, h = escape(&href.display().to_string()), t = escape(target)));
        let stills = spread(&pngs(&render.join(frames)), 6);
        if !stills.is_empty() {
            let _ = write!(body, r#"<p>{}:</p><div class="row">"#, escape(file));
            for s in stills {
                if let Some(f) = figure(&render.join(frames).join(&s), &s, 200) {
                    body.push_str(&f);
                }
            }
            body.push_str("</div>");
        }
    }
    if links.is_empty() {
        return None;
    }
    Some(format!("<ul>{}</ul>{body}", links.concat()))
}

/// Sparse points of a PLY file (ASCII or binary little-endian; x y z and optional uchar colour).
pub(crate) fn read_ply(path: &Path) -> Option<Vec<([f64; 3], [u8; 3])>> {
    let bytes = std::fs::read(path).ok()?;
    let end = bytes.windows(11).position(|w| w == b"end_header\n")? + 11;
    let header = std::str::from_utf8(&bytes[..end]).ok()?;
    let mut format = "";
    let mut count = 0usize;
    let mut props: Vec<(String, String)> = Vec::new();
    let mut in_vertex = false;
    for line in header.lines() {
        let f: Vec<&str> = line.split_whitespace().collect();
        match f.as_slice() {
            ["format", fmt, ..] => format = fmt,
            ["element", name, n] => {
                in_vertex = *name == "vertex";
                if in_vertex {
                    count = n.parse().ok()?;
                }
            }
            ["property", ty, name] if in_vertex => props.push((ty.to_string(), name.to_string())),
            _ => {}
        }
    }
    let size = |ty: &str| match ty {
        "char" | "uchar" | "int8" | "uint8" => 1,
        "short" | "ushort" | "int16" | "uint16" => 2,
        "int" | "uint" | "float" | "int32" | "uint32" | "float32" => 4,
        _ => 8,
    };
    let idx = |n: &str| props.iter().position(|(_, p)| p == n);
    let (ix, iy, iz) = (idx("x")?, idx("y")?, idx("z")?);
    let (ir, ig, ib) = (idx("red"), idx("green"), idx("blue"));
    let mut out = Vec::with_capacity(count);
    if format == "ascii" {
        let text = std::str::from_utf8(&bytes[end..]).ok()?;
        for line in text.lines().take(count) {
            let v: Vec<f64> = line.split_whitespace().filter_map(|t| t.parse().ok()).collect();
            let c = |i: Option<usize>| i.and_then(|i| v.get(i)).map_or(160, |x| *x as u8);
            out.push(([*v.get(ix)?, *v.get(iy)?, *v.get(iz)?], [c(ir), c(ig), c(ib)]));
        }
    } else if format == "binary_little_endian" {
        let stride: usize = props.iter().map(|(t, _)| size(t)).sum();
        let offsets: Vec<usize> = props.iter().scan(0, |o, (t, _)| {
            let at = *o;
            *o += size(t);
            Some(at)
        }).collect();
        let value = |rec: &[u8], i: usize| -> f64 {
            let b = &rec[offsets[i]..offsets[i] + size(&props[i].0)];
            match props[i].0.as_str() {
                "float" | "float32" => f32::from_le_bytes(b.try_into().unwrap()) as f64,
                "double" | "float64" => f64::from_le_bytes(b.try_into().unwrap()),
                "uchar" | "uint8" => b[0] as f64,
                "char" | "int8" => b[0] as i8 as f64,
                "short" | "int16" => i16::from_le_bytes(b.try_into().unwrap()) as f64,
                "ushort" | "uint16" => u16::from_le_bytes(b.try_into().unwrap()) as f64,
                "int" | "int32" => i32::from_le_bytes(b.try_into().unwrap()) as f64,
                _ => u32::from_le_bytes(b[..4].try_into().unwrap()) as f64,
            }
        };
        for rec in bytes[end..].chunks_exact(stride).take(count) {
            let c = |i: Option<usize>| i.map_or(160, |i| value(rec, i) as u8);
            out.push(([value(rec, ix), value(rec, iy), value(rec, iz)], [c(ir), c(ig), c(ib)]));
        }
    } else {
        return None;
    }
    Some(out)
}

fn cameras(src: &Sources) -> Option<String> {
    let poses = src.artifact("poses").or_else(|| src.artifact("sfm"))?;
    let t = read_json(&poses.join("transforms.json"))?;
    let frames = t.get("frames")?.as_array()?;
    let mats: Vec<([f64; 3], [f64; 3], [f64; 3], f64)> = frames
        .iter()
        .filter_map(|f| {
            let m = f.get("transform_matrix")?.as_array()?;
            let row = |r: usize| -> Option<Vec<f64>> { m.get(r)?.as_array()?.iter().map(Value::as_f64).collect() };
            let (r0, r1, r2) = (row(0)?, row(1)?, row(2)?);
            let col = |c: usize| [r0[c], r1[c], r2[c]];
            // OpenGL axes: column 0 is the camera's right, column 2 its back (it looks down −z).
            let back = col(2);
            Some((col(3), col(0), [-back[0], -back[1], -back[2]], f.get("time").and_then(Value::as_f64).unwrap_or(0.0)))
        })
        .collect();
    if mats.is_empty() {
        return None;
    }
    // The plot's plane: the cameras' mean right and mean viewing direction (orthogonalised).
    let n = mats.len() as f64;
    let mean = |get: &dyn Fn(&([f64; 3], [f64; 3], [f64; 3], f64)) -> [f64; 3]| -> [f64; 3] {
        let s = mats.iter().map(get).fold([0.0; 3], |a, v| [a[0] + v[0], a[1] + v[1], a[2] + v[2]]);
        [s[0] / n, s[1] / n, s[2] / n]
    };
    let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let norm = |a: [f64; 3]| {
        let l = dot(a, a).sqrt().max(1e-12);
        [a[0] / l, a[1] / l, a[2] / l]
    };
    let centre = mean(&|m| m.0);
    let u = norm(mean(&|m| m.1));
    let f = mean(&|m| m.2);
    let v = norm([f[0] - dot(f, u) * u[0], f[1] - dot(f, u) * u[1], f[2] - dot(f, u) * u[2]]);
    let project = |p: [f64; 3]| {
        let d = [p[0] - centre[0], p[1] - centre[1], p[2] - centre[2]];
        (dot(d, u), dot(d, v))
    };
    let marks: Vec<CameraMark> = mats.iter().map(|m| CameraMark { at: project(m.0), dir: (dot(m.2, u), dot(m.2, v)), time: m.3 }).collect();
    let points = read_ply(&poses.join("points.ply")).unwrap_or_default();
    // At most 4000 points drawn, every k-th.
    let step = points.len().div_ceil(4000).max(1);
    let drawn: Vec<(f64, f64, [u8; 3])> = points.iter().step_by(step).map(|(p, c)| {
        let (x, y) = project(*p);
        (x, y, *c)
    }).collect();
    let mut body = String::new();
    let _ = write!(body, r#"<div class="plots">{}</div>"#, svg::top_down("Top-down view", &marks, &drawn));
    let summary = read_json(&poses.join("summary.json"));
    if let Some(s) = summary.as_ref().and_then(Value::as_object) {
        let keep = ["source", "registered", "frames", "registered_fraction", "mean_reprojection_error_px", "points", "focal_px", "camera_model", "masked"];
        let rows: Vec<Vec<String>> = keep.iter().filter_map(|k| s.get(*k).map(|v| vec![escape(k), json_view(v, 0)])).collect();
        body.push_str(&table(&["camera poses", ""], &rows));
    }
    let _ = write!(body, "<p>{} cameras, {} sparse points (<code>results/cameras/</code>).</p>", mats.len(), points.len());
    Some(body)
}

fn priors(src: &Sources) -> Option<String> {
    let depth = src.artifact("depth").map(|d| d.join("preview"));
    let flow = src.artifact("flow").map(|d| d.join("flow_preview"));
    let masks = src.artifact("masks").map(|d| d.join("preview"));
    let frames = src.artifact("frames").map(|d| d.join("frames"));
    let base = depth.iter().chain(masks.iter()).chain(frames.iter()).map(|d| pngs(d)).find(|v| !v.is_empty())?;
    let mut body = String::from("<p>The priors training uses: monocular depth (disparity), forward optical flow (colour wheel), and the motion masks (moving pixels).</p>");
    for name in spread(&base, 3) {
        let stem = name.trim_end_matches(".png");
        body.push_str(r#"<div class="row">"#);
        let cells = [
            (depth.as_ref().map(|d| d.join(&name)), format!("depth {stem}")),
            // The last frame has no next one: its backward flow instead.
            (flow.as_ref().map(|d| d.join(format!("{stem}_fwd.png"))).filter(|p| p.exists()), format!("flow {stem} → next")),
            (flow.as_ref().map(|d| d.join(format!("{stem}_bwd.png"))).filter(|_| flow.as_ref().is_some_and(|d| !d.join(format!("{stem}_fwd.png")).exists())), format!("flow {stem} → previous")),
            (masks.as_ref().map(|d| d.join(&name)), format!("motion mask {stem}")),
        ];
        for (p, c) in cells {
            if let Some(f) = p.and_then(|p| figure(&p, &c, THUMB)) {
                body.push_str(&f);
            }
        }
        body.push_str("</div>");
    }
    for (stage, title) in [("depth", "depth"), ("flow", "flow"), ("masks", "masks")] {
        if let Some(s) = src.json(stage, "summary.json").filter(Value::is_object) {
            let scalars: serde_json::Map<String, Value> = s.as_object().expect("object").iter().filter(|(_, v)| !v.is_object() && !v.is_array()).map(|(k, v)| (k.clone(), v.clone())).collect();
            if !scalars.is_empty() {
                let _ = write!(body, "<details><summary>{title} summary</summary>{}</details>", json_view(&Value::Object(scalars), 1));
            }
        }
    }
    Some(body)
}

fn analysis(src: &Sources) -> Option<String> {
    let d = src.json("analyze", "decisions.json")?;
    Some(format!("<p>What the analyze stage measured, what it decided for this clip, and why (<code>decisions.json</code>).</p>{}", json_view(&d, 0)))
}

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

fn training(src: &Sources) -> Option<String> {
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
            v.push(Series { name: "lens fit".into(), color: color_fit, points: fit.iter().map(|r| (r.0, pick(r))).collect() });
        }
        v.push(Series { name: "fields".into(), color, points: steps.iter().map(|r| (r.0 + offset, pick(r))).collect() });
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

fn lens(src: &Sources) -> Option<String> {
    let train = src.artifact("train")?;
    let learned = read_json(&train.join("summary.json")).and_then(|s| s.get("lens").cloned()).filter(|l| !l.is_null());
    let (lens, how) = match learned {
        Some(l) => (l, "fitted"),
        None => (read_json(&train.join("model/model.json"))?.pointer("/config/kernel/lens").cloned().filter(|l| !l.is_null())?, "given (held fixed)"),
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
            series: vec![Series { name: "focus".into(), color: "#8e44ad", points: focus.iter().enumerate().map(|(i, f)| (i as f64, *f)).collect() }],
            markers: vec![],
        };
        let _ = write!(body, r#"<div class="plots">{}</div>"#, chart.to_svg());
    } else if let Some(f) = focus.first() {
        let _ = write!(body, "<p>Focus: {} (one for every frame).</p>", number(*f));
    }
    Some(body)
}

/// Where `d2rf eval -w WS` leaves its scores.
pub fn eval_metrics_path(ws_root: &Path) -> PathBuf {
    ws_root.join("eval").join("metrics.json")
}

fn evaluation(src: &Sources) -> Option<String> {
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

fn plots(src: &Sources) -> Option<String> {
    let dir = src.ws.root.join("plots");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir).ok()?.flatten().map(|e| e.path()).filter(|p| p.extension().is_some_and(|x| x == "svg")).collect();
    files.sort();
    let mut body = String::new();
    for f in files {
        let Ok(bytes) = std::fs::read(&f) else { continue };
        // As an image, so a plot's own markup cannot touch the page.
        let _ = write!(body, r#"<figure><img src="data:image/svg+xml;base64,{}" alt="{n}"><figcaption>{n}</figcaption></figure>"#, super::html::base64(&bytes), n = escape(&f.file_name().unwrap_or_default().to_string_lossy()));
    }
    (!body.is_empty()).then_some(body)
}

fn stages(src: &Sources) -> Option<String> {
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
        let started = manifest.as_ref().and_then(|m| m.get("started")).and_then(Value::as_f64).map(unix_time).unwrap_or_default();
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

/// Seconds since the Unix epoch as `YYYY-MM-DD HH:MM:SS` (UTC).
fn unix_time(t: f64) -> String {
    let secs = t as i64;
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Civil from days (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!("{y:04}-{m:02}-{d:02} {:02}:{:02}:{:02}", rem / 3600, rem % 3600 / 60, rem % 60)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unix_times_read_as_utc_dates() {
        assert_eq!(unix_time(0.0), "1970-01-01 00:00:00");
        // `date -u -d @1700000000`: Tue Nov 14 22:13:20 UTC 2023.
        assert_eq!(unix_time(1_700_000_000.0), "2023-11-14 22:13:20");
    }

    #[test]
    fn spread_keeps_the_ends() {
        assert_eq!(spread(&[0, 1, 2, 3, 4, 5, 6, 7], 4), vec![0, 2, 4, 7]);
        assert_eq!(spread(&[0, 1], 4), vec![0, 1]);
    }

    #[test]
    fn binary_and_ascii_ply_read_alike() {
        let dir = tempfile::tempdir().unwrap();
        let ascii = dir.path().join("a.ply");
        std::fs::write(&ascii, "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n1 2 3 255 0 0\n-1 0.5 2 0 255 0\n").unwrap();
        let mut bin = b"ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n".to_vec();
        for (p, c) in [([1f32, 2.0, 3.0], [255u8, 0, 0]), ([-1.0, 0.5, 2.0], [0, 255, 0])] {
            for x in p {
                bin.extend(x.to_le_bytes());
            }
            bin.extend(c);
        }
        let binary = dir.path().join("b.ply");
        std::fs::write(&binary, bin).unwrap();
        let a = read_ply(&ascii).unwrap();
        assert_eq!(a, read_ply(&binary).unwrap());
        assert_eq!(a[1], ([-1.0, 0.5, 2.0], [0, 255, 0]));
    }
}
