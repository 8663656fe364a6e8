//! Numerical stability and identities of the renderers (method-notes §4, DESIGN "Numerics").

use candle_core::{DType, Device, Tensor, Var};
use d2rf_models::camera::{ndc_rays, ndc_to_world, NdcSpace};
use d2rf_models::render::{
    alpha_from_density, kernel_weighted_renders, layered_dof, layered_dof_blended, volume_render, volume_render_blended,
};

const DEV: Device = Device::Cpu;

fn t(v: &[f32], shape: &[usize]) -> Tensor {
    Tensor::from_vec(v.to_vec(), shape, &DEV).unwrap()
}

fn vals(x: &Tensor) -> Vec<f32> {
    x.flatten_all().unwrap().to_dtype(DType::F32).unwrap().to_vec1().unwrap()
}

fn all_finite(x: &Tensor) -> bool {
    vals(x).iter().all(|v| v.is_finite())
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    vals(a).iter().zip(vals(b)).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

/// Every renderer, forward and backward, for σ ∈ {0, 1e−30, 1e30} and δ up to 1e10.
#[test]
fn renderers_and_gradients_finite_for_extreme_density_and_intervals() {
    let (r, k, s) = (3, 5, 4);
    for &sigma in &[0.0f32, 1e-30, 1e30] {
        for &delta in &[1e-6f32, 1.0, 1e10] {
            let sig = Var::from_tensor(&Tensor::full(sigma, (r * k, s), &DEV).unwrap()).unwrap();
            let sig_st = Var::from_tensor(&Tensor::full(sigma, (r * k, s), &DEV).unwrap()).unwrap();
            let rgb = Var::from_tensor(&Tensor::full(0.5f32, (r * k, s, 3), &DEV).unwrap()).unwrap();
            let blend = Var::from_tensor(&Tensor::full(0.3f32, (r * k, s), &DEV).unwrap()).unwrap();
            let logits = Var::from_tensor(&Tensor::zeros((r, k), DType::F32, &DEV).unwrap()).unwrap();
            let dists = Tensor::full(delta, (r * k, s), &DEV).unwrap();
            let a = alpha_from_density(sig.as_tensor(), &dists).unwrap();
            let a_st = alpha_from_density(sig_st.as_tensor(), &dists).unwrap();
            let kw = candle_nn::ops::softmax(logits.as_tensor(), 1).unwrap();
            let per = |x: &Tensor| {
                let mut d = vec![r, k];
                d.extend_from_slice(&x.dims()[1..]);
                x.reshape(d).unwrap()
            };
            let outs = [
                volume_render(&a, rgb.as_tensor()).unwrap().rgb,
                volume_render_blended(&a, rgb.as_tensor(), &a_st, rgb.as_tensor(), blend.as_tensor()).unwrap().rgb,
                layered_dof(&per(&a), &per(rgb.as_tensor()), &kw).unwrap().rgb,
                layered_dof_blended(&per(&a), &per(rgb.as_tensor()), &per(&a_st), &per(rgb.as_tensor()), &per(blend.as_tensor()), &kw).unwrap().rgb,
                kernel_weighted_renders(&per(&a), &per(rgb.as_tensor()), &kw).unwrap(),
            ];
            for (i, o) in outs.iter().enumerate() {
                assert!(all_finite(o), "renderer {i} σ={sigma} δ={delta}: {:?}", vals(o));
                let v = vals(o);
                // NSFF's plain blended render is not normalised and its weights can sum above 1
                // (T uses (1−α_dy b)(1−α_st(1−b)), the weights α_dy b + α_st(1−b)): bounded by 2.
                let hi = if i == 1 { 1.0 } else { 0.5 + 1e-5 };
                assert!(v.iter().all(|&x| (-1e-6..=hi).contains(&x)), "renderer {i} out of range: {v:?}");
                let grads = o.sum_all().unwrap().backward().unwrap();
                for (name, var) in [("sigma", &sig), ("sigma_st", &sig_st), ("rgb", &rgb), ("blend", &blend), ("kw", &logits)] {
                    if let Some(g) = grads.get(var.as_tensor()) {
                        assert!(all_finite(g), "renderer {i} σ={sigma} δ={delta}: grad {name} not finite");
                    }
                }
            }
            // Opaque first sample: every renderer returns its colour; transparent: plain gives 0,
            // the normalised layered renderer gives 0 instead of 0/0.
            let plain = vals(&outs[0]);
            if sigma == 1e30 {
                assert!(plain.iter().all(|&x| (x - 0.5).abs() < 1e-6), "{plain:?}");
                assert!(vals(&outs[2]).iter().all(|&x| (x - 0.5).abs() < 1e-6));
            }
            if sigma == 0.0 {
                assert!(plain.iter().all(|&x| x == 0.0));
                assert!(vals(&outs[2]).iter().all(|&x| x == 0.0));
            }
        }
    }
}

#[test]
fn all_transparent_rays_render_black_with_finite_gradients() {
    let (r, k, s) = (2, 5, 6);
    let alpha = Var::from_tensor(&Tensor::zeros((r, k, s), DType::F32, &DEV).unwrap()).unwrap();
    let rgb = Var::from_tensor(&Tensor::full(0.7f32, (r, k, s, 3), &DEV).unwrap()).unwrap();
    let kw = Tensor::full(0.2f32, (r, k), &DEV).unwrap();
    let out = layered_dof(alpha.as_tensor(), rgb.as_tensor(), &kw).unwrap();
    assert_eq!(vals(&out.rgb), vec![0.0; r * 3]);
    assert_eq!(vals(&out.acc), vec![0.0; r]);
    let g = out.rgb.sum_all().unwrap().backward().unwrap();
    let ga = g.get(alpha.as_tensor()).unwrap();
    assert!(all_finite(ga));
    // d out / d alpha at α = 0 is (c − out)·w / eps-ish: large but finite and positive.
    assert!(vals(ga).iter().all(|&x| x.is_finite() && x >= 0.0));
}

#[test]
fn kernel_weights_near_one_hot_select_one_ray() {
    let (r, k, s) = (2, 5, 8);
    let mut sig = Vec::new();
    for i in 0..r * k * s {
        sig.push(((i * 37) % 11) as f32 * 0.3);
    }
    let alpha = alpha_from_density(&t(&sig, &[r, k, s]), &Tensor::full(0.5f32, (r, k, s), &DEV).unwrap()).unwrap();
    let col: Vec<f32> = (0..r * k * s * 3).map(|i| ((i * 13) % 17) as f32 / 17.0).collect();
    let rgb = t(&col, &[r, k, s, 3]);
    let mut logit = vec![0.0f32; r * k];
    for p in 0..r {
        logit[p * k + 2] = 60.0; // softmax → 1 − 4e−26 on point 2
    }
    let logits = Var::from_tensor(&t(&logit, &[r, k])).unwrap();
    let kw = candle_nn::ops::softmax(logits.as_tensor(), 1).unwrap();
    let out = layered_dof(&alpha, &rgb, &kw).unwrap();
    let ray2 = volume_render(&alpha.narrow(1, 2, 1).unwrap().squeeze(1).unwrap(), &rgb.narrow(1, 2, 1).unwrap().squeeze(1).unwrap()).unwrap();
    let expect = ray2.rgb.broadcast_div(&ray2.acc.affine(1.0, 1e-8).unwrap()).unwrap();
    assert!(max_abs_diff(&out.rgb, &expect) < 1e-5);
    let g = out.rgb.sum_all().unwrap().backward().unwrap();
    assert!(all_finite(g.get(logits.as_tensor()).unwrap()));
}

#[test]
fn ndc_extremes_stay_finite() {
    let ndc = NdcSpace { width: 192.0, height: 108.0, fx: 170.0, fy: 170.0, near: 1.0 };
    // Rays: forward, grazing (d_z = 0), backward (d_z > 0), origin far behind, huge lateral.
    let o = t(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1e6, 1e5, -1e5, 0.0], &[5, 3]);
    let d = t(&[0.0, 0.0, -1.0, 1.0, 0.0, 0.0, 0.0, 0.3, 1.0, 0.01, 0.0, -1.0, 1e3, 1e3, -1e-8], &[5, 3]);
    let dv = Var::from_tensor(&d).unwrap();
    let (on, dn) = ndc_rays(&o, dv.as_tensor(), &ndc).unwrap();
    assert!(all_finite(&on) && all_finite(&dn), "{:?} {:?}", vals(&on), vals(&dn));
    // The forward ray through the principal axis: origin (0, 0, −1), direction (0, 0, 2).
    assert_eq!(&vals(&on)[..3], &[0.0, 0.0, -1.0]);
    assert_eq!(&vals(&dn)[..3], &[0.0, 0.0, 2.0]);
    let g = (on.sum_all().unwrap() + dn.sum_all().unwrap()).unwrap().backward().unwrap();
    assert!(all_finite(g.get(dv.as_tensor()).unwrap()));
    // NDC → world at the far plane (z_ndc = 1) and beyond stays finite.
    let p = t(&[0.0, 0.0, 1.0, 0.5, -0.5, 0.999999, 0.0, 0.0, -1.0], &[3, 3]);
    let w = ndc_to_world(&p, &ndc).unwrap();
    assert!(all_finite(&w));
    // z_ndc = −1 is the near plane z = −1.
    assert!((vals(&w)[8] + 1.0).abs() < 1e-5);
}

