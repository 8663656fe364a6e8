//! The priors made from a synth scene's ground truth (the `gt-priors` variant of `d2rf bench
//! suite --stages model`): in the stages' formats, at the frames artifact's size, read back by the
//! train stage's own readers, with a flow only between frames that are neighbours in the scene.

use d2rf_measure::gt_priors;
use d2rf_measure::synth::{self, CameraPath, Motion, SynthOptions};
use d2rf_stages::common::arrays::{read_gray, read_npy2, read_npy3};
use d2rf_stages::depth::DepthArtifact;
use d2rf_stages::flow::FlowArtifact;
use d2rf_stages::masks::MasksArtifact;
use ndarray::{Array2, Array3};
use serde_json::json;

#[test]
fn the_true_priors_are_written_at_the_runs_frames() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = tmp.path().join("scene");
    let opts = SynthOptions { seed: 2, frames: 4, width: 96, height: 54, motion: Motion::Fast, camera: CameraPath::Pan, video: false, supersample: 1, ..SynthOptions::default() };
    synth::generate(&opts, &scene, &|_, _| {}).unwrap();
    // A run's frames at half size, the scene's frame 2 dropped: 0, 1, 3.
    let frames = tmp.path().join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    let rec = |name: &str, i: u64| json!({"file": format!("frames/{name}.png"), "source_index": i, "timestamp": i, "time": i as f64 / 3.0});
    let index = json!({"width": 48, "height": 27, "frames": [rec("000000", 0), rec("000001", 1), rec("000002", 3)]});
    std::fs::write(frames.join("frames.json"), index.to_string()).unwrap();
    let [depth, flow, masks] = gt_priors::write(&scene, &frames, &tmp.path().join("out")).unwrap();
    let (w, h) = (48, 27);

    // Disparity 1/z of the scene's depth at the half-size pixel centres (a 2×2 block's corner
    // average where the depth is smooth): compare the medians.
    let z: Array2<f32> = ndarray_npy::read_npy(scene.join("gt/depth/000003.npy")).unwrap();
    let disp = read_npy2(&DepthArtifact(&depth).disparity("000002"), w, h).unwrap();
    let median = |mut v: Vec<f32>| {
        v.sort_by(f32::total_cmp);
        v[v.len() / 2]
    };
    let want = median(z.iter().map(|&v| 1.0 / v).collect());
    assert!((median(disp.clone()) - want).abs() < 0.02 * want, "median disparity {} against 1/z {want}", median(disp));
    assert!(read_npy2(&DepthArtifact(&depth).confidence("000002"), w, h).unwrap().iter().all(|&c| c == 1.0));

    // Flows 0 → 1 and 1 → 0, in pixels of the half-size frames; none across the dropped frame.
    let f = FlowArtifact(&flow);
    let fwd = read_npy3(&f.fwd("000000"), w, h).unwrap();
    let full: Array3<f32> = ndarray_npy::read_npy(scene.join("gt/flow_fwd/000000.npy")).unwrap();
    let (mean_half, mean_full) = (fwd.iter().map(|v| v.abs()).sum::<f32>() / (w * h) as f32, full.iter().map(|v| v.abs()).sum::<f32>() / (96 * 54) as f32);
    assert!(mean_full > 0.1 && (mean_half - mean_full / 2.0).abs() < 0.05 * mean_full, "mean |flow| {mean_half} against half of {mean_full}");
    assert!(f.bwd("000001").exists() && f.fwd_mask("000000").exists() && f.bwd_mask("000001").exists());
    assert!(!f.fwd("000001").exists() && !f.bwd("000002").exists(), "no flow between the scene's frames 1 and 3");
    // The pan's flows agree almost everywhere; the fast mover's edges and the frame border do not.
    let ok = read_gray(&f.fwd_mask("000000")).unwrap();
    let share = ok.iter().filter(|&&v| v > 0.5).count() as f64 / ok.len() as f64;
    assert!((0.6..1.0).contains(&share), "consistent share {share}");

    // The masks: the scene's moving pixels, at the run's size, and their mean share.
    let m = MasksArtifact(&masks);
    let mask = read_gray(&m.mask("000002")).unwrap();
    let truth = image::open(scene.join("gt/masks_left/000003.png")).unwrap().to_luma8();
    let (a, b) = (mask.iter().filter(|&&v| v > 0.5).count() as f64 / (w * h) as f64, truth.iter().filter(|&&v| v > 127).count() as f64 / (96 * 54) as f64);
    assert!(b > 0.01 && (a - b).abs() < 0.25 * b, "moving share {a} against {b}");
    assert!(m.moving_fraction().unwrap().is_some_and(|f| f > 0.01));
}
