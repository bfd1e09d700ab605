"""ROS 2 bags: what BagWriter writes, read back with rosbags' own reader."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from uavguide.datasets import bags

K = np.array([[138.6, 0.0, 80.5], [0.0, 138.6, 60.5], [0.0, 0.0, 1.0]])
H, W = 120, 160


def _frame(i: int) -> tuple[np.ndarray, np.ndarray]:
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[:, :, 0] = 40 + 10 * i  # a flat colour survives JPEG almost exactly
    depth = np.full((H, W), 17.0 + 0.01 * i, np.float32)
    depth[:10, :10] = 0.0  # no return
    return rgb, depth


def _write(folder, n=6):
    with bags.BagWriter(folder) as w:
        for i in range(n):
            t = 0.05 * i
            rgb, depth = _frame(i)
            w.camera(t, rgb, depth, K, bags.pose_matrix(1.0 * i, 2.0, 18.0, 0.3))
            w.detections(t, np.array([[[10, 10], [50, 10], [50, 30], [10, 30]]], float), [0.5])
            w.scalar(t, "/car/cross_track_m", 0.01 * i)
        w.path(0.0, "/map/centerline", np.array([[0.0, 0.0], [5.0, 1.0], [10.0, 3.0]]))
    return folder


def _messages(folder):
    store = get_typestore(Stores.ROS2_HUMBLE)
    with AnyReader([folder], default_typestore=store) as reader:
        return [(c.topic, c.msgtype, t, reader.deserialize(raw, c.msgtype))
                for c, t, raw in reader.messages()]  # fmt: skip


def test_bag_reads_back_with_rosbags_reader(tmp_path):
    folder = _write(tmp_path / "bag")
    assert (folder / "metadata.yaml").is_file() and list(folder.glob("*.mcap"))
    msgs = _messages(folder)
    counts: dict[str, int] = {}
    for topic, *_ in msgs:
        counts[topic] = counts.get(topic, 0) + 1
    assert counts[bags.TOPIC_RGB] == counts[bags.TOPIC_DEPTH] == counts[bags.TOPIC_INFO] == 6
    assert counts[bags.TOPIC_DETECTIONS] == 12  # the box and the heading of one car a frame
    assert counts["/car/cross_track_m"] == 6 and counts["/map/centerline"] == 1
    stamps = [t for *_, t, _ in msgs]
    assert stamps == sorted(stamps)
    info = next(m for topic, _, _, m in msgs if topic == bags.TOPIC_INFO)
    assert (info.width, info.height) == (W, H)
    np.testing.assert_allclose(info.k.reshape(3, 3), K)
    jpg = next(m for topic, _, _, m in msgs if topic == bags.TOPIC_RGB)
    img = cv2.imdecode(np.asarray(jpg.data, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (H, W, 3) and abs(int(img[60, 80, 2]) - 40) <= 2  # BGR: red last
    depth = next(m for topic, _, _, m in msgs if topic == bags.TOPIC_DEPTH)
    assert (depth.encoding, depth.width, depth.height, depth.step) == ("16UC1", W, H, 2 * W)
    mm = np.asarray(depth.data, np.uint8).view("<u2").reshape(H, W)
    assert mm[0, 0] == 0 and mm[60, 80] == 17000
    tf = next(m for topic, _, _, m in msgs if topic == bags.TOPIC_TF)
    q = tf.transforms[0].transform.rotation
    assert tf.transforms[0].child_frame_id == bags.CAMERA_FRAME
    assert math.isclose(2.0 * math.atan2(q.z, q.w), 0.3, abs_tol=1e-9)


def test_read_frames_pairs_depth_and_lists_topics_when_one_is_missing(tmp_path):
    folder = _write(tmp_path / "bag", n=3)
    frames = list(bags.read_frames(folder, bags.TOPIC_RGB, bags.TOPIC_DEPTH))
    assert [s for s, _, _ in frames] == [0, 50_000_000, 100_000_000]
    stamp, rgb, depth = frames[2]
    assert rgb.shape == (H, W, 3) and depth.shape == (H, W)
    assert depth[60, 80] == pytest.approx(17.02, abs=1e-3)
    with pytest.raises(bags.BagError, match="no topic '/nope'.*/drone/camera/depth"):
        next(bags.read_frames(folder, "/nope"))
    with pytest.raises(bags.BagError, match="holds depth"):
        next(bags.read_frames(folder, bags.TOPIC_DEPTH))


def test_a_failed_run_leaves_no_bag_and_an_existing_one_is_kept(tmp_path):
    folder = tmp_path / "bag"
    with pytest.raises(RuntimeError), bags.BagWriter(folder) as w:
        w.scalar(0.0, "/x", 1.0)
        raise RuntimeError("the run died")
    assert not folder.exists() and not list(tmp_path.iterdir())
    _write(folder, n=1)
    with pytest.raises(FileExistsError, match="already exists"):
        bags.BagWriter(folder)
