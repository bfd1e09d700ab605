"""The summer mapping flight: config, CLI, the map worker, and closed-loop flights with bounds.

The closed-loop flights use a short generated road (150 m, a 5.4 m hairpin at s = 133 m)
so that they stay well under a minute on two shared cores.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from uavguide.config import ConfigError, apply_overrides, load_config
from uavguide.datasets.world import World, WorldConfig
from uavguide.perception.road.map_file import load_map
from uavguide.perception.terrain import load_terrain
from uavguide.pipeline.mapping import cli
from uavguide.pipeline.mapping.cli import run_mapping
from uavguide.pipeline.mapping.config import (
    MappingConfig,
    make_fill_segmenter,
    make_segmenter,
    map_road_config,
)
from uavguide.pipeline.mapping.flight import TICK_PARTS, render_config
from uavguide.pipeline.mapping.map_frames import (
    MapContext,
    collect_map_frames,
    map_sections,
    start_map_worker,
    submit_map_frame,
)

METRIC_KEYS = (
    "centerline_error_mean_m", "centerline_error_max_m", "centerline_error_rms_m", "coverage",
    "road_iou_mean", "flight_time_s", "realtime_factor", "frames", "lost_events", "segmenter",
    "completed", "tick_ms", "max_height_above_ground_m",
)  # fmt: skip


@pytest.fixture(scope="module")
def short_world():
    # the road 3 cm above the ground beside it, as in world1-3 (seed 9 alone draws 1 cm,
    # where the plane segmenter's map bends by up to 1.3 m: docs/ROAD.md, road sides)
    cfg = WorldConfig(seed=9, length_min_m=150.0, length_max_m=150.0, descent_min_m=8.0,
                      descent_max_m=8.0, n_trees=40, n_rocks=30, road_sink_m=0.03)  # fmt: skip
    return World(cfg, name="test-hairpin")


@pytest.fixture(scope="module")
def flight(short_world, tmp_path_factory):
    out = tmp_path_factory.mktemp("map")
    cfg = MappingConfig(progress=False, bag=True)  # the bag only records: same flight
    return out, run_mapping(short_world, out, cfg)


def test_config_file_matches_defaults_and_rejects_unknown_keys():
    assert load_config(MappingConfig, "configs/mapping.yaml") == MappingConfig()
    with pytest.raises(ConfigError, match="nope"):
        apply_overrides(MappingConfig(), ["nope=1"])
    with pytest.raises(ConfigError):
        apply_overrides(MappingConfig(), ["guidance.max_height_m=25"])  # the 20 m rule
    cfg = apply_overrides(MappingConfig(), ["road.fit_points=3000", "mapper.bin_m=1.0"])
    assert cfg.road.fit_points == 3000 and cfg.mapper.bin_m == 1.0


def test_cli_errors_are_clear(tmp_path, capsys, monkeypatch):
    assert cli.main(["--world", "world1", "--out", str(tmp_path), "--set", "nope=1"]) == 2
    assert "nope" in capsys.readouterr().err
    rc = cli.main(["--world", "world1", "--out", str(tmp_path), "--segmenter", "learned",
                   "--set", "learned_model=models/nope.onnx"])  # fmt: skip
    assert rc == 2
    assert "learned_model" in capsys.readouterr().err


def test_sensors_and_seed_options_set_the_config(tmp_path, monkeypatch):
    seen = []

    def fake(name, out, cfg):
        seen.append(cfg)
        return {"world": name, "completed": True, "tick_ms": {}}

    monkeypatch.setattr(cli, "run_mapping", fake)
    cli.main(["--world", "world1", "--out", str(tmp_path), "--sensors", "gnss", "--seed", "5"])
    assert seen[-1].sensors.profile == "gnss" and seen[-1].sensors.seed == 5
    assert seen[-1].seed == 5  # the depth noise's too
    cli.main(["--world", "world1", "--out", str(tmp_path)])
    assert seen[-1].sensors.profile == "sitl" and seen[-1].sensors.seed == 0


def test_batch_writes_rows_and_aggregate(tmp_path, monkeypatch, capsys):
    def fake(name, out, cfg):
        return {"world": name, "road_length_m": 100.0, "completed": name != "seed:2",
                "centerline_error_mean_m": 0.1, "centerline_error_max_m": 0.3 + 0.1 * len(name),
                "coverage": 0.99, "road_iou_mean": 0.9, "lost_events": 1, "flight_time_s": 20.0,
                "realtime_factor": 6.0}  # fmt: skip

    monkeypatch.setattr(cli, "run_mapping", fake)
    rc = cli.main(["--worlds", "world1,seed:1..2", "--out", str(tmp_path)])
    assert rc == 1  # seed:2 did not finish
    rows = json.loads((tmp_path / "summary.json").read_text())["rows"]
    assert [r["world"] for r in rows] == ["world1", "seed:1", "seed:2", "all (3)"]
    assert rows[-1]["completed"] == "2/3" and rows[-1]["lost_events"] == 3
    assert rows[-1]["err_max_m"] == pytest.approx(0.9)
    assert "all (3)" in capsys.readouterr().out


def test_the_flights_learned_segmenter_carries_the_model_for_noisier_depth():
    from uavguide.perception.road.learned import RoadModelSegmenter
    from uavguide.perception.road.noise_switch import NoiseSwitch

    seg = make_segmenter(MappingConfig())
    assert isinstance(seg, NoiseSwitch) and seg.noisy.path.name == "road_segmenter_noisy.onnx"
    alone = make_segmenter(MappingConfig(noisy_learned_model=""))
    assert isinstance(alone, RoadModelSegmenter)
    # the colour model has no depth-only twin: it flies alone
    colour = make_segmenter(MappingConfig(learned_model="models/road_segmenter_rgbd.onnx"))
    assert isinstance(colour, RoadModelSegmenter) and colour.needs_rgb
    with pytest.raises(RuntimeError, match="noisy_learned_model"):
        make_segmenter(MappingConfig(noisy_learned_model="models/missing.onnx"))


def test_a_flight_that_stops_at_a_false_end_is_not_completed():
    from uavguide.pipeline.mapping.metrics import END_TOLERANCE_M, _completed

    a_map = object()
    assert _completed("end", a_map, 0.0) and _completed("end", a_map, END_TOLERANCE_M)
    assert not _completed("end", a_map, 588.0)  # an end seen 12 m after the start
    assert not _completed("end", None, 0.0)  # no map built
    assert not _completed("lost", a_map, 0.0) and not _completed("end", a_map, None)


# ---------------------------------------------------------------- closed loop
def test_flight_reaches_the_end_and_meets_error_bounds(flight, short_world):
    """With the default sensors (sitl: 0.3 m an axis) the map is in the summer estimate's
    frame: its absolute error is the estimate's, its shape (after the best rigid fit to
    the true road) is perception's."""
    out, m = flight
    assert m["completed"], m["final_state"]
    assert m["sensors"] == "sitl" and m["pose_error_mean_m"] > 0.05
    assert m["coverage"] >= 0.95
    assert m["centerline_error_aligned_mean_m"] <= 0.2
    assert m["centerline_error_aligned_max_m"] <= 1.0
    assert m["centerline_error_mean_m"] <= 0.3 + 2.0 * 0.3
    # the fit undoes the flight's mean pose error: the map sits where the estimate put it
    rows = np.genfromtxt(out / "flight.csv", delimiter=",", names=True)
    mean_err = [np.mean(rows["x_est"] - rows["x"]), np.mean(rows["y_est"] - rows["y"])]
    np.testing.assert_allclose(m["map_alignment"]["shift_m"], -np.array(mean_err), atol=0.2)
    # x_map, y_map: the estimate as the map has it, moved by the summer smoother
    moved = np.hypot(rows["x_map"] - rows["x_est"], rows["y_map"] - rows["y_est"])
    assert np.all(np.isfinite(moved)) and 0.0 < moved.max() < 2.0
    assert abs(m["end_error_m"]) <= 8.0  # stopped with the road's end in view
    assert m["max_height_above_ground_m"] <= 20.0
    assert m["lost_events"] <= 2


