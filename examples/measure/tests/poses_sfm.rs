//! The sfm and poses stages through the real worker protocol and pycolmap 4.2.1.
//!
//! The interpreter is the worker environment's (`D2RF_PYTHON`, or the managed one). Scenes are made by the worker's own quick test-scene
//! maker (textured planes, exact cameras, Gaussian blur) at 160×90 with few frames.

use std::path::Path;
use std::sync::OnceLock;

use d2rf_pipeline::{Progress, PythonEnv, Stage, StageError};
use d2rf_measure::bench_poses::pose_errors;
use d2rf_stages::common::cameras::Cameras;
use d2rf_stages::frames::Frames;
use d2rf_stages::poses::Poses;
use d2rf_stages::sfm::{import_nsff, Sfm};
use serde_json::{json, Value};

#[path = "../../../stages/tests/common/mod.rs"]
mod common;

struct Env {
    env: &'static PythonEnv,
}

fn env() -> Option<&'static Env> {
    static ENV: OnceLock<Env> = OnceLock::new();
    Some(ENV.get_or_init(|| Env { env: common::worker_env() }))
}

fn run_stage(e: &Env, stage: &dyn Stage, params: Value, inputs: &[(&str, &Path)], files: &[(&str, &Path)], out: &Path) -> Result<(), StageError> {
    common::run_stage(e.env, stage, params, inputs, files, out)
}

/// A test scene (frames/, frames.json, GT transforms.json; masks/ when moving).
fn scene(e: &Env, dir: &Path, scene: Value) {
    let req = json!({"params": {"mode": "make_test_scene", "scene": scene}, "inputs": {}, "files": {}, "out_dir": dir});
    e.env.run_worker("sfm", &req, &Progress::hidden(), None).expect("make scene");
}

fn summary(dir: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap()
}

/// The first rung is made to fail (an impossible initial triangulation angle); the second succeeds.
/// Both share the same features and matches, so the ladder costs one extra mapping run.
fn forced_ladder() -> Value {
    json!([
        {"name": "impossible", "init_min_tri_angle": 89.0},
        {"name": "relaxed", "matching": "exhaustive", "init_min_tri_angle": 4.0, "init_min_num_inliers": 30,
         "abs_pose_min_num_inliers": 15, "abs_pose_min_inlier_ratio": 0.15, "min_num_matches": 10}
    ])
}

#[test]
fn sfm_aligns_to_ground_truth_after_a_retry() {
    let Some(e) = env() else { return };
    let dir = tempfile::tempdir().unwrap();
    let sc = dir.path().join("scene");
    scene(e, &sc, json!({"n": 12, "width": 160, "height": 90}));
    let out = dir.path().join("sfm");
    // One COLMAP thread: with several, its results vary from run to run (a loaded CI machine saw 4.2°).
    run_stage(e, &Sfm, json!({"ladder": forced_ladder(), "num_threads": 1}), &[("frames", &sc)], &[], &out).expect("sfm");
    let s = summary(&out);
    let attempts = s["attempts"].as_array().unwrap();
    assert_eq!(attempts.len(), 2, "{s}");
    assert_eq!(attempts[0]["ok"], json!(false), "the first rung must fail: {s}");
    assert_eq!(attempts[1]["ok"], json!(true), "{s}");
    assert_eq!(s["chosen_attempt"], json!("relaxed"));
    let est = Cameras::read_transforms(&out.join("transforms.json")).unwrap();
    let gt = Cameras::read_transforms(&sc.join("transforms.json")).unwrap();
    assert!(est.frames.len() >= 11, "registered {} of 12", est.frames.len());
    let err = pose_errors(&est, &gt).unwrap();
    eprintln!("pose errors: {err:?}");
    assert!(err.ate_rel < 0.03, "ATE/path {:.4} too large ({err:?})", err.ate_rel);
    assert!(err.rot_deg < 2.5, "rotation error {:.3}° ({err:?})", err.rot_deg);
    // The LLFF file agrees with transforms.json, and bounds are positive and ordered.
    let pb = Cameras::read_poses_bounds(&out.join("poses_bounds.npy")).unwrap();
    assert_eq!(pb.frames.len(), est.frames.len());
    assert_eq!(pb.frames[0].c2w, est.frames[0].c2w);
    assert!(pb.bounds.unwrap().iter().all(|b| b[0] > 0.0 && b[1] > b[0]));
    assert!(std::fs::metadata(out.join("points.ply")).unwrap().len() > 200);
    assert_eq!(s["dropped"].as_array().unwrap().len(), 12 - est.frames.len());
}

