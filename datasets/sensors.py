"""The drone's own pose estimate (GNSS/INS), the simulator's side: one place where it is made.

Both loops ask a ``PoseEstimator`` for the drone's pose as its navigation filter would
report it; every decision reads that estimate, and the true pose only renders the frames
and scores the run. A ``SensorProfile`` gives each error's size and correlation time:

- ``ideal``: the truth, exactly (the reference; depth keeps its stereo noise).
- ``sitl``: PX4's EKF2 in a Gazebo SITL run (a few dm horizontal, slow).
- ``gnss``: a standalone GNSS receiver with an INS (~1 m horizontal, slow bias), and a
  launch pad placed by hand: up to 1 m and 5 deg off the road's start.

Each error is a first-order Gauss-Markov process, discretised exactly for any step dt:
``e_{k+1} = e_k * exp(-dt/tau) + sqrt(1 - exp(-2 dt/tau)) * sigma * n_k``, n_k ~ N(0, 1),
started from its stationary distribution N(0, sigma^2); tau = 0 is white noise. Summer
and winter are different days: each ``flight`` draws its own errors from the same seed
(``numpy.random.SeedSequence`` children), so the map's frame (the summer estimate's) and
the winter drone's differ by the two days' errors. docs/SENSING.md has the numbers and
their sources.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from uavguide.angles import wrap_angle
from uavguide.perception import camera

FLIGHTS = ("summer", "winter")  # each flight's index is its SeedSequence spawn key


@dataclass(frozen=True)
class SensorProfile:
    """One navigation filter's error model: 1-sigma per axis and Gauss-Markov correlation
    time of each error (tau 0: white), and the launch pad's placement error."""

    name: str
    sigma_xy_m: float = 0.0  # [m] per horizontal axis
    tau_xy_s: float = 0.0  # [s]
    sigma_z_m: float = 0.0  # [m]
    tau_z_s: float = 0.0  # [s]
    sigma_yaw_deg: float = 0.0  # [deg]
    tau_yaw_s: float = 0.0  # [s]
    sigma_tilt_deg: float = 0.0  # [deg] roll and pitch, each
    tau_tilt_s: float = 0.0  # [s]
    sigma_v_mps: float = 0.0  # [m/s] per velocity axis
    tau_v_s: float = 0.0  # [s]
    launch_xy_m: float = 0.0  # [m] the launch pad lies up to this far from the road's start
    launch_yaw_deg: float = 0.0  # [deg] and is turned up to this much off the road's direction

    @property
    def exact(self) -> bool:
        """No error at all: the estimate is the truth."""
        return not any((self.sigma_xy_m, self.sigma_z_m, self.sigma_yaw_deg,
                        self.sigma_tilt_deg, self.sigma_v_mps, self.launch_xy_m,
                        self.launch_yaw_deg))  # fmt: skip

    def sigmas(self) -> np.ndarray:
        """(9,) 1-sigma of the error vector (x, y, z [m], roll, pitch, yaw [rad], vx, vy,
        vz [m/s])."""
        tilt, yaw = math.radians(self.sigma_tilt_deg), math.radians(self.sigma_yaw_deg)
        xy, z, v = self.sigma_xy_m, self.sigma_z_m, self.sigma_v_mps
        return np.array([xy, xy, z, tilt, tilt, yaw, v, v, v])

    def taus(self) -> np.ndarray:
        """(9,) [s] correlation time of each error, in ``sigmas``' order."""
        xy, z, t, y, v = self.tau_xy_s, self.tau_z_s, self.tau_tilt_s, self.tau_yaw_s, self.tau_v_s
        return np.array([xy, xy, z, t, t, y, v, v, v])


