//! `d2rf bench suite --stages model`: the whole pipeline (the scene's own cameras imported, the
//! estimated depth, flow and masks, the analyze decisions) trained on suite scenes and scored on
//! their sharp novel (right) views, beside what it is measured against:
//!
//! - the **trivial answer**: each input frame scored as the novel view at its time;
//! - `no-defocus`: the same run without the blur model;
//! - the **oracle**: the same run on the scene's sharp twin (the same scene made without defocus),
//!   for every defocused scene;
//! - **forced on**: the same run with every analyze switch on, where the decisions switched
//!   something off, so the time the skip saves and the PSNR it costs sit side by side;
//! - **gt-priors**: the same run with the scene's true depth, flow and masks in place of the
//!   estimated ones ([`d2rf_measure::gt_priors`]), so the gap splits into what the priors cost and
//!   what the model costs.
//!
//! Runs go one at a time (two trainings side by side slow each other several times over).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use serde_json::{json, Value};

use super::bench::{eval_mean, read_json, run_d2rf, run_with_cameras};
use d2rf_measure::synth::BenchScene;

/// The scenes trained when none are named: one sharp and static, two defocused (one handheld with
/// photographs, one with a fast mover) and one with strong blur (CoC ≥ 10 px), all from the check half.
pub const DEFAULT_SCENES: [&str; 4] = ["photo-static-sharp", "photo-handheld", "bricks-pan-fast", "noise-towards-strong"];

/// The priors a true-priors run can take from the scene's ground truth, in the order they are built.
pub const PRIORS: [&str; 3] = ["flow", "depth", "masks"];

/// `--true-priors`: the named priors, checked, in build order.
pub fn true_priors(names: &[String]) -> Result<Vec<&'static str>> {
    if let Some(bad) = names.iter().find(|n| !PRIORS.contains(&n.as_str())) {
        return Err(super::UsageError(format!("--true-priors {bad}: expected some of {}", PRIORS.join(", "))).into());
    }
    Ok(PRIORS.into_iter().filter(|p| names.iter().any(|n| n == p)).collect())
}

/// The analyze switches forced on for the `forced-on` run.
const SWITCHES: [&str; 2] = ["blur", "dynamic"];

/// A scene is defocused when it is not made sharp and its largest CoC is above 0.
pub fn defocused(scene: &BenchScene) -> bool {
    !scene.options.sharp && scene.options.blur_px > 0.0
}

/// The scene's sharp twin: the same options without defocus.
pub fn sharp_twin(scene: &BenchScene) -> BenchScene {
    let mut twin = scene.clone();
    twin.name = format!("{}-sharp", scene.name);
    twin.options.sharp = true;
    twin
}

/// Trains and scores every variant on one scene: its row of the model section.
/// `twin` is the sharp twin's folder for a defocused scene.
/// `true_priors` are the priors the gt-priors run takes from the ground truth.
pub fn scene_row(scene: &BenchScene, dir: &Path, twin: Option<&Path>, preset: &str, sets: &[String], true_priors: &[&str], out: &Path) -> Value {
    let trivial = d2rf_measure::eval::evaluate_renders(&dir.join("frames"), &dir.join("gt/right_sharp"), Some(&dir.join("gt/masks_right")))
        .map(|r| json!({"psnr": r.mean.psnr, "ssim": r.mean.ssim}))
        .unwrap_or_else(|e| json!({"error": e.to_string()}));
    let mut runs = Vec::new();
    let mut variant = |name: &str, src: &Path, extra: &[String]| {
        let ws = out.join(&scene.name).join(name);
        let extra = [sets, extra].concat();
        let r = if name == GT_PRIORS { train_on_ground_truth(dir, &ws, preset, &extra, true_priors) } else { train_and_score(src, dir, &ws, preset, &extra) };
        let r = r.unwrap_or_else(|e| json!({"error": format!("{e:#}")}));
        eprintln!("model {} / {name}: {}", scene.name, r["psnr"].as_f64().map_or_else(|| format!("failed: {}", r["error"]), |p| format!("{p:.2} dB after {:.0} s", r["stage_s"].as_f64().unwrap_or(f64::NAN))));
        runs.push(json!({"variant": name, "result": r}));
        r
    };
    let full = variant("full", dir, &[]);
    variant("no-defocus", dir, &["--ablation".into(), "no-defocus".into()]);
    variant(GT_PRIORS, dir, &[]);
    if let Some(twin) = twin {
        variant("oracle", twin, &[]);
    }
    let skipped = SWITCHES.iter().any(|s| full["decisions"][s] == "off");
    if skipped {
        let on: Vec<String> = SWITCHES.iter().flat_map(|s| ["--set".to_string(), format!("analyze.{s}=on")]).collect();
        variant("forced-on", dir, &on);
    }
    json!({"scene": scene.name, "half": scene.half, "stage": "model", "size": format!("{}x{}×{}", scene.options.width, scene.options.height, scene.options.frames),
           "blur_px": if defocused(scene) { json!(scene.options.blur_px) } else { json!(0.0) }, "trivial": trivial, "runs": runs})
}

