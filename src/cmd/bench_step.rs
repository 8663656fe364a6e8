//! `d2rf bench step`: where a training step's time goes, and how it scales with threads. Every
//! configuration trains the same short run (`--steps` kernel steps of the preset, the lens learned
//! in the same run) in its own copy of one prepared workspace of the main synth scene, in rotation,
//! `--repeats` times; the table gives medians. The machine's single-thread matrix-product rate is
//! measured in the same run, for the step's achieved rate beside it.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitCode, Stdio};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use d2rf_models::profile::StepProfile;
use serde_json::{json, Value};

use crate::cli::BenchStepArgs;

/// One configuration: the pool's threads and the step's shards of each of `side_by_side` runs.
struct Config {
    name: &'static str,
    threads: usize,
    shards: usize,
    side_by_side: usize,
}

const CONFIGS: [Config; 5] = [
    Config { name: "1 thread, 1 shard", threads: 1, shards: 1, side_by_side: 1 },
    Config { name: "2 threads, 1 shard", threads: 2, shards: 1, side_by_side: 1 },
    Config { name: "1 thread, 2 shards", threads: 1, shards: 2, side_by_side: 1 },
    Config { name: "2 threads, 2 shards", threads: 2, shards: 2, side_by_side: 1 },
    Config { name: "two runs side by side, each 1 thread, 1 shard", threads: 1, shards: 1, side_by_side: 2 },
];

pub fn step(a: BenchStepArgs) -> Result<ExitCode> {
    if a.steps < 2 || a.repeats == 0 {
        return Err(super::UsageError("--steps must be ≥ 2 and --repeats ≥ 1".into()).into());
    }
    let ws = prepare(&a)?;
    let t0 = Instant::now();
    let mut seconds: Vec<Vec<f64>> = vec![Vec::new(); CONFIGS.len()];
    let mut profile = None;
    for rep in 0..a.repeats {
        for (i, c) in CONFIGS.iter().enumerate() {
            let runs: Vec<(PathBuf, Child)> = (0..c.side_by_side)
                .map(|k| {
                    let dir = a.dir.join(format!("run-{i}-{k}"));
                    copy_dir(&ws, &dir)?;
                    let child = train(&a, &dir, c)?;
                    Ok((dir, child))
                })
                .collect::<Result<_>>()?;
            for (dir, child) in runs {
                let o = child.wait_with_output()?;
                if !o.status.success() {
                    bail!("training in {} failed: {}", dir.display(), String::from_utf8_lossy(&o.stderr));
                }
                let run = super::bench::read_json(&super::tools::current_artifact(&dir, "train")?.join("manifest.json"))?["run"].take();
                let p = serde_json::from_value::<StepProfile>(run["profile"].clone()).context("the manifest's profile")?;
                seconds[i].push(step_seconds(&p).context("the profile has no steps")?);
                if i == 0 && rep == 0 {
                    profile = Some(p);
                }
                std::fs::remove_dir_all(&dir).with_context(|| format!("removing {}", dir.display()))?;
            }
        }
    }
    let profile = profile.context("no profile")?;
    let gemm = gemm_rates()?;
    let torch = match &a.torch {
        Some(python) => Some(torch_twin(&a, python, &profile)?),
        None => None,
    };
    let medians: Vec<f64> = seconds.iter().map(|s| super::bench::median(s.clone())).collect();
    let report = json!({
        "preset": a.preset, "steps": a.steps, "repeats": a.repeats, "wall_s": t0.elapsed().as_secs_f64(),
        "configs": CONFIGS.iter().zip(&seconds).zip(&medians).map(|((c, s), m)| json!({
            "name": c.name, "threads": c.threads, "shards": c.shards, "side_by_side": c.side_by_side, "s_per_step": s, "median": m,
        })).collect::<Vec<_>>(),
        "profile": profile, "gemm_gflops": gemm, "torch_twin": torch,
    });
    std::fs::write(a.dir.join("results.json"), serde_json::to_vec_pretty(&report)?)?;
    let md = markdown(&a, &report, &profile, &medians);
    if a.results.as_os_str() != "-" {
        d2rf_measure::bench_suite::write_results(&a.results, "## Where the step's time goes", &[("step", md.clone())]).with_context(|| format!("writing {}", a.results.display()))?;
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!("{md}");
    }
    Ok(ExitCode::SUCCESS)
}

