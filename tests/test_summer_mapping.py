"""Summer mapping: road geometry helpers, config, CLI, and closed-loop flights with bounds.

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
from uavguide.pipeline.mapping import flight as sm

METRIC_KEYS = (
    "centerline_error_mean_m", "centerline_error_max_m", "centerline_error_rms_m", "coverage",
    "road_iou_mean", "flight_time_s", "realtime_factor", "frames", "lost_events", "segmenter",
    "completed", "tick_ms", "max_height_above_ground_m",
)  # fmt: skip


@pytest.fixture(scope="module")
def short_world():
    cfg = WorldConfig(seed=9, length_min_m=150.0, length_max_m=150.0, descent_min_m=8.0,
                      descent_max_m=8.0, n_trees=40, n_rocks=30)  # fmt: skip
    return World(cfg, name="test-hairpin")


@pytest.fixture(scope="module")
def flight(short_world, tmp_path_factory):
    out = tmp_path_factory.mktemp("map")
    cfg = sm.MappingConfig(progress=False)
    return out, sm.run_mapping(short_world, out, cfg)


# ---------------------------------------------------------------- geometry helpers
def test_centre_ridge_of_a_strip_is_its_middle():
    mask = np.zeros((240, 320), bool)
    mask[:, 100:212] = True  # a vertical road 112 px wide, centre at u = 156
    mask[100:106, 150:160] = False  # a depth dropout inside the road
    px, dist = sm.centre_ridge(mask, grid_px=4, min_m=1.5, tol_cells=1.0, m_per_px=0.06)
    assert len(px) > 50
    assert np.all(np.abs(px[:, 0] - 156.0) <= 6.0)  # within ~1.5 cells of the middle
    assert px[:, 1].min() < 10 and px[:, 1].max() > 230  # runs to the image border
    assert dist.sample(np.array([[156.0, 120.0]]))[0] == pytest.approx(14.0, abs=1.0)


def test_circle_crossings_of_a_line_and_a_hairpin():
    s = np.linspace(-10, 10, 201)
    line = np.column_stack([s, np.zeros_like(s)])  # centre line along +x
    cr = sm.circle_crossings(line, (0.0, 0.0), 3.0, 0.6, 6.0)
    angles = sorted(round(math.degrees(c.angle)) % 360 for c in cr)
    assert len(cr) == 2 and abs(angles[0] - 0) <= 4 and abs(angles[1] - 180) <= 4
    # hairpin of radius 5 around the origin: entry arm x = 5 (going +y), exit arm x = -5
    t = np.linspace(0, math.pi, 100)
    arm = np.linspace(-20, 0, 80)
    pts = np.concatenate([np.column_stack([np.full(80, 5.0), arm]),
                          np.column_stack([5 * np.cos(t), 5 * np.sin(t)]),
                          np.column_stack([np.full(80, -5.0), arm[::-1]])])  # fmt: skip
    g = sm.Guidance(sm.MappingConfig(), 5.0, -12.0, math.pi / 2)
    for y in np.arange(-12.0, 0.01, 0.5):  # fly the entry arm up to the bend
        g._remember(np.array([5.0, y]))
    near = g._pick_near(sm.circle_crossings(pts, (5.0, 0.0), 3.0, 0.6, 6.0))
    assert near is not None and near.point[1] > 0.5  # on into the bend, not back down


def test_config_file_matches_defaults_and_rejects_unknown_keys():
    assert load_config(sm.MappingConfig, "configs/mapping.yaml") == sm.MappingConfig()
    with pytest.raises(ConfigError, match="nope"):
        apply_overrides(sm.MappingConfig(), ["nope=1"])
    with pytest.raises(ConfigError):
        apply_overrides(sm.MappingConfig(), ["max_height_m=25"])  # the 20 m rule
    cfg = apply_overrides(sm.MappingConfig(), ["road.fit_points=3000", "mapper.bin_m=1.0"])
    assert cfg.road.fit_points == 3000 and cfg.mapper.bin_m == 1.0


def test_cli_errors_are_clear(tmp_path, capsys, monkeypatch):
    assert sm.main(["--world", "world1", "--out", str(tmp_path), "--set", "nope=1"]) == 2
    assert "nope" in capsys.readouterr().err
    monkeypatch.setitem(__import__("sys").modules, "uavguide.perception.road.learned", None)
    rc = sm.main(["--world", "world1", "--out", str(tmp_path), "--segmenter", "learned"])
    assert rc == 2
    assert "road_model" in capsys.readouterr().err


def test_batch_writes_rows_and_aggregate(tmp_path, monkeypatch, capsys):
    def fake(name, out, cfg):
        return {"world": name, "road_length_m": 100.0, "completed": name != "seed:2",
                "centerline_error_mean_m": 0.1, "centerline_error_max_m": 0.3 + 0.1 * len(name),
                "coverage": 0.99, "road_iou_mean": 0.9, "lost_events": 1, "flight_time_s": 20.0,
                "realtime_factor": 6.0}  # fmt: skip

    monkeypatch.setattr(sm, "run_mapping", fake)
    rc = sm.main(["--worlds", "world1,seed:1..2", "--out", str(tmp_path)])
    assert rc == 1  # seed:2 did not finish
    rows = json.loads((tmp_path / "summary.json").read_text())["rows"]
    assert [r["world"] for r in rows] == ["world1", "seed:1", "seed:2", "all (3)"]
    assert rows[-1]["completed"] == "2/3" and rows[-1]["lost_events"] == 3
    assert rows[-1]["err_max_m"] == pytest.approx(0.9)
    assert "all (3)" in capsys.readouterr().out


# ---------------------------------------------------------------- closed loop
def test_flight_reaches_the_end_and_meets_error_bounds(flight, short_world):
    out, m = flight
    assert m["completed"], m["final_state"]
    assert m["coverage"] >= 0.95
    assert m["centerline_error_mean_m"] <= 0.3
    assert m["centerline_error_max_m"] <= 1.0
    assert abs(m["end_error_m"]) <= 8.0  # stopped with the road's end in view
    assert m["max_height_above_ground_m"] <= 20.0
    assert m["lost_events"] <= 2


def test_flight_outputs(flight, short_world):
    out, m = flight
    saved = json.loads((out / "metrics.json").read_text())
    assert set(METRIC_KEYS) <= set(saved)
    assert set(saved["tick_ms"]) == set(sm.TICK_PARTS)
    # the CPU each tick asked of the machine: the loop's thread, the map worker thread
    # (a plane segmentation every map_every-th frame) and the render process (a cast)
    assert 0 < saved["tick_cpu_ms"]["segment"] < saved["tick_ms"]["segment"] * 1.5
    assert saved["map_worker_cpu_ms"] > 0 and saved["render_process_cpu_ms"] > 1.0
    assert saved["segmenter"] == "learned" and saved["frames"] > 100
    # the map's sections come from the plane segmenter on every map_every-th frame
    assert saved["map_segmenter"] == "plane"
    assert 0 < saved["frames_mapped"] <= saved["frames"] / sm.MappingConfig().map_every + 1
    road_map = load_map(out / "map.json")  # validated on load
    assert road_map.world == "test-hairpin"
    assert len(road_map.centerline) > 200 and road_map.length == pytest.approx(150.0, abs=5.0)
    for name in ("map.png", "config.yaml", "log.txt", "flight.csv"):
        assert (out / name).stat().st_size > 0
    log_text = (out / "log.txt").read_text()
    assert "road ends" in log_text and "surveying the end" in log_text
    assert saved["end_survey"]["used"] in ("step", "first", "survey")
    assert load_config(sm.MappingConfig, out / "config.yaml").world == "test-hairpin"


def test_map_frames_in_the_worker_process_give_the_same_map(flight, short_world, tmp_path):
    """map_async only moves the map segmenter's frames to a worker process (and its
    backlog, split with this one at the end): same map, same file."""
    out, _ = flight
    cfg = sm.MappingConfig(progress=False, plot=False, map_async=False)
    sm.run_mapping(short_world, tmp_path, cfg)
    assert (tmp_path / "map.json").read_bytes() == (out / "map.json").read_bytes()


def test_map_backlog_is_split_between_the_worker_and_this_process(short_world):
    """At the flight's end the frames the worker has not started are segmented here, the
    last first: every frame gets the sections the worker would give it, and both took
    some (the worker is still starting when the flight 'ends' right after the jobs)."""
    from uavguide.datasets.render import Renderer
    from uavguide.perception import camera

    cfg = sm.MappingConfig(progress=False, plot=False)
    renderer = Renderer(short_world, sm.render_config(cfg))
    here = sm.make_segmenter(cfg, cfg.map_segmenter)
    at = sm._MapContext(100.0, np.zeros(2), 0.0)  # past the start clip
    args = []
    for s_m in np.arange(20.0, 130.0, 10.0):
        x, y, z, yaw = (float(v) for v in short_world.road_point(s_m))
        pose = camera.Pose(x, y, z + 17.0, 0.0, 0.0, yaw)
        frame = renderer.render(pose, rng=int(s_m), outputs=("depth",))
        args.append((frame.depth, frame.K, camera.world_from_camera(pose), at))
    want = [sm._map_sections(here, *a, cfg) for a in args]
    pool = sm._start_map_worker(cfg)
    try:
        obs = [(sm._MapJob(pool, a), a[2], k) for k, a in enumerate(args)]
        jobs = [o for o, _, _ in obs]
        cpu: list[float] = []
        sm._collect_map_frames(obs, cpu, cfg)
    finally:
        pool.shutdown(wait=True)
    assert len(cpu) == len(args) and all(c > 0 for c in cpu)
    by_worker = sum(not j.future.cancelled() for j in jobs)
    assert 1 <= by_worker < len(args)  # the first ones the worker's, the rest here
    assert all(j.future.cancelled() for j in jobs[by_worker:])
    assert sum(exp is not None and len(exp.edges_cam[0]) > 0 for exp in want) >= 5
    for (got, _, _), exp in zip(obs, want, strict=True):
        assert (got is None) == (exp is None)
        if exp is not None:
            for a, b in zip(got.edges_cam, exp.edges_cam, strict=True):
                np.testing.assert_array_equal(a, b)


def test_recovery_from_an_offset_start(short_world, tmp_path):
    """Launched 9 m beside the road: no road below, so the drone climbs and searches; it
    must find the road and map some of it, and say so in the log, without crashing."""
    cfg = sm.MappingConfig(progress=False, plot=False, max_time_s=30.0, iou_every=0)
    m = sm.run_mapping(short_world, tmp_path, cfg, start_offset=(0.0, 9.0))
    text = (tmp_path / "log.txt").read_text()
    assert "lost" in text or "off below" in text
    assert "found again" in text or "-> track" in text
    assert m["frames_mapped"] > 10
    assert (tmp_path / "metrics.json").is_file()


# ---------------------------------------------------------------- end survey
def _survey_mask(mask_end_x: float, width_m: float = 7.0):
    """A nadir camera 17 m above flat ground z = 0 at x = 9, looking along +x, and the
    road mask of a road along the x axis whose mask runs to ``mask_end_x``."""
    from uavguide.perception import camera

    K = camera.intrinsics_for(320, 240, 60.0).K
    pose = camera.Pose(9.0, 0.0, 17.0, 0.0, 0.0, 0.0)
    T_world_cam = camera.world_from_camera(pose)
    rays = camera.pixel_rays(K, 320, 240).reshape(-1, 3)  # camera frame, z = 1
    world = camera.transform_points(T_world_cam, rays * 17.0)  # nadir: depth 17 m = ground
    x, y = world[:, 0].reshape(240, 320), world[:, 1].reshape(240, 320)
    return K, camera.invert_transform(T_world_cam), (np.abs(y) < width_m / 2) & (x < mask_end_x)


@pytest.mark.parametrize("first_x, expect", [(9.7, "first"), (12.7, "survey")])
def test_end_survey_keeps_or_replaces_the_first_estimate(first_x, expect):
    """The survey mask ends at x = 13 (the road at 10 plus a 3 m cap). A first estimate
    a cap's length before it is kept; one at the mask's end (the first segmenter took in
    the cap too) is replaced by the mask's end less ``end_cap_m``: both give x ~ 10."""
    cfg = sm.MappingConfig(progress=False)
    K, T_cam_world, mask = _survey_mask(13.0)
    g = sm.Guidance(cfg, 0.0, 0.0, 0.0)
    g._K = K
    d = np.array([1.0, 0.0])
    g.end_point = (np.array([first_x, 0.0]), d)
    g._end_sights = [(np.array([first_x + cfg.end_bias_m, 0.0]), d, 5.0, 0.0)]
    g.end_watch = [0.0, 5, 5]
    cmd = g._finish(0.0, "test")
    assert cmd.state == "survey" and g.state == "survey"
    view = sm.RoadView(np.zeros((0, 2)), 17.0, 17.0, 0.0, mask, T_cam_world)
    xy, t = np.array([9.0, 0.0]), 0.0
    for _ in range(200):  # hover (the drone does not move here): it counts as arrived
        t += 0.1
        if g.survey is not None:
            g.survey["target"] = xy.copy()
        cmd = g.step(t, xy, 0.0, view, K, survey=sm.SurveyFrame(mask, np.zeros(0), np.zeros(0)))
        if cmd.state == "end":
            break
    assert cmd.state == "end" and g.survey_result["used"] == expect
    assert g.survey_result["sights"] == cfg.survey_ticks
    assert g.end_point[0][0] == pytest.approx(10.0 if expect == "survey" else first_x, abs=0.3)
    assert g.survey_result["mask_end"][0] == pytest.approx(13.0, abs=0.3)


