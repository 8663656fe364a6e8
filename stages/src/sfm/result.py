"""The sfm worker's result from a reconstruction: the shared camera, camera-to-world poses (OpenGL
axes), per-frame depth bounds, and points.ply."""
import os

import numpy as np

from .protocol import WorkerError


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


# Per-frame bounds come from the points seen in at least this many images when the frame has
# MIN_BOUND_POINTS of them: a point seen in two images only is one match, and wrong matches on
# repetitive or noisy textures triangulate anywhere in front of the cameras, dragging the near
# bound towards them.
MIN_BOUND_TRACK = 3
MIN_BOUND_POINTS = 20


def _bounds(rec, image, all_depths):
    """The 5th and 95th percentiles of the depths of the points the frame sees (as NSFF's
    save_poses_nerf.py), from its points with long tracks where it has enough of them."""
    P = image.cam_from_world().matrix()
    ids = [p.point3D_id for p in image.points2D if p.has_point3D()]
    if len(ids) >= 1:
        X = np.array([rec.points3D[i].xyz for i in ids])
        tracks = np.array([rec.points3D[i].track.length() for i in ids])
        z = X @ P[2, :3] + P[2, 3]
        if (tracks >= MIN_BOUND_TRACK).sum() >= MIN_BOUND_POINTS:
            z = z[tracks >= MIN_BOUND_TRACK]
    else:
        z = np.array(all_depths)
    z = z[z > 0]
    if len(z) == 0:
        return None
    return [float(np.percentile(z, 5)), float(np.percentile(z, 95))]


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
