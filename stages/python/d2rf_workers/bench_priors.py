"""bench_priors worker: measures the depth, flow and masks stages (time and error side by side).

Request params:
  what     "flow" | "depth" | "masks" | "make_scene"
  scenes   synthetic scene dirs in the ``d2rf synth`` layout (frames/, frames.json, transforms.json,
           gt/...); when empty, scenes are generated with common.synth into out_dir/scenes
  sizes    [[w, h], …] of generated scenes (default [[192,108],[480,270]])
  frames   frames per generated scene (default 8)
  methods  flow configs to compare (default: see FLOW_CONFIGS)
  video    a real clip with a moving subject for the masks bench (e.g. vtest.avi); optional
  motorcycle   also measure on Middlebury Motorcycle (default true); each config is timed there
           alternately with DIS medium (``reps`` times each, default 5, fastest kept): time_vs_dis_medium
  reps     timing repetitions on Motorcycle
  flow, depth, masks   stage params for the runs (merged over the workers' defaults)
Real data: Middlebury Motorcycle from scikit-image (rectified: GT flow u = −d, v = 0; inf = missing).
Returns {"rows": [...], "table": "markdown"}; writes out_dir/bench_<what>.json (+ PNGs for masks).
"""
import os
import time

import numpy as np

from .protocol import WorkerError, log, progress
from .common.artifacts import depth_file, flow_file, mask_file
from .common.io import Cameras, cv2, load_cameras, load_frames, write_json, save_png, flow_to_rgb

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


# ------------------------------------------------------------------------- flow

def bench_flow(p, out):
    rows = []
    configs = p.get("methods") or list(FLOW_CONFIGS)
    for name in configs:
        _flow_fn(name)  # unknown names fail before any work
    l, r, d = motorcycle() if p.get("motorcycle", True) else (None, None, None)
    medium = _flow_fn("dis-medium")
    reps = int(p.get("reps", 5))
    for name in (configs if l is not None else []):
        valid = np.isfinite(d)
        algo = _flow_fn(name)
        # timed alternately with DIS medium: the ratio is robust to a shared machine's load
        f, dt, dt_med = _timeit_vs(lambda: algo(l, r), lambda: medium(l, r), reps)
        e = np.sqrt((f[..., 0] + np.where(valid, d, 0)) ** 2 + f[..., 1] ** 2)[valid]
        rows.append({"data": "motorcycle 741x500", "method": name, "epe_px": float(e.mean()),
                     "epe_moving_px": None, "seconds_per_pair": dt, "dirs": 2 if FLOW_CONFIGS[name][3] else 1,
                     "_vs_medium": dt / dt_med})
        log(f"bench flow: motorcycle {name}: EPE {e.mean():.3f} px, {dt:.3f} s")
        progress(len(rows), len(configs) * 3, "bench flow")
    for sd in scene_dirs(p, out):
        imgs, (w, h), _, _ = load_frames(sd, "bench", allow_listing=True)
        gts = _gt_flows(sd, len(imgs))
        for name in configs:
            algo = _flow_fn(name)
            errs, errs_m, times = [], [], []
            for i in range(len(imgs) - 1):
                if gts[i] is None:
                    continue
                t = time.perf_counter()
                f = algo(imgs[i], imgs[i + 1])
                times.append(time.perf_counter() - t)
                e = np.sqrt(((f - gts[i]) ** 2).sum(-1))
                errs.append(e.mean())
                m = _gt_mask(sd, i)
                if m is not None and m.any():
                    errs_m.append(e[m].mean())
            if not errs:
                raise WorkerError(f"bench: scene {sd} has no gt/flow_fwd")
            rows.append({"data": f"{os.path.basename(sd)} {w}x{h}", "method": name,
                         "epe_px": float(np.mean(errs)),
                         "epe_moving_px": float(np.mean(errs_m)) if errs_m else None,
                         "seconds_per_pair": float(np.median(times)),
                         "dirs": 2 if FLOW_CONFIGS[name][3] else 1})
            log(f"bench flow: {sd} {name}: EPE {rows[-1]['epe_px']:.3f} px")
    # time relative to DIS medium measured in the same run on the same data (the machine may be shared)
    base = {r["data"]: r["seconds_per_pair"] for r in rows if r["method"] == "dis-medium"}
    for r in rows:
        vs = r.pop("_vs_medium", None)
        r["time_vs_dis_medium"] = vs if vs is not None else (
            r["seconds_per_pair"] / base[r["data"]] if base.get(r["data"]) else None)
    return rows


