//! One module per command group; each turns parsed arguments into library calls.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, Result};
use d2rf_pipeline::{Plan, PythonProvider, Runner, RunReport, Workspace};

use crate::cli::{BenchCmd, CacheCmd, Cli, Command, PipelineCmd, PlanArgs, StageCmd};

mod bench;
mod bench_scaling;
mod bench_step;
mod bench_suite_model;
mod bench_tradeoff;
mod cache;
mod completions;
mod doctor;
mod pipeline;
mod report;
mod stage;
mod tools;

/// Input the command could not accept (exit code 2).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct UsageError(pub String);

/// The `--cache` of this invocation (`D2RF_CACHE`), if given.
static CACHE: std::sync::OnceLock<Option<PathBuf>> = std::sync::OnceLock::new();

pub(crate) fn cache_dir() -> Option<&'static Path> {
    CACHE.get().and_then(|c| c.as_deref())
}

/// Opens (creating) a workspace with this invocation's `--cache`, else the one it recorded.
pub(crate) fn open_or_create(path: &Path) -> Result<Workspace> {
    Workspace::open(path, cache_dir()).with_context(|| format!("opening the workspace {}", path.display()))
}

pub fn dispatch(cli: Cli) -> Result<ExitCode> {
    let _ = CACHE.set(cli.cache.clone());
    match cli.command {
        Command::Pipeline(PipelineCmd::Run(a)) => pipeline::run(a),
        Command::Pipeline(PipelineCmd::Status(a)) => pipeline::status(a),
        Command::Pipeline(PipelineCmd::Batch(a)) => pipeline::batch(a),
        Command::Stage(StageCmd::List(a)) => stage::list(a),
        Command::Stage(StageCmd::Run(a)) => stage::run(a),
        Command::Render(a) => tools::render(a),
        Command::Synth(a) => tools::synth(a),
        Command::Import(a) => tools::import(a),
        Command::Export(a) => tools::export(a),
        Command::Eval(a) => tools::eval(a),
        Command::Cache(CacheCmd::Gc(a)) => cache::gc(a),
        Command::Cache(CacheCmd::Verify(a)) => cache::verify(a),
        Command::Bench(BenchCmd::Engine(a)) => bench::engine(a),
        Command::Bench(BenchCmd::Poses(a)) => bench::poses(a),
        Command::Bench(BenchCmd::Flow(a)) => bench::priors("flow", a),
        Command::Bench(BenchCmd::Depth(a)) => bench::priors("depth", a),
        Command::Bench(BenchCmd::Masks(a)) => bench::priors("masks", a),
        Command::Bench(BenchCmd::Model(a)) => bench::model(a),
        Command::Bench(BenchCmd::Suite(a)) => bench::suite(a),
        Command::Bench(BenchCmd::Step(a)) => bench_step::step(a),
        Command::Bench(BenchCmd::Tradeoff(a)) => bench_tradeoff::tradeoff(a),
        Command::Bench(BenchCmd::Scaling(a)) => bench_scaling::scaling(a),
        Command::Doctor(a) => doctor::run(a),
        Command::Report(a) => report::run(a),
        Command::BatchSummary(a) => pipeline::merge_summaries(a),
        Command::Completions(a) => completions::run(a),
    }
}

/// The Python side as the environment variables say (`D2RF_HOME`, `D2RF_PYTHON`).
pub fn python_provider(install: bool) -> PythonProvider {
    PythonProvider::new(d2rf_stages::WORKERS, d2rf_stages::python_layout(), install)
}

pub fn tool_versions() -> BTreeMap<String, String> {
    [("d2rf".to_string(), env!("CARGO_PKG_VERSION").to_string())].into()
}

/// `--config FILE` then `--set` overrides, parsed.
fn overrides(plan: &PlanArgs) -> Result<Vec<(String, serde_json::Value)>> {
    let mut out = Vec::new();
    if let Some(path) = &plan.config {
        let path = &existing(path, "--config")?;
        let text = std::fs::read_to_string(path).map_err(|e| UsageError(format!("--config {}: {e}", path.display())))?;
        let doc: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| UsageError(format!("{}: not JSON: {e}", path.display())))?;
        let obj = doc
            .as_object()
            .ok_or_else(|| UsageError(format!("{}: expected an object of \"stage.key\": value", path.display())))?;
        for (k, v) in obj {
            out.push((k.clone(), v.clone()));
        }
    }
    if let Some(a) = &plan.ablation {
        out.push(("train.ablation".into(), serde_json::Value::String(a.clone())));
    }
    for s in &plan.set {
        out.push(d2rf_pipeline::plan::parse_override(s)?);
    }
    Ok(out)
}

/// An input path made absolute, or a clear error if it is not there or is an empty file.
pub(crate) fn existing(path: &Path, what: &str) -> Result<PathBuf> {
    let meta = std::fs::metadata(path).map_err(|e| match e.kind() {
        std::io::ErrorKind::NotFound => UsageError(format!("{what} {}: no such file or folder", path.display())),
        _ => UsageError(format!("{what} {}: {e}", path.display())),
    })?;
    if meta.is_file() && meta.len() == 0 {
        return Err(UsageError(format!("{what} {}: empty file", path.display())).into());
    }
    path.canonicalize().with_context(|| format!("resolving {}", path.display()))
}

