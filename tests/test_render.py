"""Renderer properties on tiny synthetic worlds with analytic answers."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import pytest

from uavguide.angles import wrap_angle
from uavguide.car import Car
from uavguide.datasets.labels import car_labels
from uavguide.datasets.noise import NoiseConfig
from uavguide.datasets.render import RenderConfig, Renderer, crop_frame
from uavguide.perception import camera
from uavguide.rules import SEM_CAR, SEM_GROUND, SEM_OBJECT, SEM_ROAD

EXACT = NoiseConfig(model="none")
CAR_L, CAR_W, CAR_H = 4.5, 1.8, 1.5  # [m] the test's box car
GEOM = Car(length_m=CAR_L, width_m=CAR_W, height_m=CAR_H, centre_height_m=0.75)


@dataclass(frozen=True)
class Part:  # duck-typed MeshPart
    name: str
    vertices: np.ndarray
    triangles: np.ndarray
    semantic: int
    albedo: np.ndarray


def grid_plane(z0, a=0.0, b=0.0, half=300.0, n=31, semantic=SEM_GROUND, name="terrain"):
    """Plane z = z0 + a x + b y as an n x n vertex grid (CCW from above)."""
    xs = np.linspace(-half, half, n)
    X, Y = np.meshgrid(xs, xs)
    V = np.stack([X.ravel(), Y.ravel(), (z0 + a * X + b * Y).ravel()], 1).astype(np.float32)
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1))
    p = (j * n + i).ravel()
    T = np.concatenate([np.stack([p, p + 1, p + n + 1], 1), np.stack([p, p + n + 1, p + n], 1)])
    albedo = np.tile(np.float32([0.4, 0.5, 0.3]), (len(T), 1))
    return Part(name, V, T.astype(np.int32), semantic, albedo)


def box_car() -> Part:
    """Closed box, body frame (origin at the chassis centre on the ground), outward CCW."""
    hl, hw = CAR_L / 2, CAR_W / 2
    V = np.array(
        [[x, y, z] for x in (-hl, hl) for y in (-hw, hw) for z in (0.2, CAR_H)], dtype=np.float32
    )
    # vertex index = 4 * (x>0) + 2 * (y>0) + (z>0)
    T = np.array(
        [
            [4, 6, 7], [4, 7, 5], [0, 1, 3], [0, 3, 2],  # front (+x), back (-x)
            [2, 3, 7], [2, 7, 6], [0, 4, 5], [0, 5, 1],  # left (+y), right (-y)
            [1, 5, 7], [1, 7, 3], [0, 2, 6], [0, 6, 4],  # top, bottom
        ],
        dtype=np.int32,
    )  # fmt: skip
    return Part("car", V, T, SEM_CAR, np.tile(np.float32([0.85, 0.06, 0.05]), (len(T), 1)))


class PlaneWorld:
    """Flat (or uniformly sloped) ground at z0 with a road strip 1 cm above it along x."""

    def __init__(self, z0=100.0, a=0.0, b=0.0, road=False):
        self.z0, self.a, self.b = z0, a, b
        self.parts = [grid_plane(z0, a, b)]
        if road:
            road_part = grid_plane(z0 + 0.01, a, b, half=300.0, n=2, semantic=SEM_ROAD, name="road")
            v = road_part.vertices.copy()
            v[:, 1] = np.where(v[:, 1] > 0, 3.5, -3.5)
            v[:, 2] = z0 + 0.01 + a * v[:, 0] + b * v[:, 1]
            self.parts.append(replace(road_part, vertices=v))

    def meshes(self):
        return self.parts

    def ground_height(self, x, y):
        return self.z0 + self.a * np.asarray(x, float) + self.b * np.asarray(y, float)


def renderer(world=None, **cfg) -> Renderer:
    cfg.setdefault("noise", EXACT)
    return Renderer(world or PlaneWorld(), RenderConfig(**cfg), car=box_car(), car_geometry=GEOM)


def analytic_plane_depth(pose, K, w, h, z0, a=0.0, b=0.0):
    """z-depth of the plane z = z0 + a x + b y along every pixel ray (camera z = 1)."""
    T = camera.world_from_camera(pose)
    d = camera.pixel_rays(K, w, h) @ T[:3, :3].T  # (H, W, 3) world directions
    o = T[:3, 3]
    return (z0 + a * o[0] + b * o[1] - o[2]) / (d[..., 2] - a * d[..., 0] - b * d[..., 1])


@pytest.mark.parametrize(
    "pose",
    [
        camera.Pose(3.0, -2.0, 118.0, 0.0, 0.0, 0.7),
        camera.Pose(-5.0, 4.0, 115.0, 0.12, -0.08, -2.0),  # rolled and pitched
    ],
)
def test_plane_depth_is_analytic(pose):
    r = renderer(width=160, height=120)
    f = r.render(pose, outputs=("depth",))
    expect = analytic_plane_depth(pose, f.K, 160, 120, 100.0)
    assert f.depth.dtype == np.float32 and f.depth.shape == (120, 160)
    assert np.max(np.abs(f.depth - expect)) < 1e-3


def test_sloped_plane_depth_and_backprojection():
    world = PlaneWorld(z0=50.0, a=0.15, b=-0.1)
    pose = camera.Pose(10.0, 20.0, 70.0, 0.05, 0.1, 1.0)
    r = renderer(world, width=200, height=150)
    f = r.render(pose, outputs=("depth",))
    expect = analytic_plane_depth(pose, f.K, 200, 150, 50.0, 0.15, -0.1)
    assert np.max(np.abs(f.depth - expect)) < 1e-3
    # back-projection recovers world points on the plane
    pts = camera.transform_points(f.T_world_cam, camera.backproject(f.depth, f.K))
    resid = pts[..., 2] - world.ground_height(pts[..., 0], pts[..., 1])
    assert np.max(np.abs(resid)) < 0.01


def test_max_range_gives_zero():
    r = renderer(width=80, height=60, max_range_m=15.0)
    near = r.render(camera.Pose(0, 0, 114.0), outputs=("depth",)).depth
    far = r.render(camera.Pose(0, 0, 120.0), outputs=("depth",)).depth
    assert np.all(near > 0) and np.all(far == 0)
    # a tilted view crosses the limit within one frame
    r2 = renderer(width=80, height=60, max_range_m=15.5)
    tilted = r2.render(camera.Pose(0, 0, 114.9, 0.3, 0.0, 0.0), outputs=("depth",)).depth
    assert (tilted == 0).any() and (tilted > 0).any()


def test_lower_resolution_keeps_the_field_of_view():
    pose = camera.Pose(1.0, 2.0, 117.0, 0.0, 0.0, 0.4)
    r_big = renderer(width=640, height=480)
    r_small = renderer(width=320, height=240)
    assert r_small.intrinsics.hfov_rad == pytest.approx(math.radians(60.0))
    p = np.array([4.0, 1.0, 100.0])
    uv_big, _ = camera.project(p, r_big.K, camera.camera_from_world(pose))
    uv_small, _ = camera.project(p, r_small.K, camera.camera_from_world(pose))
    assert np.allclose(uv_small, uv_big / 2.0, atol=0.5)
    # and the rendered images agree: the car lands on half the pixel coordinates
    for rr in (r_big, r_small):
        rr.set_car(4.0, 1.0, 0.3)
    lb = car_labels(r_big.render(pose), GEOM)
    ls = car_labels(r_small.render(pose), GEOM)
    assert np.allclose(np.array(ls["center"]), np.array(lb["center"]) / 2.0, atol=0.5)
    assert np.allclose(np.array(ls["bbox"]), np.array(lb["bbox"]) / 2.0, atol=1.0)


def test_car_mask_bbox_keypoints_heading():
    r = renderer(world=PlaneWorld(road=True))
    state = r.set_car(2.0, -1.0, 0.9)
    assert state.z == pytest.approx(100.0) and state.roll == 0.0 and state.pitch == 0.0
    pose = camera.Pose(0.0, 0.0, 117.0, 0.0, 0.0, 0.3)
    f = r.render(pose)
    lab = car_labels(f, GEOM)
    ys, xs = np.nonzero(f.mask == SEM_CAR)
    x0, y0 = xs.min(), ys.min()
    assert np.allclose(lab["bbox"], [x0, y0, xs.max() + 1 - x0, ys.max() + 1 - y0], atol=1.0)
    assert lab["area"] == len(xs)
    # the mask holds road, ground and car
    assert {SEM_GROUND, SEM_ROAD, SEM_CAR} <= set(np.unique(f.mask).tolist())
    # keypoints: just inside the front and rear bumpers is car
    uf, vf, visf, ur, vr, visr = lab["keypoints"]
    assert visf == 2 and visr == 2
    cu, cv = lab["center"]
    for u, v in ((uf, vf), (ur, vr)):
        ui = int(cu + 0.9 * (u - cu))
        vi = int(cv + 0.9 * (v - cv))
        assert f.mask[vi, ui] == SEM_CAR
    expect = camera.image_heading(0.9, camera.camera_from_world(pose))
    assert abs(wrap_angle(lab["heading"] - expect)) < math.radians(1.0)
    assert lab["obb"][4] == lab["heading"]
    # obb: length along the car; a 4.5 x 1.8 m rectangle 16.25 m below: f * size / depth
    fx = f.K[0, 0]
    assert lab["obb"][2] == pytest.approx(fx * CAR_L / 16.25, rel=1e-3)
    assert lab["obb"][3] == pytest.approx(fx * CAR_W / 16.25, rel=1e-3)
    assert lab["visible_fraction"] == pytest.approx(1.0, abs=0.02)
    # the car is nearer than the road: its top at 117 - 101.5 = 15.5 m
    assert np.median(f.depth[f.mask == SEM_CAR]) == pytest.approx(15.5, abs=0.01)


def test_car_on_slope_gets_roll_and_pitch():
    a = 0.1  # ground rises to +x
    r = renderer(world=PlaneWorld(z0=0.0, a=a))
    s = r.set_car(5.0, 0.0, 0.0)  # facing uphill
    assert s.pitch == pytest.approx(-math.atan(a), abs=1e-6) and s.roll == pytest.approx(0.0)
    assert s.z == pytest.approx(a * 5.0, abs=1e-6)
    s = r.set_car(5.0, 0.0, math.pi / 2)  # facing north: uphill to its right
    assert s.roll == pytest.approx(-math.atan(a), abs=1e-6)
    assert s.pitch == pytest.approx(0.0, abs=1e-6)
    # the heading from keypoints still matches for the rolled car
    pose = camera.Pose(5.0, 0.0, 18.0)
    lab = car_labels(r.render(pose), GEOM)
    expect = camera.image_heading(math.pi / 2, camera.camera_from_world(pose))
    assert abs(wrap_angle(lab["heading"] - expect)) < math.radians(1.0)


def test_car_removed_and_out_of_view():
    r = renderer(width=160, height=120)
    pose = camera.Pose(0.0, 0.0, 117.0)
    r.set_car(0.0, 0.0, 0.0)
    assert car_labels(r.render(pose), GEOM) is not None
    assert r.set_car(None) is None
    f = r.render(pose)
    assert f.car is None and not (f.mask == SEM_CAR).any() and car_labels(f, GEOM) is None
    r.set_car(200.0, 0.0, 0.0)
    assert car_labels(r.render(pose), GEOM) is None
    # half out of the image, across the right border (drone yaw 0: world -y is image right):
    # the rear keypoint is outside (visibility 1), the front inside, about half visible
    y_edge = -(160 - r.K[0, 2]) / r.K[0, 0] * 16.25  # image border at the centre height
    r.set_car(0.0, y_edge, math.pi / 2)
    lab = car_labels(r.render(pose), GEOM)
    assert lab is not None and 0.35 < lab["visible_fraction"] < 0.65
    assert lab["keypoints"][2] == 2 and lab["keypoints"][5] == 1


def test_winter_is_white_except_the_car():
    r = renderer(look="winter", world=PlaneWorld(road=True), width=160, height=120)
    r.set_car(0.0, 0.0, 0.5)
    f = r.render(camera.Pose(0.0, 0.0, 116.0), rng=0)
    car = f.mask == SEM_CAR
    assert car.sum() > 100
    snow = f.rgb[~car].astype(float) / 255.0
    assert snow.min() > 0.88 and snow.max() <= 1.0
    assert np.abs(snow - snow.mean(axis=1, keepdims=True)).max() < 0.05  # grey, not coloured
    car_rgb = f.rgb[car].astype(float).mean(axis=0)
    assert car_rgb[0] > 2 * car_rgb[1]  # still red


def test_summer_texture_sticks_to_the_world():
    r = renderer(width=160, height=120, rgb_noise_sigma=0.0)
    a = r.render(camera.Pose(0.0, 0.0, 117.0), outputs=("rgb",)).rgb.astype(int)
    assert a.std() > 3.0  # textured
    # moving the drone by a whole number of pixels shifts the image by as many pixels
    px = 17.0 / r.K[0, 0]  # [m] footprint of a pixel at 17 m
    b = r.render(camera.Pose(10 * px, 0.0, 117.0), outputs=("rgb",)).rgb.astype(int)
    # drone yaw 0: +x (forward) is image up, so the scene moves down by 10 rows
    diff = np.abs(b[10:, :] - a[:-10, :]).mean()
    assert diff < 0.25 * np.abs(b - a).mean()


def test_stereo_noise_follows_the_law_and_is_seeded():
    noise = NoiseConfig(model="stereo", quantize_mm=0.0, edge_dropout=0.0)
    r = renderer(noise=noise, width=320, height=240)
    pose = camera.Pose(0.0, 0.0, 120.0)  # 20 m above the plane
    clean = renderer(width=320, height=240).render(pose, outputs=("depth",)).depth
    d1 = r.render(pose, rng=np.random.default_rng(5), outputs=("depth",)).depth
    d2 = r.render(pose, rng=np.random.default_rng(5), outputs=("depth",)).depth
    d3 = r.render(pose, rng=np.random.default_rng(6), outputs=("depth",)).depth
    assert np.array_equal(d1, d2) and not np.array_equal(d1, d3)
    rel = (d1 - clean) / clean**2  # sigma_z / z^2 is constant under the law
    f640 = camera.intrinsics_for(640, 480, 60.0).fx  # the physical sensor's focal length
    expect = noise.subpixel_px / (f640 * noise.baseline_m)
    assert rel.std() == pytest.approx(expect, rel=0.2)
    assert abs(rel.mean()) < 0.05 * expect
    # about 0.06 m at 20 m with the defaults
    assert 0.04 < expect * 400 < 0.08


def test_binned_frames_are_a_binned_readout_of_the_full_frame():
    """binning=2: one ray per 2 x 2 block, through its centre; the full size and K; each
    block's value over its four pixels; the depth noise of a 4-pixel mean (sigma / 2)."""
    world = PlaneWorld(z0=50.0, a=0.15, b=-0.1, road=True)
    pose = camera.Pose(10.0, 2.0, 70.0, 0.05, 0.1, 1.0)
    r = renderer(world, width=200, height=150)
    full = r.render(pose, outputs=("depth", "mask"))
    binned = r.render(pose, outputs=("depth", "mask"), binning=2)
    assert binned.depth.shape == full.depth.shape and binned.depth.dtype == np.float32
    np.testing.assert_array_equal(binned.K, full.K)
    np.testing.assert_array_equal(binned.T_world_cam, full.T_world_cam)
    blocks = binned.depth.reshape(75, 2, 100, 2)
    assert (blocks == blocks[:, :1, :, :1]).all()  # one value per block
    # the block's ray is its centre's: on a plane, the mean of its 4 depths (to float32
    # rounding), but for blocks on the road's 1 cm edge
    diff = np.abs(blocks[:, 0, :, 0] - full.depth.reshape(75, 2, 100, 2).mean(axis=(1, 3)))
    assert np.percentile(diff, 95) < 1e-4 and diff.max() < 0.011
    road = full.mask == SEM_ROAD
    assert 0.05 < road.mean() < 0.9 and ((binned.mask == SEM_ROAD) ^ road).mean() < 0.02
    # colour: the block centre's, repeated over the block, close to the full frame's
    both = r.render(pose, rng=1, outputs=("depth", "rgb"))
    rgb_bin = r.render(pose, rng=1, outputs=("depth", "rgb"), binning=2).rgb
    assert rgb_bin.shape == both.rgb.shape and rgb_bin.dtype == np.uint8
    rb = rgb_bin.reshape(75, 2, 100, 2, 3)
    assert (rb == rb[:, :1, :, :1]).all()
    mean_full = both.rgb.reshape(75, 2, 100, 2, 3).mean(axis=(1, 3))
    assert np.median(np.abs(rb[:, 0, :, 0].astype(float) - mean_full)) < 6.0
    # noise: sigma / 2 per block, seeded
    noise = NoiseConfig(model="stereo", quantize_mm=0.0, edge_dropout=0.0)
    rn = renderer(noise=noise, width=320, height=240)
    flat = camera.Pose(0.0, 0.0, 120.0)
    clean = renderer(width=320, height=240).render(flat, outputs=("depth",)).depth
    d_full = rn.render(flat, rng=5, outputs=("depth",)).depth
    d_bin = rn.render(flat, rng=5, outputs=("depth",), binning=2).depth
    assert np.array_equal(d_bin, rn.render(flat, rng=5, outputs=("depth",), binning=2).depth)
    std_full = ((d_full - clean) / clean**2).std()
    std_bin = ((d_bin - clean) / clean**2)[::2, ::2].std()
    assert std_bin == pytest.approx(std_full / 2, rel=0.1)


