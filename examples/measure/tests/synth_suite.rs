//! The benchmark suite spans what people film, and each axis of variation the generator offers
//! does what its name says (read back from the ground truth it writes).

use std::collections::BTreeSet;
use std::path::Path;

use d2rf_measure::eval::{read_mask, read_npy2, read_npy3, read_rgb};
use d2rf_measure::synth::{self, scene::PathParams, CameraPath, Motion, SuiteHalf, SynthOptions, TextureKind};

fn opts(seed: u64) -> SynthOptions {
    SynthOptions { seed, frames: 2, width: 96, height: 54, video: false, sharp: true, camera: CameraPath::Static, ..Default::default() }
}

fn generate(o: &SynthOptions) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    synth::generate(o, dir.path(), &|_, _| {}).unwrap();
    dir
}

/// Mean squared horizontal+vertical difference of neighbouring pixels: how much texture there is.
fn gradient_energy(dir: &Path) -> f32 {
    let img = read_rgb(&dir.join("gt/left_sharp/000000.png")).unwrap();
    let (h, w, _) = img.dim();
    let mut e = 0.0;
    for y in 0..h - 1 {
        for x in 0..w - 1 {
            for c in 0..3 {
                e += (img[[y, x + 1, c]] - img[[y, x, c]]).powi(2) + (img[[y + 1, x, c]] - img[[y, x, c]]).powi(2);
            }
        }
    }
    e / (h * w) as f32
}

#[test]
fn the_suite_spans_every_axis_in_two_disjoint_halves() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/bench/suite.json");
    let suite = synth::load_suite(&path).unwrap();
    assert!(suite.scenes.len() >= 16, "{} scenes", suite.scenes.len());
    let half = |h: SuiteHalf| suite.scenes.iter().filter(move |s| s.half == h).map(|s| &s.options);
    let seeds = |h| half(h).map(|o| o.seed).collect::<BTreeSet<_>>();
    assert!(seeds(SuiteHalf::Tuning).is_disjoint(&seeds(SuiteHalf::Check)), "the halves share seeds");
    let photos = |h| half(h).flat_map(|o| o.photos.clone()).collect::<BTreeSet<_>>();
    assert!(!photos(SuiteHalf::Check).is_empty() && photos(SuiteHalf::Tuning).is_disjoint(&photos(SuiteHalf::Check)));
    let all: Vec<&SynthOptions> = suite.scenes.iter().map(|s| &s.options).collect();
    for t in [TextureKind::Noise, TextureKind::Photo, TextureKind::Tiles, TextureKind::Bricks, TextureKind::Stripes, TextureKind::Checker, TextureKind::Weak, TextureKind::Fine] {
        assert!(all.iter().any(|o| o.texture == t), "no {t:?} scene");
    }
    for m in [Motion::None, Motion::Slow, Motion::Fast, Motion::Towards, Motion::StopStart] {
        assert!(all.iter().any(|o| o.motion == m), "no {m:?} scene");
    }
    for c in [CameraPath::Pan, CameraPath::Handheld, CameraPath::Dolly, CameraPath::Orbit, CameraPath::Still] {
        assert!(all.iter().any(|o| o.camera == c), "no {c:?} scene");
    }
    assert!(all.iter().any(|o| o.movers.is_some_and(|n| n >= 3)), "no scene with several movers");
    assert!(all.iter().any(|o| o.mover_size.is_some_and(|s| s >= 2.0)), "no large mover");
    assert!(all.iter().any(|o| o.sharp) && all.iter().any(|o| o.blur_px * 192.0 / o.width as f32 >= 10.0));
    assert!(all.iter().any(|o| o.focus_sweep.is_some_and(|(a, b)| a == b)), "no fixed-focus scene");
    assert!(all.iter().any(|o| o.width == 480) && all.iter().any(|o| o.frames >= 64));
    // lenses other than the 60° most scenes have, wide and long, in each half
    for h in [SuiteHalf::Tuning, SuiteHalf::Check] {
        assert!(half(h).any(|o| o.hfov_deg >= 75.0) && half(h).any(|o| o.hfov_deg <= 45.0), "{h:?}: no wide or no long lens");
    }
}

#[test]
fn each_pattern_has_the_texture_its_name_says() {
    let energy = |t: TextureKind| gradient_energy(generate(&SynthOptions { texture: t, ..opts(5) }).path());
    let noise = energy(TextureKind::Noise);
    let weak = energy(TextureKind::Weak);
    let fine = energy(TextureKind::Fine);
    assert!(weak < 0.25 * noise, "weak {weak} against noise {noise}");
    assert!(fine > 1.5 * noise, "fine {fine} against noise {noise}");
    for t in [TextureKind::Tiles, TextureKind::Bricks, TextureKind::Stripes, TextureKind::Checker] {
        let e = energy(t);
        assert!(e > 2.0 * weak, "{t:?}: {e} against weak {weak}");
    }
    // the same seed keeps the geometry whatever the texture: the depth maps are identical
    let a = generate(&SynthOptions { texture: TextureKind::Noise, ..opts(5) });
    let b = generate(&SynthOptions { texture: TextureKind::Stripes, ..opts(5) });
    assert_eq!(read_npy2(&a.path().join("gt/depth/000000.npy")).unwrap(), read_npy2(&b.path().join("gt/depth/000000.npy")).unwrap());
}