/// The variant trained on the scene's ground-truth priors.
const GT_PRIORS: &str = "gt-priors";

/// One pipeline run of `src`'s frames with its cameras imported, scored against `scene`'s sharp
/// right views: PSNR/SSIM, the analyze decisions, training seconds and all stages' seconds.
fn train_and_score(src: &Path, scene: &Path, ws: &Path, preset: &str, extra: &[String]) -> Result<Value> {
    run_with_cameras(&src.join("frames"), &src.join("transforms.json"), ws, preset, extra, &[])?;
    score(scene, ws)
}

/// The pipeline up to the poses (the cameras imported), then the scene's true priors (`which` of
/// depth, flow and masks, at the frames the run chose) sealed as those stages' artifacts, the other
/// priors estimated on them, then analyze and train, scored as [`train_and_score`]. A rerun rebuilds
/// the priors and reuses the rest from the cache.
fn train_on_ground_truth(scene: &Path, ws: &Path, preset: &str, extra: &[String], which: &[&str]) -> Result<Value> {
    let until = [extra, &["--until".into(), "poses".into()]].concat();
    run_with_cameras(&scene.join("frames"), &scene.join("transforms.json"), ws, preset, &until, &[])?;
    let w = super::open_workspace(ws)?;
    let staging = w.store.tmp_path("gt-priors");
    let _ = std::fs::remove_dir_all(&staging);
    let dirs = d2rf_measure::gt_priors::write(scene, &super::tools::current_artifact(ws, "frames")?, &staging)?;
    let ws_arg = ws.to_str().context("a UTF-8 path")?;
    for stage in PRIORS {
        if which.contains(&stage) {
            let dir = &dirs[["depth", "flow", "masks"].iter().position(|s| *s == stage).expect("a prior")];
            super::tools::seal(&w, stage, dir, json!({"ground_truth_from": scene}), json!({"ground_truth_from": scene}))?;
        } else {
            run_d2rf(&["stage", "run", stage, "-w", ws_arg], &[])?; // the plan (preset, --set) is the workspace's
        }
    }
    let _ = std::fs::remove_dir_all(&staging);
    for stage in ["analyze", "train"] {
        run_d2rf(&["stage", "run", stage, "-w", ws_arg], &[])?;
    }
    let mut r = score(scene, ws)?;
    r["true_priors"] = json!(which);
    Ok(r)
}

/// A trained workspace's scores against `scene`, its decisions and its seconds.
fn score(scene: &Path, ws: &Path) -> Result<Value> {
    let m = eval_mean(ws, scene, &[])?;
    let decisions = d2rf_stages::analyze::Decisions::read(&super::tools::current_artifact(ws, "analyze")?)?;
    let decided: serde_json::Map<String, Value> = decisions.all.iter().map(|d| (d.name.clone(), json!(d.value))).collect();
    let train = read_json(&super::tools::current_artifact(ws, "train")?.join("manifest.json"))?;
    Ok(json!({"psnr": m["psnr"], "ssim": m["ssim"], "psnr_dynamic": m["psnr_dynamic"],
              "train_s": train["duration_s"], "stage_s": stage_seconds(ws)?, "decisions": decided}))
}

/// The seconds every stage of the workspace's current artifacts took to build, added up.
fn stage_seconds(ws: &Path) -> Result<f64> {
    let w = super::open_workspace(ws)?;
    let mut s = 0.0;
    for stage in d2rf_stages::graph().stages() {
        if let Some(p) = w.pointer(stage.name()) {
            s += read_json(&w.artifact_dir(&p).join("manifest.json"))?["duration_s"].as_f64().unwrap_or(0.0);
        }
    }
    Ok(s)
}

