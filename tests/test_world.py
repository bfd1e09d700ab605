"""Procedural worlds: road invariants over many seeds, queries, meshes, named worlds."""

from __future__ import annotations

import dataclasses
import pickle

import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial import cKDTree

from uavguide.datasets.centerline import road_centerline
from uavguide.datasets.world import NAMED_WORLDS, World, WorldConfig, load_world
from uavguide.rules import SEM_GROUND, SEM_OBJECT, SEM_ROAD

SEEDS = list(range(15))
RADIUS_TOL = 0.97  # measured circumradius over a 1 m baseline vs the configured minimum
GRADE_TOL = 0.005


def _radius(c: np.ndarray, k: int) -> np.ndarray:
    """Circumradius [m] through samples i - k, i, i + k of a polyline (N, 2+)."""
    p0, p1, p2 = c[: -2 * k, :2], c[k:-k, :2], c[2 * k :, :2]
    a = np.linalg.norm(p1 - p0, axis=1)
    b = np.linalg.norm(p2 - p1, axis=1)
    cc = np.linalg.norm(p2 - p0, axis=1)
    cross = (p1 - p0)[:, 0] * (p2 - p0)[:, 1] - (p1 - p0)[:, 1] * (p2 - p0)[:, 0]
    return a * b * cc / np.maximum(2.0 * np.abs(cross), 1e-12)


def _check_road(cfg: WorldConfig, centerline: np.ndarray):
    xy, z = centerline[:, :2], centerline[:, 2]
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    assert seg.max() <= 0.5 + 1e-9 and seg.min() > 0.05
    assert cfg.length_min_m - 1.0 <= s[-1] <= cfg.length_max_m + 1.0
    k = int(round(1.0 / cfg.sample_spacing_m))
    assert _radius(centerline, k).min() >= RADIUS_TOL * cfg.min_radius_m
    grade = np.diff(z) / seg
    assert np.abs(grade).max() <= cfg.max_grade + GRADE_TOL
    assert z[0] > z[-1]  # descends overall
    assert z[0] - z[-1] <= cfg.descent_max_m + 1.0
    # No self-contact: parts more than contact_window_m apart along the road keep
    # road width + margin between their centre lines.
    min_gap = cfg.road_width_m + cfg.clearance_margin_m
    pairs = cKDTree(xy).query_pairs(min_gap - 1e-6, output_type="ndarray")
    if len(pairs):
        along = np.abs(s[pairs[:, 0]] - s[pairs[:, 1]])
        assert along.max() <= cfg.contact_window_m + 1.0
    return s


@pytest.mark.parametrize("seed", SEEDS)
def test_road_invariants_over_seeds(seed):
    cfg = WorldConfig(seed=seed)
    centerline, yaw = road_centerline(cfg)
    _check_road(cfg, centerline)
    assert np.all(np.abs(yaw) <= np.pi)


@pytest.mark.parametrize("name", sorted(NAMED_WORLDS))
def test_named_world_invariants(name):
    w = load_world(name)
    s = _check_road(w.config, w.centerline)
    np.testing.assert_allclose(w.s, s, atol=1e-9)
    assert w.name == name and w.road_width == 7.0
    assert w.length == pytest.approx(w.s[-1])


def test_no_touching_near_parts():
    # Parts more than 20 m apart along the road never come within width + 1 m (edges
    # never touch, even across a hairpin).
    for name in sorted(NAMED_WORLDS):
        w = load_world(name)
        pairs = cKDTree(w.centerline[:, :2]).query_pairs(w.road_width + 1.0 - 0.01)
        pairs = np.array(sorted(pairs))
        assert np.abs(w.s[pairs[:, 0]] - w.s[pairs[:, 1]]).max() <= 20.0 + 0.5, name
    w = load_world("world1")
    with pytest.raises(ValueError):
        w.centerline[0, 2] = 1.0  # shared through the cache: read-only


