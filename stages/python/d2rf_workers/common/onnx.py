"""A user's ONNX model through onnxruntime: loading, I/O checks, pre- and post-processing.

Contract (checked on load; a model that doesn't fit gets an error naming what was expected):

Image inputs are float32 (or float16 / uint8) tensors of rank 4, NCHW (channel dim = 3, or 6 for a
flow model taking both images stacked) or NHWC (detected from the shape; ``layout`` overrides). Fixed
spatial dims in the model are used as the input size; dynamic ones follow ``input_size`` (long side) and
``multiple_of``. A dynamic or 1-sized batch dim is fine.

Pre-processing of each RGB uint8 image: resize (bilinear, INTER_AREA when shrinking), optional
RGB→BGR, ``x = (pixel·scale − mean) / std`` per channel. The settings come from, in order: the stage's
params (``onnx.*``), the model's metadata (``custom_metadata_map`` keys ``d2rf.input_size``,
``d2rf.multiple_of``, ``d2rf.mean``, ``d2rf.std``, ``d2rf.scale``, ``d2rf.color``, ``d2rf.layout``,
``d2rf.output`` — unprefixed keys are read too), then per-kind defaults:

- depth (MiDaS / DPT): long side 384, multiple of 32, ImageNet mean/std, scale 1/255, RGB; output =
  relative inverse depth. Depth-Anything exports: ``input_size=518, multiple_of=14``. A model that
  outputs depth instead of disparity: ``output=depth`` (inverted after resizing).
- flow (RAFT exports, which normalise inside): long side 768 (as NSFF), multiple of 8, mean 0, std 1,
  scale 1 (pixels in 0..255), RGB.

Outputs: depth = rank 2 (H,W), 3 (N,H,W) or 4 (N,1,H,W)/(N,H,W,1); flow = rank 4 with 2 channels,
(N,2,H,W) or (N,H,W,2), in pixels of the model's input resolution (rescaled to the frames' size here).
With several outputs, ``output_name`` picks one; else the last one that fits (RAFT exports often
return the low-res and the upsampled flow; the upsampled one comes last).
"""
import os

import numpy as np

from ..protocol import WorkerError, log
from .io import cv2

IMAGENET_MEAN = [0.485, 0.456, 0.406]
IMAGENET_STD = [0.229, 0.224, 0.225]

DEFAULTS = {
    "depth": {"input_size": 384, "multiple_of": 32, "mean": IMAGENET_MEAN, "std": IMAGENET_STD,
              "scale": 1.0 / 255.0, "color": "rgb", "output": "disparity"},
    "seg": {"input_size": 520, "multiple_of": 8, "mean": IMAGENET_MEAN, "std": IMAGENET_STD,
            "scale": 1.0 / 255.0, "color": "rgb", "output": "classes"},
    "flow": {"input_size": 768, "multiple_of": 8, "mean": [0.0, 0.0, 0.0], "std": [1.0, 1.0, 1.0],
             "scale": 1.0, "color": "rgb", "output": "flow"},
}
KEYS = ["input_size", "multiple_of", "mean", "std", "scale", "color", "layout", "output"]

_ORT_TYPES = {"tensor(float)": np.float32, "tensor(float16)": np.float16, "tensor(uint8)": np.uint8,
              "tensor(double)": np.float64}


def _parse_meta(key, raw):
    raw = str(raw).strip()
    if key in ("mean", "std"):
        vals = [float(x) for x in raw.replace("[", "").replace("]", "").replace(",", " ").split()]
        if len(vals) == 1:
            vals = vals * 3
        if len(vals) != 3:
            raise ValueError("need 1 or 3 numbers")
        return vals
    if key in ("input_size", "multiple_of"):
        return int(float(raw))
    if key == "scale":
        return float(eval_fraction(raw))
    return raw.lower()


def eval_fraction(s):
    if "/" in s:
        a, b = s.split("/", 1)
        return float(a) / float(b)
    return float(s)


def _dim(d):
    return d if isinstance(d, int) and d > 0 else None