def test_the_map_ends_at_its_measured_end(flight, short_world):
    """With the fill (the default) the map frames near the road's end see its end edge
    whole, and the map's last point is the end they measure, near the true end."""
    out, m = flight
    edge = m["end_edge"]
    assert edge["frames"] >= edge["whole"] >= 3
    assert abs(edge["past_true_end_m"]) < 0.5 and abs(edge["across_m"]) < 0.5
    line = load_map(out / "map.json").centerline[:, :2]
    fit = m["map_alignment"]
    a = math.radians(fit["rotation_deg"])
    R = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    last = R @ line[-1] + fit["shift_m"]
    assert np.linalg.norm(last - short_world.centerline[-1, :2]) < 0.6


def test_flight_outputs(flight, short_world):
    out, m = flight
    saved = json.loads((out / "metrics.json").read_text())
    assert set(METRIC_KEYS) <= set(saved)
    assert set(saved["tick_ms"]) == set(TICK_PARTS)
    # the CPU each tick asked of the machine: the loop's thread, the map worker thread
    # (a plane segmentation every map_every-th frame) and the render process (a cast)
    assert 0 < saved["tick_cpu_ms"]["segment"] < saved["tick_ms"]["segment"] * 1.5
    assert saved["map_worker_cpu_ms"] > 0 and saved["render_process_cpu_ms"] > 1.0
    assert saved["segmenter"] == "learned" and saved["frames"] > 100
    # the map's sections come from the plane segmenter on every map_every-th frame
    assert saved["map_segmenter"] == "plane"
    assert 0 < saved["frames_mapped"] <= saved["frames"] / MappingConfig().map_every + 1
    road_map = load_map(out / "map.json")  # validated on load
    assert road_map.world == "test-hairpin"
    assert len(road_map.centerline) > 200 and road_map.length == pytest.approx(150.0, abs=5.0)
    # the terrain beside the map, in its frame: known under the whole mapped road
    terrain = load_terrain(out / "terrain.npz")
    assert terrain.frames == saved["frames_mapped"]
    h = terrain.height(road_map.centerline[:, 0], road_map.centerline[:, 1])
    assert np.isfinite(h).mean() > 0.95
    assert np.nanmedian(np.abs(h - road_map.centerline[:, 2])) < 0.3  # the road's surface
    # dated by the flight's clock: the road's cells seen in the order it was flown
    t = terrain.time_at(road_map.centerline[:, 0], road_map.centerline[:, 1])[:, 0]
    ok = np.isfinite(t)
    assert ok.mean() > 0.95 and 0.0 <= np.nanmin(t) < np.nanmax(t) <= saved["flight_time_s"]
    assert np.corrcoef(road_map.s[ok], t[ok])[0, 1] > 0.9
    for name in ("map.png", "config.yaml", "log.txt", "flight.csv"):
        assert (out / name).stat().st_size > 0
    log_text = (out / "log.txt").read_text()
    assert "road ends" in log_text and "surveying the end" in log_text
    assert saved["end_survey"]["used"] in ("step", "first", "survey", "survey_mask")
    assert load_config(MappingConfig, out / "config.yaml").world == "test-hairpin"


