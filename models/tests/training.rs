//! Training: gradients reach every variable, the loop learns, resumes exactly, survives bad
//! learning rates; the trained model renders.

mod common;

use std::path::Path;

use candle_core::Device;
use d2rf_models::train::gradient_norms;
use d2rf_models::{train, Ablation, Camera, TrainConfig, TrainProgress, TrainedModel};

fn smoke() -> TrainConfig {
    TrainConfig::preset("smoke").unwrap()
}

/// Loads the model in `dir`, renders training view `i` (`chunk` rays at a time) and checks that
/// every colour and depth value is finite.
fn assert_view_renders_finite(dir: &Path, i: usize, chunk: usize, what: &str) {
    let m = TrainedModel::load(dir, &Device::Cpu).unwrap();
    let (cam, t) = m.training_view(i).unwrap();
    let r = m.render(&cam, t, chunk).unwrap();
    assert!(r.rgb.iter().chain(&r.depth).all(|x| x.is_finite()), "{what}");
}

fn quiet() -> impl FnMut(&TrainProgress) {
    |_p: &TrainProgress| {}
}

fn check_all_vars_get_gradient(cfg: &TrainConfig, step: usize, skip_prefix: Option<&str>) {
    let data = common::scene(4, 16, 12);
    let norms = gradient_norms(&data, cfg, step, &Device::Cpu).unwrap();
    assert!(!norms.is_empty());
    let dead: Vec<_> = norms
        .iter()
        .filter(|(n, g)| !(*g > 0.0 && g.is_finite()) && skip_prefix.is_none_or(|p| !n.starts_with(p)))
        .collect();
    assert!(dead.is_empty(), "{:?} at step {step}: variables without gradient: {dead:?}", cfg.ablation);
}

#[test]
fn every_trainable_variable_receives_a_gradient() {
    let mut cfg = smoke();
    // Kernel stage (kernel on): every variable of the full model.
    check_all_vars_get_gradient(&cfg, cfg.decay_iter, None);
    // Warm-up: everything but the (not yet used) kernel.
    check_all_vars_get_gradient(&cfg, 0, Some("kernel."));
    cfg.kernel_cross_time = true;
    check_all_vars_get_gradient(&cfg, cfg.decay_iter + 1, None);
    // Late stage with the chain term, both directions.
    check_all_vars_get_gradient(&cfg, 2 * cfg.decay_iter, None);
    check_all_vars_get_gradient(&cfg, 2 * cfg.decay_iter + 1, None);
    let mut planes = TrainConfig { representation: d2rf_models::Representation::Planes, kernel_cross_time: true, ..smoke() };
    planes.weights.tv = 1e-3;
    check_all_vars_get_gradient(&planes, 2 * planes.decay_iter, None);
    // Multiscale planes: the coarse plane sets learn too.
    planes.planes.scales = vec![1.0, 0.5];
    check_all_vars_get_gradient(&planes, 2 * planes.decay_iter, None);
    // The dynamic field's frame volume (time layers and scene flow through the trilinear lookup).
    planes.planes.frame_volume = true;
    check_all_vars_get_gradient(&planes, 2 * planes.decay_iter, None);
    // The thin-lens kernel from step 0 with the opacity term (its aperture and focus learn).
    let mut lens = TrainConfig { kernel_start: Some(0), ..smoke() };
    lens.kernel.kind = d2rf_models::KernelKind::ThinLens;
    lens.weights.opacity = 0.1;
    check_all_vars_get_gradient(&lens, 0, None);
    // Paired aperture estimates (the product loss), also through the kernel's cross-time renders.
    lens.kernel.aperture = d2rf_models::kernel::ApertureSampling::Paired;
    lens.kernel.points = 4;
    lens.kernel_cross_time = true;
    check_all_vars_get_gradient(&lens, 0, None);
    lens.kernel.aperture = d2rf_models::kernel::ApertureSampling::PairedCentre;
    check_all_vars_get_gradient(&lens, 0, None);
    // The blend's mask prior outside the motion masks.
    let mut still = lens.clone();
    still.weights.still = 1.0;
    check_all_vars_get_gradient(&still, 0, None);
    // The disk integrated over the pixel grid on patches (aperture and focus learn through the
    // CoC radii), also with the dynamic pixels compared unblurred, after the hard mining stops.
    lens.kernel.aperture = d2rf_models::kernel::ApertureSampling::Dense;
    lens.kernel.patch = 4;
    lens.kernel.margin_px = 200.0;
    lens.kernel.radius_px = 200.0; // CoCs under ½ px are one tap, without a gradient
    check_all_vars_get_gradient(&lens, 0, None);
    lens.kernel.dynamic_blur = false;
    check_all_vars_get_gradient(&lens, lens.decay_iter, None);
    for ab in [Ablation::NoKernelOpt, Ablation::NoLayered, Ablation::NoStatic, Ablation::NoCrossTime, Ablation::NoDefocus] {
        let cfg = TrainConfig { ablation: ab, ..smoke() };
        check_all_vars_get_gradient(&cfg, cfg.decay_iter, None);
    }
}

