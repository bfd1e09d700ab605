"""Summer terrain grid: built from rendered frames, bilinear lookups, terrain.npz."""

from __future__ import annotations

import numpy as np
import pytest

from uavguide.datasets.render import RenderConfig, Renderer
from uavguide.datasets.world import load_world
from uavguide.perception import camera
from uavguide.perception.terrain import (
    TerrainBuilder,
    TerrainError,
    TerrainMap,
    load_terrain,
    save_terrain,
)

ALTITUDE_M = 17.0  # [m] the following flight's height above the ground


def fly_terrain(world, renderer, s_values, res_m=0.5) -> TerrainMap:
    """Terrain from frames rendered straight down over the road at ``s_values`` [m]."""
    builder = TerrainBuilder(res_m=res_m, world=world.name)
    for s in s_values:
        x, y, z, yaw = (float(v) for v in world.road_point(s))
        f = renderer.render(camera.Pose(x, y, z + ALTITUDE_M, 0.0, 0.0, yaw), outputs=("depth",))
        builder.add(f.depth, f.K, f.T_world_cam)
    return builder.build()


@pytest.fixture(scope="module")
def world1_terrain():
    world = load_world("world1")
    renderer = Renderer(world, RenderConfig(width=160, height=120))
    return world, fly_terrain(world, renderer, np.arange(150.0, 232.0, 2.0))


def plane_terrain(a=0.1, b=-0.2, c=5.0, shape=(40, 60), res=0.5) -> TerrainMap:
    i, j = np.mgrid[: shape[0], : shape[1]]
    x, y = 10.0 + j * res, -3.0 + i * res
    return TerrainMap(10.0, -3.0, res, (c + a * x + b * y).astype(np.float32))


def test_terrain_from_rendered_frames_matches_the_ground_on_the_road(world1_terrain):
    world, terrain = world1_terrain
    p = terrain.points()
    on = world.is_on_road(p[:, 0], p[:, 1])
    assert on.sum() > 1500  # ~80 m of a 7 m road at 0.5 m cells
    err = p[:, 2] - world.ground_height(p[:, 0], p[:, 1])
    assert np.median(np.abs(err[on])) < 0.02  # [m]
    assert np.abs(err[on]).max() < 0.08  # [m]
    # bilinear lookups between cell centres agree too
    s, lat = np.linspace(160, 220, 200), np.linspace(-3.0, 3.0, 200)
    x, y, _, yaw = world.road_point(s)
    qx, qy = x - np.sin(yaw) * lat, y + np.cos(yaw) * lat
    h = terrain.height(qx, qy)
    assert np.isfinite(h).all()
    assert np.abs(h - world.ground_height(qx, qy)).max() < 0.08


def test_corridor_keeps_the_drone_neighbourhood(world1_terrain):
    world, terrain = world1_terrain
    p = terrain.points()
    _, lateral = world.project_to_road(p[:, 0], p[:, 1])
    assert np.abs(lateral).max() < 12.0 + 0.5  # corridor_m plus a cell


def test_bilinear_height_and_gradient_of_a_plane():
    t = plane_terrain()
    rng = np.random.default_rng(0)
    x, y = rng.uniform(10.0, 39.0, 500), rng.uniform(-3.0, 16.0, 500)
    z, gx, gy = t.height_and_gradient(x, y)
    np.testing.assert_allclose(z, 5.0 + 0.1 * x - 0.2 * y, atol=1e-4)
    np.testing.assert_allclose(gx, 0.1, atol=1e-4)
    np.testing.assert_allclose(gy, -0.2, atol=1e-4)
    assert np.isnan(t.height([9.0, 50.0, 20.0], [0.0, 0.0, 30.0])).all()  # outside
    n = t.normals()
    np.testing.assert_allclose(n[0], np.array([-0.1, 0.2, 1.0]) / np.sqrt(1.05), atol=1e-6)


def test_unknown_cells_read_nan():
    h = plane_terrain().heights.copy()
    h[10, 20] = np.nan
    t = TerrainMap(10.0, -3.0, 0.5, h)
    x, y = 10.0 + 20 * 0.5, -3.0 + 10 * 0.5
    assert np.isnan(t.height(x + 0.2, y + 0.2))
    assert np.isfinite(t.height(x + 0.7, y + 0.7))
    assert len(t.points()) == h.size - 1


def test_save_load_round_trip_and_size(tmp_path, world1_terrain):
    _, terrain = world1_terrain
    path = tmp_path / "terrain.npz"
    save_terrain(path, terrain)
    back = load_terrain(path)
    assert (back.x0, back.y0, back.res_m, back.world) == (
        terrain.x0, terrain.y0, terrain.res_m, "world1"
    )  # fmt: skip
    np.testing.assert_array_equal(back.heights, terrain.heights)  # NaN where NaN
    assert back.frames == terrain.frames == 41
    # only known cells are stored: ~4 bytes a cell before compression
    assert path.stat().st_size < 6 * terrain.known.sum()
    assert not list(tmp_path.glob(".*tmp"))  # the atomic write left nothing behind


def _write(path, **fields):
    with open(path, "wb") as f:
        np.savez(f, **fields)


