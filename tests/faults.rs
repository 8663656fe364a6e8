//! Fault tests of the `d2rf` binary: a corpus of bad inputs, `kill -9` at seeded random points of a
//! smoke run (training included), a file-size limit (disk full) and NaN/Inf inside inputs.
//!
//! Each prints a `FAULTS …` line with its counts (what `examples/bench/RESULTS.md` quotes):
//! `cargo test --release --test faults -- --nocapture 2>&1 | grep FAULTS`.

mod common;
use common::*;

use std::collections::BTreeMap;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::{json, Value};




fn s(p: &Path) -> String {
    p.to_str().unwrap().to_string()
}




fn make_image(path: &Path, w: u32, h: u32) {
    py(&format!("import cv2, numpy as np\ncv2.imwrite({:?}, (np.random.default_rng(2).random(({h}, {w}, 3)) * 255).astype(np.uint8))\n", path.to_str().unwrap()));
}

/// Complete artifacts in a workspace's cache, per stage.
fn cached(ws: &Path) -> BTreeMap<String, usize> {
    let mut out = BTreeMap::new();
    let Ok(dirs) = std::fs::read_dir(ws.join("cache")) else { return out };
    for d in dirs.flatten() {
        let n = std::fs::read_dir(d.path()).map(|e| e.flatten().filter(|a| a.path().join("manifest.json").exists()).count()).unwrap_or(0);
        if n > 0 {
            out.insert(d.file_name().to_string_lossy().into_owned(), n);
        }
    }
    out
}

/// The demo's nerfstudio cameras, as JSON (for making bad variants of it).
fn demo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/demo")
}

fn demo_transforms() -> Value {
    serde_json::from_slice(&std::fs::read(demo().join("transforms.json")).unwrap()).unwrap()
}

/// Writes `v` as JSON text, then replaces each `("@KEY@", "literal")` in the text (NaN, 1e999).
fn write_json_with(path: &Path, v: &Value, literals: &[(&str, &str)]) {
    let mut t = serde_json::to_string_pretty(v).unwrap();
    for (k, lit) in literals {
        t = t.replace(&format!("\"{k}\""), lit);
    }
    std::fs::write(path, t).unwrap();
}

struct Case {
    args: Vec<String>,
    code: i32,
    names: Vec<String>,
    /// Workspaces that must hold no artifact afterwards.
    nothing_cached_in: Vec<PathBuf>,
    /// Paths that must not exist afterwards (a plan-level error creates nothing).
    not_created: Vec<PathBuf>,
}

fn case(args: &[&str], code: i32, names: &[&str]) -> Case {
    Case { args: args.iter().map(|a| a.to_string()).collect(), code, names: names.iter().map(|n| n.to_string()).collect(), nothing_cached_in: vec![], not_created: vec![] }
}

impl Case {
    fn cached_nothing(mut self, ws: &Path) -> Self {
        self.nothing_cached_in.push(ws.to_path_buf());
        self
    }
    fn creates_nothing(mut self, paths: &[&Path]) -> Self {
        self.not_created.extend(paths.iter().map(|p| p.to_path_buf()));
        self
    }
}

