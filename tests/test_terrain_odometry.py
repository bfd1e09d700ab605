"""The summer self-registration keeps a jittery estimate's frames consistent with each other."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.test_terrain import ALTITUDE_M
from uavguide.datasets.render import RenderConfig, Renderer
from uavguide.datasets.world import load_world
from uavguide.perception import camera
from uavguide.perception.terrain import TerrainBuilder
from uavguide.perception.terrain_odometry import OdometryConfig, TerrainOdometry, odometry_filter

STEP_M = 1.5  # [m] between map frames (6 m/s at 10 Hz, every 3rd frame)
DT_S = 0.3  # [s]


def _fly(corrected: bool, steps: int = 24, jitter_m: float = 0.12, seed: int = 0):
    """Frames straight down along world1 from s = 150 m, the estimate off by a random walk
    of ``jitter_m`` a frame in x, y and z (and 0.05 deg in yaw); returns the estimate's
    error (estimate in the map's frame minus truth) per frame, (steps, 4)."""
    world = load_world("world1")
    renderer = Renderer(world, RenderConfig(width=160, height=120, seed=seed))
    rng = np.random.default_rng(seed)
    builder = TerrainBuilder(res_m=0.5, world=world.name)
    cfg = OdometryConfig()
    odo = TerrainOdometry(cfg, odometry_filter(cfg.registration, 1.0, 1.5, 1.0, 60.0))
    err = np.zeros(4)
    out = []
    for i in range(steps):
        x, y, z, yaw = (float(v) for v in world.road_point(150.0 + STEP_M * i))
        truth = camera.Pose(x, y, z + ALTITUDE_M, 0.0, 0.0, yaw)
        if i:
            err = err + rng.normal(0.0, 1.0, 4) * (jitter_m, jitter_m, jitter_m,
                                                    math.radians(0.05))  # fmt: skip
        est = camera.Pose(x + err[0], y + err[1], truth.z + err[2], 0.0, 0.0, yaw + err[3])
        f = renderer.render(truth, outputs=("depth",))
        T_gnss = camera.world_from_camera(est)
        if corrected:
            odo.register(i * DT_S, f.depth, f.K, T_gnss, builder)
            est = odo.correct(est)
        builder.add(f.depth, f.K, camera.world_from_camera(est))
        out.append((est.x - x, est.y - y, est.z - truth.z, est.yaw - yaw))
    return np.array(out), odo


@pytest.fixture(scope="module")
def flights():
    return _fly(False)[0], _fly(True)


def test_self_registration_removes_the_frame_to_frame_jitter(flights):
    raw, (fixed, odo) = flights
    step_raw = np.hypot(*np.diff(raw[:, :2], axis=0).T)
    step_fixed = np.hypot(*np.diff(fixed[:, :2], axis=0).T)
    # the random walk moves the raw estimate ~0.17 m a frame; registered to the frames
    # before it, the corrected estimate moves by the fit's ~5 cm once the window is full
    # (with 2-7 frames it swings by up to 0.2 m)
    full = OdometryConfig().window
    assert np.median(step_raw) > 0.1
    assert np.median(step_fixed[full:]) < min(0.06, 0.5 * np.median(step_raw)), step_fixed
    assert step_fixed.max() < step_raw.max()
    assert np.abs(np.diff(fixed[1:, 2])).max() < 0.06  # the height's jitter too (from frame 2)
    assert odo.registration_rate > 0.9, odo.records


def test_self_registration_starts_from_the_estimate():
    cfg = OdometryConfig()
    odo = TerrainOdometry(cfg, odometry_filter(cfg.registration, 1.0, 1.5, 1.0, 60.0))
    assert odo.offset == (0.0, 0.0, 0.0, 0.0)
    # nothing to register to yet: the offset stays zero, only predicted
    reg = odo.register(0.0, np.full((120, 160), 17.0, np.float32),
                       camera.intrinsics_for(160, 120).K, np.eye(4), TerrainBuilder())  # fmt: skip
    assert reg is None and odo.offset == (0.0, 0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="min_frames"):
        OdometryConfig(window=2, min_frames=3)
