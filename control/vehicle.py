"""Kinematic bicycle model of the car (Prius parameters).

The model integrates the rear axle, whose velocity points along the body (no slip), and
reports the chassis-centre pose, the pose every other part of the project uses:

    rear axle:  x_r' = v_r cos(yaw),  y_r' = v_r sin(yaw),  yaw' = v_r tan(delta) / L
    centre:     (x, y) = (x_r, y_r) + l_r (cos yaw, sin yaw)
    speeds:     v (centre) = v_r / cos(beta),  tan(beta) = l_r tan(delta) / L

so the rear axle turns on a circle of radius exactly L / tan(delta). The steering
follows its command through a first-order lag with a rate limit and saturates at
``max_steer``; the speed integrates the commanded acceleration, clamped to the
accel / brake limits, and never goes negative (no reversing). Each sub-step of at most
``max_substep_s`` moves the rear axle along the exact arc of constant curvature.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from uavguide import car
from uavguide.angles import wrap_angle


@dataclass(frozen=True)
class VehicleParams:
    """Car geometry (default: ``uavguide.car.PRIUS``) and actuator limits."""

    wheelbase: float = car.PRIUS.wheelbase_m  # [m] L
    front_axle: float = car.PRIUS.front_axle_m  # [m] front axle ahead of the centre (l_f)
    rear_axle: float = car.PRIUS.rear_axle_m  # [m] rear axle behind the centre (l_r)
    track: float = car.PRIUS.track_m  # [m]
    max_steer: float = car.PRIUS.max_steer_rad  # [rad] road-wheel angle limit
    steer_rate_max: float = 1.0  # [rad/s] road-wheel rate (~15:1 ratio, 860 deg/s at the wheel)
    steer_tau_s: float = 0.1  # [s] first-order lag of the steering actuator
    accel_max: float = 2.5  # [m/s^2] drive limit
    brake_max: float = 6.0  # [m/s^2] braking capability (positive)
    max_substep_s: float = 0.01  # [s] integration step (100 Hz)

    def __post_init__(self):
        positive = (
            "wheelbase",
            "front_axle",
            "rear_axle",
            "track",
            "max_steer",
            "steer_rate_max",
            "accel_max",
            "brake_max",
            "max_substep_s",
        )
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"VehicleParams.{name}: must be a finite number > 0, got {value}")
        if not (math.isfinite(self.steer_tau_s) and self.steer_tau_s >= 0.0):
            raise ValueError(f"VehicleParams.steer_tau_s: must be >= 0, got {self.steer_tau_s}")
        if abs(self.front_axle + self.rear_axle - self.wheelbase) > 1e-6:
            raise ValueError(
                f"VehicleParams.wheelbase: {self.wheelbase} m must equal front_axle + rear_axle"
                f" = {self.front_axle + self.rear_axle} m"
            )
        if self.max_steer >= math.pi / 2:
            raise ValueError(f"VehicleParams.max_steer: must be < pi/2 rad, got {self.max_steer}")


PRIUS = VehicleParams()


@dataclass(frozen=True)
class VehicleState:
    """Chassis-centre pose and motion of the car."""

    x: float  # [m]
    y: float  # [m]
    yaw: float  # [rad], (-pi, pi]
    v: float  # [m/s] chassis-centre speed
    steer: float = 0.0  # [rad] actual road-wheel angle
    yaw_rate: float = 0.0  # [rad/s]


def turning_radius(steer: float, params: VehicleParams = PRIUS) -> float:
    """Radius [m] of the rear axle's circle, L / tan(delta) (signed, +left; inf straight)."""
    t = math.tan(steer)
    return math.inf if t == 0.0 else params.wheelbase / t


def front_axle_position(x: float, y: float, yaw: float, params: VehicleParams = PRIUS):
    """(x, y) [m] of the front axle centre for a chassis-centre pose."""
    return x + params.front_axle * math.cos(yaw), y + params.front_axle * math.sin(yaw)


