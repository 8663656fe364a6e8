//! Manual experiments (ignored in CI): `cargo test --release -p d2rf-models --test experiment -- --ignored --nocapture`.

mod common;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use candle_core::Device;
use d2rf_models::{train, Ablation, TrainConfig, TrainProgress, TrainedModel};

fn render_mse(dir: &std::path::Path, data: &d2rf_models::Dataset, i: usize) -> (f32, f32) {
    let model = TrainedModel::load(dir, &Device::Cpu).unwrap();
    let (cam, time) = model.training_view(i).unwrap();
    let a = model.render(&cam, time, 4096).unwrap();
    let gt = &data.frames[i].rgb;
    let mse: f32 = a.rgb.iter().zip(gt).map(|(x, y)| (x - y) * (x - y)).sum::<f32>() / gt.len() as f32;
    let acc: f32 = a.dynamic_weight.iter().sum::<f32>() / a.dynamic_weight.len() as f32;
    (mse, acc)
}

#[test]
#[ignore]
fn ablations_on_the_smoke_scene() {
    let data = common::scene(4, 16, 12);
    for ab in [Ablation::NoDefocus, Ablation::Full] {
        let cfg = TrainConfig { iterations: 80, lr: 5e-3, log_every: 1, checkpoint_every: 40, ablation: ab, ..TrainConfig::preset("smoke").unwrap() };
        let dir = tempfile::tempdir().unwrap();
        let mut ps = Vec::new();
        train(&data, &cfg, dir.path(), &Device::Cpu, &mut |p: &TrainProgress| ps.push(p.psnr)).unwrap();
        let (mse, acc) = render_mse(dir.path(), &data, 1);
        println!("{ab:?}: train psnr {:.2} -> {:.2}; render mse {mse:.4} (psnr {:.2}), mean dyn weight {acc:.3}", ps[0], ps[ps.len() - 1], -10.0 * mse.log10());
    }
}

#[test]
#[ignore]
fn sweep() {
    let data = common::scene(4, 16, 12);
    let base = TrainConfig { iterations: 300, log_every: 1, checkpoint_every: 1000, ablation: Ablation::NoDefocus, ..TrainConfig::preset("smoke").unwrap() };
    // No regulariser at all (the photometric terms only).
    let bare = d2rf_models::LossWeights { depth: 0.0, flow: 0.0, smooth: 0.0, sf_reg: 0.0, cycle: 0.0, prob_reg: 0.0, entropy: 0.0, align: 0.0, align_end: 0.8, opacity: 0.0, tv: 0.0, still: 0.0, moving: 0.0 };
    let runs: Vec<(&str, TrainConfig)> = vec![
        ("bare", TrainConfig { raw_noise_std: 0.0, lr: 5e-3, weights: bare.clone(), ..base.clone() }),
        ("bare nostatic", TrainConfig { raw_noise_std: 0.0, lr: 5e-3, ablation: Ablation::NoStatic, weights: bare.clone(), ..base.clone() }),
        ("base lr1e-3", base.clone()),
        ("noise0", TrainConfig { raw_noise_std: 0.0, ..base.clone() }),
        ("noise0 lr5e-3", TrainConfig { raw_noise_std: 0.0, lr: 5e-3, ..base.clone() }),
        ("wide noise0", TrainConfig { raw_noise_std: 0.0, static_field: d2rf_models::MlpConfig { width: 64, depth: 3, ..base.static_field.clone() }, dynamic_field: d2rf_models::MlpConfig { width: 64, depth: 3, ..base.dynamic_field.clone() }, ..base.clone() }),
    ];
    for (name, cfg) in runs {
        let dir = tempfile::tempdir().unwrap();
        let mut ps = Vec::new();
        let t0 = std::time::Instant::now();
        train(&data, &cfg, dir.path(), &Device::Cpu, &mut |p: &TrainProgress| ps.push(p.psnr)).unwrap();
        let (mse, acc) = render_mse(dir.path(), &data, 1);
        let avg = |a: &[f32]| a.iter().sum::<f32>() / a.len() as f32;
        println!("{name}: train psnr {:.2} -> {:.2} -> {:.2}; render psnr {:.2}, dyn weight {acc:.3}, {:.1}s", avg(&ps[..10]), avg(&ps[140..150]), avg(&ps[290..]), -10.0 * mse.log10(), t0.elapsed().as_secs_f32());
    }
}

#[test]
#[ignore]
fn terms() {
    let data = common::scene(4, 16, 12);
    let cfg = TrainConfig { iterations: 40, log_every: 10, checkpoint_every: 1000, ..TrainConfig::preset("smoke").unwrap() };
    let dir = tempfile::tempdir().unwrap();
    train(&data, &cfg, dir.path(), &Device::Cpu, &mut |_p: &TrainProgress| {}).unwrap();
    println!("{}", std::fs::read_to_string(dir.path().join("train_log.jsonl")).unwrap().lines().skip(1).collect::<Vec<_>>().join("\n"));
}

