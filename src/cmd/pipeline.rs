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
    let p = demo_path();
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

/// The workspace `pipeline run INPUT` uses when none is given: runs/<stem of INPUT>, runs/demo
/// for the bundled demo.
fn default_workspace(input: &Path) -> PathBuf {
    PathBuf::from("runs").join(stem(input))
}

fn demo_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/demo/video.mp4")
}

pub fn run(a: RunArgs) -> Result<ExitCode> {
    let input = match &a.input {
        Some(p) => p.clone(),
        None => demo_video()?,
    };
    let workspace = a.workspace.clone().unwrap_or_else(|| default_workspace(&input));
    let graph = d2rf_stages::graph();
    for s in a.force.iter().chain(a.until.iter()) {
        graph.get(s)?;
    }
    let plan = resolve_plan(&input, &a.plan)?;
    let _lock = if a.dry_run { None } else { Some(WorkspaceLock::acquire(&workspace, a.wait, &format!("d2rf pipeline run {}", input.display()))?) };
    let ws = Workspace::open(&workspace, super::cache_dir()).context("opening the workspace")?;
    let python = python_provider(true);
    let progress = ProgressSet::new(!a.json);
    let req = RunRequest { until: a.until.clone(), force: a.force.iter().cloned().collect::<BTreeSet<_>>(), only: None, dry_run: a.dry_run, jobs: a.jobs, verify: a.verify };
    let before = ws.read_plan();
    if !a.dry_run {
        ws.write_plan(&plan)?;
    }
    let dropped = dropped_overrides(&plan, before.as_ref());
    if !dropped.is_empty() {
        progress.println(&format!(
            "note: the workspace's last plan also had --set {}; this run's plan comes from its own arguments (give them again to keep them)",
            dropped.join(" ")
        ));
    }
    let report = runner(&graph, &ws, &python, &progress).run(&plan, &req);
    let results = if a.dry_run { None } else { crate::results::publish(&ws, Some(&report)).context("publishing results/")? };
    if a.json {
        println!("{}", serde_json::to_string_pretty(&json!({"workspace": ws.root, "plan": plan, "report": report, "results": results}))?);
    } else {
        if a.dry_run {
            print_changes(&plan, before.as_ref());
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

/// `--dry-run`: what this plan changes against the workspace's (the whole plan is behind `--json`).
fn print_changes(plan: &d2rf_pipeline::Plan, before: Option<&d2rf_pipeline::Plan>) {
    let Some(before) = before else {
        println!("plan: preset {} for a new workspace (the whole plan: --json)", plan.preset);
        for o in &plan.overrides {
            println!("  --set {o}");
        }
        return;
    };
    let changes = plan.changes(before);
    if changes.is_empty() {
        println!("plan: preset {}, the same as the workspace's last plan", plan.preset);
    } else {
        println!("plan: preset {}; changes from the workspace's last plan:", plan.preset);
    }
    for c in changes {
        println!("  {c}");
    }
}

/// Overrides of the workspace's last plan (e.g. from `stage run --set`) that this run's
/// arguments do not give again: the run's plan comes from its own arguments, so they are dropped.
fn dropped_overrides(plan: &d2rf_pipeline::Plan, before: Option<&d2rf_pipeline::Plan>) -> Vec<String> {
    let key = |o: &String| o.split_once('=').map(|(k, _)| k.to_string()).unwrap_or_default();
    let given: BTreeSet<String> = plan.overrides.iter().map(key).collect();
    before.map(|b| b.overrides.iter().filter(|o| !given.contains(&key(o))).cloned().collect()).unwrap_or_default()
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
    let path = a.workspace.clone().unwrap_or_else(|| default_workspace(&a.input.clone().unwrap_or_else(demo_path)));
    let ws = open_workspace(&path)?;
    let plan = ws.read_plan().ok_or_else(|| UsageError(format!("{}: the workspace has no plan.json", path.display())))?;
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
    if s == "auto" {
        let (i, n, _) = shard_from_env(|k| std::env::var(k).ok())?;
        return Ok((i, n));
    }
    let bad = || UsageError(format!("--shard {s}: expected I/N with 0 ≤ I < N, or auto (from a Slurm, SGE or LSF job array)"));
    let (i, n) = s.split_once('/').ok_or_else(bad)?;
    let (i, n): (usize, usize) = (i.trim().parse().map_err(|_| bad())?, n.trim().parse().map_err(|_| bad())?);
    if n == 0 || i >= n {
        return Err(bad().into());
    }
    Ok((i, n))
}

/// `--shard auto`: (index, count, scheduler) from a job array's environment, 0-based:
/// Slurm (`SLURM_ARRAY_TASK_ID`, `_COUNT`, `_MIN`, `_STEP`), SGE/UGE (`SGE_TASK_ID`, `_FIRST`,
/// `_LAST`, `_STEPSIZE`) or LSF (`LSB_JOBINDEX`, `LSB_JOBINDEX_END`, `LSB_JOBINDEX_STEP`, with
/// indices from 1). A task id that is not a number (SGE's `undefined` outside an array) counts as
/// absent.
pub(crate) fn shard_from_env(get: impl Fn(&str) -> Option<String>) -> Result<(usize, usize, &'static str)> {
    let num = |k: &str| get(k).and_then(|v| v.trim().parse::<i64>().ok());
    let place = |who: &'static str, id: i64, first: i64, step: i64, count: i64| -> Result<(usize, usize, &'static str)> {
        let step = step.max(1);
        let off = id - first;
        if count <= 0 || off < 0 || off % step != 0 || off / step >= count {
            return Err(UsageError(format!("--shard auto: the {who} array task {id} is not one of {count} tasks from {first} by {step}")).into());
        }
        Ok(((off / step) as usize, count as usize, who))
    };
    if let Some(id) = num("SLURM_ARRAY_TASK_ID") {
        let count = num("SLURM_ARRAY_TASK_COUNT").ok_or_else(|| UsageError("--shard auto: SLURM_ARRAY_TASK_ID is set but SLURM_ARRAY_TASK_COUNT is not".into()))?;
        return place("Slurm", id, num("SLURM_ARRAY_TASK_MIN").unwrap_or(0), num("SLURM_ARRAY_TASK_STEP").unwrap_or(1), count);
    }
    if let Some(id) = num("SGE_TASK_ID") {
        let first = num("SGE_TASK_FIRST").unwrap_or(1);
        let step = num("SGE_TASK_STEPSIZE").unwrap_or(1).max(1);
        let last = num("SGE_TASK_LAST").ok_or_else(|| UsageError("--shard auto: SGE_TASK_ID is set but SGE_TASK_LAST is not".into()))?;
        return place("SGE", id, first, step, (last - first) / step + 1);
    }
    if let Some(id) = num("LSB_JOBINDEX").filter(|i| *i > 0) {
        let step = num("LSB_JOBINDEX_STEP").unwrap_or(1).max(1);
        let last = num("LSB_JOBINDEX_END").ok_or_else(|| UsageError("--shard auto: LSB_JOBINDEX is set but LSB_JOBINDEX_END is not".into()))?;
        return place("LSF", id, 1, step, (last - 1) / step + 1);
    }
    Err(UsageError("--shard auto: not inside a job array (no SLURM_ARRAY_TASK_ID, SGE_TASK_ID or LSB_JOBINDEX); give --shard I/N".into()).into())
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
    let all_inputs = inputs.len();
    let shard = a.shard.as_deref().map(parse_shard).transpose()?;
    if let Some((i, n)) = shard {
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
                    let ws = Workspace::open(&workspace, super::cache_dir())?;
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
    let mut summary = json!({"inputs": rows.len(), "failed": failed, "not_started": inputs.len() - rows.len(), "results": rows});
    // Shards of one batch write side by side: one summary each, merged by `d2rf batch-summary`.
    let summary_file = match shard {
        Some((i, n)) => {
            summary["shard"] = json!({"index": i, "count": n, "folder_inputs": all_inputs});
            a.out.join(format!("batch-summary-{i}-of-{n}.json"))
        }
        None => a.out.join("batch-summary.json"),
    };
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    d2rf_pipeline::atomic::write_atomic(&summary_file, &serde_json::to_vec_pretty(&summary)?)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        println!("{:<40} {:<7} {:>8}  error", "input", "result", "seconds");
        for r in &rows {
            let name = r.input.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            println!("{:<40} {:<7} {:>8.1}  {}", name, if r.ok { "ok" } else { "FAILED" }, r.seconds, r.error.as_deref().unwrap_or(""));
        }
        println!("{} of {} succeeded; summary: {}", rows.len() - failed, inputs.len(), summary_file.display());
    }
    Ok(if failed > 0 || rows.len() < inputs.len() { ExitCode::from(crate::EXIT_FAILED) } else { ExitCode::SUCCESS })
}

/// `d2rf batch-summary DIR|FILE…`: the summaries of a batch's shards (or of several batches)
/// merged into one table and `batch-summary.json`; says which shards are missing.
pub fn merge_summaries(a: crate::cli::BatchSummaryArgs) -> Result<ExitCode> {
    let mut files = Vec::new();
    for p in &a.paths {
        let p = existing(p, "summary")?;
        if p.is_dir() {
            let mut found: Vec<PathBuf> = std::fs::read_dir(&p)
                .with_context(|| format!("listing {}", p.display()))?
                .flatten()
                .map(|e| e.path())
                .filter(|f| f.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("batch-summary") && n.ends_with(".json")))
                .collect();
            found.sort();
            if found.is_empty() {
                return Err(UsageError(format!("{}: no batch-summary*.json in it", p.display())).into());
            }
            files.extend(found);
        } else {
            files.push(p);
        }
    }
    let mut rows: Vec<serde_json::Value> = Vec::new();
    let mut shards: std::collections::BTreeMap<usize, BTreeSet<usize>> = Default::default();
    let mut not_started = 0;
    for f in &files {
        let v: serde_json::Value = serde_json::from_slice(&std::fs::read(f).with_context(|| format!("reading {}", f.display()))?)
            .map_err(|e| UsageError(format!("{}: not a batch summary: {e}", f.display())))?;
        let results = v["results"].as_array().ok_or_else(|| UsageError(format!("{}: not a batch summary (no results)", f.display())))?;
        if let (Some(i), Some(n)) = (v["shard"]["index"].as_u64(), v["shard"]["count"].as_u64()) {
            shards.entry(n as usize).or_default().insert(i as usize);
        }
        not_started += v["not_started"].as_u64().unwrap_or(0);
        rows.extend(results.iter().cloned());
    }
    // One row per input: a later success replaces an earlier failure (a rerun shard).
    let mut by_input: std::collections::BTreeMap<String, serde_json::Value> = Default::default();
    let mut duplicates = Vec::new();
    for r in rows {
        let key = r["input"].as_str().unwrap_or_default().to_string();
        match by_input.get(&key) {
            Some(old) if old["ok"] == true && r["ok"] == true => duplicates.push(key.clone()),
            Some(old) if old["ok"] == true => continue,
            _ => {}
        }
        by_input.insert(key, r);
    }
    let missing_shards: Vec<String> = shards
        .iter()
        .flat_map(|(n, seen)| (0..*n).filter(|i| !seen.contains(i)).map(move |i| format!("{i}/{n}")))
        .collect();
    let results: Vec<serde_json::Value> = by_input.into_values().collect();
    let failed = results.iter().filter(|r| r["ok"] != true).count();
    let summary = json!({
        "inputs": results.len(), "failed": failed, "not_started": not_started,
        "summaries": files, "missing_shards": missing_shards, "done_twice": duplicates, "results": results,
    });
    let out = a.out.clone().unwrap_or_else(|| {
        let first = &a.paths[0];
        if first.is_dir() { first.join("batch-summary.json") } else { first.with_file_name("batch-summary.json") }
    });
    d2rf_pipeline::atomic::write_atomic(&out, &serde_json::to_vec_pretty(&summary)?)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        println!("{:<40} {:<7} {:>8}  error", "input", "result", "seconds");
        for r in &results {
            let name = Path::new(r["input"].as_str().unwrap_or_default()).file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            println!("{:<40} {:<7} {:>8.1}  {}", name, if r["ok"] == true { "ok" } else { "FAILED" }, r["seconds"].as_f64().unwrap_or(0.0), r["error"].as_str().unwrap_or(""));
        }
        println!("{} of {} succeeded, from {} summaries; merged: {}", results.len() - failed, results.len(), files.len(), out.display());
        if !missing_shards.is_empty() {
            println!("missing shards: {}", missing_shards.join(", "));
        }
    }
    Ok(if failed > 0 || not_started > 0 || !missing_shards.is_empty() { ExitCode::from(crate::EXIT_FAILED) } else { ExitCode::SUCCESS })
}

