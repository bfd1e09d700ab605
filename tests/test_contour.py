"""The seed's minAreaRect baselines find a drawn rotated rectangle and its axis."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from uavguide.perception.detection.baselines import contour_axis_in_box, find_car_contour, fold_axis

CENTER = (300.0, 220.0)  # [px] OpenCV pixel-index coordinates of the drawn rectangle
SIZE = (140.0, 56.0)  # [px] a car seen from ~18 m


def draw_car(angle_deg: float, noise: float = 3.0, seed: int = 0):
    """Snow-white frame with one dark rotated rectangle at image angle ``angle_deg``.

    Image angles are CCW with image-up positive; OpenCV's rectangle angle is clockwise
    on screen (y down), hence the minus.
    """
    rng = np.random.default_rng(seed)
    img = np.clip(rng.normal(240.0, noise, (480, 640, 3)), 0, 255).astype(np.uint8)
    pts = cv2.boxPoints((CENTER, SIZE, -angle_deg))
    cv2.fillPoly(img, [np.round(pts).astype(np.int32)], (40, 60, 150))
    x1, y1 = pts.min(axis=0)
    x2, y2 = pts.max(axis=0) + 1.0
    return img, np.array([x1, y1, x2, y2])


def axis_error_deg(a: float, b: float) -> float:
    return abs(math.degrees(fold_axis(a - b)))


def box_iou(a, b) -> float:
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


@pytest.mark.parametrize("angle", [0.0, 17.0, 45.0, 89.0, 123.0, 160.0, -70.0])
def test_seed_contour_finds_rectangle_and_axis(angle):
    img, true_box = draw_car(angle)
    dets = find_car_contour(img)
    assert len(dets) == 1
    d = dets[0]
    assert axis_error_deg(d.axis, math.radians(angle)) < 2.0
    assert -math.pi / 2 < d.axis <= math.pi / 2
    assert box_iou(d.box, true_box) > 0.85
    assert np.hypot(*(d.center - (np.array(CENTER) + 0.5))) < 2.0  # continuous coords
    assert d.size[0] / d.size[1] == pytest.approx(SIZE[0] / SIZE[1], rel=0.15)


@pytest.mark.parametrize("angle", [0.0, 30.0, 95.0, 150.0])
def test_seed_yolo_contour_axis_in_detector_box(angle):
    img, true_box = draw_car(angle, seed=1)
    # a detector box a few pixels off still gives the axis
    d = contour_axis_in_box(img, true_box + np.array([-4.0, 3.0, 2.0, 5.0]))
    assert d is not None
    assert axis_error_deg(d.axis, math.radians(angle)) < 2.0


def test_seed_contour_rejects_non_car_shapes():
    img = np.full((480, 640, 3), 240, np.uint8)
    assert find_car_contour(img) == []
    cv2.rectangle(img, (100, 100), (160, 160), (30, 30, 30), thickness=-1)  # a square
    cv2.rectangle(img, (300, 300), (304, 304), (30, 30, 30), thickness=-1)  # a speck
    assert find_car_contour(img) == []
    car, _ = draw_car(30.0, noise=0.0)
    car[100:161, 100:161] = 30  # the square again, beside a car
    (d,) = find_car_contour(car)
    assert axis_error_deg(d.axis, math.radians(30.0)) < 2.0


def test_bad_input_is_a_clear_error():
    with pytest.raises(ValueError, match="uint8 RGB"):
        find_car_contour(np.zeros((480, 640, 4), np.float32))
