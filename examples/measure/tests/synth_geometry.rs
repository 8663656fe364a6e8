//! The ground truth of generated scenes, read back from the files (the layout contract): flow warps
//! frame t+1 onto frame t, depth + cameras reproject the left view onto the right one, the same seed
//! gives byte-identical files and another seed another scene.

use std::collections::BTreeMap;
use std::path::Path;

use d2rf_measure::eval::{read_mask, read_npy2, read_npy3, read_rgb};
use d2rf_measure::synth::{self, CameraPath, Motion, SynthOptions};
use glam::{Mat4, Vec3, Vec4};
use ndarray::Array3;

fn small(seed: u64) -> SynthOptions {
    SynthOptions {
        seed,
        frames: 3,
        width: 96,
        height: 54,
        motion: Motion::Fast,
        camera: CameraPath::Handheld,
        video: false,
        ..Default::default()
    }
}

fn generate(o: &SynthOptions) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    synth::generate(o, dir.path(), &|_, _| {}).unwrap();
    dir
}

fn bilinear(img: &Array3<f32>, x: f32, y: f32) -> Option<Vec3> {
    // pixel centres at integer + 0.5 → index space
    let (h, w, _) = img.dim();
    let (fx, fy) = (x - 0.5, y - 0.5);
    if fx < 0.0 || fy < 0.0 || fx > (w - 1) as f32 || fy > (h - 1) as f32 {
        return None;
    }
    let (x0, y0) = (fx.floor() as usize, fy.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (ax, ay) = (fx - x0 as f32, fy - y0 as f32);
    let px = |x: usize, y: usize| Vec3::new(img[[y, x, 0]], img[[y, x, 1]], img[[y, x, 2]]);
    Some(
        (px(x0, y0) * (1.0 - ax) + px(x1, y0) * ax) * (1.0 - ay) + (px(x0, y1) * (1.0 - ax) + px(x1, y1) * ax) * ay,
    )
}

fn pixel(img: &Array3<f32>, x: usize, y: usize) -> Vec3 {
    Vec3::new(img[[y, x, 0]], img[[y, x, 1]], img[[y, x, 2]])
}

#[test]
fn flow_warps_the_next_frame_onto_this_one() {
    let dir = generate(&small(5));
    let p = dir.path();
    let i0 = read_rgb(&p.join("gt/left_sharp/000000.png")).unwrap();
    let i1 = read_rgb(&p.join("gt/left_sharp/000001.png")).unwrap();
    let fwd = read_npy3(&p.join("gt/flow_fwd/000000.npy")).unwrap();
    let bwd = read_npy3(&p.join("gt/flow_bwd/000001.npy")).unwrap();
    let mask = read_mask(&p.join("gt/masks_left/000000.png")).unwrap();
    assert!(!p.join("gt/flow_fwd/000002.npy").exists() && !p.join("gt/flow_bwd/000000.npy").exists());
    let (h, w, _) = i0.dim();
    let (mut err, mut err0, mut n, mut err_dyn, mut n_dyn, mut occluded) = (0.0f64, 0.0f64, 0usize, 0.0f64, 0usize, 0usize);
    // the same warp with the flow off by one pixel, in x and in y: the ground truth must do better
    let (mut err_dx, mut err_dy) = (0.0f64, 0.0f64);
    let mut max_flow = 0.0f32;
    for y in 0..h {
        for x in 0..w {
            let (u, v) = (x as f32 + 0.5 + fwd[[y, x, 0]], y as f32 + 0.5 + fwd[[y, x, 1]]);
            max_flow = max_flow.max(fwd[[y, x, 0]].hypot(fwd[[y, x, 1]]));
            // non-occluded: the backward flow at the target leads back (nearest sample)
            let (tx, ty) = (u.floor() as isize, v.floor() as isize);
            if tx < 1 || ty < 1 || tx as usize >= w - 1 || ty as usize >= h - 1 {
                continue;
            }
            let (tx, ty) = (tx as usize, ty as usize);
            let back = (fwd[[y, x, 0]] + bwd[[ty, tx, 0]]).hypot(fwd[[y, x, 1]] + bwd[[ty, tx, 1]]);
            if back > 1.0 {
                occluded += 1;
                continue;
            }
            let (Some(warped), Some(wx), Some(wy)) = (bilinear(&i1, u, v), bilinear(&i1, u + 1.0, v), bilinear(&i1, u, v + 1.0))
            else {
                continue;
            };
            err_dx += (wx - pixel(&i0, x, y)).abs().element_sum() as f64 / 3.0;
            err_dy += (wy - pixel(&i0, x, y)).abs().element_sum() as f64 / 3.0;
            let e = (warped - pixel(&i0, x, y)).abs().element_sum() as f64 / 3.0;
            let e0 = (pixel(&i1, x, y) - pixel(&i0, x, y)).abs().element_sum() as f64 / 3.0;
            err += e;
            err0 += e0;
            n += 1;
            if mask[[y, x]] {
                err_dyn += e;
                n_dyn += 1;
            }
        }
    }
    let (err, err0) = (err / n as f64, err0 / n as f64);
    let err_dyn = err_dyn / n_dyn.max(1) as f64;
    let (err_dx, err_dy) = (err_dx / n as f64, err_dy / n as f64);
    println!("flow warp: mean |err| {err:.4} (no flow: {err0:.4}, flow+1px x: {err_dx:.4}, y: {err_dy:.4}), moving region {err_dyn:.4} over {n_dyn} px, {occluded} occluded, max flow {max_flow:.2}px");
    assert!(max_flow > 2.0, "too little motion to test: {max_flow}");
    assert!(n > w * h / 2 && n_dyn > 30, "too few valid pixels: {n}, moving {n_dyn}");
    assert!(err < 0.03, "warp error {err}");
    assert!(err < 0.5 * err0, "flow warp error {err} vs {err0} without flow");
    assert!(err < 0.75 * err_dx.min(err_dy), "flow off by a pixel warps as well: {err} vs {err_dx}, {err_dy}");
    assert!(err_dyn < 0.04, "warp error on the moving objects {err_dyn}");
}

fn read_json(p: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

fn matrix(v: &serde_json::Value) -> Mat4 {
    let r: Vec<Vec<f32>> = serde_json::from_value(v.clone()).unwrap();
    Mat4::from_cols_array_2d(&[
        [r[0][0], r[1][0], r[2][0], r[3][0]],
        [r[0][1], r[1][1], r[2][1], r[3][1]],
        [r[0][2], r[1][2], r[2][2], r[3][2]],
        [r[0][3], r[1][3], r[2][3], r[3][3]],
    ])
}

#[test]
fn depth_and_cameras_reproject_left_onto_right() {
    let dir = generate(&SynthOptions { frames: 2, baseline: 0.3, ..small(9) });
    let p = dir.path();
    let tl = read_json(&p.join("transforms.json"));
    let tr = read_json(&p.join("test_cameras.json"));
    let (fx, fy, cx, cy) = (
        tl["fl_x"].as_f64().unwrap() as f32,
        tl["fl_y"].as_f64().unwrap() as f32,
        tl["cx"].as_f64().unwrap() as f32,
        tl["cy"].as_f64().unwrap() as f32,
    );
    assert_eq!(tl["frames"][1]["file_path"], "frames/000001.png");
    assert_eq!(tr["frames"][1]["file_path"], "000001.png");
    assert_eq!(tl["frames"][1]["time"], 1.0);
    let left_c2w = matrix(&tl["frames"][1]["transform_matrix"]);
    let right_c2w = matrix(&tr["frames"][1]["transform_matrix"]);
    let depth = read_npy2(&p.join("gt/depth/000001.npy")).unwrap();
    let l = read_rgb(&p.join("gt/left_sharp/000001.png")).unwrap();
    let r = read_rgb(&p.join("gt/right_sharp/000001.png")).unwrap();
    let (h, w) = depth.dim();
    let score = |right_c2w: Mat4| -> (f64, f64) {
        let w2c = right_c2w.inverse();
        let (mut good, mut n, mut disp) = (0usize, 0usize, 0.0f64);
        for y in 0..h {
            for x in 0..w {
                let z = depth[[y, x]];
                // OpenGL camera: x right, y up, looking down −z
                let pc = Vec3::new((x as f32 + 0.5 - cx) / fx * z, -(y as f32 + 0.5 - cy) / fy * z, -z);
                let pw = left_c2w * Vec4::new(pc.x, pc.y, pc.z, 1.0);
                let q = w2c * pw;
                let (u, v) = (cx + fx * q.x / -q.z, cy - fy * q.y / -q.z);
                if let Some(c) = bilinear(&r, u, v) {
                    n += 1;
                    disp += (x as f32 + 0.5 - u) as f64;
                    if (c - pixel(&l, x, y)).abs().max_element() < 0.06 {
                        good += 1;
                    }
                }
            }
        }
        (good as f64 / n as f64, disp / n as f64)
    };
    let (ok, disparity) = score(right_c2w);
    // the camera one baseline to the *left* of the left camera instead: a wrong convention
    let (ok_wrong, _) = score(left_c2w * Mat4::from_translation(Vec3::new(-0.3, 0.0, 0.0)));
    println!("reprojection: {ok:.3} of pixels match (wrong side: {ok_wrong:.3}), mean disparity {disparity:.2}px");
    assert!(disparity > 1.0, "the right camera should see the scene shifted left: {disparity}");
    assert!(ok > 0.85, "only {ok} of the left pixels match the right view");
    assert!(ok_wrong < ok - 0.2, "a wrong camera matches as well ({ok_wrong} vs {ok})");
}

fn files(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.insert(p.strip_prefix(dir).unwrap().display().to_string(), std::fs::read(&p).unwrap());
            }
        }
    }
    out
}