fn result<'a>(row: &'a Value, variant: &str) -> Option<&'a Value> {
    row["runs"].as_array()?.iter().find(|r| r["variant"] == variant).map(|r| &r["result"]).filter(|r| r.get("error").is_none())
}

fn num(row: &Value, variant: &str, key: &str) -> Option<f64> {
    result(row, variant)?[key].as_f64()
}

fn cell(v: Option<f64>, digits: usize) -> String {
    v.map_or_else(|| "—".into(), |x| format!("{x:.digits$}"))
}

/// " (true flow)" where the true-priors run took only some of the priors from the ground truth.
fn which_true(r: &Value) -> String {
    match result(r, GT_PRIORS).and_then(|g| g["true_priors"].as_array()) {
        Some(w) if w.len() < PRIORS.len() => format!(" (true {})", w.iter().filter_map(Value::as_str).collect::<Vec<_>>().join(", ")),
        _ => String::new(),
    }
}

fn signed(v: Option<f64>) -> String {
    v.map_or_else(|| "—".into(), |x| format!("{x:+.2}"))
}

/// The model section of RESULTS.md: per scene the scores and gains, then the decisions' time
/// saved, and per half the means and the worst scene of each gain.
pub fn section(rows: &[Value], header: &str) -> String {
    let mut md = format!("### model: novel-view PSNR dB / SSIM (higher is better)\n\n{header}\n\n");
    md.push_str("| scene | half | size | CoC px | decisions | trivial | no-defocus | full | true priors | oracle | full − no-defocus | true priors − full | of the oracle's gain | oracle − trivial |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n");
    let trivial = |r: &Value| r["trivial"]["psnr"].as_f64();
    // PSNR / SSIM; "failed" for a variant that ran and failed, "—" for one not run.
    let both = |r: &Value, v: &str| match (num(r, v, "psnr"), num(r, v, "ssim")) {
        (Some(p), Some(s)) => format!("{p:.2} / {s:.3}"),
        _ if result(r, v).is_none() && r["runs"].as_array().is_some_and(|a| a.iter().any(|x| x["variant"] == v)) => "failed".into(),
        _ => "—".into(),
    };
    let gain = |r: &Value| Some(num(r, "full", "psnr")? - num(r, "no-defocus", "psnr")?);
    let priors_cost = |r: &Value| Some(num(r, GT_PRIORS, "psnr")? - num(r, "full", "psnr")?);
    let oracle_gain = |r: &Value| Some(num(r, "oracle", "psnr")? - num(r, "no-defocus", "psnr")?);
    let recovered = |r: &Value| {
        let o = oracle_gain(r)?;
        // A share of a gain under a quarter dB is noise.
        (o > 0.25).then(|| gain(r).map(|g| g / o)).flatten()
    };
    let over_trivial = |r: &Value| Some(num(r, "oracle", "psnr").or_else(|| num(r, "full", "psnr"))? - trivial(r)?);
    for r in rows {
        let decisions = result(r, "full")
            .and_then(|f| f["decisions"].as_object())
            .map(|d| SWITCHES.iter().map(|s| format!("{s} {}", d.get(*s).and_then(Value::as_str).unwrap_or("?"))).collect::<Vec<_>>().join(", "))
            .unwrap_or_else(|| "—".into());
        md.push_str(&format!(
            "| {} | {} | {} | {} | {decisions} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            r["scene"].as_str().unwrap_or("?"),
            r["half"].as_str().unwrap_or("?"),
            r["size"].as_str().unwrap_or("?"),
            cell(r["blur_px"].as_f64(), 1),
            r["trivial"]["psnr"].as_f64().map_or_else(|| "—".into(), |p| format!("{p:.2} / {:.3}", r["trivial"]["ssim"].as_f64().unwrap_or(f64::NAN))),
            both(r, "no-defocus"),
            both(r, "full"),
            both(r, GT_PRIORS) + &which_true(r),
            both(r, "oracle"),
            signed(gain(r)),
            signed(priors_cost(r)),
            recovered(r).map_or_else(|| "—".into(), |f| format!("{:.0} %", 100.0 * f)),
            signed(over_trivial(r)),
        ));
    }
    let forced: Vec<&Value> = rows.iter().filter(|r| result(r, "forced-on").is_some()).collect();
    if !forced.is_empty() {
        md.push_str("\nWhere the analyze decisions switched something off, the same run with every switch forced on (seconds: all stages' build time; the time the decisions save, and what forcing everything on changes in PSNR — negative: the skip is better):\n\n");
        md.push_str("| scene | decisions | s | s forced on | time saved | PSNR | PSNR forced on | forced on − decided |\n|---|---|---|---|---|---|---|---|\n");
        for r in &forced {
            let off: Vec<&str> = SWITCHES.iter().copied().filter(|s| result(r, "full").is_some_and(|f| f["decisions"][s] == "off")).collect();
            let (s, sf) = (num(r, "full", "stage_s"), num(r, "forced-on", "stage_s"));
            let (p, pf) = (num(r, "full", "psnr"), num(r, "forced-on", "psnr"));
            md.push_str(&format!(
                "| {} | {} off | {} | {} | {} | {} | {} | {} |\n",
                r["scene"].as_str().unwrap_or("?"),
                off.join(", "),
                cell(s, 0),
                cell(sf, 0),
                s.zip(sf).map_or_else(|| "—".into(), |(a, b)| format!("{:.0} %", 100.0 * (1.0 - a / b))),
                cell(p, 2),
                cell(pf, 2),
                signed(p.zip(pf).map(|(a, b)| b - a)),
            ));
        }
    }
    md.push('\n');
    for half in ["tuning", "check"] {
        let rs: Vec<&Value> = rows.iter().filter(|r| r["half"] == half).collect();
        if rs.is_empty() {
            continue;
        }
        let defocused: Vec<&Value> = rs.iter().copied().filter(|r| r["blur_px"].as_f64().unwrap_or(0.0) > 0.0).collect();
        let strong: Vec<&Value> = defocused.iter().copied().filter(|r| r["blur_px"].as_f64().unwrap_or(0.0) >= 10.0).collect();
        let sharp: Vec<&Value> = rs.iter().copied().filter(|r| r["blur_px"].as_f64() == Some(0.0)).collect();
        let mut parts = vec![format!("**{half} half** ({} scenes)", rs.len())];
        parts.push(summary("full − no-defocus on the defocused scenes", &defocused, &gain, " dB"));
        parts.push(summary("of the oracle's gain recovered", &defocused, &|r| recovered(r).map(|f| 100.0 * f), " %"));
        parts.push(summary("full − no-defocus on the strong-blur scenes (CoC ≥ 10 px)", &strong, &gain, " dB"));
        parts.push(summary("full − no-defocus on the sharp scenes", &sharp, &gain, " dB"));
        parts.push(summary("the true depth, flow and masks − the estimated ones (full)", &rs, &priors_cost, " dB"));
        parts.push(summary("oracle (full where sharp) − trivial", &rs, &over_trivial, " dB"));
        md.push_str(&parts.into_iter().filter(|p| !p.is_empty()).collect::<Vec<_>>().join("; "));
        md.push_str("\n\n");
    }
    md
}

