//! `d2rf bench poses`: camera poses against ground truth on synthetic scenes.
//!
//! For each scene folder (the layout of `d2rf synth`: `frames/000000.png…`, optional
//! `frames.json`, ground-truth `transforms.json`), runs the [`Sfm`](d2rf_stages::sfm::Sfm) stage with the
//! given params and reports: fraction of frames registered, ATE (RMSE of the camera centres after a
//! Sim(3) Umeyama alignment) as a fraction of the ground-truth path length, rotation error after
//! alignment, focal error, time, which ladder rung succeeded — or the error.
#![allow(clippy::needless_range_loop)] // small fixed-size matrix code reads best with indices

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use d2rf_pipeline::{Progress, PythonEnv, Stage, StageContext, StageError};
use serde_json::{json, Value};

use glam::DVec3;

use d2rf_stages::common::cameras::Cameras;
use d2rf_stages::sfm::Sfm;

/// Pose accuracy of `est` against `gt`, over the frames both have (matched by file name).
#[derive(Debug, Clone, serde::Serialize)]
pub struct PoseErrors {
    pub matched: usize,
    /// RMSE of the aligned camera centres.
    pub ate: f64,
    /// `ate` / ground-truth path length.
    pub ate_rel: f64,
    /// Mean rotation error (degrees) of each camera relative to the first one (alignment-free).
    pub rot_deg: f64,
    /// fx_est / fx_gt − 1 (after rescaling to the same image size).
    pub focal_rel: f64,
    pub scale: f64,
}

