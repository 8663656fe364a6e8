//! The analyze stage on synth scenes with known blur and motion: the blur estimate against the
//! true circle of confusion, and the decisions on a sharp static and a defocused dynamic clip.
//! The stage's inputs are made from the scenes' ground truth (frames, flow, masks, cameras), so
//! these tests judge the measurements and decisions, not the upstream stages.

use std::path::Path;

use d2rf_stages::analyze::{self, blur, AnalyzeParams, Decisions};
use d2rf_measure::synth::{self, Motion, SynthOptions};
use ndarray::{Array2, Array3};
use serde_json::{json, Value};

fn scene(dir: &Path, seed: u64, blur_px: f32, sharp: bool, motion: Motion, frames: usize) {
    let opts = SynthOptions { seed, frames, blur_px, sharp, motion, video: false, ..SynthOptions::default() };
    synth::generate(&opts, dir, &|_, _| {}).expect("synth scene");
}

fn gray(path: &Path) -> Array2<f32> {
    let img = image::open(path).unwrap().to_luma32f();
    let (w, h) = img.dimensions();
    Array2::from_shape_vec((h as usize, w as usize), img.into_raw()).unwrap()
}

fn quantile(mut v: Vec<f64>, q: f64) -> f64 {
    blur::quantile(&mut v, q)
}

