"""Mission runner: world lists, batch tables, metrics layout, mapping -> following."""

from __future__ import annotations

import json

import pytest

from tests.fixtures import fixture_map
from uavguide import REPO_ROOT
from uavguide.datasets.sensors import SensorsConfig
from uavguide.datasets.world import World, WorldConfig
from uavguide.pipeline import mission
from uavguide.pipeline.following.config import FollowConfig

DETECTOR = REPO_ROOT / "models" / "detector.onnx"
IDEAL = SensorsConfig("ideal")


@pytest.fixture(scope="module")
def tiny_world():
    cfg = WorldConfig(seed=11, length_min_m=100.0, length_max_m=100.0, descent_min_m=5.0,
                      descent_max_m=5.0, n_trees=20, n_rocks=20)  # fmt: skip
    return World(cfg, name="test-tiny")


@pytest.fixture
def patched_worlds(tiny_world, monkeypatch):
    from uavguide.datasets import world as world_module

    monkeypatch.setattr(world_module, "load_world", lambda name: tiny_world)
    return tiny_world


def test_expand_worlds():
    assert mission.expand_worlds("world1, seed:3..5,world2") == [
        "world1", "seed:3", "seed:4", "seed:5", "world2"]  # fmt: skip
    with pytest.raises(ValueError):
        mission.expand_worlds("seed:5..3")
    with pytest.raises(ValueError):
        mission.expand_worlds(" , ")


def test_aggregate_row():
    rows = [
        {"world": "a", "completed": True, "time_ratio": 1.02, "cross_track_max_m": 0.2,
         "cross_track_rms_m": 0.05, "in_view_rate": 1.0, "realtime_factor": 6.0},
        {"world": "b", "completed": False, "time_ratio": 1.08, "cross_track_max_m": 0.4,
         "cross_track_rms_m": 0.07, "in_view_rate": 0.98, "realtime_factor": 5.0},
    ]  # fmt: skip
    agg = mission.aggregate_row(rows)
    assert agg["completed"] == "1/2"
    assert agg["time_ratio"] == 1.08 and agg["cross_track_max_m"] == 0.4
    assert agg["cross_track_rms_m"] == pytest.approx(0.06)
    assert agg["in_view_rate"] == 0.98 and agg["realtime_factor"] == 5.0


def test_mission_on_an_existing_map_writes_both_sections(patched_worlds, tmp_path):
    from uavguide.perception.road.map_file import save_map

    save_map(tmp_path / "map.json", fixture_map(patched_worlds))
    cfg = FollowConfig(state="truth", max_distance_m=40.0, sensors=IDEAL)  # a map of the truth
    m = mission.run_mission("test-tiny", tmp_path / "run", cfg, map_path=tmp_path / "map.json")
    saved = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert set(saved) >= {"mapping", "following", "realtime_factor", "completed", "sensors",
                          "localisation"}  # fmt: skip
    assert saved["following"]["completed"] and m["completed"]
    assert saved["following"]["cross_track_max_m"] <= 0.5
    assert (tmp_path / "run" / "following" / "trajectory.png").is_file()


def test_mission_batch_command_line(patched_worlds, tmp_path, capsys):
    from uavguide.perception.road.map_file import save_map

    save_map(tmp_path / "map.json", fixture_map(patched_worlds))
    rc = mission.main(["--worlds", "seed:1..2", "--out", str(tmp_path / "batch"), "--map",
                       str(tmp_path / "map.json"), "--state", "truth", "--sensors", "ideal",
                       "--set", "max_distance_m=25"])  # fmt: skip
    assert rc == 0
    summary = json.loads((tmp_path / "batch" / "summary.json").read_text())
    assert [r["world"] for r in summary["rows"]] == ["seed:1", "seed:2", "all (2)"]
    assert summary["rows"][-1]["completed"] == "2/2"
    assert "all (2)" in capsys.readouterr().out
    assert (tmp_path / "batch" / "seed_1" / "metrics.json").is_file()


