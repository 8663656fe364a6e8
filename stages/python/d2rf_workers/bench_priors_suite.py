"""The benchmark suite: every prior of each suite scene from the stage's own worker, scored beside a
plain library baseline on the same frames; and pycolmap's defaults as the poses baseline."""
import os
import time

import numpy as np

from .protocol import log, progress
from .common.artifacts import depth_file, flow_file, mask_file
from .common.io import cv2, load_cameras, load_frames, write_json, save_png
from .bench_priors_base import _flow_fn, _gt_flows, _gt_mask, _run_worker, abs_rel_aligned, motorcycle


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


def mover_rho_ratio(sd, cams, gt_masks):
    """How a static-scene check sees the movers: the true flow i→i+1 triangulated with the true
    cameras, on the mover's pixels, as apparent ρ over true ρ (median per frame). Negative: it would
    have to be behind the camera (the checks see that); positive, steady and ≠ 1 over the clip: it
    looks like a static object at another depth (a sideways mover at a steady speed under a sideways
    camera), which no flow-and-pose check can tell apart. Returns {median, min, max} over the frames,
    or None."""
    from .common.geom import triangulate
    flows, per_frame = _gt_flows(sd, len(gt_masks)), []
    for i, f in enumerate(flows):
        m = gt_masks[i]
        if f is None or m is None or not m.any():
            continue
        R, t = cams.relative(i, i + 1)
        rho, _, _, ok = triangulate(f, cams.K[i], cams.K[i + 1], R, t)
        z = np.load(os.path.join(sd, "gt", "depth", f"{i:06d}.npy")).astype(np.float64)
        sel = m & ok & np.isfinite(rho) & np.isfinite(z) & (z > 0)
        if sel.sum() >= 20:
            per_frame.append(float(np.median(rho[sel] * z[sel])))
    if not per_frame:
        return None
    return {"median": float(np.median(per_frame)), "min": float(min(per_frame)), "max": float(max(per_frame))}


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
        flow_summary, tf = _run_worker("flow", p["flow"], {"frames": fd}, os.path.join(work, "flow"))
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
                         ours_s=tf / max(2 * (n - 1), 1), ours_method=flow_summary["method"],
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
                         mover_rho_ratio=mover_rho_ratio(sd, cams, gt_masks) if has_mover else None,
                         baselines={"homography residual": {"value": iou_or_none(th_i, th_u), "s": tb,
                                                            "moving_fraction": float(np.mean([b.mean() for b in base]))}}))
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
