"""Sensor noise of the rendered frames: the stereo depth law and the RGB sensor's noise.

Both draw from cheap tables instead of ``rng.standard_normal``: a frame's raw random
bytes index an inverse-CDF table of standard-normal quantiles (``std_normal_u16`` for the
depth, 65536 levels; ``uniform_u8`` indexes a 256-level table for the RGB noise).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from uavguide.perception import camera

NOISE_MODELS = ("none", "stereo")


def check(cond: bool, name: str, value, what: str) -> None:
    """Raise ValueError "``name`` must be ``what``, got ``value``" unless ``cond``."""
    if not cond:
        raise ValueError(f"{name} must be {what}, got {value!r}")


@dataclass(frozen=True)
class NoiseConfig:
    """Depth-sensor noise.

    ``model="stereo"``: the standard stereo law, sigma_z = z^2 * subpixel_px / (f_px *
    baseline_m), with f_px the focal length [px] of the physical sensor, ``sensor_width_px``
    wide across the render's HFOV (554.25 px for 640 px at 60 deg). The noise per pixel is
    therefore that of one sensor whatever resolution is rendered (a smaller render acts as
    a subsampled view of it). Defaults: baseline 0.12 m, subpixel 0.01 px, so sigma_z =
    z^2 * 1.50e-4 /m: 0.015 m at 10 m, 0.034 m at 15 m, 0.060 m at 20 m. Pixels whose
    depth jumps by more than ``edge_threshold_m`` to a 4-neighbour (object and car
    edges, holes) drop out (0) with probability ``edge_dropout``; depth is then rounded
    to ``quantize_mm`` (0 = no rounding). ``model="none"`` gives the exact depth.
    """

    model: str = "stereo"
    baseline_m: float = 0.12  # [m]
    subpixel_px: float = 0.01  # [px] disparity error (1 sigma)
    sensor_width_px: int = 640  # [px] width of the physical sensor the law refers to
    edge_threshold_m: float = 0.25  # [m] depth jump that marks an edge pixel
    edge_dropout: float = 0.5  # probability an edge pixel has no return
    quantize_mm: float = 1.0  # [mm] depth step; 0 = none

    def __post_init__(self):
        check(self.model in NOISE_MODELS, "noise.model", self.model, f"one of {NOISE_MODELS}")
        check(self.baseline_m > 0, "noise.baseline_m", self.baseline_m, "> 0")
        check(self.subpixel_px >= 0, "noise.subpixel_px", self.subpixel_px, ">= 0")
        check(self.sensor_width_px > 0, "noise.sensor_width_px", self.sensor_width_px, "> 0")
        check(self.edge_threshold_m > 0, "noise.edge_threshold_m", self.edge_threshold_m, "> 0")
        check(0.0 <= self.edge_dropout <= 1.0, "noise.edge_dropout", self.edge_dropout, "in [0, 1]")
        check(self.quantize_mm >= 0, "noise.quantize_mm", self.quantize_mm, ">= 0")


@functools.cache
def gauss_table(n: int) -> np.ndarray:
    """Standard-normal quantiles at the centres of n equal-probability bins, float32."""
    from scipy.special import ndtri

    return ndtri((np.arange(n) + 0.5) / n).astype(np.float32)


def std_normal_u16(rng: np.random.Generator, shape) -> np.ndarray:
    """float32 standard normals via a 65536-level inverse-CDF table (tails cut at 4.3 sigma).

    ``rng.standard_normal(dtype=float32)`` costs ~4 ms for 640x480 on this machine; raw
    bytes plus one table gather cost a fraction of that.
    """
    n = int(np.prod(shape))
    idx = np.frombuffer(rng.bytes(2 * n), dtype=np.uint16)
    return np.take(gauss_table(65536), idx).reshape(shape)


def uniform_u8(rng: np.random.Generator, shape) -> np.ndarray:
    """Uniform uint8 indices, cheap enough for one per pixel and channel."""
    return np.frombuffer(rng.bytes(int(np.prod(shape))), dtype=np.uint8).reshape(shape)


def stereo_k(noise: NoiseConfig, hfov_deg: float) -> float:
    """The stereo law's constant [1/m]: sigma_z = z^2 * stereo_k (see ``NoiseConfig``)."""
    f_sensor = camera.intrinsics_for(noise.sensor_width_px, noise.sensor_width_px, hfov_deg)
    return noise.subpixel_px / (f_sensor.fx * noise.baseline_m)


def depth_noise(depth: np.ndarray, noise: NoiseConfig, k: float, rng: np.random.Generator,
                sigma_scale: float = 1.0) -> np.ndarray:  # fmt: skip
    """(H, W) float32 [m] ``depth`` (0 = no return) with the noise of ``noise``: the
    stereo law with constant ``k`` (``stereo_k``) times ``sigma_scale``, edge dropouts and
    quantisation. ``model="none"`` returns ``depth`` itself."""
    if noise.model == "none":
        return depth
    valid = depth > 0
    # edges on the clean depth: a jump to any 4-neighbour (holes count as jumps)
    edge = np.zeros(depth.shape, dtype=bool)
    jx = np.abs(np.diff(depth, axis=1)) > noise.edge_threshold_m
    jy = np.abs(np.diff(depth, axis=0)) > noise.edge_threshold_m
    edge[:, 1:] |= jx
    edge[:, :-1] |= jx
    edge[1:, :] |= jy
    edge[:-1, :] |= jy
    sigma = depth * depth * np.float32(k * sigma_scale)
    noisy = depth + sigma * std_normal_u16(rng, depth.shape)
    noisy = np.maximum(noisy, np.float32(0.0))
    if noise.edge_dropout > 0:
        idx = np.flatnonzero(edge & valid)
        drop = idx[rng.random(len(idx)) < noise.edge_dropout]
        noisy.reshape(-1)[drop] = 0.0
    if noise.quantize_mm > 0:
        q = np.float32(noise.quantize_mm * 1e-3)
        noisy = np.round(noisy / q) * q
    noisy[~valid] = 0.0
    return noisy.astype(np.float32, copy=False)
