//! Occlusion-aware layered gather defocus (the paper's eqs. 4–6).
//!
//! - CoC radius (eq. 4): γ = a·f·|1/z − 1/z_f|, with the aperture radius a in world units and the
//!   focal length f in pixels, so γ is in pixels.
//! - The layer stack of the ray caster (depth layers uniform in disparity, premultiplied colour and
//!   coverage per layer, occluded surfaces included) is blurred layer by layer with a disk of the
//!   layer's CoC radius (at the mean disparity of the surfaces in that layer, so a single plane is
//!   blurred with exactly its γ), and composited back to front with the blurred coverage; the
//!   result is normalised by the composited coverage, B = ψ(C)/ψ(1) (eq. 5).
//! - The disk kernel of radius γ has the antialiased weights w(dx, dy) = clamp(γ + 0.5 − √(dx² + dy²),
//!   0, 1), normalised to sum 1; γ < 0.5 is the identity. Outside the image counts as transparent.

use glam::Vec3;
use rayon::prelude::*;

use super::raster::LayerStack;

/// Circle-of-confusion radius in pixels (paper eq. 4).
pub fn coc_radius(aperture: f32, focal_px: f32, z: f32, z_focus: f32) -> f32 {
    coc_radius_disparity(aperture, focal_px, 1.0 / z, 1.0 / z_focus)
}

/// Eq. 4 written with disparities d = 1/z.
pub fn coc_radius_disparity(aperture: f32, focal_px: f32, disp: f32, disp_focus: f32) -> f32 {
    aperture * focal_px * (disp - disp_focus).abs()
}

/// The unnormalised weight of tap (dx, dy) of a disk of radius `radius`.
pub fn disk_weight(radius: f32, dx: i32, dy: i32) -> f32 {
    let r = ((dx * dx + dy * dy) as f32).sqrt();
    (radius.max(0.0) + 0.5 - r).clamp(0.0, 1.0)
}

#[derive(Debug, Clone)]
struct KernelRow {
    dy: i32,
    /// Taps of weight 1, an inclusive range of dx.
    core: Option<(i32, i32)>,
    /// Taps of fractional weight.
    frac: Vec<(i32, f32)>,
}

/// A disk kernel split into full-weight spans (summed with row prefix sums, O(radius) per pixel)
/// and the fractional taps of its antialiased rim.
#[derive(Debug, Clone)]
pub struct DiskKernel {
    pub radius: f32,
    rows: Vec<KernelRow>,
    norm: f64,
}

impl DiskKernel {
    pub fn new(radius: f32) -> Self {
        let radius = if radius.is_finite() { radius.clamp(0.0, 1000.0) } else { 0.0 };
        let r = (radius + 0.5).ceil() as i32;
        let mut rows = Vec::new();
        let mut norm = 0.0f64;
        for dy in -r..=r {
            let mut core: Option<(i32, i32)> = None;
            let mut frac = Vec::new();
            for dx in -r..=r {
                let w = disk_weight(radius, dx, dy);
                if w <= 0.0 {
                    continue;
                }
                norm += w as f64;
                if w >= 1.0 {
                    core = Some(match core {
                        None => (dx, dx),
                        Some((a, b)) => (a.min(dx), b.max(dx)),
                    });
                } else {
                    frac.push((dx, w));
                }
            }
            if core.is_some() || !frac.is_empty() {
                rows.push(KernelRow { dy, core, frac });
            }
        }
        DiskKernel { radius, rows, norm: norm.max(1e-30) }
    }

    /// True when the kernel is a single tap.
    pub fn is_identity(&self) -> bool {
        self.rows.len() == 1 && self.rows[0].core.map(|(a, b)| a == b).unwrap_or(self.rows[0].frac.len() == 1)
    }

    /// All taps (dx, dy, normalised weight).
    pub fn taps(&self) -> Vec<(i32, i32, f32)> {
        let mut out = Vec::new();
        for row in &self.rows {
            if let Some((a, b)) = row.core {
                for dx in a..=b {
                    out.push((dx, row.dy, (1.0 / self.norm) as f32));
                }
            }
            for &(dx, w) in &row.frac {
                out.push((dx, row.dy, (w as f64 / self.norm) as f32));
            }
        }
        out
    }
}

