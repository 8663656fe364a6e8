//! `d2rf stage list` and `d2rf stage run`.

use std::collections::BTreeSet;
use std::process::ExitCode;

use anyhow::{Context, Result};
use d2rf_pipeline::{ProgressSet, RunRequest, WorkspaceLock};
use serde_json::json;

use super::{open_workspace, print_report, python_provider, runner, UsageError};
use crate::cli::{JsonFlag, StageRunArgs};

pub fn list(a: JsonFlag) -> Result<ExitCode> {
    let graph = d2rf_stages::graph();
    if a.json {
        let rows: Vec<_> = graph
            .stages()
            .map(|s| json!({"name": s.name(), "version": s.version(), "inputs": s.inputs(), "files": s.file_inputs(), "python": s.uses_python(), "about": s.about(), "params": s.default_params()}))
            .collect();
        println!("{}", serde_json::to_string_pretty(&rows)?);
    } else {
        println!("{:<8} {:<4} {:<28} about", "stage", "ver", "inputs");
        for s in graph.stages() {
            println!("{:<8} v{:<3} {:<28} {}", s.name(), s.version(), s.inputs().join(", "), s.about());
        }
    }
    Ok(ExitCode::SUCCESS)
}

pub fn run(a: StageRunArgs) -> Result<ExitCode> {
    let graph = d2rf_stages::graph();
    graph.get(&a.stage)?;
    open_workspace(&a.workspace)?;
    let _lock = WorkspaceLock::acquire(&a.workspace, a.wait, &format!("d2rf stage run {}", a.stage))?;
    let ws = open_workspace(&a.workspace)?;
    let mut plan = ws.read_plan().ok_or_else(|| UsageError(format!("{}: the workspace has no plan.json", a.workspace.display())))?;
    if !a.set.is_empty() {
        // The plan's own overrides, then these: resolved once, recorded in the workspace (one
        // entry per key, however often a stage is rerun).
        let mut overrides: Vec<(String, serde_json::Value)> = plan.overrides.iter().filter_map(|o| d2rf_pipeline::plan::parse_override(o).ok()).collect();
        for s in &a.set {
            overrides.push(d2rf_pipeline::plan::parse_override(s)?);
        }
        let stages: Vec<_> = graph.stages().collect();
        plan = d2rf_pipeline::Plan::resolve(&stages, &d2rf_stages::presets(), &plan.preset, &overrides, plan.files.clone())?;
    }
    ws.write_plan(&plan)?;
    let python = python_provider(true);
    let progress = ProgressSet::new(!a.json);
    let req = RunRequest {
        only: Some(a.stage.clone()),
        force: if a.force { BTreeSet::from([a.stage.clone()]) } else { BTreeSet::new() },
        jobs: 1,
        verify: a.verify,
        ..Default::default()
    };
    let r = runner(&graph, &ws, &python, &progress);
    let report = r.run(&plan, &req);
    let status = r.status(&plan);
    let results = crate::results::publish(&ws, Some(&report)).context("publishing results/")?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&json!({"run": report, "status": status, "results": results}))?);
    } else {
        print_report(&report, &ws, false);
        let stale: Vec<String> = status
            .stages
            .iter()
            .filter(|s| graph.dependants(&a.stage).contains(&s.stage) && !s.freshness.is_fresh())
            .map(|s| format!("{} ({})", s.stage, s.freshness))
            .collect();
        let rebuilt = matches!(report.get(&a.stage).map(|r| &r.outcome), Some(d2rf_pipeline::Outcome::Built { .. }));
        if !stale.is_empty() {
            println!("dependants now: {}", stale.join("; "));
        } else if rebuilt && !graph.dependants(&a.stage).is_empty() {
            println!("dependants fresh: inputs unchanged after rebuild of {}", a.stage);
        }
        if results.is_some() {
            println!("results: {}/", a.workspace.join("results").display());
            println!("report:  {}", a.workspace.join("results").join(crate::results::REPORT).display());
        }
    }
    Ok(if report.failed() { ExitCode::from(crate::EXIT_FAILED) } else { ExitCode::SUCCESS })
}