/// Median z-depth of the moving pixels of frame i.
fn mover_depth(dir: &Path, i: usize) -> f32 {
    let m = read_mask(&dir.join(format!("gt/masks_left/{i:06}.png"))).unwrap();
    let d = read_npy2(&dir.join(format!("gt/depth/{i:06}.npy"))).unwrap();
    let mut v: Vec<f32> = d.iter().zip(m.iter()).filter(|(_, &m)| m).map(|(&d, _)| d).collect();
    assert!(!v.is_empty(), "no moving pixel in frame {i}");
    v.sort_by(f32::total_cmp);
    v[v.len() / 2]
}

#[test]
fn movers_come_towards_the_camera_stop_and_start_and_grow() {
    let o = SynthOptions { frames: 12, motion: Motion::Towards, movers: Some(1), ..opts(3) };
    let d = generate(&o);
    let (first, last) = (mover_depth(d.path(), 0), mover_depth(d.path(), 11));
    assert!(last < first - 0.5, "depth {first} → {last}");

    // stop-start: the clock runs 4 frames and stands 4, so flow on the mover is 0 from frame 4 to 8
    let o = SynthOptions { frames: 10, motion: Motion::StopStart, mover_speed: Some(0.1), ..opts(3) };
    let d = generate(&o);
    let moving_flow = |i: usize| {
        let f = read_npy3(&d.path().join(format!("gt/flow_fwd/{i:06}.npy"))).unwrap();
        let m = read_mask(&d.path().join(format!("gt/masks_left/{i:06}.png"))).unwrap();
        let (h, w) = m.dim();
        (0..h * w).filter(|k| m[[k / w, k % w]]).map(|k| f[[k / w, k % w, 0]].hypot(f[[k / w, k % w, 1]])).fold(0.0f32, f32::max)
    };
    assert!(moving_flow(1) > 1.0, "moves at first: {}", moving_flow(1));
    for i in 4..8 {
        assert!(moving_flow(i) < 1e-3, "stands in frame {i}: {}", moving_flow(i));
    }

    // several and large movers
    let four = synth::setup(&SynthOptions { movers: Some(4), ..opts(3) }).unwrap();
    assert_eq!(four.scene.objects.iter().filter(|o| o.is_moving()).count(), 4);
    let big = generate(&SynthOptions { movers: Some(1), mover_size: Some(2.5), ..opts(8) });
    let m = read_mask(&big.path().join("gt/masks_left/000000.png")).unwrap();
    let frac = m.iter().filter(|&&v| v).count() as f32 / m.len() as f32;
    assert!(frac >= 0.2, "a large mover covers {frac} of the frame");
}

#[test]
fn camera_paths_dolly_orbit_and_hold_still() {
    let centre = |p: &PathParams, t: f32| p.c2w(t).w_axis.truncate();
    let forward = |p: &PathParams, t: f32| -p.c2w(t).z_axis.truncate();
    let dolly = PathParams::random(CameraPath::Dolly, 4);
    let step = centre(&dolly, 1.0) - centre(&dolly, 0.0);
    assert!(step.dot(forward(&dolly, 0.5)) > 1.0, "dolly moves {step} along the view");
    let orbit = PathParams::random(CameraPath::Orbit, 4);
    let turn = forward(&orbit, 0.0).angle_between(forward(&orbit, 1.0)).to_degrees();
    assert!(turn > 15.0, "orbit turns {turn}°");
    let still = PathParams::random(CameraPath::Still, 4);
    let drift = (centre(&still, 1.0) - centre(&still, 0.0)).length();
    assert!(drift < 0.1 && drift > 0.0, "a still camera drifts {drift}");
}

#[test]
fn bad_new_options_are_errors() {
    for (o, what) in [
        (SynthOptions { movers: Some(9), ..opts(1) }, "movers"),
        (SynthOptions { mover_speed: Some(-1.0), ..opts(1) }, "mover_speed"),
        (SynthOptions { mover_size: Some(f32::NAN), ..opts(1) }, "mover_size"),
        (SynthOptions { photos: vec!["nope".into()], ..opts(1) }, "photo"),
    ] {
        let e = o.validate().unwrap_err().to_string();
        assert!(e.contains(what), "{e}");
    }
}

#[test]
fn bench_scenes_are_regenerated_when_the_generator_version_changes() {
    let dir = tempfile::tempdir().unwrap();
    let scene = synth::BenchScene { name: "tiny".into(), half: SuiteHalf::Tuning, description: String::new(), options: opts(5) };
    let progress = d2rf_pipeline::Progress::hidden();
    let paths = d2rf_measure::bench_suite::prepare_scenes(std::slice::from_ref(&scene), dir.path(), &progress).unwrap();
    let meta = paths[0].join("scene.json");
    let frame = paths[0].join("frames/000000.png");
    let made = std::fs::metadata(&frame).unwrap().modified().unwrap();
    // unchanged options and version: kept as they are
    d2rf_measure::bench_suite::prepare_scenes(std::slice::from_ref(&scene), dir.path(), &progress).unwrap();
    assert_eq!(std::fs::metadata(&frame).unwrap().modified().unwrap(), made);
    // a scene from an older generator: regenerated, and its record says the current version
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&meta).unwrap()).unwrap();
    v["version"] = 0.into();
    std::fs::write(&meta, v.to_string()).unwrap();
    std::fs::remove_file(&frame).unwrap();
    d2rf_measure::bench_suite::prepare_scenes(std::slice::from_ref(&scene), dir.path(), &progress).unwrap();
    assert!(frame.exists(), "the scene was not regenerated");
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&meta).unwrap()).unwrap();
    assert_eq!(v["version"].as_u64(), Some(synth::SYNTH_VERSION as u64));
}
