//! The kernels' geometry: the thin lens's CoC, paired aperture samples, a lens held fixed.

use super::*;
use crate::camera::{camera_rays, mat4_tensor, Intrinsics};
use crate::params::ParamBuilder;
use candle_nn::VarMap;

/// Kernel rays of the thin lens meet the centre ray at the focus depth and are displaced by
/// c·u·(near/z − δ) pixels at depth z (y scaled by fy/fx): the CoC of eq. 4, from the ray geometry alone.
#[test]
fn thin_lens_rays_follow_the_coc() {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let cfg = KernelConfig { kind: KernelKind::ThinLens, ..KernelConfig::default() };
    let lens = ThinLensKernel::new(ParamBuilder::new(&vm, 0, &dev), &cfg, 3, 940).unwrap();
    let intr = Intrinsics { fx: 500.0, fy: 480.0, cx: 470.0, cy: 180.0 };
    let geom = KernelGeometry { width: 940, height: 360, intr, near: 0.8 };
    let (c, delta) = lens.lens(1).unwrap();
    assert!((c - 20.0).abs() < 1e-4 && (delta - 0.5).abs() < 1e-6, "init: c = 2·radius, δ = ½ ({c}, {delta})");
    let pix = Tensor::new(&[[300.5f32, 100.5]], &dev).unwrap();
    let u = Tensor::new(&[[[0.1f32, 0.7], [0.3, 0.2], [0.5, 0.9], [0.7, 0.4], [0.9, 1.0]]], &dev).unwrap();
    let kr = lens.forward(1, &pix, &geom, Some(&u)).unwrap();
    let kpix = pix.unsqueeze(1).unwrap().broadcast_add(&kr.offsets).unwrap().reshape((5, 2)).unwrap();
    let eye = mat4_tensor(&[[1., 0., 0., 0.], [0., 1., 0., 0.], [0., 0., 1., 0.], [0., 0., 0., 1.]], &dev).unwrap();
    let (o, d) = camera_rays(&kpix, Some(&kr.shift.reshape((5, 2)).unwrap()), intr, &eye).unwrap();
    let (o, d): (Vec<Vec<f32>>, Vec<Vec<f32>>) = (o.to_vec2().unwrap(), d.to_vec2().unwrap());
    let uv: Vec<Vec<f32>> = u.squeeze(0).unwrap().to_vec2().unwrap();
    for z in [0.8f32, 1.6, 3.0, 50.0] {
        for k in 0..5 {
            // The point at camera depth z (the camera looks down −z), projected back.
            let t = (-z - o[k][2]) / d[k][2];
            let p: Vec<f32> = (0..3).map(|i| o[k][i] + t * d[k][i]).collect();
            let (x, y) = (intr.cx + intr.fx * p[0] / z, intr.cy - intr.fy * p[1] / z);
            let theta = 2.0 * std::f32::consts::PI * (k as f32 - 1.0 + uv[k][0]) / 4.0;
            let rho = if k == 0 { 0.0 } else { (0.2 + 0.8 * uv[k][1]).sqrt() };
            let coc = c * (geom.near / z - delta);
            // Pixels that are not square see the aperture's disk as an ellipse (fy/fx).
            let (ex, ey) = (300.5 + coc * rho * theta.cos(), 100.5 + coc * intr.fy / intr.fx * rho * theta.sin());
            assert!((x - ex).abs() < 2e-3 && (y - ey).abs() < 2e-3, "z {z} point {k}: ({x}, {y}) vs ({ex}, {ey})");
        }
    }
    let w: Vec<Vec<f32>> = kr.weights.to_vec2().unwrap();
    assert!(w[0].iter().all(|&x| (x - 0.2).abs() < 1e-6));
}

