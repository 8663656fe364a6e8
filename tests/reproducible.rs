//! A rerun of the whole chain on the same clip, in a fresh workspace and cache, is bit-identical:
//! every stage's artifact (COLMAP's cameras included) depends only on its inputs, params and seed.

mod common;

use std::path::Path;

use common::{d2rf, text};
use serde_json::Value;

/// (stage, content digest, every file's path and digest) of each stage a `--json` run reports.
fn artifacts(run: &Value) -> Vec<(String, String, Vec<Value>)> {
    run["report"]["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| {
            let dir = Path::new(s["artifact"].as_str().unwrap());
            let manifest: Value = serde_json::from_slice(&std::fs::read(dir.join("manifest.json")).unwrap()).unwrap();
            let files: Vec<Value> = manifest["files"].as_array().unwrap().iter().map(|f| serde_json::json!([f["path"], f["blake3"]])).collect();
            (s["stage"].as_str().unwrap().to_owned(), manifest["content_digest"].as_str().unwrap().to_owned(), files)
        })
        .collect()
}

#[test]
fn the_smoke_chain_with_colmap_reruns_bit_identical() {
    let tmp = tempfile::tempdir().unwrap();
    let video = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/demo/video.mp4");
    let mut runs = Vec::new();
    for name in ["a", "b"] {
        let ws = tmp.path().join(name);
        let o = d2rf(&["pipeline", "run", video.to_str().unwrap(), "-w", ws.to_str().unwrap(), "--preset", "smoke", "--set", "render.video_frames=2", "--json"]);
        let (out, err) = text(&o);
        assert!(o.status.success(), "{out}\n{err}");
        let v: Value = serde_json::from_str(&out).unwrap();
        assert!(v["report"]["stages"].as_array().unwrap().iter().all(|s| s["outcome"] == "built"), "a fresh workspace builds everything: {v}");
        runs.push(artifacts(&v));
    }
    let stages: Vec<&str> = runs[0].iter().map(|(s, _, _)| s.as_str()).collect();
    assert!(stages.contains(&"sfm") && stages.contains(&"train") && stages.contains(&"render"), "{stages:?}");
    for ((stage, digest_a, files_a), (_, digest_b, files_b)) in runs[0].iter().zip(&runs[1]) {
        assert_eq!(files_a, files_b, "{stage}: the files of the two runs differ");
        assert_eq!(digest_a, digest_b, "{stage}: the two runs' artifacts differ");
    }
}
