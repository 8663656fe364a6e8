//! A tiny synthetic forward-facing dynamic scene for tests.
#![allow(dead_code)]

use d2rf_models::{Dataset, Frame, Mat4};

/// `frames` frames of W×H: a textured background plane at depth 4 and a square moving right at
/// depth 2; the camera slides along x. Disparity, zero-ish flows and motion masks included.
pub fn scene(frames: usize, w: usize, h: usize) -> Dataset {
    let f = w as f32 * 0.9;
    let mut out = Vec::new();
    for i in 0..frames {
        let t = if frames > 1 { i as f32 / (frames - 1) as f32 } else { 0.0 };
        let cam_x = 0.05 * i as f32;
        let c2w = [[1.0, 0.0, 0.0, cam_x], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]];
        let mut rgb = vec![0.0; w * h * 3];
        let mut disp = vec![0.0; w * h];
        let mut mask = vec![false; w * h];
        let sq_x0 = (w as f32 * (0.2 + 0.4 * t)) as usize;
        for y in 0..h {
            for x in 0..w {
                let j = y * w + x;
                let inside = x >= sq_x0 && x < sq_x0 + w / 4 && y >= h / 3 && y < h / 3 + h / 3;
                let (r, g, b, d) = if inside {
                    (0.9, 0.2, 0.1, 0.5)
                } else {
                    let u = ((x + (cam_x * f / 4.0) as usize) % 8) as f32 / 8.0;
                    (0.2 + 0.6 * u, 0.5, 0.8 - 0.5 * (y as f32 / h as f32), 0.25)
                };
                rgb[j * 3] = r;
                rgb[j * 3 + 1] = g;
                rgb[j * 3 + 2] = b;
                disp[j] = d;
                mask[j] = inside;
            }
        }
        let flow = vec![0.5f32; w * h * 2];
        out.push(Frame {
            rgb,
            c2w,
            time: t,
            disparity: Some(disp),
            flow_fwd: (i + 1 < frames).then(|| flow.clone()),
            flow_bwd: (i > 0).then(|| flow.clone()),
            flow_fwd_mask: None,
            flow_bwd_mask: None,
            motion_mask: Some(mask),
            near_far: Some([1.5, 6.0]),
        });
    }
    Dataset::new(w, h, f, f, w as f32 / 2.0, h as f32 / 2.0, 1.5, 6.0, out)
}

/// Rotation by `a` radians about y.
pub fn rot_y(a: f32) -> [[f32; 3]; 3] {
    [[a.cos(), 0.0, a.sin()], [0.0, 1.0, 0.0], [-a.sin(), 0.0, a.cos()]]
}

/// S·M with S = similarity (rotation r, translation t, scale s) applied to a camera-to-world.
pub fn similarity(m: &Mat4, r: [[f32; 3]; 3], t: [f32; 3], s: f32) -> Mat4 {
    let mut o = [[0.0; 4]; 4];
    for i in 0..3 {
        for j in 0..4 {
            let v: f32 = (0..3).map(|k| r[i][k] * m[k][j]).sum();
            o[i][j] = if j == 3 { s * v + t[i] } else { v };
        }
    }
    o[3][3] = 1.0;
    o
}

/// The final model's weights in `dir` (a training run directory), by name.
pub fn weights(dir: &std::path::Path) -> Vec<(String, Vec<f32>)> {
    let m = candle_core::safetensors::load(dir.join("model/model.safetensors"), &candle_core::Device::Cpu).unwrap();
    let mut v: Vec<_> = m.into_iter().map(|(k, t)| (k, t.flatten_all().unwrap().to_vec1::<f32>().unwrap())).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}
