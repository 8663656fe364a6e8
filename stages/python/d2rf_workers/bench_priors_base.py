"""What the priors benches share: the flow configs compared, timing, the scenes and their ground
truth, and running a stage's worker in-process."""
import os
import time

import numpy as np

from .protocol import WorkerError
from .common.io import cv2

MEDIUM = {"preset": "medium", "finest_scale": 1, "patch_size": 8, "patch_stride": 3, "grad_iters": 25,
          "var_iters": 5}
# the flow stage's default fill: (fill_lambda, fill_sigma, fill_max_error_px, fill_width)
FILL = (5.0, 8.0, 0.5, 256)
# the previous default's fill: pixels failing NSFF's check only, solved at the frames' size
FILL_NSFF = (5.0, 8.0, None, 0)
# name: (method, dis settings ("plain" = DIS["plain"], None = DIS["flow"], a dict = over DIS["plain"]), scale,
#        fill (None = no fill))
FLOW_CONFIGS = {
    "dis-medium": ("dis", MEDIUM, 1.0, None),
    "dis-medium + fill": ("dis", MEDIUM, 1.0, FILL),
    "dis before (fs0 s4, var 5)": ("dis", "plain", 1.0, None),
    "dis before + NSFF-check fill": ("dis", "plain", 1.0, FILL_NSFF),
    "dis tuned (no fill)": ("dis", None, 1.0, None),
    "dis (default: tuned + fill)": ("dis", None, 1.0, FILL),
    "deepflow": ("deepflow", None, 1.0, None),
    "farneback": ("farneback", None, 1.0, None),
}


# The DIS settings of the stages, from the request (Rust's DisParams): "plain" (depth's and masks'
# default) and "flow" (the flow stage's).
DIS = {}


def _timeit(fn, reps=2):
    fn()
    t = time.perf_counter()
    for _ in range(reps):
        r = fn()
    return r, (time.perf_counter() - t) / reps


def _timeit_vs(fn, base, reps=5):
    """(fn's result, fn's time, base's time): the two alternate, reps times each after a warm-up, and
    each time is the fastest of its reps, so that load from other processes hits both alike."""
    r = fn()
    base()
    ts, tb = [], []
    for _ in range(reps):
        t = time.perf_counter()
        base()
        tb.append(time.perf_counter() - t)
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return r, min(ts), min(tb)


def _flow_fn(name):
    """fn(a, b) -> flow a→b. With a fill, fn does what the flow stage does per pair: forward and
    backward flow, both consistency masks and both fills (common.flow.check_and_fill), and returns the
    filled forward flow: its time is the stage's time per pair for both directions."""
    from .common.flow import ClassicalFlow, check_and_fill
    if name not in FLOW_CONFIGS:
        raise WorkerError(f"bench: unknown flow config {name!r} (known: {sorted(FLOW_CONFIGS)})")
    method, dis, scale, fill = FLOW_CONFIGS[name]
    if method == "dis":
        dis = DIS["plain"] if dis == "plain" else (DIS["flow"] if dis is None else dict(DIS["plain"], **dis))
    algo = ClassicalFlow(method, dis, scale)
    if fill is None:
        return algo

    def fn(a, b):
        f, bw = algo(a, b), algo(b, a)
        return check_and_fill(a, b, f, bw, 0.5, 0.5, fill)[0]
    return fn


def motorcycle():
    from skimage import data
    left, right, disp = data.stereo_motorcycle()
    return left, right, disp


def scene_dirs(p, out):
    from .common.synth import make_scene
    if p.get("scenes"):
        return list(p["scenes"])
    dirs = []
    for w, h in p.get("sizes") or [[192, 108], [480, 270]]:
        d = os.path.join(out, "scenes", f"synth_{w}x{h}")
        if not os.path.exists(os.path.join(d, "frames.json")):
            make_scene(d, n=int(p.get("frames", 8)), w=int(w), h=int(h), seed=int(p.get("seed", 0)))
        dirs.append(d)
    return dirs


def _gt_flows(d, n):
    fw = []
    for i in range(n - 1):
        f = os.path.join(d, "gt", "flow_fwd", f"{i:06d}.npy")
        fw.append(np.load(f) if os.path.exists(f) else None)
    return fw


def _gt_mask(d, i):
    m = cv2().imread(os.path.join(d, "gt", "masks_left", f"{i:06d}.png"), cv2().IMREAD_GRAYSCALE)
    return None if m is None else m > 127

def abs_rel_aligned(disp_pred, depth_gt, valid=None):
    """AbsRel of depth after a least-squares scale and shift of the predicted disparity to 1/depth_gt,
    the aligned depth held to the frame's true depth range (as MiDaS's evaluation caps it): a fit
    whose disparity crosses zero somewhere would otherwise put a depth of 10⁶ there and let a few
    pixels decide the mean."""
    gt_disp = 1.0 / depth_gt
    v = np.isfinite(gt_disp) & (depth_gt > 0) & np.isfinite(disp_pred)
    if valid is not None:
        v &= valid
    A = np.stack([disp_pred[v], np.ones(v.sum())], 1)
    (s, t), *_ = np.linalg.lstsq(A, gt_disp[v], rcond=None)
    al = np.clip(s * disp_pred + t, gt_disp[v].min(), gt_disp[v].max())
    return float(np.mean(np.abs(1.0 / al[v] - depth_gt[v]) / depth_gt[v])), (s, t), al

def _run_worker(mod, params, inputs, out_dir):
    os.makedirs(out_dir, exist_ok=True)
    import importlib
    m = importlib.import_module(f"d2rf_workers.{mod}")
    t = time.perf_counter()
    r = m.run({"params": params, "inputs": inputs, "files": {}, "out_dir": out_dir})
    return r, time.perf_counter() - t
