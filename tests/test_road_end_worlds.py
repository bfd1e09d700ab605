"""The end survey on rendered worlds whose road lies flush with the terrain or clearly
above it: the lip test takes no step size, and a flush road's end comes from the mask."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from uavguide.control.end_survey import Survey, survey_verdict
from uavguide.control.guidance_config import GuidanceConfig
from uavguide.datasets.render import RenderConfig, Renderer
from uavguide.datasets.world import World, WorldConfig, load_world
from uavguide.perception import camera
from uavguide.perception.road.plane_segmenter import RoadPlaneConfig, RoadPlaneSegmenter
from uavguide.perception.road.road_end import (
    LipConfig,
    RoadAxis,
    RoadEndMeter,
    SurveyFrame,
    end_profile,
    find_end_step,
)

ESTIMATE_PAST_END_M = 1.5  # [m] the first estimate lies past the true end (0.6 before to
# 3.9 m past on the flown worlds)


@functools.lru_cache(maxsize=4)
def _end_frames(sink_m: float, n: int = 3):
    """A 60 m road (no trees or rocks, flush shoulders) whose terrain lies ``sink_m`` under
    it; ``n`` depth frames (320 x 240) from 17 m above 1 m before its end, as the survey
    hovers: (world, frames [(depth, T_world_cam)], K)."""
    cfg = WorldConfig(seed=4, length_min_m=60.0, length_max_m=60.0, descent_min_m=3.0,
                      descent_max_m=3.0, n_trees=0, n_rocks=0, terrain_margin_m=15.0,
                      road_sink_m=sink_m, flush_fraction=0.0)  # fmt: skip
    world = World(cfg)
    x, y, z, yaw = world.end_pose
    r = Renderer(world, RenderConfig(width=320, height=240))
    frames = []
    for k in range(n):
        pose = camera.Pose(x - math.cos(yaw) + 0.2 * k, y - math.sin(yaw), z + 17.0, 0.0, 0.0, yaw)
        depth = r.render(pose, rng=k, outputs=("depth",)).depth
        frames.append((depth, camera.world_from_camera(pose)))
    return world, frames, r.K


def _end(world):
    x, y, z, yaw = world.end_pose
    return np.array([x, y]), np.array([math.cos(yaw), math.sin(yaw)]), z


@pytest.mark.parametrize("sink_m", [0.03, 0.05, 0.08])
def test_the_lip_is_found_whatever_the_sink(sink_m):
    world, frames, K = _end_frames(sink_m)
    end, d, _ = _end(world)
    axis = RoadAxis(end + ESTIMATE_PAST_END_M * d, d)
    cfg = LipConfig()
    prof = [end_profile(depth, K, T, axis, cfg, stride=1) for depth, T in frames]
    found = find_end_step(np.concatenate([a for a, _ in prof]),
                          np.concatenate([z for _, z in prof]), cfg)  # fmt: skip
    assert found is not None
    x, drop = found
    assert x == pytest.approx(-ESTIMATE_PAST_END_M, abs=0.3)
    assert 0.6 * sink_m <= drop <= 1.2 * sink_m  # pixels straddling the lip blur it


@functools.lru_cache(maxsize=2)
def _whole_world_profile(name: str):
    """(world, along, z): the profile of 10 full frames (640 x 480) from 17 m above, 1 m
    before an estimate ``ESTIMATE_PAST_END_M`` past the true end of a whole world."""
    world = load_world(name)
    end, d, z_end = _end(world)
    first = end + ESTIMATE_PAST_END_M * d
    r = Renderer(world, RenderConfig())
    axis, cfg = RoadAxis(first, d), LipConfig()
    along, z = [], []
    for k in range(10):
        pose = camera.Pose(first[0] - d[0] + 0.1 * k, first[1] - d[1], z_end + 17.0, 0.0, 0.0,
                           math.atan2(d[1], d[0]))  # fmt: skip
        depth = r.render(pose, rng=k, outputs=("depth",)).depth
        a, h = end_profile(depth, r.K, camera.world_from_camera(pose), axis, cfg)
        along.append(a)
        z.append(h)
    return world, np.concatenate(along), np.concatenate(z)


def test_the_lip_of_a_steep_descent_onto_the_cap():
    """seed:1 descends 10 % onto its cap and its 3.3 cm lip is blurred over a bin: a bend
    fits it about as well as a step, but a descending (convex) bend reads as a rise
    between one-sided fits, so it explains no drop and the lip stands."""
    world, along, z = _whole_world_profile("seed:1")
    found = find_end_step(along, z, LipConfig())
    assert found is not None
    assert found[0] == pytest.approx(-ESTIMATE_PAST_END_M, abs=0.3)
    assert 0.6 * world.sides.road_sink_m <= found[1] <= 1.2 * world.sides.road_sink_m


def _verdict(sink_m):
    """The end survey's verdict over the rendered frames: the plane segmenter's mask, the
    profile along the true axis from an estimate ``ESTIMATE_PAST_END_M`` past the end."""
    world, frames, K = _end_frames(sink_m)
    end, d, z_end = _end(world)
    meter = RoadEndMeter(K, LipConfig())
    first = end + ESTIMATE_PAST_END_M * d
    axis = RoadAxis(first, d)
    sv = Survey(target=first, direction=d, start=end - 8.0 * d, origin=first, t0=0.0, axis=axis)
    seg = RoadPlaneSegmenter(RoadPlaneConfig())
    for depth, T in frames:
        mask = seg.segment(depth, K, T, sections=False).mask
        along, z = meter.profile(SurveyFrame(None, np.zeros(0), np.zeros(0), depth=depth,
                                             T_world_cam=T), axis)  # fmt: skip
        sv.ticks += 1
        sv.record(SurveyFrame(mask, along, z, K=K, T_cam_world=camera.invert_transform(T),
                              ground_z=z_end), offset_m=2.0)  # fmt: skip
    cfg = GuidanceConfig(survey_ticks=len(frames))
    result: dict = {}
    (point, _), _note = survey_verdict(sv, (first, d), result, cfg, meter)
    return float((point - end) @ d), result


def test_a_flush_road_ends_where_its_mask_does_less_the_cap():
    """No lip to find (no false one either): the mask runs on over the level cap to its
    rim, 2.5-5 m past the end, and the mask rule ends the road there less the cap's
    length, or keeps the first estimate where the mask runs a cap's length past it."""
    past, result = _verdict(0.0)
    assert "step_drop_m" not in result and result["used"] in ("survey", "first")
    world, _, _ = _end_frames(0.0)
    end, d, _ = _end(world)
    assert 2.5 <= float((np.asarray(result["mask_end"]) - end) @ d) <= 5.0
    assert abs(past) <= 1.5


def test_a_deep_sink_ends_at_its_lip():
    past, result = _verdict(0.08)
    assert result["used"] == "step" and result["step_drop_m"] > 0.05
    assert abs(past) <= 0.3
