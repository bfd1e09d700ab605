"""The one description of the car (a Toyota Prius, as in the challenge).

The renderer draws it, the labels measure it, the refinement and the detection window
size their priors from it, and the bicycle model drives it. Body frame: origin at the
chassis centre on the ground, x forward, y left, z up.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Car:
    """Dimensions, axles and paint of the car."""

    length_m: float = 4.5  # [m] bumper to bumper
    width_m: float = 1.8  # [m]
    height_m: float = 1.5  # [m]
    centre_height_m: float = 0.75  # [m] height of the labelled car centre above the ground
    wheelbase_m: float = 2.86  # [m] L = front_axle_m + rear_axle_m
    front_axle_m: float = 1.41  # [m] front axle ahead of the chassis centre (l_f)
    rear_axle_m: float = 1.45  # [m] rear axle behind the chassis centre (l_r)
    track_m: float = 1.56  # [m]
    wheel_radius_m: float = 0.31  # [m]
    wheel_width_m: float = 0.2  # [m]
    max_steer_rad: float = 0.6458  # [rad] road-wheel angle limit
    paint: tuple[float, float, float] = (0.85, 0.06, 0.05)  # summer albedo of the body

    @property
    def diagonal_m(self) -> float:
        """[m] the body's diagonal in the ground plane."""
        return math.hypot(self.length_m, self.width_m)

    @property
    def front_point(self) -> tuple[float, float, float]:
        """[m] body frame: the front bumper at the centre's height (the heading keypoint)."""
        return (self.length_m / 2.0, 0.0, self.centre_height_m)

    @property
    def rear_point(self) -> tuple[float, float, float]:
        """[m] body frame: the rear bumper at the centre's height."""
        return (-self.length_m / 2.0, 0.0, self.centre_height_m)


PRIUS = Car()
