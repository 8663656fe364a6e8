//! The poses benchmark on `d2rf synth` scenes (ignored by default: minutes, not a test).
//!
//! `D2RF_PYTHON=/work/devvenv/bin/python cargo test --release -p d2rf-stages --test poses_bench -- --ignored --nocapture`
//! Env: `POSES_BENCH_SIZES="192x108,480x270"`, `POSES_BENCH_FRAMES=24`, `POSES_BENCH_OUT=/tmp/poses-bench`,
//! `POSES_BENCH_SCENES=dir1,dir2` (existing scene folders instead of synthesising).

use std::path::PathBuf;

use d2rf_pipeline::{Progress, PythonEnv, PythonLayout};
use d2rf_measure::bench_poses::bench_poses;
use d2rf_measure::synth::{generate, SynthOptions};
use serde_json::json;

#[test]
#[ignore]
fn poses_bench() {
    let py = std::env::var_os("D2RF_PYTHON").map(PathBuf::from).unwrap_or_else(|| PathBuf::from("/work/devvenv/bin/python"));
    let out = PathBuf::from(std::env::var("POSES_BENCH_OUT").unwrap_or_else(|_| "/tmp/poses-bench".into()));
    std::fs::create_dir_all(&out).unwrap();
    let home = out.join("home");
    let layout = PythonLayout::resolve(&d2rf_stages::WORKERS, &home, Some(py));
    let env = PythonEnv::open(&d2rf_stages::WORKERS, layout, false, &Progress::hidden()).unwrap();
    let scenes: Vec<PathBuf> = match std::env::var("POSES_BENCH_SCENES") {
        Ok(s) => s.split(',').map(PathBuf::from).collect(),
        Err(_) => {
            let frames: usize = std::env::var("POSES_BENCH_FRAMES").ok().and_then(|v| v.parse().ok()).unwrap_or(24);
            let sizes = std::env::var("POSES_BENCH_SIZES").unwrap_or_else(|_| "192x108,480x270".into());
            let mut v = Vec::new();
            for size in sizes.split(',') {
                let (w, h) = size.split_once('x').unwrap();
                let (w, h): (u32, u32) = (w.parse().unwrap(), h.parse().unwrap());
                for seed in [0u64, 1] {
                    let dir = out.join(format!("synth-{w}x{h}-s{seed}"));
                    if !dir.join("transforms.json").exists() {
                        let opts = SynthOptions { seed, frames, width: w, height: h, video: false, supersample: if w > 300 { 1 } else { 3 }, ..Default::default() };
                        let t = std::time::Instant::now();
                        generate(&opts, &dir, &|_, _| {}).unwrap();
                        eprintln!("synth {} in {:.1}s", dir.display(), t.elapsed().as_secs_f64());
                    }
                    v.push(dir);
                }
            }
            v
        }
    };
    let params = std::env::var("POSES_BENCH_PARAMS").ok().map(|s| serde_json::from_str(&s).unwrap()).unwrap_or(json!({}));
    let (report, table) = bench_poses(&scenes, &env, &params, &out.join("runs"), &Progress::hidden()).unwrap();
    std::fs::write(out.join("report.json"), serde_json::to_string_pretty(&report).unwrap()).unwrap();
    println!("{table}");
}
