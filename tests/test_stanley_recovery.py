"""Closed-loop recovery of the default Stanley controller from a large initial error at
15 m/s, with the steering lag and rate limit (benchmarks/bench_stanley.py has the table)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from benchmarks.bench_stanley import course, recovery_metrics, recovery_run
from uavguide.control.stanley import StanleyGains, stanley_steer
from uavguide.control.trajectory import Trajectory
from uavguide.control.vehicle import PRIUS, VehicleState

V = 15.0  # [m/s]


@pytest.fixture(scope="module")
def path():
    return course()


@pytest.fixture(scope="module")
def exact_start(path):
    """The errors from an exact start: the law's own tracking error in the bends."""
    return recovery_run(path, V, 0.0, 0.0)[1]


@pytest.mark.parametrize("lateral_m, heading_deg", [(5.0, 0.0), (0.0, 30.0), (5.0, 30.0)])
def test_recovers_at_15_mps_without_oscillation(path, exact_start, lateral_m, heading_deg):
    t, e = recovery_run(path, V, lateral_m, heading_deg)
    assert path.length - 1.5 < V * t[-1] < path.length + 10.0  # drove the whole course
    m = recovery_metrics(t, e)
    assert m["swings"] < 3 and not m["oscillates"]
    n = min(len(e), len(exact_start))
    settled = recovery_metrics(t[:n], e[:n] - exact_start[:n])
    assert settled["settle_s"] < 4.5  # [s] within 0.1 m of the exact start's run
    assert np.max(np.abs(e[t > 4.5])) < 0.2  # [m] (the exact start reaches 0.15 m)
    assert m["overshoot_m"] < 0.15  # [m]


def test_unlimited_feedback_swings_for_good(path):
    """The failure the feedback limit removes: 30 deg at 15 m/s, +-10 m for the whole run."""
    gains = dataclasses.replace(StanleyGains(), yaw_rate_fb_max=math.inf)
    t, e = recovery_run(path, V, 0.0, 30.0, gains)
    m = recovery_metrics(t, e)
    assert m["oscillates"] and m["settle_s"] == math.inf
    assert np.max(np.abs(e[t > t[-1] / 2])) > 5.0  # [m]


def test_feedback_limit_binds_only_at_speed():
    """atan(L r_fb / v): 0.19 rad at 15 m/s; a small error at 8 m/s is not clamped."""
    path = Trajectory(np.array([[0.0, 0.0], [50.0, 0.0], [100.0, 0.0]]))
    big = stanley_steer(VehicleState(5.0, 5.0, 0.5, V), path)
    assert big.feedback_max == pytest.approx(math.atan(PRIUS.wheelbase * 1.0 / V))
    assert big.steer == pytest.approx(big.feedforward - big.feedback_max)
    small = stanley_steer(VehicleState(5.0, 0.2, 0.02, 8.0), path)
    assert abs(small.feedback) < small.feedback_max
    assert small.steer == pytest.approx(small.heading_error + small.cross_track_term)
    with pytest.raises(ValueError, match="yaw_rate_fb_max"):
        StanleyGains(yaw_rate_fb_max=0.0)
    StanleyGains(yaw_rate_fb_max=math.inf)  # no limit