def test_end_survey_cancels_when_the_road_goes_on():
    """At a hairpin's exit the rays can leave the mask at its outer edge like at an end;
    hovering there, the centre line in view runs on to a place not flown over, so the
    survey gives the end up, tracking resumes and later sights there are ignored."""
    cfg = sm.MappingConfig(progress=False)
    K, T_cam_world, mask = _survey_mask(13.0)
    g = sm.Guidance(cfg, 0.0, 0.0, 0.0)
    g._K = K
    d = np.array([1.0, 0.0])
    g.end_point = (np.array([10.0, 0.0]), d)
    g._end_sights = [(np.array([10.3, 0.0]), d, 5.0, 0.0)]
    g.end_watch = [0.0, 5, 5]
    g._finish(0.0, "test")
    ridge = np.column_stack([np.full(40, 9.0), np.linspace(0.0, 12.0, 40)])  # turns left
    view = sm.RoadView(ridge, 17.0, 17.0, 0.0, mask, T_cam_world)
    xy, t, cmd = np.array([9.0, 0.0]), 0.0, None
    for _ in range(50):
        t += 0.1
        if g.survey is not None:
            g.survey["target"] = xy.copy()
        cmd = g.step(t, xy, 0.0, view, K, survey=sm.SurveyFrame(mask, np.zeros(0), np.zeros(0)))
        if g.state != "survey":
            break
    assert g.state == "track" and cmd.state == "track"
    assert g.end_point is None and g.survey_result["cancelled"] == 1
    assert len(g.false_ends) == 1 and np.linalg.norm(g.false_ends[0] - (10.0, 0.0)) < 0.5