/// One table of bad inputs: each exits with its code, names the file (or key) and the problem,
/// prints the OS's reason at most once, never panics, and caches nothing.
#[test]
fn bad_input_corpus() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let p = |name: &str| dir.join(name);
    // Files.
    let video = p("x.mp4");
    std::fs::write(&video, b"x").unwrap();
    let empty = p("empty.mp4");
    std::fs::write(&empty, b"").unwrap();
    let a_file = p("a-file");
    std::fs::write(&a_file, b"not a folder").unwrap();
    let textfile = p("notes.mp4");
    std::fs::write(&textfile, b"this is not a video\n").unwrap();
    let good = p("good.mp4");
    make_video(&good, 30, 96, 64);
    let truncated = p("truncated.mp4");
    let bytes = std::fs::read(&good).unwrap();
    std::fs::write(&truncated, &bytes[..bytes.len() / 3]).unwrap();
    let no_images = p("no_images");
    std::fs::create_dir(&no_images).unwrap();
    std::fs::write(no_images.join("readme.txt"), b"hi").unwrap();
    let mixed = p("mixed");
    std::fs::create_dir(&mixed).unwrap();
    make_image(&mixed.join("a.png"), 32, 24);
    make_image(&mixed.join("b.png"), 40, 24);
    let broken_png = p("broken_png");
    std::fs::create_dir(&broken_png).unwrap();
    make_image(&broken_png.join("a.png"), 32, 24);
    std::fs::write(broken_png.join("b.png"), b"\x89PNG\r\n\x1a\n but then nothing").unwrap();
    // Cameras (--poses, render --cameras): NaN, Inf, a number out of range, not a rotation, …
    let t = demo_transforms();
    let with = |f: &dyn Fn(&mut Value)| {
        let mut v = t.clone();
        f(&mut v);
        v
    };
    write_json_with(&p("nan.json"), &with(&|v| v["frames"][3]["transform_matrix"][0][3] = json!("@NAN@")), &[("@NAN@", "NaN")]);
    write_json_with(&p("inf.json"), &with(&|v| v["frames"][5]["transform_matrix"][1][3] = json!("@INF@")), &[("@INF@", "1e999")]);
    write_json_with(&p("infinity.json"), &with(&|v| v["fl_x"] = json!("@INF@")), &[("@INF@", "Infinity")]);
    write_json_with(&p("scaled.json"), &with(&|v| v["frames"][2]["transform_matrix"][0][0] = json!(3.0)), &[]);
    write_json_with(&p("late.json"), &with(&|v| v["frames"][1]["time"] = json!(1.5)), &[]);
    write_json_with(&p("nofocal.json"), &with(&|v| drop(v.as_object_mut().unwrap().remove("fl_x"))), &[]);
    write_json_with(&p("noframes.json"), &with(&|v| v["frames"] = json!([])), &[]);
    write_json_with(&p("list.json"), &json!([1, 2, 3]), &[]);
    let named = |names: &[&str]| {
        let mut v = t.clone();
        v["frames"].as_array_mut().unwrap().truncate(names.len());
        for (f, n) in v["frames"].as_array_mut().unwrap().iter_mut().zip(names) {
            f["file_path"] = json!(n);
        }
        v
    };
    write_json_with(&p("dup.json"), &named(&["a.png", "sub/a.png", "./a.png"]), &[]);
    write_json_with(&p("escape.json"), &named(&["a.png", "../../outside.png"]), &[]);
    std::fs::write(p("garbage.json"), b"{\"frames\": [").unwrap();
    py(&format!(
        "import numpy as np\n\
         a = np.tile(np.r_[np.eye(3, 4).ravel()[:4], 0, np.eye(3, 4).ravel()[4:8], 0, np.eye(3, 4).ravel()[8:], 0, 1.0, 100.0][:17], (8, 1))\n\
         a[:, 4] = 64; a[:, 9] = 96; a[:, 14] = 80\n\
         b = a.copy(); b[2, 3] = np.nan; np.save({nan:?}, b)\n\
         c = a.copy(); c[4, 16] = np.inf; np.save({inf:?}, c)\n\
         np.save({shape:?}, a[:, :5])\n",
        nan = s(&p("nan_poses_bounds.npy")),
        inf = s(&p("inf_poses_bounds.npy")),
        shape = s(&p("short_poses_bounds.npy")),
    ));
    // Models and configs.
    std::fs::write(p("model.onnx"), b"this is a text file, not a model").unwrap();
    std::fs::write(p("bad.json"), b"{ not json").unwrap();
    std::fs::write(p("list-config.json"), b"[1]").unwrap();
    std::fs::write(p("typo-config.json"), b"{\"frames.max_frame\": 4}").unwrap();
    // A workspace made by the engine (no Python): plan-less, with one frames artifact.
    let hand = p("hand");
    {
        use d2rf_pipeline::{workspace::Pointer, KeyInputs, Workspace};
        let ws = Workspace::open(&hand, None).unwrap();
        let build = ws.store.new_build_dir("frames", &d2rf_pipeline::CacheKey("0".repeat(64))).unwrap();
        std::fs::write(build.join("frames.json"), "{}").unwrap();
        let ki = KeyInputs { stage: "frames".into(), version: 1, params: json!({}), inputs: Default::default(), files: Default::default(), python: None };
        let m = ws.store.commit(&build, ki, 0.0, Default::default(), Value::Null).unwrap();
        ws.set_pointer(&Pointer { stage: "frames".into(), version: 1, key: m.key }).unwrap();
    }
    let (v, ws, missing, out) = (s(&video), s(&p("ws")), s(&p("missing")), s(&p("out")));
    let ws_p = p("ws");
    let never = [ws_p.as_path(), &p("missing"), &p("out")];
    let run_ws = |i: usize| p(&format!("run{i}"));
    let mut cases: Vec<Case> = vec![
        // The workspace and the lock.
        case(&["pipeline", "run", &v, "-w", &s(&a_file)], 1, &["cannot create the workspace", "a-file", "File exists"]).creates_nothing(&never),
        case(&["pipeline", "run", &v, "-w", "/sys"], 1, &["/sys/.lock", "denied"]).creates_nothing(&never),
        case(&["eval", "-w", &missing, "--gt", &s(dir)], 2, &["missing", "not a d2rf workspace"]).creates_nothing(&never),
        case(&["render", "-w", &missing, "--out", &out], 2, &["missing", "not a d2rf workspace"]).creates_nothing(&never),
        case(&["export", "-w", &missing, "--out", &out], 2, &["missing", "not a d2rf workspace"]).creates_nothing(&never),
        case(&["pipeline", "status", "-w", &missing], 2, &["missing", "not a d2rf workspace"]).creates_nothing(&never),
        case(&["stage", "run", "flow", "-w", &missing], 2, &["missing", "not a d2rf workspace"]).creates_nothing(&never),
        case(&["cache", "gc", "-w", &missing], 2, &["missing", "not a d2rf workspace"]).creates_nothing(&never),
        case(&["cache", "verify", "-w", &missing], 2, &["missing", "not a d2rf workspace"]).creates_nothing(&never),
        // Plan-level values, found before any stage runs.
        case(&["pipeline", "run", &s(&empty), "-w", &ws], 2, &["empty.mp4", "empty file"]).creates_nothing(&never),
        case(&["pipeline", "run", &s(&p("nope.mp4")), "-w", &ws], 2, &["nope.mp4", "no such file"]).creates_nothing(&never),
        case(&["pipeline", "run", &v, "-w", &ws, "--config", &s(&p("nope.json"))], 2, &["--config", "nope.json", "no such file"]).creates_nothing(&never),
        case(&["pipeline", "run", &v, "-w", &ws, "--config", &s(&p("bad.json"))], 2, &["bad.json", "not JSON"]).creates_nothing(&never),
        case(&["pipeline", "run", &v, "-w", &ws, "--config", &s(&p("list-config.json"))], 2, &["list-config.json", "expected an object"]).creates_nothing(&never),
        case(&["pipeline", "run", &v, "-w", &ws, "--config", &s(&p("typo-config.json"))], 2, &["frames.max_frame", "max_frames"]).creates_nothing(&never),
        case(&["pipeline", "run", &v, "-w", &ws, "--ablation", "no-blur"], 2, &["train.ablation", "no-blur", "no-defocus"]).creates_nothing(&never),
        case(&["pipeline", "run", &v, "-w", &ws, "--set", "frames.max_frames=-5"], 2, &["frames.max_frames", "-5"]).creates_nothing(&never),
        case(&["pipeline", "run", &v, "-w", &ws, "--set", "flow.scale=9.0"], 2, &["flow", "scale", "9"]).creates_nothing(&never),
        case(&["pipeline", "run", &v, "-w", &ws, "--set", "frames"], 2, &["frames", "stage.key=value"]).creates_nothing(&never),
        case(&["pipeline", "run", &v, "-w", &ws, "--set", "flow.timeout_s=-1"], 2, &["flow.timeout_s", "positive number of seconds"]).creates_nothing(&never),
        case(&["pipeline", "run", &v, "-w", &ws, "--set", "train.timeout_s=60"], 2, &["train.timeout_s", "no Python worker"]).creates_nothing(&never),
        case(&["pipeline", "run", &v, "-w", &ws, "--preset", "quick"], 2, &["quick", "valid presets"]).creates_nothing(&never),
        case(&["pipeline", "run", &v, "-w", &ws, "--depth-model", &s(&p("model.onnx"))], 2, &["model.onnx", "not an ONNX model"]).creates_nothing(&never),
        case(&["pipeline", "run", &v, "-w", &ws, "--flow-model", &s(&p("nope.onnx"))], 2, &["nope.onnx", "no such file"]).creates_nothing(&never),
        // A poses file: read and checked in full before anything runs.
        case(&["pipeline", "run", &v, "-w", &ws, "--poses", &s(&p("nan.json"))], 2, &["nan.json", "not JSON"]).creates_nothing(&never),
        case(&["pipeline", "run", &v, "-w", &ws, "--poses", &s(&p("inf.json"))], 2, &["inf.json", "not JSON"]).creates_nothing(&never),
        case(&["pipeline", "run", &v, "-w", &ws, "--poses", &s(&p("infinity.json"))], 2, &["infinity.json", "not JSON"]).creates_nothing(&never),
        case(&["pipeline", "run", &v, "-w", &ws, "--poses", &s(&p("nan_poses_bounds.npy"))], 2, &["nan_poses_bounds.npy", "finite"]).creates_nothing(&never),
        case(&["pipeline", "run", &v, "-w", &ws, "--poses", &s(&p("inf_poses_bounds.npy"))], 2, &["inf_poses_bounds.npy", "bounds"]).creates_nothing(&never),
        case(&["pipeline", "run", &v, "-w", &ws, "--poses", &s(&p("short_poses_bounds.npy"))], 2, &["short_poses_bounds.npy", "17"]).creates_nothing(&never),
        case(&["pipeline", "run", &v, "-w", &ws, "--poses", &s(&p("scaled.json"))], 2, &["scaled.json", "frame 2", "not a rotation"]).creates_nothing(&never),
        case(&["pipeline", "run", &v, "-w", &ws, "--poses", &s(&p("late.json"))], 2, &["late.json", "frame 1", "time"]).creates_nothing(&never),
        case(&["pipeline", "run", &v, "-w", &ws, "--poses", &s(&p("nofocal.json"))], 2, &["nofocal.json", "fl_x"]).creates_nothing(&never),
        case(&["pipeline", "run", &v, "-w", &ws, "--poses", &s(&p("garbage.json"))], 2, &["garbage.json", "not JSON"]).creates_nothing(&never),
        // Batch folders.
        case(&["pipeline", "batch", &missing, "--out", &out], 2, &["batch folder", "missing", "no such file"]).creates_nothing(&never),
        case(&["pipeline", "batch", &v, "--out", &out], 2, &["batch folder", "x.mp4", "not a folder"]).creates_nothing(&never),
        case(&["pipeline", "batch", &s(&no_images), "--out", &out], 2, &["no_images", "no videos"]).creates_nothing(&never),
        case(&["pipeline", "batch", &s(&mixed), "--out", &out, "--shard", "3/2"], 2, &["--shard 3/2"]).creates_nothing(&never),
        // render --cameras: checked before the model is loaded.
        case(&["render", "-w", &s(&hand), "--cameras", &s(&p("nan.json")), "--out", &out], 2, &["nan.json", "not JSON"]).creates_nothing(&never),
        case(&["render", "-w", &s(&hand), "--cameras", &s(&p("noframes.json")), "--out", &out], 2, &["noframes.json", "list is empty"]).creates_nothing(&never),
        case(&["render", "-w", &s(&hand), "--cameras", &s(&p("list.json")), "--out", &out], 2, &["list.json", "not a JSON object"]).creates_nothing(&never),
        case(&["render", "-w", &s(&hand), "--cameras", &s(&p("nope.json")), "--out", &out], 2, &["nope.json", "no such file"]).creates_nothing(&never),
        case(&["render", "-w", &s(&hand), "--cameras", &s(&p("dup.json")), "--out", &out], 2, &["dup.json", "frames 0 (a.png), 2 (./a.png) would all be written as a.png"]).creates_nothing(&never),
        case(&["render", "-w", &s(&hand), "--cameras", &s(&p("escape.json")), "--out", &out], 2, &["escape.json", "frame 1 (../../outside.png)", "outside --out"]).creates_nothing(&never),
        case(&["render", "-w", &s(&hand), "--out", &out], 2, &["hand", "no poses artifact"]).creates_nothing(&never),
        case(&["stage", "run", "bogus", "-w", &s(&hand)], 2, &["bogus", "unknown stage"]).creates_nothing(&never),
    ];
    // Inputs only the frames stage can judge (it runs, fails naming the file, caches nothing).
    for (i, (input, expect)) in [
        (textfile.clone(), "not a video"),
        (truncated.clone(), "truncated"),
        (no_images.clone(), "no images"),
        (mixed.clone(), "differs"),
        (broken_png.clone(), "b.png"),
    ]
    .into_iter()
    .enumerate()
    {
        let name = input.file_name().unwrap().to_string_lossy().into_owned();
        cases.push(case(&["pipeline", "run", &s(&input), "-w", &s(&run_ws(i)), "--until", "frames"], 1, &[&name, expect]).cached_nothing(&run_ws(i)));
    }
    let tried = cases.len();
    let mut handled = 0;
    let mut failures = Vec::new();
    for c in &cases {
        let args: Vec<&str> = c.args.iter().map(String::as_str).collect();
        let o = d2rf(&args);
        let (stdout, err) = text(&o);
        let shown = args.join(" ").replace(&s(dir), "[TMP]");
        let mut problems = Vec::new();
        if o.status.code() != Some(c.code) {
            problems.push(format!("exit {:?}, expected {}", o.status.code(), c.code));
        }
        for n in &c.names {
            if !err.contains(n.as_str()) {
                problems.push(format!("the error does not name '{n}'"));
            }
        }
        if err.matches("os error").count() > 1 {
            problems.push("the OS's reason is printed more than once".into());
        }
        if err.contains("panicked") || err.contains("internal error") {
            problems.push("a panic or internal error".into());
        }
        for w in &c.nothing_cached_in {
            if !cached(w).is_empty() || w.join("current/frames.json").exists() {
                problems.push(format!("{} cached {:?}", w.display(), cached(w)));
            }
        }
        for made in &c.not_created {
            if made.exists() {
                problems.push(format!("created {}", made.display()));
            }
        }
        if problems.is_empty() {
            handled += 1;
        } else {
            failures.push(format!("d2rf {shown}: {}\n  stdout: {}\n  stderr: {}", problems.join("; "), stdout.trim(), err.trim()));
        }
    }
    assert_eq!(std::fs::read(&a_file).unwrap(), b"not a folder");
    println!("FAULTS bad inputs handled {handled}/{tried}");
    assert!(tried >= 30, "the corpus has {tried} cases");
    assert!(failures.is_empty(), "{} of {tried} bad inputs mishandled:\n{}", failures.len(), failures.join("\n"));
}

