//! End-to-end tests of the `d2rf` binary: what a user types, what a user sees.
//!
//! They run the real frames stage through the real Python environment (created on first need
//! under `$D2RF_HOME`, or `$D2RF_PYTHON`), on tiny videos made here with OpenCV.

mod common;
use common::*;

use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;





/// Replaces what differs between runs: temp paths, cache keys, seconds.
fn redact(s: &str, tmp: &Path) -> String {
    let s = s.replace(&tmp.canonicalize().unwrap().display().to_string(), "[TMP]").replace(&tmp.display().to_string(), "[TMP]");
    let mut out = String::new();
    for word in s.split_inclusive(|c: char| c.is_whitespace() || c == '/') {
        let core = word.trim_end_matches(|c: char| c.is_whitespace() || c == '/');
        let tail = &word[core.len()..];
        if core.len() == 64 && core.chars().all(|c| c.is_ascii_hexdigit()) {
            out.push_str("[KEY]");
        } else if core.ends_with('s') && core[..core.len() - 1].parse::<f64>().is_ok() {
            out.push_str("[T]s");
        } else {
            out.push_str(core);
        }
        out.push_str(tail);
    }
    out
}

/// The key of the workspace's current frames artifact, and its `frames.json`.
fn current_frames(ws: &Path) -> (String, Value) {
    let pointer: Value = serde_json::from_slice(&std::fs::read(ws.join("current/frames.json")).unwrap()).unwrap();
    let key = pointer["key"].as_str().unwrap().to_string();
    let index = serde_json::from_slice(&std::fs::read(ws.join(format!("cache/frames-v1/{key}/frames.json"))).unwrap()).unwrap();
    (key, index)
}

/// The source index of each frame of the workspace's current frames artifact.
fn source_indices(ws: &Path) -> Vec<u64> {
    current_frames(ws).1["frames"].as_array().unwrap().iter().map(|f| f["source_index"].as_u64().unwrap()).collect()
}

fn artifacts(ws: &Path, stage: &str) -> usize {
    std::fs::read_dir(ws.join("cache").join(format!("{stage}-v1"))).map(|d| d.count()).unwrap_or(0)
}

/// A frozen or repeated frame is dropped, one with a small mover or camera motion is kept, and
/// `frames.duplicate_below=0` keeps every frame.
#[test]
fn near_duplicate_frames_are_dropped_and_named() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("shots");
    std::fs::create_dir_all(&dir).unwrap();
    // 0-2 pan; 3 repeats 2; 4 is 2 with ±1 grey level of noise; 5 is 2 with a 6×6 patch changed
    // (a mover); 6 pans on; 7 repeats 6 (the last frame, kept).
    py(&format!(
        "import cv2, numpy as np\n\
         rng = np.random.default_rng(1)\n\
         base = (rng.random((52, 80, 3)) * 200 + 20).astype(np.uint8)\n\
         shot = lambda x: np.ascontiguousarray(base[:48, x:x + 64])\n\
         f2 = shot(2)\n\
         noisy = np.clip(f2.astype(int) + rng.integers(-1, 2, f2.shape), 0, 255).astype(np.uint8)\n\
         mover = f2.copy(); mover[20:26, 30:36] = 255 - mover[20:26, 30:36]\n\
         for i, img in enumerate([shot(0), shot(1), f2, f2, noisy, mover, shot(4), shot(4)]):\n    cv2.imwrite('{d}/%02d.png' % i, img)\n",
        d = dir.display()
    ));
    let ws = tmp.path().join("ws");
    let o = d2rf(&["pipeline", "run", dir.to_str().unwrap(), "-w", ws.to_str().unwrap(), "--until", "frames"]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}{err}");
    assert_eq!(source_indices(&ws), vec![0, 1, 2, 5, 6, 7], "the repeat and the noisy repeat of frame 2 dropped");
    let (key, _) = current_frames(&ws);
    let summary = std::fs::read_to_string(ws.join(format!("cache/frames-v1/{key}/summary.json"))).unwrap();
    assert!(summary.contains("2 near-duplicate frame(s) dropped") && summary.contains("source frames 3, 4"), "{summary}");
    let all = tmp.path().join("all");
    let o = d2rf(&["pipeline", "run", dir.to_str().unwrap(), "-w", all.to_str().unwrap(), "--until", "frames", "--set", "frames.duplicate_below=0"]);
    assert!(o.status.success(), "{:?}", text(&o));
    assert_eq!(source_indices(&all), (0..8).collect::<Vec<u64>>());
    let o = d2rf(&["pipeline", "run", dir.to_str().unwrap(), "-w", all.to_str().unwrap(), "--until", "frames", "--set", "frames.duplicate_below=-1"]);
    let (out, err) = text(&o);
    assert!(!o.status.success() && format!("{out}{err}").contains("frames.duplicate_below must be in [0, 255]"), "{out}{err}");
}