@pytest.mark.parametrize(
    "binning, kwargs, match",
    [
        (3, {}, "divides"),  # 160 is not a multiple of 3
        (0, {}, "positive integer"),
        (2, {"window": (0, 0, 80, 60)}, "whole frames"),
    ],
)
def test_binning_refuses_what_it_cannot_read_out(binning, kwargs, match):
    r = renderer(width=160, height=120)
    with pytest.raises(ValueError, match=match):
        r.render(camera.Pose(0.0, 0.0, 117.0), binning=binning, **kwargs)
    r.set_car(0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="no car"):
        r.render(camera.Pose(0.0, 0.0, 117.0), outputs=("depth",), binning=2)


def test_edge_dropout_and_quantisation():
    r = renderer(noise=NoiseConfig(model="stereo", edge_dropout=1.0), width=320, height=240)
    r.set_car(0.0, 0.0, 0.0)
    f = r.render(camera.Pose(0.0, 0.0, 117.0), rng=1)
    car = f.mask == SEM_CAR
    edge = car ^ np.roll(car, 1, axis=1)
    assert (f.depth[edge] == 0).all()
    valid = f.depth[f.depth > 0].astype(np.float64)
    assert np.abs(valid * 1000 - np.round(valid * 1000)).max() < 5e-3  # whole mm (float32)
    assert (f.depth > 0).mean() > 0.95


