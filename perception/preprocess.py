"""Detector input preprocessing: the one definition shared by training, export, ONNX
runtime and the pipeline (numpy + OpenCV only).

Channels:
- ``"depth"`` (1 channel): height above the ground [m] / ``HEIGHT_SCALE_M``, the height
  clipped to [-HEIGHT_CLIP_M, HEIGHT_CLIP_M] first. The height map comes from the depth
  image alone (``height_above_ground``), so the input does not change with altitude.
- ``"rgb"`` (3 channels): R, G, B / 255.
- ``"rgbd"`` (4 channels): R, G, B, height (as above), in that order.

Resizing: frame -> input size with ``cv2.INTER_AREA`` (RGB and the height map). With COCO
continuous pixel coordinates (pixel u covers [u, u + 1)), the image edges map onto each
other, so a point maps exactly by ``u_frame = u_input * sx``, ``v_frame = v_input * sy``
with ``(sx, sy) = input_scale(frame_size, input_size) = (frame_w / input_w, frame_h / input_h)``.
"""

from __future__ import annotations

import cv2
import numpy as np

from .numeric import median

PREPROCESS_VERSION = 1
HEIGHT_SCALE_M = 2.0  # [m] height channel = height / HEIGHT_SCALE_M
HEIGHT_CLIP_M = 4.0  # [m] heights are clipped to +-HEIGHT_CLIP_M before scaling
RGB_SCALE = 1.0 / 255.0
CHANNELS: dict[str, tuple[str, ...]] = {
    "depth": ("height",),
    "rgb": ("r", "g", "b"),
    "rgbd": ("r", "g", "b", "height"),
}

# Ground fit: samples on a strided grid (about GRID_SAMPLES of them); RANSAC picks the
# dominant plane (over a road: the road, so a car gets its height above the road, not
# above a plane averaged with the mountainside); least-squares refits on its inliers.
GRID_SAMPLES = 1200
RANSAC_HYPOTHESES = 128  # 40 % inliers: P(no clean triple) = (1 - 0.4^3)^128 ~ 2e-4
RANSAC_BAND_M = 0.15  # [m] inlier band of a hypothesis (stereo noise is ~0.06 m at 20 m)
REFIT_ITERATIONS = 2
FIT_MIN_INLIER_M = 0.10  # [m] the refit band never gets narrower than this
FIT_SIGMAS = 2.5  # refit band = max(FIT_MIN_INLIER_M, FIT_SIGMAS * robust sigma)

# What the ONNX export stores as metadata (JSON-serialisable) and the runtime checks.
PREPROCESS_META: dict = {
    "version": PREPROCESS_VERSION,
    "channels": {k: list(v) for k, v in CHANNELS.items()},
    "layout": "NCHW float32",
    "rgb_scale": RGB_SCALE,
    "height_scale_m": HEIGHT_SCALE_M,
    "height_clip_m": HEIGHT_CLIP_M,
    "height": "ground z-depth minus z-depth [m]; ground = robust fit of 1/depth linear in (u, v)",
    "invalid_depth": "depth 0 = no return -> height 0",
    "resize": "cv2.INTER_AREA",
    "scale_convention": "(sx, sy) = (frame_w / input_w, frame_h / input_h); u_frame = u_in * sx",
}


def input_scale(frame_size: tuple[int, int], input_size: tuple[int, int]) -> tuple[float, float]:
    """``(frame_w / input_w, frame_h / input_h)``: input pixels times this are frame pixels."""
    return (frame_size[0] / input_size[0], frame_size[1] / input_size[1])