/// Central finite differences in f64 against candle's gradients.
fn fd_check(name: &str, inputs: &[Var], f: &dyn Fn(&[Tensor]) -> Tensor) {
    let xs: Vec<Tensor> = inputs.iter().map(|v| v.as_tensor().clone()).collect();
    let y = f(&xs);
    let grads = y.backward().unwrap();
    let h = 1e-6;
    for (vi, var) in inputs.iter().enumerate() {
        let analytic: Vec<f64> = grads.get(var.as_tensor()).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let base: Vec<f64> = var.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        let shape = var.as_tensor().shape().clone();
        for i in 0..base.len() {
            let eval = |delta: f64| {
                let mut v = base.clone();
                v[i] += delta;
                let mut args = xs.clone();
                args[vi] = Tensor::from_vec(v, shape.clone(), &DEV).unwrap();
                f(&args).to_scalar::<f64>().unwrap()
            };
            let num = (eval(h) - eval(-h)) / (2.0 * h);
            let err = (num - analytic[i]).abs();
            assert!(err < 1e-6 + 1e-5 * num.abs(), "{name}: input {vi}[{i}] numeric {num} analytic {}", analytic[i]);
        }
    }
}

fn var64(v: Vec<f64>, shape: &[usize]) -> Var {
    Var::from_tensor(&Tensor::from_vec(v, shape, &DEV).unwrap()).unwrap()
}

