//! Pure metric functions.
//!
//! Images are `ArrayView3<f32>` H×W×C with values in [0, 1] (data range 1); masks are
//! `ArrayView2<bool>` H×W. All sums are in f64.
//!
//! - [`psnr`] = scikit-image `peak_signal_noise_ratio(gt, x, data_range=1)`; masked: the MSE over
//!   the masked pixels (all channels), as D²RF's `eval.py`.
//! - [`ssim`] = scikit-image `structural_similarity(a, b, channel_axis=2, data_range=1)`: per
//!   channel a 7×7 uniform window (`scipy.ndimage.uniform_filter`, mode `reflect`), K1 = 0.01,
//!   K2 = 0.03, sample covariance (N/(N−1)), the map's mean after cropping (7−1)/2 = 3 pixels at
//!   each side, then the mean over channels. Masked: the mean of the (uncropped) SSIM map over the
//!   masked pixels and all channels, as D²RF's `eval.py`.

use glam::{DMat3, DQuat, DVec3};
use ndarray::{Array2, Array3, ArrayView2, ArrayView3, Axis};

use super::EvalError;

fn same_shape3(a: &ArrayView3<f32>, b: &ArrayView3<f32>) -> Result<(), EvalError> {
    if a.shape() != b.shape() {
        return Err(EvalError::Shape(format!("images differ in shape: {:?} vs {:?}", a.shape(), b.shape())));
    }
    if a.is_empty() {
        return Err(EvalError::Shape("empty image".into()));
    }
    Ok(())
}

fn check_mask(mask: &Option<ArrayView2<bool>>, h: usize, w: usize) -> Result<(), EvalError> {
    if let Some(m) = mask {
        if m.shape() != [h, w] {
            return Err(EvalError::Shape(format!("mask is {:?}, image is {h}x{w}", m.shape())));
        }
        if !m.iter().any(|&v| v) {
            return Err(EvalError::EmptyMask);
        }
    }
    Ok(())
}

/// Mean squared error over all pixels, or over the masked ones.
pub fn mse(a: ArrayView3<f32>, b: ArrayView3<f32>, mask: Option<ArrayView2<bool>>) -> Result<f64, EvalError> {
    same_shape3(&a, &b)?;
    let (h, w, c) = a.dim();
    check_mask(&mask, h, w)?;
    let mut sum = 0.0f64;
    let mut n = 0usize;
    for y in 0..h {
        for x in 0..w {
            if let Some(m) = &mask {
                if !m[[y, x]] {
                    continue;
                }
            }
            for k in 0..c {
                // difference and square in f32, accumulation in f64, as scikit-image does for f32
                let d = a[[y, x, k]] - b[[y, x, k]];
                sum += (d * d) as f64;
                n += 1;
            }
        }
    }
    Ok(sum / n as f64)
}

/// PSNR in dB with data range 1 (infinite for identical images).
pub fn psnr(a: ArrayView3<f32>, b: ArrayView3<f32>, mask: Option<ArrayView2<bool>>) -> Result<f64, EvalError> {
    let m = mse(a, b, mask)?;
    Ok(if m == 0.0 { f64::INFINITY } else { 10.0 * (1.0 / m).log10() })
}

/// scipy.ndimage.uniform_filter (size 7, mode 'reflect') of one channel, f64.
fn uniform7(img: &Array2<f64>) -> Array2<f64> {
    const R: isize = 3;
    let (h, w) = img.dim();
    let reflect = |i: isize, n: usize| -> usize {
        // scipy 'reflect': (d c b a | a b c d | d c b a), repeated for very small n
        let n = n as isize;
        let p = 2 * n;
        let mut j = i.rem_euclid(p);
        if j >= n {
            j = p - 1 - j;
        }
        j as usize
    };
    let mut tmp = Array2::<f64>::zeros((h, w));
    // along axis 0 first, then axis 1, as scipy does
    for y in 0..h {
        for x in 0..w {
            let mut s = 0.0;
            for d in -R..=R {
                s += img[[reflect(y as isize + d, h), x]];
            }
            tmp[[y, x]] = s / 7.0;
        }
    }
    let mut out = Array2::<f64>::zeros((h, w));
    for y in 0..h {
        for x in 0..w {
            let mut s = 0.0;
            for d in -R..=R {
                s += tmp[[y, reflect(x as isize + d, w)]];
            }
            out[[y, x]] = s / 7.0;
        }
    }
    out
}