#[test]
fn run_status_and_rerun_are_cached_and_explained() {
    let tmp = tempfile::tempdir().unwrap();
    let video = tmp.path().join("clip.mp4");
    make_video(&video, 12, 64, 48);
    let ws = tmp.path().join("ws");
    let ws_s = ws.to_str().unwrap();
    let o = d2rf(&["pipeline", "run", video.to_str().unwrap(), "-w", ws_s, "--until", "frames", "--set", "frames.max_frames=4"]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}\n{err}");
    let (key, index) = current_frames(&ws);
    assert_eq!(source_indices(&ws), vec![0, 4, 7, 11], "evenly spaced exact frames (nearest to linspace(0, 11, 4))");
    assert_eq!((index["width"].as_u64(), index["height"].as_u64()), (Some(64), Some(48)));

    // Unchanged rerun: everything reused.
    let o = d2rf(&["pipeline", "run", video.to_str().unwrap(), "-w", ws_s, "--until", "frames", "--set", "frames.max_frames=4"]);
    let (out, _) = text(&o);
    assert!(out.contains("frames   fresh"), "{out}");
    assert!(out.contains("reused"), "{out}");

    // A param change is explained by --dry-run and status, before anything runs.
    let o = d2rf(&["pipeline", "run", video.to_str().unwrap(), "-w", ws_s, "--until", "frames", "--set", "frames.max_frames=5", "--dry-run"]);
    let (out, _) = text(&o);
    assert!(out.contains("stale: params changed: frames.max_frames 4 → 5"), "{out}");
    assert_eq!(artifacts(&ws, "frames"), 1, "a dry run builds nothing");

    let o = d2rf(&["pipeline", "status", "-w", ws_s]);
    let (out, _) = text(&o);
    assert_eq!(
        redact(&out, tmp.path()).lines().next().unwrap().split_whitespace().collect::<Vec<_>>(),
        vec!["stage", "state", "artifact"]
    );
    assert!(redact(&out, tmp.path()).contains("frames   fresh"), "{out}");
    assert!(out.contains(&format!("frames-v1/{}", &key[..8])), "{out}");
    assert!(out.lines().all(|l| l.starts_with("decision") || l.chars().count() <= 100), "the table fits 100 columns:\n{out}");

    let o = d2rf(&["pipeline", "status", "-w", ws_s, "--json"]);
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["report"]["stages"][0]["stage"], "frames");
    assert_eq!(v["report"]["stages"][0]["freshness"]["state"], "fresh");
}

#[test]
fn stage_list_snapshot() {
    let o = d2rf(&["stage", "list"]);
    let (out, _) = text(&o);
    assert!(o.status.success());
    let first: Vec<&str> = out.lines().next().unwrap().split_whitespace().collect();
    assert_eq!(first, vec!["stage", "ver", "inputs", "about"]);
    assert!(out.lines().any(|l| l.starts_with("frames   v1") && l.contains("video or image folder")), "{out}");
}

