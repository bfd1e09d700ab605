"""A short following run's ROS 2 bag, read back with rosbags' own reader; predict on it."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from tests.fixtures import fixture_map
from uavguide.datasets import bags
from uavguide.datasets.world import World, WorldConfig
from uavguide.pipeline.following.cli import run_following
from uavguide.pipeline.following.config import FollowConfig
from uavguide.training import predict

MODEL = Path(__file__).resolve().parents[1] / "models" / "detector.onnx"


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """40 m of following with the shipped detector in the loop, recorded as a bag."""
    cfg_w = WorldConfig(seed=7, length_min_m=160.0, length_max_m=160.0, descent_min_m=8.0,
                        descent_max_m=8.0, n_trees=40, n_rocks=30)  # fmt: skip
    world = World(cfg_w, name="test-short")
    out = tmp_path_factory.mktemp("follow")
    cfg = FollowConfig(world="test-short", detector=str(MODEL), max_distance_m=40.0, bag=True)
    metrics = run_following(world, fixture_map(world), cfg, out)
    return out, metrics


def _read(folder):
    with AnyReader([folder], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        return [(c.topic, t, reader.deserialize(raw, c.msgtype))
                for c, t, raw in reader.messages()]  # fmt: skip


def test_the_bag_holds_every_tick_and_frame_in_time_order(run):
    out, metrics = run
    assert metrics["completed"]
    msgs = _read(out / "bag")
    with open(out / "log.csv") as f:
        ticks = [float(row["t"]) for row in csv.DictReader(f)]
    by_topic: dict[str, list] = {}
    for topic, t, msg in msgs:
        by_topic.setdefault(topic, []).append((t, msg))
    assert len(by_topic["/car/cmd/steering"]) == len(ticks)
    assert len(by_topic[bags.TOPIC_TF]) == len(ticks) + len(by_topic[bags.TOPIC_RGB])
    n_frames = len(by_topic[bags.TOPIC_RGB])
    assert n_frames == len(by_topic[bags.TOPIC_DEPTH]) == len(by_topic[bags.TOPIC_INFO])
    assert n_frames >= 0.9 * metrics["time_s"] * FollowConfig().camera_hz
    stamps = [t for _, t, _ in msgs]
    assert stamps == sorted(stamps)
    np.testing.assert_allclose([t * 1e-9 for t, _ in by_topic["/car/cmd/steering"]], ticks,
                               atol=1e-6)  # fmt: skip
    # each image decodes to the size its CameraInfo gives
    for (_, img), (_, info) in zip(by_topic[bags.TOPIC_RGB][::20],
                                   by_topic[bags.TOPIC_INFO][::20], strict=True):  # fmt: skip
        rgb = cv2.imdecode(np.asarray(img.data, np.uint8), cv2.IMREAD_COLOR)
        assert rgb.shape == (info.height, info.width, 3)
    frames = {child.child_frame_id for _, m in by_topic[bags.TOPIC_TF] for child in m.transforms}
    assert {"car", "car_est", "drone", bags.CAMERA_FRAME} <= frames
    path = by_topic["/map/centerline"][0][1]
    assert len(path.poses) > 10 and by_topic["/world/road"]
    assert len(by_topic[bags.TOPIC_DETECTIONS]) >= 2 * 0.9 * n_frames  # box + heading a car


def test_predict_runs_on_the_bag_with_its_stamps(run, tmp_path):
    out, _ = run
    args = ["--model", str(MODEL), "--source", str(out / "bag"), "--out", str(tmp_path)]
    assert predict.main(args) == 2  # no --topic: a usage error listing the topics
    args += ["--topic", bags.TOPIC_RGB, "--depth-topic", bags.TOPIC_DEPTH]
    assert predict.main(args) == 0
    dets = json.loads((tmp_path / "detections.json").read_text())
    stamps = [d["stamp_ns"] for d in dets]
    assert len(dets) >= 10 and stamps == sorted(stamps) and stamps[0] >= 0
    assert all(d["score"] >= 0.3 for d in dets)
