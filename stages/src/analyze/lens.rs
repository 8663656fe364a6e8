//! The thin lens from the frames' blur against their depth, before any training.
//!
//! A thin lens blurs a point at normalised disparity δ = near/z into a circle of radius
//! c·|δ − δ_t| (px), where c is the lens's CoC scale and δ_t the frame's focus (the model's
//! thin-lens kernel has the same two parameters). Per 16-px tile the frames
//! give the radius ([`super::blur::tile_coc`]) and the depth artifact the disparity (its median
//! over the tile, times the sfm's nearest bound, so δ is free of the reconstruction's scale);
//! tiles on movers (the masks) are left out, as their depth is the least sure. c and every
//! frame's δ_t are the least absolute deviations fit of those pairs: for each c of a log-spaced
//! grid, each frame's best δ_t on a grid of [0, 1]; the c whose frames fit best.
//!
//! The train stage holds this lens (`kernel.lens_fit.hold_estimate`) or starts its lens fit from
//! this c, instead of the preset's fixed start, which is far from most lenses (a start too low is
//! never recovered: the fit follows the blurry early fields down).

use serde::{Deserialize, Serialize};

/// Fewer measured tiles than this (over all frames) give no estimate.
pub const MIN_TILES: usize = 40;
/// The grids searched: c from `C_MIN` to `C_MAX` px in steps of `C_COARSE`, then around the best
/// in steps of `C_FINE`; δ_t in steps of `FOCUS_STEP`.
const C_MIN: f64 = 0.5;
const C_MAX: f64 = 400.0;
const C_COARSE: f64 = 1.1;
const C_FINE: f64 = 1.005;
const FOCUS_STEP: f64 = 0.005;

/// The lens the frames' blur and depth imply.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LensEstimate {
    /// The CoC scale c, px of frames `width` wide.
    pub coc_px: f64,
    pub width: u32,
    /// The measured frames' positions in the frames index, and their δ_t.
    pub frames: Vec<usize>,
    pub focus: Vec<f64>,
    /// Tiles fitted, and their median |measured − fitted| radius (px).
    pub tiles: usize,
    pub residual_px: f64,
}

/// One frame's tiles: (δ, measured CoC radius px).
pub type FrameTiles = Vec<(f64, f64)>;

/// The sum of |y − c·|δ − f|| over a frame's tiles at its best focus f, and that focus.
fn best_focus(tiles: &[(f64, f64)], c: f64) -> (f64, f64) {
    let steps = (1.0 / FOCUS_STEP).round() as usize;
    (0..=steps)
        .map(|k| {
            let f = k as f64 * FOCUS_STEP;
            (tiles.iter().map(|&(d, y)| (y - c * (d - f).abs()).abs()).sum::<f64>(), f)
        })
        .min_by(|a, b| a.0.total_cmp(&b.0))
        .unwrap_or((0.0, 0.5))
}

impl LensEstimate {
    /// δ_t at each of `positions` in the frames index: a measured frame's own, linear between
    /// measured frames, the nearest one's outside them.
    pub fn focus_at(&self, positions: &[usize]) -> Vec<f64> {
        positions
            .iter()
            .map(|&p| {
                let k = self.frames.partition_point(|&f| f < p);
                match (k.checked_sub(1), self.frames.get(k)) {
                    (_, Some(&f)) if f == p => self.focus[k],
                    (Some(a), Some(&b)) => {
                        let t = (p - self.frames[a]) as f64 / (b - self.frames[a]) as f64;
                        self.focus[a] * (1.0 - t) + self.focus[k] * t
                    }
                    (Some(a), None) => self.focus[a],
                    (None, _) => self.focus.first().copied().unwrap_or(0.5),
                }
            })
            .collect()
    }
}

/// The least absolute deviations lens of the tiles of the frames at `positions` in the frames
/// index; `None` with fewer than [`MIN_TILES`] tiles.
pub fn fit(frames: &[FrameTiles], positions: &[usize], width: u32) -> Option<LensEstimate> {
    let tiles: usize = frames.iter().map(Vec::len).sum();
    if tiles < MIN_TILES {
        return None;
    }
    // A coarse grid over the whole range, then a fine one around its best.
    let search = |from: f64, to: f64, ratio: f64| {
        let mut best: Option<(f64, f64)> = None;
        let mut c = from;
        while c <= to {
            let cost: f64 = frames.iter().map(|t| best_focus(t, c).0).sum();
            if best.is_none_or(|(b, _)| cost < b) {
                best = Some((cost, c));
            }
            c *= ratio;
        }
        best.map(|(_, c)| c)
    };
    let coarse = search(C_MIN, C_MAX, C_COARSE)?;
    let c = search(coarse / C_COARSE, coarse * C_COARSE, C_FINE)?;
    let focus: Vec<f64> = frames.iter().map(|t| best_focus(t, c).1).collect();
    let mut residuals: Vec<f64> = frames.iter().zip(&focus).flat_map(|(t, &f)| t.iter().map(move |&(d, y)| (y - c * (d - f).abs()).abs())).collect();
    let residual_px = super::blur::median(&mut residuals);
    Some(LensEstimate { coc_px: c, width, frames: positions.to_vec(), focus, tiles, residual_px })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Tiles of a lens (c, focus per frame) at disparities spread over the scene, with the
    /// measurement's error: every fifth tile off by a lot, the rest by ±10 %.
    fn tiles(c: f64, focus: &[f64]) -> Vec<FrameTiles> {
        focus
            .iter()
            .enumerate()
            .map(|(i, &f)| {
                (0..40)
                    .map(|k| {
                        let d = 0.05 + 0.9 * ((k * 7 + i * 3) % 40) as f64 / 40.0;
                        let y = c * (d - f).abs();
                        (d, if k % 5 == 0 { y * 2.5 + 3.0 } else { y * (1.0 + 0.1 * ((k % 3) as f64 - 1.0)) })
                    })
                    .collect()
            })
            .collect()
    }

    #[test]
    fn the_fit_finds_the_lens_through_outliers() {
        let focus = [0.8, 0.7, 0.6, 0.5, 0.4, 0.35];
        for c in [3.0, 8.5, 40.0] {
            let e = fit(&tiles(c, &focus), &[0, 2, 4, 6, 8, 10], 192).unwrap();
            assert!((e.coc_px / c - 1.0).abs() < 0.06, "c {} for {c}", e.coc_px);
            for (got, want) in e.focus.iter().zip(focus) {
                assert!((got - want).abs() < 0.03, "focus {got} for {want}");
            }
            assert_eq!((e.tiles, e.width), (240, 192));
        }
    }

    #[test]
    fn too_few_tiles_give_no_estimate() {
        assert!(fit(&[vec![(0.5, 2.0); MIN_TILES - 1]], &[0], 192).is_none());
    }

    #[test]
    fn the_focus_of_unmeasured_frames_is_interpolated() {
        let e = LensEstimate { coc_px: 5.0, width: 192, frames: vec![2, 4, 8], focus: vec![0.8, 0.6, 0.4], tiles: 100, residual_px: 0.5 };
        let f = e.focus_at(&[0, 2, 3, 4, 6, 8, 11]);
        let want = [0.8, 0.8, 0.7, 0.6, 0.5, 0.4, 0.4];
        assert!(f.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-12), "{f:?}");
    }
}
