"""A small synthetic dynamic scene with ground truth, for the priors' tests and benchmarks.

Textured planes (a back wall, a slanted floor) seen by a camera that translates sideways and pans, and a
textured box face (fronto-parallel rectangle) moving in front of them; optional defocus blur (per-pixel
mix of disc-blurred copies by circle of confusion). Written in the layout of ``d2rf synth`` so the
benches run on either:
  OUT/frames/000000.png, OUT/frames.json, OUT/transforms.json (nerfstudio, c2w OpenGL),
  OUT/poses_bounds.npy, OUT/gt/depth/000000.npy (z), OUT/gt/flow_fwd/000000.npy,
  OUT/gt/flow_bwd/000001.npy (H×W×2 px), OUT/gt/masks_left/000000.png (255 = moving).
So OUT serves as both the frames and the sfm artifact directory.
"""
import json
import os

import numpy as np

from .io import GL_TO_CV, cv2, save_npy, save_png, write_json


def _texture(rng, size=512):
    c = cv2()
    from skimage import data
    imgs = [data.astronaut(), data.coffee(), data.chelsea(), data.rocket()]
    img = imgs[int(rng.integers(len(imgs)))]
    img = c.resize(img, (size, size), interpolation=c.INTER_AREA).astype(np.float32)
    noise = sum(c.resize(rng.random((s, s), np.float32), (size, size), interpolation=c.INTER_CUBIC)
                for s in (8, 32, 128))
    img = img * (0.7 + 0.2 * noise[..., None])
    return np.clip(img, 0, 255).astype(np.float32)


def _sample(tex, u, v):
    """Bilinear sample of a tiling texture at texture coords u, v in texels."""
    c = cv2()
    s = tex.shape[0]
    return c.remap(tex, np.mod(u, s).astype(np.float32), np.mod(v, s).astype(np.float32),
                   c.INTER_LINEAR, borderMode=c.BORDER_WRAP)


def _disc(r):
    r = max(r, 0.5)
    k = int(np.ceil(r))
    yy, xx = np.mgrid[-k:k + 1, -k:k + 1]
    d = np.clip(r + 0.5 - np.sqrt(xx ** 2 + yy ** 2), 0, 1).astype(np.float32)
    return d / d.sum()


