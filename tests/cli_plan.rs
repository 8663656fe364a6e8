//! What the plan commands tell a user: `--dry-run`'s changes, `status` finding the workspace
//! `pipeline run` made, the overrides a run drops, and the logs a run leaves.

mod common;
use common::*;

use std::process::Output;

fn in_dir(dir: &std::path::Path, args: &[&str]) -> Output {
    bin().current_dir(dir).args(args).output().expect("the binary runs")
}

#[test]
fn status_dry_run_and_logs_of_a_default_workspace() {
    let tmp = tempfile::tempdir().unwrap();
    make_video(&tmp.path().join("clip.mp4"), 6, 64, 48);
    let run = |extra: &[&str]| {
        let mut args = vec!["pipeline", "run", "clip.mp4", "--until", "frames", "--set", "frames.max_frames=3"];
        args.extend_from_slice(extra);
        let o = in_dir(tmp.path(), &args);
        let (out, err) = text(&o);
        assert!(o.status.success(), "{out}\n{err}");
        (out, err)
    };
    run(&[]);
    assert!(tmp.path().join("runs/clip/plan.json").is_file(), "pipeline run clip.mp4 → runs/clip");

    // `status clip.mp4` finds the workspace `pipeline run clip.mp4` made.
    let o = in_dir(tmp.path(), &["pipeline", "status", "clip.mp4"]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}\n{err}");
    assert!(out.lines().any(|l| l.starts_with("frames   fresh")), "{out}");
    // Without an input it is the demo's workspace, runs/demo: here there is none, and it says so.
    let o = in_dir(tmp.path(), &["pipeline", "status"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o).1.contains("runs/demo: not a d2rf workspace"), "{}", text(&o).1);

    // --dry-run lists what changes against the workspace's plan, then the table.
    let (out, _) = run(&["--set", "frames.long_side=32", "--dry-run"]);
    assert!(out.contains("changes from the workspace's last plan:\n  frames.long_side "), "{out}");
    assert!(out.lines().all(|l| l.chars().count() <= 100), "fits 100 columns:\n{out}");

    // An override that `stage run` recorded is dropped by a later `pipeline run` that does not
    // give it again, and the run says so.
    let o = in_dir(tmp.path(), &["stage", "run", "frames", "-w", "runs/clip", "--set", "frames.long_side=32"]);
    assert!(o.status.success(), "{}", text(&o).1);
    let (_, err) = run(&[]);
    assert!(err.contains("note: the workspace's last plan also had --set frames.long_side=32"), "{err}");

    // The runs' log and the stage's log.
    let log = std::fs::read_to_string(tmp.path().join("runs/clip/logs/run.log")).unwrap();
    assert!(log.contains("── run until frames: 1 stage(s) selected") && log.contains("── stage run frames"), "{log}");
    assert!(log.contains("frames: built in"), "{log}");
    let frames = std::fs::read_to_string(tmp.path().join("runs/clip/logs/frames.log")).unwrap();
    assert_eq!(frames.matches("── building frames v1").count(), 2, "the third run reuses the first build:\n{frames}");
    assert_eq!(frames.matches("── built in").count(), 2, "{frames}");
}

#[test]
fn doctor_speaks_to_people() {
    let o = d2rf(&["doctor"]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}\n{err}");
    for label in ["d2rf", "home", "python", "packages", "ffmpeg", "status"] {
        assert!(out.lines().any(|l| l.starts_with(label)), "no {label} line:\n{out}");
    }
    assert!(!out.contains("Managed(") && !out.contains("External("), "no Rust debug text:\n{out}");
    assert!(out.contains("status       ready"), "{out}");
}
