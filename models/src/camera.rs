//! Cameras, pixel rays, scene normalisation and NDC.
//!
//! Conventions: camera-to-world 4×4 matrices in OpenGL axes (x right, y up, camera looks down −z),
//! row-major `c2w[row][col]`, as nerfstudio's `transforms.json`. Pixel (i, j) has its centre at
//! (i + 0.5, j + 0.5) in the same pixel coordinates as `cx`, `cy` (nerfstudio's convention).
//!
//! Training happens in a normalised world (LLFF): recentred to the average pose and scaled by
//! `sc = 1 / (percentile5(near) · 0.9)`, so the near plane of NDC (z = −1) lies in front of every
//! camera. `SceneNormalization` is stored with the model, so user cameras are given — and depths
//! come back — in the user's world frame.

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::error::Result;

pub type Mat4 = [[f32; 4]; 4];

/// A pinhole camera in the user's world frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    pub width: usize,
    pub height: usize,
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
    /// Camera-to-world, OpenGL axes.
    pub c2w: Mat4,
}

impl Camera {
    /// A `width`×`height` camera with intrinsics `k` at pose `c2w`.
    pub fn new(width: usize, height: usize, k: Intrinsics, c2w: Mat4) -> Self {
        Self { width, height, fx: k.fx, fy: k.fy, cx: k.cx, cy: k.cy, c2w }
    }

    pub fn intrinsics(&self) -> Intrinsics {
        Intrinsics { fx: self.fx, fy: self.fy, cx: self.cx, cy: self.cy }
    }
}

/// The fixed projective warp into normalised device coordinates (NDC) of forward-facing scenes,
/// defined once by the training camera (near plane at z = −near of the normalised world).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct NdcSpace {
    pub width: f32,
    pub height: f32,
    pub fx: f32,
    pub fy: f32,
    pub near: f32,
}

/// The similarity from the user's world to the normalised training world:
/// p_norm = scale · R_avgᵀ (p − c_avg).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneNormalization {
    /// The average camera-to-world pose (LLFF `poses_avg`) in the user's frame.
    pub avg_c2w: [[f64; 4]; 4],
    pub scale: f64,
    /// NDC is used (forward-facing video, the paper's setting). Without it rays are sampled
    /// linearly between `near` and `far` in the normalised world.
    pub ndc: Option<NdcSpace>,
    /// Normalised near/far bounds (used when `ndc` is `None`).
    pub near: f32,
    pub far: f32,
}