/// `what`: mean X, worst Y (scene), over the rows where `f` has a value; empty when none has.
fn summary(what: &str, rows: &[&Value], f: &dyn Fn(&Value) -> Option<f64>, unit: &str) -> String {
    let v: Vec<(f64, &str)> = rows.iter().filter_map(|r| Some((f(r)?, r["scene"].as_str().unwrap_or("?")))).collect();
    let Some(&(worst, name)) = v.iter().min_by(|a, b| a.0.total_cmp(&b.0)) else { return String::new() };
    let mean = v.iter().map(|x| x.0).sum::<f64>() / v.len() as f64;
    let f = |x: f64| if unit == " %" { format!("{x:.0}") } else { format!("{x:+.2}") };
    format!("{what}: mean {}{unit}, worst {}{unit} ({name})", f(mean), f(worst))
}

/// The folders of the scenes' sharp twins, made where they are missing (None for a sharp scene).
pub fn prepare_twins(scenes: &[BenchScene], dir: &Path, progress: &d2rf_pipeline::Progress) -> Result<Vec<Option<PathBuf>>> {
    let twins: Vec<BenchScene> = scenes.iter().filter(|s| defocused(s)).map(sharp_twin).collect();
    let mut made = d2rf_measure::bench_suite::prepare_scenes(&twins, dir, progress)?.into_iter();
    Ok(scenes.iter().map(|s| if defocused(s) { made.next() } else { None }).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn true_priors_are_checked_and_put_in_build_order() {
        let names = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        assert_eq!(true_priors(&names(&["masks", "flow"])).unwrap(), ["flow", "masks"]);
        let e = true_priors(&names(&["depth", "poses"])).unwrap_err().to_string();
        assert!(e.contains("--true-priors poses") && e.contains("flow, depth, masks"), "{e}");
        let mut r = row("s", "check", 5.0, 20.0, &[("full", 22.0), (GT_PRIORS, 23.0)]);
        assert_eq!(which_true(&r), "", "every prior true: nothing to say");
        r["runs"][1]["result"]["true_priors"] = json!(["depth"]);
        assert!(section(&[r], "h").contains("| 23.00 / 0.500 (true depth) |"));
    }

    fn row(scene: &str, half: &str, blur: f64, trivial: f64, psnrs: &[(&str, f64)]) -> Value {
        let runs: Vec<Value> = psnrs
            .iter()
            .map(|(v, p)| json!({"variant": v, "result": {"psnr": p, "ssim": 0.5, "stage_s": if *v == "forced-on" { 200.0 } else { 100.0 }, "decisions": {"blur": if blur > 0.0 { "on" } else { "off" }, "dynamic": "on"}}}))
            .collect();
        json!({"scene": scene, "half": half, "size": "192x108×24", "blur_px": blur, "trivial": {"psnr": trivial, "ssim": 0.4}, "runs": runs})
    }

    #[test]
    fn the_section_gives_the_gains_the_share_of_the_oracle_and_the_time_the_decisions_save() {
        let rows = vec![
            row("blurry", "check", 8.0, 18.0, &[("full", 22.0), ("no-defocus", 20.0), ("gt-priors", 23.0), ("oracle", 24.0)]),
            row("strong", "check", 12.0, 16.0, &[("full", 19.0), ("no-defocus", 18.5), ("oracle", 21.0)]),
            row("sharp", "check", 0.0, 19.0, &[("full", 25.0), ("no-defocus", 25.1), ("forced-on", 25.05)]),
            row("even", "tuning", 6.0, 19.0, &[("full", 20.1), ("no-defocus", 20.0), ("oracle", 20.05)]),
        ];
        let md = section(&rows, "header");
        // blurry: +2.00 of the oracle's +4.00 is 50 %; strong: +0.50 of +2.50 is 20 %.
        // blurry's true priors score 1 dB above its estimated ones; strong has no such run.
        assert!(md.contains("| 22.00 / 0.500 | 23.00 / 0.500 | 24.00 / 0.500 | +2.00 | +1.00 | 50 % | +6.00 |"), "{md}");
        assert!(md.contains("| +0.50 | — | 20 % | +5.00 |"), "{md}");
        assert!(md.contains("the true depth, flow and masks − the estimated ones (full): mean +1.00 dB, worst +1.00 dB (blurry)"), "{md}");
        assert!(md.contains("full − no-defocus on the defocused scenes: mean +1.25 dB, worst +0.50 dB (strong)"), "{md}");
        assert!(md.contains("of the oracle's gain recovered: mean 35 %, worst 20 % (strong)"), "{md}");
        assert!(md.contains("on the sharp scenes: mean -0.10 dB, worst -0.10 dB (sharp)"), "{md}");
        // The sharp scene's skip: 100 s against 200 s forced on, 0.05 dB given up.
        assert!(md.contains("| sharp | blur off | 100 | 200 | 50 % | 25.00 | 25.05 | +0.05 |"), "{md}");
        // An oracle 0.05 dB above no-defocus leaves no gain to take a share of.
        assert!(md.contains("| +0.10 | — | — | +1.05 |"), "{md}");
        assert!(!md.contains("| blurry | blur"), "only runs with a skip are in the decisions table: {md}");
    }

    #[test]
    fn only_defocused_scenes_have_a_sharp_twin() {
        let suite = d2rf_measure::synth::load_suite(Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/examples/bench/suite.json"))).unwrap();
        let by = |n: &str| suite.scenes.iter().find(|s| s.name == n).unwrap().clone();
        for name in DEFAULT_SCENES {
            assert!(suite.scenes.iter().any(|s| s.name == name), "{name} is in the suite");
        }
        assert!(!defocused(&by("photo-static-sharp")));
        let twin = sharp_twin(&by("noise-towards-strong"));
        assert!(twin.options.sharp && twin.name == "noise-towards-strong-sharp" && twin.options.seed == by("noise-towards-strong").options.seed);
    }
}
