//! `d2rf bench …`: time against error, measured by commands on this machine (medians of repeats).

use std::path::Path;
use std::process::{Command, ExitCode};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use serde_json::json;

use crate::cli::{BenchEngineArgs, BenchPosesArgs, BenchPriorsArgs, BenchSuiteArgs};
use super::UsageError;

pub(super) fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// Runs this very binary with `args` and extra environment `envs`: its stdout and wall seconds;
/// fails with its stderr when it fails.
pub(super) fn run_d2rf<S: AsRef<std::ffi::OsStr>>(args: &[S], envs: &[(&str, &str)]) -> Result<(String, f64)> {
    let exe = std::env::current_exe().context("locating the d2rf binary")?;
    let t0 = Instant::now();
    let o = Command::new(exe).args(args).envs(envs.iter().copied()).output().context("running d2rf")?;
    let s = t0.elapsed().as_secs_f64();
    if !o.status.success() {
        let shown: Vec<_> = args.iter().map(|a| a.as_ref().to_string_lossy()).collect();
        bail!("d2rf {} failed: {}", shown.join(" "), String::from_utf8_lossy(&o.stderr));
    }
    Ok((String::from_utf8_lossy(&o.stdout).into_owned(), s))
}

/// `d2rf pipeline run INPUT -w WS --poses POSES --preset PRESET` with the videos off (benches score
/// renders, not videos), then `extra` arguments; `envs` as for [`run_d2rf`].
pub(super) fn run_with_cameras(input: &Path, poses: &Path, ws: &Path, preset: &str, extra: &[String], envs: &[(&str, &str)]) -> Result<()> {
    let path = |p: &Path| p.to_str().map(str::to_string).context("a UTF-8 path");
    let mut args: Vec<String> = vec!["pipeline".into(), "run".into(), path(input)?, "-w".into(), path(ws)?];
    args.extend(["--poses".into(), path(poses)?, "--preset".into(), preset.into(), "--set".into(), "render.video_frames=0".into()]);
    args.extend(extra.iter().cloned());
    run_d2rf(&args, envs)?;
    Ok(())
}

/// `d2rf eval -w WS --gt SCENE --json`: the mean scores of the renders of the scene's test cameras.
pub(super) fn eval_mean(ws: &Path, scene: &Path, envs: &[(&str, &str)]) -> Result<serde_json::Value> {
    let path = |p: &Path| p.to_str().map(str::to_string).context("a UTF-8 path");
    let (out, _) = run_d2rf(&["eval".into(), "-w".into(), path(ws)?, "--gt".into(), path(scene)?, "--json".into()], envs)?;
    let mut eval: serde_json::Value = serde_json::from_str(&out).context("parsing d2rf eval --json")?;
    Ok(eval["renders"]["mean"].take())
}

/// Seconds one run of this binary with `args` takes.
fn d2rf(args: &[&str]) -> Result<f64> {
    Ok(run_d2rf(args, &[])?.1)
}

/// A 640×360, 10 s, 30 fps clip (textured pan) made with the worker environment's OpenCV.
fn make_clip(path: &Path) -> Result<()> {
    let env = d2rf_stages::open_python(true)?;
    let code = format!(
        "import cv2, numpy as np\nrng = np.random.default_rng(0)\nbase = cv2.resize((rng.random((120, 220, 3)) * 255).astype(np.uint8), (1100, 600), interpolation=cv2.INTER_CUBIC)\n\
         vw = cv2.VideoWriter({:?}, cv2.VideoWriter_fourcc(*'mp4v'), 30, (640, 360))\nfor i in range(300):\n    vw.write(np.ascontiguousarray(base[100:460, i:i + 640]))\nvw.release()\n",
        path.to_str().context("a UTF-8 path")?
    );
    let o = Command::new(env.layout().python()).args(["-c", &code]).output()?;
    if !o.status.success() {
        bail!("making the bench clip: {}", String::from_utf8_lossy(&o.stderr));
    }
    Ok(())
}

