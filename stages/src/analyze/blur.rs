//! A defocus estimate from the frames alone: the gradient ratio of two re-blurs at edges.
//!
//! A step edge blurred by a Gaussian of σ keeps, after a further blur of σₐ, a peak gradient
//! ∝ 1/√(σ² + σₐ²); the ratio of the peak gradients after two re-blurs σₐ < σ_b is
//! R = √(σ² + σ_b²) / √(σ² + σₐ²), which gives σ without knowing the edge's contrast. Per
//! 16-px tile, σ is solved from the median R over its strongest edge pixels (non-maximum
//! suppressed gradient above half the tile's peak). The edge σ of a sharp frame (antialiasing and
//! the texture's own softness) is taken off in quadrature, and what remains is scaled to a
//! circle-of-confusion radius: [`SHARP_EDGE_SIGMA`] and [`COC_PER_SIGMA`] were fitted on
//! `d2rf synth` scenes of seeds 1 and 2 (`--blur 0, 2, 4, 8`) against the ground-truth CoC
//! (aperture · focal · |1/z − 1/z_f|) of the same tiles; `tests/analyze.rs` checks other seeds.

use ndarray::Array2;

/// Tile side (px): the blur is measured per tile, since defocus varies with depth.
pub const TILE: usize = 16;
/// Edge σ (px) of a sharp synthetic frame, removed in quadrature.
pub const SHARP_EDGE_SIGMA: f64 = 0.75;
/// CoC radius (px) per unit of defocus edge σ (a disk of radius r is about a Gaussian of r/2;
/// neighbouring texture edges shrink the measured σ further).
pub const COC_PER_SIGMA: f64 = 2.7;
/// Light pre-smoothing against 8-bit noise, and the two re-blurs.
const PRE_SIGMA: f32 = 0.5;
const SIGMA_A: f32 = 0.7;
const SIGMA_B: f32 = 1.4;
/// A tile needs a gradient peak of at least this (intensity in [0, 1] per px) to be measured.
const MIN_PEAK_GRADIENT: f32 = 0.02;

/// The CoC radius (px) of every tile of a gray frame (row-major tiles, `None` where a tile has
/// too little texture to measure).
pub fn tile_coc(gray: &Array2<f32>) -> Vec<Option<f64>> {
    let base = gaussian(gray, PRE_SIGMA);
    let (g, gx, gy) = gradient(&base);
    let (ga, _, _) = gradient(&gaussian(&base, SIGMA_A));
    let (gb, _, _) = gradient(&gaussian(&base, SIGMA_B));
    let (h, w) = g.dim();
    let mut out = Vec::new();
    for y0 in (0..h.saturating_sub(TILE - 1)).step_by(TILE) {
        for x0 in (0..w.saturating_sub(TILE - 1)).step_by(TILE) {
            let peak = (y0..y0 + TILE).flat_map(|y| (x0..x0 + TILE).map(move |x| (y, x))).map(|p| g[p]).fold(0.0, f32::max);
            if peak < MIN_PEAK_GRADIENT {
                out.push(None);
                continue;
            }
            let mut ratios: Vec<f64> = Vec::new();
            for y in y0..y0 + TILE {
                for x in x0..x0 + TILE {
                    if g[(y, x)] > 0.5 * peak && is_ridge(&g, gx[(y, x)], gy[(y, x)], y, x) {
                        ratios.push(ga[(y, x)] as f64 / (gb[(y, x)] as f64).max(1e-6));
                    }
                }
            }
            if ratios.len() < 3 {
                out.push(None);
                continue;
            }
            let r = median(&mut ratios).max(1.0001);
            let (sa, sb) = (SIGMA_A as f64, SIGMA_B as f64);
            let sigma2 = ((sb * sb - r * r * sa * sa) / (r * r - 1.0)).max(0.0);
            out.push(Some(COC_PER_SIGMA * (sigma2 - SHARP_EDGE_SIGMA * SHARP_EDGE_SIGMA).max(0.0).sqrt()));
        }
    }
    out
}

