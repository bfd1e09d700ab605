"""The map offset over time: the Kalman filter that fuses registrations, and dead reckoning.

``MapLocaliser`` filters the offset (dx, dy, dz, dyaw) between the GNSS/INS and the map
frames (``perception/map_localise.py`` has the convention and the registration): Kalman,
one Gauss-Markov state per component matching the GNSS bias's tau. It registers a frame
about its prediction, gates the fix against it (Mahalanobis), and when registrations keep
failing says so in the log, widens its gate and keeps the prediction: the offset then
relaxes to zero (GNSS/INS alone) with the bias's correlation time, its variance growing to
the prior. Fixes gated out in a row that agree with each other restart it from the prior
(the filter held a wrong fix). ``DeadReckoning`` carries the offset between registrations
from the drone's velocity estimate and gyro. docs/LOCALISATION.md, "The filter".
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import replace as _replace

import numpy as np

from uavguide.angles import wrap_angle
from uavguide.perception import camera
from uavguide.perception.map_localise import (
    LocaliserConfig,
    Registration,
    offset_transform,
    register_frame,
)
from uavguide.perception.terrain import TerrainMap

log = logging.getLogger(__name__)


class MapLocaliser:
    """Kalman filter of the offset (dx, dy, dz, dyaw) between the GNSS/INS estimate and the
    map frame (``perception.map_localise``): ``update`` registers a frame about the prediction and
    fuses it, ``correct`` moves a pose estimate into the map frame."""

    def __init__(self, terrain: TerrainMap | None, config: LocaliserConfig | None = None,
                 start_known: bool = False):  # fmt: skip
        """``config``: None for ``LocaliserConfig()``. ``start_known``: the offset is exactly
        zero at the first update (a frame defined by the estimate itself), not the
        stationary prior. ``terrain`` may be replaced between updates (the same frame, more
        of it seen)."""
        config = LocaliserConfig() if config is None else config
        self.terrain = terrain
        self.config = config
        c = config
        self._q = np.array([c.sigma_xy_m, c.sigma_xy_m, c.sigma_z_m,
                            math.radians(c.sigma_yaw_deg)]) ** 2  # fmt: skip
        self._r_floor = np.array([c.meas_floor_xy_m, c.meas_floor_xy_m, c.meas_floor_z_m,
                                  math.radians(c.meas_floor_yaw_deg)]) ** 2  # fmt: skip
        self.x = np.zeros(4)  # offset: dx, dy, dz [m], dyaw [rad]
        self.P = np.diag(self._q) * (0.0 if start_known else 1.0)  # (4, 4) its covariance
        self.t: float | None = None  # [s] time of the state
        self.updates = 0  # registrations tried
        self.accepted = 0  # registrations fused
        self.fail_streak = 0  # failed (refused or gated out) in a row
        self.resets = 0  # restarts from fixes that agreed with each other, not the filter
        # innovations of the last fixes gated out in a row (as many as a restart looks at)
        self._gated: deque[np.ndarray] = deque(maxlen=max(int(self.config.reset_after), 1))
        self.last: Registration | None = None

    @property
    def offset(self) -> tuple[float, float, float, float]:
        return tuple(float(v) for v in self.x)

    @property
    def registration_rate(self) -> float:
        """Share of the registrations tried that were fused (0 before any)."""
        return self.accepted / self.updates if self.updates else 0.0

    @property
    def failing(self) -> bool:
        """True while registrations keep failing: the gate is wide and GNSS/INS leads."""
        return self.fail_streak >= self.config.fail_streak

    def predict(self, t: float) -> None:
        """Gauss-Markov step to time ``t`` [s]: the offset relaxes to 0 with tau, its
        variance towards the prior."""
        if self.t is not None and t > self.t:
            phi = math.exp(-(t - self.t) / self.config.tau_s)
            self.x = phi * self.x
            self.P = phi**2 * self.P + (1.0 - phi**2) * np.diag(self._q)
        if self.t is None or t > self.t:
            self.t = float(t)

    def propagate(self, t: float, delta, var) -> None:
        """Dead reckoning to ``t`` [s]: the offset moves by ``delta`` (dx, dy, dz [m], dyaw
        [rad], ``DeadReckoning.step``: the GNSS/INS estimate's wander the velocity estimate
        and the gyro see) and its variance grows by ``var``; it still relaxes to zero with
        tau, its variance kept within the stationary prior. Used every tick in place of
        ``predict``'s random walk, which the wander would otherwise have to be."""
        self.x = self.x + np.asarray(delta, float)
        self.x[3] = wrap_angle(self.x[3])
        self.P = self.P + np.diag(np.asarray(var, float))
        if self.t is not None and t > self.t:
            phi = math.exp(-(t - self.t) / self.config.tau_s)
            self.x = phi * self.x
            self.P = phi**2 * self.P
        if self.t is None or t > self.t:
            self.t = float(t)
        d = np.sqrt(np.minimum(np.diag(self.P), self._q) / np.maximum(np.diag(self.P), 1e-30))
        self.P = d[:, None] * self.P * d[None, :]

    def advance(self, t: float, step) -> None:
        """To ``t`` [s] by a ``DeadReckoning.step`` result, or by ``predict`` when it is None
        (the first tick, nothing integrated yet)."""
        if step is None:
            self.predict(t)
        else:
            self.propagate(t, *step)

    def search_radius_m(self) -> float:
        """[m] coarse search half-width: 3 sigma of the predicted (dx, dy), at least 0.5 m."""
        sd = math.sqrt(max(self.P[0, 0], self.P[1, 1]))
        return float(np.clip(3.0 * sd + 0.25, 0.5, self.config.search_m))

    def update(self, t: float, depth: np.ndarray, K: np.ndarray,
               T_world_cam_est: np.ndarray, since=None) -> Registration:  # fmt: skip
        """Predicts to ``t``, registers the frame about the prediction, gates and fuses it;
        the Registration says whether it was fused and why not. ``since`` (4,): how far
        the state has moved (dead reckoning, relaxation) since the frame was taken (None:
        not at all): the frame is registered about the offset it was taken with, and its
        offset, moved on by ``since``, is fused into the state now."""
        lag = np.zeros(4) if since is None else np.asarray(since, float)
        self.predict(t)
        yaw_sigma = math.sqrt(self.P[3, 3]) if self.config.yaw_prior else None
        cfg = self.config
        if cfg.tilt and (self.accepted == 0 or self.failing):
            # no roll and pitch before the first fix or while failing: a wide search about
            # an unknown offset is for the shift, and two more free angles let a frame
            # over little relief fit a wrong one
            cfg = _replace(cfg, tilt=False)
        reg = register_frame(depth, K, T_world_cam_est, self.terrain, cfg,
                             seed_offset=self.x - lag, search_m=self.search_radius_m(),
                             yaw_sigma=yaw_sigma)  # fmt: skip
        if reg.accepted:
            reg = self._fuse(reg, lag)
        else:
            self._gated.clear()  # a refused registration breaks the row
        self.updates += 1
        self._count(reg)
        self.last = reg
        return reg

    def _fuse(self, reg: Registration, lag: np.ndarray) -> Registration:
        R = np.diag(self._r_floor)
        if reg.covariance is not None and np.all(np.isfinite(reg.covariance)):
            R = np.diag(np.maximum(np.diag(reg.covariance), self._r_floor))
        y = np.array(reg.offset) + lag - self.x
        y[3] = wrap_angle(y[3])
        S = self.P + R
        d2 = float(y @ np.linalg.solve(S, y))
        gate = self.config.gate_chi2 * (self.config.gate_widen if self.failing else 1.0)
        if d2 > gate:
            self._gated.append(y)
            if not self._agreeing():
                why = f"outlier: Mahalanobis^2 {d2:.1f} > gate {gate:.1f}"
                return _replace(reg, accepted=False, reason=why)
            log.warning("t=%.2f s: map registration: %d fixes in a row agree with each other, "
                        "not with the filter (%.2f m off): the filter restarts from the prior",
                        self.t, len(self._gated), float(np.linalg.norm(y[:2])))  # fmt: skip
            self.resets += 1
            self.P = np.diag(self._q)
            S = self.P + R
        self._gated.clear()
        G = self.P @ np.linalg.inv(S)
        self.x = self.x + G @ y
        self.x[3] = wrap_angle(self.x[3])
        self.P = (np.eye(4) - G) @ self.P
        self.P = 0.5 * (self.P + self.P.T)
        return reg

    def _agreeing(self) -> bool:
        """The last ``reset_after`` fixes were all gated out and their innovations (xy) lie
        within ``reset_spread_m`` of their mean."""
        n = int(self.config.reset_after)
        if n <= 0 or len(self._gated) < n:
            return False
        y = np.array(self._gated)[:, :2]
        return bool(
            np.max(np.linalg.norm(y - y.mean(axis=0), axis=1)) <= self.config.reset_spread_m
        )

    def _count(self, reg: Registration) -> None:
        if reg.accepted:
            self.accepted += 1
            if self.failing:
                log.info("map registration recovered after %d failures: offset "
                         "(%.2f, %.2f, %.2f) m, %.2f deg", self.fail_streak,
                         *self.x[:3], math.degrees(self.x[3]))  # fmt: skip
            self.fail_streak = 0
            return
        self.fail_streak += 1
        if self.fail_streak == self.config.fail_streak:
            log.warning("map registration failing: %d in a row (last: %s); gate widened "
                        "x%.0f, falling back to GNSS/INS", self.fail_streak, reg.reason,
                        self.config.gate_widen)  # fmt: skip

    def correct(self, pose_est: camera.Pose) -> camera.Pose:
        """The drone pose estimate moved into the map frame (the offset added)."""
        dx, dy, dz, dyaw = self.x
        return camera.Pose(pose_est.x + dx, pose_est.y + dy, pose_est.z + dz,
                           pose_est.roll, pose_est.pitch,
                           float(wrap_angle(pose_est.yaw + dyaw)))  # fmt: skip

    def correct_transform(self, T_world_cam_est: np.ndarray, since=None) -> np.ndarray:
        """A camera (or body) 4x4 world transform moved into the map frame: turned by dyaw
        about the vertical through its own position, then shifted. ``since`` (4,): as in
        ``update``, for a transform estimated before the state's time: the offset it was
        estimated with is the state's less ``since``."""
        x = self.x if since is None else self.x - np.asarray(since, float)
        return offset_transform(T_world_cam_est, x)


