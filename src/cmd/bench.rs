//! `d2rf bench …`: time against error, measured by commands on this machine (medians of repeats).

use std::path::Path;
use std::process::{Command, ExitCode};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use serde_json::json;

use crate::cli::{BenchEngineArgs, BenchPosesArgs, BenchPriorsArgs};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// Runs this very binary with `args`; fails with its stderr when it fails.
fn d2rf(args: &[&str]) -> Result<f64> {
    let exe = std::env::current_exe().context("locating the d2rf binary")?;
    let t0 = Instant::now();
    let o = Command::new(exe).args(args).output().context("running d2rf")?;
    let s = t0.elapsed().as_secs_f64();
    if !o.status.success() {
        bail!("d2rf {} failed: {}", args.join(" "), String::from_utf8_lossy(&o.stderr));
    }
    Ok(s)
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
    use d2rf_stages::bench_priors::{bench_depth, bench_flow, bench_masks, PriorsBenchOptions};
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

/// `d2rf bench poses`: SfM on synth scenes against their ground-truth cameras (default sfm params).
pub fn poses(a: BenchPosesArgs) -> Result<ExitCode> {
    let env = d2rf_stages::open_python(true)?;
    let progress = d2rf_pipeline::ProgressSet::new(!a.json);
    let bar = progress.stage("poses");
    let graph = d2rf_stages::graph();
    let params = graph.get("sfm")?.default_params();
    let (json, table) = d2rf_stages::bench_poses::bench_poses(&a.scenes, &env, &params, &a.out, &bar)?;
    bar.finish();
    if a.json {
        println!("{}", serde_json::to_string_pretty(&json)?);
    } else {
        println!("{table}");
    }
    Ok(ExitCode::SUCCESS)
}
