"""Heading refinement: the axis of the car's raised pixels, the direction from the network.

The detector's heading head regresses (sin, cos) from a 320x240 frame: on whole cars its
error is 2.4 deg median, 3.2 deg mean (test split). The car itself is a raised blob in
the height map (``preprocess.height_above_ground``): the principal axis of its pixels
more than ``min_height_m`` above the ground, inside the detection's box, gives the body
axis to a fraction of a degree (0.3 deg median on the same cars), but only modulo 180 deg.
The network resolves front from back: of the axis' two directions the one nearer its
heading is kept.

The refined heading is used only when the blob is a credible car seen whole: the box
does not touch the image border (a cut car's blob is cut too), the blob has at least
``min_pixels`` pixels and is elongated (major / minor axis >= ``min_elongation``), and the
refined direction lies within ``max_change_deg`` of the network's (a tree or rock in the
box would turn the axis). Otherwise the network's heading stays.

    from uavguide.perception.refine import refine_headings
    dets = refine_headings(dets, height)   # Detections in the height map's pixels
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from .decode import Detections, wrap_angle


@dataclass(frozen=True)
class RefineConfig:
    """Knobs of the depth-moment heading refinement (see the module doc)."""

    min_height_m: float = 0.4  # [m] car pixels: this high above the fitted ground or more
    pad_px: int = 2  # [px] the box is widened by this before taking the pixels
    border_px: float = 1.0  # [px] boxes this near the image border are not refined
    min_pixels: int = 30
    min_elongation: float = 1.5  # sqrt(major / minor eigenvalue) of the blob
    max_change_deg: float = 25.0  # [deg] a larger correction is not trusted

    def __post_init__(self):
        if self.min_pixels < 5 or self.min_elongation < 1.0 or self.max_change_deg <= 0:
            raise ValueError(
                "RefineConfig: min_pixels must be >= 5, min_elongation >= 1, max_change_deg > 0"
            )


DEFAULT_REFINE = RefineConfig()


def blob_axis(height: np.ndarray, box, config: RefineConfig = DEFAULT_REFINE) -> float | None:
    """Image angle [rad] (the detector's convention: direction (cos h, -sin h) in (u, v))
    of the major axis of the raised pixels in ``box`` (xyxy [px]), modulo pi; None when
    the blob is too small, too round or the box touches the border."""
    h, w = height.shape
    x0, y0, x1, y1 = (float(b) for b in box)
    b = config.border_px
    if x0 < b or y0 < b or x1 > w - b or y1 > h - b:
        return None
    p = config.pad_px
    c0, r0 = max(0, int(math.floor(x0)) - p), max(0, int(math.floor(y0)) - p)
    c1, r1 = min(w, int(math.ceil(x1)) + p), min(h, int(math.ceil(y1)) + p)
    vv, uu = np.nonzero(height[r0:r1, c0:c1] > config.min_height_m)
    if len(uu) < config.min_pixels:
        return None
    du, dv = uu - uu.mean(), vv - vv.mean()
    m20, m02, m11 = float(du @ du), float(dv @ dv), float(du @ dv)
    spread = math.hypot(m20 - m02, 2.0 * m11)
    lam1, lam2 = 0.5 * (m20 + m02 + spread), 0.5 * (m20 + m02 - spread)
    if lam2 <= 0 or lam1 < config.min_elongation**2 * lam2:
        return None
    phi = 0.5 * math.atan2(2.0 * m11, m20 - m02)  # axis direction (cos phi, sin phi) in (u, v)
    return -phi  # image v points down: heading h has direction (cos h, -sin h)


def refine_headings(
    dets: Detections, height: np.ndarray, config: RefineConfig = DEFAULT_REFINE
) -> Detections:
    """``dets`` (in the pixels of ``height``, (H, W) [m] above the ground) with each
    heading replaced by its blob's axis, pointed as the network's, where that is trusted."""
    if len(dets) == 0:
        return dets
    headings = dets.headings.astype(np.float64).copy()
    limit = math.radians(config.max_change_deg)
    for i, box in enumerate(dets.boxes):
        axis = blob_axis(height, box, config)
        if axis is None:
            continue
        net = float(headings[i])
        best = min((axis, axis + math.pi), key=lambda a: abs(float(wrap_angle(a - net))))
        if abs(float(wrap_angle(best - net))) <= limit:
            headings[i] = float(wrap_angle(best))
    return replace(dets, headings=headings.astype(np.float32))
