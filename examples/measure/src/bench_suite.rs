//! `d2rf bench suite`: the prior stages (flow, depth, masks, poses) and analyze over the benchmark suite
//! (`examples/bench/suite.json`), each stage's own worker with the stage's resolved default params
//! scored against the scene's ground truth, beside the plain library baseline computed in the same
//! run on the same frames: OpenCV DIS medium and DeepFlow for flow, per-pixel triangulation of DIS
//! medium flow densified by the depth stage's fill for depth, a RANSAC homography's flow residual
//! for masks, pycolmap's defaults (sequential matching, incremental mapping) for poses; analyze
//! against each scene's truth ([`crate::bench_analyze`]). The report gives every scene, and per half
//! the mean and the worst scene.

use std::path::{Path, PathBuf};

use d2rf_pipeline::{Progress, PythonEnv, StageError};
use serde_json::{json, Value};

use crate::synth::{self, BenchScene, BenchSuite, SuiteHalf};

/// The stages `bench suite` measures.
pub const STAGES: [&str; 6] = ["flow", "depth", "masks", "poses", "analyze", "model"];

/// Where each suite scene is generated: `dir/scenes/<name>`, regenerated only when its options or
/// the generator's version changed (the PNG frames and ground truth are all the benches read; no
/// video is encoded).
pub fn prepare_scenes(scenes: &[BenchScene], dir: &Path, progress: &Progress) -> Result<Vec<PathBuf>, synth::SynthError> {
    let mut out = Vec::new();
    for (k, sc) in scenes.iter().enumerate() {
        let path = dir.join("scenes").join(&sc.name);
        let opts = synth::SynthOptions { video: false, ..sc.options.clone() };
        let recorded = std::fs::read_to_string(path.join("scene.json"))
            .ok()
            .and_then(|t| serde_json::from_str::<Value>(&t).ok())
            .map(|v| (v["version"].as_u64(), v["options"].clone()));
        if recorded != Some((Some(synth::SYNTH_VERSION.into()), serde_json::to_value(&opts).unwrap_or_default())) {
            progress.set_message(format!("synth {}", sc.name));
            synth::generate(&opts, &path, &|_, _| {})?;
        }
        progress.set_length(scenes.len() as u64);
        progress.set_position(k as u64 + 1);
        out.push(path);
    }
    Ok(out)
}

/// The suite's scenes of `half` (all when None), or the named ones.
pub fn select(suite: &BenchSuite, half: Option<SuiteHalf>, names: &[String]) -> Result<Vec<BenchScene>, String> {
    for n in names {
        if !suite.scenes.iter().any(|s| &s.name == n) {
            let valid: Vec<&str> = suite.scenes.iter().map(|s| s.name.as_str()).collect();
            return Err(format!("no scene '{n}' in the suite; scenes: {}", valid.join(", ")));
        }
    }
    Ok(suite
        .scenes
        .iter()
        .filter(|s| half.is_none_or(|h| s.half == h))
        .filter(|s| names.is_empty() || names.contains(&s.name))
        .cloned()
        .collect())
}

/// Runs the suite bench: one row per (scene, stage). `params` holds the resolved params of the
/// flow, depth, masks, sfm and analyze stages.
pub fn run(
    env: &PythonEnv,
    scenes: &[BenchScene],
    dirs: &[PathBuf],
    stages: &[String],
    params: &Value,
    out_dir: &Path,
    progress: &Progress,
) -> Result<Vec<Value>, StageError> {
    std::fs::create_dir_all(out_dir).map_err(|e| StageError::io(format!("creating {}", out_dir.display()), e))?;
    let list: Vec<Value> = scenes
        .iter()
        .zip(dirs)
        .map(|(s, d)| json!({"name": s.name, "dir": d, "half": s.half}))
        .collect();
    let request = json!({
        "params": {"what": "suite", "scenes": list, "stages": stages,
                   "flow": params["flow"], "depth": params["depth"], "masks": params["masks"],
                   "dis_defaults": crate::bench_priors::dis_defaults()},
        "inputs": {}, "files": {}, "out_dir": out_dir,
    });
    let log = out_dir.join("bench_suite.log");
    let mut rows = Vec::new();
    if stages.iter().any(|s| matches!(s.as_str(), "flow" | "depth" | "masks")) {
        let r = env.run_worker("bench_priors", &request, progress, Some(&log)).map_err(StageError::Worker)?;
        rows.extend(r["rows"].as_array().cloned().unwrap_or_default());
    }
    if stages.iter().any(|s| s == "poses") {
        rows.extend(poses_rows(env, scenes, dirs, &params["sfm"], &list, out_dir, progress)?);
    }
    if stages.iter().any(|s| s == "analyze") {
        progress.set_message("analyze");
        let p: d2rf_stages::analyze::AnalyzeParams = serde_json::from_value(params["analyze"].clone()).map_err(|e| StageError::Params(format!("analyze: {e}")))?;
        rows.extend(crate::bench_analyze::rows(scenes, dirs, &p, out_dir)?);
    }
    Ok(rows)
}

