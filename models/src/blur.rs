//! The thin lens's blur integrated densely over the pixel grid (`kernel.aperture = "dense"`).
//!
//! K kernel rays per pixel sample the aperture disk sparsely, and a fixed K-point pattern cannot
//! reproduce a disk blur of fine texture (the learned aperture settles well below its true size).
//! Here a training batch is square patches of pinhole rays instead, and the blur
//! is formed on the pixel grid: every rendered pixel q spreads its colour over the antialiased
//! disk of its CoC radius r_q = c·|near/z̄_q − δ_t| (the thin lens of [`crate::kernel`], z̄ the
//! render's expected depth), with tap weights w_q(d) = clamp(r_q + 0.5 − |d|, 0, 1) / Σ_d clamp(…);
//! a supervised pixel p is Σ_q w_q(p − q) C_q / Σ_q w_q(p − q) over the in-image q within the
//! margin. That is the image formation of a disk-PSF camera for one surface per pixel (outside the
//! image counts as transparent, as in `synth::defocus`, which makes the bench's defocused frames
//! the same way). Each rendered ray serves every
//! supervised pixel its CoC reaches; the margin rays are rendered for colour and depth only, so
//! an 8² patch with a 6 px margin (20² rays) costs about what K = 5 kernel rays per pixel cost.
//! It is an option, not the default: it trains worse than the kernel rays.
//!
//! Patches are placed so that every pixel of the image is supervised equally often: the inner
//! (supervised) square may hang over the image edge, and the rendered square, clamped into the
//! image, always holds every in-image pixel within the margin of a supervised one.

use candle_core::Tensor;

use crate::error::Result;

/// Where the pixels of a batch of patches lie and which taps each supervised pixel gathers.
///
/// A batch's rows are [supervised pixels | `extra` rows the caller adds | margin pixels]: the
/// supervised pixels and the extra rows get every loss term, the margin pixels are rendered for
/// their colour and depth only (the blur's sources).
#[derive(Debug, Clone)]
pub struct PatchLayout {
    /// Image pixels (y·W + x) of the supervised rows.
    pub supervised: Vec<u32>,
    /// Image pixels of the margin rows (they follow `supervised.len() + extra` rows).
    pub margin_pixels: Vec<u32>,
    margin: usize,
    /// Tap distances |d| (taps with |d| < margin).
    tap_dist: Vec<f32>,
    /// Per supervised pixel and tap: the source's row, and 1 if it lies in the image.
    src: Vec<u32>,
    valid: Vec<f32>,
}

/// The taps (dx, dy) a CoC radius of at most `margin − 0.5` reaches.
fn taps(margin: usize) -> Vec<(i64, i64)> {
    let m = margin as i64;
    let mut t = Vec::new();
    for dy in -m..=m {
        for dx in -m..=m {
            if dx * dx + dy * dy < m * m {
                t.push((dx, dy));
            }
        }
    }
    t
}

/// A patch: its supervised square (clamped to the image) and the rendered square around it.
struct Placed {
    sup: (i64, i64, i64, i64), // x range, y range of the supervised pixels
    rendered: (i64, i64, i64, i64),
}

