"""Road mask helpers: the component below the drone, hole filling, local planes, normals,
the depth noise a frame shows."""

from __future__ import annotations

import math

import numpy as np

from uavguide.datasets.noise import NoiseConfig, depth_noise, stereo_k
from uavguide.perception import camera
from uavguide.perception.road.mask import (
    depth_noise_sigma,
    fill_holes,
    frame_noise_coeff,
    local_plane,
    noise_coeff_for,
    normals_agree,
    road_component,
)


def test_depth_noise_sigma_grows_with_the_square_of_depth():
    assert depth_noise_sigma(20.0, 1.5e-4) == 1.5e-4 * 20.0 * 20.0  # 6 cm at 20 m
    z = np.array([10.0, 20.0], np.float32)
    s = depth_noise_sigma(z, 1.5e-4)
    assert s.dtype == np.float32 and s[1] / s[0] == np.float32(4.0)


def _ground_with_a_box(w=320, h=240):
    """z-depth (H, W) of tilted ground 18 m below the camera with a 1.5 m box standing on
    it (edges: the stereo model drops half their pixels)."""
    K = camera.intrinsics_for(w, h).K
    rays = camera.pixel_rays(K, w, h)
    n = np.array([0.1, -0.05, -1.0])
    n /= np.linalg.norm(n)
    z = 18.0 / -(rays @ n)  # n . p + 18 = 0, p = z * ray
    z[100:140, 150:220] -= 1.5
    return z.astype(np.float32)


def test_frame_noise_coeff_reads_the_stereo_law_of_whole_and_binned_frames():
    clean = _ground_with_a_box()
    for scale in (1, 3, 10):
        cfg = NoiseConfig(subpixel_px=0.01 * scale)
        k = stereo_k(cfg, camera.DEFAULT_HFOV_DEG)
        noisy = depth_noise(clean, cfg, k, np.random.default_rng(scale))
        est = frame_noise_coeff(noisy, noisy > 0)
        assert abs(est / k - 1.0) < 0.1, (scale, est / k)
        # read out binned 2x2: one value a block, its noise that of a 4-pixel mean
        block = depth_noise(clean[1::2, 1::2], cfg, k, np.random.default_rng(scale), 0.5)
        binned = np.repeat(np.repeat(block, 2, axis=0), 2, axis=1)
        est = frame_noise_coeff(binned, binned > 0)
        assert abs(est / (0.5 * k) - 1.0) < 0.1, (scale, est / k)
    assert frame_noise_coeff(clean, clean > 0) < 1e-6  # a plane shows no noise
    assert frame_noise_coeff(clean, np.zeros(clean.shape, bool)) is None  # nothing valid


def test_noise_coeff_for_keeps_the_spec_unless_the_frame_is_clearly_noisier():
    clean = _ground_with_a_box()
    spec = stereo_k(NoiseConfig(), camera.DEFAULT_HFOV_DEG)
    for scale, expect_own in ((0.5, False), (1, False), (2, True), (5, True)):
        cfg = NoiseConfig(subpixel_px=0.01 * scale)
        noisy = depth_noise(clean, cfg, stereo_k(cfg, camera.DEFAULT_HFOV_DEG),
                            np.random.default_rng(0))  # fmt: skip
        k = noise_coeff_for(noisy, noisy > 0, spec, margin=1.25)
        if expect_own:
            assert k == frame_noise_coeff(noisy, noisy > 0) and abs(k / (scale * spec) - 1) < 0.1
        else:
            assert k == spec
        assert noise_coeff_for(noisy, noisy > 0, spec, margin=0.0) == spec


def test_road_component_keeps_the_part_in_the_central_window():
    raw = np.zeros((60, 80), bool)
    raw[:, 35:45] = True  # the road through the centre
    raw[:, 2:8] = True  # a strip at the side, larger than nothing but off the centre
    mask = road_component(raw, center_window=0.3)
    assert mask[:, 35:45].all() and not mask[:, :30].any()
    assert road_component(np.zeros((60, 80), bool), 0.3) is None
    side_only = np.zeros((60, 80), bool)
    side_only[:, 2:8] = True
    assert road_component(side_only, 0.3) is None


def test_road_component_cleans_speckle_with_the_kernel():
    raw = np.zeros((60, 80), bool)
    raw[:, 30:50] = True
    raw[10, 55] = True  # a lone pixel touching nothing
    raw[20, 40] = False  # a pinhole
    kernel = np.ones((3, 3), np.uint8)
    mask = road_component(raw, 0.3, kernel)
    assert mask[20, 40] and not mask[10, 55]
    assert mask[:, 31:49].all()


def test_fill_holes_fills_small_enclosed_holes_only():
    mask = np.ones((40, 40), bool)
    mask[10:12, 10:12] = False  # 4 px hole inside
    mask[20:30, 20:30] = False  # 100 px hole inside
    mask[0:3, 30:33] = False  # a notch at the border: not enclosed
    out = fill_holes(mask, max_area_px=10)
    assert out[10:12, 10:12].all()
    assert not out[20:30, 20:30].any() and not out[0:3, 30:33].any()


def test_local_plane_recovers_a_plane_and_ignores_pixels_outside_the_region():
    h, w = 40, 50
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float32)
    height = (0.02 * uu - 0.01 * vv + 0.5).astype(np.float32)
    region = np.ones((h, w), bool)
    region[:, 40:] = False
    spoiled = height.copy()
    spoiled[:, 40:] += 5.0  # a bank outside the region
    ref, ok = local_plane(region, uu, vv, spoiled, 9)
    inner = ok[:, :36]
    assert inner.all()
    np.testing.assert_allclose(ref[:, :36], height[:, :36], atol=1e-4)
    plane, mean, ok2, spread = local_plane(region, uu, vv, spoiled, 9, with_mean=True)
    np.testing.assert_array_equal(plane, ref)
    assert np.all(spread[ok2] >= 0) and mean.shape == (h, w)


def test_normals_agree_on_a_plane_and_not_on_a_tilted_face():
    w, h = 64, 48
    K = camera.intrinsics_for(w, h).K
    rays = camera.pixel_rays(K, w, h)
    z = np.full((h, w), 18.0)
    tilt = math.radians(30.0)
    n_face = np.array([math.sin(tilt), 0.0, -math.cos(tilt)])
    right = np.arange(w) >= w // 2
    # right half: the plane n_face . p + d = 0 through (0, 0, 18) (rays have z = 1)
    d = 18.0 * math.cos(tilt)
    z_face = -d / (rays @ n_face)
    z = np.where(right[None, :], z_face, z)
    points = (rays * z[..., None]).astype(np.float32)
    inband = np.ones((h, w), bool)
    n = np.array([0.0, 0.0, -1.0], np.float32)
    agree = normals_agree(points, inband, n, window_px=3, step_px=2, max_angle_deg=12.0)
    assert agree.shape == (h, w)
    assert agree[:, : w // 2 - 4].all() and not agree[:, w // 2 + 4 :].any()
