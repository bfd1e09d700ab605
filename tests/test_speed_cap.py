"""The speed command never takes the car over the cap, whatever the speed estimate does.

The failure it guards against: a fix re-acquired, the track re-initialised at 0 m/s, the
estimate fell from 9.6 to ~1 m/s while the car did 9.57; the P law commanded +2.5 m/s^2
and the car reached 12.66 m/s against the 9.72 m/s cap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from uavguide.control.longitudinal import SpeedController, speed_command
from uavguide.control.speed_profile import SpeedProfile
from uavguide.control.stanley import StanleyController
from uavguide.control.trajectory import Trajectory
from uavguide.control.vehicle import PRIUS, BicycleModel
from uavguide.rules import SPEED_CAP_MPS

DT = 0.05  # [s] control tick
V_TOP = SPEED_CAP_MPS - 0.1  # [m/s] the following's profile stays 0.1 m/s under the cap


@dataclass(frozen=True)
class Estimate:
    """A tracker-like estimate: pose, speed and a covariance whose [3, 3] is var(v)."""

    x: float
    y: float
    yaw: float
    v: float
    yaw_rate: float
    cov: np.ndarray


def drive(speed_of, estimate_of, t_end=8.0, bad=(2.0, 3.5)):
    """A bicycle at 9.6 m/s on a straight, steered by Stanley; ``estimate_of(state,
    is_bad)`` gives the estimate, bad from t = bad[0] to bad[1] [s]. Returns the true
    speeds [m/s]."""
    path = Trajectory(np.array([[0.0, 0.0], [200.0, 0.0], [400.0, 0.0]]))
    profile = SpeedProfile(s=np.array([0.0, 400.0]), v=np.array([V_TOP, V_TOP]))
    car = BicycleModel(PRIUS, 5.0, 0.0, 0.0, 9.6)
    steering = StanleyController(path)
    speeds = []
    for k in range(int(t_end / DT)):
        t = k * DT
        state = car.state
        est = estimate_of(state, bad[0] <= t < bad[1])
        cmd = steering(est, DT)
        accel = speed_of(est, cmd.s - PRIUS.front_axle, profile)
        speeds.append(car.step(cmd.steer, accel, DT).v)
    return np.array(speeds)


def tracker_like(state, is_bad):
    """Right (std 0.1 m/s) but, while bad, a re-initialised track: 1 m/s, std 2.5 m/s."""
    v, std = (1.0, 2.5) if is_bad else (state.v, 0.1)
    cov = np.diag([0.01, 0.01, 1e-4, std**2, 1e-3])
    return Estimate(state.x, state.y, state.yaw, v, state.yaw_rate, cov)


def confident_low(state, is_bad):
    """Biased low by 0.8 m/s and sure of it (std 0.1 m/s), the whole run: the car's fixes
    lag while the drone's pose estimate is corrected."""
    cov = np.diag([0.01, 0.01, 1e-4, 0.01, 1e-3])
    return Estimate(state.x, state.y, state.yaw, state.v - 0.8, state.yaw_rate, cov)


def no_covariance(state, is_bad):
    """No covariance at all (dead reckoning from a wrong fix): never trusted."""
    return Estimate(state.x, state.y, state.yaw, 1.0 if is_bad else state.v,
                    state.yaw_rate, None)  # fmt: skip


def test_estimate_alone_goes_over_the_cap():
    """The failure, reproduced: the P law on the estimate alone accelerates at 2.5 m/s^2."""
    speeds = drive(lambda est, s, prof: speed_command(est, s, prof).accel, tracker_like)
    assert speeds.max() > SPEED_CAP_MPS + 2.0


@pytest.mark.parametrize("estimate_of", [tracker_like, no_covariance, confident_low])
def test_speed_stays_under_the_cap(estimate_of):
    controller = None

    def speed_of(est, s, profile):
        nonlocal controller
        if controller is None:
            controller = SpeedController(profile, v0=9.6)
        return controller(est, s, DT).accel

    speeds = drive(speed_of, estimate_of)
    assert speeds.max() <= SPEED_CAP_MPS
    assert speeds[-20:].min() > V_TOP - 0.1  # still drives at the profile's speed


def test_implied_speed_follows_the_commands():
    """From rest with no trusted estimate, the implied speed is the car's speed."""
    profile = SpeedProfile(s=np.array([0.0, 400.0]), v=np.array([V_TOP, V_TOP]))
    controller = SpeedController(profile)
    car = BicycleModel(PRIUS)
    for _ in range(200):
        est = Estimate(0.0, 0.0, 0.0, 0.0, 0.0, None)  # the estimate says: standing still
        car.step(0.0, controller(est, 0.0, DT).accel, DT)
        assert controller.v_implied == pytest.approx(car.state.v, abs=1e-9)
    assert car.state.v == pytest.approx(V_TOP, abs=0.01)
    assert not math.isnan(controller.v_implied)