/// A static-only model (one static field, no dynamic one): every variable learns through the
/// sparse kernel, the thin lens on patches and pinhole training; it trains, saves and renders
/// with no dynamic share.
#[test]
fn a_static_only_model_learns_every_variable_and_renders_static() {
    let cfg = TrainConfig { static_only: true, ..smoke() };
    check_all_vars_get_gradient(&cfg, cfg.decay_iter, None);
    check_all_vars_get_gradient(&cfg, 0, Some("kernel."));
    check_all_vars_get_gradient(&TrainConfig { ablation: Ablation::NoDefocus, ..cfg.clone() }, cfg.decay_iter, None);
    let mut planes = TrainConfig { representation: d2rf_models::Representation::Planes, ..cfg.clone() };
    planes.weights.tv = 1e-3;
    planes.kernel.kind = d2rf_models::KernelKind::ThinLens;
    planes.kernel.aperture = d2rf_models::kernel::ApertureSampling::Dense;
    planes.kernel.patch = 4;
    planes.kernel.margin_px = 200.0;
    planes.kernel.radius_px = 200.0;
    planes.kernel_start = Some(0);
    planes.weights.opacity = 0.1;
    check_all_vars_get_gradient(&planes, 0, None);
    let norms = gradient_norms(&common::scene(4, 16, 12), &cfg, 0, &Device::Cpu).unwrap();
    assert!(norms.iter().all(|(n, _)| !n.starts_with("dynamic.")), "a static-only model has no dynamic field");
    assert!(TrainConfig { ablation: Ablation::NoStatic, ..cfg.clone() }.validate().is_err());

    let dir = tempfile::tempdir().unwrap();
    let data = common::scene(4, 16, 12);
    let summary = train(&data, &cfg, dir.path(), &Device::Cpu, &mut quiet()).unwrap();
    assert!(summary.completed);
    let model = TrainedModel::load(dir.path(), &Device::Cpu).unwrap();
    let (cam, t) = model.training_view(0).unwrap();
    let out = model.render(&cam, t, 64).unwrap();
    assert!(out.dynamic_weight.iter().all(|&w| w == 0.0) && out.rgb_dynamic.iter().all(|&c| c == 0.0));
    assert_eq!(out.rgb, out.rgb_static);
    // The scene has a disparity prior, but a static field is fitted by its views alone.
    assert!(data.frames.iter().all(|f| f.disparity.is_some()));
    let log = std::fs::read_to_string(dir.path().join(d2rf_models::LOG_FILE)).unwrap();
    let steps: Vec<serde_json::Value> = log.lines().map(|l| serde_json::from_str(l).unwrap()).filter(|v: &serde_json::Value| v.get("loss").is_some()).collect();
    assert!(!steps.is_empty() && steps.iter().all(|v| v.get("depth").is_none() && v.get("full").is_some()), "no depth term: {log}");
}

