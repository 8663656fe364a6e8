"""frames: a video (anything OpenCV's bundled FFmpeg decodes) or a folder of images → evenly spaced
exact frames at the working resolution, `frames/000000.png…` and `frames.json`.

Params: max_frames, stride (every n-th frame instead of an even spread), start_s / end_s (time
range, seconds), long_side (downscale so the longer side is at most this; 0 keeps the size),
duplicate_below (a frame in which no pixel differs from the last kept one by this many grey levels
is dropped: a frozen or repeated frame gives SfM no baseline and training nothing new; 0 keeps all).
When a poses file is given (files.poses), exactly the frames it describes are kept, with its times.
frames.json's ``lens`` is the lens the first image's EXIF states (FocalLengthIn35mmFilm, a
folder of photographs), ``{"focal_35mm": mm, "source": ...}``, or null: the sfm stage holds it.
"""
import json
import os

import cv2
import numpy as np

from .protocol import WorkerError, log, progress
from .common.io import write_failed

IMAGE_EXTS = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp"}


def run(request):
    p = request["params"]
    src = request["files"].get("video")
    if not src:
        raise WorkerError("frames: no input video or image folder given")
    out_dir = request["out_dir"]
    os.makedirs(os.path.join(out_dir, "frames"), exist_ok=True)
    posed = read_pose_names(request["files"].get("poses"))
    notes = []
    if os.path.isdir(src):
        frames = from_folder(src, p, posed, notes)
    elif os.path.isfile(src):
        frames = from_video(src, p, posed, notes)
    else:
        raise WorkerError(f"{src}: no such file or folder", src)

    if posed is None:
        frames = drop_duplicates(frames, float(p["duplicate_below"]), notes)
    n = len(frames)
    h0, w0 = frames[0]["image"].shape[:2]
    w, h = working_size(w0, h0, int(p["long_side"]))
    records = []
    for i, f in enumerate(frames):
        img = f["image"]
        if (img.shape[1], img.shape[0]) != (w, h):
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        name = f"frames/{i:06d}.png"
        path = os.path.join(out_dir, name)
        ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        if not ok:
            raise WorkerError(f"could not encode {name}")
        try:
            with open(path, "wb") as fh:
                fh.write(buf.tobytes())
        except OSError as e:
            raise write_failed(path, e) from None
        t = f.get("time")
        if t is None:
            t = i / (n - 1) if n > 1 else 0.0
        records.append({"file": name, "source_index": f["source_index"], "source": f.get("source"),
                        "timestamp": f["timestamp"], "time": float(t)})
        progress(i + 1, n, "writing frames")
    lens = exif_lens(os.path.join(src, frames[0]["source"])) if os.path.isdir(src) else None
    if lens:
        notes.append(f"the lens: {lens['focal_35mm']:g} mm (35 mm equivalent), from {lens['source']}")
    meta = {"width": w, "height": h, "source": os.path.abspath(src), "source_size": [w0, h0],
            "frames": records, "lens": lens, "notes": notes}
    with open(os.path.join(out_dir, "frames.json"), "w") as fh:
        json.dump(meta, fh, indent=1)
    summary = {"frames": n, "width": w, "height": h, "source_size": [w0, h0], "notes": notes}
    with open(os.path.join(out_dir, "summary.json"), "w") as fh:
        json.dump(summary, fh, indent=1)
    return summary


def exif_lens(path):
    """The 35 mm-equivalent focal length an image's EXIF states (tag FocalLengthIn35mmFilm), as
    ``{"focal_35mm", "source"}``; None without one (or without readable EXIF)."""
    try:
        from PIL import Image

        with Image.open(path) as im:
            mm = im.getexif().get_ifd(0x8769).get(0xA405)
    except Exception:  # no EXIF, or not an image Pillow reads: the lens is just unknown
        return None
    if not mm or not 4 <= float(mm) <= 2000:
        return None
    return {"focal_35mm": float(mm), "source": f"the EXIF of {os.path.basename(path)}"}