/// Whether the gradient at (y, x) is a maximum along its own direction (non-maximum suppression).
fn is_ridge(g: &Array2<f32>, gx: f32, gy: f32, y: usize, x: usize) -> bool {
    let (h, w) = g.dim();
    let a = gy.atan2(gx);
    let (dx, dy) = (a.cos().round() as isize, a.sin().round() as isize);
    let at = |sy: isize, sx: isize| {
        let yy = (y as isize + sy).clamp(0, h as isize - 1) as usize;
        let xx = (x as isize + sx).clamp(0, w as isize - 1) as usize;
        g[(yy, xx)]
    };
    g[(y, x)] >= at(dy, dx) && g[(y, x)] > at(-dy, -dx)
}

/// Gradient magnitude and components by central differences (0 on the border).
fn gradient(img: &Array2<f32>) -> (Array2<f32>, Array2<f32>, Array2<f32>) {
    let (h, w) = img.dim();
    let (mut gx, mut gy) = (Array2::zeros((h, w)), Array2::zeros((h, w)));
    for y in 0..h {
        for x in 1..w.saturating_sub(1) {
            gx[(y, x)] = (img[(y, x + 1)] - img[(y, x - 1)]) / 2.0;
        }
    }
    for y in 1..h.saturating_sub(1) {
        for x in 0..w {
            gy[(y, x)] = (img[(y + 1, x)] - img[(y - 1, x)]) / 2.0;
        }
    }
    let g = ndarray::Zip::from(&gx).and(&gy).map_collect(|a: &f32, b: &f32| a.hypot(*b));
    (g, gx, gy)
}

/// Separable Gaussian blur of σ (px), edges mirrored.
pub fn gaussian(img: &Array2<f32>, sigma: f32) -> Array2<f32> {
    let k = (3.0 * sigma).ceil() as isize;
    let mut taps: Vec<f32> = (-k..=k).map(|i| (-(i * i) as f32 / (2.0 * sigma * sigma)).exp()).collect();
    let sum: f32 = taps.iter().sum();
    taps.iter_mut().for_each(|t| *t /= sum);
    let (h, w) = img.dim();
    let mirror = |i: isize, n: usize| -> usize {
        let n = n as isize;
        let i = if i < 0 { -i - 1 } else if i >= n { 2 * n - i - 1 } else { i };
        i.clamp(0, n - 1) as usize
    };
    let mut rows = Array2::<f32>::zeros((h, w));
    for y in 0..h {
        for x in 0..w {
            rows[(y, x)] = taps.iter().enumerate().map(|(j, t)| t * img[(y, mirror(x as isize + j as isize - k, w))]).sum();
        }
    }
    let mut out = Array2::<f32>::zeros((h, w));
    for y in 0..h {
        for x in 0..w {
            out[(y, x)] = taps.iter().enumerate().map(|(j, t)| t * rows[(mirror(y as isize + j as isize - k, h), x)]).sum();
        }
    }
    out
}

/// The median (sorts `v`); 0 for an empty slice.
pub fn median(v: &mut [f64]) -> f64 {
    quantile(v, 0.5)
}

/// The q-quantile by linear interpolation (sorts `v`), as numpy's default; 0 for an empty slice.
pub fn quantile(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let pos = q.clamp(0.0, 1.0) * (v.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    v[lo] + (v[hi] - v[lo]) * (pos - lo as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A sharp vertical step reads below the sharp threshold (1.5 px); the same step blurred by a
    /// Gaussian of σ = 2 px (about a disk of radius 4 px) reads several px.
    #[test]
    fn a_blurred_step_reads_more_blur_than_a_sharp_one() {
        let step = Array2::from_shape_fn((48, 48), |(_, x)| if x % 24 < 12 { 0.2f32 } else { 0.8 });
        let sharp: Vec<f64> = tile_coc(&step).into_iter().flatten().collect();
        let blurred: Vec<f64> = tile_coc(&gaussian(&step, 2.0)).into_iter().flatten().collect();
        let (s, b) = (median(&mut sharp.clone()), median(&mut blurred.clone()));
        assert!(s < crate::analyze::AnalyzeParams::default().sharp_below_px && b > 3.0, "sharp {s:.2} px, blurred {b:.2} px");
    }
}
