"""depth worker: per-frame disparity (relative inverse depth) at training resolution.

Two paths:
- ``onnx``: a user's monocular depth model (MiDaS / DPT / Depth-Anything exports; see common.onnx for
  the I/O contract and pre-processing). Confidence = 1.
- ``classical`` (no model): multi-view triangulation from dense flow and the SfM poses. For each frame and
  each neighbour at the offsets ±``offsets`` it computes flow both ways, keeps
  forward-backward consistent pixels, triangulates inverse depth ρ along the epipolar line (least squares
  on the flow correspondence), weights by leverage² (parallax per unit ρ) and by the epipolar residual,
  fuses the neighbours (after a gate around the weighted median, their weighted ``fuse_quantile``-th
  quantile: next to a depth edge the background's flow is pulled towards the foreground's,
  so there the neighbours' values are biased near; < 0 = the weighted mean). Pixels that the
  multi-view check (common.multiview.motion_score) finds moving are left out and filled from their
  surroundings (``fill_lambda_moving``); with ``moving_fill = ring`` each connected moving
  region is then blended (``moving_ring_weight``) towards one value, the ``moving_ring_percentile``-th
  percentile of the disparity on the static ring around it (a mover occludes its surroundings and stands on the ground it touches: its nearest
  static neighbours share its depth). For sideways baselines with a median parallax ≥
  ``stereo_min_disparity_px``, SGBM on the pair rectified with the relative pose (common.geom.stereo_rho:
  3-way, colour, block ``stereo_block``, padded so the left border is matched, values below
  ``stereo_min_disparity_frac`` × the flow's 0.5th-percentile disparity dropped) replaces the
  triangulation where it has a value; its holes (occlusions, no texture) are filled along the rectified
  rows from the background side (``stereo_fill = background``; ``triangulation`` keeps the triangulated
  values there). Holes are filled / smoothed edge-aware from the image
  (fast global smoother, confidence-weighted; lambdas are for a 192-px-wide frame, scaled by
  (width/192)²). The result is median-filtered (``median_px`` at 192 px width; SGBM's values are kept)
  and then averaged over time (temporal_fuse): each frame with the maps of frames i ± ``temporal_offsets``
  carried over with the poses, where they agree within ``temporal_tolerance``; moving pixels keep their
  own values. Units are 1/z in the SfM's scale; the field's depth losses are scale-shift invariant.
Output: depth/000000.npy (float32 H×W disparity), confidence/000000.npy (float32 0..1),
preview/000000.png (turbo colour map), summary.json.
"""
import os
import time
import warnings

import numpy as np

from .protocol import WorkerError, log, progress
from .common.artifacts import confidence_file, depth_file
from .common.geom import fill_edge_aware, median_filter, sideways, stereo_rho
from .common.multiview import (FlowCache, motion_score, neighbours, observe, refine_score, weighted_median,
                               weighted_quantile, within_parallax)
from .common.io import (check_finite, consistency_mask, disparity_to_rgb, load_bounds, load_cameras,
                        load_frames, n_threads, parallel_map, save_npy, save_png, set_cv_threads, stem,
                        write_json, write_run_facts)

STAGE = "depth"


def ring_fill(filled, moving, ring_px, pct, weight=1.0):
    """Each connected moving region is blended (weight) towards one value: the pct-th percentile of the
    disparity on the static ring around it (ring_px wide). A moving object occludes its surroundings and touches the ground it
    stands on, so the nearest of its static neighbours (high disparity percentile) is its own depth."""
    from .common.io import cv2
    c = cv2()
    n, lab = c.connectedComponents(moving.astype(np.uint8), connectivity=8)
    out = filled.copy()
    k = c.getStructuringElement(c.MORPH_ELLIPSE, (2 * ring_px + 1, 2 * ring_px + 1))
    for r in range(1, n):
        comp = lab == r
        ring = (c.dilate(comp.astype(np.uint8), k) > 0) & ~moving
        vals = filled[ring]
        vals = vals[np.isfinite(vals)]
        if vals.size >= 4:
            out[comp] = weight * np.percentile(vals, pct) + (1 - weight) * filled[comp]
    return out


