"""What the winter drone knows of its own pose: its GNSS/INS estimate, moved into the
map's frame by registering its depth frames to the summer terrain.

The map (and the terrain beside it) is in the SUMMER estimate's frame; the winter drone's
GNSS/INS has errors of its own (another day: ``datasets.sensors.PoseEstimator`` with
``flight="winter"``). With ``localisation="map"`` every ``registration_every``-th camera
frame's whole view is registered to the terrain (``perception.map_filter.MapLocaliser``:
a height-map registration, ``perception.map_localise``, seeded by the estimate, fused in
a Kalman filter of the offset map-minus-estimate), and every pose the loop decides on is the
estimate moved by the filtered offset. Between registrations the offset is carried by
dead reckoning (``perception.map_filter.DeadReckoning``): the GNSS/INS estimate's wander
is its change less the motion its velocity estimate and the gyro integrate. A frame is
measured a tick after it is taken: it is placed, and registered, with the offset as it
stood when it was taken (``frame_transform``, ``register``; docs/LOCALISATION.md "A
frame's offset"). ``localisation="gnss"`` (the ablation) uses the GNSS/INS estimate as
if it were in the map's frame. With ``ideal`` sensors both flights' estimates are the
truth, so the map's frame is the world's: nothing is registered.
"""

from __future__ import annotations

import logging
from collections import deque

import numpy as np

from uavguide.control.drone import DroneState
from uavguide.datasets.sensors import PoseEstimator
from uavguide.perception import camera

log = logging.getLogger(__name__)

LOCALISATIONS = ("map", "gnss")
# RUN2/registrations.csv: per registration its time, whether it was fused, the frame's
# offset (map minus estimate), the filter's after it, the GNSS/INS position it started from
REGISTRATION_COLUMNS = (
    "t", "accepted", "dx", "dy", "dz", "dyaw", "filter_dx", "filter_dy", "filter_dz",
    "filter_dyaw", "gnss_x", "gnss_y", "n_points", "rmse_m", "search_m", "coarse_cost",
    "second_cost", "second_m",
)  # fmt: skip


