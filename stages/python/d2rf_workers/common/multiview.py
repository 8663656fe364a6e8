"""Multi-view evidence from dense flow against known poses, shared by the depth and masks workers.

For a reference frame i and neighbours j = i ± k (k in ``offsets``, e.g. 1, 2, 4, 8), the flow i→j
is triangulated into inverse depth ρ_j along the epipolar line (common.geom.triangulate). A static
point gives the same ρ from every neighbour; a moving one does not, and — the case two-frame
epipolar checks are blind to, motion along the epipolar lines (a sideways object seen by a sideways
camera) — its disagreement grows with the baseline, so the far neighbours carry the evidence.

- fused ρ* = leverage²-weighted median over the neighbours (robust to a minority of bad views);
- per neighbour, the disagreement in pixels of flow: e_j = sqrt((|ρ_j − ρ*|·lever_j)² + resid_j²),
  normalised by max(min_px, noise_k · robust spread of e_j over the frame) + rel · ρ*·lever_j (the
  parallax in px: flow errors grow with the displacement);
- a pixel occluded in some neighbours (swept over by a moving object) disagrees only on one side
  (past or future), a moving pixel on both: the score is the minimum over the two sides of the
  maximum over that side's neighbours (one side only at the clip's ends);
- ρ* < 0 (behind the camera) is motion too, in units of its own uncertainty.
Correspondences leaving the image, failing the forward-backward check, or from unregistered frames are
not used.
"""
import threading
import warnings

import numpy as np

from .flow import ClassicalFlow
from .geom import fill_edge_aware, triangulate
from .io import consistency_mask, pixel_grid

DEFAULT_OFFSETS = (1, 2, 4, 8)


class FlowCache:
    """Classical flow between any two frames, computed once, one OpenCV object per thread; ``done(i)``
    marks frame i finished and evicts the pairs whose two frames are both finished."""

    def __init__(self, imgs, method="dis", dis=None, scale=1.0):
        self.imgs, self.method, self.dis, self.scale = imgs, method, dis or {}, scale
        ClassicalFlow(method, self.dis, scale)  # validates
        self.local = threading.local()
        self.cache, self.lock, self.finished = {}, threading.Lock(), set()

    def __call__(self, i, j):
        with self.lock:
            if (i, j) in self.cache:
                return self.cache[(i, j)]
        if not hasattr(self.local, "algo"):
            self.local.algo = ClassicalFlow(self.method, self.dis, self.scale)
        f = self.local.algo(self.imgs[i], self.imgs[j])
        with self.lock:
            self.cache[(i, j)] = f
        return f

    def done(self, i):
        with self.lock:
            self.finished.add(i)
            for key in [k for k in self.cache if k[0] in self.finished and k[1] in self.finished]:
                del self.cache[key]


def neighbours(i, n, offsets):
    out = []
    for k in sorted(set(int(k) for k in offsets if int(k) > 0)):
        for j in (i - k, i + k):
            if 0 <= j < n:
                out.append(j)
    return out


def observe(i, j, flows, cams, border=1.0, alpha=0.5, beta=0.5):
    """Triangulation of the flow i→j: dict(rho, lever, resid, ok, future) or None without a baseline."""
    R, t = cams.relative(i, j)
    if np.linalg.norm(t) < 1e-12:
        return None
    f, b = flows(i, j), flows(j, i)
    h, w = f.shape[:2]
    ok = consistency_mask(f, b, alpha, beta)
    rho, lever, resid, valid = triangulate(f, cams.K[i], cams.K[j], R, t)
    xs, ys = pixel_grid(h, w)
    qx, qy = xs + f[..., 0], ys + f[..., 1]
    inside = (qx >= border) & (qx <= w - 1 - border) & (qy >= border) & (qy <= h - 1 - border)
    ok = ok & valid & inside & np.isfinite(rho)
    return {"rho": rho, "lever": lever, "resid": resid, "ok": ok, "future": j > i, "j": j}