/// A rung of flow tracks in place of SIFT registers the test scene within the bound SIFT's rung
/// is held to above, and says so.
#[test]
fn a_tracks_rung_registers_the_scene() {
    let Some(e) = env() else { return };
    let dir = tempfile::tempdir().unwrap();
    let sc = dir.path().join("scene");
    scene(e, &sc, json!({"n": 12, "width": 160, "height": 90}));
    let out = dir.path().join("sfm");
    // The built-in ladder: its two tracks rungs come first (the second holds the distortion at zero).
    run_stage(e, &Sfm, json!({"num_threads": 1}), &[("frames", &sc)], &[], &out).expect("sfm");
    let s = summary(&out);
    assert!(s["chosen_attempt"].as_str().unwrap().starts_with("tracks"), "{s}");
    assert_eq!(s["focal_source"], json!("the prior, 0.9 x the longer side, held"), "{s}");
    let est = Cameras::read_transforms(&out.join("transforms.json")).unwrap();
    let gt = Cameras::read_transforms(&sc.join("transforms.json")).unwrap();
    assert_eq!(est.frames.len(), 12, "{s}");
    let err = pose_errors(&est, &gt).unwrap();
    assert!(err.ate_rel < 0.03, "ATE/path {:.4} ({err:?})", err.ate_rel);
    assert!(err.rot_deg < 2.5, "rotation error {:.3}° ({err:?})", err.rot_deg);
}

#[test]
fn a_known_lens_is_held_in_every_rung() {
    let Some(e) = env() else { return };
    let dir = tempfile::tempdir().unwrap();
    let sc = dir.path().join("scene");
    // A wider lens than the prior's 0.9 × the longer side.
    scene(e, &sc, json!({"n": 12, "width": 160, "height": 90, "focal_factor": 0.7}));
    let focal_35mm = 0.7 * 160.0 / (160.0f64).hypot(90.0) * 36.0f64.hypot(24.0);
    let out = dir.path().join("sfm");
    run_stage(e, &Sfm, json!({"num_threads": 1, "focal_35mm": focal_35mm}), &[("frames", &sc)], &[], &out).expect("sfm");
    let est = Cameras::read_transforms(&out.join("transforms.json")).unwrap();
    let gt = Cameras::read_transforms(&sc.join("transforms.json")).unwrap();
    assert!((est.fx / gt.fx - 1.0).abs() < 1e-4, "focal {} against the lens's {}", est.fx, gt.fx);
    let s = summary(&out);
    assert!(s["focal_source"].as_str().unwrap().starts_with("given (sfm.focal_35mm: 26.397"), "{s}");
    let err = pose_errors(&est, &gt).unwrap();
    assert!(err.ate_rel < 0.03, "ATE/path {:.4} ({err:?})", err.ate_rel);
    // With the lens held, the rungs that only try another focal prior run nothing new.
    let code = "import sys; sys.path.insert(0, sys.argv[1]); from d2rf_workers import sfm\n\
        P = dict(overlap=15, max_num_features=8192, peak_threshold=0.001, feature_min_size=320, focal_factor=0.9, refine_focal=False)\n\
        for lens in (None, 0.7):\n\
        \x20   ks = [sfm._settings_key(sfm._rung_settings(r, P, lens)) for r in sfm.DEFAULT_LADDER]\n\
        \x20   print([r['name'] for i, (r, k) in enumerate(zip(sfm.DEFAULT_LADDER, ks)) if k in ks[:i]])\n";
    let printed = workers_python(e, code, &[]);
    assert_eq!(printed, "[]\n['focal-1.2', 'focal-0.6']\n", "{printed}");
}

