//! The run report: one self-contained HTML page per workspace (`d2rf report`, and
//! `results/report.html` after every run).
//!
//! | section | read from (the current artifact of) | shown when |
//! |---|---|---|
//! | frames and renders | frames `frames/`, render `renders/ depth/ static/ dynamic/` | a render exists |
//! | videos | render `spiral_frames/`, `results/*.mp4` | a render exists |
//! | cameras | poses (else sfm) `transforms.json`, `points.ply` | poses exist |
//! | priors | depth `preview/`, flow `flow_preview/`, masks `preview/` | any of them exists |
//! | scene analysis | analyze `decisions.json` (any shape: shown as tables) | an analyze artifact exists |
//! | training | train `train_log.jsonl`, `summary.json` | a train artifact exists |
//! | lens | train `summary.json` `lens`, else `model/model.json` `config.kernel.lens` | a thin lens was fitted or held |
//! | evaluation | `<workspace>/eval/metrics.json` (written by `d2rf eval -w`) | the run was scored |
//! | plots | `<workspace>/plots/*.svg` (benchmarks' time-against-error plots) | such files exist |
//! | stages | each stage's `manifest.json`; the run's outcomes (built / reused) | always |
//!
//! Images are inlined as PNG data URIs, downscaled to a long side of [`THUMB`] px; plots are
//! inline SVG drawn in [`svg`]. The page loads nothing from the network and runs no script.
//! The engine knows no stage names; these readers do, as `results.rs` does.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use d2rf_pipeline::{Outcome, RunReport, Workspace};
use serde::Serialize;
use serde_json::Value;

pub mod html;
mod sections;
pub mod png;
pub mod svg;

pub use sections::eval_metrics_path;

/// The long side of inlined images, in pixels.
pub const THUMB: u32 = 320;

/// What `d2rf report --json` prints: where the page went and what it holds.
#[derive(Debug, Serialize)]
pub struct Written {
    pub path: PathBuf,
    pub bytes: usize,
    pub sections: Vec<String>,
}

/// What the sections read: the workspace, each stage's current artifact, and where the page
/// will sit (for relative links to `results/`).
pub struct Sources<'a> {
    pub ws: &'a Workspace,
    /// The stages in pipeline order.
    pub stages: Vec<String>,
    /// The outcomes and freshness of the run that just ended, or of `status` for a plain `d2rf report`.
    pub run: Option<&'a RunReport>,
    /// Whether `run` is a run (outcomes) or a status (freshness only).
    pub is_run: bool,
    /// The folder the page is written into.
    pub page_dir: PathBuf,
    /// The results folder the videos are linked in (the staged set during a run).
    pub results_dir: PathBuf,
}

impl Sources<'_> {
    /// The current artifact directory of `stage`, if it has one.
    pub fn artifact(&self, stage: &str) -> Option<PathBuf> {
        self.ws.pointer(stage).map(|p| self.ws.artifact_dir(&p)).filter(|d| d.is_dir())
    }

    /// A JSON file inside a stage's artifact.
    pub fn json(&self, stage: &str, file: &str) -> Option<Value> {
        read_json(&self.artifact(stage)?.join(file))
    }
}

pub(crate) fn read_json(path: &Path) -> Option<Value> {
    serde_json::from_slice(&std::fs::read(path).ok()?).ok()
}

/// Builds the page for `ws` and writes it to `out` (atomically: a temporary file renamed).
pub fn write(src: &Sources, out: &Path) -> Result<Written> {
    let sections = sections::all(src);
    let plan = src.ws.read_plan();
    let input = plan.as_ref().and_then(|p| p.files.get("video")).map(|p| p.display().to_string()).unwrap_or_else(|| "—".into());
    let preset = plan.as_ref().map(|p| p.preset.clone()).unwrap_or_else(|| "—".into());
    let name = src.ws.root.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "run".into());
    let mut subtitle = format!(
        "workspace <code>{}</code> · input <code>{}</code> · preset <b>{}</b> · d2rf {}",
        html::escape(&src.ws.root.display().to_string()),
        html::escape(&input),
        html::escape(&preset),
        env!("CARGO_PKG_VERSION")
    );
    if preset == "smoke" {
        subtitle.push_str(r#"<br><span class="note">preset smoke is for tests: its model is tiny and its render a meaningless image.</span>"#);
    }
    let page = html::page(&format!("d2rf report: {name}"), &subtitle, &sections);
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let tmp = out.with_extension(format!("html.tmp-{}", std::process::id()));
    std::fs::write(&tmp, page.as_bytes()).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, out).with_context(|| format!("writing {}", out.display()))?;
    Ok(Written { path: out.to_path_buf(), bytes: page.len(), sections: sections.into_iter().map(|(_, h, _)| h).collect() })
}

/// "built 3.2 s" / "reused" / "fresh" for the stage table.
pub(crate) fn outcome_text(o: &Outcome) -> String {
    match o {
        Outcome::Reused { after_rebuild_of } if !after_rebuild_of.is_empty() => format!("reused (cache hit: {} rebuilt, same content)", after_rebuild_of.join(", ")),
        Outcome::Reused { .. } => "reused (cache hit)".into(),
        Outcome::WouldBuild => "would build".into(),
        Outcome::Built { seconds } => format!("built in {seconds:.1} s"),
        Outcome::Failed { error } => format!("FAILED: {error}"),
        Outcome::Skipped { because } => format!("skipped: {because}"),
        Outcome::NotRequested => "—".into(),
    }
}
