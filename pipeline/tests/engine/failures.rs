//! Failures, panics and crashes mid-write: they stop only what depends on them and cache nothing.

use std::fs;

use d2rf_pipeline::{Outcome, RunRequest};
use serde_json::json;

use crate::fixture::{fixture, outcome};

#[test]
fn failure_stops_only_dependants_and_caches_nothing() {
    let f = fixture(1);
    let r = f.all(&f.plan(&[("left.fail", json!(true))]));
    assert_eq!(outcome(&r, "left"), "failed");
    assert_eq!(outcome(&r, "right"), "built");
    assert_eq!(outcome(&r, "join"), "skipped");
    match &r.get("left").unwrap().outcome {
        Outcome::Failed { error } => assert!(error.contains("/some/input.mp4: simulated failure"), "{error}"),
        _ => unreachable!(),
    }
    let ws = f.root.clone();
    assert!(!ws.join("current/left.json").exists());
    let left_bucket = ws.join("cache/left-v1");
    assert!(!left_bucket.exists() || fs::read_dir(&left_bucket).unwrap().count() == 0, "a failed build left an artifact");
    assert_eq!(fs::read_dir(ws.join("tmp")).unwrap().count(), 0, "tmp not cleaned");
}

#[test]
fn a_panicking_stage_is_a_failure_not_a_crash() {
    let f = fixture(1);
    let r = f.all(&f.plan(&[("right.panic", json!(true))]));
    match &r.get("right").unwrap().outcome {
        Outcome::Failed { error } => assert!(error.contains("simulated crash"), "{error}"),
        o => panic!("{o:?}"),
    }
    assert_eq!(outcome(&r, "left"), "built");
}

#[test]
fn a_crash_mid_write_leaves_nothing_that_looks_complete() {
    let f = fixture(1);
    let plan = f.plan(&[]);
    let r = f.all(&plan);
    let art = r.get("left").unwrap().artifact.clone().unwrap();
    // Simulate a crash between writing files and sealing the manifest: an artifact directory
    // whose manifest never got written (and one with a torn manifest).
    let manifest = fs::read_to_string(art.join("manifest.json")).unwrap();
    fs::write(art.join("manifest.json"), &manifest[..manifest.len() / 2]).unwrap();
    fs::remove_file(art.join("len.txt")).unwrap();
    let status = f.run(&plan, RunRequest { dry_run: true, ..Default::default() });
    assert!(!status.get("left").unwrap().freshness.is_fresh());
    let r2 = f.all(&plan);
    assert_eq!(outcome(&r2, "left"), "built");
    assert_eq!(f.read(&r2, "left", "len.txt"), "5");
    // And a leftover build directory in tmp/ is never read as a result.
    fs::create_dir_all(f.root.join("tmp/left-0123456789abcdef-1")).unwrap();
    assert_eq!(outcome(&f.all(&plan), "left"), "reused");
}
