//! `d2rf cache gc` and `d2rf cache verify`.

use std::path::Path;
use std::process::ExitCode;

use anyhow::Result;
use d2rf_pipeline::{gc, WorkspaceLock};
use serde_json::json;

use super::open_workspace;
use crate::cli::{CacheGcArgs, CacheVerifyArgs};

fn relative(path: &Path, root: &Path) -> String {
    path.strip_prefix(root).unwrap_or(path).display().to_string()
}

pub fn gc(a: CacheGcArgs) -> Result<ExitCode> {
    open_workspace(&a.workspace)?;
    let _lock = WorkspaceLock::acquire(&a.workspace, false, "d2rf cache gc")?;
    let ws = open_workspace(&a.workspace)?;
    let r = gc::collect(&ws, a.keep)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&json!({"tmp": r.tmp, "artifacts": r.artifacts, "bytes": r.bytes, "shared_cache_kept": r.shared_cache_kept}))?);
    } else {
        for p in r.tmp.iter().chain(&r.artifacts) {
            println!("removed {}", relative(p, &ws.root));
        }
        println!("{} leftover(s) of dead runs, {} unused artifact(s); {:.1} MiB freed", r.tmp.len(), r.artifacts.len(), r.bytes as f64 / (1 << 20) as f64);
        if r.shared_cache_kept {
            println!("note: the cache {} is shared with other workspaces; no artifact was removed from it", ws.store.cache_root.display());
        }
    }
    Ok(ExitCode::SUCCESS)
}

pub fn verify(a: CacheVerifyArgs) -> Result<ExitCode> {
    let ws = open_workspace(&a.workspace)?;
    let checked = gc::verify_all(&ws)?;
    let damaged: Vec<_> = checked.iter().filter(|c| c.result.is_err()).collect();
    if a.json {
        let rows: Vec<_> = checked
            .iter()
            .map(|c| json!({"artifact": c.dir, "current": c.current, "damage": c.result.as_ref().err().map(|d| d.to_string())}))
            .collect();
        println!("{}", serde_json::to_string_pretty(&json!({"checked": checked.len(), "damaged": damaged.len(), "artifacts": rows}))?);
    } else {
        for c in &damaged {
            let used = if c.current { " (in use)" } else { "" };
            println!("DAMAGED {}{used}: {}", relative(&c.dir, &ws.root), c.result.as_ref().unwrap_err());
        }
        println!("{} artifact(s) checked, {} damaged", checked.len(), damaged.len());
        if !damaged.is_empty() {
            println!("`d2rf pipeline run --verify` rebuilds those in use; `d2rf cache gc` removes the others");
        }
    }
    Ok(if damaged.is_empty() { ExitCode::SUCCESS } else { ExitCode::from(crate::EXIT_FAILED) })
}