# ------------------------------------------------------------------------- depth

def abs_rel_aligned(disp_pred, depth_gt, valid=None):
    """AbsRel of depth after a least-squares scale and shift of the predicted disparity to 1/depth_gt."""
    gt_disp = 1.0 / depth_gt
    v = np.isfinite(gt_disp) & (depth_gt > 0) & np.isfinite(disp_pred)
    if valid is not None:
        v &= valid
    A = np.stack([disp_pred[v], np.ones(v.sum())], 1)
    (s, t), *_ = np.linalg.lstsq(A, gt_disp[v], rcond=None)
    al = np.clip(s * disp_pred + t, 1e-6, None)
    return float(np.mean(np.abs(1.0 / al[v] - depth_gt[v]) / depth_gt[v])), (s, t), al


def bench_depth(p, out):
    from .depth import classical_depth
    rows = []
    dp = p["depth"]
    for sd in scene_dirs(p, out):
        imgs, (w, h), paths, _ = load_frames(sd, "bench", allow_listing=True)
        cams = load_cameras(sd, paths, (w, h), "bench")
        t = time.perf_counter()
        disps, confs, st = classical_depth(imgs, cams, dp)
        dt = (time.perf_counter() - t) / len(imgs)
        ar, arc = [], []
        for i, dd in enumerate(disps):
            gt = np.load(os.path.join(sd, "gt", "depth", f"{i:06d}.npy"))
            a, _, _ = abs_rel_aligned(dd.astype(np.float64), gt.astype(np.float64))
            ar.append(a)
            m = _gt_mask(sd, i)
            if m is not None:
                a2, _, _ = abs_rel_aligned(dd.astype(np.float64), gt.astype(np.float64), ~m)
                arc.append(a2)
        rows.append({"data": f"{os.path.basename(sd)} {w}x{h}", "method": "classical (flow triangulation)",
                     "abs_rel": float(np.mean(ar)), "abs_rel_static": float(np.mean(arc)) if arc else None,
                     "disp_err_px": None, "coverage": st["coverage"], "seconds_per_frame": dt})
        log(f"bench depth: {sd}: AbsRel {rows[-1]['abs_rel']:.4f}")
    if not p.get("motorcycle", True):
        return rows
    # Motorcycle: a two-frame "video", the right camera translated by one baseline along x
    l, r, d = motorcycle()
    hh, ww = d.shape
    K = np.array([[1.0 * ww, 0, ww / 2], [0, 1.0 * ww, hh / 2], [0, 0, 1]])
    w2c0 = np.eye(4)
    w2c1 = np.eye(4)
    w2c1[0, 3] = -1.0  # camera 1 centre at x = +1
    cams = Cameras([K, K], [w2c0, w2c1], [True, True])
    valid = np.isfinite(d) & (d > 0)
    t = time.perf_counter()
    disps, confs, st = classical_depth([l, r], cams, dp)
    dt = time.perf_counter() - t
    z_gt = np.where(valid, 1.0 / np.where(valid, d, 1), np.inf)
    a, (s, sh), al = abs_rel_aligned(disps[0].astype(np.float64), z_gt, valid)
    derr = float(np.abs(al[valid] - d[valid]).mean())
    rows.append({"data": "motorcycle 741x500", "method": "classical (flow triangulation)", "abs_rel": a,
                 "abs_rel_static": None, "disp_err_px": derr, "coverage": 1.0, "seconds_per_frame": dt / 2})
    # anchor: OpenCV SGBM on the rectified pair
    c = cv2()
    gl, gr = c.cvtColor(l, c.COLOR_RGB2GRAY), c.cvtColor(r, c.COLOR_RGB2GRAY)
    sgbm = c.StereoSGBM_create(minDisparity=0, numDisparities=80, blockSize=5, P1=8 * 25, P2=32 * 25,
                               uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
                               mode=c.STEREO_SGBM_MODE_SGBM_3WAY)
    sd_, dt2 = _timeit(lambda: sgbm.compute(gl, gr), reps=1)
    sd_ = sd_.astype(np.float32) / 16.0
    cov = (sd_ > 0) & valid
    a2, _, _ = abs_rel_aligned(np.where(cov, sd_, np.nan), z_gt, cov)
    rows.append({"data": "motorcycle 741x500", "method": "OpenCV SGBM (rectified; valid pixels only)",
                 "abs_rel": a2, "abs_rel_static": None, "disp_err_px": float(np.abs(sd_[cov] - d[cov]).mean()),
                 "coverage": float(cov.sum() / valid.sum()), "seconds_per_frame": dt2})
    return rows


