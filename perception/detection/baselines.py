"""The seed's classic OpenCV car finders (baselines for the learned detector).

Re-creations of what the challenge teams ran before a learned heading:

- ``yolo_contour`` (the seed's first pipeline): the detector's box, padded; in the crop
  Canny, Gaussian blur, adaptive threshold, contours; ``cv2.minAreaRect`` of the largest
  contour gives the car's axis. The box stays the detector's.
- ``find_car_contour`` (the seed's refinement, no learned model): on the whole RGB frame
  Canny, Gaussian blur, contours; the largest contour whose ``minAreaRect`` has a car-like
  size and aspect gives both the box and the axis. On winter frames the car is the only
  non-white thing, so this is what the seed relied on.

``minAreaRect`` gives an *axis*, not a heading: the angle returned here is folded into
(-pi/2, pi/2] and must be scored modulo 180 deg.

Coordinates: OpenCV contour points are pixel indices; COCO's continuous coordinates put
the centre of pixel i at i + 0.5 (docs/ARCHITECTURE.md), so centres get + 0.5 and a box
spanning indices i0..i1 covers [i0, i1 + 1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class ContourConfig:
    canny_low: float = 50.0  # Canny hysteresis thresholds on 8-bit grey
    canny_high: float = 150.0
    blur_ksize: int = 5  # Gaussian kernel [px] that merges the car's edges into one blob
    adaptive_block: int = 11  # adaptive-threshold neighbourhood [px] (odd)
    # Adaptive threshold offset: pixel > local mean - C. On a blurred edge map the flat
    # background is 0 = its own mean, so C must be negative for it to stay black.
    adaptive_c: float = -2.0
    pad_frac: float = 0.15  # crop padding around the detector's box, fraction of its size
    pad_px: int = 4  # plus this many pixels
    # Plausible car rectangle in the frame (seed-contour only)
    min_long_px: float = 15.0
    max_long_px: float = 400.0
    min_aspect: float = 1.3  # long / short side
    max_aspect: float = 4.5
    min_fill: float = 0.4  # contour area / rectangle area


@dataclass(frozen=True)
class RectDetection:
    """One car found from a minimum-area rectangle, in frame pixels (continuous)."""

    box: np.ndarray  # (4,) x1, y1, x2, y2 [px]
    axis: float  # [rad] long-axis angle atan2(-dv, du), folded into (-pi/2, pi/2]
    center: np.ndarray  # (2,) u, v [px] of the rectangle's centre
    size: tuple[float, float]  # long, short side [px]
    score: float  # contour area / rectangle area, in [0, 1]


def fold_axis(angle: float) -> float:
    """An axis angle [rad] folded into (-pi/2, pi/2]."""
    a = math.remainder(angle, math.pi)  # [-pi/2, pi/2]
    return math.pi / 2 if a <= -math.pi / 2 else a


def rect_axis(rect) -> tuple[float, float, float]:
    """``cv2.minAreaRect`` result -> (axis angle [rad] in the image convention, long, short).

    Read from the corner points so that OpenCV's changing angle convention (it moved
    between 4.x releases) does not matter.
    """
    pts = cv2.boxPoints(rect)  # (4, 2) consecutive corners
    e1, e2 = pts[1] - pts[0], pts[2] - pts[1]
    n1, n2 = float(np.hypot(*e1)), float(np.hypot(*e2))
    long_edge = e1 if n1 >= n2 else e2
    axis = math.atan2(-float(long_edge[1]), float(long_edge[0]))  # image-up positive
    return fold_axis(axis), max(n1, n2), min(n1, n2)


def _gray(image: np.ndarray) -> np.ndarray:
    if image.ndim == 2:
        return image if image.dtype == np.uint8 else cv2.convertScaleAbs(image)
    if image.ndim == 3 and image.shape[2] == 3 and image.dtype == np.uint8:
        return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    raise ValueError(f"expected an (H, W, 3) uint8 RGB image, got {image.shape} {image.dtype}")


def _edge_blobs(gray: np.ndarray, cfg: ContourConfig) -> np.ndarray:
    """Canny edges blurred into blobs (uint8)."""
    edges = cv2.Canny(gray, threshold1=cfg.canny_low, threshold2=cfg.canny_high)
    k = cfg.blur_ksize | 1
    return cv2.GaussianBlur(edges, ksize=(k, k), sigmaX=0)


def _rect_detection(contour: np.ndarray, offset=(0, 0), frame_shape=None) -> RectDetection:
    rect = cv2.minAreaRect(contour)
    axis, long_side, short_side = rect_axis(rect)
    pts = cv2.boxPoints(rect) + np.asarray(offset, np.float32)
    x1, y1 = pts.min(axis=0)
    x2, y2 = pts.max(axis=0) + 1.0  # index extent -> continuous extent
    if frame_shape is not None:
        h, w = frame_shape[:2]
        x1, x2 = np.clip([x1, x2], 0, w)
        y1, y2 = np.clip([y1, y2], 0, h)
    area = long_side * short_side
    fill = float(cv2.contourArea(contour)) / area if area > 0 else 0.0
    center = np.asarray(rect[0], float) + np.asarray(offset, float) + 0.5
    return RectDetection(
        box=np.array([x1, y1, x2, y2], float),
        axis=axis,
        center=center,
        size=(long_side, short_side),
        score=float(min(max(fill, 0.0), 1.0)),
    )


def find_car_contour(rgb: np.ndarray, cfg: ContourConfig = ContourConfig()) -> list[RectDetection]:
    """seed-contour: the largest car-like contour of the whole frame ([] if none)."""
    blobs = _edge_blobs(_gray(rgb), cfg)
    binary = (blobs > 0).astype(np.uint8)
    contours, _ = cv2.findContours(binary, mode=cv2.RETR_EXTERNAL, method=cv2.CHAIN_APPROX_SIMPLE)
    best, best_area = None, 0.0
    for c in contours:
        area = float(cv2.contourArea(c))
        if area <= best_area:
            continue
        _, long_side, short_side = rect_axis(cv2.minAreaRect(c))
        if short_side <= 0:
            continue
        aspect = long_side / short_side
        fill = area / (long_side * short_side)
        if (
            cfg.min_long_px <= long_side <= cfg.max_long_px
            and cfg.min_aspect <= aspect <= cfg.max_aspect
            and fill >= cfg.min_fill
        ):
            best, best_area = c, area
    return [] if best is None else [_rect_detection(best, frame_shape=rgb.shape)]


def contour_axis_in_box(
    rgb: np.ndarray, box, cfg: ContourConfig = ContourConfig()
) -> RectDetection | None:
    """seed-yolo-contour: minAreaRect of the largest contour in the padded box crop.

    ``box`` is x1, y1, x2, y2 in frame pixels. Returns the rectangle (frame pixels), or
    None when the crop holds no contour.
    """
    gray = _gray(rgb)
    h, w = gray.shape
    x1, y1, x2, y2 = (float(v) for v in box)
    pad_x = cfg.pad_frac * (x2 - x1) + cfg.pad_px
    pad_y = cfg.pad_frac * (y2 - y1) + cfg.pad_px
    c0, c1 = max(0, int(math.floor(x1 - pad_x))), min(w, int(math.ceil(x2 + pad_x)))
    r0, r1 = max(0, int(math.floor(y1 - pad_y))), min(h, int(math.ceil(y2 + pad_y)))
    if c1 - c0 < 3 or r1 - r0 < 3:
        return None
    crop = gray[r0:r1, c0:c1]
    blobs = _edge_blobs(crop, cfg)
    block = max(3, cfg.adaptive_block | 1)
    binary = cv2.adaptiveThreshold(
        blobs,
        maxValue=255,
        adaptiveMethod=cv2.ADAPTIVE_THRESH_GAUSSIAN_C,
        thresholdType=cv2.THRESH_BINARY,
        blockSize=block,
        C=cfg.adaptive_c,
    )
    contours, _ = cv2.findContours(binary, mode=cv2.RETR_EXTERNAL, method=cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return None
    largest = max(contours, key=cv2.contourArea)
    if len(largest) < 3:
        return None
    return _rect_detection(largest, offset=(c0, r0), frame_shape=gray.shape)
