//! `d2rf pipeline run | status | batch`.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Mutex;

use anyhow::{Context, Result};
use d2rf_pipeline::{ProgressSet, RunRequest, Workspace, WorkspaceLock};
use serde::Serialize;
use serde_json::json;

use super::{existing, open_workspace, print_report, python_provider, resolve_plan, runner, UsageError};
use crate::cli::{BatchArgs, RunArgs, StatusArgs};

/// The demo clip shipped in `examples/demo/` (found next to the sources of this build).
fn demo_video() -> Result<PathBuf> {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/demo/video.mp4");
    if p.exists() {
        Ok(p)
    } else {
        Err(UsageError(format!("no INPUT given and the bundled demo {} is not there; pass a video or image folder", p.display())).into())
    }
}

fn stem(input: &Path) -> String {
    let s = input.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "run".into());
    if s == "video" {
        // examples/demo/video.mp4 → runs/demo: the folder says more than the file name.
        if let Some(parent) = input.parent().and_then(|p| p.file_name()) {
            return parent.to_string_lossy().into_owned();
        }
    }
    s
}

pub fn run(a: RunArgs) -> Result<ExitCode> {
    let input = match &a.input {
        Some(p) => p.clone(),
        None => demo_video()?,
    };
    let workspace = a.workspace.clone().unwrap_or_else(|| PathBuf::from("runs").join(stem(&input)));
    let graph = d2rf_stages::graph();
    for s in a.force.iter().chain(a.until.iter()) {
        graph.get(s)?;
    }
    let plan = resolve_plan(&input, &a.plan)?;
    let _lock = if a.dry_run { None } else { Some(WorkspaceLock::acquire(&workspace, a.wait, &format!("d2rf pipeline run {}", input.display()))?) };
    let ws = Workspace::open(&workspace, a.cache.as_deref()).context("opening the workspace")?;
    let python = python_provider(true);
    let progress = ProgressSet::new(!a.json);
    let req = RunRequest { until: a.until.clone(), force: a.force.iter().cloned().collect::<BTreeSet<_>>(), only: None, dry_run: a.dry_run, jobs: a.jobs, verify: a.verify };
    if !a.dry_run {
        ws.write_plan(&plan)?;
    }
    let report = runner(&graph, &ws, &python, &progress).run(&plan, &req);
    let results = if a.dry_run { None } else { crate::results::publish(&ws, Some(&report)).context("publishing results/")? };
    if a.json {
        println!("{}", serde_json::to_string_pretty(&json!({"workspace": ws.root, "plan": plan, "report": report, "results": results}))?);
    } else {
        if a.dry_run {
            println!("plan (preset {}):", plan.preset);
            println!("{}", serde_json::to_string_pretty(&plan)?);
        }
        print_report(&report, &ws, false);
        print_decisions(&ws);
        if results.is_some() {
            // As the user named the workspace (relative stays relative).
            println!("results: {}/", workspace.join("results").display());
            println!("report:  {}", workspace.join("results").join(crate::results::REPORT).display());
        }
    }
    Ok(if report.failed() { ExitCode::from(crate::EXIT_FAILED) } else { ExitCode::SUCCESS })
}

/// The analyze stage's decisions of the workspace's current artifact, one line each.
fn print_decisions(ws: &Workspace) {
    let Some(dir) = ws.pointer("analyze").map(|p| ws.artifact_dir(&p)) else { return };
    if let Ok(d) = d2rf_stages::analyze::Decisions::read(&dir) {
        for d in &d.all {
            println!("decision {} {} ({}): {}", d.name, d.value, d.setting, d.reason);
        }
    }
}

pub fn status(a: StatusArgs) -> Result<ExitCode> {
    let ws = open_workspace(&a.workspace)?;
    let plan = ws.read_plan().ok_or_else(|| UsageError(format!("{}: the workspace has no plan.json", a.workspace.display())))?;
    let graph = d2rf_stages::graph();
    let python = python_provider(false);
    let progress = ProgressSet::new(false);
    let report = runner(&graph, &ws, &python, &progress).status(&plan);
    if a.json {
        println!("{}", serde_json::to_string_pretty(&json!({"workspace": ws.root, "report": report}))?);
    } else {
        print_report(&report, &ws, true);
        print_decisions(&ws);
    }
    Ok(ExitCode::SUCCESS)
}

const VIDEO_EXTS: &[&str] = &["mp4", "mov", "avi", "mkv", "webm", "m4v", "mpg", "mpeg", "wmv"];

/// Inputs of a batch folder: video files and sub-folders (image sequences), sorted by name.
fn batch_inputs(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).with_context(|| format!("listing {}", dir.display()))? {
        let p = e?.path();
        let is_video = p.extension().and_then(|x| x.to_str()).is_some_and(|x| VIDEO_EXTS.contains(&x.to_ascii_lowercase().as_str()));
        if is_video || p.is_dir() {
            out.push(p);
        }
    }
    out.sort();
    Ok(out)
}