pub fn engine(a: BenchEngineArgs) -> Result<ExitCode> {
    std::fs::create_dir_all(&a.dir)?;
    let clip = a.dir.join("clip640x360_10s.mp4");
    if !clip.exists() {
        make_clip(&clip)?;
    }
    let ws = a.dir.join("ws");
    let (clip_s, ws_s) = (clip.to_str().context("UTF-8 path")?, ws.to_str().context("UTF-8 path")?);
    let run = ["pipeline", "run", clip_s, "-w", ws_s, "--until", "frames", "--set", "frames.max_frames=0", "--set", "frames.long_side=0"];
    // The frames stage on the whole clip (300 frames, full size), forced each time.
    let mut frames = Vec::new();
    for _ in 0..a.repeat.min(3) {
        let mut args = run.to_vec();
        args.extend(["--force", "frames"]);
        frames.push(d2rf(&args)?);
    }
    let noop: Vec<f64> = (0..a.repeat).map(|_| d2rf(&run)).collect::<Result<_>>()?;
    let status: Vec<f64> = (0..a.repeat).map(|_| d2rf(&["pipeline", "status", "-w", ws_s])).collect::<Result<_>>()?;
    let r = json!({
        "frames_stage_300_frames_640x360_s": median(frames),
        "noop_rerun_s": median(noop),
        "status_s": median(status),
        "repeat": a.repeat,
        "goals": {"noop_rerun_s": 0.5, "status_s": 0.2},
    });
    if a.json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        println!("{:<44} {:>9}  goal", "measure (median)", "seconds");
        println!("{:<44} {:>9.3}", "frames stage, 640×360 10 s clip (300 frames)", r["frames_stage_300_frames_640x360_s"].as_f64().unwrap());
        println!("{:<44} {:>9.3}  ≤ 0.5", "no-op rerun of the workspace", r["noop_rerun_s"].as_f64().unwrap());
        println!("{:<44} {:>9.3}  ≤ 0.2", "pipeline status", r["status_s"].as_f64().unwrap());
    }
    Ok(ExitCode::SUCCESS)
}

/// `d2rf bench flow | depth | masks`: the priors' error against time (stages/src/bench_priors.rs).
pub fn priors(what: &str, a: BenchPriorsArgs) -> Result<ExitCode> {
    use d2rf_measure::bench_priors::{bench_depth, bench_flow, bench_masks, PriorsBenchOptions};
    let env = d2rf_stages::open_python(true)?;
    let progress = d2rf_pipeline::ProgressSet::new(!a.json);
    let bar = progress.stage(what);
    let opts = PriorsBenchOptions { scenes: a.scenes.clone(), video: a.video.clone(), ..Default::default() };
    let out = a.out.join(what);
    let r = match what {
        "flow" => bench_flow(&env, &bar, &out, &opts),
        "depth" => bench_depth(&env, &bar, &out, &opts),
        _ => bench_masks(&env, &bar, &out, &opts),
    }?;
    bar.finish();
    if a.json {
        println!("{}", serde_json::to_string_pretty(&r.json)?);
    } else {
        println!("{}", r.table);
    }
    Ok(ExitCode::SUCCESS)
}

