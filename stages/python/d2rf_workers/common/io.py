"""Shared I/O for the vision workers (depth, flow, masks): frames, cameras, maps, previews, threads.

Conventions
- Images are RGB uint8 H×W×3 in memory (OpenCV reads BGR; converted here, once).
- Flow is H×W×2 float32 in pixels (u = x displacement, v = y displacement) at training resolution.
- Cameras: nerfstudio ``transforms.json`` (c2w, OpenGL axes) is converted to OpenCV w2c here;
  ``K`` is scaled to the training resolution when the file's ``w``/``h`` differ from the frames'.
"""
import errno
import json
import math
import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from ..protocol import WorkerError, log, progress


def cv2():
    """Imports OpenCV lazily (so `python -m d2rf_workers env` works without it)."""
    import cv2 as _cv2
    return _cv2


# --------------------------------------------------------------------------- frames

def load_frames_index(frames_dir, stage, allow_listing=False):
    """Reads ``frames.json`` of the frames artifact; returns (W, H, [abs paths], [entries]).
    ``allow_listing`` (benches on ``d2rf synth`` folders, which have no frames.json): list frames/*.png."""
    path = os.path.join(frames_dir, "frames.json")
    if allow_listing and not os.path.exists(path) and os.path.isdir(os.path.join(frames_dir, "frames")):
        names = sorted(n for n in os.listdir(os.path.join(frames_dir, "frames")) if n.endswith(".png"))
        if names:
            img = cv2().imread(os.path.join(frames_dir, "frames", names[0]))
            if img is not None:
                entries = [{"file": f"frames/{n}"} for n in names]
                return img.shape[1], img.shape[0], [os.path.join(frames_dir, e["file"]) for e in entries], entries
    try:
        with open(path) as f:
            meta = json.load(f)
    except FileNotFoundError:
        raise WorkerError(f"{stage}: the frames artifact has no frames.json", path)
    except (OSError, json.JSONDecodeError) as e:
        raise WorkerError(f"{stage}: cannot read frames.json: {e}", path)
    try:
        w, h = int(meta["width"]), int(meta["height"])
        entries = list(meta["frames"])
        files = [os.path.join(frames_dir, e["file"]) for e in entries]
    except (KeyError, TypeError, ValueError) as e:
        raise WorkerError(f"{stage}: frames.json lacks width/height/frames[].file ({e})", path)
    if not files:
        raise WorkerError(f"{stage}: frames.json lists no frames", path)
    return w, h, files, entries


def read_rgb(path, stage, size=None):
    """Reads an image as RGB uint8; checks its size against ``size`` = (W, H) when given."""
    c = cv2()
    img = c.imread(path, c.IMREAD_COLOR)
    if img is None:
        if not os.path.exists(path):
            raise WorkerError(f"{stage}: frame {path} is missing", path)
        raise WorkerError(f"{stage}: cannot read frame {path} (not an image OpenCV can decode)", path)
    if size is not None and (img.shape[1], img.shape[0]) != tuple(size):
        raise WorkerError(
            f"{stage}: frame {os.path.basename(path)} is {img.shape[1]}x{img.shape[0]}, but the frames "
            f"are {size[0]}x{size[1]} (all frames must have the same size)", path)
    return c.cvtColor(img, c.COLOR_BGR2RGB)


def load_frames(frames_dir, stage, threads=0, allow_listing=False):
    """All frames of the artifact as a list of RGB arrays, plus (W, H) and the entries."""
    w, h, files, entries = load_frames_index(frames_dir, stage, allow_listing)
    imgs = parallel_map(lambda p: read_rgb(p, stage, (w, h)), files, threads)
    return imgs, (w, h), files, entries


def stem(path):
    return os.path.splitext(os.path.basename(path))[0]


# --------------------------------------------------------------------------- parallel

def n_threads(threads):
    return max(1, int(threads) if threads and int(threads) > 0 else (os.cpu_count() or 1))


