"""Longitudinal (speed) control: a = K_p (v_des - v) [+ a_ff], clamped to the car's limits.

``v_des`` is the speed profile at the car's arc length (optionally a little ahead, to
cover the loop's delay); the optional feed-forward adds the profile's own acceleration
dv/dt = v dv/ds there, so the car follows braking and acceleration ramps without the
lag of a pure P law.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .speed_profile import SpeedProfile
from .vehicle import PRIUS, VehicleParams


@dataclass(frozen=True)
class SpeedGains:
    """Gains of the speed controller."""

    k_p: float = 2.0  # [1/s] proportional gain on the speed error
    feedforward: bool = True  # add the profile's acceleration
    preview_s: float = 0.1  # [s] read the profile this far ahead (v * preview_s metres)

    def __post_init__(self):
        if not (math.isfinite(self.k_p) and self.k_p > 0.0):
            raise ValueError(f"SpeedGains.k_p: must be a finite number > 0, got {self.k_p}")
        if not (math.isfinite(self.preview_s) and self.preview_s >= 0.0):
            raise ValueError(f"SpeedGains.preview_s: must be >= 0, got {self.preview_s}")


@dataclass(frozen=True)
class SpeedCommand:
    accel: float  # [m/s^2] commanded, clamped
    v_des: float  # [m/s] profile speed used
    accel_ff: float  # [m/s^2] feed-forward part
    speed_error: float  # [m/s] v_des - v


def longitudinal_accel(
    v: float,
    v_des: float,
    gains: SpeedGains = SpeedGains(),
    accel_ff: float = 0.0,
    vehicle: VehicleParams = PRIUS,
) -> float:
    """a = K_p (v_des - v) + a_ff, clamped to [-brake_max, accel_max] [m/s^2]."""
    speed_error = v_des - v
    accel = gains.k_p * speed_error + (accel_ff if gains.feedforward else 0.0)
    return max(-vehicle.brake_max, min(vehicle.accel_max, accel))


def speed_command(
    state,
    s: float,
    profile: SpeedProfile,
    gains: SpeedGains = SpeedGains(),
    vehicle: VehicleParams = PRIUS,
) -> SpeedCommand:
    """Speed command for ``state`` (anything with ``.v`` [m/s]) at chassis-centre arc length
    ``s`` [m] (about the Stanley command's ``s`` minus ``front_axle``)."""
    v = max(0.0, float(state.v))
    s_ref = s + v * gains.preview_s  # [m]
    v_des = float(profile.speed(s_ref))
    accel_ff = float(profile.accel(s_ref)) if gains.feedforward else 0.0
    accel = longitudinal_accel(v, v_des, gains, accel_ff, vehicle)
    return SpeedCommand(accel=accel, v_des=v_des, accel_ff=accel_ff, speed_error=v_des - v)