class DroneNavigation:
    """The drone's navigation state: ``update`` after each step of the (true) drone draws
    the GNSS/INS estimate; ``state`` and ``pose`` are the estimate in the map's frame;
    ``frame_transform`` places a frame taken at an earlier pose estimate in the map's
    frame; ``register`` fuses a whole frame's depth with the terrain."""

    def __init__(self, cfg, terrain=None):
        self.estimator = PoseEstimator(cfg.sensors.sensor_profile(), cfg.sensors.seed, "winter")
        self.every = cfg.registration_every
        self.localiser = None
        self.dead_reckoning = None  # between registrations: the velocity estimate and gyro
        self.mode = "gnss" if self.estimator.profile.exact else cfg.localisation
        if self.mode == "map" and terrain is None:  # the commands check for the file first
            log.warning("localisation 'map' without a summer terrain: GNSS/INS only")
            self.mode = "gnss"
        if self.mode == "map":
            from uavguide.perception.map_filter import DeadReckoning, MapLocaliser

            self.localiser = MapLocaliser(terrain, cfg.registration)
            p = self.estimator.profile  # the velocity estimate's error model (its spec)
            self.dead_reckoning = DeadReckoning(p.sigma_v_mps, p.tau_v_s)
        elif cfg.localisation == "map":
            log.info("ideal sensors: both flights' estimates are exact, nothing to register")
        self.gnss_pose: camera.Pose | None = None  # the GNSS/INS estimate now
        self.pose: camera.Pose | None = None  # ... in the map's frame
        self._state: DroneState | None = None
        self._velocity = (0.0, 0.0, 0.0)  # [m/s] the GNSS/INS velocity estimate now
        self._yaw_rate = 0.0  # [rad/s] the gyro's
        self.registrations = 0  # tried
        self.registered = 0  # accepted
        self.register_s = 0.0  # [s] wall time of the registrations
        self.records: list[tuple] = []  # per registration, ``REGISTRATION_COLUMNS``
        # the offset's dead-reckoning steps of the last second, (t [s] each ends at, its
        # change (4,)): a frame is measured a tick after it is taken, when the offset has
        # moved on
        self._steps: deque = deque()

    def update(self, t: float, true_state: DroneState) -> None:
        """The estimate at ``t`` [s] of a drone truly in ``true_state`` (the simulator's
        side: the one place the loop hands the truth over)."""
        d = true_state
        self.gnss_pose = self.estimator.estimate(camera.Pose(d.x, d.y, d.z, 0.0, 0.0, d.yaw), t)
        self._velocity = self.estimator.velocity((d.vx, d.vy, d.vz))
        self._yaw_rate = d.yaw_rate  # the gyro's: its error is negligible at these rates
        if self.dead_reckoning is not None:
            step = self.dead_reckoning.step(t, self.gnss_pose, self._velocity, self._yaw_rate)
            before = self.localiser.x.copy()
            self.localiser.advance(t, step)
            self._steps.append((float(t), self.localiser.x - before))
            while self._steps[0][0] < t - 1.0:
                self._steps.popleft()
        self._to_map()

    def _to_map(self) -> None:
        """The pose and state in the map's frame: the GNSS/INS estimate moved by the
        offset filtered so far."""
        g = self.gnss_pose
        p = g if self.localiser is None else self.localiser.correct(g)
        self.pose = p
        self._state = DroneState(p.x, p.y, p.z, p.yaw, *self._velocity, self._yaw_rate)

    @property
    def state(self) -> DroneState:
        """The drone's state as it knows it (map frame; velocity from GNSS/INS)."""
        return self._state

    def flown(self, command_v) -> tuple[float, float, float]:
        """The velocity [m/s] the drone truly flies for a command (its autopilot's side)."""
        return self.estimator.flown(command_v)

    def registration_due(self, frame_index: int) -> bool:
        """Whether camera frame ``frame_index`` is registered (its whole view rendered for
        it: ``camera.DroneCamera``)."""
        return self.localiser is not None and frame_index % self.every == 0

    def _since(self, t_frame: float) -> np.ndarray:
        """(4,) the dead reckoning the offset took on after ``t_frame`` [s]."""
        out = np.zeros(4)
        for t, delta in self._steps:
            if t > t_frame + 1e-9:
                out += delta
        return out

    def frame_transform(self, gnss_pose: camera.Pose, t_frame: float):
        """T_world_cam (4, 4) in the map's frame of a frame taken at ``t_frame`` [s] from the
        GNSS/INS estimate ``gnss_pose``: the offset as it stood then (the filtered one
        less the dead reckoning since; the estimate's own wander over a 20 Hz tick is
        4 cm with the ``gnss`` profile, and would be read as the car's motion)."""
        T = camera.world_from_camera(gnss_pose)
        if self.localiser is None:
            return T
        return self.localiser.correct_transform(T, since=self._since(t_frame))

    def register(self, t: float, depth, K, gnss_pose: camera.Pose) -> bool:
        """Register a whole frame taken at ``t`` [s] from the GNSS/INS estimate
        ``gnss_pose`` to the terrain and fuse it; True when accepted."""
        reg = self.localiser.update(t, depth, K, camera.world_from_camera(gnss_pose),
                                    since=self._since(t))  # fmt: skip
        self.registrations += 1
        self.registered += bool(reg.accepted)
        self.register_s += reg.time_ms / 1e3
        self.records.append((t, float(reg.accepted), *reg.offset, *self.localiser.offset,
                             gnss_pose.x, gnss_pose.y, reg.n_points, reg.rmse_m, reg.search_m,
                             reg.coarse_cost, reg.second_cost, reg.second_m))  # fmt: skip
        if not reg.accepted:
            log.debug("t=%.2f s registration refused: %s", t, reg.reason)
        self._to_map()  # now, with the new offset
        return bool(reg.accepted)

    def summary(self) -> dict:
        """The run's localisation figures for the metrics."""
        out = {"localisation": self.mode, "registrations": self.registrations,
               "registrations_accepted": self.registered,
               "registration_rate": (self.registered / self.registrations
                                     if self.registrations else None),
               "register_ms": (1e3 * self.register_s / self.registrations
                               if self.registrations else None)}  # fmt: skip
        if self.localiser is not None:
            dx, dy, dz, dyaw = self.localiser.offset
            out["final_offset"] = {"dx_m": dx, "dy_m": dy, "dz_m": dz, "dyaw_rad": dyaw}
            out["filter_restarts"] = self.localiser.resets
        return out
