"""The fault campaign (pipeline/faults.py): its wrappers inject what they say, and two
cases on a short road end as they should (a shove recovered, a long dropout burst a safe
stop on the road), neither over the speed cap."""

from __future__ import annotations

import json

import pytest

from tests.fixtures import fixture_map
from uavguide import REPO_ROOT
from uavguide.datasets.world import World, WorldConfig
from uavguide.pipeline import faults
from uavguide.pipeline.following.cli import make_detector
from uavguide.pipeline.following.config import FollowConfig

DETECTOR = REPO_ROOT / "models" / "detector.onnx"


@pytest.fixture(scope="module")
def short_world():
    """tests/test_following.py's 160 m road."""
    cfg = WorldConfig(seed=7, length_min_m=160.0, length_max_m=160.0, descent_min_m=8.0,
                      descent_max_m=8.0, n_trees=40, n_rocks=30)  # fmt: skip
    return World(cfg, name="test-short")


class _Camera:
    """A stand-in camera that hands back, at each collect, the frame taken last."""

    def __init__(self):
        self.pending = None

    def take(self, pose, window, car_pose, t, **kw):
        self.pending = ((t, t), t)

    def collect(self):
        item, self.pending = self.pending, None
        return item


def test_latency_spike_delays_frames_in_order():
    import numpy as np

    clock = faults.FaultClock()
    fault = faults.Fault(latency_every_s=1.0, latency_s=(0.2, 0.2))
    cam = faults.FaultyCamera(_Camera(), fault, clock, np.random.default_rng(0))
    got = []
    for k in range(40):  # 20 Hz
        t = k * 0.05
        item = cam.collect()
        got.append(None if item is None else item[1])
        cam.take(None, None, None, t)
    arrived = [g for g in got if g is not None]
    assert arrived == sorted(arrived) and cam.delayed > 0  # late, but never out of order
    assert got[21] is None  # the frame of t = 1.0 s is held back (0.2 s)


@pytest.mark.skipif(not DETECTOR.is_file(), reason="no shipped detector")
def test_two_fault_cases_on_a_short_road(short_world, tmp_path):
    road_map = fixture_map(short_world)
    truth = FollowConfig(world="test-short", state="truth", max_distance_m=80.0)
    shove = faults.run_case(short_world, road_map, truth, "shove_1m", faults.CASES["shove_1m"])
    assert shove["completed"] and not shove["crashed"] and not shove["off_road"]
    assert 0.8 < shove["cross_track_max_m"] < 1.5  # the shove itself, then recovered
    perception = FollowConfig(world="test-short", max_distance_m=100.0, render_async=False)
    detector = make_detector(perception)
    burst = faults.run_case(short_world, road_map, perception, "burst_2s",
                            faults.CASES["burst_2s"], detector=detector)  # fmt: skip
    assert burst["safe_stop"] and burst["stop_reason"] == "lost_track", burst
    assert not burst["off_road"] and not burst["crashed"] and burst["detector_dropped"] > 0
    for row in (shove, burst):
        assert not row["over_cap"], row
    json.dumps([shove, burst])  # faults.json rows are plain data
