"""Where the road ends: the end test of one frame and the end survey's measurements.

The end test (``road_end_ahead``): the road stops in view, it does not run out of it;
rays along the road across its width leave the mask inside the image at about the same
distance (a bend's outer edge leaves them at very different distances).

Beyond every road end lies a flat cap at road height about the road's half width long,
and depth alone cannot tell it from road, so the mapping flight measures the end again
from nearly straight above (the end survey). Its first test is the road's lip: the road
surface lies above that level cap by as much as it lies above the ground beside it
(flush to ~8 cm, varying from world to world), so a height profile along the road's axis
(``RoadAxis``: a circular arc or a line fitted to the path flown, else to the centre lines
seen while hovering) steps down at the end (``end_profile``, ``find_end_step``). The test
takes no step size: a lip is a drop onto a level fit that stands out of the profile's own
roughness and that no bend without a step explains. A flush road has none, and the
guidance falls back on the end segmenter's mask.
``RoadEndMeter`` bundles these for the guidance, which decides when to use them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from uavguide.perception import camera
from uavguide.perception.numeric import median


@dataclass(frozen=True)
class LipConfig:
    """The road's lip in the survey's height profile. The road surface lies some cm (0 on
    a flush road) above the flat ground around it, the cap beyond the end included;
    averaged over the survey frames, the height profile along the road (a strip of
    +-``lateral_m``) drops by that step where the road ends: a drop between one-sided line
    fits ``side_m`` long of at least ``min_m`` and ``rough_k`` times the fits' own RMS
    residual (the step stands out of the profile's roughness), at most ``max_m``."""

    lateral_m: float = 2.0  # [m]
    bin_m: float = 0.2  # [m] profile bins (medians)
    side_m: float = 1.5  # [m] line fits each side of a candidate edge
    min_m: float = 0.015  # [m] smaller drops are noise, the road's own shape or a kink
    # (a 4 % grade meeting the level cap: the fits beside it "drop" ~1.2 cm); a road this
    # nearly flush has its end from the mask rule
    rough_k: float = 5.0  # a drop this many times the fits' RMS residual: a step, not
    # bumps (the cap and the road are smooth; the ground past the cap's rim is not) nor
    # a bend (on 13 worlds' survey profiles 4 took seed 6's flush 9 % descent onto the cap
    # for a 1.6 cm lip, 6 lost most real lips: a narrow margin)
    bend_k: float = 2.5  # a step must fit this many residual sigmas better than a bend
    # without one (a graded road meeting the level cap bends, and its fits "drop" too)
    max_m: float = 0.12  # [m] larger ones are a ditch or a bank, not the road's lip (a
    # road laid on the ground: a few cm of gravel or asphalt, a kerb-high one at most)
    cap_slope_max: float = 0.03  # [m/m] the fit after a lip lies on the cap, which is
    # level: a steeper one is ground rising beyond the cap's rim (a concave kink gives a
    # "drop" between the two fits too: seen on seeds 8 and 19, slope 0.13-0.14)
    search_m: tuple[float, float] = (-4.5, 1.5)  # [m] along the road from the first
    # estimate: it lay 0.6 m before to 3.9 m past the end on 23 worlds; the rim of the cap
    # (a ditch or a bank 3.5-4.5 m past the end) must stay outside


# ---------------------------------------------------------------------- the end test
def mask_end(mask, K, T_cam_world, ground_z: float, start, direction) -> float | None:
    """March from ``start`` along ``direction`` (world xy) on the mask seen on the ground
    plane z = ground_z: distance [m] to where the road ends inside the image, or None."""
    d = np.arange(0.0, 15.0, 0.25)  # [m]
    xy = start[None, :] + d[:, None] * direction[None, :]
    uv, z = camera.project(np.column_stack([xy, np.full(len(d), ground_z)]), K, T_cam_world)
    h, w = mask.shape
    inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    ui = np.clip(uv[:, 0].astype(int), 0, w - 1)
    vi = np.clip(uv[:, 1].astype(int), 0, h - 1)
    road = mask[vi, ui] & inside
    for i in range(len(d) - 2):
        if not inside[i]:
            return None  # left the image while still on the road
        if not road[i] and not road[i + 1] and inside[i + 1]:
            return float(d[i])
    return None


def ray_ends(mask, K, T_cam_world, ground_z: float, start, direction, offsets) -> list | None:
    """``mask_end`` of rays along ``direction`` from ``start`` moved ``offsets`` [m] to its
    left: their distances [m], or None unless all end in view."""
    direction = np.asarray(direction, float)
    normal = np.array([-direction[1], direction[0]])
    ends = []
    for off in offsets:
        e = mask_end(mask, K, T_cam_world, ground_z, np.asarray(start) + off * normal,
                     direction)  # fmt: skip
        if e is None:
            return None
        ends.append(e)
    return ends


def road_end_ahead(mask, K, T_cam_world, ground_z: float, start, direction,
                   offset_m: float = 2.0, spread_m: float = 1.5,
                   rays: int = 5) -> float | None:  # fmt: skip
    """Distance [m] ahead of ``start`` to where the road visibly ends, or None.

    ``rays`` rays along ``direction``, evenly from ``offset_m`` on one side of ``start``
    to ``offset_m`` on the other: at a road's end they all leave the mask inside the
    image, and all but one within ``spread_m`` of each other (the end runs across the
    road; one ray may leave early through a bite out of the mask's edge, seen at the
    corners of world1's end); in a bend they leave it through the outer edge at
    distances that grow steadily across the road, and where the road runs out of the
    image they do not leave it at all. The distance is the rays' median.
    """
    ends = ray_ends(mask, K, T_cam_world, ground_z, start, direction,
                    np.linspace(-offset_m, offset_m, rays))  # fmt: skip
    if ends is None:
        return None
    s = np.sort(ends)
    if min(s[-2] - s[0], s[-1] - s[1]) > spread_m:
        return None
    return float(median(ends))


# ---------------------------------------------------------------------- the survey
@dataclass
class SurveyFrame:
    """What the end survey measures in one frame: the end segmenter's road mask (None
    without one) and the height profile points along the road (``end_profile``)."""

    mask: np.ndarray | None
    along: np.ndarray  # (n,) [m] along the survey direction from the first estimate
    z: np.ndarray  # (n,) [m] world height of those points
    # without an axis from the path flown: the frame, for a profile once the hover's
    # centre lines have given one (``axis_from_view``)
    ridge: np.ndarray | None = None  # (m, 2) the centre line in view, world xy [m]
    depth: np.ndarray | None = None
    T_world_cam: np.ndarray | None = None
    # the flight's view of this frame, to cast the mask's rays on the ground
    K: np.ndarray | None = None
    T_cam_world: np.ndarray | None = None
    ground_z: float | None = None

    def mask_end_sight(self, start, direction, offset_m: float) -> np.ndarray | None:
        """(2,) where the mask ends [m, world xy]: the median of three rays along
        ``direction`` from ``start`` and ``offset_m`` either side; None unless all three
        end in view (the cap is round: no spread test here)."""
        if self.mask is None or self.ground_z is None or self.T_cam_world is None:
            return None
        ends = ray_ends(self.mask, self.K, self.T_cam_world, self.ground_z, start,
                        direction, (0.0, -offset_m, offset_m))  # fmt: skip
        if ends is None:
            return None
        return start + float(np.median(ends)) * direction


@dataclass
class RoadAxis:
    """The road's centre line near its end as a circular arc (a line when nearly
    straight): (along, lateral) coordinates [m] of world points, ``along`` from the foot
    of the end estimate, positive in the direction of travel, ``lateral`` + left."""

    origin: np.ndarray  # (2,) the estimate's foot on the axis
    direction: np.ndarray  # (2,) unit tangent there
    centre: np.ndarray | None = None  # (2,) circle centre (None: a line)
    radius: float = math.inf

    @property
    def _side(self) -> float:
        """+1 when the circle's centre lies to the left of the direction of travel."""
        left = np.array([-self.direction[1], self.direction[0]])
        return 1.0 if (self.centre - self.origin) @ left > 0 else -1.0

    def coords(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        rel = np.asarray(xy, float) - self.origin
        if self.centre is None:
            left = np.array([-self.direction[1], self.direction[0]])
            return rel @ self.direction, rel @ left
        side = self._side
        r0 = self.origin - self.centre
        q = np.asarray(xy, float) - self.centre
        ang = np.arctan2(r0[0] * q[:, 1] - r0[1] * q[:, 0], q @ r0)  # from the origin, CCW
        return side * ang * self.radius, side * (self.radius - np.linalg.norm(q, axis=1))

    def point(self, along: float) -> tuple[np.ndarray, np.ndarray]:
        """(world xy (2,), unit tangent (2,)) of the axis at ``along``."""
        if self.centre is None:
            return self.origin + along * self.direction, self.direction
        a = self._side * along / self.radius
        c, s_ = math.cos(a), math.sin(a)
        r0 = self.origin - self.centre
        p = self.centre + np.array([c * r0[0] - s_ * r0[1], s_ * r0[0] + c * r0[1]])
        t = np.array([c * self.direction[0] - s_ * self.direction[1],
                      s_ * self.direction[0] + c * self.direction[1]])  # fmt: skip
        return p, t


def fit_road_axis(centres, origin, direction, radius_m=(4.0, 300.0), window=(-10.0, -2.5),
                  max_offset_m: float = math.inf) -> RoadAxis | None:  # fmt: skip
    """The road's axis before its end (a ``RoadAxis``), fitted to the points (n, 2) on the
    road's centre ``window`` [m] along ``direction`` from ``origin`` (the survey passes the
    path flown), refitted once without those 0.5 m off the first fit: a circle
    (algebraic least squares) with a radius in ``radius_m``, else a line; None with fewer
    than 5 points, a residual above 0.4 m RMS or ``origin`` more than ``max_offset_m``
    beside it.
    The end estimate comes from straight sight lines from further back: on a bending end
    (world2: 36 deg in the last 10 m) its direction is off by 25 deg and a straight strip
    would cross the road's edge, so the profile follows the road instead."""
    d = np.asarray(direction, float)
    c = np.asarray(centres, float)
    o = np.asarray(origin, float)
    along = (c - o) @ d
    near = c[(along >= window[0]) & (along <= window[1])]
    if len(near) < 5:
        return None
    for _ in range(2):  # fit, drop the points 0.5 m off it, refit
        axis = _fit_axis(near, o, d, radius_m)
        off = np.abs(axis.coords(near)[1])
        if np.all(off <= 0.5) or (off <= 0.5).sum() < 5:
            break
        near = near[off <= 0.5]
    # A poor fit (a hairpin tighter than the radius range seen as a line) is no axis, nor
    # is one the estimate lies more than ``max_offset_m`` beside (not the road's).
    if (
        float(np.sqrt(np.mean(off**2))) > 0.4
        or abs(float(axis.coords(o[None])[1][0])) > max_offset_m
    ):
        return None
    return axis


def axis_from_view(ridge: np.ndarray, origin, direction) -> RoadAxis | None:
    """The road's axis from the centre lines in view while hovering (``RoadView.ridge``,
    (n, 2) world xy) over the 12 m to 3 m before the first end estimate ``origin``, or None.

    The path flown gives no axis where the road bends tightly in its last 20 m (an arc
    fitted there and carried on to the end goes astray). Hovering near the end, the
    drone sees those last metres itself: the mask's medial axis runs along the road's
    centre up to its end, so a circle (radius 5 m or more) or line fitted there is only
    carried on a few metres. Not nearer the estimate: over the round cap beyond the end
    (the learned mask's estimate lies ~3 m past it) the medial axis wanders. Measured
    where the estimate is, the axis only needs the estimate on the road: within 3 m of it
    (an end found by losing the road just after it lay 1.8 m beside it on seed 9)."""
    if len(ridge) < 5:
        return None
    return fit_road_axis(ridge, origin, direction, radius_m=(5.0, 300.0),
                         window=(-12.0, -3.0), max_offset_m=3.0)  # fmt: skip


def _fit_axis(near, o, d, radius_m) -> RoadAxis:
    """Circle (radius within ``radius_m``) or line through the points (n, 2)."""
    mean = near.mean(axis=0)
    _, vecs = np.linalg.eigh((near - mean).T @ (near - mean))
    tangent = vecs[:, 1] if vecs[:, 1] @ d >= 0 else -vecs[:, 1]
    line = RoadAxis(mean + ((o - mean) @ tangent) * tangent, tangent)
    # circle x^2 + y^2 + D x + E y + F = 0, centred on the points' mean for conditioning
    q = near - mean
    A = np.column_stack([q, np.ones(len(q))])
    sol, *_ = np.linalg.lstsq(A, -(q**2).sum(axis=1), rcond=None)
    cen = -0.5 * sol[:2]
    r2 = float(cen @ cen - sol[2])
    if not radius_m[0] ** 2 <= r2 <= radius_m[1] ** 2:
        return line
    centre, radius = cen + mean, math.sqrt(r2)
    foot = centre + radius * (o - centre) / max(float(np.linalg.norm(o - centre)), 1e-9)
    left = np.array([-(foot - centre)[1], (foot - centre)[0]]) / radius  # CCW tangent
    tangent = left if left @ d >= 0 else -left
    return RoadAxis(foot, tangent, centre, radius)


def end_profile(depth, K, T_world_cam, axis: RoadAxis, cfg: LipConfig, stride: int = 2):
    """(along, z) of the valid depth pixels (every ``stride``-th) within ``cfg.lateral_m``
    of the road ``axis``, world frame [m], for ``along`` in the lip's search range widened
    by the fit sides."""
    h, w = depth.shape
    rays = camera.pixel_rays(K, w, h)[::stride, ::stride]
    z = depth[::stride, ::stride]
    ok = z > 0
    P = camera.transform_points(T_world_cam, rays[ok] * z[ok][:, None])
    along, lateral = axis.coords(P[:, :2])
    lo, hi = cfg.search_m
    keep = (np.abs(lateral) <= cfg.lateral_m) & (along >= lo - cfg.side_m)
    keep &= along < hi + cfg.side_m
    return along[keep], P[keep, 2]


def find_end_step(along, z, cfg: LipConfig) -> tuple[float, float] | None:
    """(position [m] along, drop [m]) of the road's lip in a height profile, or None.

    Bin medians every ``bin_m``; at each candidate x (half-bin steps, outwards from the
    search range's start) a line is fitted to the bins ``side_m`` before and another to
    those after; the drop is the first minus the second at x (slopes and the road's grade
    cancel). The first x whose drop is within [min_m, max_m], ``rough_k`` times the two
    fits' larger RMS residual, and whose fit after it is level (|slope| <=
    ``cap_slope_max``: the cap) starts the edge; the edge is the largest such drop within
    1 m after it. The step's size comes from the profile alone: a flush road has none."""
    lo, hi = cfg.search_m
    side, b = cfg.side_m, cfg.bin_m
    edges = np.arange(lo - side, hi + side + 1e-9, b)
    if len(along) < 100 or len(edges) < 4:
        return None
    idx = np.digitize(along, edges) - 1
    centres = edges[:-1] + b / 2
    med = np.full(len(centres), np.nan)
    order = np.argsort(idx, kind="stable")
    bounds = np.searchsorted(idx[order], np.arange(len(centres) + 1))
    for i in range(len(centres)):
        vals = z[order[bounds[i] : bounds[i + 1]]]
        if len(vals) >= 20:
            med[i] = median(vals)
    good = np.isfinite(med)
    xs, drops, level, rough = [], [], [], []
    for x in np.arange(lo, hi, b / 2):
        L = good & (centres >= x - side) & (centres < x)
        R = good & (centres >= x) & (centres < x + side)
        if L.sum() < 4 or R.sum() < 4:
            continue
        fit_l = np.polyfit(centres[L], med[L], 1)
        fit_r = np.polyfit(centres[R], med[R], 1)
        xs.append(x)
        drops.append(np.polyval(fit_l, x) - np.polyval(fit_r, x))
        level.append(abs(fit_r[0]) <= cfg.cap_slope_max)
        rough.append(max(_rms(med[L] - np.polyval(fit_l, centres[L])),
                         _rms(med[R] - np.polyval(fit_r, centres[R]))))  # fmt: skip
    xs, drops, level, rough = np.array(xs), np.array(drops), np.array(level, bool), np.array(rough)
    ok = level & (drops <= cfg.max_m) & (drops >= cfg.rough_k * rough) & (drops >= cfg.min_m)
    # a road rising onto the level cap bends without a step, yet the two fits beside the
    # bend "drop" (by ~1 cm at 4 %): a step that such a bend explains as well is none
    ok[ok] = [not _bend_explains(centres[good], med[good], x, side, cfg.bend_k) for x in xs[ok]]
    start = np.flatnonzero(ok)
    if len(start) == 0:
        return None
    x0 = xs[start[0]]
    near = (xs >= x0) & (xs <= x0 + 1.0) & ok
    j = int(np.argmax(np.where(near, drops, -np.inf)))
    return float(xs[j]), float(drops[j])


def _bend_explains(c: np.ndarray, m: np.ndarray, x: float, side: float, k: float) -> bool:
    """Whether a concave bend (two lines meeting at a knot anywhere within ``side`` of
    ``x``, the second less steep upwards) fits the bin medians ``m`` at ``c`` (those within
    ``side`` of ``x``) about as well as two lines with a step at ``x``: the step's gain in
    squared residual is under ``k``^2 times the step model's residual variance. Only a
    concave bend reads as a drop between one-sided fits (a road rising onto the level
    cap); a convex one (a road descending onto it) reads as a rise, so it explains no
    drop, however well it fits a lip blurred over a bin."""
    w = np.abs(c - x) < side
    c, m = c[w], m[w]
    left = c < x

    def fit(A):
        sol, *_ = np.linalg.lstsq(A, m, rcond=None)
        return float(np.sum((m - A @ sol) ** 2)), sol

    one = np.ones(len(c))
    step, _ = fit(np.column_stack([one, c - x, left, (c - x) * left]))
    bends = [fit(np.column_stack([one, np.minimum(c - q, 0.0), np.maximum(c - q, 0.0)]))
             for q in np.arange(c[1], c[-2], 0.05)]  # knots between bins too  # fmt: skip
    bend, sol = min(bends, key=lambda b: b[0])
    return bool(sol[1] > sol[2]) and bend - step < k**2 * step / max(len(c) - 4, 1)


def _rms(r: np.ndarray) -> float:
    return float(np.sqrt(np.mean(r**2)))


class RoadEndMeter:
    """The end survey's geometry for the guidance (``control.guidance.EndMeter``): the
    road's axis from the path flown or from the centre lines seen while hovering, the
    height profile of a hover frame along it, and the lip in a profile."""

    def __init__(self, K: np.ndarray, cfg: LipConfig):
        self.K = K
        self.cfg = cfg

    def axis_from_path(self, path: np.ndarray, point, direction) -> RoadAxis | None:
        """The axis of the path flown (n, 2) up to the end estimate ``point``: gentle
        bends only (extrapolated round a tight one the arc goes astray), the estimate
        within 1.5 m of it."""
        return fit_road_axis(path, point, direction, radius_m=(15.0, 300.0),
                             window=(-30.0, 0.0), max_offset_m=1.5)  # fmt: skip

    def axis_from_view(self, ridge: np.ndarray, point, direction) -> RoadAxis | None:
        return axis_from_view(ridge, point, direction)

    def profile(self, frame: SurveyFrame, axis: RoadAxis):
        """(along, z) of a hover frame along ``axis`` (``end_profile``)."""
        return end_profile(frame.depth, self.K, frame.T_world_cam, axis, self.cfg)

    def find_lip(self, along, z) -> tuple[float, float] | None:
        return find_end_step(along, z, self.cfg)