/// `kernel.lens_fit`: the lens is fitted by a run of its own (paired-centre, from its own
/// radius), then held fixed by the run that trains the fields, which stores it in its model;
/// interrupted inside either run, training resumes to the same weights. Without a learned
/// thin lens (`no-defocus`) there is no fit.
#[test]
fn a_lens_fitted_first_is_held_by_the_fields_run_and_resumes_exactly() {
    let data = common::scene(4, 16, 12);
    let mut cfg = TrainConfig { kernel_start: Some(0), iterations: 8, checkpoint_every: 4, ..smoke() };
    cfg.kernel.kind = d2rf_models::KernelKind::ThinLens;
    cfg.weights.opacity = 0.1;
    cfg.kernel.lens_fit = d2rf_models::LensFit { steps: 6, hold: 2, ..Default::default() };
    let a = tempfile::tempdir().unwrap();
    let sa = train(&data, &cfg, a.path(), &Device::Cpu, &mut quiet()).unwrap();
    assert!(sa.completed && sa.step == 14 && sa.iterations == 14 && sa.steps_run == 14, "{sa:?}");
    let lens = sa.lens.clone().expect("the fitted lens");
    assert_eq!(lens.focus.len(), 4);
    let start = 2.0 * d2rf_models::KernelConfig { radius_px: cfg.kernel.lens_fit.radius_px, ..cfg.kernel.clone() }.scaled(16).0;
    assert!(lens.coc_px > 0.0 && (lens.coc_px - start).abs() > 1e-4 && lens.focus.iter().any(|d| (*d - 0.5).abs() > 1e-5), "the fit moved the lens: {lens:?}");
    assert!(sa.lens_fit_seconds > 0.0 && sa.seconds >= sa.lens_fit_seconds);
    let model = TrainedModel::load(&a.path().join("model"), &Device::Cpu).unwrap();
    assert_eq!(model.meta.config.kernel.lens.as_ref(), Some(&lens), "the fields' run holds the fitted lens");
    let (c2, d2) = model.lens(2).unwrap().expect("a thin lens");
    assert!((c2 - lens.coc_px).abs() < 1e-4 * lens.coc_px && (d2 - lens.focus[2]).abs() < 1e-5, "{c2} {d2} vs {lens:?}");
    let b = tempfile::tempdir().unwrap();
    for stop in [3, 10] {
        let s = train(&data, &TrainConfig { stop_after: Some(stop), ..cfg.clone() }, b.path(), &Device::Cpu, &mut quiet()).unwrap();
        assert!(!s.completed && s.model_dir.is_none() && s.step == stop && s.iterations == 14, "stopped at {stop}: {s:?}");
    }
    let sb = train(&data, &cfg, b.path(), &Device::Cpu, &mut quiet()).unwrap();
    assert!(sb.completed && sb.resumed_from == Some(10) && sb.steps_run == 4, "{sb:?}");
    assert_eq!(common::weights(a.path()), common::weights(b.path()), "resumed across the fit and the fields' run");
    let nd = TrainConfig { ablation: Ablation::NoDefocus, ..cfg.clone() };
    let c = tempfile::tempdir().unwrap();
    let sc = train(&data, &nd, c.path(), &Device::Cpu, &mut quiet()).unwrap();
    assert!(sc.completed && sc.steps_run == 8 && sc.lens.is_none() && !c.path().join(d2rf_models::train::LENS_FIT_DIR).exists());
}