def test_determinism_of_full_frames():
    r = renderer(noise=NoiseConfig(), width=160, height=120)
    r.set_car(0.0, 0.0, 1.0)
    pose = camera.Pose(0.5, 0.5, 116.0, 0.02, 0.0, 0.1)
    f1, f2 = r.render(pose, rng=3), r.render(pose, rng=3)
    for k in ("depth", "rgb", "mask"):
        assert np.array_equal(getattr(f1, k), getattr(f2, k))
    assert not np.array_equal(r.render(pose, rng=4).rgb, f1.rgb)


@pytest.mark.parametrize("binning", [1, 2])
def test_rgb_noise_moves_the_stream_as_a_colour_frame_does(binning):
    """A frame rendered with "rgb_noise" has no colour, and the next frame's depth noise is
    the same as after an "rgb" frame: which frames render colour changes no depth."""
    r = renderer(PlaneWorld(z0=50.0, a=0.1, road=True), noise=NoiseConfig(), width=160,
                 height=120)  # fmt: skip
    pose = camera.Pose(1.0, 2.0, 70.0, 0.0, 0.0, 0.3)
    runs = {}
    for first in (("depth", "rgb"), ("depth", "rgb_noise"), ("depth",)):
        rng = np.random.default_rng(7)
        a = r.render(pose, rng=rng, outputs=first, binning=binning)
        b = r.render(pose, rng=rng, outputs=("depth",), binning=binning)
        assert (a.rgb is not None) == ("rgb" in first)
        runs[first[-1]] = (a.depth, b.depth)
    assert np.array_equal(runs["rgb"][0], runs["rgb_noise"][0])
    assert np.array_equal(runs["rgb"][1], runs["rgb_noise"][1])
    assert not np.array_equal(runs["rgb"][1], runs["depth"][1])  # the colour noise counts


