"""The files of the artifacts that one worker writes and others read, named in one place; the Rust
consumers' readers are flow::FlowArtifact, depth::DepthArtifact and masks::MasksArtifact. ``stem`` is
a frame's name without its extension (``000012``); ``direction`` is ``fwd`` (frame i → i+1) or
``bwd`` (i → i−1)."""
import os


def flow_file(artifact, stem, direction):
    """H×W×2 float32 flow in pixels."""
    return os.path.join(artifact, "flow", f"{stem}_{direction}.npy")


def flow_mask_file(artifact, stem, direction):
    """255 = forward-backward consistent."""
    return os.path.join(artifact, "flow", f"{stem}_{direction}_mask.png")


def depth_file(artifact, stem):
    """H×W float32 disparity."""
    return os.path.join(artifact, "depth", f"{stem}.npy")


def confidence_file(artifact, stem):
    """H×W float32 confidence of the disparity, 0..1."""
    return os.path.join(artifact, "confidence", f"{stem}.npy")


def mask_file(artifact, stem):
    """255 = moving."""
    return os.path.join(artifact, "masks", f"{stem}.png")