class DeadReckoning:
    """The offset's change between ticks from the drone's inertial side.

    The offset map-minus-estimate moves when the GNSS/INS estimate wanders: between two
    ticks the estimate moves by the drone's motion plus its error's change, while the
    velocity estimate (its own, smaller error) and the gyro integrate the motion alone. So
    the offset changes by -(estimate's change - integrated motion), known to the velocity
    error's integral (variance ``sigma_v^2 tau_v`` a second: between the short-time
    ``(sigma_v dt)^2`` and the long-run ``2 sigma_v^2 tau_v``) and the gyro's
    (``gyro_sigma_dps^2`` a second)."""

    def __init__(self, sigma_v_mps: float, tau_v_s: float, gyro_sigma_dps: float = 0.01):
        self.var_v = max(sigma_v_mps, 1e-3) ** 2 * max(tau_v_s, 1e-3)  # [m^2/s]
        self.var_yaw = math.radians(gyro_sigma_dps) ** 2  # [rad^2/s]
        self._last: tuple | None = None

    def step(self, t: float, pose_est: camera.Pose, v_est, yaw_rate: float):
        """(delta (4,), var (4,)) of the offset since the last call, or None at the first
        (``pose_est``: the GNSS/INS pose now; ``v_est`` its velocity estimate [m/s], the
        motion integrated by the trapezoid rule; ``yaw_rate`` the gyro's mean rate [rad/s]
        over the interval that ends now)."""
        now = (float(t), np.array([pose_est.x, pose_est.y, pose_est.z]), float(pose_est.yaw),
               np.asarray(v_est, float), float(yaw_rate))  # fmt: skip
        last, self._last = self._last, now
        if last is None or now[0] <= last[0]:
            return None
        dt = now[0] - last[0]
        moved = now[1] - last[1] - 0.5 * (now[3] + last[3]) * dt  # the estimate's wander
        turned = wrap_angle(now[2] - last[2] - now[4] * dt)
        delta = np.array([-moved[0], -moved[1], -moved[2], -turned])
        var = np.array([self.var_v, self.var_v, self.var_v, self.var_yaw]) * dt
        return delta, var