def test_named_world_facts():
    target = {"world1": 550.0, "world2": 600.0, "world3": 700.0}
    sums = {n: load_world(n).summary() for n in target}
    for n, length in target.items():
        assert abs(sums[n]["length_m"] - length) < 5.0, n
        assert sums[n]["n_triangles"] <= 2_500_000
    mean_grade = {n: sums[n]["descent_m"] / sums[n]["length_m"] for n in target}
    assert mean_grade["world3"] == max(mean_grade.values())  # the steepest
    assert sums["world3"]["elevation_range_m"] == max(v["elevation_range_m"] for v in sums.values())
    assert sums["world3"]["min_radius_m"] == min(v["min_radius_m"] for v in sums.values())
    assert sums["world3"]["min_radius_m"] <= 6.0  # tight hairpins, ~5-6 m
    for v in sums.values():
        assert 20.0 <= v["elevation_range_m"] <= 55.0


def test_determinism():
    cfg = WorldConfig(seed=7)
    a, ya = road_centerline(cfg)
    b, yb = road_centerline(cfg)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(ya, yb)
    w = load_world("world1")
    w2 = World(NAMED_WORLDS["world1"], name="world1")
    np.testing.assert_array_equal(w.centerline, w2.centerline)
    np.testing.assert_array_equal(w._terrain.z, w2._terrain.z)
    for m1, m2 in zip(w.meshes(), w2.meshes(), strict=True):
        np.testing.assert_array_equal(m1.vertices, m2.vertices)
        np.testing.assert_array_equal(m1.albedo, m2.albedo)
    assert not np.array_equal(road_centerline(WorldConfig(seed=8))[0][:100], a[:100])


def test_poses_and_road_point():
    w = load_world("world2")
    x, y, z, yaw = w.road_point(np.array([0.0, w.length]))
    np.testing.assert_allclose([x[0], y[0], z[0]], w.start_pose[:3], atol=1e-9)
    np.testing.assert_allclose([x[1], y[1], z[1]], w.end_pose[:3], atol=1e-9)
    # yaw is the direction of travel
    s = np.linspace(1.0, w.length - 1.0, 200)
    x0, y0, _, yaw0 = w.road_point(s)
    x1, y1, _, _ = w.road_point(s + 0.25)
    d_yaw = np.angle(np.exp(1j * (np.arctan2(y1 - y0, x1 - x0) - yaw0)))
    assert np.abs(d_yaw).max() < 0.06
    assert np.all((yaw0 > -np.pi) & (yaw0 <= np.pi))
    assert np.shape(w.road_point(3.0)[0]) == ()


def test_project_round_trip():
    w = load_world("world3")
    rng = np.random.default_rng(0)
    s = rng.uniform(0.5, w.length - 0.5, 500)
    lat = rng.uniform(-3.0, 3.0, 500)  # within half the width: the projection is unique
    x, y, _, yaw = w.road_point(s)
    px, py = x - np.sin(yaw) * lat, y + np.cos(yaw) * lat
    s2, lat2 = w.project_to_road(px, py)
    np.testing.assert_allclose(s2, s, atol=0.05)
    np.testing.assert_allclose(lat2, lat, atol=0.02)


def test_on_road_and_ground_height():
    w = load_world("world1")
    half = w.road_width / 2.0
    s = np.linspace(0.5, w.length - 0.5, 400)
    x, y, z, yaw = w.road_point(s)
    nx, ny = -np.sin(yaw), np.cos(yaw)
    assert w.is_on_road(x, y).all()
    assert w.is_on_road(x + 0.95 * half * nx, y + 0.95 * half * ny).all()
    assert not w.is_on_road(x + 1.5 * half * nx, y + 1.5 * half * ny).any()
    assert not w.is_on_road(x - 1.5 * half * nx, y - 1.5 * half * ny).any()
    np.testing.assert_allclose(w.ground_height(x, y), z, atol=1e-6)
    off = w.ground_height(x + 0.8 * half * nx, y + 0.8 * half * ny)
    np.testing.assert_allclose(off, z, atol=3e-3)  # flat across the road
    # beyond the ends: off the road
    x0, y0, _, yaw0 = w.start_pose
    assert not w.is_on_road(x0 - 2.0 * np.cos(yaw0), y0 - 2.0 * np.sin(yaw0))
    # the terrain under the road mesh sits a few cm below it, never above
    t = w._terrain
    col, row = (x - t.x0) / t.res, (y - t.y0) / t.res
    under = ndimage.map_coordinates(t.z, [row, col], order=1)  # the terrain mesh's surface
    assert np.all(under <= z - 0.01) and np.all(under >= z - 0.06)
    assert w.ground_height(np.zeros((3, 4)), np.zeros((3, 4))).shape == (3, 4)


