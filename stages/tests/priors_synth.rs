//! The priors (flow, depth, masks) measured on real `d2rf synth` scenes with ground truth.
//!
//! `priors_error_on_a_tiny_synth_scene` generates a small scene with `d2rf_stages::synth::generate`
//! and asserts that flow EPE, depth AbsRel and mask IoU stay within measured bounds (with margin).
//! `generate_bench_scenes` (ignored) writes the suite's scenes with ground truth for the benchmark:
//!     D2RF_BENCH_SCENES=/tmp/pb/scenes cargo test --release -p d2rf-stages --test priors_synth -- --ignored generate_bench_scenes

use std::path::{Path, PathBuf};

use d2rf_stages::synth::{self, SynthOptions};

#[test]
#[ignore = "writes the benchmark suite's scenes (with gt/depth, gt/flow) into $D2RF_BENCH_SCENES"]
fn generate_bench_scenes() {
    let out = PathBuf::from(std::env::var("D2RF_BENCH_SCENES").unwrap_or_else(|_| "/tmp/d2rf-bench-scenes".into()));
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples/bench/suite.json");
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
