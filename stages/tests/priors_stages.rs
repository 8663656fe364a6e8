//! Integration tests of the depth, flow and masks stages through the real worker protocol.
//!
//! The interpreter is the worker environment's (`D2RF_PYTHON`, or the managed one). Tiny ONNX models are built with the `onnx` package and run
//! through the real loading, checking, pre-processing, inference and post-processing code.

use std::path::{Path, PathBuf};
use std::process::Command;

use d2rf_pipeline::{Progress, PythonEnv, Stage, StageError};
use d2rf_stages::{depth::Depth, flow::Flow, masks::Masks};
use serde_json::{json, Value};

mod common;

struct Env {
    env: PythonEnv,
    py: PathBuf,
}

/// The worker environment ($D2RF_PYTHON, or the managed one, created on first need).
fn env() -> Option<Env> {
    let env = common::worker_env().clone();
    let py = env.layout().python().to_path_buf();
    Some(Env { env, py })
}

fn run_stage(e: &Env, stage: &dyn Stage, params: Value, inputs: &[(&str, &Path)], files: &[(&str, &Path)], out: &Path) -> Result<(), StageError> {
    common::run_stage(&e.env, stage, params, inputs, files, out)
}

/// A synthetic scene (frames + poses + GT) written by the bench worker's scene maker.
fn scene(e: &Env, dir: &Path, w: u32, h: u32, n: u32) {
    scene_with_step(e, dir, w, h, n, 0.05);
}

/// The same, the camera moving `cam_step` sideways per frame.
fn scene_with_step(e: &Env, dir: &Path, w: u32, h: u32, n: u32, cam_step: f64) {
    let req = json!({"params": {"what": "make_scene", "w": w, "h": h, "frames": n, "seed": 1, "cam_step": cam_step},
                     "inputs": {}, "files": {}, "out_dir": dir});
    e.env.run_worker("bench_priors", &req, &Progress::hidden(), None).expect("make scene");
}