/// The estimate (90th percentile of the tiles' CoC) and the truth on the same tiles (each
/// tile's median of aperture · focal · |1/z − 1/z_f| from the scene's depth and focus).
fn estimate_and_truth(dir: &Path) -> (f64, f64) {
    let sc: Value = serde_json::from_str(&std::fs::read_to_string(dir.join("scene.json")).unwrap()).unwrap();
    let (aperture, focal) = (sc["aperture"].as_f64().unwrap(), sc["focal_px"].as_f64().unwrap());
    let focus: Vec<f64> = sc["focus_distance"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    let (mut est, mut truth) = (Vec::new(), Vec::new());
    for (i, zf) in focus.iter().enumerate() {
        let tiles = blur::tile_coc(&gray(&dir.join(format!("frames/{i:06}.png"))));
        let depth: Array2<f32> = ndarray_npy::read_npy(dir.join(format!("gt/depth/{i:06}.npy"))).unwrap();
        let tiles_x = depth.dim().1 / blur::TILE;
        for (j, t) in tiles.iter().enumerate() {
            let Some(c) = t else { continue };
            let (y0, x0) = ((j / tiles_x) * blur::TILE, (j % tiles_x) * blur::TILE);
            let tile = depth.slice(ndarray::s![y0..y0 + blur::TILE, x0..x0 + blur::TILE]);
            let coc: Vec<f64> = tile.iter().map(|&z| aperture * focal * (1.0 / z as f64 - 1.0 / zf).abs()).collect();
            est.push(*c);
            truth.push(quantile(coc, 0.5));
        }
    }
    (quantile(est, 0.9), quantile(truth, 0.9))
}

/// Seeds 3–5 (the constants were fitted on seeds 1 and 2): the estimate is within 30 % of the
/// true CoC, and a sharp scene reads below the sharp threshold.
#[test]
fn the_blur_estimate_is_within_30_percent_of_the_true_coc() {
    let tmp = tempfile::tempdir().unwrap();
    println!("seed  blur  max_coc_px  true_p90_px  estimate_px  error");
    let mut worst: f64 = 0.0;
    for (seed, b) in [(3, 3.0), (3, 6.0), (4, 3.0), (4, 6.0), (5, 4.0)] {
        let dir = tmp.path().join(format!("s{seed}_b{b}"));
        scene(&dir, seed, b, false, Motion::Slow, 12);
        let (est, truth) = estimate_and_truth(&dir);
        let err = est / truth - 1.0;
        worst = worst.max(err.abs());
        println!("{seed:>4}  {b:>4}  {b:>10.2}  {truth:>11.2}  {est:>11.2}  {:>+5.0} %", 100.0 * err);
    }
    for seed in [3, 4] {
        let dir = tmp.path().join(format!("s{seed}_sharp"));
        scene(&dir, seed, 0.0, true, Motion::Slow, 12);
        let (est, _) = estimate_and_truth(&dir);
        println!("{seed:>4}  sharp {:>9.2}  {:>11.2}  {est:>11.2}", 0.0, 0.0);
        assert!(est < AnalyzeParams::default().sharp_below_px, "seed {seed} sharp reads {est:.2} px");
    }
    assert!(worst < 0.3, "worst relative error {:.0} %", 100.0 * worst);
}

/// The analyze stage's inputs from a synth scene's ground truth: frames (with frames.json),
/// flow (`gt/flow_fwd`), masks (`gt/masks_left`) and the cameras with the scene's depth range
/// as bounds.
fn artifacts(scene: &Path, out: &Path) {
    let (frames, flow, sfm, masks) = (out.join("frames"), out.join("flow"), out.join("sfm"), out.join("masks"));
    for d in [frames.join("frames"), flow.join("flow"), sfm.clone(), masks.join("masks")] {
        std::fs::create_dir_all(d).unwrap();
    }
    let mut tf: Value = serde_json::from_str(&std::fs::read_to_string(scene.join("transforms.json")).unwrap()).unwrap();
    let sc: Value = serde_json::from_str(&std::fs::read_to_string(scene.join("scene.json")).unwrap()).unwrap();
    let n = tf["frames"].as_array().unwrap().len();
    let mut records = Vec::new();
    for (i, f) in tf["frames"].as_array_mut().unwrap().iter_mut().enumerate() {
        let name = format!("{i:06}");
        std::fs::copy(scene.join(format!("frames/{name}.png")), frames.join(format!("frames/{name}.png"))).unwrap();
        std::fs::copy(scene.join(format!("gt/masks_left/{name}.png")), masks.join(format!("masks/{name}.png"))).unwrap();
        let fwd = scene.join(format!("gt/flow_fwd/{name}.npy"));
        if fwd.exists() {
            let a: Array3<f32> = ndarray_npy::read_npy(&fwd).unwrap();
            ndarray_npy::write_npy(flow.join(format!("flow/{name}_fwd.npy")), &a).unwrap();
        }
        f["bounds"] = sc["depth_range"].clone();
        let t = i as f64 / (n - 1) as f64;
        records.push(json!({"file": format!("frames/{name}.png"), "source_index": i, "timestamp": t, "time": t}));
    }
    let (w, h) = (sc["intrinsics"]["width"].clone(), sc["intrinsics"]["height"].clone());
    std::fs::write(frames.join("frames.json"), json!({"width": w, "height": h, "frames": records}).to_string()).unwrap();
    std::fs::write(sfm.join("transforms.json"), tf.to_string()).unwrap();
}

fn decisions_of(dir: &Path) -> Decisions {
    let p = AnalyzeParams::default();
    let m = analyze::measure(&dir.join("frames"), &dir.join("flow"), &dir.join("sfm"), &dir.join("masks"), &p).unwrap();
    let file = analyze::DecisionsFile { decisions: analyze::decide(&m, &p), measurements: m };
    for d in &file.decisions {
        println!("{}: {} ({}): {}", d.name, d.value, d.setting, d.reason);
    }
    Decisions::from_file(file)
}

/// A sharp static clip: no blur model, no dynamic field; a defocused dynamic one keeps both.
/// Overrides win over the measurement, and train's config follows the decisions.
#[test]
fn decisions_on_a_sharp_static_and_a_defocused_dynamic_scene() {
    let tmp = tempfile::tempdir().unwrap();
    let (sharp_static, defocused_dynamic) = (tmp.path().join("sharp_static"), tmp.path().join("defocused_dynamic"));
    scene(&tmp.path().join("scene_a"), 6, 0.0, true, Motion::None, 12);
    scene(&tmp.path().join("scene_b"), 6, 5.0, false, Motion::Slow, 12);
    artifacts(&tmp.path().join("scene_a"), &sharp_static);
    artifacts(&tmp.path().join("scene_b"), &defocused_dynamic);

    let a = decisions_of(&sharp_static);
    assert!(!a.blur && !a.dynamic && !a.low_parallax, "sharp static: {:?}", a.all);
    let b = decisions_of(&defocused_dynamic);
    assert!(b.blur && b.dynamic && !b.low_parallax, "defocused dynamic: {:?}", b.all);

    let mut cfg = d2rf_models::TrainConfig::smoke();
    let notes = a.apply(&mut cfg);
    assert_eq!((cfg.ablation, cfg.static_only, notes.len()), (d2rf_models::Ablation::NoDefocus, true, 2));
    assert!(cfg.lens_fit_run().is_none(), "no lens fit for a sharp clip");
    let mut cfg = d2rf_models::TrainConfig::smoke();
    assert!(b.apply(&mut cfg).is_empty() && cfg == d2rf_models::TrainConfig::smoke());

    let p = AnalyzeParams { blur: analyze::Switch::On, dynamic: analyze::Switch::On, ..AnalyzeParams::default() };
    let m = analyze::measure(&sharp_static.join("frames"), &sharp_static.join("flow"), &sharp_static.join("sfm"), &sharp_static.join("masks"), &p).unwrap();
    let forced = Decisions::from_file(analyze::DecisionsFile { decisions: analyze::decide(&m, &p), measurements: m });
    assert!(forced.blur && forced.dynamic && forced.all[0].setting == "set", "{:?}", forced.all);
}
