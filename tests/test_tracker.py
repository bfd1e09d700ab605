"""Car tracker (CTRV EKF): prediction through misses, gating, flips, wrap, lost, closed loop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from uavguide.control.longitudinal import speed_command
from uavguide.control.speed_profile import physical_profile, time_min_s
from uavguide.control.stanley import StanleyController
from uavguide.control.trajectory import PathProgress, Trajectory
from uavguide.control.vehicle import BicycleModel, VehicleParams
from uavguide.perception.tracker import CarTracker, TrackerConfig, ctrv_predict

DT = 0.05  # [s] 20 Hz frames
PRIUS = VehicleParams()


def circle_truth(radius=20.0, v=8.0, n=200, yaw0=0.0):
    """(n, 5) chassis-centre truth [x, y, yaw, v, yaw_rate] of a kinematic car on a circle.

    The rear axle runs on ``radius``; the centre (l_r ahead) slips outward of the heading.
    """
    w = v / math.hypot(radius, PRIUS.rear_axle)  # [rad/s] centre speed v over its radius
    yaw = yaw0 + w * DT * np.arange(n)
    xr, yr = radius * np.sin(yaw), radius * (1.0 - np.cos(yaw))  # rear axle about (0, R)
    x, y = xr + PRIUS.rear_axle * np.cos(yaw), yr + PRIUS.rear_axle * np.sin(yaw)
    wrapped = np.mod(yaw + np.pi, 2 * np.pi) - np.pi
    return np.column_stack([x, y, wrapped, np.full(n, v), np.full(n, w)])


def run(truth, tracker, rng, pos_std=0.05, yaw_std=0.02, drop=()):
    """Feed noisy measurements (None inside ``drop`` frames); (n,) position errors [m]."""
    errors = []
    for k, (x, y, yaw, _, _) in enumerate(truth):
        meas = None
        if k not in drop:
            meas = (
                x + rng.normal(0, pos_std),
                y + rng.normal(0, pos_std),
                yaw + rng.normal(0, yaw_std),
            )
        est = tracker.step(DT, meas)
        errors.append(math.hypot(est.x - x, est.y - y))
    return np.array(errors)


def test_ctrv_prediction_is_exact_on_an_arc_and_a_line():
    state = np.array([1.0, 2.0, 0.3, 5.0, 0.4])
    out, f = ctrv_predict(state, 0.5)
    yaw1 = 0.3 + 0.2
    assert out[0] == pytest.approx(1.0 + 5.0 / 0.4 * (math.sin(yaw1) - math.sin(0.3)))
    assert out[1] == pytest.approx(2.0 + 5.0 / 0.4 * (math.cos(0.3) - math.cos(yaw1)))
    # Jacobian against finite differences
    eps = 1e-6
    num = np.column_stack([(ctrv_predict(state + eps * e, 0.5)[0] - out) / eps for e in np.eye(5)])
    np.testing.assert_allclose(f, num, atol=1e-4)
    straight, _ = ctrv_predict(np.array([0.0, 0.0, 0.0, 5.0, 0.0]), 0.5)
    np.testing.assert_allclose(straight, [2.5, 0.0, 0.0, 5.0, 0.0], atol=1e-12)


def test_tracks_a_turning_car_and_estimates_speed_and_yaw_rate():
    truth = circle_truth()
    tracker = CarTracker()
    errors = run(truth, tracker, np.random.default_rng(0))
    est = tracker.state
    assert np.sqrt(np.mean(errors[40:] ** 2)) < 0.06  # below the 0.07 m raw 2-D noise
    assert est.v == pytest.approx(truth[-1, 3], abs=0.3)
    assert est.yaw_rate == pytest.approx(truth[-1, 4], abs=0.05)
    assert tracker.n_rejected == 0


def test_predicts_through_one_second_of_missed_detections():
    truth = circle_truth(n=200)
    drop = set(range(100, 120))  # 20 frames = 1 s (8 m of driving) without a detection
    for seed in range(3):
        tracker = CarTracker()
        errors = run(truth, tracker, np.random.default_rng(seed), drop=drop)
        # bounded while coasting on the arc (the yaw-rate estimate's ~0.06 rad/s noise
        # gives ~0.25 m after 1 s); holding the last detection would be 8 m off
        assert errors[100:120].max() < 0.75
        assert errors[120:].max() < 0.3  # and caught up afterwards
        assert not tracker.lost
        assert tracker.n_reinit == 0 and tracker.n_rejected == 0


def test_lost_flag_after_configured_time():
    tracker = CarTracker(TrackerConfig(lost_after_s=0.5))
    tracker.step(DT, (0.0, 0.0, 0.0))
    for _ in range(10):  # 0.5 s
        assert not tracker.step(DT).lost
    assert tracker.step(DT).lost
    assert tracker.update(3.0, 0.0, 0.0)  # a lost track takes the next measurement
    assert not tracker.state.lost


def test_rejects_a_gross_outlier():
    truth = circle_truth(n=80)
    tracker = CarTracker()
    run(truth[:60], tracker, np.random.default_rng(2))
    x, y, yaw = truth[60, :3]
    tracker.predict(DT)
    predicted = tracker.state
    assert not tracker.update(x + 4.0, y - 3.0, yaw)  # 5 m off
    assert tracker.n_rejected == 1
    assert tracker.state.x == predicted.x and tracker.state.y == predicted.y
    assert tracker.last_mahalanobis2 > 100.0
    tracker.predict(DT)
    assert tracker.update(*truth[61, :3])  # the next good detection is taken
    assert math.hypot(tracker.state.x - truth[61, 0], tracker.state.y - truth[61, 1]) < 0.2


def test_run_of_rejections_restarts_the_track():
    tracker = CarTracker()
    for k in range(40):
        tracker.step(DT, (k * DT * 5.0, 0.0, 0.0))
    # the car "teleports" (a re-detection after a mix-up): 3 rejections restart the track
    results = [tracker.step(DT, (100.0, 50.0, 1.0)) for _ in range(3)]
    assert tracker.n_reinit == 1
    assert results[-1].x == pytest.approx(100.0, abs=0.2)
    assert results[-1].yaw == pytest.approx(1.0, abs=0.05)


def test_yaw_wrap_and_flips():
    # heading across +-pi: estimates stay continuous and accurate
    truth = circle_truth(n=120, yaw0=np.pi - 1.0)
    tracker = CarTracker()
    run(truth, tracker, np.random.default_rng(3))
    est = tracker.state
    assert abs(math.remainder(est.yaw - truth[-1, 2], 2 * np.pi)) < 0.05
    assert -np.pi < est.yaw <= np.pi
    assert tracker.n_rejected == 0
    # a detection with front and back swapped is turned round, not rejected
    x, y, yaw = truth[-1, :3]
    tracker.predict(DT)
    assert tracker.update(x, y, yaw + np.pi)
    assert tracker.n_flips == 1
    assert abs(math.remainder(tracker.state.yaw - yaw, 2 * np.pi)) < 0.05


def test_position_only_measurements_recover_heading():
    tracker = CarTracker()
    heading = 2.5
    for k in range(60):  # 3 s at 6 m/s, no yaw measured
        d = 6.0 * k * DT
        tracker.step(DT, (d * math.cos(heading), d * math.sin(heading), None))
    est = tracker.state
    assert abs(math.remainder(est.yaw - heading, 2 * np.pi)) < 0.05
    assert est.v == pytest.approx(6.0, abs=0.2)


def test_known_acceleration_removes_braking_lag():
    lags = {}
    for use_input in (False, True):
        tracker = CarTracker()
        v, x = 10.0, 0.0
        for k in range(80):
            accel = -4.0 if k >= 40 else 0.0  # settle for 2 s, then brake for 2 s
            v_new = max(0.0, v + accel * DT)
            x += 0.5 * (v + v_new) * DT
            v = v_new
            tracker.step(DT, (x, 0.0, 0.0), accel if use_input else None)
        lags[use_input] = abs(tracker.state.v - v)
    assert lags[True] < 0.1
    assert lags[True] < 0.5 * lags[False]


def test_closed_loop_on_tracker_estimates():
    """Stanley + speed control driven by the tracker (noisy, 20 % missed frames)."""
    segs = [(30.0, 0.0)]
    for i in range(3):
        segs += [(math.pi * 6.0, (1 if i % 2 == 0 else -1) / 6.0), (25.0, 0.0)]
    k = np.concatenate([np.full(round(n / 0.05), kk) for n, kk in segs])
    yaw = np.concatenate([[0.0], np.cumsum(k * 0.05)])
    pts = np.column_stack([np.cumsum(np.cos(yaw) * 0.05), np.cumsum(np.sin(yaw) * 0.05)])[::10]
    path = Trajectory(pts)
    profile = physical_profile(path)
    rng = np.random.default_rng(4)
    x0, y0 = path.position(0.0)
    car = BicycleModel(PRIUS, x0, y0, float(path.yaw(0.0)))
    steering = StanleyController(path, s0=PRIUS.front_axle)
    progress = PathProgress(path, s0=0.0)
    tracker = CarTracker()
    accel, t, lateral = 0.0, 0.0, []
    st = car.state
    while path.length - progress.s > 0.3 and t < 100.0:
        meas = None
        if rng.random() > 0.2:
            meas = (
                st.x + rng.normal(0, 0.05),
                st.y + rng.normal(0, 0.05),
                st.yaw + rng.normal(0, 0.03),
            )
        est = tracker.step(DT, meas, accel)
        cmd = steering(est, DT)
        accel = speed_command(est, cmd.s - PRIUS.front_axle, profile).accel
        st = car.step(cmd.steer, accel, DT)
        t += DT
        lateral.append(progress.update(st.x, st.y)[1])
    lateral = np.array(lateral)
    assert np.sqrt(np.mean(lateral**2)) <= 0.15
    assert np.max(np.abs(lateral)) <= 0.5
    assert t <= 1.10 * time_min_s(path)


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"pos_std_m": 0.0}, "pos_std_m"),
        ({"yaw_std_rad": -1.0}, "yaw_std_rad"),
        ({"accel_std": float("nan")}, "accel_std"),
        ({"gate_probability": 1.0}, "gate_probability"),
        ({"lost_after_s": 0.0}, "lost_after_s"),
        ({"reinit_after_rejects": 0}, "reinit_after_rejects"),
        ({"rear_axle_m": -1.0}, "rear_axle_m"),
        ({"init_speed": -1.0}, "init_speed"),
    ],
)
def test_bad_config_raises_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        TrackerConfig(**kwargs)
    with pytest.raises(ValueError, match="dt"):
        CarTracker().predict(-1.0)
