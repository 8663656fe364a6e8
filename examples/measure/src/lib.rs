//! The measuring stick of d2rf, kept apart from what it measures: synthetic defocused scenes with
//! ground truth ([`synth`]), the metrics and a run's scores against a scene ([`eval`]), and the
//! benches of the priors, the poses and the suite (`bench_*`), and the priors made from a scene's
//! ground truth ([`gt_priors`]). It depends on the stages; the stages
//! never depend on it. Its Python workers (`bench_priors`, `synth_photos`, `common/synth.py`) ride in
//! the stages' worker package (`d2rf_stages::WORKERS`), the one package the binary embeds.

pub mod bench_analyze;
pub mod bench_poses;
pub mod bench_priors;
pub mod bench_suite;
pub mod eval;
pub mod gt_priors;
pub mod synth;
