"""flow worker: forward and backward optical flow between consecutive frames + consistency masks.

Request params: the flow stage's FlowParams (mod.rs), resolved: every key present, no "auto".
  method   "onnx" | "dis" | "farneback" | "deepflow" | "rlof" | "tvl1"
  scale    compute classical flow at scale × the frames' size (vectors are rescaled back)
  dis      DIS settings (common.flow.ClassicalFlow)
  fallback_ratio, fallback_probe_pairs   with dis: DIS and DeepFlow on a few pairs spread over the
           clip; DeepFlow for the whole clip where DIS's forward and backward flows disagree (by ≥
           fill_max_error_px) on ≥ fallback_ratio × DeepFlow's share of the pixels (0 = no probe)
  consistency_alpha, consistency_beta   NSFF's check |f + b(x+f)| < α(|f| + |b(x+f)|) + β
  onnx     {input_size, multiple_of, mean, std, scale, color, layout, output_name}: null = from the
           model's metadata, else RAFT-style defaults (see common.onnx)
  providers   onnxruntime execution providers, in order of preference
  previews write colour-wheel PNGs
  fill_inconsistent, fill_lambda, fill_sigma, fill_max_error_px, fill_width   replace the flow of the
           pixels whose forward-backward error |f + b(x+f)| is ≥ fill_max_error_px (or that leave the
           view) by an edge-aware fill of the kept flow, solved on a grid ≤ fill_width px wide
           (common.flow.fill_inconsistent); the saved masks are still NSFF's check
Output (out_dir):
  flow/000000_fwd.npy  (frame 0→1), flow/000001_bwd.npy (frame 1→0): H×W×2 float32 pixels
  flow/000000_fwd_mask.png, flow/000001_bwd_mask.png: 255 = forward-backward consistent
  flow_preview/000000_fwd.png …, summary.json
"""
import os
import threading
import time

import numpy as np

from .protocol import WorkerError, log, progress
from .common.artifacts import flow_file, flow_mask_file
from .common.flow import ClassicalFlow, check_and_fill, consistency_masks
from .common.io import (check_finite, flow_to_rgb, load_frames, save_npy, save_png,
                        set_cv_threads, parallel_map, stem, write_json, write_run_facts, n_threads)

STAGE = "flow"


def make_flow_fn(params, files, threads):
    """Returns (fn(a, b, what) -> flow, description, pool threads)."""
    method = params["method"]
    model = files.get("flow_model")
    if method == "onnx":
        from .common.onnx import OnnxModel
        m = OnnxModel(model, "flow", STAGE, params["onnx"], params["providers"], threads=n_threads(threads))
        log(f"{STAGE}: ONNX model {m.describe()}")
        return (lambda a, b, what: m.flow(a, b, what)), {"method": "onnx", "model": m.describe()}, 1
    if model:
        log(f"{STAGE}: flow.method={method}: the given flow model is not used")
    local = threading.local()
    scale = float(params["scale"])
    dis = params["dis"]
    ClassicalFlow(method, dis, scale)  # validate params before any work

    def fn(a, b, what):
        if not hasattr(local, "algo"):
            local.algo = ClassicalFlow(method, dis, scale)
        return local.algo(a, b)

    set_cv_threads(threads)
    return fn, {"method": method, "scale": scale}, n_threads(threads)


def probe_methods(imgs, p, threads):
    """The method for the whole clip: "dis", unless DIS's forward and backward flows disagree on
    ≥ fallback_ratio × DeepFlow's share of the pixels over a few pairs spread along it (weak or
    repetitive texture, where DIS's patches find no unique match). Returns (method, the probe's facts,
    {i: (forward, backward)} of the chosen method's probe pairs, which the clip's loop reuses)."""
    ratio, k = float(p["fallback_ratio"]), int(p["fallback_probe_pairs"])
    n = len(imgs)
    pairs = sorted({int(round(x)) for x in np.linspace(0, n - 2, min(k, n - 1))})
    tol = float(p["fill_max_error_px"])

    def disagreement(job):
        method, i = job
        algo = ClassicalFlow(method, p["dis"], float(p["scale"]))
        f, b = algo(imgs[i], imgs[i + 1]), algo(imgs[i + 1], imgs[i])
        _, agree = consistency_masks(f, b, 0.5, 0.5, tol)
        return 1.0 - float(agree.mean()), (f, b)

    jobs = [(m, i) for m in ("dis", "deepflow") for i in pairs]
    done = parallel_map(disagreement, jobs, threads)
    share = [d[0] for d in done]
    dis, deep = float(np.mean(share[:len(pairs)])), float(np.mean(share[len(pairs):]))
    fallback = dis >= ratio * max(deep, 1e-4)
    facts = {"pairs": pairs, "dis_disagreement": round(dis, 4), "deepflow_disagreement": round(deep, 4),
             "ratio": round(dis / max(deep, 1e-4), 2), "fallback_ratio": ratio}
    verdict = (f"DIS's forward and backward flows disagree by ≥ {tol:g} px on {dis:.1%} of the pixels, "
               f"DeepFlow's on {deep:.1%} ({facts['ratio']}×, over {len(pairs)} pair(s))")
    if fallback:
        facts["reason"] = verdict + f": ≥ {ratio:g}×, so the clip takes DeepFlow (about 20 × DIS's time)"
    else:
        facts["reason"] = verdict + f": under {ratio:g}×, so DIS"
    log(f"{STAGE}: {facts['reason']}")
    method = "deepflow" if fallback else "dis"
    return method, facts, {i: d[1] for (m, i), d in zip(jobs, done) if m == method}