/// Runs a Python snippet with the worker interpreter, the worker package importable (for building
/// ONNX models, reading .npy and calling the benches' helpers).
fn py(e: &Env, code: &str, args: &[&str]) -> String {
    let out = Command::new(&e.py).env("PYTHONPATH", &e.env.layout().workers_dir).arg("-c").arg(code).args(args).output().expect("run python");
    assert!(out.status.success(), "python failed: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).trim().to_string()
}

const MAKE_MODELS: &str = r#"
import sys, onnx, numpy as np
from onnx import helper as h, TensorProto as T, numpy_helper as nh
out = sys.argv[1]
def save(name, nodes, inputs, outputs, inits, meta=None):
    g = h.make_graph(nodes, name, inputs, outputs, [nh.from_array(v, k) for k, v in inits.items()])
    m = h.make_model(g, opset_imports=[h.make_opsetid("", 17)])
    m.ir_version = 8
    for k, v in (meta or {}).items():
        e = m.metadata_props.add(); e.key = k; e.value = v
    onnx.checker.check_model(m)
    onnx.save(m, f"{out}/{name}.onnx")
rng = np.random.default_rng(0)
img = lambda n, c=3: h.make_tensor_value_info(n, T.FLOAT, ["N", c, "H", "W"])
# depth: conv 3->1 with dynamic N/H/W, relu + 0.1 (a positive "disparity")
w = (rng.random((1, 3, 3, 3)) * 0.1).astype(np.float32)
save("depth", [h.make_node("Conv", ["x", "w"], ["c"], pads=[1, 1, 1, 1]),
               h.make_node("Relu", ["c"], ["r"]), h.make_node("Add", ["r", "b"], ["y"])],
     [img("x")], [h.make_tensor_value_info("y", T.FLOAT, ["N", 1, "H", "W"])],
     {"w": w, "b": np.array([0.1], np.float32)}, {"d2rf.input_size": "64", "d2rf.multiple_of": "16"})
# depth with NaN output: sqrt(-1 - relu(conv))
save("depth_nan", [h.make_node("Conv", ["x", "w"], ["c"], pads=[1, 1, 1, 1]),
                   h.make_node("Relu", ["c"], ["r"]), h.make_node("Sub", ["m", "r"], ["s"]),
                   h.make_node("Sqrt", ["s"], ["y"])],
     [img("x")], [h.make_tensor_value_info("y", T.FLOAT, ["N", 1, "H", "W"])],
     {"w": w, "m": np.array([-1.0], np.float32)})
# wrong input rank: (3, H, W)
save("depth_rank3", [h.make_node("ReduceMean", ["x"], ["y"], keepdims=1, axes=[0])],
     [h.make_tensor_value_info("x", T.FLOAT, [3, "H", "W"])],
     [h.make_tensor_value_info("y", T.FLOAT, [1, "H", "W"])], {})
# flow: two images -> concat -> strided conv (zero weights, bias u=1, v=-0.5) at half resolution:
# at frame size the flow must come out as u=2, v=-1 (values are pixels of the output grid)
save("flow", [h.make_node("Concat", ["a", "b"], ["ab"], axis=1),
              h.make_node("Conv", ["ab", "w", "bias"], ["y"], strides=[2, 2], kernel_shape=[2, 2])],
     [img("a"), img("b")], [h.make_tensor_value_info("y", T.FLOAT, ["N", 2, "h", "w"])],
     {"w": np.zeros((2, 6, 2, 2), np.float32), "bias": np.array([1.0, -0.5], np.float32)},
     {"d2rf.multiple_of": "8", "d2rf.input_size": "80"})
# segmentation: 2 classes, class 1 wins everywhere (bias), dynamic H/W
save("seg", [h.make_node("Conv", ["x", "w", "bias"], ["y"], kernel_shape=[1, 1])],
     [img("x")], [h.make_tensor_value_info("y", T.FLOAT, ["N", 2, "H", "W"])],
     {"w": np.zeros((2, 3, 1, 1), np.float32), "bias": np.array([0.0, 1.0], np.float32)},
     {"d2rf.input_size": "32"})
print("ok")
"#;

const NPY_INFO: &str = r#"
import sys, numpy as np
a = np.load(sys.argv[1])
print(" ".join(str(s) for s in a.shape), a.dtype, float(np.nanmean(a[..., 0] if a.ndim == 3 else a)),
      float(np.nanmean(a[..., 1])) if a.ndim == 3 else 0.0, bool(np.isfinite(a).all()))
"#;

/// A stage output's summary.json.
fn summary(dir: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap()
}

fn err_text(r: Result<(), StageError>) -> String {
    match r {
        Ok(()) => panic!("expected an error"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn onnx_depth_and_flow_models_run_end_to_end() {
    let Some(e) = env() else { return };
    let t = tempfile::tempdir().unwrap();
    let sc = t.path().join("scene");
    scene(&e, &sc, 80, 48, 3);
    let models = t.path().join("models");
    std::fs::create_dir_all(&models).unwrap();
    assert_eq!(py(&e, MAKE_MODELS, &[models.to_str().unwrap()]), "ok");

    // depth: dynamic H/W model, input size from metadata, resized back to 80x48
    let out = t.path().join("depth");
    run_stage(&e, &Depth, json!({}), &[("frames", &sc), ("sfm", &sc)], &[("depth_model", &models.join("depth.onnx"))], &out)
        .expect("onnx depth");
    let info = py(&e, NPY_INFO, &[out.join("depth/000002.npy").to_str().unwrap()]);
    assert!(info.starts_with("48 80 float32"), "{info}");
    assert!(info.ends_with("True"), "{info}");
    assert!(out.join("confidence/000000.npy").exists() && out.join("preview/000000.png").exists());
    let depth_summary = summary(&out);
    assert_eq!(depth_summary["method"], "onnx");
    assert_eq!(depth_summary["model"]["settings"]["multiple_of"], 16, "metadata read: {depth_summary}");

    // flow: two-input model at half resolution: values rescaled to the frames' size (u=2, v=-1)
    let out = t.path().join("flow");
    run_stage(&e, &Flow, json!({}), &[("frames", &sc)], &[("flow_model", &models.join("flow.onnx"))], &out).expect("onnx flow");
    let info = py(&e, NPY_INFO, &[out.join("flow/000000_fwd.npy").to_str().unwrap()]);
    let v: Vec<&str> = info.split_whitespace().collect();
    assert_eq!(&v[..4], &["48", "80", "2", "float32"], "{info}");
    let (u, vv): (f64, f64) = (v[4].parse().unwrap(), v[5].parse().unwrap());
    assert!((u - 2.0).abs() < 1e-3 && (vv + 1.0).abs() < 1e-3, "flow rescaling: {info}");
    assert!(out.join("flow/000001_bwd.npy").exists() && out.join("flow/000000_fwd_mask.png").exists());

    // masks with a segmentation model whose class 1 covers everything: all moving
    let flow = out;
    let masks = t.path().join("masks");
    run_stage(&e, &Masks, json!({"seg": {"classes": [1]}}), &[("frames", &sc), ("flow", &flow), ("sfm", &sc)],
        &[("seg_model", &models.join("seg.onnx"))], &masks).expect("masks with seg model");
    let s = summary(&masks);
    assert!(s["moving_fraction"].as_f64().unwrap() > 0.99, "{s}");
}

#[test]
fn bad_models_fail_clearly() {
    let Some(e) = env() else { return };
    let t = tempfile::tempdir().unwrap();
    let sc = t.path().join("scene");
    scene(&e, &sc, 64, 48, 2);
    let models = t.path().join("models");
    std::fs::create_dir_all(&models).unwrap();
    assert_eq!(py(&e, MAKE_MODELS, &[models.to_str().unwrap()]), "ok");
    let not_onnx = models.join("not.onnx");
    std::fs::write(&not_onnx, b"this is not a protobuf").unwrap();
    let inputs = [("frames", sc.as_path()), ("sfm", sc.as_path())];
    let depth = |m: &Path, tag: &str| run_stage(&e, &Depth, json!({}), &inputs, &[("depth_model", m)], &t.path().join(tag));

    let msg = err_text(depth(&models.join("depth_rank3.onnx"), "rank"));
    assert!(msg.contains("depth") && msg.contains("rank 3") && msg.contains("expected"), "{msg}");
    let msg = err_text(depth(&models.join("depth_nan.onnx"), "nan"));
    assert!(msg.contains("NaN") && msg.contains("depth_nan.onnx"), "{msg}");
    assert!(!t.path().join("nan/depth/000000.npy").exists(), "nothing written on NaN");
    let msg = err_text(depth(&not_onnx, "notonnx"));
    assert!(msg.contains("not a valid ONNX model") || msg.contains("cannot load"), "{msg}");
    let msg = err_text(depth(&models.join("missing.onnx"), "missing"));
    assert!(msg.contains("missing.onnx"), "{msg}");
    // a depth model where a flow model belongs: named expectation
    let msg = err_text(run_stage(&e, &Flow, json!({}), &[("frames", &sc)], &[("flow_model", &models.join("depth.onnx"))], &t.path().join("f")));
    assert!(msg.contains("flow") && msg.contains("two image inputs"), "{msg}");
    // bad params never reach Python
    let msg = err_text(run_stage(&e, &Flow, json!({"method": "magic"}), &[("frames", &sc)], &[], &t.path().join("g")));
    assert!(msg.contains("method"), "{msg}");
}

/// Frames of a weakly textured wall (smooth blobs at 4 % contrast) sliding 2.5 px right per frame,
/// with frames.json: DIS's patches find no unique match there, DeepFlow's smoothness does.
const WEAK_WALL: &str = r#"
import sys, os, json, numpy as np, cv2
out = sys.argv[1]; os.makedirs(os.path.join(out, "frames"))
H, W = 96, 128
rng = np.random.default_rng(0)
waves = rng.uniform([0.02, 0.02, 0], [0.08, 0.08, 6], (4, 3))
files = []
for i in range(4):
    y, x = np.mgrid[0:H, 0:W].astype(np.float32); x -= 2.5 * i
    img = np.clip((0.5 + 0.04 * sum(np.sin(x * a + y * b + c) for a, b, c in waves)) * 255, 0, 255).astype(np.uint8)
    files.append(f"frames/{i:06d}.png"); cv2.imwrite(os.path.join(out, files[-1]), cv2.merge([img] * 3))
json.dump({"width": W, "height": H, "frames": [{"file": f} for f in files]}, open(os.path.join(out, "frames.json"), "w"))
"#;

/// EPE of the flow artifact's forward flows against a uniform (2.5, 0), inside an 8 px border.
const SLIDE_EPE: &str = "import sys,numpy as np; print(float(np.mean([np.sqrt(((np.load(f'{sys.argv[1]}/flow/{i:06d}_fwd.npy')[8:-8, 8:-8] - [2.5, 0]) ** 2).sum(-1)).mean() for i in range(3)])))";

#[test]
fn a_clip_where_dis_disagrees_with_itself_takes_deepflow() {
    let Some(e) = env() else { return };
    let t = tempfile::tempdir().unwrap();
    let sc = t.path().join("wall");
    py(&e, WEAK_WALL, &[sc.to_str().unwrap()]);
    let (probed, plain) = (t.path().join("probed"), t.path().join("plain"));
    run_stage(&e, &Flow, json!({}), &[("frames", &sc)], &[], &probed).expect("flow");
    run_stage(&e, &Flow, json!({"fallback_ratio": 0}), &[("frames", &sc)], &[], &plain).expect("flow without the probe");
    let (s, s0) = (summary(&probed), summary(&plain));
    assert_eq!(s["method"], "deepflow", "{s}");
    assert!(s["probe"]["ratio"].as_f64().unwrap() >= 1.7, "{s}");
    assert!(s["probe"]["reason"].as_str().unwrap().contains("DeepFlow"), "{s}");
    assert_eq!((s0["method"].as_str(), s0.get("probe")), (Some("dis"), None), "{s0}");
    let epe: f64 = py(&e, SLIDE_EPE, &[probed.to_str().unwrap()]).parse().unwrap();
    let epe0: f64 = py(&e, SLIDE_EPE, &[plain.to_str().unwrap()]).parse().unwrap();
    assert!(epe < 0.15 && epe0 > 2.0 * epe, "EPE with the probe {epe}, DIS alone {epe0}");
    // The probe's pairs are reused, not recomputed: the clip comes out exactly as DeepFlow alone.
    let deep = t.path().join("deep");
    run_stage(&e, &Flow, json!({"method": "deepflow"}), &[("frames", &sc)], &[], &deep).expect("deepflow");
    let same = "import sys,glob,os,numpy as np; fs=sorted(glob.glob(sys.argv[1] + '/flow/*.npy')); \
        print(len(fs), all(np.array_equal(np.load(f), np.load(os.path.join(sys.argv[2], 'flow', os.path.basename(f)))) for f in fs))";
    assert_eq!(py(&e, same, &[probed.to_str().unwrap(), deep.to_str().unwrap()]), "6 True");
}

/// The benches' depth score: one pixel whose scale-shift-aligned disparity comes out near zero
/// (1/x: a depth of 200) must not decide the mean; the aligned depth is held to the true range.
#[test]
fn depth_abs_rel_holds_the_aligned_depth_to_the_true_range() {
    let Some(e) = env() else { return };
    let t = tempfile::tempdir().unwrap();
    scene(&e, &t.path().join("scene"), 32, 18, 2); // materialises the worker package
    let code = "import numpy as np\nfrom d2rf_workers.bench_priors_base import abs_rel_aligned\n\
        z = np.linspace(1.0, 10.0, 100).reshape(10, 10); d = 1.0 / z; d[0, 0] = -0.03\n\
        a, _, al = abs_rel_aligned(d, z)\nprint(a, float((1.0 / al).max()))";
    let v: Vec<f64> = py(&e, code, &[]).split_whitespace().map(|x| x.parse().unwrap()).collect();
    // Without the hold the one pixel makes the mean 2.10 (0.18 with it).
    assert!(v[0] < 0.25 && v[1] <= 10.0 + 1e-9, "AbsRel {} with the deepest aligned depth {}", v[0], v[1]);
}

#[test]
fn classical_flow_depth_masks_on_a_synthetic_scene() {
    let Some(e) = env() else { return };
    let t = tempfile::tempdir().unwrap();
    let sc = t.path().join("scene");
    scene(&e, &sc, 128, 72, 4);
    let flow = t.path().join("flow");
    run_stage(&e, &Flow, json!({}), &[("frames", &sc)], &[], &flow).expect("flow");
    let s = summary(&flow);
    assert_eq!(s["method"], "dis", "a textured scene keeps DIS: {}", s["probe"]);
    for f in ["flow/000000_fwd.npy", "flow/000003_bwd.npy", "flow/000002_fwd_mask.png", "flow_preview/000000_fwd.png"] {
        assert!(flow.join(f).exists(), "{f}");
    }
    assert!(!flow.join("flow/000003_fwd.npy").exists() && !flow.join("flow/000000_bwd.npy").exists());
    let epe = py(&e, "import sys,numpy as np; a=np.load(sys.argv[1]); b=np.load(sys.argv[2]); print(float(np.sqrt(((a-b)**2).sum(-1)).mean()))",
        &[flow.join("flow/000001_fwd.npy").to_str().unwrap(), sc.join("gt/flow_fwd/000001.npy").to_str().unwrap()]);
    let epe: f64 = epe.parse().unwrap();
    assert!(epe < 1.5, "flow EPE {epe}");

    // flow computed at half resolution is rescaled to the frames' size
    let half = t.path().join("flow_half");
    run_stage(&e, &Flow, json!({"scale": 0.5}), &[("frames", &sc)], &[], &half).expect("flow half");
    let epe2: f64 = py(&e, "import sys,numpy as np; a=np.load(sys.argv[1]); b=np.load(sys.argv[2]); print(float(np.sqrt(((a-b)**2).sum(-1)).mean()))",
        &[half.join("flow/000001_fwd.npy").to_str().unwrap(), sc.join("gt/flow_fwd/000001.npy").to_str().unwrap()]).parse().unwrap();
    assert!(epe2 < 3.0, "half-res flow EPE {epe2}");

    let depth = t.path().join("depth");
    run_stage(&e, &Depth, json!({}), &[("frames", &sc), ("sfm", &sc)], &[], &depth).expect("classical depth");
    let ar: f64 = py(&e, r#"
import sys, numpy as np
import cv2
d = np.load(sys.argv[1]).astype(float); z = np.load(sys.argv[2]).astype(float)
st = cv2.imread(sys.argv[3], 0) < 128  # static pixels: triangulation cannot know a mover's depth
d, z = d[st], z[st]
A = np.stack([d.ravel(), np.ones(d.size)], 1); (s, t), *_ = np.linalg.lstsq(A, 1/z.ravel(), rcond=None)
print(float(np.mean(np.abs(1/np.clip(s*d+t, 1e-6, None) - z) / z)))"#,
        &[depth.join("depth/000001.npy").to_str().unwrap(), sc.join("gt/depth/000001.npy").to_str().unwrap(),
          sc.join("gt/masks_left/000001.png").to_str().unwrap()]).parse().unwrap();
    assert!(ar < 0.08, "depth AbsRel (static pixels) {ar}");

    let masks = t.path().join("masks");
    run_stage(&e, &Masks, json!({}), &[("frames", &sc), ("flow", &flow), ("sfm", &sc), ("depth", &depth)], &[], &masks).expect("masks");
    let s = summary(&masks);
    let mf = s["moving_fraction"].as_f64().unwrap();
    assert!(mf > 0.0 && mf < 0.5, "moving fraction {mf}");
    let inv = py(&e, "import sys,cv2; a=cv2.imread(sys.argv[1],0); b=cv2.imread(sys.argv[2],0); print(bool(((a.astype(int)+b)==255).all()))",
        &[masks.join("masks/000001.png").to_str().unwrap(), masks.join("colmap_masks/000001.png.png").to_str().unwrap()]);
    assert_eq!(inv, "True", "COLMAP masks are the inverse");
}

/// The multi-view threshold grows with the parallax towards each neighbour (`multiview_rel`): on a
/// scene whose flow errors grow with the displacement, static surfaces stop showing up as moving
/// while the movers stay caught.
#[test]
fn masks_multiview_threshold_grows_with_the_parallax() {
    let Some(e) = env() else { return };
    let t = tempfile::tempdir().unwrap();
    let sc = t.path().join("scene");
    scene(&e, &sc, 128, 72, 6);
    let (flow, depth) = (t.path().join("flow"), t.path().join("depth"));
    run_stage(&e, &Flow, json!({}), &[("frames", &sc)], &[], &flow).expect("flow");
    run_stage(&e, &Depth, json!({}), &[("frames", &sc), ("sfm", &sc)], &[], &depth).expect("depth");
    // (false positives: the fraction of the image marked moving outside the truth; recall)
    let score = |rel: f64| -> (f64, f64) {
        let out = t.path().join(format!("masks-{rel}"));
        run_stage(&e, &Masks, json!({"multiview_rel": rel}), &[("frames", &sc), ("flow", &flow), ("sfm", &sc), ("depth", &depth)], &[], &out).expect("masks");
        let r = py(&e, r#"
import sys, cv2, numpy as np
fp, rec = [], []
for i in range(6):
    gt = cv2.imread(f"{sys.argv[1]}/gt/masks_left/{i:06d}.png", 0) > 127
    pm = cv2.imread(f"{sys.argv[2]}/masks/{i:06d}.png", 0) > 127
    fp.append((pm & ~gt).mean()); rec.append((pm & gt).sum() / max(gt.sum(), 1))
print(np.mean(fp), np.mean(rec))"#, &[sc.to_str().unwrap(), out.to_str().unwrap()]);
        let v: Vec<f64> = r.split_whitespace().map(|x| x.parse().unwrap()).collect();
        (v[0], v[1])
    };
    let (fp0, rec0) = score(0.0);
    let (fp, rec) = score(0.1);
    assert!(fp < 0.85 * fp0, "false positives {fp} with the parallax term, {fp0} without");
    assert!(rec > rec0 - 0.03 && rec > 0.9, "recall {rec} with the parallax term, {rec0} without");
    let msg = err_text(run_stage(&e, &Masks, json!({"multiview_rel": -0.1}), &[("frames", &sc)], &[], &t.path().join("bad")));
    assert!(msg.contains("multiview_rel"), "{msg}");
}

/// The masks' multi-view flows are the flow stage's classical method: DeepFlow where its probe (or
/// the user) took it, DIS otherwise; the summary says which.
#[test]
fn masks_multiview_flows_follow_the_flow_stage_s_method() {
    let Some(e) = env() else { return };
    let t = tempfile::tempdir().unwrap();
    let sc = t.path().join("scene");
    scene(&e, &sc, 96, 54, 4);
    for method in ["dis", "deepflow"] {
        let flow = t.path().join(format!("flow-{method}"));
        run_stage(&e, &Flow, json!({"method": method}), &[("frames", &sc)], &[], &flow).expect("flow");
        let out = t.path().join(format!("masks-{method}"));
        run_stage(&e, &Masks, json!({}), &[("frames", &sc), ("flow", &flow), ("sfm", &sc)], &[], &out).expect("masks");
        assert_eq!(summary(&out)["multiview_flow"], method);
    }
}

/// Classical depth (`max_parallax_px`) and the masks' multi-view evidence
/// (`multiview_max_parallax_px`) leave out the neighbours past that much median parallax, never the
/// nearest on either side, and say which in their summaries; 0 keeps every neighbour.
#[test]
fn depth_and_masks_leave_out_the_neighbours_past_their_parallax_limit() {
    let Some(e) = env() else { return };
    let t = tempfile::tempdir().unwrap();
    let sc = t.path().join("scene");
    // 0.3 per frame: about 10 px of parallax per frame at this width, so ±2 and farther are past 8.
    scene_with_step(&e, &sc, 128, 72, 6, 0.3);
    let left_out = |params: Value| -> Value {
        let out = t.path().join(format!("depth-{}", params["max_parallax_px"]));
        run_stage(&e, &Depth, params, &[("frames", &sc), ("sfm", &sc)], &[], &out).expect("classical depth");
        let s = summary(&out);
        s["beyond_parallax"].clone()
    };
    let capped = left_out(json!({"max_parallax_px": 8.0}));
    // Offsets 1, 2, 4: frame 2's neighbours are 0, 1, 3, 4; frame 1's 0, 2, 3, 5.
    assert_eq!(capped["000002"], json!([0, 4]), "{capped}");
    assert_eq!(capped["000001"], json!([3, 5]), "{capped}");
    assert_eq!(left_out(json!({"max_parallax_px": 0.0})), json!({}));
    // The masks' multi-view evidence leaves out the same neighbours (offsets 1, 2, 4 here).
    let (flow, depth) = (t.path().join("flow"), t.path().join("depth-8.0"));
    run_stage(&e, &Flow, json!({}), &[("frames", &sc)], &[], &flow).expect("flow");
    let masks_left_out = |cap: f64| -> Value {
        let out = t.path().join(format!("masks-{cap}"));
        let params = json!({"multiview_offsets": [1, 2, 4], "multiview_max_parallax_px": cap});
        run_stage(&e, &Masks, params, &[("frames", &sc), ("flow", &flow), ("sfm", &sc), ("depth", &depth)], &[], &out).expect("masks");
        summary(&out)["beyond_parallax"].clone()
    };
    let capped = masks_left_out(8.0);
    assert_eq!((&capped["000002"], &capped["000001"]), (&json!([0, 4]), &json!([3, 5])), "{capped}");
    assert_eq!(masks_left_out(0.0), json!({}));
    let msg = err_text(run_stage(&e, &Masks, json!({"multiview_max_parallax_px": -1.0}), &[("frames", &sc)], &[], &t.path().join("bad")));
    assert!(msg.contains("multiview_max_parallax_px"), "{msg}");
}

#[test]
fn frames_of_different_sizes_and_missing_poses() {
    let Some(e) = env() else { return };
    let t = tempfile::tempdir().unwrap();
    let sc = t.path().join("scene");
    scene(&e, &sc, 64, 48, 3);
    // drop frame 1 from the SfM result: classical depth interpolates its pose and still succeeds
    py(&e, "import sys,json; p=sys.argv[1]; j=json.load(open(p)); j['frames']=[f for f in j['frames'] if '000001' not in f['file_path']]; json.dump(j,open(p,'w'))",
        &[sc.join("transforms.json").to_str().unwrap()]);
    let d = t.path().join("depth");
    run_stage(&e, &Depth, json!({"neighbors": 1}), &[("frames", &sc), ("sfm", &sc)], &[], &d).expect("depth with a missing pose");
    let s = summary(&d);
    assert_eq!(s["registered_frames"], 2);
    // a frame of another size
    py(&e, "import sys,cv2; cv2.imwrite(sys.argv[1], cv2.resize(cv2.imread(sys.argv[1]), (32, 24)))",
        &[sc.join("frames/000002.png").to_str().unwrap()]);
    let msg = err_text(run_stage(&e, &Flow, json!({}), &[("frames", &sc)], &[], &t.path().join("f")));
    assert!(msg.contains("flow") && msg.contains("000002") && msg.contains("same size"), "{msg}");
}
