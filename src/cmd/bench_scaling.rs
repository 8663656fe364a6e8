//! `d2rf bench scaling`: how time and peak memory grow with pixels and frames, for preprocessing
//! (frames → analyze, COLMAP included), training (a short run of each phase, its per-step time
//! carried to the preset's step counts) and rendering (each training view), on the main scene
//! made at several sizes; and what that says at the paper's 940×360 × 100 frames.

use std::io::Read;
use std::path::Path;
use std::process::{Command, ExitCode, Stdio};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use serde_json::{json, Value};

use super::bench::read_json;
use super::UsageError;
use crate::cli::BenchScalingArgs;

/// Seconds, peak resident memory (MiB) of the process and its descendants, and stdout of one run
/// of this binary with `args`.
fn measured(args: &[String]) -> Result<(f64, f64, String)> {
    let exe = std::env::current_exe().context("locating the d2rf binary")?;
    let t0 = Instant::now();
    let mut child = Command::new(exe).args(args).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().context("running d2rf")?;
    let (mut out, mut err) = (child.stdout.take().expect("piped"), child.stderr.take().expect("piped"));
    let outs = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = out.read_to_string(&mut s);
        s
    });
    let errs = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = err.read_to_string(&mut s);
        s
    });
    // wait4 gives the child's resource use, its waited-for descendants (the workers) included.
    let mut status = 0;
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    let pid = child.id() as libc::pid_t;
    let r = unsafe { libc::wait4(pid, &mut status, 0, &mut usage) };
    let seconds = t0.elapsed().as_secs_f64();
    let (stdout, stderr) = (outs.join().unwrap_or_default(), errs.join().unwrap_or_default());
    if r != pid || !libc::WIFEXITED(status) || libc::WEXITSTATUS(status) != 0 {
        bail!("d2rf {} failed: {stderr}", args.join(" "));
    }
    Ok((seconds, usage.ru_maxrss as f64 / 1024.0, stdout))
}

/// The built seconds of `stages` in a `pipeline run --json` report.
fn built_seconds(report: &Value, stages: &[&str]) -> f64 {
    report["report"]["stages"]
        .as_array()
        .map(|a| a.iter().filter(|s| stages.contains(&s["stage"].as_str().unwrap_or(""))).filter_map(|s| s["seconds"].as_f64()).sum::<f64>() + 0.0)
        .unwrap_or(0.0)
}