/// The sfm stage (its whole ladder) on every scene, and pycolmap's defaults on the same frames:
/// ATE as a percentage of the true path, with the registered fraction where not every frame is.
fn poses_rows(
    env: &PythonEnv,
    scenes: &[BenchScene],
    dirs: &[PathBuf],
    sfm: &Value,
    list: &[Value],
    out_dir: &Path,
    progress: &Progress,
) -> Result<Vec<Value>, StageError> {
    let request = json!({"params": {"what": "poses_baseline", "scenes": list, "dis_defaults": crate::bench_priors::dis_defaults()}, "inputs": {}, "files": {}, "out_dir": out_dir});
    let base = env.run_worker("bench_priors", &request, progress, Some(&out_dir.join("bench_suite.log"))).map_err(StageError::Worker)?;
    let base = base["rows"].as_array().cloned().unwrap_or_default();
    let mut rows = Vec::new();
    for ((sc, dir), b) in scenes.iter().zip(dirs).zip(&base) {
        progress.set_message(format!("poses {}", sc.name));
        let work = out_dir.join("work").join(&sc.name).join("sfm");
        let ours = match crate::bench_poses::bench_one(dir, env, sfm, &work, progress) {
            Ok(r) => r,
            Err(e) => json!({"error": e.to_string(), "registered_fraction": 0.0, "time_s": null}),
        };
        let pct = |v: &Value| v.as_f64().map(|x| x * 100.0);
        rows.push(json!({
            "scene": sc.name, "half": sc.half, "stage": "poses", "metric": "ATE % of path",
            "size": format!("{}x{}", sc.options.width, sc.options.height), "frames": sc.options.frames,
            "ours": pct(&ours["ate_rel"]), "ours_s": ours["time_s"],
            "ours_registered": ours["registered_fraction"], "ours_focal_rel": ours["focal_rel"], "ours_error": ours["error"],
            "baselines": {"pycolmap defaults": {"value": pct(&b["ate_rel"]), "s": b["s"],
                          "registered": b["registered_fraction"], "focal_rel": b["focal_rel"]}},
        }));
    }
    Ok(rows)
}

fn higher_is_better(stage: &str) -> bool {
    stage == "masks"
}

fn fmt(v: &Value, digits: usize) -> String {
    v.as_f64().map(|x| format!("{x:.digits$}")).unwrap_or_else(|| "—".into())
}

/// A value, with the registered fraction after it where not every frame was registered, and the
/// focal's error where there is one (poses).
fn cell(v: &Value, registered: &Value, focal_rel: &Value, digits: usize) -> String {
    let mut s = fmt(v, digits);
    if let Some(r) = registered.as_f64().filter(|r| *r < 1.0) {
        s.push_str(&format!(" ({:.0} % reg.)", r * 100.0));
    }
    if let (Some(f), true) = (focal_rel.as_f64(), v.is_number()) {
        s.push_str(&format!(", f {:+.0} %", f * 100.0));
    }
    s
}

