"""Localisation: detection (box, centre pixel, image heading) + depth -> car in the world."""

from __future__ import annotations

import math

import numpy as np
import pytest

from uavguide.angles import wrap_angle
from uavguide.perception import camera as cam
from uavguide.perception.localize import (
    CarFix,
    LocalizeConfig,
    fit_ground_plane,
    localize,
    localize_detections,
    resolve_axis,
)

W, H = 320, 240
K = cam.intrinsics_for(W, H, 60.0).K


def synthetic_scene(pose, car_xy, car_yaw, grade=(0.0, 0.0), roof=1.4, length=4.5, width=1.8):
    """Depth of a tilted ground plane z = gx x + gy y with a box-roofed car standing on it.

    Returns depth (H, W), box xyxy, centre pixel (u, v), image heading, car ground point.
    """
    gx, gy = grade
    n = np.array([-gx, -gy, 1.0])
    n /= np.linalg.norm(n)
    ground = np.array([car_xy[0], car_xy[1], gx * car_xy[0] + gy * car_xy[1]])
    T_wc = cam.world_from_camera(pose)
    T_cw = cam.camera_from_world(pose)
    rays = cam.pixel_rays(K, W, H) @ T_wc[:3, :3].T  # (H, W, 3) world directions, cam z = 1
    o = T_wc[:3, 3]
    d0 = n @ ground
    t_ground = (d0 - n @ o) / (rays @ n)
    t_roof = (d0 + roof - n @ o) / (rays @ n)
    # Car axes in the tilted plane.
    fwd = np.array([math.cos(car_yaw), math.sin(car_yaw), 0.0])
    fwd -= (fwd @ n) * n
    fwd /= np.linalg.norm(fwd)
    left = np.cross(n, fwd)
    hit = o + t_roof[..., None] * rays - (ground + roof * n)
    inside = (np.abs(hit @ fwd) <= length / 2) & (np.abs(hit @ left) <= width / 2)
    depth = np.where(inside, t_roof, t_ground).astype(np.float32)
    corners = np.array(
        [
            ground + sx * length / 2 * fwd + sy * width / 2 * left + sz * n
            for sx in (-1, 1)
            for sy in (-1, 1)
            for sz in (0.0, 1.5)
        ]
    )
    uv, _ = cam.project(corners, K, T_cw)
    box = np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])
    center, _ = cam.project(ground + 0.75 * n, K, T_cw)
    heading = cam.image_heading(car_yaw, T_cw)
    return depth, box, center, heading, ground


@pytest.mark.parametrize(
    ("pose", "car_xy", "car_yaw", "grade"),
    [
        (cam.Pose(0, 0, 18), (0.0, 0.0), 0.3, (0.0, 0.0)),
        (cam.Pose(2, -1, 16, yaw=1.2), (4.0, 2.0), -2.0, (0.08, -0.05)),
        (cam.Pose(-3, 5, 19, 0.02, -0.03, -2.8), (-1.0, 8.0), 3.0, (-0.1, 0.02)),
    ],
)
def test_localize_ground_plane_within_bounds(pose, car_xy, car_yaw, grade):
    depth, box, center, heading, ground = synthetic_scene(pose, car_xy, car_yaw, grade)
    fix = localize(box, center, heading, depth, K, cam.world_from_camera(pose))
    assert fix.ok and fix.method == "ground_plane"
    assert math.hypot(fix.x - ground[0], fix.y - ground[1]) < 0.1
    assert abs(fix.z - ground[2]) < 0.1
    # Small camera tilts leave the heading conversion (nadir assumption) within 1 deg.
    assert abs(math.degrees(wrap_angle(fix.yaw - car_yaw))) < 1.0


def test_localize_with_depth_noise_and_dropouts():
    rng = np.random.default_rng(3)
    pose = cam.Pose(1, 1, 17, yaw=0.4)
    depth, box, center, heading, ground = synthetic_scene(pose, (2.0, -1.0), 1.0, (0.05, 0.03))
    noisy = depth * (1 + rng.normal(0, 0.003, depth.shape)).astype(np.float32)
    noisy[rng.random(depth.shape) < 0.2] = 0.0  # dropouts
    noisy[rng.random(depth.shape) < 0.02] -= 3.0  # spurious near returns (snow, bushes)
    fix = localize(box, center, heading, noisy, K, cam.world_from_camera(pose))
    assert fix.ok
    assert math.hypot(fix.x - ground[0], fix.y - ground[1]) < 0.1


