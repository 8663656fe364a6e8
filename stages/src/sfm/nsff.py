"""Import of an NSFF / D²RF preprocessed scene folder into d2rf's artifact layouts.

Scene folder (NSFF): ``poses_bounds.npy``, ``images/`` or ``images_512x288/``, ``disp/*.npy``,
``flow_i1/%05d_fwd.npz|_bwd.npz`` (keys ``flow`` H×W×2, ``mask``), ``motion_masks/*.png``.
D²RF: the same with ``images_bokeh/`` (defocused inputs), ``dpt/`` and ``%06d_left_fwd.npz``, and
left/right views interleaved (``*_left*``/``*_right*`` names, 2F pose rows): only the left views are
imported (a monocular video).

Writes under ``out_dir``: ``frames/`` (``frames/000000.png…``, ``frames.json``), ``import/poses_bounds.npy``
(the rows of the imported frames; the Rust side turns it into the sfm artifact), ``depth/``
(``depth/000000.npy`` float32 disparity), ``flow/`` (``flow/000000_fwd.npy``, ``flow/000001_bwd.npy``,
``flow/<same>_mask.png`` 255 = consistent), ``masks/`` (``masks/000000.png`` 255 = moving,
``colmap_masks/000000.png.png`` 0 = moving, ``summary.json`` with ``moving_fraction``).
"""
import json
import os
import re

import cv2
import numpy as np

from .protocol import WorkerError, log, progress

IMG_EXT = (".png", ".jpg", ".jpeg")


def _list(d, exts):
    return sorted(n for n in os.listdir(d) if n.lower().endswith(exts))


def _pick_images(scene, requested):
    if requested:
        d = os.path.join(scene, requested)
        if not os.path.isdir(d):
            raise WorkerError(f"{d}: no such images folder", d)
        return d
    names = sorted(os.listdir(scene))
    order = ["images_bokeh"] + [n for n in names if re.fullmatch(r"images_\d+x\d+", n)] + \
            [n for n in names if re.fullmatch(r"images_\d+", n)] + ["images"]
    for n in order:
        d = os.path.join(scene, n)
        if os.path.isdir(d) and _list(d, IMG_EXT):
            return d
    raise WorkerError(f"{scene}: no images folder (images_bokeh/, images_WxH/, images_N/ or images/)", scene)


def _left_only(names):
    """D²RF interleaves left/right views; keep the left (monocular) ones."""
    if any("_left" in n for n in names) and any("_right" in n for n in names):
        return [n for n in names if "_left" in n], True
    return names, False


def _finite(a, path, what):
    bad = int(np.size(a) - np.count_nonzero(np.isfinite(a)))
    if bad:
        raise WorkerError(f"{path}: {bad} value(s) of the {what} are NaN or Inf; it must be finite everywhere", path)


