"""The summer smoother lays a jittery estimate's frames into one rigid frame after the flight."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.test_terrain import ALTITUDE_M
from uavguide.angles import wrap_angle
from uavguide.datasets.render import RenderConfig, Renderer
from uavguide.datasets.world import load_world
from uavguide.perception import camera
from uavguide.perception.flight_smoother import FlightSmoother, SmootherConfig

STEP_M = 1.5  # [m] between map frames (5 m/s, every 3rd frame at 10 Hz)
DT_S = 0.3  # [s]
SIGMAS = (1.0, 1.0, 1.5, math.radians(1.0))  # the gnss profile's x, y, z, yaw
TAUS = (60.0, 60.0, 60.0, 60.0)


def _fly(steps: int = 30, jitter_m: float = 0.12, seed: int = 0, sigma_v: float = 0.1):
    """Frames straight down along world1 from s = 150 m, the estimate off by a random walk
    of ``jitter_m`` a frame in x, y and z (0.05 deg in yaw) on top of a 0.8 m bias. The
    velocity estimate is the true velocity plus white noise of ``sigma_v``, the gyro exact.
    Returns the smoother, its result and the estimate's error (estimate minus truth) per
    frame."""
    world = load_world("world1")
    renderer = Renderer(world, RenderConfig(width=160, height=120, seed=seed))
    rng = np.random.default_rng(seed)
    smoother = FlightSmoother(SIGMAS, TAUS, sigma_v, 1.0, SmootherConfig(max_points=2500))
    err = np.array([0.8, -0.5, 1.0, math.radians(0.7)])
    errors, yaw_last = [], None
    for i in range(steps):
        s = 150.0 + STEP_M * i
        x, y, z, yaw = (float(v) for v in world.road_point(s))
        x1, y1, z1, _ = (float(v) for v in world.road_point(s + 0.01))
        v_true = np.array([x1 - x, y1 - y, z1 - z]) / 0.01 * (STEP_M / DT_S)
        truth = camera.Pose(x, y, z + ALTITUDE_M, 0.0, 0.0, yaw)
        if i:
            err = err + rng.normal(0.0, 1.0, 4) * (jitter_m, jitter_m, jitter_m,
                                                    math.radians(0.05))  # fmt: skip
        est = camera.Pose(x + err[0], y + err[1], truth.z + err[2], 0.0, 0.0, yaw + err[3])
        t = i * DT_S
        rate = 0.0 if yaw_last is None else wrap_angle(yaw - yaw_last) / DT_S  # the gyro's
        yaw_last = yaw
        smoother.tick(t, est, v_true + rng.normal(0.0, sigma_v, 3), rate)
        f = renderer.render(truth, outputs=("depth",))
        smoother.add(t, f.depth, f.K, camera.world_from_camera(est))
        errors.append(err.copy())
    return smoother, smoother.solve(), np.array(errors)


@pytest.fixture(scope="module")
def flown():
    return _fly()


def test_smoother_removes_the_frame_to_frame_jitter(flown):
    smoother, sm, err = flown
    fixed = err + sm.corrections  # the smoothed pose minus the truth, per frame
    step_raw = np.linalg.norm(np.diff(err[:, :2], axis=0), axis=1)
    step_fixed = np.linalg.norm(np.diff(fixed[:, :2], axis=0), axis=1)
    # the random walk moves the raw estimate ~0.17 m a frame; smoothed, neighbouring frames
    # agree to the registrations' few cm
    assert np.median(step_raw) > 0.1
    assert np.median(step_fixed) < min(0.05, 0.35 * np.median(step_raw)), step_fixed
    assert np.abs(np.diff(fixed[:, 2])).max() < 0.06, fixed[:, 2]  # the height's too
    assert sm.summary["registration_rate"] > 0.9, sm.summary
    # the map keeps the GNSS/INS's absolute error: corrected, the frames still sit about
    # where the estimate put them on average (no drift away by metres)
    assert np.abs(fixed[:, :2].mean(axis=0)).max() < 1.5


def test_smoother_lays_one_terrain_from_its_frames(flown):
    smoother, sm, _ = flown
    terrain = smoother.terrain(sm, res_m=0.5).build()
    assert terrain.frames == len(smoother.frames) and terrain.known.sum() > 1000
    # a point the flight placed at the last frame's time moves by that frame's correction
    k = len(smoother.frames) - 1
    p = sm.pivots[k, :2] + (3.0, -2.0)
    moved = sm.point(p, sm.times[k] + 0.05)
    d = sm.corrections[k, 3]
    turned = (math.cos(d) * 3.0 + math.sin(d) * 2.0, math.sin(d) * 3.0 - math.cos(d) * 2.0)
    np.testing.assert_allclose(moved, sm.pivots[k, :2] + turned + sm.corrections[k, :2])


def test_smoother_without_registrations_keeps_dead_reckoning():
    """Frames with no overlap (each 40 m from the last) give no registration: the
    corrections come from dead reckoning and the error model alone, and stay small."""
    smoother = FlightSmoother(SIGMAS, TAUS, 0.1, 1.0, SmootherConfig(neighbours=(1,)))
    K = camera.intrinsics_for(160, 120).K
    for i in range(5):
        pose = camera.Pose(40.0 * i, 0.0, 17.0, 0.0, 0.0, 0.0)
        smoother.tick(i * DT_S, pose, (40.0 / DT_S, 0.0, 0.0), 0.0)
        smoother.add(i * DT_S, np.full((120, 160), 17.0, np.float32), K,
                     camera.world_from_camera(pose))  # fmt: skip
    sm = smoother.solve()
    assert sm.summary["registrations_accepted"] == 0
    assert np.abs(sm.corrections).max() < 0.05  # the estimate moved as dead reckoning says


def test_smoother_config_errors():
    with pytest.raises(ValueError, match="neighbours"):
        SmootherConfig(neighbours=(0,))
    with pytest.raises(ValueError, match="no map frame"):
        FlightSmoother(SIGMAS, TAUS, 0.1, 1.0).solve()


def test_frames_registered_elsewhere_give_the_same_solution(flown):
    """Registrations done one frame at a time from pickled jobs (as the map worker does
    them while the drone flies) give the very corrections of the smoother's own pass."""
    import pickle

    from uavguide.perception.flight_smoother import frame_registrations

    smoother, smoothed, _ = flown
    done = {k: frame_registrations(*pickle.loads(pickle.dumps(smoother.registration_job(k))))
            for k in range(0, len(smoother.frames), 2)}  # fmt: skip
    again = smoother.solve(registered=done)
    np.testing.assert_array_equal(again.corrections, smoothed.corrections)
    assert again.summary["registrations"] == smoothed.summary["registrations"]
    # a wrong result handed in is used: the solution does depend on it
    k = max(k for k, (terms, _, _) in done.items() if terms)
    done[k] = ([(t[0], t[1], t[2] + 0.5, t[3]) for t in done[k][0]], *done[k][1:])
    assert not np.array_equal(smoother.solve(registered=done).corrections,
                              smoothed.corrections)  # fmt: skip