/// splitmix64: a seeded, reproducible stream of numbers (no dependency for it).
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [lo, hi).
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (self.next() >> 11) as f64 / (1u64 << 53) as f64 * (hi - lo)
    }
}

const STAGES: [&str; 9] = ["frames", "sfm", "flow", "depth", "masks", "poses", "analyze", "train", "render"];

/// Each stage's current artifact: (key, content digest).
fn digests(ws: &Path) -> BTreeMap<String, (String, String)> {
    let mut out = BTreeMap::new();
    for st in STAGES {
        let Ok(p) = std::fs::read(ws.join("current").join(format!("{st}.json"))) else { continue };
        let p: Value = serde_json::from_slice(&p).unwrap();
        let dir = ws.join("cache").join(format!("{st}-v{}", p["version"])).join(p["key"].as_str().unwrap());
        let m: Value = serde_json::from_slice(&std::fs::read(dir.join("manifest.json")).unwrap()).unwrap();
        out.insert(st.to_string(), (p["key"].as_str().unwrap().to_string(), m["content_digest"].as_str().unwrap().to_string()));
    }
    out
}

/// The step of training's newest complete checkpoint (0 when none).
fn latest_checkpoint(ws: &Path) -> u64 {
    let Ok(keys) = std::fs::read_dir(ws.join("scratch/train")) else { return 0 };
    keys.flatten()
        .filter_map(|k| std::fs::read_to_string(k.path().join("checkpoints/latest")).ok())
        .filter_map(|name| name.trim().trim_start_matches("step-").parse::<u64>().ok())
        .max()
        .unwrap_or(0)
}