fn normalize3(v: [f64; 3]) -> [f64; 3] {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt().max(1e-12);
    [v[0] / n, v[1] / n, v[2] / n]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

/// Linear-interpolated percentile (numpy's default) of a non-empty slice.
pub fn percentile(values: &[f32], q: f64) -> f64 {
    let mut v: Vec<f64> = values.iter().map(|&x| x as f64).collect();
    v.sort_by(|a, b| a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal));
    if v.is_empty() {
        return f64::NAN;
    }
    let pos = q / 100.0 * (v.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = pos.ceil() as usize;
    v[lo] + (v[hi] - v[lo]) * (pos - lo as f64)
}

impl SceneNormalization {
    /// No recentring, no scaling.
    pub fn identity(ndc: Option<NdcSpace>, near: f32, far: f32) -> Self {
        let mut m = [[0.0; 4]; 4];
        for (i, row) in m.iter_mut().enumerate() {
            row[i] = 1.0;
        }
        Self { avg_c2w: m, scale: 1.0, ndc, near, far }
    }

    /// The depth range rays are sampled in: NDC depth [0, 1], or [near, far] without NDC.
    pub fn sample_range(&self) -> (f32, f32) {
        if self.ndc.is_some() { (0.0, 1.0) } else { (self.near, self.far) }
    }

    /// LLFF normalisation from the training poses and per-camera near bounds (and the global far).
    /// `ndc` is the training camera's NDC space (`near` = 1 as in the paper's code), or `None`.
    pub fn from_poses(poses: &[Mat4], nears: &[f32], far: f32, ndc: Option<NdcSpace>) -> Self {
        let n = poses.len().max(1) as f64;
        let mut center = [0.0f64; 3];
        let mut z = [0.0f64; 3];
        let mut up = [0.0f64; 3];
        for p in poses {
            for r in 0..3 {
                center[r] += p[r][3] as f64 / n;
                z[r] += p[r][2] as f64;
                up[r] += p[r][1] as f64;
            }
        }
        let vz = normalize3(z);
        let vx = normalize3(cross(up, vz));
        let vy = normalize3(cross(vz, vx));
        let mut avg = [[0.0; 4]; 4];
        for r in 0..3 {
            avg[r][0] = vx[r];
            avg[r][1] = vy[r];
            avg[r][2] = vz[r];
            avg[r][3] = center[r];
        }
        avg[3][3] = 1.0;
        let p5 = percentile(nears, 5.0);
        let scale = if p5.is_finite() && p5 > 0.0 { 1.0 / (p5 * 0.9) } else { 1.0 };
        let min_near = nears.iter().cloned().fold(f32::INFINITY, f32::min);
        Self { avg_c2w: avg, scale, ndc, near: (min_near as f64 * scale * 0.9) as f32, far: (far as f64 * scale) as f32 }
    }

    /// The size, in pixels of the training images, of the span the fields' grids cover: the NDC
    /// space's (which [`Self::cover_cameras`] may have widened past the image), else the image.
    pub fn grid_size(&self, width: usize, height: usize) -> (usize, usize) {
        match &self.ndc {
            Some(ndc) => ((ndc.width.round() as usize).max(width), (ndc.height.round() as usize).max(height)),
            None => (width, height),
        }
    }

    /// Widens the NDC space so that every ray of the cameras `c2ws` (user frame; `k`, `width` ×
    /// `height` pixels) stays inside x, y ∈ [−1, 1] at every NDC depth, by at most `max_factor`
    /// along each axis. The NDC box is the reference camera's frustum: a camera that pans
    /// or moves towards the scene sees past its sides, and a grid lookup there clamps to the
    /// edge (RESULTS.md, "NDC widening"). A widened space keeps the
    /// image's focal, so the same point lands at the same place, scaled by width / ndc.width.
    pub fn cover_cameras(&mut self, c2ws: &[Mat4], k: Intrinsics, (width, height): (usize, usize), max_factor: f32) {
        let Some(ndc) = self.ndc else { return };
        let (ax, ay) = (2.0 * ndc.fx as f64 / ndc.width as f64, 2.0 * ndc.fy as f64 / ndc.height as f64);
        let near = ndc.near as f64;
        let (mut ex, mut ey) = (1.0f64, 1.0f64);
        let border = (0..width).flat_map(|u| [(u, 0), (u, height - 1)]).chain((0..height).flat_map(|v| [(0, v), (width - 1, v)]));
        let border: Vec<(usize, usize)> = border.collect();
        for c2w in c2ws {
            let m = self.normalize_c2w(c2w);
            for &(u, v) in &border {
                let dc = [((u as f32 + 0.5 - k.cx) / k.fx) as f64, (-(v as f32 + 0.5 - k.cy) / k.fy) as f64, -1.0];
                let d: [f64; 3] = std::array::from_fn(|r| (0..3).map(|c| m[r][c] as f64 * dc[c]).sum());
                if d[2] > -1e-6 {
                    continue; // parallel to the image plane or facing away: ndc_rays clamps it
                }
                let t = -(near + m[2][3] as f64) / d[2];
                let (ox, oy) = (m[0][3] as f64 + t * d[0], m[1][3] as f64 + t * d[1]);
                // NDC x, y are linear in NDC depth along a ray: its extremes are at the near plane and at infinity.
                ex = ex.max((ax * ox / near).abs()).max((ax * d[0] / d[2]).abs());
                ey = ey.max((ay * oy / near).abs()).max((ay * d[1] / d[2]).abs());
            }
        }
        let f = |e: f64| e.min(max_factor as f64) as f32;
        self.ndc = Some(NdcSpace { width: ndc.width * f(ex), height: ndc.height * f(ey), ..ndc });
    }

    /// A user-frame camera-to-world → normalised camera-to-world.
    pub fn normalize_c2w(&self, c2w: &Mat4) -> Mat4 {
        let a = &self.avg_c2w;
        let mut out = [[0.0f32; 4]; 4];
        for r in 0..3 {
            for c in 0..4 {
                // R_avgᵀ · (M[:, c] − [c == 3]·c_avg)
                let mut s = 0.0f64;
                for k in 0..3 {
                    let m = c2w[k][c] as f64 - if c == 3 { a[k][3] } else { 0.0 };
                    s += a[k][r] * m;
                }
                out[r][c] = if c == 3 { (s * self.scale) as f32 } else { s as f32 };
            }
        }
        out[3][3] = 1.0;
        out
    }

    /// A normalised-world distance → user units.
    pub fn to_user_distance(&self, d: f32) -> f32 {
        (d as f64 / self.scale) as f32
    }
}

/// Rigid inverse of a camera-to-world matrix.
pub(crate) fn invert_rigid(m: &Mat4) -> Mat4 {
    let mut o = [[0.0f32; 4]; 4];
    for r in 0..3 {
        for c in 0..3 {
            o[r][c] = m[c][r];
        }
        o[r][3] = -(0..3).map(|k| m[k][r] * m[k][3]).sum::<f32>();
    }
    o[3][3] = 1.0;
    o
}

/// The centre of pixel `j` (row-major, `w` wide) in pixel coordinates.
pub(crate) fn pixel_centre(j: usize, w: usize) -> [f32; 2] {
    [(j % w) as f32 + 0.5, (j / w) as f32 + 0.5]
}

/// A 4×4 matrix as a (4, 4) tensor.
pub fn mat4_tensor(m: &Mat4, device: &Device) -> Result<Tensor> {
    let v: Vec<f32> = m.iter().flat_map(|r| r.iter().copied()).collect();
    Ok(Tensor::from_vec(v, (4, 4), device)?)
}

/// Pinhole intrinsics in pixels: focal lengths and principal point (`cx`, `cy` in the pixel
/// coordinates whose pixel centres lie at +0.5).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
}

