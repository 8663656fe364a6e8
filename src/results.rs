//! `<workspace>/results/`: the current outputs of a run under plain names.
//!
//! ```text
//! results/                 a symlink to state/results-<stamp>/, swapped atomically
//!   frames/                the working frames (frames artifact)
//!   renders/               sharp renders at the training cameras (render artifact)
//!   depth/ static/ dynamic/  depth preview and the static/dynamic decomposition
//!   spiral.mp4 time_sweep.mp4   (or spiral_frames/, time_sweep_frames/ when no ffmpeg was found)
//!   cameras/transforms.json  cameras/poses_bounds.npy  cameras/points.ply   (poses artifact)
//!   report.html            the run report (`crate::report`), written into the set before it is published
//! ```
//!
//! Each entry is a relative symlink into the artifact that the workspace's `current/` pointer
//! names, or a copy where the file system refuses links. The whole set is built in a fresh
//! directory and published by renaming one symlink over `results`, so a reader sees either the
//! old set or the new one. The engine knows no stage names; this table does.

use std::fs;
use std::path::{Component, Path, PathBuf};

use anyhow::{Context, Result};
use d2rf_pipeline::{RunReport, Workspace};

/// (name under `results/`, stage, path inside that stage's artifact). Missing files are skipped.
const ENTRIES: &[(&str, &str, &str)] = &[
    ("frames", "frames", "frames"),
    ("renders", "render", "renders"),
    ("depth", "render", "depth"),
    ("static", "render", "static"),
    ("dynamic", "render", "dynamic"),
    ("spiral.mp4", "render", "spiral.mp4"),
    ("time_sweep.mp4", "render", "time_sweep.mp4"),
    ("cameras/transforms.json", "poses", "transforms.json"),
    ("cameras/poses_bounds.npy", "poses", "poses_bounds.npy"),
    ("cameras/points.ply", "poses", "points.ply"),
];

/// The run report's name inside `results/`.
pub const REPORT: &str = "report.html";

/// Used when the render stage wrote PNG frames instead of an MP4.
const VIDEO_FALLBACKS: &[(&str, &str)] = &[("spiral.mp4", "spiral_frames"), ("time_sweep.mp4", "time_sweep_frames")];

/// Rebuilds `<workspace>/results/` from the current artifacts, with the run report
/// (`report.html`, see `crate::report`) of `run`, the outcomes of the run that just ended.
/// Returns its path, or `None` when no stage has produced anything to show yet.
pub fn publish(ws: &Workspace, run: Option<&RunReport>) -> Result<Option<PathBuf>> {
    let artifact = |stage: &str| {
        let p = ws.pointer(stage).or_else(|| if stage == "poses" { ws.pointer("sfm") } else { None })?;
        Some(ws.artifact_dir(&p))
    };
    let mut links: Vec<(String, PathBuf)> = Vec::new();
    for (name, stage, rel) in ENTRIES {
        let Some(dir) = artifact(stage) else { continue };
        let mut target = dir.join(rel);
        if !target.exists() {
            match VIDEO_FALLBACKS.iter().find(|(mp4, _)| mp4 == name) {
                Some((_, frames)) if dir.join(frames).is_dir() => {
                    links.push((frames.to_string(), dir.join(frames)));
                    continue;
                }
                _ => continue,
            }
        }
        if let Ok(t) = target.canonicalize() {
            target = t;
        }
        links.push((name.to_string(), target));
    }
    if links.is_empty() {
        return Ok(None);
    }

    let state = ws.root.join("state");
    let stamp = format!("results-{}-{}", std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0), std::process::id());
    let staged = state.join(&stamp);
    fs::create_dir_all(&staged).with_context(|| format!("creating {}", staged.display()))?;
    for (name, target) in &links {
        let at = staged.join(name);
        let parent = at.parent().expect("an entry has a parent");
        fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
        if symlink(&relative_to(parent, target), &at).is_err() {
            copy_all(target, &at).with_context(|| format!("copying {} to {}", target.display(), at.display()))?;
        }
    }
    // The report is part of the set; a report that cannot be written costs the run nothing.
    let stages: Vec<String> = d2rf_stages::graph().stages().map(|s| s.name().to_string()).collect();
    let sources = crate::report::Sources { ws, stages, run, is_run: true, page_dir: staged.clone(), results_dir: staged.clone() };
    if let Err(e) = crate::report::write(&sources, &staged.join(REPORT)) {
        eprintln!("warning: the run report was not written: {e:#}");
    }

    let results = ws.root.join("results");
    let link = state.join(format!("{stamp}.link"));
    if symlink(Path::new("state").join(&stamp).as_path(), &link).is_ok() {
        if fs::rename(&link, &results).is_err() {
            // `results` is a real directory (an earlier set of copies): rename cannot replace it.
            fs::remove_dir_all(&results).with_context(|| format!("removing {}", results.display()))?;
            fs::rename(&link, &results).with_context(|| format!("replacing {}", results.display()))?;
        }
    } else {
        // No symlinks here at all: the staged directory itself becomes `results`.
        let _ = fs::remove_dir_all(&results);
        fs::rename(&staged, &results).with_context(|| format!("replacing {}", results.display()))?;
    }
    remove_old_sets(&state, &stamp);
    Ok(Some(results))
}

