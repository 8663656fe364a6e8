//! Damaged artifacts: reported, rebuilt and never used; `verify` reads every digest.

use std::collections::BTreeSet;
use std::fs;

use d2rf_pipeline::{Outcome, RunRequest};

use crate::fixture::{fixture, outcome};

/// Rewrites `file` with `bytes`, keeping its modification time (bit rot, or a careless tool).
fn overwrite_keeping_mtime(file: &std::path::Path, bytes: &[u8]) {
    let mtime = fs::metadata(file).unwrap().modified().unwrap();
    fs::write(file, bytes).unwrap();
    fs::File::options().write(true).open(file).unwrap().set_modified(mtime).unwrap();
}

#[test]
fn a_truncated_artifact_file_is_reported_and_rebuilt_never_used() {
    let f = fixture(1);
    let plan = f.plan(&[]);
    let r1 = f.all(&plan);
    let art = r1.get("source").unwrap().artifact.clone().unwrap();
    fs::write(art.join("out.txt"), "he").unwrap();
    let status = f.run(&plan, RunRequest { dry_run: true, ..Default::default() });
    assert_eq!(status.get("source").unwrap().freshness.to_string(), "stale: artifact damaged: out.txt: 2 bytes, the manifest says 5");
    let r2 = f.all(&plan);
    assert_eq!(outcome(&r2, "source"), "built");
    assert_eq!(fs::read_to_string(art.join("out.txt")).unwrap(), "hello");
    // The rebuild restored the same content, so the dependants stay as they were.
    assert_eq!(outcome(&r2, "left"), "reused");
    assert_eq!(f.counts(), (2, 1, 1));
}

/// Same size and mtime passes the cheap check; `verify` reads the digests and catches it. A
/// changed mtime alone makes the cheap check read the digest too.
#[test]
fn same_size_damage_is_caught_by_verify_or_by_a_changed_mtime() {
    let f = fixture(1);
    let plan = f.plan(&[]);
    let r1 = f.all(&plan);
    let len = r1.get("left").unwrap().artifact.clone().unwrap().join("len.txt");
    overwrite_keeping_mtime(&len, b"7");
    assert_eq!(outcome(&f.all(&plan), "left"), "reused", "the cheap check trusts size and mtime");
    let r = f.run(&plan, RunRequest { verify: true, ..Default::default() });
    assert_eq!(r.get("left").unwrap().freshness.to_string(), "stale: artifact damaged: len.txt: content differs from the manifest's digest");
    assert_eq!(outcome(&r, "left"), "built");
    assert_eq!(fs::read_to_string(&len).unwrap(), "5");
    // A touched file with the right content is intact; a touched file with other content is not.
    fs::write(&len, "5").unwrap();
    assert_eq!(outcome(&f.all(&plan), "left"), "reused");
    std::thread::sleep(std::time::Duration::from_millis(10));
    fs::write(&len, "6").unwrap();
    assert_eq!(outcome(&f.all(&plan), "left"), "built");
    assert_eq!(f.counts(), (1, 3, 1));
}

#[test]
fn a_stage_run_refuses_a_damaged_input() {
    let f = fixture(1);
    let plan = f.plan(&[]);
    let r1 = f.all(&plan);
    fs::remove_file(r1.get("left").unwrap().artifact.clone().unwrap().join("len.txt")).unwrap();
    let r = f.run(&plan, RunRequest { only: Some("join".into()), force: BTreeSet::from(["join".to_string()]), ..Default::default() });
    match &r.get("join").unwrap().outcome {
        Outcome::Skipped { because } => assert!(because.starts_with("input left's artifact is damaged (len.txt: cannot read it"), "{because}"),
        o => panic!("{o:?}"),
    }
}

#[test]
fn verify_all_names_each_damaged_artifact_and_file() {
    let f = fixture(1);
    let r = f.all(&f.plan(&[]));
    let right = r.get("right").unwrap().artifact.clone().unwrap();
    overwrite_keeping_mtime(&right.join("len.txt"), b"9");
    let checked = d2rf_pipeline::gc::verify_all(&f.ws()).unwrap();
    assert_eq!(checked.len(), 4);
    let bad: Vec<_> = checked.iter().filter(|c| c.result.is_err()).collect();
    assert_eq!(bad.len(), 1);
    assert_eq!(bad[0].dir, right);
    assert!(bad[0].current);
    assert_eq!(bad[0].result.as_ref().unwrap_err().to_string(), "len.txt: content differs from the manifest's digest");
}