def test_window_renders_the_same_pixels_with_the_window_k():
    r = renderer(world=PlaneWorld(road=True), width=160, height=120)
    r.set_car(1.0, 0.5, 0.6)
    pose = camera.Pose(0.0, 0.0, 117.0, 0.0, 0.0, 0.3)
    full = r.render(pose)
    win = (40, 24, 64, 48)
    w = r.render(pose, window=win)
    u0, v0, ww, hh = win
    assert w.window == win and w.depth.shape == (hh, ww) and w.rgb.shape == (hh, ww, 3)
    sub = (slice(v0, v0 + hh), slice(u0, u0 + ww))
    np.testing.assert_allclose(w.depth, full.depth[sub], atol=1e-4)
    assert np.array_equal(w.mask, full.mask[sub]) and (w.mask == SEM_CAR).any()
    assert w.K[0, 2] == full.K[0, 2] - u0 and w.K[1, 2] == full.K[1, 2] - v0
    # the window's K back-projects its pixels to the same world points as the full frame's
    p_w = camera.pixel_to_world(10.5, 20.5, w.depth[20, 10], w.K, w.T_world_cam)
    p_f = camera.pixel_to_world(u0 + 10.5, v0 + 20.5, full.depth[v0 + 20, u0 + 10], full.K,
                                full.T_world_cam)  # fmt: skip
    np.testing.assert_allclose(p_w, p_f, atol=1e-3)
    c = crop_frame(full, win)
    assert c.window == win and np.array_equal(c.depth, full.depth[sub])
    np.testing.assert_array_equal(c.K, w.K)
    with pytest.raises(ValueError, match="inside the 160x120 image"):
        r.render(pose, window=(120, 0, 64, 48))
    with pytest.raises(ValueError, match=r"window must be \(u0, v0, w, h\)"):
        r.render(pose, window=(1, 2))
    with pytest.raises(ValueError, match="needs a full frame"):
        crop_frame(c, (0, 0, 8, 8))


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"width": 0}, "width"),
        ({"height": 2.5}, "height"),
        ({"hfov_deg": 180.0}, "hfov_deg"),
        ({"max_range_m": -1.0}, "max_range_m"),
        ({"look": "autumn"}, "look"),
        ({"sun_direction": (0.0, 0.0, -1.0)}, "sun_direction"),
        ({"ambient": 1.5}, "ambient"),
        ({"texture_amplitude": 1.0}, "texture_amplitude"),
        ({"rgb_noise_sigma": -1.0}, "rgb_noise_sigma"),
        ({"snow_range": (0.97, 0.92)}, "snow_range"),
    ],
)
def test_bad_config_names_the_field(kwargs, name):
    with pytest.raises(ValueError, match=name):
        RenderConfig(**kwargs)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"model": "lidar"}, "noise.model"),
        ({"baseline_m": 0.0}, "noise.baseline_m"),
        ({"edge_dropout": 2.0}, "noise.edge_dropout"),
        ({"quantize_mm": -1.0}, "noise.quantize_mm"),
    ],
)
def test_bad_noise_config_names_the_field(kwargs, name):
    with pytest.raises(ValueError, match=name):
        NoiseConfig(**kwargs)