#[test]
fn unknown_keys_and_presets_are_usage_errors_listing_valid_ones() {
    let tmp = tempfile::tempdir().unwrap();
    let f = tmp.path().join("x.mp4");
    std::fs::write(&f, b"x").unwrap();
    let o = d2rf(&["pipeline", "run", f.to_str().unwrap(), "-w", tmp.path().join("ws").to_str().unwrap(), "--set", "frames.max_frame=8"]);
    let (_, err) = text(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("unknown param 'frames.max_frame'") && err.contains("frames.max_frames"), "{err}");
    let o = d2rf(&["pipeline", "run", f.to_str().unwrap(), "--preset", "turbo", "--dry-run"]);
    let (_, err) = text(&o);
    assert_eq!(o.status.code(), Some(2));
    assert!(err.contains("unknown preset 'turbo'; valid presets: fast, preview, smoke, paper"), "{err}");
}

/// The plan resolves every `auto` before anything runs: `--dry-run` shows the method that will run,
/// and a method the plan's files cannot serve is a usage error, before any stage starts.
#[test]
fn dry_run_shows_the_resolved_methods_and_refuses_an_impossible_one() {
    let tmp = tempfile::tempdir().unwrap();
    let (f, model) = (tmp.path().join("x.mp4"), tmp.path().join("flow.onnx"));
    std::fs::write(&f, b"x").unwrap();
    std::fs::write(&model, [0x08, 0x07]).unwrap(); // the ir_version field an ONNX file starts with (the plan checks it)
    let ws = tmp.path().join("ws");
    let run = |extra: &[&str]| {
        let mut args = vec!["pipeline", "run", f.to_str().unwrap(), "-w", ws.to_str().unwrap(), "--dry-run", "--json"];
        args.extend_from_slice(extra);
        d2rf(&args)
    };
    let params = |extra: &[&str]| {
        let o = run(extra);
        assert!(o.status.success(), "{}", text(&o).1);
        serde_json::from_slice::<Value>(&o.stdout).unwrap()["plan"]["params"].clone()
    };
    let p = params(&[]);
    assert_eq!((p["flow"]["method"].as_str(), p["depth"]["method"].as_str()), (Some("dis"), Some("classical")));
    assert_eq!(params(&["--flow-model", model.to_str().unwrap()])["flow"]["method"], "onnx");
    let o = run(&["--set", "depth.method=onnx"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o).1.contains("depth: method=onnx needs a model (--depth-model FILE.onnx)"), "{}", text(&o).1);
}

/// A mistyped preset, stage, param key or ablation: a usage error, and the name meant.
#[test]
fn typos_get_a_did_you_mean() {
    let tmp = tempfile::tempdir().unwrap();
    let f = tmp.path().join("x.mp4");
    std::fs::write(&f, b"x").unwrap();
    let ws = tmp.path().join("ws");
    let run = |extra: &[&str]| {
        let mut args = vec!["pipeline", "run", f.to_str().unwrap(), "-w", ws.to_str().unwrap(), "--dry-run"];
        args.extend_from_slice(extra);
        let o = d2rf(&args);
        assert_eq!(o.status.code(), Some(2), "{:?}: {}", extra, text(&o).1);
        text(&o).1
    };
    for (extra, meant) in [
        (&["--preset", "fsat"][..], "fast"),
        (&["--set", "train.iteratons=3"][..], "train.iterations"),
        (&["--set", "trian.seed=3"][..], "train.seed"),
        (&["--set", "train.lens_fit.steps=3"][..], "train.kernel.lens_fit.steps"),
        (&["--until", "rendr"][..], "render"),
        (&["--ablation", "no-defocs"][..], "no-defocus"),
    ] {
        let err = run(extra);
        assert!(err.lines().any(|l| l == format!("hint: did you mean `{meant}`?")), "{extra:?}: {err}");
    }
    // A name near nothing gets no guess.
    assert!(!run(&["--preset", "turbo"]).contains("did you mean"));
    let o = d2rf(&["stage", "run", "flwo", "-w", ws.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o).1.contains("hint: did you mean `flow`?"), "{}", text(&o).1);
    assert!(!ws.exists(), "nothing was written");
}

