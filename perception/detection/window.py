"""The detection window: the part of a frame round a tracked car that is rendered and searched.

While a car's track is fresh, the following loop renders and runs the detector on a
window round where the car is predicted (its projected diagonal plus a margin each
side) instead of the whole frame: the same pixels there, a fraction of the work.
"""

from __future__ import annotations

import math

import numpy as np

from uavguide.car import PRIUS, Car


def car_box_corners(car: Car = PRIUS) -> np.ndarray:
    """(8, 3) [m] corners of the car's body box in its body frame (x forward, y left,
    z up from the ground under the car)."""
    hl, hw, h = car.length_m / 2, car.width_m / 2, car.height_m
    return np.array([[sx * hl, sy * hw, z] for sx in (-1, 1) for sy in (-1, 1) for z in (0, h)])


def detection_window(uv, z_m: float, fx: float, diag_m: float, margin_px: int, multiple: int,
                     size: tuple[int, int]) -> tuple[int, int, int, int] | None:  # fmt: skip
    """(u0, v0, w, h) [px] of the window round a car centred at pixel ``uv``, ``z_m`` [m]
    deep: its projected diagonal ``diag_m`` (``Car.diagonal_m``) plus ``margin_px`` each
    side, sides rounded up to ``multiple`` and kept inside the frame ``size`` (W, H); None
    when that is the whole frame."""
    side = int(math.ceil((fx * diag_m / z_m + 2 * margin_px) / multiple)) * multiple
    W, H = (size[0] // multiple) * multiple, (size[1] // multiple) * multiple
    w, h = min(side, W), min(side, H)
    if w >= W and h >= H:
        return None
    u0 = int(min(max(round(uv[0] - w / 2), 0), size[0] - w))
    v0 = int(min(max(round(uv[1] - h / 2), 0), size[1] - h))
    return (u0, v0, w, h)