/// The training-time kernel offsets (n pixels × 6 points × 2) of a thin lens with a paired
/// `aperture`, drawn from `seed`, and the CoC radius at the near bound (the disk they fill).
fn paired_offsets(aperture: ApertureSampling, n: usize, seed: u64) -> (Vec<Vec<Vec<f32>>>, f32) {
    use rand::SeedableRng;
    let dev = Device::Cpu;
    let cfg = KernelConfig { kind: KernelKind::ThinLens, points: 6, aperture, ..KernelConfig::default() };
    let kernel = BlurKernel::ThinLens(ThinLensKernel::new(ParamBuilder::new(&VarMap::new(), 0, &dev), &cfg, 2, 940).unwrap());
    assert!(kernel.paired());
    let geom = KernelGeometry { width: 940, height: 360, intr: Intrinsics { fx: 500.0, fy: 500.0, cx: 470.0, cy: 180.0 }, near: 0.8 };
    let BlurKernel::ThinLens(lens) = &kernel else { unreachable!() };
    let (c, delta) = lens.lens(0).unwrap();
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let noise = kernel.training_noise(&mut rng, n, &cfg, 940, &dev).unwrap().expect("random points");
    let kr = kernel.forward(0, &Tensor::zeros((n, 2), candle_core::DType::F32, &dev).unwrap(), &geom, Some(&noise)).unwrap();
    (kr.offsets.to_vec3().unwrap(), c * (geom.near - delta))
}

/// Paired aperture points: two sets of K/2 stratified points, each set on its own a uniform
/// sample of the whole disk (mean offset 0, mean squared radius ½ of the CoC²), none outside it.
#[test]
fn paired_aperture_points_sample_the_whole_disk_twice() {
    let n = 4000;
    let (off, coc) = paired_offsets(ApertureSampling::Paired, n, 3);
    for set in [0..3, 3..6] {
        let (mut mx, mut my, mut r2) = (0f64, 0f64, 0f64);
        for o in &off {
            for p in &o[set.clone()] {
                let d = ((p[0] / coc).powi(2) + (p[1] / coc).powi(2)) as f64;
                assert!(d <= 1.0 + 1e-5, "a point outside the disk: {d}");
                mx += p[0] as f64 / coc as f64;
                my += p[1] as f64 / coc as f64;
                r2 += d;
            }
        }
        let m = (n * 3) as f64;
        assert!((mx / m).abs() < 0.02 && (my / m).abs() < 0.02, "mean offset ({}, {})", mx / m, my / m);
        assert!((r2 / m - 0.5).abs() < 0.02, "mean squared radius {}", r2 / m);
    }
}

/// Paired with the centre: each set of K/2 is the centre ray (offset 0) and K/2 − 1 random
/// points in its annulus sectors (radius² between 2/K and 1 of the CoC²), the two sets
/// drawn independently.
#[test]
fn paired_centre_sets_hold_the_centre_and_annulus_points() {
    let (off, coc) = paired_offsets(ApertureSampling::PairedCentre, 500, 5);
    let r2 = |p: &[f32]| ((p[0] / coc).powi(2) + (p[1] / coc).powi(2)) as f64;
    for o in &off {
        assert!(r2(&o[0]) < 1e-10 && r2(&o[3]) < 1e-10, "the centre ray heads each set");
        for p in [&o[1], &o[2], &o[4], &o[5]] {
            assert!((1.0 / 3.0 - 1e-4..=1.0 + 1e-4).contains(&r2(p)), "an annulus point at radius² {}", r2(p));
        }
    }
    assert!(off.iter().any(|o| (o[1][0] - o[4][0]).abs() > 1e-3), "the two sets are drawn independently");
}

/// A given lens is used as given (c and every δ_t) and creates no variables; a focus list of
/// the wrong length is an error.
#[test]
fn a_fixed_lens_is_not_learned() {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let lens = FixedLens { coc_px: 8.5, focus: vec![0.8, 0.35] };
    let cfg = KernelConfig { kind: KernelKind::ThinLens, lens: Some(lens.clone()), ..KernelConfig::default() };
    let kernel = ThinLensKernel::new(ParamBuilder::new(&vm, 0, &dev), &cfg, 2, 192).unwrap();
    assert!(vm.all_vars().is_empty());
    for (t, want) in [0.8f32, 0.35].into_iter().enumerate() {
        let (c, delta) = kernel.lens(t).unwrap();
        assert!((c - 8.5).abs() < 1e-4 && (delta - want).abs() < 1e-5, "frame {t}: {c} {delta}");
    }
    assert!(ThinLensKernel::new(ParamBuilder::new(&VarMap::new(), 0, &dev), &cfg, 3, 192).is_err());
}