#[test]
fn finite_difference_gradients_of_renderers() {
    let (r, k, s) = (2, 3, 4);
    let n = r * k * s;
    let sigma = var64((0..n).map(|i| 0.2 + ((i * 7) % 5) as f64 * 0.4).collect(), &[r, k, s]);
    let sigma_st = var64((0..n).map(|i| 0.1 + ((i * 3) % 7) as f64 * 0.3).collect(), &[r, k, s]);
    let rgb = var64((0..n * 3).map(|i| ((i * 11) % 13) as f64 / 13.0).collect(), &[r, k, s, 3]);
    let rgb_st = var64((0..n * 3).map(|i| ((i * 5) % 9) as f64 / 9.0).collect(), &[r, k, s, 3]);
    let blend = var64((0..n).map(|i| 0.1 + ((i * 5) % 8) as f64 / 10.0).collect(), &[r, k, s]);
    let logits = var64((0..r * k).map(|i| ((i * 3) % 4) as f64 * 0.5 - 0.7).collect(), &[r, k]);
    let dists = Tensor::from_vec((0..n).map(|i| 0.3 + (i % s) as f64 * 0.1).collect::<Vec<f64>>(), (r, k, s), &DEV).unwrap();
    let coef = Tensor::from_vec(vec![0.3f64, -1.1, 0.7, 0.5, 0.9, -0.4], (r, 3), &DEV).unwrap();
    let objective = |x: &Tensor| x.mul(&coef).unwrap().sum_all().unwrap();
    let d2 = dists.reshape((r * k, s)).unwrap();

    fd_check("volume_render", &[sigma.clone(), rgb.clone()], &|x| {
        let a = alpha_from_density(&x[0].reshape((r * k, s)).unwrap(), &d2).unwrap();
        let out = volume_render(&a, &x[1].reshape((r * k, s, 3)).unwrap()).unwrap().rgb;
        out.reshape((r, k, 3)).unwrap().sum(1).unwrap().mul(&coef).unwrap().sum_all().unwrap()
    });
    fd_check("volume_render_blended", &[sigma.clone(), rgb.clone(), sigma_st.clone(), rgb_st.clone(), blend.clone()], &|x| {
        let a = alpha_from_density(&x[0].reshape((r * k, s)).unwrap(), &d2).unwrap();
        let a2 = alpha_from_density(&x[2].reshape((r * k, s)).unwrap(), &d2).unwrap();
        let out = volume_render_blended(&a, &x[1].reshape((r * k, s, 3)).unwrap(), &a2, &x[3].reshape((r * k, s, 3)).unwrap(), &x[4].reshape((r * k, s)).unwrap())
            .unwrap()
            .rgb;
        out.reshape((r, k, 3)).unwrap().sum(1).unwrap().mul(&coef).unwrap().sum_all().unwrap()
    });
    fd_check("layered_dof", &[sigma.clone(), rgb.clone(), logits.clone()], &|x| {
        let a = alpha_from_density(&x[0], &dists).unwrap();
        let kw = candle_nn::ops::softmax(&x[2], 1).unwrap();
        objective(&layered_dof(&a, &x[1], &kw).unwrap().rgb)
    });
    fd_check("layered_dof_blended", &[sigma.clone(), rgb.clone(), sigma_st.clone(), rgb_st.clone(), blend.clone(), logits.clone()], &|x| {
        let a = alpha_from_density(&x[0], &dists).unwrap();
        let a2 = alpha_from_density(&x[2], &dists).unwrap();
        let kw = candle_nn::ops::softmax(&x[5], 1).unwrap();
        objective(&layered_dof_blended(&a, &x[1], &a2, &x[3], &x[4], &kw).unwrap().rgb)
    });
    fd_check("kernel_weighted_renders", &[sigma, rgb, logits], &|x| {
        let a = alpha_from_density(&x[0], &dists).unwrap();
        let kw = candle_nn::ops::softmax(&x[2], 1).unwrap();
        objective(&kernel_weighted_renders(&a, &x[1], &kw).unwrap())
    });
}

