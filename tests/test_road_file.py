"""Worlds around a road file: reading CSV and GeoJSON, local metres, smoothing, errors."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from uavguide.datasets.road_file import RoadFileError, lonlat_to_enu, read_road_file
from uavguide.datasets.world import World, WorldConfig, load_world

# Small worlds: a 150 m road needs a small terrain and few objects (fast tests).
SMALL = WorldConfig(n_trees=20, n_rocks=20, n_mountains=2)


def _arc_road(step: float = 1.0, radius: float = 20.0) -> np.ndarray:
    """(n, 2) [m]: 50 m straight east, a 90 deg left bend of ``radius``, 60 m north."""
    a = np.arange(0.0, 50.0, step)
    straight1 = np.column_stack([a, 0.0 * a])
    t = np.arange(0.0, math.pi / 2, step / radius)
    bend = np.column_stack([50.0 + radius * np.sin(t), radius * (1.0 - np.cos(t))])
    b = np.arange(0.0, 60.0 + 1e-9, step)
    straight2 = np.column_stack([50.0 + radius + 0.0 * b, radius + b])
    return np.concatenate([straight1, bend, straight2])


def _write_csv(path, pts: np.ndarray, header: str) -> str:
    rows = [",".join(f"{v:.4f}" for v in p) for p in pts]
    path.write_text("\n".join([header, *rows]) + "\n")
    return str(path)


def _radius(c: np.ndarray, k: int) -> np.ndarray:
    p0, p1, p2 = c[: -2 * k, :2], c[k:-k, :2], c[2 * k :, :2]
    a, b = np.linalg.norm(p1 - p0, axis=1), np.linalg.norm(p2 - p1, axis=1)
    cc = np.linalg.norm(p2 - p0, axis=1)
    cross = (p1 - p0)[:, 0] * (p2 - p0)[:, 1] - (p1 - p0)[:, 1] * (p2 - p0)[:, 0]
    return a * b * cc / np.maximum(2.0 * np.abs(cross), 1e-12)


def _dense(line: np.ndarray, step: float = 0.02) -> np.ndarray:
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line[:, :2], axis=0), axis=1))])
    t = np.arange(0.0, s[-1], step)
    return np.column_stack([np.interp(t, s, line[:, 0]), np.interp(t, s, line[:, 1])])


def _dist_to(points: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Distance [m] of each point to a polyline (to 1 cm)."""
    d = _dense(line)
    return np.array([np.min(np.linalg.norm(d - p[:2], axis=1)) for p in points])


def test_csv_xy_world_follows_the_file(tmp_path):
    pts = _arc_road()
    path = _write_csv(tmp_path / "r.csv", pts, "x,y")
    w = World(SMALL, name="r", road=read_road_file(path))
    c = w.centerline
    s_true = 50.0 + 20.0 * math.pi / 2 + 60.0
    assert abs(w.length - s_true) < 0.5
    np.testing.assert_allclose(c[0, :2], pts[0], atol=1e-6)
    np.testing.assert_allclose(c[-1, :2], pts[-1], atol=1e-6)
    assert _dist_to(c, pts).max() < 0.05  # a smooth road stays where the file puts it
    assert _dist_to(pts, c).max() < 0.1
    step = np.diff(w.s)
    assert np.all(np.abs(step - SMALL.sample_spacing_m) < 0.01)
    assert _radius(c, 4).min() > 0.95 * 20.0
    assert abs(w.start_pose[3]) < 1e-3 and abs(w.end_pose[3] - math.pi / 2) < 1e-3
    assert c[0, 2] > c[-1, 2]  # a drawn descent
    facts = w.summary()
    assert facts["source"] == path and abs(facts["length_m"] - s_true) < 0.5
    assert facts["min_radius_m"] > 19.0


def test_csv_xyz_keeps_the_heights(tmp_path):
    pts = _arc_road()
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    z = 20.0 - 0.08 * s  # [m] 8 % down
    path = _write_csv(tmp_path / "r.csv", np.column_stack([pts, z]), "x,y,z")
    w = World(SMALL, road=read_road_file(path))
    np.testing.assert_allclose(w.centerline[:, 2], 20.0 - 0.08 * w.s, atol=0.03)
    assert abs(w.summary()["descent_m"] - 0.08 * s[-1]) < 0.1