def run(request):
    params = request.get("params", {})
    scene = params.get("scene_dir")
    out = request.get("out_dir")
    if not scene or not os.path.isdir(scene):
        raise WorkerError(f"{scene}: not a folder", scene)
    pb_path = os.path.join(scene, "poses_bounds.npy")
    try:
        pb = np.load(pb_path)
    except Exception as e:
        raise WorkerError(f"{pb_path}: cannot read ({e})", pb_path)
    if pb.ndim != 2 or pb.shape[1] != 17:
        raise WorkerError(f"{pb_path}: shape {pb.shape}, expected N×17", pb_path)
    img_dir = _pick_images(scene, params.get("images"))
    names_all = _list(img_dir, IMG_EXT)
    names, interleaved = _left_only(names_all)
    rows = pb
    if interleaved and len(pb) == len(names_all):
        rows = pb[[i for i, n in enumerate(names_all) if "_left" in n]]
    elif interleaved and len(pb) == 2 * len(names):
        rows = pb[0::2]
    if len(rows) != len(names):
        raise WorkerError(f"{pb_path}: {len(rows)} poses but {len(names)} images in {img_dir}", pb_path)
    n = len(names)
    notes = [f"imported from {scene} ({os.path.basename(img_dir)}/" + (", left views" if interleaved else "") + ")"]

    # frames
    fdir = os.path.join(out, "frames")
    os.makedirs(os.path.join(fdir, "frames"), exist_ok=True)
    w = h = None
    frames = []
    for i, nm in enumerate(names):
        src = os.path.join(img_dir, nm)
        img = cv2.imread(src, cv2.IMREAD_COLOR)
        if img is None:
            raise WorkerError(f"{src}: cannot read the image", src)
        if w is None:
            h, w = img.shape[:2]
        elif img.shape[:2] != (h, w):
            raise WorkerError(f"{src}: size differs from the first image's {w}x{h}", src)
        cv2.imwrite(os.path.join(fdir, "frames", f"{i:06d}.png"), img)
        frames.append({"file": f"frames/{i:06d}.png", "source_index": i, "timestamp": i / 30.0,
                       "time": i / max(n - 1, 1), "source_file": nm})
        progress(i + 1, n, "importing images")
    with open(os.path.join(fdir, "frames.json"), "w") as fh:
        json.dump({"width": w, "height": h, "frames": frames, "notes": notes}, fh, indent=1)
    imp = os.path.join(out, "import")
    os.makedirs(imp, exist_ok=True)
    np.save(os.path.join(imp, "poses_bounds.npy"), rows.astype(np.float64))
    result = {"frames": fdir, "poses_bounds": os.path.join(imp, "poses_bounds.npy"), "images": img_dir,
              "count": n, "interleaved": interleaved}

    # depth (disparity)
    for dname in ("disp", "dpt"):
        ddir = os.path.join(scene, dname)
        if os.path.isdir(ddir):
            dn, _ = _left_only(_list(ddir, (".npy",)))
            if len(dn) != n:
                log(f"import_nsff: {ddir} has {len(dn)} maps for {n} frames; depth not imported")
                break
            od = os.path.join(out, "depth")
            os.makedirs(os.path.join(od, "depth"), exist_ok=True)
            for i, nm in enumerate(dn):
                d = np.load(os.path.join(ddir, nm)).astype(np.float32)
                _finite(d, os.path.join(ddir, nm), "disparity map")
                d = np.squeeze(d)
                if d.shape != (h, w):
                    d = cv2.resize(d, (w, h), interpolation=cv2.INTER_NEAREST)
                np.save(os.path.join(od, "depth", f"{i:06d}.npy"), d)
            with open(os.path.join(od, "summary.json"), "w") as fh:
                json.dump({"source": "import", "from": ddir, "frames": n}, fh)
            result["depth"] = od
            break

    # flow
    fl = os.path.join(scene, "flow_i1")
    if os.path.isdir(fl):
        of = os.path.join(out, "flow")
        os.makedirs(os.path.join(of, "flow"), exist_ok=True)
        count = 0
        for nm in _list(fl, (".npz",)):
            m = re.match(r"(\d+)(_left)?_(fwd|bwd)\.npz$", nm)
            if not m or ("_right" in nm):
                continue
            i, kind = int(m.group(1)), m.group(3)
            if i >= n:
                continue
            z = np.load(os.path.join(fl, nm))
            f = z["flow"].astype(np.float32)
            _finite(f, os.path.join(fl, nm), "flow map")
            fh_, fw_ = f.shape[:2]
            if (fh_, fw_) != (h, w):
                f = cv2.resize(f, (w, h), interpolation=cv2.INTER_LINEAR)
                f[..., 0] *= w / fw_
                f[..., 1] *= h / fh_
            np.save(os.path.join(of, "flow", f"{i:06d}_{kind}.npy"), f)
            if "mask" in z:
                mk = (z["mask"].astype(np.uint8) * 255)
                if mk.shape != (h, w):
                    mk = cv2.resize(mk, (w, h), interpolation=cv2.INTER_NEAREST)
                cv2.imwrite(os.path.join(of, "flow", f"{i:06d}_{kind}_mask.png"), mk)
            count += 1
        with open(os.path.join(of, "summary.json"), "w") as fh:
            json.dump({"source": "import", "from": fl, "files": count}, fh)
        result["flow"] = of

    # motion masks
    mm = os.path.join(scene, "motion_masks")
    if os.path.isdir(mm):
        mn, _ = _left_only(_list(mm, IMG_EXT))
        if len(mn) != n:
            log(f"import_nsff: {mm} has {len(mn)} masks for {n} frames; masks not imported")
        else:
            om = os.path.join(out, "masks")
            os.makedirs(os.path.join(om, "masks"), exist_ok=True)
            os.makedirs(os.path.join(om, "colmap_masks"), exist_ok=True)
            moving = 0.0
            for i, nm in enumerate(mn):
                mk = cv2.imread(os.path.join(mm, nm), cv2.IMREAD_GRAYSCALE)
                if mk is None:
                    raise WorkerError(f"{os.path.join(mm, nm)}: cannot read the mask")
                if mk.shape != (h, w):
                    mk = cv2.resize(mk, (w, h), interpolation=cv2.INTER_NEAREST)
                mk = np.where(mk > 127, 255, 0).astype(np.uint8)
                moving += float((mk > 0).mean())
                cv2.imwrite(os.path.join(om, "masks", f"{i:06d}.png"), mk)
                cv2.imwrite(os.path.join(om, "colmap_masks", f"{i:06d}.png.png"), 255 - mk)
            with open(os.path.join(om, "summary.json"), "w") as fh:
                json.dump({"source": "import", "from": mm, "moving_fraction": moving / n}, fh)
            result["masks"] = om
    return result