/// The markdown report, one section per stage measured: a table of every scene, and per half the
/// mean of d2rf and of each baseline, the worst scene, and the scenes where d2rf is more than 10 %
/// worse than a baseline. `header` opens every section.
pub fn report(rows: &[Value], header: &str) -> Vec<(&'static str, String)> {
    let mut sections = Vec::new();
    for stage in STAGES {
        let rs: Vec<&Value> = rows.iter().filter(|r| r["stage"] == stage).collect();
        let Some(first) = rs.first() else { continue };
        if stage == "analyze" {
            sections.push((stage, crate::bench_analyze::report(&rs, header)));
            continue;
        }
        let mut md = String::new();
        let names: Vec<String> = first["baselines"].as_object().map(|o| o.keys().cloned().collect()).unwrap_or_default();
        let metric = first["metric"].as_str().unwrap_or("");
        let better = if higher_is_better(stage) { "higher is better" } else { "lower is better" };
        let digits = match stage {
            "flow" | "poses" => 3,
            _ => 4,
        };
        md.push_str(&format!(
            "### {stage}: {metric} ({better})\n\n{header} The d2rf column is the stage's own worker with its resolved params (a flow cell names the method where the stage's probe took DeepFlow for the clip); the baselines are computed in the same run on the same frames; s = seconds per flow field, per frame, or per scene (poses).\n\n| scene | half | size×frames | d2rf | s |"
        ));
        for n in &names {
            md.push_str(&format!(" {n} | s |"));
        }
        md.push_str(" d2rf / best baseline |\n|---|---|---|---|---|");
        md.push_str(&"---|---|".repeat(names.len()));
        md.push_str("---|\n");
        for r in &rs {
            md.push_str(&format!(
                "| {} | {} | {}×{} | {} | {} |",
                r["scene"].as_str().unwrap_or(""),
                r["half"].as_str().unwrap_or(""),
                r["size"].as_str().unwrap_or(""),
                r["frames"],
                still_cell(r, &r["moving_fraction"]).unwrap_or_else(|| cell(&r["ours"], &r["ours_registered"], &r["ours_focal_rel"], digits))
                    + &method_note(r),
                fmt(&r["ours_s"], 4)
            ));
            for n in &names {
                let b = &r["baselines"][n];
                let value = still_cell(r, &b["moving_fraction"]).unwrap_or_else(|| cell(&b["value"], &b["registered"], &b["focal_rel"], digits));
                md.push_str(&format!(" {value} | {} |", fmt(&b["s"], 4)));
            }
            md.push_str(&format!(" {} |\n", ratio_to_best(stage, r, &names).map(|x| format!("{x:.2}")).unwrap_or("—".into())));
        }
        for half in ["tuning", "check"] {
            let hr: Vec<&&Value> = rs.iter().filter(|r| r["half"] == half && r["ours"].is_number()).collect();
            if hr.is_empty() {
                continue;
            }
            let mean = |rows: &[&&Value], f: &dyn Fn(&Value) -> Option<f64>| {
                let v: Vec<f64> = rows.iter().filter_map(|r| f(r)).collect();
                if v.is_empty() { f64::NAN } else { v.iter().sum::<f64>() / v.len() as f64 }
            };
            let worst = hr
                .iter()
                .max_by(|a, b| {
                    let (x, y) = (a["ours"].as_f64().unwrap_or(0.0), b["ours"].as_f64().unwrap_or(0.0));
                    if higher_is_better(stage) { y.total_cmp(&x) } else { x.total_cmp(&y) }
                })
                .map(|r| format!("{} {}", r["scene"].as_str().unwrap_or(""), fmt(&r["ours"], digits)))
                .unwrap_or_default();
            md.push_str(&format!("\n**{half} half** ({} scenes): d2rf mean {:.digits$}", hr.len(), mean(&hr, &|r| r["ours"].as_f64())));
            for n in &names {
                let has = hr.iter().filter(|r| r["baselines"][n]["value"].is_number()).count();
                let of = if has < hr.len() { format!(" (on {has} of them)") } else { String::new() };
                md.push_str(&format!(", {n} {:.digits$}{of}", mean(&hr, &|r| r["baselines"][n]["value"].as_f64())));
            }
            // Means over different scenes do not compare: also the mean where every method has a result.
            let common: Vec<&&Value> = hr.iter().copied().filter(|r| names.iter().all(|n| r["baselines"][n]["value"].is_number())).collect();
            if common.len() < hr.len() {
                md.push_str(&format!("; on the {} scenes every method has a result: d2rf {:.digits$}", common.len(), mean(&common, &|r| r["ours"].as_f64())));
                for n in &names {
                    md.push_str(&format!(", {n} {:.digits$}", mean(&common, &|r| r["baselines"][n]["value"].as_f64())));
                }
            }
            let worse: Vec<String> = hr
                .iter()
                .filter(|r| names.iter().any(|n| worse_by(stage, r, n) > 0.10))
                .map(|r| r["scene"].as_str().unwrap_or("").to_string())
                .collect();
            md.push_str(&format!(
                "; worst scene {worst}; more than 10 % worse than a baseline on {} of {}{}",
                worse.len(),
                hr.len(),
                if worse.is_empty() { String::new() } else { format!(" ({})", worse.join(", ")) }
            ));
            md.push_str(&time_ratio(&hr, names.first().map(String::as_str)));
            md.push('\n');
        }
        if stage == "poses" {
            md.push_str(&pose_outcomes(&rs, &names));
        }
        if stage == "masks" {
            md.push_str(&still_scenes(&rs, &names));
            md.push_str(&mover_geometry(&rs));
        }
        sections.push((stage, md));
    }
    sections
}

