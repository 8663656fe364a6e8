"""Classical dense optical flow (OpenCV) behind one function, shared by the flow, depth and bench workers.

Methods: ``dis`` (default; tuned, see DIS_DEFAULTS), ``farneback``, ``deepflow``, ``rlof``, ``tvl1``.
All take RGB uint8 frames and return H×W×2 float32 pixels at the frames' size; ``scale`` ≠ 1 computes
at another resolution and rescales the vectors (u·W/w, v·H/h).
"""
import numpy as np

from .protocol import WorkerError
from .vision_io import cv2, resize_flow

METHODS = ("dis", "farneback", "deepflow", "rlof", "tvl1")

# DIS settings (OpenCV names). Tuned on Middlebury Motorcycle and synthetic scenes; see README.
DIS_DEFAULTS = {
    "preset": "medium",          # ultrafast | fast | medium: the starting point the others modify
    "finest_scale": 0,           # 0 = full resolution (medium uses 1)
    "patch_size": 8,
    "patch_stride": 4,
    "grad_iters": 12,
    "var_iters": 5,              # variational refinement iterations per scale
    "var_alpha": 20.0,           # smoothness weight
    "var_delta": 5.0,            # colour constancy weight
    "var_gamma": 10.0,           # gradient constancy weight
    "mean_normalization": True,
    "spatial_propagation": True,
}


def _gray(rgb):
    c = cv2()
    return c.cvtColor(rgb, c.COLOR_RGB2GRAY)


def make_dis(cfg):
    c = cv2()
    presets = {"ultrafast": c.DISOPTICAL_FLOW_PRESET_ULTRAFAST, "fast": c.DISOPTICAL_FLOW_PRESET_FAST,
               "medium": c.DISOPTICAL_FLOW_PRESET_MEDIUM}
    p = dict(DIS_DEFAULTS)
    p.update({k: v for k, v in (cfg or {}).items() if v is not None})
    unknown = set(p) - set(DIS_DEFAULTS)
    if unknown:
        raise WorkerError(f"flow: unknown dis settings {sorted(unknown)} (known: {sorted(DIS_DEFAULTS)})")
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
    return d


class ClassicalFlow:
    """A reusable flow computer (one per thread: OpenCV's algorithm objects are not thread-safe)."""

    def __init__(self, method="dis", dis=None, scale=1.0):
        if method not in METHODS:
            raise WorkerError(f"flow: unknown flow.method {method!r}; choose one of {', '.join(METHODS)} "
                              "(or give --flow-model)")
        self.method, self.dis_cfg, self.scale = method, dis, float(scale)
        if not (0.1 <= self.scale <= 4.0):
            raise WorkerError(f"flow: flow.scale must be in [0.1, 4], got {scale}")
        c = cv2()
        if method == "dis":
            self.algo = make_dis(dis)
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
            f = self.algo.calc(_gray(a), _gray(b), None)
        f = np.asarray(f, np.float32)
        return resize_flow(f, w, h)


def fill_inconsistent(guide_rgb, flow, ok, lam=5.0, sigma=8.0):
    """Flow of the pixels where ``ok`` is False (failed the forward-backward check: occluded or out of
    view) replaced by an edge-aware, confidence-weighted fill of the consistent flow (fast global
    smoother guided by the frame). ``lam`` is for a 192-px-wide frame and scales with (width/192)²."""
    from .vision_geom import fill_edge_aware
    ok = np.asarray(ok, bool)
    if ok.all() or not ok.any():
        return flow
    h, w = ok.shape
    lam_px = float(lam) * (w / 192.0) ** 2
    wt = ok.astype(np.float32)
    out = flow.copy()
    for c in range(2):
        out[..., c] = np.where(ok, flow[..., c], fill_edge_aware(guide_rgb, flow[..., c], wt, lam_px, sigma))
    return out