/// Sim(3)-aligns the estimated camera centres to the ground truth and measures the error.
pub fn pose_errors(est: &Cameras, gt: &Cameras) -> Option<PoseErrors> {
    let name = |p: &str| Path::new(p).file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    let gt_by: BTreeMap<String, &d2rf_stages::common::cameras::CameraFrame> = gt.frames.iter().map(|f| (name(&f.file_path), f)).collect();
    let pairs: Vec<_> = est.frames.iter().filter_map(|f| gt_by.get(&name(&f.file_path)).map(|g| (f, *g))).collect();
    let centre = |m: &[[f64; 4]; 4]| [m[0][3], m[1][3], m[2][3]];
    let src: Vec<DVec3> = pairs.iter().map(|(e, _)| DVec3::from_array(centre(&e.c2w))).collect();
    let dst: Vec<DVec3> = pairs.iter().map(|(_, g)| DVec3::from_array(centre(&g.c2w))).collect();
    let sim = crate::eval::umeyama_sim3(&src, &dst).ok()?;
    let se: f64 = src.iter().zip(&dst).map(|(s, d)| (sim.apply(*s) - *d).length_squared()).sum();
    // Rotation error without alignment (camera centres of a lateral path leave the roll about the
    // path ambiguous): the angle of (R_gt0ᵀ R_gti)ᵀ (R_est0ᵀ R_esti), mean over frames.
    let rel = |a: &[[f64; 4]; 4], b: &[[f64; 4]; 4]| -> [[f64; 3]; 3] { [0, 1, 2].map(|i| [0, 1, 2].map(|j| (0..3).map(|k| a[k][i] * b[k][j]).sum::<f64>())) };
    let (e0, g0) = (&pairs[0].0.c2w, &pairs[0].1.c2w);
    let mut rot = 0.0;
    for (e, g) in &pairs {
        let (re, rg) = (rel(e0, &e.c2w), rel(g0, &g.c2w));
        let tr: f64 = (0..3).flat_map(|i| (0..3).map(move |j| (i, j))).map(|(i, j)| rg[i][j] * re[i][j]).sum();
        rot += ((tr - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees();
    }
    let n = pairs.len() as f64;
    let ate = (se / n).sqrt();
    let path = gt.path_length();
    let fx_gt = gt.fx * est.width as f64 / gt.width as f64;
    Some(PoseErrors { matched: pairs.len(), ate, ate_rel: ate / path.max(1e-12), rot_deg: rot / n, focal_rel: est.fx / fx_gt - 1.0, scale: sim.scale })
}

/// Runs the sfm stage on each scene and scores it. `params` overrides the stage's defaults (a JSON
/// object); `work_dir` receives one artifact folder per scene. Returns the JSON report and a table.
pub fn bench_poses(scene_dirs: &[PathBuf], env: &PythonEnv, params: &Value, work_dir: &Path, progress: &Progress) -> Result<(Value, String), StageError> {
    let mut rows = Vec::new();
    let mut table = String::from("scene                      frames  size       registered  ATE/path  rot°    focal err  attempt           time s\n");
    for (si, scene) in scene_dirs.iter().enumerate() {
        let out = work_dir.join(format!("{si:02}-{}", scene.file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default()));
        let res = bench_one(scene, env, params, &out, progress);
        let label = scene.display().to_string();
        let label = if label.len() > 26 { format!("…{}", &label[label.len() - 25..]) } else { label };
        match res {
            Ok(row) => {
                table.push_str(&format!(
                    "{:<26} {:>6}  {:<9} {:>10.1}% {:>8.3}% {:>6.2} {:>+9.1}%  {:<16} {:>7.1}\n",
                    label,
                    row["frames"],
                    format!("{}x{}", row["width"], row["height"]),
                    row["registered_fraction"].as_f64().unwrap_or(0.0) * 100.0,
                    row["ate_rel"].as_f64().unwrap_or(f64::NAN) * 100.0,
                    row["rot_deg"].as_f64().unwrap_or(f64::NAN),
                    row["focal_rel"].as_f64().unwrap_or(f64::NAN) * 100.0,
                    row["attempt"].as_str().unwrap_or("-"),
                    row["time_s"].as_f64().unwrap_or(0.0)
                ));
                rows.push(row);
            }
            Err(e) => {
                let msg = e.to_string();
                table.push_str(&format!("{label:<26} FAILED: {}\n", msg.chars().take(300).collect::<String>()));
                rows.push(json!({"scene": scene, "error": msg}));
            }
        }
    }
    Ok((json!({"bench": "poses", "params": params, "scenes": rows}), table))
}

/// Makes a `frames.json` for a scene folder that has only `frames/*.png` (times evenly spaced).
fn frames_input(scene: &Path, work: &Path) -> Result<PathBuf, StageError> {
    if scene.join("frames.json").exists() {
        return Ok(scene.to_path_buf());
    }
    let dir = scene.join("frames");
    let mut names: Vec<String> = std::fs::read_dir(&dir)
        .map_err(|e| StageError::io(format!("reading {}", dir.display()), e))?
        .filter_map(|e| e.ok().map(|e| e.file_name().to_string_lossy().into_owned()))
        .filter(|n| n.ends_with(".png") || n.ends_with(".jpg"))
        .collect();
    names.sort();
    let first = names.first().ok_or_else(|| StageError::input(&dir, "no frames"))?;
    let (w, h) = image::image_dimensions(dir.join(first)).map_err(|e| StageError::input(dir.join(first), e))?;
    let n = names.len();
    let frames: Vec<Value> = names
        .iter()
        .enumerate()
        .map(|(i, f)| json!({"file": format!("frames/{f}"), "source_index": i, "timestamp": i as f64 / 30.0, "time": d2rf_stages::common::cameras::default_time(i, n)}))
        .collect();
    let fdir = work.join("frames-input");
    std::fs::create_dir_all(&fdir).map_err(|e| StageError::io("creating the frames input", e))?;
    let copy = fdir.join("frames");
    std::fs::create_dir_all(&copy).map_err(|e| StageError::io("creating the frames input", e))?;
    for n in &names {
        std::fs::copy(dir.join(n), copy.join(n)).map_err(|e| StageError::io(format!("copying {n}"), e))?;
    }
    std::fs::write(fdir.join("frames.json"), json!({"width": w, "height": h, "frames": frames}).to_string())
        .map_err(|e| StageError::io("writing frames.json", e))?;
    Ok(fdir)
}

/// Runs the sfm stage on one scene folder into `out` and scores it against `scene/transforms.json`.
pub fn bench_one(scene: &Path, env: &PythonEnv, params: &Value, out: &Path, progress: &Progress) -> Result<Value, StageError> {
    let _ = std::fs::remove_dir_all(out);
    let art = out.join("sfm");
    let scratch = out.join("scratch");
    for d in [&art, &scratch] {
        std::fs::create_dir_all(d).map_err(|e| StageError::io(format!("creating {}", d.display()), e))?;
    }
    let frames_dir = frames_input(scene, out)?;
    let mut p = Sfm.default_params();
    if let (Some(o), Some(over)) = (p.as_object_mut(), params.as_object()) {
        for (k, v) in over {
            o.insert(k.clone(), v.clone());
        }
    }
    let inputs: BTreeMap<String, PathBuf> = [("frames".to_string(), frames_dir)].into();
    let files = BTreeMap::new();
    let ctx = StageContext {
        stage: "sfm",
        out_dir: &art,
        scratch_dir: &scratch,
        params: &p,
        inputs: &inputs,
        files: &files,
        progress,
        python: Some(env),
        log_file: None,
    };
    let t0 = std::time::Instant::now();
    Sfm.run(&ctx)?;
    let secs = t0.elapsed().as_secs_f64();
    let est = Cameras::read_transforms(&art.join("transforms.json"))?;
    let summary: Value = serde_json::from_str(&std::fs::read_to_string(art.join("summary.json")).unwrap_or_default()).unwrap_or(Value::Null);
    let mut row = json!({
        "scene": scene, "artifact": art, "width": est.width, "height": est.height,
        "frames": summary["frames"], "registered": summary["registered"],
        "registered_fraction": summary["registered_fraction"],
        "reproj_error_px": summary["mean_reprojection_error_px"],
        "attempt": summary["chosen_attempt"], "attempts": summary["attempts"].as_array().map(|a| a.len()),
        "time_s": secs,
    });
    let gt_path = scene.join("transforms.json");
    if gt_path.exists() {
        let gt = Cameras::read_transforms(&gt_path)?;
        if let Some(e) = pose_errors(&est, &gt) {
            row["ate"] = json!(e.ate);
            row["ate_rel"] = json!(e.ate_rel);
            row["rot_deg"] = json!(e.rot_deg);
            row["focal_rel"] = json!(e.focal_rel);
        }
    }
    Ok(row)
}
