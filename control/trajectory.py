"""Arc-length cubic-spline path: position, yaw, signed curvature and fast projection.

``Trajectory`` fits a cubic spline through 2-D points on their cumulative chord length,
then re-parameterises it by arc length (the chord-length spline is sampled at points
equally spaced in true arc length, found by Gauss-Legendre integration, and a second
spline is fitted through them), so ``s`` is arc length to ~1e-5 relative error.

Evaluation uses the spline's piecewise-polynomial coefficients on the uniform knot grid
directly (no ``searchsorted``), so a scalar call costs a few microseconds.

Projection onto the path (``project``) starts from a dense sampling of the spline (a
``cKDTree`` for a global search, a slice of the samples for a windowed one around a
hint) and refines with Newton's method on the spline. ``PathProgress`` keeps the hint
between calls so progress along an open road never jumps back, nor across to a nearby
part of the road (hairpins put road parts ~10 m apart that are ~16 m apart along it).

Sign conventions: yaw CCW from +x; curvature > 0 turns left; lateral offset > 0 is left
of the path (looking along increasing s).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.interpolate import CubicSpline, make_smoothing_spline
from scipy.spatial import cKDTree

# A smoothed open path's ends: the circle of each end's curvature, fitted over its last
# END_FIT_M [m] and continued END_REACH_M [m] (points END_STEP_M apart) past it.
END_FIT_M = 8.0
END_REACH_M = 8.0
END_STEP_M = 0.5

# 5-point Gauss-Legendre nodes/weights on [0, 1] for arc-length integration.
_GL_X, _GL_W = np.polynomial.legendre.leggauss(5)
_GL_X = 0.5 * (_GL_X + 1.0)
_GL_W = 0.5 * _GL_W


def _dedupe(points: np.ndarray, min_step: float) -> np.ndarray:
    """Drop points closer than ``min_step`` [m] to the previous kept one."""
    keep = [0]
    last = points[0]
    for i in range(1, len(points)):
        if np.hypot(*(points[i] - last)) >= min_step:
            keep.append(i)
            last = points[i]
    return points[keep]


def _arc_length_table(spline, u: np.ndarray, n_sub: int) -> tuple[np.ndarray, np.ndarray]:
    """(u_fine, s_fine): cumulative arc length of ``spline`` at ``n_sub`` points per interval."""
    u_fine = np.linspace(u[0], u[-1], (len(u) - 1) * n_sub + 1)
    a, b = u_fine[:-1], u_fine[1:]
    nodes = a[:, None] + (b - a)[:, None] * _GL_X[None, :]  # (M, 5)
    d = spline(nodes, 1)  # (M, 5, 2)
    speed = np.hypot(d[..., 0], d[..., 1])
    seg = (b - a) * (speed @ _GL_W)  # (M,)
    return u_fine, np.concatenate([[0.0], np.cumsum(seg)])


def _clean_points(points_xy, closed: bool) -> np.ndarray:
    """Validated (N, 2) points without repeats; a closed path gets its first point appended."""
    pts = np.asarray(points_xy, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"points_xy: expected shape (N, 2), got {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise ValueError("points_xy: contains non-finite values")
    pts = _dedupe(pts, 1e-6)
    if closed and np.hypot(*(pts[-1] - pts[0])) < 1e-6:
        pts = pts[:-1]
    if len(pts) < (4 if closed else 3):
        raise ValueError(f"points_xy: need at least {4 if closed else 3} distinct points")
    return np.vstack([pts, pts[:1]]) if closed else pts


def _chord_lengths(pts: np.ndarray) -> np.ndarray:
    """(N,) cumulative chord length [m] of the points (N, 2), 0 at the first."""
    return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])


def _end_arc(pts: np.ndarray, fit_m: float, reach_m: float, step_m: float) -> np.ndarray:
    """Points every ``step_m`` for ``reach_m`` [m] past the last of ``pts`` (N, 2), along
    the circle of the end's curvature: a parabola fitted in least squares to the points
    within ``fit_m`` of the end (chord length), in the frame of the chord that spans
    them, gives the end's point, heading and curvature."""
    u = _chord_lengths(pts)
    near = pts[u >= u[-1] - fit_m]
    if len(near) < 3:
        near = pts[-3:]
    d = near[-1] - near[0]
    d = d / max(np.hypot(*d), 1e-9)
    n = np.array([-d[1], d[0]])
    x, y = (near - near[-1]) @ d, (near - near[-1]) @ n
    c, b, a = np.polyfit(x, y, 2)  # y = a + b x + c x^2, the end at x = 0
    theta = math.atan(b)
    kappa = 2.0 * c / (1.0 + b * b) ** 1.5
    sigma = np.arange(1, int(math.ceil(reach_m / step_m)) + 1) * step_m
    phi = theta + kappa * sigma
    if abs(kappa) > 1e-9:
        ex, ey = (np.sin(phi) - math.sin(theta)) / kappa, (math.cos(theta) - np.cos(phi)) / kappa
    else:
        ex, ey = sigma * math.cos(theta), sigma * math.sin(theta)
    return near[-1] + np.outer(ex, d) + np.outer(a + ey, n)


