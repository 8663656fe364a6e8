//! Benchmarks of the priors (flow, depth, masks): time and error side by side, for `d2rf bench`.
//!
//! Each function drives the Python worker `bench_priors` and returns its JSON (`rows`) and a markdown
//! table. Data: Middlebury *Motorcycle* (scikit-image, offline; rectified, so GT flow is u = −d, v = 0),
//! synthetic scenes with ground truth (`opts.scenes` in the `d2rf synth` layout; when empty, small
//! scenes are generated at `opts.sizes`), and for masks optionally a real clip (`opts.video`, e.g.
//! `vtest.avi`) whose masks are saved as a PNG montage to look at. A `d2rf synth` folder is read as
//! is: frames/*.png, cameras from transforms.json, ground truth from gt/ (depth = z-depth,
//! flow_fwd i→i+1, masks_left). Each run writes `bench_<what>.json` and `bench_<what>.md` into `out_dir`.
//! Results and the commands that produced them: examples/bench/RESULTS.md ("Depth, flow and masks").

use std::path::{Path, PathBuf};

use d2rf_pipeline::{Progress, PythonEnv, StageError};
use serde_json::{json, Value};

use d2rf_stages::common::opencv::DisParams;
use d2rf_stages::common::params::{PlanFiles, StageParams};
use d2rf_stages::depth::DepthParams;
use d2rf_stages::flow::{flow_dis_default, FlowParams};
use d2rf_stages::masks::MasksParams;

/// What to measure on.
#[derive(Debug, Clone)]
pub struct PriorsBenchOptions {
    /// Synthetic scene directories (frames/, frames.json, transforms.json, gt/).
    pub scenes: Vec<PathBuf>,
    /// Sizes of generated scenes when `scenes` is empty.
    pub sizes: Vec<(u32, u32)>,
    /// Frames per generated scene.
    pub frames: u32,
    /// A real clip with a moving subject (masks bench only).
    pub video: Option<PathBuf>,
    /// Flow configurations to compare (empty = all of the worker's FLOW_CONFIGS: dis-medium (± fill),
    /// dis tuned (± fill; the flow stage's default is tuned + fill), deepflow, farneback).
    pub flow_methods: Vec<String>,
    /// Also measure on Middlebury Motorcycle (flow, depth).
    pub motorcycle: bool,
    /// Overrides of the stage params for the masks bench's runs and the depth bench: {"flow": {…},
    /// "depth": {…}, "masks": {…}}, each merged over the stage's own resolved defaults.
    pub stage_params: Value,
}

impl Default for PriorsBenchOptions {
    fn default() -> Self {
        PriorsBenchOptions {
            scenes: vec![],
            sizes: vec![(192, 108), (480, 270)],
            frames: 8,
            video: None,
            flow_methods: vec![],
            motorcycle: true,
            stage_params: json!({}),
        }
    }
}

/// A finished benchmark: the worker's JSON (`rows`, `table`) and the markdown table.
#[derive(Debug, Clone)]
pub struct PriorsBench {
    pub json: Value,
    pub table: String,
}

fn run(what: &str, env: &PythonEnv, progress: &Progress, out_dir: &Path, opts: &PriorsBenchOptions) -> Result<PriorsBench, StageError> {
    std::fs::create_dir_all(out_dir).map_err(|e| StageError::io(format!("creating {}", out_dir.display()), e))?;
    let mut params = json!({
        "what": what,
        "scenes": opts.scenes,
        "sizes": opts.sizes.iter().map(|(w, h)| [*w, *h]).collect::<Vec<_>>(),
        "frames": opts.frames,
        "video": opts.video,
        "methods": opts.flow_methods,
        "motorcycle": opts.motorcycle,
    });
    // The stage runs get each stage's own params as a plan without model files resolves them (the
    // defaults in one place: the params structs), with the overrides merged over them, so the bench
    // measures what a pipeline run computes.
    let over = |k: &str| opts.stage_params.get(k);
    params["flow"] = stage_params::<FlowParams>(over("flow"));
    params["depth"] = stage_params::<DepthParams>(over("depth"));
    params["masks"] = stage_params::<MasksParams>(over("masks"));
    params["dis_defaults"] = dis_defaults();
    let request = json!({
        "params": params,
        "inputs": {},
        "files": {},
        "out_dir": out_dir,
    });
    let json = env.run_worker("bench_priors", &request, progress, None)?;
    let table = json.get("table").and_then(Value::as_str).unwrap_or_default().to_string();
    Ok(PriorsBench { json, table })
}

/// A stage's default params, resolved as the plan resolves them without model files, with `over`
/// merged in.
fn stage_params<P: StageParams>(over: Option<&Value>) -> Value {
    let mut p = P::default();
    p.resolve(&PlanFiles::new()).expect("the defaults resolve without files");
    let mut v = p.to_json();
    if let Some(over) = over {
        merge(&mut v, over);
    }
    v
}

/// The stages' DIS settings, which the bench's own flow configurations start from: `plain` (depth's
/// and masks') and `flow` (the flow stage's).
pub(crate) fn dis_defaults() -> Value {
    json!({"plain": DisParams::default(), "flow": flow_dis_default()})
}

/// Merges `over` into `base`: objects key by key (recursively), anything else replaced.
fn merge(base: &mut Value, over: &Value) {
    match (base.as_object_mut(), over.as_object()) {
        (Some(b), Some(o)) => {
            for (k, v) in o {
                match b.get_mut(k) {
                    Some(slot) => merge(slot, v),
                    None => {
                        b.insert(k.clone(), v.clone());
                    }
                }
            }
        }
        _ => *base = over.clone(),
    }
}

/// Flow EPE and seconds per pair on Motorcycle and synthetic scenes, per flow configuration.
pub fn bench_flow(env: &PythonEnv, progress: &Progress, out_dir: &Path, opts: &PriorsBenchOptions) -> Result<PriorsBench, StageError> {
    run("flow", env, progress, out_dir, opts)
}

/// Classical depth AbsRel (after per-frame scale and shift of the disparity) and seconds per frame on
/// synthetic scenes and Motorcycle (with OpenCV SGBM on the rectified pair as the anchor).
pub fn bench_depth(env: &PythonEnv, progress: &Progress, out_dir: &Path, opts: &PriorsBenchOptions) -> Result<PriorsBench, StageError> {
    run("depth", env, progress, out_dir, opts)
}

/// Mask IoU against synthetic GT, seconds per frame of flow, depth and masks; masks on a real clip.
pub fn bench_masks(env: &PythonEnv, progress: &Progress, out_dir: &Path, opts: &PriorsBenchOptions) -> Result<PriorsBench, StageError> {
    run("masks", env, progress, out_dir, opts)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overrides_merge_over_the_stage_defaults() {
        let mut base = serde_json::to_value(DepthParams::default()).unwrap();
        merge(&mut base, &json!({"median_px": 0.0, "dis": {"patch_size": 6}, "offsets": [1]}));
        let d = DepthParams::default();
        assert_eq!(base["median_px"], json!(0.0));
        assert_eq!(base["offsets"], json!([1]));
        assert_eq!(base["dis"]["patch_size"], json!(6));
        assert_eq!(base["dis"]["patch_stride"], json!(d.dis.patch_stride), "the rest of dis stays");
        assert_eq!(base["fuse_quantile"], json!(d.fuse_quantile));
        let p: DepthParams = serde_json::from_value(base).expect("still a DepthParams");
        p.validate().unwrap();
    }
}
