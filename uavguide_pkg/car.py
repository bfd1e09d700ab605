"""The one description of the car (a Toyota Prius, as in the challenge).

The renderer draws it, the labels measure it, the refinement and the detection window
size their priors from it, and the bicycle model drives it. Body frame: origin at the
chassis centre on the ground, x forward, y left, z up.
"""

from __future__ import annotations

import colorsys
import math
from dataclasses import dataclass

import numpy as np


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
    # side profile, rear to front: (x [m], roof/top height [m], body width [m], width of
    # the top surface [m]); Kamm tail at the back, roof peak set back, windscreen, low
    # sloping bonnet, low nose. The renderer lofts the body through these stations; the
    # refinement tells a car's front from its back by them (``top_height``).
    profile: tuple[tuple[float, float, float, float], ...] = (
        (-2.25, 0.92, 1.62, 1.40),
        (-2.17, 1.04, 1.74, 1.50),
        (-2.00, 1.10, 1.80, 1.30),
        (-1.55, 1.36, 1.80, 1.28),
        (-1.00, 1.48, 1.80, 1.26),
        (-0.45, 1.50, 1.80, 1.26),
        (0.20, 1.38, 1.80, 1.30),
        (0.75, 1.00, 1.80, 1.50),
        (0.90, 0.96, 1.80, 1.66),
        (1.50, 0.89, 1.80, 1.70),
        (2.00, 0.80, 1.76, 1.62),
        (2.25, 0.66, 1.56, 1.36),
    )

    @property
    def diagonal_m(self) -> float:
        """[m] the body's diagonal in the ground plane."""
        return math.hypot(self.length_m, self.width_m)

    def top_height(self, x):
        """[m] the body's top above the ground at body-frame ``x`` [m] (a float or an
        array), linear between the ``profile`` stations; the ends' heights beyond them."""
        st = np.asarray(self.profile, dtype=float)
        return np.interp(x, st[:, 0], st[:, 1])

    @property
    def front_point(self) -> tuple[float, float, float]:
        """[m] body frame: the front bumper at the centre's height (the heading keypoint)."""
        return (self.length_m / 2.0, 0.0, self.centre_height_m)

    @property
    def rear_point(self) -> tuple[float, float, float]:
        """[m] body frame: the rear bumper at the centre's height."""
        return (-self.length_m / 2.0, 0.0, self.centre_height_m)


PRIUS = Car()


# -- paint ------------------------------------------------------------------------------
# Named summer albedos of the body (linear [0, 1]); "red" is PRIUS.paint. White stays
# below the snow's 0.92-0.97 so a white car on snow differs in shading only a little:
# depth has to find it.
PAINTS: dict[str, tuple[float, float, float]] = {
    "red": PRIUS.paint,
    "white": (0.88, 0.88, 0.88),
    "black": (0.04, 0.04, 0.045),
    "silver": (0.62, 0.63, 0.65),
    "grey": (0.35, 0.35, 0.36),
    "blue": (0.08, 0.18, 0.65),
    "green": (0.10, 0.45, 0.15),
    "yellow": (0.90, 0.75, 0.08),
    "orange": (0.90, 0.40, 0.05),
}
RANDOM_PAINT = "random"
# random_paint's mixture: achromatic shares (the common car colours and the hard cases on
# snow and asphalt); the rest is chromatic with a uniform hue.
WHITE_SHARE, BLACK_SHARE, GREY_SHARE = 0.15, 0.15, 0.15


def random_paint(rng) -> tuple[float, float, float]:
    """One body albedo drawn from a wide distribution (``rng``: a numpy Generator).

    15 % white (value 0.75-0.95), 15 % black (0.02-0.12), 15 % greys and silvers (0.2-0.75),
    each with saturation under 0.06; the other 55 % hue uniform on the circle, saturation
    0.3-1 and value 0.2-0.95.
    """
    u = float(rng.random())
    hue = float(rng.random())
    if u < WHITE_SHARE:
        sat, val = rng.uniform(0.0, 0.06), rng.uniform(0.75, 0.95)
    elif u < WHITE_SHARE + BLACK_SHARE:
        sat, val = rng.uniform(0.0, 0.06), rng.uniform(0.02, 0.12)
    elif u < WHITE_SHARE + BLACK_SHARE + GREY_SHARE:
        sat, val = rng.uniform(0.0, 0.06), rng.uniform(0.2, 0.75)
    else:
        sat, val = rng.uniform(0.3, 1.0), rng.uniform(0.2, 0.95)
    r, g, b = colorsys.hsv_to_rgb(hue, float(sat), float(val))
    return (round(r, 4), round(g, 4), round(b, 4))


def parse_paint(spec, rng=None) -> tuple[float, float, float]:
    """Body albedo (r, g, b) in [0, 1] from ``spec``: a name of ``PAINTS``, an ``r,g,b``
    triple in [0, 1] (a string or a sequence), or ``random`` (drawn with ``rng``, a numpy
    Generator or a seed). Raises ValueError naming the bad spec."""
    if not isinstance(spec, str):
        spec = ",".join(str(v) for v in spec)
    key = spec.strip().lower()
    if key in PAINTS:
        return PAINTS[key]
    if key == RANDOM_PAINT:
        import numpy as np

        gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        return random_paint(gen)
    parts = key.split(",")
    try:
        rgb = tuple(float(p) for p in parts)
    except ValueError:
        rgb = ()
    if len(rgb) != 3 or not all(0.0 <= v <= 1.0 for v in rgb):
        raise ValueError(
            f"car paint {spec!r}: expected one of {', '.join(PAINTS)}, 'random' or "
            "an 'r,g,b' triple in [0, 1]"
        )
    return rgb


WORLD_PAINT = "world"  # the paint of the world's own car (``world_paint``)


def world_paint(world_name: str) -> tuple[float, float, float]:
    """The car's paint in a world: the Prius's red in the named worlds (world1-3); in a
    generated world (``seed:N``, ``road:PATH``, any name with a ':') one drawn by
    ``random_paint`` from the world's name, so each has a car of its own colour."""
    if ":" not in world_name:
        return PAINTS["red"]
    import zlib

    import numpy as np

    return random_paint(np.random.default_rng(zlib.crc32(world_name.encode())))


def check_paint(spec: str) -> str:
    """``spec`` if ``parse_paint`` accepts it (for configs and argparse), else ValueError."""
    parse_paint(spec, rng=0)
    return spec


def paint_class(rgb) -> str:
    """A coarse colour name of a body albedo, for grouping metrics: black, grey, silver,
    white (saturation under 0.2), else a hue bin: red, orange, yellow, green, cyan, blue,
    purple. Every name of ``PAINTS`` maps to itself."""
    r, g, b = (float(v) for v in rgb)
    hue, sat, val = colorsys.rgb_to_hsv(r, g, b)
    if val < 0.15:
        return "black"
    if sat < 0.2:
        return "white" if val >= 0.75 else "silver" if val >= 0.5 else "grey"
    deg = 360.0 * hue
    for name, top in (("red", 15), ("orange", 40), ("yellow", 70), ("green", 165),
                      ("cyan", 195), ("blue", 260), ("purple", 330)):  # fmt: skip
        if deg < top:
            return name
    return "red"