/// The steps' own mean wall time: not the run's end (its checkpoint and model export), which a
/// short run would weigh a hundred times more than a full one does.
fn step_seconds(p: &StepProfile) -> Option<f64> {
    p.phases.iter().find(|x| x.name == "step" && x.calls > 0).map(|x| x.seconds / x.calls as f64)
}

/// The main synth scene's workspace with every input of `train` built (ground-truth cameras).
fn prepare(a: &BenchStepArgs) -> Result<PathBuf> {
    let (scene, ws) = (a.dir.join("scene"), a.dir.join("ws"));
    let s = |p: &Path| p.to_str().map(str::to_string).context("a UTF-8 path");
    if !scene.join("scene.json").exists() {
        super::bench::run_d2rf(&["synth", &s(&scene)?, "--seed", "1"], &[])?;
    }
    let run = ["pipeline", "run", &s(&scene.join("video.mp4"))?, "-w", &s(&ws)?, "--poses", &s(&scene.join("transforms.json"))?, "--preset", &a.preset, "--until", "analyze"];
    super::bench::run_d2rf(&run, &[])?;
    super::bench::run_d2rf(&["stage", "run", "poses", "-w", &s(&ws)?], &[])?;
    Ok(ws)
}

/// Starts the short training of `c` in workspace `dir`.
fn train(a: &BenchStepArgs, dir: &Path, c: &Config) -> Result<Child> {
    let exe = std::env::current_exe().context("locating the d2rf binary")?;
    let mut cmd = Command::new(exe);
    cmd.args(["stage", "run", "train", "-w"]).arg(dir).arg("--force");
    for set in [
        format!("train.iterations={}", a.steps),
        "train.kernel_start=0".into(),
        "train.kernel.lens_fit.steps=0".into(),
        format!("train.checkpoint_every={}", a.steps),
        format!("train.shards={}", c.shards),
    ] {
        cmd.args(["--set", &set]);
    }
    cmd.env("D2RF_THREADS", c.threads.to_string()).env("D2RF_PROFILE", "1").stdout(Stdio::null()).stderr(Stdio::piped());
    cmd.spawn().context("starting a training")
}

/// The PyTorch twin (`examples/bench/torch_twin.py`) of the recorded first step, on one thread.
fn torch_twin(a: &BenchStepArgs, python: &Path, profile: &StepProfile) -> Result<Value> {
    let ops = a.dir.join("first-step.json");
    std::fs::write(&ops, serde_json::to_vec(&profile.first_step)?)?;
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/bench/torch_twin.py");
    let samples = d2rf_models::TrainConfig::preset(&a.preset)?.samples;
    let o = Command::new(python)
        .arg(&script)
        .arg(&ops)
        .args(["--samples", &samples.to_string(), "--threads", "1", "--steps", &a.steps.to_string()])
        .output()
        .with_context(|| format!("running {}", python.display()))?;
    if !o.status.success() {
        bail!("{} {} failed: {}", python.display(), script.display(), String::from_utf8_lossy(&o.stderr));
    }
    serde_json::from_slice(&o.stdout).context("parsing the twin's JSON")
}

/// GFLOP/s of candle's single-thread matrix product at the decoder's shape and at 512².
fn gemm_rates() -> Result<Value> {
    use candle_core::{Device, Tensor};
    let rate = |m: usize, k: usize, n: usize| -> Result<f64> {
        let a = Tensor::ones((m, k), candle_core::DType::F32, &Device::Cpu)?;
        let b = Tensor::ones((k, n), candle_core::DType::F32, &Device::Cpu)?;
        let flops = 2.0 * (m * k * n) as f64;
        let reps = ((2e9 / flops) as usize).max(3);
        let mut times = Vec::new();
        for _ in 0..5 {
            let t = Instant::now();
            for _ in 0..reps {
                a.matmul(&b)?;
            }
            times.push(t.elapsed().as_secs_f64() / reps as f64);
        }
        Ok(flops / super::bench::median(times) / 1e9)
    };
    Ok(json!({"decoder_16384x32x64": rate(16384, 32, 64)?, "square_512": rate(512, 512, 512)?}))
}

