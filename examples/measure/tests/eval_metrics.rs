//! The metrics against known values and against scikit-image / numpy (the golden numbers come from
//! the Python snippet in `PY` below, run by the worker environment's interpreter on .npy files this
//! test writes).

use std::path::Path;
use std::process::Command;

use d2rf_measure::eval::{self, ate_sim3, depth_absrel_scale_shift, flow_epe, mask_iou, psnr, ssim, umeyama_sim3};
use d2rf_measure::synth::rng::Rng;
use glam::{DMat3, DQuat, DVec3};
use ndarray::{Array2, Array3};

fn random_image(rng: &mut Rng, h: usize, w: usize) -> Array3<f32> {
    Array3::from_shape_fn((h, w, 3), |_| rng.f32())
}

/// A smooth image plus noise, so SSIM is neither ~0 nor ~1.
fn noisy_copy(rng: &mut Rng, a: &Array3<f32>, sigma: f32) -> Array3<f32> {
    a.mapv(|v| (v + sigma * (rng.f32() - 0.5) * 2.0).clamp(0.0, 1.0))
}

fn smooth_image(rng: &mut Rng, h: usize, w: usize) -> Array3<f32> {
    let (p, q, r) = (rng.range(0.1, 0.5), rng.range(0.1, 0.5), rng.range(0.0, 6.0));
    Array3::from_shape_fn((h, w, 3), |(y, x, c)| {
        0.5 + 0.4 * ((x as f32 * p + c as f32) .sin() * (y as f32 * q + r).cos())
    })
}

#[test]
fn known_values() {
    let mut rng = Rng::new(1);
    let a = Array3::from_shape_fn((16, 12, 3), |_| 0.9 * rng.f32());
    assert_eq!(psnr(a.view(), a.view(), None).unwrap(), f64::INFINITY);
    assert!((ssim(a.view(), a.view(), None).unwrap() - 1.0).abs() < 1e-12);
    // a constant error of 0.1: MSE 0.01, PSNR 20 dB
    let b = a.mapv(|v| v + 0.1);
    assert!((psnr(a.view(), b.view(), None).unwrap() - 20.0).abs() < 1e-4);
    // ±0.05 noise: MSE 0.0025, PSNR 10·log10(400) = 26.0206 dB
    let mut k = 0;
    let c = a.mapv(|v| {
        k += 1;
        v + if k % 2 == 0 { 0.05 } else { -0.05 }
    });
    assert!((psnr(a.view(), c.view(), None).unwrap() - 26.020_599_9).abs() < 1e-4);
    // masked: the error only outside the mask → infinite inside, finite overall
    let mut d = a.clone();
    let mut mask = Array2::from_elem((16, 12), false);
    for y in 0..8 {
        for x in 0..12 {
            mask[[y, x]] = true;
            d[[y + 8, x, 0]] += 0.3;
        }
    }
    assert_eq!(psnr(a.view(), d.view(), Some(mask.view())).unwrap(), f64::INFINITY);
    assert!((ssim(a.view(), d.view(), Some(mask.view())).unwrap()) < 1.0); // the 7×7 window reaches the error
    assert!(psnr(a.view(), d.view(), None).unwrap().is_finite());
    // errors, not panics
    assert!(psnr(a.view(), Array3::zeros((2, 2, 3)).view(), None).is_err());
    assert!(ssim(Array3::zeros((5, 5, 3)).view(), Array3::zeros((5, 5, 3)).view(), None).is_err());
    assert!(psnr(a.view(), a.view(), Some(Array2::from_elem((16, 12), false).view())).is_err());
}

