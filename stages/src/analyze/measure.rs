//! The clip's measurements, each from its upstream artifacts: defocus from the frames, the lens
//! from the frames' blur against the depth, motion from the masks and the flow, camera parallax
//! from the sfm result, redundancy from the flow.

use std::path::Path;

use d2rf_pipeline::StageError;
use ndarray::{Array2, Array3};
use serde::{Deserialize, Serialize};
use serde_json::Value;

use super::blur::{self, quantile};
use super::lens::LensEstimate;
use crate::common::arrays::stem;
use crate::common::pose_files::PosesArtifact;
use crate::depth::DepthArtifact;
use crate::flow::FlowArtifact;
use crate::masks::MasksArtifact;
use crate::frames::FramesIndex;

/// How blurred the frames are, as a CoC radius (px).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Defocus {
    /// The 90th percentile of the tiles' CoC over the measured frames: the clip's strong blur.
    pub blur_px: f64,
    /// Each measured frame's 90th percentile.
    pub per_frame_px: Vec<f64>,
    /// How much a tile's blur changes over the clip (the median over tile positions of the
    /// 90th − 10th percentile over time): large for a focus pull.
    pub variation_px: f64,
    pub frames_measured: usize,
    pub tiles_measured: usize,
}

/// How much of the scene moves.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Motion {
    /// Mean fraction of moving pixels (the masks), over the frames.
    pub moving_fraction: f64,
    /// The largest fraction of any one frame.
    pub max_frame_moving_fraction: f64,
    /// Median |flow| of the moving pixels minus that of the static ones, median over the frames
    /// with moving pixels (px per frame; None without any).
    pub mover_flow_px: Option<f64>,
}

/// How much the camera translates for the scene's depth.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    /// Camera path extent / median scene depth (the sfm result's, else from the cameras' bounds).
    pub baseline_ratio: Option<f64>,
    /// The sfm's rotation-only check: residual (px) of a pure rotation fitted to the matches.
    pub rotation_residual_px: Option<f64>,
    /// `colmap` or `import`.
    pub source: Option<String>,
}

/// Near-duplicate neighbours.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Redundancy {
    /// Median |forward flow| of each neighbouring pair (px).
    pub pair_flow_px: Vec<f64>,
    /// Pairs whose median flow is below the params' `duplicate_below_px`.
    pub near_duplicate_pairs: usize,
}

/// A frame as grey levels in [0, 1], (height, width): what the blur estimate reads.
pub fn gray(path: &Path) -> Result<Array2<f32>, StageError> {
    let img = image::open(path).map_err(|e| StageError::input(path, format!("unreadable image: {e}")))?.to_luma32f();
    let (w, h) = img.dimensions();
    Ok(Array2::from_shape_vec((h as usize, w as usize), img.into_raw()).expect("w·h pixels"))
}

/// The tiles' CoC radius ([`blur::tile_coc`]) of up to `max_frames` evenly spaced frames, with
/// each frame's position in the index.
pub fn frame_tiles(frames_dir: &Path, index: &FramesIndex, max_frames: usize) -> Result<Vec<(usize, Vec<Option<f64>>)>, StageError> {
    let step = index.frames.len().div_ceil(max_frames.max(1)).max(1);
    index.frames.iter().enumerate().step_by(step).map(|(i, f)| Ok((i, blur::tile_coc(&gray(&frames_dir.join(&f.file))?)))).collect()
}

