//! The priors (flow, depth, masks) measured on real `d2rf synth` scenes with ground truth.
//!
//! `priors_error_on_a_tiny_synth_scene` generates a small scene with `d2rf_measure::synth::generate`
//! and asserts that flow EPE, depth AbsRel and mask IoU stay within measured bounds (with margin).
//! `generate_bench_scenes` (ignored) writes the suite's scenes with ground truth for the benchmark:
//!     D2RF_BENCH_SCENES=/tmp/pb/scenes cargo test --release -p d2rf-stages --test priors_synth -- --ignored generate_bench_scenes

use std::path::{Path, PathBuf};

use d2rf_measure::synth::{self, SynthOptions};

// Measured on the tiny scene (96×54, 24 frames; see examples/bench/RESULTS.md): flow EPE 0.081
// px (DIS medium 0.123), depth AbsRel 0.132 (static pixels 0.081), mask IoU 0.780. Bounds with margin.
const BOUND_EPE: f64 = 0.15;
const BOUND_ABS_REL: f64 = 0.2;
const BOUND_ABS_REL_STATIC: f64 = 0.12;
const BOUND_IOU: f64 = 0.6;

#[test]
#[ignore = "writes the benchmark suite's scenes (with gt/depth, gt/flow) into $D2RF_BENCH_SCENES"]
fn generate_bench_scenes() {
    let out = PathBuf::from(std::env::var("D2RF_BENCH_SCENES").unwrap_or_else(|_| "/tmp/d2rf-bench-scenes".into()));
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/bench/suite.json");
    let suite = synth::load_suite(&path).unwrap();
    let only = std::env::var("D2RF_SUITE_ONLY").ok();
    for sc in &suite.scenes {
        if only.as_deref().is_some_and(|o| !o.split(',').any(|n| n == sc.name)) {
            continue;
        }
        let dir = out.join(&sc.name);
        if dir.join("scene.json").exists() {
            continue;
        }
        let opts = SynthOptions { video: false, ..sc.options.clone() };
        let s = synth::generate(&opts, &dir, &|_, _| {}).unwrap();
        println!("{} {}x{} {} frames in {:.1} s", sc.name, s.width, s.height, s.frames, s.seconds);
    }
}

fn rows(b: &d2rf_measure::bench_priors::PriorsBench) -> Vec<serde_json::Value> {
    b.json["rows"].as_array().cloned().unwrap_or_default()
}

/// A tiny real synth scene (the main scene's generator: seed 1, two moving objects, panning camera,
/// defocus), scored end to end through the bench worker. Bounds: measured values (see
/// examples/bench/RESULTS.md, "The tiny test scene") with margin.
#[test]
fn priors_error_on_a_tiny_synth_scene() {
    use d2rf_pipeline::Progress;
    use d2rf_measure::bench_priors::{bench_depth, bench_flow, bench_masks, PriorsBenchOptions};
    // The worker environment ($D2RF_PYTHON, or the managed one, created on first need).
    let env = d2rf_stages::open_python(true).expect("the worker environment");

    let tmp = tempfile::tempdir().unwrap();
    // D2RF_PRIORS_KEEP=DIR keeps the scene and the bench outputs there (to look at).
    let keep = std::env::var_os("D2RF_PRIORS_KEEP").map(PathBuf::from);
    let root = keep.clone().unwrap_or_else(|| tmp.path().to_path_buf());
    let scene = root.join("tiny");
    let _ = std::fs::remove_dir_all(&scene);
    let opts = SynthOptions { seed: 1, frames: 24, width: 96, height: 54, blur_px: 2.5, video: false, ..Default::default() };
    synth::generate(&opts, &scene, &|_, _| {}).unwrap();

    let bo = PriorsBenchOptions {
        scenes: vec![scene.clone()],
        motorcycle: false,
        flow_methods: vec!["dis-medium".into(), "dis (default: tuned + fill)".into()],
        ..Default::default()
    };
    let p = Progress::hidden();
    let flow = rows(&bench_flow(&env, &p, &root.join("flow"), &bo).unwrap());
    let depth = rows(&bench_depth(&env, &p, &root.join("depth"), &bo).unwrap());
    let masks = rows(&bench_masks(&env, &p, &root.join("masks"), &bo).unwrap());
    let get = |r: &[serde_json::Value], i: usize, k: &str| r[i][k].as_f64().unwrap_or(f64::NAN);
    let (epe_med, epe_def) = (get(&flow, 0, "epe_px"), get(&flow, 1, "epe_px"));
    let (abs_rel, abs_rel_static) = (get(&depth, 0, "abs_rel"), get(&depth, 0, "abs_rel_static"));
    let iou = get(&masks, 0, "iou_mean");
    eprintln!("tiny synth: flow EPE medium {epe_med:.3} default {epe_def:.3}; depth AbsRel {abs_rel:.4} static {abs_rel_static:.4}; mask IoU {iou:.3}");
    assert!(epe_def < BOUND_EPE, "flow EPE {epe_def} ≥ {BOUND_EPE}");
    assert!(epe_def < epe_med, "the default flow ({epe_def}) should beat DIS medium ({epe_med})");
    assert!(abs_rel < BOUND_ABS_REL, "depth AbsRel {abs_rel} ≥ {BOUND_ABS_REL}");
    assert!(abs_rel_static < BOUND_ABS_REL_STATIC, "depth AbsRel (static) {abs_rel_static} ≥ {BOUND_ABS_REL_STATIC}");
    assert!(iou > BOUND_IOU, "mask IoU {iou} ≤ {BOUND_IOU}");
    assert!(masks[0]["s_per_frame_masks"].as_f64().is_some());
}