/// An existing workspace, opened (never created: a missing one is a usage error).
pub(crate) fn open_workspace(path: &Path) -> Result<Workspace> {
    if !Workspace::exists(path) {
        return Err(UsageError(format!("{}: not a d2rf workspace (run `d2rf pipeline run` first)", path.display())).into());
    }
    open_or_create(path)
}

/// An ONNX model is a protobuf `ModelProto` whose first field is `ir_version` (field 1, varint:
/// byte 0x08); anything else (a text file, a PyTorch checkpoint, a zip) is refused up front.
fn check_onnx(path: &Path, flag: &str) -> Result<()> {
    let mut head = [0u8; 1];
    let read = std::fs::File::open(path).and_then(|mut f| std::io::Read::read_exact(&mut f, &mut head));
    match read {
        Ok(()) if head[0] == 0x08 => Ok(()),
        Ok(()) => Err(UsageError(format!("{flag} {}: not an ONNX model (an ONNX file starts with its ir_version field)", path.display())).into()),
        Err(e) => Err(UsageError(format!("{flag} {}: {e}", path.display())).into()),
    }
}

/// Resolves a plan from arguments for `input`.
fn resolve_plan(input: &Path, plan: &PlanArgs) -> Result<Plan> {
    let mut files = BTreeMap::new();
    files.insert("video".to_string(), existing(input, "input")?);
    for (name, p) in [("poses", &plan.poses), ("depth_model", &plan.depth_model), ("flow_model", &plan.flow_model), ("seg_model", &plan.seg_model)] {
        if let Some(p) = p {
            let flag = format!("--{}", name.replace('_', "-"));
            let path = existing(p, &flag)?;
            // Read and checked in full now, so a bad file fails before the first stage runs.
            if name == "poses" {
                d2rf_stages::common::cameras::Cameras::read_any(&path).map_err(|e| UsageError(format!("{flag} {e}")))?;
            } else {
                check_onnx(&path, &flag)?;
            }
            files.insert(name.to_string(), path);
        }
    }
    let graph = d2rf_stages::graph();
    let stages: Vec<_> = graph.stages().collect();
    Ok(Plan::resolve(&stages, &d2rf_stages::presets(), &plan.preset, &overrides(plan)?, files)?)
}

/// The human-readable table of a run (`status = false`) or of `status` (no outcome column), in
/// 100 columns: a long state is cut (`--json` has it whole), the artifact is named by stage,
/// version and the start of its key.
fn print_report(report: &RunReport, workspace: &Workspace, status: bool) {
    let width = if status { 68 } else { 55 };
    if status {
        println!("{:<8} {:<width$} artifact", "stage", "state");
    } else {
        println!("{:<8} {:<width$} {:<12} artifact", "stage", "state", "outcome");
    }
    for s in &report.stages {
        let outcome = match &s.outcome {
            d2rf_pipeline::Outcome::Reused { .. } => "reused".to_string(),
            d2rf_pipeline::Outcome::WouldBuild => "would build".to_string(),
            d2rf_pipeline::Outcome::Built { seconds } => format!("built {seconds:.1}s"),
            d2rf_pipeline::Outcome::Failed { .. } => "FAILED".to_string(),
            d2rf_pipeline::Outcome::Skipped { .. } => "skipped".to_string(),
            d2rf_pipeline::Outcome::NotRequested => "-".to_string(),
        };
        // The artifact in use now (for a stale stage, the one it would replace).
        let artifact = workspace.pointer(&s.stage).map(|p| format!("{}-v{}/{}", p.stage, p.version, &p.key.0[..8])).unwrap_or_else(|| "-".into());
        let mut state = s.freshness.to_string();
        if state.chars().count() > width {
            state = state.chars().take(width - 1).collect::<String>() + "…";
        }
        if status {
            println!("{:<8} {state:<width$} {artifact}", s.stage);
        } else {
            println!("{:<8} {state:<width$} {outcome:<12} {artifact}", s.stage);
        }
    }
    for s in &report.stages {
        match &s.outcome {
            d2rf_pipeline::Outcome::Failed { error } => eprintln!("error: stage {}: {error}", s.stage),
            d2rf_pipeline::Outcome::Skipped { because } => eprintln!("note: stage {} skipped: {because}", s.stage),
            d2rf_pipeline::Outcome::Reused { after_rebuild_of } if !after_rebuild_of.is_empty() => {
                println!("note: stage {} reused: inputs unchanged after rebuild of {}", s.stage, after_rebuild_of.join(", "))
            }
            _ => {}
        }
    }
}

fn runner<'a>(graph: &'a d2rf_pipeline::Graph, ws: &'a Workspace, python: &'a PythonProvider, progress: &'a d2rf_pipeline::ProgressSet) -> Runner<'a> {
    Runner { graph, workspace: ws, python, progress, tool_versions: tool_versions() }
}