impl PatchLayout {
    /// Patches with a `margin` on a `width` × `height` image: `patches` are (x, y, side) of the
    /// supervised squares, the top-left corner in [−side + 1, size − 1] (clamped there); `extra`
    /// rows sit between the supervised and the margin rows.
    pub fn new(width: usize, height: usize, margin: usize, patches: &[(i64, i64, usize)], extra: usize) -> Self {
        let (w, h) = (width as i64, height as i64);
        let m = margin.max(1) as i64;
        let placed: Vec<Placed> = patches
            .iter()
            .map(|&(ix, iy, side)| {
                let p = side.max(1) as i64;
                let (qx, qy) = ((p + 2 * m).min(w), (p + 2 * m).min(h));
                let (ix, iy) = (ix.clamp(1 - p, w - 1), iy.clamp(1 - p, h - 1));
                let (x0, y0) = ((ix - m).clamp(0, w - qx), (iy - m).clamp(0, h - qy));
                Placed { sup: (ix.max(0), (ix + p).min(w), iy.max(0), (iy + p).min(h)), rendered: (x0, x0 + qx, y0, y0 + qy) }
            })
            .collect();
        let count = |r: &(i64, i64, i64, i64)| ((r.1 - r.0) * (r.3 - r.2)) as usize;
        let n_sup: usize = placed.iter().map(|p| count(&p.sup)).sum();
        let taps = taps(m as usize);
        let mut layout = PatchLayout {
            supervised: Vec::with_capacity(n_sup),
            margin_pixels: Vec::new(),
            margin: m as usize,
            tap_dist: taps.iter().map(|&(dx, dy)| ((dx * dx + dy * dy) as f32).sqrt()).collect(),
            src: Vec::new(),
            valid: Vec::new(),
        };
        for pl in &placed {
            let (x0, x1, y0, y1) = pl.rendered;
            let (sx0, sx1, sy0, sy1) = pl.sup;
            let inner = |x: i64, y: i64| (sx0..sx1).contains(&x) && (sy0..sy1).contains(&y);
            // The row of every rendered pixel of this patch.
            let first_sup = layout.supervised.len();
            let mut row = vec![0u32; ((x1 - x0) * (y1 - y0)) as usize];
            for y in y0..y1 {
                for x in x0..x1 {
                    let i = ((y - y0) * (x1 - x0) + (x - x0)) as usize;
                    if inner(x, y) {
                        row[i] = layout.supervised.len() as u32;
                        layout.supervised.push((y * w + x) as u32);
                    } else {
                        row[i] = (n_sup + extra + layout.margin_pixels.len()) as u32;
                        layout.margin_pixels.push((y * w + x) as u32);
                    }
                }
            }
            for k in first_sup..layout.supervised.len() {
                let (x, y) = (layout.supervised[k] as i64 % w, layout.supervised[k] as i64 / w);
                for &(dx, dy) in &taps {
                    let (sx, sy) = (x + dx, y + dy);
                    let inside = (0..w).contains(&sx) && (0..h).contains(&sy);
                    debug_assert!(!inside || ((x0..x1).contains(&sx) && (y0..y1).contains(&sy)));
                    layout.src.push(if inside { row[((sy - y0) * (x1 - x0) + (sx - x0)) as usize] } else { k as u32 });
                    layout.valid.push(if inside { 1.0 } else { 0.0 });
                }
            }
        }
        layout
    }

    /// The image pixel of every batch row, given the `extra` rows' pixels.
    #[cfg(test)]
    fn rows(&self, extra: &[u32]) -> Vec<u32> {
        [&self.supervised[..], extra, &self.margin_pixels[..]].concat()
    }

    /// The largest CoC radius the layout can express (the margin − ½).
    pub fn max_radius(&self) -> f32 {
        self.margin as f32 - 0.5
    }