def _good_fields(t: TerrainMap) -> dict:
    k = t.known
    return dict(format=np.array("uavguide-terrain"), version=np.array(1),
                origin=np.array([t.x0, t.y0]), res_m=np.array(t.res_m),
                shape=np.array(t.shape), known=np.packbits(k.ravel()),
                heights=t.heights[k])  # fmt: skip


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(version=np.array(2)), "field 'version' is"),
        (dict(format=np.array("other")), "field 'format' is 'other'"),
        (dict(heights=np.zeros(3, np.float32)), "field 'heights' must hold 2400 values"),
        (dict(shape=np.array([40])), "field 'shape' must be 2 positive integers"),
        (dict(res_m=np.array(0.0)), "field 'res_m' must be one number > 0"),
        (dict(known=np.zeros(5, np.uint8)), "field 'known' must be 300 packed bytes"),
        (dict(times=np.zeros(3, np.float32)), "field 'times' must hold 2400 finite values"),
    ],
)
def test_bad_terrain_files_name_the_field(tmp_path, change, message):
    path = tmp_path / "terrain.npz"
    _write(path, **{**_good_fields(plane_terrain()), **change})
    with pytest.raises(TerrainError, match=message) as e:
        load_terrain(path)
    assert str(path) in str(e.value) and "\n" not in str(e.value)


def test_missing_truncated_and_absent_files(tmp_path):
    path = tmp_path / "terrain.npz"
    fields = _good_fields(plane_terrain())
    del fields["heights"]
    _write(path, **fields)
    with pytest.raises(TerrainError, match="missing field"):
        load_terrain(path)
    save_terrain(path, plane_terrain())
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(TerrainError, match="not a readable npz"):
        load_terrain(path)
    with pytest.raises(TerrainError, match="no such terrain file"):
        load_terrain(tmp_path / "nope.npz")


def test_builder_needs_a_frame():
    with pytest.raises(ValueError, match="no frame"):
        TerrainBuilder().build()


def _frame(x0: float, n: int = 20, z: float = 1.0) -> np.ndarray:
    """Points (N, 3) on a level patch, an n x n grid at 0.5 m from (x0, 0)."""
    i, j = np.mgrid[:n, :n]
    return np.stack([x0 + 0.5 * j.ravel(), 0.5 * i.ravel(), np.full(n * n, z)], axis=1)


def test_dated_frames_date_their_cells_and_the_dates_round_trip(tmp_path):
    b = TerrainBuilder(res_m=0.5)
    for t, x0 in ((1.0, 0.0), (2.0, 2.0), (3.0, 4.0)):  # each frame 2 m on from the last
        b.add_points(_frame(x0), (x0 + 5.0, 5.0), t)
    terrain = b.build()
    # the cell at x = 1 m was seen at 1 s alone, at 3 m at 1 and 2 s, at 5 m by all three
    assert terrain.time_at(1.0, 2.0)[0] == pytest.approx(1.0)
    assert terrain.time_at(3.0, 2.0)[0] == pytest.approx(1.5)
    assert terrain.time_at(5.0, 2.0)[0] == pytest.approx(2.0)
    assert np.all(np.isnan(terrain.time_at(-20.0, 2.0)))  # off the grid
    assert terrain.time_span() == pytest.approx(2.0)  # the last frame's cells alone: 3 s
    path = tmp_path / "terrain.npz"
    save_terrain(path, terrain)
    np.testing.assert_array_equal(load_terrain(path).times, terrain.times)
    b.add_points(_frame(6.0), (11.0, 5.0))  # one undated frame: the terrain is undated
    assert b.build().times is None and b.build().time_span() == 0.0
    save_terrain(path, b.build())
    assert load_terrain(path).times is None


def test_same_pass_keeps_the_returns_on_the_pass_under_the_centre():
    b = TerrainBuilder(res_m=0.5, corridor_m=30.0)
    for k in range(10):  # a pass along x at 0.3 s a frame ...
        b.add_points(_frame(2.0 * k, n=8), (2.0 * k + 2.0, 2.0), 10.0 + 0.3 * k)
    for k in range(10):  # ... and, 30 s later, the other leg beside it
        b.add_points(_frame(2.0 * k, n=8) + (0.0, 4.0, 0.5), (2.0 * k + 2.0, 6.0), 40.0 + 0.3 * k)
    terrain = b.build()
    x, y = np.meshgrid(np.arange(1.0, 18.0, 0.5), np.arange(0.25, 7.5, 0.5))
    x, y = x.ravel(), y.ravel()
    first = terrain.same_pass(x, y, (9.0, 1.5), gap_s=5.0)
    second = terrain.same_pass(x, y, (9.0, 6.0), gap_s=5.0)
    assert np.all(y[first] <= 3.25) and np.all(y[second] >= 4.0)  # ends by a cell's read
    assert first.sum() > 0.4 * len(x) and second.sum() > 0.4 * len(x)
    assert terrain.same_pass(x, y, (9.0, 1.5), gap_s=60.0).all()  # one pass: all kept
    undated = TerrainMap(terrain.x0, terrain.y0, terrain.res_m, terrain.heights)
    assert undated.same_pass(x, y, (9.0, 1.5), gap_s=5.0).all()
