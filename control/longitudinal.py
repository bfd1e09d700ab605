"""Longitudinal (speed) control: a = K_p (v_des - v_ctrl) [+ a_ff], clamped to the car's limits.

``v_des`` is the speed profile at the car's arc length (optionally a little ahead, to
cover the loop's delay); the optional feed-forward adds the profile's own acceleration
dv/dt = v dv/ds there, so the car follows braking and acceleration ramps without the
lag of a pure P law.

The speed the law acts on is the larger of the estimate and the implied speed:

    v_ctrl    = max(v_est, v_implied)
    v_implied = v_trusted + sum(a_cmd dt)   (clamped as the car clamps them, >= 0)

where v_trusted is the last estimate whose standard deviation was at most
``trust_std_mps`` (or the car's start speed). The commands the car was sent are known
without reading it, so a speed estimate that falls away (a track re-initialised at
0 m/s while the car does 9.6) cannot make the controller accelerate past the profile.

The cap is guarded by a bound that no estimate moves:

    v_upper = v_start + sum(a_sent dt)     (the commands integrated from the start)
    a      <= (v_top - max(v_implied, v_upper)) / dt

v_top the profile's top speed (under the cap). A confident but biased-low estimate (the
car's fixes move with the drone's pose corrections) re-anchors v_implied low; v_upper
still is the speed the car was told to reach. A real car does not do exactly what it is
told (a climb, a descent, wheel slip), so v_upper drifts from its speed over a run: it
is a guard against the estimate, not an estimate, and it only ever lowers a command.
"""

from __future__ import annotations

import dataclasses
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
    # [m/s] a speed estimate at most this uncertain re-anchors the implied speed (a new
    # track starts at 3 m/s std and needs ~0.5 s of fixes to get here)
    trust_std_mps: float = 0.3

    def __post_init__(self):
        if not (math.isfinite(self.k_p) and self.k_p > 0.0):
            raise ValueError(f"SpeedGains.k_p: must be a finite number > 0, got {self.k_p}")
        if not (math.isfinite(self.preview_s) and self.preview_s >= 0.0):
            raise ValueError(f"SpeedGains.preview_s: must be >= 0, got {self.preview_s}")
        if not (math.isfinite(self.trust_std_mps) and self.trust_std_mps >= 0.0):
            raise ValueError(f"SpeedGains.trust_std_mps: must be >= 0, got {self.trust_std_mps}")


@dataclass(frozen=True)
class SpeedCommand:
    accel: float  # [m/s^2] commanded, clamped
    v_des: float  # [m/s] profile speed used
    accel_ff: float  # [m/s^2] feed-forward part
    speed_error: float  # [m/s] v_des - v
    v_ctrl: float  # [m/s] speed the law acted on: max(estimate, implied)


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
    *,
    v_implied: float | None = None,
) -> SpeedCommand:
    """Speed command for ``state`` (anything with ``.v`` [m/s]) at chassis-centre arc length
    ``s`` [m] (about the Stanley command's ``s`` minus ``front_axle``); ``v_implied`` [m/s]:
    the speed the commands sent imply (see the module doc), None: the estimate alone."""
    v = max(0.0, float(state.v))
    v_ctrl = v if v_implied is None else max(v, v_implied)
    s_ref = s + v_ctrl * gains.preview_s  # [m]
    v_des = float(profile.speed(s_ref))
    accel_ff = float(profile.accel(s_ref)) if gains.feedforward else 0.0
    accel = longitudinal_accel(v_ctrl, v_des, gains, accel_ff, vehicle)
    return SpeedCommand(
        accel=accel, v_des=v_des, accel_ff=accel_ff, speed_error=v_des - v, v_ctrl=v_ctrl
    )


def speed_std(state) -> float | None:
    """Standard deviation [m/s] of a tracker estimate's speed (``.cov`` [3, 3], the rear
    axle's: the same to within l_r yaw_rate); None for a state without a covariance
    (truth or dead reckoning, which are not measurements)."""
    cov = getattr(state, "cov", None)
    return None if cov is None else math.sqrt(max(0.0, float(cov[3][3])))


class SpeedController:
    """``speed_command`` with its memory between ticks: the implied speed, the last trusted
    estimate plus the accelerations commanded since (the module doc)."""

    def __init__(
        self,
        profile: SpeedProfile,
        gains: SpeedGains = SpeedGains(),
        vehicle: VehicleParams = PRIUS,
        v0: float = 0.0,
    ):
        self.profile, self.gains, self.vehicle = profile, gains, vehicle
        self.v_implied = float(v0)  # [m/s] the car's start speed (the loop starts at rest)
        self.v_upper = float(v0)  # [m/s] the commands integrated from the start speed
        self.v_top = float(max(profile.v))  # [m/s] the profile's top speed (under the cap)

    def __call__(self, state, s: float, dt: float) -> SpeedCommand:
        """The command for this tick, which the car then holds for ``dt`` [s]."""
        std = speed_std(state)
        if std is not None and std <= self.gains.trust_std_mps:
            self.v_implied = max(0.0, float(state.v))
        cmd = speed_command(
            state, s, self.profile, self.gains, self.vehicle, v_implied=self.v_implied
        )
        v_bound = max(self.v_implied, self.v_upper)
        ceiling = (self.v_top - v_bound) / dt  # [m/s^2] reaches v_top in one tick
        if cmd.accel > ceiling:
            cmd = dataclasses.replace(cmd, accel=max(-self.vehicle.brake_max, ceiling))
        vp = self.vehicle
        accel_sent = max(-vp.brake_max, min(vp.accel_max, cmd.accel))  # as the car clamps it
        self.v_implied = max(0.0, self.v_implied + accel_sent * dt)
        self.v_upper = max(0.0, self.v_upper + accel_sent * dt)
        return cmd