#[test]
fn the_lens_a_photos_exif_states_is_held() {
    let Some(e) = env() else { return };
    let dir = tempfile::tempdir().unwrap();
    let sc = dir.path().join("scene");
    scene(e, &sc, json!({"n": 12, "width": 160, "height": 90, "focal_factor": 0.7}));
    // The frames as a camera's JPEGs, each with its lens in EXIF (FocalLengthIn35mmFilm, 26 mm).
    let photos = dir.path().join("photos");
    let code = "import sys, os; from PIL import Image\n\
        src, out = sys.argv[2], sys.argv[3]; os.makedirs(out)\n\
        for n in sorted(os.listdir(src)):\n\
        \x20   ex = Image.Exif(); ex.get_ifd(0x8769)[0xA405] = 26\n\
        \x20   Image.open(os.path.join(src, n)).convert('RGB').save(os.path.join(out, n[:-4] + '.jpg'), quality=95, exif=ex)\n";
    workers_python(e, code, &[&sc.join("frames"), &photos]);
    let frames = dir.path().join("frames");
    run_stage(e, &Frames, json!({"long_side": 0, "duplicate_below": 0.0}), &[], &[("video", &photos)], &frames).expect("frames");
    let lens = |frames: &Path| -> Value { serde_json::from_str::<Value>(&std::fs::read_to_string(frames.join("frames.json")).unwrap()).unwrap()["lens"].clone() };
    assert_eq!(lens(&frames), json!({"focal_35mm": 26.0, "source": "the EXIF of 000000.jpg"}));
    let out = dir.path().join("sfm");
    run_stage(e, &Sfm, json!({"num_threads": 1}), &[("frames", &frames)], &[], &out).expect("sfm");
    let est = Cameras::read_transforms(&out.join("transforms.json")).unwrap();
    let want = 26.0 / 36.0f64.hypot(24.0) * 160.0f64.hypot(90.0);
    assert!((est.fx / want - 1.0).abs() < 1e-4, "focal {} against the EXIF lens's {want}", est.fx);
    assert_eq!(summary(&out)["focal_source"], json!("given (the EXIF of 000000.jpg: 26 mm)"));
    // A photo without the tag leaves the lens unknown.
    std::fs::remove_dir_all(&frames).unwrap();
    run_stage(e, &Frames, json!({}), &[], &[("video", &sc.join("frames"))], &frames).expect("frames");
    assert_eq!(lens(&frames), Value::Null);
}

#[test]
fn the_tracks_verify_alike_on_every_run() {
    let Some(e) = env() else { return };
    let dir = tempfile::tempdir().unwrap();
    let sc = dir.path().join("scene");
    scene(e, &sc, json!({"n": 12, "width": 160, "height": 90, "moving": true}));
    let dis = serde_json::to_string(&d2rf_stages::flow::flow_dis_default()).unwrap();
    // Three verifications of one set of track matches: RANSAC is seeded, so each keeps the same
    // inliers of every pair (unseeded, its draws depend on which thread verifies which pair).
    let code = format!(
        "import sys, os, json, shutil, tempfile; sys.path.insert(0, sys.argv[1]); from d2rf_workers import sfm; import pycolmap\n\
         img = os.path.join(sys.argv[2], 'frames'); names = sorted(n for n in os.listdir(img) if n.endswith('.png')); work = tempfile.mkdtemp()\n\
         reader, _ = sfm._camera_setup(pycolmap, dict(camera_model='SIMPLE_RADIAL', intrinsics=None), 1, 160, 90)\n\
         db = os.path.join(work, 'f.db'); pycolmap.Database.open(db).close()\n\
         pycolmap.import_images(db, img, camera_mode=pycolmap.CameraMode.SINGLE, image_names=names, options=reader)\n\
         tracked = sfm._tracks(img, None, names, json.loads(sys.argv[3]))\n\
         P = dict(overlap=15, max_num_features=8192, peak_threshold=0.001, feature_min_size=0, focal_factor=0.9, refine_focal=False)\n\
         s = sfm._rung_settings(sfm.DEFAULT_LADDER[0], P)\n\
         runs = []\n\
         for k in range(3):\n\
         \x20   d = os.path.join(work, f'm{{k}}.db'); shutil.copyfile(db, d); sfm._set_focal_prior(pycolmap, d, 144.0)\n\
         \x20   sfm._match_tracks(pycolmap, d, names, tracked, s, work, 0)\n\
         \x20   o = pycolmap.Database.open(d); ids, geoms = o.read_two_view_geometries(); o.close()\n\
         \x20   runs.append(sorted((int(i), len(g.inlier_matches)) for i, g in zip(ids, geoms)))\n\
         print(len(runs[0]), sum(n for _, n in runs[0]), runs[0] == runs[1] == runs[2])\n"
    );
    let out = workers_python(e, &code, &[&sc, Path::new(&dis)]);
    let v: Vec<&str> = out.split_whitespace().collect();
    assert!(v[0].parse::<usize>().unwrap() >= 40 && v[1].parse::<usize>().unwrap() > 1000, "too few verified pairs or inliers to tell: {out}");
    assert_eq!(v[2], "True", "the verifications kept different inliers: {out}");
}

