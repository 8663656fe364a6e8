//! The train stage's priors made from a synth scene's ground truth, at the frames a run chose: the
//! `gt-priors` variant of `d2rf bench suite --stages model` trains on them in place of the
//! estimated depth, flow and masks, so a run's gap to the oracle splits into what the priors cost
//! and what the model costs.
//!
//! Written in the stages' artifact formats (see `d2rf_stages::{depth, flow, masks}`), resampled to
//! the frames artifact's size (bilinear; flow vectors scaled with it, masks thresholded at ½):
//! - `depth/depth/NNNNNN.npy`: disparity 1/z (the depth term is scale-shift invariant), and
//!   `depth/confidence/NNNNNN.npy` all ones;
//! - `flow/flow/NNNNNN_{fwd,bwd}.npy` (H×W×2, px) and `_{fwd,bwd}_mask.png`: 255 where the forward
//!   and backward flows agree to `CONSISTENT_PX` (the true flows disagree at occlusions);
//! - `masks/masks/NNNNNN.png` (255 = moving) and `masks/summary.json` (`moving_fraction`).

use std::path::{Path, PathBuf};

use d2rf_pipeline::StageError;
use d2rf_stages::common::arrays::stem;
use d2rf_stages::depth::DepthArtifact;
use d2rf_stages::flow::FlowArtifact;
use d2rf_stages::frames::FramesIndex;
use d2rf_stages::masks::MasksArtifact;
use ndarray::{Array2, Array3};
use serde_json::json;

/// A pixel's forward flow and the backward flow where it lands sum to at most this (px of the
/// frames) where both see the same surface.
pub const CONSISTENT_PX: f32 = 1.0;

/// One scene image sampled at the centre of output pixel (x, y) of a `w`×`h` grid (bilinear,
/// clamped at the borders).
fn sample(a: &Array3<f32>, x: f32, y: f32, c: usize) -> f32 {
    let (h, w, _) = a.dim();
    let (x, y) = (x.clamp(0.0, (w - 1) as f32), y.clamp(0.0, (h - 1) as f32));
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (fx, fy) = (x - x0 as f32, y - y0 as f32);
    let top = a[[y0, x0, c]] * (1.0 - fx) + a[[y0, x1, c]] * fx;
    let bottom = a[[y1, x0, c]] * (1.0 - fx) + a[[y1, x1, c]] * fx;
    top * (1.0 - fy) + bottom * fy
}

/// `a` (H×W×C) resampled to `w`×`h` (pixel centres aligned), each channel times `scale[c]`.
fn resize(a: &Array3<f32>, w: usize, h: usize, scale: &[f32]) -> Array3<f32> {
    let (sh, sw, ch) = a.dim();
    let (rx, ry) = (sw as f32 / w as f32, sh as f32 / h as f32);
    Array3::from_shape_fn((h, w, ch), |(y, x, c)| sample(a, (x as f32 + 0.5) * rx - 0.5, (y as f32 + 0.5) * ry - 0.5, c) * scale[c])
}

fn read<D: ndarray::Dimension>(path: &Path) -> Result<ndarray::Array<f32, D>, StageError>
where
    ndarray::Array<f32, D>: ndarray_npy::ReadNpyExt,
{
    ndarray_npy::read_npy(path).map_err(|e| StageError::input(path, format!("unreadable .npy: {e}")))
}

fn write_npy<A: ndarray_npy::WritableElement, D: ndarray::Dimension>(path: &Path, a: &ndarray::Array<A, D>) -> Result<(), StageError> {
    mkdir(path.parent().expect("a file in a folder"))?;
    ndarray_npy::write_npy(path, a).map_err(|e| StageError::input(path, format!("cannot write: {e}")))
}

fn mkdir(d: &Path) -> Result<(), StageError> {
    std::fs::create_dir_all(d).map_err(|e| StageError::io(format!("creating {}", d.display()), e))
}

fn write_gray(path: &Path, w: usize, h: usize, v: Vec<u8>) -> Result<(), StageError> {
    mkdir(path.parent().expect("a file in a folder"))?;
    image::GrayImage::from_raw(w as u32, h as u32, v).expect("w·h values").save(path).map_err(|e| StageError::input(path, format!("cannot write: {e}")))
}

/// 255 where `fwd` (frame i → j) and `bwd` (j → i) at the pixel it lands on cancel out.
fn consistency(fwd: &Array3<f32>, bwd: &Array3<f32>) -> Vec<u8> {
    let (h, w, _) = fwd.dim();
    let mut out = Vec::with_capacity(w * h);
    for y in 0..h {
        for x in 0..w {
            let (u, v) = (fwd[[y, x, 0]], fwd[[y, x, 1]]);
            let (qx, qy) = (x as f32 + u, y as f32 + v);
            let inside = qx >= 0.0 && qy >= 0.0 && qx <= (w - 1) as f32 && qy <= (h - 1) as f32;
            let ok = inside && (u + sample(bwd, qx, qy, 0)).hypot(v + sample(bwd, qx, qy, 1)) <= CONSISTENT_PX;
            out.push(if ok { 255 } else { 0 });
        }
    }
    out
}

