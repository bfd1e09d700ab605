"""The road's end edge in a road mask, and a map line joined to the end it gives.

    from uavguide.perception.road.end_edge import end_edge, road_end, join_end
    edge = end_edge(seg, K)             # EndEdge in the camera frame, or None
    end = road_end([(p, d, e.length_m, e.width_m), ...], near_xy)   # world xy, robust
    line = join_end(centerline, *end[:2])                # the line's last metres to it

A road's mask ends in an edge across the road. Where the traced centre chain runs into
it, the cuts there run across the road's end (``edges.py``), but the edge itself is a
measurement of the end: its midpoint is the end point, its normal the road's direction
there, whether the road ends straight or in a bend. ``end_edge`` finds it among the
mask's boundary points ahead of the chain's far end: a RANSAC line of boundary points
whose outward normals (the smoothed mask's gradient) face along it, across the chain's
direction, its points then taken out to the edge's corners. ``road_end`` takes the edges
that frames near an end estimate saw whole (as long as the road is wide) and gives their
median point and mean direction; ``join_end`` replaces a line's last metres before that
point by a cubic Hermite curve from the line (its tangent) to the point (the end's
direction).

Measured (docs/SENSING.md, "The road's end"): on frames rendered 3-9 m before the true
ends of the 33 dev worlds, the 84 whole edges give the end within 0.04 m along and 0.03 m
across (medians) and its direction within 0.2 deg (``scripts/end_edge_study.py``). The mapping
flight's map takes its end from them (``MappingConfig.map_end_edge``, on by default).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from uavguide.perception import camera

from .edges import mask_gradient
from .polyline import along, arc_lengths

NEAR_M = 7.0  # [m] boundary points this near the chain's far end are RANSAC's ...
BEHIND_M = 4.0  # ... unless farther than this behind it along the chain (farther back,
# a side's boundary outnumbers the end edge's points)
INLIER_M = 0.15  # [m] a boundary point this near the line is on it ...
NORMAL_DEG = 30.0  # ... when its outward normal lies within this of the line's
ACROSS_DEG = 70.0  # the line's normal within this of the chain's direction (an edge across)
EXTENT_M = 3.0  # [m] the line found, its points are taken from the window widened by
GAP_M = 0.5  # [m] this much, along it without a gap over this (``_span``: a slanted
# edge's far corner lies outside the window)
TRIALS = 300  # RANSAC pairs (a fixed seed: the same edge for the same mask)
MIN_POINTS = 10


@dataclass(frozen=True)
class EndEdge:
    """A mask's end edge in the camera frame (on the road surface)."""

    point: np.ndarray  # (3,) the edge's midpoint [m]
    direction: np.ndarray  # (3,) unit: the edge's normal, out of the road (its direction)
    length_m: float  # the edge's length between its outermost points
    width_m: float  # the median width of the frame's cross sections (nan without any)


def _near(p: np.ndarray, far: np.ndarray, fwd: np.ndarray, near_m: float, behind_m: float):
    """Which of the points ``p`` (B, 3) lie within ``near_m`` of the chain's far end ``far``
    and less than ``behind_m`` behind it along ``fwd``."""
    return ((p - far) @ fwd > -behind_m) & (np.linalg.norm(p - far, axis=1) < near_m)


def _boundary(seg, K: np.ndarray, far: np.ndarray, fwd: np.ndarray, near_m: float,
              behind_m: float):  # fmt: skip
    """The mask's boundary just outside it, off the image border, near the chain's far end
    ``far`` (``near_m``, ``behind_m`` along ``fwd``): camera points (B, 3) on the road
    surface and unit outward normals (B, 3) along that surface."""
    m = seg.mask.astype(np.uint8)
    ring = (cv2.dilate(m, np.ones((3, 3), np.uint8)) - m) > 0
    ring[:3, :] = ring[-3:, :] = False
    ring[:, :3] = ring[:, -3:] = False
    vv, uu = np.nonzero(ring)
    u, v = uu + 0.5, vv + 0.5
    p, ok = seg.surface.intersect(camera.pixel_to_camera(u, v, 1.0, K))
    ok &= _near(p, far, fwd, near_m, behind_m)
    p, u, v, vv, uu = p[ok], u[ok], v[ok], vv[ok], uu[ok]
    gx, gy = mask_gradient(m.astype(np.float32))
    out = -np.stack([gx[vv, uu], gy[vv, uu]], 1)  # the mask falls outward
    out /= np.linalg.norm(out, axis=1)[:, None] + 1e-9
    q, ok = seg.surface.intersect(
        camera.pixel_to_camera(u + 2.0 * out[:, 0], v + 2.0 * out[:, 1], 1.0, K)
    )
    normals = q[ok] - p[ok]
    return p[ok], normals / (np.linalg.norm(normals, axis=1)[:, None] + 1e-9)


