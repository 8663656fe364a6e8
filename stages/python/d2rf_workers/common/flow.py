"""Classical dense optical flow (OpenCV) behind one function, shared by the flow, depth and bench workers.

Methods: ``dis`` (settings: the stages' DisParams, common/opencv.rs), ``farneback``, ``deepflow``, ``rlof``, ``tvl1``.
All take RGB uint8 frames and return H×W×2 float32 pixels at the frames' size; ``scale`` ≠ 1 computes
at another resolution and rescales the vectors (u·W/w, v·H/h).
"""
import numpy as np

from ..protocol import WorkerError
from .io import cv2, resize_flow

METHODS = ("dis", "farneback", "deepflow", "rlof", "tvl1")


def _gray(rgb):
    if rgb.ndim == 2:
        return rgb
    c = cv2()
    return c.cvtColor(rgb, c.COLOR_RGB2GRAY)


def make_dis(p):
    """(OpenCV's DIS, its variational refinement at full resolution or None when refine_iters is 0)."""
    c = cv2()
    presets = {"ultrafast": c.DISOPTICAL_FLOW_PRESET_ULTRAFAST, "fast": c.DISOPTICAL_FLOW_PRESET_FAST,
               "medium": c.DISOPTICAL_FLOW_PRESET_MEDIUM}
    if p["preset"] not in presets:
        raise WorkerError(f"flow: dis.preset must be one of {sorted(presets)}, got {p['preset']!r}")
    d = c.DISOpticalFlow_create(presets[p["preset"]])
    d.setFinestScale(int(p["finest_scale"]))
    d.setPatchSize(int(p["patch_size"]))
    d.setPatchStride(int(p["patch_stride"]))
    d.setGradientDescentIterations(int(p["grad_iters"]))
    d.setVariationalRefinementIterations(int(p["var_iters"]))
    d.setVariationalRefinementAlpha(float(p["var_alpha"]))
    d.setVariationalRefinementDelta(float(p["var_delta"]))
    d.setVariationalRefinementGamma(float(p["var_gamma"]))
    d.setUseMeanNormalization(bool(p["mean_normalization"]))
    d.setUseSpatialPropagation(bool(p["spatial_propagation"]))
    if int(p["refine_iters"]) <= 0:
        return d, None
    v = c.VariationalRefinement_create()
    v.setFixedPointIterations(int(p["refine_iters"]))
    v.setSorIterations(int(p["refine_sor_iters"]))
    v.setAlpha(float(p["var_alpha"]))
    v.setDelta(float(p["var_delta"]))
    v.setGamma(float(p["var_gamma"]))
    return d, v


class ClassicalFlow:
    """A reusable flow computer (one per thread: OpenCV's algorithm objects are not thread-safe)."""

    def __init__(self, method, dis, scale):
        if method not in METHODS:
            raise WorkerError(f"flow: unknown flow.method {method!r}; choose one of {', '.join(METHODS)} "
                              "(or give --flow-model)")
        self.method, self.dis_cfg, self.scale = method, dis, float(scale)
        if not (0.1 <= self.scale <= 4.0):
            raise WorkerError(f"flow: flow.scale must be in [0.1, 4], got {scale}")
        c = cv2()
        self.refine = None
        if method == "dis":
            self.algo, self.refine = make_dis(dis)
        elif method == "deepflow":
            self.algo = c.optflow.createOptFlow_DeepFlow()
        elif method == "tvl1":
            self.algo = c.optflow.DualTVL1OpticalFlow_create()
        elif method == "rlof":
            self.algo = None
        else:
            self.algo = None

    def __call__(self, a, b):
        c = cv2()
        h, w = a.shape[:2]
        if self.scale != 1.0:
            sw, sh = max(8, int(round(w * self.scale))), max(8, int(round(h * self.scale)))
            interp = c.INTER_CUBIC if self.scale > 1 else c.INTER_AREA
            a = c.resize(a, (sw, sh), interpolation=interp)
            b = c.resize(b, (sw, sh), interpolation=interp)
        if self.method == "rlof":
            f = c.optflow.calcOpticalFlowDenseRLOF(np.ascontiguousarray(a[..., ::-1]),
                                                   np.ascontiguousarray(b[..., ::-1]), None)
        elif self.method == "farneback":
            f = c.calcOpticalFlowFarneback(_gray(a), _gray(b), None, 0.5, 5, 15, 5, 7, 1.5,
                                           c.OPTFLOW_FARNEBACK_GAUSSIAN)
        else:
            ga, gb = _gray(a), _gray(b)
            f = self.algo.calc(ga, gb, None)
            if self.refine is not None:
                f = self.refine.calc(ga, gb, np.ascontiguousarray(f, np.float32))
        f = np.asarray(f, np.float32)
        return resize_flow(f, w, h)