def test_sparse_corners_are_smoothed_to_the_minimum_radius(tmp_path):
    # a point every 20 m with a 90 deg corner: no radius there until smoothed
    pts = np.array([[0.0, 0.0], [20.0, 0.0], [40.0, 0.0], [60.0, 0.0], [60.0, 20.0],
                    [60.0, 40.0], [60.0, 60.0]])  # fmt: skip
    path = _write_csv(tmp_path / "r.csv", pts, "x,y")
    w = World(SMALL, road=read_road_file(path))
    assert _radius(w.centerline, 4).min() >= 0.97 * SMALL.min_radius_m
    assert _dist_to(pts[[0, 1, 5, 6]], w.centerline).max() < 0.1  # straights stay put
    assert _dist_to(pts[[3]], w.centerline).max() < 8.0  # the corner is cut, not lost


def test_geojson_local_metres_and_world(tmp_path):
    # 1 deg of latitude at 45 deg N is 111132.95 m, of longitude 78846.81 m (WGS84)
    enu = lonlat_to_enu([10.0, 10.001, 10.0], [45.0, 45.0, 45.001], [100.0, 100.0, 103.0])
    np.testing.assert_allclose(enu[1], [78.847, 0.0, 0.0], atol=0.01)
    np.testing.assert_allclose(enu[2], [0.0, 111.133, 3.0], atol=0.01)
    pts = _arc_road(step=5.0)
    lat = 45.0 + pts[:, 1] / 111132.95
    lon = 10.0 + pts[:, 0] / 78846.81
    coords = [[a, b, 300.0 - 0.05 * i] for i, (a, b) in enumerate(zip(lon, lat, strict=True))]
    for obj in (
        {"type": "LineString", "coordinates": coords},
        {"type": "Feature", "geometry": {"type": "LineString", "coordinates": coords}},
        {"type": "FeatureCollection", "features": [
            {"type": "Feature", "geometry": {"type": "Point", "coordinates": [10.0, 45.0]}},
            {"type": "Feature", "geometry": {"type": "LineString", "coordinates": coords}}]},
    ):  # fmt: skip
        path = tmp_path / "r.geojson"
        path.write_text(json.dumps(obj))
        rp = read_road_file(path)
        np.testing.assert_allclose(rp.xy, pts - pts[0], atol=0.02)
        np.testing.assert_allclose(rp.z, -0.05 * np.arange(len(pts)), atol=1e-6)
    name = f"road:{path}?seed=3&n_trees=20&n_rocks=20"
    w = load_world(name)
    assert w.name == name and w.config.seed == 3 and w.source == str(path)
    assert abs(w.length - (50.0 + 10.0 * math.pi + 60.0)) < 1.0


def test_seed_draws_terrain_not_the_road(tmp_path):
    pts = _arc_road()
    s = np.arange(len(pts), dtype=float)
    path = _write_csv(tmp_path / "r.csv", np.column_stack([pts, 0.05 * s]), "x,y,z")
    a = World(SMALL, road=read_road_file(path))
    b = World(SMALL, road=read_road_file(path))
    c = World(WorldConfig(seed=1, n_trees=20, n_rocks=20, n_mountains=2),
              road=read_road_file(path))  # fmt: skip
    np.testing.assert_array_equal(a._terrain.z, b._terrain.z)
    np.testing.assert_array_equal(a.centerline, c.centerline)
    assert not np.array_equal(a._terrain.z, c._terrain.z)


def _csv(tmp_path, text: str) -> str:
    path = tmp_path / "bad.csv"
    path.write_text(text)
    return str(path)


def _arc_rows(n: int = 20) -> str:
    return "".join(f"{i * 2.0},0\n" for i in range(n))


@pytest.mark.parametrize(
    ("text", "line", "what"),
    [
        ("1,2\n3,4\n", 1, "header must be 'x,y' or 'x,y,z'"),
        ("", 1, "empty road file"),
        ("x,y\n0,0\n1,abc\n", 3, "not a number: 'abc'"),
        ("x,y\n0,0\n1,nan\n", 3, "not a finite number"),
        ("x,y,z\n0,0,0\n1,1\n", 3, "expected 3 values"),
        ("x,y\n0,0\n", 2, "at least 2 points, got 1"),
        ("x,y\n# only a comment\n", 1, "at least 2 points, got 0"),
        ("x,y\n0,0\n1,0\n1,0\n2,0\n", 4, "duplicate point (same as line 3)"),
        ("x,y\n0,0\n3,0\n", 3, "at least 10 m"),
    ],
)
def test_bad_csv(tmp_path, text, line, what):
    path = _csv(tmp_path, text)
    with pytest.raises(RoadFileError) as e:
        read_road_file(path) if "10 m" not in what else World(SMALL, road=read_road_file(path))
    msg = str(e.value)
    assert msg.startswith(f"{path}:{line}: ") and what in msg and "\n" not in msg


