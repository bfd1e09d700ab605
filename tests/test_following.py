"""Winter following closed loops on a short generated road (error bounds, safe stop, outputs).

The map here is ``fixture_map``: the world's TRUE centre line plus smooth noise, a test
fixture standing in for a summer map (the product path maps the road from depth). It is
in the world's frame, so these runs fly with ``ideal`` sensors, except the map-relative
localisation's, whose map and terrain are moved into a summer estimate's frame.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tests.fixtures import fixture_map
from uavguide.config import ConfigError, apply_overrides, load_config
from uavguide.datasets.sensors import SensorsConfig
from uavguide.datasets.world import World, WorldConfig
from uavguide.pipeline.following import cli
from uavguide.pipeline.following.cli import run_following
from uavguide.pipeline.following.config import FollowConfig
from uavguide.pipeline.following.metrics import LOG_COLUMNS

REPO = Path(__file__).resolve().parents[1]
MODEL = REPO / "models" / "detector.onnx"

METRIC_KEYS = (
    "completed", "time_s", "time_min_s", "time_ratio", "cross_track_rms_m", "cross_track_max_m",
    "heading_error_rms_deg", "detection_rate", "in_view_rate", "min_altitude_margin_m",
    "realtime_factor", "position_error_mean_m", "tick_ms",
)  # fmt: skip


@pytest.fixture(scope="module")
def short_world():
    """A 160 m road with bends and a hairpin chance, small terrain, few objects."""
    cfg = WorldConfig(seed=7, length_min_m=160.0, length_max_m=160.0, descent_min_m=8.0,
                      descent_max_m=8.0, n_trees=40, n_rocks=30)  # fmt: skip
    return World(cfg, name="test-short")


IDEAL = SensorsConfig("ideal")  # the fixture map is in the world's frame


def _cfg(**kw) -> FollowConfig:
    return FollowConfig(world="test-short", state="truth", sensors=IDEAL, **kw)


def test_truth_closed_loop_meets_error_bounds(short_world, tmp_path):
    m = run_following(short_world, fixture_map(short_world), _cfg(), tmp_path)
    assert m["completed"], m["stop_reason"]
    assert m["cross_track_max_m"] <= 0.5
    assert m["cross_track_rms_m"] <= 0.15
    assert m["time_ratio"] <= 1.10
    assert m["max_speed_mps"] <= 9.72  # the challenge's speed rule
    assert m["in_view_rate"] == 1.0
    assert m["min_altitude_margin_m"] >= 0.0
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert all(k in saved for k in METRIC_KEYS)
    for name in ("trajectory.png", "timeseries.png", "log.csv", "config.yaml"):
        assert (tmp_path / name).stat().st_size > 0
    header = (tmp_path / "log.csv").read_text().splitlines()[0].split(",")
    assert set(LOG_COLUMNS) <= set(header) and "cross_track" in header


def test_lost_track_brakes_to_a_safe_stop_on_the_road(short_world, tmp_path):
    """Measurements stop at 3 s: after the 1 s timeout the car brakes to a standstill,
    steering on the command-driven dead reckoning, and stays on the road."""
    cfg = _cfg(drop_detections_after_s=3.0, video=True)
    m = run_following(short_world, fixture_map(short_world), cfg, tmp_path)
    assert not m["completed"] and m["stop_reason"] == "lost_track"
    log = np.genfromtxt(tmp_path / "log.csv", delimiter=",", names=True)
    assert log["v_true"][-1] == pytest.approx(0.0, abs=1e-6)
    assert log["t"][-1] < 3.0 + 1.0 + 10.0 / 4.0 + 0.5  # timeout + braking from <= 10 m/s
    assert m["cross_track_max_m"] < short_world.road_width / 2.0
    assert (tmp_path / "video.mp4").stat().st_size > 1000


def test_no_first_fix_aborts_without_moving(short_world, tmp_path):
    m = run_following(short_world, fixture_map(short_world),
                      _cfg(drop_detections_after_s=0.0), tmp_path)  # fmt: skip
    assert m["stop_reason"] == "no_initial_fix" and not m["completed"]
    assert m["distance_m"] < 0.1


def test_perception_in_the_loop_with_the_seed_contour_detector(short_world, tmp_path):
    """Render -> seed-contour detector (no learned model; axis resolved against the track)
    -> localise -> track -> control: the whole perception path, bounded errors."""
    cfg = FollowConfig(world="test-short", state="perception", method="seed-contour",
                       max_distance_m=80.0, sensors=IDEAL)  # fmt: skip
    m = run_following(short_world, fixture_map(short_world), cfg, tmp_path)
    assert m["completed"], m["stop_reason"]
    assert m["detection_rate"] >= 0.95
    assert m["position_error_mean_m"] <= 0.15
    assert m["cross_track_max_m"] <= 0.5
    assert m["in_view_rate"] == 1.0


@pytest.mark.skipif(not MODEL.is_file(), reason="models/detector.onnx not shipped yet "
                    "(trained and exported by the lead); perception mode needs it")  # fmt: skip
def test_perception_in_the_loop_short_run(short_world, tmp_path):
    cfg = FollowConfig(world="test-short", state="perception", detector=str(MODEL),
                       max_distance_m=100.0, sensors=IDEAL)  # fmt: skip
    m = run_following(short_world, fixture_map(short_world), cfg, tmp_path)
    assert m["completed"], m["stop_reason"]
    assert m["detection_rate"] >= 0.9
    assert m["position_error_mean_m"] <= 0.3
    assert m["cross_track_max_m"] <= 0.5
    # after the first full frame the loop renders and searches a window round the car
    assert m["window_rate"] >= 0.9 and m["pixel_share"] < 0.6


@pytest.mark.skipif(not MODEL.is_file(), reason="perception mode needs models/detector.onnx")
def test_the_render_process_gives_the_same_run(short_world, tmp_path):
    """render_async renders the whole next frame (scene, car, noise, colour) in a render
    process while this one measures the last. The frames, and so the whole run, are the
    same as in-process."""
    logs = []
    for ra in (False, True):
        cfg = FollowConfig(world="test-short", state="perception", detector=str(MODEL),
                           max_distance_m=40.0, render_async=ra, sensors=IDEAL)  # fmt: skip
        m = run_following(short_world, fixture_map(short_world), cfg, tmp_path / str(ra))
        assert m["completed"], m["stop_reason"]
        assert m["window_rate"] > 0.5  # windows as well as full frames went through it
        # the render process's CPU is counted where it renders (none renders here)
        assert (m["render_process_cpu_ms"] > 0.5) == ra
        logs.append((tmp_path / str(ra) / "log.csv").read_text())
    assert logs[0] == logs[1]


@pytest.mark.skipif(not MODEL.is_file(), reason="perception mode needs models/detector.onnx")
def test_each_frame_is_measured_a_tick_later(short_world, tmp_path):
    """The frame of tick k is measured at tick k + 1: the first fix (frame 0) reaches the
    estimate at the second tick, and the estimate is the track predicted to the tick's
    time, so it still meets the bounds."""
    cfg = FollowConfig(world="test-short", state="perception", detector=str(MODEL),
                       max_distance_m=60.0, render_async=False, sensors=IDEAL)  # fmt: skip
    m = run_following(short_world, fixture_map(short_world), cfg, tmp_path)
    assert m["completed"], m["stop_reason"]
    assert m["position_error_mean_m"] <= 0.3 and m["cross_track_max_m"] <= 0.5
    rows = np.genfromtxt(tmp_path / "log.csv", delimiter=",", names=True)
    first = float(rows["t"][np.isfinite(rows["x_est"])][0])
    assert first == pytest.approx(1.0 / FollowConfig().control_hz)


def test_missing_model_is_a_clear_error(short_world, tmp_path):
    cfg = FollowConfig(world="test-short", state="perception", detector="no/such.onnx")
    with pytest.raises(FileNotFoundError, match="no/such.onnx"):
        run_following(short_world, fixture_map(short_world), cfg, tmp_path)


def test_config_rejects_bad_values():
    with pytest.raises(ConfigError, match="statee"):
        apply_overrides(FollowConfig(), ["statee=truth"])
    with pytest.raises(ConfigError, match="state"):
        apply_overrides(FollowConfig(), ["state=magic"])
    with pytest.raises(ConfigError, match="drone_height_m"):
        apply_overrides(FollowConfig(), ["drone_height_m=25"])
    with pytest.raises(ConfigError, match="window_margin_px"):
        apply_overrides(FollowConfig(), ["window_margin_px=-1"])
    assert apply_overrides(FollowConfig(), ["stanley.k_e=2.5"]).stanley.k_e == 2.5


def test_follow_command_line_on_a_saved_map(short_world, tmp_path, monkeypatch):
    """``uavguide follow`` end to end: a saved (validated) map, --state truth, --set."""
    from uavguide.datasets import world as world_module
    from uavguide.perception.road.map_file import save_map

    save_map(tmp_path / "map.json", fixture_map(short_world))
    monkeypatch.setattr(world_module, "load_world", lambda name: short_world)
    out = tmp_path / "run2"
    rc = cli.main(["--world", "test-short", "--map", str(tmp_path / "map.json"),
                                "--out", str(out), "--state", "truth", "--sensors", "ideal",
                                "--set", "max_distance_m=40"])  # fmt: skip
    assert rc == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["completed"] and m["goal_m"] == pytest.approx(40.0, abs=1.0)
    assert m["sensors"] == "ideal" and m["localisation"] == "gnss"  # nothing to register
    # with real sensors and map localisation the terrain beside the map is needed
    args = ["--world", "test-short", "--map", str(tmp_path / "map.json"), "--out", str(out)]
    assert cli.main([*args, "--sensors", "gnss"]) == 2
    assert cli.main(["--map", "x.json", "--out", str(out), "--set", "bad=1"]) == 2


class _WrongPlaceDetector:
    """Test double: a confident detection 9 m to the drone's side (off the road)."""

    needs_rgb, needs_depth = False, True

    def detect(self, rgb=None, depth=None):
        from uavguide.perception.detection.decode import Detections

        h, w = depth.shape
        box = np.array([[2.0, h / 2 - 10, 22.0, h / 2 + 10]], np.float32)
        return Detections(boxes=box, scores=np.array([0.99], np.float32),
                          headings=np.array([np.pi / 2], np.float32),
                          centers=np.array([[12.0, h / 2]], np.float32))  # fmt: skip


