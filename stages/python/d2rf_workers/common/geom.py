"""Two-view geometry on dense flow: triangulated inverse depth, epipolar (Sampson) distance, rigid flow.

Notation: frame i (reference) and j, X_j = R X_i + t (OpenCV axes), K_i, K_j. For pixel x̃ = (u, v, 1)
of frame i with inverse depth ρ = 1/z, its projection in j is
    p(ρ) = (r_xy + ρ·b_xy) / (r_z + ρ·b_z),   r = K_j R K_i⁻¹ x̃,   b = K_j t.
Given the flow correspondence q = x + f, ρ is the least-squares solution of
    ρ·(b_xy − q·b_z) = q·r_z − r_xy
and |b_xy − q·b_z| / r_z is the parallax in pixels per unit of ρ (the triangulation's leverage).
"""
import numpy as np

from .io import pixel_grid


def rays(K_i, K_j, R, h, w):
    xs, ys = pixel_grid(h, w)
    M = K_j @ R @ np.linalg.inv(K_i)
    r = np.empty((h, w, 3), np.float64)
    for k in range(3):
        r[..., k] = M[k, 0] * xs + M[k, 1] * ys + M[k, 2]
    return r


def triangulate(flow, K_i, K_j, R, t):
    """Per-pixel inverse depth ρ (camera-i units of t), leverage (px per unit ρ) and the residual
    (px, distance of q from the best point on its epipolar line: large = not explained by the camera)."""
    h, w = flow.shape[:2]
    r = rays(K_i, K_j, R, h, w)
    b = K_j @ np.asarray(t, float)
    xs, ys = pixel_grid(h, w)
    q = np.stack([xs + flow[..., 0], ys + flow[..., 1]], -1).astype(np.float64)
    a = b[:2] - q * b[2]
    c = q * r[..., 2:3] - r[..., :2]
    aa = (a * a).sum(-1)
    rho = (a * c).sum(-1) / np.maximum(aa, 1e-12)
    denom = r[..., 2] + rho * b[2]
    denom = np.where(np.abs(denom) < 1e-9, 1e-9, denom)
    p = (r[..., :2] + rho[..., None] * b[:2]) / denom[..., None]
    resid = np.sqrt(((p - q) ** 2).sum(-1))
    lever = np.sqrt(aa) / np.maximum(np.abs(r[..., 2]), 1e-9)
    ok = np.isfinite(rho) & (denom > 0)
    return rho, lever, resid, ok


def project(rho, K_i, K_j, R, t):
    """Rigid flow of frame i towards j for inverse depth ρ (H×W×2)."""
    h, w = rho.shape
    r = rays(K_i, K_j, R, h, w)
    b = K_j @ np.asarray(t, float)
    den = r[..., 2] + rho * b[2]
    den = np.where(np.abs(den) < 1e-9, 1e-9, den)
    xs, ys = pixel_grid(h, w)
    px = (r[..., 0] + rho * b[0]) / den - xs
    py = (r[..., 1] + rho * b[1]) / den - ys
    return np.stack([px, py], -1)


def skew(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]], float)


def fundamental(K_i, K_j, R, t):
    """F with q̃ᵀ F x̃ = 0 for x in i and q in j."""
    return np.linalg.inv(K_j).T @ skew(np.asarray(t, float)) @ R @ np.linalg.inv(K_i)


def sampson(flow, F):
    """First-order geometric (Sampson) distance, in pixels, of each correspondence (x, x + f) to F."""
    h, w = flow.shape[:2]
    xs, ys = pixel_grid(h, w)
    x = np.stack([xs, ys, np.ones_like(xs)], -1).astype(np.float64)
    q = np.stack([xs + flow[..., 0], ys + flow[..., 1], np.ones_like(xs)], -1).astype(np.float64)
    Fx = x @ F.T
    Ftq = q @ F
    num = (q * Fx).sum(-1)
    den = Fx[..., 0] ** 2 + Fx[..., 1] ** 2 + Ftq[..., 0] ** 2 + Ftq[..., 1] ** 2
    return np.abs(num) / np.sqrt(np.maximum(den, 1e-18))