/// The stages `pid` is building now (its `tmp/<stage>-<key>-<pid>` folders).
fn building(ws: &Path, pid: u32) -> Vec<String> {
    let suffix = format!("-{pid}");
    let mut out: Vec<String> = std::fs::read_dir(ws.join("tmp"))
        .map(|d| {
            d.flatten()
                .filter_map(|e| {
                    let n = e.file_name().to_string_lossy().into_owned();
                    let stage = n.strip_suffix(&suffix)?.split('-').next()?.to_string();
                    STAGES.contains(&stage.as_str()).then_some(stage)
                })
                .collect()
        })
        .unwrap_or_default();
    out.sort();
    out
}

/// `kill -9` at ≥ 20 seeded random points of a smoke run (every stage, training the most), each
/// followed by a check that nothing false is cached; the run then completes with every stage's
/// artifact identical (key and content digest) to an uninterrupted run's.
///
/// A kill point is a stage and a fraction of that stage's uninterrupted build time, counted from
/// the moment its build folder appears (in training: from the checkpoint that opens one of its
/// thirds), and never later than the start of a stage that needs it. COLMAP's triangulation is not reproducible from run to
/// run (issue 22, item 8), so after the kills inside sfm the interrupted workspace is given the
/// uninterrupted run's sfm artifact, under the same key, as a shared cache would.
#[test]
fn kill_9_at_seeded_points_resumes_to_identical_artifacts() {
    let tmp = tempfile::tempdir().unwrap();
    python();
    let video = demo().join("video.mp4");
    let poses = demo().join("transforms.json");
    let run_args = |ws: &Path| -> Vec<String> {
        ["pipeline", "run", &s(&video), "-w", &s(ws), "--preset", "smoke", "--poses", &s(&poses), "--set", "render.video_frames=2", "--json"].iter().map(|a| a.to_string()).collect()
    };
    // The uninterrupted reference and each stage's build time.
    let a = tmp.path().join("a");
    let o = bin().args(run_args(&a)).output().unwrap();
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}\n{err}");
    let report: Value = serde_json::from_str(&out).unwrap();
    let seconds: BTreeMap<String, f64> = report["report"]["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| (s["stage"].as_str().unwrap().to_string(), s["seconds"].as_f64().unwrap_or(0.0)))
        .collect();
    let reference = digests(&a);
    assert_eq!(reference.len(), STAGES.len(), "{out}");

    // The kill points: two per stage in graph order, and two in each third of training (the
    // smoke preset checkpoints every 8 of its 24 steps: a resumed run starts at the last
    // checkpoint, so training's points count from the checkpoint that opens their third);
    // fractions seeded.
    let mut rng = Rng(22);
    let mut points: Vec<(&str, u64, f64)> = Vec::new();
    for st in STAGES {
        let thirds: &[u64] = if st == "train" { &[0, 1, 2] } else { &[0] };
        for third in thirds {
            let mut f: Vec<f64> = (0..2).map(|_| rng.uniform(0.05, 0.95)).collect();
            f.sort_by(f64::total_cmp);
            points.extend(f.into_iter().map(|x| (st, *third, x)));
        }
    }
    let b = tmp.path().join("b");
    let (mut tried, mut survived) = (0, 0);
    let mut landed: BTreeMap<String, usize> = BTreeMap::new();
    let mut problems = Vec::new();
    let mut sfm_given = false;
    let mut trail: Vec<String> = Vec::new();
    for (target, third, fraction) in &points {
        if *target != "frames" && *target != "sfm" && !sfm_given {
            // Give b the reference's sfm artifact (same key: frames are reproducible).
            let (key, _) = &reference["sfm"];
            let from = std::fs::read_dir(a.join("cache")).unwrap().flatten().find(|d| d.file_name().to_string_lossy().starts_with("sfm-v")).unwrap().path();
            let to = b.join("cache").join(from.file_name().unwrap()).join(key);
            std::fs::create_dir_all(to.parent().unwrap()).unwrap();
            let _ = std::fs::remove_dir_all(&to); // b's own, when a kill came only after it
            copy_dir(&from.join(key), &to);
            sfm_given = true;
        }
        let target_at = STAGES.iter().position(|s| s == target).unwrap();
        let mut child = bin().args(run_args(&b)).stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap();
        let pid = child.id();
        // Within training, a third is short (and timings vary with the machine's load): its
        // point is at most 0.3 s past the checkpoint that opens it.
        let span = if *target == "train" { (seconds["train"] / 3.0).min(0.3) } else { seconds[*target] };
        let dur = Duration::from_secs_f64(span * fraction);
        // Stages that start only once the target is done: when one of them starts, the kill
        // comes at once (so no kill point is ever skipped past, however fast this run is).
        let first_dependant = match target_at {
            1 => 3,     // sfm: depth (flow runs beside it)
            2 | 3 => 4, // flow, depth: masks
            p => p + 1,
        };
        let mut seen: Option<Instant> = None;
        let exited = loop {
            if let Some(st) = child.try_wait().unwrap() {
                break Some(st);
            }
            let now = building(&b, pid);
            let dependant = now.iter().any(|s| STAGES.iter().position(|x| x == s).unwrap() >= first_dependant);
            if dependant {
                break None;
            }
            // Training's thirds open with a checkpoint (every 8 of the smoke preset's 24 steps).
            let reached = now.iter().any(|s| s == target) && (*third == 0 || latest_checkpoint(&b) >= 8 * third);
            if seen.is_none() && reached {
                seen = Some(Instant::now());
            }
            if seen.is_some_and(|t| t.elapsed() >= dur) {
                break None;
            }
            std::thread::sleep(Duration::from_millis(5));
        };
        if exited.is_some() {
            continue; // it finished before the point: not a kill
        }
        let at = building(&b, pid);
        // SAFETY: signals the child this test started.
        unsafe {
            libc::kill(pid as i32, libc::SIGKILL);
        }
        child.wait().unwrap();
        tried += 1;
        let where_ = if at.is_empty() { "between stages".to_string() } else { at.join("+") };
        trail.push(format!("{target}/{third}@{fraction:.2} (+{:.2}s of {span:.2}s) → {where_}", seen.map_or(0.0, |t| t.elapsed().as_secs_f64())));
        *landed.entry(where_.clone()).or_default() += 1;
        // Nothing false cached: every artifact verifies, every pointer names a complete one.
        let o = d2rf(&["cache", "verify", "-w", &s(&b)]);
        let (vout, verr) = text(&o);
        if o.status.success() {
            survived += 1;
        } else {
            problems.push(format!("after a kill in {where_} ({target} third {third} at {fraction:.2}): cache verify:\n{vout}\n{verr}"));
        }
    }
    // The rerun completes, and removes the killed builds' leftovers.
    let o = bin().args(run_args(&b)).output().unwrap();
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}\n{err}");
    let leftovers: Vec<_> = std::fs::read_dir(b.join("tmp")).map(|d| d.flatten().map(|e| e.file_name()).collect()).unwrap_or_default();
    let resumed = digests(&b);
    let differing: Vec<&str> = STAGES.iter().copied().filter(|s| reference.get(*s) != resumed.get(*s)).collect();
    println!("FAULTS kills survived {survived}/{tried} (landed: {landed:?}); artifacts identical to the uninterrupted run: {}/{}", STAGES.len() - differing.len(), STAGES.len());
    assert!(problems.is_empty(), "{}", problems.join("\n"));
    assert!(tried >= 20, "only {tried} kills landed: {landed:?}");
    assert!(landed.keys().any(|k| k.contains("train")), "no kill landed in training: {landed:?}\n{}\nreference seconds {seconds:?}", trail.join("\n"));
    let files_differing: Vec<String> = differing.iter().flat_map(|st| files_that_differ(&artifact_of(&a, st), &artifact_of(&b, st)).into_iter().map(move |f| format!("{st}/{f}"))).collect();
    // For a text file that differs, its first differing line in each.
    let first_diff: Vec<String> = files_differing
        .iter()
        .filter(|f| f.ends_with(".json") || f.ends_with(".jsonl"))
        .filter_map(|f| {
            let (st, rel) = f.split_once('/')?;
            let (x, y) = (std::fs::read_to_string(artifact_of(&a, st).join(rel)).ok()?, std::fs::read_to_string(artifact_of(&b, st).join(rel)).ok()?);
            let n = x.lines().zip(y.lines()).position(|(p, q)| p != q).unwrap_or(x.lines().count().min(y.lines().count()));
            Some(format!("{f} line {n}: uninterrupted {:?} / resumed {:?} ({} / {} lines)", x.lines().nth(n), y.lines().nth(n), x.lines().count(), y.lines().count()))
        })
        .collect();
    assert!(differing.is_empty(), "artifacts differ from the uninterrupted run: {differing:?}; files: {files_differing:?}\n{}", first_diff.join("\n"));
    assert!(leftovers.is_empty(), "tmp/ keeps {leftovers:?}");

    // A file-size limit (a full disk, as far as the writer can tell) on a Rust-side writer: the
    // render command names the file and the cause, and leaves the workspace as it was.
    let views = tmp.path().join("views");
    let o = limited(bin().args(["render", "-w", &s(&b), "--out", &s(&views)]), 64).output().unwrap();
    let (_, err) = text(&o);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains(&s(&views)) && err.contains(".png") && err.contains("File too large"), "{err}");
    assert_eq!(err.matches("os error").count(), 1, "{err}");
    assert!(!views.join("000000.png").exists(), "a truncated image was left behind");
    assert_eq!(digests(&b), resumed);

    // render --cameras: names keep their sub-folders under --out, get .png when they have no
    // extension, and the summary counts what was written.
    let mut cams: Value = serde_json::from_slice(&std::fs::read(demo().join("test_cameras.json")).unwrap()).unwrap();
    let frames = cams["frames"].as_array_mut().unwrap();
    frames.truncate(3);
    for (f, name) in frames.iter_mut().zip(["left/a.png", "right/a.png", "./test/r_0"]) {
        f["file_path"] = json!(name);
    }
    let cams_file = tmp.path().join("cams.json");
    std::fs::write(&cams_file, cams.to_string()).unwrap();
    let named = tmp.path().join("named");
    let o = d2rf(&["render", "-w", &s(&b), "--cameras", &s(&cams_file), "--out", &s(&named), "--json"]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}\n{err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["views"], 3);
    assert_eq!(v["files"], json!(["left/a.png", "right/a.png", "test/r_0.png"]));
    assert_eq!(v["png_added"], json!(["test/r_0.png"]));
    for f in ["left/a.png", "right/a.png", "test/r_0.png"] {
        assert!(image_size(&named.join(f)) > 0, "{f}");
    }
}