/// `kernel.lens_fit.hold`: the learned lens's c stays at its start for the first `hold` steps
/// while the focus learns from step 0; after them c learns too.
#[test]
fn the_lens_scale_is_held_for_the_first_hold_steps() {
    let data = common::scene(4, 16, 12);
    let mut cfg = TrainConfig { kernel_start: Some(0), iterations: 3, ..smoke() };
    cfg.kernel.kind = d2rf_models::KernelKind::ThinLens;
    cfg.weights.opacity = 0.1;
    cfg.kernel.lens_fit.hold = 3;
    let start = 2.0 * cfg.kernel.scaled(16).0;
    let lens_after = |iterations: usize| {
        let dir = tempfile::tempdir().unwrap();
        train(&data, &TrainConfig { iterations, ..cfg.clone() }, dir.path(), &Device::Cpu, &mut quiet()).unwrap().lens.expect("a learned lens")
    };
    let held = lens_after(3);
    assert!((held.coc_px - start).abs() <= 1e-6 * start, "c held at {start}: {held:?}");
    assert!(held.focus.iter().any(|d| (*d - 0.5).abs() > 1e-5), "the focus learns meanwhile: {held:?}");
    let free = lens_after(6);
    assert!((free.coc_px - start).abs() > 1e-4 * start, "c learns after the hold: {free:?}");
}

/// `weights.still` keeps the blend's dynamic share down outside the motion masks and
/// `weights.moving` keeps it up inside them: trained with each, its logged term (the share
/// outside, one minus the share inside) ends lower than without it.
#[test]
fn the_mask_priors_give_static_pixels_to_the_static_field_and_movers_to_the_dynamic() {
    let data = common::scene(4, 16, 12);
    let terms = |still: f64, moving: f64| {
        let mut cfg = TrainConfig { iterations: 40, lr: 5e-3, log_every: 1, checkpoint_every: 40, ..smoke() };
        (cfg.weights.still, cfg.weights.moving) = (still, moving);
        let dir = tempfile::tempdir().unwrap();
        train(&data, &cfg, dir.path(), &Device::Cpu, &mut quiet()).unwrap();
        let log = std::fs::read_to_string(dir.path().join(d2rf_models::LOG_FILE)).unwrap();
        let last = |name: &str| {
            let v: Vec<f64> = log.lines().filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok()?[name].as_f64()).collect();
            assert_eq!(v.len(), 40, "{name} is logged every step, whatever its weight");
            v[v.len() - 5..].iter().sum::<f64>() / 5.0
        };
        (last("still"), last("moving"))
    };
    let (free, still, moving) = (terms(0.0, 0.0), terms(10.0, 0.0), terms(0.0, 10.0));
    assert!(still.0 < 0.5 * free.0, "dynamic share outside the masks: {} with the prior, {} without", still.0, free.0);
    assert!(moving.1 < 0.5 * free.1, "static share inside the masks: {} with the prior, {} without", moving.1, free.1);
}