/// Removes the earlier `state/results-*` sets (the one named `keep` is the current one).
fn remove_old_sets(state: &Path, keep: &str) {
    let Ok(entries) = fs::read_dir(state) else { return };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if name.starts_with("results-") && name != keep {
            let is_link = e.file_type().is_ok_and(|t| t.is_symlink());
            let _ = if is_link { fs::remove_file(e.path()) } else { fs::remove_dir_all(e.path()) };
        }
    }
}

/// `target` as seen from directory `from`: relative when both share a prefix, so a workspace can
/// be moved with its results; absolute otherwise (a shared `--cache` on another tree).
pub(crate) fn relative_to(from: &Path, target: &Path) -> PathBuf {
    let from: Vec<Component> = from.components().collect();
    let to: Vec<Component> = target.components().collect();
    let common = from.iter().zip(&to).take_while(|(a, b)| a == b).count();
    if common <= 1 {
        return target.to_path_buf();
    }
    let mut rel = PathBuf::new();
    for _ in common..from.len() {
        rel.push("..");
    }
    for c in &to[common..] {
        rel.push(c);
    }
    rel
}

#[cfg(unix)]
fn symlink(target: &Path, at: &Path) -> std::io::Result<()> {
    std::os::unix::fs::symlink(target, at)
}

#[cfg(windows)]
fn symlink(target: &Path, at: &Path) -> std::io::Result<()> {
    // Relative targets resolve against the link's own directory, as on Unix.
    let resolved = at.parent().map(|p| p.join(target)).unwrap_or_else(|| target.to_path_buf());
    if resolved.is_dir() {
        std::os::windows::fs::symlink_dir(target, at)
    } else {
        std::os::windows::fs::symlink_file(target, at)
    }
}

fn copy_all(from: &Path, to: &Path) -> std::io::Result<()> {
    if from.is_dir() {
        fs::create_dir_all(to)?;
        for e in fs::read_dir(from)? {
            let e = e?;
            copy_all(&e.path(), &to.join(e.file_name()))?;
        }
        Ok(())
    } else {
        fs::copy(from, to).map(|_| ())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn relative_targets_climb_to_the_common_prefix() {
        assert_eq!(relative_to(Path::new("/ws/state/r1"), Path::new("/ws/cache/render-v1/k/renders")), PathBuf::from("../../cache/render-v1/k/renders"));
        assert_eq!(relative_to(Path::new("/ws/state/r1/cameras"), Path::new("/ws/cache/poses-v1/k/transforms.json")), PathBuf::from("../../../cache/poses-v1/k/transforms.json"));
        assert_eq!(relative_to(Path::new("/ws/state"), Path::new("/other/x")), PathBuf::from("/other/x"));
    }
}
