//! `d2rf bench suite --stages analyze`: the analyze stage's measurements and decisions on the
//! suite, against what each scene is. The stage's inputs are made from the scene's ground truth
//! (frames, forward flow, masks, cameras with the depth range as bounds), so the bench judges the
//! measurements and the decisions, not the upstream stages: the blur estimate against the true
//! circle of confusion on the same tiles, the blur decision against sharp/defocused, the dynamic
//! decision against whether anything moves, the focus-pull flag against the scene's focus sweep.

use std::path::{Path, PathBuf};

use d2rf_pipeline::StageError;
use ndarray::Array2;
use serde_json::{json, Value};

use d2rf_stages::analyze::measure::gray;
use d2rf_stages::analyze::{self, blur, AnalyzeParams};
use crate::synth::{BenchScene, Motion};

fn read_json(path: &Path) -> Result<Value, StageError> {
    let text = std::fs::read_to_string(path).map_err(|e| StageError::io(format!("reading {}", path.display()), e))?;
    serde_json::from_str(&text).map_err(|e| StageError::input(path, format!("not JSON: {e}")))
}

/// The blur estimate (the 90th percentile of the tiles' CoC, as the stage measures it) and the
/// truth on the same tiles (each tile's median of aperture · focal · |1/z − 1/z_f| from the
/// scene's depth and focus distance), over every frame of a synth scene.
pub fn estimate_and_truth(scene: &Path) -> Result<(f64, f64), StageError> {
    let sc = read_json(&scene.join("scene.json"))?;
    let num = |k: &str| sc[k].as_f64().ok_or_else(|| StageError::input(scene.join("scene.json"), format!("no {k}")));
    let (aperture, focal) = (num("aperture")?, num("focal_px")?);
    let focus: Vec<f64> = sc["focus_distance"].as_array().map(|a| a.iter().filter_map(Value::as_f64).collect()).unwrap_or_default();
    let (mut est, mut truth) = (Vec::new(), Vec::new());
    for (i, zf) in focus.iter().enumerate() {
        let tiles = blur::tile_coc(&gray(&scene.join(format!("frames/{i:06}.png")))?);
        let path = scene.join(format!("gt/depth/{i:06}.npy"));
        let depth: Array2<f32> = ndarray_npy::read_npy(&path).map_err(|e| StageError::input(&path, format!("unreadable .npy: {e}")))?;
        let tiles_x = depth.dim().1 / blur::TILE;
        for (j, t) in tiles.iter().enumerate() {
            let Some(c) = t else { continue };
            let (y0, x0) = ((j / tiles_x) * blur::TILE, (j % tiles_x) * blur::TILE);
            let tile = depth.slice(ndarray::s![y0..y0 + blur::TILE, x0..x0 + blur::TILE]);
            let mut coc: Vec<f64> = tile.iter().map(|&z| aperture * focal * (1.0 / z as f64 - 1.0 / zf).abs()).collect();
            est.push(*c);
            truth.push(blur::quantile(&mut coc, 0.5));
        }
    }
    Ok((blur::quantile(&mut est, 0.9), blur::quantile(&mut truth, 0.9)))
}

