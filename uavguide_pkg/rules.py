"""The challenge's rules and the world's label contract, shared by every package."""

from __future__ import annotations

# Semantic ids of the rendered masks (datasets), the road truth (training) and the
# road segmenters' labels (perception).
SEM_GROUND, SEM_ROAD, SEM_CAR, SEM_OBJECT = 0, 1, 2, 3
SEMANTIC_NAMES = {SEM_GROUND: "ground", SEM_ROAD: "road", SEM_CAR: "car", SEM_OBJECT: "object"}

MAX_HEIGHT_M = 20.0  # [m] the drone flies at most this high above the ground below it
SPEED_CAP_MPS = 9.72  # [m/s] 35 km/h, the car's speed cap