def make_scene(out, n=8, w=192, h=108, seed=0, blur=1.5, object_speed=(0.06, 0.02), cam_step=0.05,
               pan_deg=0.3):
    """Renders the scene; returns a dict of its settings."""
    c = cv2()
    rng = np.random.default_rng(seed)
    tex_wall, tex_floor, tex_obj = _texture(rng), _texture(rng), _texture(rng)
    f = 0.9 * w
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    Ki = np.linalg.inv(K)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    dirs_cam = np.stack([xs + 0.5 - 0.5, ys, np.ones_like(xs)], -1) @ Ki.T  # pixel centres at integers

    # planes in world (OpenCV axes: x right, y down, z forward): wall z = 8, floor y = 1.2 (below camera)
    wall_z, floor_y = 8.0, 1.2
    obj_z, obj_half = 3.5, np.array([0.45, 0.35])
    obj_c0 = np.array([-0.5, 0.05])

    def cam(k):
        ang = np.radians(pan_deg) * k
        R = np.array([[np.cos(ang), 0, np.sin(ang)], [0, 1, 0], [-np.sin(ang), 0, np.cos(ang)]])  # c2w rot
        C = np.array([cam_step * k, 0.0, 0.0])
        return R, C

    def obj_centre(k):
        return obj_c0 + np.array(object_speed) * k

    def trace(k):
        """World points, z-depth, object mask and colour for frame k."""
        R, C = cam(k)
        d = dirs_cam @ R.T  # world directions
        t_wall = (wall_z - C[2]) / d[..., 2]
        t_floor = np.where(d[..., 1] > 1e-9, (floor_y - C[1]) / np.maximum(d[..., 1], 1e-9), np.inf)
        t_obj = (obj_z - C[2]) / d[..., 2]
        p_obj = C + t_obj[..., None] * d
        oc = obj_centre(k)
        in_obj = (np.abs(p_obj[..., 0] - oc[0]) < obj_half[0]) & (np.abs(p_obj[..., 1] - oc[1]) < obj_half[1])
        t = np.minimum(t_wall, t_floor)
        t = np.where(in_obj & (t_obj < t), t_obj, t)
        which = np.where(in_obj & (t_obj <= t), 2, np.where(t_floor < t_wall, 1, 0))
        P = C + t[..., None] * d
        z = ((P - C) @ R)[..., 2]
        col = np.zeros((h, w, 3), np.float32)
        s = 160.0
        col_w = _sample(tex_wall, P[..., 0] * s / 2, P[..., 1] * s / 2)
        col_f = _sample(tex_floor, P[..., 0] * s / 2, P[..., 2] * s / 4)
        col_o = _sample(tex_obj, (P[..., 0] - oc[0]) * s * 1.5, (P[..., 1] - oc[1]) * s * 1.5)
        col = np.where((which == 0)[..., None], col_w, np.where((which == 1)[..., None], col_f, col_o))
        return P, z, which == 2, col

    def project(k, P):
        R, C = cam(k)
        Xc = (P - C) @ R
        x = Xc @ K.T
        return x[..., :2] / x[..., 2:3]

    os.makedirs(os.path.join(out, "frames"), exist_ok=True)
    traced = [trace(k) for k in range(n)]
    frames, tframes = [], []
    zs = []
    focus = np.linspace(3.0, 8.0, n)
    for k, (P, z, m, col) in enumerate(traced):
        img = col
        if blur > 0:
            # circle of confusion radius (px) ∝ |1/z − 1/focus|, capped
            coc = np.clip(blur * np.abs(1.0 / z - 1.0 / focus[k]) * 8.0, 0, 4.0)
            levels = [0.0, 1.0, 2.0, 3.0, 4.0]
            stack = [img if r == 0 else c.filter2D(img, -1, _disc(r), borderType=c.BORDER_REFLECT) for r in levels]
            idx = np.clip(coc, 0, 4 - 1e-6)
            lo = np.floor(idx).astype(int)
            fr = (idx - lo)[..., None]
            st = np.stack(stack)
            img = (1 - fr) * np.take_along_axis(st, lo[None, ..., None].repeat(3, -1), 0)[0] + \
                fr * np.take_along_axis(st, (lo + 1)[None, ..., None].repeat(3, -1), 0)[0]
        img8 = np.clip(img + rng.normal(0, 1.0, img.shape), 0, 255).astype(np.uint8)
        name = f"{k:06d}.png"
        save_png(os.path.join(out, "frames", name), img8)
        save_npy(os.path.join(out, "gt", "depth", f"{k:06d}.npy"), z.astype(np.float32))
        save_png(os.path.join(out, "gt", "masks_left", name), m.astype(np.uint8) * 255)
        zs.append(z)
        frames.append({"file": f"frames/{name}", "source_index": k, "timestamp": k / 30.0,
                       "time": k / max(n - 1, 1)})
        R, C = cam(k)
        c2w = np.eye(4)
        c2w[:3, :3], c2w[:3, 3] = R, C
        c2w_gl = c2w @ GL_TO_CV  # GL_TO_CV is its own inverse
        tframes.append({"file_path": f"images/{name}", "transform_matrix": c2w_gl.tolist(),
                        "time": k / max(n - 1, 1)})
    # GT flow: move each visible point with its surface, project into the neighbour
    for k in range(n):
        P, z, m, _ = traced[k]
        for dk, kind in ((1, "fwd"), (-1, "bwd")):
            j = k + dk
            if not 0 <= j < n:
                continue
            Q = P.copy()
            shift = obj_centre(j) - obj_centre(k)
            Q[..., 0] += np.where(m, shift[0], 0)
            Q[..., 1] += np.where(m, shift[1], 0)
            q = project(j, Q)
            flow = np.stack([q[..., 0] - xs, q[..., 1] - ys], -1).astype(np.float32)
            save_npy(os.path.join(out, "gt", f"flow_{kind}", f"{k:06d}.npy"), flow)
    write_json(os.path.join(out, "frames.json"), {"width": w, "height": h, "frames": frames})
    write_json(os.path.join(out, "transforms.json"), {
        "camera_model": "OPENCV", "fl_x": f, "fl_y": f, "cx": w / 2, "cy": h / 2, "w": w, "h": h,
        "frames": tframes})
    # LLFF poses_bounds (for completeness): [R | t | hwf] in LLFF axes, bounds 5/95 percentile depth
    pb = []
    for k in range(n):
        R, C = cam(k)
        c2w = np.eye(4)
        c2w[:3, :3], c2w[:3, 3] = R, C
        gl = c2w @ GL_TO_CV
        llff = np.concatenate([gl[:3, 1:2], gl[:3, 0:1], -gl[:3, 2:3], gl[:3, 3:4],
                               np.array([[h], [w], [f]])], 1)
        zz = zs[k].ravel()
        pb.append(np.concatenate([llff.ravel(), np.percentile(zz, [5, 95])]))
    np.save(os.path.join(out, "poses_bounds.npy"), np.array(pb))
    info = {"n": n, "w": w, "h": h, "seed": seed, "blur": blur}
    with open(os.path.join(out, "scene.json"), "w") as fh:
        json.dump(info, fh)
    return info