pub fn scaling(a: BenchScalingArgs) -> Result<ExitCode> {
    let mut sizes = Vec::new();
    for s in &a.sizes {
        let bad = || UsageError(format!("--sizes {s}: expected WxHxFRAMES, e.g. 480x270x64"));
        let v: Vec<u32> = s.split('x').map(|p| p.parse().map_err(|_| bad())).collect::<Result<_, _>>()?;
        let [w, h, f] = v[..] else { return Err(bad().into()) };
        sizes.push((w, h, f as usize));
    }
    let suite = d2rf_measure::synth::load_suite(&a.suite).map_err(|e| UsageError(e.to_string()))?;
    let main = suite.scenes.iter().find(|s| s.name == "main").context("the suite has no main scene")?;
    let presets = d2rf_stages::presets();
    let graph = d2rf_stages::graph();
    let stages: Vec<_> = graph.stages().collect();
    let plan = d2rf_pipeline::Plan::resolve(&stages, &presets, &a.preset, &[], Default::default())?;
    let train = plan.stage_params("train");
    let (fit_steps, field_steps) = (train["kernel"]["lens_fit"]["steps"].as_u64().unwrap_or(0), train["iterations"].as_u64().unwrap_or(0));
    let path = |p: &Path| p.to_str().map(str::to_string).context("a UTF-8 path");
    let mut rows = Vec::new();
    for &(w, h, frames) in &sizes {
        let name = format!("{w}x{h}x{frames}");
        let scene = a.dir.join("scenes").join(&name);
        let opts = d2rf_measure::synth::SynthOptions { width: w, height: h, frames, video: false, ..main.options.clone() };
        if !scene.join("scene.json").exists() {
            d2rf_measure::synth::generate(&opts, &scene, &|_, _| {})?;
        }
        let ws = a.dir.join("ws").join(&name);
        let _ = std::fs::remove_dir_all(&ws); // a cold run each time: every stage built
        // Frames at their full size, as many as the clip has: the size is what is measured.
        let base: Vec<String> = vec!["pipeline".into(), "run".into(), path(&scene.join("frames"))?, "-w".into(), path(&ws)?, "--preset".into(), a.preset.clone(), "--json".into()];
        let sets = |extra: &[String]| -> Vec<String> {
            let mut v = base.clone();
            for s in [format!("frames.long_side={}", w.max(h)), format!("frames.max_frames={frames}"), "render.video_frames=0".into()].iter().chain(extra) {
                v.extend(["--set".into(), s.clone()]);
            }
            v
        };
        let (pre_s, pre_mib, out) = measured(&[sets(&[]), vec!["--until".into(), "analyze".into()]].concat())?;
        let report: Value = serde_json::from_str(&out).context("parsing pipeline run --json")?;
        let pre_built = built_seconds(&report, &["frames", "flow", "sfm", "depth", "masks", "poses", "analyze"]);
        // A short training of both phases: per-step times and the peak memory.
        let short = [format!("train.kernel.lens_fit.steps={}", a.steps), format!("train.iterations={}", a.steps)];
        let (_, train_mib, _) = measured(&[sets(&short), vec!["--until".into(), "train".into()]].concat())?;
        let artifact = super::tools::current_artifact(&ws, "train")?;
        let facts = read_json(&artifact.join("manifest.json"))?["run"].take();
        let lens_s = facts["lens_fit_seconds"].as_f64().unwrap_or(0.0);
        // No lens fit where the analyze stage's measured lens is held.
        let fit_per_step = (lens_s > 0.0).then(|| lens_s / a.steps as f64);
        let field_per_step = (facts["seconds"].as_f64().unwrap_or(f64::NAN) - lens_s) / a.steps as f64;
        let train_est = fit_per_step.unwrap_or(0.0) * fit_steps as f64 + field_per_step * field_steps as f64;
        let (render_s, render_mib, _) = measured(&sets(&short))?;
        let render_art = super::tools::current_artifact(&ws, "render")?;
        let per_frame = read_json(&render_art.join("manifest.json"))?["run"]["seconds_per_frame"].as_f64();
        eprintln!("{name}: preprocessing {pre_built:.1} s ({pre_mib:.0} MiB), training ~{train_est:.0} s ({train_mib:.0} MiB), render {:.2} s/frame", per_frame.unwrap_or(f64::NAN));
        rows.push(json!({
            "size": name, "width": w, "height": h, "frames": frames, "pixels_x_frames": w as u64 * h as u64 * frames as u64,
            "preprocess_s": pre_built, "preprocess_wall_s": pre_s, "preprocess_peak_mib": pre_mib,
            "lens_fit_s_per_step": fit_per_step, "fields_s_per_step": field_per_step, "train_estimate_s": train_est, "train_peak_mib": train_mib,
            "render_s_per_frame": per_frame, "render_wall_s": render_s, "render_peak_mib": render_mib,
        }));
    }
    let doc = json!({"preset": a.preset, "lens_fit_steps": fit_steps, "field_steps": field_steps, "rows": rows, "paper_size": extrapolate(&rows, 940 * 360 * 100)});
    std::fs::create_dir_all(&a.dir)?;
    std::fs::write(a.dir.join("results.json"), serde_json::to_vec_pretty(&doc)?)?;
    let cmd = format!("d2rf bench scaling --preset {} --sizes {} --steps {}", a.preset, a.sizes.join(","), a.steps);
    let text = table(&doc, &cmd);
    if a.results.as_os_str() != "-" {
        d2rf_measure::bench_suite::write_results(&a.results, "## Scaling with pixels and frames", &[("scaling", text.clone())])?;
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&doc)?);
    } else {
        print!("{text}");
    }
    Ok(ExitCode::SUCCESS)
}

