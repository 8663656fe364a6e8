//! `d2rf report -w WS`: the run report of a workspace as it stands (see `crate::report`).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Result;
use d2rf_pipeline::{ProgressSet, Workspace};

use super::{python_provider, runner, UsageError};
use crate::cli::ReportArgs;

pub fn run(a: ReportArgs) -> Result<ExitCode> {
    if !Workspace::exists(&a.workspace) {
        return Err(UsageError(format!("{}: not a d2rf workspace", a.workspace.display())).into());
    }
    let written = write(&a.workspace, a.out.clone())?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&written)?);
    } else {
        println!("report: {} ({} sections, {} KiB)", written.path.display(), written.sections.len(), written.bytes.div_ceil(1024));
    }
    Ok(ExitCode::SUCCESS)
}

/// Writes the report of `workspace` to `out` (default `<workspace>/results/report.html`, or
/// `<workspace>/report.html` before any run has published results), with each stage's state as
/// `pipeline status` sees it.
pub(crate) fn write(workspace: &std::path::Path, out: Option<PathBuf>) -> Result<crate::report::Written> {
    let ws = super::open_or_create(workspace)?;
    let root = std::path::absolute(&ws.root)?;
    let results = root.join("results");
    let out = out.unwrap_or_else(|| if results.is_dir() { results.join(crate::results::REPORT) } else { root.join(crate::results::REPORT) });
    let out = std::path::absolute(&out)?;
    let graph = d2rf_stages::graph();
    let status = ws.read_plan().map(|plan| {
        let python = python_provider(false);
        let progress = ProgressSet::new(false);
        runner(&graph, &ws, &python, &progress).status(&plan)
    });
    let sources = crate::report::Sources {
        ws: &ws,
        stages: graph.stages().map(|s| s.name().to_string()).collect(),
        run: status.as_ref(),
        is_run: false,
        page_dir: out.parent().map(PathBuf::from).unwrap_or_else(|| root.clone()),
        results_dir: results,
    };
    crate::report::write(&sources, &out)
}