def _fit_inverse_depth_plane(depth: np.ndarray) -> np.ndarray | None:
    """Robust fit of 1/z = a u + b v + c over the valid pixels; returns (a, b, c) or None.

    A plane under perspective has exactly this form, so the fit is the ground plane seen
    by the camera without knowing K. u, v are pixel centres normalised to [-1, 1].
    Deterministic: the RANSAC triples come from a fixed seed.
    """
    h, w = depth.shape
    stride = max(1, int(round(np.sqrt(h * w / GRID_SAMPLES))))
    rows = np.arange(stride // 2, h, stride)
    cols = np.arange(stride // 2, w, stride)
    z = depth[np.ix_(rows, cols)].astype(np.float64)  # (R, C)
    vv, uu = np.meshgrid(_norm_coords(rows, h), _norm_coords(cols, w), indexing="ij")
    valid = np.isfinite(z) & (z > 0)
    if valid.sum() < 3:
        return None
    z = z[valid]
    A = np.stack([uu[valid], vv[valid], np.ones_like(z)], axis=1)  # (N, 3)
    inv = 1.0 / z
    keep = _ransac_inliers(A, inv, z)
    coef = None
    for _ in range(REFIT_ITERATIONS + 1):
        if keep.sum() < 3:
            break
        Ak = A[keep]
        try:
            # Normal equations: 3x3, far cheaper than lstsq and well conditioned here.
            coef = np.linalg.solve(Ak.T @ Ak, Ak.T @ inv[keep])
        except np.linalg.LinAlgError:
            break
        pred = A @ coef
        if np.any(pred <= 0):
            # The plane passes behind the camera somewhere in view: fall back to a level
            # plane at the median depth rather than extrapolating nonsense.
            return np.array([0.0, 0.0, 1.0 / float(median(z[keep]))])
        height = 1.0 / pred - z  # [m] along the optical axis, + above the ground
        r = height[keep]
        sigma = 1.4826 * float(median(np.abs(r - median(r))))
        keep = np.abs(height) < max(FIT_MIN_INLIER_M, FIT_SIGMAS * sigma)
    return coef


RANSAC_SCORE_SAMPLES = 256  # hypotheses are scored on this many of the samples

_TRIPLES: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _ransac_inliers(A: np.ndarray, inv: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Inliers (N,) bool of the plane hypothesis (from 3 samples) with the most support."""
    n = len(z)
    if n < 6:
        return np.ones(n, dtype=bool)
    if n not in _TRIPLES:
        rng = np.random.default_rng(0)
        tri = np.stack([rng.choice(n, size=3, replace=False) for _ in range(RANSAC_HYPOTHESES)])
        score = np.sort(rng.choice(n, size=min(n, RANSAC_SCORE_SAMPLES), replace=False))
        _TRIPLES[n] = (tri, score)
    tri, score = _TRIPLES[n]  # (M, 3), (S,) sample indices
    M3 = A[tri]  # (M, 3, 3)
    ok = np.abs(np.linalg.det(M3)) > 1e-12
    if not ok.any():
        return np.ones(n, dtype=bool)
    coefs = np.linalg.solve(M3[ok], inv[tri[ok]][..., None])[..., 0]  # (M', 3)
    # |height| ~ |1/z - pred| * z^2 to first order: no division per hypothesis.
    zs = z[score]
    resid = np.abs((A[score] @ coefs.T) - inv[score][:, None]) * (zs * zs)[:, None]  # (S, M')
    best = coefs[int(np.argmax((resid < RANSAC_BAND_M).sum(axis=0)))]
    pred = A @ best
    with np.errstate(divide="ignore", invalid="ignore"):
        height = np.where(pred > 0, 1.0 / pred - z, np.inf)
    return np.abs(height) < RANSAC_BAND_M


def _norm_coords(idx: np.ndarray, n: int) -> np.ndarray:
    """Pixel indices -> their centres mapped to [-1, 1] (conditioning of the fit)."""
    return (idx + 0.5) * (2.0 / n) - 1.0


MAX_HEIGHT_M = 1000.0  # [m] larger |height| means the ground fit does not reach the pixel


def height_above_ground(depth: np.ndarray) -> np.ndarray:
    """Height above the fitted ground plane (H, W) float32 [m]; invalid pixels -> 0.

    height = ground z-depth - z-depth along each pixel's ray. For a level camera over level
    ground this is the true height; with camera or ground tilt t it is the true height
    times ~1/cos(t) (plus a few % towards the image corners), which the detector sees the
    same way in training and at run time.
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got shape {depth.shape}")
    h, w = depth.shape
    coef = _fit_inverse_depth_plane(depth)
    if coef is None:
        return np.zeros((h, w), dtype=np.float32)
    a, b, c = (float(x) for x in coef)
    inv_ground = (a * _norm_coords(np.arange(w), w)).astype(np.float32)[None, :] + (
        b * _norm_coords(np.arange(h), h) + c
    ).astype(np.float32)[:, None]  # (H, W) 1 / ground z-depth [1/m]
    depth = depth.astype(np.float32, copy=False)
    with np.errstate(divide="ignore", invalid="ignore"):
        height = np.reciprocal(inv_ground, out=inv_ground)  # ground z-depth [m]
        height -= depth
    # No return (0), NaN, or a ground plane that does not reach the pixel (|height| of
    # kilometres: the fitted plane is nearly parallel to the ray) -> 0.
    height[~((depth > 0) & (height < MAX_HEIGHT_M) & (height > -MAX_HEIGHT_M))] = 0.0
    return height


def resize_to_input(img: np.ndarray, input_size: tuple[int, int]) -> np.ndarray:
    """Resize (H, W[, C]) to ``input_size`` = (W, H) with INTER_AREA (no-op if equal)."""
    w, h = int(input_size[0]), int(input_size[1])
    if img.shape[1] == w and img.shape[0] == h:
        return img
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)


def normalize_rgb(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (H, W, 3) float32 in [0, 1]."""
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"rgb must be (H, W, 3), got shape {rgb.shape}")
    return rgb.astype(np.float32) * np.float32(RGB_SCALE)


def normalize_height(height: np.ndarray) -> np.ndarray:
    """(H, W) height [m] -> (H, W) float32 channel value."""
    out = np.clip(height, -HEIGHT_CLIP_M, HEIGHT_CLIP_M).astype(np.float32, copy=False)
    return out * np.float32(1.0 / HEIGHT_SCALE_M)


def stack_channels(
    rgb01: np.ndarray | None, height_norm: np.ndarray | None, channels: str
) -> np.ndarray:
    """Normalised planes -> (C, H, W) float32 in the order of ``CHANNELS[channels]``."""
    _check_channels(channels)
    planes = []
    if "r" in CHANNELS[channels]:
        if rgb01 is None:
            raise ValueError(f"channels {channels!r} need an RGB image")
        planes += [rgb01[..., 0], rgb01[..., 1], rgb01[..., 2]]
    if "height" in CHANNELS[channels]:
        if height_norm is None:
            raise ValueError(f"channels {channels!r} need a depth image")
        planes.append(height_norm)
    return np.ascontiguousarray(np.stack(planes, axis=0), dtype=np.float32)


def _check_channels(channels: str) -> None:
    if channels not in CHANNELS:
        raise ValueError(f"channels must be one of {sorted(CHANNELS)}, got {channels!r}")


def make_input(
    rgb: np.ndarray | None,
    depth: np.ndarray | None,
    channels: str,
    input_size: tuple[int, int] = (320, 240),
    height: np.ndarray | None = None,
) -> np.ndarray:
    """A frame (RGB uint8 (H, W, 3), depth [m] (H, W)) -> detector input (C, h, w) float32.

    ``input_size`` is (w, h). ``rgb`` may be None for ``"depth"``, ``depth`` for ``"rgb"``.
    ``height``: ``height_above_ground(depth)`` when the caller has it already.
    """
    _check_channels(channels)
    names = CHANNELS[channels]
    rgb01 = None
    if "r" in names:
        if rgb is None:
            raise ValueError(f"channels {channels!r} need an RGB image")
        rgb01 = normalize_rgb(resize_to_input(rgb, input_size))
    hn = None
    if "height" in names:
        if depth is None:
            raise ValueError(f"channels {channels!r} need a depth image")
        if height is None:
            height = height_above_ground(depth)
        hn = normalize_height(resize_to_input(height, input_size))
    return stack_channels(rgb01, hn, channels)
