"""The road's centre line in a frame: the ridge of the mask's distance transform."""

from __future__ import annotations

import numpy as np
import pytest

from uavguide.perception.road.centreline import centre_ridge


def test_centre_ridge_of_a_strip_is_its_middle():
    mask = np.zeros((240, 320), bool)
    mask[:, 100:212] = True  # a vertical road 112 px wide, centre at u = 156
    mask[100:106, 150:160] = False  # a depth dropout inside the road
    px, dist = centre_ridge(mask, grid_px=4, min_m=1.5, tol_cells=1.0, m_per_px=0.06)
    assert len(px) > 50
    assert np.all(np.abs(px[:, 0] - 156.0) <= 6.0)  # within ~1.5 cells of the middle
    assert px[:, 1].min() < 10 and px[:, 1].max() > 230  # runs to the image border
    assert dist.sample(np.array([[156.0, 120.0]]))[0] == pytest.approx(14.0, abs=1.0)