/// The current artifact's folder of `stage`.
fn artifact_of(ws: &Path, stage: &str) -> PathBuf {
    let p: Value = serde_json::from_slice(&std::fs::read(ws.join("current").join(format!("{stage}.json"))).unwrap()).unwrap();
    ws.join("cache").join(format!("{stage}-v{}", p["version"])).join(p["key"].as_str().unwrap())
}

/// The files whose digests differ between two artifacts' manifests (or that only one has).
fn files_that_differ(x: &Path, y: &Path) -> Vec<String> {
    let files = |d: &Path| -> BTreeMap<String, Value> {
        manifest_of(d)["files"].as_array().unwrap().iter().map(|f| (f["path"].as_str().unwrap().to_string(), f["blake3"].clone())).collect()
    };
    let (fx, fy) = (files(x), files(y));
    fx.keys().chain(fy.keys()).filter(|k| fx.get(*k) != fy.get(*k)).cloned().collect::<std::collections::BTreeSet<_>>().into_iter().collect()
}

fn image_size(p: &Path) -> u64 {
    std::fs::metadata(p).map(|m| m.len()).unwrap_or(0)
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap().flatten() {
        let t = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &t);
        } else {
            std::fs::copy(e.path(), &t).unwrap();
        }
    }
}

/// `cmd` with the file-size limit `bytes` (RLIMIT_FSIZE) and SIGXFSZ ignored, so that a write
/// past the limit fails with EFBIG ("File too large") instead of killing the process.
fn limited(cmd: &mut Command, bytes: u64) -> &mut Command {
    // SAFETY: setrlimit and signal are async-signal-safe; nothing else runs before exec.
    unsafe {
        cmd.pre_exec(move || {
            let lim = libc::rlimit { rlim_cur: bytes as libc::rlim_t, rlim_max: bytes as libc::rlim_t };
            if libc::setrlimit(libc::RLIMIT_FSIZE, &lim) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
            Ok(())
        })
    }
}

