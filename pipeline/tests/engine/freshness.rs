//! Cache hits, misses with their reasons, reverts, forced rebuilds and early cutoff.

use std::collections::BTreeSet;
use std::fs;

use d2rf_pipeline::{Freshness, Outcome, RunRequest, StaleReason};
use serde_json::json;

use crate::fixture::{fixture, force, manifest, outcome, Fixture};

#[test]
fn unchanged_rerun_is_a_cache_hit() {
    let f = fixture(1);
    let plan = f.plan(&[]);
    let r1 = f.all(&plan);
    assert!(!r1.failed(), "{r1:?}");
    assert_eq!(f.read(&r1, "join", "sum.txt"), "5+5");
    let r2 = f.all(&plan);
    for s in ["source", "left", "right", "join"] {
        assert_eq!(outcome(&r2, s), "reused", "{s}");
        assert_eq!(r2.get(s).unwrap().freshness, Freshness::Fresh);
    }
    assert_eq!(f.counts(), (1, 1, 1));
}

#[test]
fn param_change_rebuilds_with_the_reason_and_only_what_depends_on_it() {
    let f = fixture(1);
    f.all(&f.plan(&[]));
    let plan = f.plan(&[("left.factor", json!(3))]);
    let status = f.run(&plan, RunRequest { dry_run: true, ..Default::default() });
    assert_eq!(status.get("left").unwrap().freshness.to_string(), "stale: params changed: left.factor 1 → 3");
    assert_eq!(status.get("join").unwrap().freshness.to_string(), "stale: input will be rebuilt: left");
    assert_eq!(outcome(&status, "right"), "reused");
    let r = f.all(&plan);
    assert_eq!(outcome(&r, "left"), "built");
    assert_eq!(outcome(&r, "right"), "reused");
    assert_eq!(outcome(&r, "join"), "built");
    assert_eq!(f.read(&r, "join", "sum.txt"), "15+5");
    assert_eq!(f.counts(), (1, 2, 1));
}

#[test]
fn input_file_change_is_named() {
    let f = fixture(1);
    f.all(&f.plan(&[]));
    fs::write(&f.src, "hello world").unwrap();
    let status = f.run(&f.plan(&[]), RunRequest { dry_run: true, ..Default::default() });
    assert_eq!(status.get("source").unwrap().freshness, Freshness::Stale(StaleReason::FileChanged { files: vec!["src".into()] }));
    let r = f.all(&f.plan(&[]));
    assert_eq!(f.read(&r, "join", "sum.txt"), "11+11");
}

#[test]
fn upstream_content_change_makes_dependants_stale_with_input_changed() {
    let f = fixture(1);
    f.all(&f.plan(&[]));
    // Rebuild only `source` with other params; left/right now see changed input content.
    let plan = f.plan(&[("source.upper", json!(true))]);
    f.run(&plan, RunRequest { only: Some("source".into()), ..Default::default() });
    let status = f.run(&plan, RunRequest { dry_run: true, ..Default::default() });
    assert_eq!(status.get("source").unwrap().freshness, Freshness::Fresh);
    // In the input stage's own words (the analyze stage names the decision that changed).
    let left = &status.get("left").unwrap().freshness;
    assert_eq!(*left, Freshness::Stale(StaleReason::InputChanged { inputs: vec!["source".into()], details: vec!["text hello → HELLO".into()] }));
    assert_eq!(left.to_string(), "stale: input changed: source (text hello → HELLO)");
    // `stage run` touched nothing else.
    assert_eq!(f.counts(), (2, 1, 1));
}

#[test]
fn stage_version_change_is_named() {
    let f = fixture(1);
    f.all(&f.plan(&[]));
    let g = Fixture { graph: fixture(2).graph, ..f };
    let status = g.run(&g.plan(&[]), RunRequest { dry_run: true, ..Default::default() });
    // A new version lives in a new cache bucket; the pointer's manifest explains the change.
    assert_eq!(status.get("source").unwrap().freshness, Freshness::Stale(StaleReason::VersionChanged { from: 1, to: 2 }));
}

