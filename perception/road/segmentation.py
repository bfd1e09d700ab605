"""One frame's road as both segmenters report it: ``RoadSegmentation`` and its reasons.

``segment`` of either segmenter never raises on bad depth: a frame without a road comes
back with ``ok=False`` and one of the ``REASON_*`` strings (``failed_segmentation``).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from .plane import RoadSurface

log = logging.getLogger(__name__)

REASON_OK = "ok"
REASON_NO_DEPTH = "no valid depth"
REASON_NO_PLANE = "no plane"
REASON_TOO_FEW = "too few inliers"
REASON_NOT_BELOW = "no road below drone"
REASON_NO_EDGES = "no road edges"


def _empty2() -> np.ndarray:
    return np.zeros((0, 2))


def _empty3() -> np.ndarray:
    return np.zeros((0, 3))


@dataclass
class RoadSegmentation:
    """One frame's road. Edge arrays are paired by index and ordered along the road.

    ``plane`` (a, b, c, d): a x + b y + c z + d = 0 in the camera frame, unit normal
    pointing to the camera side (d > 0 is the camera's height above the plane [m]).
    World fields are None when no ``T_world_cam`` was given. Left/right are as seen
    facing ``direction_*``, which points to the image top's half (the drone's forward).
    """

    ok: bool
    reason: str
    mask: np.ndarray  # (H, W) bool, road pixels
    height_above_plane: np.ndarray  # (H, W) float32 [m] above the road surface, NaN: no depth
    plane: tuple[float, float, float, float] | None = None
    surface: RoadSurface | None = None  # plane + along-road correction (edges lie on it)
    inlier_share: float = 0.0  # road pixels / valid pixels
    edges_px: tuple[np.ndarray, np.ndarray] = field(default_factory=lambda: (_empty2(), _empty2()))
    edges_cam: tuple[np.ndarray, np.ndarray] = field(default_factory=lambda: (_empty3(), _empty3()))
    center_px: np.ndarray = field(default_factory=_empty2)  # (M, 2) continuous (u, v)
    center_cam: np.ndarray = field(default_factory=_empty3)  # (M, 3) [m]
    direction_px: np.ndarray | None = None  # (2,) unit (du, dv)
    edges_world: tuple[np.ndarray, np.ndarray] | None = None  # (M, 3) each [m]
    center_world: np.ndarray | None = None  # (M, 3) [m]
    direction_world: np.ndarray | None = None  # (2,) unit xy
    T_world_cam: np.ndarray | None = None  # (4, 4) the pose the world fields used
    time_ms: float = 0.0

    @property
    def widths(self) -> np.ndarray:
        """(M,) road width of each cross section [m] (left-right distance)."""
        left, right = self.edges_cam
        return np.linalg.norm(left - right, axis=1)


def failed_segmentation(reason, shape, t0, height=None, plane=None, share=0.0, T=None):
    """A RoadSegmentation with ``ok=False`` and ``reason`` for a frame of ``shape`` (H, W);
    ``t0``: the ``time.perf_counter()`` at the frame's start (for ``time_ms``)."""
    if height is None:
        height = np.full(shape, np.nan, np.float32)
    log.debug("road plane: %s", reason)
    return RoadSegmentation(
        ok=False,
        reason=reason,
        mask=np.zeros(shape, bool),
        height_above_plane=height,
        plane=None if plane is None else tuple(float(x) for x in plane),
        inlier_share=share,
        T_world_cam=T,
        time_ms=(time.perf_counter() - t0) * 1e3,
    )
