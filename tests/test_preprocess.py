"""perception/preprocess.py: height above the ground from depth, detector input layout."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from uavguide.perception import camera
from uavguide.perception import preprocess as pp


def plane_scene(w, h, pose, tilt=(0.0, 0.0), box=None, box_height=0.0):
    """Analytic z-depth of the plane z = a x + b y seen from ``pose``; pixels whose ground
    point falls in ``box`` (x0, x1, y0, y1) [m] see a lid ``box_height`` above the plane
    (measured along the plane normal)."""
    K = camera.intrinsics_for(w, h).K
    T = camera.world_from_camera(pose)
    d = camera.pixel_rays(K, w, h) @ T[:3, :3].T  # (H, W, 3) world directions, cam z = 1
    c = T[:3, 3]
    a, b = tilt
    n = np.array([-a, -b, 1.0])
    n /= np.linalg.norm(n)

    def hit(offset):  # plane n . p = offset
        return (offset - c @ n) / (d @ n)

    t = hit(0.0)
    if box is not None:
        p = c + d * t[..., None]
        inside = (p[..., 0] > box[0]) & (p[..., 0] < box[1]) & (p[..., 1] > box[2])
        inside &= p[..., 1] < box[3]
        t_lid = hit(box_height)
        p_lid = c + d * t_lid[..., None]
        lid = (p_lid[..., 0] > box[0]) & (p_lid[..., 0] < box[1]) & (p_lid[..., 1] > box[2])
        lid &= p_lid[..., 1] < box[3]
        t = np.where(lid, t_lid, t)
        return t.astype(np.float32), lid
    return t.astype(np.float32), None


POSES = [
    camera.Pose(0.0, 0.0, 15.0),
    camera.Pose(3.0, -2.0, 12.0, roll=0.08, pitch=-0.06, yaw=1.1),
    camera.Pose(-1.0, 1.0, 20.0, roll=-0.05, pitch=0.09, yaw=-2.5),
]


@pytest.mark.parametrize("pose", POSES)
@pytest.mark.parametrize("tilt", [(0.0, 0.0), (0.10, -0.05), (-0.14, 0.08)])
def test_tilted_plane_has_zero_height(pose, tilt):
    depth, _ = plane_scene(320, 240, pose, tilt)
    h = pp.height_above_ground(depth)
    assert h.dtype == np.float32 and h.shape == (240, 320)
    assert np.abs(h).max() < 1e-3


@pytest.mark.parametrize("pose", POSES)
def test_box_on_tilted_plane_has_its_height(pose):
    tilt = (0.10, -0.05)  # ~6.4 deg ground slope
    box = (pose.x - 2.25, pose.x + 2.25, pose.y - 0.9, pose.y + 0.9)
    depth, lid = plane_scene(320, 240, pose, tilt, box=box, box_height=1.5)
    assert lid.sum() > 500
    h = pp.height_above_ground(depth)
    # z-depth difference along the ray = true height / cos(ray-normal angle): a few %.
    assert np.all(np.abs(h[lid] - 1.5) < 0.12)
    assert np.abs(h[~lid]).max() < 0.02


def test_height_does_not_depend_on_altitude():
    """The same box seen from 10 m and 20 m gets the same height (the input's purpose)."""
    heights = []
    for z in (10.0, 20.0):
        pose = camera.Pose(0.0, 0.0, z, roll=0.03, pitch=-0.04)
        depth, lid = plane_scene(320, 240, pose, (0.05, 0.02), box=(-2, 2, -1, 1), box_height=1.5)
        heights.append(np.median(pp.height_above_ground(depth)[lid]))
    assert abs(heights[0] - heights[1]) < 0.02
    assert abs(heights[0] - 1.5) < 0.05


def test_robust_to_objects_noise_and_holes():
    rng = np.random.default_rng(0)
    pose = camera.Pose(0.0, 0.0, 14.0, roll=0.05, pitch=0.02, yaw=0.4)
    # a big object (a fifth of the view) must not drag the ground fit up
    depth, lid = plane_scene(320, 240, pose, (0.08, 0.0), box=(-6, 3, -4, 2), box_height=3.0)
    assert lid.mean() > 0.15
    depth = depth + rng.normal(0.0, 0.03, depth.shape).astype(np.float32)
    holes = rng.random(depth.shape) < 0.05
    depth[holes] = 0.0
    h = pp.height_above_ground(depth)
    assert np.all(h[holes] == 0.0)
    ground = ~lid & ~holes
    assert abs(float(np.median(h[ground]))) < 0.02
    assert abs(float(np.median(h[lid & ~holes])) - 3.0) < 0.2


def test_degenerate_depth_gives_zeros():
    assert not pp.height_above_ground(np.zeros((24, 32), np.float32)).any()
    d = np.full((24, 32), np.nan, np.float32)
    assert not pp.height_above_ground(d).any()
    with pytest.raises(ValueError, match="depth must be"):
        pp.height_above_ground(np.zeros((2, 3, 4)))


def test_make_input_layout_and_resize():
    rng = np.random.default_rng(1)
    depth, lid = plane_scene(640, 480, camera.Pose(0, 0, 15.0), box=(-2, 2, -1, 1), box_height=1.5)
    rgb = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    x = pp.make_input(rgb, depth, "rgbd", (320, 240))
    assert x.shape == (4, 240, 320) and x.dtype == np.float32 and x.flags.c_contiguous
    import cv2

    small = cv2.resize(rgb, (320, 240), interpolation=cv2.INTER_AREA)
    np.testing.assert_allclose(x[:3], small.transpose(2, 0, 1) / 255.0, atol=1e-6)
    hn = cv2.resize(pp.height_above_ground(depth), (320, 240), interpolation=cv2.INTER_AREA)
    np.testing.assert_allclose(x[3], hn / pp.HEIGHT_SCALE_M, atol=1e-6)
    d = pp.make_input(None, depth, "depth", (320, 240))
    np.testing.assert_array_equal(d[0], x[3])
    r = pp.make_input(rgb, None, "rgb", (320, 240))
    np.testing.assert_array_equal(r, x[:3])
    # the box (1.5 m) reads 0.75 in the channel; clipping at HEIGHT_CLIP_M
    assert (
        abs(float(np.median(d[0][cv2.resize(lid.astype(np.uint8), (320, 240)) > 0])) - 0.75) < 0.01
    )
    assert pp.normalize_height(np.array([100.0, -100.0])).tolist() == [2.0, -2.0]
    assert pp.input_scale((640, 480), (320, 240)) == (2.0, 2.0)


def test_make_input_errors():
    depth = np.full((24, 32), 10.0, np.float32)
    with pytest.raises(ValueError, match="channels must be one of"):
        pp.make_input(None, depth, "rgbx")
    with pytest.raises(ValueError, match="need an RGB image"):
        pp.make_input(None, depth, "rgbd", (32, 24))
    with pytest.raises(ValueError, match="need a depth image"):
        pp.make_input(np.zeros((24, 32, 3), np.uint8), None, "depth", (32, 24))


def test_meta_is_json_and_consistent():
    import json

    meta = json.loads(json.dumps(pp.PREPROCESS_META))
    assert meta["channels"]["rgbd"] == ["r", "g", "b", "height"]
    assert meta["height_scale_m"] == pp.HEIGHT_SCALE_M and meta["version"] == pp.PREPROCESS_VERSION


def test_numpy_only():
    # the ONNX path must not pull in torch or the config module; its speed is in
    # benchmarks/bench_detector.py ("preprocess"), not in a timed test
    src = Path(pp.__file__).read_text()
    assert "import torch" not in src and "uavguide.config" not in src