/// A flow row whose clip took another method than DIS (the flow stage's probe): " (deepflow)".
fn method_note(r: &Value) -> String {
    match r["ours_method"].as_str() {
        Some(m) if m != "dis" => format!(" ({m})"),
        _ => String::new(),
    }
}

/// A masks row of a scene where nothing moves has no IoU: its cell is the share of pixels marked
/// moving instead (all of them wrong).
fn still_cell(r: &Value, moving: &Value) -> Option<String> {
    (r["stage"] == "masks" && r["has_mover"] == false).then(|| match moving.as_f64() {
        Some(m) => format!("— ({:.2} % moving)", 100.0 * m),
        None => "—".into(),
    })
}

/// What a flow-and-pose check can see of each scene's movers (`mover_rho_ratio`: the true flow
/// triangulated with the true cameras on the mover's pixels, apparent ρ over true ρ, median and range
/// over the clip).
fn mover_geometry(rs: &[&Value]) -> String {
    let cells: Vec<String> = rs
        .iter()
        .filter_map(|r| {
            let m = &r["mover_rho_ratio"];
            Some(format!("{} {:.2} ({:.2}–{:.2})", r["scene"].as_str()?, m["median"].as_f64()?, m["min"].as_f64()?, m["max"].as_f64()?))
        })
        .collect();
    if cells.is_empty() {
        return String::new();
    }
    format!(
        "\n**The movers as the cameras see them**: the true flow to the next frame triangulated with the true cameras on \
         the mover's pixels, apparent inverse depth over the true one, median (range over the clip). Negative: the mover \
         would have to be behind the camera, which the checks see; a range far from 1 or across 0: the mover's own motion \
         outweighs the camera's; positive and steady away from 1 (a sideways mover at a steady speed under a sideways \
         camera): the mover looks like a static object at another depth, which no check of flow against poses can tell \
         apart — a segmentation model (`--seg-model`) or a monocular depth model (`--depth-model`) can: {}\n",
        cells.join(", ")
    )
}

/// Per half, the share of pixels marked moving on the scenes where nothing moves: mean and worst,
/// d2rf's and each baseline's.
fn still_scenes(rs: &[&Value], names: &[String]) -> String {
    let mut md = String::new();
    for half in ["tuning", "check"] {
        let still: Vec<&&Value> = rs.iter().filter(|r| r["half"] == half && r["has_mover"] == false).collect();
        if still.is_empty() {
            continue;
        }
        let summary = |f: &dyn Fn(&Value) -> Option<f64>| {
            let v: Vec<(f64, &str)> = still.iter().filter_map(|r| f(r).map(|x| (100.0 * x, r["scene"].as_str().unwrap_or("")))).collect();
            match v.iter().copied().max_by(|a, b| a.0.total_cmp(&b.0)) {
                Some((worst, scene)) => format!("mean {:.2} %, worst {scene} {worst:.2} %", v.iter().map(|x| x.0).sum::<f64>() / v.len() as f64),
                None => "—".into(),
            }
        };
        md.push_str(&format!("\n**{half} half, scenes where nothing moves** ({}): pixels marked moving, d2rf {}", still.len(), summary(&|r| r["moving_fraction"].as_f64())));
        for n in names {
            md.push_str(&format!("; {n} {}", summary(&|r| r["baselines"][n]["moving_fraction"].as_f64())));
        }
        md.push('\n');
    }
    md
}