/// A file-size limit hit by a Python worker: the error names the file and the cause, exit 1,
/// nothing cached; the same run without the limit then succeeds.
#[test]
fn a_file_size_limit_names_the_file_and_the_cause() {
    let tmp = tempfile::tempdir().unwrap();
    let video = tmp.path().join("clip.mp4");
    make_video(&video, 8, 192, 128);
    let ws = tmp.path().join("ws");
    let args = ["pipeline", "run", &s(&video), "-w", &s(&ws), "--until", "frames"];
    // Above the plan's and the logs' size, below one frame's (≈ 70 kB of noise).
    let o = limited(bin().args(args), 40 << 10).output().unwrap();
    let (out, err) = text(&o);
    assert_eq!(o.status.code(), Some(1), "{out}\n{err}");
    assert!(err.contains("frames/000000.png") && err.contains("File too large") && err.contains("file-size limit"), "{err}");
    assert!(cached(&ws).is_empty(), "{:?}", cached(&ws));
    let o = d2rf(&args);
    assert!(o.status.success(), "{}", text(&o).1);
    assert_eq!(cached(&ws).get("frames-v1"), Some(&1));
    println!("FAULTS file-size limit: named the file and the cause");
}

/// NaN/Inf inside maps a user gives (an imported NSFF scene's disparity and flow): refused, the
/// file named, nothing imported.
#[test]
fn nan_and_inf_in_imported_maps_are_refused_naming_the_file() {
    let tmp = tempfile::tempdir().unwrap();
    for (what, bad) in [("disp", "np.nan"), ("flow", "np.inf")] {
        let scene = tmp.path().join(format!("scene-{what}"));
        py(&format!(
            "import os, cv2, numpy as np\n\
             s = {scene:?}\n\
             for d in ('images', 'disp', 'flow_i1'): os.makedirs(os.path.join(s, d))\n\
             rng = np.random.default_rng(0)\n\
             rows = []\n\
             for i in range(4):\n\
             \x20   cv2.imwrite(os.path.join(s, 'images', f'{{i:05d}}.png'), (rng.random((24, 32, 3)) * 255).astype(np.uint8))\n\
             \x20   d = np.ones((24, 32), np.float32)\n\
             \x20   f = np.zeros((24, 32, 2), np.float32)\n\
             \x20   if i == 2 and {what:?} == 'disp': d[3, 4] = {bad}\n\
             \x20   if i == 1 and {what:?} == 'flow': f[5, 6, 0] = {bad}\n\
             \x20   np.save(os.path.join(s, 'disp', f'{{i:05d}}.npy'), d)\n\
             \x20   np.savez(os.path.join(s, 'flow_i1', f'{{i:03d}}_fwd.npz'), flow=f, mask=np.ones((24, 32), bool))\n\
             \x20   m = np.eye(3, 4); m[0, 3] = 0.1 * i\n\
             \x20   rows.append(np.r_[np.c_[m, [24, 32, 30]].ravel(), 1.0, 10.0])\n\
             np.save(os.path.join(s, 'poses_bounds.npy'), np.array(rows))\n",
            scene = s(&scene),
        ));
        let ws = tmp.path().join(format!("ws-{what}"));
        let o = d2rf(&["import", &s(&scene), "-w", &s(&ws)]);
        let (out, err) = text(&o);
        let file = if what == "disp" { "disp/00002.npy" } else { "flow_i1/001_fwd.npz" };
        assert_eq!(o.status.code(), Some(1), "{out}\n{err}");
        assert!(err.contains(file) && err.contains("NaN or Inf"), "{what}: {err}");
        assert!(cached(&ws).is_empty(), "{what}: {:?}", cached(&ws));
    }
    println!("FAULTS NaN/Inf in imported maps: 2/2 refused naming the file");
}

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

fn manifest_of(dir: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(dir.join("manifest.json")).unwrap()).unwrap()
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