def temporal_fuse(disps, movings, keeps, cams, offsets, tol):
    """Each frame's disparity averaged with its neighbours' (frames i ± offsets), carried over with the
    poses: pixel x of frame i at its own ρ_i lands at q in frame j, frame j's ρ_j(q) is taken back into
    frame i's coordinates, and the values within ``tol`` (relative) of ρ_i are averaged with it. Moving
    pixels of frame j are not used; pixels of frame i in ``keeps`` (moving, or from SGBM) keep their own
    value. The fused flow's errors differ from frame to frame (other neighbours, other defocus), the
    scene does not."""
    from .common.io import cv2, pixel_grid
    c = cv2()
    n = len(disps)
    h, w = disps[0].shape
    xs, ys = pixel_grid(h, w)
    pix = np.stack([xs, ys, np.ones_like(xs)], -1).astype(np.float64)
    out = []
    for i in range(n):
        di = disps[i].astype(np.float64)
        acc, cnt = di.copy(), np.ones_like(di)
        ray = pix @ np.linalg.inv(cams.K[i]).T
        for j in neighbours(i, n, offsets):
            if not (cams.registered[i] and cams.registered[j]):
                continue
            R, t = cams.relative(i, j)
            q = ((ray / di[..., None]) @ R.T + t) @ cams.K[j].T
            front = q[..., 2] > 1e-9
            qz = np.where(front, q[..., 2], 1.0)
            qx, qy = (q[..., 0] / qz).astype(np.float32), (q[..., 1] / qz).astype(np.float32)
            rj = c.remap(disps[j].astype(np.float32), qx, qy, c.INTER_LINEAR, borderMode=c.BORDER_CONSTANT,
                         borderValue=float("nan")).astype(np.float64)
            mj = movings[j] if movings[j] is not None else np.zeros((h, w), bool)
            mj = c.remap(mj.astype(np.uint8), qx, qy, c.INTER_NEAREST, borderMode=c.BORDER_CONSTANT, borderValue=1) > 0
            with np.errstate(divide="ignore", invalid="ignore"):
                Xj = np.stack([qx, qy, np.ones_like(qx)], -1).astype(np.float64) @ np.linalg.inv(cams.K[j]).T / rj[..., None]
                cz = ((Xj - t) @ R)[..., 2]  # Rᵀ(X_j − t): back in camera i
                ci = 1.0 / cz
            ok = front & np.isfinite(ci) & (ci > 0) & ~mj & (np.abs(ci - di) <= tol * di)
            acc += np.where(ok, ci, 0.0)
            cnt += ok
        f = acc / cnt
        if keeps[i] is not None:
            f = np.where(keeps[i], di, f)
        out.append(f.astype(np.float32))
    return out