def test_the_flight_in_one_process_gives_the_same_map(flight, short_world, tmp_path):
    """map_async only moves the map segmenter's frames to a worker process (and its
    backlog, split with this one at the end), render_async the frames' rendering to a
    render process: all in this process, the same map, the same file."""
    out, _ = flight
    cfg = MappingConfig(progress=False, plot=False, map_async=False, render_async=False)
    run_mapping(short_world, tmp_path, cfg)
    assert (tmp_path / "map.json").read_bytes() == (out / "map.json").read_bytes()


def test_map_backlog_is_split_between_the_worker_and_this_process(short_world):
    """At the flight's end the frames the worker has not started are segmented here, the
    last first: every frame gets the sections the worker would give it, and both took
    some (the worker is still starting when the flight 'ends' right after the jobs)."""
    from uavguide.datasets.render import Renderer
    from uavguide.perception import camera

    cfg = MappingConfig(progress=False, plot=False)  # with the fill (the default)
    renderer = Renderer(short_world, render_config(cfg))
    mcfg = map_road_config(cfg)  # the map's segmenters: the edge test on
    here = make_segmenter(mcfg, cfg.map_segmenter), make_fill_segmenter(mcfg)
    at = MapContext(100.0, np.zeros(2), 0.0)  # past the start clip
    args = []
    for s_m in np.arange(20.0, 130.0, 10.0):
        x, y, z, yaw = (float(v) for v in short_world.road_point(s_m))
        pose = camera.Pose(x, y, z + 17.0, 0.0, 0.0, yaw)
        frame = renderer.render(pose, rng=int(s_m), outputs=("depth", "rgb"))
        args.append((frame.depth, frame.K, camera.world_from_camera(pose), at, frame.rgb))
    want = [map_sections(here[0], *a[:4], cfg, rgb=a[4], fill_model=here[1]) for a in args]
    worker = start_map_worker(cfg)
    try:
        obs = [(submit_map_frame(worker, *a), a[2], k) for k, a in enumerate(args)]
        jobs = [o for o, _, _ in obs]
        cpu: list[float] = []
        collect_map_frames(obs, cpu, cfg)
    finally:
        worker.shutdown(wait=True)
    assert len(cpu) == len(args) and all(c > 0 for c in cpu)
    by_worker = sum(not j.future.cancelled() for j in jobs)
    assert 1 <= by_worker < len(args)  # the first ones the worker's, the rest here
    assert all(j.future.cancelled() for j in jobs[by_worker:])
    assert sum(exp is not None and len(exp.road.edges_cam[0]) > 0 for exp in want) >= 5
    assert sum(exp is not None and len(exp.fill.edges_cam[0]) > 0 for exp in want) >= 5
    for (got, _, _), exp in zip(obs, want, strict=True):
        assert (got is None) == (exp is None)
        if exp is not None:
            for g, e in ((got.road, exp.road), (got.fill, exp.fill)):
                assert (g is None) == (e is None)
                if e is not None:
                    for a, b in zip(g.edges_cam, e.edges_cam, strict=True):
                        np.testing.assert_array_equal(a, b)


