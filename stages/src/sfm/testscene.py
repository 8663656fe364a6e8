"""A quick synthetic test scene for the pose stages: textured planes seen by a moving camera.

Not the project's `d2rf synth` (that one renders real defocus with ground-truth depth and flow); this
one only needs exact cameras, so each plane is an exact homography of a texture. It writes the same
layout as `d2rf synth`: ``OUT/frames/000000.png…``, ``OUT/frames.json`` and ``OUT/transforms.json``
(ground-truth cameras, nerfstudio convention: camera-to-world, OpenGL axes).

    python -c "from d2rf_workers.sfm_testscene import make; make('/tmp/scene', 24, 192, 108)"

Kinds: ``"parallax"`` (sideways motion, the normal case), ``"rotation"`` (camera turns in place),
``"static"`` (camera does not move). ``moving=True`` adds an object that moves across the scene and
writes its masks (``OUT/masks/000000.png``, 255 = moving) and ``OUT/masks_summary.json``.
"""
import json
import math
import os

import cv2
import numpy as np


def _textures(rng):
    import skimage.data as data

    texs = []
    for name in ("astronaut", "coffee", "chelsea", "rocket", "brick", "grass", "gravel", "camera"):
        im = getattr(data, name)()
        if im.ndim == 2:
            im = np.stack([im] * 3, -1)
        texs.append(np.ascontiguousarray(im[:, :, ::-1]))  # BGR for OpenCV
    return texs


def _rot_y(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], float)


def _rot_x(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], float)


def make(out, n=24, width=192, height=108, kind="parallax", blur=1.5, moving=False, seed=0,
         focal_factor=0.9, path_length=1.2, supersample=2):
    """Writes the scene to `out`; returns the ground-truth camera dict (transforms.json content)."""
    rng = np.random.default_rng(seed)
    texs = _textures(rng)
    os.makedirs(os.path.join(out, "frames"), exist_ok=True)
    if moving:
        os.makedirs(os.path.join(out, "masks"), exist_ok=True)
    ss = supersample
    W, H = width * ss, height * ss
    f = focal_factor * width
    K = np.array([[f * ss, 0, W / 2], [0, f * ss, H / 2], [0, 0, 1]])
    # Planes in the OpenCV world frame (x right, y down, z forward): origin, u, v, size, texture.
    planes = []

    def plane(center, u_dir, v_dir, size_u, size_v, tex):
        t = texs[tex % len(texs)]
        th, tw = t.shape[:2]
        u = np.asarray(u_dir, float) * size_u / tw
        v = np.asarray(v_dir, float) * size_v / th
        origin = np.asarray(center, float) - u * tw / 2 - v * th / 2
        planes.append((origin, u, v, t))

    plane([0, 0, 12], [1, 0, 0], [0, 1, 0], 26, 16, 0)      # back wall
    plane([0, 2.0, 6.5], [1, 0, 0], [0, 0, 1], 26, 11, 5)   # floor
    plane([-2.2, 0.2, 7], [1, 0, 0.3], [0, 1, 0], 3.0, 3.0, 1)
    plane([2.4, -0.4, 8], [1, 0, -0.4], [0, 1, 0], 3.5, 3.5, 2)
    plane([0.3, 0.8, 4.5], [1, 0, 0.2], [0, 1, 0], 1.6, 1.2, 3)
    plane([-0.9, -0.9, 5.5], [1, 0, 0], [0, 1, 0.2], 1.5, 1.5, 4)

    frames, gt_frames = [], []
    moving_px = 0
    for i in range(n):
        s = i / max(n - 1, 1)
        if kind == "parallax":
            c = np.array([path_length * (s - 0.5), 0.08 * math.sin(2 * math.pi * s), 0.15 * s])
            R_wc = _rot_y(0.06 * (s - 0.5)) @ _rot_x(0.03 * math.sin(math.pi * s))
        elif kind == "rotation":
            c = np.zeros(3)
            R_wc = _rot_y(0.35 * (s - 0.5)) @ _rot_x(0.05 * math.sin(math.pi * s))
        elif kind == "static":
            c = np.zeros(3)
            R_wc = np.eye(3)
        else:
            raise ValueError(kind)
        R = R_wc.T  # world-to-camera rotation
        t = -R @ c
        img = np.zeros((H, W, 3), np.float32)
        for origin, u, v, tex in planes:
            Hm = K @ np.stack([R @ u, R @ v, R @ origin + t], 1)
            warped = cv2.warpPerspective(tex.astype(np.float32), Hm, (W, H), flags=cv2.INTER_LINEAR,
                                         borderMode=cv2.BORDER_CONSTANT)
            m = cv2.warpPerspective(np.ones(tex.shape[:2], np.float32), Hm, (W, H),
                                    flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)[..., None]
            img = img * (1 - m) + warped * m
        if moving:
            # A textured disc that slides across the image, independent of the camera.
            cx = W * (0.2 + 0.6 * s)
            cy = H * (0.55 + 0.1 * math.sin(4 * s))
            r = 0.14 * H
            yy, xx = np.mgrid[0:H, 0:W]
            mask = ((xx - cx) ** 2 + (yy - cy) ** 2) < r * r
            tex = cv2.resize(texs[6], (W, H)).astype(np.float32)
            shift = np.float32([[1, 0, 40 * s * ss], [0, 1, 0]])
            tex = cv2.warpAffine(tex, shift, (W, H), borderMode=cv2.BORDER_REFLECT)
            img[mask] = tex[mask] * 0.8 + 40
            m_small = cv2.resize(mask.astype(np.uint8) * 255, (width, height),
                                 interpolation=cv2.INTER_NEAREST)
            cv2.imwrite(os.path.join(out, "masks", f"{i:06d}.png"), m_small)
            moving_px += int((m_small > 127).sum())
        img = cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
        if blur > 0:
            img = cv2.GaussianBlur(img, (0, 0), blur)
        cv2.imwrite(os.path.join(out, "frames", f"{i:06d}.png"),
                    np.clip(img + 0.5, 0, 255).astype(np.uint8))
        c2w = np.eye(4)
        c2w[:3, :3] = R_wc @ np.diag([1.0, -1.0, -1.0])  # OpenCV camera axes -> OpenGL
        c2w[:3, 3] = c
        time = s
        frames.append({"file": f"frames/{i:06d}.png", "source_index": i, "timestamp": i / 30.0,
                       "time": time})
        gt_frames.append({"file_path": f"frames/{i:06d}.png", "transform_matrix": c2w.tolist(),
                          "time": time})
    with open(os.path.join(out, "frames.json"), "w") as fh:
        json.dump({"width": width, "height": height, "frames": frames}, fh, indent=1)
    gt = {"camera_model": "PINHOLE", "fl_x": f, "fl_y": f, "cx": width / 2, "cy": height / 2,
          "w": width, "h": height, "frames": gt_frames}
    with open(os.path.join(out, "transforms.json"), "w") as fh:
        json.dump(gt, fh, indent=1)
    if moving:
        with open(os.path.join(out, "masks_summary.json"), "w") as fh:
            json.dump({"moving_fraction": moving_px / float(n * width * height)}, fh)
    return gt


if __name__ == "__main__":
    import sys

    make(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]),
         sys.argv[5] if len(sys.argv) > 5 else "parallax")