def parallel_map(fn, items, threads=0, stage=None, message=None):
    """Maps ``fn`` over ``items`` in a thread pool (OpenCV, numpy and onnxruntime release the GIL);
    keeps order; reports progress when ``stage`` is given; the first exception propagates."""
    items = list(items)
    n = n_threads(threads)
    total = len(items)
    if n == 1 or total <= 1:
        out = []
        for i, it in enumerate(items):
            out.append(fn(it))
            if stage:
                progress(i + 1, total, message)
        return out
    out = [None] * total
    done = 0
    with ThreadPoolExecutor(max_workers=n) as ex:
        futs = {ex.submit(fn, it): i for i, it in enumerate(items)}
        try:
            from concurrent.futures import as_completed
            for fut in as_completed(futs):
                out[futs[fut]] = fut.result()
                done += 1
                if stage:
                    progress(done, total, message)
        except BaseException:
            for f in futs:
                f.cancel()
            raise
    return out


def set_cv_threads(pool_threads):
    """With several Python threads running OpenCV, give each one OpenCV thread (no oversubscription)."""
    c = cv2()
    c.setNumThreads(1 if n_threads(pool_threads) > 1 else 0)


# --------------------------------------------------------------------------- writing

def write_failed(path, e):
    """A WorkerError naming the file and the OS's reason (disk full, permission, file-size limit)."""
    reason = os.strerror(e.errno) if getattr(e, "errno", None) else str(e)
    if getattr(e, "errno", None) == errno.EFBIG:
        reason += " (the file-size limit, ulimit -f)"
    return WorkerError(f"cannot write {path}: {reason}", path)


def save_npy(path, arr):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    try:
        with open(path, "wb") as f:
            np.save(f, np.ascontiguousarray(arr))
    except OSError as e:
        raise write_failed(path, e) from None


def save_png(path, img):
    """Writes uint8 gray or RGB."""
    c = cv2()
    os.makedirs(os.path.dirname(path), exist_ok=True)
    if img.ndim == 3:
        img = c.cvtColor(img, c.COLOR_RGB2BGR)
    ok, buf = c.imencode(os.path.splitext(path)[1] or ".png", img)
    if not ok:
        raise WorkerError(f"cannot encode {path}", path)
    try:
        with open(path, "wb") as f:
            f.write(buf.tobytes())
    except OSError as e:
        raise write_failed(path, e) from None


def write_json(path, obj):
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path, "w") as f:
        json.dump(obj, f, indent=2)
        f.write("\n")


def write_run_facts(out, facts):
    """Timings and host facts of this build: ``out/run.json``, which the engine moves into the
    artifact's manifest, outside its content (the other files must depend only on the inputs)."""
    write_json(os.path.join(out, "run.json"), facts)


def check_finite(arr, stage, what, file=None):
    bad = ~np.isfinite(arr)
    if bad.any():
        raise WorkerError(
            f"{stage}: {what} contains {int(bad.sum())} NaN/Inf values of {bad.size}; nothing was written",
            file)


# --------------------------------------------------------------------------- previews

def flow_to_rgb(flow, max_mag=None):
    """Colour-wheel flow preview: hue = direction, saturation = magnitude (white = no motion)."""
    c = cv2()
    u, v = flow[..., 0], flow[..., 1]
    mag = np.sqrt(u * u + v * v)
    if max_mag is None:
        max_mag = float(np.percentile(mag, 99)) if mag.size else 1.0
    max_mag = max(max_mag, 1e-6)
    ang = (np.degrees(np.arctan2(-v, -u)) + 180.0) / 2.0  # OpenCV hue is 0..180
    hsv = np.empty(flow.shape[:2] + (3,), np.uint8)
    hsv[..., 0] = np.clip(ang, 0, 179).astype(np.uint8)
    hsv[..., 1] = np.clip(mag / max_mag * 255.0, 0, 255).astype(np.uint8)
    hsv[..., 2] = 255
    return c.cvtColor(hsv, c.COLOR_HSV2RGB)