def within_parallax(i, obs, max_px):
    """The neighbours whose median parallax is at most ``max_px``, and the frames of those left out.
    A neighbour's parallax is predicted from geometry, not from its own flow (which may have failed):
    its leverage (px of flow per unit inverse depth) times the inverse depth the nearest neighbour
    on each side triangulates, its median over the frame. The nearest ones are always kept. Past a
    few px the views see the scene from another side (occlusions, foreshortening, a rotation that
    carries the texture off) and their flow fails more than their baseline gains: an orbiting
    camera reaches tens of px within eight frames. ``max_px`` ≤ 0 keeps every neighbour."""
    if max_px <= 0 or not obs:
        return obs, []
    nearest = {min((abs(o["j"] - i), k) for k, o in enumerate(obs) if o["future"] == side)[1]
               for side in (True, False) if any(o["future"] == side for o in obs)}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # pixels no nearest neighbour triangulates
        rho = np.nanmedian(np.stack([np.where(obs[k]["ok"] & (obs[k]["rho"] > 0), obs[k]["rho"], np.nan)
                                     for k in nearest]), 0)
        par = [float(np.nanmedian(o["lever"] * rho)) for o in obs]
    keep = [k in nearest or not p > max_px for k, p in enumerate(par)]
    return [o for o, k in zip(obs, keep) if k], sorted(o["j"] for o, k in zip(obs, keep) if not k)


def weighted_quantile(vals, wts, q):
    """Per-pixel weighted q-quantile along axis 0 (weights ≥ 0; the smallest value whose cumulative
    weight reaches q of the total); NaN where all weights are 0."""
    order = np.argsort(vals, 0)
    v = np.take_along_axis(vals, order, 0)
    w = np.take_along_axis(wts, order, 0)
    cw = np.cumsum(w, 0)
    tot = cw[-1]
    idx = np.minimum((cw < q * tot[None]).sum(0), len(vals) - 1)
    out = np.take_along_axis(v, idx[None], 0)[0]
    return np.where(tot > 0, out, np.nan)


def weighted_median(vals, wts):
    """Per-pixel weighted median along axis 0 (weights ≥ 0); NaN where all weights are 0."""
    return weighted_quantile(vals, wts, 0.5)


def motion_score(obs, shape, noise_k=4.0, min_px=0.3, sigma_flow=0.3, range_k=3.0, rel=0.0):
    """Motion score (> 1 = moving) and the fused ρ* (NaN where no view) from a frame's observations.
    ``rel`` adds rel · (the fused depth's parallax towards each neighbour, px) to that neighbour's
    threshold: flow errors grow with the displacement, so near surfaces seen from far neighbours
    need a larger disagreement to count as motion."""
    h, w = shape
    obs = [o for o in obs if o is not None]
    if not obs:
        return np.zeros((h, w), np.float32), np.full((h, w), np.nan)
    rhos = np.stack([np.where(o["ok"], o["rho"], 0.0) for o in obs])
    wts = np.stack([np.where(o["ok"], o["lever"] ** 2, 0.0) for o in obs])
    rstar = weighted_median(rhos, wts)
    rs = np.nan_to_num(rstar)
    side = {False: None, True: None}
    for o in obs:
        e = np.sqrt(((o["rho"] - rs) * o["lever"]) ** 2 + o["resid"] ** 2)
        e = np.where(o["ok"] & np.isfinite(e), e, 0.0)
        sel = o["ok"]
        noise = 1.4826 * float(np.median(e[sel])) if sel.any() else min_px
        s = e / (max(min_px, noise_k * noise) + rel * np.abs(rs) * o["lever"])
        k = o["future"]
        side[k] = s if side[k] is None else np.maximum(side[k], s)
    if side[False] is not None and side[True] is not None:
        score = np.minimum(side[False], side[True])
    else:
        score = side[False] if side[False] is not None else side[True]
    sw = wts.sum(0)
    sig = sigma_flow / np.sqrt(np.maximum(sw, 1e-12))
    behind = np.where(sw > 0, np.maximum(0.0, -rs) / np.maximum(range_k * sig, 1e-12), 0.0)
    score = np.maximum(score, behind)
    return score.astype(np.float32), rstar


def refine_score(guide_rgb, score, lam=200.0, sigma=8.0):
    """Edge-aware smoothing of a motion score map with the frame as the guide (fast global smoother):
    fills a moving object's weakly textured inside and snaps the > 1 region to the image's edges."""
    if lam <= 0:
        return score
    h, w = score.shape
    return fill_edge_aware(guide_rgb, np.clip(score, 0, 3), np.ones((h, w), np.float32), lam, sigma)