def test_bad_outputs_and_missing_mask():
    r = renderer(width=40, height=30)
    with pytest.raises(ValueError, match="outputs"):
        r.render(camera.Pose(0, 0, 110.0), outputs=("depth", "normals"))
    r.set_car(0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="mask"):
        car_labels(r.render(camera.Pose(0, 0, 110.0), outputs=("depth",)), GEOM)


def test_world1_with_the_prius():
    """Integration: a real world and car mesh give a labelled car on the road."""
    from uavguide.car import PAINTS
    from uavguide.datasets.world import load_world

    world = load_world("world1")
    r = Renderer(world, RenderConfig(width=320, height=240))
    x, y, z, yaw = (float(np.ravel(v)[0]) for v in world.road_point(np.array([150.0])))
    state = r.set_car(x, y, yaw)
    assert abs(state.z - float(world.ground_height(np.array([x]), np.array([y]))[0])) < 0.05
    pose = camera.Pose(x + 1.0, y - 1.0, z + 17.0, yaw=yaw + 0.3)
    f = r.render(pose, rng=0)
    lab = car_labels(f)
    assert lab is not None and lab["visible_fraction"] > 0.95
    expect = camera.image_heading(yaw, camera.camera_from_world(pose))
    assert abs(wrap_angle(lab["heading"] - expect)) < math.radians(3.0)
    assert set(np.unique(f.mask).tolist()) <= {SEM_GROUND, SEM_ROAD, SEM_CAR, SEM_OBJECT}
    # the car stands on the road: the pixels around its box are road
    bx, by, bw, bh = (int(v) for v in lab["bbox"])
    ring = f.mask[max(by - 3, 0) : by + bh + 3, max(bx - 3, 0) : bx + bw + 3]
    assert (ring == SEM_ROAD).mean() > 0.3
    # car depth: its roof 1.5 m above the ground, seen from 17 m above the road
    car_depth = f.depth[(f.mask == SEM_CAR) & (f.depth > 0)]
    assert 15.0 < np.percentile(car_depth, 5) < 16.0
    # what the refinement's ``ground_contrast`` finds round the car, in both looks and for
    # a red and a white car: most of the car (not all its windows and tyres), little else
    from uavguide.perception.detection.refine import ground_contrast
    from uavguide.perception.preprocess import height_above_ground

    winter = Renderer(world, RenderConfig(width=320, height=240, look="winter"))
    winter.set_car(x, y, yaw)
    crop = np.s_[max(by - 8, 0) : by + bh + 8, max(bx - 8, 0) : bx + bw + 8]
    for paint in ("red", "white"):
        for look, rr in (("summer", r), ("winter", winter)):
            rr.set_car_paint(PAINTS[paint])
            g = rr.render(pose, rng=0)
            local = height_above_ground(g.depth)[crop]
            found, car = ground_contrast(g.rgb[crop], local, (True,) * 4), g.mask[crop] == SEM_CAR
            assert found[car].mean() > 0.6, (paint, look)
            assert found[~car].mean() < 0.02, (paint, look)


