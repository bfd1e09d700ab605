"""Fill: another segmenter's cross sections where the map segmenter's are off.

The plane segmenter (``plane_segmenter.py``) finds a road's edges in depth: the few-cm
step down to the ground beside it, or the bank or ditch past the flat strip. Where a
shoulder is nearly flush with a road nearly flush with the ground, nothing in depth marks
that edge, and the section runs on over the shoulder until the mountainside bends away:
too wide, and its midpoint moved towards the flush side by half the excess. Both edges
are then equally far from that midpoint, so no fit of the plane sections alone can tell
which edge is the road's; and on a road flush along most of its length the median width
the width filter measures against is itself too wide, so a section of that width may
still sit 0.5 m to one side (seed:30: plane sections 0.55 m off over 40 m, at the
median width).

A colour model (``learned.py`` with ``models/road_segmenter_rgbd.onnx``) sees the road's
surface itself; on this simulator's worlds its sections' midpoints lie within +-0.04 m
of the true line (10-90 %), the plane sections' within +-0.12 m on a raised road.
``fill_frame`` keeps a frame's plane sections whose width (the median of the frame's
sections within ``fill_gap_m``) is within ``fill_tol_m`` of the plane sections' median
width over the flight and whose midpoint lies within ``fill_agree_m`` of the nearest
colour section's, and in the rest of the frame takes the colour model's sections
instead: those of a plausible width (within the width tolerance of the colour sections'
own median) farther than ``fill_gap_m`` from every kept plane section. Plane sections
that pass the wider width filter but not these tests are dropped within ``fill_cover_m``
of a plausible colour section (past a road's end the plane mask runs on over the level
cap, where the colour one stops) and kept farther away: where the colour model sees no
road of a plausible width the plane sections are all there is.

    from uavguide.perception.road.map_fill import fill_frame
    center, width, n_fill = fill_frame(center, width, keep, fill_center, fill_width,
                                       w_med, fill_med, fill_tol, config)
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def fill_frame(center, width, keep, fill_center, fill_width, w_med, fill_med, fill_tol, c):
    """One frame's sections with the fill: (centres (M, 3), widths (M,), number filled).

    ``center`` / ``width``: the map segmenter's sections (world [m]) and ``keep`` the
    width filter's verdict on them; ``fill_center`` / ``fill_width``: the fill model's.
    ``w_med`` / ``fill_med``: the median widths of each over the flight; ``fill_tol``:
    the width filter's tolerance for the fill's; ``c``: the ``MapperConfig``
    (``fill_tol_m``, ``fill_agree_m``, ``fill_gap_m``, ``fill_cover_m``).
    """
    fill_ok = np.abs(fill_width - fill_med) <= fill_tol
    if not fill_ok.any():
        return center[keep], width[keep], 0
    keep = keep.copy()
    good = np.abs(_local_median(center, width, c.fill_gap_m) - w_med) <= c.fill_tol_m
    all_fc = fill_center[fill_ok]
    if c.fill_agree_m > 0 and good.any():  # a good width, but its midpoint off the fill's
        d = cKDTree(all_fc[:, :2]).query(center[good, :2])[0]
        good[np.nonzero(good)[0]] = d <= c.fill_agree_m
    if good.any():  # the fill only farther than fill_gap_m from the good sections
        d_good = cKDTree(center[good, :2]).query(all_fc[:, :2])[0]
        fill_ok[np.nonzero(fill_ok)[0]] = d_good > c.fill_gap_m
        if not fill_ok.any():
            return center[keep], width[keep], 0
    doubtful = keep & ~good
    if doubtful.any():  # dropped where the fill sees road within fill_cover_m
        d_fill = cKDTree(all_fc[:, :2]).query(center[doubtful, :2])[0]
        keep[np.nonzero(doubtful)[0]] = d_fill > c.fill_cover_m
    return (np.concatenate([center[keep], fill_center[fill_ok]]),
            np.concatenate([width[keep], fill_width[fill_ok]]), int(fill_ok.sum()))  # fmt: skip


def _local_median(center, width, radius_m: float):
    """Each section's width as the median over the frame's sections within ``radius_m``
    (the edge noise, 0.1-0.2 m a section, would let single sections pass the test)."""
    if len(width) == 0:
        return width
    near = cKDTree(center[:, :2]).query_ball_point(center[:, :2], radius_m)
    return np.array([np.median(width[n]) for n in near])
