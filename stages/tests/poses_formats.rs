//! Camera file formats (no Python): exact round trips, validation, matching to frames, export, and
//! the Sim(3) alignment used to score poses.
#![allow(clippy::needless_range_loop)] // small fixed-size matrix code reads best with indices

use std::path::Path;

use d2rf_stages::common::cameras::{CameraFrame, Cameras};
use d2rf_stages::common::pose_files::export_poses;
use d2rf_stages::frames::FramesIndex;
use d2rf_stages::sfm::match_cameras_to_frames;
use ndarray::Array2;
use serde_json::json;

/// A rotation from a unit quaternion.
fn rot(q: [f64; 4]) -> [[f64; 3]; 3] {
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    let [w, x, y, z] = q.map(|v| v / n);
    [
        [w * w + x * x - y * y - z * z, 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
        [2.0 * (x * y + w * z), w * w - x * x + y * y - z * z, 2.0 * (y * z - w * x)],
        [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), w * w - x * x - y * y + z * z],
    ]
}

fn lcg(state: &mut u64) -> f64 {
    *state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
    ((*state >> 11) as f64) / ((1u64 << 53) as f64) * 2.0 - 1.0
}

fn cameras(n: usize, seed: u64, k1: Option<f64>, bounds: bool) -> Cameras {
    let mut s = seed;
    let frames = (0..n)
        .map(|i| {
            let r = rot([1.0 + lcg(&mut s) * 0.3, lcg(&mut s) * 0.3, lcg(&mut s) * 0.3, lcg(&mut s) * 0.3]);
            let mut c2w = [[0.0; 4]; 4];
            for a in 0..3 {
                c2w[a] = [r[a][0], r[a][1], r[a][2], lcg(&mut s) * 3.0];
            }
            c2w[3] = [0.0, 0.0, 0.0, 1.0];
            CameraFrame { file_path: format!("frames/{i:06}.png"), c2w, time: i as f64 / (n - 1) as f64 }
        })
        .collect();
    Cameras {
        width: 192,
        height: 108,
        fx: 171.33333333333334,
        fy: 171.33333333333334,
        cx: 96.0,
        cy: 54.0,
        k1,
        frames,
        bounds: bounds.then(|| (0..n).map(|i| [0.5 + i as f64 * 0.1, 12.345678901234567 + i as f64]).collect()),
    }
}

#[test]
fn transforms_round_trip_is_exact() {
    let dir = tempfile::tempdir().unwrap();
    for (k1, bounds) in [(None, false), (Some(-0.0123456789), true)] {
        let c = cameras(7, 3, k1, bounds);
        let a = dir.path().join("a.json");
        let b = dir.path().join("b.json");
        c.write_transforms(&a).unwrap();
        let r = Cameras::read_transforms(&a).unwrap();
        assert_eq!(r, c, "transforms.json -> Cameras must be bit-exact");
        r.write_transforms(&b).unwrap();
        assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap(), "transforms.json -> internal -> transforms.json");
    }
}