def fill_edge_aware(guide_rgb, value, weight, lam=200.0, sigma=12.0):
    """Confidence-weighted, edge-aware smoothing/hole filling: FGS(v·w) / FGS(w) guided by the image."""
    from .io import cv2
    c = cv2()
    v = np.nan_to_num(value).astype(np.float32)
    wt = np.clip(np.nan_to_num(weight), 0, None).astype(np.float32)
    guide = np.ascontiguousarray(guide_rgb)
    try:
        fgs = c.ximgproc.createFastGlobalSmootherFilter(guide, float(lam), float(sigma))
        num = fgs.filter(v * wt)
        den = fgs.filter(wt)
    except AttributeError:  # no ximgproc: a plain normalised blur
        k = (0, 0)
        num = c.GaussianBlur(v * wt, k, 5)
        den = c.GaussianBlur(wt, k, 5)
    out = num / np.maximum(den, 1e-6)
    return np.where(den > 1e-6, out, np.median(v[wt > 0]) if (wt > 0).any() else 0.0).astype(np.float32)


def median_filter(d, radius):
    """Median of a positive map over (2·radius+1)² windows. OpenCV's median has large windows only for
    8-bit images, so the map is quantised to 256 levels of its log range first (steps of
    log(max/min)/255, e.g. 0.6 % for a 5:1 range); the result is exact up to that step."""
    from .io import cv2
    c = cv2()
    d = np.asarray(d, np.float32)
    ok = np.isfinite(d) & (d > 0)
    if radius < 1 or not ok.any():
        return d
    a, b = np.log(float(d[ok].min())), np.log(float(d[ok].max()))
    if b - a < 1e-9:
        return d
    q = np.round((np.log(np.where(ok, d, np.exp(a))) - a) / (b - a) * 255).astype(np.uint8)
    m = c.medianBlur(q, 2 * int(radius) + 1)
    return np.where(ok, np.exp(a + m.astype(np.float32) * ((b - a) / 255)), d).astype(np.float32)


def sideways(R, t, K_i=None):
    """How sideways the baseline is in camera i (|t_x| / |t|, 0..1) — where rectified stereo applies."""
    t = np.asarray(t, float)
    c = -R.T @ t  # centre of camera j in camera i's frame
    nrm = np.linalg.norm(c)
    return float(abs(c[0]) / nrm) if nrm > 0 else 0.0


