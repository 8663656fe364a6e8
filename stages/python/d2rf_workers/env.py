"""Reports the environment: Python and package versions (used by `d2rf doctor` and D2RF_PYTHON checks)."""
import importlib
import platform

PACKAGES = {
    "numpy": "numpy",
    "cv2": "opencv-contrib-python-headless",
    "pycolmap": "pycolmap",
    "onnxruntime": "onnxruntime",
    "onnx": "onnx",
    "skimage": "scikit-image",
    "imageio_ffmpeg": "imageio-ffmpeg",
}


def run(request):
    versions, missing = {}, {}
    for module, dist in PACKAGES.items():
        try:
            m = importlib.import_module(module)
            versions[dist] = getattr(m, "__version__", "unknown")
        except Exception as e:  # report, never crash: doctor shows what is missing
            missing[dist] = f"{type(e).__name__}: {e}"
    ffmpeg = None
    if "imageio-ffmpeg" in versions:
        import imageio_ffmpeg
        ffmpeg = imageio_ffmpeg.get_ffmpeg_exe()
    return {"python": platform.python_version(), "versions": versions, "missing": missing,
            "ffmpeg": ffmpeg}