# ------------------------------------------------------------------------- masks

def _run_worker(mod, params, inputs, out_dir):
    os.makedirs(out_dir, exist_ok=True)
    import importlib
    m = importlib.import_module(f"d2rf_workers.{mod}")
    t = time.perf_counter()
    r = m.run({"params": params, "inputs": inputs, "files": {}, "out_dir": out_dir})
    return r, time.perf_counter() - t


def iou(a, b):
    u = (a | b).sum()
    return float((a & b).sum() / u) if u else 1.0


def bench_masks(p, out):
    import shutil
    rows = []
    for sd in scene_dirs(p, out):
        imgs, (w, h), paths, _ = load_frames(sd, "bench", allow_listing=True)
        n = len(imgs)
        work = os.path.join(out, "work", os.path.basename(sd))
        shutil.rmtree(work, ignore_errors=True)
        fd = sd
        if not os.path.exists(os.path.join(sd, "frames.json")):  # a d2rf synth folder: index its frames
            fd = os.path.join(work, "frames")
            write_json(os.path.join(fd, "frames.json"), {"width": w, "height": h, "frames": [
                {"file": os.path.abspath(pth), "source_index": i, "timestamp": 0, "time": 0}
                for i, pth in enumerate(paths)]})
        rf, tf = _run_worker("flow", p["flow"], {"frames": fd}, os.path.join(work, "flow"))
        rd, td = _run_worker("depth", p["depth"], {"frames": fd, "sfm": sd}, os.path.join(work, "depth"))
        rm, tm = _run_worker("masks", p["masks"], {"frames": fd, "sfm": sd, "flow": os.path.join(work, "flow"),
                             "depth": os.path.join(work, "depth")}, os.path.join(work, "masks"))
        ious, inter, union = [], 0, 0
        for i in range(n):
            gt = _gt_mask(sd, i)
            pm = cv2().imread(mask_file(os.path.join(work, "masks"), f"{i:06d}"), cv2().IMREAD_GRAYSCALE) > 127
            if gt is None:
                continue
            ious.append(iou(pm, gt))
            inter += (pm & gt).sum()
            union += (pm | gt).sum()
        rows.append({"data": f"{os.path.basename(sd)} {w}x{h}", "iou_mean": float(np.mean(ious)),
                     "iou_pooled": float(inter / max(union, 1)), "moving_fraction": rm["moving_fraction"],
                     "s_per_frame_flow": tf / n, "s_per_frame_depth": td / n, "s_per_frame_masks": tm / n})
        log(f"bench masks: {sd}: IoU {rows[-1]['iou_mean']:.3f}")
    if p.get("video"):
        rows.append(_masks_on_video(p, out))
    return rows


