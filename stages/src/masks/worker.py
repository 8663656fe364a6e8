"""masks worker: moving-region masks from flow against the camera's own motion.

For frame i and each neighbour j = i±1 with a flow (flow artifact) and a pose (sfm artifact):
1. Epipolar evidence: Sampson distance (px) of the correspondence (x, x + f) to F = K_j⁻ᵀ[t]ₓR K_i⁻¹.
   Needs no depth, so it is immune to the depth's unknown scale; blind to motion along epipolar lines.
2. Rigid-flow evidence: the depth map's disparity is related to the true inverse depth by an unknown
   scale and shift; both are fitted per frame and neighbour (iteratively reweighted least squares of the
   flow-triangulated inverse depth against the disparity, weighted by leverage², on consistent pixels
   with a small epipolar residual). The rigid flow induced by the fitted depth and the relative pose is
   then compared with the observed flow. Its threshold grows with the depth-induced (parallax) part of
   the flow, since depth errors scale with it.
   3rd evidence (``range_check``): flow that triangulates behind the camera (ρ < 0) or much nearer than
   the SfM's near bound (ρ > 2/near) cannot be static; its excess (px of flow) counts like a Sampson distance.
   score = max(sampson / epipolar_px, residual / (rigid_px + rigid_rel · parallax)), on pixels whose flow
   passed the forward-backward check; the scores of both neighbours are max-combined (as NSFF does).
   Multi-view evidence (frames ±``multiview_offsets``; flows computed here with the flow stage's
   classical method, DIS or the DeepFlow its probe chose, DIS after an ONNX model):
   the flow to every such neighbour is triangulated against the poses; a static point gives one
   inverse depth from all of them (common.multiview.motion_score: disagreement with the weighted
   median, min over past/future sides, fused depth behind the camera; the threshold grows by
   ``multiview_rel`` × the parallax towards each neighbour). It sees motion along the epipolar
   lines that the two-frame checks cannot; max-combined with them (``pair_evidence``). Neighbours
   past ``multiview_max_parallax_px`` of median parallax (at 192 px width) are left out, as the
   depth stage does (common.multiview.within_parallax): an orbiting camera's far views, whose flow
   fails.
   The score map is smoothed edge-aware with the frame as guide (``refine_lambda``, FGS).
3. score > 1, then morphological cleaning: opening (disk ``open_radius``), components smaller than
   ``min_area`` (fraction of the image) dropped, holes filled, closing, dilation (disk ``dilate_radius``).
4. Optional: an ONNX segmentation model (``--seg-model``) OR-ed in: classes ``seg.classes`` of its
   argmax output (N,C,H,W), or probability > ``seg.threshold`` for a 1-channel output.
Frames without an SfM pose, or with ``geometry="flow"``, use a fundamental matrix estimated from the flow
itself (MAGSAC) and the epipolar evidence only.
Output: masks/000000.png (255 = moving), colmap_masks/<frame file>.png (COLMAP: 0 = ignore, so moving →
0), preview/000000.png (frame with the mask in red), summary.json with "moving_fraction".
"""
import json
import os
import time

import numpy as np

from .protocol import WorkerError, log, progress
from .common.artifacts import depth_file, flow_file, flow_mask_file, mask_file
from .common.flow import METHODS as CLASSICAL
from .common.geom import fundamental, project, sampson, triangulate
from .common.multiview import FlowCache, motion_score, neighbours, observe, refine_score, within_parallax
from .common.io import (cv2, load_bounds, load_cameras, load_frames, parallel_map, save_png, set_cv_threads, stem,
                        write_json, write_run_facts, n_threads)

STAGE = "masks"


def _disk(r):
    c = cv2()
    r = int(r)
    return c.getStructuringElement(c.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)) if r > 0 else None


def clean(mask, p):
    """Morphological cleaning of a boolean mask."""
    c = cv2()
    m = mask.astype(np.uint8)
    h, w = m.shape
    k = _disk(p["open_radius"])
    if k is not None:
        m = c.morphologyEx(m, c.MORPH_OPEN, k)
    k = _disk(p["close_radius"])
    if k is not None:
        m = c.morphologyEx(m, c.MORPH_CLOSE, k)
    min_area = float(p["min_area"]) * h * w
    n, lab, st, _ = c.connectedComponentsWithStats(m, connectivity=8)
    keep = np.zeros(n, bool)
    keep[1:] = st[1:, c.CC_STAT_AREA] >= min_area
    m = keep[lab].astype(np.uint8)
    if p["fill_holes"]:
        inv = (1 - m).astype(np.uint8)
        n2, lab2, st2, _ = c.connectedComponentsWithStats(inv, connectivity=4)
        border = set(np.unique(np.concatenate([lab2[0], lab2[-1], lab2[:, 0], lab2[:, -1]])).tolist())
        small = np.array([i not in border and st2[i, c.CC_STAT_AREA] < 0.05 * h * w for i in range(n2)])
        if n2 > 1:
            m = np.where(small[lab2] & (inv > 0), 1, m).astype(np.uint8)
    k = _disk(p["dilate_radius"])
    if k is not None:
        m = c.dilate(m, k)
    return m > 0


