"""The renderer's config and output names (``render.py``): camera, look, noise, shading.

``RenderConfig`` travels to the render process (``render_process.py``) and into every
run's config; ``OUTPUTS`` are the names ``Renderer.render(outputs=...)`` takes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from uavguide.datasets.noise import NoiseConfig, check
from uavguide.perception import camera

LOOKS = ("summer", "winter")
# "rgb_noise": the colour's sensor noise drawn from the frame's noise stream and dropped, the
# colour not rendered. The stream then moves on as after an "rgb" frame: which frames of a
# run render colour changes no frame's depth noise.
IMAGES = ("depth", "rgb", "mask")
OUTPUTS = IMAGES + ("rgb_noise",)


@dataclass(frozen=True)
class RenderConfig:
    """Camera, look and noise of the rendered frames.

    RGB = albedo * (ambient + (1 - ambient) * max(0, n . sun)) * (1 + texture * noise(p))
    + sensor noise, where noise(p) is a value noise of the world hit point p (it sticks to
    the ground as the camera moves) and the sensor noise is drawn per frame from the rng.
    Winter: everything but the car is snow, white between ``snow_range`` with shading and
    no texture; the car keeps its colour.
    """

    width: int = camera.DEFAULT_WIDTH  # [px]
    height: int = camera.DEFAULT_HEIGHT  # [px]
    hfov_deg: float = camera.DEFAULT_HFOV_DEG  # [deg]; other resolutions keep it
    max_range_m: float = 100.0  # [m] depth past it is 0 (RGB and mask still see it)
    look: str = "summer"
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    sun_direction: tuple[float, float, float] = (0.35, 0.25, 0.90)  # towards the sun, world
    ambient: float = 0.45  # share of light that does not depend on the normal
    texture_amplitude: float = 0.25  # relative albedo modulation of the world texture
    texture_cell_m: float = 0.04  # [m] finest texture cell (~a pixel at 20 m)
    texture_seed: int = 0
    rgb_noise_sigma: float = 2.0  # [8-bit levels] per-pixel, per-channel sensor noise
    snow_range: tuple[float, float] = (0.92, 0.97)  # winter white, darkest and brightest
    seed: int = 0  # rng used when render() gets none
    # the car's body albedo (r, g, b) in [0, 1] (``uavguide.car.parse_paint``); None: the
    # car's own (``Car.paint``). In the config, so a render process paints it too.
    car_paint: tuple[float, float, float] | None = None

    def __post_init__(self):
        for name in ("width", "height"):
            v = getattr(self, name)
            check(isinstance(v, int) and v > 0, name, v, "a positive integer")
        check(1.0 < self.hfov_deg < 179.0, "hfov_deg", self.hfov_deg, "in (1, 179)")
        check(self.max_range_m > 0, "max_range_m", self.max_range_m, "> 0")
        check(self.look in LOOKS, "look", self.look, f"one of {LOOKS}")
        check(isinstance(self.noise, NoiseConfig), "noise", self.noise, "a NoiseConfig")
        s = np.asarray(self.sun_direction, dtype=float)
        check(
            s.shape == (3,) and np.all(np.isfinite(s)) and s[2] > 0,
            "sun_direction",
            self.sun_direction,
            "3 finite numbers pointing up (z > 0)",
        )
        check(0.0 <= self.ambient <= 1.0, "ambient", self.ambient, "in [0, 1]")
        check(
            0.0 <= self.texture_amplitude < 1.0,
            "texture_amplitude",
            self.texture_amplitude,
            "in [0, 1)",
        )
        check(self.texture_cell_m > 0, "texture_cell_m", self.texture_cell_m, "> 0")
        check(self.rgb_noise_sigma >= 0, "rgb_noise_sigma", self.rgb_noise_sigma, ">= 0")
        snow = tuple(self.snow_range)
        check(
            len(snow) == 2 and 0.0 < snow[0] <= snow[1] <= 1.0,
            "snow_range",
            self.snow_range,
            "(low, high) with 0 < low <= high <= 1",
        )
        if self.car_paint is not None:
            p = np.asarray(self.car_paint, dtype=float)
            check(p.shape == (3,) and bool(np.all((p >= 0) & (p <= 1))), "car_paint",
                  self.car_paint, "None or (r, g, b) in [0, 1]")  # fmt: skip

    @property
    def intrinsics(self) -> camera.Intrinsics:
        return camera.intrinsics_for(self.width, self.height, self.hfov_deg)


def check_outputs(outputs: tuple) -> None:
    bad = [o for o in outputs if o not in OUTPUTS]
    if bad:
        raise ValueError(f"outputs: unknown {bad[0]!r}; valid: {list(OUTPUTS)}")