def _masks_on_video(p, out):
    """Masks on a real clip (static or unknown camera: poses are identity, i.e. 'camera does not move';
    with geometry=flow the epipolar geometry is estimated from the flow instead)."""
    c = cv2()
    path = p["video"]
    cap = c.VideoCapture(path)
    if not cap.isOpened():
        raise WorkerError(f"bench: cannot open video {path}", path)
    n, step = int(p.get("video_frames", 8)), int(p.get("video_step", 2))
    W, H = [int(x) for x in p.get("video_size", [480, 270])]
    d = os.path.join(out, "scenes", "video")
    os.makedirs(os.path.join(d, "frames"), exist_ok=True)
    frames, k, idx = [], 0, 0
    while len(frames) < n:
        ok, img = cap.read()
        if not ok:
            break
        if idx % step == 0:
            img = c.resize(img, (W, H), interpolation=c.INTER_AREA)
            c.imwrite(os.path.join(d, "frames", f"{k:06d}.png"), img)
            frames.append({"file": f"frames/{k:06d}.png", "source_index": idx, "timestamp": 0, "time": 0})
            k += 1
        idx += 1
    write_json(os.path.join(d, "frames.json"), {"width": W, "height": H, "frames": frames})
    f = 0.9 * W
    write_json(os.path.join(d, "transforms.json"), {"fl_x": f, "fl_y": f, "cx": W / 2, "cy": H / 2, "w": W, "h": H,
                                                    "frames": [{"file_path": fr["file"], "transform_matrix": np.eye(4).tolist()}
                                                               for fr in frames]})
    work = os.path.join(out, "work", "video")
    _, tf = _run_worker("flow", p["flow"], {"frames": d}, os.path.join(work, "flow"))
    rm, tm = _run_worker("masks", dict(p["masks"], rigid=True), {"frames": d, "sfm": d, "flow": os.path.join(work, "flow")},
                         os.path.join(work, "masks"))
    tiles = []
    for i in range(0, len(frames), max(1, len(frames) // 4))[:4]:
        img = c.cvtColor(c.imread(os.path.join(d, "frames", f"{i:06d}.png")), c.COLOR_BGR2RGB)
        ov = c.cvtColor(c.imread(os.path.join(work, "masks", "preview", f"{i:06d}.png")), c.COLOR_BGR2RGB)
        fl = np.load(flow_file(os.path.join(work, "flow"), f"{i:06d}", "fwd")) if i < len(frames) - 1 else None
        tiles.append(np.hstack([img, ov, flow_to_rgb(fl) if fl is not None else img * 0]))
    montage = np.vstack(tiles)
    save_png(os.path.join(out, "masks_video.png"), montage)
    return {"data": f"video {os.path.basename(path)} {W}x{H}", "iou_mean": None, "iou_pooled": None,
            "moving_fraction": rm["moving_fraction"], "s_per_frame_flow": tf / len(frames),
            "s_per_frame_depth": None, "s_per_frame_masks": tm / len(frames),
            "montage": os.path.join(out, "masks_video.png")}


# ------------------------------------------------------------------------- suite

def _index_frames(sd, work):
    """A frames artifact for a ``d2rf synth`` folder (which has frames/ but no frames.json)."""
    imgs, (w, h), paths, _ = load_frames(sd, "bench", allow_listing=True)
    if os.path.exists(os.path.join(sd, "frames.json")):
        return sd, imgs, (w, h), paths
    fd = os.path.join(work, "frames")
    write_json(os.path.join(fd, "frames.json"), {"width": w, "height": h, "frames": [
        {"file": os.path.abspath(pth), "source_index": i, "timestamp": 0, "time": 0} for i, pth in enumerate(paths)]})
    return fd, imgs, (w, h), paths


def _epe(f, gt, mask):
    e = np.sqrt(((f - gt) ** 2).sum(-1))
    ok = np.isfinite(e)
    m = mask & ok if mask is not None else None
    return float(e[ok].mean()), (float(e[m].mean()) if m is not None and m.any() else None)


def homography_masks(imgs, thr_px=1.5):
    """The plain baseline for motion masks: DIS medium flow, a RANSAC homography fitted to it, and
    the pixels whose flow departs from the homography's by more than ``thr_px`` (opened and closed
    with a 5×5 ellipse). Exact for a rotating camera or a planar scene; parallax reads as motion."""
    c = cv2()
    medium = _flow_fn("dis-medium")
    h, w = imgs[0].shape[:2]
    ys, xs = np.mgrid[0:h:4, 0:w:4]
    k = c.getStructuringElement(c.MORPH_ELLIPSE, (5, 5))
    masks = []
    for i in range(len(imgs)):
        j = i + 1 if i + 1 < len(imgs) else i - 1
        f = medium(imgs[i], imgs[j])
        src = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float32)
        dst = src + f[ys.ravel(), xs.ravel()]
        H, _ = c.findHomography(src, dst, c.RANSAC, 1.0)
        gy, gx = np.mgrid[0:h, 0:w].astype(np.float32)
        pts = np.stack([gx, gy], -1).reshape(-1, 1, 2)
        if H is None:
            masks.append(np.zeros((h, w), bool))
            continue
        hp = c.perspectiveTransform(pts, H).reshape(h, w, 2)
        res = np.sqrt((((np.stack([gx, gy], -1) + f) - hp) ** 2).sum(-1))
        m = (res > thr_px).astype(np.uint8)
        m = c.morphologyEx(c.morphologyEx(m, c.MORPH_OPEN, k), c.MORPH_CLOSE, k)
        masks.append(m > 0)
    return masks


def triangulated_depth(imgs, cams):
    """The plain baseline for depth: DIS medium flow to the next frame (the previous for the last),
    triangulated per pixel with the cameras, kept where it is well conditioned (leverage ≥ 0.5 px per
    unit inverse depth, epipolar residual < 1.5 px, in front) and densified by the same edge-aware
    fill the depth stage uses."""
    from .common.geom import fill_edge_aware, triangulate
    medium = _flow_fn("dis-medium")
    out = []
    for i in range(len(imgs)):
        j = i + 1 if i + 1 < len(imgs) else i - 1
        R, t = cams.relative(i, j)
        rho, lever, resid, ok = triangulate(medium(imgs[i], imgs[j]), cams.K[i], cams.K[j], R, t)
        keep = ok & (rho > 0) & (lever * np.abs(rho) >= 0.5) & (resid < 1.5)
        out.append(fill_edge_aware(imgs[i], np.where(keep, rho, 0), keep.astype(np.float32)) if keep.any()
                   else np.ones(rho.shape, np.float32))
    return out


def suite_scene(sd, name, p, work):
    """Every requested prior of one suite scene: the stage's own worker with the resolved params
    (timed), scored against the scene's ground truth, beside the plain library baseline on the same
    frames. Returns one row per stage."""
    import shutil
    shutil.rmtree(work, ignore_errors=True)
    stages = p["stages"]
    fd, imgs, (w, h), paths = _index_frames(sd, work)
    n = len(imgs)
    gt_masks = [_gt_mask(sd, i) for i in range(n)]
    has_mover = any(m is not None and m.any() for m in gt_masks)
    rows = []
    label = {"scene": name, "size": f"{w}x{h}", "frames": n}
    need_flow = bool({"flow", "masks"} & set(stages))
    if need_flow:
        _, tf = _run_worker("flow", p["flow"], {"frames": fd}, os.path.join(work, "flow"))
    if "flow" in stages:
        gts = _gt_flows(sd, n)
        ours, ours_m, base = [], [], {k: ([], [], []) for k in ("dis-medium", "deepflow")}
        for i in range(n - 1):
            if gts[i] is None:
                continue
            f = np.load(flow_file(os.path.join(work, "flow"), f"{i:06d}", "fwd"))
            a, am = _epe(f, gts[i], gt_masks[i])
            ours.append(a)
            if am is not None:
                ours_m.append(am)
            for k, (e, em, ts) in base.items():
                t = time.perf_counter()
                fb = _flow_fn(k)(imgs[i], imgs[i + 1])
                ts.append(time.perf_counter() - t)
                a, am = _epe(fb, gts[i], gt_masks[i])
                e.append(a)
                if am is not None:
                    em.append(am)
        mean = lambda v: float(np.mean(v)) if v else None  # noqa: E731
        rows.append(dict(label, stage="flow", metric="EPE px", ours=mean(ours), ours_moving=mean(ours_m),
                         ours_s=tf / max(2 * (n - 1), 1),
                         baselines={k: {"value": mean(e), "moving": mean(em), "s": float(np.median(ts))}
                                    for k, (e, em, ts) in base.items()}))
        log(f"bench suite: {name} flow EPE {rows[-1]['ours']:.3f} (DIS medium {rows[-1]['baselines']['dis-medium']['value']:.3f})")
    cams = load_cameras(sd, paths, (w, h), "bench")
    if {"depth", "masks"} & set(stages):
        _, td = _run_worker("depth", p["depth"], {"frames": fd, "sfm": sd}, os.path.join(work, "depth"))
    if "depth" in stages:
        t = time.perf_counter()
        base = triangulated_depth(imgs, cams)
        tb = (time.perf_counter() - t) / n
        ours, theirs = [], []
        for i in range(n):
            gt = np.load(os.path.join(sd, "gt", "depth", f"{i:06d}.npy")).astype(np.float64)
            d = np.load(depth_file(os.path.join(work, "depth"), f"{i:06d}")).astype(np.float64)
            ours.append(abs_rel_aligned(d, gt)[0])
            theirs.append(abs_rel_aligned(base[i].astype(np.float64), gt)[0])
        rows.append(dict(label, stage="depth", metric="AbsRel", ours=float(np.mean(ours)), ours_s=td / n,
                         baselines={"triangulated DIS medium + fill": {"value": float(np.mean(theirs)), "s": tb}}))
        log(f"bench suite: {name} depth AbsRel {rows[-1]['ours']:.4f}")
    if "masks" in stages:
        rm, tm = _run_worker("masks", p["masks"], {"frames": fd, "sfm": sd, "flow": os.path.join(work, "flow"),
                                                    "depth": os.path.join(work, "depth")}, os.path.join(work, "masks"))
        t = time.perf_counter()
        base = homography_masks(imgs)
        tb = (time.perf_counter() - t) / n
        ours_i, ours_u, th_i, th_u, fp = 0, 0, 0, 0, []
        for i in range(n):
            gt = gt_masks[i]
            if gt is None:
                continue
            pm = cv2().imread(mask_file(os.path.join(work, "masks"), f"{i:06d}"), cv2().IMREAD_GRAYSCALE) > 127
            ours_i += (pm & gt).sum()
            ours_u += (pm | gt).sum()
            th_i += (base[i] & gt).sum()
            th_u += (base[i] | gt).sum()
            fp.append(float((pm & ~gt).mean()))
        iou_or_none = lambda i, u: float(i / u) if has_mover and u else None  # noqa: E731
        rows.append(dict(label, stage="masks", metric="IoU", ours=iou_or_none(ours_i, ours_u), ours_s=tm / n,
                         false_positive_fraction=float(np.mean(fp)) if fp else None, has_mover=has_mover,
                         moving_fraction=rm["moving_fraction"],
                         baselines={"homography residual": {"value": iou_or_none(th_i, th_u), "s": tb}}))
        log(f"bench suite: {name} masks IoU {rows[-1]['ours']}")
    return rows


def _umeyama_ate(src, dst):
    """RMSE of ``src`` camera centres Sim(3)-aligned to ``dst`` (Umeyama), and the path length of dst."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    var = (xs ** 2).sum() / len(src)
    scale = np.trace(np.diag(D) @ S) / max(var, 1e-12)
    aligned = scale * (R @ xs.T).T + mu_d
    path = float(np.linalg.norm(np.diff(dst, axis=0), axis=1).sum())
    return float(np.sqrt(((aligned - dst) ** 2).sum(1).mean())), path


def pycolmap_defaults(p, out):
    """The plain baseline for poses: pycolmap's defaults on the scene's frames — SIFT with one shared
    camera, sequential matching (no loop detection: it needs a downloaded vocabulary), incremental
    mapping, the largest model — scored like the sfm stage: registered fraction, ATE after Sim(3)
    alignment as a fraction of the true path, focal error."""
    import json
    import shutil
    import pycolmap
    rows = []
    for sc in p["scenes"]:
        d = sc["dir"]
        work = os.path.join(out, "work", sc["name"], "colmap-defaults")
        shutil.rmtree(work, ignore_errors=True)
        os.makedirs(work)
        db = os.path.join(work, "database.db")
        img_dir = os.path.join(d, "frames")
        with open(os.path.join(d, "transforms.json")) as f:
            gt = json.load(f)
        names = [os.path.basename(fr["file_path"]) for fr in gt["frames"]]
        t = time.perf_counter()
        row = {"scene": sc["name"], "registered_fraction": 0.0, "ate_rel": None, "focal_rel": None}
        try:
            pycolmap.extract_features(db, img_dir, camera_mode=pycolmap.CameraMode.SINGLE, device=pycolmap.Device.cpu)
            po = pycolmap.SequentialPairingOptions()
            po.loop_detection = False
            pycolmap.match_sequential(db, pairing_options=po, device=pycolmap.Device.cpu)
            recs = pycolmap.incremental_mapping(db, img_dir, work)
        except Exception as e:  # a failed reconstruction is a result of the baseline, not an error
            recs, row["error"] = {}, f"{type(e).__name__}: {e}"
        row["s"] = time.perf_counter() - t
        rec = max(recs.values(), key=lambda r: r.num_reg_images()) if recs else None
        if rec is not None:
            reg = {img.name: img for img in rec.images.values() if img.has_pose}
            row["registered_fraction"] = len(reg) / len(names)
            both = [i for i, nm in enumerate(names) if nm in reg]
            if len(both) >= 3:
                est = np.array([reg[names[i]].projection_center().ravel() for i in both])
                gtc = np.array([np.array(gt["frames"][i]["transform_matrix"])[:3, 3] for i in both])
                ate, path = _umeyama_ate(est, gtc)
                row["ate_rel"] = ate / max(path, 1e-12)
                cam = next(iter(rec.cameras.values()))
                row["focal_rel"] = float(cam.params[0]) * gt["w"] / cam.width / gt["fl_x"] - 1.0
        rows.append(row)
        log(f"bench suite: {sc['name']} pycolmap defaults: {row['registered_fraction']:.0%} registered, ATE {row['ate_rel']}")
    return rows


def suite_motorcycle(p, out):
    """The flow stage on real data in the same run: Middlebury Motorcycle as a two-frame clip
    (rectified, so the true flow is u = −disparity, v = 0), beside DIS medium and DeepFlow."""
    import shutil
    l, r, d = motorcycle()
    work = os.path.join(out, "work", "motorcycle")
    shutil.rmtree(work, ignore_errors=True)
    fd = os.path.join(work, "frames")
    os.makedirs(fd)
    for k, img in enumerate((l, r)):
        save_png(os.path.join(fd, f"{k:06d}.png"), img)
    h, w = d.shape
    write_json(os.path.join(fd, "frames.json"), {"width": w, "height": h, "frames": [
        {"file": f"{k:06d}.png", "source_index": k, "timestamp": 0, "time": k} for k in range(2)]})
    _, tf = _run_worker("flow", p["flow"], {"frames": fd}, os.path.join(work, "flow"))
    valid = np.isfinite(d)
    gt = np.stack([-np.where(valid, d, 0), np.zeros_like(d)], -1).astype(np.float32)
    ours = np.load(flow_file(os.path.join(work, "flow"), "000000", "fwd"))
    epe = lambda f: float(np.sqrt(((f - gt) ** 2).sum(-1))[valid].mean())  # noqa: E731
    base = {}
    for k in ("dis-medium", "deepflow"):
        t = time.perf_counter()
        f = _flow_fn(k)(l, r)
        base[k] = {"value": epe(f), "s": time.perf_counter() - t}
    return dict(scene="motorcycle (Middlebury)", half="real", size=f"{w}x{h}", frames=2, stage="flow",
                metric="EPE px", ours=epe(ours), ours_s=tf / 2, baselines=base)


def bench_suite(p, out):
    rows = []
    if "flow" in p["stages"] and p.get("motorcycle", True):
        rows.append(suite_motorcycle(p, out))
    scenes = p["scenes"]
    for k, sc in enumerate(scenes):
        for r in suite_scene(sc["dir"], sc["name"], p, os.path.join(out, "work", sc["name"])):
            r["half"] = sc["half"]
            rows.append(r)
        progress(k + 1, len(scenes), f"bench suite {sc['name']}")
    return rows


def table(rows):
    if not rows:
        return ""
    keys = [k for k in rows[0] if k != "montage"]
    fmt = lambda v: "—" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))  # noqa: E731
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(fmt(r.get(k)) for k in keys) + " |" for r in rows]
    return "\n".join(lines)


def run(request):
    p = request["params"]
    out = request["out_dir"]
    os.makedirs(out, exist_ok=True)
    what = p.get("what")
    cv2().setNumThreads(0)
    if what == "make_scene":
        from .common.synth import make_scene
        return make_scene(out, n=int(p.get("frames", 8)), w=int(p.get("w", 192)), h=int(p.get("h", 108)),
                          seed=int(p.get("seed", 0)), blur=float(p.get("blur", 1.5)))
    DIS.update(p["dis_defaults"])
    fn = {"flow": bench_flow, "depth": bench_depth, "masks": bench_masks, "suite": bench_suite,
          "poses_baseline": pycolmap_defaults}.get(what)
    if fn is None:
        raise WorkerError(f"bench: 'what' must be flow, depth, masks, suite or make_scene, got {what!r}")
    rows = fn(p, out)
    if what in ("suite", "poses_baseline"):
        res = {"what": what, "rows": rows}
        write_json(os.path.join(out, "bench_suite.json"), res)
        return res
    res = {"what": what, "rows": rows, "table": table(rows)}
    write_json(os.path.join(out, f"bench_{what}.json"), res)
    with open(os.path.join(out, f"bench_{what}.md"), "w") as f:
        f.write(res["table"] + "\n")
    return res