#[test]
fn foreign_transforms_json_reads_and_round_trips() {
    // nerfstudio's own output has zero k2/p1/p2, extra keys and 3-decimal numbers.
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("ns.json");
    let text = json!({
        "camera_model": "OPENCV", "fl_x": 500.125, "fl_y": 501.5, "cx": 320.0, "cy": 240.5, "w": 640, "h": 480,
        "k1": 0.01, "k2": 0.0, "p1": 0.0, "p2": 0.0, "applied_transform": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]],
        "frames": [
            {"file_path": "images/frame_00001.png", "transform_matrix": [[1, 0, 0, 0.1], [0, 1, 0, 0.2], [0, 0, 1, 0.3], [0, 0, 0, 1]], "colmap_im_id": 1},
            {"file_path": "images/frame_00002.png", "transform_matrix": [[0, -1, 0, 0.4], [1, 0, 0, 0.5], [0, 0, 1, 0.6], [0, 0, 0, 1]]}
        ]
    });
    std::fs::write(&f, text.to_string()).unwrap();
    let c = Cameras::read_transforms(&f).unwrap();
    assert_eq!((c.width, c.height, c.fx, c.fy, c.cx, c.cy, c.k1), (640, 480, 500.125, 501.5, 320.0, 240.5, Some(0.01)));
    assert_eq!(c.frames[1].c2w[0], [0.0, -1.0, 0.0, 0.4]);
    assert_eq!((c.frames[0].time, c.frames[1].time), (0.0, 1.0), "times default to i/(n-1)");
    let g = dir.path().join("out.json");
    c.write_transforms(&g).unwrap();
    assert_eq!(Cameras::read_transforms(&g).unwrap(), c);
    // Unsupported distortion is refused with its name.
    let mut bad = text.clone();
    bad["k2"] = json!(0.2);
    std::fs::write(&f, bad.to_string()).unwrap();
    let e = Cameras::read_transforms(&f).unwrap_err().to_string();
    assert!(e.contains("k2"), "{e}");
}

#[test]
fn poses_bounds_round_trip_is_exact() {
    let dir = tempfile::tempdir().unwrap();
    // An LLFF array as NSFF writes it: [down, right, back, t, hwf] rows and near/far.
    let c = cameras(9, 11, None, true);
    let mut a = Array2::<f64>::zeros((9, 17));
    for (r, f) in c.frames.iter().enumerate() {
        for row in 0..3 {
            let m = f.c2w[row];
            let vals = [-m[1], m[0], m[2], m[3], [108.0, 192.0, 171.33333333333334][row]];
            for (k, v) in vals.into_iter().enumerate() {
                a[[r, row * 5 + k]] = v;
            }
        }
        a[[r, 15]] = 0.3 + r as f64;
        a[[r, 16]] = 40.0 / 3.0 + r as f64;
    }
    let p = dir.path().join("in.npy");
    ndarray_npy::write_npy(&p, &a).unwrap();
    let cams = Cameras::read_poses_bounds(&p).unwrap();
    assert_eq!((cams.width, cams.height, cams.fx, cams.cx, cams.cy), (192, 108, 171.33333333333334, 96.0, 54.0));
    for (x, y) in cams.frames.iter().zip(&c.frames) {
        assert_eq!(x.c2w, y.c2w, "LLFF -> OpenGL camera-to-world");
    }
    let q = dir.path().join("out.npy");
    cams.write_poses_bounds(&q).unwrap();
    let b: Array2<f64> = ndarray_npy::read_npy(&q).unwrap();
    assert_eq!(a, b, "poses_bounds.npy -> internal -> poses_bounds.npy must be bit-exact");
    assert_eq!(std::fs::read(&p).unwrap(), std::fs::read(&q).unwrap());
    // And through transforms.json (which carries the bounds) back to the same array.
    let t = dir.path().join("t.json");
    cams.write_transforms(&t).unwrap();
    let back = Cameras::read_transforms(&t).unwrap();
    assert_eq!(back.to_poses_bounds_array().unwrap(), a);
}

#[test]
fn invalid_cameras_are_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("t.json");
    let mut c = cameras(3, 5, None, false);
    c.frames[1].c2w[0][0] *= 1.5; // not a rotation any more
    let text = serde_json::to_string(&c.to_transforms_value()).unwrap();
    std::fs::write(&p, text).unwrap();
    let e = Cameras::read_transforms(&p).unwrap_err().to_string();
    assert!(e.contains("frame 1") && e.contains("not a rotation"), "{e}");
    let mut v = cameras(3, 5, None, false).to_transforms_value();
    v["frames"][2]["transform_matrix"][1][3] = json!(null);
    std::fs::write(&p, v.to_string()).unwrap();
    assert!(Cameras::read_transforms(&p).is_err());
    let mut c = cameras(3, 5, None, false);
    c.frames[0].c2w[2][3] = f64::NAN;
    assert!(c.write_transforms(&p).unwrap_err().to_string().contains("non-finite"));
    // A reflection (det -1) is not a rotation either.
    let mut c = cameras(3, 5, None, false);
    for r in 0..3 {
        c.frames[0].c2w[r][0] = -c.frames[0].c2w[r][0];
    }
    assert!(c.validate(Path::new("x")).is_err());
}