def _lip_profile(x_end, rng, n=40000, ditch_at=None):
    """(along, z): a 4 % grade road whose surface ends ``x_end`` with a 3 cm lip down to
    level ground (the cap), points with 4 cm noise; optionally a 30 cm ditch further on."""
    along = rng.uniform(-7.5, 6.5, n)
    z = 0.04 * np.minimum(along, x_end) - 0.03 * (along >= x_end) + rng.normal(0.0, 0.04, n)
    if ditch_at is not None:
        z -= 0.3 * (along >= ditch_at)
    return along, z


@pytest.mark.parametrize("x_end", [-3.2, 0.4, 1.2])
def test_find_end_step_finds_the_road_lip(x_end):
    cfg = sm.MappingConfig(progress=False)
    found = sm.find_end_step(*_lip_profile(x_end, np.random.default_rng(1), ditch_at=x_end + 3.5),
                             cfg)  # fmt: skip
    assert found is not None
    x, drop = found
    assert x == pytest.approx(x_end, abs=0.15) and drop == pytest.approx(0.03, abs=0.01)


def test_find_end_step_without_a_lip_finds_nothing():
    cfg = sm.MappingConfig(progress=False)
    rng = np.random.default_rng(2)
    along = rng.uniform(-7.5, 6.5, 40000)
    z = 0.04 * along + 0.002 * along**2 + rng.normal(0.0, 0.04, len(along))  # a bend in grade
    assert sm.find_end_step(along, z, cfg) is None
    assert sm.find_end_step(along[:50], z[:50], cfg) is None  # too few points
    # level ground that starts rising 12 % at x = 0.5 (beyond a cap's rim): between the
    # two fits this concave kink "drops" 2-5 cm, but the fit after it is not level
    along = rng.uniform(-7.5, 6.5, 40000)
    z = 0.12 * np.maximum(along - 0.5, 0.0) + rng.normal(0.0, 0.04, len(along))
    assert sm.find_end_step(along, z, cfg) is None
    cfg_any = dataclasses.replace(cfg, step_cap_slope_max=1.0)
    assert sm.find_end_step(along, z, cfg_any) is not None  # what the level test rules out