fn markdown(a: &BenchStepArgs, report: &Value, profile: &StepProfile, medians: &[f64]) -> String {
    let phase = |name: &str| profile.phases.iter().find(|p| p.name == name).map_or(0.0, |p| p.seconds);
    let steps = profile.phases.iter().find(|p| p.name == "step").map_or(1, |p| p.calls).max(1) as f64;
    let step_s = phase("step") / steps;
    let mut md = format!(
        "Generated by `d2rf bench step --preset {} --steps {} --repeats {}` ({:.0} s, {} cores): a kernel step of the preset \
         (kernel on, lens learned, hard-mined rays) in each configuration, {} steps per run, medians of {} runs; a run's s/step \
         is its steps' mean wall time (its end, a checkpoint and the model's export, excluded).\n\n",
        a.preset, a.steps, a.repeats, report["wall_s"].as_f64().unwrap_or(0.0),
        std::thread::available_parallelism().map_or(1, |n| n.get()), a.steps, a.repeats
    );
    md.push_str("| configuration | s/step | vs 1 thread, 1 shard |\n|---|---|---|\n");
    for (c, m) in CONFIGS.iter().zip(medians) {
        md.push_str(&format!("| {} | {m:.3} | {:.2}× the time |\n", c.name, m / medians[0]));
    }
    if let Some(t) = report.get("torch_twin").filter(|t| !t.is_null()) {
        let f = |k: &str| t[k].as_f64().map_or("—".to_string(), |x| format!("{x:.3}"));
        md.push_str(&format!(
            "| PyTorch twin (`examples/bench/torch_twin.py`, torch {}), 1 thread, eager | {} | |\n| the same, `torch.compile` | {} | |\n",
            t["torch"].as_str().unwrap_or("?"), f("eager_s"), f("compiled_s")
        ));
    }
    md.push_str(&format!(
        "\nPhases of the first 1-thread, 1-shard run ({:.0} ms per step in all; nested phases indented, a phase's share is of the step):\n\n| phase | ms/step | share | calls/step |\n|---|---|---|---|\n",
        step_s * 1e3
    ));
    const ORDER: [(&str, bool); 11] = [
        ("sampling", false), ("forward", false), ("centre renders", true), ("kernel renders", true), ("loss terms", true),
        ("decoder matmuls", true), ("plane lookup", true), ("backward", false), ("plane lookup backward", true),
        ("gradient sum and norm", false), ("adam", false),
    ];
    for (name, nested) in ORDER {
        if let Some(p) = profile.phases.iter().find(|p| p.name == name) {
            let indent = if nested { "&nbsp;&nbsp;" } else { "" };
            md.push_str(&format!("| {indent}{name} | {:.1} | {:.0} % | {:.0} |\n", p.seconds / steps * 1e3, 100.0 * p.seconds / phase("step"), p.calls as f64 / steps));
        }
    }
    let fwd = profile.forward_matmul_flops as f64 / steps;
    let g = &report["gemm_gflops"];
    md.push_str(&format!(
        "\nThe decoders' matrix products: {:.2} GFLOP per step forward, ≈ {:.2} with their backward (×3); the step achieves \
         {:.1} GFLOP/s of them, the products alone {:.1} GFLOP/s forward. candle's single-thread product on this machine, \
         same run: {:.1} GFLOP/s at the decoder's shape (16384×32 · 32×64), {:.1} at 512².\n",
        fwd / 1e9, 3.0 * fwd / 1e9, 3.0 * fwd / step_s / 1e9, fwd / (phase("decoder matmuls") / steps) / 1e9,
        g["decoder_16384x32x64"].as_f64().unwrap_or(0.0), g["square_512"].as_f64().unwrap_or(0.0)
    ));
    md
}

fn copy_dir(from: &Path, to: &Path) -> Result<()> {
    if to.exists() {
        std::fs::remove_dir_all(to).with_context(|| format!("removing {}", to.display()))?;
    }
    std::fs::create_dir_all(to)?;
    for e in std::fs::read_dir(from)? {
        let e = e?;
        let (src, dst) = (e.path(), to.join(e.file_name()));
        let ft = e.file_type()?;
        if ft.is_dir() {
            copy_dir(&src, &dst)?;
        } else if ft.is_symlink() {
            std::os::unix::fs::symlink(std::fs::read_link(&src)?, &dst)?;
        } else {
            std::fs::copy(&src, &dst).with_context(|| format!("copying {}", src.display()))?;
        }
    }
    Ok(())
}