def _terrain_mesh_z(t, x, y):
    """z of the terrain triangle mesh (cells split a-b-c / a-c-d, see world._terrain_mesh)."""
    col, row = (x - t.x0) / t.res, (y - t.y0) / t.res
    c0, r0 = np.floor(col).astype(int), np.floor(row).astype(int)
    fx, fy = col - c0, row - r0
    za, zb = t.z[r0, c0], t.z[r0, c0 + 1]
    zc, zd = t.z[r0 + 1, c0 + 1], t.z[r0 + 1, c0]
    lower = za + fx * (zb - za) + fy * (zc - zb)
    upper = za + fy * (zd - za) + fx * (zc - zd)
    return np.where(fx >= fy, lower, upper)


@pytest.mark.parametrize("name", ["world1", "world3"])
def test_terrain_never_pokes_through_road(name):
    w = load_world(name)
    half = w.road_width / 2.0
    s, lat = np.meshgrid(np.arange(0.0, w.length, 0.37), np.linspace(-half, half, 15))
    x, y, z, yaw = w.road_point(s.ravel())
    lat = lat.ravel() * (1.0 - 1e-3)
    px, py = x - np.sin(yaw) * lat, y + np.cos(yaw) * lat
    terrain = _terrain_mesh_z(w._terrain, px, py)
    assert np.all(terrain <= z - 0.005)  # the road mesh (flat across at z) is on top


def test_terrain_character():
    w = load_world("world2")
    t = w._terrain
    ny, nx = t.z.shape
    px, py = np.meshgrid(t.x0 + t.res * np.arange(nx), t.y0 + t.res * np.arange(ny))
    d, i = cKDTree(w.centerline[:, :2]).query(np.stack([px.ravel(), py.ravel()], -1))
    rel = t.z.ravel() - w.centerline[i, 2]  # [m] terrain above the nearest road point
    near = d < 40.0
    assert rel[near].max() > 25.0  # mountains well above 20 m over the road
    assert rel[near].min() < -5.0  # falls away on the downhill side
    # Shoulders: the ground 0.8-2.5 m beyond the edge differs from the road by > 0.2 m
    # beside most of the road, and is nearly flush (< 5 cm) somewhere.
    half = w.road_width / 2.0
    band = (d > half + 0.8) & (d < half + 2.5)
    step = np.zeros(len(w.centerline))
    np.maximum.at(step, i[band], np.abs(rel[band]))
    assert (step > 0.2).mean() > 0.7
    assert (step < 0.05).mean() > 0.01