#[test]
fn import_skips_sfm_and_mismatch_is_rejected() {
    let Some(e) = env() else { return };
    let dir = tempfile::tempdir().unwrap();
    let sc = dir.path().join("scene");
    scene(e, &sc, json!({"n": 8, "width": 128, "height": 72}));
    let gt_path = sc.join("transforms.json");
    let gt = Cameras::read_transforms(&gt_path).unwrap();
    let out = dir.path().join("sfm");
    run_stage(e, &Sfm, json!({}), &[("frames", &sc)], &[("poses", &gt_path)], &out).expect("import");
    let got = Cameras::read_transforms(&out.join("transforms.json")).unwrap();
    assert_eq!(got.frames.len(), 8);
    for (a, b) in got.frames.iter().zip(&gt.frames) {
        assert_eq!(a.c2w, b.c2w, "imported cameras are stored as given");
    }
    let s = summary(&out);
    assert_eq!(s["source"], json!("import"));
    assert_eq!(s["matched_by"], json!("name"));
    assert!(got.bounds.is_some(), "bounds triangulated from the given cameras: {s}");
    // Scene depths are 4..14 units: the triangulated bounds must be of that order.
    let b = got.bounds.unwrap();
    assert!(b.iter().all(|b| b[0] > 1.0 && b[1] < 30.0), "{b:?}");

    // A file with fewer cameras than frames: a clear error naming both counts.
    let mut short = gt.clone();
    short.frames.truncate(5);
    let p = dir.path().join("short.json");
    short.write_transforms(&p).unwrap();
    let err = run_stage(e, &Sfm, json!({}), &[("frames", &sc)], &[("poses", &p)], &dir.path().join("bad")).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, StageError::Input { .. }), "{msg}");
    assert!(msg.contains("5 cameras") && msg.contains("8 frames"), "{msg}");
}

/// A reconstruction that registers every frame but fails the quality gate is a clear failure, not a
/// result: here the focal (the prior, 0.9 × the longer side, kept by the first rung) lies above a
/// lowered `max_focal_factor`.
#[test]
fn an_implausible_reconstruction_is_not_trusted() {
    let Some(e) = env() else { return };
    let dir = tempfile::tempdir().unwrap();
    let sc = dir.path().join("scene");
    scene(e, &sc, json!({"n": 8, "width": 128, "height": 72}));
    let params = json!({"ladder": [{"name": "sequential"}], "max_focal_factor": 0.8, "num_threads": 1});
    let err = run_stage(e, &Sfm, params, &[("frames", &sc)], &[], &dir.path().join("sfm")).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, StageError::Worker(_)), "{msg}");
    assert!(msg.contains("not trusted") && msg.contains("implausible focal (0.90"), "{msg}");
    assert!(msg.contains("sfm.focal_factor"), "the advice names the setting: {msg}");
    // The same clip with the default gate is trusted (by the first rung, or by the second, which
    // holds the distortion at zero where the first one's is implausible).
    run_stage(e, &Sfm, json!({"num_threads": 1}), &[("frames", &sc)], &[], &dir.path().join("ok")).expect("sfm");
    assert_eq!(summary(&dir.path().join("ok"))["focal_factor"].as_f64().map(|f| (f * 100.0).round()), Some(90.0));
    // A distortion above the gate (here any: max_abs_k1 = 0) fails the first rung; a later rung of
    // the built-in ladder that holds k1 at zero (on the tracks or on SIFT's matches) is trusted.
    run_stage(e, &Sfm, json!({"max_abs_k1": 0.0, "num_threads": 1}), &[("frames", &sc)], &[], &dir.path().join("k1")).expect("sfm");
    let s = summary(&dir.path().join("k1"));
    assert!(s["chosen_attempt"].as_str().unwrap().ends_with("-no-distortion"), "{s}");
    assert!(s["attempts"][0]["quality"][0].as_str().unwrap().contains("implausible lens distortion"), "{s}");
}