def test_road_axis_follows_a_bend():
    """Centre points on a 20 m circle before the estimate: the axis is that circle,
    (along, lateral) are arc length and offset, and ``point`` inverts them."""
    r, n = 20.0, 60
    ang = np.linspace(-0.6, 0.0, n)  # CCW, ending at the origin point (0, 0)
    pts = np.column_stack([r * np.sin(ang), r * (1.0 - np.cos(ang))])
    axis = sm._road_axis(pts, np.array([0.0, 0.0]), np.array([1.0, 0.0]))
    assert axis is not None and axis.radius == pytest.approx(r, rel=1e-3)
    a, lat = axis.coords(pts)
    np.testing.assert_allclose(a, r * ang, atol=1e-3)
    np.testing.assert_allclose(lat, 0.0, atol=1e-3)
    p, t = axis.point(3.0)  # 3 m on along the circle
    assert np.hypot(p[0] - 0.0, p[1] - r) == pytest.approx(r, abs=1e-6)
    assert axis.coords(p[None])[0][0] == pytest.approx(3.0, abs=1e-6)
    assert t[1] > 0  # turning left
    straight = sm._road_axis(np.column_stack([np.linspace(-10, -2.5, 20), np.full(20, 1.0)]),
                             np.array([0.0, 0.0]), np.array([1.0, 0.0]))  # fmt: skip
    assert straight.centre is None and straight.origin == pytest.approx([0.0, 1.0])
    assert sm._road_axis(pts[:3], np.array([0.0, 0.0]), np.array([1.0, 0.0])) is None
    # a 6 m hairpin just before the end: no circle in 15-300 m fits, a line fits badly
    th = np.linspace(-math.pi, 0.0, 40)
    hairpin = np.column_stack([6.0 * np.sin(th), 6.0 - 6.0 * np.cos(th)])
    assert sm._road_axis(hairpin, hairpin[-1] + (1.0, 0.0), np.array([1.0, 0.0]),
                         radius_m=(15.0, 300.0), window=(-30.0, 0.0)) is None  # fmt: skip