fn parse_shard(s: &str) -> Result<(usize, usize)> {
    let bad = || UsageError(format!("--shard {s}: expected I/N with 0 ≤ I < N"));
    let (i, n) = s.split_once('/').ok_or_else(bad)?;
    let (i, n): (usize, usize) = (i.trim().parse().map_err(|_| bad())?, n.trim().parse().map_err(|_| bad())?);
    if n == 0 || i >= n {
        return Err(bad().into());
    }
    Ok((i, n))
}

#[derive(Debug, Serialize)]
struct BatchRow {
    input: PathBuf,
    workspace: PathBuf,
    ok: bool,
    seconds: f64,
    error: Option<String>,
}

pub fn batch(a: BatchArgs) -> Result<ExitCode> {
    let dir = existing(&a.dir, "batch folder")?;
    if !dir.is_dir() {
        return Err(UsageError(format!("batch folder {}: not a folder", a.dir.display())).into());
    }
    let mut inputs = batch_inputs(&dir)?;
    if let Some(s) = &a.shard {
        let (i, n) = parse_shard(s)?;
        inputs = inputs.into_iter().enumerate().filter(|(k, _)| k % n == i).map(|(_, p)| p).collect();
    }
    if inputs.is_empty() {
        return Err(UsageError(format!("{}: no videos or image folders to process", a.dir.display())).into());
    }
    let graph = d2rf_stages::graph();
    let python = python_provider(true);
    let progress = ProgressSet::new(!a.json);
    let next = AtomicUsize::new(0);
    let stop = AtomicBool::new(false);
    let rows: Mutex<Vec<BatchRow>> = Mutex::new(Vec::new());
    let keep_going = a.keep_going && !a.fail_fast;
    std::thread::scope(|scope| {
        for _ in 0..a.jobs.max(1) {
            scope.spawn(|| loop {
                let k = next.fetch_add(1, Ordering::SeqCst);
                if k >= inputs.len() || stop.load(Ordering::SeqCst) {
                    break;
                }
                let input = &inputs[k];
                let workspace = a.out.join(stem(input));
                let t0 = std::time::Instant::now();
                let result = (|| -> Result<()> {
                    let plan = resolve_plan(input, &a.plan)?;
                    let _lock = WorkspaceLock::acquire(&workspace, false, &format!("d2rf pipeline batch {}", input.display()))?;
                    let ws = Workspace::open(&workspace, a.cache.as_deref())?;
                    ws.write_plan(&plan)?;
                    let req = RunRequest { until: a.until.clone(), jobs: 1, ..Default::default() };
                    let report = runner(&graph, &ws, &python, &progress).run(&plan, &req);
                    crate::results::publish(&ws, Some(&report)).context("publishing results/")?;
                    let errors: Vec<String> = report
                        .stages
                        .iter()
                        .filter_map(|s| match &s.outcome {
                            d2rf_pipeline::Outcome::Failed { error } => Some(error.clone()),
                            _ => None,
                        })
                        .collect();
                    if errors.is_empty() {
                        Ok(())
                    } else {
                        Err(anyhow::anyhow!(errors.join("; ")))
                    }
                })();
                let ok = result.is_ok();
                if !ok && !keep_going {
                    stop.store(true, Ordering::SeqCst);
                }
                progress.println(&format!("{}: {}", input.display(), if ok { "ok" } else { "FAILED" }));
                rows.lock().expect("rows").push(BatchRow {
                    input: input.clone(),
                    workspace,
                    ok,
                    seconds: t0.elapsed().as_secs_f64(),
                    error: result.err().map(|e| format!("{e:#}")),
                });
            });
        }
    });
    let mut rows = rows.into_inner().expect("rows");
    rows.sort_by(|x, y| x.input.cmp(&y.input));
    let failed = rows.iter().filter(|r| !r.ok).count();
    let summary = json!({"inputs": rows.len(), "failed": failed, "not_started": inputs.len() - rows.len(), "results": rows});
    std::fs::create_dir_all(&a.out)?;
    std::fs::write(a.out.join("batch-summary.json"), serde_json::to_vec_pretty(&summary)?)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        println!("{:<40} {:<7} {:>8}  error", "input", "result", "seconds");
        for r in &rows {
            let name = r.input.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            println!("{:<40} {:<7} {:>8.1}  {}", name, if r.ok { "ok" } else { "FAILED" }, r.seconds, r.error.as_deref().unwrap_or(""));
        }
        println!("{} of {} succeeded; summary: {}", rows.len() - failed, inputs.len(), a.out.join("batch-summary.json").display());
    }
    Ok(if failed > 0 || rows.len() < inputs.len() { ExitCode::from(crate::EXIT_FAILED) } else { ExitCode::SUCCESS })
}