def test_meshes():
    w = load_world("world1")
    parts = w.meshes()
    assert w.meshes() is parts  # cached
    # A world sent to a render process before its meshes are built builds the same ones.
    fresh = pickle.loads(pickle.dumps(World(NAMED_WORLDS["world1"], name="world1")))
    for a, b in zip(fresh.meshes(), parts, strict=True):
        assert a.name == b.name and np.array_equal(a.vertices, b.vertices)
        assert np.array_equal(a.triangles, b.triangles) and np.array_equal(a.albedo, b.albedo)
    names = [p.name for p in parts]
    assert names == ["terrain", "road", "trees", "rocks"]
    by = {p.name: p for p in parts}
    assert by["terrain"].semantic == SEM_GROUND and by["road"].semantic == SEM_ROAD
    assert by["trees"].semantic == SEM_OBJECT and by["rocks"].semantic == SEM_OBJECT
    for p in parts:
        assert p.vertices.dtype == np.float32 and p.triangles.dtype == np.int32
        assert p.albedo.shape == p.triangles.shape and p.albedo.dtype == np.float32
        assert p.albedo.min() >= 0.0 and p.albedo.max() <= 1.0
    assert sum(p.n_triangles for p in parts) <= 2_500_000
    # Road edges are exactly half the width from the centre line.
    road = by["road"].vertices.astype(float)
    s, lat = w.project_to_road(road[:, 0], road[:, 1])
    np.testing.assert_allclose(np.abs(lat), w.road_width / 2.0, atol=0.02)
    # Road and ground look alike in summer RGB (similar brightness).
    assert abs(by["road"].albedo.mean() - by["terrain"].albedo.mean()) < 0.06
    # Trees and rocks keep >= 1.5 m from the road edge, and stand on the ground.
    for name in ("trees", "rocks"):
        v = by[name].vertices.astype(float)
        dist, _ = cKDTree(w.centerline[:, :2]).query(v[:, :2])
        assert dist.min() - w.road_width / 2.0 >= w.config.object_clearance_m - 0.05, name
        assert not w.is_on_road(v[:, 0], v[:, 1]).any()
    tv = by["trees"].vertices
    assert len(tv) > 0 and len(by["rocks"].vertices) > 0


def test_load_world_errors():
    for bad in ("world9", "seed:", "seed:x", "seed:-3", "", "WORLD1"):
        with pytest.raises(ValueError, match="unknown world"):
            load_world(bad)
    assert load_world("seed:5").config.seed == 5


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("road_width_m", -1.0),
        ("min_radius_m", 0.5),
        ("min_radius_m", 3.0),  # below half the width: inner edge would fold
        ("length_max_m", 100.0),  # below length_min_m
        ("max_grade", -0.1),
        ("terrain_res_m", 0.0),
        ("n_trees", -1),
        ("hairpin_prob", 1.5),
    ],
)
def test_bad_config(field, value):
    with pytest.raises(ValueError, match=field):
        dataclasses.replace(WorldConfig(), **{field: value})


def test_terrain_under_the_road_is_left_out_and_no_frame_changes(monkeypatch):
    """The terrain triangles the road covers are dropped from the meshes; frames from
    above render the same depth and labels as with them (they cannot be seen)."""
    from uavguide.datasets.render import RenderConfig, Renderer
    from uavguide.perception import camera

    cfg = WorldConfig(seed=5, length_min_m=120.0, length_max_m=120.0, n_trees=10, n_rocks=10)
    world = World(cfg, name="covered")
    with monkeypatch.context() as m:
        m.setattr(World, "_uncovered", lambda self, terrain: terrain)
        full = World(cfg, name="covered")
        full.meshes()
    n_cut = full.meshes()[0].n_triangles - world.meshes()[0].n_triangles
    assert n_cut > 0.5 * world.length * (world.road_width - 1.0) / full._terrain.res**2
    assert [p.name for p in world.meshes()] == [p.name for p in full.meshes()]
    rc = RenderConfig(width=96, height=72)
    a, b = Renderer(world, rc), Renderer(full, rc)
    rng = np.random.default_rng(0)
    for s in np.linspace(5.0, world.length - 5.0, 12):
        x, y, z, yaw = (float(v) for v in world.road_point(s))
        pose = camera.Pose(x + rng.normal(0, 2), y + rng.normal(0, 2), z + rng.uniform(8, 20),
                           rng.normal(0, 0.05), rng.normal(0, 0.05), yaw)  # fmt: skip
        fa, fb = a.render(pose, rng=1, outputs=("mask",)), b.render(pose, rng=1, outputs=("mask",))
        assert np.array_equal(fa.depth, fb.depth) and np.array_equal(fa.mask, fb.mask)