#[cfg(test)]
mod tests {
    use super::shard_from_env;

    fn env<'a>(vars: &'a [(&'a str, &'a str)]) -> impl Fn(&str) -> Option<String> + 'a {
        move |k| vars.iter().find(|(n, _)| *n == k).map(|(_, v)| v.to_string())
    }

    #[test]
    fn shards_come_from_each_schedulers_array_variables() {
        let ok = |vars: &[(&str, &str)]| shard_from_env(env(vars)).map_err(|e| e.to_string());
        assert_eq!(ok(&[("SLURM_ARRAY_TASK_ID", "3"), ("SLURM_ARRAY_TASK_COUNT", "4"), ("SLURM_ARRAY_TASK_MIN", "0")]).unwrap(), (3, 4, "Slurm"));
        assert_eq!(ok(&[("SLURM_ARRAY_TASK_ID", "7"), ("SLURM_ARRAY_TASK_COUNT", "4"), ("SLURM_ARRAY_TASK_MIN", "1"), ("SLURM_ARRAY_TASK_STEP", "2")]).unwrap(), (3, 4, "Slurm"));
        assert_eq!(ok(&[("SGE_TASK_ID", "1"), ("SGE_TASK_FIRST", "1"), ("SGE_TASK_LAST", "5"), ("SGE_TASK_STEPSIZE", "1")]).unwrap(), (0, 5, "SGE"));
        assert_eq!(ok(&[("SGE_TASK_ID", "9"), ("SGE_TASK_FIRST", "1"), ("SGE_TASK_LAST", "9"), ("SGE_TASK_STEPSIZE", "4")]).unwrap(), (2, 3, "SGE"));
        assert_eq!(ok(&[("LSB_JOBINDEX", "2"), ("LSB_JOBINDEX_END", "3")]).unwrap(), (1, 3, "LSF"));
        // Not an array job: SGE says "undefined", LSF 0.
        let e = ok(&[("SGE_TASK_ID", "undefined"), ("LSB_JOBINDEX", "0")]).unwrap_err();
        assert!(e.contains("not inside a job array") && e.contains("--shard I/N"), "{e}");
        let e = ok(&[("SLURM_ARRAY_TASK_ID", "5"), ("SLURM_ARRAY_TASK_COUNT", "4")]).unwrap_err();
        assert!(e.contains("task 5 is not one of 4 tasks"), "{e}");
        assert!(ok(&[("SLURM_ARRAY_TASK_ID", "1")]).unwrap_err().contains("SLURM_ARRAY_TASK_COUNT"));
    }
}
