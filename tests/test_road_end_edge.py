"""The road's end edge in a mask, the end it gives, and a line joined to it."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_road_edges import STEPS, K, W, Z, band_segmentation, ending_band_segmentation

from uavguide.perception.road.edges import add_edges
from uavguide.perception.road.end_edge import end_edge, join_end, road_end


@pytest.mark.parametrize("end_v, slope, min_share", [
    (70.0, 0.3, 0.85),
    # 39 deg across: the far corner lies 2.6 m behind the edge's midpoint, beyond RANSAC's
    # window round the chain's far end; the edge is still taken to it (the window alone
    # puts the midpoint 1.7 m off)
    (110.0, 0.8, 0.95),
])  # fmt: skip
def test_the_end_edge_of_a_slanted_road_end(end_v, slope, min_share):
    seg = ending_band_segmentation(end_v=end_v, end_slope=slope, half_px=50.0)
    add_edges(seg, K, None, **STEPS)
    edge = end_edge(seg, K)
    assert edge is not None
    m_per_px = Z / K[0, 0]
    # the end line v = end_v + slope (u - W/2): its normal out of the road points image-up
    want = np.array([slope, -1.0]) / math.hypot(slope, 1.0)
    assert np.degrees(np.arccos(edge.direction[:2] @ want)) < 2.0
    assert abs(edge.direction[2]) < 1e-6  # in the road's plane
    # its midpoint: the band's centre line (u = W/2) on the end line (v = end_v)
    mid = np.array([(W / 2 - K[0, 2]) * m_per_px, (end_v - K[1, 2]) * m_per_px, Z])
    assert np.linalg.norm(edge.point - mid) < 0.15
    full = math.hypot(100.0, 100.0 * slope) * m_per_px  # [m] corner to corner
    assert min_share * full < edge.length_m <= full * 1.02
    if slope < 0.5:  # a steeper end cuts the sections near it: their median width is less
        assert edge.width_m == pytest.approx(100.0 * m_per_px, rel=0.03)


def test_a_band_that_leaves_the_frame_has_no_end_edge():
    seg = band_segmentation()
    add_edges(seg, K, None, **STEPS)
    assert end_edge(seg, K) is None


def test_road_end_takes_the_whole_edges_near_the_estimate():
    whole = [((10.0 + 0.1 * k, 5.0), (1.0, 0.0), 7.0, 7.0) for k in range(3)]
    cut = [((9.0, 8.0), (0.0, 1.0), 3.0, 7.0)]  # cut by a frame's border
    far = [((40.0, 5.0), (1.0, 0.0), 7.0, 7.0)]  # another end, far from the estimate
    point, direction, n = road_end(whole + cut + far, (10.5, 5.5))
    assert n == 3 and np.allclose(point, (10.1, 5.0)) and np.allclose(direction, (1.0, 0.0))
    assert road_end(cut + far, (10.5, 5.5)) is None


def test_join_end_ends_at_the_point_along_its_direction():
    line = np.column_stack([np.arange(0.0, 50.01, 0.5), np.zeros(101), np.ones(101)])
    a = math.radians(20.0)
    point = np.array([48.0, 1.0])
    out = join_end(line, point, (math.cos(a), math.sin(a)), length_m=6.0)
    assert np.allclose(out[-1, :2], point) and np.allclose(out[:, 2], 1.0)
    last = out[-1, :2] - out[-2, :2]
    assert abs(math.degrees(math.atan2(last[1], last[0])) - 20.0) < 1.5
    kept = out[:, 0] < 42.0 - 1e-9  # before the join the line is the line
    np.testing.assert_array_equal(out[kept], line[line[:, 0] < 42.0 - 1e-9])
    steps = np.linalg.norm(np.diff(out[:, :2], axis=0), axis=1)
    assert steps.max() < 0.55  # no jump where the curve starts
    short = line[:10]  # 4.5 m: too short to join 6 m before a point on it
    assert join_end(short, (4.0, 0.0), (1.0, 0.0)) is short
