//! Scores a run's intermediate artifacts against a synth scene's ground truth: camera poses (ATE
//! after Sim(3) alignment, as a fraction of the path length; focal error), depth (disparity AbsRel
//! after per-frame scale and shift), flow (EPE, with and without the consistency mask) and motion
//! masks (IoU). Each part is scored when both the artifact and its ground truth exist.

use std::collections::BTreeMap;
use std::path::Path;

use glam::DVec3;
use ndarray::Array2;
use serde::Serialize;

use super::{depth_absrel_scale_shift, flow_epe, mask_iou, read_mask, read_npy2, read_npy3, ate_sim3, Result};
use d2rf_stages::common::cameras::Cameras;
use d2rf_stages::common::pose_files::PosesArtifact;
use d2rf_stages::depth::DepthArtifact;
use d2rf_stages::flow::FlowArtifact;
use d2rf_stages::masks::MasksArtifact;

#[derive(Debug, Clone, Default, Serialize)]
pub struct RunScores {
    pub poses: Option<PoseScore>,
    /// Mean over frames of the disparity AbsRel (per-frame scale+shift to the true disparity 1/z).
    pub depth_absrel: Option<f64>,
    /// Mean EPE (px) of the forward flows; and over the consistency-masked pixels.
    pub flow_epe: Option<f64>,
    pub flow_epe_consistent: Option<f64>,
    /// Mean IoU of the motion masks over the frames whose ground truth has moving pixels.
    pub mask_iou: Option<f64>,
    pub notes: Vec<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct PoseScore {
    pub registered: usize,
    pub frames: usize,
    pub ate: f64,
    /// ATE ÷ ground-truth path length.
    pub ate_fraction: f64,
    /// |f − f_gt| / f_gt at the scene's resolution.
    pub focal_error: f64,
}

fn stem(p: &str) -> String {
    Path::new(p).file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default()
}

fn mean(v: &[f64]) -> Option<f64> {
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

/// `artifact(stage)` gives a stage's current artifact directory, if any; `scene` is a synth folder.
pub fn evaluate_run(artifact: &dyn Fn(&str) -> Option<std::path::PathBuf>, scene: &Path) -> Result<RunScores> {
    let mut s = RunScores::default();
    // The run's frames are a renumbered subsample of the scene's: matched by source index.
    let names = super::align::scene_names(artifact("frames").as_deref());
    let gt_cams = Cameras::read_transforms(&scene.join("transforms.json")).ok();
    if let (Some(dir), Some(gt)) = (artifact("poses"), &gt_cams) {
        if let Ok(est) = PosesArtifact(&dir).cameras() {
            let gt_by_name: std::collections::HashMap<String, [f64; 3]> =
                gt.frames.iter().map(|f| (stem(&f.file_path), [f.c2w[0][3], f.c2w[1][3], f.c2w[2][3]])).collect();
            let (mut e, mut g) = (Vec::new(), Vec::new());
            for f in &est.frames {
                if let Some(p) = gt_by_name.get(super::align::scene_name(&names, &stem(&f.file_path))) {
                    e.push(DVec3::new(f.c2w[0][3], f.c2w[1][3], f.c2w[2][3]));
                    g.push(DVec3::from_array(*p));
                }
            }
            if e.len() >= 3 {
                let (ate, frac) = ate_sim3(&e, &g)?;
                let f_est = est.fx * gt.width as f64 / est.width as f64;
                s.poses = Some(PoseScore { registered: e.len(), frames: gt.frames.len(), ate, ate_fraction: frac, focal_error: (f_est - gt.fx).abs() / gt.fx });
            } else {
                s.notes.push(format!("poses: only {} cameras match the scene's frames", e.len()));
            }
        }
    }
    // (the run's name, the scene's) of every frame both have.
    let pairs: Vec<(String, String)> = if names.is_empty() {
        gt_cams.as_ref().map(|c| c.frames.iter().map(|f| (stem(&f.file_path), stem(&f.file_path))).collect()).unwrap_or_default()
    } else {
        names.iter().map(|(a, b)| (a.clone(), b.clone())).collect()
    };
    let mut unscored: BTreeMap<&str, (usize, String)> = BTreeMap::new();
    let mut size_differs = |what: &'static str, n: &str, pred: (usize, usize), gt: (usize, usize)| {
        let e = unscored.entry(what).or_insert((0, format!("{n} is {pred:?}, its ground truth {gt:?}")));
        e.0 += 1;
    };
    if let Some(dir) = artifact("depth") {
        let mut v = Vec::new();
        for (n, g) in &pairs {
            let (p, g) = (DepthArtifact(&dir).disparity(n), scene.join(format!("gt/depth/{g}.npy")));
            if p.exists() && g.exists() {
                let (pred, z) = (read_npy2(&p)?, read_npy2(&g)?);
                if pred.dim() != z.dim() {
                    size_differs("depth", n, pred.dim(), z.dim());
                    continue;
                }
                let disp: Array2<f32> = z.mapv(|z| if z > 0.0 && z.is_finite() { 1.0 / z } else { f32::NAN });
                v.push(depth_absrel_scale_shift(pred.view(), disp.view(), None)?);
            }
        }
        s.depth_absrel = mean(&v);
    }
    if let Some(dir) = artifact("flow") {
        let (mut all, mut masked) = (Vec::new(), Vec::new());
        for (n, g) in &pairs {
            let (p, g) = (FlowArtifact(&dir).fwd(n), scene.join(format!("gt/flow_fwd/{g}.npy")));
            if p.exists() && g.exists() {
                let (pred, gt) = (read_npy3(&p)?, read_npy3(&g)?);
                if pred.dim() != gt.dim() {
                    size_differs("flow", n, (pred.dim().0, pred.dim().1), (gt.dim().0, gt.dim().1));
                    continue;
                }
                all.push(flow_epe(pred.view(), gt.view(), None)?);
                let m = FlowArtifact(&dir).fwd_mask(n);
                if m.exists() {
                    let mask = read_mask(&m)?;
                    if mask.iter().any(|&b| b) {
                        masked.push(flow_epe(pred.view(), gt.view(), Some(mask.view()))?);
                    }
                }
            }
        }
        s.flow_epe = mean(&all);
        s.flow_epe_consistent = mean(&masked);
    }
    if let Some(dir) = artifact("masks") {
        let mut v = Vec::new();
        for (n, g) in &pairs {
            let (p, g) = (MasksArtifact(&dir).mask(n), scene.join(format!("gt/masks_left/{g}.png")));
            if p.exists() && g.exists() {
                let (pred, gt) = (read_mask(&p)?, read_mask(&g)?);
                if pred.dim() != gt.dim() {
                    size_differs("masks", n, pred.dim(), gt.dim());
                } else if gt.iter().any(|&b| b) {
                    v.push(mask_iou(pred.view(), gt.view())?);
                }
            }
        }
        s.mask_iou = mean(&v);
    }
    for (what, (count, example)) in unscored {
        s.notes.push(format!("{what}: {count} frame(s) at another size than the ground truth (e.g. {example}); not scored"));
    }
    if !scene.join("gt/depth").exists() {
        s.notes.push("the scene has no gt/depth or gt/flow_* (the committed demo omits them: regenerate it with `d2rf synth`)".into());
    }
    Ok(s)
}

impl RunScores {
    pub fn to_table(&self) -> String {
        let f = |v: Option<f64>, d: usize| v.map(|x| format!("{x:.d$}")).unwrap_or_else(|| "-".into());
        let mut out = String::new();
        if let Some(p) = &self.poses {
            out += &format!("poses    {}/{} registered, ATE {:.4} ({:.2} % of the path), focal error {:.2} %\n", p.registered, p.frames, p.ate, 100.0 * p.ate_fraction, 100.0 * p.focal_error);
        }
        out += &format!("depth    disparity AbsRel {}\n", f(self.depth_absrel, 4));
        out += &format!("flow     EPE {} px, {} px where consistent\n", f(self.flow_epe, 3), f(self.flow_epe_consistent, 3));
        out += &format!("masks    IoU {}\n", f(self.mask_iou, 3));
        for n in &self.notes {
            out += &format!("note: {n}\n");
        }
        out
    }
}