def run(request):
    p = request["params"]
    frames_dir = request["inputs"].get("frames")
    if not frames_dir:
        raise WorkerError(f"{STAGE}: no frames input")
    out = request["out_dir"]
    threads = 0  # all cores
    imgs, (w, h), files, _ = load_frames(frames_dir, STAGE, threads)
    n = len(imgs)
    if n < 2:
        raise WorkerError(f"{STAGE}: needs at least 2 frames, got {n}")
    probe, probe_s, probed = None, 0.0, {}
    if p["method"] == "dis" and float(p["fallback_ratio"]) > 0:
        set_cv_threads(threads)
        t0 = time.perf_counter()
        method, probe, probed = probe_methods(imgs, p, threads)
        probe_s = time.perf_counter() - t0
        p = dict(p, method=method)
    fn, desc, pool = make_flow_fn(p, request.get("files") or {}, threads)
    if probe is not None:
        desc["probe"] = probe
    alpha, beta = float(p["consistency_alpha"]), float(p["consistency_beta"])
    previews, fill = bool(p["previews"]), bool(p["fill_inconsistent"])
    fill_lam, fill_sig = float(p["fill_lambda"]), float(p["fill_sigma"])
    fill_err, fill_w = float(p["fill_max_error_px"]), int(p["fill_width"])
    log(f"{STAGE}: {n - 1} pairs at {w}x{h} with {desc['method']} on {pool} thread(s)")
    t0 = time.perf_counter()

    def pair(i):
        what = f"frames {stem(files[i])}→{stem(files[i + 1])}"
        if i in probed:  # the probe computed this pair with the same method and settings
            f, b = probed[i]
        else:
            f = fn(imgs[i], imgs[i + 1], what)
            b = fn(imgs[i + 1], imgs[i], what + " (backward)")
        check_finite(f, STAGE, f"forward flow of {what}")
        check_finite(b, STAGE, f"backward flow of {what}")
        f, b, mf, mb = check_and_fill(imgs[i], imgs[i + 1], f, b, alpha, beta,
                                      (fill_lam, fill_sig, fill_err, fill_w) if fill else None)
        fi, bi = f"{i:06d}", f"{i + 1:06d}"
        save_npy(flow_file(out, fi, "fwd"), f.astype(np.float32))
        save_npy(flow_file(out, bi, "bwd"), b.astype(np.float32))
        save_png(flow_mask_file(out, fi, "fwd"), mf.astype(np.uint8) * 255)
        save_png(flow_mask_file(out, bi, "bwd"), mb.astype(np.uint8) * 255)
        mag = np.sqrt((f ** 2).sum(-1))
        if previews:
            vmax = max(float(np.percentile(mag, 99)), 1.0)
            save_png(os.path.join(out, "flow_preview", f"{fi}_fwd.png"), flow_to_rgb(f, vmax))
            save_png(os.path.join(out, "flow_preview", f"{bi}_bwd.png"), flow_to_rgb(b, vmax))
        return float(mf.mean()), float(mb.mean()), float(mag.mean())

    progress(0, n - 1, "flow", force=True)
    stats = parallel_map(pair, range(n - 1), pool, stage=STAGE, message="flow")
    dt = time.perf_counter() - t0
    summary = dict(desc)
    summary.update({
        "pairs": n - 1, "width": w, "height": h,
        "consistent_fraction_fwd": round(float(np.mean([s[0] for s in stats])), 4),
        "consistent_fraction_bwd": round(float(np.mean([s[1] for s in stats])), 4),
        "mean_magnitude_px": round(float(np.mean([s[2] for s in stats])), 4),
        "consistency": {"alpha": alpha, "beta": beta},
        "fill_inconsistent": {"on": fill, "lambda": fill_lam, "sigma": fill_sig, "max_error_px": fill_err,
                              "width": fill_w} if fill else False,
        "files": {"fwd": "flow/{i:06d}_fwd.npy (frame i→i+1)", "bwd": "flow/{i:06d}_bwd.npy (frame i→i−1)",
                  "mask": "flow/{name}_mask.png (255 = consistent)"},
    })
    write_json(os.path.join(out, "summary.json"), summary)
    timing = {"seconds": round(dt, 3), "seconds_per_pair": round(dt / (n - 1), 4), "probe_seconds": round(probe_s, 3)}
    write_run_facts(out, timing)
    log(f"{STAGE}: {n - 1} pairs in {dt:.2f} s; consistent {summary['consistent_fraction_fwd']:.1%}")
    return {**summary, **timing}