def test_detections_off_the_map_are_rejected_and_the_car_never_moves(short_world, tmp_path):
    cfg = FollowConfig(world="test-short", state="perception", sensors=IDEAL)
    m = run_following(short_world, fixture_map(short_world), cfg, tmp_path,
                      detector=_WrongPlaceDetector())  # fmt: skip
    assert m["stop_reason"] == "no_initial_fix" and not m["completed"]
    assert m["detection_rate"] == 0.0 and m["distance_m"] < 0.1


def test_config_file_matches_the_defaults():
    """configs/following.yaml (what `uavguide follow` and `mission` load) is the defaults."""
    assert load_config(FollowConfig, REPO / "configs" / "following.yaml") == FollowConfig()


# ---------------------------------------------------------------- map-relative localisation
SUMMER_FRAME = np.array([1.6, -1.1, 0.8])  # [m] the summer estimate's frame minus the world's


def _summer_map_and_terrain(world):
    """The fixture map and a terrain in a summer estimate's frame ``SUMMER_FRAME`` off the
    world's: summer depth frames rendered every 3 m along the road at 17 m, placed at
    the true pose plus that offset (a summer flight whose GNSS/INS was that far off)."""
    import dataclasses

    from uavguide.datasets.render import Renderer
    from uavguide.perception import camera
    from uavguide.perception.terrain import TerrainBuilder
    from uavguide.pipeline.mapping.config import MappingConfig
    from uavguide.pipeline.mapping.flight import render_config

    renderer = Renderer(world, render_config(MappingConfig()))
    builder = TerrainBuilder(res_m=0.5)
    dx, dy, dz = SUMMER_FRAME
    for s_m in np.arange(0.0, world.length, 3.0):
        x, y, z, yaw = (float(v) for v in world.road_point(s_m))
        true = camera.Pose(x, y, z + 17.0, 0.0, 0.0, yaw)
        frame = renderer.render(true, rng=int(s_m), outputs=("depth",))
        est = camera.Pose(x + dx, y + dy, z + 17.0 + dz, 0.0, 0.0, yaw)
        builder.add(frame.depth, frame.K, camera.world_from_camera(est))
    road_map = fixture_map(world)
    return dataclasses.replace(
        road_map, centerline=road_map.centerline + SUMMER_FRAME
    ), builder.build()