#[test]
fn reverting_a_param_finds_the_earlier_artifact() {
    let f = fixture(1);
    let r1 = f.all(&f.plan(&[]));
    f.all(&f.plan(&[("left.factor", json!(2))]));
    let r3 = f.all(&f.plan(&[]));
    assert_eq!(outcome(&r3, "left"), "reused");
    assert_eq!(outcome(&r3, "join"), "reused");
    assert_eq!(r3.get("left").unwrap().artifact, r1.get("left").unwrap().artifact);
    assert_eq!(f.counts(), (1, 2, 1));
}

#[test]
fn forced_stage_rebuilds_and_others_are_reused() {
    let f = fixture(1);
    let plan = f.plan(&[]);
    f.all(&plan);
    let r = f.run(&plan, RunRequest { force: BTreeSet::from(["right".to_string()]), ..Default::default() });
    assert_eq!(r.get("right").unwrap().freshness, Freshness::Stale(StaleReason::Forced));
    assert_eq!(outcome(&r, "right"), "built");
    assert_eq!(outcome(&r, "left"), "reused");
    // Same bytes: join's inputs did not change, so it stays fresh.
    assert_eq!(outcome(&r, "join"), "reused");
    assert_eq!(f.counts(), (1, 1, 2));
}

#[test]
fn until_runs_only_what_is_needed() {
    let f = fixture(1);
    let r = f.run(&f.plan(&[]), RunRequest { until: Some("left".into()), ..Default::default() });
    assert_eq!(outcome(&r, "left"), "built");
    assert_eq!(outcome(&r, "right"), "not_requested");
    assert_eq!(outcome(&r, "join"), "not_requested");
    let freshness = |r: &d2rf_pipeline::RunReport, s: &str| r.stages.iter().find(|x| x.stage == s).unwrap().freshness.clone();
    assert_eq!(freshness(&r, "join"), d2rf_pipeline::Freshness::Missing);
    // Once everything ran, a later `--until left` leaves join's artifact unchecked, not "stale".
    f.run(&f.plan(&[]), RunRequest::default());
    let r = f.run(&f.plan(&[]), RunRequest { until: Some("left".into()), ..Default::default() });
    assert_eq!(outcome(&r, "left"), "reused");
    assert_eq!(freshness(&r, "join"), d2rf_pipeline::Freshness::Unchecked);
    assert_eq!(freshness(&r, "join").to_string(), "not checked (outside this run)");
}

/// A forced rebuild of `source` reproduces `out.txt` but not its build time: the time lands in the
/// manifest, not in the content, so nothing downstream rebuilds and the reuse says why.
#[test]
fn a_rebuild_with_the_same_output_leaves_dependants_fresh() {
    let f = fixture(1);
    let plan = f.plan(&[]);
    let r1 = f.all(&plan);
    let m1 = manifest(&r1, "source");
    let r2 = f.run(&plan, force("source"));
    assert_eq!(outcome(&r2, "source"), "built");
    let m2 = manifest(&r2, "source");
    assert_ne!(m1.run["built_at_ns"], m2.run["built_at_ns"], "the run facts are this build's");
    assert!(m2.run["built_at_ns"].is_string());
    assert_eq!(m1.content_digest, m2.content_digest);
    assert_eq!(m2.files.iter().map(|f| f.path.as_str()).collect::<Vec<_>>(), ["out.txt"], "run.json is not a file of the artifact");
    for s in ["left", "right"] {
        match &r2.get(s).unwrap().outcome {
            Outcome::Reused { after_rebuild_of } => assert_eq!(after_rebuild_of, &["source".to_string()], "{s}"),
            o => panic!("{s}: {o:?}"),
        }
    }
    // join's inputs were not rebuilt: a plain reuse.
    assert!(matches!(&r2.get("join").unwrap().outcome, Outcome::Reused { after_rebuild_of } if after_rebuild_of.is_empty()));
    assert_eq!(f.counts(), (2, 1, 1));
}