#[test]
fn resume_after_interrupt_matches_uninterrupted_run() {
    let data = common::scene(4, 16, 12);
    let cfg = TrainConfig { iterations: 14, checkpoint_every: 4, ..smoke() };
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    let sa = train(&data, &cfg, a.path(), &Device::Cpu, &mut quiet()).unwrap();
    assert!(sa.completed && sa.resumed_from.is_none() && sa.steps_run == 14);
    // Interrupted after step 10 (last periodic checkpoint at 8, one at the stop), then resumed.
    let stopped = TrainConfig { stop_after: Some(10), ..cfg.clone() };
    let s1 = train(&data, &stopped, b.path(), &Device::Cpu, &mut quiet()).unwrap();
    assert!(!s1.completed && s1.step == 10 && s1.model_dir.is_none());
    let s2 = train(&data, &cfg, b.path(), &Device::Cpu, &mut quiet()).unwrap();
    assert_eq!(s2.resumed_from, Some(10));
    assert_eq!(s2.steps_run, 4);
    let (wa, wb) = (common::weights(a.path()), common::weights(b.path()));
    assert_eq!(wa.len(), wb.len());
    for ((na, va), (nb, vb)) in wa.iter().zip(&wb) {
        assert_eq!(na, nb);
        assert_eq!(va, vb, "weights of {na} differ after resume");
    }
    let log = std::fs::read_to_string(b.path().join(d2rf_models::LOG_FILE)).unwrap();
    assert!(log.lines().any(|l| l.contains("\"resume\"")));
    assert!(log.lines().all(|l| serde_json::from_str::<serde_json::Value>(l).is_ok()));
    // A finished run called again does nothing but report, the last step's loss and PSNR included
    // (a build killed after training ended resumes to the same summary).
    let s3 = train(&data, &cfg, b.path(), &Device::Cpu, &mut quiet()).unwrap();
    assert!(s3.completed && s3.steps_run == 0);
    assert_eq!((s3.final_loss, s3.final_psnr), (sa.final_loss, sa.final_psnr));
    assert!(sa.final_loss.is_finite());
    // A checkpoint from another config is refused, not silently mixed.
    let other = TrainConfig { lr: 3e-3, ..cfg.clone() };
    assert!(matches!(train(&data, &other, b.path(), &Device::Cpu, &mut quiet()), Err(d2rf_models::Error::IncompatibleCheckpoint { .. })));
}

#[test]
fn training_reduces_the_loss_and_the_model_renders() {
    let data = common::scene(4, 16, 12);
    let cfg = TrainConfig { iterations: 80, lr: 5e-3, log_every: 1, checkpoint_every: 40, ..smoke() };
    let dir = tempfile::tempdir().unwrap();
    let mut psnrs = Vec::new();
    let summary = train(&data, &cfg, dir.path(), &Device::Cpu, &mut |p: &TrainProgress| psnrs.push(p.psnr)).unwrap();
    assert_eq!(psnrs.len(), 80);
    let first: f32 = psnrs[..5].iter().sum::<f32>() / 5.0;
    let last: f32 = psnrs[psnrs.len() - 5..].iter().sum::<f32>() / 5.0;
    assert!(last > first + 2.0, "psnr {first} -> {last}");
    assert_eq!(summary.nonfinite_events, 0);

    let model = TrainedModel::load(dir.path(), &Device::Cpu).unwrap();
    let (cam, time) = model.training_view(1).unwrap();
    let a = model.render(&cam, time, 37).unwrap();
    let b = model.render(&cam, time, 100_000).unwrap();
    assert_eq!((a.width, a.height, a.rgb.len(), a.depth.len()), (16, 12, 16 * 12 * 3, 16 * 12));
    // Chunking changes only the matmul blocking (last-ulp differences).
    let diff = a.rgb.iter().zip(&b.rgb).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
    assert!(diff < 1e-5, "chunking changed the image by {diff}");
    for v in [&a.rgb, &a.depth, &a.rgb_static, &a.rgb_dynamic, &a.dynamic_weight] {
        assert!(v.iter().all(|x| x.is_finite()));
    }
    // Depth is in the user's units, in front of the camera, inside the (loose) scene bounds.
    let mean_depth = a.depth.iter().sum::<f32>() / a.depth.len() as f32;
    assert!(mean_depth > 0.5 && mean_depth < 60.0, "mean depth {mean_depth}");
    // The fit image is closer to the training frame than a constant grey.
    let gt = &data.frames[1].rgb;
    let mse: f32 = a.rgb.iter().zip(gt).map(|(x, y)| (x - y) * (x - y)).sum::<f32>() / gt.len() as f32;
    let grey: f32 = gt.iter().map(|y| (0.5 - y) * (0.5 - y)).sum::<f32>() / gt.len() as f32;
    assert!(mse < grey, "render mse {mse} vs grey {grey}");
    // Another resolution and a novel camera.
    let novel = Camera { width: 8, height: 6, fx: cam.fx / 2.0, fy: cam.fy / 2.0, cx: 4.0, cy: 3.0, c2w: data.frames[2].c2w };
    let n = model.render(&novel, 0.37, 5).unwrap();
    assert_eq!(n.rgb.len(), 8 * 6 * 3);
    assert!(n.rgb.iter().all(|x| x.is_finite()));
    // Export copies the two files.
    let out = tempfile::tempdir().unwrap();
    d2rf_models::export(dir.path(), out.path()).unwrap();
    assert!(TrainedModel::load(out.path(), &Device::Cpu).is_ok());
}

