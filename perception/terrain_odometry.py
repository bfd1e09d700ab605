"""The summer flight's own consistency: each map frame registered to the frames just before it.

A GNSS/INS position error is a slow bias plus a wander that, at a first-order Gauss-Markov
process's short time scales, moves by sigma * sqrt(2 dt / tau) a step (the ``gnss``
profile: ~0.1 m in the 0.3 s between map frames, 0.5 m in the ~4 s a spot stays in view,
and 1.5 times that in height). Laid down with that estimate, one spot's frames disagree by
decimetres and the terrain and the map blur; the winter drone then registers its frames to
a blurred terrain and reads metre-sized shifts along the road out of it.

``TerrainOdometry`` keeps the summer map's frame locally rigid: it registers each map frame
(``perception.map_localise.register_frame``, the winter's height-map method) to the
terrain of the last ``window`` map frames (``TerrainBuilder.recent``), each laid at its
corrected pose, and filters the offset map-frame-minus-estimate with the winter's Kalman
filter (``MapLocaliser``). Between map frames the offset is carried by dead reckoning
(``DeadReckoning``: the estimate's wander is its change less what the velocity estimate
and the gyro integrate), and it relaxes to zero with ``follow_tau_s``: the map's frame is
the estimate's at the first frame, follows the GNSS/INS over tens of seconds, and is rigid
over the seconds a spot stays in view. The map keeps the estimate's absolute error
(``centerline_error_mean_m``); what it loses is the jitter between neighbouring frames,
which is what the winter registration needs. Every pose the summer flight decides on, the
map's frames and the terrain are the estimate moved by the offset.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from uavguide.perception import camera
from uavguide.perception.map_localise import (
    DeadReckoning,
    LocaliserConfig,
    MapLocaliser,
    Registration,
)
from uavguide.perception.terrain import TerrainBuilder


def _consecutive() -> LocaliserConfig:
    # A frame against the frames just before it: the same ground seen 0.3-3 s earlier, so
    # the fit is good to a few cm (floors at that), and the offset moves by ~0.1 m a frame
    # at most (a small search). The offset itself wanders as far as the GNSS/INS does
    # (several sigma over a long flight): the gate on it is wide, the filter's innovation
    # gate does the work. sigma / tau are the profile's (``odometry_filter``).
    return LocaliserConfig(search_m=1.0, meas_floor_xy_m=0.05, meas_floor_z_m=0.03,
                           meas_floor_yaw_deg=0.3, gate_m=8.0, gate_yaw_deg=8.0,
                           overlap_only=True)  # fmt: skip


@dataclass(frozen=True)
class OdometryConfig:
    """The summer self-registration's knobs."""

    window: int = 8  # [map frames] the local terrain: ~2.4 s at 3.3 Hz, 14 m at 6 m/s
    # [s] the map's frame follows the GNSS/INS on time scales beyond this (the offset's
    # relaxation), and the registrations and dead reckoning within it: a spot stays in view
    # ~2.5 s, and dead reckoning alone drifts ~0.45 m in 10 s (the ``gnss`` profile's
    # velocity error), so the frame is rigid where it is seen and keeps GNSS's absolute error
    follow_tau_s: float = 10.0
    min_frames: int = 2  # [map frames] in the window before a frame is registered
    registration: LocaliserConfig = field(default_factory=_consecutive)

    def __post_init__(self):
        if self.window < 1:
            raise ValueError(f"OdometryConfig.window = {self.window!r}: must be >= 1")
        if not self.follow_tau_s > 0:
            raise ValueError(f"OdometryConfig.follow_tau_s = {self.follow_tau_s!r}: must be > 0")
        if not 1 <= self.min_frames <= self.window:
            raise ValueError(f"OdometryConfig.min_frames = {self.min_frames!r}: must be in "
                             f"[1, window = {self.window}]")  # fmt: skip


def odometry_filter(config: LocaliserConfig, sigma_xy_m: float, sigma_z_m: float,
                    sigma_yaw_deg: float, tau_s: float) -> LocaliserConfig:  # fmt: skip
    """``config`` with its process model set to one GNSS/INS error of these sizes (the
    drone's own sensor specification; floors keep a zero sigma usable)."""
    return dataclasses.replace(config, sigma_xy_m=max(sigma_xy_m, 1e-3),
                               sigma_z_m=max(sigma_z_m, 1e-3),
                               sigma_yaw_deg=max(sigma_yaw_deg, 1e-3),
                               tau_s=max(tau_s, 1e-3))  # fmt: skip


class TerrainOdometry:
    """Registers map frames to the recent terrain and filters the offset (module docstring).

    ``register(t, depth, K, T_world_cam_est, builder)`` before the frame is added to
    ``builder``; ``correct`` / ``correct_transform`` move estimates into the map's frame."""

    def __init__(self, config: OdometryConfig, filter_config: LocaliserConfig,
                 dead_reckoning: DeadReckoning | None = None):  # fmt: skip
        self.config = config
        self.localiser = MapLocaliser(None, filter_config, start_known=True)
        self.dead_reckoning = dead_reckoning  # None: the filter's random walk between frames
        self.records: list[tuple] = []  # per registration: t, accepted, its and the filter's offset
        self.register_s = 0.0  # [s] wall time of the registrations

    @property
    def offset(self) -> tuple[float, float, float, float]:
        return self.localiser.offset

    @property
    def registration_rate(self) -> float:
        return self.localiser.registration_rate

    def register(self, t: float, depth: np.ndarray, K: np.ndarray, T_world_cam_est: np.ndarray,
                 builder: TerrainBuilder) -> Registration | None:  # fmt: skip
        """Registers the frame taken at ``t`` [s] from the estimate ``T_world_cam_est`` to
        the last ``window`` frames of ``builder`` and fuses it; None while the window holds
        fewer than ``min_frames`` frames (the offset is then only predicted)."""
        loc = self.localiser
        if builder.frames < self.config.min_frames:
            loc.predict(t)
            return None
        loc.terrain = builder.recent(self.config.window)
        reg = loc.update(t, depth, K, T_world_cam_est)
        self.register_s += reg.time_ms / 1e3
        self.records.append((t, float(reg.accepted), *reg.offset, *loc.offset))
        return reg

    def propagate(self, t: float, pose_est: camera.Pose, v_est, yaw_rate: float) -> None:
        """Every tick: the offset carried to ``t`` [s] by the velocity estimate and the gyro
        (``DeadReckoning``), so the GNSS/INS wander between map frames does not reach the
        map's frame; without dead reckoning, nothing (the next registration predicts)."""
        if self.dead_reckoning is None:
            return
        self.localiser.advance(t, self.dead_reckoning.step(t, pose_est, v_est, yaw_rate))

    def correct(self, pose_est: camera.Pose) -> camera.Pose:
        return self.localiser.correct(pose_est)

    def correct_transform(self, T_world_cam_est: np.ndarray) -> np.ndarray:
        return self.localiser.correct_transform(T_world_cam_est)

    def summary(self) -> dict:
        """The flight's self-registration figures for the metrics."""
        loc = self.localiser
        n = loc.updates
        return {"registrations": n, "registrations_accepted": loc.accepted,
                "registration_rate": loc.registration_rate if n else None,
                "register_ms": 1e3 * self.register_s / n if n else None}  # fmt: skip