def sgbm_pair(left, right, max_disp_px, block=3, uniqueness=15, lr_tol=-1.0, min_disp_px=0.0, p1=8, p2=32):
    """Disparity of the left image of a rectified pair (px) from OpenCV SGBM (3-way, colour matching with
    P1 = p1·block², P2 = p2·block²). The pair is padded on the left by the disparity range, so that the
    left border gets values too (OpenCV leaves its first numDisparities columns empty). Values at or below
    ``min_disp_px`` (SGBM's spurious near-zero matches) are dropped. With ``lr_tol`` ≥ 0, a left-right
    consistency check (the right image's disparity from the matching right matcher) also drops pixels
    whose two disparities differ by more than lr_tol px. Returns (d with NaN holes, d with its holes
    filled by scanline_fill)."""
    from .io import cv2
    c = cv2()
    h, w = left.shape[:2]
    nd = int(16 * np.ceil(max(16.0, 1.25 * float(max_disp_px) + 8) / 16))
    nd = min(nd, 16 * max(1, (w // 2) // 16))
    a = c.copyMakeBorder(np.ascontiguousarray(left), 0, 0, nd, 0, c.BORDER_REPLICATE)
    b = c.copyMakeBorder(np.ascontiguousarray(right), 0, 0, nd, 0, c.BORDER_REPLICATE)
    sg = c.StereoSGBM_create(minDisparity=0, numDisparities=nd, blockSize=int(block), P1=int(p1 * block * block),
                             P2=int(p2 * block * block), uniquenessRatio=int(uniqueness), speckleWindowSize=100,
                             speckleRange=2, mode=c.STEREO_SGBM_MODE_SGBM_3WAY)
    d = sg.compute(a, b).astype(np.float32)[:, nd:] / 16.0
    ok = d > max(0.0, float(min_disp_px))
    if lr_tol >= 0 and hasattr(c, "ximgproc"):
        dr = -c.ximgproc.createRightMatcher(sg).compute(b, a).astype(np.float32)[:, nd:] / 16.0
        xs = np.arange(w)[None].repeat(h, 0)
        xr = np.round(xs - d).astype(int)
        dm = dr[np.arange(h)[:, None], np.clip(xr, 0, w - 1)]
        ok &= (xr >= 0) & (np.abs(dm - d) <= lr_tol)
    d[~ok] = np.nan
    return d, scanline_fill(d)


def scanline_fill(d):
    """NaN holes of a left image's disparity filled along the row from the left, i.e. from the background
    side of an occlusion (the pixels a left view sees and the right one does not lie left of their
    occluder); at the left border, from the right. Rows without any value stay NaN."""
    h, w = d.shape
    v = np.isfinite(d)
    cols = np.arange(w)[None]
    left = np.maximum.accumulate(np.where(v, cols, -1), 1)
    right = np.minimum.accumulate(np.where(v, cols, w)[:, ::-1], 1)[:, ::-1]
    rows = np.arange(h)[:, None]
    lv = np.where(left >= 0, d[rows, np.clip(left, 0, w - 1)], np.nan)
    rv = np.where(right < w, d[rows, np.clip(right, 0, w - 1)], np.nan)
    return np.where(v, d, np.where(np.isfinite(lv), lv, rv)).astype(np.float32)


def stereo_rho(img_i, img_j, K_i, K_j, R, t, max_disp_px, block=3, uniqueness=15, lr_tol=-1.0, min_disp_px=0.0):
    """Inverse depth of frame i (camera-i units of t) from OpenCV SGBM (sgbm_pair) on the pair rectified
    with the relative pose (cv2.stereoRectify; X_j = R X_i + t), for sideways baselines. Returns
    (ρ with NaN where SGBM has no value, ρ with those holes filled from the background side), or None."""
    from .io import cv2
    c = cv2()
    h, w = img_i.shape[:2]
    z5 = np.zeros(5)
    R1, R2, P1, P2, Q, _, _ = c.stereoRectify(K_i.astype(np.float64), z5, K_j.astype(np.float64), z5, (w, h),
                                              R.astype(np.float64), np.asarray(t, np.float64).reshape(3, 1),
                                              flags=c.CALIB_ZERO_DISPARITY, alpha=-1)
    if abs(P2[1, 3]) > 1e-6 * max(1.0, abs(P2[0, 3])) or abs(P2[0, 3]) < 1e-12:
        return None  # vertical rectification: not a sideways pair
    mi = c.initUndistortRectifyMap(K_i, z5, R1, P1, (w, h), c.CV_32FC1)
    mj = c.initUndistortRectifyMap(K_j, z5, R2, P2, (w, h), c.CV_32FC1)
    ri = c.remap(np.ascontiguousarray(img_i), mi[0], mi[1], c.INTER_LINEAR)
    rj = c.remap(np.ascontiguousarray(img_j), mj[0], mj[1], c.INTER_LINEAR)
    flip = P2[0, 3] > 0  # camera i is the right one: mirror so that it becomes the left
    if flip:
        ri, rj = np.ascontiguousarray(ri[:, ::-1]), np.ascontiguousarray(rj[:, ::-1])
    d, df = sgbm_pair(ri, rj, max_disp_px, block, uniqueness, lr_tol, min_disp_px)
    if flip:
        d, df = d[:, ::-1].copy(), df[:, ::-1].copy()
    # back to frame i: the rectified pixel of x is H x̃, H = P1[:, :3] R1 K_i⁻¹; ρ_i = (R1 K_i⁻¹ x̃)_z · d / (f B)
    H = P1[:, :3] @ R1 @ np.linalg.inv(K_i)
    fB = abs(P2[0, 3])
    xs, ys = pixel_grid(h, w)
    M = R1 @ np.linalg.inv(K_i)
    rz = M[2, 0] * xs + M[2, 1] * ys + M[2, 2]
    out = []
    for x in (d, df):
        dd = c.warpPerspective(x, H, (w, h), flags=c.INTER_NEAREST | c.WARP_INVERSE_MAP,
                               borderMode=c.BORDER_CONSTANT, borderValue=float("nan"))
        out.append((rz * dd / fB).astype(np.float64))
    return tuple(out)