class BicycleModel:
    """Kinematic bicycle; ``step(cmd_steer, cmd_accel, dt)`` advances it (sub-steps <= 10 ms)."""

    def __init__(
        self,
        params: VehicleParams = PRIUS,
        x: float = 0.0,
        y: float = 0.0,
        yaw: float = 0.0,
        v: float = 0.0,
        steer: float = 0.0,
    ):
        self.params = params
        self.reset(x, y, yaw, v, steer)

    def reset(self, x: float, y: float, yaw: float, v: float = 0.0, steer: float = 0.0) -> None:
        """Place the car: chassis-centre pose, centre speed [m/s], road-wheel angle [rad]."""
        p = self.params
        if v < 0.0:
            raise ValueError(f"v: must be >= 0 (no reversing), got {v}")
        self._yaw = wrap_angle(float(yaw))
        self._xr = float(x) - p.rear_axle * math.cos(self._yaw)
        self._yr = float(y) - p.rear_axle * math.sin(self._yaw)
        self._v = float(v)
        self._steer = max(-p.max_steer, min(p.max_steer, float(steer)))
        self.time_s = 0.0

    def _beta_cos(self, steer: float) -> float:
        p = self.params
        return 1.0 / math.hypot(1.0, p.rear_axle * math.tan(steer) / p.wheelbase)

    @property
    def state(self) -> VehicleState:
        p = self.params
        c, s = math.cos(self._yaw), math.sin(self._yaw)
        v_r = self._v * self._beta_cos(self._steer)
        return VehicleState(
            x=self._xr + p.rear_axle * c,
            y=self._yr + p.rear_axle * s,
            yaw=self._yaw,
            v=self._v,
            steer=self._steer,
            yaw_rate=v_r * math.tan(self._steer) / p.wheelbase,
        )

    @property
    def rear_axle_xy(self) -> tuple[float, float]:
        return self._xr, self._yr

    def _substep(self, cmd_steer: float, accel: float, h: float) -> None:
        p = self.params
        # steering: first-order lag towards the (saturated) command, then the rate limit
        if p.steer_tau_s > 0.0:
            target = self._steer + (cmd_steer - self._steer) * (1.0 - math.exp(-h / p.steer_tau_s))
        else:
            target = cmd_steer
        max_change = p.steer_rate_max * h  # [rad]
        steer_old = self._steer
        self._steer = steer_old + max(-max_change, min(max_change, target - steer_old))
        steer_mid = 0.5 * (steer_old + self._steer)
        # speed: constant acceleration over the sub-step, stopping at 0
        v_old = self._v
        v_new = max(0.0, v_old + accel * h)
        if v_new == 0.0 and accel < 0.0:
            dist_c = 0.5 * v_old * v_old / -accel if v_old > 0.0 else 0.0  # [m] stops within h
        else:
            dist_c = 0.5 * (v_old + v_new) * h  # [m] travelled by the centre
        self._v = v_new
        # rear axle: exact arc of curvature tan(delta) / L
        dist_r = dist_c * self._beta_cos(steer_mid)  # [m]
        dyaw = dist_r * math.tan(steer_mid) / p.wheelbase  # [rad]
        yaw0 = self._yaw
        if abs(dyaw) > 1e-9:
            radius = dist_r / dyaw
            self._xr += radius * (math.sin(yaw0 + dyaw) - math.sin(yaw0))
            self._yr -= radius * (math.cos(yaw0 + dyaw) - math.cos(yaw0))
        else:
            self._xr += dist_r * math.cos(yaw0 + 0.5 * dyaw)
            self._yr += dist_r * math.sin(yaw0 + 0.5 * dyaw)
        self._yaw = wrap_angle(yaw0 + dyaw)

    def step(self, cmd_steer: float, cmd_accel: float, dt: float) -> VehicleState:
        """Advance by ``dt`` [s] holding the commands; returns the new state."""
        if not dt >= 0.0:
            raise ValueError(f"dt: must be >= 0, got {dt}")
        p = self.params
        cmd_steer = max(-p.max_steer, min(p.max_steer, float(cmd_steer)))
        accel = max(-p.brake_max, min(p.accel_max, float(cmd_accel)))
        n = max(1, math.ceil(dt / p.max_substep_s - 1e-9))
        h = dt / n
        for _ in range(n):
            self._substep(cmd_steer, accel, h)
        self.time_s += dt
        return self.state
