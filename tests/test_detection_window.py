"""The detection window's geometry (perception/detection/window.py)."""

from __future__ import annotations

import numpy as np

from uavguide.car import PRIUS
from uavguide.perception.detection.window import car_box_corners, detection_window


def test_detection_window_is_the_cars_diagonal_plus_margins_inside_the_frame():
    fx, size = 277.128, (320, 240)
    diag = PRIUS.diagonal_m
    assert 4.8 < diag < 4.9  # 4.5 x 1.8 m body
    # 17 m deep: 277 * 4.85 / 17 = 79 px, + 2 * 16 = 111 -> 112, centred on the car
    assert detection_window((160.0, 120.0), 17.0, fx, diag, 16, 16, size) == (104, 64, 112, 112)
    # at the frame's corner it is pushed inside, keeping its size
    assert detection_window((3.0, 236.0), 17.0, fx, diag, 16, 16, size) == (0, 128, 112, 112)
    # sides are multiples of the model's and never larger than the frame
    u0, v0, w, h = detection_window((160.0, 120.0), 6.0, fx, diag, 16, 32, size)
    assert w % 32 == 0 and h % 32 == 0 and h <= 224 and (u0, v0) == (160 - w // 2, 8)
    assert detection_window((160.0, 120.0), 2.0, fx, diag, 16, 16, size) is None  # whole frame


def test_car_box_corners_span_the_body():
    c = car_box_corners(PRIUS)
    assert c.shape == (8, 3)
    np.testing.assert_allclose(c.max(0) - c.min(0), [PRIUS.length_m, PRIUS.width_m, PRIUS.height_m])
    assert 2.0 * np.hypot(*c[:, :2].T).max() == PRIUS.diagonal_m