/// Regression: `d2rf stage list | head -1` panicked ("failed printing to stdout: Broken pipe").
#[test]
fn a_closed_stdout_is_not_an_error() {
    for args in [&["stage", "list"][..], &["stage", "list", "--json"][..], &["completions", "bash"][..]] {
        let mut child = Command::new(env!("CARGO_BIN_EXE_d2rf")).args(args).stdout(std::process::Stdio::piped()).stderr(std::process::Stdio::piped()).spawn().unwrap();
        // The reader goes away before the binary has written anything.
        drop(child.stdout.take());
        let o = child.wait_with_output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(o.status.success(), "{args:?}: {:?} {err}", o.status);
        assert!(!err.contains("panicked"), "{args:?}: {err}");
    }
}

#[test]
fn completions_for_each_shell_name_the_commands() {
    for (shell, marker) in [("bash", "_d2rf()"), ("zsh", "#compdef d2rf"), ("fish", "complete -c d2rf")] {
        let o = d2rf(&["completions", shell]);
        let (out, err) = text(&o);
        assert!(o.status.success(), "{shell}: {err}");
        assert!(out.contains(marker), "{shell}: {}", &out[..out.len().min(200)]);
        // fish names long flags as `-l preset`.
        for word in ["pipeline", "report", "preset", "workspace"] {
            assert!(out.contains(word), "{shell} completions lack {word}");
        }
    }
    let o = d2rf(&["completions", "tcsh"]);
    assert_eq!(o.status.code(), Some(2));
}

// Bad inputs and plan-level errors: one table in tests/faults/inputs.rs (`bad_input_corpus`).

/// A workspace with two artifacts of stage `frames` (the second one current) and a leftover of a
/// dead run in tmp/, made with the engine directly (no Python).
fn hand_made_workspace(root: &Path) -> (PathBuf, PathBuf, PathBuf) {
    use d2rf_pipeline::{workspace::Pointer, KeyInputs, Workspace};
    let ws = Workspace::open(root, None).unwrap();
    let mut dirs = Vec::new();
    for n in [1, 2] {
        let build = ws.store.new_build_dir("frames", &d2rf_pipeline::CacheKey("0".repeat(64))).unwrap();
        std::fs::write(build.join("frames.json"), format!("{{\"n\": {n}}}")).unwrap();
        let ki = KeyInputs { stage: "frames".into(), version: 1, params: serde_json::json!({"n": n}), inputs: Default::default(), files: Default::default(), python: None };
        let m = ws.store.commit(&build, ki, n as f64, Default::default(), Value::Null).unwrap();
        let p = Pointer { stage: "frames".into(), version: 1, key: m.key };
        ws.set_pointer(&p).unwrap();
        dirs.push(ws.artifact_dir(&p));
    }
    let mut child = Command::new("true").spawn().unwrap();
    let dead = child.id();
    child.wait().unwrap();
    let leftover = ws.root.join(format!("tmp/frames-0123456789abcdef-{dead}"));
    std::fs::create_dir_all(&leftover).unwrap();
    (dirs[0].clone(), dirs[1].clone(), leftover)
}

#[test]
fn cache_verify_reports_damage_and_gc_removes_what_nothing_uses() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("ws");
    let (old, current, leftover) = hand_made_workspace(&root);
    let w = root.to_str().unwrap();
    let o = d2rf(&["cache", "verify", "-w", w]);
    let (out, err) = text(&o);
    assert_eq!(o.status.code(), Some(0), "{out}\n{err}");
    assert!(out.contains("2 artifact(s) checked, 0 damaged"), "{out}");
    std::fs::write(current.join("frames.json"), "{}").unwrap();
    let o = d2rf(&["cache", "verify", "-w", w]);
    let (out, _) = text(&o);
    assert_eq!(o.status.code(), Some(1), "{out}");
    let key = current.file_name().unwrap().to_str().unwrap();
    assert!(out.contains(&format!("DAMAGED cache/frames-v1/{key} (in use): frames.json: 2 bytes, the manifest says 8")), "{out}");
    assert!(out.contains("2 artifact(s) checked, 1 damaged"), "{out}");
    let o = d2rf(&["cache", "gc", "-w", w, "--keep", "1"]);
    assert!(o.status.success());
    assert!(old.exists() && !leftover.exists(), "--keep 1 keeps the newest unused artifact");
    let o = d2rf(&["cache", "gc", "-w", w]);
    let (out, _) = text(&o);
    assert!(o.status.success(), "{out}");
    assert!(out.contains("0 leftover(s) of dead runs, 1 unused artifact(s)"), "{out}");
    assert!(!old.exists() && current.exists(), "the artifact in use is kept, even damaged");
}