_GRIDS = {}


def _grid2(h, w):
    g = _GRIDS.get((h, w))
    if g is None:
        g = np.dstack(np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32)))
        g.setflags(write=False)
        if len(_GRIDS) > 8:
            _GRIDS.clear()
        _GRIDS[(h, w)] = g
    return g


def consistency_masks(f, b, alpha=0.5, beta=0.5, max_error=None):
    """Forward-backward check of ``f`` (i→j) given ``b`` (j→i) with one warp (OpenCV ops), returning
    ``(ok, strict)``: ``ok`` is common.io.consistency_mask (NSFF's ``|f + b(x+f)| < α(|f| + |b(x+f)|) + β``,
    false out of view), ``strict`` is ``|f + b(x+f)| < max_error`` in view (None when max_error is None)."""
    c = cv2()
    h, w = f.shape[:2]
    f = np.ascontiguousarray(f, np.float32)
    m = _grid2(h, w) + f
    bw = c.remap(np.ascontiguousarray(b, np.float32), m, None, c.INTER_LINEAR, borderMode=c.BORDER_CONSTANT)
    lhs = c.magnitude(*c.split(c.add(f, bw)))
    inside = c.inRange(m, (0.0, 0.0, 0.0, 0.0), (w - 1.0, h - 1.0, 0.0, 0.0)) > 0
    rhs = c.add(c.magnitude(*c.split(f)), c.magnitude(*c.split(bw)))
    ok = (lhs < rhs * np.float32(alpha) + np.float32(beta)) & inside
    strict = None if max_error is None else (lhs < np.float32(max_error)) & inside
    return ok, strict


def fill_inconsistent(guide_rgb, flow, ok, lam=5.0, sigma=8.0, width=256):
    """Flow of the pixels where ``ok`` is False (failed a forward-backward check: occluded, out of view or
    inconsistent) replaced by an edge-aware, confidence-weighted fill of the kept flow: one fast global
    smoother guided by the frame, FGS(u·w, v·w, w), solved on a grid at most ``width`` px wide (0 = the
    frames' size) and interpolated back. ``lam`` is for a 192-px-wide grid and scales with (width/192)²,
    so it means the same smoothing in frame pixels whatever the grid."""
    c = cv2()
    ok = np.asarray(ok, bool)
    if ok.all() or not ok.any():
        return flow
    h, w = ok.shape
    wt = ok.astype(np.float32)
    st = c.merge([flow[..., 0] * wt, flow[..., 1] * wt, wt])
    guide = np.ascontiguousarray(guide_rgb)
    down = max(1, int(np.ceil(w / float(width)))) if width else 1
    if down > 1:
        gw, gh = -(-w // down), -(-h // down)
        st = c.resize(st, (gw, gh), interpolation=c.INTER_AREA)
        guide = c.resize(guide, (gw, gh), interpolation=c.INTER_AREA)
    lam_px = float(lam) * (guide.shape[1] / 192.0) ** 2
    try:
        o = c.ximgproc.fastGlobalSmootherFilter(guide, st, lam_px, float(sigma))
    except AttributeError:  # no ximgproc: a plain normalised blur
        o = c.GaussianBlur(st, (0, 0), 5.0 / down)
    den = o[..., 2]
    fl = np.ascontiguousarray(o[..., :2]) / np.maximum(den, 1e-6)[..., None]
    if not (den > 1e-6).all():
        fl[den <= 1e-6] = np.median(flow[ok], axis=0)
    if down > 1:
        fl = c.resize(fl, (w, h), interpolation=c.INTER_LINEAR)
    out = np.array(flow, np.float32, copy=True)
    return c.copyTo(fl.astype(np.float32, copy=False), (~ok).view(np.uint8), out)


def check_and_fill(a, b, f, bw, alpha=0.5, beta=0.5, fill=None):
    """What the flow stage does with a pair's forward flow ``f`` (a→b) and backward flow ``bw`` (b→a):
    NSFF's consistency masks, and with ``fill`` = (lambda, sigma, max_error_px, width) the edge-aware fill
    of the pixels failing the check or with a forward-backward error ≥ max_error_px (None = the NSFF
    check only). Returns (f, bw, mask_f, mask_b); the masks are NSFF's check, unchanged by the fill."""
    err = None if fill is None else fill[2]
    mf, kf = consistency_masks(f, bw, alpha, beta, err)
    mb, kb = consistency_masks(bw, f, alpha, beta, err)
    if fill is not None:
        lam, sigma, _, width = fill
        if kf is not None:
            kf, kb = kf & mf, kb & mb
        else:
            kf, kb = mf, mb
        f = fill_inconsistent(a, f, kf, lam, sigma, width)
        bw = fill_inconsistent(b, bw, kb, lam, sigma, width)
    return f, bw, mf, mb