def drop_duplicates(frames, below, notes):
    """The frames without those that repeat the last kept one: every pixel within ``below`` grey
    levels (of 255) of it, but for the 0.1 % that differ most, compared at a long side of at most
    160 px after a 3×3 box blur (against sensor noise and compression). A mover of a few pixels, or
    any camera motion over texture, keeps a frame. The first and the last frame are always kept."""
    if below <= 0 or len(frames) < 3:
        return frames

    def small(img):
        g = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img
        h, w = g.shape[:2]
        s = min(1.0, 160.0 / max(h, w))
        if s < 1.0:
            g = cv2.resize(g, (max(2, round(w * s)), max(2, round(h * s))), interpolation=cv2.INTER_AREA)
        return cv2.blur(g.astype(np.float32), (3, 3))

    kept, dropped = [frames[0]], []
    last = small(frames[0]["image"])
    for k, f in enumerate(frames[1:], start=1):
        cur = small(f["image"])
        if k < len(frames) - 1 and cur.shape == last.shape and float(np.quantile(np.abs(cur - last), 0.999)) < below:
            dropped.append(f["source_index"])
            continue
        kept.append(f)
        last = cur
    if dropped:
        shown = ", ".join(str(i) for i in dropped[:10]) + (", …" if len(dropped) > 10 else "")
        notes.append(f"{len(dropped)} near-duplicate frame(s) dropped (no pixel differs from the frame "
                     f"before by {below:g} grey levels; frames.duplicate_below=0 keeps them): source frames {shown}")
        log(f"frames: {notes[-1]}")
    return kept


def working_size(w, h, long_side):
    if long_side <= 0 or max(w, h) <= long_side:
        return w, h
    s = long_side / max(w, h)
    return max(2, int(round(w * s))), max(2, int(round(h * s)))


def read_pose_names(path):
    """The frames a poses file describes: [(name stem or None, time or None)], or None."""
    if not path:
        return None
    if path.endswith(".npy"):
        try:
            arr = np.load(path)
        except Exception as e:
            raise WorkerError(f"{path}: not a readable .npy file ({e})", path)
        if arr.ndim != 2 or arr.shape[1] not in (15, 17):
            raise WorkerError(f"{path}: expected poses_bounds of shape N×17, got {arr.shape}", path)
        return [(None, None)] * arr.shape[0]
    try:
        with open(path) as fh:
            doc = json.load(fh)
        entries = doc["frames"]
    except Exception as e:
        raise WorkerError(f"{path}: not a transforms.json with a 'frames' list ({e})", path)
    out = []
    for e in entries:
        fp = e.get("file_path")
        stem = os.path.splitext(os.path.basename(fp))[0] if fp else None
        out.append((stem, e.get("time")))
    return out


def select(n, p, timestamps):
    """Indices into 0..n-1: the time range, then every stride-th or max_frames evenly spread."""
    idx = np.arange(n)
    start, end = p["start_s"], p["end_s"]
    if start is not None:
        idx = idx[timestamps[idx] >= float(start) - 1e-9]
    if end is not None:
        idx = idx[timestamps[idx] <= float(end) + 1e-9]
    if len(idx) == 0:
        raise WorkerError(f"frames: no frame lies in the time range {start}–{end} s")
    stride = int(p["stride"])
    if stride > 0:
        idx = idx[::stride]
    max_frames = int(p["max_frames"])
    if max_frames > 0 and len(idx) > max_frames:
        if timestamps is not None and len(idx) > 1:
            # Even in time, not in index: right for variable-frame-rate video too.
            targets = np.linspace(timestamps[idx[0]], timestamps[idx[-1]], max_frames)
            pick = np.unique(np.abs(timestamps[idx][None, :] - targets[:, None]).argmin(axis=1))
            idx = idx[pick]
        else:
            idx = idx[np.unique(np.linspace(0, len(idx) - 1, max_frames).round().astype(int))]
    return [int(i) for i in idx]