def test_config_round_trips_through_uavguide_config():
    from uavguide.config import ConfigError, apply_overrides, from_dict, to_dict

    cfg = from_dict(RenderConfig, {"look": "winter", "noise": {"model": "none"}})
    assert cfg.look == "winter" and cfg.noise == NoiseConfig(model="none")
    cfg = apply_overrides(cfg, ["noise.baseline_m=0.2", "width=320", "sun_direction=[0, 0, 1]"])
    assert cfg.noise.baseline_m == 0.2 and cfg.width == 320 and cfg.sun_direction == (0, 0, 1)
    assert from_dict(RenderConfig, to_dict(cfg)) == cfg
    with pytest.raises(ConfigError, match="noise.model"):
        apply_overrides(cfg, ["noise.model=sonar"])


def test_render_process_gives_the_renderers_frames():
    """A RenderProcess renders the same frames (noise included) as a Renderer with the
    same config and its own seeded generator, in submission order."""
    from uavguide.datasets.render_process import RenderProcess
    from uavguide.datasets.world import World, WorldConfig

    world = World(WorldConfig(seed=3, length_min_m=80.0, length_max_m=80.0, n_trees=5,
                              n_rocks=5), name="test-proc")  # fmt: skip
    cfg = RenderConfig(width=96, height=72, seed=5)
    local = Renderer(world, cfg)
    rng = np.random.default_rng(cfg.seed)
    poses = []
    for s in (10.0, 30.0, 50.0):
        x, y, z, yaw = (float(v) for v in world.road_point(s))
        poses.append(camera.Pose(x, y, z + 17.0, 0.0, 0.0, yaw))
    with RenderProcess(world, cfg) as proc:
        for i, pose in enumerate(poses):
            outputs = ("depth", "mask") if i == 1 else ("depth",)
            binning = 2 if i == 2 else 1
            proc.submit(pose, outputs, binning=binning)
            want = local.render(pose, rng=rng, outputs=outputs, binning=binning)
            got = proc.result()
            assert np.array_equal(got.depth, want.depth)
            assert (got.mask is None) == (i != 1)
            if got.mask is not None:
                assert np.array_equal(got.mask, want.mask)
            np.testing.assert_array_equal(got.K, want.K)
        with pytest.raises(RuntimeError, match="no frame was submitted"):
            proc.result()
        proc.submit(poses[0])
        with pytest.raises(RuntimeError, match="not collected"):
            proc.submit(poses[0])
        proc.result()
        # the scene cast there, finished here with the car: the renderer's frame
        car = local.set_car(*world.road_point(30.0)[:2], 0.4)
        assert car is not None
        for window in (None, (20, 10, 48, 40)):
            proc.submit_cast(poses[1], window)
            with pytest.raises(RuntimeError, match="no frame was submitted"):
                proc.result()
            cast = proc.result_cast()
            got = local.finish(cast, rng=7, outputs=("depth", "mask"))
            want = local.render(poses[1], rng=7, outputs=("depth", "mask"), window=window)
            assert got.car_pixels_unoccluded == want.car_pixels_unoccluded > 0
            assert np.array_equal(got.depth, want.depth) and np.array_equal(got.mask, want.mask)
            assert got.window == want.window
            np.testing.assert_array_equal(got.K, want.K)
    # configured for another look (its own seeded noise), with the car and a window:
    # the frames of a Renderer of that config, the same car and its own generator
    winter = RenderConfig(width=96, height=72, seed=9, look="winter")
    other = Renderer(world, winter)
    rng_w = np.random.default_rng(winter.seed)
    with RenderProcess(world, cfg) as proc:
        proc.configure(winter)
        for i, window in enumerate((None, (20, 10, 48, 40))):
            x, y = (float(v) for v in world.road_point(30.0 + i)[:2])
            proc.submit(poses[1], ("depth", "rgb"), window=window, car=(x, y, 0.4))
            other.set_car(x, y, 0.4)
            want = other.render(poses[1], rng=rng_w, outputs=("depth", "rgb"), window=window)
            got = proc.result()
            assert got.car_pixels_unoccluded == want.car_pixels_unoccluded > 0
            assert np.array_equal(got.depth, want.depth) and np.array_equal(got.rgb, want.rgb)
            assert got.window == want.window and got.car == want.car and got.look == "winter"
            np.testing.assert_array_equal(got.K, want.K)
        with pytest.raises(ValueError, match="width"):
            proc.configure(RenderConfig(width=64, height=72))
    # a renderer the child cannot build: the parent gets the child's error (the child
    # starts in the background: at the first frame or wait_ready)
    with (
        RenderProcess(_NoMeshes(), cfg) as proc,
        pytest.raises(RuntimeError, match="render process: ValueError"),
    ):
        proc.submit(poses[0])


