"""Camera poses with pycolmap 4.2.1: the worker behind the `sfm` and `poses` stages.

Every pycolmap call of the project lives in this module (its API changes often; this is written
against 4.2.1 and checked with help()/dir() of that version).

Modes (``params["mode"]``):
- ``"sfm"`` (default): structure from motion on the frames artifact, with a retry ladder.
  Masks of moving regions are used when ``inputs["masks"]`` is given (``masks/<frame>.png``,
  255 = moving; features there are dropped).
- ``"triangulate"``: cameras are known (``params["cameras"]``, as in the result below); only the points
  are triangulated, for ``points.ply`` and the per-frame depth bounds of ``poses_bounds.npy``.
- ``"import_nsff"``: converts an NSFF/D²RF scene folder (see nsff.py).

Result (stdout): ``{"camera": {...}, "frames": [{"file_path", "c2w", "time", "bounds"}],
"unregistered": [...], "summary": {...}}``; cameras are camera-to-world with OpenGL axes in the world
frame of the reconstruction (no normalisation), intrinsics at the frames' resolution. The Rust stage
writes transforms.json, poses_bounds.npy and summary.json from it; this worker writes points.ply.
"""
import contextlib
import json
import math
import os
import shutil
import tempfile
import time

import numpy as np

# OpenCV must be loaded before pycolmap: the other order corrupts the heap on the first
# cv2.imwrite (double free in the PNG encoder; seen with opencv 5.1.0 + pycolmap 4.2.1).
import cv2  # noqa: F401  (import order matters, see above)

from .protocol import WorkerError, log, progress

SUPPORTED_MODELS = ("SIMPLE_RADIAL", "PINHOLE", "SIMPLE_PINHOLE")

# The rungs tried in order while registration stays below params["min_registered"]. Each rung is a
# set of overrides of the base settings below; params["ladder"] replaces this list.
RELAXED = {"matching": "exhaustive", "init_min_tri_angle": 4.0, "init_min_num_inliers": 30,
           "abs_pose_min_num_inliers": 15, "abs_pose_min_inlier_ratio": 0.15, "min_num_matches": 10,
           "refine_focal": True}
DEFAULT_LADDER = [
    {"name": "sequential"},
    # The same matches, the distortion held at zero: a wrong reconstruction often bends itself
    # into a strong distortion (|k1| > max_abs_k1), and most videos' lenses are corrected.
    {"name": "sequential-no-distortion", "refine_distortion": False},
    dict(RELAXED, name="relaxed"),
    dict(RELAXED, name="focal-1.2", focal_factor=1.2),    # COLMAP's default prior (narrow lens)
    dict(RELAXED, name="focal-0.6", focal_factor=0.6),    # wide lens
    dict(RELAXED, name="subsampled-init", subsample_init=3),
    dict(RELAXED, name="relaxed-seed2", init_min_tri_angle=2.0, init_min_num_inliers=20,
         abs_pose_min_num_inliers=10, abs_pose_min_inlier_ratio=0.1, seed_offset=1),
    {"name": "global", "matching": "exhaustive", "mapper": "global", "min_num_matches": 10,
     "refine_focal": True},
]

RUNG_KEYS = {
    "name", "matching", "overlap", "mapper", "max_num_features", "peak_threshold", "feature_min_size",
    "init_min_tri_angle", "init_min_num_inliers", "abs_pose_min_num_inliers",
    "abs_pose_min_inlier_ratio", "min_num_matches", "subsample_init", "seed_offset",
    "filter_min_tri_angle", "min_model_size", "focal_factor", "refine_focal", "refine_distortion",
}

# The base settings of every rung that the sfm stage's params do not give (those are PARAM_KEYS).
BASE = {
    "matching": "sequential",
    "mapper": "incremental",
    "init_min_tri_angle": 8.0,
    "init_min_num_inliers": 50,
    "abs_pose_min_num_inliers": 30,
    "abs_pose_min_inlier_ratio": 0.25,
    "min_num_matches": 15,
    "subsample_init": 0,
    "seed_offset": 0,
    "filter_min_tri_angle": 1.5,
    "min_model_size": 0,  # 0 = automatic (min(10, a third of the frames))
    "refine_distortion": True,
}

# Rung settings whose base value is the sfm stage's param of the same name (SfmParams, params.rs).
PARAM_KEYS = ("overlap", "max_num_features", "peak_threshold", "feature_min_size", "focal_factor", "refine_focal")


@contextlib.contextmanager
def _stdout_to_stderr():
    """COLMAP's C++ code may print to stdout; keep stdout for the one JSON result."""
    import sys

    sys.stdout.flush()
    saved = os.dup(1)
    try:
        os.dup2(2, 1)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def run(request):
    params = request["params"]
    mode = params["mode"]
    if mode == "import_nsff":
        from . import sfm_nsff

        return sfm_nsff.run(request)
    if mode == "make_test_scene":  # for tests and benches: sfm_testscene.make(**params["scene"])
        from . import sfm_testscene

        sfm_testscene.make(request["out_dir"], **params["scene"])
        return {"out_dir": request["out_dir"]}
    import pycolmap

    pycolmap.logging.minloglevel = 0 if params.get("verbose") else 1
    with _stdout_to_stderr():
        if mode == "sfm":
            return _run_sfm(request, pycolmap)
        if mode == "triangulate":
            return _run_triangulate(request, pycolmap)
    raise WorkerError(f"poses worker: unknown mode {mode!r} (sfm, triangulate, import_nsff)")


