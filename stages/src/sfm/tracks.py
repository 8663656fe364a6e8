"""Point tracks from optical flow: the ``tracks`` features of an sfm rung.

SIFT finds few features on small or blurred frames (at 192x108 it registers a handful of frames of
most clips). Optical flow matches every textured pixel instead. A point is followed from frame to
frame: the flow stage's default DIS predicts where it goes and a Lucas-Kanade step (a 9 px window)
settles it there; its track ends where following the point back the same way does not return
within ``FB_PX`` of where it started (occlusion, a mover's edge, a repeated pattern, an edge the
window slides along), where it leaves the frame or enters the moving mask. New points start in the
cells of a grid that no track covers, where the image has texture. Every two frames a track joins
(up to the rung's ``overlap`` apart) get a match; the keypoints and matches go into the COLMAP
database in place of SIFT's, and pycolmap's geometric verification checks them like any matches.

Chosen on the suite's tuning half (RESULTS.md, "poses"): the Lucas-Kanade step and the 0.1 px
check register and place the cameras better than the flow alone with a 0.1 or 0.25 px check,
though against the true flow a single step of the flow alone is the more accurate (0.06 against
0.11 px median on the main scene): the two-way Lucas-Kanade check is what drops the points that
slide.
"""
import numpy as np

from .protocol import progress

# A track ends where following the point back misses its start by more than this (px).
FB_PX = 0.1
# The Lucas-Kanade window (px) and its pyramid levels above the frame.
LK_WINDOW = 9
LK_LEVELS = 1


def spacing_for(w, h, points=3000):
    """The seed grid's cell (px) that gives about `points` cells per frame, at least 4 px."""
    return max(4, int(round(np.sqrt(w * h / points))))


def _sample(field, p):
    import cv2

    x = p[:, 0].astype(np.float32).reshape(-1, 1)
    y = p[:, 1].astype(np.float32).reshape(-1, 1)
    return np.stack([cv2.remap(field[..., k], x, y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).ravel()
                     for k in (0, 1)], 1)


def _lk(a, b, p, guess):
    """Lucas-Kanade from `a` to `b` of the points `p`, starting at `guess`; (points, tracked)."""
    import cv2

    # 30 iterations, or a step below 0.001 px.
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.001)
    q, ok, _ = cv2.calcOpticalFlowPyrLK(a, b, p.astype(np.float32).reshape(-1, 1, 2),
                                        guess.astype(np.float32).reshape(-1, 1, 2),
                                        winSize=(LK_WINDOW, LK_WINDOW), maxLevel=LK_LEVELS, criteria=crit,
                                        flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    return q.reshape(-1, 2), ok.ravel() == 1


def _seeds(grey, covered, spacing, grad_min, keep):
    """A point at the centre of each grid cell not covered by a track, where the image has texture
    (3x3 mean gradient magnitude at least `grad_min` grey levels per px) and nothing moves."""
    import cv2

    g = grey.astype(np.float32)
    mag = cv2.blur(np.hypot(cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1)), (3, 3))
    h, w = grey.shape
    ys, xs = np.mgrid[spacing // 2:h:spacing, spacing // 2:w:spacing]
    ys, xs = ys.ravel(), xs.ravel()
    free = ~covered[ys // spacing, xs // spacing] & (mag[ys, xs] >= grad_min)
    if keep is not None:
        free &= keep[ys, xs]
    return np.stack([xs[free], ys[free]], 1).astype(np.float64)


def track(greys, keeps, spacing, fb_px, flow, grad_min=2.0):
    """Tracks through the frames (grey uint8 images, in time order). `keeps`: per frame a bool image
    of where points may be (False: moving), or None; `flow(a, b)`: the (H, W, 2) flow from a to b.
    Returns per frame the keypoints (N, 2; x, y with pixel (0, 0)'s centre at 0) and the track id
    of each."""
    h, w = greys[0].shape
    cells = ((h + spacing - 1) // spacing, (w + spacing - 1) // spacing)
    points, ids = [], []
    cur, cur_ids, next_id = np.zeros((0, 2)), np.zeros(0, np.int64), 0
    for i, grey in enumerate(greys):
        covered = np.zeros(cells, bool)
        if len(cur):
            cy = np.clip((cur[:, 1] // spacing).astype(int), 0, cells[0] - 1)
            cx = np.clip((cur[:, 0] // spacing).astype(int), 0, cells[1] - 1)
            covered[cy, cx] = True
        new = _seeds(grey, covered, spacing, grad_min, None if keeps is None else keeps[i])
        cur = np.concatenate([cur, new])
        cur_ids = np.concatenate([cur_ids, np.arange(next_id, next_id + len(new))])
        next_id += len(new)
        points.append(cur.copy())
        ids.append(cur_ids.copy())
        progress(i + 1, len(greys), "tracking points")
        if i + 1 == len(greys) or not len(cur):
            continue
        nxt = greys[i + 1]
        q, ok_fwd = _lk(grey, nxt, cur, cur + _sample(flow(grey, nxt), cur))
        back, ok_bwd = _lk(nxt, grey, q, q + _sample(flow(nxt, grey), q))
        ok = ok_fwd & ok_bwd & (np.linalg.norm(back - cur, axis=1) < fb_px)
        ok &= (q[:, 0] >= 0) & (q[:, 0] <= w - 1) & (q[:, 1] >= 0) & (q[:, 1] <= h - 1)
        if keeps is not None:
            qi = np.round(q).astype(int).clip(0, [w - 1, h - 1])
            ok &= keeps[i + 1][qi[:, 1], qi[:, 0]]
        cur, cur_ids = q[ok].astype(np.float64), cur_ids[ok]
    return points, ids


def matches(ids, max_gap, min_matches):
    """(a, b, (M, 2) keypoint indices) for every two frames at most `max_gap` apart that share at
    least `min_matches` tracks."""
    out = []
    for a in range(len(ids)):
        for b in range(a + 1, min(len(ids), a + max_gap + 1)):
            _, ia, ib = np.intersect1d(ids[a], ids[b], assume_unique=True, return_indices=True)
            if len(ia) >= min_matches:
                out.append((a, b, np.stack([ia, ib], 1).astype(np.uint32)))
    return out


def write_database(pycolmap, db_path, names, points, pairs, pairs_path):
    """Replaces the database's keypoints and matches with the tracks', and lists the pairs for
    verification."""
    db = pycolmap.Database.open(db_path)
    try:
        image_ids = {im.name: im.image_id for im in db.read_all_images()}
        db.clear_descriptors()
        db.clear_keypoints()
        db.clear_matches()
        db.clear_two_view_geometries()
        for name, p in zip(names, points):
            # COLMAP puts pixel (0, 0)'s centre at (0.5, 0.5).
            db.write_keypoints(image_ids[name], (p + 0.5).astype(np.float32).reshape(-1, 2))
        with open(pairs_path, "w") as fh:
            for a, b, m in pairs:
                db.write_matches(image_ids[names[a]], image_ids[names[b]], m)
                fh.write(f"{names[a]} {names[b]}\n")
    finally:
        db.close()
