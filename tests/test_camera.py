"""Camera maths: intrinsics, poses, projection round trips, heading conventions."""

import math

import numpy as np
import pytest

from uavguide.angles import wrap_angle
from uavguide.perception import camera as cam


def test_challenge_intrinsics():
    intr = cam.intrinsics_for(640, 480, 60.0)
    assert intr.fx == pytest.approx(554.256, abs=1e-3)
    assert intr.fy == intr.fx
    assert (intr.cx, intr.cy) == (320.5, 240.5)
    assert math.degrees(intr.hfov_rad) == pytest.approx(60.0)


def test_other_resolution_keeps_field_of_view():
    small = cam.intrinsics_for(640, 480).scaled(320, 240)
    assert math.degrees(small.hfov_rad) == pytest.approx(60.0)
    assert small.fx == pytest.approx(554.256 / 2, abs=1e-3)


@pytest.mark.parametrize("bad", [(0, 480, 60.0), (640, -1, 60.0), (640, 480, 180.0)])
def test_bad_intrinsics(bad):
    with pytest.raises(ValueError):
        cam.intrinsics_for(*bad)


@pytest.mark.parametrize(
    "pose",
    [cam.Pose(0, 0, 15), cam.Pose(3, -2, 18, 0.05, -0.04, 2.5), cam.Pose(-10, 7, 12, 0, 0, -3.1)],
)
def test_project_backproject_round_trip(pose):
    K = cam.intrinsics_for(640, 480).K
    T_cw = cam.camera_from_world(pose)
    T_wc = cam.world_from_camera(pose)
    rng = np.random.default_rng(0)
    pts = np.column_stack(
        [rng.uniform(-5, 5, 50) + pose.x, rng.uniform(-5, 5, 50) + pose.y, rng.uniform(-1, 2, 50)]
    )
    uv, z = cam.project(pts, K, T_cw)
    assert np.all(z > 0)
    back = cam.pixel_to_world(uv[:, 0], uv[:, 1], z, K, T_wc)
    np.testing.assert_allclose(back, pts, atol=1e-9)


def test_transforms_are_inverse():
    pose = cam.Pose(1, 2, 3, 0.1, 0.2, 0.3)
    np.testing.assert_allclose(
        cam.world_from_camera(pose) @ cam.camera_from_world(pose), np.eye(4), atol=1e-12
    )


def test_nadir_camera_orientation():
    """Image up is the drone's forward axis; image right is the drone's right."""
    pose = cam.Pose(0, 0, 10, yaw=0.7)
    K = cam.intrinsics_for().K
    T_cw = cam.camera_from_world(pose)
    fwd = np.array([[math.cos(0.7), math.sin(0.7), 0.0]])
    left = np.array([[-math.sin(0.7), math.cos(0.7), 0.0]])
    uv_f, _ = cam.project(fwd, K, T_cw)
    uv_l, _ = cam.project(left, K, T_cw)
    assert uv_f[0, 1] < K[1, 2] and uv_f[0, 0] == pytest.approx(K[0, 2])
    assert uv_l[0, 0] < K[0, 2] and uv_l[0, 1] == pytest.approx(K[1, 2])


def test_backproject_uses_pixel_centres():
    K = cam.intrinsics_for(640, 480).K
    depth = np.full((480, 640), 10.0, np.float32)
    pts = cam.backproject(depth, K)
    # Pixel (319, 239) has its centre at (319.5, 239.5); the principal point is (320.5, 240.5).
    assert pts[239, 319, 0] == pytest.approx((319.5 - 320.5) / K[0, 0] * 10.0, rel=1e-6)
    assert pts.shape == (480, 640, 3)
    with pytest.raises(ValueError):
        cam.backproject(np.zeros(5), K)


@pytest.mark.parametrize("yaw_drone", [0.0, 1.0, -2.0, math.pi])
@pytest.mark.parametrize("yaw_car", [0.0, 0.5, -1.7, 3.0])
def test_image_heading_round_trip(yaw_drone, yaw_car):
    pose = cam.Pose(0, 0, 15, yaw=yaw_drone)
    a = cam.image_heading(yaw_car, cam.camera_from_world(pose))
    assert wrap_angle(a - (math.pi / 2 + yaw_car - yaw_drone)) == pytest.approx(0, abs=1e-9)
    back = cam.world_heading(a, cam.world_from_camera(pose))
    assert wrap_angle(back - yaw_car) == pytest.approx(0, abs=1e-9)


def test_pose_from_array_checks_length():
    assert cam.Pose.from_array([1, 2, 3, 0, 0, 0]).z == 3
    with pytest.raises(ValueError, match="6 values"):
        cam.Pose.from_array([1, 2, 3])