/// What became of each scene's poses, per half: right (≥ 95 % registered, ATE ≤ 1 % of the path),
/// rough (ATE ≤ 5 %), wrong (a result with ATE > 5 %: worse than a failure, it would be trained on)
/// or failed (no result: the stage stopped with advice).
fn pose_outcomes(rs: &[&Value], names: &[String]) -> String {
    let outcome = |v: &Value, reg: &Value| match (v.as_f64(), reg.as_f64().unwrap_or(0.0)) {
        (None, _) => 3,
        (Some(a), r) if a <= 1.0 && r >= 0.95 => 0,
        (Some(a), _) if a <= 5.0 => 1,
        _ => 2,
    };
    let count = |half: &str, f: &dyn Fn(&Value) -> usize| {
        let mut n = [0; 4];
        for r in rs.iter().filter(|r| r["half"] == half) {
            n[f(r)] += 1;
        }
        format!("{} right, {} rough, {} wrong, {} failed", n[0], n[1], n[2], n[3])
    };
    // Within 5 % on k of the n results, and the worst scene's error.
    let focal = |half: &str, f: &dyn Fn(&Value) -> (&Value, &Value)| {
        let errs: Vec<(f64, &str)> = rs
            .iter()
            .filter(|r| r["half"] == half)
            .filter_map(|r| match f(r) {
                (v, e) if v.is_number() => e.as_f64().map(|e| (e, r["scene"].as_str().unwrap_or(""))),
                _ => None,
            })
            .collect();
        match errs.iter().max_by(|a, b| a.0.abs().total_cmp(&b.0.abs())) {
            Some((e, scene)) => format!("within 5 % on {} of {}, worst {scene} {:+.0} %", errs.iter().filter(|x| x.0.abs() <= 0.05).count(), errs.len(), e * 100.0),
            None => "no results".into(),
        }
    };
    let mut md = String::new();
    for half in ["tuning", "check"] {
        if !rs.iter().any(|r| r["half"] == half) {
            continue;
        }
        md.push_str(&format!("\n**{half} half, outcomes** (right: ≥ 95 % registered and ATE ≤ 1 %; rough: ATE ≤ 5 %; wrong: ATE > 5 %; failed: no result): d2rf {}", count(half, &|r| outcome(&r["ours"], &r["ours_registered"]))));
        for n in names {
            md.push_str(&format!("; {n} {}", count(half, &|r| outcome(&r["baselines"][n]["value"], &r["baselines"][n]["registered"]))));
        }
        md.push_str(&format!("\n\n**{half} half, focal** (f: the focal's error against the truth, of the results): d2rf {}", focal(half, &|r| (&r["ours"], &r["ours_focal_rel"]))));
        for n in names {
            md.push_str(&format!("; {n} {}", focal(half, &|r| (&r["baselines"][n]["value"], &r["baselines"][n]["focal_rel"]))));
        }
        md.push('\n');
    }
    md
}

/// How much worse d2rf is than baseline `n` on row `r`, as a fraction (negative = better).
fn worse_by(stage: &str, r: &Value, n: &str) -> f64 {
    match (r["ours"].as_f64(), r["baselines"][n]["value"].as_f64()) {
        (Some(o), Some(b)) if higher_is_better(stage) => (b - o) / b.abs().max(1e-9),
        (Some(o), Some(b)) => (o - b) / b.abs().max(1e-9),
        _ => f64::NEG_INFINITY,
    }
}

/// d2rf's value over the best baseline's on row `r`.
fn ratio_to_best(stage: &str, r: &Value, names: &[String]) -> Option<f64> {
    let vals = names.iter().filter_map(|n| r["baselines"][n]["value"].as_f64());
    let best = if higher_is_better(stage) { vals.fold(f64::NAN, f64::max) } else { vals.fold(f64::NAN, f64::min) };
    let o = r["ours"].as_f64()?;
    (best.is_finite() && best != 0.0).then(|| o / best)
}

