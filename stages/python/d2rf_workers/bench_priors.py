"""bench_priors worker: measures the depth, flow and masks stages (time and error side by side).

Request params:
  what     "flow" | "depth" | "masks" | "make_scene"
  scenes   synthetic scene dirs in the ``d2rf synth`` layout (frames/, frames.json, transforms.json,
           gt/...); when empty, scenes are generated with common.synth into out_dir/scenes
  sizes    [[w, h], …] of generated scenes (default [[192,108],[480,270]])
  frames   frames per generated scene (default 8)
  methods  flow configs to compare (default: see FLOW_CONFIGS)
  video    a real clip with a moving subject for the masks bench (e.g. vtest.avi); optional
  motorcycle   also measure on Middlebury Motorcycle (default true); each config is timed there
           alternately with DIS medium (``reps`` times each, default 5, fastest kept): time_vs_dis_medium
  reps     timing repetitions on Motorcycle
  flow, depth, masks   stage params for the runs (merged over the workers' defaults)
Real data: Middlebury Motorcycle from scikit-image (rectified: GT flow u = −d, v = 0; inf = missing).
Returns {"rows": [...], "table": "markdown"}; writes out_dir/bench_<what>.json (+ PNGs for masks).

The benches are in bench_priors_stages (flow, depth, masks) and bench_priors_suite (the suite and
the poses baseline); what they share is in bench_priors_base.
"""
import os

from .protocol import WorkerError
from .common.io import cv2, write_json
from .bench_priors_base import DIS
from .bench_priors_stages import bench_depth, bench_flow, bench_masks
from .bench_priors_suite import bench_suite, pycolmap_defaults


def table(rows):
    if not rows:
        return ""
    keys = [k for k in rows[0] if k != "montage"]
    fmt = lambda v: "—" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))  # noqa: E731
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(fmt(r.get(k)) for k in keys) + " |" for r in rows]
    return "\n".join(lines)


def run(request):
    p = request["params"]
    out = request["out_dir"]
    os.makedirs(out, exist_ok=True)
    what = p.get("what")
    cv2().setNumThreads(0)
    if what == "make_scene":
        from .common.synth import make_scene
        return make_scene(out, n=int(p.get("frames", 8)), w=int(p.get("w", 192)), h=int(p.get("h", 108)),
                          seed=int(p.get("seed", 0)), blur=float(p.get("blur", 1.5)),
                          cam_step=float(p.get("cam_step", 0.05)))
    DIS.update(p["dis_defaults"])
    fn = {"flow": bench_flow, "depth": bench_depth, "masks": bench_masks, "suite": bench_suite,
          "poses_baseline": pycolmap_defaults}.get(what)
    if fn is None:
        raise WorkerError(f"bench: 'what' must be flow, depth, masks, suite or make_scene, got {what!r}")
    rows = fn(p, out)
    if what in ("suite", "poses_baseline"):
        res = {"what": what, "rows": rows}
        write_json(os.path.join(out, "bench_suite.json"), res)
        return res
    res = {"what": what, "rows": rows, "table": table(rows)}
    write_json(os.path.join(out, f"bench_{what}.json"), res)
    with open(os.path.join(out, f"bench_{what}.md"), "w") as f:
        f.write(res["table"] + "\n")
    return res