/// The blur of the measured frames' tiles ([`frame_tiles`]).
pub fn defocus(tiles: &[(usize, Vec<Option<f64>>)]) -> Defocus {
    let per_frame: Vec<&[Option<f64>]> = tiles.iter().map(|(_, t)| t.as_slice()).collect();
    let mut all: Vec<f64> = per_frame.iter().flat_map(|t| t.iter().flatten()).copied().collect();
    let per_frame_px = per_frame.iter().map(|t| quantile(&mut t.iter().flatten().copied().collect::<Vec<_>>(), 0.9)).collect();
    let tiles = per_frame.first().map_or(0, |t| t.len());
    let mut spreads: Vec<f64> = (0..tiles)
        .filter_map(|j| {
            let mut v: Vec<f64> = per_frame.iter().filter_map(|t| t.get(j).copied().flatten()).collect();
            (v.len() >= 3).then(|| quantile(&mut v, 0.9) - quantile(&mut v, 0.1))
        })
        .collect();
    Defocus {
        blur_px: quantile(&mut all, 0.9),
        per_frame_px,
        variation_px: quantile(&mut spreads, 0.5),
        frames_measured: per_frame.len(),
        tiles_measured: all.len(),
    }
}

/// The thin lens of the measured frames' tiles against the depth artifact's disparity (in the
/// sfm's scale; δ = `near` · disparity), the tiles with moving pixels left out
/// ([`super::lens`]), frames without a depth map measure nothing; `None` where too few tiles
/// remain.
pub fn lens(tiles: &[(usize, Vec<Option<f64>>)], index: &FramesIndex, depth_dir: &Path, masks_dir: &Path, near: f64) -> Result<Option<LensEstimate>, StageError> {
    let (w, h) = (index.width as usize, index.height as usize);
    let tiles_x = w / blur::TILE;
    let mut frames = Vec::new();
    let positions: Vec<usize> = tiles.iter().map(|(i, _)| *i).collect();
    for (i, t) in tiles {
        let name = stem(&index.frames[*i].file);
        let path = DepthArtifact(depth_dir).disparity(&name);
        if !path.exists() {
            // A frame the depth stage has no map for (one SfM did not register) measures nothing.
            frames.push(Vec::new());
            continue;
        }
        let disparity: Array2<f32> = ndarray_npy::read_npy(&path).map_err(|e| StageError::input(&path, format!("unreadable .npy: {e}")))?;
        if disparity.dim() != (h, w) {
            return Err(StageError::input(&path, format!("disparity of {}×{}, frames of {w}×{h}", disparity.dim().1, disparity.dim().0)));
        }
        let mask_path = MasksArtifact(masks_dir).mask(&name);
        let moving = if mask_path.exists() { read_mask(&mask_path)? } else { vec![false; w * h] };
        if moving.len() != w * h {
            return Err(StageError::input(&mask_path, format!("{} pixels, frames of {w}×{h}", moving.len())));
        }
        let mut pairs = Vec::new();
        for (j, coc) in t.iter().enumerate() {
            let Some(coc) = coc else { continue };
            let (y0, x0) = ((j / tiles_x) * blur::TILE, (j % tiles_x) * blur::TILE);
            let pixels = || (y0..y0 + blur::TILE).flat_map(move |y| (x0..x0 + blur::TILE).map(move |x| (y, x)));
            if pixels().any(|(y, x)| moving[y * w + x]) {
                continue;
            }
            let mut d: Vec<f64> = pixels().map(|p| disparity[p] as f64).filter(|v| v.is_finite()).collect();
            if !d.is_empty() {
                pairs.push((near * blur::median(&mut d), *coc));
            }
        }
        frames.push(pairs);
    }
    Ok(super::lens::fit(&frames, &positions, index.width))
}

fn read_flow(path: &Path) -> Result<Array3<f32>, StageError> {
    ndarray_npy::read_npy(path).map_err(|e| StageError::input(path, format!("unreadable .npy: {e}")))
}

fn read_mask(path: &Path) -> Result<Vec<bool>, StageError> {
    let img = image::open(path).map_err(|e| StageError::input(path, format!("unreadable mask: {e}")))?.to_luma8();
    Ok(img.into_raw().into_iter().map(|v| v > 127).collect())
}