/// Seconds per step of a preset on a 24-frame 192×108 scene, warm-up and kernel stages.
#[test]
#[ignore]
fn step_time() {
    let preset = std::env::var("PRESET").unwrap_or_else(|_| "fast".into());
    let steps: usize = std::env::var("STEPS").ok().and_then(|s| s.parse().ok()).unwrap_or(10);
    let data = common::scene(24, 192, 108);
    let mut base = TrainConfig::preset(&preset).unwrap();
    if std::env::var_os("PLANES").is_some() {
        base.representation = d2rf_models::Representation::Planes;
    }
    for (stage, decay) in [("warmup", base.decay_iter), ("kernel", 1)] {
        let cfg = TrainConfig { decay_iter: decay, stop_after: Some(steps + 1), checkpoint_every: 100_000, log_every: 1, ..base.clone() };
        let dir = tempfile::tempdir().unwrap();
        let mut times = Vec::new();
        train(&data, &cfg, dir.path(), &Device::Cpu, &mut |p: &TrainProgress| times.push(p.elapsed_s)).unwrap();
        let per = (times[times.len() - 1] - times[0]) / (times.len() - 1) as f64;
        println!("{preset} {stage}: {per:.3} s/step");
    }
}

/// Train the fast preset on the 24-frame 192×108 scene for ITERS steps (schedule unchanged
/// except the length) and report the render PSNR at training views.
#[test]
#[ignore]
fn fast_quality() {
    let iters: usize = std::env::var("ITERS").ok().and_then(|s| s.parse().ok()).unwrap_or(3000);
    let data = common::scene(24, 192, 108);
    let mut cfg = TrainConfig { iterations: iters, log_every: 50, ..TrainConfig::preset("fast").unwrap() };
    if std::env::var_os("PLANES").is_some() {
        cfg.representation = d2rf_models::Representation::Planes;
    }
    let dir = tempfile::tempdir().unwrap();
    let t0 = std::time::Instant::now();
    let s = train(&data, &cfg, dir.path(), &Device::Cpu, &mut |p: &TrainProgress| {
        println!("step {} loss {:.4} psnr {:.2} {:.0}s", p.step, p.loss, p.psnr, p.elapsed_s)
    })
    .unwrap();
    let train_s = t0.elapsed().as_secs_f64();
    let mut total = 0.0;
    for i in [0usize, 7, 15, 23] {
        let (mse, _) = render_mse(dir.path(), &data, i);
        total += -10.0 * mse.log10();
    }
    println!("fast {iters} steps: {:.3} s/step, train {train_s:.0}s, mean render psnr {:.2} dB", s.seconds_per_step, total / 4.0);
}

/// Forward+backward time of one field on N points (calibrates the per-step cost).
#[test]
#[ignore]
fn mlp_cost() {
    use candle_core::Tensor;
    use d2rf_models::field::{DynamicField, MlpField, Field};
    use d2rf_models::params::ParamBuilder;
    let n: usize = std::env::var("N").ok().and_then(|s| s.parse().ok()).unwrap_or(6144);
    let vm = candle_nn::VarMap::new();
    let pb = ParamBuilder::new(&vm, 0, &Device::Cpu);
    let cfg = TrainConfig::preset("fast").unwrap().dynamic_field;
    let f = MlpField::new(pb.pp("a"), &cfg, true, 8).unwrap();
    let _ = DynamicField::mlp;
    let pts = Tensor::rand(-1f32, 1f32, (n, 3), &Device::Cpu).unwrap();
    let dirs = Tensor::rand(-1f32, 1f32, (n, 3), &Device::Cpu).unwrap();
    let t = Tensor::rand(-1f32, 1f32, (n, 1), &Device::Cpu).unwrap();
    for _ in 0..2 {
        let t0 = std::time::Instant::now();
        let out = f.forward(&pts, &dirs, Some(&t)).unwrap();
        let l = (out.rgb.sum_all().unwrap() + out.sigma.sum_all().unwrap() + out.aux.sum_all().unwrap()).unwrap();
        let t1 = t0.elapsed().as_secs_f64();
        let _g = l.backward().unwrap();
        println!("N={n}: forward {t1:.4}s, +backward {:.4}s", t0.elapsed().as_secs_f64());
    }
}

/// The learned kernel of a trained model: `MODEL=dir cargo test --release -p d2rf-models --test
/// experiment -- --ignored kernel_stats --nocapture` prints, per frame, the weighted RMS radius of
/// the kernel points and the largest weight, averaged over a pixel grid (the thin lens: its CoC
/// scale and focus).
#[test]
#[ignore]
fn kernel_stats() {
    let dir = std::env::var("MODEL").expect("MODEL=model dir");
    let model = TrainedModel::load(std::path::Path::new(&dir), &Device::Cpu).unwrap();
    let (w, h) = (model.meta.width as f32, model.meta.height as f32);
    let pix: Vec<[f32; 2]> = (0..8).flat_map(|i| (0..6).map(move |j| [(i as f32 + 0.5) * w / 8.0, (j as f32 + 0.5) * h / 6.0])).collect();
    for f in 0..model.meta.cameras.len() {
        if let Some((c, delta)) = model.lens(f).unwrap() {
            println!("frame {f:2}: thin lens c {c:.2} px, focus δ {delta:.3}");
            continue;
        }
        let (offs, ws) = model.kernel_at(f, &pix).unwrap().expect("a kernel");
        let (mut rms, mut wmax) = (0.0, 0.0);
        for (o, wt) in offs.iter().zip(&ws) {
            rms += o.iter().zip(wt).map(|(p, w)| w * (p[0] * p[0] + p[1] * p[1])).sum::<f32>().sqrt();
            wmax += wt.iter().cloned().fold(0.0, f32::max);
        }
        let n = pix.len() as f32;
        println!("frame {f:2}: weighted RMS radius {:.2} px, max weight {:.2}; first pixel {:?} {:?}", rms / n, wmax / n, offs[0], ws[0]);
    }
}