/// Rays through pixel positions `pix` (N, 2) (already including the +0.5 centre and any kernel
/// offset), optionally with the origin shifted in the camera plane by `shift` (N, 2) — the
/// deformable kernel's ray-origin translation, pivoting through camera depth 1 (method-notes §4).
/// `c2w`: (4, 4) normalised camera-to-world. Returns world origins and directions, (N, 3) each.
pub fn camera_rays(pix: &Tensor, shift: Option<&Tensor>, k: Intrinsics, c2w: &Tensor) -> Result<(Tensor, Tensor)> {
    let n = pix.dim(0)?;
    let px = pix.narrow(1, 0, 1)?;
    let py = pix.narrow(1, 1, 1)?;
    let mut dx = px.affine(1.0 / k.fx as f64, -(k.cx / k.fx) as f64)?;
    let mut dy = py.affine(-1.0 / k.fy as f64, (k.cy / k.fy) as f64)?;
    let dz = Tensor::full(-1f32, (n, 1), pix.device())?;
    let o_cam = match shift {
        Some(s) => {
            let sx = s.narrow(1, 0, 1)?;
            let sy = s.narrow(1, 1, 1)?;
            dx = (dx - &sx)?;
            dy = (dy - &sy)?;
            Tensor::cat(&[sx, sy, dz.zeros_like()?], 1)?
        }
        None => Tensor::zeros((n, 3), pix.dtype(), pix.device())?,
    };
    let d_cam = Tensor::cat(&[dx, dy, dz], 1)?; // (N, 3)
    let rot_t = c2w.narrow(0, 0, 3)?.narrow(1, 0, 3)?.t()?; // (3, 3) = Rᵀ
    let trans = c2w.narrow(0, 0, 3)?.narrow(1, 3, 1)?.t()?; // (1, 3)
    let d = d_cam.matmul(&rot_t)?;
    let o = o_cam.matmul(&rot_t)?.broadcast_add(&trans)?;
    Ok((o, d))
}

/// Unit view directions (N, 3) of world directions (N, 3).
pub fn view_dirs(d: &Tensor) -> Result<Tensor> {
    let n = d.sqr()?.sum_keepdim(1)?.affine(1.0, 1e-12)?.sqrt()?;
    Ok(d.broadcast_div(&n)?)
}

/// Rays (N, 3) in the normalised world → NDC (nerf's `ndc_rays`). Rays are first moved to the
/// near plane z = −near. Numerics: `d_z` is clamped to ≤ −1e−6 so rays parallel to (or pointing
/// away from) the image plane stay finite; `o_z` is exactly −near after the shift.
pub fn ndc_rays(o: &Tensor, d: &Tensor, ndc: &NdcSpace) -> Result<(Tensor, Tensor)> {
    let near = ndc.near as f64;
    let dz = d.narrow(1, 2, 1)?.minimum(-1e-6)?;
    let oz = o.narrow(1, 2, 1)?;
    let t = (oz.affine(1.0, near)?.neg()? / &dz)?; // (N, 1)
    let ox = (o.narrow(1, 0, 1)? + d.narrow(1, 0, 1)?.mul(&t)?)?;
    let oy = (o.narrow(1, 1, 1)? + d.narrow(1, 1, 1)?.mul(&t)?)?;
    // o_z after the shift is −near: use the constant (avoids 0/0 for d_z ≈ 0).
    let ax = -2.0 * ndc.fx as f64 / ndc.width as f64;
    let ay = -2.0 * ndc.fy as f64 / ndc.height as f64;
    let inv_oz = -1.0 / near;
    let o0 = ox.affine(ax * inv_oz, 0.0)?;
    let o1 = oy.affine(ay * inv_oz, 0.0)?;
    let o2 = Tensor::full((1.0 + 2.0 * near * inv_oz) as f32, o0.shape(), o.device())?;
    let dxz = (d.narrow(1, 0, 1)? / &dz)?;
    let dyz = (d.narrow(1, 1, 1)? / &dz)?;
    let d0 = dxz.affine(ax, 0.0)?.sub(&ox.affine(ax * inv_oz, 0.0)?)?;
    let d1 = dyz.affine(ay, 0.0)?.sub(&oy.affine(ay * inv_oz, 0.0)?)?;
    let d2 = Tensor::full((-2.0 * near * inv_oz) as f32, o0.shape(), o.device())?;
    Ok((Tensor::cat(&[o0, o1, o2], 1)?, Tensor::cat(&[d0, d1, d2], 1)?))
}

