//! The bundled demo clip (`examples/demo/`): how it is made, and a check that the committed files are
//! what the generator makes from the options in its scene.json.
//!
//! Regenerate it (needs ffmpeg: D2RF_FFMPEG, or D2RF_PYTHON with imageio-ffmpeg):
//!     D2RF_PYTHON=/work/devvenv/bin/python cargo test --release -p d2rf-stages --test synth_demo -- --ignored regenerate_demo

use std::path::{Path, PathBuf};

use d2rf_measure::synth::{self, CameraPath, Motion, SynthOptions};

/// Folders of the synth layout not committed with the demo (see examples/demo/README.md).
const OMITTED: [&str; 3] = ["gt/depth", "gt/flow_fwd", "gt/flow_bwd"];

fn demo_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/demo")
}

/// The demo's options: the suite's main scene (24 frames at 192×108, dynamic, defocused, panning).
pub fn demo_options() -> SynthOptions {
    SynthOptions {
        seed: 1,
        frames: 24,
        width: 192,
        height: 108,
        blur_px: 5.0,
        motion: Motion::Slow,
        camera: CameraPath::Pan,
        ..Default::default()
    }
}

#[test]
#[ignore = "writes examples/demo; run explicitly to regenerate the committed demo"]
fn regenerate_demo() {
    let out = demo_dir();
    let summary = synth::generate(&demo_options(), &out, &|i, n| eprint!("\rframe {i}/{n}")).unwrap();
    eprintln!();
    // The dense .npy ground truth (depth, flow: 9.4 MB) is left out of the committed demo to keep
    // the repository small; `d2rf synth` with the same options recreates it byte for byte.
    for d in OMITTED {
        std::fs::remove_dir_all(out.join(d)).unwrap();
    }
    println!("{}", serde_json::to_string_pretty(&summary).unwrap());
}

#[test]
fn committed_demo_is_reproducible() {
    let dir = demo_dir();
    let scene = dir.join("scene.json");
    if !scene.exists() {
        panic!("{} is missing: regenerate the demo (see this file's header)", scene.display());
    }
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&scene).unwrap()).unwrap();
    let opts: SynthOptions = serde_json::from_value(v["options"].clone()).unwrap();
    assert_eq!(opts, demo_options(), "the committed demo was made with other options");
    assert!(dir.join("video.mp4").metadata().map(|m| m.len() > 1000).unwrap_or(false), "video.mp4 missing");
    for sub in ["frames", "gt/left_sharp", "gt/right_sharp", "gt/masks_left", "gt/masks_right"] {
        let n = std::fs::read_dir(dir.join(sub)).map(|r| r.count()).unwrap_or(0);
        assert_eq!(n, opts.frames, "{sub} should hold {} files", opts.frames);
    }
    // Re-render the first two frames and compare bytes with the committed ones.
    let s = synth::setup(&opts).unwrap();
    for i in [0usize, opts.frames - 1] {
        let f = s.render_frame(i).unwrap();
        let tmp = tempfile::tempdir().unwrap();
        let p = tmp.path().join("f.png");
        synth::output::write_png_rgb(&p, opts.width, opts.height, &synth::output::rgb8(&f.defocused)).unwrap();
        let a = std::fs::read(&p).unwrap();
        let b = std::fs::read(dir.join(format!("frames/{i:06}.png"))).unwrap();
        assert!(a == b, "frame {i} of the committed demo differs from a fresh render: regenerate it");
    }
}

#[test]
fn suite_is_valid() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/bench/suite.json");
    let suite = synth::load_suite(&path).unwrap();
    let names: Vec<&str> = suite.scenes.iter().map(|s| s.name.as_str()).collect();
    for want in ["main", "static-defocused", "dynamic-sharp", "dynamic-strong-blur", "main-480"] {
        assert!(names.contains(&want), "suite lacks {want}");
    }
    let main = &suite.scenes[0].options;
    let by = |n: &str| &suite.scenes.iter().find(|s| s.name == n).unwrap().options;
    assert_eq!(by("static-defocused").motion, Motion::None);
    assert!(by("dynamic-sharp").sharp);
    assert!(by("dynamic-strong-blur").blur_px > main.blur_px);
    assert_eq!((by("main-480").width, by("main-480").seed), (480, main.seed));
}

/// Generates every scene of the suite (into a temporary folder) and prints time and input PSNR.
#[test]
#[ignore = "measurement, minutes: run explicitly"]
fn measure_suite() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/bench/suite.json");
    let suite = synth::load_suite(&path).unwrap();
    let only = std::env::var("D2RF_SUITE_ONLY").ok();
    let video = std::env::var_os("D2RF_PYTHON").is_some() || std::env::var_os("D2RF_FFMPEG").is_some();
    println!("{:<22} {:>9} {:>8} {:>10} {:>11} {:>9}", "scene", "size", "frames", "seconds", "PSNR in/gt", "min PSNR");
    for sc in &suite.scenes {
        if only.as_deref().is_some_and(|o| o != sc.name) {
            continue;
        }
        let tmp = tempfile::tempdir().unwrap();
        let opts = SynthOptions { video, ..sc.options.clone() };
        let s = synth::generate(&opts, tmp.path(), &|_, _| {}).unwrap();
        let min = s.psnr_defocused_vs_sharp.iter().cloned().fold(f64::INFINITY, f64::min);
        println!(
            "{:<22} {:>9} {:>8} {:>10.2} {:>11.2} {:>9.2}",
            sc.name,
            format!("{}x{}", s.width, s.height),
            s.frames,
            s.seconds,
            s.mean_psnr_defocused_vs_sharp,
            min
        );
    }
    println!("threads: {}, video: {video}", rayon::current_num_threads());
}
