"""The sfm worker's inputs: the frames artifact, the frames prepared for SIFT, the moving masks."""
import json
import os

import numpy as np

from .protocol import WorkerError, progress


def _read_frames(frames_dir):
    """The frames artifact: frames.json when present, else the sorted PNG/JPG files of frames/.
    Returns the frames and the lens frames.json states (its ``lens``, the images' EXIF:
    ``(focal_35mm, source)``), or None."""
    meta_path = os.path.join(frames_dir, "frames.json")
    lens = None
    if os.path.exists(meta_path):
        try:
            with open(meta_path) as fh:
                meta = json.load(fh)
            frames = [{"file": f["file"], "time": float(f.get("time", 0.0))} for f in meta["frames"]]
            if meta.get("lens"):
                lens = (float(meta["lens"]["focal_35mm"]), meta["lens"]["source"])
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
    return frames, lens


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
