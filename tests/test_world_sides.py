"""The road's sides per world: the sink under the road and the shoulder mix vary across
seed:N worlds, stay fixed on the named worlds, and shape the terrain as drawn."""

from __future__ import annotations

import math

import numpy as np
import pytest

from uavguide.datasets.road_side import Sides, draw_sides
from uavguide.datasets.world import NAMED_WORLDS, World, WorldConfig

NAMED_SIDES = Sides(road_sink_m=0.03, flush_fraction=0.12, bank_max_m=1.0, ditch_max_m=0.8)


def test_the_sides_vary_across_seeds():
    sides = [draw_sides(WorldConfig(seed=s)) for s in range(30)]
    sinks = np.array([x.road_sink_m for x in sides])
    assert (sinks == 0.0).sum() >= 3  # flush roads
    assert sinks.max() >= 0.07 and np.all((sinks >= 0.0) & (sinks <= 0.08))
    assert len({round(x, 3) for x in sinks}) >= 20
    for field, lo, hi in (("flush_fraction", 0.0, 0.5), ("bank_max_m", 0.3, 1.6),
                          ("ditch_max_m", 0.3, 1.2)):  # fmt: skip
        v = np.array([getattr(x, field) for x in sides])
        assert np.all((v >= lo) & (v <= hi)) and v.max() - v.min() >= 0.6 * (hi - lo)
    assert draw_sides(WorldConfig(seed=7)) == draw_sides(WorldConfig(seed=7))  # seeded


def test_named_worlds_keep_their_sides():
    for cfg in NAMED_WORLDS.values():
        assert draw_sides(cfg) == NAMED_SIDES


def test_a_set_field_overrides_its_draw_alone():
    drawn = draw_sides(WorldConfig(seed=3))
    fixed = draw_sides(WorldConfig(seed=3, road_sink_m=0.05))
    assert fixed.road_sink_m == 0.05
    assert (fixed.flush_fraction, fixed.bank_max_m) == (drawn.flush_fraction, drawn.bank_max_m)
    with pytest.raises(ValueError, match="road_sink_m=0.9"):
        WorldConfig(road_sink_m=0.9)


@pytest.mark.parametrize("sink_m", [0.0, 0.06])
def test_the_terrain_lies_the_sink_under_the_road(sink_m):
    """Beyond the road's end the level cap lies ``sink_m`` under the road's end; the
    world's facts report the sides."""
    w = World(WorldConfig(seed=2, length_min_m=60.0, length_max_m=60.0, descent_min_m=3.0,
                          descent_max_m=3.0, n_trees=0, n_rocks=0, terrain_margin_m=15.0,
                          road_sink_m=sink_m))  # fmt: skip
    x, y, z, yaw = w.end_pose
    cap = w.ground_height(x + 1.5 * math.cos(yaw), y + 1.5 * math.sin(yaw))
    assert float(cap) == pytest.approx(z - sink_m, abs=1e-6)
    facts = w.summary()
    assert facts["road_sink_m"] == sink_m and facts["flush_fraction"] == round(
        w.sides.flush_fraction, 3
    )
