"""Two-view geometry on dense flow: triangulated inverse depth, epipolar (Sampson) distance, rigid flow.

Notation: frame i (reference) and j, X_j = R X_i + t (OpenCV axes), K_i, K_j. For pixel x̃ = (u, v, 1)
of frame i with inverse depth ρ = 1/z, its projection in j is
    p(ρ) = (r_xy + ρ·b_xy) / (r_z + ρ·b_z),   r = K_j R K_i⁻¹ x̃,   b = K_j t.
Given the flow correspondence q = x + f, ρ is the least-squares solution of
    ρ·(b_xy − q·b_z) = q·r_z − r_xy
and |b_xy − q·b_z| / r_z is the parallax in pixels per unit of ρ (the triangulation's leverage).
"""
import numpy as np

from .vision_io import pixel_grid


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
    from .vision_io import cv2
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