def test_mission_seeds_run_one_mission_each(patched_worlds, tmp_path, capsys):
    from uavguide.perception.road.map_file import save_map

    assert mission.expand_seeds("1,3..4") == [1, 3, 4] and mission.expand_seeds(None) == [None]
    with pytest.raises(ValueError, match="seed"):
        mission.expand_seeds("x")
    save_map(tmp_path / "map.json", fixture_map(patched_worlds))
    rc = mission.main(["--world", "test-tiny", "--out", str(tmp_path / "s"), "--map",
                       str(tmp_path / "map.json"), "--state", "truth", "--sensors", "ideal",
                       "--seed", "1,2", "--set", "max_distance_m=20"])  # fmt: skip
    assert rc == 0
    rows = json.loads((tmp_path / "s" / "summary.json").read_text())["rows"]
    assert [r["world"] for r in rows] == ["test-tiny seed 1", "test-tiny seed 2", "all (2)"]
    for seed in (1, 2):
        saved = json.loads((tmp_path / "s" / f"seed_{seed}" / "metrics.json").read_text())
        assert saved["sensors"] == "ideal"
        cfg = (tmp_path / "s" / f"seed_{seed}" / "following" / "config.yaml").read_text()
        assert f"seed: {seed}" in cfg


def test_mission_reports_bad_options(tmp_path, capsys):
    assert mission.main(["--world", "w", "--out", str(tmp_path), "--map", "m.json",
                         "--set", "nope=1"]) == 2  # fmt: skip
    assert "nope" in capsys.readouterr().err


def _world_60m():
    return World(
        WorldConfig(
            seed=12,
            length_min_m=60.0,
            length_max_m=60.0,
            descent_min_m=3.0,
            descent_max_m=3.0,
            n_trees=10,
            n_rocks=10,
        ),
        name="test-60m",
    )


def test_mission_maps_then_follows(tmp_path, monkeypatch):
    """Mapping flight -> map.json -> following on a 60 m road, the car on true state."""
    from uavguide.datasets import world as world_module

    short = _world_60m()
    monkeypatch.setattr(world_module, "load_world", lambda name: short)
    cfg = FollowConfig(state="truth", sensors=IDEAL)  # the true car: in the world's frame
    m = mission.run_mission("test-60m", tmp_path / "run", cfg, mission.mapping_config(
        ["progress=false", "plot=false", "sensors.profile=ideal"]))  # fmt: skip
    assert (tmp_path / "run" / "mapping" / "map.json").is_file()
    assert (tmp_path / "run" / "mapping" / "terrain.npz").is_file()  # beside the map
    assert m["following"]["completed"]
    assert m["following"]["cross_track_max_m"] <= 0.5


@pytest.mark.skipif(not DETECTOR.is_file(), reason="perception needs models/detector.onnx")
def test_mission_with_perception_shares_one_render_process_and_draws_its_plots(
    tmp_path, monkeypatch
):
    """The product path (``make demo``'s defaults) on a 60 m road: one render process
    for both flights (summer, then winter), the plots drawn at the end in the helper and
    here, each flight's CPU counted in the render process too."""
    from uavguide.datasets import world as world_module

    short = _world_60m()
    monkeypatch.setattr(world_module, "load_world", lambda name: short)
    m = mission.run_mission("test-60m", tmp_path / "run", FollowConfig(),
                            mission.mapping_config(["progress=false"]))  # fmt: skip
    assert m["completed"] and m["following"]["state"] == "perception"
    assert m["sensors"] == "sitl" and m["localisation"] == "map"  # the defaults
    assert m["following"]["registration_rate"] > 0.5
    assert m["following"]["cross_track_max_m"] <= 0.5
    for part in ("mapping", "following"):
        assert m[part]["render_process_cpu_ms"] > 0.5
    for png in ("mapping/map.png", "following/trajectory.png", "following/timeseries.png"):
        assert (tmp_path / "run" / png).stat().st_size > 10_000