#[test]
fn lr_times_100_stays_finite_or_is_recovered_by_the_guard() {
    let data = common::scene(4, 16, 12);
    let cfg = TrainConfig { lr: smoke().lr * 100.0, ..smoke() };
    let dir = tempfile::tempdir().unwrap();
    let s = train(&data, &cfg, dir.path(), &Device::Cpu, &mut quiet()).unwrap();
    assert!(s.completed);
    let log = std::fs::read_to_string(dir.path().join(d2rf_models::LOG_FILE)).unwrap();
    let events = log.lines().filter(|l| l.contains("\"nonfinite\"")).count();
    assert_eq!(events, s.nonfinite_events);
    assert_view_renders_finite(dir.path(), 0, 4096, "");
}

#[test]
fn guard_rolls_back_and_logs_on_divergence() {
    // lr 1e30 blows the weights up on the first update; each later step is non-finite and rolled
    // back with a halved lr until the guard gives up.
    let data = common::scene(3, 12, 8);
    let cfg = TrainConfig { lr: 1e30, grad_clip: 0.0, max_rollbacks: 3, ..smoke() };
    let dir = tempfile::tempdir().unwrap();
    let res = train(&data, &cfg, dir.path(), &Device::Cpu, &mut quiet());
    let log = std::fs::read_to_string(dir.path().join(d2rf_models::LOG_FILE)).unwrap();
    let events = log.lines().filter(|l| l.contains("\"nonfinite\"")).count();
    assert!(events >= 1, "no guard event logged:\n{log}");
    match res {
        Err(d2rf_models::Error::Diverged(_)) => assert!(events > cfg.max_rollbacks, "{events} events"),
        Ok(s) => assert_eq!(s.nonfinite_events, events),
        Err(e) => panic!("unexpected error {e}"),
    }
}

/// The weights of the checkpoint written at `step` in `run_dir`, by name.
fn checkpoint_weights(run_dir: &Path, step: usize) -> Vec<(String, Vec<f32>)> {
    let path = run_dir.join("checkpoints").join(format!("step-{step:08}")).join("weights.safetensors");
    let mut w: Vec<(String, Vec<f32>)> = candle_core::safetensors::load(&path, &Device::Cpu)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .into_iter()
        .map(|(k, t)| (k, t.flatten_all().unwrap().to_vec1::<f32>().unwrap()))
        .collect();
    w.sort_by(|a, b| a.0.cmp(&b.0));
    w
}