def _geo(tmp_path, obj) -> str:
    path = tmp_path / "bad.geojson"
    path.write_text(obj if isinstance(obj, str) else json.dumps(obj, indent=1))
    return str(path)


@pytest.mark.parametrize(
    ("obj", "line", "what"),
    [
        ('{"type": "LineString",\n "coordinates": [[0, 0], [0, 1],]}', 2, "not valid JSON"),
        ({"type": "Point", "coordinates": [0.0, 0.0]}, 1, "no LineString (found 'Point')"),
        ({"type": "Feature", "geometry": None}, 1, "no LineString"),
        ({"type": "FeatureCollection", "features": []}, 1, "exactly one LineString, found 0"),
        ({"type": "LineString", "coordinates": [[10.0, 45.0]]}, 4, "at least 2 points, got 1"),
        # json.dumps(indent=1) puts each number on its own line: position k's "[" at 4 + 4k
        ({"type": "LineString", "coordinates": [[10.0, 45.0], [10.0, 95.0]]}, 8,
         "lat 95.0 out of range"),
        ({"type": "LineString", "coordinates": [[10.0, 45.0], [190.0, 45.0]]}, 8,
         "lon 190.0"),
        ({"type": "LineString", "coordinates": [[10.0, 45.0], [10.0, "x"]]}, 1,
         "must be [lon, lat] or [lon, lat, alt]"),
    ],
)  # fmt: skip
def test_bad_geojson(tmp_path, obj, line, what):
    path = _geo(tmp_path, obj)
    with pytest.raises(RoadFileError) as e:
        read_road_file(path)
    msg = str(e.value)
    assert msg.startswith(f"{path}:{line}: ") and what in msg and "\n" not in msg


def test_geojson_error_names_the_position_line(tmp_path):
    rows = ",\n".join(f"  [10.0, {45.0 + i * 1e-4}]" for i in range(5))
    text = '{"type": "LineString", "coordinates": [\n' + rows + ",\n  [10.0, -91.0]\n]}\n"
    path = _geo(tmp_path, text)
    with pytest.raises(RoadFileError, match=r"bad\.geojson:7: position 5: lon 10.0 / lat -91.0"):
        read_road_file(path)


def test_too_tight_and_self_crossing(tmp_path):
    # a hairpin of 3 m radius (legs 6 m apart) cannot be smoothed to 5 m
    t = np.linspace(0.0, math.pi, 40)
    hairpin = np.concatenate([
        np.column_stack([np.arange(0.0, 40.0, 1.0), np.zeros(40)]),
        np.column_stack([40.0 + 3.0 * np.sin(t), 3.0 - 3.0 * np.cos(t)])[1:],
        np.column_stack([np.arange(39.0, -1.0, -1.0), np.full(40, 6.0)]),
    ])  # fmt: skip
    path = _write_csv(tmp_path / "tight.csv", hairpin, "x,y")
    with pytest.raises(RoadFileError, match=r"tight\.csv:\d+: road is tighter than the min"):
        World(SMALL, road=read_road_file(path))
    # a loop of 25 m radius that runs on past its start and crosses itself
    t = np.arange(0.0, 2.4 * math.pi, 1.0 / 25.0)
    loop = np.column_stack([25.0 * np.sin(t), 25.0 * (1.0 - np.cos(t))])
    path = _write_csv(tmp_path / "loop.csv", loop, "x,y")
    with pytest.raises(RoadFileError, match=r"loop\.csv:(\d+): road crosses or comes within"):
        World(SMALL, road=read_road_file(path))


def test_load_world_road_errors(tmp_path):
    with pytest.raises(ValueError, match="cannot read road file"):
        load_world(f"road:{tmp_path}/missing.csv")
    path = _write_csv(tmp_path / "r.csv", _arc_road(), "x,y")
    with pytest.raises(ValueError, match="unknown key 'sed'"):
        load_world(f"road:{path}?sed=3")
    with pytest.raises(ValueError, match="unknown world"):
        load_world("road:")