def test_top_surface_fallback_when_ring_is_empty():
    pose = cam.Pose(0, 0, 18)
    depth, box, center, heading, ground = synthetic_scene(pose, (0.0, 0.0), 0.0)
    ring_free = depth.copy()
    x0, y0, x1, y1 = box.astype(int)
    keep = np.zeros_like(depth, bool)
    keep[y0 : y1 + 1, x0 : x1 + 1] = True
    ring_free[~keep] = 0.0  # only box pixels return: no ground ring
    fix = localize(box, center, heading, ring_free, K, cam.world_from_camera(pose))
    assert fix.ok and fix.method == "top_surface"
    assert math.hypot(fix.x - ground[0], fix.y - ground[1]) < 0.1


def test_no_depth_gives_no_fix():
    pose = cam.Pose(0, 0, 18)
    depth = np.zeros((H, W), np.float32)
    fix = localize([100, 100, 140, 120], (120, 110), 0.0, depth, K, cam.world_from_camera(pose))
    assert not fix.ok and "valid depths" in fix.reason


def test_fit_ground_plane_rejects_objects():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-5, 5, (200, 2))
    z = 0.1 * xy[:, 0] - 0.05 * xy[:, 1] + 2.0
    z[:20] += 3.0  # a rock / tree in the ring
    n, d = fit_ground_plane(np.column_stack([xy, z]), LocalizeConfig())
    expect = np.array([-0.1, 0.05, 1.0]) / np.linalg.norm([-0.1, 0.05, 1.0])
    np.testing.assert_allclose(n, expect, atol=1e-6)
    assert d == pytest.approx(2.0 * expect[2], abs=1e-6)


def test_resolve_axis():
    assert resolve_axis(0.1, 3.0) == pytest.approx(wrap_angle(0.1 + math.pi))
    assert resolve_axis(0.1, 0.5) == pytest.approx(0.1)
    assert resolve_axis(-3.0, None) == pytest.approx(-3.0)


class _Dets:
    def __init__(self, boxes, scores, headings, centers):
        self.boxes, self.scores = np.asarray(boxes), np.asarray(scores)
        self.headings, self.centers = np.asarray(headings), np.asarray(centers)


def test_localize_detections_picks_nearest_prediction_and_handles_empty():
    pose = cam.Pose(0, 0, 18)
    depth, box, center, heading, ground = synthetic_scene(pose, (0.0, 0.0), 0.0)
    far = box + np.array([150, 0, 150, 0])
    dets = _Dets([far, box], [0.9, 0.6], [0.0, heading], [center + [150, 0], center])
    fix = localize_detections(dets, depth, K, cam.world_from_camera(pose), predicted_uv=center)
    assert fix.ok and math.hypot(fix.x - ground[0], fix.y - ground[1]) < 0.1
    empty = _Dets(np.zeros((0, 4)), [], [], np.zeros((0, 2)))
    none = localize_detections(empty, depth, K, cam.world_from_camera(pose))
    assert isinstance(none, CarFix) and not none.ok


def test_localize_rendered_frames_from_label_detections():
    """Rendered winter frames (stereo depth noise, slopes, random drone offsets/yaw): a
    detection made from the truth labels (box, centre pixel, image heading) localises the
    car chassis centre within 0.1 m and its heading within 1 deg."""
    from uavguide.datasets.labels import car_labels
    from uavguide.datasets.render import RenderConfig, Renderer
    from uavguide.datasets.world import World, WorldConfig

    world = World(WorldConfig(seed=5, length_min_m=120.0, length_max_m=120.0, n_trees=60,
                              n_rocks=40, descent_min_m=10.0, descent_max_m=12.0))  # fmt: skip
    renderer = Renderer(world, RenderConfig(width=W, height=H, look="winter"))
    rng = np.random.default_rng(1)
    pos_err, yaw_err = [], []
    for s in np.linspace(5.0, world.length - 5.0, 12):
        x, y, z, yaw = (float(a) for a in world.road_point(s))
        car = renderer.set_car(x + rng.normal(0, 1.0), y + rng.normal(0, 1.0),
                               yaw + rng.normal(0, 0.3))  # fmt: skip
        pose = cam.Pose(car.x + rng.normal(0, 2.5), car.y + rng.normal(0, 2.5),
                        z + rng.uniform(15, 19), yaw=yaw + rng.normal(0, 0.5))  # fmt: skip
        frame = renderer.render(pose, rng=rng)
        label = car_labels(frame)
        bx, by, bw, bh = label["bbox"]
        fix = localize([bx, by, bx + bw, by + bh], label["center"], label["heading"],
                       frame.depth, frame.K, frame.T_world_cam)  # fmt: skip
        assert fix.ok
        pos_err.append(math.hypot(fix.x - car.x, fix.y - car.y))
        yaw_err.append(abs(math.degrees(wrap_angle(fix.yaw - car.yaw))))
    assert max(pos_err) < 0.1, pos_err
    assert max(yaw_err) < 1.0, yaw_err