def _read_flow(flow_dir, name, kind):
    f, mp = flow_file(flow_dir, name, kind), flow_mask_file(flow_dir, name, kind)
    if not os.path.exists(f):
        return None, None
    try:
        flow = np.load(f).astype(np.float32)
    except Exception as e:  # a corrupt artifact file
        raise WorkerError(f"{STAGE}: cannot read flow {f}: {e}", f)
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise WorkerError(f"{STAGE}: flow {f} has shape {list(flow.shape)}, expected H×W×2", f)
    m = cv2().imread(mp, cv2().IMREAD_GRAYSCALE)
    mask = (m > 127) if m is not None else np.ones(flow.shape[:2], bool)
    return flow, mask


def fit_scale_shift(rho_obs, disp, wt, iters=5):
    """Robust (IRLS, Cauchy) fit rho_obs ≈ a·disp + b with weights wt; returns (a, b)."""
    sel = wt > 0
    if sel.sum() < 20:
        return None
    x, y, w0 = disp[sel].astype(np.float64), rho_obs[sel].astype(np.float64), wt[sel].astype(np.float64)
    if x.size > 40000:
        idx = np.linspace(0, x.size - 1, 40000).astype(int)
        x, y, w0 = x[idx], y[idx], w0[idx]
    w = w0.copy()
    a, b = 0.0, float(np.median(y))
    for _ in range(iters):
        A = np.stack([x, np.ones_like(x)], 1) * np.sqrt(w)[:, None]
        try:
            sol, *_ = np.linalg.lstsq(A, y * np.sqrt(w), rcond=None)
        except np.linalg.LinAlgError:
            return None
        a, b = float(sol[0]), float(sol[1])
        r = y - (a * x + b)
        s = 1.4826 * np.median(np.abs(r)) + 1e-12
        w = w0 / (1 + (r / (2.5 * s)) ** 2)
    return a, b


def fundamental_from_flow(flow, ok, max_pts=3000, thr=0.5):
    c = cv2()
    h, w = flow.shape[:2]
    ys, xs = np.nonzero(ok)
    if xs.size < 50:
        return None
    idx = np.random.default_rng(0).choice(xs.size, min(max_pts, xs.size), replace=False)
    p1 = np.stack([xs[idx], ys[idx]], 1).astype(np.float64)
    p2 = p1 + flow[ys[idx], xs[idx]].astype(np.float64)
    try:
        F, inl = c.findFundamentalMat(p1, p2, c.USAC_MAGSAC, thr, 0.999, 2000)
    except c.error:
        return None
    if F is None or F.shape != (3, 3):
        return None
    return F


def multiview_method(flow_dir):
    """The classical method of the multi-view flows: the flow stage's own where it used one (its
    probe takes DeepFlow for a clip of weak or repetitive texture, where DIS's flows fail, and
    more so between far frames), else DIS (an ONNX flow model)."""
    try:
        with open(os.path.join(flow_dir, "summary.json")) as f:
            method = json.load(f).get("method")
    except (OSError, ValueError):
        method = None
    return method if method in CLASSICAL else "dis"