/// Convolves a 4-channel plane (w × h, row-major) with the disk; outside the image is zero.
pub fn blur_plane(plane: &[[f32; 4]], w: usize, h: usize, k: &DiskKernel) -> Vec<[f32; 4]> {
    if plane.len() != w * h {
        return plane.to_vec();
    }
    if k.is_identity() {
        return plane.to_vec();
    }
    // row prefix sums: prefix[y·(w+1) + x] = Σ_{x' < x} plane[y][x']
    let mut prefix = vec![[0.0f64; 4]; h * (w + 1)];
    for y in 0..h {
        let base = y * (w + 1);
        for x in 0..w {
            let p = plane[y * w + x];
            let prev = prefix[base + x];
            prefix[base + x + 1] =
                [prev[0] + p[0] as f64, prev[1] + p[1] as f64, prev[2] + p[2] as f64, prev[3] + p[3] as f64];
        }
    }
    let inv = 1.0 / k.norm;
    let (wi, hi) = (w as i32, h as i32);
    (0..h)
        .into_par_iter()
        .flat_map_iter(|y| {
            let prefix = &prefix;
            (0..w).map(move |x| {
                let mut acc = [0.0f64; 4];
                for row in &k.rows {
                    let yy = y as i32 + row.dy;
                    if yy < 0 || yy >= hi {
                        continue;
                    }
                    let yy = yy as usize;
                    if let Some((a, b)) = row.core {
                        let x0 = (x as i32 + a).clamp(0, wi) as usize;
                        let x1 = (x as i32 + b + 1).clamp(0, wi) as usize;
                        if x1 > x0 {
                            let p1 = prefix[yy * (w + 1) + x1];
                            let p0 = prefix[yy * (w + 1) + x0];
                            for c in 0..4 {
                                acc[c] += p1[c] - p0[c];
                            }
                        }
                    }
                    for &(dx, wt) in &row.frac {
                        let xx = x as i32 + dx;
                        if xx < 0 || xx >= wi {
                            continue;
                        }
                        let p = plane[yy * w + xx as usize];
                        for c in 0..4 {
                            acc[c] += wt as f64 * p[c] as f64;
                        }
                    }
                }
                [(acc[0] * inv) as f32, (acc[1] * inv) as f32, (acc[2] * inv) as f32, (acc[3] * inv) as f32]
            })
        })
        .collect()
}

/// Blurs every layer of `stack` with its radius (`radii[k]`, pixels) and composites them back to
/// front with their blurred coverage, normalised by the composited coverage (eq. 5).
pub fn layered_defocus(stack: &LayerStack, w: usize, h: usize, radii: &[f32]) -> Vec<Vec3> {
    let mut acc_c = vec![Vec3::ZERO; w * h];
    let mut acc_a = vec![0.0f32; w * h];
    for (k, plane) in stack.planes.iter().enumerate() {
        if plane.len() != w * h || plane.iter().all(|p| p[3] <= 0.0) {
            continue;
        }
        let kernel = DiskKernel::new(radii.get(k).copied().unwrap_or(0.0));
        let blurred = blur_plane(plane, w, h, &kernel);
        acc_c.par_iter_mut().zip(acc_a.par_iter_mut()).zip(blurred.par_iter()).for_each(|((c, a), p)| {
            let t = 1.0 - p[3];
            *c = *c * t + Vec3::new(p[0], p[1], p[2]);
            *a = *a * t + p[3];
        });
    }
    acc_c
        .into_iter()
        .zip(acc_a)
        .map(|(c, a)| if a > 1e-8 { (c / a).clamp(Vec3::ZERO, Vec3::ONE) } else { Vec3::ZERO })
        .collect()
}

/// The CoC radius of each layer of `stack` for aperture `a`, focal length `focal_px` and focus
/// disparity `disp_focus`, taken at the layer's mean surface disparity.
pub fn layer_radii(stack: &LayerStack, aperture: f32, focal_px: f32, disp_focus: f32) -> Vec<f32> {
    (0..stack.planes.len())
        .map(|k| coc_radius_disparity(aperture, focal_px, stack.mean_disparity(k), disp_focus))
        .collect()
}
