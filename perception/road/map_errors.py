"""A map's centre line against another line (the truth, when scoring): symmetric xy distances.

from uavguide.perception.road.map_errors import centerline_errors
centerline_errors(road_map.centerline, world.centerline)   # {"mean": .., "max": .., ..}
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def _densify(poly: np.ndarray, step: float) -> np.ndarray:
    """Polyline (N, 2) with extra vertices so that no segment is longer than step."""
    if len(poly) < 2:
        return poly
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    q = np.union1d(s, np.arange(0.0, s[-1], step))
    return np.stack([np.interp(q, s, poly[:, 0]), np.interp(q, s, poly[:, 1])], -1)


def centerline_errors(map_points, true_points, radius_m: float = 1.0) -> dict:
    """Symmetric xy distances between a map's centre line and the true one [m].

    ``map_to_truth_*``: each map sample to the true polyline; ``truth_to_map_*``: points
    every 0.1 m along the true line to the map polyline (this catches missing parts);
    ``mean``/``rms`` over both sets together, ``max`` over both. ``coverage``: share of the
    true line (by length) within ``radius_m`` of the map. Polylines are densified to
    2 cm, so distances to the segments are exact to ~1 cm.
    """
    m = np.asarray(map_points, dtype=float)[:, :2]
    t = np.asarray(true_points, dtype=float)[:, :2]
    if len(m) < 2 or len(t) < 2:
        raise ValueError("centerline_errors needs at least 2 points in each line")
    m_dense, t_dense = _densify(m, 0.02), _densify(t, 0.02)
    d_mt = cKDTree(t_dense).query(m)[0]
    t_samples = _densify(t, 0.1)
    d_tm = cKDTree(m_dense).query(t_samples)[0]
    both = np.concatenate([d_mt, d_tm])
    return {
        "map_to_truth_mean": float(d_mt.mean()),
        "map_to_truth_max": float(d_mt.max()),
        "map_to_truth_rms": float(np.sqrt((d_mt**2).mean())),
        "truth_to_map_mean": float(d_tm.mean()),
        "truth_to_map_max": float(d_tm.max()),
        "truth_to_map_rms": float(np.sqrt((d_tm**2).mean())),
        "mean": float(both.mean()),
        "max": float(both.max()),
        "rms": float(np.sqrt((both**2).mean())),
        "coverage": float(np.mean(d_tm <= radius_m)),
    }