def _resample_by_arc_length(spline, u: np.ndarray, knot_spacing: float, bc: str):
    """A new spline through points of ``spline`` equally spaced in its arc length."""
    u_fine, s_fine = _arc_length_table(spline, u, 8)
    total = float(s_fine[-1])
    n_int = max(int(math.ceil(total / knot_spacing)), 8 if bc == "periodic" else 3)
    s_knots = np.linspace(0.0, total, n_int + 1)
    knot_pts = spline(np.interp(s_knots, s_fine, u_fine))
    if bc == "periodic":
        knot_pts[-1] = knot_pts[0]
    return CubicSpline(s_knots, knot_pts, bc_type=bc), s_knots


class Trajectory:
    """Arc-length parameterised cubic spline through ``points_xy`` (N, 2) [m].

    Args:
        points_xy: (N, 2) path points in order (N >= 3 open, >= 4 closed).
        closed: periodic path (a loop); ``s`` then wraps modulo ``length``.
        knot_spacing: spacing [m] of the arc-length knots of the final spline.
        sample_spacing: spacing [m] of the dense samples used to seed projection.
        smoothing: ``lam`` of scipy's ``make_smoothing_spline`` for noisy points of an
            open path (x(u), y(u) smoothed separately on chord length u); 0 interpolates
            exactly. Curvature is a second derivative: 5 cm of noise on points 0.5 m apart
            makes the interpolated curvature useless (speed profile ~2.6x slower); lam = 1
            brings it back to within 0.02 1/m RMS while moving the line < 6 cm. A smoothed
            path keeps the curvature its points show at its ends (``_end_arc``), so a
            road that ends in a bend is driven as a bend to its last metre.
    """

    def __init__(
        self,
        points_xy,
        closed: bool = False,
        knot_spacing: float = 0.5,
        sample_spacing: float = 0.1,
        smoothing: float = 0.0,
    ):
        if not knot_spacing > 0.0:
            raise ValueError(f"knot_spacing: must be > 0, got {knot_spacing}")
        if not sample_spacing > 0.0:
            raise ValueError(f"sample_spacing: must be > 0, got {sample_spacing}")
        if not smoothing >= 0.0:
            raise ValueError(f"smoothing: must be >= 0, got {smoothing}")
        if smoothing > 0.0 and closed:
            raise ValueError("smoothing: only open paths can be smoothed")
        self.closed = bool(closed)
        pts = _clean_points(points_xy, self.closed)
        bc = "periodic" if self.closed else "not-a-knot"

        # 1) spline on cumulative chord length u
        u = _chord_lengths(pts)
        if smoothing > 0.0:
            # the smoothing spline is a natural one: its curvature falls to zero at its
            # ends. Fitted through the ends' circles, continued ``END_REACH_M`` past them,
            # and kept between them, the path holds a bend's curvature to its ends.
            head = _end_arc(pts[::-1], END_FIT_M, END_REACH_M, END_STEP_M)[::-1]
            tail = _end_arc(pts, END_FIT_M, END_REACH_M, END_STEP_M)
            steps = END_STEP_M * np.arange(1, len(tail) + 1)
            u_ext = np.concatenate([-steps[::-1], u, u[-1] + steps])
            ext = np.vstack([head, pts, tail])
            sx = make_smoothing_spline(u_ext, ext[:, 0], lam=smoothing)
            sy = make_smoothing_spline(u_ext, ext[:, 1], lam=smoothing)
            u_d = np.linspace(0.0, u[-1], max(len(u), int(u[-1] / 0.25) + 2))
            spline = CubicSpline(u_d, np.column_stack([sx(u_d), sy(u_d)]), bc_type=bc)
            u = u_d
        else:
            spline = CubicSpline(u, pts, bc_type=bc)

        # 2) re-parameterise by arc length: knots equally spaced in true arc length; the
        # second pass makes |dr/ds| = 1 to ~1e-7
        u_knots = u
        for _ in range(2):
            spline, u_knots = _resample_by_arc_length(spline, u_knots, knot_spacing, bc)
        h = u_knots[1] - u_knots[0]
        self.length = float(u_knots[-1])  # [m]
        self._spline = spline
        self._h = float(h)  # [m] uniform knot spacing
        self._n_int = len(u_knots) - 1
        self._knots = u_knots
        self._coef = np.ascontiguousarray(spline.c)  # (4, n_int, 2)
        # the same coefficients as Python lists for the scalar fast path: per interval
        # [cx3, cx2, cx1, cx0, cy3, cy2, cy1, cy0]
        self._coef_list = self._coef.transpose(1, 2, 0).reshape(self._n_int, 8).tolist()

        # dense samples for projection seeds
        n_dense = max(int(math.ceil(self.length / sample_spacing)), 16)
        self._ds_dense = self.length / n_dense  # [m]
        self._s_dense = np.linspace(0.0, self.length, n_dense + 1)
        if self.closed:
            self._s_dense = self._s_dense[:-1]
        self._p_dense = self.position(self._s_dense)  # (M, 2)
        self._tree = cKDTree(self._p_dense)

    # ------------------------------------------------------------------ evaluation
    def _wrap_s(self, s):
        s = np.asarray(s, dtype=float)
        if self.closed:
            return np.mod(s, self.length)
        return np.clip(s, 0.0, self.length)

    def _eval(self, s, order: int):
        """Derivatives 0..order of r(s), each (..., 2), from the polynomial coefficients."""
        s = self._wrap_s(s)
        idx = np.minimum((s / self._h).astype(np.intp), self._n_int - 1)
        t = (s - self._knots[idx])[..., None]
        c = self._coef[:, idx]  # (4, ..., 2)
        out = [((c[0] * t + c[1]) * t + c[2]) * t + c[3]]
        if order >= 1:
            out.append((3.0 * c[0] * t + 2.0 * c[1]) * t + c[2])
        if order >= 2:
            out.append(6.0 * c[0] * t + 2.0 * c[1])
        return out

    def _eval_scalar(self, s: float):
        """(x, y, dx, dy, ddx, ddy) at one ``s`` in pure Python (~1 us)."""
        s = s % self.length if self.closed else min(max(s, 0.0), self.length)
        i = min(int(s / self._h), self._n_int - 1)
        t = s - i * self._h
        ax, bx, cx, dx, ay, by, cy, dy = self._coef_list[i]
        return (
            ((ax * t + bx) * t + cx) * t + dx,
            ((ay * t + by) * t + cy) * t + dy,
            (3.0 * ax * t + 2.0 * bx) * t + cx,
            (3.0 * ay * t + 2.0 * by) * t + cy,
            6.0 * ax * t + 2.0 * bx,
            6.0 * ay * t + 2.0 * by,
        )

    def frame_scalar(self, s: float) -> tuple[float, float, float, float]:
        """(x, y, yaw, curvature) at one ``s`` as floats: the per-tick fast path."""
        x, y, dx, dy, ddx, ddy = self._eval_scalar(float(s))
        speed = math.hypot(dx, dy)
        return x, y, math.atan2(dy, dx), (dx * ddy - dy * ddx) / speed**3

    def position(self, s) -> np.ndarray:
        """(..., 2) path point [m] at arc length ``s`` (clamped to the ends when open)."""
        return self._eval(s, 0)[0]

    def tangent(self, s) -> np.ndarray:
        """(..., 2) unit tangent at ``s``."""
        d1 = self._eval(s, 1)[1]
        return d1 / np.linalg.norm(d1, axis=-1, keepdims=True)

    def yaw(self, s):
        """Path heading [rad] at ``s``, in (-pi, pi]."""
        d1 = self._eval(s, 1)[1]
        return np.arctan2(d1[..., 1], d1[..., 0])

    def curvature(self, s):
        """Signed curvature [1/m] at ``s`` (> 0 turns left)."""
        _, d1, d2 = self._eval(s, 2)
        cross = d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0]
        return cross / np.hypot(d1[..., 0], d1[..., 1]) ** 3

    def frame(self, s):
        """(position (..., 2), yaw, curvature) at ``s`` in one evaluation."""
        p, d1, d2 = self._eval(s, 2)
        speed = np.hypot(d1[..., 0], d1[..., 1])
        cross = d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0]
        return p, np.arctan2(d1[..., 1], d1[..., 0]), cross / speed**3

    def sample(self, ds: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
        """(s (M,), points (M, 2)) every ~``ds`` [m] from start to end."""
        n = max(int(math.ceil(self.length / ds)), 1)
        s = np.linspace(0.0, self.length, n + 1)
        return s, self.position(s)

    # ------------------------------------------------------------------ projection
    def _seed_global(self, q: np.ndarray) -> np.ndarray:
        _, i = self._tree.query(q)
        return self._s_dense[i]

    def _seed_window(self, q: np.ndarray, s_hint: float, back: float, ahead: float) -> float:
        """Dense-sample seed for one point searched only in [s_hint - back, s_hint + ahead]."""
        m = len(self._s_dense)
        lo = int(math.floor((s_hint - back) / self._ds_dense))
        hi = int(math.ceil((s_hint + ahead) / self._ds_dense)) + 1
        if self.closed and (lo < 0 or hi > m):
            idx = np.arange(lo, hi) % m
            d = self._p_dense[idx] - q
            return float(self._s_dense[idx[int(np.argmin(np.einsum("ij,ij->i", d, d)))]])
        lo, hi = max(lo, 0), max(min(hi, m), max(lo, 0) + 1)
        if lo >= m:
            lo, hi = m - 1, m
        d = self._p_dense[lo:hi] - q
        return float(self._s_dense[lo + int(np.argmin(np.einsum("ij,ij->i", d, d)))])

    def _refine(self, q: np.ndarray, s0, iters: int = 3):
        """Newton on f(s) = (r(s) - q) . r'(s) = 0, kept within one dense step of the seed."""
        s = np.asarray(s0, dtype=float)
        lo, hi = s - self._ds_dense, s + self._ds_dense
        if not self.closed:
            lo, hi = np.maximum(lo, 0.0), np.minimum(hi, self.length)
        for _ in range(iters):
            p, d1, d2 = self._eval(s, 2)
            diff = p - q
            f = np.sum(diff * d1, axis=-1)
            fp = np.sum(d1 * d1, axis=-1) + np.sum(diff * d2, axis=-1)
            step = np.where(fp > 1e-9, f / np.where(fp > 1e-9, fp, 1.0), 0.0)
            s = np.clip(s - step, lo, hi)
        return s

    def _refine_scalar(self, qx: float, qy: float, s: float, iters: int = 3):
        """Scalar Newton refinement; returns (s, lateral)."""
        lo, hi = s - self._ds_dense, s + self._ds_dense
        if not self.closed:
            lo, hi = max(lo, 0.0), min(hi, self.length)
        for _ in range(iters):
            x, y, dx, dy, ddx, ddy = self._eval_scalar(s)
            ex, ey = x - qx, y - qy
            f = ex * dx + ey * dy
            fp = dx * dx + dy * dy + ex * ddx + ey * ddy
            if fp > 1e-9:
                s = min(max(s - f / fp, lo), hi)
        x, y, dx, dy, _, _ = self._eval_scalar(s)
        lateral = (dx * (qy - y) - dy * (qx - x)) / math.hypot(dx, dy)
        if self.closed:
            s = s % self.length
        return s, lateral

    def _project_local(self, x: float, y: float, s_hint: float, window) -> tuple[float, float]:
        back, ahead = window
        q = np.array([x, y])
        s_seed = s_hint
        for _ in range(5):
            s0 = self._seed_window(q, s_seed, back, ahead)
            rel = s0 - s_seed
            if self.closed:
                rel = (rel + 0.5 * self.length) % self.length - 0.5 * self.length
            at_end = not self.closed and (s0 <= 0.0 or s0 >= self.length - 0.5 * self._ds_dense)
            if at_end or -back + self._ds_dense < rel < ahead - self._ds_dense:
                break
            s_seed = s0  # best sample on the window's edge: slide the window
        return self._refine_scalar(x, y, s0)

    def _lateral(self, q: np.ndarray, s):
        p, d1 = self._eval(s, 1)
        diff = q - p
        cross = d1[..., 0] * diff[..., 1] - d1[..., 1] * diff[..., 0]
        return cross / np.hypot(d1[..., 0], d1[..., 1])

    def project(self, x, y, s_hint=None, window: tuple[float, float] = (2.0, 6.0)):
        """Nearest path point of (x, y): returns (s [m], lateral [m], +left).

        Without ``s_hint`` the whole path is searched (vectorised over arrays of points).
        With a scalar ``s_hint`` only [s_hint - window[0], s_hint + window[1]] is
        searched, which keeps the answer on the local part of the road; if the best
        sample lies on the window's edge the window slides (up to 4 times).
        """
        if s_hint is not None:
            if np.ndim(x) != 0 or np.ndim(y) != 0:
                raise ValueError("project: s_hint needs a single point (x, y)")
            return self._project_local(float(x), float(y), float(s_hint), window)
        q = np.stack(np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float)), axis=-1)
        s = self._refine(q, self._seed_global(q))
        if self.closed:
            s = np.mod(s, self.length)
        lateral = self._lateral(q, s)
        if np.ndim(s) == 0:
            return float(s), float(lateral)
        return s, lateral