/// Least-squares `y = a + b·x` over the rows' pixels × frames, evaluated at `x` (None with fewer
/// than two sizes).
fn linear_at(rows: &[Value], key: &str, x: f64) -> Option<f64> {
    let pts: Vec<(f64, f64)> = rows.iter().filter_map(|r| Some((r["pixels_x_frames"].as_f64()?, r[key].as_f64()?))).collect();
    if pts.len() < 2 {
        return None;
    }
    let n = pts.len() as f64;
    let (mx, my) = (pts.iter().map(|p| p.0).sum::<f64>() / n, pts.iter().map(|p| p.1).sum::<f64>() / n);
    let sxx: f64 = pts.iter().map(|p| (p.0 - mx).powi(2)).sum();
    if sxx <= 0.0 {
        return None;
    }
    let b = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum::<f64>() / sxx;
    Some(my + b * (x - mx))
}

fn extrapolate(rows: &[Value], x: u64) -> Value {
    let x = x as f64;
    json!({
        "pixels_x_frames": x,
        "preprocess_s": linear_at(rows, "preprocess_s", x),
        "train_peak_mib": linear_at(rows, "train_peak_mib", x),
        "fields_s_per_step": linear_at(rows, "fields_s_per_step", x),
        "render_s_per_frame": linear_at(rows, "render_s_per_frame", x),
    })
}

fn table(doc: &Value, cmd: &str) -> String {
    let f = |v: &Value, d: usize| v.as_f64().map(|x| format!("{x:.d$}")).unwrap_or_else(|| "-".into());
    let mut out = format!(
        "Generated by `{cmd}` ({} cores; the main scene made at each size, frames at full size). Preprocessing is frames → analyze, COLMAP included, built cold; training is the preset's {2} field steps, and its {1} lens-fit steps where the lens is fitted (\"-\": the lens the analyze stage measured is held instead), at the per-step times of a short run of each; peak memory is the largest process's (the workers included).\n\n| size | pixels × frames | preprocessing s | its peak MiB | lens-fit s/step | fields s/step | training s (est.) | training peak MiB | render s/frame | render peak MiB |\n|---|---|---|---|---|---|---|---|---|---|\n",
        std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
        doc["lens_fit_steps"],
        doc["field_steps"]
    );
    for r in doc["rows"].as_array().into_iter().flatten() {
        out += &format!(
            "| {} | {:.1} M | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            r["size"].as_str().unwrap_or("?"),
            r["pixels_x_frames"].as_f64().unwrap_or(0.0) / 1e6,
            f(&r["preprocess_s"], 1),
            f(&r["preprocess_peak_mib"], 0),
            f(&r["lens_fit_s_per_step"], 3),
            f(&r["fields_s_per_step"], 3),
            f(&r["train_estimate_s"], 0),
            f(&r["train_peak_mib"], 0),
            f(&r["render_s_per_frame"], 2),
            f(&r["render_peak_mib"], 0),
        );
    }
    let p = &doc["paper_size"];
    out += &format!(
        "\nA line through these sizes, at the paper's 940×360 × 100 frames (33.8 M): preprocessing ~{} s, fields {} s/step, training peak ~{} MiB, render {} s/frame.\n",
        f(&p["preprocess_s"], 0),
        f(&p["fields_s_per_step"], 3),
        f(&p["train_peak_mib"], 0),
        f(&p["render_s_per_frame"], 2)
    );
    out
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_line_through_the_sizes() {
        let rows: Vec<serde_json::Value> = [(1.0, 3.0), (2.0, 5.0), (4.0, 9.0)].iter().map(|(x, y)| serde_json::json!({"pixels_x_frames": x, "m": y})).collect();
        assert!((super::linear_at(&rows, "m", 10.0).unwrap() - 21.0).abs() < 1e-9);
        assert_eq!(super::linear_at(&rows[..1], "m", 10.0), None);
    }
}