# ----------------------------------------------------------------------------------------- inputs

def _read_frames(frames_dir):
    """The frames artifact: frames.json when present, else the sorted PNG/JPG files of frames/."""
    meta_path = os.path.join(frames_dir, "frames.json")
    if os.path.exists(meta_path):
        try:
            with open(meta_path) as fh:
                meta = json.load(fh)
            frames = [{"file": f["file"], "time": float(f.get("time", 0.0))} for f in meta["frames"]]
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise WorkerError(f"{meta_path}: not a frames.json ({e})", meta_path)
    else:
        sub = os.path.join(frames_dir, "frames")
        if not os.path.isdir(sub):
            raise WorkerError(f"{frames_dir}: neither frames.json nor a frames/ folder", frames_dir)
        names = sorted(n for n in os.listdir(sub) if n.lower().endswith((".png", ".jpg", ".jpeg")))
        n = len(names)
        frames = [{"file": f"frames/{name}", "time": i / max(n - 1, 1)} for i, name in enumerate(names)]
    if len(frames) < 2:
        raise WorkerError(f"{frames_dir}: camera poses need at least 2 frames, found {len(frames)}",
                          frames_dir)
    names = [os.path.basename(f["file"]) for f in frames]
    if len(set(names)) != len(names):
        raise WorkerError(f"{frames_dir}: frame file names are not unique", frames_dir)
    return frames


def _load_image(path):
    import cv2

    img = cv2.imread(path, cv2.IMREAD_COLOR)
    if img is None:
        raise WorkerError(f"{path}: cannot read the image", path)
    return img


def _prepare_images(frames_dir, frames, scale, work, masks_dir, mask_dilate):
    """Writes the frames for SIFT (upsampled by the integer `scale`) and COLMAP masks
    (``<image name>.png``, 0 = no features) into `work`. Returns (image_dir, mask_dir or None, w, h)."""
    import cv2

    img_dir = os.path.join(work, "images")
    os.makedirs(img_dir, exist_ok=True)
    mask_out = None
    if masks_dir is not None:
        mask_out = os.path.join(work, "masks")
        os.makedirs(mask_out, exist_ok=True)
    w = h = None
    for i, f in enumerate(frames):
        src = os.path.join(frames_dir, f["file"])
        img = _load_image(src)
        if w is None:
            h, w = img.shape[:2]
        elif img.shape[:2] != (h, w):
            raise WorkerError(f"{src}: size {img.shape[1]}x{img.shape[0]} differs from the first "
                              f"frame's {w}x{h}", src)
        if scale > 1:
            img = cv2.resize(img, (w * scale, h * scale), interpolation=cv2.INTER_CUBIC)
        name = os.path.basename(f["file"])
        cv2.imwrite(os.path.join(img_dir, name), img)
        if mask_out is not None:
            moving = _read_mask(masks_dir, name, (h, w))
            if mask_dilate > 0:
                k = 2 * mask_dilate + 1
                moving = cv2.dilate(moving, np.ones((k, k), np.uint8))
            keep = np.where(moving > 127, 0, 255).astype(np.uint8)
            if scale > 1:
                keep = cv2.resize(keep, (w * scale, h * scale), interpolation=cv2.INTER_NEAREST)
            cv2.imwrite(os.path.join(mask_out, name + ".png"), keep)
        progress(i + 1, len(frames), "preparing images")
    return img_dir, mask_out, w, h