class OnnxModel:
    """A loaded, checked model of ``kind`` "depth" (1 image → disparity) or "flow" (2 images → flow)."""

    def __init__(self, path, kind, stage, params, providers=None, threads=0):
        self.path, self.kind, self.stage = str(path), kind, stage
        self.fail = lambda msg: WorkerError(f"{stage}: model {self.path}: {msg}", self.path)
        if not os.path.exists(self.path):
            raise WorkerError(f"{stage}: model file {self.path} does not exist", self.path)
        if not os.path.isfile(self.path) or not os.access(self.path, os.R_OK):
            raise WorkerError(f"{stage}: model file {self.path} is not a readable file", self.path)
        with open(self.path, "rb") as f:
            head = f.read(64)
        if not head:
            raise self.fail("the file is empty (not an ONNX model)")
        import onnxruntime as ort
        avail = ort.get_available_providers()
        want = list(providers or ["CPUExecutionProvider"])
        use = [p for p in want if p in avail]
        if len(use) < len(want):
            log(f"{stage}: onnxruntime providers {[p for p in want if p not in avail]} are not available "
                f"here (available: {avail})")
        if not use:
            raise WorkerError(f"{stage}: none of the requested onnxruntime providers {want} is available "
                              f"(available: {avail})")
        so = ort.SessionOptions()
        if threads and int(threads) > 0:
            so.intra_op_num_threads = int(threads)
        so.log_severity_level = 3
        try:
            self.sess = ort.InferenceSession(self.path, sess_options=so, providers=use)
        except Exception as e:  # onnxruntime raises its own exception types for invalid models
            msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise self.fail(f"onnxruntime cannot load it (not a valid ONNX model?): {msg}")
        self.providers = self.sess.get_providers()
        meta = {}
        try:
            meta = dict(self.sess.get_modelmeta().custom_metadata_map or {})
        except Exception:  # metadata is optional
            meta = {}
        self.meta = meta
        self._resolve_settings(params)
        self._check_io(params.get("output_name"))
        if kind == "seg":  # which classes count as movable; the threshold of a 1-channel output
            self.seg_classes = [int(x) for x in params["classes"]]
            self.seg_threshold = float(params["threshold"])

    # ---------------------------------------------------------------- settings

    def _resolve_settings(self, params):
        cfg, source = dict(DEFAULTS[self.kind]), {k: "default" for k in DEFAULTS[self.kind]}
        cfg["layout"] = None
        for key in KEYS:
            for mk in (f"d2rf.{key}", key):
                if mk in self.meta:
                    try:
                        cfg[key] = _parse_meta(key, self.meta[mk])
                        source[key] = f"metadata {mk}"
                    except ValueError as e:
                        raise self.fail(f"metadata {mk}={self.meta[mk]!r} is invalid: {e}")
                    break
            if params.get(key) is not None:
                cfg[key] = params[key]
                source[key] = "params"
        for key in ("mean", "std"):
            v = cfg[key]
            if isinstance(v, (int, float)):
                v = [float(v)] * 3
            if not isinstance(v, (list, tuple)) or len(v) != 3:
                raise WorkerError(f"{self.stage}: onnx.{key} must be 3 numbers, got {v!r}")
            cfg[key] = [float(x) for x in v]
        if any(s == 0 for s in cfg["std"]):
            raise WorkerError(f"{self.stage}: onnx.std must not contain 0")
        if cfg["color"] not in ("rgb", "bgr"):
            raise WorkerError(f"{self.stage}: onnx.color must be rgb or bgr, got {cfg['color']!r}")
        if cfg["layout"] not in (None, "nchw", "nhwc"):
            raise WorkerError(f"{self.stage}: onnx.layout must be nchw or nhwc, got {cfg['layout']!r}")
        ok_out = {"depth": ("disparity", "depth"), "flow": ("flow",), "seg": ("classes",)}[self.kind]
        if cfg["output"] not in ok_out:
            raise WorkerError(f"{self.stage}: onnx.output must be one of {list(ok_out)}, got {cfg['output']!r}")
        if int(cfg["input_size"]) < 8 or int(cfg["multiple_of"]) < 1:
            raise WorkerError(f"{self.stage}: onnx.input_size must be ≥ 8 and onnx.multiple_of ≥ 1")
        self.cfg, self.cfg_source = cfg, source

    def describe(self):
        return {"path": self.path, "providers": self.providers, "layout": self.layout,
                "inputs": [f"{i.name}{list(i.shape)}:{i.type}" for i in self.sess.get_inputs()],
                "output": self.out_name,
                "settings": {k: self.cfg[k] for k in KEYS if k != "layout"},
                "settings_from": self.cfg_source}

    # ---------------------------------------------------------------- I/O checks

    def _check_io(self, output_name):
        ins = self.sess.get_inputs()
        want_in = ("one image input, rank 4, NCHW (N,3,H,W) or NHWC (N,H,W,3)" if self.kind != "flow"
                   else "two image inputs, each rank 4 NCHW (N,3,H,W) or NHWC (N,H,W,3), "
                        "or one input with both images stacked (N,6,H,W)")
        got_in = ", ".join(f"{i.name} {list(i.shape)} {i.type}" for i in ins) or "none"
        bad = lambda why: self.fail(f"{why}; expected {want_in}; the model has: {got_in}")  # noqa: E731
        n_img = 2 if self.kind == "flow" else 1
        if len(ins) not in ((1, 2) if self.kind == "flow" else (1,)):
            raise bad(f"wrong number of inputs ({len(ins)})")
        ch_want = 3 if len(ins) == n_img else 6
        layout = None
        for i in ins:
            if len(i.shape) != 4:
                raise bad(f"input '{i.name}' has rank {len(i.shape)}")
            if i.type not in _ORT_TYPES:
                raise bad(f"input '{i.name}' has element type {i.type}")
            c1, c3 = _dim(i.shape[1]), _dim(i.shape[3])
            if self.cfg["layout"]:
                lay = self.cfg["layout"]
            elif c1 == ch_want:
                lay = "nchw"
            elif c3 == ch_want:
                lay = "nhwc"
            elif c1 is None and c3 is None:
                lay = "nchw"
            else:
                raise bad(f"input '{i.name}' has no dimension of size {ch_want} for the colour channels")
            cdim = 1 if lay == "nchw" else 3
            if _dim(i.shape[cdim]) not in (None, ch_want):
                raise bad(f"input '{i.name}' has {i.shape[cdim]} channels in {lay.upper()} layout")
            if layout and lay != layout:
                raise bad("the inputs use different layouts")
            layout = lay
        self.layout, self.in_names = layout, [i.name for i in ins]
        self.in_dtype = _ORT_TYPES[ins[0].type]
        self.stacked = len(ins) != n_img
        shp = ins[0].shape
        hw = (shp[2], shp[3]) if layout == "nchw" else (shp[1], shp[2])
        self.fixed_hw = (_dim(hw[0]), _dim(hw[1]))
        self.fixed_batch = _dim(shp[0])

        outs = self.sess.get_outputs()
        want_out = {"depth": "a disparity map (H,W), (N,H,W), (N,1,H,W) or (N,H,W,1)",
                    "flow": "a flow field (N,2,H,W) or (N,H,W,2)",
                    "seg": "class scores (N,C,H,W), labels (N,H,W) or a probability (N,1,H,W)"}[self.kind]
        got_out = ", ".join(f"{o.name} {list(o.shape)}" for o in outs)

        def fits(o):
            s = o.shape
            if self.kind == "seg":
                return len(s) in (3, 4)
            if self.kind == "depth":
                if len(s) in (2, 3):
                    return True
                return len(s) == 4 and (_dim(s[1]) in (None, 1) or _dim(s[3]) == 1)
            return len(s) == 4 and (_dim(s[1]) in (None, 2) or _dim(s[3]) == 2)

        if output_name:
            cand = [o for o in outs if o.name == output_name]
            if not cand:
                raise self.fail(f"has no output named '{output_name}' (outputs: {got_out})")
            if not fits(cand[0]):
                raise self.fail(f"output '{output_name}' has shape {list(cand[0].shape)}; expected {want_out}")
        else:
            cand = [o for o in outs if fits(o)]
            if not cand:
                raise self.fail(f"no output fits; expected {want_out}; the model has: {got_out}")
        self.out_name = cand[-1].name
        self.out_shape = cand[-1].shape

    # ---------------------------------------------------------------- pre / post

    def input_size(self, w, h):
        """(w, h) the model sees for a frame of size (w, h)."""
        fh, fw = self.fixed_hw
        if fh and fw:
            return fw, fh
        m = int(self.cfg["multiple_of"])
        s = float(self.cfg["input_size"]) / max(w, h)
        tw = max(m, int(round(w * s / m)) * m)
        th = max(m, int(round(h * s / m)) * m)
        if fw:
            tw = fw
        if fh:
            th = fh
        return tw, th

    def preprocess(self, rgb, size):
        c = cv2()
        tw, th = size
        h, w = rgb.shape[:2]
        interp = c.INTER_AREA if tw < w and th < h else c.INTER_LINEAR
        img = c.resize(rgb, (tw, th), interpolation=interp) if (tw, th) != (w, h) else rgb
        if self.cfg["color"] == "bgr":
            img = img[..., ::-1]
        if self.in_dtype == np.uint8:
            x = img.astype(np.uint8)
        else:
            x = img.astype(np.float32) * float(self.cfg["scale"])
            x = (x - np.asarray(self.cfg["mean"], np.float32)) / np.asarray(self.cfg["std"], np.float32)
            x = x.astype(self.in_dtype)
        if self.layout == "nchw":
            x = np.transpose(x, (2, 0, 1))
        return np.ascontiguousarray(x)

    def _run(self, feeds, what):
        try:
            outs = self.sess.run([self.out_name], feeds)
        except Exception as e:  # onnxruntime's errors carry the shape mismatch in the text
            msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise self.fail(f"inference failed on {what}: {msg}")
        return np.asarray(outs[0])

    def _check_out(self, y, what):
        if not np.isfinite(y).all():
            bad = int((~np.isfinite(y)).sum())
            raise self.fail(f"output '{self.out_name}' has {bad} NaN/Inf values of {y.size} on {what}; "
                            "nothing was written")

    def batch_ok(self):
        return self.fixed_batch in (None,)

    def depth(self, rgbs, what):
        """Disparity maps (float32, frame size) of a list of RGB frames (one batch)."""
        c = cv2()
        h, w = rgbs[0].shape[:2]
        size = self.input_size(w, h)
        x = np.stack([self.preprocess(r, size) for r in rgbs])
        y = self._run({self.in_names[0]: x}, what).astype(np.float32)
        n = len(rgbs)
        if y.ndim == 2 and n == 1:
            y = y[None]
        elif y.ndim == 4:
            y = y[:, 0] if y.shape[1] == 1 else (y[..., 0] if y.shape[3] == 1 else None)
        if y is None or y.ndim != 3 or y.shape[0] != n:
            raise self.fail(f"output '{self.out_name}' has shape {list(np.shape(y))} for a batch of {n}; "
                            "expected (N,H,W), (N,1,H,W) or (N,H,W,1)")
        self._check_out(y, what)
        out = []
        for d in y:
            d = c.resize(d, (w, h), interpolation=c.INTER_LINEAR) if d.shape != (h, w) else d
            if self.cfg["output"] == "depth":
                if (d <= 0).mean() > 0.5:
                    raise self.fail(f"output '{self.out_name}' is declared depth but is mostly ≤ 0 on {what}")
                d = 1.0 / np.maximum(d, 1e-6)
            out.append(d.astype(np.float32))
        return out

    def flow(self, rgb_a, rgb_b, what):
        """Flow a→b (H×W×2 float32 pixels at frame size)."""
        from .io import resize_flow
        h, w = rgb_a.shape[:2]
        size = self.input_size(w, h)
        a, b = self.preprocess(rgb_a, size), self.preprocess(rgb_b, size)
        if self.stacked:
            ax = 0 if self.layout == "nchw" else 2
            feeds = {self.in_names[0]: np.concatenate([a, b], axis=ax)[None]}
        else:
            feeds = {self.in_names[0]: a[None], self.in_names[1]: b[None]}
        y = self._run(feeds, what).astype(np.float32)
        if y.ndim != 4 or y.shape[0] != 1 or (y.shape[1] != 2 and y.shape[3] != 2):
            raise self.fail(f"output '{self.out_name}' has shape {list(y.shape)}; expected (1,2,H,W) or (1,H,W,2)")
        f = np.transpose(y[0], (1, 2, 0)) if y.shape[1] == 2 else y[0]
        self._check_out(f, what)
        # values are pixels of the output grid (RAFT's 1/8 flow_low is in 1/8-res pixels too);
        # resize_flow rescales them to the frames' size.
        return resize_flow(np.ascontiguousarray(f), w, h)

    def segment(self, rgb, what):
        """Boolean mask (frame size) of the movable classes (params seg.classes / seg.threshold)."""
        c = cv2()
        h, w = rgb.shape[:2]
        size = self.input_size(w, h)
        y = self._run({self.in_names[0]: self.preprocess(rgb, size)[None]}, what).astype(np.float32)
        self._check_out(y, what)
        classes = self.seg_classes
        if y.ndim == 4 and y.shape[1] == 1:
            pr = y[0, 0]
            if pr.min() < 0 or pr.max() > 1:
                pr = 1 / (1 + np.exp(-pr))
            m = pr > self.seg_threshold
        elif y.ndim == 4:
            m = np.isin(np.argmax(y[0], axis=0), classes)
        elif y.ndim == 3:
            m = np.isin(np.rint(y[0]).astype(int), classes)
        else:
            raise self.fail(f"output '{self.out_name}' has shape {list(y.shape)}; expected {'(N,C,H,W)'}")
        m = c.resize(m.astype(np.uint8), (w, h), interpolation=c.INTER_NEAREST) > 0
        return m