/// Writes the analyze stage's inputs for a synth scene into `out/{frames,flow,sfm,masks,depth}`
/// from its ground truth: the frames, the cameras with the depth range as bounds, and the true
/// depth, flow and masks of [`crate::gt_priors`]; returns those folders.
pub fn ground_truth_inputs(scene: &Path, out: &Path) -> Result<[PathBuf; 5], StageError> {
    let (frames, sfm) = (out.join("frames"), out.join("sfm"));
    let io = |what: String| move |e: std::io::Error| StageError::io(what, e);
    for d in [frames.join("frames"), sfm.clone()] {
        std::fs::create_dir_all(&d).map_err(io(format!("creating {}", d.display())))?;
    }
    let mut tf = read_json(&scene.join("transforms.json"))?;
    let sc = read_json(&scene.join("scene.json"))?;
    let n = tf["frames"].as_array().map_or(0, Vec::len);
    let mut records = Vec::new();
    for (i, f) in tf["frames"].as_array_mut().into_iter().flatten().enumerate() {
        let name = format!("{i:06}");
        let from = scene.join(format!("frames/{name}.png"));
        std::fs::copy(&from, frames.join(format!("frames/{name}.png"))).map_err(io(format!("copying {}", from.display())))?;
        f["bounds"] = sc["depth_range"].clone();
        let t = i as f64 / (n.max(2) - 1) as f64;
        records.push(json!({"file": format!("frames/{name}.png"), "source_index": i, "timestamp": t, "time": t}));
    }
    let (w, h) = (sc["intrinsics"]["width"].clone(), sc["intrinsics"]["height"].clone());
    let write = |path: PathBuf, v: Value| std::fs::write(&path, v.to_string()).map_err(io(format!("writing {}", path.display())));
    write(frames.join("frames.json"), json!({"width": w, "height": h, "frames": records}))?;
    write(sfm.join("transforms.json"), tf)?;
    let [depth, flow, masks] = crate::gt_priors::write(scene, &frames, out)?;
    Ok([frames, flow, sfm, masks, depth])
}

/// One row per scene: the measurements and decisions beside the truth.
pub fn rows(scenes: &[BenchScene], dirs: &[PathBuf], params: &AnalyzeParams, work: &Path) -> Result<Vec<Value>, StageError> {
    let mut rows = Vec::new();
    for (sc, dir) in scenes.iter().zip(dirs) {
        let t0 = std::time::Instant::now();
        let out = work.join("analyze").join(&sc.name);
        let _ = std::fs::remove_dir_all(&out);
        ground_truth_inputs(dir, &out)?;
        let m = analyze::measure(&analyze::Inputs::in_folder(&out), params)?;
        let seconds = t0.elapsed().as_secs_f64();
        let decided = analyze::decide(&m, params);
        let value = |name: &str| decided.iter().find(|d| d.name == name).map(|d| d.value.clone());
        let o = &sc.options;
        let sharp = o.sharp || o.blur_px <= 0.0;
        let (est, truth) = if sharp { (m.defocus.blur_px, 0.0) } else { estimate_and_truth(dir)? };
        let moving = o.motion != Motion::None && o.movers != Some(0);
        let pulled = !sharp && o.focus_sweep.is_none_or(|(a, b)| a != b);
        // The lens's c = aperture · focal / near with the inputs' near bound (the depth range's).
        let sj = read_json(&dir.join("scene.json"))?;
        let true_c = (!sharp).then(|| Some(sj["aperture"].as_f64()? * sj["focal_px"].as_f64()? / sj["depth_range"][0].as_f64()?)).flatten();
        let lens_c = m.lens.as_ref().map(|l| l.coc_px);
        rows.push(json!({
            "scene": sc.name, "half": sc.half, "stage": "analyze",
            "size": format!("{}x{}", o.width, o.height), "frames": o.frames,
            "true_coc_px": truth, "blur_px": est, "blur_err": (!sharp).then(|| est / truth - 1.0),
            "blur": value("blur"), "blur_expected": if sharp { "off" } else { "on" },
            "dynamic": value("dynamic"), "dynamic_expected": if moving { "on" } else { "off" },
            "focus_pull": m.focus_pull, "focus_pull_expected": pulled,
            "true_lens_c_px": true_c, "lens_c_px": lens_c, "lens_err": true_c.zip(lens_c).map(|(t, e)| e / t - 1.0),
            "moving_fraction": m.motion.moving_fraction, "s": seconds,
        }));
    }
    Ok(rows)
}

