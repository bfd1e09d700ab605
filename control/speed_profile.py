"""Speed profiles along a trajectory and the physical minimum time of a road.

Two laws:

- ``seed_profile``: the seed's law as written, pointwise in the radius R = 1/|kappa|:
  v = sqrt(a * R**(R - 12)) for R < 15 m, v = sqrt(a * R**1.1) above, clamped to the cap.
  (As written it collapses on tight bends: R = 6 m gives 6**-6, v ~ 0.01 m/s, and it
  jumps at R = 15 m; kept for comparison only.)
- ``physical_profile`` (the default): v(s) <= min(cap, sqrt(a_lat_max / |kappa(s)|)),
  then a backward pass (braking limit) and a forward pass (acceleration limit) over arc
  length. In v^2 the passes are exact cumulative minima: with w = v^2,
  backward  w_i = min_{j >= i} (w_j + 2 a_brake (s_j - s_i)),
  forward   w_i = min_{j <= i} (w_j + 2 a_accel (s_i - s_j)),
  so between samples v^2 changes linearly in s (constant acceleration) and every limit
  holds exactly at and between samples.

``time_min_s`` is the time of the physical profile with the REFERENCE limits (cap 9.72
m/s, lateral 4.0, accel 2.5, brake 4.0 m/s^2) from standstill at s = 0 to s = length,
with the end speed free (the car crosses the finish line).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Literal

import numpy as np

from .trajectory import Trajectory


@dataclass(frozen=True)
class SpeedLimits:
    """Speed-profile limits; the defaults are the REFERENCE limits (a Prius, dry road)."""

    cap: float = 9.72  # [m/s] 35 km/h, the challenge's speed rule
    a_lat_max: float = 4.0  # [m/s^2] lateral acceleration
    a_accel: float = 2.5  # [m/s^2] longitudinal acceleration
    a_brake: float = 4.0  # [m/s^2] braking (a positive number)

    def __post_init__(self):
        for name in ("cap", "a_lat_max", "a_accel", "a_brake"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"SpeedLimits.{name}: must be a finite number > 0, got {value}")


REFERENCE_LIMITS = SpeedLimits()


@dataclass(frozen=True)
class SpeedProfile:
    """Speed along arc length: samples ``s`` (M,) [m] and ``v`` (M,) [m/s]."""

    s: np.ndarray  # (M,) [m], increasing
    v: np.ndarray  # (M,) [m/s]
    kind: str = "physical"

    def __post_init__(self):
        s, v = np.asarray(self.s, dtype=float), np.asarray(self.v, dtype=float)
        if s.ndim != 1 or s.shape != v.shape or len(s) < 2:
            raise ValueError(f"SpeedProfile.s: s and v must be equal 1-D arrays, got {s.shape}")
        if np.any(np.diff(s) <= 0.0):
            raise ValueError("SpeedProfile.s: must be strictly increasing")
        if np.any(v < 0.0) or not np.all(np.isfinite(v)):
            raise ValueError("SpeedProfile.v: must be finite and >= 0")

    @cached_property
    def _v2(self) -> np.ndarray:
        return np.asarray(self.v, dtype=float) ** 2

    @cached_property
    def _a_seg(self) -> np.ndarray:
        return 0.5 * np.diff(self._v2) / np.diff(self.s)  # (M - 1,) [m/s^2]

    def speed(self, s):
        """Profile speed [m/s] at ``s`` (linear in v^2 between samples)."""
        return np.sqrt(np.interp(s, self.s, self._v2))

    def accel(self, s):
        """Profile acceleration dv/dt = d(v^2)/ds / 2 [m/s^2] at ``s`` (piecewise constant)."""
        i = np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(self._a_seg) - 1)
        return self._a_seg[i]

    @property
    def time_s(self) -> float:
        """Time [s] to drive the whole profile."""
        return profile_time(self.s, self.v)


def _grid(trajectory: Trajectory, ds: float) -> np.ndarray:
    if not ds > 0.0:
        raise ValueError(f"ds: must be > 0, got {ds}")
    n = max(int(math.ceil(trajectory.length / ds)), 1)
    return np.linspace(0.0, trajectory.length, n + 1)


def lateral_speed_limit(curvature, limits: SpeedLimits = REFERENCE_LIMITS) -> np.ndarray:
    """min(cap, sqrt(a_lat_max / |kappa|)) [m/s]."""
    k = np.abs(np.asarray(curvature, dtype=float))
    with np.errstate(divide="ignore"):
        v_lat = np.sqrt(limits.a_lat_max / k)
    return np.minimum(limits.cap, v_lat)


def limit_accelerations(
    s: np.ndarray,
    v_max: np.ndarray,
    a_accel: float,
    a_brake: float,
    v_start: float | None = 0.0,
    v_end: float | None = None,
) -> np.ndarray:
    """Largest v <= v_max with |dv/dt| within the limits (exact backward/forward passes).

    ``v_start`` / ``v_end`` [m/s] pin the first / last speed (None = free).
    """
    s = np.asarray(s, dtype=float)
    w = np.asarray(v_max, dtype=float) ** 2
    if v_end is not None:
        w[-1] = min(w[-1], v_end**2)
    if v_start is not None:
        w[0] = min(w[0], v_start**2)
    # backward pass (braking): w_i = min_{j>=i}(w_j + 2 a_b s_j) - 2 a_b s_i
    g = w + 2.0 * a_brake * s
    w = np.minimum.accumulate(g[::-1])[::-1] - 2.0 * a_brake * s
    # forward pass (acceleration): w_i = min_{j<=i}(w_j - 2 a_a s_j) + 2 a_a s_i
    g = w - 2.0 * a_accel * s
    w = np.minimum.accumulate(g) + 2.0 * a_accel * s
    return np.sqrt(np.maximum(w, 0.0))


def physical_profile(
    trajectory: Trajectory,
    limits: SpeedLimits = REFERENCE_LIMITS,
    ds: float = 0.25,
    v_start: float | None = 0.0,
    v_end: float | None = None,
) -> SpeedProfile:
    """The default profile: lateral limit, then braking and acceleration passes."""
    s = _grid(trajectory, ds)
    v_max = lateral_speed_limit(trajectory.curvature(s), limits)
    v = limit_accelerations(s, v_max, limits.a_accel, limits.a_brake, v_start, v_end)
    return SpeedProfile(s=s, v=v, kind="physical")


def seed_profile(
    trajectory: Trajectory,
    limits: SpeedLimits = REFERENCE_LIMITS,
    ds: float = 0.25,
    a: float | None = None,
    v_min: float = 0.0,
) -> SpeedProfile:
    """The seed's pointwise law (see the module doc); ``a`` defaults to ``a_lat_max``.

    ``v_min`` [m/s] floors the speed (0 = the law as written, which nearly stops the
    car on bends under ~10 m radius).
    """
    a = limits.a_lat_max if a is None else a
    if not a > 0.0:
        raise ValueError(f"a: must be > 0, got {a}")
    s = _grid(trajectory, ds)
    with np.errstate(divide="ignore", over="ignore"):
        r = 1.0 / np.abs(trajectory.curvature(s))  # [m], inf on a straight
        v_tight = np.sqrt(a * np.power(np.minimum(r, 15.0), np.minimum(r, 15.0) - 12.0))
        v_wide = np.sqrt(a * np.power(r, 1.1))
    v = np.where(r < 15.0, v_tight, v_wide)
    v = np.clip(v, v_min, limits.cap)
    return SpeedProfile(s=s, v=v, kind="seed")


def speed_profile(
    trajectory: Trajectory,
    kind: Literal["physical", "seed"] = "physical",
    limits: SpeedLimits = REFERENCE_LIMITS,
    ds: float = 0.25,
) -> SpeedProfile:
    """Profile of the named law."""
    if kind == "physical":
        return physical_profile(trajectory, limits, ds)
    if kind == "seed":
        return seed_profile(trajectory, limits, ds)
    raise ValueError(f"kind: expected 'physical' or 'seed', got {kind!r}")


def profile_time(s, v) -> float:
    """Time [s] along samples (s, v), exact where v^2 is linear in s between samples.

    Each segment takes 2 ds / (v_i + v_{i+1}); a segment with both speeds 0 is infinite.
    """
    s = np.asarray(s, dtype=float)
    v = np.asarray(v, dtype=float)
    if s.shape != v.shape or s.ndim != 1 or len(s) < 2:
        raise ValueError(
            f"profile_time: s and v must be equal 1-D arrays, got {s.shape}, {v.shape}"
        )
    ds = np.diff(s)
    v_sum = v[:-1] + v[1:]
    if np.any((v_sum <= 0.0) & (ds > 0.0)):
        return math.inf
    return float(np.sum(np.where(ds > 0.0, 2.0 * ds / np.where(v_sum > 0.0, v_sum, 1.0), 0.0)))


def time_min_s(trajectory: Trajectory, limits: SpeedLimits = REFERENCE_LIMITS, ds: float = 0.1):
    """Physical minimum time [s] of the road: the physical profile from standstill at
    s = 0 to the end (end speed free), with the reference limits unless told otherwise."""
    return physical_profile(trajectory, limits, ds=ds, v_start=0.0, v_end=None).time_s