def from_folder(src, p, posed, notes):
    names = sorted(f for f in os.listdir(src) if os.path.splitext(f)[1].lower() in IMAGE_EXTS)
    if not names:
        raise WorkerError(f"{src}: the folder holds no images ({', '.join(sorted(IMAGE_EXTS))})", src)
    if posed is not None:
        names = match_posed(src, names, posed)
        chosen = list(range(len(names)))
    else:
        chosen = select(len(names), p, np.arange(len(names), dtype=float))
    frames, size = [], None
    for k, i in enumerate(chosen):
        path = os.path.join(src, names[i])
        img = cv2.imread(path, cv2.IMREAD_COLOR)
        if img is None:
            raise WorkerError(f"{path}: not an image OpenCV can read", path)
        if size is None:
            size = img.shape[:2]
        elif img.shape[:2] != size:
            raise WorkerError(f"{path}: size {img.shape[1]}×{img.shape[0]} differs from the first image's "
                              f"{size[1]}×{size[0]}; all images of a folder must have one size", path)
        t = posed[i][1] if posed is not None else None
        frames.append({"image": img, "source_index": i, "source": names[i], "timestamp": float(i), "time": t})
        progress(k + 1, len(chosen), "reading images")
    return frames


def match_posed(src, names, posed):
    stems = {os.path.splitext(n)[0]: n for n in names}
    if all(s is not None and s in stems for s, _ in posed):
        return [stems[s] for s, _ in posed]
    if len(posed) != len(names):
        raise WorkerError(f"the poses file describes {len(posed)} frames but {src} holds {len(names)} images "
                          "and their names do not match", src)
    return names


def from_video(src, p, posed, notes):
    if os.path.getsize(src) == 0:
        raise WorkerError(f"{src}: the file is empty", src)
    cap = cv2.VideoCapture(src)
    if not cap.isOpened():
        raise WorkerError(f"{src}: not a video OpenCV can decode", src)
    header_count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
    orient = cap.get(cv2.CAP_PROP_ORIENTATION_META)
    if orient and int(orient) % 360 != 0:
        notes.append(f"rotation metadata {int(orient)}° applied")
    # Pass 1: timestamps of every frame (grab only: no colour conversion).
    stamps = []
    while cap.grab():
        ms = cap.get(cv2.CAP_PROP_POS_MSEC)
        stamps.append(ms / 1000.0 if ms is not None else len(stamps) / (fps or 30.0))
        if header_count:
            progress(min(len(stamps), header_count), header_count, "scanning video")
    cap.release()
    n = len(stamps)
    if n == 0:
        raise WorkerError(f"{src}: no frame could be decoded (not a video, or truncated)", src)
    if header_count and n < 0.9 * header_count:
        notes.append(f"decoded {n} of {header_count} frames the header announces: truncated file?")
        log(f"warning: {src}: decoded {n} of {header_count} frames")
    ts = np.asarray(stamps, dtype=float)
    if n > 2 and np.all(np.diff(ts) > 0):
        d = np.diff(ts)
        if d.std() > 0.1 * d.mean():
            notes.append("variable frame rate: frames spread evenly in time")
    elif n > 2:
        ts = np.arange(n) / (fps or 30.0)  # broken timestamps: fall back to the nominal rate
        notes.append("timestamps not increasing: nominal frame rate used")
    if posed is not None:
        if len(posed) != n:
            raise WorkerError(f"the poses file describes {len(posed)} frames but {src} has {n} frames", src)
        chosen = list(range(n))
    else:
        chosen = select(n, p, ts)
    want = set(chosen)
    cap = cv2.VideoCapture(src)
    frames, i = [], 0
    while i <= chosen[-1] and cap.grab():
        if i in want:
            ok, img = cap.retrieve()
            if not ok or img is None:
                raise WorkerError(f"{src}: frame {i} could not be decoded", src)
            t = posed[i][1] if posed is not None else None
            frames.append({"image": img, "source_index": i, "timestamp": float(ts[i]), "time": t})
            progress(len(frames), len(chosen), "decoding")
        i += 1
    cap.release()
    if len(frames) != len(chosen):
        raise WorkerError(f"{src}: decoding stopped at frame {i} of {n}: truncated or corrupt video", src)
    return frames