def disparity_to_rgb(disp):
    """Turbo-coloured disparity preview (near = warm), robust to outliers."""
    c = cv2()
    lo, hi = np.percentile(disp, [1, 99]) if disp.size else (0.0, 1.0)
    x = np.clip((disp - lo) / max(hi - lo, 1e-12), 0, 1)
    g = (x * 255).astype(np.uint8)
    return c.cvtColor(c.applyColorMap(g, c.COLORMAP_TURBO), c.COLOR_BGR2RGB)


# --------------------------------------------------------------------------- cameras

GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def _quat_from_R(R):
    q = np.empty(4)
    tr = np.trace(R)
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q[:] = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = math.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k]) * 2
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    return q / np.linalg.norm(q)


def _R_from_quat(q):
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _interp_pose(c2w_a, c2w_b, s):
    qa, qb = _quat_from_R(c2w_a[:3, :3]), _quat_from_R(c2w_b[:3, :3])
    if np.dot(qa, qb) < 0:
        qb = -qb
    q = (1 - s) * qa + s * qb  # nlerp: fine for neighbouring frames
    out = np.eye(4)
    out[:3, :3] = _R_from_quat(q)
    out[:3, 3] = (1 - s) * c2w_a[:3, 3] + s * c2w_b[:3, 3]
    return out


class Cameras:
    """Per-frame OpenCV intrinsics K (at training resolution) and world-to-camera matrices.

    ``registered[i]`` says whether frame i had a pose in the SfM result; unregistered frames get a pose
    interpolated (or extrapolated: copied) from the nearest registered frames by frame order.
    """

    def __init__(self, K, w2c, registered):
        self.K = K                  # list of 3x3
        self.w2c = w2c              # list of 4x4 (OpenCV axes)
        self.registered = registered

    def relative(self, i, j):
        """(R, t) mapping camera-i coordinates to camera-j coordinates: X_j = R X_i + t."""
        T = self.w2c[j] @ np.linalg.inv(self.w2c[i])
        return T[:3, :3], T[:3, 3]


def load_cameras(sfm_dir, frame_files, size, stage):
    """Reads nerfstudio ``transforms.json`` of the sfm artifact, matching frames by file name."""
    path = os.path.join(sfm_dir, "transforms.json")
    try:
        with open(path) as f:
            tj = json.load(f)
    except FileNotFoundError:
        raise WorkerError(f"{stage}: the sfm artifact has no transforms.json", path)
    except (OSError, json.JSONDecodeError) as e:
        raise WorkerError(f"{stage}: cannot read transforms.json: {e}", path)
    W, H = size

    def intr(d, base):
        g = lambda k: d.get(k, base.get(k) if base else None)  # noqa: E731
        fx, fy = g("fl_x"), g("fl_y")
        if fx is None and g("camera_angle_x") is not None:
            wf = g("w") or W
            fx = 0.5 * wf / math.tan(0.5 * float(g("camera_angle_x")))
        if fx is None:
            raise WorkerError(f"{stage}: transforms.json has no focal length (fl_x)", path)
        fy = fx if fy is None else fy
        w0, h0 = float(g("w") or W), float(g("h") or H)
        cx, cy = g("cx"), g("cy")
        cx = w0 / 2 if cx is None else cx
        cy = h0 / 2 if cy is None else cy
        sx, sy = W / w0, H / h0
        return np.array([[fx * sx, 0, cx * sx], [0, fy * sy, cy * sy], [0, 0, 1.0]], float)

    by_name = {}
    for fr in tj.get("frames", []):
        try:
            name = os.path.basename(str(fr["file_path"]))
            c2w = np.array(fr["transform_matrix"], float)
        except (KeyError, TypeError, ValueError):
            continue
        if c2w.shape == (3, 4):
            c2w = np.vstack([c2w, [0, 0, 0, 1]])
        if c2w.shape != (4, 4) or not np.isfinite(c2w).all():
            continue
        by_name[name] = (c2w, intr(fr, tj))
        by_name.setdefault(os.path.splitext(name)[0], by_name[name])
    n = len(frame_files)
    found = [by_name.get(os.path.basename(p)) or by_name.get(stem(p)) for p in frame_files]
    reg = [f is not None for f in found]
    idx = [i for i in range(n) if reg[i]]
    if not idx:
        raise WorkerError(f"{stage}: transforms.json has a pose for none of the {n} frames "
                          f"(frames are matched by file name)", path)
    if len(idx) < n:
        log(f"{stage}: {n - len(idx)} of {n} frames have no SfM pose; interpolating theirs")
    c2ws, Ks = [None] * n, [None] * n
    for i in idx:
        c2ws[i], Ks[i] = found[i]
    for i in range(n):
        if reg[i]:
            continue
        prev = max((k for k in idx if k < i), default=None)
        nxt = min((k for k in idx if k > i), default=None)
        if prev is not None and nxt is not None:
            c2ws[i] = _interp_pose(c2ws[prev], c2ws[nxt], (i - prev) / (nxt - prev))
            Ks[i] = Ks[prev]
        else:
            k = prev if prev is not None else nxt
            c2ws[i], Ks[i] = c2ws[k].copy(), Ks[k]
    w2c = [np.linalg.inv(c @ GL_TO_CV) for c in c2ws]
    return Cameras(Ks, w2c, reg)


