//! Writers sharing one cache: two runs racing on every key, and batch shards side by side.

use std::path::{Path, PathBuf};
use std::process::Stdio;

use serde_json::{json, Value};

use crate::common::*;
use crate::{demo, manifest_of, s};

/// The artifact directories of `stage` in a cache.
fn artifact_dirs(cache: &Path, stage: &str) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for b in std::fs::read_dir(cache).into_iter().flatten().flatten() {
        if b.file_name().to_string_lossy().rsplit_once("-v").is_some_and(|(s, _)| s == stage) {
            out.extend(std::fs::read_dir(b.path()).unwrap().flatten().map(|e| e.path()));
        }
    }
    out
}

/// Two runs on one shared cache at once, racing on every key (frames, then sfm, whose COLMAP
/// output differs from run to run, then what is built from it): both succeed, the cache keeps
/// one artifact per key, both workspaces point at it, and every dependant was built from the
/// artifact that was kept.
#[test]
fn writers_racing_on_one_key_of_a_shared_cache_converge() {
    let tmp = tempfile::tempdir().unwrap();
    python();
    let video = demo().join("video.mp4");
    let poses = demo().join("transforms.json");
    let stages = ["frames", "sfm", "flow", "depth", "masks"];
    let (mut tried, mut converged) = (0, 0);
    let mut problems = Vec::new();
    for round in 0..2 {
        let cache = tmp.path().join(format!("cache{round}"));
        let spawn = |name: &str| {
            let ws = tmp.path().join(format!("{name}{round}"));
            let child = bin()
                .args(["pipeline", "run", &s(&video), "-w", &s(&ws), "--cache", &s(&cache), "--preset", "smoke", "--poses", &s(&poses), "--until", "masks", "--json"])
                .stdout(Stdio::piped())
                .stderr(Stdio::piped())
                .spawn()
                .unwrap();
            (ws, child)
        };
        let runs = [spawn("a"), spawn("b")];
        let mut reports = Vec::new();
        for (ws, child) in runs {
            let o = child.wait_with_output().unwrap();
            let (out, err) = text(&o);
            assert!(o.status.success(), "{out}\n{err}");
            let v: Value = serde_json::from_str(&out).unwrap();
            reports.push((ws, v));
        }
        let outcome = |r: &Value, st: &str| r["report"]["stages"].as_array().unwrap().iter().find(|x| x["stage"] == st).unwrap()["outcome"].as_str().unwrap().to_string();
        for st in stages {
            if outcome(&reports[0].1, st) != "built" || outcome(&reports[1].1, st) != "built" {
                continue; // one found the other's artifact: no race on this key
            }
            tried += 1;
            let dirs = artifact_dirs(&cache, st);
            let pointers: Vec<Value> = reports.iter().map(|(ws, _)| serde_json::from_slice(&std::fs::read(ws.join(format!("current/{st}.json"))).unwrap()).unwrap()).collect();
            let mut bad = Vec::new();
            if dirs.len() != 1 {
                bad.push(format!("{} artifacts of {st}", dirs.len()));
            }
            if pointers[0] != pointers[1] {
                bad.push(format!("the workspaces point at different {st} artifacts"));
            }
            if let Some(kept) = dirs.first() {
                let digest = manifest_of(kept)["content_digest"].clone();
                for d in stages.iter().flat_map(|x| artifact_dirs(&cache, x)) {
                    let inputs = &manifest_of(&d)["key_inputs"]["inputs"];
                    if inputs.get(st).is_some_and(|x| *x != digest) {
                        bad.push(format!("{} was built from a {st} artifact that is not the one kept", d.display()));
                    }
                }
            }
            if bad.is_empty() {
                converged += 1;
            } else {
                problems.push(format!("round {round}, {st}: {}", bad.join("; ")));
            }
        }
        // No workspace keeps a cache of its own; each recorded the shared one for later commands.
        for (ws, _) in &reports {
            assert!(!ws.join("cache").exists());
            let o = d2rf(&["pipeline", "status", "-w", &s(ws), "--json"]);
            let v: Value = serde_json::from_slice(&o.stdout).unwrap();
            let fresh = v["report"]["stages"].as_array().unwrap().iter().filter(|x| x["freshness"]["state"] == "fresh").count();
            assert_eq!(fresh, stages.len(), "status without --cache finds the shared cache: {v}");
        }
    }
    println!("FAULTS races converged {converged}/{tried}");
    assert!(problems.is_empty(), "{}", problems.join("\n"));
    assert!(tried >= 2, "the two runs never raced on a key");
}