def test_axis_from_view_fits_the_last_metres_of_a_tight_bend():
    """The centre line in view over a 7 m bend's last 12 m (ridge cells every 0.25 m, 5 cm
    noise) and on 3 m over the cap: a circle of that radius through the estimate; an
    estimate 4 m beside the road (off it) gets none, and so do too few points."""
    rng = np.random.default_rng(0)
    r = 7.0
    ang = np.arange(-15.0, 3.0, 0.25) / r  # arc length -15..3 m from the estimate at (0, 0)
    ridge = np.column_stack([r * np.sin(ang), r * (1.0 - np.cos(ang))])
    ridge += rng.normal(0.0, 0.05, ridge.shape)
    origin, d = np.array([0.0, 0.0]), np.array([0.9, 0.3]) / np.hypot(0.9, 0.3)  # sights: off
    axis = sm._axis_from_view(ridge, origin, d)
    assert axis is not None and axis.radius == pytest.approx(r, rel=0.05)
    a, lat = axis.coords(np.array([[r * np.sin(-4.0 / r), r * (1 - np.cos(-4.0 / r))]]))
    assert a[0] == pytest.approx(-4.0, abs=0.1) and abs(lat[0]) < 0.1
    assert sm._axis_from_view(ridge, np.array([0.0, -4.0]), d) is None  # off the road
    assert sm._axis_from_view(ridge[:4], origin, d) is None


def test_end_survey_uses_the_lip_when_it_sees_one():
    cfg = sm.MappingConfig(progress=False)
    K, T_cam_world, mask = _survey_mask(13.0)
    g = sm.Guidance(cfg, -20.0, 0.0, 0.0)
    for x in np.arange(-19.5, 9.01, 0.5):  # the path flown along the road: the lip's axis
        g._remember(np.array([x, 0.0]))
    g._K = K
    d = np.array([1.0, 0.0])
    g.end_point = (np.array([12.7, 0.0]), d)  # the first segmenter took in the cap
    g._end_sights = [(np.array([13.0, 0.0]), d, 5.0, 0.0)]
    g.end_watch = [0.0, 5, 5]
    g._finish(0.0, "test")
    view = sm.RoadView(np.zeros((0, 2)), 17.0, 17.0, 0.0, mask, T_cam_world)
    rng = np.random.default_rng(3)
    xy, t, cmd = np.array([9.0, 0.0]), 0.0, None
    origin = g.survey["origin"][0]
    for _ in range(200):
        t += 0.1
        if g.survey is not None:
            g.survey["target"] = xy.copy()
        along, z = _lip_profile(10.0 - origin, rng, n=4000)  # the road ends at x = 10
        cmd = g.step(t, xy, 0.0, view, K, survey=sm.SurveyFrame(mask, along, z))
        if cmd.state == "end":
            break
    assert cmd.state == "end" and g.survey_result["used"] == "step"
    # within two bins: past the end the level cap pulls the 4 % grade's fit (the lips
    # found in flight lay within 0.23 m of the true end)
    assert g.end_point[0][0] == pytest.approx(10.0, abs=0.25)
    assert g.survey_result["step_drop_m"] == pytest.approx(0.03, abs=0.01)
    assert g.survey_result["axis"] == "line"