class _NoMeshes:
    def meshes(self):
        return []


def test_set_car_paint_paints_the_body_in_both_looks():
    """The car wears the paint it is given, summer and winter (snow covers the world, not
    the car); glass and tyres keep theirs; a Car's own paint is the renderer's default."""
    from dataclasses import replace as dc_replace

    from uavguide.car import PAINTS, PRIUS
    from uavguide.datasets.world import load_world

    world = load_world("world1")
    x, y, z, yaw = (float(np.ravel(v)[0]) for v in world.road_point(np.array([150.0])))
    pose = camera.Pose(x, y, z + 15.0, yaw=yaw)
    for look in ("summer", "winter"):
        r = Renderer(world, RenderConfig(width=320, height=240, look=look, rgb_noise_sigma=0.0))
        r.set_car(x, y, yaw)
        red = r.render(pose, rng=0)
        r.set_car_paint(PAINTS["blue"])
        blue = r.render(pose, rng=0)
        car = red.mask == SEM_CAR
        assert car.sum() > 500
        assert np.array_equal(red.rgb[~car], blue.rgb[~car]), look  # the world is unchanged
        changed = np.any(red.rgb != blue.rgb, axis=-1)[car].mean()
        assert 0.6 < changed < 1.0, look  # the body, not the windows and tyres
        body = np.any(red.rgb != blue.rgb, axis=-1) & car
        assert blue.rgb[body][:, 2].mean() > blue.rgb[body][:, 0].mean() + 40, look
        assert red.rgb[body][:, 0].mean() > red.rgb[body][:, 2].mean() + 40, look
        white_car = dc_replace(PRIUS, paint=PAINTS["white"])
        w = Renderer(world, RenderConfig(width=320, height=240, look=look, rgb_noise_sigma=0.0),
                     car_geometry=white_car)  # fmt: skip
        w.set_car(x, y, yaw)
        pixels = w.render(pose, rng=0).rgb[body].astype(int)
        assert np.abs(pixels[:, 0] - pixels[:, 2]).max() < 6 and pixels.mean() > 120, look
        # RenderConfig.car_paint (what a render process gets) paints as set_car_paint does
        rc = RenderConfig(width=320, height=240, look=look, rgb_noise_sigma=0.0,
                          car_paint=PAINTS["blue"])  # fmt: skip
        c = Renderer(world, rc)
        c.set_car(x, y, yaw)
        np.testing.assert_array_equal(c.render(pose, rng=0).rgb, blue.rgb)
    with pytest.raises(ValueError, match="car_paint"):
        RenderConfig(car_paint=(1.2, 0.0, 0.0))