/// A frame registered far off the camera path (here frame 2 is a copy of the last frame, so COLMAP
/// puts it at the path's far end) is dropped as unregistered; the rest of the path stays.
#[test]
fn a_frame_off_the_camera_path_is_dropped() {
    let Some(e) = env() else { return };
    let dir = tempfile::tempdir().unwrap();
    let sc = dir.path().join("scene");
    scene(e, &sc, json!({"n": 20, "width": 128, "height": 72}));
    std::fs::copy(sc.join("frames/000019.png"), sc.join("frames/000002.png")).unwrap();
    let out = dir.path().join("sfm");
    run_stage(e, &Sfm, json!({"num_threads": 1}), &[("frames", &sc)], &[], &out).expect("sfm");
    let s = summary(&out);
    assert_eq!(s["path_outliers"], json!(["000002.png"]), "{s}");
    assert_eq!(s["dropped"], json!(["frames/000002.png"]), "{s}");
    let est = Cameras::read_transforms(&out.join("transforms.json")).unwrap();
    assert!(est.frames.iter().all(|f| !f.file_path.ends_with("000002.png")));
    let gt = Cameras::read_transforms(&sc.join("transforms.json")).unwrap();
    let err = pose_errors(&est, &gt).unwrap();
    assert!(err.ate_rel < 0.03, "ATE/path {:.4} ({err:?})", err.ate_rel);
}

#[test]
fn rotation_only_clip_fails_with_advice() {
    let Some(e) = env() else { return };
    let dir = tempfile::tempdir().unwrap();
    let sc = dir.path().join("scene");
    scene(e, &sc, json!({"n": 8, "width": 128, "height": 72, "kind": "rotation"}));
    let ladder = json!([{"name": "relaxed", "init_min_tri_angle": 1.0, "init_min_num_inliers": 20}]);
    let err = run_stage(e, &Sfm, json!({"ladder": ladder}), &[("frames", &sc)], &[], &dir.path().join("sfm")).unwrap_err();
    let msg = err.to_string();
    eprintln!("{msg}");
    assert!(matches!(err, StageError::Worker(_)), "{msg}");
    assert!(msg.contains("--poses"), "{msg}");
    assert!(msg.contains("rotate") || msg.contains("parallax"), "{msg}");
}

