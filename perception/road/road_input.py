"""The learned road segmenter's input planes: one definition for training, export parity
and the runtime (``perception.road.learned``), its parameters recorded in the ONNX metadata
(``road_preprocess_meta``) and checked on load.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..preprocess import make_input, resize_to_input

# Input planes (frame resolution, then resized to the input size with INTER_AREA):
# - "height": preprocess's depth channel, height above the fitted ground / HEIGHT_SCALE_M
#   (clipped): steps, banks, ditches, the car; the same numbers the detector sees.
# - "tilt": sin of the local surface normal's angle to the optical axis, in [0, 1]. The
#   height map alone cannot tell a slope in metres per metre (its pixels have no metric
#   size without the altitude); with K and the depth this plane can: a level road is
#   ~0 (grade <= 10 %, drone attitude <= 5 deg), a mountainside 0.3-0.5, a bank's face
#   and tree crowns near 1. Depth is box-filtered (normalised over valid pixels, noise /
#   TILT_SMOOTH_PX) before central differences TILT_STEP_PX apart; pixels with too little
#   valid depth around get 1 (steep: no road evidence).
# - "rgb": the colour frame's three channels / 255 (three planes, in R, G, B order), for
#   the summer look: a gravel track level with the grass beside it differs only in colour.
ROAD_INPUTS = ("height", "tilt", "rgb")
PLANES = {"height": 1, "tilt": 1, "rgb": 3}  # network channels per input
ROAD_PREPROCESS_VERSION = 1
TILT_SMOOTH_PX = 7  # [frame px] box filter of the depth before differencing
TILT_STEP_PX = 3  # [frame px] half the central-difference baseline
TILT_MIN_VALID = 0.5  # share of valid depth in the box below which tilt = 1
ROAD_PREPROCESS_META: dict = {
    "version": ROAD_PREPROCESS_VERSION,
    "height": "preprocess.make_input(None, depth, 'depth', input_size)[0] (see 'preprocess')",
    "tilt": "sin(angle of the surface normal to the optical axis) in [0, 1], K from segment()",
    "tilt_smooth_px": TILT_SMOOTH_PX,
    "tilt_step_px": TILT_STEP_PX,
    "tilt_min_valid": TILT_MIN_VALID,
    "tilt_invalid": 1.0,
    "resize": "cv2.INTER_AREA, frame -> input_size (each plane at frame resolution first)",
}
RGB_PREPROCESS = "RGB uint8 (H, W, 3) / 255 as float32, R, G, B planes, resized like the others"


def road_preprocess_meta(inputs) -> dict:
    """The preprocessing record of a model taking ``inputs`` (ONNX metadata)."""
    meta = dict(ROAD_PREPROCESS_META)
    if "rgb" in inputs:
        meta["rgb"] = RGB_PREPROCESS
    return meta


def input_channels(inputs) -> int:
    """Network channels of the planes ``inputs``."""
    return sum(PLANES[name] for name in inputs)


def frame_channels(inputs) -> str:
    """What a frame must provide for ``inputs``: "depth" or "rgbd"."""
    return "rgbd" if "rgb" in inputs else "depth"


def surface_tilt(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W) float32 sin of the surface normal's angle to the optical axis (module notes).

    With P = z r(u, v), r = ((u - cx) / fx, (v - cy) / fy, 1): the normal dP/du x dP/dv is
    parallel to (-p, -q, 1 + p x + q y), p = fx z_u / z, q = fy z_v / z (exact pinhole).
    """
    depth = np.asarray(depth, dtype=np.float32)
    h, w = depth.shape
    valid = (depth > 0).astype(np.float32)  # NaN compares False
    z = np.where(valid > 0, depth, np.float32(0.0))
    k, s = (TILT_SMOOTH_PX, TILT_SMOOTH_PX), TILT_STEP_PX
    share = cv2.blur(valid, k)
    zs = cv2.blur(z, k) / np.maximum(share, np.float32(1e-6))  # (H, W) smoothed depth [m]
    inv = 1.0 / np.maximum(zs, np.float32(1e-3))
    p = np.zeros_like(zs)
    q = np.zeros_like(zs)
    if w > 2 * s:
        p[:, s:-s] = (zs[:, 2 * s :] - zs[:, : -2 * s]) * np.float32(K[0, 0] / (2 * s))
    if h > 2 * s:
        q[s:-s, :] = (zs[2 * s :, :] - zs[: -2 * s, :]) * np.float32(K[1, 1] / (2 * s))
    p *= inv
    q *= inv
    x = (np.arange(w, dtype=np.float32) + 0.5 - np.float32(K[0, 2])) / np.float32(K[0, 0])
    y = (np.arange(h, dtype=np.float32) + 0.5 - np.float32(K[1, 2])) / np.float32(K[1, 1])
    nz = 1.0 + p * x[None, :] + q * y[:, None]
    g2 = p * p + q * q
    tilt = np.sqrt(g2 / np.maximum(g2 + nz * nz, np.float32(1e-12)))
    tilt[share < TILT_MIN_VALID] = 1.0
    return tilt


def road_input(
    depth: np.ndarray,
    K: np.ndarray,
    inputs: tuple[str, ...] = ("height", "tilt"),
    input_size: tuple[int, int] = (160, 128),
    rgb: np.ndarray | None = None,
) -> np.ndarray:
    """Depth (H, W) [m], K (3, 3) and, when ``inputs`` has "rgb", the colour frame (H, W, 3)
    uint8 -> network input (C, h, w) float32, planes ``inputs``.

    The one definition used by training, export parity and ``RoadModelSegmenter``.
    """
    planes = []
    for name in inputs:
        if name == "height":
            planes.append(make_input(None, depth, "depth", input_size)[0])
        elif name == "tilt":
            planes.append(resize_to_input(surface_tilt(depth, K), input_size))
        elif name == "rgb":
            if rgb is None:
                raise ValueError("road input 'rgb' needs the colour frame (rgb=None given)")
            c = np.asarray(rgb, dtype=np.float32) * np.float32(1.0 / 255.0)
            planes.extend(resize_to_input(np.ascontiguousarray(c[..., i]), input_size)
                          for i in range(3))  # fmt: skip
        else:
            raise ValueError(f"unknown road input {name!r}; valid: {ROAD_INPUTS}")
    return np.ascontiguousarray(np.stack(planes), dtype=np.float32)
