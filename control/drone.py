"""The drone: a velocity-commanded body and the PD follower that keeps the car in view.

Model (``DroneModel``): state (x, y, z, yaw) and velocity; the velocity follows its
command through a first-order lag (the autopilot's velocity loop) with speed and
acceleration limits, the yaw rate follows its command within a rate limit.

Follower (``follow_command``), horizontally:

    aim      = car_xy + lead * (cos yaw_car, sin yaw_car)
    e_pos    = aim - drone_xy
    e_vel    = v_car - v_drone
    v_cmd    = K1 e_pos + K2 e_vel + v_car + k_acc a_turn   (feed-forwards: the car's
               velocity, and its centripetal acceleration v * yaw_rate over the lag)
    omega    = K3 wrap(yaw_car - yaw_drone)

``lead`` = v_car * lead_s puts the image centre a little ahead of the car, capped so the
car (a disc of ``car_radius_m``) stays ``view_margin_m`` inside the image: the camera
looks straight down, the top of the image points along the drone's forward axis, so
at height h the image covers +-h tan(VFOV/2) forward and +-h tan(HFOV/2) sideways.
Vertically the follower holds a target height above the ground below (capped at 20 m,
the challenge rule): vz = K_z (h_target - h_measured), with h_measured from the depth
image (e.g. a low percentile, so rising terrain or trees make the drone climb).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from uavguide.angles import wrap_angle


def _check(cls_name: str, obj, names: tuple[str, ...], strict: bool = True) -> None:
    for name in names:
        value = getattr(obj, name)
        ok = math.isfinite(value) and (value > 0.0 if strict else value >= 0.0)
        if not ok:
            bound = "> 0" if strict else ">= 0"
            raise ValueError(f"{cls_name}.{name}: must be a finite number {bound}, got {value}")


@dataclass(frozen=True)
class DroneLimits:
    """Drone dynamics limits (a small multirotor with a velocity autopilot)."""

    speed_max: float = 15.0  # [m/s] horizontal speed
    climb_max: float = 3.0  # [m/s] vertical speed
    accel_max: float = 5.0  # [m/s^2] horizontal acceleration
    vert_accel_max: float = 3.0  # [m/s^2]
    yaw_rate_max: float = 1.5  # [rad/s]
    velocity_tau_s: float = 0.3  # [s] lag of the velocity loop
    max_height_m: float = 20.0  # [m] above the ground below (challenge rule)
    max_substep_s: float = 0.01  # [s] integration step

    def __post_init__(self):
        _check("DroneLimits", self, tuple(f for f in self.__dataclass_fields__))


@dataclass(frozen=True)
class CameraView:
    """The downward camera's field of view (the challenge camera by default)."""

    hfov_deg: float = 60.0  # [deg] across the image width (the drone's left-right)
    width: int = 640  # [px]
    height: int = 480  # [px] the image height spans the drone's forward axis

    def __post_init__(self):
        if not 0.0 < self.hfov_deg < 180.0:
            raise ValueError(f"CameraView.hfov_deg: must be in (0, 180), got {self.hfov_deg}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"CameraView.width: size must be > 0, got {self.width}x{self.height}")

    @property
    def tan_half_h(self) -> float:
        return math.tan(math.radians(self.hfov_deg) / 2.0)

    @property
    def tan_half_v(self) -> float:
        return self.tan_half_h * self.height / self.width

    def footprint(self, height_m: float) -> tuple[float, float]:
        """(half forward, half lateral) extent [m] of the image on flat ground at a height."""
        return height_m * self.tan_half_v, height_m * self.tan_half_h


@dataclass(frozen=True)
class FollowerGains:
    """PD follower gains and the view rule."""

    k1: float = 2.0  # [1/s] position error
    k2: float = 0.6  # [1] velocity error (relative to the car)
    k3: float = 2.0  # [1/s] yaw error
    k_z: float = 1.0  # [1/s] height error
    target_height_m: float = 18.0  # [m] above the ground below (teams flew 15-19 m)
    k_acc: float = 0.3  # [s] car centripetal-acceleration feed-forward (~ the velocity lag)
    lead_s: float = 0.3  # [s] aim this far ahead of the car along its velocity
    # [m] radius of the disc kept in view: half the car's diagonal (uavguide.car.PRIUS:
    # 4.5 x 1.8 m, 2.42 m) rounded up to 2.45 m
    car_radius_m: float = 2.45
    view_margin_m: float = 1.0  # [m] kept between the car and the image edge

    def __post_init__(self):
        _check("FollowerGains", self, ("k1", "k3", "k_z", "target_height_m"))
        non_negative = ("k2", "k_acc", "lead_s", "car_radius_m", "view_margin_m")
        _check("FollowerGains", self, non_negative, strict=False)


@dataclass(frozen=True)
class DroneState:
    x: float  # [m]
    y: float  # [m]
    z: float  # [m] world altitude
    yaw: float  # [rad]
    vx: float = 0.0  # [m/s]
    vy: float = 0.0
    vz: float = 0.0
    yaw_rate: float = 0.0  # [rad/s]


@dataclass(frozen=True)
class DroneCommand:
    vx: float  # [m/s] world frame
    vy: float
    vz: float
    yaw_rate: float  # [rad/s]
    aim_x: float  # [m] point the drone is steered above
    aim_y: float
    lead_m: float  # [m] lead used
    height_error: float  # [m] target - measured (0 when not measured)


class DroneModel:
    """Velocity-commanded body; ``step((vx, vy, vz), yaw_rate, dt)`` advances it."""

    def __init__(self, limits: DroneLimits = DroneLimits(), x=0.0, y=0.0, z=18.0, yaw=0.0):
        self.limits = limits
        self.reset(x, y, z, yaw)

    def reset(self, x: float, y: float, z: float, yaw: float) -> None:
        self._p = [float(x), float(y), float(z)]
        self._v = [0.0, 0.0, 0.0]
        self._yaw = wrap_angle(float(yaw))
        self._yaw_rate = 0.0

    @property
    def state(self) -> DroneState:
        (x, y, z), (vx, vy, vz) = self._p, self._v
        return DroneState(x, y, z, self._yaw, vx, vy, vz, self._yaw_rate)

    def _substep(self, vx_c: float, vy_c: float, vz_c: float, h: float) -> None:
        lim = self.limits
        alpha = 1.0 - math.exp(-h / lim.velocity_tau_s)
        dvx, dvy = (vx_c - self._v[0]) * alpha, (vy_c - self._v[1]) * alpha
        dv_xy = math.hypot(dvx, dvy)
        if dv_xy > lim.accel_max * h:
            dvx, dvy = dvx * lim.accel_max * h / dv_xy, dvy * lim.accel_max * h / dv_xy
        dvz = (vz_c - self._v[2]) * alpha
        dvz = max(-lim.vert_accel_max * h, min(lim.vert_accel_max * h, dvz))
        v_old = list(self._v)
        self._v = [v_old[0] + dvx, v_old[1] + dvy, v_old[2] + dvz]
        for i in range(3):
            self._p[i] += 0.5 * (v_old[i] + self._v[i]) * h
        self._yaw = wrap_angle(self._yaw + self._yaw_rate * h)

    def step(self, velocity_cmd, yaw_rate_cmd: float, dt: float) -> DroneState:
        """Hold the world-frame velocity command [m/s] and yaw-rate command [rad/s] for dt [s]."""
        if not dt >= 0.0:
            raise ValueError(f"dt: must be >= 0, got {dt}")
        lim = self.limits
        vx_c, vy_c, vz_c = (float(c) for c in velocity_cmd)
        speed = math.hypot(vx_c, vy_c)
        if speed > lim.speed_max:
            vx_c, vy_c = vx_c * lim.speed_max / speed, vy_c * lim.speed_max / speed
        vz_c = max(-lim.climb_max, min(lim.climb_max, vz_c))
        self._yaw_rate = max(-lim.yaw_rate_max, min(lim.yaw_rate_max, float(yaw_rate_cmd)))
        n = max(1, math.ceil(dt / lim.max_substep_s - 1e-9))
        for _ in range(n):
            self._substep(vx_c, vy_c, vz_c, dt / n)
        return self.state


def max_lead_m(height_m: float, gains: FollowerGains = FollowerGains(), view=CameraView()):
    """Largest forward aim offset [m] that keeps the car disc inside the image with margin."""
    half_forward, _ = view.footprint(height_m)
    return max(0.0, half_forward - gains.car_radius_m - gains.view_margin_m)


def car_in_view(
    drone: DroneState,
    car_x: float,
    car_y: float,
    height_m: float,
    gains: FollowerGains = FollowerGains(),
    view: CameraView = CameraView(),
) -> tuple[bool, float, float]:
    """(inside with margin, forward offset / half extent, left offset / half extent).

    Offsets are of the car centre in the drone's body frame over the image's half
    extents on flat ground ``height_m`` below; |offset| < 1 means the centre is in the image.
    """
    dx, dy = car_x - drone.x, car_y - drone.y
    c, s = math.cos(drone.yaw), math.sin(drone.yaw)
    forward, left = c * dx + s * dy, -s * dx + c * dy  # [m] body frame
    half_f, half_l = view.footprint(height_m)
    pad = gains.car_radius_m + gains.view_margin_m
    inside = abs(forward) + pad <= half_f and abs(left) + pad <= half_l
    return inside, forward / half_f, left / half_l


def follow_command(
    drone: DroneState,
    car,
    gains: FollowerGains = FollowerGains(),
    limits: DroneLimits = DroneLimits(),
    height_above_ground: float | None = None,
    view: CameraView = CameraView(),
) -> DroneCommand:
    """PD command that keeps the drone above (a little ahead of) ``car`` (``.x .y .yaw .v``).

    ``height_above_ground`` [m] is the measured height over the ground below (None: hold
    altitude, e.g. no depth this frame).
    """
    car_yaw, car_v = float(car.yaw), float(car.v)
    c, s = math.cos(car_yaw), math.sin(car_yaw)
    car_vx, car_vy = car_v * c, car_v * s  # [m/s] feed-forward

    height_for_view = gains.target_height_m if height_above_ground is None else height_above_ground
    lead = min(max(car_v, 0.0) * gains.lead_s, max_lead_m(height_for_view, gains, view))
    aim_x, aim_y = float(car.x) + lead * c, float(car.y) + lead * s
    e_pos_x, e_pos_y = aim_x - drone.x, aim_y - drone.y  # [m]
    e_vel_x, e_vel_y = car_vx - drone.vx, car_vy - drone.vy  # [m/s]
    # the car's velocity turns at its yaw rate: a = v * yaw_rate, to the left of its heading
    turn_accel = car_v * float(getattr(car, "yaw_rate", 0.0) or 0.0)  # [m/s^2]
    acc_ff_x, acc_ff_y = -gains.k_acc * turn_accel * s, gains.k_acc * turn_accel * c  # [m/s]
    vx = gains.k1 * e_pos_x + gains.k2 * e_vel_x + car_vx + acc_ff_x
    vy = gains.k1 * e_pos_y + gains.k2 * e_vel_y + car_vy + acc_ff_y

    yaw_error = wrap_angle(car_yaw - drone.yaw)
    yaw_rate = max(-limits.yaw_rate_max, min(limits.yaw_rate_max, gains.k3 * yaw_error))

    h_target = min(gains.target_height_m, limits.max_height_m)  # [m]
    height_error = 0.0
    vz = 0.0
    if height_above_ground is not None and np.isfinite(height_above_ground):
        height_error = h_target - float(height_above_ground)
        vz = max(-limits.climb_max, min(limits.climb_max, gains.k_z * height_error))
    return DroneCommand(vx, vy, vz, yaw_rate, aim_x, aim_y, lead, height_error)