/// The markdown section: every scene, then per half the blur estimate's mean and worst relative
/// error on the defocused scenes and the decisions that went wrong (a wrong skip switches off
/// what a scene needs; a missed skip only costs time).
pub fn report(rows: &[&Value], header: &str) -> String {
    let mut md = format!(
        "### analyze: measurements and decisions against the truth\n\n{header} The analyze inputs are the scenes' ground truth (frames, flow, masks, depth, cameras with the depth range as bounds), so this judges the measurements and decisions alone; the lens's true c is aperture · focal / near.\n\n\
         | scene | half | size×frames | true CoC p90 px | estimate px | error | lens c px (truth) | estimate px | error | blur (truth) | dynamic (truth) | focus pull (truth) | s |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|\n"
    );
    let mark = |got: &Value, want: &Value| if got == want { format!("{}", got.as_str().map_or(got.to_string(), str::to_string)) } else { format!("**{}** ({})", got.as_str().map_or(got.to_string(), str::to_string), want.as_str().map_or(want.to_string(), str::to_string)) };
    for r in rows {
        md.push_str(&format!(
            "| {} | {} | {}×{} | {:.2} | {:.2} | {} | {} | {} | {} | {} | {} | {} | {:.2} |\n",
            r["scene"].as_str().unwrap_or(""),
            r["half"].as_str().unwrap_or(""),
            r["size"].as_str().unwrap_or(""),
            r["frames"],
            r["true_coc_px"].as_f64().unwrap_or(f64::NAN),
            r["blur_px"].as_f64().unwrap_or(f64::NAN),
            r["blur_err"].as_f64().map_or("—".into(), |e| format!("{:+.0} %", 100.0 * e)),
            r["true_lens_c_px"].as_f64().map_or("—".into(), |c| format!("{c:.2}")),
            r["lens_c_px"].as_f64().map_or("—".into(), |c| format!("{c:.2}")),
            r["lens_err"].as_f64().map_or("—".into(), |e| format!("{:+.0} %", 100.0 * e)),
            mark(&r["blur"], &r["blur_expected"]),
            mark(&r["dynamic"], &r["dynamic_expected"]),
            mark(&r["focus_pull"], &r["focus_pull_expected"]),
            r["s"].as_f64().unwrap_or(f64::NAN),
        ));
    }
    for half in ["tuning", "check"] {
        let hr: Vec<&&Value> = rows.iter().filter(|r| r["half"] == half).collect();
        if hr.is_empty() {
            continue;
        }
        let errs: Vec<(f64, &str)> = hr.iter().filter_map(|r| Some((r["blur_err"].as_f64()?, r["scene"].as_str().unwrap_or("")))).collect();
        let mean = errs.iter().map(|e| e.0.abs()).sum::<f64>() / errs.len().max(1) as f64;
        let worst = errs.iter().max_by(|a, b| a.0.abs().total_cmp(&b.0.abs()));
        let lens: Vec<(f64, &str)> = hr.iter().filter_map(|r| Some((r["lens_err"].as_f64()?, r["scene"].as_str().unwrap_or("")))).collect();
        let lens_mean = lens.iter().map(|e| e.0.abs()).sum::<f64>() / lens.len().max(1) as f64;
        let lens_worst = lens.iter().max_by(|a, b| a.0.abs().total_cmp(&b.0.abs()));
        let wrong = |key: &str, skip: &str| -> Vec<String> {
            hr.iter().filter(|r| r[key] != r[format!("{key}_expected")] && r[key] == skip).map(|r| r["scene"].as_str().unwrap_or("").to_string()).collect()
        };
        let list = |v: Vec<String>| if v.is_empty() { "none".to_string() } else { v.join(", ") };
        md.push_str(&format!(
            "\n**{half} half** ({} scenes): blur estimate |error| mean {:.0} % over {} defocused scenes, worst {}; lens c |error| mean {:.0} % over {} scenes, worst {}; wrong skips (needed, switched off): blur {}, dynamic {}; missed skips (not needed, kept): blur {}, dynamic {}\n",
            hr.len(),
            100.0 * mean,
            errs.len(),
            worst.map_or("—".into(), |w| format!("{} {:+.0} %", w.1, 100.0 * w.0)),
            100.0 * lens_mean,
            lens.len(),
            lens_worst.map_or("—".into(), |w| format!("{} {:+.0} %", w.1, 100.0 * w.0)),
            list(wrong("blur", "off")),
            list(wrong("dynamic", "off")),
            list(wrong("blur", "on")),
            list(wrong("dynamic", "on")),
        ));
    }
    md
}
