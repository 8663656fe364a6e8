//! Cache upkeep: leftovers of dead runs removed, unused artifacts collected, what pointers use kept.

use std::fs;

use d2rf_pipeline::RunRequest;
use serde_json::json;

use crate::fixture::{fixture, outcome};

/// The pid of a process that has exited.
fn dead_pid() -> u32 {
    let mut child = std::process::Command::new("true").spawn().unwrap();
    let pid = child.id();
    child.wait().unwrap();
    pid
}

#[test]
fn a_run_removes_tmp_leftovers_of_dead_runs_only() {
    let f = fixture(1);
    let plan = f.plan(&[]);
    f.all(&plan);
    let tmp = f.root.join("tmp");
    let dead = tmp.join(format!("left-0123456789abcdef-{}", dead_pid()));
    let trash = tmp.join(format!("trash-0123456789abcdef-{}", dead_pid()));
    let ours = tmp.join(format!("import-{}", std::process::id()));
    for d in [&dead, &trash, &ours] {
        fs::create_dir_all(d.join("sub")).unwrap();
        fs::write(d.join("sub/x"), "partial").unwrap();
    }
    f.all(&plan);
    assert!(!dead.exists() && !trash.exists(), "leftovers of dead runs are removed");
    assert!(ours.exists(), "a directory of the running process is kept");
    // A dry run (status) writes nothing, tmp/ included.
    let again = tmp.join(format!("left-0123456789abcdef-{}", dead_pid()));
    fs::create_dir_all(&again).unwrap();
    f.run(&plan, RunRequest { dry_run: true, ..Default::default() });
    assert!(again.exists());
}

#[test]
fn gc_keeps_what_pointers_use_and_the_newest_unused() {
    let f = fixture(1);
    for factor in [1, 2, 3] {
        f.all(&f.plan(&[("left.factor", json!(factor))]));
    }
    let count = |bucket: &str| fs::read_dir(f.root.join("cache").join(bucket)).map(|d| d.count()).unwrap_or(0);
    assert_eq!((count("left-v1"), count("join-v1")), (3, 3));
    fs::create_dir_all(f.root.join("cache/left-v1/not-an-artifact")).unwrap();
    let tmp_left = f.root.join(format!("tmp/left-0123456789abcdef-{}", dead_pid()));
    fs::create_dir_all(&tmp_left).unwrap();
    let report = d2rf_pipeline::gc::collect(&f.ws(), 1).unwrap();
    assert_eq!(report.tmp, [tmp_left]);
    // left: factor 1 and the incomplete dir; join: its factor-1 artifact.
    assert_eq!(report.artifacts.len(), 3, "{:?}", report.artifacts);
    assert!(report.bytes > 0);
    assert_eq!((count("left-v1"), count("join-v1"), count("source-v1")), (2, 2, 1));
    // The kept unused artifact (factor 2) is found again; the collected one (factor 1) is rebuilt.
    assert_eq!(outcome(&f.all(&f.plan(&[("left.factor", json!(2))])), "left"), "reused");
    assert_eq!(outcome(&f.all(&f.plan(&[("left.factor", json!(1))])), "left"), "built");
    d2rf_pipeline::gc::collect(&f.ws(), 0).unwrap();
    assert_eq!((count("left-v1"), count("join-v1"), count("source-v1")), (1, 1, 1));
    let r = f.all(&f.plan(&[("left.factor", json!(1))]));
    assert!(r.stages.iter().all(|s| outcome(&r, &s.stage) == "reused"), "what the pointers use survives");
}