fn sample_inputs(r: usize, s: usize, seed: usize) -> (Tensor, Tensor) {
    let sig: Vec<f32> = (0..r * s).map(|i| ((i * 7 + seed) % 9) as f32 * 0.35).collect();
    let mut d = vec![0.25f32; r * s];
    for p in 0..r {
        d[p * s + s - 1] = 1e10;
    }
    let alpha = alpha_from_density(&t(&sig, &[r, s]), &t(&d, &[r, s])).unwrap();
    let rgb = t(&(0..r * s * 3).map(|i| ((i * 11 + seed) % 17) as f32 / 17.0).collect::<Vec<_>>(), &[r, s, 3]);
    (alpha, rgb)
}

fn repeat_k(x: &Tensor, k: usize) -> Tensor {
    let mut d = x.dims().to_vec();
    d.insert(1, k);
    x.unsqueeze(1).unwrap().broadcast_as(d).unwrap().contiguous().unwrap()
}

#[test]
fn layered_with_identical_kernel_points_equals_plain_volume_rendering() {
    let (r, k, s) = (4, 5, 16);
    let (alpha, rgb) = sample_inputs(r, s, 1);
    let kw = candle_nn::ops::softmax(&t(&(0..r * k).map(|i| (i % 3) as f32).collect::<Vec<_>>(), &[r, k]), 1).unwrap();
    let layered = layered_dof(&repeat_k(&alpha, k), &repeat_k(&rgb, k), &kw).unwrap();
    let plain = volume_render(&alpha, &rgb).unwrap();
    // The last interval is 1e10, so rays are opaque and the normalisation is by 1.
    assert!(vals(&plain.acc).iter().all(|&a| (a - 1.0).abs() < 1e-5));
    assert!(max_abs_diff(&layered.rgb, &plain.rgb) < 1e-5, "{:?} vs {:?}", vals(&layered.rgb), vals(&plain.rgb));
    assert!(max_abs_diff(&layered.weights, &plain.weights) < 1e-6);
    // Blended likewise.
    let (a_st, c_st) = sample_inputs(r, s, 5);
    let b = t(&(0..r * s).map(|i| ((i * 3) % 10) as f32 / 10.0).collect::<Vec<_>>(), &[r, s]);
    let lb = layered_dof_blended(&repeat_k(&alpha, k), &repeat_k(&rgb, k), &repeat_k(&a_st, k), &repeat_k(&c_st, k), &repeat_k(&b, k), &kw).unwrap();
    let pb = volume_render_blended(&alpha, &rgb, &a_st, &c_st, &b).unwrap();
    let acc = (pb.w_dy.sum_keepdim(1).unwrap() + pb.w_st.sum_keepdim(1).unwrap()).unwrap();
    let expect = pb.rgb.broadcast_div(&acc.affine(1.0, 1e-8).unwrap()).unwrap();
    assert!(max_abs_diff(&lb.rgb, &expect) < 1e-5);
}

