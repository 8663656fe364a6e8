"""Camera poses with pycolmap 4.2.1: the worker behind the `sfm` and `poses` stages.

Every pycolmap call of the project lives in this folder — here, and in quality.py and result.py,
which read its reconstructions (its API changes often; this is written against 4.2.1 and checked
with help()/dir() of that version). inputs.py reads the frames and masks.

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
from .sfm_inputs import _load_image, _prepare_images, _read_frames
from .sfm_quality import _diagnose, _evaluate, _failure_message, _unsupported_path
from .sfm_result import _result_from_reconstruction
from . import sfm_tracks

SUPPORTED_MODELS = ("SIMPLE_RADIAL", "PINHOLE", "SIMPLE_PINHOLE")

# The rungs tried in order while registration stays below params["min_registered"]. Each rung is a
# set of overrides of the base settings below; params["ladder"] replaces this list.
RELAXED = {"matching": "exhaustive", "init_min_tri_angle": 4.0, "init_min_num_inliers": 30,
           "abs_pose_min_num_inliers": 15, "abs_pose_min_inlier_ratio": 0.15, "min_num_matches": 10,
           "refine_focal": True}
DEFAULT_LADDER = [
    # Points followed by optical flow (sfm_tracks), at the frames' own size: where SIFT finds few
    # features (small or blurred frames) they still match, and they are more accurate where it
    # does (RESULTS.md, "poses").
    # Their mapping is cut at 60 s: on a long clip (64 frames) it can take many minutes, and the
    # SIFT rungs still get their turn within the ladder's time budget.
    {"name": "tracks", "features": "tracks", "feature_min_size": 0, "overlap": 30, "max_runtime_s": 60},
    {"name": "tracks-no-distortion", "features": "tracks", "feature_min_size": 0, "overlap": 30,
     "refine_distortion": False, "max_runtime_s": 60},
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
    "name", "features", "matching", "overlap", "mapper", "max_num_features", "peak_threshold", "feature_min_size",
    "init_min_tri_angle", "init_min_num_inliers", "abs_pose_min_num_inliers",
    "abs_pose_min_inlier_ratio", "min_num_matches", "subsample_init", "seed_offset",
    "filter_min_tri_angle", "min_model_size", "focal_factor", "refine_focal", "refine_distortion",
    "max_runtime_s",
}

# The base settings of every rung that the sfm stage's params do not give (those are PARAM_KEYS).
BASE = {
    "features": "sift",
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
    "max_runtime_s": None,  # the mapper's limit for this rung (None: params["max_runtime_s"])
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


# ------------------------------------------------------------------------------------------ SfM

def _rung_settings(rung, params, lens_factor=None):
    """A rung's settings: BASE, the stage's params, the rung's own; a known lens (`lens_factor`,
    the focal as a factor of the longer side) is held in every rung."""
    bad = set(rung) - RUNG_KEYS
    if bad:
        raise WorkerError(f"poses: unknown ladder keys {sorted(bad)} (known: {sorted(RUNG_KEYS)})")
    s = dict(BASE, **{k: params[k] for k in PARAM_KEYS})
    s.update({k: v for k, v in rung.items() if v is not None})
    s.setdefault("name", "attempt")
    if lens_factor is not None:
        s.update(focal_factor=lens_factor, refine_focal=False)
    return s


def _settings_key(s):
    """What a rung runs with (its settings but its name): two rungs with one key run alike."""
    return tuple(sorted((k, repr(v)) for k, v in s.items() if k != "name"))


def focal_factor_35mm(f_mm, w, h):
    """The focal as a factor of the longer image side, from a 35 mm-equivalent focal length: the
    equivalence is by the diagonal (a 35 mm frame's is 43.27 mm)."""
    return float(f_mm) / math.hypot(36.0, 24.0) * math.hypot(w, h) / max(w, h)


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


def _num_threads(params):
    """One thread when reproducible (with more, extraction's database order, the matching threads'
    random draws and mapping vary from run to run), else `num_threads`."""
    return 1 if params["reproducible"] else int(params["num_threads"])


def _extract(pycolmap, db_path, img_dir, names, reader, s, num_threads):
    ext = pycolmap.FeatureExtractionOptions()
    ext.use_gpu = False
    ext.num_threads = num_threads
    ext.sift.max_num_features = int(s["max_num_features"])
    ext.sift.peak_threshold = float(s["peak_threshold"])
    pycolmap.extract_features(db_path, img_dir, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=ext, device=pycolmap.Device.cpu)


def _verification(pycolmap, s, seed):
    """Two-view verification options. RANSAC's draws are seeded: unseeded (pycolmap's -1), the
    verifying threads draw from shared random state, and a rerun on the same matches keeps
    other inliers."""
    vo = pycolmap.TwoViewGeometryOptions()
    vo.min_num_inliers = int(s["min_num_matches"])
    vo.ransac.random_seed = int(seed)
    return vo


def _match(pycolmap, db_path, s, num_threads, n, seed):
    mo = pycolmap.FeatureMatchingOptions()
    mo.use_gpu = False
    mo.num_threads = num_threads
    vo = _verification(pycolmap, s, seed)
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


def _tracks(img_dir, mask_dir, names, dis):
    """Point tracks through the prepared images (sfm_tracks) by the DIS flow of the `dis` params
    (the flow stage's default), away from the masked movers."""
    import cv2

    from .common.flow import ClassicalFlow

    flow = ClassicalFlow("dis", dis, 1.0)
    greys = [cv2.cvtColor(_load_image(os.path.join(img_dir, nm)), cv2.COLOR_BGR2GRAY) for nm in names]
    keeps = None
    if mask_dir is not None:
        keeps = [cv2.imread(os.path.join(mask_dir, nm + ".png"), cv2.IMREAD_GRAYSCALE) > 127 for nm in names]
    h, w = greys[0].shape
    return sfm_tracks.track(greys, keeps, sfm_tracks.spacing_for(w, h), sfm_tracks.FB_PX, flow)


def _match_tracks(pycolmap, db_path, names, tracked, s, work, seed):
    """The tracks' matches between frames up to `overlap` apart, geometrically verified."""
    points, ids = tracked
    pairs = sfm_tracks.matches(ids, int(s["overlap"]), int(s["min_num_matches"]))
    pairs_path = os.path.join(work, "track-pairs.txt")
    sfm_tracks.write_database(pycolmap, db_path, names, points, pairs, pairs_path)
    vo = _verification(pycolmap, s, seed)
    # Points tracked over a nearly still camera sit where they were, as a watermark's would.
    vo.detect_watermark = False
    pycolmap.verify_matches(db_path, pairs_path, vo)


def _incremental_options(pycolmap, s, seed, n, fixed, num_threads, max_runtime):
    o = pycolmap.IncrementalPipelineOptions()
    o.random_seed = seed
    o.num_threads = num_threads
    o.min_num_matches = int(s["min_num_matches"])
    o.min_model_size = int(s["min_model_size"]) or max(2, min(10, n // 3))
    o.multiple_models = True
    o.extract_colors = True
    if max_runtime:
        o.max_runtime_seconds = int(math.ceil(float(max_runtime)))  # pycolmap takes whole seconds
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


def _run_sfm(request, pycolmap):
    params = request["params"]
    inputs = request.get("inputs", {})
    out_dir = request["out_dir"]
    frames_dir = inputs.get("frames")
    if not frames_dir:
        raise WorkerError("poses: the request has no frames input")
    frames, exif = _read_frames(frames_dir)
    names = [os.path.basename(f["file"]) for f in frames]
    n = len(frames)
    masks_dir = inputs.get("masks") if params["use_masks"] else None
    seed = int(params["seed"])
    num_threads = _num_threads(params)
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
        # The lens: the user's (sfm.focal_35mm), else the one the images' EXIF states.
        lens, lens_from = params.get("focal_35mm"), "sfm.focal_35mm"
        if lens is None and params["intrinsics"] is None and exif:
            lens, lens_from = exif
        lens_factor = None if lens is None else focal_factor_35mm(lens, w0, h0)
        if lens_factor is not None:
            log(f"poses: the lens's {float(lens):g} mm (35 mm equivalent, {lens_from}) is a focal "
                f"of {lens_factor:.3f} x the longer side, held in every attempt")
        prepared = {}  # feature_min_size -> (scale, img_dir, mask_dir)
        extracted = {}  # (scale, features, peak) or (scale, "tracks") -> db path
        tracked = {}  # (scale, "tracks") -> the tracks' keypoints and ids per frame
        matched = {}  # (extraction key, matching, overlap, min matches) -> db path
        attempts, attempt_s, best, parallax = [], [], None, None
        tried = {}  # a rung's settings (without its name) -> the name of the rung that tried them
        min_parallax = float(params["min_parallax_px"])
        for ai, rung in enumerate(ladder):
            s = _rung_settings(rung, params, lens_factor)
            key = _settings_key(s)
            if key in tried:  # e.g. the focal rungs with the lens held: the same run again
                attempts.append({"name": s["name"], "registered": 0, "of": n, "ok": False,
                                 "failure": f"the same settings as '{tried[key]}'"})
                attempt_s.append(0.0)
                continue
            tried[key] = s["name"]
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
            if s["features"] == "tracks":
                ekey = (scale, "tracks")
            elif s["features"] == "sift":
                ekey = (scale, int(s["max_num_features"]), float(s["peak_threshold"]))
            else:
                raise WorkerError(f"poses: features must be sift or tracks, got {s['features']!r}")
            progress(ai, len(ladder), f"attempt {ai + 1}/{len(ladder)} ({s['name']}): features")
            if ekey not in extracted:
                db = os.path.join(work, f"features-{len(extracted)}.db")
                if s["features"] == "tracks":
                    pycolmap.Database.open(db).close()  # import_images needs the file
                    pycolmap.import_images(db, img_dir, camera_mode=pycolmap.CameraMode.SINGLE,
                                           image_names=names, options=reader)
                    tracked[ekey] = _tracks(img_dir, mask_dir, names, params["tracks_dis"])
                else:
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
                if s["features"] == "tracks":
                    _match_tracks(pycolmap, db, names, tracked[ekey], s, work, seed)
                else:
                    _match(pycolmap, db, s, num_threads, n, seed)
                matched[mkey] = db
            db = matched[mkey]
            # Measured on the first rung whose matches verify (a textureless clip may give the
            # tracks none where SIFT still finds some).
            if parallax is None or not parallax.get("verified_pairs"):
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
                           s["max_runtime_s"] if s["max_runtime_s"] is not None else max_runtime)
                failure = None
            except WorkerError:
                raise
            except Exception as e:  # a mapper failure is a failed attempt, not a crash
                rec, failure = None, f"{type(e).__name__}: {e}"
            ev = _evaluate(rec, names, max(w0, h0) * scale, gate, lens_known=fixed,
                           focal_known=lens_factor is not None)
            unseen = _unsupported_path(parallax, ev["baseline_ratio"],
                                       (ev.get("focal_factor") or 0.0) * max(w0, h0),
                                       float(params["min_parallax_share"]))
            if unseen:
                ev["quality"].append(unseen)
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
        chosen = attempts[ai]["settings"]
        if fixed:
            focal_source = "given (sfm.intrinsics)"
        elif lens_factor is not None:
            focal_source = f"given ({lens_from}: {float(lens):g} mm)"
        elif chosen["refine_focal"]:
            focal_source = "refined by bundle adjustment"
        else:
            focal_source = f"the prior, {float(chosen['focal_factor']):g} x the longer side, held"
            log(f"poses: the focal is {focal_source}: a short clip cannot tell its lens; if yours "
                "differs, give it (--set sfm.focal_35mm=MM, the 35 mm-equivalent focal length)")
        result["summary"].update({
            "source": "colmap",
            "masked": mask_dir is not None,
            "attempts": attempts,
            "chosen_attempt": attempts[ai]["name"],
            "feature_scale": scale,
            "seed": seed,
            "baseline_ratio": attempts[ai]["baseline_ratio"],
            "focal_factor": attempts[ai]["focal_factor"],
            "focal_source": focal_source,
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
    pycolmap.set_random_seed(int(params["seed"]))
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
        num_threads = _num_threads(params)
        _extract(pycolmap, db_path, img_dir, names, reader, s, num_threads)
        _match(pycolmap, db_path, s, num_threads, len(names), int(params["seed"]))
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
