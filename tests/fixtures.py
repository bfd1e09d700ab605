"""Stand-ins for the product's inputs, for tests (not the product path)."""

from __future__ import annotations

import numpy as np


def fixture_map(world, noise_m: float = 0.03, seed: int = 0, spacing_m: float = 0.5):
    """A ``RoadMap`` of the world's TRUE centre line every ``spacing_m`` with smooth
    lateral noise of about ``noise_m`` std, standing in for a summer map (the product
    maps the road from depth: ``pipeline.mapping``).

    Following needs only ``.centerline`` (N, 3) of a map."""
    from uavguide.perception.road.map_file import RoadMap

    rng = np.random.default_rng(seed)
    s = np.append(np.arange(0.0, world.length, spacing_m), world.length)
    x, y, z, yaw = world.road_point(s)
    k = np.ones(9) / 9.0  # smooth the noise over ~4 m, like a fitted map's error
    e = np.convolve(rng.normal(0.0, noise_m * 3.0, len(s) + 8), k, mode="valid")
    pts = np.column_stack([x - np.sin(yaw) * e, y + np.cos(yaw) * e, z])
    s_map = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts[:, :2], axis=0).T))])
    return RoadMap(centerline=pts, s=s_map, width=float(world.road_width),
                   widths=np.full(len(s), float(world.road_width)), world=world.name,
                   settings={"source": "TEST FIXTURE: true centre line + noise",
                             "noise_m": noise_m, "seed": seed})  # fmt: skip
