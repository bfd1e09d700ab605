"""Polylines of the map's end handling: arc lengths, a point's foot, its place along."""

from __future__ import annotations

import numpy as np


def arc_lengths(line: np.ndarray) -> np.ndarray:
    """(N,) xy arc length [m] of each vertex of polyline (N, 2+) from the first."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line[:, :2], axis=0), axis=1))])


def foot(line: np.ndarray, xy) -> tuple[int, float]:
    """Segment index i and fraction t of the point of polyline (N, 2+) nearest to xy."""
    a, b = line[:-1, :2], line[1:, :2]
    ab = b - a
    t = np.clip(((np.asarray(xy, float)[:2] - a) * ab).sum(1) / np.maximum((ab**2).sum(1), 1e-12),
                0.0, 1.0)  # fmt: skip
    d = np.linalg.norm(a + t[:, None] * ab - np.asarray(xy, float)[:2], axis=1)
    i = int(np.argmin(d))
    return i, float(t[i])


def along(line: np.ndarray, arc: np.ndarray, xy) -> float:
    """xy arc length [m] of ``xy``'s foot on polyline (N, 2+) with vertex arc lengths
    ``arc`` (``arc_lengths``); beyond its last point, along its last tangent."""
    i, t = foot(line, xy)
    s = arc[i] + t * (arc[i + 1] - arc[i])
    if i == len(line) - 2 and t >= 1.0:  # beyond the line's last point: on along its tangent
        tan = line[-1, :2] - line[-2, :2]
        tan /= max(float(np.linalg.norm(tan)), 1e-9)
        s = arc[-1] + max(0.0, float((np.asarray(xy, float)[:2] - line[-1, :2]) @ tan))
    return s