def classical_depth(imgs, cams, params, threads=0, on_done=None):
    """Disparity and confidence for every frame from flow triangulation; returns (disps, confs, stats)."""
    n = len(imgs)
    h, w = imgs[0].shape[:2]
    offsets = params["offsets"]
    if not offsets:
        offsets = list(range(1, max(1, int(params["neighbors"])) + 1))
    method = params["flow_method"]
    dis = params["dis"]
    fscale = float(params["flow_scale"])
    sigma_flow = float(params["flow_sigma_px"])
    resid_px = float(params["max_epipolar_px"])
    exclude = bool(params["exclude_moving"])
    lam_scale = (w / 192.0) ** 2  # smoothing lambdas are given for a 192-px-wide frame
    flows = FlowCache(imgs, method, dis, fscale)
    stereo = bool(params["stereo"])
    min_side = float(params["stereo_min_sideways"])
    min_disp = float(params["stereo_min_disparity_px"])
    stereo_conf = float(params["stereo_confidence"])
    tri_weight = float(params["stereo_hole_weight"])  # triangulation's weight in SGBM holes
    s_block = int(params["stereo_block"])
    s_uniq = float(params["stereo_uniqueness"])
    s_lr = float(params["stereo_lr_tol_px"])
    s_minfrac = float(params["stereo_min_disparity_frac"])
    s_fill = params["stereo_fill"]
    s_fill_conf = float(params["stereo_fill_confidence"])
    fuse_q = float(params["fuse_quantile"])

    max_par = float(params["max_parallax_px"]) * w / 192.0
    capped = {}

    def one(i):
        obs = [observe(i, j, flows, cams) for j in neighbours(i, n, offsets)]
        obs = [o for o in obs if o is not None]
        obs, far = within_parallax(i, obs, max_par)
        if far:
            capped[i] = far
        if not obs:
            flows.done(i)
            return None, None, 0.0, None, None
        score, rstar = motion_score(obs, (h, w), float(params["motion_noise_k"]),
                                    float(params["motion_min_px"]))
        if exclude and len(obs) > 1:
            score = refine_score(imgs[i], score, float(params["motion_refine_lambda"]) * lam_scale, 8.0)
            moving = score > 1.0
        else:
            moving = np.zeros((h, w), bool)
        rhos, wts = [], []
        for o in obs:
            wt = o["lever"] ** 2 * np.exp(-(o["resid"] / resid_px) ** 2) * (o["ok"] & (o["rho"] > 0) & ~moving)
            if not (cams.registered[i] and cams.registered[o["j"]]):
                wt = wt * 0.25
            rhos.append(np.where(o["ok"], o["rho"], 0.0))
            wts.append(wt)
        rhos, wts = np.stack(rhos), np.stack(wts)
        # robust: drop neighbours' values far from the weighted median
        if len(rhos) > 2:
            med = np.nan_to_num(weighted_median(rhos, wts))
            wts = wts * (np.abs(rhos - med) <= 0.25 * np.abs(med) + 1e-12)
        sw = wts.sum(0)
        if fuse_q >= 0:
            # a low weighted quantile: next to a depth edge the flow of the background is pulled
            # towards the foreground's (patches straddle the edge, defocus mixes the two), so the
            # neighbours' values there are biased near; elsewhere they agree and any quantile will do
            rho = np.nan_to_num(weighted_quantile(rhos, wts, fuse_q))
        else:
            rho = (rhos * wts).sum(0) / np.maximum(sw, 1e-30)
        # relative error of the fused value: sigma_rho / rho, sigma_rho = sigma_flow / sqrt(sum lever²)
        rel = sigma_flow / np.sqrt(np.maximum(sw, 1e-30)) / np.maximum(np.abs(rho), 1e-30)
        conf = np.where(sw > 0, 1.0 / (1.0 + (rel / 0.05) ** 2), 0.0)
        from_stereo = None
        if stereo:
            st = stereo_views(i, obs, moving)
            if st is not None:
                rs, rsf = st
                use = np.isfinite(rs) & (rs > 0) & ~moving
                rho = np.where(use, rs, rho)
                conf = np.where(use, np.maximum(conf, stereo_conf), conf * tri_weight)
                if s_fill == "background":
                    # SGBM's holes (occlusions, no texture): filled along the rectified rows from the
                    # background side; that value, not the triangulation, carries them
                    fill = ~use & np.isfinite(rsf) & (rsf > 0) & ~moving
                    rho = np.where(fill, rsf, rho)
                    conf = np.where(fill, s_fill_conf, conf)
                    use = use | fill
                sw = np.where(use, 1.0, sw)
                from_stereo = use
        flows.done(i)
        return rho, conf, float((sw > 0).mean()), moving, from_stereo

    def stereo_views(i, obs, moving):
        """Median SGBM inverse depth over the sideways neighbours with enough parallax (None if none)."""
        srs = []
        for o in obs:
            j = o["j"]
            R, t = cams.relative(i, j)
            sel = o["ok"] & ~moving
            if sideways(R, t) < min_side or not sel.any():
                continue
            par = float(np.median(np.abs(o["rho"][sel]) * o["lever"][sel]))
            if par < min_disp:
                continue
            f = flows(i, j)
            fx = np.abs(f[..., 0][sel])
            maxd = float(np.percentile(fx, 99.5))
            mind = s_minfrac * float(np.percentile(fx, 0.5))
            try:
                s = stereo_rho(imgs[i], imgs[j], cams.K[i], cams.K[j], R, t, maxd, s_block, s_uniq, s_lr, mind)
            except Exception as e:  # degenerate rectification (cv2.error): skip this pair
                log(f"{STAGE}: stereo on frames {i}, {j} skipped ({str(e).splitlines()[0][:120]})")
                s = None
            if s is not None:
                srs.append(s)
        if not srs:
            return None
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return tuple(np.nanmedian(np.stack([x[k] for x in srs]), axis=0) for k in (0, 1))

    set_cv_threads(threads)
    raw = parallel_map(one, range(n), threads)
    out_d, out_c, cover = [], [], []
    good = [r[0] for r in raw if r[0] is not None]
    if not good:
        raise WorkerError(f"{STAGE}: the camera does not move between frames (no baseline), so depth "
                          "cannot be triangulated; give a monocular model with --depth-model FILE.onnx")
    allv = np.concatenate([g[np.isfinite(g) & (g > 0)].ravel()[::97] for g in good])
    lo, hi = (np.percentile(allv, [0.5, 99.5]) if allv.size else (1e-3, 1.0))
    lam = float(params["fill_lambda"]) * lam_scale
    sig = float(params["fill_sigma"])
    lam_m = float(params["fill_lambda_moving"]) * lam_scale
    m_fill = params["moving_fill"]
    m_ring = max(1, int(round(float(params["moving_ring_px"]) * w / 192.0)))
    m_pct = float(params["moving_ring_percentile"])
    m_wt = float(params["moving_ring_weight"])
    sig_m = float(params["fill_sigma_moving"])
    med_r = int(round(float(params["median_px"]) * w / 192.0))
    t_offsets = params["temporal_offsets"]
    t_tol = float(params["temporal_tolerance"])
    for i, (rho, conf, cov, moving, from_stereo) in enumerate(raw):
        if rho is None:
            rho, conf = np.full((h, w), np.median(allv) if allv.size else 1.0), np.zeros((h, w))
        rho = np.clip(np.nan_to_num(rho, nan=lo), lo, hi)
        conf = np.nan_to_num(conf).astype(np.float32)
        filled = fill_edge_aware(imgs[i], rho, conf, lam, sig)
        if lam_m > 0 and moving is not None and moving.any():
            # moving regions have no triangulated depth: a wider fill from their surroundings
            filled = np.where(moving, fill_edge_aware(imgs[i], rho, conf, lam_m, sig_m), filled)
            if m_fill == "ring":
                filled = ring_fill(filled, moving, m_ring, m_pct, m_wt)
        keep = float(params["keep_confident"])
        a = np.clip(conf * keep, 0, 1)
        d = np.clip(a * rho + (1 - a) * filled, lo, hi).astype(np.float32)
        if med_r > 0:
            # speckle and streaks of the fused flow, a few px wide (SGBM's values keep their edges)
            md = median_filter(d, med_r)
            d = md if from_stereo is None else np.where(from_stereo, d, md)
        out_d.append(np.clip(d, lo, hi).astype(np.float32))
        out_c.append(conf)
        cover.append(cov)
        if on_done:
            on_done(i)
    if t_offsets and n > 1:
        movings = [r[3] for r in raw]
        keeps = [np.logical_or(m, s) if m is not None and s is not None else (m if s is None else s)
                 for m, s in ((r[3], r[4]) for r in raw)]
        out_d = [np.clip(d, lo, hi) for d in temporal_fuse(out_d, movings, keeps, cams, t_offsets, t_tol)]
    stats = {"coverage": float(np.mean(cover)), "disparity_range": [float(lo), float(hi)],
             "beyond_parallax": {f"{i:06d}": js for i, js in sorted(capped.items())}}
    if capped:
        log(f"{STAGE}: {len(capped)} of {n} frames left out neighbours past {max_par:.1f} px of median parallax "
            f"(depth.max_parallax_px)")
    return out_d, out_c, stats


