//! Bad inputs: each exits with its code and names the file and the problem; NaN/Inf inside maps a
//! user gives is refused.

use std::path::{Path, PathBuf};

use serde_json::{json, Value};

use crate::common::*;
use crate::{cached, demo, s};




fn make_image(path: &Path, w: u32, h: u32) {
    py(&format!("import cv2, numpy as np\ncv2.imwrite({:?}, (np.random.default_rng(2).random(({h}, {w}, 3)) * 255).astype(np.uint8))\n", path.to_str().unwrap()));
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
