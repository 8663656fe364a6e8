//! Scene normalisation and configuration plumbing.

mod common;

use d2rf_models::camera::SceneNormalization;
use d2rf_models::{scene_normalization, TrainConfig};

use common::{rot_y, similarity};

#[test]
fn normalisation_is_invariant_to_the_users_world_frame() {
    let data = common::scene(5, 16, 12);
    let n1 = scene_normalization(&data, 1.0);
    let mut moved = data.clone();
    let (r, t, s) = (rot_y(0.7), [3.0, -2.0, 10.0], 2.5);
    for f in &mut moved.frames {
        f.c2w = similarity(&f.c2w, r, t, s);
        f.near_far = f.near_far.map(|b| [b[0] * s, b[1] * s]);
    }
    moved.near *= s;
    moved.far *= s;
    let n2 = scene_normalization(&moved, 1.0);
    assert!((n1.scale / n2.scale - s as f64).abs() < 1e-4);
    for (a, b) in data.frames.iter().zip(&moved.frames) {
        let (pa, pb) = (n1.normalize_c2w(&a.c2w), n2.normalize_c2w(&b.c2w));
        for i in 0..4 {
            for j in 0..4 {
                assert!((pa[i][j] - pb[i][j]).abs() < 1e-4, "{pa:?} vs {pb:?}");
            }
        }
    }
    // LLFF scale: 1 / (percentile5(near) · 0.9); the average pose maps to the identity.
    assert!((n1.scale - 1.0 / (1.5 * 0.9)).abs() < 1e-6);
    let id = SceneNormalization { ..n1.clone() }.normalize_c2w(&{
        let a = n1.avg_c2w;
        let mut m = [[0.0f32; 4]; 4];
        for i in 0..4 {
            for j in 0..4 {
                m[i][j] = a[i][j] as f32;
            }
        }
        m
    });
    for (i, row) in id.iter().enumerate() {
        for (j, v) in row.iter().enumerate() {
            assert!((v - if i == j { 1.0 } else { 0.0 }).abs() < 1e-6);
        }
    }
    // NDC space is the training camera's, near plane 1.
    assert_eq!(n1.ndc.unwrap().near, 1.0);
}

#[test]
fn config_presets_round_trip_and_fields_override_by_name() {
    for name in ["smoke", "fast", "paper"] {
        let c = TrainConfig::preset(name).unwrap();
        c.validate().unwrap();
        let back: TrainConfig = serde_json::from_str(&serde_json::to_string(&c).unwrap()).unwrap();
        assert_eq!(back, c);
    }
    let paper = TrainConfig::preset("paper").unwrap();
    assert_eq!((paper.samples, paper.static_field.depth, paper.static_field.width, paper.static_field.pos_freqs, paper.static_field.dir_freqs), (128, 8, 256, 10, 4));
    assert_eq!((paper.kernel.points, paper.kernel.radius_px), (5, 10.0));
    // Partial JSON: missing fields take the defaults (the fast preset).
    let c: TrainConfig = serde_json::from_str(r#"{"iterations": 7, "ablation": "no-kernel-opt", "weights": {"depth": 0.5}}"#).unwrap();
    assert_eq!(c.iterations, 7);
    assert_eq!(c.ablation, d2rf_models::Ablation::NoKernelOpt);
    assert_eq!(c.weights.depth, 0.5);
    assert_eq!(c.weights.flow, 0.01);
    assert_eq!(c.samples, TrainConfig::preset("fast").unwrap().samples);
    assert!(TrainConfig::preset("huge").is_err());
}

/// `ndc_widening`: a camera path wider than the reference frustum widens the NDC space until
/// every training ray stays inside x, y ∈ [−1, 1] (up to the cap), and the grid grows with it;
/// one camera, or a cap of 1, leaves it the image's.
#[test]
fn the_ndc_space_widens_to_cover_every_training_ray() {
    use candle_core::{Device, Tensor};
    use d2rf_models::camera::{camera_rays, mat4_tensor, ndc_rays};
    let mut data = common::scene(5, 16, 12);
    let one = {
        let mut d = data.clone();
        d.frames.truncate(1);
        scene_normalization(&d, 2.0)
    };
    assert_eq!(one.ndc.unwrap().width, 16.0);
    assert_eq!(one.grid_size(16, 12), (16, 12));
    for (i, f) in data.frames.iter_mut().enumerate() {
        f.c2w[0][3] = 0.15 * i as f32; // a wide pan: 0.6 of sideways travel against a near bound of 1.5
    }
    assert_eq!(scene_normalization(&data, 1.0).ndc.unwrap().width, 16.0, "1: the reference frustum");
    let n = scene_normalization(&data, 2.0);
    let ndc = n.ndc.unwrap();
    assert!(ndc.width > 16.0 * 1.2 && ndc.width <= 16.0 * 2.0, "{ndc:?}");
    assert_eq!(n.grid_size(16, 12).0, ndc.width.round() as usize);
    assert!(ndc.width < 16.0 * 2.0 - 1e-3, "not capped: {ndc:?}");
    assert_eq!(scene_normalization(&data, 1.1).ndc.unwrap().width, 16.0 * 1.1, "capped");
    let dev = Device::Cpu;
    let (w, h) = (16usize, 12usize);
    let pix: Vec<f32> = (0..w).flat_map(|u| [(u, 0), (u, h - 1)]).chain((0..h).flat_map(|v| [(0, v), (w - 1, v)])).flat_map(|(u, v)| [u as f32 + 0.5, v as f32 + 0.5]).collect();
    let pix = Tensor::from_vec(pix.clone(), (pix.len() / 2, 2), &dev).unwrap();
    let mut worst = 0f32;
    for f in &data.frames {
        let c2w = mat4_tensor(&n.normalize_c2w(&f.c2w), &dev).unwrap();
        let (o, d) = camera_rays(&pix, None, data.intrinsics, &c2w).unwrap();
        let (o, d) = ndc_rays(&o, &d, &ndc).unwrap();
        for p in [o.clone(), (o + d).unwrap()] {
            let xy = p.narrow(1, 0, 2).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            worst = worst.max(xy);
        }
    }
    assert!(worst <= 1.0 + 1e-4 && worst > 0.99, "the training rays reach the NDC box's edge and stay inside: |x| {worst}");
}