def evidence(i, j, flow, ok, cams, disp, p, use_poses):
    """Motion score map (>1 = moving) of frame i from its flow towards j, and fit info."""
    h, w = flow.shape[:2]
    epi_px = float(p["epipolar_px"])
    info = {"neighbor": j}
    if use_poses:
        R, t = cams.relative(i, j)
        K_i, K_j = cams.K[i], cams.K[j]
        F = fundamental(K_i, K_j, R, t)
    else:
        F = fundamental_from_flow(flow, ok)
        info["geometry"] = "flow"
        if F is None:
            info["skipped"] = "too few consistent pixels to estimate the epipolar geometry"
            return np.zeros((h, w), np.float32), info
    # baseline leverage: does the camera translate enough for epipolar lines to mean anything?
    score = np.zeros((h, w), np.float64)
    if use_poses:
        rho_obs, lever, resid, valid = triangulate(flow, K_i, K_j, R, t)
        has_baseline = np.linalg.norm(t) > 1e-9
        if has_baseline:
            samp = sampson(flow, F)
            # adaptive threshold: the flow's own noise (robust spread of the Sampson distance on
            # consistent pixels) times noise_k, never below epipolar_px
            sel = ok & valid
            noise = 1.4826 * float(np.median(samp[sel])) if sel.any() else epi_px
            epi_px = max(epi_px, float(p["noise_k"]) * noise)
            info["epipolar_threshold_px"] = round(epi_px, 4)
            along = np.zeros_like(samp)
            if p["range_check"]:
                # a static point lies in front of the camera (ρ ≥ 0) and not much nearer than the SfM's
                # near bound: flow that needs ρ outside that range is motion (scale-free: ρ and the
                # bounds share the poses' scale). Evidence in px of flow = |ρ excess| · leverage.
                rho_max = p.get("_rho_max")
                over = np.maximum(0.0, -rho_obs)
                if rho_max:
                    over = np.maximum(over, rho_obs - rho_max)
                along = np.where(valid, over * lever, 0.0)
            # off-line (Sampson) and along-line (range excess) displacements are orthogonal
            score = np.maximum(score, np.sqrt(samp ** 2 + along ** 2) / epi_px)
        # without a baseline the rigid flow is the rotation's homography and needs no depth
        rigid_on = p["rigid"] and (disp is not None or not has_baseline)
        if rigid_on:
            fit = None
            if disp is not None and has_baseline and lever.mean() > 1e-6:
                static = ok & valid & (resid < epi_px) & np.isfinite(disp)
                fit = fit_scale_shift(rho_obs, disp, np.where(static, lever ** 2, 0.0))
            if fit is None:
                rho = np.zeros((h, w))  # no baseline: rigid flow is the rotation's homography
                info["depth_fit"] = None
            else:
                a, b = fit
                rho = np.clip(a * disp + b, 0, None)
                info["depth_fit"] = {"scale": a, "shift": b}
            rigid = project(rho, K_i, K_j, R, t)
            rot = project(np.zeros((h, w)), K_i, K_j, R, t)
            parallax = np.sqrt(((rigid - rot) ** 2).sum(-1))
            res = np.sqrt(((flow - rigid) ** 2).sum(-1))
            thr = float(p["rigid_px"]) + float(p["rigid_rel"]) * parallax
            score = np.maximum(score, res / thr)
    else:
        samp = sampson(flow, F)
        noise = 1.4826 * float(np.median(samp[ok])) if ok.any() else epi_px
        epi_px = max(epi_px, float(p["noise_k"]) * noise)
        score = samp / epi_px
    score = np.where(ok, score, 0.0)
    return score.astype(np.float32), info


