"""Where a dataset frame's car and drone go: the random draws of one frame attempt.

The car stands on the road (random arc length, lateral offset within the lane, heading =
road direction +- ``heading_noise_deg``, a share at random headings); the drone flies
``altitude_m`` above the ground below it, placed so the car lands at a drawn pixel
(inside, or across an image edge for border cuts), with random yaw and small roll and
pitch. Negatives put the drone over the road with no car. ``cfg`` is a
``generate.DatasetConfig``.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from uavguide.angles import wrap_angle
from uavguide.perception import camera

if TYPE_CHECKING:
    from uavguide.datasets.generate import DatasetConfig


def _road_sample(world, rng: np.random.Generator, margin: float) -> tuple[float, ...]:
    lo, hi = margin, max(margin, world.length - margin)
    s = float(rng.uniform(lo, hi))
    x, y, z, yaw = (float(v) for v in world.road_point(s))
    return x, y, z, yaw


def _angles(rng: np.random.Generator, cfg: DatasetConfig) -> tuple[float, float, float]:
    rp = math.radians(cfg.roll_pitch_max_deg)
    roll, pitch = (float(v) for v in rng.uniform(-rp, rp, size=2))
    yaw = float(rng.uniform(-math.pi, math.pi))
    return roll, pitch, yaw


def _target_pixel(rng, cfg: DatasetConfig, kind: str, car_len_px: float) -> tuple[float, float]:
    """Where the car centre should land in the image (continuous pixel coordinates)."""
    w, h = cfg.width, cfg.height
    if kind == "border":
        edge = int(rng.integers(4))  # 0 left, 1 right, 2 top, 3 bottom
        inside = float(rng.uniform(*cfg.border_cut_range)) * car_len_px
        along = float(rng.uniform(0.0, w if edge >= 2 else h))
        if edge == 0:
            return inside, along
        if edge == 1:
            return w - inside, along
        if edge == 2:
            return along, inside
        return along, h - inside
    m = cfg.interior_margin * car_len_px
    mu, mv = min(m, w / 2.0), min(m, h / 2.0)
    return float(rng.uniform(mu, w - mu)), float(rng.uniform(mv, h - mv))


def drone_over_point(
    world, p_world: np.ndarray, uv, angles, altitude: float, K: np.ndarray
) -> camera.Pose:
    """Drone pose with ``angles`` (roll, pitch, yaw) that sees ``p_world`` at pixel ``uv``
    while ``altitude`` above the ground below it.

    The camera sits at C(t) = p - t * ray (t = the point's z-depth); the nearest t with
    C.z - ground(C.xy) = altitude is found by three rounds of a 64-point grid search
    (robust on steep slopes, where a fixed-point iteration diverges)."""
    roll, pitch, yaw = angles
    R = camera.world_from_camera(camera.Pose(0.0, 0.0, 0.0, roll, pitch, yaw))[:3, :3]
    ray = R @ np.array([(uv[0] - K[0, 2]) / K[0, 0], (uv[1] - K[1, 2]) / K[1, 1], 1.0])
    lo, hi = 0.0, (altitude + 200.0) / max(-ray[2], 1e-3)  # [m] z-depth bracket
    for _ in range(3):
        t = np.linspace(lo, hi, 64)
        c = p_world[None, :] - t[:, None] * ray[None, :]  # (64, 3)
        excess = c[:, 2] - np.asarray(world.ground_height(c[:, 0], c[:, 1])) - altitude
        above = np.flatnonzero(excess >= 0.0)
        if len(above) == 0:
            break  # never high enough in the bracket: keep the top of it
        k = int(above[0])
        lo, hi = (t[k - 1], t[k]) if k > 0 else (t[0], t[0])
    t_best = hi
    c = p_world - t_best * ray
    return camera.Pose(float(c[0]), float(c[1]), float(c[2]), roll, pitch, yaw)


def sample_frame(world, renderer, cfg: DatasetConfig, rng: np.random.Generator, kind: str):
    """Place the car (or remove it) in ``renderer`` and return the drone pose."""
    roll, pitch, yaw = _angles(rng, cfg)
    altitude = float(rng.uniform(*cfg.altitude_m))
    if kind == "negative":
        x, y, _, road_yaw = _road_sample(world, rng, cfg.road_end_margin_m)
        r = float(rng.uniform(0.0, cfg.negative_offset_m))
        a = float(rng.uniform(-math.pi, math.pi))
        x, y = x + r * math.cos(a), y + r * math.sin(a)
        renderer.set_car(None)
        g = float(np.asarray(world.ground_height(x, y)))
        return camera.Pose(x, y, g + altitude, roll, pitch, yaw), None
    x, y, _, road_yaw = _road_sample(world, rng, cfg.road_end_margin_m)
    lat_max = max(0.0, min(cfg.car_lateral_max_m, world.road_width / 2.0 - 0.9))
    lat = float(rng.uniform(-lat_max, lat_max))
    cx, cy = x - math.sin(road_yaw) * lat, y + math.cos(road_yaw) * lat
    if rng.random() < cfg.random_heading_share:
        car_yaw = float(rng.uniform(-math.pi, math.pi))
    else:
        noise = math.radians(cfg.heading_noise_deg)
        car_yaw = wrap_angle(road_yaw + float(rng.uniform(-noise, noise)))
    state = renderer.set_car(cx, cy, car_yaw)
    geo = renderer.car_geometry
    centre = camera.transform_points(
        state.world_from_body(), np.array([0.0, 0.0, geo.centre_height_m])
    )
    K = renderer.K
    car_len_px = K[0, 0] * geo.length_m / max(altitude - geo.centre_height_m, 1.0)
    uv = _target_pixel(rng, cfg, kind, car_len_px)
    pose = drone_over_point(world, centre, uv, (roll, pitch, yaw), altitude, K)
    return pose, (cx, cy, car_yaw)


def frame_kind(cfg: DatasetConfig, rng: np.random.Generator) -> str:
    u = rng.random()
    if u < cfg.negative_share:
        return "negative"
    if u < cfg.negative_share + cfg.border_cut_share:
        return "border"
    return "car"


def frame_look(cfg: DatasetConfig, rng: np.random.Generator) -> str:
    if cfg.look != "mixed":
        return cfg.look
    return "winter" if rng.random() < cfg.winter_share else "summer"


def poses_along_road(world, step_m: float, rng: np.random.Generator, height_m: float = 17.0,
                     max_offset_m: float = 2.0, max_yaw_deg: float = 30.0):  # fmt: skip
    """Drone poses ``height_m`` above the true road every ``step_m`` of it (not its ends),
    up to ``max_offset_m`` aside and yawed up to ``max_yaw_deg`` off the road, level: the
    road benchmarks' and studies' views of a mapping flight (the truth places them)."""
    for s in np.arange(step_m, world.length - step_m, step_m):
        x, y, z, yaw = (float(v) for v in world.road_point(s))
        off = rng.uniform(-max_offset_m, max_offset_m)
        dyaw = np.radians(rng.uniform(-max_yaw_deg, max_yaw_deg))
        yield camera.Pose(x - off * np.sin(yaw), y + off * np.cos(yaw), z + height_m, 0.0, 0.0,
                          wrap_angle(yaw + dyaw))  # fmt: skip