#[test]
fn geometry_metrics_known_values() {
    // flow: an error of (3, 4) everywhere is an EPE of 5; masked to the changed half only
    let gt = Array3::from_shape_fn((6, 8, 2), |(y, x, c)| (y * 8 + x + c) as f32 * 0.1);
    let mut pred = gt.clone();
    let mut mask = Array2::from_elem((6, 8), false);
    for y in 0..3 {
        for x in 0..8 {
            pred[[y, x, 0]] += 3.0;
            pred[[y, x, 1]] += 4.0;
            mask[[y, x]] = true;
        }
    }
    assert!((flow_epe(pred.view(), gt.view(), None).unwrap() - 2.5).abs() < 1e-5);
    assert!((flow_epe(pred.view(), gt.view(), Some(mask.view())).unwrap() - 5.0).abs() < 1e-5);
    // IoU: 3 rows vs 4 rows → 3/4; empty vs empty → 1
    let mut m2 = mask.clone();
    m2.row_mut(3).fill(true);
    assert!((mask_iou(mask.view(), m2.view()).unwrap() - 0.75).abs() < 1e-12);
    let empty = Array2::from_elem((6, 8), false);
    assert_eq!(mask_iou(empty.view(), empty.view()).unwrap(), 1.0);
    // depth: any affine map of the truth is perfect after scale-shift alignment
    let g = Array2::from_shape_fn((5, 7), |(y, x)| 1.0 + (y * 7 + x) as f32 * 0.25);
    let p = g.mapv(|v| 0.5 * v - 3.0);
    assert!(depth_absrel_scale_shift(p.view(), g.view(), None).unwrap() < 1e-6);
    // a constant prediction aligns to the mean: AbsRel = mean |ḡ − g| / g
    let c = Array2::from_elem((5, 7), 2.0f32);
    let mean_g = g.iter().map(|&v| v as f64).sum::<f64>() / 35.0;
    let want = g.iter().map(|&v| (mean_g - v as f64).abs() / v as f64).sum::<f64>() / 35.0;
    assert!((depth_absrel_scale_shift(c.view(), g.view(), None).unwrap() - want).abs() < 1e-9);
    // only valid pixels count: break the prediction outside the valid region
    let mut p2 = p.clone();
    let mut valid = Array2::from_elem((5, 7), true);
    p2[[0, 0]] = 100.0;
    valid[[0, 0]] = false;
    assert!(depth_absrel_scale_shift(p2.view(), g.view(), Some(valid.view())).unwrap() < 1e-6);
}

fn random_rotation(rng: &mut Rng) -> DMat3 {
    let q = DQuat::from_xyzw(
        rng.range(-1.0, 1.0) as f64,
        rng.range(-1.0, 1.0) as f64,
        rng.range(-1.0, 1.0) as f64,
        rng.range(-1.0, 1.0) as f64,
    )
    .normalize();
    DMat3::from_quat(q)
}

#[test]
fn ate_recovers_similarity_transforms() {
    let mut rng = Rng::new(2);
    for straight in [false, true] {
        let gt: Vec<DVec3> = (0..20)
            .map(|i| {
                let t = i as f64 * 0.1;
                if straight {
                    DVec3::new(t, 0.2 * t, -0.1 * t) // a pan: collinear positions
                } else {
                    DVec3::new(t.sin(), 0.3 * t, (2.0 * t).cos())
                }
            })
            .collect();
        let (r, s, t) = (random_rotation(&mut rng), 2.7, DVec3::new(0.3, -1.0, 4.0));
        // est = (R, s, t)⁻¹ applied to gt
        let est: Vec<DVec3> = gt.iter().map(|g| r.transpose() * ((*g - t) / s)).collect();
        let (ate, frac) = ate_sim3(&est, &gt).unwrap();
        assert!(ate < 1e-9 && frac < 1e-9, "straight={straight}: ATE {ate}");
        let sim = umeyama_sim3(&est, &gt).unwrap();
        assert!((sim.scale - s).abs() < 1e-9);
        if !straight {
            assert!((sim.rotation - r).abs().to_cols_array().iter().all(|v| *v < 1e-9));
        }
    }
    // errors
    assert!(ate_sim3(&[DVec3::ZERO], &[DVec3::ZERO]).is_err());
    assert!(ate_sim3(&[DVec3::ZERO, DVec3::X], &[DVec3::ZERO]).is_err());
}