/// Replaces each section of `path` — the text between `<!-- MARKER:begin -->` and
/// `<!-- MARKER:end -->` — leaving the others as they are; a section not there yet is added at
/// the end (under `heading` when the file has none).
pub fn write_results<S: AsRef<str>>(path: &Path, heading: &str, sections: &[(S, String)]) -> std::io::Result<()> {
    let mut text = std::fs::read_to_string(path).unwrap_or_default();
    for (marker, body) in sections {
        let marker = marker.as_ref();
        let (begin, end) = (format!("<!-- {marker}:begin -->"), format!("<!-- {marker}:end -->"));
        text = match (text.find(&begin), text.find(&end)) {
            (Some(b), Some(e)) if e > b => format!("{}{begin}\n{body}{end}{}", &text[..b], &text[e + end.len()..]),
            _ => {
                if !text.contains(heading) {
                    text.push_str(&format!("\n{heading}\n"));
                }
                format!("{text}\n{begin}\n{body}{end}\n")
            }
        };
    }
    let tmp = path.with_extension("md.tmp");
    std::fs::write(&tmp, text)?;
    std::fs::rename(&tmp, path)
}

/// "; time against BASELINE: median R×, most R× (scene)": d2rf's seconds over the first baseline's,
/// per scene of the half; empty without a baseline or its times.
fn time_ratio(rows: &[&&Value], baseline: Option<&str>) -> String {
    let Some(n) = baseline else { return String::new() };
    let mut ratios: Vec<(f64, &str)> = rows
        .iter()
        .filter_map(|r| Some((r["ours_s"].as_f64()? / r["baselines"][n]["s"].as_f64().filter(|s| *s > 0.0)?, r["scene"].as_str().unwrap_or(""))))
        .filter(|(x, _)| x.is_finite())
        .collect();
    if ratios.is_empty() {
        return String::new();
    }
    ratios.sort_by(|a, b| a.0.total_cmp(&b.0));
    let k = ratios.len();
    let median = (ratios[(k - 1) / 2].0 + ratios[k / 2].0) / 2.0;
    let (most, scene) = ratios[k - 1];
    format!("; time against {n}: median {median:.1}×, most {most:.1}× ({scene})")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(scene: &str, half: &str, stage: &str, ours: f64, base: f64) -> Value {
        json!({"scene": scene, "half": half, "stage": stage, "metric": "m", "size": "8x8", "frames": 2,
               "ours": ours, "ours_s": 0.1, "baselines": {"lib": {"value": base, "s": 0.05}}})
    }

    #[test]
    fn the_report_gives_means_the_worst_scene_and_the_scenes_a_baseline_beats() {
        let mut rows = vec![
            row("a", "check", "flow", 1.0, 2.0),
            row("b", "check", "flow", 3.0, 2.0), // 50 % worse than the baseline, and the worst
            row("c", "check", "masks", 0.5, 0.9), // masks: higher is better, so c is worse
        ];
        rows[0]["ours_method"] = json!("dis");
        rows[1]["ours_method"] = json!("deepflow");
        let md: String = report(&rows, "header").into_iter().map(|(_, m)| m).collect();
        assert!(md.contains("| b | check | 8x8×2 | 3.000 (deepflow) | 0.1000 |"), "{md}");
        assert!(md.contains("d2rf mean 2.000, lib 2.000; worst scene b 3.000; more than 10 % worse than a baseline on 1 of 2 (b); time against lib: median 2.0×, most 2.0× (b)"), "{md}");
        assert!(md.contains("worst scene c 0.5000; more than 10 % worse than a baseline on 1 of 1 (c)"), "{md}");
        assert!(md.contains("| a | check | 8x8×2 | 1.000 | 0.1000 | 2.000 | 0.0500 | 0.50 |"), "{md}");
    }

    #[test]
    fn a_scene_where_nothing_moves_reports_the_pixels_marked_moving() {
        let still = |scene: &str, ours: f64, base: f64| {
            json!({"scene": scene, "half": "check", "stage": "masks", "metric": "IoU", "size": "8x8", "frames": 2,
                   "ours": Value::Null, "ours_s": 0.1, "has_mover": false, "moving_fraction": ours,
                   "baselines": {"lib": {"value": Value::Null, "s": 0.05, "moving_fraction": base}}})
        };
        let rows = vec![row("a", "check", "masks", 0.8, 0.5), still("s1", 0.01, 0.2), still("s2", 0.03, 0.1)];
        let md: String = report(&rows, "header").into_iter().map(|(_, m)| m).collect();
        assert!(md.contains("| s2 | check | 8x8×2 | — (3.00 % moving) | 0.1000 | — (10.00 % moving) | 0.0500 |"), "{md}");
        assert!(md.contains("scenes where nothing moves** (2): pixels marked moving, d2rf mean 2.00 %, worst s2 3.00 %; lib mean 15.00 %, worst s1 20.00 %"), "{md}");
        // the IoU means leave the still scenes out
        assert!(md.contains("(1 scenes): d2rf mean 0.8000"), "{md}");
        assert!(!md.contains("as the cameras see them"), "no scene measured its movers: {md}");
    }

    #[test]
    fn the_movers_line_names_how_each_scene_s_movers_triangulate() {
        let mut rows = vec![row("pan", "check", "masks", 0.8, 0.5), row("orbit", "check", "masks", 0.1, 0.2)];
        rows[0]["mover_rho_ratio"] = json!({"median": 2.104, "min": 1.92, "max": 2.26});
        rows[1]["mover_rho_ratio"] = Value::Null;
        let md: String = report(&rows, "header").into_iter().map(|(_, m)| m).collect();
        assert!(md.contains("apart — a segmentation model (`--seg-model`) or a monocular depth model (`--depth-model`) can: pan 2.10 (1.92–2.26)\n"), "{md}");
    }

    #[test]
    fn pose_outcomes_count_right_rough_wrong_and_failed() {
        let pose = |ours: Value, reg: f64, base: Value| {
            json!({"scene": "s", "half": "check", "stage": "poses", "ours": ours, "ours_registered": reg,
                   "baselines": {"lib": {"value": base, "registered": 1.0}}})
        };
        let mut rows = [pose(json!(0.5), 1.0, json!(0.5)), pose(json!(0.5), 0.9, json!(12.0)), pose(json!(30.0), 1.0, Value::Null), pose(Value::Null, 0.0, json!(3.0))];
        let md = pose_outcomes(&rows.iter().collect::<Vec<_>>(), &["lib".to_string()]);
        assert!(md.contains("d2rf 1 right, 1 rough, 1 wrong, 1 failed; lib 1 right, 1 rough, 1 wrong, 1 failed"), "{md}");
        // the focal: of the results only (a failure's focal is not counted), the worst by size
        for (r, (scene, ours, lib)) in rows.iter_mut().zip([("a", 0.02, -0.3), ("b", -0.2, 0.01), ("c", 0.04, 0.0), ("d", 0.9, 0.03)]) {
            r["scene"] = json!(scene);
            r["ours_focal_rel"] = json!(ours);
            r["baselines"]["lib"]["focal_rel"] = json!(lib);
        }
        let md = pose_outcomes(&rows.iter().collect::<Vec<_>>(), &["lib".to_string()]);
        assert!(md.contains("d2rf within 5 % on 2 of 3, worst b -20 %; lib within 5 % on 2 of 3, worst a -30 %"), "{md}");
        let table: String = report(&rows, "header").into_iter().map(|(_, m)| m).collect();
        // the means: each method's over its own results, and over the scenes both have (a, b)
        assert!(table.contains("(3 scenes): d2rf mean 10.333, lib 6.250 (on 2 of them); on the 2 scenes every method has a result: d2rf 0.500, lib 6.250;"), "{table}");
        assert!(table.contains("| b | check | ×null | 0.500 (90 % reg.), f -20 % | — | 12.000, f +1 % |"), "{table}");
    }

    #[test]
    fn each_stage_section_is_replaced_between_its_markers_and_the_others_kept() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("R.md");
        std::fs::write(&p, "head\n<!-- suite:flow:begin -->\nold\n<!-- suite:flow:end -->\n<!-- suite:masks:begin -->\nm\n<!-- suite:masks:end -->\ntail\n").unwrap();
        write_results(&p, "## Held-out suite", &[("suite:flow", "new\n".into()), ("suite:poses", "p\n".into())]).unwrap();
        assert_eq!(
            std::fs::read_to_string(&p).unwrap(),
            "head\n<!-- suite:flow:begin -->\nnew\n<!-- suite:flow:end -->\n<!-- suite:masks:begin -->\nm\n<!-- suite:masks:end -->\ntail\n\n## Held-out suite\n\n<!-- suite:poses:begin -->\np\n<!-- suite:poses:end -->\n"
        );
    }
}
