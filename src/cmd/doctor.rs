//! `d2rf doctor`: what this installation has, and what it lacks.

use std::process::ExitCode;

use anyhow::Result;
use d2rf_pipeline::python::Interpreter;
use d2rf_pipeline::{Progress, ProgressSet, PythonEnv, PythonLayout};
use serde_json::{json, Value};

use crate::cli::DoctorArgs;

pub fn run(a: DoctorArgs) -> Result<ExitCode> {
    let layout = d2rf_stages::python_layout();
    let mut report = json!({
        "d2rf": env!("CARGO_PKG_VERSION"),
        "home": PythonLayout::default_home(),
        "interpreter": match layout.interpreter { Interpreter::Managed(_) => "managed", Interpreter::External(_) => "D2RF_PYTHON" },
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
        print!("{}", people(&layout, &report, ok));
    }
    Ok(if ok { ExitCode::SUCCESS } else { ExitCode::from(crate::EXIT_FAILED) })
}

/// What `doctor` found, for a person: what is there, what is missing, what to do.
fn people(layout: &PythonLayout, report: &Value, ok: bool) -> String {
    let mut out = String::new();
    let mut line = |k: &str, v: String| out.push_str(&format!("{k:<12} {v}\n"));
    let build = if cfg!(feature = "cuda") { "with CUDA (--set train.device=cuda)" } else { "CPU only (build with --features cuda for a GPU)" };
    line("d2rf", format!("{} — {build}", env!("CARGO_PKG_VERSION")));
    line("home", format!("{} (set D2RF_HOME to move it)", PythonLayout::default_home().display()));
    let python = report.get("python");
    let version = python.and_then(|p| p["python"].as_str()).map(|v| format!("Python {v}, ")).unwrap_or_default();
    let interpreter = match &layout.interpreter {
        Interpreter::Managed(p) => format!("{version}the environment d2rf manages: {}", p.display()),
        Interpreter::External(p) => format!("{version}your own (D2RF_PYTHON): {}", p.display()),
    };
    line("python", interpreter);
    if !layout.is_installed() {
        line("", "not set up yet: the first run creates it (about a minute), or run `d2rf doctor --install`".into());
    }
    if let Some(v) = python.and_then(|p| p["versions"].as_object()) {
        let pkgs: Vec<String> = v.iter().map(|(k, v)| format!("{k} {}", v.as_str().unwrap_or("?"))).collect();
        for (i, chunk) in pkgs.chunks(3).enumerate() {
            line(if i == 0 { "packages" } else { "" }, chunk.join(", "));
        }
    }
    if let Some(m) = python.and_then(|p| p["missing"].as_object()) {
        for (k, v) in m {
            line("missing", format!("{k}: {}", v.as_str().unwrap_or("?")));
        }
    }
    if let Some(p) = python {
        line("ffmpeg", p["ffmpeg"].as_str().map(str::to_string).unwrap_or_else(|| "not found: the spiral and time-sweep videos need it (set D2RF_FFMPEG)".into()));
    }
    if let Some(e) = report.get("python_error").and_then(Value::as_str) {
        line("problem", e.to_string());
    }
    line("status", if ok { "ready".into() } else { "not ready: see above".into() });
    out
}
