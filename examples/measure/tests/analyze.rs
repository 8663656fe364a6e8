//! The analyze stage on synth scenes with known blur and motion: the blur estimate against the
//! true circle of confusion, and the decisions on a sharp static and a defocused dynamic clip.
//! The stage's inputs are made from the scenes' ground truth (frames, flow, masks, cameras), so
//! these tests judge the measurements and decisions, not the upstream stages.

use std::path::Path;

use d2rf_measure::bench_analyze;
use d2rf_measure::synth::{self, Motion, SynthOptions};
use d2rf_stages::analyze::{self, AnalyzeParams, Decisions};

fn scene(dir: &Path, seed: u64, blur_px: f32, sharp: bool, motion: Motion, frames: usize) {
    let opts = SynthOptions { seed, frames, blur_px, sharp, motion, video: false, ..SynthOptions::default() };
    synth::generate(&opts, dir, &|_, _| {}).expect("synth scene");
}

fn estimate_and_truth(dir: &Path) -> (f64, f64) {
    bench_analyze::estimate_and_truth(dir).expect("estimate and truth")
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

/// The analyze stage's inputs from a synth scene's ground truth.
fn artifacts(scene: &Path, out: &Path) {
    bench_analyze::ground_truth_inputs(scene, out).expect("ground-truth inputs");
}

fn decisions_of(dir: &Path) -> Decisions {
    let p = AnalyzeParams::default();
    let m = analyze::measure(&analyze::Inputs::in_folder(dir), &p).unwrap();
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
    let notes = a.apply(&mut cfg, &[]);
    assert_eq!((cfg.ablation, cfg.static_only, notes.len()), (d2rf_models::Ablation::NoDefocus, true, 2));
    assert!(cfg.lens_fit_run().is_none(), "no lens fit for a sharp clip");
    // The defocused clip keeps everything; its lens (the blur against the true depth) is within
    // a third of the scene's c = aperture · focal / near.
    let sc: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(tmp.path().join("scene_b/scene.json")).unwrap()).unwrap();
    let truth = sc["aperture"].as_f64().unwrap() * sc["focal_px"].as_f64().unwrap() / sc["depth_range"][0].as_f64().unwrap();
    let lens = b.lens.clone().expect("a lens estimate for the defocused clip");
    assert!((lens.coc_px / truth - 1.0).abs() < 0.35, "c {} against {truth}", lens.coc_px);
    let frames: Vec<usize> = (0..12).collect();
    // By default the estimate is held: c and every training frame's focus, no lens fit.
    let mut held = d2rf_models::TrainConfig::fast();
    assert_eq!(b.apply(&mut held, &frames).len(), 1);
    let fixed = held.kernel.lens.clone().expect("the estimate held");
    assert!((fixed.coc_px as f64 - lens.coc_px).abs() < 1e-4 && fixed.focus.len() == 12 && held.lens_fit_run().is_none());
    // The focus follows the pull: the scene's first frame is focused nearer (a larger δ) than its last.
    assert!(fixed.focus[0] > fixed.focus[11] + 0.1, "focus {:?}", fixed.focus);
    // Not held, the fit's c starts at the estimate or the preset's start, whichever is larger.
    let start = |cfg: &d2rf_models::TrainConfig| 2.0 * cfg.kernel.lens_fit.radius_px as f64 * lens.width as f64 / cfg.kernel.reference_width as f64;
    let mut fit = d2rf_models::TrainConfig::fast();
    fit.kernel.lens_fit.hold_estimate = false;
    let preset = start(&fit);
    b.apply(&mut fit, &frames);
    assert!(fit.kernel.lens.is_none() && (start(&fit) - lens.coc_px.max(preset)).abs() < 1e-3, "learned from {}", start(&fit));
    // A config without a lens fit of its own keeps its kernel, and says so.
    let mut cfg = d2rf_models::TrainConfig::smoke();
    assert!(b.apply(&mut cfg, &frames)[0].starts_with("lens estimate not applied") && cfg == d2rf_models::TrainConfig::smoke());

    let p = AnalyzeParams { blur: analyze::Switch::On, dynamic: analyze::Switch::On, ..AnalyzeParams::default() };
    let m = analyze::measure(&analyze::Inputs::in_folder(&sharp_static), &p).unwrap();
    let forced = Decisions::from_file(analyze::DecisionsFile { decisions: analyze::decide(&m, &p), measurements: m });
    assert!(forced.blur && forced.dynamic && forced.all[0].setting == "set", "{:?}", forced.all);
}