/// The SSIM map (H×W×C) of scikit-image's `structural_similarity(..., full=True)` per channel.
pub fn ssim_map(a: ArrayView3<f32>, b: ArrayView3<f32>) -> Result<Array3<f64>, EvalError> {
    same_shape3(&a, &b)?;
    let (h, w, c) = a.dim();
    if h < 7 || w < 7 {
        return Err(EvalError::Shape(format!("SSIM needs images of at least 7x7, got {h}x{w}")));
    }
    let (k1, k2, range) = (0.01f64, 0.03f64, 1.0f64);
    let (c1, c2) = ((k1 * range).powi(2), (k2 * range).powi(2));
    let cov_norm = 49.0 / 48.0;
    let mut out = Array3::<f64>::zeros((h, w, c));
    for k in 0..c {
        let x = a.index_axis(Axis(2), k).mapv(|v| v as f64);
        let y = b.index_axis(Axis(2), k).mapv(|v| v as f64);
        let ux = uniform7(&x);
        let uy = uniform7(&y);
        let uxx = uniform7(&(&x * &x));
        let uyy = uniform7(&(&y * &y));
        let uxy = uniform7(&(&x * &y));
        for i in 0..h {
            for j in 0..w {
                let (mx, my) = (ux[[i, j]], uy[[i, j]]);
                let vx = cov_norm * (uxx[[i, j]] - mx * mx);
                let vy = cov_norm * (uyy[[i, j]] - my * my);
                let vxy = cov_norm * (uxy[[i, j]] - mx * my);
                let a1 = 2.0 * mx * my + c1;
                let a2 = 2.0 * vxy + c2;
                let b1 = mx * mx + my * my + c1;
                let b2 = vx + vy + c2;
                out[[i, j, k]] = (a1 * a2) / (b1 * b2);
            }
        }
    }
    Ok(out)
}

/// SSIM (see the module docs); 1.0 for identical images.
pub fn ssim(a: ArrayView3<f32>, b: ArrayView3<f32>, mask: Option<ArrayView2<bool>>) -> Result<f64, EvalError> {
    let map = ssim_map(a, b)?;
    let (h, w, c) = map.dim();
    check_mask(&mask, h, w)?;
    match mask {
        None => {
            let pad = 3;
            let mut total = 0.0;
            for k in 0..c {
                let mut s = 0.0;
                for i in pad..h - pad {
                    for j in pad..w - pad {
                        s += map[[i, j, k]];
                    }
                }
                total += s / ((h - 2 * pad) * (w - 2 * pad)) as f64;
            }
            Ok(total / c as f64)
        }
        Some(m) => {
            let mut s = 0.0;
            let mut n = 0usize;
            for i in 0..h {
                for j in 0..w {
                    if m[[i, j]] {
                        for k in 0..c {
                            s += map[[i, j, k]];
                            n += 1;
                        }
                    }
                }
            }
            Ok(s / n as f64)
        }
    }
}

/// A similarity transform gt ≈ s·R·est + t.
#[derive(Debug, Clone, Copy)]
pub struct Sim3 {
    pub scale: f64,
    pub rotation: DMat3,
    pub translation: DVec3,
}

impl Sim3 {
    pub fn apply(&self, p: DVec3) -> DVec3 {
        self.scale * (self.rotation * p) + self.translation
    }
}