PROFILES = {
    # The simulator's exact pose: today's reference figures.
    "ideal": SensorProfile("ideal"),
    # PX4 EKF2 in Gazebo SITL: its simulated GNSS feeds a filter that holds the position to
    # a few dm (DESIGN.md section 2); the horizontal error wanders on GNSS's slow time
    # scale (tau 60 s). Vertical from the simulated barometer and GNSS, yaw from the
    # simulated magnetometer, tilt from the accelerometers: the numbers. The
    # correlation times the issue leaves open are chosen: height and yaw drift as slowly
    # as the position, tilt errors settle in ~10 s, velocity errors in ~1 s.
    "sitl": SensorProfile(
        "sitl",
        sigma_xy_m=0.3,
        tau_xy_s=60.0,
        sigma_z_m=0.5,
        tau_z_s=60.0,
        sigma_yaw_deg=0.5,
        tau_yaw_s=60.0,
        sigma_tilt_deg=0.2,
        tau_tilt_s=10.0,
        sigma_v_mps=0.05,
        tau_v_s=1.0,
    ),  # fmt: skip
    # A standalone GNSS receiver with an INS: ~0.5-1.5 m horizontal with a slow bias (tau
    # ~60 s; EKF2_GPS_P_NOISE and ArduPilot's EK3_POSNE_M_NSE default to 0.5 m, the
    # receiver's own error is about twice that: 1 m an axis); GNSS's vertical error is
    # about 1.5 times its horizontal; the launch pad is put down by hand near the road's
    # start.
    "gnss": SensorProfile(
        "gnss",
        sigma_xy_m=1.0,
        tau_xy_s=60.0,
        sigma_z_m=1.5,
        tau_z_s=60.0,
        sigma_yaw_deg=1.0,
        tau_yaw_s=60.0,
        sigma_tilt_deg=0.3,
        tau_tilt_s=10.0,
        sigma_v_mps=0.1,
        tau_v_s=1.0,
        launch_xy_m=1.0,
        launch_yaw_deg=5.0,
    ),  # fmt: skip
}


def profile(name: str) -> SensorProfile:
    """The profile named ``name``; ValueError naming the known ones otherwise."""
    if name not in PROFILES:
        raise ValueError(f"sensor profile {name!r}: expected one of {', '.join(PROFILES)}")
    return PROFILES[name]


@dataclass(frozen=True)
class SensorsConfig:
    """The config section ``sensors``: the profile and the seed of its error draws."""

    profile: str = "sitl"  # "ideal" | "sitl" | "gnss"
    seed: int = 0  # every flight draws its own errors from it (see ``PoseEstimator``)
    # [m] > 0: the profile's horizontal sigma replaced (the GNSS sweep, docs/SENSING.md)
    sigma_xy_m: float = 0.0
    # [deg] set: the profile's roll and pitch sigma replaced, 0 included (what the tilt
    # error costs, docs/SENSING.md); None: the profile's
    sigma_tilt_deg: float | None = None

    def __post_init__(self):
        if self.profile not in PROFILES:
            raise ValueError(f"sensors.profile={self.profile!r}: must be one of "
                             f"{', '.join(PROFILES)}")  # fmt: skip
        if not self.sigma_xy_m >= 0:
            raise ValueError(f"sensors.sigma_xy_m={self.sigma_xy_m!r}: must be >= 0 "
                             "(0: the profile's)")  # fmt: skip
        if self.sigma_tilt_deg is not None and not self.sigma_tilt_deg >= 0:
            raise ValueError(f"sensors.sigma_tilt_deg={self.sigma_tilt_deg!r}: must be >= 0 "
                             "(or unset: the profile's)")  # fmt: skip

    def sensor_profile(self) -> SensorProfile:
        """The profile, with ``sigma_xy_m`` and ``sigma_tilt_deg`` in place of its own
        when set."""
        p = PROFILES[self.profile]
        if self.sigma_xy_m > 0:
            p = dataclasses.replace(p, name=f"{p.name}@{self.sigma_xy_m:g}m",
                                    sigma_xy_m=float(self.sigma_xy_m))  # fmt: skip
        if self.sigma_tilt_deg is not None:
            p = dataclasses.replace(p, name=f"{p.name}@tilt{self.sigma_tilt_deg:g}deg",
                                    sigma_tilt_deg=float(self.sigma_tilt_deg))  # fmt: skip
        return p


def gauss_markov_step(e: np.ndarray, dt: float, sigma: np.ndarray, tau: np.ndarray,
                      n: np.ndarray) -> np.ndarray:  # fmt: skip
    """The exact discretisation of dx = -x/tau dt + sigma sqrt(2/tau) dW over ``dt`` [s]:
    e * a + sqrt(1 - a^2) * sigma * n with a = exp(-dt/tau) (0 for white noise, tau = 0)."""
    with np.errstate(divide="ignore"):
        a = np.where(tau > 0, np.exp(-dt / np.where(tau > 0, tau, 1.0)), 0.0)
    return e * a + np.sqrt(1.0 - a * a) * sigma * n