def run(request):
    p = request["params"]
    inputs = request["inputs"]
    files = request.get("files") or {}
    out = request["out_dir"]
    threads = 0  # all cores
    for need in ("frames", "flow"):
        if not inputs.get(need):
            raise WorkerError(f"{STAGE}: no {need} input")
    imgs, (w, h), paths, _ = load_frames(inputs["frames"], STAGE, threads)
    n = len(imgs)
    geometry = p["geometry"]
    if geometry not in ("poses", "flow"):
        raise WorkerError(f"{STAGE}: masks.geometry must be poses or flow, got {geometry!r}")
    cams = None
    if geometry == "poses":
        if not inputs.get("sfm"):
            raise WorkerError(f"{STAGE}: masks.geometry=poses needs the sfm input")
        cams = load_cameras(inputs["sfm"], paths, (w, h), STAGE)
    depth_dir = inputs.get("depth")
    p = dict(p)
    if cams is not None and p["range_check"]:
        b = load_bounds(inputs["sfm"])
        p["_rho_max"] = float(1.0 / (0.5 * b[:, 0].min())) if b is not None and b[:, 0].min() > 0 else None
    seg = None
    if files.get("seg_model"):
        from .common.onnx import OnnxModel
        seg = OnnxModel(files["seg_model"], "seg", STAGE, p["seg"], p["providers"],
                        threads=n_threads(threads))
        log(f"{STAGE}: segmentation model {seg.describe()}")
    t0 = time.perf_counter()
    set_cv_threads(threads)
    offsets = [int(k) for k in (p["multiview_offsets"] or [])]
    mv, mv_method = None, None
    if cams is not None and offsets and n > 1:
        mv_method = multiview_method(inputs["flow"])
        mv = FlowCache(imgs, mv_method, p["dis"], 1.0)
    pair_evidence = bool(p["pair_evidence"]) or mv is None
    max_par = float(p["multiview_max_parallax_px"]) * w / 192.0
    capped = {}  # frame → the neighbours left out past max_par

    def one(i):
        name = f"{i:06d}"
        disp = None
        if depth_dir:
            dp = depth_file(depth_dir, name)
            if os.path.exists(dp):
                try:
                    disp = np.load(dp).astype(np.float64)
                except Exception as e:  # corrupt artifact
                    raise WorkerError(f"{STAGE}: cannot read disparity {dp}: {e}", dp)
                if disp.shape != (h, w):
                    raise WorkerError(f"{STAGE}: disparity {dp} is {disp.shape[1]}x{disp.shape[0]}, frames "
                                      f"are {w}x{h}", dp)
        score = np.zeros((h, w), np.float32)
        infos = []
        if mv is not None and cams.registered[i]:
            obs = [observe(i, j, mv, cams) for j in neighbours(i, n, offsets) if cams.registered[j]]
            obs = [o for o in obs if o is not None]
            obs, far = within_parallax(i, obs, max_par)
            if far:
                capped[i] = far
            s_mv, _ = motion_score(obs, (h, w), float(p["multiview_noise_k"]),
                                   float(p["multiview_min_px"]), rel=float(p["multiview_rel"]))
            score = np.maximum(score, s_mv)
            infos.append({"multiview": [o["j"] for o in obs if o is not None]})
        for j, kind in ((i + 1, "fwd"), (i - 1, "bwd")):
            if not (0 <= j < n) or not pair_evidence:
                continue
            flow, ok = _read_flow(inputs["flow"], name, kind)
            if flow is None:
                continue
            if flow.shape[:2] != (h, w):
                raise WorkerError(f"{STAGE}: flow {name}_{kind} is {flow.shape[1]}x{flow.shape[0]}, frames are "
                                  f"{w}x{h}")
            use_poses = cams is not None and cams.registered[i] and cams.registered[j]
            s, info = evidence(i, j, flow, ok, cams, disp, p, use_poses)
            score = np.maximum(score, s)
            infos.append(info)
        score = refine_score(imgs[i], score, float(p["refine_lambda"]), float(p["refine_sigma"]))
        if mv is not None:
            mv.done(i)
        raw = score > 1.0
        m = clean(raw, p)
        if seg is not None:
            m |= seg.segment(imgs[i], f"frame {stem(paths[i])}")
        m8 = m.astype(np.uint8) * 255
        save_png(mask_file(out, name), m8)
        save_png(os.path.join(out, "colmap_masks", os.path.basename(paths[i]) + ".png"), 255 - m8)
        if p["previews"]:
            over = imgs[i].copy()
            over[m] = (0.5 * over[m] + [127, 0, 0]).astype(np.uint8)
            save_png(os.path.join(out, "preview", f"{name}.png"), over)
        return float(m.mean()), infos

    progress(0, n, "masks", force=True)
    res = parallel_map(one, range(n), threads, stage=STAGE, message="masks")
    dt = time.perf_counter() - t0
    fr = [r[0] for r in res]
    summary = {
        "moving_fraction": round(float(np.mean(fr)), 5),
        "per_frame": [round(x, 5) for x in fr],
        "frames": n, "width": w, "height": h, "geometry": geometry,
        "registered_frames": int(sum(cams.registered)) if cams else None,
        "used_depth": bool(depth_dir), "seg_model": seg.describe() if seg else None,
        "multiview_flow": mv_method,
        "fits": [r[1] for r in res],
        "beyond_parallax": {f"{i:06d}": js for i, js in sorted(capped.items())},
        "files": {"masks": "masks/{i:06d}.png (255 = moving)",
                  "colmap_masks": "colmap_masks/<frame file>.png (COLMAP convention: 0 = moving, ignore)"},
    }
    write_json(os.path.join(out, "summary.json"), summary)
    timing = {"seconds": round(dt, 3), "seconds_per_frame": round(dt / n, 4)}
    write_run_facts(out, timing)
    log(f"{STAGE}: {n} frames in {dt:.2f} s; moving fraction {summary['moving_fraction']:.3f}")
    return {**{k: v for k, v in summary.items() if k not in ("fits", "per_frame")}, **timing}