const PY: &str = r#"
import json, sys, numpy as np
from skimage.metrics import peak_signal_noise_ratio, structural_similarity
d = sys.argv[1]
out = []
for k in range(int(sys.argv[2])):
    a = np.load(f"{d}/a{k}.npy"); b = np.load(f"{d}/b{k}.npy"); m = np.load(f"{d}/m{k}.npy")
    s, S = structural_similarity(a, b, channel_axis=2, data_range=1, full=True)
    out.append({
        "psnr": peak_signal_noise_ratio(a, b, data_range=1),
        "psnr_masked": 10 * np.log10(1.0 / np.mean((a[m] - b[m]) ** 2)),
        "ssim": s,
        "ssim_masked": S[m].mean(),
    })
# Umeyama (1991) with numpy's SVD
e = np.load(f"{d}/est.npy"); g = np.load(f"{d}/gt.npy")
me, mg = e.mean(0), g.mean(0)
ec, gc = e - me, g - mg
U, D, Vt = np.linalg.svd(gc.T @ ec / len(e))
S = np.eye(3)
if np.linalg.det(U) * np.linalg.det(Vt) < 0: S[2, 2] = -1
R = U @ S @ Vt
s = np.trace(np.diag(D) @ S) / (ec ** 2).sum(1).mean()
t = mg - s * R @ me
res = g - (s * (R @ e.T).T + t)
ate = np.sqrt((res ** 2).sum(1).mean())
print(json.dumps({"images": out, "ate": ate, "scale": s}))
"#;

#[test]
fn agrees_with_scikit_image_and_numpy() {
    // The worker environment's interpreter ($D2RF_PYTHON, or the managed one, created on first need).
    let python = d2rf_stages::open_python(true).expect("the worker environment").layout().python().to_path_buf();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let mut rng = Rng::new(3);
    let mut cases = Vec::new();
    for k in 0..4 {
        let (h, w) = [(9, 11), (20, 17), (32, 32), (7, 40)][k];
        let a = if k % 2 == 0 { random_image(&mut rng, h, w) } else { smooth_image(&mut rng, h, w) };
        let b = noisy_copy(&mut rng, &a, [0.3, 0.05, 0.1, 0.2][k]);
        let m = Array2::from_shape_fn((h, w), |(y, x)| (x + 2 * y) % 5 < 2);
        ndarray_npy::write_npy(d.join(format!("a{k}.npy")), &a.mapv(|v| v as f64)).unwrap();
        ndarray_npy::write_npy(d.join(format!("b{k}.npy")), &b.mapv(|v| v as f64)).unwrap();
        ndarray_npy::write_npy(d.join(format!("m{k}.npy")), &m).unwrap();
        cases.push((a, b, m));
    }
    // a noisy trajectory for Umeyama
    let gt: Vec<DVec3> = (0..30).map(|i| DVec3::new((i as f64 * 0.2).sin(), i as f64 * 0.05, (i as f64 * 0.3).cos())).collect();
    let r = random_rotation(&mut rng);
    let est: Vec<DVec3> = gt
        .iter()
        .map(|g| 0.4 * (r * *g) + DVec3::new(1.0, 2.0, 3.0) + 0.02 * DVec3::new(rng.f32() as f64, rng.f32() as f64, rng.f32() as f64))
        .collect();
    let to_arr = |v: &[DVec3]| Array2::from_shape_fn((v.len(), 3), |(i, j)| v[i].to_array()[j]);
    ndarray_npy::write_npy(d.join("est.npy"), &to_arr(&est)).unwrap();
    ndarray_npy::write_npy(d.join("gt.npy"), &to_arr(&gt)).unwrap();

    let out = Command::new(&python).arg("-c").arg(PY).arg(d).arg(cases.len().to_string()).output().unwrap();
    assert!(out.status.success(), "python failed: {}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let close = |name: &str, ours: f64, theirs: &serde_json::Value| {
        let theirs = theirs.as_f64().unwrap();
        println!("{name}: ours {ours:.8}, reference {theirs:.8}");
        assert!((ours - theirs).abs() < 1e-4, "{name}: ours {ours}, reference {theirs}");
    };
    for (k, (a, b, m)) in cases.iter().enumerate() {
        let r = &v["images"][k];
        close(&format!("psnr[{k}]"), psnr(a.view(), b.view(), None).unwrap(), &r["psnr"]);
        close(&format!("psnr_masked[{k}]"), psnr(a.view(), b.view(), Some(m.view())).unwrap(), &r["psnr_masked"]);
        close(&format!("ssim[{k}]"), ssim(a.view(), b.view(), None).unwrap(), &r["ssim"]);
        close(&format!("ssim_masked[{k}]"), ssim(a.view(), b.view(), Some(m.view())).unwrap(), &r["ssim_masked"]);
    }
    let (ate, _) = ate_sim3(&est, &gt).unwrap();
    close("ate", ate, &v["ate"]);
    close("scale", umeyama_sim3(&est, &gt).unwrap().scale, &v["scale"]);
}