#[test]
fn layered_with_one_layer_equals_kernel_weighted_colour() {
    let (r, k) = (3, 5);
    let alpha_v: Vec<f32> = (0..r * k).map(|i| 0.2 + ((i * 3) % 7) as f32 / 10.0).collect();
    let rgb_v: Vec<f32> = (0..r * k * 3).map(|i| ((i * 5) % 11) as f32 / 11.0).collect();
    let alpha = t(&alpha_v, &[r, k, 1]);
    let rgb = t(&rgb_v, &[r, k, 1, 3]);
    let kw = candle_nn::ops::softmax(&t(&(0..r * k).map(|i| (i % 4) as f32 * 0.5).collect::<Vec<_>>(), &[r, k]), 1).unwrap();
    let out = layered_dof(&alpha, &rgb, &kw).unwrap();
    let w = vals(&kw);
    let got = vals(&out.rgb);
    for p in 0..r {
        let den: f32 = (0..k).map(|j| w[p * k + j] * alpha_v[p * k + j]).sum();
        for c in 0..3 {
            let num: f32 = (0..k).map(|j| w[p * k + j] * alpha_v[p * k + j] * rgb_v[(p * k + j) * 3 + c]).sum();
            assert!((got[p * 3 + c] - num / (den + 1e-8)).abs() < 1e-6);
        }
    }
    // Opaque layer: exactly Σ_k w_k c_k.
    let opaque = layered_dof(&Tensor::ones((r, k, 1), DType::F32, &DEV).unwrap(), &rgb, &kw).unwrap();
    let got = vals(&opaque.rgb);
    for p in 0..r {
        for c in 0..3 {
            let e: f32 = (0..k).map(|j| w[p * k + j] * rgb_v[(p * k + j) * 3 + c]).sum();
            assert!((got[p * 3 + c] - e).abs() < 1e-6);
        }
    }
}

#[test]
fn blend_weight_zero_and_one_give_static_and_dynamic_renders() {
    let (r, k, s) = (3, 5, 12);
    let (a_dy, c_dy) = sample_inputs(r, s, 2);
    let (a_st, c_st) = sample_inputs(r, s, 7);
    let zeros = Tensor::zeros((r, s), DType::F32, &DEV).unwrap();
    let ones = Tensor::ones((r, s), DType::F32, &DEV).unwrap();
    let st = volume_render(&a_st, &c_st).unwrap();
    let dy = volume_render(&a_dy, &c_dy).unwrap();
    let b0 = volume_render_blended(&a_dy, &c_dy, &a_st, &c_st, &zeros).unwrap();
    let b1 = volume_render_blended(&a_dy, &c_dy, &a_st, &c_st, &ones).unwrap();
    assert!(max_abs_diff(&b0.rgb, &st.rgb) < 1e-6);
    assert!(max_abs_diff(&b1.rgb, &dy.rgb) < 1e-6);
    assert!(vals(&b0.w_dy).iter().all(|&x| x == 0.0));
    // Layered: blend 0 / 1 equal the layered static-only / dynamic-only renders.
    let kw = candle_nn::ops::softmax(&t(&(0..r * k).map(|i| (i % 5) as f32 * 0.3).collect::<Vec<_>>(), &[r, k]), 1).unwrap();
    let (ka_dy, kc_dy) = sample_inputs(r * k, s, 3);
    let (ka_st, kc_st) = sample_inputs(r * k, s, 4);
    let per = |x: &Tensor| {
        let mut d = vec![r, k];
        d.extend_from_slice(&x.dims()[1..]);
        x.reshape(d).unwrap()
    };
    let z3 = Tensor::zeros((r, k, s), DType::F32, &DEV).unwrap();
    let o3 = Tensor::ones((r, k, s), DType::F32, &DEV).unwrap();
    let l0 = layered_dof_blended(&per(&ka_dy), &per(&kc_dy), &per(&ka_st), &per(&kc_st), &z3, &kw).unwrap();
    let l1 = layered_dof_blended(&per(&ka_dy), &per(&kc_dy), &per(&ka_st), &per(&kc_st), &o3, &kw).unwrap();
    assert!(max_abs_diff(&l0.rgb, &layered_dof(&per(&ka_st), &per(&kc_st), &kw).unwrap().rgb) < 1e-6);
    assert!(max_abs_diff(&l1.rgb, &layered_dof(&per(&ka_dy), &per(&kc_dy), &kw).unwrap().rgb) < 1e-6);
}