/// Moving fraction from the masks, and how much faster than the background the movers' flow is;
/// the near-duplicate pairs from the same flows.
pub fn motion_and_redundancy(index: &FramesIndex, flow_dir: &Path, masks_dir: &Path, duplicate_below_px: f64) -> Result<(Motion, Redundancy), StageError> {
    let (mut fractions, mut mover_flow, mut pair_flow) = (Vec::new(), Vec::new(), Vec::new());
    for f in &index.frames {
        let name = stem(&f.file);
        let mask_path = MasksArtifact(masks_dir).mask(&name);
        let mask = if mask_path.exists() { Some(read_mask(&mask_path)?) } else { None };
        if let Some(m) = &mask {
            fractions.push(m.iter().filter(|&&b| b).count() as f64 / m.len().max(1) as f64);
        }
        let flow_path = FlowArtifact(flow_dir).fwd(&name);
        if !flow_path.exists() {
            continue;
        }
        let flow = read_flow(&flow_path)?;
        let mag: Vec<f64> = flow.outer_iter().flat_map(|row| row.outer_iter().map(|v| (v[0] as f64).hypot(v[1] as f64)).collect::<Vec<_>>()).collect();
        pair_flow.push(quantile(&mut mag.clone(), 0.5));
        if let Some(m) = mask.filter(|m| m.len() == mag.len()) {
            let (mut moving, mut still): (Vec<f64>, Vec<f64>) = (Vec::new(), Vec::new());
            for (v, b) in mag.iter().zip(&m) {
                if *b { moving.push(*v) } else { still.push(*v) }
            }
            if moving.len() * 100 >= m.len() && !still.is_empty() {
                mover_flow.push(quantile(&mut moving, 0.5) - quantile(&mut still, 0.5));
            }
        }
    }
    let mean = |v: &[f64]| if v.is_empty() { 0.0 } else { v.iter().sum::<f64>() / v.len() as f64 };
    let motion = Motion {
        moving_fraction: mean(&fractions),
        max_frame_moving_fraction: fractions.iter().copied().fold(0.0, f64::max),
        mover_flow_px: (!mover_flow.is_empty()).then(|| quantile(&mut mover_flow, 0.5)),
    };
    let near_duplicate_pairs = pair_flow.iter().filter(|&&v| v < duplicate_below_px).count();
    Ok((motion, Redundancy { pair_flow_px: pair_flow, near_duplicate_pairs }))
}

/// The parallax of the sfm result: its baseline ratio and rotation-only check, or for imported
/// cameras the path extent over the median of the bounds' geometric means.
pub fn camera(sfm_dir: &Path) -> Result<Camera, StageError> {
    let summary: Value = match std::fs::read_to_string(sfm_dir.join("summary.json")) {
        Ok(text) => serde_json::from_str(&text).unwrap_or(Value::Null),
        Err(_) => Value::Null,
    };
    let baseline_ratio = match summary.get("baseline_ratio").and_then(Value::as_f64) {
        Some(r) => Some(r),
        None => {
            let cams = PosesArtifact(sfm_dir).cameras().map_err(|e| StageError::input(&e.path, &e.message))?;
            let c = cams.centres();
            let n = c.len().max(1) as f64;
            let mean = [0, 1, 2].map(|k| c.iter().map(|p| p[k]).sum::<f64>() / n);
            let extent = 2.0 * c.iter().map(|p| (0..3).map(|k| (p[k] - mean[k]).powi(2)).sum::<f64>().sqrt()).fold(0.0, f64::max);
            let mut depths: Vec<f64> = cams.bounds.iter().flatten().map(|b| (b[0] * b[1]).max(0.0).sqrt()).collect();
            let depth = quantile(&mut depths, 0.5);
            (depth > 0.0).then(|| extent / depth)
        }
    };
    Ok(Camera {
        baseline_ratio,
        rotation_residual_px: summary.pointer("/parallax/rotation_residual_px").and_then(Value::as_f64),
        source: summary.get("source").and_then(Value::as_str).map(str::to_string),
    })
}