/// A batch run as three shard processes side by side on one shared cache, each taking its shard
/// from Slurm's array variables (`--shard auto`): every video is done exactly once, identical
/// videos share one artifact, and `d2rf batch-summary` merges the shards' summaries (and names a
/// missing shard).
#[test]
fn batch_shards_side_by_side_do_every_video_once() {
    let tmp = tempfile::tempdir().unwrap();
    let videos = tmp.path().join("videos");
    std::fs::create_dir(&videos).unwrap();
    for (name, n) in [("a", 6), ("b", 7), ("c", 8), ("d", 9)] {
        make_video(&videos.join(format!("{name}.mp4")), n, 48, 32);
    }
    std::fs::copy(videos.join("a.mp4"), videos.join("e.mp4")).unwrap(); // same content as a
    let out = tmp.path().join("runs");
    let cache = tmp.path().join("cache");
    let children: Vec<_> = (0..3)
        .map(|i| {
            bin()
                .args(["pipeline", "batch", &s(&videos), "--out", &s(&out), "--cache", &s(&cache), "--until", "frames", "--shard", "auto", "--json"])
                .env("SLURM_ARRAY_TASK_ID", (i + 1).to_string())
                .env("SLURM_ARRAY_TASK_MIN", "1")
                .env("SLURM_ARRAY_TASK_COUNT", "3")
                .stdout(Stdio::piped())
                .stderr(Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    let mut done: Vec<String> = Vec::new();
    for (i, c) in children.into_iter().enumerate() {
        let o = c.wait_with_output().unwrap();
        let (stdout, err) = text(&o);
        assert!(o.status.success(), "shard {i}: {stdout}\n{err}");
        let v: Value = serde_json::from_str(&stdout).unwrap();
        assert_eq!(v["shard"], json!({"index": i, "count": 3, "folder_inputs": 5}));
        assert!(out.join(format!("batch-summary-{i}-of-3.json")).exists());
        done.extend(v["results"].as_array().unwrap().iter().map(|r| r["input"].as_str().unwrap().rsplit('/').next().unwrap().to_string()));
    }
    done.sort();
    assert_eq!(done, ["a.mp4", "b.mp4", "c.mp4", "d.mp4", "e.mp4"], "every video exactly once");
    for v in ["a", "b", "c", "d", "e"] {
        assert!(out.join(v).join("current/frames.json").exists(), "{v}");
    }
    assert_eq!(artifact_dirs(&cache, "frames").len(), 4, "a and e share one artifact");
    let o = d2rf(&["batch-summary", &s(&out), "--json"]);
    let (stdout, err) = text(&o);
    assert!(o.status.success(), "{stdout}\n{err}");
    let v: Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!((v["inputs"].as_u64(), v["failed"].as_u64()), (Some(5), Some(0)), "{v}");
    assert_eq!(v["missing_shards"], json!([]));
    assert_eq!(v["done_twice"], json!([]));
    assert!(out.join("batch-summary.json").exists());
    std::fs::remove_file(out.join("batch-summary-2-of-3.json")).unwrap();
    std::fs::remove_file(out.join("batch-summary.json")).unwrap();
    let o = d2rf(&["batch-summary", &s(&out)]);
    let (stdout, _) = text(&o);
    assert_eq!(o.status.code(), Some(1), "{stdout}");
    assert!(stdout.contains("missing shards: 2/3"), "{stdout}");
}