class PoseEstimator:
    """The drone's GNSS/INS estimate over one ``flight`` ("summer" | "winter").

    ``estimate(true_pose, t)`` advances the errors to ``t`` [s] (non-decreasing) and returns
    the estimated pose; ``velocity(true_v)`` is the velocity estimate at that time;
    ``launch_pose`` places the launch pad. ``ideal`` returns the truth itself and draws
    nothing.
    """

    def __init__(self, sensor_profile: SensorProfile | str, seed: int, flight: str):
        if flight not in FLIGHTS:
            raise ValueError(f"flight {flight!r}: expected one of {FLIGHTS}")
        p = profile(sensor_profile) if isinstance(sensor_profile, str) else sensor_profile
        self.profile, self.flight = p, flight
        walk, launch = np.random.SeedSequence(int(seed), spawn_key=(FLIGHTS.index(flight),)).spawn(
            2
        )
        self.rng = np.random.default_rng(walk)
        self.sigma, self.tau = p.sigmas(), p.taus()
        self.error = np.zeros(9)  # (x, y, z, roll, pitch, yaw, vx, vy, vz) estimate - truth
        self.t: float | None = None  # [s] the time the errors are at
        # the launch pad: uniform over the disc of radius launch_xy_m, yaw uniform
        g = np.random.default_rng(launch)
        r = p.launch_xy_m * math.sqrt(g.uniform()) if p.launch_xy_m > 0 else 0.0
        bearing = g.uniform(-math.pi, math.pi)
        dyaw = math.radians(p.launch_yaw_deg) * g.uniform(-1.0, 1.0)
        self.launch_offset = (r * math.cos(bearing), r * math.sin(bearing), dyaw)  # [m, m, rad]

    def launch_pose(self, x: float, y: float, z: float, yaw: float) -> tuple:
        """(x, y, z, yaw) of the drone's launch for a pad meant at the road's start
        (``x, y, z, yaw``): moved by ``launch_offset`` (the truth; the drone knows only
        its estimate of it)."""
        dx, dy, dyaw = self.launch_offset
        if dx == 0.0 and dy == 0.0 and dyaw == 0.0:
            return x, y, z, yaw
        return x + dx, y + dy, z, wrap_angle(yaw + dyaw)

    def advance(self, t: float) -> None:
        """The errors at ``t`` [s]: drawn stationary at the first call, then stepped."""
        if self.profile.exact:
            return
        if self.t is None:
            self.error = self.sigma * self.rng.standard_normal(9)
        elif t > self.t:
            self.error = gauss_markov_step(self.error, t - self.t, self.sigma, self.tau,
                                           self.rng.standard_normal(9))  # fmt: skip
        elif t < self.t - 1e-9:
            raise ValueError(f"pose estimate asked for t={t} s after t={self.t} s")
        self.t = t if self.t is None else max(self.t, t)

    def estimate(self, true_pose: camera.Pose, t: float) -> camera.Pose:
        """The estimated pose at ``t`` [s] of a drone truly at ``true_pose``."""
        if self.profile.exact:
            return true_pose
        self.advance(t)
        ex, ey, ez, er, ep, eyaw = self.error[:6]
        p = true_pose
        return camera.Pose(p.x + ex, p.y + ey, p.z + ez, p.roll + er, p.pitch + ep,
                           wrap_angle(p.yaw + eyaw))  # fmt: skip

    def velocity(self, true_v) -> tuple[float, float, float]:
        """The velocity estimate [m/s] (world frame) now of a drone truly at ``true_v``."""
        vx, vy, vz = (float(v) for v in true_v)
        if self.profile.exact:
            return vx, vy, vz
        evx, evy, evz = self.error[6:]
        return vx + evx, vy + evy, vz + evz

    def flown(self, command_v) -> tuple[float, float, float]:
        """The velocity [m/s] the drone truly flies for a world-frame velocity command: its
        autopilot holds the velocity ESTIMATE at the command (the simulator's side)."""
        vx, vy, vz = (float(v) for v in command_v)
        if self.profile.exact:
            return vx, vy, vz
        evx, evy, evz = self.error[6:]
        return vx - evx, vy - evy, vz - evz