    /// Blur the rendered patches. rgb (R, 3) and radius (R, 1) (CoC radii in pixels, clamped to
    /// [0, margin − ½]) of the batch's rows; returns the supervised pixels' colours (N, 3).
    pub fn blur(&self, rgb: &Tensor, radius: &Tensor) -> Result<Tensor> {
        let dev = rgb.device();
        let (n, t) = (self.supervised.len(), self.tap_dist.len());
        let r = radius.clamp(0f32, self.max_radius())?;
        let dist = Tensor::from_vec(self.tap_dist.clone(), (1, t), dev)?;
        // Σ_d clamp(r + ½ − |d|, 0, 1) of each rendered pixel's whole disk.
        let disk = |r: &Tensor| -> Result<Tensor> { Ok(r.affine(1.0, 0.5)?.broadcast_sub(&dist)?.clamp(0f32, 1f32)?) };
        let norm = disk(&r)?.sum_keepdim(1)?; // (R, 1)
        let src = Tensor::from_vec(self.src.clone(), n * t, dev)?;
        let valid = Tensor::from_vec(self.valid.clone(), (n, t), dev)?;
        let r_src = r.index_select(&src, 0)?.reshape((n, t))?;
        let norm_src = norm.index_select(&src, 0)?.reshape((n, t))?;
        let w = ((disk(&r_src)? * valid)? / norm_src)?; // (N, T)
        let c_src = rgb.index_select(&src, 0)?.reshape((n, t, 3))?;
        let num = c_src.broadcast_mul(&w.unsqueeze(2)?)?.sum(1)?;
        Ok(num.broadcast_div(&w.sum_keepdim(1)?)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// A gather over a 12 × 9 image from one patch that covers it, as a dense reference.
    fn reference(w: usize, h: usize, rgb: &[f32], radius: &[f32], x: usize, y: usize, margin: usize) -> [f32; 3] {
        let cap = margin as f32 - 0.5;
        let disk = |r: f32, d: f32| (r.clamp(0.0, cap) + 0.5 - d).clamp(0.0, 1.0);
        let norm = |r: f32| taps(margin).iter().map(|&(dx, dy)| disk(r, ((dx * dx + dy * dy) as f32).sqrt())).sum::<f32>();
        let (mut num, mut den) = ([0f32; 3], 0f32);
        for sy in 0..h {
            for sx in 0..w {
                let d = ((sx as f32 - x as f32).powi(2) + (sy as f32 - y as f32).powi(2)).sqrt();
                let q = sy * w + sx;
                let wt = disk(radius[q], d) / norm(radius[q]);
                for c in 0..3 {
                    num[c] += wt * rgb[q * 3 + c];
                }
                den += wt;
            }
        }
        num.map(|v| v / den)
    }

    /// Every pixel is supervised once by patches whose inner squares tile the image (edges
    /// included), and each blurred pixel equals the dense scatter-gather with the same disks.
    #[test]
    fn patch_blur_matches_a_dense_gather_up_to_the_image_edges() {
        let dev = Device::Cpu;
        let (w, h, inner, margin) = (12usize, 9usize, 4usize, 3usize);
        let rgb: Vec<f32> = (0..w * h * 3).map(|i| ((i * 37) % 101) as f32 / 100.0).collect();
        let radius: Vec<f32> = (0..w * h).map(|i| ((i * 13) % 7) as f32 * 0.45).collect();
        let patches: Vec<(i64, i64, usize)> = (0..3).flat_map(|j| (0..3).map(move |i| (i * 4, j * 4 - 1, inner))).collect();
        let layout = PatchLayout::new(w, h, margin, &patches, 2);
        let mut seen = layout.supervised.clone();
        seen.sort();
        assert_eq!(seen, (0..(w * h) as u32).collect::<Vec<_>>(), "each pixel supervised exactly once");
        let img = Tensor::from_vec(rgb.clone(), (w * h, 3), &dev).unwrap();
        let rad = Tensor::from_vec(radius.clone(), (w * h, 1), &dev).unwrap();
        let rows = layout.rows(&[5, 7]);
        let idx = Tensor::from_vec(rows.clone(), rows.len(), &dev).unwrap();
        let out: Vec<Vec<f32>> = layout.blur(&img.index_select(&idx, 0).unwrap(), &rad.index_select(&idx, 0).unwrap()).unwrap().to_vec2().unwrap();
        for (k, &px) in layout.supervised.iter().enumerate() {
            let px = px as usize;
            let want = reference(w, h, &rgb, &radius, px % w, px / w, margin);
            for c in 0..3 {
                assert!((out[k][c] - want[c]).abs() < 1e-5, "pixel {px} channel {c}: {} vs {}", out[k][c], want[c]);
            }
        }
    }

    /// Radius 0 is the identity; a constant image stays constant at any radius, edges included
    /// (the in-image taps are renormalised); the radius gets a gradient where the image has detail.
    #[test]
    fn patch_blur_identity_constancy_and_radius_gradient() {
        let dev = Device::Cpu;
        let (w, h) = (10usize, 10usize);
        let layout = PatchLayout::new(w, h, 4, &[(-2, 5, 6), (3, 0, 3)], 0);
        let rows = layout.rows(&[]);
        let r = rows.len();
        let idx = Tensor::from_vec(rows, r, &dev).unwrap();
        let rgb = idx.to_dtype(candle_core::DType::F32).unwrap().affine(0.01, 0.0).unwrap().unsqueeze(1).unwrap().repeat((1, 3)).unwrap();
        let sup = Tensor::arange(0u32, layout.supervised.len() as u32, &dev).unwrap();
        let zero = Tensor::zeros((r, 1), candle_core::DType::F32, &dev).unwrap();
        let diff = (layout.blur(&rgb, &zero).unwrap() - rgb.index_select(&sup, 0).unwrap()).unwrap().abs().unwrap().max_all().unwrap();
        assert!(diff.to_scalar::<f32>().unwrap() < 1e-6);
        let flat = Tensor::full(0.3f32, (r, 3), &dev).unwrap();
        let big = Tensor::full(3.2f32, (r, 1), &dev).unwrap();
        let v: Vec<f32> = layout.blur(&flat, &big).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert!(v.iter().all(|x| (x - 0.3).abs() < 1e-6));
        assert_eq!(layout.supervised.len(), 4 * 5 + 3 * 3, "the first patch hangs 2 columns over the left edge and 1 row over the bottom");
        let radius = Var::from_tensor(&Tensor::full(1.3f32, (r, 1), &dev).unwrap()).unwrap();
        let loss = layout.blur(&rgb, radius.as_tensor()).unwrap().sqr().unwrap().sum_all().unwrap();
        let g = loss.backward().unwrap().get(radius.as_tensor()).unwrap().abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(g > 1e-4, "radius gradient {g}");
    }
}