def run(request):
    p = request["params"]
    inputs = request["inputs"]
    files = request.get("files") or {}
    out = request["out_dir"]
    threads = 0  # all cores
    if not inputs.get("frames"):
        raise WorkerError(f"{STAGE}: no frames input")
    imgs, (w, h), paths, _ = load_frames(inputs["frames"], STAGE, threads)
    n = len(imgs)
    method = p["method"]
    model = files.get("depth_model")
    t0 = time.perf_counter()
    summary = {"method": method, "frames": n, "width": w, "height": h}
    if method == "onnx":
        from .common.onnx import OnnxModel
        m = OnnxModel(model, "depth", STAGE, p["onnx"], p["providers"], threads=n_threads(threads))
        log(f"{STAGE}: ONNX model {m.describe()}")
        summary["model"] = m.describe()
        bs = max(1, int(p["batch_size"])) if m.batch_ok() else 1
        disps = []
        for s in range(0, n, bs):
            chunk = imgs[s:s + bs]
            what = f"frames {stem(paths[s])}…{stem(paths[min(n, s + bs) - 1])}"
            disps.extend(m.depth(chunk, what))
            progress(min(n, s + bs), n, "depth (onnx)")
        confs = [np.ones((h, w), np.float32) for _ in range(n)]
    elif method == "classical":
        if not inputs.get("sfm"):
            raise WorkerError(f"{STAGE}: classical depth needs camera poses (the sfm input), or give "
                              "--depth-model FILE.onnx")
        cams = load_cameras(inputs["sfm"], paths, (w, h), STAGE)
        if load_bounds(inputs["sfm"]) is None:
            log(f"{STAGE}: no usable poses_bounds.npy; disparity range from the data")
        if n < 2:
            raise WorkerError(f"{STAGE}: classical depth needs at least 2 frames, got {n}")
        progress(0, n, "depth (triangulating)", force=True)
        disps, confs, st = classical_depth(imgs, cams, p, threads,
                                           on_done=lambda i: progress(i + 1, n, "depth (fusing)"))
        summary.update(st)
        summary["registered_frames"] = int(sum(cams.registered))
    else:
        raise WorkerError(f"{STAGE}: unknown depth.method {method!r} (auto | onnx | classical)")
    for i, (d, c) in enumerate(zip(disps, confs)):
        check_finite(d, STAGE, f"disparity of frame {stem(paths[i])}")
    for i, (d, c) in enumerate(zip(disps, confs)):
        name = f"{i:06d}"
        save_npy(depth_file(out, name), d.astype(np.float32))
        save_npy(confidence_file(out, name), np.clip(c, 0, 1).astype(np.float32))
        if p["previews"]:
            save_png(os.path.join(out, "preview", f"{name}.png"), disparity_to_rgb(d))
    dt = time.perf_counter() - t0
    summary.update({"mean_confidence": round(float(np.mean([c.mean() for c in confs])), 4),
                    "files": {"disparity": "depth/{i:06d}.npy (float32, relative inverse depth)",
                              "confidence": "confidence/{i:06d}.npy (float32 0..1)",
                              "preview": "preview/{i:06d}.png"}})
    write_json(os.path.join(out, "summary.json"), summary)
    timing = {"seconds": round(dt, 3), "seconds_per_frame": round(dt / n, 4)}
    write_run_facts(out, timing)
    log(f"{STAGE}: {n} frames in {dt:.2f} s ({method})")
    return {**summary, **timing}