/// Largest NDC depth `ndc_to_world` distinguishes: z_ndc = 0.99 is 200·near away. NSFF's
/// 1/(z − 1 + 1e−6) maps warped points at or past the far plane (scene flow is ±1 NDC) to ~1e6
/// or behind the camera, and the Euclidean smoothness loss then reaches 1e10 and swamps training.
pub const NDC_MAX_DEPTH: f64 = 0.99;

/// NDC points (…, 3) → normalised-world points (NSFF's NDC2Euclidean), with z_ndc clamped to
/// ≤ `NDC_MAX_DEPTH` so points at and beyond the far plane map far away but finite.
pub fn ndc_to_world(p: &Tensor, ndc: &NdcSpace) -> Result<Tensor> {
    let last = p.rank() - 1;
    let zn = p.narrow(last, 2, 1)?;
    let z = zn.minimum(NDC_MAX_DEPTH)?.affine(1.0, -1.0)?.recip()?.affine(2.0 * ndc.near as f64, 0.0)?;
    let x = p.narrow(last, 0, 1)?.mul(&z)?.affine(-(ndc.width / (2.0 * ndc.fx)) as f64, 0.0)?;
    let y = p.narrow(last, 1, 1)?.mul(&z)?.affine(-(ndc.height / (2.0 * ndc.fy)) as f64, 0.0)?;
    Ok(Tensor::cat(&[x, y, z], last)?)
}

/// Sample depths (N, S) in [0, 1] along NDC rays (or in [near, far] without NDC): bin centres at
/// test time, one uniform jitter per bin in training. `jitter` holds N·S numbers in [0, 1)
/// (None → fixed).
pub fn sample_depths(n: usize, s: usize, near: f32, far: f32, jitter: Option<&[f32]>, device: &Device) -> Result<Tensor> {
    let mut z = Vec::with_capacity(n * s);
    for r in 0..n {
        for i in 0..s {
            let u = match jitter {
                Some(j) => j[r * s + i],
                None => 0.5,
            };
            // Bins [i/S, (i+1)/S] ... but keep the first sample at the near plane at test time
            // like nerf's linspace: lerp between linspace(0,1,S) bin edges.
            let lo = if i == 0 { 0.0 } else { (i as f32 - 0.5) / (s as f32 - 1.0).max(1.0) };
            let hi = if i + 1 == s { 1.0 } else { (i as f32 + 0.5) / (s as f32 - 1.0).max(1.0) };
            let t = match jitter {
                Some(_) => lo + (hi - lo) * u,
                None => i as f32 / (s as f32 - 1.0).max(1.0),
            };
            z.push(near + (far - near) * t.clamp(0.0, 1.0));
        }
    }
    Ok(Tensor::from_vec(z, (n, s), device)?)
}

/// Points along rays: o, d (N, 3), z (N, S) -> (N, S, 3).
pub fn points_along(o: &Tensor, d: &Tensor, z: &Tensor) -> Result<Tensor> {
    let z3 = z.unsqueeze(2)?; // (N, S, 1)
    Ok(o.unsqueeze(1)?.broadcast_add(&d.unsqueeze(1)?.broadcast_mul(&z3)?)?)
}

/// Interval lengths (N, S): `z[i+1] − z[i]`, the last one 1e10, times ‖d‖.
pub fn intervals(z: &Tensor, d: &Tensor) -> Result<Tensor> {
    let (n, s) = z.dims2()?;
    let last = Tensor::full(1e10f32, (n, 1), z.device())?;
    let dz = if s > 1 {
        Tensor::cat(&[(z.narrow(1, 1, s - 1)? - z.narrow(1, 0, s - 1)?)?, last], 1)?
    } else {
        last
    };
    let norm = d.sqr()?.sum_keepdim(1)?.affine(1.0, 1e-12)?.sqrt()?;
    Ok(dz.broadcast_mul(&norm)?)
}
