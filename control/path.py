"""The path flown and where a circle crosses a polyline (the way on along the centre line).

Around the drone, circles of a few metres cross the road's centre line in view in a few
places (runs of angle bins): behind, ahead and, at a hairpin, possibly on the other arm.
A thin centre line works in 5 m hairpins where the whole road mask would not: a circle
around a point of a 7 m wide road only leaves the road beyond its half width, but it
crosses the centre line at any radius. ``pick_near`` and ``pick_far`` choose the way on
among the crossings, away from the path flown (``FlownPath``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from uavguide.angles import wrap_angle


@dataclass(frozen=True)
class Crossing:
    """Where a circle around the drone crosses the centre line."""

    angle: float  # [rad] world direction from the drone
    point: np.ndarray  # (2,) mean of the centre points in the run [m]


def circle_crossings(points: np.ndarray, centre, radius: float, half_width: float,
                     bin_deg: float) -> list[Crossing]:  # fmt: skip
    """Runs of angle bins where centre-line points (n, 2) lie within ``half_width`` of
    the circle of ``radius`` around ``centre``; gaps of one bin are bridged."""
    if len(points) == 0:
        return []
    d = points - np.asarray(centre, float)
    r = np.hypot(d[:, 0], d[:, 1])
    sel = np.abs(r - radius) <= half_width
    if sel.sum() == 0:
        return []
    p, ds = points[sel], d[sel]
    ang = np.arctan2(ds[:, 1], ds[:, 0])
    nb = max(8, int(round(360.0 / bin_deg)))
    b = np.floor((ang + math.pi) / (2 * math.pi) * nb).astype(int) % nb
    occ = np.bincount(b, minlength=nb) > 0
    occ = occ | (np.roll(occ, 1) & np.roll(occ, -1))  # bridge one-bin gaps
    if occ.all():
        return []  # the whole circle is centre line: no structure (should not happen)
    start = int(np.argmin(occ))  # an empty bin: runs do not wrap past it
    order = (np.arange(nb) + start) % nb
    runs, cur = [], []
    for k in order:
        if occ[k]:
            cur.append(k)
        elif cur:
            runs.append(cur)
            cur = []
    if cur:
        runs.append(cur)
    out = []
    for run in runs:
        inside = np.isin(b, run)
        if inside.sum() == 0:
            continue
        q = p[inside].mean(axis=0)
        dq = q - np.asarray(centre, float)
        out.append(Crossing(float(math.atan2(dq[1], dq[0])), q))
    return out


class FlownPath:
    """The path flown (estimated positions), a point every 0.3 m or more."""

    def __init__(self, start: np.ndarray):
        self._xy = np.zeros((1024, 2))  # (cap, 2) [m]
        self._s = np.zeros(1024)  # (cap,) path length at each point [m]
        self._xy[0] = start
        self._n = 1
        self.length = 0.0  # [m]

    def remember(self, xy: np.ndarray) -> None:
        n = self._n
        step = float(np.linalg.norm(xy - self._xy[n - 1]))
        if step < 0.3:
            return
        if n == len(self._xy):
            self._xy = np.concatenate([self._xy, np.zeros_like(self._xy)])
            self._s = np.concatenate([self._s, np.zeros_like(self._s)])
        self.length += step
        self._xy[n], self._s[n] = xy, self.length
        self._n = n + 1

    @property
    def points(self) -> np.ndarray:
        """(H, 2) [m]."""
        return self._xy[: self._n]

    @property
    def s(self) -> np.ndarray:
        """(H,) path length at each point [m]."""
        return self._s[: self._n]

    def _d2(self, point: np.ndarray, n: int) -> np.ndarray:
        """(n,) squared distances [m^2] from the first ``n`` flown points to ``point``."""
        d = self._xy[:n] - point
        return d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]

    def along(self, point: np.ndarray) -> float:
        """[m] path length at the flown point nearest ``point``."""
        return float(self._s[int(np.argmin(self._d2(point, self._n)))])

    def visited(self, point: np.ndarray, radius_m: float, recent_m: float = 1.0) -> bool:
        """Within ``radius_m`` of the path flown, leaving out its last ``recent_m``."""
        n_old = int(np.searchsorted(self._s[: self._n], self.length - recent_m))
        if n_old == 0:
            return False
        return bool(np.min(self._d2(point, n_old)) < radius_m**2)


def angle_diff(a: float, b: float) -> float:
    """|a - b| [rad], wrapped to [0, pi]."""
    return abs(wrap_angle(a - b))


def pick_near(crossings: list[Crossing], heading: float, path: FlownPath, p_near, recovering: bool,
              max_turn: float, visited_m: float, back_tol_m: float) -> Crossing | None:  # fmt: skip
    """The way on: the crossing nearest the direction of travel ``heading`` [rad] that is
    not flown over (within ``max_turn`` [rad]; while ``recovering``, in any direction: the
    heading is then that of where the road was lost, and at a hairpin the centre line's
    spur on the bend's outer side can have turned it off the road); else a flown one within
    45 deg that does not lead back along the path flown from ``p_near`` (more than
    ``back_tol_m``)."""
    fresh = [c for c in crossings if not path.visited(c.point, visited_m)]
    pool = [c for c in fresh if angle_diff(c.angle, heading) <= max_turn]
    if not pool and recovering:
        pool = fresh
    if not pool:
        here = path.along(p_near) - back_tol_m
        pool = [c for c in crossings if angle_diff(c.angle, heading) <= math.pi / 4
                and path.along(c.point) >= here]  # fmt: skip
    if not pool:
        return None
    return min(pool, key=lambda c: angle_diff(c.angle, heading))


def pick_far(crossings: list[Crossing], near: Crossing, xy, path: FlownPath, max_turn: float,
             visited_m: float) -> Crossing | None:  # fmt: skip
    """The far crossing not flown over that continues from the drone at ``xy`` through
    the ``near`` one most straightly (within ``max_turn`` [rad])."""
    d_near = near.point - xy
    a_near = math.atan2(d_near[1], d_near[0])
    best, best_cost = None, max_turn
    for c in crossings:
        d = c.point - near.point
        if np.linalg.norm(d) < 1e-6 or path.visited(c.point, visited_m):
            continue
        cost = angle_diff(math.atan2(d[1], d[0]), a_near)
        if cost < best_cost:
            best, best_cost = c, cost
    return best


def local_direction(points: np.ndarray, centre, radius: float, fallback) -> np.ndarray:
    """(2,) unit direction of the centre-line points (n, 2) within ``radius`` of ``centre``
    (their principal axis), the sign of ``fallback``; ``fallback`` itself with fewer than
    5 such points."""
    fallback = np.asarray(fallback, float)
    near = points[np.linalg.norm(points - np.asarray(centre, float), axis=1) <= radius]
    if len(near) < 5:
        return fallback
    q = near - near.mean(axis=0)
    _, vecs = np.linalg.eigh(q.T @ q)
    axis = vecs[:, 1]
    return axis if axis @ fallback >= 0 else -axis
