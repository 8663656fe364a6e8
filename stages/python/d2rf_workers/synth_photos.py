"""synth_photos worker: writes scikit-image's bundled sample images as RGB PNGs for synth textures.

Request params: names (skimage.data function names), max_side (longest side in px). Each image is
written to out_dir/<name>-<max_side>.png (grey images as three equal channels, alpha dropped),
through a temporary name and a rename, so a half-written file is never read.
"""
import os

import numpy as np

from .protocol import WorkerError
from .common.io import cv2


def run(request):
    from skimage import data
    p = request["params"]
    out = request["out_dir"]
    side = int(p["max_side"])
    written = []
    for name in p["names"]:
        fn = getattr(data, name, None)
        if fn is None:
            raise WorkerError(f"synth photos: scikit-image has no sample image {name!r}")
        img = np.asarray(fn())
        if img.ndim == 2:
            img = np.stack([img] * 3, -1)
        img = img[..., :3]
        if img.dtype != np.uint8:
            img = (np.clip(img.astype(np.float64) / max(img.max(), 1e-9), 0, 1) * 255).astype(np.uint8)
        h, w = img.shape[:2]
        s = side / max(h, w)
        if s < 1:
            img = cv2().resize(img, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2().INTER_AREA)
        path = os.path.join(out, f"{name}-{side}.png")
        tmp = path + f".tmp{os.getpid()}"
        if not cv2().imwrite(tmp + ".png", np.ascontiguousarray(img[..., ::-1])):
            raise WorkerError(f"synth photos: cannot write {tmp}.png", tmp + ".png")
        os.replace(tmp + ".png", path)
        written.append(path)
    return {"written": written}
