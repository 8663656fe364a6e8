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