/// Least-squares similarity alignment of `est` onto `gt` (Umeyama 1991). The rotation is found
/// with Horn's quaternion eigenvector, which gives the same optimum as Umeyama's SVD with its
/// reflection correction and stays well defined for collinear trajectories (a straight pan).
pub fn umeyama_sim3(est: &[DVec3], gt: &[DVec3]) -> Result<Sim3, EvalError> {
    if est.len() != gt.len() {
        return Err(EvalError::Shape(format!("{} estimated vs {} ground-truth positions", est.len(), gt.len())));
    }
    if est.len() < 2 {
        return Err(EvalError::Shape("Sim(3) alignment needs at least 2 positions".into()));
    }
    if est.iter().chain(gt).any(|p| !p.is_finite()) {
        return Err(EvalError::Shape("non-finite position".into()));
    }
    let n = est.len() as f64;
    let me = est.iter().copied().sum::<DVec3>() / n;
    let mg = gt.iter().copied().sum::<DVec3>() / n;
    // S[a][b] = Σ est_a · gt_b (centred)
    let mut s = [[0.0f64; 3]; 3];
    let mut var_e = 0.0;
    for (e, g) in est.iter().zip(gt) {
        let (e, g) = (*e - me, *g - mg);
        let (ea, ga) = (e.to_array(), g.to_array());
        for a in 0..3 {
            for b in 0..3 {
                s[a][b] += ea[a] * ga[b];
            }
        }
        var_e += e.length_squared();
    }
    if var_e <= 0.0 {
        return Err(EvalError::Shape("estimated positions are all identical".into()));
    }
    let [[sxx, sxy, sxz], [syx, syy, syz], [szx, szy, szz]] = s;
    let nmat = [
        [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
        [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
        [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
        [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
    ];
    let (vals, vecs) = jacobi_eigen4(nmat);
    let best = (0..4).max_by(|&a, &b| vals[a].total_cmp(&vals[b])).unwrap_or(0);
    let q = DQuat::from_xyzw(vecs[1][best], vecs[2][best], vecs[3][best], vecs[0][best]).normalize();
    let rotation = DMat3::from_quat(q);
    let mut num = 0.0;
    for (e, g) in est.iter().zip(gt) {
        num += (*g - mg).dot(rotation * (*e - me));
    }
    let scale = num / var_e;
    let translation = mg - scale * (rotation * me);
    Ok(Sim3 { scale, rotation, translation })
}

/// Eigen-decomposition of a symmetric 4×4 matrix by cyclic Jacobi rotations: (eigenvalues,
/// eigenvectors as the columns of the returned matrix).
#[allow(clippy::needless_range_loop)]
fn jacobi_eigen4(mut a: [[f64; 4]; 4]) -> ([f64; 4], [[f64; 4]; 4]) {
    let mut v = [[0.0; 4]; 4];
    for (i, row) in v.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    for _sweep in 0..64 {
        let off: f64 = (0..4).flat_map(|i| (0..4).filter(move |&j| j != i).map(move |j| (i, j))).map(|(i, j)| a[i][j] * a[i][j]).sum();
        let scale: f64 = (0..4).map(|i| a[i][i] * a[i][i]).sum::<f64>() + off;
        if off <= 1e-30 * scale.max(1e-300) {
            break;
        }
        for p in 0..4 {
            for q in p + 1..4 {
                if a[p][q].abs() < 1e-300 {
                    continue;
                }
                let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let t = if theta == 0.0 { 1.0 } else { t };
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for k in 0..4 {
                    let (akp, akq) = (a[k][p], a[k][q]);
                    a[k][p] = c * akp - s * akq;
                    a[k][q] = s * akp + c * akq;
                }
                for k in 0..4 {
                    let (apk, aqk) = (a[p][k], a[q][k]);
                    a[p][k] = c * apk - s * aqk;
                    a[q][k] = s * apk + c * aqk;
                }
                for row in v.iter_mut() {
                    let (vkp, vkq) = (row[p], row[q]);
                    row[p] = c * vkp - s * vkq;
                    row[q] = s * vkp + c * vkq;
                }
            }
        }
    }
    ([a[0][0], a[1][1], a[2][2], a[3][3]], v)
}

/// Absolute trajectory error after Sim(3) alignment of `est` onto `gt`: (RMSE of the position
/// residuals in gt units, that RMSE as a fraction of the gt path length).
pub fn ate_sim3(est: &[DVec3], gt: &[DVec3]) -> Result<(f64, f64), EvalError> {
    let sim = umeyama_sim3(est, gt)?;
    let sq: f64 = est.iter().zip(gt).map(|(e, g)| (sim.apply(*e) - *g).length_squared()).sum();
    let rmse = (sq / est.len() as f64).sqrt();
    let path: f64 = gt.windows(2).map(|w| (w[1] - w[0]).length()).sum();
    let frac = if path > 0.0 { rmse / path } else { f64::NAN };
    Ok((rmse, frac))
}

/// Depth AbsRel after least-squares scale and shift alignment of `pred` to `gt` (one frame):
/// (s, b) = argmin Σ (s·p + b − g)², then mean |s·p + b − g| / g over the valid pixels (`valid`,
/// and gt > 0, both finite).
pub fn depth_absrel_scale_shift(
    pred: ArrayView2<f32>,
    gt: ArrayView2<f32>,
    valid: Option<ArrayView2<bool>>,
) -> Result<f64, EvalError> {
    if pred.shape() != gt.shape() {
        return Err(EvalError::Shape(format!("depth maps differ in shape: {:?} vs {:?}", pred.shape(), gt.shape())));
    }
    if let Some(v) = &valid {
        if v.shape() != gt.shape() {
            return Err(EvalError::Shape(format!("valid mask is {:?}, depth is {:?}", v.shape(), gt.shape())));
        }
    }
    let ok = |i: usize, j: usize| -> bool {
        let (p, g) = (pred[[i, j]], gt[[i, j]]);
        p.is_finite() && g.is_finite() && g > 0.0 && valid.as_ref().map(|v| v[[i, j]]).unwrap_or(true)
    };
    let (h, w) = gt.dim();
    let (mut spp, mut sp, mut spg, mut sg, mut n) = (0.0f64, 0.0f64, 0.0f64, 0.0f64, 0.0f64);
    for i in 0..h {
        for j in 0..w {
            if ok(i, j) {
                let (p, g) = (pred[[i, j]] as f64, gt[[i, j]] as f64);
                spp += p * p;
                sp += p;
                spg += p * g;
                sg += g;
                n += 1.0;
            }
        }
    }
    if n == 0.0 {
        return Err(EvalError::EmptyMask);
    }
    let det = spp * n - sp * sp;
    let (s, b) = if det.abs() > 1e-12 * (spp * n).max(1e-300) {
        ((spg * n - sp * sg) / det, (spp * sg - sp * spg) / det)
    } else {
        (0.0, sg / n) // constant prediction: only the shift is determined
    };
    let mut sum = 0.0;
    for i in 0..h {
        for j in 0..w {
            if ok(i, j) {
                let (p, g) = (pred[[i, j]] as f64, gt[[i, j]] as f64);
                sum += (s * p + b - g).abs() / g;
            }
        }
    }
    Ok(sum / n)
}

/// Mean end-point error ‖pred − gt‖ of H×W×2 flows over all pixels or the masked ones (pixels
/// whose ground truth is not finite are skipped).
pub fn flow_epe(pred: ArrayView3<f32>, gt: ArrayView3<f32>, mask: Option<ArrayView2<bool>>) -> Result<f64, EvalError> {
    if pred.shape() != gt.shape() || gt.dim().2 != 2 {
        return Err(EvalError::Shape(format!("flows must both be HxWx2: {:?} vs {:?}", pred.shape(), gt.shape())));
    }
    let (h, w, _) = gt.dim();
    check_mask(&mask, h, w)?;
    let (mut s, mut n) = (0.0f64, 0usize);
    for i in 0..h {
        for j in 0..w {
            if mask.as_ref().map(|m| !m[[i, j]]).unwrap_or(false) {
                continue;
            }
            let (gx, gy) = (gt[[i, j, 0]], gt[[i, j, 1]]);
            if !gx.is_finite() || !gy.is_finite() {
                continue;
            }
            let dx = (pred[[i, j, 0]] - gx) as f64;
            let dy = (pred[[i, j, 1]] - gy) as f64;
            let e = (dx * dx + dy * dy).sqrt();
            s += if e.is_finite() { e } else { f64::INFINITY };
            n += 1;
        }
    }
    if n == 0 {
        return Err(EvalError::EmptyMask);
    }
    Ok(s / n as f64)
}

/// Intersection over union of two binary masks (1.0 when both are empty).
pub fn mask_iou(pred: ArrayView2<bool>, gt: ArrayView2<bool>) -> Result<f64, EvalError> {
    if pred.shape() != gt.shape() {
        return Err(EvalError::Shape(format!("masks differ in shape: {:?} vs {:?}", pred.shape(), gt.shape())));
    }
    let (mut inter, mut union) = (0usize, 0usize);
    for (&p, &g) in pred.iter().zip(gt.iter()) {
        inter += (p && g) as usize;
        union += (p || g) as usize;
    }
    Ok(if union == 0 { 1.0 } else { inter as f64 / union as f64 })
}