/// A NaN loss at step 6 (snapshots every 4 steps): the guard skips the step, restores the weights
/// of its snapshot (those after 4 steps, not the current ones after 6), lowers the learning rate
/// by `rollback_lr_factor` for the steps after it, and logs the event.
#[test]
fn guard_restores_the_snapshot_lowers_the_lr_and_logs_the_event() {
    let data = common::scene(3, 12, 8);
    let mut base = TrainConfig { snapshot_every: 4, checkpoint_every: 1, keep_checkpoints: 100, log_every: 1, max_rollbacks: 5, ..smoke() };
    base.kernel.lens_fit.steps = 0; // one run, so steps are this run's
    let clean = tempfile::tempdir().unwrap();
    let s = train(&data, &TrainConfig { stop_after: Some(8), ..base.clone() }, clean.path(), &Device::Cpu, &mut quiet()).unwrap();
    assert_eq!(s.nonfinite_events, 0);
    let hit = tempfile::tempdir().unwrap();
    let cfg = TrainConfig { poison_steps: vec![6], stop_after: Some(8), ..base };
    let s = train(&data, &cfg, hit.path(), &Device::Cpu, &mut quiet()).unwrap();
    assert_eq!(s.nonfinite_events, 1);
    // Weights: the same as the clean run's up to step 6; after the poisoned step, its snapshot's.
    assert_eq!(checkpoint_weights(hit.path(), 6), checkpoint_weights(clean.path(), 6));
    assert_ne!(checkpoint_weights(clean.path(), 6), checkpoint_weights(clean.path(), 4), "steps 4 and 5 changed the weights");
    assert_eq!(checkpoint_weights(hit.path(), 7), checkpoint_weights(clean.path(), 4), "the weights were not restored to the snapshot");
    // The event, logged with the lowered lr.
    let log = std::fs::read_to_string(hit.path().join(d2rf_models::LOG_FILE)).unwrap();
    let records: Vec<serde_json::Value> = log.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let events: Vec<&serde_json::Value> = records.iter().filter(|r| r["event"] == "nonfinite").collect();
    assert_eq!(events.len(), 1, "{log}");
    assert_eq!(events[0]["step"], 6);
    assert_eq!(events[0]["what"], "loss NaN");
    assert_eq!(events[0]["lr_scale"].as_f64(), Some(cfg.rollback_lr_factor));
    assert_eq!(events[0]["rollbacks"], 1);
    // The step after it (index 7, logged as step 8) ran at the lowered lr; the one before at the full lr.
    let lr = |logged: u64| records.iter().find(|r| r["step"] == logged && r.get("lr").is_some()).unwrap()["lr"].as_f64().unwrap();
    assert_eq!(lr(6), cfg.lr_at(5));
    assert!((lr(8) - cfg.lr_at(7) * cfg.rollback_lr_factor).abs() < 1e-12 * cfg.lr_at(7), "lr {} vs {}", lr(8), cfg.lr_at(7));
}

#[test]
fn plane_representation_trains_and_renders() {
    let data = common::scene(4, 16, 12);
    let cfg = TrainConfig { representation: d2rf_models::Representation::Planes, iterations: 60, lr: 1e-2, log_every: 1, ..smoke() };
    let dir = tempfile::tempdir().unwrap();
    let mut psnrs = Vec::new();
    let s = train(&data, &cfg, dir.path(), &Device::Cpu, &mut |p: &TrainProgress| psnrs.push(p.psnr)).unwrap();
    assert!(s.completed && s.nonfinite_events == 0);
    let first: f32 = psnrs[..5].iter().sum::<f32>() / 5.0;
    let last: f32 = psnrs[psnrs.len() - 5..].iter().sum::<f32>() / 5.0;
    assert!(last > first + 1.0, "psnr {first} -> {last}");
    assert_view_renders_finite(dir.path(), 0, 64, "");
}

#[test]
fn trains_without_priors_and_without_ndc() {
    let mut data = common::scene(3, 12, 8);
    for f in &mut data.frames {
        f.disparity = None;
        f.flow_fwd = None;
        f.flow_bwd = None;
        f.motion_mask = None;
    }
    let cfg = TrainConfig { iterations: 20, ..smoke() };
    for ndc in [true, false] {
        data.ndc = ndc;
        let dir = tempfile::tempdir().unwrap();
        let s = train(&data, &cfg, dir.path(), &Device::Cpu, &mut quiet()).unwrap();
        assert!(s.completed && s.final_loss.is_finite(), "ndc {ndc}");
        let log = std::fs::read_to_string(dir.path().join(d2rf_models::LOG_FILE)).unwrap();
        for line in log.lines() {
            let v: serde_json::Value = serde_json::from_str(line).unwrap();
            if v.get("loss").is_some() {
                assert!(v.get("depth").is_none() && v.get("flow").is_none(), "no prior, no prior loss: {line}");
                assert!(v.get("full").is_some());
            }
        }
        assert_view_renders_finite(dir.path(), 2, 50, &format!("ndc {ndc}"));
    }
}

