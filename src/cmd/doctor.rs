//! `d2rf doctor`: what this installation has, and what it lacks.

use std::process::ExitCode;

use anyhow::Result;
use d2rf_pipeline::{Progress, ProgressSet, PythonEnv, PythonLayout};
use serde_json::{json, Value};

use crate::cli::DoctorArgs;

pub fn run(a: DoctorArgs) -> Result<ExitCode> {
    let layout = d2rf_stages::python_layout();
    let mut report = json!({
        "d2rf": env!("CARGO_PKG_VERSION"),
        "home": PythonLayout::default_home(),
        "interpreter": format!("{:?}", layout.interpreter),
        "python_path": layout.python(),
        "venv": layout.venv_dir,
        "installed": layout.is_installed(),
        "fingerprint": layout.fingerprint,
        "cuda_build": cfg!(feature = "cuda"),
    });
    let mut ok = true;
    let progress = ProgressSet::new(!a.json);
    let bar = if a.install && !layout.is_installed() { progress.stage("python") } else { Progress::hidden() };
    match PythonEnv::open(&d2rf_stages::WORKERS, layout.clone(), a.install, &bar) {
        Ok(env) => match env.run_worker("env", &json!({}), &Progress::hidden(), None) {
            Ok(v) => {
                if v.get("missing").and_then(Value::as_object).is_some_and(|m| !m.is_empty()) {
                    ok = false;
                }
                report["python"] = v;
            }
            Err(e) => {
                ok = false;
                report["python_error"] = json!(e.to_string());
            }
        },
        Err(e) => {
            ok = false;
            report["python_error"] = json!(e.to_string());
        }
    }
    bar.finish();
    report["installed"] = json!(layout.is_installed());
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!("d2rf {}", env!("CARGO_PKG_VERSION"));
        println!("home         {}", layout.venv_dir.parent().map(|p| p.display().to_string()).unwrap_or_default());
        println!("interpreter  {:?}", layout.interpreter);
        println!("environment  {}", if layout.is_installed() { "installed" } else { "not installed (d2rf doctor --install)" });
        println!("cuda build   {}", cfg!(feature = "cuda"));
        if let Some(py) = report.get("python") {
            println!("python       {}", py["python"].as_str().unwrap_or("?"));
            if let Some(v) = py["versions"].as_object() {
                for (k, v) in v {
                    println!("  {k:<32} {}", v.as_str().unwrap_or("?"));
                }
            }
            if let Some(m) = py["missing"].as_object() {
                for (k, v) in m {
                    println!("  {k:<32} MISSING: {}", v.as_str().unwrap_or("?"));
                }
            }
            println!("ffmpeg       {}", py["ffmpeg"].as_str().unwrap_or("not found"));
        }
        if let Some(e) = report.get("python_error") {
            println!("problem      {}", e.as_str().unwrap_or_default());
        }
    }
    Ok(if ok { ExitCode::SUCCESS } else { ExitCode::from(crate::EXIT_FAILED) })
}
