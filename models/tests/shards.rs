//! A step's shards: computed side by side on the pool, the result independent of its thread count.

mod common;


use candle_core::Device;
use d2rf_models::train::gradient_norms;
use d2rf_models::{train, TrainConfig, TrainProgress};

/// Trains `cfg` on a pool of `threads` threads; the final weights.
fn trained(cfg: &TrainConfig, threads: usize) -> Vec<(String, Vec<f32>)> {
    let data = common::scene(4, 16, 12);
    let dir = tempfile::tempdir().unwrap();
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
    let s = pool.install(|| train(&data, cfg, dir.path(), &Device::Cpu, &mut |_: &TrainProgress| {})).unwrap();
    assert!(s.completed && s.final_loss.is_finite(), "{s:?}");
    common::weights(dir.path())
}

#[test]
fn two_shards_give_the_same_weights_on_one_thread_and_on_two() {
    let cfg = TrainConfig { iterations: 12, shards: 2, ..TrainConfig::preset("smoke").unwrap() };
    let (one, two) = (trained(&cfg, 1), trained(&cfg, 2));
    assert_eq!(one, two, "the thread count changed the result");
    let unsharded = trained(&TrainConfig { shards: 1, ..cfg.clone() }, 2);
    assert_ne!(one, unsharded, "two shards trained as one");
}

#[test]
fn with_two_shards_every_variable_receives_a_gradient() {
    let cfg = TrainConfig { shards: 2, ..TrainConfig::preset("smoke").unwrap() };
    let data = common::scene(4, 16, 12);
    for step in [cfg.decay_iter, 2 * cfg.decay_iter] {
        let norms = gradient_norms(&data, &cfg, step, &Device::Cpu).unwrap();
        let dead: Vec<_> = norms.iter().filter(|(_, g)| !(*g > 0.0 && g.is_finite())).collect();
        assert!(dead.is_empty(), "step {step}: variables without gradient: {dead:?}");
    }
}

#[test]
fn more_shards_than_rays_is_refused() {
    let cfg = TrainConfig { shards: 100, ..TrainConfig::preset("smoke").unwrap() };
    assert!(cfg.validate().is_err());
}