/// `d2rf bench suite`: the prior stages over the suite, beside their library baselines, and the
/// model's whole runs on a few of its scenes (`bench_suite_model`).
pub fn suite(a: BenchSuiteArgs) -> Result<ExitCode> {
    use d2rf_measure::bench_suite;
    let half = match a.half.as_str() {
        "all" => None,
        h => Some(serde_json::from_value(json!(h)).map_err(|_| UsageError(format!("--half {h}: expected tuning, check or all")))?),
    };
    if let Some(bad) = a.stages.iter().find(|s| !bench_suite::STAGES.contains(&s.as_str())) {
        return Err(UsageError(format!("--stages {bad}: expected some of {}", bench_suite::STAGES.join(", "))).into());
    }
    let suite = d2rf_measure::synth::load_suite(&a.suite).map_err(|e| UsageError(e.to_string()))?;
    let scenes = bench_suite::select(&suite, half, &a.scenes).map_err(UsageError)?;
    let overrides: Vec<_> = a.set.iter().map(|s| d2rf_pipeline::plan::parse_override(s)).collect::<Result<_, _>>().map_err(|e| UsageError(e.to_string()))?;
    let graph = d2rf_stages::graph();
    let stages: Vec<_> = graph.stages().collect();
    let plan = d2rf_pipeline::Plan::resolve(&stages, &d2rf_stages::presets(), "fast", &overrides, Default::default())
        .map_err(|e| UsageError(e.to_string()))?;
    let params = json!({"flow": plan.stage_params("flow"), "depth": plan.stage_params("depth"), "masks": plan.stage_params("masks"), "sfm": plan.stage_params("sfm"), "analyze": plan.stage_params("analyze")});
    let env = d2rf_stages::open_python(true)?;
    let progress = d2rf_pipeline::ProgressSet::new(!a.json);
    // The model trains on a few scenes (named ones, else the default ones of the half); the
    // other stages measure every selected scene.
    let model = a.stages.iter().any(|s| s == "model");
    let model_scenes: Vec<_> = scenes.iter().filter(|s| !a.scenes.is_empty() || super::bench_suite_model::DEFAULT_SCENES.contains(&s.name.as_str())).cloned().collect();
    if model && model_scenes.is_empty() {
        return Err(UsageError(format!("--stages model: none of its default scenes ({}) is in this half; name the scenes to train with --scene", super::bench_suite_model::DEFAULT_SCENES.join(", "))).into());
    }
    let true_priors = super::bench_suite_model::true_priors(&a.true_priors)?;
    let priors = a.stages.iter().any(|s| s != "model");
    let measured = if priors { scenes.clone() } else { model_scenes.clone() };
    let bar = progress.stage("synth");
    let dirs = bench_suite::prepare_scenes(&measured, &a.dir, &bar)?;
    let twins = if model { super::bench_suite_model::prepare_twins(&model_scenes, &a.dir, &bar)? } else { Vec::new() };
    bar.finish();
    let bar = progress.stage("bench");
    let t0 = Instant::now();
    let rows = bench_suite::run(&env, &measured, &dirs, &a.stages, &params, &a.dir, &bar)?;
    bar.finish();
    let mut model_rows = Vec::new();
    for (scene, twin) in model_scenes.iter().zip(&twins) {
        let dir = &dirs[measured.iter().position(|s| s.name == scene.name).expect("a model scene is measured")];
        model_rows.push(super::bench_suite_model::scene_row(scene, dir, twin.as_deref(), &a.preset, &a.set, &true_priors, &a.dir.join("model")));
    }
    let mut cmd = format!("d2rf bench suite --half {} --stages {}", a.half, a.stages.join(","));
    if model && a.preset != "fast" {
        cmd.push_str(&format!(" --preset {}", a.preset));
    }
    for s in &a.scenes {
        cmd.push_str(&format!(" --scene {s}"));
    }
    if model && true_priors.len() < super::bench_suite_model::PRIORS.len() {
        cmd.push_str(&format!(" --true-priors {}", true_priors.join(",")));
    }
    for s in &a.set {
        cmd.push_str(&format!(" --set {s}"));
    }
    let header = format!(
        "Generated by `{cmd}` ({} scenes, {:.0} s, {} cores{}).",
        measured.len(),
        t0.elapsed().as_secs_f64(),
        std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
        if a.set.is_empty() { String::new() } else { "; the stages' default params with the overrides in the command".into() },
    );
    let mut sections = bench_suite::report(&rows, &header);
    if model {
        let how = format!("{header} Each run is `d2rf pipeline run` with the `{}` preset and the scene's own cameras imported (depth, flow, masks and the analyze decisions estimated), scored by `d2rf eval` on the scene's sharp right views; the trivial answer scores each input frame as the novel view at its time; \"true priors\" is the same run with the scene's true depth, flow and masks (at the run's frames) in place of the estimated ones; the oracle is the same run on the scene's sharp twin; \"of the oracle's gain\" is (full − no-defocus) / (oracle − no-defocus). Seconds are the runs' own build times (their manifests), so a rerun over cached runs re-scores them and keeps their times.", a.preset);
        sections.push(("model", super::bench_suite_model::section(&model_rows, &how)));
    }
    if a.results.as_os_str() != "-" {
        bench_suite::write_results(&a.results, "## Held-out suite", &sections.iter().map(|(k, v)| (format!("suite:{k}"), v.clone())).collect::<Vec<_>>()).with_context(|| format!("writing {}", a.results.display()))?;
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&json!({"rows": rows, "model": model_rows, "params": params}))?);
    } else {
        for (_, md) in &sections {
            println!("{md}");
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// `d2rf bench poses`: SfM on synth scenes against their ground-truth cameras (default sfm params).
pub fn poses(a: BenchPosesArgs) -> Result<ExitCode> {
    let env = d2rf_stages::open_python(true)?;
    let progress = d2rf_pipeline::ProgressSet::new(!a.json);
    let bar = progress.stage("poses");
    let graph = d2rf_stages::graph();
    let params = graph.get("sfm")?.default_params();
    let (json, table) = d2rf_measure::bench_poses::bench_poses(&a.scenes, &env, &params, &a.out, &bar)?;
    bar.finish();
    if a.json {
        println!("{}", serde_json::to_string_pretty(&json)?);
    } else {
        println!("{table}");
    }
    Ok(ExitCode::SUCCESS)
}

/// Single-threaded candle, so `bench model`'s variants can run side by side.
const SINGLE_THREAD: &[(&str, &str)] = &[("D2RF_THREADS", "1")];

/// Runs this binary with `args`, single-threaded: its stdout.
fn d2rf_output(args: &[String]) -> Result<String> {
    Ok(run_d2rf(args, SINGLE_THREAD)?.0)
}

pub(super) fn read_json(path: &Path) -> Result<serde_json::Value> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}

/// One trained and scored run of `d2rf bench model`: `variant` trained with `train.seed = seed`.
fn model_variant(a: &crate::cli::BenchModelArgs, variant: &str, seed: u64, scene: &Path, sharp: &Path) -> Result<serde_json::Value> {
    let ws = a.dir.join(format!("ws-{variant}-seed{seed}"));
    let src = if variant == "oracle" { sharp } else { scene };
    let mut extra: Vec<String> = vec!["--set".into(), format!("train.seed={seed}")];
    if !matches!(variant, "full" | "oracle") {
        extra.extend(["--ablation".into(), variant.to_string()]);
    }
    for s in &a.set {
        extra.extend(["--set".into(), s.clone()]);
    }
    run_with_cameras(&src.join("video.mp4"), &src.join("transforms.json"), &ws, &a.preset, &extra, SINGLE_THREAD)?;
    // The oracle is scored against the same sharp right views as every other variant.
    let m = eval_mean(&ws, scene, SINGLE_THREAD)?;
    let train = read_json(&super::tools::current_artifact(&ws, "train")?.join("summary.json"))?;
    // Timings are the builds' run facts, in the manifests.
    let train_run = read_json(&super::tools::current_artifact(&ws, "train")?.join("manifest.json"))?["run"].take();
    let render_run = read_json(&super::tools::current_artifact(&ws, "render")?.join("manifest.json"))?["run"].take();
    Ok(json!({
        "variant": variant, "seed": seed,
        "psnr": m["psnr"], "ssim": m["ssim"], "psnr_dynamic": m["psnr_dynamic"], "ssim_dynamic": m["ssim_dynamic"],
        "train_s": train_run["seconds"], "s_per_step": train_run["seconds_per_step"], "steps": train["step"],
        "peak_rss_mib": train_run["peak_rss_mib"], "render_s_per_frame": render_run["seconds_per_frame"],
        "workspace": ws,
    }))
}

/// The columns of `d2rf bench model`'s table: each run's, and their means over seeds.
const MODEL_COLUMNS: [&str; 8] = ["psnr", "ssim", "psnr_dynamic", "ssim_dynamic", "train_s", "s_per_step", "render_s_per_frame", "peak_rss_mib"];

/// The mean of each column over a variant's runs that succeeded (None where none did).
fn model_mean(variant: &str, runs: &[serde_json::Value]) -> serde_json::Value {
    let ok: Vec<&serde_json::Value> = runs.iter().filter(|r| r["variant"] == variant && r.get("error").is_none()).collect();
    let mut m = serde_json::Map::new();
    m.insert("variant".into(), json!(variant));
    m.insert("runs".into(), json!(ok.len()));
    for c in MODEL_COLUMNS {
        let v: Vec<f64> = ok.iter().filter_map(|r| r[c].as_f64()).collect();
        m.insert(c.into(), if v.is_empty() { serde_json::Value::Null } else { json!(v.iter().sum::<f64>() / v.len() as f64) });
    }
    serde_json::Value::Object(m)
}

/// `d2rf bench model`: every variant on the main synth scene, once per training seed, then the
/// goals' differences of the means.
pub fn model(a: crate::cli::BenchModelArgs) -> Result<ExitCode> {
    const KNOWN: [&str; 7] = ["full", "no-layered", "no-kernel-opt", "no-static", "no-cross-time", "no-defocus", "oracle"];
    if let Some(v) = a.variants.iter().find(|v| !KNOWN.contains(&v.as_str())) {
        return Err(super::UsageError(format!("unknown variant `{v}` (one of {})", KNOWN.join(", "))).into());
    }
    if a.train_seeds.is_empty() {
        return Err(super::UsageError("--train-seeds needs at least one seed".into()).into());
    }
    std::fs::create_dir_all(&a.dir)?;
    let (scene, sharp) = (a.dir.join("scene"), a.dir.join("scene-sharp"));
    let seed = a.seed.to_string();
    for (dir, extra) in [(&scene, None), (&sharp, Some("--sharp"))] {
        if !dir.join("scene.json").exists() {
            let mut args = vec!["synth".to_string(), dir.to_str().context("a UTF-8 path")?.to_string(), "--seed".into(), seed.clone()];
            args.extend(extra.map(str::to_string));
            d2rf_output(&args)?;
        }
    }
    let t0 = Instant::now();
    // Seed-major, so every variant's first seed finishes before any second one; popped from the back.
    let jobs: Vec<(&str, u64)> = a.train_seeds.iter().flat_map(|&s| a.variants.iter().map(move |v| (v.as_str(), s))).collect();
    let queue = std::sync::Mutex::new(jobs.iter().copied().enumerate().rev().collect::<Vec<_>>());
    let results = std::sync::Mutex::new(vec![None; jobs.len()]);
    std::thread::scope(|s| {
        for _ in 0..a.jobs.max(1) {
            s.spawn(|| loop {
                let Some((i, (v, seed))) = queue.lock().expect("queue").pop() else { break };
                let r = model_variant(&a, v, seed, &scene, &sharp);
                if !a.json {
                    match &r {
                        Ok(r) => eprintln!("{v} (seed {seed}): {:.2} dB after {:.0} s", r["psnr"].as_f64().unwrap_or(f64::NAN), r["train_s"].as_f64().unwrap_or(f64::NAN)),
                        Err(e) => eprintln!("{v} (seed {seed}): failed: {e:#}"),
                    }
                }
                results.lock().expect("results")[i] = Some(r.map_err(|e| format!("{e:#}")));
            });
        }
    });
    let runs: Vec<serde_json::Value> = results
        .into_inner()
        .expect("results")
        .into_iter()
        .zip(&jobs)
        .map(|(r, (v, seed))| match r {
            Some(Ok(j)) => j,
            Some(Err(e)) => json!({"variant": v, "seed": seed, "error": e}),
            None => json!({"variant": v, "seed": seed, "error": "not run"}),
        })
        .collect();
    let means: Vec<serde_json::Value> = a.variants.iter().map(|v| model_mean(v, &runs)).collect();
    let psnr = |name: &str| means.iter().find(|r| r["variant"] == name).and_then(|r| r["psnr"].as_f64());
    let gap = |x: &str, y: &str| Some(psnr(x)? - psnr(y)?);
    let report = json!({
        "preset": a.preset, "set": a.set, "train_seeds": a.train_seeds, "wall_s": t0.elapsed().as_secs_f64(),
        "runs": runs, "variants": means,
        "full_minus_no_defocus_db": gap("full", "no-defocus"), "oracle_minus_full_db": gap("oracle", "full"),
        "goals": {"full_minus_no_defocus_db": ">= 1.5", "oracle_minus_full_db": "<= 1.0", "train_s": "<= 2700"},
    });
    std::fs::write(a.dir.join("results.json"), serde_json::to_vec_pretty(&report)?)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(ExitCode::SUCCESS);
    }
    let f = |v: &serde_json::Value, d: usize| v.as_f64().map(|x| format!("{x:.d$}")).unwrap_or_else(|| "-".into());
    println!("{:<22} {:>7} {:>6} {:>9} {:>9} {:>8} {:>7} {:>9} {:>9}", "variant", "PSNR", "SSIM", "PSNR(dyn)", "SSIM(dyn)", "train s", "s/step", "render s", "peak MiB");
    let row = |name: String, r: &serde_json::Value| {
        println!(
            "{name:<22} {:>7} {:>6} {:>9} {:>9} {:>8} {:>7} {:>9} {:>9}",
            f(&r["psnr"], 2), f(&r["ssim"], 3), f(&r["psnr_dynamic"], 2), f(&r["ssim_dynamic"], 3),
            f(&r["train_s"], 0), f(&r["s_per_step"], 3), f(&r["render_s_per_frame"], 2), f(&r["peak_rss_mib"], 0)
        )
    };
    for r in &runs {
        let name = format!("{} (seed {})", r["variant"].as_str().unwrap_or("?"), r["seed"]);
        match r["error"].as_str() {
            Some(e) => println!("{name:<22} failed: {e}"),
            None => row(name, r),
        }
    }
    if a.train_seeds.len() > 1 {
        for m in &means {
            row(format!("{} (mean of {})", m["variant"].as_str().unwrap_or("?"), m["runs"]), m);
        }
    }
    println!("full − no-defocus: {} dB (goal ≥ +1.5); oracle − full: {} dB (goal ≤ 1.0)", f(&report["full_minus_no_defocus_db"], 2), f(&report["oracle_minus_full_db"], 2));
    println!("results: {}", a.dir.join("results.json").display());
    Ok(ExitCode::SUCCESS)
}