fn write_png(p: &Path, img: &Array3<f32>) {
    let (h, w, _) = img.dim();
    let bytes: Vec<u8> = img.iter().map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8).collect();
    image::save_buffer(p, &bytes, w as u32, h as u32, image::ExtendedColorType::Rgb8).unwrap();
}

#[test]
fn evaluate_renders_matches_by_name() {
    let root = tempfile::tempdir().unwrap();
    let (r, g, m) = (root.path().join("renders"), root.path().join("gt"), root.path().join("masks"));
    for d in [&r, &g, &m] {
        std::fs::create_dir(d).unwrap();
    }
    let mut rng = Rng::new(4);
    for k in 0..3 {
        let a = random_image(&mut rng, 12, 16);
        write_png(&g.join(format!("{k:06}.png")), &a);
        // frame 0 rendered perfectly, the others with noise
        let b = if k == 0 { a.clone() } else { noisy_copy(&mut rng, &a, 0.1) };
        if k < 2 {
            write_png(&r.join(format!("{k:06}.png")), &b);
        }
        let mask = Array2::from_shape_fn((12, 16), |(y, _)| if k == 1 && y < 6 { 255u8 } else { 0 });
        image::save_buffer(m.join(format!("{k:06}.png")), mask.as_slice().unwrap(), 16, 12, image::ExtendedColorType::L8).unwrap();
    }
    let rep = eval::evaluate_renders(&r, &g, Some(&m)).unwrap();
    assert_eq!(rep.frames.len(), 2);
    assert_eq!(rep.missing_renders, vec!["000002".to_string()]);
    assert_eq!(rep.frames[0].psnr, f64::INFINITY);
    assert!((rep.frames[0].ssim - 1.0).abs() < 1e-12);
    assert!(rep.frames[1].psnr.is_finite() && rep.frames[1].psnr > 15.0);
    assert!(rep.frames[0].psnr_dynamic.is_none() && rep.frames[1].psnr_dynamic.is_some());
    assert_eq!(rep.mean.dynamic_frames, 1);
    assert!(rep.lpips.is_none() && rep.notes.iter().any(|n| n.contains("LPIPS")));
    let json = serde_json::to_value(&rep).unwrap();
    assert_eq!(json["lpips"], serde_json::Value::Null);
    assert_eq!(json["frames"][0]["psnr"], "inf");
    let back: eval::EvalReport = serde_json::from_value(json).unwrap();
    assert_eq!(back.frames[0].psnr, f64::INFINITY);
    let table = rep.to_table();
    assert!(table.contains("000001") && table.contains("mean (2)") && table.contains("inf"), "{table}");
    // a render without ground truth is an error naming it
    write_png(&r.join("extra.png"), &random_image(&mut rng, 12, 16));
    let err = eval::evaluate_renders(&r, &g, None).unwrap_err().to_string();
    assert!(err.contains("extra"), "{err}");
    assert!(eval::evaluate_renders(&root.path().join("nope"), &g, None).is_err());
}