#[test]
fn poses_stage_reuses_or_masks() {
    let Some(e) = env() else { return };
    let dir = tempfile::tempdir().unwrap();
    let sc = dir.path().join("scene");
    scene(e, &sc, json!({"n": 10, "width": 160, "height": 90, "moving": true}));
    // An imported first pass is always reused.
    let sfm = dir.path().join("sfm");
    run_stage(e, &Sfm, json!({"triangulate_imported": false}), &[("frames", &sc)], &[("poses", &sc.join("transforms.json"))], &sfm).unwrap();
    let masks = dir.path().join("masks");
    std::fs::create_dir_all(&masks).unwrap();
    std::fs::write(masks.join("summary.json"), r#"{"moving_fraction": 0.3}"#).unwrap();
    let out = dir.path().join("poses");
    run_stage(e, &Poses, json!({}), &[("frames", &sc), ("sfm", &sfm), ("masks", &masks)], &[], &out).unwrap();
    assert_eq!(summary(&out)["pass"], json!("reused_sfm"));
    assert_eq!(std::fs::read(out.join("transforms.json")).unwrap(), std::fs::read(sfm.join("transforms.json")).unwrap());

    // A computed first pass with a large moving fraction: the masked pass runs (masks from the scene).
    let sfm2 = dir.path().join("sfm2");
    // One COLMAP thread (the masked pass reuses these settings): with several, the masked pass
    // failed once on a loaded CI machine.
    run_stage(e, &Sfm, json!({"num_threads": 1}), &[("frames", &sc)], &[], &sfm2).unwrap();
    let masks2 = dir.path().join("masks2");
    std::fs::create_dir_all(&masks2).unwrap();
    copy_dir(&sc.join("masks"), &masks2.join("masks"));
    std::fs::copy(sc.join("masks_summary.json"), masks2.join("summary.json")).unwrap();
    let out2 = dir.path().join("poses2");
    run_stage(e, &Poses, json!({}), &[("frames", &sc), ("sfm", &sfm2), ("masks", &masks2)], &[], &out2).unwrap();
    let s = summary(&out2);
    assert_eq!(s["pass"], json!("masked"), "{s}");
    assert_eq!(s["masked"], json!(true), "{s}");
    // Below the threshold: reused.
    std::fs::write(masks2.join("summary.json"), r#"{"moving_fraction": 0.001}"#).unwrap();
    let out3 = dir.path().join("poses3");
    run_stage(e, &Poses, json!({}), &[("frames", &sc), ("sfm", &sfm2), ("masks", &masks2)], &[], &out3).unwrap();
    assert_eq!(summary(&out3)["pass"], json!("reused_sfm"));
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
    }
}

#[test]
fn nsff_scene_folder_imports() {
    let Some(e) = env() else { return };
    let dir = tempfile::tempdir().unwrap();
    let sc = dir.path().join("scene");
    scene(e, &sc, json!({"n": 6, "width": 128, "height": 72, "moving": true}));
    // Build an NSFF folder from it: full-res hwf (2x), images_128x72/, disp/, flow_i1/, motion_masks/.
    let gt = Cameras::read_transforms(&sc.join("transforms.json")).unwrap();
    let mut big = gt.clone();
    big.width *= 2;
    big.height *= 2;
    big.fx *= 2.0;
    big.fy *= 2.0;
    big.cx *= 2.0;
    big.cy *= 2.0;
    big.bounds = Some(vec![[2.0, 20.0]; 6]);
    let nsff = dir.path().join("nsff");
    for d in ["images_128x72", "disp", "flow_i1", "motion_masks"] {
        std::fs::create_dir_all(nsff.join(d)).unwrap();
    }
    big.write_poses_bounds(&nsff.join("poses_bounds.npy")).unwrap();
    let code = r#"
import sys, os, shutil, numpy as np
sc, ns = sys.argv[1], sys.argv[2]
for i in range(6):
    shutil.copy(f"{sc}/frames/{i:06d}.png", f"{ns}/images_128x72/{i:05d}.png")
    shutil.copy(f"{sc}/masks/{i:06d}.png", f"{ns}/motion_masks/{i:05d}.png")
    np.save(f"{ns}/disp/{i:05d}.npy", np.full((36, 64), 0.5 + i, np.float32))
    f = np.zeros((72, 128, 2), np.float32); f[..., 0] = i
    if i < 5: np.savez(f"{ns}/flow_i1/{i:05d}_fwd.npz", flow=f, mask=np.ones((72, 128), bool))
    if i > 0: np.savez(f"{ns}/flow_i1/{i:05d}_bwd.npz", flow=-f, mask=np.ones((72, 128), bool))
"#;
    let st = std::process::Command::new(common::worker_env().layout().python()).arg("-c").arg(code).arg(&sc).arg(&nsff).status().unwrap();
    assert!(st.success());
    let out = dir.path().join("imported");
    let r = import_nsff(&e.env, &nsff, &out, &Progress::hidden()).expect("import_nsff");
    let cams = Cameras::read_transforms(&r.sfm.join("transforms.json")).unwrap();
    assert_eq!((cams.width, cams.height), (128, 72));
    assert_eq!(cams.fx, gt.fx, "focal rescaled from the full-resolution hwf");
    for (a, b) in cams.frames.iter().zip(&gt.frames) {
        assert_eq!(a.c2w, b.c2w);
    }
    let depth = r.depth.expect("depth imported");
    let d: ndarray::Array2<f32> = ndarray_npy::read_npy(depth.join("depth/000003.npy")).unwrap();
    assert_eq!(d.dim(), (72, 128));
    assert_eq!(d[[10, 10]], 3.5);
    let flow = r.flow.expect("flow imported");
    assert!(flow.join("flow/000004_fwd.npy").exists() && flow.join("flow/000005_bwd.npy").exists());
    let masks = r.masks.expect("masks imported");
    assert!(masks.join("masks/000000.png").exists() && masks.join("colmap_masks/000000.png.png").exists());
    let ms = summary(&masks);
    assert!(ms["moving_fraction"].as_f64().unwrap() > 0.01);
    // Export of the imported poses reproduces the LLFF rows (bounds from the file).
    let ex = dir.path().join("export");
    d2rf_stages::common::pose_files::export_poses(&r.sfm, &ex).unwrap();
    let a = Cameras::read_poses_bounds(&ex.join("poses_bounds.npy")).unwrap();
    assert_eq!(a.bounds, big.bounds);
}

/// A frame's depth bounds come from its points seen in three or more images when it has enough of
/// them: two-view points (single matches, which wrong matches on repetitive textures make) do not
/// drag the near bound towards the camera; with too few long tracks, every point counts.
#[test]
fn depth_bounds_leave_out_two_view_points() {
    let Some(e) = env() else { return };
    let code = r#"
import sys
import numpy as np
sys.path.insert(0, sys.argv[1])
from d2rf_workers.sfm_result import _bounds
class Track:
    def __init__(self, n): self.n = n
    def length(self): return self.n
class Point:
    def __init__(self, z, n): self.xyz, self.track = np.array([0.0, 0.0, z]), Track(n)
class Obs:
    def __init__(self, i): self.point3D_id = i
    def has_point3D(self): return True
class Pose:
    def matrix(self): return np.hstack([np.eye(3), np.zeros((3, 1))])
class Image:
    def __init__(self, ids): self.points2D = [Obs(i) for i in ids]
    def cam_from_world(self): return Pose()
class Rec:
    def __init__(self, pts): self.points3D = dict(enumerate(pts))
def near(long_tracks):
    pts = [Point(z, 4) for z in np.linspace(3.0, 13.0, long_tracks)] + [Point(0.1, 2) for _ in range(20)]
    return _bounds(Rec(pts), Image(range(len(pts))), [])[0]
print(round(near(60), 3), round(near(10), 3))
"#;
    let v: Vec<f64> = workers_python(e, code, &[]).split_whitespace().map(|x| x.parse().unwrap()).collect();
    assert!(v[0] > 3.0, "near bound {} from 60 long tracks beside 20 two-view points at 0.1", v[0]);
    assert!(v[1] < 0.2, "near bound {} with only 10 long tracks: every point counts", v[1]);
}

/// A collapsed reconstruction puts frames at one camera centre (bricks-pan-fast's had 8 of 24
/// there to 2e-7 of the median distance between centres); a camera that stops for a while keeps
/// SfM's noise, and a video's duplicated frames are one image twice: neither is flagged.
#[test]
fn frames_at_one_camera_centre_are_found() {
    let Some(e) = env() else { return };
    let code = r#"
import sys
import numpy as np
sys.path.insert(0, sys.argv[1])
from d2rf_workers.sfm_quality import _coincident
rng = np.random.default_rng(0)
t = np.linspace(0, 1, 24)
path = np.stack([t, 0.1 * np.sin(3 * t), 0.05 * t], 1)
stops = path.copy()
stops[8:12] = stops[8] + 1e-4 * rng.standard_normal((4, 3))  # the camera stands still, SfM's noise
collapsed = path.copy()
collapsed[[14, 16, 17, 18, 19, 20, 22, 23]] = [2.55, 0.593, 0.608] + 1e-7 * rng.standard_normal((8, 3))
dup = [14, 16, 17, 18, 19, 20, 22, 23]
differ = lambda a, b: not (a in dup and b in dup)  # the duplicates are one image
print(_coincident(path), _coincident(stops), _coincident(collapsed), _coincident(collapsed, differ), sep="|")
"#;
    let text = workers_python(e, code, &[]);
    let parts: Vec<&str> = text.trim().split('|').collect();
    assert_eq!(parts, ["[]", "[]", "[14, 16, 17, 18, 19, 20, 22, 23]", "[]"], "{text}");
}

/// A path whose baseline would show as parallax the frames do not have is not trusted: weak-still's
/// wrong path (baseline 0.46 of the depth at a 166 px focal, a rotation residual of 1.2 px) fails
/// the gate; main's (0.09, 2.8 px) and a dolly's (0.40, 6.1 px) pass; without the check's residual
/// nothing is said.
#[test]
fn a_camera_path_the_frames_do_not_show_is_not_trusted() {
    let Some(e) = env() else { return };
    let code = r#"
import sys
sys.path.insert(0, sys.argv[1])
from d2rf_workers.sfm_quality import _unsupported_path
cases = [({"rotation_residual_px": 1.2}, 0.458), ({"rotation_residual_px": 2.82}, 0.092),
         ({"rotation_residual_px": 6.05}, 0.400), ({}, 0.458)]
print("|".join(str(_unsupported_path(p, b, 166.0, 0.035)) for p, b in cases))
"#;
    let text = workers_python(e, code, &[]);
    let parts: Vec<&str> = text.trim().split('|').collect();
    assert!(parts[0].contains("do not show") && parts[0].contains("76 px") && parts[0].contains("1.20 px"), "{text}");
    assert_eq!(&parts[1..], ["None", "None", "None"], "{text}");
}

/// Tracks follow a textured image that slides by a known sub-pixel step to within 0.05 px, keep
/// their ids from frame to frame, start no point where the mask says moving and end where one
/// enters it; the matches of two frames are their shared tracks.
#[test]
fn flow_tracks_follow_a_sliding_image() {
    let Some(e) = env() else { return };
    let code = r#"
import sys
import numpy as np, cv2
sys.path.insert(0, sys.argv[1])
from d2rf_workers import sfm_tracks
rng = np.random.default_rng(1)
base = cv2.GaussianBlur((rng.random((140, 220)) * 255).astype(np.float32), (0, 0), 2.0)
base = cv2.normalize(base, None, 0, 255, cv2.NORM_MINMAX)
step = np.array([1.3, 0.6])
shift = lambda k: cv2.warpAffine(base, np.float32([[1, 0, k * step[0]], [0, 1, k * step[1]]]), (220, 140),
                                 flags=cv2.INTER_CUBIC)[20:120, 20:200].astype(np.uint8)
greys = [shift(k) for k in range(3)]
keeps = [np.ones((100, 180), bool) for _ in range(3)]
keeps[2][:, 150:] = False  # frame 2: the right edge "moves"
dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
points, ids = sfm_tracks.track(greys, keeps, 6, 0.1, lambda a, b: dis.calc(a, b, None))
_, i0, i1 = np.intersect1d(ids[0], ids[1], return_indices=True)
err = np.linalg.norm(points[1][i1] - points[0][i0] - step, axis=1)
masked = int((points[2][:, 0] >= 149.5).sum())
pairs = sfm_tracks.matches(ids, 1, 10)
print(len(i0), len(points[0]), f"{np.median(err):.4f}", masked, [(a, b, len(m)) for a, b, m in pairs] == [(0, 1, len(i0)), (1, 2, len(np.intersect1d(ids[1], ids[2])))])
"#;
    let out = workers_python(e, code, &[]);
    let v: Vec<&str> = out.split_whitespace().collect();
    let (kept, seeded, err, masked) = (v[0].parse::<usize>().unwrap(), v[1].parse::<usize>().unwrap(), v[2].parse::<f64>().unwrap(), v[3]);
    assert!(seeded > 300 && kept as f64 > 0.8 * seeded as f64, "{kept} of {seeded} points tracked into frame 1: {out}");
    assert!(err < 0.05, "median tracking error {err} px: {out}");
    assert_eq!(masked, "0", "points inside the moving mask: {out}");
    assert_eq!(v[4], "True", "the matches are the shared tracks of neighbouring frames: {out}");
}

/// Runs `code` in the worker environment's Python with the workers' folder as its first argument
/// and `args` after it; its standard output.
fn workers_python(e: &Env, code: &str, args: &[&Path]) -> String {
    let out = std::process::Command::new(e.env.layout().python()).arg("-c").arg(code).arg(&e.env.layout().workers_dir).args(args).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}