def _span(inliers: np.ndarray, pts: np.ndarray, normals: np.ndarray, p0: np.ndarray,
          n: np.ndarray, plane_normal: np.ndarray) -> np.ndarray:  # fmt: skip
    """The edge's points out to its corners: the boundary points ``pts`` (of the window
    widened by ``EXTENT_M``) on the line through ``p0`` with normal ``n`` (RANSAC's test),
    in the runs along it (no gap over ``GAP_M``) that hold the ``inliers``. The window
    cuts a slanted edge's far corner short, and the edge's midpoint then moves toward the
    near one."""
    on = (np.abs((pts - p0) @ n) < INLIER_M) & (normals @ n > math.cos(math.radians(NORMAL_DEG)))
    axis = np.cross(plane_normal, n)  # along the line, in the road's plane
    axis /= max(float(np.linalg.norm(axis)), 1e-9)
    x = pts[on]
    t, t_in = (x - p0) @ axis, (inliers - p0) @ axis
    ts = np.sort(t)
    runs = np.split(ts, np.flatnonzero(np.diff(ts) > GAP_M) + 1)
    held = [r for r in runs if len(r) and r[-1] >= t_in.min() and r[0] <= t_in.max()]
    if not held:
        return inliers
    lo, hi = min(min(r[0] for r in held), t_in.min()), max(max(r[-1] for r in held), t_in.max())
    return x[(t >= lo) & (t <= hi)]


def end_edge(seg, K: np.ndarray) -> EndEdge | None:
    """The end edge of ``seg``'s mask (a ``RoadSegmentation`` with its cross sections and
    surface) ahead of its centre chain, in the camera frame; None where there is none."""
    if not seg.ok or seg.surface is None or len(seg.center_cam) < 6:
        return None
    centres = seg.center_cam
    c = centres - centres.mean(0)
    fwd = np.linalg.eigh(c.T @ c)[1][:, 2]  # the chain's direction (3,)
    if (centres[-1] - centres[0]) @ fwd < 0:
        fwd = -fwd
    far = centres[int(np.argmax(centres @ fwd))]
    wide_pts, wide_normals = _boundary(seg, K, far, fwd, NEAR_M + EXTENT_M, BEHIND_M + EXTENT_M)
    window = _near(wide_pts, far, fwd, NEAR_M, BEHIND_M)  # RANSAC's candidates
    if window.sum() < MIN_POINTS:
        return None
    pts, normals = wide_pts[window], wide_normals[window]
    plane_normal = np.asarray(seg.plane[:3], float)  # the road's normal (camera frame)
    rng = np.random.default_rng(0)
    i = rng.integers(0, len(pts), TRIALS)  # TRIALS pairs of two different points
    j = (i + rng.integers(1, len(pts), TRIALS)) % len(pts)
    d = pts[j] - pts[i]  # every trial's line at once: (T, 3)
    length = np.linalg.norm(d, axis=1)
    d /= np.maximum(length, 1e-9)[:, None]
    n = np.cross(plane_normal, d)  # across the line, in the road's plane
    n /= np.maximum(np.linalg.norm(n, axis=1), 1e-9)[:, None]
    n *= np.where(n @ fwd > 0, 1.0, -1.0)[:, None]
    tried = (length >= 1.0) & (n @ fwd >= math.cos(math.radians(ACROSS_DEG)))
    if not tried.any():
        return None
    i, n = i[tried], n[tried]
    on = (np.abs(pts @ n.T - np.einsum("tk,tk->t", pts[i], n)) < INLIER_M) & (
        normals @ n.T > math.cos(math.radians(NORMAL_DEG))
    )  # (P, T)
    k = int(np.argmax(on.sum(0)))  # the first of the most inliers
    best = on[:, k]
    if best.sum() < MIN_POINTS:
        return None
    x = _span(pts[best], wide_pts, wide_normals, pts[i[k]], n[k], plane_normal)
    mu = x.mean(0)
    along = np.linalg.svd(x - mu, full_matrices=False)[2][0]
    n = np.cross(plane_normal, along)
    n /= max(float(np.linalg.norm(n)), 1e-9)
    n = n if n @ fwd > 0 else -n
    t = (x - mu) @ along
    width = float(np.median(seg.widths)) if len(seg.widths) else math.nan
    return EndEdge(mu + 0.5 * (t.min() + t.max()) * along, n, float(np.ptp(t)), width)