#[test]
fn rescale_uniform_only() {
    let c = cameras(2, 1, None, false);
    let r = c.rescaled(96, 54).unwrap();
    assert_eq!((r.fx, r.cx, r.cy), (c.fx / 2.0, 48.0, 27.0));
    let r = c.rescaled(1920, 1080).unwrap();
    assert_eq!(r.fx, c.fx * 10.0);
    let e = c.rescaled(192, 192).unwrap_err();
    assert!(e.contains("192x108") && e.contains("192x192"), "{e}");
}

fn frames_meta(dir: &Path, n: usize, w: u32, h: u32) -> FramesIndex {
    let frames: Vec<_> = (0..n).map(|i| json!({"file": format!("frames/{i:06}.png"), "source_index": i, "timestamp": i as f64 / 30.0, "time": i as f64 / (n - 1) as f64})).collect();
    std::fs::write(dir.join("frames.json"), json!({"width": w, "height": h, "frames": frames}).to_string()).unwrap();
    FramesIndex::read(dir).unwrap()
}

#[test]
fn poses_file_is_matched_to_frames() {
    let dir = tempfile::tempdir().unwrap();
    let meta = frames_meta(dir.path(), 5, 96, 54);
    // Names match, in another order: matched by name; intrinsics rescaled 192x108 -> 96x54.
    let mut c = cameras(5, 2, None, false);
    c.frames.reverse();
    let p = dir.path().join("t.json");
    c.write_transforms(&p).unwrap();
    let (m, how, from) = match_cameras_to_frames(&p, &meta).unwrap();
    assert_eq!((how, from), ("name", Some([192, 108])));
    assert_eq!(m.fx, c.fx / 2.0);
    assert_eq!(m.frames[0].c2w, c.frames[4].c2w);
    assert_eq!(m.frames[0].file_path, "frames/000000.png");
    // Other names: by order, times from the frames.
    for (i, f) in c.frames.iter_mut().enumerate() {
        f.file_path = format!("images/IMG_{i}.jpg");
    }
    c.write_transforms(&p).unwrap();
    let (m, how, _) = match_cameras_to_frames(&p, &meta).unwrap();
    assert_eq!(how, "order");
    assert_eq!(m.frames[0].c2w, c.frames[0].c2w);
    assert_eq!(m.frames[4].time, 1.0);
    // A count mismatch names both counts.
    let c = cameras(7, 2, None, false);
    c.write_transforms(&p).unwrap();
    let e = match_cameras_to_frames(&p, &meta).unwrap_err().to_string();
    assert!(e.contains("7 cameras") && e.contains("5 frames"), "{e}");
    // A different shape is refused.
    let meta2 = frames_meta(dir.path(), 7, 100, 100);
    let e = match_cameras_to_frames(&p, &meta2).unwrap_err().to_string();
    assert!(e.contains("not the same shape"), "{e}");
}

#[test]
fn export_writes_both_formats() {
    let dir = tempfile::tempdir().unwrap();
    let art = dir.path().join("art");
    std::fs::create_dir_all(&art).unwrap();
    let c = cameras(4, 9, Some(0.02), true);
    c.write_transforms(&art.join("transforms.json")).unwrap();
    let out = dir.path().join("export");
    let files = export_poses(&art, &out).unwrap();
    assert_eq!(files.len(), 2);
    assert_eq!(Cameras::read_transforms(&out.join("transforms.json")).unwrap(), c);
    let pb = Cameras::read_poses_bounds(&out.join("poses_bounds.npy")).unwrap();
    assert_eq!(pb.bounds, c.bounds);
    for (a, b) in pb.frames.iter().zip(&c.frames) {
        assert_eq!(a.c2w, b.c2w);
    }
}

