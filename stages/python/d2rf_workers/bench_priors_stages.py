"""The flow, depth and masks benches: each stage's method against ground truth and real data, timed."""
import os
import time

import numpy as np

from .protocol import WorkerError, log, progress
from .common.artifacts import flow_file, mask_file
from .common.io import Cameras, cv2, load_cameras, load_frames, write_json, save_png, flow_to_rgb
from .bench_priors_base import (FLOW_CONFIGS, _flow_fn, _gt_flows, _gt_mask, _run_worker, _timeit, _timeit_vs,
                                abs_rel_aligned, motorcycle, scene_dirs)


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
