"""Road edges from a mask: cross sections of a straight band on a known flat surface."""

from __future__ import annotations

import math

import numpy as np

from uavguide.perception import camera
from uavguide.perception.road.edges import add_edges
from uavguide.perception.road.plane import RoadSurface
from uavguide.perception.road.segmentation import REASON_NO_EDGES, REASON_OK, RoadSegmentation

W, H = 320, 240
K = camera.intrinsics_for(W, H).K
Z = 18.0  # [m] the camera's height above the flat road
STEPS = {"trace_step_px": 16.0, "edge_step_px": 6.0, "tangent_halfwin": 3}


def band_segmentation(angle_deg=20.0, half_px=40.0) -> RoadSegmentation:
    """A straight road band through the image centre, ``angle_deg`` off the image's v axis,
    2 ``half_px`` wide, on the plane z = Z (camera frame)."""
    a = math.radians(angle_deg)
    along = np.array([math.sin(a), -math.cos(a)])  # image up, tilted
    vv, uu = np.mgrid[0:H, 0:W] + 0.5
    rel = np.stack([uu - W / 2, vv - H / 2], -1)
    across = rel @ np.array([along[1], -along[0]])
    mask = np.abs(across) <= half_px
    plane = np.array([0.0, 0.0, -1.0, Z])
    height = np.zeros((H, W), np.float32)
    return RoadSegmentation(True, REASON_OK, mask, height, tuple(plane), RoadSurface.flat(plane))


def test_straight_band_gives_its_width_centre_and_direction():
    seg = band_segmentation()
    add_edges(seg, K, None, **STEPS)
    assert seg.ok and len(seg.center_px) > 20
    width_m = 2 * 40.0 * Z / K[0, 0]  # [m] the band's width on the plane
    assert abs(np.median(seg.widths) / width_m - 1) < 0.01  # pixel staircase: ~1 %
    assert np.all(np.abs(seg.widths / width_m - 1) < 0.04)  # the last cuts near the border
    left, right = seg.edges_cam
    assert np.allclose(left[:, 2], Z) and np.allclose(right[:, 2], Z)  # on the surface
    # centre points on the band's centre line, ordered along its direction (image up)
    a = math.radians(20.0)
    rel = seg.center_px - [W / 2, H / 2]
    assert np.abs(rel @ [math.cos(a), math.sin(a)]).max() < 1.0
    assert seg.direction_px[1] < 0 and abs(seg.direction_px @ [math.sin(a), -math.cos(a)]) > 0.999
    assert seg.edges_world is None  # no pose


def test_world_edges_are_the_camera_ones_moved():
    seg = band_segmentation()
    T = camera.world_from_camera(camera.Pose(3.0, -2.0, Z, 0.0, 0.0, 0.4))
    add_edges(seg, K, T, **STEPS)
    np.testing.assert_allclose(seg.edges_world[0], camera.transform_points(T, seg.edges_cam[0]))
    d = seg.direction_world
    assert abs(np.linalg.norm(d) - 1.0) < 1e-9
    along = seg.center_world[:, :2] @ d
    assert np.all(np.diff(along) > 0)


def test_an_empty_mask_has_no_edges():
    seg = band_segmentation()
    seg.mask = np.zeros((H, W), bool)
    add_edges(seg, K, None, **STEPS)
    assert not seg.ok and seg.reason == REASON_NO_EDGES and len(seg.center_px) == 0


def ending_band_segmentation(end_v=70.0, end_slope=0.6, half_px=50.0) -> RoadSegmentation:
    """A vertical road band (u in W/2 +- ``half_px``) from the image's bottom up to an end
    edge across it at a slant: v = ``end_v`` + ``end_slope`` (u - W/2) (a road that ends
    as it turns, seen from above), on the plane z = Z."""
    vv, uu = np.mgrid[0:H, 0:W] + 0.5
    mask = (np.abs(uu - W / 2) <= half_px) & (vv >= end_v + end_slope * (uu - W / 2))
    plane = np.array([0.0, 0.0, -1.0, Z])
    height = np.zeros((H, W), np.float32)
    return RoadSegmentation(True, REASON_OK, mask, height, tuple(plane), RoadSurface.flat(plane))


def test_the_edge_test_drops_the_cuts_into_a_road_end():
    plain, tested = ending_band_segmentation(), ending_band_segmentation()
    add_edges(plain, K, None, **STEPS)
    add_edges(tested, K, None, **STEPS, edge_max_angle_deg=30.0)
    off_plain = np.abs(plain.center_px[:, 0] - W / 2)  # [px] off the band's centre line
    off_tested = np.abs(tested.center_px[:, 0] - W / 2)
    # without the test the traced chain turns into the slanted end: cuts across the
    # road's end, their midpoints far aside of the centre line
    assert off_plain.max() > 10.0
    assert off_tested.max() < 2.0  # with it, the cuts left are the road's own, up to
    # where the end edge begins (its far corner at v = 70 + 0.6 * 50 = 100)
    assert 100.0 <= tested.center_px[:, 1].min() < 100.0 + STEPS["edge_step_px"] * 3


def test_the_edge_test_keeps_a_whole_band():
    plain, tested = band_segmentation(), band_segmentation()
    add_edges(plain, K, None, **STEPS)
    add_edges(tested, K, None, **STEPS, edge_max_angle_deg=30.0)
    # every cut away from the image border stays, the same
    left, right = plain.edges_px
    pts = np.concatenate([left, right])
    margin = np.minimum.reduce([pts[:, 0], W - pts[:, 0], pts[:, 1], H - pts[:, 1]])
    inner = (margin[: len(left)] > 5.0) & (margin[len(left) :] > 5.0)
    kept = {tuple(p) for p in tested.center_px}
    assert all(tuple(p) in kept for p in plain.center_px[inner])
    assert inner.sum() >= len(plain.center_px) - 2