/// Renders at user cameras come out in the user's world frame: the same scene expressed in a
/// rotated, shifted and 3× scaled world trains to the same images, and depths scale by 3.
#[test]
fn renders_are_in_the_users_world_frame() {
    let data = common::scene(3, 12, 8);
    let mut moved = data.clone();
    let (a, s) = (0.4f32, 3.0f32);
    let map = |m: &d2rf_models::Mat4| common::similarity(m, common::rot_y(a), [1.0, 2.0, -5.0], s);
    for f in &mut moved.frames {
        f.c2w = map(&f.c2w);
        f.near_far = f.near_far.map(|b| [b[0] * s, b[1] * s]);
    }
    moved.near *= s;
    moved.far *= s;
    let cfg = TrainConfig { iterations: 6, ..smoke() };
    let (d1, d2) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    train(&data, &cfg, d1.path(), &Device::Cpu, &mut quiet()).unwrap();
    train(&moved, &cfg, d2.path(), &Device::Cpu, &mut quiet()).unwrap();
    let (m1, m2) = (TrainedModel::load(d1.path(), &Device::Cpu).unwrap(), TrainedModel::load(d2.path(), &Device::Cpu).unwrap());
    // A novel camera, expressed in each world.
    let mut c2w = data.frames[1].c2w;
    c2w[0][3] += 0.03;
    let cam = Camera { width: 12, height: 8, fx: data.intrinsics.fx, fy: data.intrinsics.fy, cx: 6.0, cy: 4.0, c2w };
    let cam2 = Camera { c2w: map(&c2w), ..cam.clone() };
    let (o1, o2) = (m1.render(&cam, 0.3, 1000).unwrap(), m2.render(&cam2, 0.3, 1000).unwrap());
    let drgb = o1.rgb.iter().zip(&o2.rgb).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
    assert!(drgb < 2e-3, "rgb differs by {drgb}");
    for (x, y) in o1.depth.iter().zip(&o2.depth) {
        assert!((y / x - s).abs() < 1e-2 * s, "depth {x} vs {y}");
    }
}

/// `curve_every` keeps the model every so many steps of the run (not at its end, which is the
/// final model), each with the seconds trained; 0 keeps none.
#[test]
fn curve_every_keeps_the_model_along_the_run() {
    let data = common::scene(4, 16, 12);
    let points = |every: usize| {
        let dir = tempfile::tempdir().unwrap();
        let cfg = TrainConfig { iterations: 10, curve_every: every, ..smoke() };
        train(&data, &cfg, dir.path(), &Device::Cpu, &mut quiet()).unwrap();
        let curve = dir.path().join(d2rf_models::CURVE_DIR);
        let mut steps: Vec<(String, f64)> = std::fs::read_dir(&curve)
            .map(|d| {
                d.flatten()
                    .map(|e| {
                        assert!(e.path().join(d2rf_models::MODEL_DIR).join("model.safetensors").is_file());
                        let p: serde_json::Value = serde_json::from_slice(&std::fs::read(e.path().join(d2rf_models::CURVE_POINT)).unwrap()).unwrap();
                        (e.file_name().to_string_lossy().into_owned(), p["seconds"].as_f64().unwrap())
                    })
                    .collect()
            })
            .unwrap_or_default();
        steps.sort_by(|a, b| a.0.cmp(&b.0));
        steps
    };
    let kept = points(4);
    assert_eq!(kept.iter().map(|s| s.0.as_str()).collect::<Vec<_>>(), ["step-000004", "step-000008"]);
    assert!(kept[0].1 > 0.0 && kept[1].1 > kept[0].1, "{kept:?}");
    assert!(points(0).is_empty());
}