def road_end(edges, near_xy, near_m: float = 6.0, min_share: float = 0.75,
             max_share: float = 1.3):  # fmt: skip
    """(point (2,), unit direction (2,), count) of the road's end from world end edges
    ``edges`` [(point xy, direction xy, length [m], width [m]), ...]: those within
    ``near_m`` of ``near_xy`` (an end estimate) seen whole (length within ``min_share``
    to ``max_share`` of the width; a frame's border cuts the others, or another boundary
    lines up with them), their median point and mean direction; None with fewer than 2."""
    near_xy = np.asarray(near_xy, float)[:2]
    whole = [(np.asarray(p, float)[:2], np.asarray(d, float)[:2]) for p, d, length, width in edges
             if np.linalg.norm(np.asarray(p, float)[:2] - near_xy) < near_m
             and min_share * width <= length <= max_share * width]  # fmt: skip
    if len(whole) < 2:
        return None
    d = np.mean([d for _, d in whole], axis=0)
    d /= max(float(np.linalg.norm(d)), 1e-9)
    return np.median([p for p, _ in whole], axis=0), d, len(whole)


def join_end(centerline: np.ndarray, point, direction, length_m: float = 6.0,
             step_m: float = 0.1) -> np.ndarray:  # fmt: skip
    """``centerline`` (N, 3) with its last ``length_m`` before the foot of ``point`` (xy)
    replaced by a cubic Hermite curve from the line (its position and tangent there) to
    ``point`` along ``direction`` (unit xy), at the line's height there; unchanged when
    the line is shorter than that."""
    line = np.asarray(centerline, float)
    s = arc_lengths(line)
    end = np.asarray(point, float)[:2]
    s0 = along(line, s, end) - length_m
    if s0 < 1.0:
        return line
    p0 = np.array([np.interp(s0, s, line[:, k]) for k in range(3)])
    back = np.array([np.interp(s0 - 1.0, s, line[:, k]) for k in range(2)])
    t0 = (p0[:2] - back) / max(float(np.linalg.norm(p0[:2] - back)), 1e-9)
    d = np.asarray(direction, float)[:2]
    d = d / max(float(np.linalg.norm(d)), 1e-9)
    chord = float(np.linalg.norm(end - p0[:2]))
    u = np.linspace(0.0, 1.0, max(4, int(math.ceil(chord / step_m)) + 1))[1:, None]
    h00, h10 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u
    h01, h11 = -2 * u**3 + 3 * u**2, u**3 - u**2
    curve = h00 * p0[:2] + h10 * chord * t0 + h01 * end + h11 * chord * d
    k0 = int(np.searchsorted(s, s0, side="right"))
    tail = np.column_stack([curve, np.full(len(curve), p0[2])])
    return np.vstack([line[:k0], p0[None], tail])


def join_end_widths(line: np.ndarray, widths: np.ndarray, point, direction,
                    length_m: float = 6.0):  # fmt: skip
    """``join_end`` of ``line`` (N, 3) with its ``widths`` (N,) carried along it (the
    curve's points take the widths at their arc length, the last one's beyond)."""
    joined = join_end(line, point, direction, length_m)
    if joined is line:
        return line, widths
    arc = arc_lengths(line)
    return joined, np.interp(np.minimum(arc_lengths(joined), arc[-1]), arc, widths)
