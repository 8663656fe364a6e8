//! `d2rf bench poses`: camera poses against ground truth on synthetic scenes.
//!
//! For each scene folder (the layout of `d2rf synth`: `frames/000000.png…`, optional
//! `frames.json`, ground-truth `transforms.json`), runs the [`Sfm`](crate::poses::Sfm) stage with the
//! given params and reports: fraction of frames registered, ATE (RMSE of the camera centres after a
//! Sim(3) Umeyama alignment) as a fraction of the ground-truth path length, rotation error after
//! alignment, focal error, time, which ladder rung succeeded — or the error.
#![allow(clippy::needless_range_loop)] // small fixed-size matrix code reads best with indices

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use d2rf_pipeline::{Progress, PythonEnv, Stage, StageContext, StageError};
use serde_json::{json, Value};

use crate::cameras::Cameras;
use crate::poses::Sfm;

/// A similarity transform `y = s·R·x + t`.
#[derive(Debug, Clone, Copy)]
pub struct Sim3 {
    pub s: f64,
    pub r: [[f64; 3]; 3],
    pub t: [f64; 3],
}

impl Sim3 {
    pub fn apply(&self, x: &[f64; 3]) -> [f64; 3] {
        let mut y = [0.0; 3];
        for i in 0..3 {
            y[i] = self.s * (0..3).map(|j| self.r[i][j] * x[j]).sum::<f64>() + self.t[i];
        }
        y
    }
}

/// Umeyama's least-squares similarity aligning `src` to `dst` (Horn's quaternion form: the rotation is
/// the top eigenvector of a symmetric 4×4 matrix, found by Jacobi iterations). None for < 3 points or
/// a degenerate (all-equal) `src`.
pub fn umeyama(src: &[[f64; 3]], dst: &[[f64; 3]]) -> Option<Sim3> {
    let n = src.len();
    if n < 3 || dst.len() != n {
        return None;
    }
    let mean = |p: &[[f64; 3]]| {
        let mut m = [0.0; 3];
        for q in p {
            for k in 0..3 {
                m[k] += q[k] / n as f64;
            }
        }
        m
    };
    let (ms, md) = (mean(src), mean(dst));
    let mut sxy = [[0.0; 3]; 3]; // Σ (src_c)_a (dst_c)_b
    let mut var_s = 0.0;
    let mut var_d = 0.0;
    for (a, b) in src.iter().zip(dst) {
        let x = [a[0] - ms[0], a[1] - ms[1], a[2] - ms[2]];
        let y = [b[0] - md[0], b[1] - md[1], b[2] - md[2]];
        for i in 0..3 {
            for j in 0..3 {
                sxy[i][j] += x[i] * y[j];
            }
        }
        var_s += x.iter().map(|v| v * v).sum::<f64>();
        var_d += y.iter().map(|v| v * v).sum::<f64>();
    }
    if var_s <= 1e-300 {
        return None;
    }
    let s = &sxy;
    let (sxx, sxy_, sxz, syx, syy, syz, szx, szy, szz) = (s[0][0], s[0][1], s[0][2], s[1][0], s[1][1], s[1][2], s[2][0], s[2][1], s[2][2]);
    let mut nm = [
        [sxx + syy + szz, syz - szy, szx - sxz, sxy_ - syx],
        [syz - szy, sxx - syy - szz, sxy_ + syx, szx + sxz],
        [szx - sxz, sxy_ + syx, -sxx + syy - szz, syz + szy],
        [sxy_ - syx, szx + sxz, syz + szy, -sxx - syy + szz],
    ];
    let (vals, vecs) = jacobi4(&mut nm);
    let k = (0..4).max_by(|&a, &b| vals[a].total_cmp(&vals[b])).unwrap();
    let q = [vecs[0][k], vecs[1][k], vecs[2][k], vecs[3][k]];
    let (w, x, y, z) = (q[0], q[1], q[2], q[3]);
    let r = [
        [w * w + x * x - y * y - z * z, 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
        [2.0 * (x * y + w * z), w * w - x * x + y * y - z * z, 2.0 * (y * z - w * x)],
        [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), w * w - x * x - y * y + z * z],
    ];
    // Scale: Σ y·(R x) / Σ |x|².
    let mut num = 0.0;
    for (a, b) in src.iter().zip(dst) {
        let xc = [a[0] - ms[0], a[1] - ms[1], a[2] - ms[2]];
        let yc = [b[0] - md[0], b[1] - md[1], b[2] - md[2]];
        for i in 0..3 {
            num += yc[i] * (0..3).map(|j| r[i][j] * xc[j]).sum::<f64>();
        }
    }
    let _ = var_d;
    let scale = num / var_s;
    let rm = [0, 1, 2].map(|i| (0..3).map(|j| r[i][j] * ms[j]).sum::<f64>());
    let t = [md[0] - scale * rm[0], md[1] - scale * rm[1], md[2] - scale * rm[2]];
    Some(Sim3 { s: scale, r, t })
}