/// Writes the ground-truth depth, flow and masks of `scene` for the frames of the `frames`
/// artifact into `out/{depth,flow,masks}`; returns those three folders. A flow is written for a
/// pair of frames that are neighbours in the scene (source indices i and i + 1) only, as the
/// scene has no other.
pub fn write(scene: &Path, frames: &Path, out: &Path) -> Result<[PathBuf; 3], StageError> {
    let index = FramesIndex::read(frames)?;
    let (w, h) = (index.width as usize, index.height as usize);
    let dirs = [out.join("depth"), out.join("flow"), out.join("masks")];
    let (depth, flow, masks) = (DepthArtifact(&dirs[0]), FlowArtifact(&dirs[1]), MasksArtifact(&dirs[2]));
    let src = |what: &str, i: u64, ext: &str| scene.join(format!("gt/{what}/{i:06}.{ext}"));
    let flows = |i: u64| -> Result<Option<(Array3<f32>, Array3<f32>)>, StageError> {
        let (f, b) = (src("flow_fwd", i, "npy"), src("flow_bwd", i + 1, "npy"));
        if !(f.exists() && b.exists()) {
            return Ok(None);
        }
        let (f, b): (Array3<f32>, Array3<f32>) = (read(&f)?, read(&b)?);
        let scale = [w as f32 / f.dim().1 as f32, h as f32 / f.dim().0 as f32];
        Ok(Some((resize(&f, w, h, &scale), resize(&b, w, h, &scale))))
    };
    let mut moving = Vec::new();
    for (k, rec) in index.frames.iter().enumerate() {
        let (name, i) = (stem(&rec.file), rec.source_index);
        let z: Array2<f32> = read(&src("depth", i, "npy"))?;
        // Disparity resampled (not depth: a far sky averaged with a near edge is no depth at all).
        let disparity = z.mapv(|v| 1.0 / v.max(1e-6)).insert_axis(ndarray::Axis(2));
        write_npy(&depth.disparity(&name), &resize(&disparity, w, h, &[1.0]).remove_axis(ndarray::Axis(2)))?;
        write_npy(&depth.confidence(&name), &Array2::<f32>::ones((h, w)))?;
        let path = src("masks_left", i, "png");
        let m = image::open(&path).map_err(|e| StageError::input(&path, format!("unreadable image: {e}")))?.to_luma32f();
        let m = Array3::from_shape_vec((m.height() as usize, m.width() as usize, 1), m.into_raw()).expect("h·w values");
        let m: Vec<u8> = resize(&m, w, h, &[1.0]).iter().map(|&v| if v > 0.5 { 255 } else { 0 }).collect();
        moving.push(m.iter().filter(|&&v| v > 0).count() as f64 / m.len() as f64);
        write_gray(&masks.mask(&name), w, h, m)?;
        let next = index.frames.get(k + 1).filter(|n| n.source_index == i + 1);
        if let (Some(next), Some((f, b))) = (next, flows(i)?) {
            let next_name = stem(&next.file);
            write_gray(&flow.fwd_mask(&name), w, h, consistency(&f, &b))?;
            write_gray(&flow.bwd_mask(&next_name), w, h, consistency(&b, &f))?;
            write_npy(&flow.fwd(&name), &f)?;
            write_npy(&flow.bwd(&next_name), &b)?;
        }
    }
    for d in &dirs {
        mkdir(d)?;
    }
    let path = dirs[0].join("summary.json");
    // Disparity in the cameras' scale, as the classical method's (what analyze's lens estimate needs).
    std::fs::write(&path, json!({"method": "ground-truth", "ground_truth": scene}).to_string()).map_err(|e| StageError::io(format!("writing {}", path.display()), e))?;
    let fraction = if moving.is_empty() { 0.0 } else { moving.iter().sum::<f64>() / moving.len() as f64 };
    let summary = json!({"ground_truth": scene, "moving_fraction": fraction});
    let path = dirs[2].join("summary.json");
    std::fs::write(&path, summary.to_string()).map_err(|e| StageError::io(format!("writing {}", path.display()), e))?;
    Ok(dirs)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resizing_keeps_a_constant_flow_in_the_new_pixels() {
        let a = Array3::from_shape_fn((108, 192, 2), |(_, _, c)| if c == 0 { 6.0 } else { -3.0 });
        let r = resize(&a, 160, 90, &[160.0 / 192.0, 90.0 / 108.0]);
        assert_eq!(r.dim(), (90, 160, 2));
        assert!(r.iter().step_by(2).all(|&v| (v - 5.0).abs() < 1e-5) && r.iter().skip(1).step_by(2).all(|&v| (v + 2.5).abs() < 1e-5));
    }

    #[test]
    fn a_ramp_resamples_at_the_pixel_centres() {
        // Values = source x: output pixel x of a half-size grid sits at source x 2x + 0.5.
        let a = Array3::from_shape_fn((4, 8, 1), |(_, x, _)| x as f32);
        let r = resize(&a, 4, 2, &[1.0]);
        assert_eq!(r.iter().copied().collect::<Vec<_>>(), vec![0.5, 2.5, 4.5, 6.5, 0.5, 2.5, 4.5, 6.5]);
    }

    #[test]
    fn flows_that_cancel_are_consistent_and_an_occluded_pixel_is_not() {
        let fwd = Array3::from_shape_fn((6, 10, 2), |(_, _, c)| if c == 0 { 2.0 } else { 0.0 });
        let mut bwd = fwd.mapv(|v| -v);
        // Where pixel (y 3, x 4) lands, the backward flow goes elsewhere: an occlusion.
        bwd[[3, 6, 0]] = 3.0;
        let m = consistency(&fwd, &bwd);
        assert_eq!(m[3 * 10 + 4], 0);
        assert_eq!(m[10 + 4], 255);
        // Pixels whose flow leaves the frame are not consistent.
        assert_eq!(m[9], 0);
    }
}