def test_recovery_from_an_offset_start(short_world, tmp_path):
    """Launched 9 m beside the road: no road below, so the drone climbs and searches; it
    must find the road and map some of it, and say so in the log, without crashing."""
    cfg = MappingConfig(progress=False, plot=False, max_time_s=30.0, iou_every=0)
    m = run_mapping(short_world, tmp_path, cfg, start_offset=(0.0, 9.0))
    text = (tmp_path / "log.txt").read_text()
    assert "lost" in text or "off below" in text
    assert "found again" in text or "-> track" in text
    assert m["frames_mapped"] > 10
    assert (tmp_path / "metrics.json").is_file()


def test_the_flight_bag_reads_back_with_rosbags(flight):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    out, m = flight
    with open(out / "flight.csv") as f:
        n_rows = sum(1 for _ in f) - 1
    store = get_typestore(Stores.ROS2_HUMBLE)
    with AnyReader([out / "bag"], default_typestore=store) as reader:
        msgs = [(c.topic, t) for c, t, _ in reader.messages()]
    count = {topic: sum(1 for t, _ in msgs if t == topic) for topic in {t for t, _ in msgs}}
    assert count["/drone/guidance_state"] == n_rows
    n_depth = count["/drone/camera/depth"]
    assert n_depth == count["/drone/camera/camera_info"] and abs(n_depth - m["frames"] / 5) <= 2
    assert count["/tf"] == n_rows + n_depth  # the drone each tick, the camera each frame
    assert count["/map/centerline"] == 1 and count["/world/road"] == 1
    stamps = [t for _, t in msgs]
    assert stamps == sorted(stamps)


def test_colour_segmenter_renders_colour_and_takes_no_end_cap():
    """With the colour road model the camera renders colour on every frame and the end
    survey takes no cap off the mask's end; with depth models and no fill neither. The map
    fill (a colour model in the map worker, the default) renders colour on the map frames
    and keeps the cap."""
    from uavguide.pipeline.mapping.flight import _models, colour_every, guidance_config

    depth_cfg = MappingConfig(progress=False, plot=False, map_async=False, map_fill_model="")
    fill_cfg = MappingConfig(progress=False, plot=False, map_async=False)
    models = _models(fill_cfg)
    try:
        assert models[3] is not None and colour_every(fill_cfg, models) == fill_cfg.map_every
        assert guidance_config(fill_cfg, models).end_cap_m == fill_cfg.guidance.end_cap_m
    finally:
        models[3].shutdown(wait=True)
    colour_cfg = MappingConfig(progress=False, plot=False, map_async=False,
                               learned_model="models/road_segmenter_rgbd.onnx",
                               map_segmenter="learned")  # fmt: skip
    for cfg, colour in ((depth_cfg, False), (colour_cfg, True)):
        models = _models(cfg)
        try:
            assert colour_every(cfg, models) == (1 if colour else 0)  # every frame, or none
            cap = guidance_config(cfg, models).end_cap_m
            assert cap == (cfg.guidance.end_cap_colour_m if colour else cfg.guidance.end_cap_m)
        finally:
            if models[3] is not None:
                models[3].shutdown(wait=True)
    # a depth flight whose map sections come from the colour model: colour, the cap kept
    mixed = MappingConfig(progress=False, plot=False, map_async=False, segmenter="plane",
                          end_segmenter="plane", map_segmenter="learned",
                          learned_model="models/road_segmenter_rgbd.onnx")  # fmt: skip
    models = _models(mixed)
    try:
        assert colour_every(mixed, models) == mixed.map_every
        assert guidance_config(mixed, models).end_cap_m == mixed.guidance.end_cap_m
    finally:
        models[3].shutdown(wait=True)


def test_the_map_edge_test_reaches_the_map_segmenters_only():
    """``map_edge_max_angle_deg`` goes to the map's segmenters (``map_road_config``); the
    flight's keep the road config's, so a map segmenter that differs only by it is not
    the flight's own."""
    from uavguide.pipeline.mapping.flight import _models

    cfg = MappingConfig(segmenter="plane", map_segmenter="plane", map_fill_model="",
                        map_async=False, map_edge_max_angle_deg=30.0)  # fmt: skip
    assert map_road_config(cfg).road.edge_max_angle_deg == 30.0
    assert cfg.road.edge_max_angle_deg == 0.0
    flight_model, _, map_model, worker = _models(cfg)
    assert flight_model.config.edge_max_angle_deg == 0.0
    assert map_model is None and worker is not None  # the map frames go to the worker
    worker.shutdown(wait=True)
    same = dataclasses.replace(cfg, map_edge_max_angle_deg=0.0)
    flight_model, _, map_model, worker = _models(same)
    assert map_model is flight_model and worker is None
    with pytest.raises(ValueError, match="map_edge_max_angle_deg"):
        MappingConfig(map_edge_max_angle_deg=90.0)