def load_bounds(sfm_dir):
    """(near, far) percentiles per registered frame from ``poses_bounds.npy``, or None."""
    p = os.path.join(sfm_dir, "poses_bounds.npy")
    try:
        pb = np.load(p)
        if pb.ndim == 2 and pb.shape[1] == 17 and np.isfinite(pb[:, 15:]).all():
            return pb[:, 15:17]
    except Exception:  # optional input: absent or unreadable bounds only lose a hint
        pass
    return None


# --------------------------------------------------------------------------- geometry

def pixel_grid(h, w):
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    return xs, ys


def warp(img, flow, interp=None, border_value=0.0):
    """Samples ``img`` at x + flow (backward warping), as NSFF does with cv2.remap."""
    c = cv2()
    h, w = flow.shape[:2]
    xs, ys = pixel_grid(h, w)
    mx = xs + flow[..., 0]
    my = ys + flow[..., 1]
    return c.remap(img, mx, my, interp if interp is not None else c.INTER_LINEAR,
                   borderMode=c.BORDER_CONSTANT, borderValue=border_value)


def consistency_mask(f, b, alpha=0.5, beta=0.5):
    """NSFF's forward-backward check for flow ``f`` (i→j) given ``b`` (j→i):
    ``|f + b(x+f)| < alpha·(|f| + |b(x+f)|) + beta``; also false where x+f leaves the image."""
    h, w = f.shape[:2]
    bw = warp(b, f)
    xs, ys = pixel_grid(h, w)
    inside = (xs + f[..., 0] >= 0) & (xs + f[..., 0] <= w - 1) & (ys + f[..., 1] >= 0) & (ys + f[..., 1] <= h - 1)
    s = f + bw
    lhs = np.sqrt((s ** 2).sum(-1))
    rhs = alpha * (np.sqrt((f ** 2).sum(-1)) + np.sqrt((bw ** 2).sum(-1))) + beta
    return (lhs < rhs) & inside


def resize_flow(flow, w, h):
    """Resizes a flow field to (w, h) and rescales its vectors (u·w/w0, v·h/h0)."""
    c = cv2()
    h0, w0 = flow.shape[:2]
    if (w0, h0) == (w, h):
        return flow.astype(np.float32, copy=False)
    out = c.resize(flow, (w, h), interpolation=c.INTER_LINEAR)
    out[..., 0] *= w / w0
    out[..., 1] *= h / h0
    return out.astype(np.float32)
