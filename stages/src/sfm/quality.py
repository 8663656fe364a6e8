"""How far a reconstruction can be trusted: its quality signals and gate (`_evaluate`), the camera
path's outlier frames, the parallax check before any mapping, and the failure message with advice."""
import math

import numpy as np

from .protocol import log
from .sfm_result import _camera_dict


def _evaluate(rec, names, long_side, gate, lens_known, focal_known=False):
    """Registered count, reprojection error, the baseline/depth ratio and the quality signals of a
    reconstruction: the focal as a factor of the frames' longer side (`long_side`, px at the SIFT
    scale), the frames off the camera path (`_path_outliers`: a few are dropped, more fail) and
    the frames at another frame's camera centre (`_coincident`: a few are kept, more fail).
    `gate` holds the limits (max_path_outliers, min/max_focal_factor, max_abs_k1; the lens limits
    unchecked when `lens_known`: given intrinsics are the user's word; the focal's alone when
    `focal_known`); "quality" lists what fails them (empty: trusted)."""
    if rec is None:
        return {"registered": 0, "reproj_error": None, "baseline_ratio": None, "points": 0,
                "path_outliers": [], "quality": ["nothing registered"]}
    reg = {}
    for img in rec.images.values():
        if img.has_pose:
            reg[img.name] = img
    ordered = [(i, nm) for i, nm in enumerate(names) if nm in reg]
    centres = np.array([reg[nm].projection_center().ravel() for _, nm in ordered])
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
    outliers = [ordered[k][1] for k in _path_outliers(centres, [i for i, _ in ordered])]
    def differ(a, b):  # not one image twice (a video's duplicated frames register as one pose)
        return _image_shift(reg[ordered[a][1]], reg[ordered[b][1]]) > 0.5
    collapsed = _coincident(centres, differ)
    limit = gate["max_path_outliers"] * max(len(ordered), 1)
    quality = []
    if len(outliers) > limit:
        quality.append(f"broken camera path ({len(outliers)} of {len(ordered)} frames jump off it)")
    if len(collapsed) > limit:
        quality.append(f"collapsed reconstruction ({len(collapsed)} of {len(ordered)} frames at "
                       "another frame's camera centre)")
    if not (lens_known or focal_known) and not gate["min_focal_factor"] <= focal <= gate["max_focal_factor"]:
        quality.append(f"implausible focal ({focal:.2f} x the longer side, expected "
                       f"{gate['min_focal_factor']:g}-{gate['max_focal_factor']:g})")
    if not lens_known and cam["k1"] is not None and abs(cam["k1"]) > gate["max_abs_k1"]:
        quality.append(f"implausible lens distortion (k1 = {cam['k1']:.2f}, expected within "
                       f"±{gate['max_abs_k1']:g})")
    return {"registered": len(reg) - len(outliers), "reproj_error": err, "baseline_ratio": ratio,
            "points": rec.num_points3D(), "focal_factor": focal, "path_outliers": outliers,
            "quality": quality}


def _coincident(centres, differ=lambda a, b: True, rel=1e-5):
    """Frames whose camera centre coincides with another frame's: within `rel` × the median
    distance between centres, and `differ(a, b)` (positions into `centres`): the two are not the
    same image. A reconstruction that has collapsed puts frames there (seen: 8 of 24 frames to
    2e-7); a camera that really stops still gets SfM's noise, orders of magnitude more. Returns
    positions into `centres`."""
    if len(centres) < 3:
        return []
    d = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    scale = float(np.median(d[np.triu_indices(len(centres), 1)]))
    np.fill_diagonal(d, np.inf)
    close = d <= rel * scale
    return [k for k in range(len(centres)) if any(differ(k, int(j)) for j in np.nonzero(close[k])[0])]


def _image_shift(a, b):
    """Median image distance (px) between two registered images' observations of the 3D points
    they share; inf when they share none."""
    seen = {p.point3D_id: np.asarray(p.xy) for p in a.points2D if p.has_point3D()}
    shifts = [np.linalg.norm(np.asarray(p.xy) - seen[p.point3D_id]) for p in b.points2D
              if p.has_point3D() and p.point3D_id in seen]
    return float(np.median(shifts)) if shifts else float("inf")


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


def _unsupported_path(parallax, baseline_ratio, focal_px, min_share):
    """The quality problem of a camera path the frames do not show, or None: a baseline of
    ``baseline_ratio`` × the scene's depth shows as about ``baseline_ratio`` × ``focal_px`` px of
    parallax, yet a pure rotation explains the frames' motion to ``parallax["rotation_residual_px"]``
    (below ``min_share`` of it). Unchecked without the parallax check's residual or a baseline."""
    resid = (parallax or {}).get("rotation_residual_px")
    if resid is None or not baseline_ratio or not focal_px or min_share <= 0:
        return None
    implied = baseline_ratio * focal_px
    if resid >= min_share * implied:
        return None
    return (f"a camera path the frames do not show (its baseline, {baseline_ratio:.2f} of the scene's "
            f"depth, means about {implied:.0f} px of parallax; a pure rotation explains the frames' "
            f"motion to {resid:.2f} px)")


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
        if any("do not show" in q for a in untrusted for q in a["quality"]):
            lines.append("A camera that turns, over a flat or weakly textured scene, can be mistaken "
                         "for one that moves: film with a sideways move of the camera, or give known "
                         "cameras with --poses.")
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