#[test]
fn post_hoc_kernel_render_is_weighted_sum_of_ray_colours() {
    let (r, k, s) = (2, 5, 6);
    let (a, c) = sample_inputs(r * k, s, 9);
    let kw = candle_nn::ops::softmax(&t(&(0..r * k).map(|i| (i % 3) as f32).collect::<Vec<_>>(), &[r, k]), 1).unwrap();
    let out = kernel_weighted_renders(&a.reshape((r, k, s)).unwrap(), &c.reshape((r, k, s, 3)).unwrap(), &kw).unwrap();
    let each = vals(&volume_render(&a, &c).unwrap().rgb);
    let w = vals(&kw);
    let got = vals(&out);
    for p in 0..r {
        for ch in 0..3 {
            let e: f32 = (0..k).map(|j| w[p * k + j] * each[(p * k + j) * 3 + ch]).sum();
            assert!((got[p * 3 + ch] - e).abs() < 1e-6);
        }
    }
}

/// The plane field's gradient with respect to the point position (what scene flow learns
/// through, since the cell index is a constant and only the bilinear weights carry it) matches
/// finite differences.
#[test]
fn plane_lookup_is_bilinear_with_position_gradients() {
    use d2rf_models::field::{Field, PlaneConfig, PlaneField};
    use d2rf_models::params::ParamBuilder;
    let vm = candle_nn::VarMap::new();
    let pb = ParamBuilder::new(&vm, 3, &DEV);
    let cfg = PlaneConfig { channels: 2, hidden: 8, dir_freqs: 0, ..PlaneConfig::default() };
    let field = PlaneField::new(pb, &cfg, [5, 4, 6, 3], false, 1).unwrap();
    let dirs = Tensor::zeros((1, 3), DType::F32, &DEV).unwrap();
    let sigma_at = |p: [f32; 3]| -> f32 {
        let pts = Tensor::from_vec(p.to_vec(), (1, 3), &DEV).unwrap();
        field.forward(&pts, &dirs, None).unwrap().sigma.to_vec2::<f32>().unwrap()[0][0]
    };
    let p = Var::from_tensor(&t(&[-0.8, 0.1, 0.3], &[1, 3])).unwrap();
    let out = field.forward(p.as_tensor(), &dirs, None).unwrap();
    let g = out.sigma.sum_all().unwrap().backward().unwrap();
    let gp = vals(g.get(p.as_tensor()).unwrap());
    let h = 1e-3f32;
    for axis in 0..3 {
        let mut a = [-0.8f32, 0.1, 0.3];
        let mut b = a;
        a[axis] += h;
        b[axis] -= h;
        let num = (sigma_at(a) - sigma_at(b)) / (2.0 * h);
        assert!((num - gp[axis]).abs() < 2e-2 * (1.0 + num.abs()), "axis {axis}: numeric {num} analytic {}", gp[axis]);
    }
    assert!(gp.iter().any(|v| v.abs() > 0.0));
}
