"""Depth road segmenter: plane, mask, edges, failure modes (synthetic depth, analytic)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from benchmarks.bench_road import time_plane_segmenter
from uavguide.perception import camera
from uavguide.perception.road.plane_segmenter import RoadPlaneConfig, RoadPlaneSegmenter
from uavguide.perception.road.segmentation import (
    REASON_NO_DEPTH,
    REASON_NO_EDGES,
    REASON_NO_PLANE,
    REASON_NOT_BELOW,
    REASON_TOO_FEW,
)

W, H = 320, 240
K = camera.intrinsics_for(W, H).K
NOISE = 1.5e-4  # [1/m] stereo noise sigma = NOISE * z^2 (the renderer's default law)


def angle_deg(n1, n2) -> float:
    c = abs(float(np.dot(n1, n2))) / (np.linalg.norm(n1) * np.linalg.norm(n2))
    return math.degrees(math.acos(min(1.0, c)))


def plane_depth(n_cam, d) -> np.ndarray:
    """Analytic z-depth (H, W) of the plane n . p + d = 0 (camera frame), 0 where missed."""
    den = camera.pixel_rays(K, W, H) @ np.asarray(n_cam, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -d / den
    return np.where(np.isfinite(t) & (t > 0), t, 0.0).astype(np.float32)


DRONE = camera.Pose(0.6, -0.4, 18.0, 0.02, -0.015, 0.15)


def strip_frame(yaw_road=0.35, grade=0.06, width=7.0, bank=0.3, ground_step=None, strip=0.8,
                pose=DRONE):  # fmt: skip
    """Analytic ray casting of a straight graded road through the origin.

    Road surface z = grade * a (a along the road, lateral l left of it), |l| <= width / 2.
    Beside it: ``bank`` [m] higher with vertical faces at |l| = width / 2; with
    ``ground_step`` set, first a flat strip ``strip`` [m] wide that much lower (the
    procedural world's road edge), then the bank.
    Returns depth (H, W), true road mask, T_world_cam, road direction, left normal.
    """
    T = camera.world_from_camera(pose)
    R, o = T[:3, :3], T[:3, 3]
    rays = camera.pixel_rays(K, W, H).reshape(-1, 3) @ R.T  # world directions, cam z = 1
    t_dir = np.array([math.cos(yaw_road), math.sin(yaw_road), 0.0])
    n_left = np.array([-t_dir[1], t_dir[0], 0.0])
    up = np.array([-grade * t_dir[0], -grade * t_dir[1], 1.0])  # normal of z = grade * a

    def hit_plane(offset):  # surface z = grade * a + offset
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (offset - o @ up) / (rays @ up)
        return np.where(t > 0, t, np.inf)

    def lateral(t):
        return (o + rays * np.where(np.isfinite(t), t, 0.0)[:, None]) @ n_left

    half = width / 2.0
    t_road = hit_plane(0.0)
    t_road = np.where(np.abs(lateral(t_road)) <= half, t_road, np.inf)
    t_all = [t_road]
    bank_at = half
    if ground_step is not None:
        t_strip = hit_plane(-ground_step)
        lat = np.abs(lateral(t_strip))
        t_all.append(np.where((lat >= half) & (lat <= half + strip), t_strip, np.inf))
        bank_at = half + strip
    t_bank = hit_plane(bank)
    t_all.append(np.where(np.abs(lateral(t_bank)) >= bank_at, t_bank, np.inf))
    base = 0.0 if ground_step is None else -ground_step
    for sgn in (1.0, -1.0):  # vertical faces up to the bank tops
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (sgn * bank_at - o @ n_left) / (rays @ n_left)
        p = o + rays * np.where(np.isfinite(t) & (t > 0), t, 0.0)[:, None]
        rel = p[:, 2] - grade * (p @ t_dir)
        t_all.append(np.where((t > 0) & (rel >= base) & (rel <= bank), t, np.inf))
    t = np.min(t_all, axis=0)
    depth = np.where(np.isfinite(t), t, 0.0).reshape(H, W).astype(np.float32)
    truth = (t_road <= t).reshape(H, W) & np.isfinite(t_road).reshape(H, W)
    return depth, truth, T, t_dir, n_left


def add_noise(depth, rng, dropout=0.0, scale=1.0):
    noisy = depth + rng.normal(size=depth.shape).astype(np.float32) * scale * NOISE * depth**2
    if dropout:
        noisy[rng.random(depth.shape) < dropout] = 0.0
    return np.where(depth > 0, noisy, 0.0).astype(np.float32)


def iou(a, b) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def lateral_error(points, n_left, half_width, sign):
    """|signed distance of world points from the edge line at sign * half_width| [m]."""
    return np.abs(points[:, :2] @ n_left[:2] - sign * half_width)


# ---------------------------------------------------------------------- plane
def test_segment_recovers_tilted_plane_from_depth():
    rng = np.random.default_rng(1)
    n_cam = np.array([0.08, -0.05, -1.0])
    n_cam /= np.linalg.norm(n_cam)
    depth = add_noise(plane_depth(n_cam, 18.0), rng, dropout=0.02)
    seg = RoadPlaneSegmenter().segment(depth, K)
    assert seg.plane is not None
    assert angle_deg(seg.plane[:3], n_cam) < 0.5
    assert abs(seg.plane[3] - 18.0) < 0.05  # unit normal towards the camera: d = distance
    # The whole view is one plane: no road edges to find, which the result says.
    assert not seg.ok and seg.reason == REASON_NO_EDGES
    assert seg.mask.mean() > 0.9


# ---------------------------------------------------------------------- road strip
def test_strip_with_banks_mask_and_edges_noise_free():
    depth, truth, T, t_dir, n_left = strip_frame()
    seg = RoadPlaneSegmenter().segment(depth, K, T)
    assert seg.ok, seg.reason
    assert iou(seg.mask, truth) >= 0.95
    left, right = seg.edges_world
    assert len(left) >= 20
    assert np.median(lateral_error(left, n_left, 3.5, +1)) < 0.05
    assert np.median(lateral_error(right, n_left, 3.5, -1)) < 0.05
    assert lateral_error(left, n_left, 3.5, +1).max() < 0.12
    assert lateral_error(right, n_left, 3.5, -1).max() < 0.12
    assert np.all(np.abs(seg.center_world[:, :2] @ n_left[:2]) < 0.1)
    # Road direction (the image top's half: drone yaw 0.15, road 0.35 rad) and widths.
    assert seg.direction_world @ t_dir[:2] > math.cos(math.radians(1.0))
    assert abs(np.median(seg.widths) - 7.0) < 0.08
    assert np.mean(np.abs(seg.widths - 7.0) < 0.15) > 0.9
    # Centre points ordered along direction_world.
    along = seg.center_world[:, :2] @ seg.direction_world
    assert np.all(np.diff(along) > 0)
    # The edges lie on the road: heights agree with the graded surface.
    z_true = 0.06 * (left @ t_dir)
    assert np.abs(left[:, 2] - z_true).max() < 0.02


def test_strip_with_banks_noisy_with_dropouts():
    rng = np.random.default_rng(2)
    depth, truth, T, t_dir, n_left = strip_frame()
    seg = RoadPlaneSegmenter().segment(add_noise(depth, rng, dropout=0.02), K, T)
    assert seg.ok, seg.reason
    assert iou(seg.mask, truth) >= 0.95
    left, right = seg.edges_world
    assert np.median(lateral_error(left, n_left, 3.5, +1)) < 0.15
    assert np.median(lateral_error(right, n_left, 3.5, -1)) < 0.15
    assert abs(np.median(seg.widths) - 7.0) < 0.25
    assert np.isnan(seg.height_above_plane[depth == 0]).all() or (depth > 0).all()


def noisy_strip_ious(scale: float, without: RoadPlaneConfig) -> tuple[float, float]:
    """IoU of the default segmenter and of ``without`` on the strip at ``scale`` x the
    spec's noise (0 where a segmenter finds no road)."""
    depth, truth, T, _, _ = strip_frame(ground_step=0.03)
    noisy = add_noise(depth, np.random.default_rng(4), scale=scale)
    segs = (RoadPlaneSegmenter().segment(noisy, K, T),
            RoadPlaneSegmenter(without).segment(noisy, K, T))  # fmt: skip
    return tuple(iou(s.mask, truth) if s.ok else 0.0 for s in segs)


def test_a_frame_noisier_than_the_spec_is_segmented_with_its_own_noise():
    # The depth camera's spec says NOISE; this frame shows 2.5 times as much (another
    # sensor, a hazy day). With the spec's sigma every band is too narrow for it.
    own, spec_only = noisy_strip_ious(2.5, RoadPlaneConfig(noise_margin=0.0))
    assert own >= 0.85 and spec_only < 0.5
    # Within the margin the spec stands: the same road to the pixel.
    depth, _, T, _, _ = strip_frame(ground_step=0.03)
    noisy = add_noise(depth, np.random.default_rng(4), scale=1.1)
    a = RoadPlaneSegmenter().segment(noisy, K, T)
    b = RoadPlaneSegmenter(RoadPlaneConfig(noise_margin=0.0)).segment(noisy, K, T)
    assert a.ok and np.array_equal(a.mask, b.mask) and a.plane == b.plane


def test_at_five_times_the_specs_noise_the_normal_test_widens_with_the_noise():
    # Normals of 5x5-point means 0.5 m apart scatter by ~7 deg at 5x the spec's noise:
    # a fixed 12 deg test rejects most of the road.
    widened, fixed = noisy_strip_ious(5.0, RoadPlaneConfig(normal_sigmas=0.0))
    assert widened >= 0.8 and fixed < 0.5


def test_road_edge_a_few_cm_above_flat_ground():
    """The procedural world's edge: the road 3 cm above flat ground (noise ~5 cm a pixel)."""
    rng = np.random.default_rng(3)
    depth, truth, T, t_dir, n_left = strip_frame(ground_step=0.03)
    seg = RoadPlaneSegmenter().segment(add_noise(depth, rng), K, T)
    assert seg.ok, seg.reason
    assert iou(seg.mask, truth) >= 0.9
    assert abs(np.median(seg.widths) - 7.0) < 0.3
    assert np.median(np.abs(seg.center_world[:, :2] @ n_left[:2])) < 0.15


def test_without_pose_gives_camera_frame_results_only():
    depth, truth, T, _, _ = strip_frame()
    seg = RoadPlaneSegmenter().segment(depth, K)
    assert seg.ok
    assert seg.edges_world is None and seg.center_world is None
    assert seg.direction_world is None and seg.T_world_cam is None
    assert len(seg.edges_px[0]) == len(seg.edges_cam[0]) == len(seg.center_cam) > 0
    # The camera-frame edges equal the world ones moved back.
    with_pose = RoadPlaneSegmenter().segment(depth, K, T)
    back = camera.transform_points(camera.invert_transform(T), with_pose.edges_world[0])
    assert np.allclose(back, with_pose.edges_cam[0])


def test_without_sections_the_same_mask_plane_and_surface():
    rng = np.random.default_rng(4)
    depth, _, T, _, _ = strip_frame()
    depth = add_noise(depth, rng)
    full = RoadPlaneSegmenter().segment(depth, K, T)
    lean = RoadPlaneSegmenter().segment(depth, K, T, sections=False)
    assert full.ok and lean.ok and len(full.center_px) > 0
    assert np.array_equal(full.mask, lean.mask) and full.plane == lean.plane
    np.testing.assert_array_equal(full.height_above_plane, lean.height_above_plane)
    assert np.array_equal(full.surface.plane, lean.surface.plane)
    assert len(lean.center_px) == 0 and lean.edges_world is None


def test_left_edge_is_left_of_the_direction():
    depth, _, T, _, n_left = strip_frame(yaw_road=2.0, pose=camera.Pose(0, 0, 16.0, yaw=2.2))
    seg = RoadPlaneSegmenter().segment(depth, K, T)
    assert seg.ok
    d = seg.direction_world
    left_normal = np.array([-d[1], d[0]])
    left, right = seg.edges_world
    assert np.all((left[:, :2] - right[:, :2]) @ left_normal > 0)


def test_repeatable():
    rng = np.random.default_rng(4)
    depth, _, T, _, _ = strip_frame()
    depth = add_noise(depth, rng, dropout=0.01)
    a = RoadPlaneSegmenter().segment(depth, K, T)
    b = RoadPlaneSegmenter().segment(depth, K, T)
    assert np.array_equal(a.mask, b.mask)
    assert np.allclose(a.edges_world[0], b.edges_world[0])


# ---------------------------------------------------------------------- failures
@pytest.mark.parametrize("fill", [0.0, np.nan, -1.0])
def test_no_valid_depth(fill):
    seg = RoadPlaneSegmenter().segment(np.full((H, W), fill, np.float32), K)
    assert not seg.ok and seg.reason == REASON_NO_DEPTH
    assert seg.mask.shape == (H, W) and not seg.mask.any()
    assert len(seg.center_px) == 0 and seg.plane is None


def test_steep_wall_is_no_road():
    tilt = math.radians(70.0)
    depth = plane_depth([math.sin(tilt), 0.0, -math.cos(tilt)], 8.0)
    seg = RoadPlaneSegmenter().segment(depth, K)
    assert not seg.ok and seg.reason == REASON_NO_PLANE


def test_random_depth_is_no_road():
    rng = np.random.default_rng(5)
    seg = RoadPlaneSegmenter().segment(rng.uniform(1.0, 50.0, (H, W)).astype(np.float32), K)
    assert not seg.ok
    assert seg.reason in (REASON_NO_PLANE, REASON_TOO_FEW, REASON_NOT_BELOW)


def test_tiny_and_sparse_depth():
    seg = RoadPlaneSegmenter()
    assert not seg.segment(np.full((4, 4), 18.0, np.float32), K).ok
    rng = np.random.default_rng(6)
    sparse = np.where(rng.random((H, W)) < 0.01, 18.0, 0.0).astype(np.float32)
    assert not seg.segment(sparse, K).ok
    with pytest.raises(ValueError):
        seg.segment(np.zeros((2, 3, 4), np.float32), K)


def test_time_plane_segmenter_reports_timings():
    depth, _, T, _, _ = strip_frame()
    stats = time_plane_segmenter([(depth, K, T), (depth, K)], repeats=2)
    assert stats["frames"] == 2 and stats["runs"] == 4
    assert stats["resolution"] == f"{W}x{H}"
    assert 0 < stats["median_ms"] <= stats["max_ms"]
    assert stats["ok_share"] == 1.0


def test_config_rejects_bad_values():
    with pytest.raises(ValueError):
        RoadPlaneConfig(ransac_n=2)
    with pytest.raises(ValueError):
        RoadPlaneConfig(center_window=0.0)
