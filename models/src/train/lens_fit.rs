//! `kernel.lens_fit`: the thin lens fitted by a run of its own (under `run_dir/lens-fit`,
//! resumable like any run), then held fixed while a second run trains the fields; and
//! `kernel.lens_fit.hold`, which keeps a learned lens's CoC scale at its start for the first
//! steps while the fields and the focus form, so c does not follow the early blurry fields.

use std::path::Path;

use candle_core::backprop::GradStore;
use candle_core::Device;

use crate::config::TrainConfig;
use crate::data::Dataset;
use crate::error::Result;
use crate::kernel::BlurKernel;

use super::trainer::Trainer;
use super::{train_run, TrainProgress, TrainSummary, LENS_FIT_DIR};

/// Fit the lens with `fit_cfg` (from `cfg.lens_fit_run()`), then train `cfg`'s fields with that
/// lens held. Progress, `stop_after` and the summary's steps count both runs: the fit's first.
pub(super) fn train_with_lens_fit(
    dataset: &Dataset,
    cfg: &TrainConfig,
    mut fit_cfg: TrainConfig,
    run_dir: &Path,
    device: &Device,
    on_progress: &mut dyn FnMut(&TrainProgress),
) -> Result<TrainSummary> {
    let fit_steps = fit_cfg.iterations;
    let total = cfg.total_steps();
    let stop = cfg.stop_after.unwrap_or(usize::MAX).min(total);
    fit_cfg.stop_after = Some(stop.min(fit_steps));
    let fit = train_run(dataset, &fit_cfg, &run_dir.join(LENS_FIT_DIR), device, &mut |p| on_progress(&TrainProgress { iterations: total, stage: "lens", ..p.clone() }))?;
    let lens = match (&fit.lens, fit.completed) {
        (Some(lens), true) => lens.clone(),
        _ => return Ok(TrainSummary { iterations: total, model_dir: None, lens_fit_seconds: fit.seconds, ..fit }),
    };
    let mut main = cfg.clone();
    main.kernel.lens = Some(lens.clone());
    main.kernel.lens_fit.steps = 0;
    main.stop_after = Some(stop - fit_steps);
    let mut s = train_run(dataset, &main, run_dir, device, &mut |p| on_progress(&TrainProgress { step: p.step + fit_steps, iterations: total, ..p.clone() }))?;
    // Steps count over both runs, as the progress does: the fit's, then the fields' run's.
    s.step += fit_steps;
    s.iterations = total;
    s.resumed_from = s.resumed_from.map(|r| r + fit_steps).or(fit.resumed_from);
    s.lens = Some(lens);
    s.lens_fit_seconds = fit.seconds;
    s.seconds += fit.seconds;
    s.steps_run += fit.steps_run;
    s.seconds_per_step = if s.steps_run > 0 { s.seconds / s.steps_run as f64 } else { 0.0 };
    s.nonfinite_events += fit.nonfinite_events;
    Ok(s)
}

impl Trainer<'_> {
    /// Drop the gradient of the learned lens's CoC scale while `step` is inside
    /// `kernel.lens_fit.hold` (a held lens has no variable to drop).
    pub(super) fn hold_lens_scale(&self, grads: &mut GradStore, step: usize) {
        if let (Some(BlurKernel::ThinLens(k)), true) = (&self.model.kernel, step < self.cfg.kernel.lens_fit.hold) {
            grads.remove(k.coc_param());
        }
    }
}