#[test]
fn a_locked_workspace_is_refused_naming_the_holder() {
    let tmp = tempfile::tempdir().unwrap();
    let video = tmp.path().join("clip.mp4");
    std::fs::write(&video, b"whatever").unwrap();
    let ws = tmp.path().join("ws");
    let _held = d2rf_pipeline::WorkspaceLock::acquire(&ws, false, "d2rf pipeline run other.mp4").unwrap();
    let o = d2rf(&["pipeline", "run", video.to_str().unwrap(), "-w", ws.to_str().unwrap()]);
    let (_, err) = text(&o);
    assert_eq!(o.status.code(), Some(3), "{err}");
    assert!(err.contains("in use by another d2rf run") && err.contains("d2rf pipeline run other.mp4"), "{err}");
}

#[test]
fn batch_isolates_a_corrupt_video() {
    let tmp = tempfile::tempdir().unwrap();
    let videos = tmp.path().join("videos");
    std::fs::create_dir(&videos).unwrap();
    make_video(&videos.join("a.mp4"), 8, 48, 32);
    make_video(&videos.join("c.mp4"), 8, 48, 32);
    std::fs::write(videos.join("b.mp4"), b"corrupt").unwrap();
    let out = tmp.path().join("runs");
    let o = d2rf(&["pipeline", "batch", videos.to_str().unwrap(), "--out", out.to_str().unwrap(), "--until", "frames", "--jobs", "2", "--json"]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o).1);
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["inputs"], 3);
    assert_eq!(v["failed"], 1);
    let results = v["results"].as_array().unwrap();
    let ok: Vec<bool> = results.iter().map(|r| r["ok"].as_bool().unwrap()).collect();
    assert_eq!(ok, vec![true, false, true]);
    assert!(results[1]["error"].as_str().unwrap().contains("b.mp4"));
    assert_eq!(artifacts(&out.join("a"), "frames"), 1);
    assert_eq!(artifacts(&out.join("c"), "frames"), 1);
    assert!(out.join("batch-summary.json").exists());
    // Shards split the inputs between independent jobs.
    let o = d2rf(&["pipeline", "batch", videos.to_str().unwrap(), "--out", out.to_str().unwrap(), "--until", "frames", "--shard", "1/2", "--json"]);
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["inputs"], 1);
    assert!(v["results"][0]["input"].as_str().unwrap().ends_with("b.mp4"));
}

#[test]
fn a_fresh_python_environment_bootstraps_and_round_trips() {
    // A private D2RF_HOME: the venv is created from scratch (empty requirements would be faster,
    // but the embedded ones are the real thing; pip reuses its wheel cache).
    let home = tempfile::tempdir().unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_d2rf"))
        .args(["doctor", "--install", "--json"])
        .env("D2RF_HOME", home.path())
        .env_remove("D2RF_PYTHON")
        .output()
        .unwrap();
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}\n{err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["installed"], true);
    assert_eq!(v["python"]["versions"]["pycolmap"], "4.2.1");
    assert!(v["python"]["missing"].as_object().unwrap().is_empty(), "{out}");
    let venv = PathBuf::from(v["venv"].as_str().unwrap());
    assert!(venv.join(".d2rf-complete").exists());
    // Reused, not reinstalled: the second doctor is quick and finds the same venv.
    let t0 = std::time::Instant::now();
    let o = Command::new(env!("CARGO_BIN_EXE_d2rf")).args(["doctor", "--json"]).env("D2RF_HOME", home.path()).env_remove("D2RF_PYTHON").output().unwrap();
    assert!(o.status.success());
    assert!(t0.elapsed().as_secs() < 30);
}