def _read_mask(masks_dir, name, shape):
    """Mask of moving pixels (255 = moving) for frame `name` from a masks artifact."""
    import cv2

    stem = os.path.splitext(name)[0]
    for cand in (os.path.join(masks_dir, "masks", stem + ".png"), os.path.join(masks_dir, "masks", name)):
        if os.path.exists(cand):
            m = cv2.imread(cand, cv2.IMREAD_GRAYSCALE)
            if m is None:
                raise WorkerError(f"{cand}: cannot read the mask", cand)
            if m.shape != shape:
                m = cv2.resize(m, (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST)
            return m
    return np.zeros(shape, np.uint8)  # no mask for this frame: nothing is moving


# ------------------------------------------------------------------------------------------ SfM

def _rung_settings(rung, params):
    bad = set(rung) - RUNG_KEYS
    if bad:
        raise WorkerError(f"poses: unknown ladder keys {sorted(bad)} (known: {sorted(RUNG_KEYS)})")
    s = dict(BASE, **{k: params[k] for k in PARAM_KEYS})
    s.update({k: v for k, v in rung.items() if v is not None})
    s.setdefault("name", "attempt")
    return s


def _camera_setup(pycolmap, params, scale, w, h):
    model = params["camera_model"]
    intr = params["intrinsics"]
    reader = pycolmap.ImageReaderOptions()
    fixed = False
    if intr is not None:
        if len(intr) != 4 or not all(math.isfinite(float(v)) and float(v) > 0 for v in intr):
            raise WorkerError(f"poses: intrinsics must be 4 positive numbers [fx, fy, cx, cy], got {intr}")
        fx, fy, cx, cy = (float(v) * scale for v in intr)
        reader.camera_model = "PINHOLE"
        reader.camera_params = f"{fx},{fy},{cx},{cy}"
        fixed = True
    else:
        if model not in SUPPORTED_MODELS:
            raise WorkerError(f"poses: camera_model {model!r} is not supported ({', '.join(SUPPORTED_MODELS)})")
        reader.camera_model = model
    return reader, fixed


def _set_focal_prior(pycolmap, db_path, f):
    """Sets the initial focal of the (one) camera in a database copy: each rung may try another."""
    db = pycolmap.Database.open(db_path)
    try:
        for cam in db.read_all_cameras():
            p = np.array(cam.params, float)
            name = cam.model_name if hasattr(cam, "model_name") else str(cam.model).split(".")[-1]
            if name == "PINHOLE":
                p[0] = p[1] = f
            else:
                p[0] = f
                if name == "SIMPLE_RADIAL":
                    p[3] = 0.0
            cam.params = p
            cam.has_prior_focal_length = True
            db.update_camera(cam)
    finally:
        db.close()


def _extract(pycolmap, db_path, img_dir, names, reader, s, num_threads):
    ext = pycolmap.FeatureExtractionOptions()
    ext.use_gpu = False
    ext.num_threads = num_threads
    ext.sift.max_num_features = int(s["max_num_features"])
    ext.sift.peak_threshold = float(s["peak_threshold"])
    pycolmap.extract_features(db_path, img_dir, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=ext, device=pycolmap.Device.cpu)


def _match(pycolmap, db_path, s, num_threads, n):
    mo = pycolmap.FeatureMatchingOptions()
    mo.use_gpu = False
    mo.num_threads = num_threads
    vo = pycolmap.TwoViewGeometryOptions()
    vo.min_num_inliers = int(s["min_num_matches"])
    if s["matching"] == "exhaustive":
        pycolmap.match_exhaustive(db_path, matching_options=mo, verification_options=vo,
                                  device=pycolmap.Device.cpu)
    elif s["matching"] == "sequential":
        po = pycolmap.SequentialPairingOptions()
        po.overlap = int(s["overlap"])
        po.loop_detection = False  # it needs a downloaded vocabulary tree
        pycolmap.match_sequential(db_path, matching_options=mo, pairing_options=po,
                                  verification_options=vo, device=pycolmap.Device.cpu)
    else:
        raise WorkerError(f"poses: matching must be sequential or exhaustive, got {s['matching']!r}")


def _incremental_options(pycolmap, s, seed, n, fixed, num_threads, max_runtime):
    o = pycolmap.IncrementalPipelineOptions()
    o.random_seed = seed
    o.num_threads = num_threads
    o.min_num_matches = int(s["min_num_matches"])
    o.min_model_size = int(s["min_model_size"]) or max(2, min(10, n // 3))
    o.multiple_models = True
    o.extract_colors = True
    if max_runtime:
        o.max_runtime_seconds = float(max_runtime)
    if fixed or not s["refine_focal"]:
        o.ba_refine_focal_length = False
    if fixed or not s["refine_distortion"]:
        o.ba_refine_extra_params = False
    if fixed:
        o.ba_refine_principal_point = False
    m = o.mapper
    m.random_seed = seed
    m.init_min_tri_angle = float(s["init_min_tri_angle"])
    m.init_min_num_inliers = int(s["init_min_num_inliers"])
    m.abs_pose_min_num_inliers = int(s["abs_pose_min_num_inliers"])
    m.abs_pose_min_inlier_ratio = float(s["abs_pose_min_inlier_ratio"])
    m.filter_min_tri_angle = float(s["filter_min_tri_angle"])
    if fixed or not s["refine_focal"]:
        m.abs_pose_refine_focal_length = False
    if fixed or not s["refine_distortion"]:
        m.abs_pose_refine_extra_params = False
    o.mapper = m
    t = o.triangulation
    t.random_seed = seed
    o.triangulation = t
    return o


def _largest(recs):
    if not recs:
        return None
    return max(recs.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))


def _map(pycolmap, db_path, img_dir, work, s, seed, names, fixed, num_threads, max_runtime):
    out = tempfile.mkdtemp(prefix="map-", dir=work)
    n = len(names)
    if s["mapper"] == "global":
        o = pycolmap.GlobalPipelineOptions()
        o.random_seed = seed
        o.num_threads = num_threads
        o.min_num_matches = int(s["min_num_matches"])
        o.min_model_size = max(2, min(10, n // 3))
        m = o.mapper
        m.random_seed = seed
        o.mapper = m
        return _largest(pycolmap.global_mapping(db_path, img_dir, out, o))
    if s["mapper"] != "incremental":
        raise WorkerError(f"poses: mapper must be incremental or global, got {s['mapper']!r}")
    o = _incremental_options(pycolmap, s, seed, n, fixed, num_threads, max_runtime)
    k = int(s["subsample_init"])
    if k > 1 and n >= 3 * k:
        # Map every k-th frame first (more baseline between neighbours), then register the rest.
        o.image_names = names[::k]
        o.min_model_size = max(2, min(o.min_model_size, len(o.image_names) // 3))
        first = _largest(pycolmap.incremental_mapping(db_path, img_dir, out, o))
        if first is None:
            return None
        seed_dir = os.path.join(work, f"init-{os.path.basename(out)}")
        os.makedirs(seed_dir, exist_ok=True)
        first.write(seed_dir)
        o2 = _incremental_options(pycolmap, s, seed, n, fixed, num_threads, max_runtime)
        out2 = tempfile.mkdtemp(prefix="map-", dir=work)
        recs = pycolmap.incremental_mapping(db_path, img_dir, out2, o2, input_path=seed_dir)
        best = _largest(recs)
        if best is None or best.num_reg_images() < first.num_reg_images():
            return first
        return best
    return _largest(pycolmap.incremental_mapping(db_path, img_dir, out, o))


def _evaluate(rec, names, long_side, gate):
    """Registered count, reprojection error, the baseline/depth ratio and the quality signals of a
    reconstruction: the focal as a factor of the frames' longer side (`long_side`, px at the SIFT
    scale) and the camera path's outlier frames (see `_path_outliers`). `gate` holds the limits
    (max_path_outliers, min/max_focal_factor, max_abs_k1); "quality" lists what fails them (empty:
    trusted)."""
    if rec is None:
        return {"registered": 0, "reproj_error": None, "baseline_ratio": None, "points": 0,
                "path_outliers": [], "quality": ["nothing registered"]}
    reg = {}
    for img in rec.images.values():
        if img.has_pose:
            reg[img.name] = img
    ordered = [nm for nm in names if nm in reg]
    centres = np.array([reg[nm].projection_center().ravel() for nm in ordered])
    depths = []
    for img in reg.values():
        P = img.cam_from_world().matrix()
        ids = [p.point3D_id for p in img.points2D if p.has_point3D()]
        if ids:
            X = np.array([rec.points3D[i].xyz for i in ids])
            depths.append(np.median(X @ P[:, :3].T[:, 2] + P[2, 3]))
    ratio = None
    if len(centres) >= 2 and depths:
        spread = float(np.max(np.linalg.norm(centres - centres.mean(0), axis=1))) * 2
        ratio = spread / max(float(np.median(depths)), 1e-12)
    err = rec.compute_mean_reprojection_error() if rec.num_points3D() else None
    cam = _camera_dict(next(iter(rec.cameras.values())), 1)
    focal = cam["fx"] / long_side
    outliers = [ordered[i] for i in _path_outliers(centres, [names.index(nm) for nm in ordered])]
    quality = []
    if not gate["min_focal_factor"] <= focal <= gate["max_focal_factor"]:
        quality.append(f"implausible focal ({focal:.2f} x the longer side, expected "
                       f"{gate['min_focal_factor']:g}-{gate['max_focal_factor']:g})")
    if cam["k1"] is not None and abs(cam["k1"]) > gate["max_abs_k1"]:
        quality.append(f"implausible lens distortion (k1 = {cam['k1']:.2f}, expected within "
                       f"±{gate['max_abs_k1']:g})")
    if len(outliers) > gate["max_path_outliers"] * max(len(ordered), 1):
        quality.append(f"broken camera path ({len(outliers)} of {len(ordered)} frames jump off it)")
    return {"registered": len(reg) - len(outliers), "reproj_error": err, "baseline_ratio": ratio,
            "points": rec.num_points3D(), "focal_factor": focal, "path_outliers": outliers,
            "quality": quality}


def _path_outliers(centres, index, jump=8.0):
    """Frames that jump off a video's camera path. A video camera moves smoothly: each centre lies
    near the line through its registered neighbours (interpolated at its frame index). A frame
    farther from it than `jump` typical steps is an outlier; the worst is removed and the test
    repeated. A typical step is the median distance between neighbouring frames per frame, but at
    least a fifth of the path's mean step (a camera that stands still for part of the clip).
    Returns positions into `centres` (the frames in time order, `index` their frame numbers)."""
    keep = list(range(len(centres)))
    out = []
    while len(keep) >= 4:
        c = centres[keep]
        t = np.asarray([index[k] for k in keep], float)
        steps = np.linalg.norm(np.diff(c, axis=0), axis=1) / np.maximum(np.diff(t), 1.0)
        typical = max(float(np.median(steps)), 0.2 * float(steps.mean()), 1e-12)
        dev = np.zeros(len(keep))
        for i in range(len(keep)):
            a, b = (i - 1, i + 1) if 0 < i < len(keep) - 1 else ((1, 2) if i == 0 else (i - 2, i - 1))
            w = (t[i] - t[a]) / (t[b] - t[a])
            dev[i] = np.linalg.norm(c[i] - (c[a] + w * (c[b] - c[a]))) / typical
        worst = int(np.argmax(dev))
        if dev[worst] <= jump:
            break
        out.append(keep.pop(worst))
    return sorted(out)


def _diagnose(pycolmap, db_path, scale):
    """Parallax of the matched frames, independent of any reconstruction: for the verified pairs
    farthest apart in time, fit a pure camera rotation (the infinite homography K R K^-1, with the
    database camera's focal prior) to the inlier matches. A rotating or static camera is explained
    by it to the noise level (residual < ~0.5 px); a translating one is not (parallax). Also the
    median feature motion between those frames (px at the frames' resolution)."""
    try:
        db = pycolmap.Database.open(db_path)
        try:
            cam = db.read_all_cameras()[0]
            f, cx, cy = float(cam.params[0]), float(cam.params[1]), float(cam.params[2])
            pair_ids, geoms = db.read_two_view_geometries()
            kps, rows = {}, []
            for pid, g in zip(pair_ids, geoms):
                m = g.inlier_matches
                if m is None or len(m) < 15:
                    continue
                i1, i2 = pycolmap.pair_id_to_image_pair(pid)
                for i in (i1, i2):
                    if i not in kps:
                        kps[i] = db.read_keypoints(i)[:, :2].astype(np.float64)
                p1, p2 = kps[i1][m[:, 0]], kps[i2][m[:, 1]]
                rows.append((abs(i2 - i1), _rotation_residual(p1, p2, f, cx, cy) / scale,
                             float(np.median(np.linalg.norm(p2 - p1, axis=1))) / scale))
        finally:
            db.close()
        if not rows:
            return {"verified_pairs": 0}
        r = np.array(rows)
        far = r[r[:, 0] >= r[:, 0].max() / 2]
        return {"verified_pairs": len(rows), "rotation_residual_px": float(np.median(far[:, 1])),
                "median_motion_px": float(np.median(far[:, 2]))}
    except Exception as e:  # diagnostics must never hide the real failure
        log(f"poses: diagnostics failed: {type(e).__name__}: {e}")
        return {}


def _rotation_residual(p1, p2, f, cx, cy):
    """Median reprojection residual (px) of the best pure rotation mapping p1 to p2 (Kabsch on
    bearing vectors, refit twice on the better three quarters)."""
    def bearings(p):
        b = np.c_[(p[:, 0] - cx) / f, (p[:, 1] - cy) / f, np.ones(len(p))]
        return b / np.linalg.norm(b, axis=1, keepdims=True)

    b1, b2 = bearings(p1), bearings(p2)
    res = None
    for _ in range(3):
        sel = np.arange(len(b1)) if res is None else np.argsort(res)[:max(10, len(b1) * 3 // 4)]
        U, _, Vt = np.linalg.svd(b1[sel].T @ b2[sel])
        D = np.diag([1.0, 1.0, np.linalg.det(Vt.T @ U.T)])
        R = Vt.T @ D @ U.T
        q = b1 @ R.T
        q = q[:, :2] / np.maximum(q[:, 2:], 1e-9)
        res = np.linalg.norm(np.c_[q[:, 0] * f + cx, q[:, 1] * f + cy] - p2, axis=1)
    return float(np.median(res))


def _run_sfm(request, pycolmap):
    params = request["params"]
    inputs = request.get("inputs", {})
    out_dir = request["out_dir"]
    frames_dir = inputs.get("frames")
    if not frames_dir:
        raise WorkerError("poses: the request has no frames input")
    frames = _read_frames(frames_dir)
    names = [os.path.basename(f["file"]) for f in frames]
    n = len(frames)
    masks_dir = inputs.get("masks") if params["use_masks"] else None
    seed = int(params["seed"])
    num_threads = int(params["num_threads"])
    min_reg = float(params["min_registered"])
    min_ratio = float(params["min_baseline_ratio"])
    max_runtime = params["max_runtime_s"]
    ladder = params["ladder"] or DEFAULT_LADDER
    gate = {k: float(params[k]) for k in ("max_path_outliers", "min_focal_factor", "max_focal_factor",
                                          "max_abs_k1")}
    budget = params["time_budget_s"]
    t0 = time.monotonic()
    pycolmap.set_random_seed(seed)

    work = tempfile.mkdtemp(prefix="d2rf-poses-")
    try:
        first = _load_image(os.path.join(frames_dir, frames[0]["file"]))
        h0, w0 = first.shape[:2]
        prepared = {}  # feature_min_size -> (scale, img_dir, mask_dir)
        extracted = {}  # (scale, features, peak) -> db path
        matched = {}  # (extraction key, matching, overlap, min matches) -> db path
        attempts, attempt_s, best, parallax = [], [], None, None
        min_parallax = float(params["min_parallax_px"])
        for ai, rung in enumerate(ladder):
            s = _rung_settings(rung, params)
            ta = time.monotonic()
            if budget is not None and ai > 0 and ta - t0 > float(budget):
                log(f"poses: time budget of {float(budget):g} s spent after {ai} attempts; "
                    "no further attempts")
                attempts.append({"name": s["name"], "registered": 0, "of": n, "ok": False,
                                 "failure": "time budget spent"})
                attempt_s.append(0.0)
                break
            scale = max(1, int(math.ceil(float(s["feature_min_size"]) / max(w0, h0))))
            if scale not in prepared:
                sub = os.path.join(work, f"s{scale}")
                os.makedirs(sub)
                img_dir, mask_dir, w, h = _prepare_images(frames_dir, frames, scale, sub, masks_dir,
                                                          int(params["mask_dilate"]))
                prepared[scale] = (img_dir, mask_dir)
            img_dir, mask_dir = prepared[scale]
            reader, fixed = _camera_setup(pycolmap, params, scale, w0, h0)
            if mask_dir is not None:
                reader.mask_path = mask_dir
            ekey = (scale, int(s["max_num_features"]), float(s["peak_threshold"]))
            progress(ai, len(ladder), f"attempt {ai + 1}/{len(ladder)} ({s['name']}): features")
            if ekey not in extracted:
                db = os.path.join(work, f"features-{len(extracted)}.db")
                _extract(pycolmap, db, img_dir, names, reader, s, num_threads)
                extracted[ekey] = db
            # The focal prior enters matching: with a prior, two-view geometry is verified with an
            # essential matrix (calibrated), which is what makes blurred low-res clips register.
            mkey = ekey + (s["matching"], int(s["overlap"]), int(s["min_num_matches"]),
                           None if fixed else float(s["focal_factor"]))
            if mkey not in matched:
                db = os.path.join(work, f"matches-{len(matched)}.db")
                shutil.copyfile(extracted[ekey], db)
                if not fixed:
                    _set_focal_prior(pycolmap, db, float(s["focal_factor"]) * max(w0, h0) * scale)
                progress(ai, len(ladder), f"attempt {ai + 1}/{len(ladder)} ({s['name']}): matching")
                _match(pycolmap, db, s, num_threads, n)
                matched[mkey] = db
            db = matched[mkey]
            if parallax is None:
                parallax = _diagnose(pycolmap, db, scale)
                log(f"poses: parallax check: {parallax}")
                res = parallax.get("rotation_residual_px")
                if res is not None and res < min_parallax:
                    attempts.append({"name": s["name"], "registered": 0, "of": n, "ok": False,
                                     "failure": "no parallax"})
                    attempt_s.append(round(time.monotonic() - ta, 3))
                    break
            progress(ai, len(ladder), f"attempt {ai + 1}/{len(ladder)} ({s['name']}): mapping")
            run_seed = seed + int(s["seed_offset"])
            pycolmap.set_random_seed(run_seed)
            try:
                rec = _map(pycolmap, db, img_dir, work, s, run_seed, names, fixed, num_threads,
                           max_runtime)
                failure = None
            except WorkerError:
                raise
            except Exception as e:  # a mapper failure is a failed attempt, not a crash
                rec, failure = None, f"{type(e).__name__}: {e}"
            # Known intrinsics are the user's word: no focal plausibility check.
            ev = _evaluate(rec, names, max(w0, h0) * scale,
                           dict(gate, min_focal_factor=0.0, max_focal_factor=math.inf, max_abs_k1=math.inf)
                           if fixed else gate)
            ok = (ev["registered"] >= min_reg * n and (ev["baseline_ratio"] or 0.0) >= min_ratio
                  and not ev["quality"])
            att = {"name": s["name"], "settings": {k: s[k] for k in sorted(s) if k != "name"},
                   "registered": ev["registered"], "of": n,
                   "registered_fraction": ev["registered"] / n,
                   "reproj_error": ev["reproj_error"], "baseline_ratio": ev["baseline_ratio"],
                   "points": ev["points"], "focal_factor": ev.get("focal_factor"),
                   "path_outliers": ev["path_outliers"], "quality": ev["quality"], "ok": ok}
            attempt_s.append(round(time.monotonic() - ta, 3))
            if failure:
                att["failure"] = failure
            attempts.append(att)
            log(f"poses: attempt {ai + 1}/{len(ladder)} '{s['name']}': {ev['registered']}/{n} frames "
                f"registered, reprojection error {_fmt(ev['reproj_error'])} px, baseline/depth "
                f"{_fmt(ev['baseline_ratio'])}, focal {_fmt(ev.get('focal_factor'))} x the longer side, "
                f"{len(ev['path_outliers'])} off the camera path"
                + (" -> ok" if ok else " -> not good enough")
                + (f" ({'; '.join(ev['quality'])})" if ev["quality"] and rec is not None else "")
                + (f" ({failure})" if failure else ""))
            cand = (ok, ev["registered"], -(ev["reproj_error"] or 1e9))
            if rec is not None and (best is None or cand > best[0]):
                best = (cand, rec, scale, ai, set(ev["path_outliers"]))
            if ok:
                break
        progress(len(ladder), len(ladder), "poses done", force=True)
        if best is None or not best[0][0]:
            raise WorkerError(_failure_message(n, attempts, parallax or {}, min_reg, min_ratio,
                                               min_parallax))
        _, rec, scale, ai, outliers = best
        result = _result_from_reconstruction(rec, frames, scale, out_dir, params, drop=outliers)
        result["summary"].update({
            "source": "colmap",
            "masked": mask_dir is not None,
            "attempts": attempts,
            "chosen_attempt": attempts[ai]["name"],
            "feature_scale": scale,
            "seed": seed,
            "baseline_ratio": attempts[ai]["baseline_ratio"],
            "focal_factor": attempts[ai]["focal_factor"],
            "path_outliers": sorted(outliers),
            "parallax": parallax,
        })
        # Timings: for the manifest, not the artifact's content.
        result["run"] = {"time_s": round(time.monotonic() - t0, 3), "attempt_s": attempt_s}
        return result
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _fmt(v):
    return "n/a" if v is None else f"{v:.3g}"


def _failure_message(n, attempts, diag, min_reg, min_ratio, min_parallax):
    best = max(attempts, key=lambda a: a["registered"]) if attempts else None
    got = best["registered"] if best else 0
    def said(a):
        if a.get("failure") in ("time budget spent", "no parallax"):
            return f"{a['name']}: not run ({a['failure']})"
        off = len(a.get("path_outliers", []))
        return f"{a['name']}: {a['registered'] + off}/{n}" + (f" ({off} off the path)" if off else "")

    tried = ", ".join(said(a) for a in attempts)
    lines = [f"camera poses failed: at best {got} of {n} frames registered "
             f"(need {math.ceil(min_reg * n)}; attempts: {tried})."]
    untrusted = [a for a in attempts if a.get("quality")
                 and a["registered"] + len(a["path_outliers"]) >= min_reg * n]
    if untrusted:
        lines.append("Attempts that registered enough frames were not trusted: "
                     + "; ".join(f"{a['name']}: {', '.join(a['quality'])}" for a in untrusted)
                     + ". The frames match, but not as one rigid scene seen by one smooth camera: "
                     "repetitive texture, strong blur or a large moving object can cause this.")
        if any("focal" in q for a in untrusted for q in a["quality"]):
            lines.append("If the lens really is that long or that wide, say so with "
                         "sfm.focal_factor (focal / longer side) or sfm.intrinsics.")
    motion = diag.get("median_motion_px")
    resid = diag.get("rotation_residual_px")
    ratio = best.get("baseline_ratio") if best else None
    if motion is not None and motion < 0.5:
        lines.append(f"The camera does not seem to move: features move a median {motion:.2f} px "
                     "between the frames farthest apart. Depth cannot be recovered from a static camera.")
    elif resid is not None and resid < min_parallax:
        lines.append("The camera seems to rotate in place without moving sideways (no parallax): a pure "
                     f"rotation explains the feature motion to {resid:.2f} px (parallax needs > "
                     f"{min_parallax:g} px). Depth cannot be recovered from such a clip.")
    elif ratio is not None and ratio < min_ratio:
        lines.append(f"The camera moves too little for the scene's depth (baseline / depth = {ratio:.2g}, "
                     f"need {min_ratio:g}): almost no parallax.")
    elif diag.get("verified_pairs") == 0:
        lines.append("No pair of frames could be matched: the frames may be too blurred, too dark or "
                     "too different.")
    lines.append("What you can do: give known cameras with --poses FILE (transforms.json or "
                 "poses_bounds.npy); use a clip where the camera moves sideways (more parallax); "
                 "use a shorter clip; or lower sfm.min_registered to accept fewer frames.")
    return " ".join(lines)


def _camera_dict(cam, scale):
    model = cam.model_name if hasattr(cam, "model_name") else str(cam.model).split(".")[-1]
    p = [float(v) for v in cam.params]
    if model == "SIMPLE_RADIAL":
        f, cx, cy, k1 = p
        fx = fy = f
    elif model == "SIMPLE_PINHOLE":
        f, cx, cy = p
        fx = fy = f
        k1 = None
    elif model == "PINHOLE":
        fx, fy, cx, cy = p
        k1 = None
    else:
        raise WorkerError(f"poses: unexpected camera model {model}")
    return {"model": model, "width": int(cam.width) // scale, "height": int(cam.height) // scale,
            "fx": fx / scale, "fy": fy / scale, "cx": cx / scale, "cy": cy / scale, "k1": k1}


def _c2w_gl(image):
    P = image.cam_from_world().matrix()  # 3x4 world -> camera (OpenCV axes)
    R, t = P[:, :3], P[:, 3]
    c2w = np.eye(4)
    c2w[:3, :3] = R.T @ np.diag([1.0, -1.0, -1.0])  # OpenCV camera axes -> OpenGL
    c2w[:3, 3] = -R.T @ t
    return c2w


def _bounds(rec, image, all_depths):
    P = image.cam_from_world().matrix()
    ids = [p.point3D_id for p in image.points2D if p.has_point3D()]
    if len(ids) >= 1:
        X = np.array([rec.points3D[i].xyz for i in ids])
        z = X @ P[2, :3] + P[2, 3]
    else:
        z = np.array(all_depths)
    z = z[z > 0]
    if len(z) == 0:
        return None
    return [float(np.percentile(z, 5)), float(np.percentile(z, 95))]  # as NSFF's save_poses_nerf.py


def _result_from_reconstruction(rec, frames, scale, out_dir, params, drop=()):
    """The worker's result from a reconstruction; frames named in `drop` (off the camera path)
    count as unregistered."""
    cams = list(rec.cameras.values())
    by_name = {img.name: img for img in rec.images.values() if img.has_pose and img.name not in drop}
    camera = _camera_dict(cams[0], scale)
    all_depths = []
    for img in by_name.values():
        P = img.cam_from_world().matrix()
        ids = [p.point3D_id for p in img.points2D if p.has_point3D()]
        if ids:
            X = np.array([rec.points3D[i].xyz for i in ids])
            all_depths.extend((X @ P[2, :3] + P[2, 3]).tolist())
    out_frames, unregistered = [], []
    for f in frames:
        nm = os.path.basename(f["file"])
        img = by_name.get(nm)
        if img is None:
            unregistered.append(f["file"])
            continue
        out_frames.append({"file_path": f["file"], "c2w": _c2w_gl(img).tolist(), "time": f["time"],
                           "bounds": _bounds(rec, img, all_depths)})
    os.makedirs(out_dir, exist_ok=True)
    _write_ply(rec, os.path.join(out_dir, "points.ply"))
    n = len(frames)
    summary = {
        "registered": len(out_frames), "frames": n, "registered_fraction": len(out_frames) / n,
        "dropped": unregistered,
        "mean_reprojection_error_px": (rec.compute_mean_reprojection_error() / scale
                                       if rec.num_points3D() else None),
        "points": rec.num_points3D(), "focal_px": [camera["fx"], camera["fy"]],
        "camera_model": camera["model"], "pycolmap": _pycolmap_version(),
    }
    return {"camera": camera, "frames": out_frames, "unregistered": unregistered, "summary": summary}


def _pycolmap_version():
    import pycolmap

    return getattr(pycolmap, "__version__", "unknown")


def _write_ply(rec, path):
    """points.ply: binary little-endian xyz (float) + rgb (uchar), in the reconstruction's world frame."""
    pts = list(rec.points3D.values())
    xyz = np.array([p.xyz for p in pts], np.float32).reshape(-1, 3)
    rgb = np.array([p.color for p in pts], np.uint8).reshape(-1, 3)
    _write_ply_arrays(path, xyz, rgb)


def _write_ply_arrays(path, xyz, rgb):
    rec = np.zeros(len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                    ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    if len(xyz):
        rec["x"], rec["y"], rec["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        rec["red"], rec["green"], rec["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(xyz)}\n"
              "property float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(rec.tobytes())


# ------------------------------------------------------------------------------------ triangulate

def _run_triangulate(request, pycolmap):
    """Points and per-frame bounds for known cameras (an imported poses file)."""
    params = request["params"]
    out_dir = request["out_dir"]
    frames_dir = request.get("inputs", {}).get("frames")
    cams = params["cameras"]
    if not frames_dir or not cams:
        raise WorkerError("poses triangulate: needs the frames input and params.cameras")
    frames = cams["frames"]
    names = [os.path.basename(f["file_path"]) for f in frames]
    w0, h0 = int(cams["width"]), int(cams["height"])
    scale = max(1, int(math.ceil(float(params["feature_min_size"]) / max(w0, h0))))
    s = _rung_settings({}, params)
    t0 = time.monotonic()
    work = tempfile.mkdtemp(prefix="d2rf-tri-")
    try:
        img_dir, _, w, h = _prepare_images(frames_dir, [{"file": f["file_path"]} for f in frames], scale,
                                           work, None, 0)
        if (w, h) != (w0, h0):
            raise WorkerError(f"poses triangulate: frames are {w}x{h}, cameras {w0}x{h0}")
        fx, fy, cx, cy = (float(cams[k]) * scale for k in ("fx", "fy", "cx", "cy"))
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = "PINHOLE"
        reader.camera_params = f"{fx},{fy},{cx},{cy}"
        if cams.get("k1") is not None:
            reader.camera_model = "SIMPLE_RADIAL"
            reader.camera_params = f"{(fx + fy) / 2},{cx},{cy},{float(cams['k1'])}"
        db_path = os.path.join(work, "db.db")
        _extract(pycolmap, db_path, img_dir, names, reader, s, int(params["num_threads"]))
        _match(pycolmap, db_path, s, int(params["num_threads"]), len(names))
        # A reconstruction with the given poses, built from the database's camera and images.
        db = pycolmap.Database.open(db_path)
        rec = pycolmap.Reconstruction()
        cam = db.read_all_cameras()[0]
        rec.add_camera_with_trivial_rig(cam)
        images = {im.name: im for im in db.read_all_images()}
        db.close()
        for f, nm in zip(frames, names):
            dbim = images[nm]
            c2w = np.array(f["c2w"], float)
            R_cv = c2w[:3, :3] @ np.diag([1.0, -1.0, -1.0])  # OpenGL camera axes -> OpenCV
            R = R_cv.T
            t = -R @ c2w[:3, 3]
            im = pycolmap.Image(name=nm, camera_id=cam.camera_id, image_id=dbim.image_id)
            rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(R), t))
        out = os.path.join(work, "tri")
        os.makedirs(out)
        rec = pycolmap.triangulate_points(rec, db_path, img_dir, out, clear_points=True)
        res = _result_from_reconstruction(rec, [{"file": f["file_path"], "time": f.get("time", 0.0)}
                                                for f in frames], scale, out_dir, params)
        bounds = [fr["bounds"] for fr in res["frames"]]
        return {"bounds": bounds, "points": rec.num_points3D(),
                "mean_reprojection_error_px": res["summary"]["mean_reprojection_error_px"],
                "time_s": round(time.monotonic() - t0, 3)}
    finally:
        shutil.rmtree(work, ignore_errors=True)