class PathProgress:
    """Progress along a path that moves only locally (windowed projection).

    ``update(x, y)`` projects the point within [s - back, s + ahead] of the previous
    answer, so on an open road the estimate never jumps across a hairpin to a parallel
    part. ``progress`` is the running maximum of s: it never decreases.
    """

    def __init__(
        self,
        trajectory: Trajectory,
        s0: float | None = 0.0,
        window: tuple[float, float] = (2.0, 6.0),
    ):
        if window[0] < 0.0 or window[1] <= 0.0:
            raise ValueError(f"window: need back >= 0 and ahead > 0 [m], got {window}")
        self.trajectory = trajectory
        self.window = window
        self.s = s0  # [m] last projection, None = not yet located
        self.progress = 0.0 if s0 is None else float(s0)  # [m] never decreases
        self.lateral = 0.0  # [m]

    def update(self, x: float, y: float) -> tuple[float, float]:
        """(s, lateral) of (x, y) near the previous s; updates ``progress``."""
        s, lat = self.trajectory.project(x, y, s_hint=self.s, window=self.window)
        self.s, self.lateral = s, lat
        self.progress = max(self.progress, s)
        return s, lat

    @property
    def done(self) -> bool:
        """The end of an open path has been reached."""
        return not self.trajectory.closed and self.progress >= self.trajectory.length - 1e-6