#[test]
fn same_seed_same_bytes_other_seed_other_scene() {
    let o = SynthOptions { frames: 2, width: 48, height: 32, ..small(3) };
    let a = files(generate(&o).path());
    let b = files(generate(&o).path());
    let c = files(generate(&SynthOptions { seed: 4, ..o.clone() }).path());
    let expected = [
        "frames/000000.png", "frames/000001.png", "transforms.json", "test_cameras.json", "scene.json",
        "gt/left_sharp/000001.png", "gt/right_sharp/000001.png", "gt/depth/000001.npy",
        "gt/flow_fwd/000000.npy", "gt/flow_bwd/000001.npy", "gt/masks_left/000001.png", "gt/masks_right/000001.png",
    ];
    for e in expected {
        assert!(a.contains_key(e), "{e} missing; have {:?}", a.keys().collect::<Vec<_>>());
    }
    assert_eq!(a.len(), 17);
    assert!(a == b, "same options, different bytes");
    assert_eq!(a.keys().collect::<Vec<_>>(), c.keys().collect::<Vec<_>>());
    assert_ne!(a["scene.json"], c["scene.json"]);
    assert_ne!(a["frames/000000.png"], c["frames/000000.png"]);
    assert_ne!(a["gt/depth/000000.npy"], c["gt/depth/000000.npy"]);
}

