"""Detection labels of the car in a rendered frame: box, oriented box, heading keypoints.

The labels come from the frame's mask (the car's pixels) and from projecting the car's
body points (``uavguide.car.Car``: length, width, centre height, front and rear
keypoints) with the frame's K and pose.
"""

from __future__ import annotations

import math

import numpy as np

from uavguide.angles import wrap_angle
from uavguide.car import PRIUS, Car
from uavguide.perception import camera
from uavguide.rules import SEM_CAR


def _polygon_fraction_inside(poly: np.ndarray, width: int, height: int) -> float:
    """Share of a convex polygon's area (N, 2) inside the image [0, W] x [0, H]."""
    import cv2

    area = abs(cv2.contourArea(poly.astype(np.float32)))
    if area <= 1e-9:
        return 1.0
    img = np.array([[0, 0], [width, 0], [width, height], [0, height]], dtype=np.float32)
    inter, _ = cv2.intersectConvexConvex(poly.astype(np.float32), img)
    return float(np.clip(inter / area, 0.0, 1.0))


def car_labels(frame, car: Car = PRIUS) -> dict | None:
    """Detection labels of the car ``car`` in ``frame`` (a ``render.Frame`` with its mask);
    None if no car pixel.

    bbox: COCO [x, y, w, h] of the car pixels (continuous coordinates: x = min column,
    w = max column + 1 - x). obb: [cx, cy, w, h, angle] of the body's length x width
    rectangle at the centre height (w along the length [px], angle = heading). heading:
    image angle atan2(-(vf - vr), uf - ur) of the projected front and rear keypoints
    (full 360 deg, correct under roll and pitch). center: [u, v] of the centre.
    keypoints: [uf, vf, 2|1, ur, vr, 2|1] (2 inside the image, 1 outside).
    visible_fraction: car pixels / the unoccluded car's pixels, times the share of the
    projected footprint inside the image (an estimate at the border). area: car pixels.
    """
    if frame.mask is None:
        raise ValueError("car_labels needs a frame rendered with outputs including 'mask'")
    if frame.car is None:
        return None
    ys, xs = np.nonzero(frame.mask == SEM_CAR)
    if len(xs) == 0:
        return None
    h, w = frame.mask.shape
    T_cam_world = camera.invert_transform(frame.T_world_cam)
    hl, hw, hc = car.length_m / 2.0, car.width_m / 2.0, car.centre_height_m
    body = np.array(
        [
            [0.0, 0.0, hc],  # centre
            car.front_point,
            car.rear_point,
            [hl, 0.0, hc],  # front and rear edge centres of the rectangle
            [-hl, 0.0, hc],
            [0.0, hw, hc],  # left and right
            [0.0, -hw, hc],
            [hl, hw, hc],  # rectangle corners, in order
            [-hl, hw, hc],
            [-hl, -hw, hc],
            [hl, -hw, hc],
        ]
    )
    pts = camera.transform_points(frame.car.world_from_body(), body)
    uv, _ = camera.project(pts, frame.K, T_cam_world)
    (uc, vc), (uf, vf), (ur, vr) = uv[0], uv[1], uv[2]
    heading = wrap_angle(math.atan2(-(vf - vr), uf - ur))
    obb_w = float(np.linalg.norm(uv[3] - uv[4]))
    obb_h = float(np.linalg.norm(uv[5] - uv[6]))

    def vis(u, v):
        return 2 if (0.0 <= u < w and 0.0 <= v < h) else 1

    x0, y0 = int(xs.min()), int(ys.min())
    area = int(len(xs))
    inside = _polygon_fraction_inside(uv[7:11], w, h)
    if frame.car_pixels_unoccluded > 0:
        visible = min(1.0, area / frame.car_pixels_unoccluded) * inside
    else:
        visible = inside
    return {
        "bbox": [float(x0), float(y0), float(xs.max() + 1 - x0), float(ys.max() + 1 - y0)],
        "obb": [float(uc), float(vc), obb_w, obb_h, float(heading)],
        "heading": float(heading),
        "center": [float(uc), float(vc)],
        "keypoints": [float(uf), float(vf), vis(uf, vf), float(ur), float(vr), vis(ur, vr)],
        "visible_fraction": float(visible),
        "area": area,
    }