@pytest.mark.skipif(not MODEL.is_file(), reason="perception mode needs models/detector.onnx")
def test_map_localisation_puts_the_drone_in_the_maps_frame(short_world, tmp_path):
    """The map is 2 m off the world (the summer estimate's frame) and the winter GNSS/INS
    has its own error: registering to the summer terrain brings the drone, and so the car,
    into the map's frame; with GNSS/INS alone the car follows a map 2 m off its road."""
    road_map, terrain = _summer_map_and_terrain(short_world)
    runs = {}
    for loc in ("map", "gnss"):
        cfg = FollowConfig(world="test-short", state="perception", detector=str(MODEL),
                           max_distance_m=80.0, sensors=SensorsConfig("gnss", 3),
                           localisation=loc)  # fmt: skip
        runs[loc] = run_following(short_world, road_map, cfg, tmp_path / loc, terrain=terrain)
    m, g = runs["map"], runs["gnss"]
    assert m["localisation"] == "map" and m["registrations"] >= 10
    assert m["registration_rate"] >= 0.5
    assert m["drone_position_error_mean_m"] < 0.5 * g["drone_position_error_mean_m"]
    assert m["completed"], m["stop_reason"]
    assert m["cross_track_rms_m"] < g["cross_track_rms_m"]
    assert (tmp_path / "map" / "registrations.csv").is_file()
    assert g["registration_rate"] is None and g["registrations"] == 0


@pytest.mark.skipif(not MODEL.is_file(), reason="perception mode needs models/detector.onnx")
def test_binned_registration_frames_give_the_same_run_in_the_render_process(short_world,
                                                                           tmp_path):  # fmt: skip
    """A frame to register is the detection window plus the whole view binned 2 x 2
    (``register_binning``): rendered in the render process or here, the run is the
    same, and its registrations are fused."""
    road_map, terrain = _summer_map_and_terrain(short_world)
    out = []
    for ra in (False, True):
        cfg = FollowConfig(world="test-short", state="perception", detector=str(MODEL),
                           max_distance_m=40.0, render_async=ra,
                           sensors=SensorsConfig("gnss", 3))  # fmt: skip
        m = run_following(short_world, road_map, cfg, tmp_path / str(ra), terrain=terrain)
        assert m["completed"], m["stop_reason"]
        assert m["window_rate"] > 0.5 and m["registrations"] >= 5
        assert m["registration_rate"] >= 0.8
        files = ("log.csv", "registrations.csv")
        out.append([(tmp_path / str(ra) / f).read_text() for f in files])
    assert out[0] == out[1]