#[test]
fn switches_static_sharp_and_overwrite_safety() {
    // static scene + sharp video + static camera: empty masks, zero flow, input = sharp view
    let o = SynthOptions {
        frames: 2,
        width: 48,
        height: 32,
        motion: Motion::None,
        camera: CameraPath::Static,
        sharp: true,
        ..small(1)
    };
    let dir = generate(&o);
    let p = dir.path();
    assert_eq!(std::fs::read(p.join("frames/000001.png")).unwrap(), std::fs::read(p.join("gt/left_sharp/000001.png")).unwrap());
    let m = read_mask(&p.join("gt/masks_left/000000.png")).unwrap();
    assert!(!m.iter().any(|&v| v));
    let f = read_npy3(&p.join("gt/flow_fwd/000000.npy")).unwrap();
    assert!(f.iter().all(|v| v.abs() < 1e-3), "static scene with static camera has flow");
    // regenerating into a synth output is allowed; into a foreign folder with our names is not
    synth::generate(&o, p, &|_, _| {}).unwrap();
    let foreign = tempfile::tempdir().unwrap();
    std::fs::create_dir(foreign.path().join("frames")).unwrap();
    let err = synth::generate(&o, foreign.path(), &|_, _| {}).unwrap_err().to_string();
    assert!(err.contains("refusing"), "{err}");
    // bad options are errors, not panics
    let bad = SynthOptions { width: 33, video: true, ..o.clone() };
    assert!(synth::generate(&bad, foreign.path(), &|_, _| {}).is_err());
    let bad = SynthOptions { supersample: 2, ..o };
    assert!(synth::generate(&bad, foreign.path(), &|_, _| {}).unwrap_err().to_string().contains("supersample"));
}

#[test]
fn strong_blur_blurs_more() {
    let base = SynthOptions { frames: 1, width: 64, height: 36, motion: Motion::None, ..small(2) };
    let s1 = synth::setup(&base).unwrap();
    let s2 = synth::setup(&SynthOptions { blur_px: 10.0, ..base }).unwrap();
    let psnr = |s: &synth::Setup| {
        let f = s.render_frame(0).unwrap();
        let mse: f32 = f.left.color.iter().zip(&f.defocused).map(|(a, b)| (*a - *b).length_squared() / 3.0).sum::<f32>()
            / f.defocused.len() as f32;
        -10.0 * mse.log10()
    };
    let (p1, p2) = (psnr(&s1), psnr(&s2));
    assert!((s2.max_coc_px() - 10.0).abs() < 1e-3);
    assert!(p2 < p1 - 2.0, "strong blur PSNR {p2} vs {p1}");
}

#[test]
fn video_via_ffmpeg_or_a_clear_error() {
    let o = SynthOptions { frames: 2, width: 48, height: 32, video: true, ..small(6) };
    // an explicit ffmpeg that does not exist is a clear error, before any rendering
    let dir = tempfile::tempdir().unwrap();
    let saved = std::env::var_os("D2RF_FFMPEG");
    std::env::set_var("D2RF_FFMPEG", "/nonexistent/ffmpeg");
    let err = synth::generate(&o, dir.path(), &|_, _| {}).unwrap_err().to_string();
    match saved {
        Some(v) => std::env::set_var("D2RF_FFMPEG", v),
        None => std::env::remove_var("D2RF_FFMPEG"),
    }
    assert!(err.contains("ffmpeg") && err.contains("/nonexistent/ffmpeg"), "{err}");
    assert!(!dir.path().join("frames").exists(), "rendered before finding ffmpeg");
    // The encoding half: ffmpeg from the worker environment (created on first need).
    d2rf_stages::open_python(true).expect("the worker environment");
    let s = synth::generate(&o, dir.path(), &|_, _| {}).unwrap();
    let video = s.video.expect("a video path");
    let bytes = std::fs::read(&video).unwrap();
    assert!(bytes.len() > 500 && &bytes[4..8] == b"ftyp", "not an mp4: {} bytes", bytes.len());
}