/// Eigen-decomposition of a symmetric 4×4 matrix (cyclic Jacobi). Returns (values, vectors as columns).
fn jacobi4(a: &mut [[f64; 4]; 4]) -> ([f64; 4], [[f64; 4]; 4]) {
    let mut v = [[0.0; 4]; 4];
    for (i, row) in v.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    for _sweep in 0..100 {
        let off: f64 = (0..4).flat_map(|i| (0..4).filter(move |&j| j != i).map(move |j| (i, j))).map(|(i, j)| a[i][j] * a[i][j]).sum();
        if off < 1e-30 {
            break;
        }
        for p in 0..4 {
            for q in p + 1..4 {
                if a[p][q].abs() < 1e-300 {
                    continue;
                }
                let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let t = if theta == 0.0 { 1.0 } else { t };
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for k in 0..4 {
                    let (akp, akq) = (a[k][p], a[k][q]);
                    a[k][p] = c * akp - s * akq;
                    a[k][q] = s * akp + c * akq;
                }
                for k in 0..4 {
                    let (apk, aqk) = (a[p][k], a[q][k]);
                    a[p][k] = c * apk - s * aqk;
                    a[q][k] = s * apk + c * aqk;
                }
                for row in v.iter_mut() {
                    let (vkp, vkq) = (row[p], row[q]);
                    row[p] = c * vkp - s * vkq;
                    row[q] = s * vkp + c * vkq;
                }
            }
        }
    }
    ([a[0][0], a[1][1], a[2][2], a[3][3]], v)
}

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
    let gt_by: BTreeMap<String, &crate::cameras::CameraFrame> = gt.frames.iter().map(|f| (name(&f.file_path), f)).collect();
    let pairs: Vec<_> = est.frames.iter().filter_map(|f| gt_by.get(&name(&f.file_path)).map(|g| (f, *g))).collect();
    let centre = |m: &[[f64; 4]; 4]| [m[0][3], m[1][3], m[2][3]];
    let src: Vec<[f64; 3]> = pairs.iter().map(|(e, _)| centre(&e.c2w)).collect();
    let dst: Vec<[f64; 3]> = pairs.iter().map(|(_, g)| centre(&g.c2w)).collect();
    let sim = umeyama(&src, &dst)?;
    let mut se = 0.0;
    for (s, d) in src.iter().zip(&dst) {
        let a = sim.apply(s);
        se += (0..3).map(|k| (a[k] - d[k]).powi(2)).sum::<f64>();
    }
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
    Some(PoseErrors { matched: pairs.len(), ate, ate_rel: ate / path.max(1e-12), rot_deg: rot / n, focal_rel: est.fx / fx_gt - 1.0, scale: sim.s })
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
        .map(|(i, f)| json!({"file": format!("frames/{f}"), "source_index": i, "timestamp": i as f64 / 30.0, "time": crate::cameras::default_time(i, n)}))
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