def test_a_binned_frames_registration_view_is_its_blocks_with_the_window_blanked():
    """``registration_view`` of a 2 x 2 binned frame: one value a block at the blocks'
    K (a ray through a block's centre is the full frame's through that block), the
    blocks the detection window touches blanked."""
    from uavguide.pipeline.following.camera import registration_view

    world = PlaneWorld(z0=50.0, a=0.15, b=-0.1, road=True)
    pose = camera.Pose(10.0, 2.0, 70.0, 0.05, 0.1, 1.0)
    r = renderer(world, width=64, height=48)
    r.set_car(None)
    f = r.render(pose, outputs=("depth",), binning=2)
    view = registration_view(f, (9, 4, 6, 7), binning=2)  # columns 9-14, rows 4-10
    expected = f.depth[::2, ::2].copy()
    expected[2:6, 4:8] = 0.0  # the blocks of rows 4-11, columns 8-15
    np.testing.assert_array_equal(view.depth, expected)
    assert (view.depth > 0).sum() == 24 * 32 - 16
    # block (row 6, column 5) holds the full frame's pixels (12-13, 10-11): the ray
    # through the full frame's point (11.0, 13.0), their common corner, is its centre's
    p = camera.pixel_to_world(np.array([11.0]), np.array([13.0]), np.array([20.0]), f.K,
                              f.T_world_cam)  # fmt: skip
    uv, _ = camera.project(p, view.K, camera.invert_transform(f.T_world_cam))
    np.testing.assert_allclose(np.asarray(uv).reshape(2), [5.5, 6.5], atol=1e-9)
    # unbinned: the frame itself, the window's pixels blanked
    whole = registration_view(r.render(pose, outputs=("depth",)), (9, 4, 6, 7))
    assert whole.depth.shape == (48, 64) and np.all(whole.depth[4:11, 9:15] == 0)
    assert (whole.depth > 0).sum() == 48 * 64 - 42