/// Checks that every plain name under `<ws>/results/` is a symlink to something that exists;
/// returns where `results` itself points (a new set per publication).
fn results_links(ws: &Path) -> PathBuf {
    for name in ["frames", "renders", "depth", "static", "dynamic", "cameras/transforms.json"] {
        let p = ws.join("results").join(name);
        assert!(p.symlink_metadata().unwrap_or_else(|e| panic!("results/{name}: {e}")).file_type().is_symlink(), "results/{name} is not a link");
        assert!(p.exists(), "results/{name} points at nothing");
    }
    assert!(ws.join("results/renders/000000.png").is_file());
    std::fs::read_link(ws.join("results")).unwrap()
}

/// The whole pipeline on the bundled demo (smoke preset, ground-truth cameras imported so SfM is
/// skipped), then a no-op rerun, a single-stage rerun with its dependants explained, and eval.
#[test]
fn demo_end_to_end_smoke() {
    let tmp = tempfile::tempdir().unwrap();
    let ws = tmp.path().join("demo");
    let ws_s = ws.to_str().unwrap();
    let demo = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/demo");
    let poses = demo.join("transforms.json");
    let video = demo.join("video.mp4");
    let run = ["pipeline", "run", video.to_str().unwrap(), "-w", ws_s, "--preset", "smoke", "--poses", poses.to_str().unwrap(), "--set", "render.video_frames=2", "--json"];
    let o = d2rf(&run);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}\n{err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    let stages: Vec<(&str, &str)> = v["report"]["stages"].as_array().unwrap().iter().map(|s| (s["stage"].as_str().unwrap(), s["outcome"].as_str().unwrap())).collect();
    assert_eq!(stages, vec![("frames", "built"), ("sfm", "built"), ("flow", "built"), ("depth", "built"), ("masks", "built"), ("poses", "built"), ("analyze", "built"), ("train", "built"), ("render", "built")]);
    let render_row = v["report"]["stages"].as_array().unwrap().iter().find(|s| s["stage"] == "render").unwrap();
    let render = PathBuf::from(render_row["artifact"].as_str().unwrap());
    for f in ["renders/000000.png", "renders/000023.png", "depth/000000.png", "static/000000.png", "dynamic/000000.png", "summary.json"] {
        assert!(render.join(f).exists(), "render artifact lacks {f}");
    }
    // results/ links the current outputs under plain names.
    assert_eq!(v["results"].as_str().map(PathBuf::from), Some(ws.canonicalize().unwrap().join("results")));
    let first_set = results_links(&ws);
    assert!(ws.join("results/spiral.mp4").exists() || ws.join("results/spiral_frames").is_dir());
    assert_eq!(std::fs::read_link(ws.join("results/renders")).unwrap(), PathBuf::from("..").join("..").join(render.strip_prefix(ws.canonicalize().unwrap()).unwrap()).join("renders"));
    // Unchanged: everything reused, and results/ is published again.
    let o = d2rf(&run);
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(v["report"]["stages"].as_array().unwrap().iter().all(|s| s["outcome"] == "reused"), "{v}");
    assert_ne!(results_links(&ws), first_set, "a run publishes a new set of links");
    // The human table ends by saying where the results are.
    let mut human: Vec<&str> = run.iter().copied().filter(|a| *a != "--json").collect();
    human.push("--set");
    human.push("render.video_frames=0");
    let o = d2rf(&human);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}\n{err}");
    let tail: Vec<&str> = out.lines().rev().take(2).collect();
    assert_eq!(tail, [format!("report:  {ws_s}/results/report.html"), format!("results: {ws_s}/results/")], "{out}");
    // Only render was rebuilt: results/ now points at its new artifact, and has no videos.
    results_links(&ws);
    assert!(!ws.join("results/spiral.mp4").exists() && !ws.join("results/spiral_frames").exists());
    let renders = std::fs::read_link(ws.join("results/renders")).unwrap();
    assert!(!render.join("renders").ends_with(renders.strip_prefix("../..").unwrap()), "results/renders still names the first render");
    assert_eq!(std::fs::read_dir(ws.join("state")).unwrap().filter(|e| e.as_ref().unwrap().file_name().to_string_lossy().starts_with("results-")).count(), 1, "earlier sets are removed");
    // A forced rebuild that reproduces the masks leaves poses, train and render fresh (early cutoff):
    // the masks' timings are in the manifest, not in the artifact's files.
    let forced: Vec<&str> = run.iter().copied().chain(["--force", "masks"]).collect();
    let o = d2rf(&forced);
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    let outcome = |stage: &str| v["report"]["stages"].as_array().unwrap().iter().find(|s| s["stage"] == stage).unwrap().clone();
    assert_eq!(outcome("masks")["outcome"], "built", "{v}");
    for stage in ["poses", "train"] {
        assert_eq!(outcome(stage)["outcome"], "reused", "{v}");
        assert_eq!(outcome(stage)["after_rebuild_of"], serde_json::json!(["masks"]), "{v}");
    }
    assert_eq!(outcome("render")["outcome"], "reused", "{v}");
    let masks_manifest: Value = serde_json::from_slice(&std::fs::read(PathBuf::from(outcome("masks")["artifact"].as_str().unwrap()).join("manifest.json")).unwrap()).unwrap();
    assert!(masks_manifest["run"]["seconds"].as_f64().unwrap() > 0.0, "{masks_manifest}");
    let o = d2rf(&["stage", "run", "masks", "-w", ws_s, "--force"]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}\n{err}");
    assert!(out.contains("dependants fresh: inputs unchanged after rebuild of masks"), "{out}");
    // One stage rerun with another method: only it runs; its dependants say why they are stale.
    let o = d2rf(&["stage", "run", "flow", "-w", ws_s, "--set", "flow.method=farneback", "--json"]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}\n{err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    let built: Vec<&str> = v["run"]["stages"].as_array().unwrap().iter().filter(|s| s["outcome"] == "built").map(|s| s["stage"].as_str().unwrap()).collect();
    assert_eq!(built, vec!["flow"]);
    let masks = v["status"]["stages"].as_array().unwrap().iter().find(|s| s["stage"] == "masks").unwrap();
    assert_eq!(masks["freshness"]["state"], "stale");
    assert_eq!(masks["freshness"]["reason"]["kind"], "input_changed", "{masks}");
    // A stage run's overrides stay in the workspace's plan, one entry per key.
    let o = d2rf(&["stage", "run", "flow", "-w", ws_s, "--set", "flow.method=farneback", "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let plan: Value = serde_json::from_str(&std::fs::read_to_string(ws.join("plan.json")).unwrap()).unwrap();
    let sets: Vec<&str> = plan["overrides"].as_array().unwrap().iter().filter_map(|o| o.as_str()).filter(|o| o.starts_with("flow.method=")).collect();
    assert_eq!(sets, ["flow.method=\"farneback\""], "{plan}");
    // Eval: the model renders the scene's test (right) cameras; scores are finite numbers.
    let o = d2rf(&["eval", "-w", ws_s, "--gt", demo.to_str().unwrap(), "--json"]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}\n{err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    let psnr = v["renders"]["mean"]["psnr"].as_f64().unwrap();
    assert!(psnr.is_finite() && psnr > 5.0, "{psnr}");
    assert_eq!(v["preset"], "smoke");
    assert!(err.contains("warning: this run used --preset smoke"), "{err}");
    assert_eq!(v["run"]["poses"]["registered"], 24);
    assert!(v["run"]["poses"]["ate_fraction"].as_f64().unwrap() < 1e-4, "imported cameras are the ground truth");
    let notes = v["run"]["notes"].to_string();
    assert!(notes.contains("by the similarity of the training cameras (scale 1.0000), with the run's focal (+0.00 %"), "the identity for the scene's own cameras: {notes}");
    // render and export speak JSON too.
    let views = tmp.path().join("views");
    let o = d2rf(&["render", "-w", ws_s, "--cameras", demo.join("test_cameras.json").to_str().unwrap(), "--out", views.to_str().unwrap(), "--json"]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}\n{err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["views"], 24);
    assert!(views.join("000000.png").is_file());
    let cams = tmp.path().join("cams");
    let o = d2rf(&["export", "-w", ws_s, "--out", cams.to_str().unwrap(), "--json"]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}\n{err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    let files: Vec<PathBuf> = v["files"].as_array().unwrap().iter().map(|f| PathBuf::from(f.as_str().unwrap())).collect();
    assert!(files.iter().any(|f| f.ends_with("transforms.json")) && files.iter().all(|f| f.is_file()), "{v}");
}

/// `d2rf bench model` end to end on the smoke preset: the defocused and the sharp scene are
/// synthesised, each variant runs the whole pipeline and is scored; the differences are reported.
#[test]
fn bench_model_trains_and_scores_each_variant() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("bm");
    let o = d2rf(&["bench", "model", "--dir", dir.to_str().unwrap(), "--preset", "smoke", "--variants", "full,oracle", "--train-seeds", "0,1", "--json"]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}\n{err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    let runs = v["runs"].as_array().unwrap();
    let names: Vec<String> = runs.iter().map(|r| format!("{}/{}", r["variant"].as_str().unwrap(), r["seed"])).collect();
    assert_eq!(names, ["full/0", "oracle/0", "full/1", "oracle/1"]);
    for r in runs {
        assert!(r["psnr"].as_f64().is_some_and(|p| p.is_finite() && p > 5.0), "{r}");
        assert!(r["train_s"].as_f64().unwrap() > 0.0 && r["peak_rss_mib"].as_f64().unwrap() > 10.0, "{r}");
    }
    // Two seeds train two different models; each variant's row is the mean of its two runs.
    assert_ne!(runs[0]["psnr"], runs[2]["psnr"]);
    let variants = v["variants"].as_array().unwrap();
    let mean = |i: usize, j: usize| (runs[i]["psnr"].as_f64().unwrap() + runs[j]["psnr"].as_f64().unwrap()) / 2.0;
    assert_eq!(variants[0]["runs"], 2);
    assert!((variants[0]["psnr"].as_f64().unwrap() - mean(0, 2)).abs() < 1e-9 && (variants[1]["psnr"].as_f64().unwrap() - mean(1, 3)).abs() < 1e-9);
    let gap = v["oracle_minus_full_db"].as_f64().unwrap();
    assert!((gap - (mean(1, 3) - mean(0, 2))).abs() < 1e-9);
    assert!(dir.join("results.json").exists() && dir.join("scene-sharp/scene.json").exists());
    // An unknown variant is a usage error.
    let o = d2rf(&["bench", "model", "--dir", dir.to_str().unwrap(), "--variants", "full,bogus"]);
    assert_eq!(o.status.code(), Some(2), "{}", String::from_utf8_lossy(&o.stderr));
}

/// `d2rf bench step` on the smoke preset: every configuration timed, the step's phases and its
/// products recorded, the results file's step section written.
#[test]
fn bench_step_profiles_and_times_each_configuration() {
    let tmp = tempfile::tempdir().unwrap();
    let (dir, results) = (tmp.path().join("bench"), tmp.path().join("RESULTS.md"));
    let o = d2rf(&["bench", "step", "--dir", dir.to_str().unwrap(), "--preset", "smoke", "--steps", "3", "--repeats", "1", "--results", results.to_str().unwrap(), "--json"]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}\n{err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    let configs = v["configs"].as_array().unwrap();
    assert_eq!(configs.len(), 5);
    assert!(configs.iter().all(|c| c["median"].as_f64().unwrap() > 0.0), "{v}");
    let phases: Vec<&str> = v["profile"]["phases"].as_array().unwrap().iter().map(|p| p["name"].as_str().unwrap()).collect();
    for p in ["step", "sampling", "forward", "backward", "adam", "decoder matmuls"] {
        assert!(phases.contains(&p), "{p} missing from {phases:?}");
    }
    assert!(v["profile"]["forward_matmul_flops"].as_u64().unwrap() > 0);
    assert!(v["profile"]["first_step"].as_array().unwrap().iter().any(|o| o["op"] == "matmul"));
    let md = std::fs::read_to_string(&results).unwrap();
    assert!(md.contains("<!-- step:begin -->") && md.contains("| 2 threads, 2 shards |"), "{md}");
}
