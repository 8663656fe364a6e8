//! The plane field's total variation, frame volume and scales.

use super::*;
use crate::params::ParamBuilder;
use candle_core::{Device, Var};

/// Total variation of the planes: 0 for constant planes; a unit step along x in every plane
/// that has x (xy, xz) adds 1/(Rx − 1) per plane (one of Rx − 1 neighbour pairs differs by 1).
#[test]
fn plane_roughness_is_the_mean_squared_neighbour_difference() {
    let dev = Device::Cpu;
    let vm = candle_nn::VarMap::new();
    let cfg = PlaneConfig { channels: 2, hidden: 8, ..PlaneConfig::default() };
    let res = [5, 4, 3, 2];
    let field = PlaneField::new(ParamBuilder::new(&vm, 0, &dev), &cfg, res, false, 1).unwrap();
    let vars = vm.data().lock().unwrap().clone();
    let set = |step: bool| {
        for (name, var) in vars.iter().filter(|(n, _)| n.starts_with("plane_")) {
            let (ra, rb) = (res[name.as_bytes()[6] as usize - b'0' as usize], res[name.as_bytes()[7] as usize - b'0' as usize]);
            let x_axis = name == "plane_01" || name == "plane_02";
            let v: Vec<f32> = (0..ra * rb * 2).map(|i| if step && x_axis && i / (rb * 2) >= 2 { 2.0 } else { 1.0 }).collect();
            Var::set(var, &Tensor::from_vec(v, (ra * rb, 2), &dev).unwrap()).unwrap();
        }
    };
    set(false);
    let tv = |f: &PlaneField| f.roughness().unwrap().unwrap().to_scalar::<f32>().unwrap();
    assert!(tv(&field).abs() < 1e-9);
    set(true);
    assert!((tv(&field) - 2.0 / 4.0).abs() < 1e-6, "{}", tv(&field));
}

/// With `frame_volume` the time-varying field holds one x·y·t volume instead of the xy, xt and
/// yt planes (the static field keeps its planes), each time step's layer is its own picture,
/// and the volume's total variation runs along all three axes.
#[test]
fn a_frame_volume_gives_each_time_step_its_own_picture() {
    let dev = Device::Cpu;
    let cfg = PlaneConfig { channels: 2, hidden: 8, frame_volume: true, ..PlaneConfig::default() };
    let res = [8, 6, 4, 3];
    let vm = candle_nn::VarMap::new();
    let field = PlaneField::new(ParamBuilder::new(&vm, 0, &dev), &cfg, res, true, 1).unwrap();
    let shapes: std::collections::BTreeMap<String, Vec<usize>> = vm.data().lock().unwrap().iter().map(|(n, v)| (n.clone(), v.dims().to_vec())).collect();
    let grids: Vec<&str> = shapes.keys().filter(|n| n.starts_with("plane_") || n.starts_with("volume_")).map(|s| s.as_str()).collect();
    assert_eq!(grids, ["plane_02", "plane_12", "plane_23", "volume_013"]);
    assert_eq!(shapes["volume_013"], vec![8 * 6 * 3, 2]);
    let statics = candle_nn::VarMap::new();
    PlaneField::new(ParamBuilder::new(&statics, 0, &dev), &cfg, res, false, 1).unwrap();
    assert!(statics.data().lock().unwrap().contains_key("plane_01"), "the static field keeps its planes");

    // Layer 2 (t = 1) raised from 1 to 3: the field changes at t = 1, not at t = −1 (layer 0).
    let pts = Tensor::new(&[[0.1f32, -0.3, 0.5]], &dev).unwrap();
    let at = |t: f32| field.forward(&pts, &pts, Some(&Tensor::new(&[[t]], &dev).unwrap())).unwrap().rgb.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let volume = vm.data().lock().unwrap()["volume_013"].clone();
    let n = 8 * 6 * 3;
    let layer2 = |v: f32| Tensor::from_vec((0..n * 2).map(|i| if (i / 2) % 3 == 2 { v } else { 1.0 }).collect::<Vec<f32>>(), (n, 2), &dev).unwrap();
    volume.set(&layer2(1.0)).unwrap();
    let (flat0, flat2) = (at(-1.0), at(1.0));
    let tv = |f: &PlaneField| f.roughness().unwrap().unwrap().to_scalar::<f32>().unwrap();
    let tv_flat = tv(&field);
    volume.set(&layer2(3.0)).unwrap();
    let moved = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
    assert_eq!(moved(&flat0, &at(-1.0)), 0.0, "time step 0 does not see layer 2");
    assert!(moved(&flat2, &at(1.0)) > 1e-4, "time step 2 reads its own layer");
    // Along t, one of the two neighbour pairs now differs by 2 in every cell: +4/2.
    assert!((tv(&field) - tv_flat - 2.0).abs() < 1e-4, "{} {}", tv(&field), tv_flat);
}

/// A multiscale field holds one plane set per scale (x, y, z scaled, time kept; the first set
/// under the single-scale names) and decodes their concatenated features; bad scales are a
/// config error.
#[test]
fn multiscale_planes_have_a_plane_set_per_scale() {
    let dev = Device::Cpu;
    let vm = candle_nn::VarMap::new();
    let cfg = PlaneConfig { channels: 2, hidden: 8, scales: vec![1.0, 0.5], ..PlaneConfig::default() };
    let field = PlaneField::new(ParamBuilder::new(&vm, 0, &dev), &cfg, [8, 6, 4, 3], true, 1).unwrap();
    let shapes: std::collections::BTreeMap<String, Vec<usize>> = vm.data().lock().unwrap().iter().map(|(n, v)| (n.clone(), v.dims().to_vec())).collect();
    assert_eq!(shapes["plane_01"], vec![8 * 6, 2]);
    assert_eq!(shapes["plane_01_s1"], vec![4 * 3, 2]);
    assert_eq!(shapes["plane_23_s1"], vec![2 * 3, 2], "depth halved, time kept");
    assert_eq!(shapes.keys().filter(|n| n.starts_with("plane_")).count(), 12);
    assert_eq!(shapes["decode.weight"], vec![8, 4], "features of both scales");
    let pts = Tensor::new(&[[0.1f32, -0.3, 0.5], [0.9, 0.2, -0.7]], &dev).unwrap();
    let t = Tensor::new(&[[0.2f32], [-0.4]], &dev).unwrap();
    let out = field.forward(&pts, &pts, Some(&t)).unwrap();
    assert_eq!(out.rgb.dims(), &[2, 3]);
    for scales in [vec![], vec![1.0, 0.0]] {
        let cfg = PlaneConfig { scales, ..cfg.clone() };
        assert!(PlaneField::new(ParamBuilder::new(&candle_nn::VarMap::new(), 0, &dev), &cfg, [8, 6, 4, 3], true, 1).is_err());
    }
}
