"""Road plane and surface fits: known planes and a graded, curved road surface recovered."""

from __future__ import annotations

import math

import numpy as np

from uavguide.perception import camera
from uavguide.perception.road.plane import (
    RoadSurface,
    fit_plane,
    fit_plane_lsq,
    fit_surface,
    orient_plane,
    ransac_plane,
)

NOISE = 1.5e-4  # [1/m] stereo noise sigma = NOISE * z^2 (the renderer's default law)


def angle_deg(n1, n2) -> float:
    c = abs(float(np.dot(n1, n2))) / (np.linalg.norm(n1) * np.linalg.norm(n2))
    return math.degrees(math.acos(min(1.0, c)))


def noisy_plane_cloud(rng, n_true, d_true, n=6000, outliers=2000):
    xy = rng.uniform(-8, 8, size=(n, 2))
    z = -(d_true + n_true[0] * xy[:, 0] + n_true[1] * xy[:, 1]) / n_true[2]
    pts = np.column_stack([xy, z + rng.normal(0, NOISE * z**2)])  # sigma ~5 cm at 18 m
    return np.vstack([pts, rng.uniform([-8, -8, 12], [8, 8, 25], size=(outliers, 3))])


def test_fit_plane_recovers_noisy_cloud_with_outliers():
    rng = np.random.default_rng(0)
    n_true = np.array([0.05, -0.08, -1.0])
    n_true /= np.linalg.norm(n_true)
    d_true = 17.5
    plane = fit_plane(noisy_plane_cloud(rng, n_true, d_true), distance_threshold_m=0.1)
    assert angle_deg(plane[:3], n_true) < 0.5
    assert abs(abs(plane[3]) - d_true) < 0.05


def test_ransac_plane_is_repeatable_and_finds_the_inliers():
    rng = np.random.default_rng(1)
    n_true = np.array([0.0, 0.1, -1.0]) / math.hypot(0.1, 1.0)
    cloud = noisy_plane_cloud(rng, n_true, 18.0, n=3000, outliers=1000)
    a, inl_a = ransac_plane(cloud, distance_threshold_m=0.1)
    b, inl_b = ransac_plane(cloud, distance_threshold_m=0.1)
    assert np.array_equal(a, b) and np.array_equal(inl_a, inl_b)
    assert angle_deg(a[:3], n_true) < 1.0
    assert np.mean(inl_a < 3000) > 0.97  # inliers are the plane's points, not the outliers


def test_fit_plane_lsq_exact_and_weighted():
    rng = np.random.default_rng(2)
    n_true = np.array([0.2, -0.1, 1.0]) / np.linalg.norm([0.2, -0.1, 1.0])
    xy = rng.uniform(-5, 5, size=(200, 2))
    z = -(3.0 + n_true[0] * xy[:, 0] + n_true[1] * xy[:, 1]) / n_true[2]
    pts = np.column_stack([xy, z])
    plane = fit_plane_lsq(pts)
    assert np.allclose(np.abs(pts @ plane[:3] + plane[3]), 0.0, atol=1e-9)
    assert abs(np.linalg.norm(plane[:3]) - 1.0) < 1e-12
    # A far-off point with weight ~0 does not move the fit.
    off = np.vstack([pts, [0.0, 0.0, 50.0]])
    w = np.r_[np.ones(len(pts)), 1e-12]
    assert angle_deg(fit_plane_lsq(off, w)[:3], n_true) < 1e-3


def test_orient_plane_puts_the_camera_on_the_positive_side():
    p = orient_plane([0.0, 0.0, 2.0, -36.0], up=np.array([0.0, 0.0, -1.0]))  # z = 18
    assert np.allclose(p, [0.0, 0.0, -1.0, 18.0])
    assert np.allclose(orient_plane(p, np.array([0.0, 0.0, -1.0])), p)
    through = orient_plane([0.0, 0.0, 1.0, 0.0], up=np.array([0.0, 0.0, -1.0]))  # d = 0: up
    assert np.allclose(through, [0.0, 0.0, -1.0, 0.0])


def graded_bend(rng, radius=30.0, grade=0.08, n=4000, width=7.0):
    """Camera-frame points of a level-across road on a helix below a nadir camera at 18 m."""
    phi = rng.uniform(-0.4, 0.4, n)
    lat = rng.uniform(-width / 2, width / 2, n)
    r = radius + lat
    x, y = r * np.sin(phi), radius - r * np.cos(phi)
    height = grade * radius * phi  # the road climbs along the arc
    return np.column_stack([x, y, 18.0 - height])  # camera looks down +z


def test_fit_surface_follows_a_graded_bend_a_plane_cannot():
    rng = np.random.default_rng(3)
    pts = graded_bend(rng)
    plane = orient_plane(fit_plane_lsq(pts), np.array([0.0, 0.0, -1.0]))
    flat = RoadSurface.flat(plane)
    surf = fit_surface(pts, plane, [np.ones(len(pts))] * 3)
    assert np.abs(flat.height(pts)).max() > 0.1  # a helicoid is no plane
    assert np.abs(surf.height(pts)).max() < 0.03
    # The rays through the points meet the surface at the points.
    hit, ok = surf.intersect(pts / pts[:, 2:3])
    assert ok.all() and np.abs(hit - pts).max() < 0.05


def test_surface_height_image_matches_height_of_points():
    rng = np.random.default_rng(4)
    pts = graded_bend(rng)
    plane = orient_plane(fit_plane_lsq(pts), np.array([0.0, 0.0, -1.0]))
    surf = fit_surface(pts, plane, [np.ones(len(pts))] * 3)
    w, h = 320, 240
    K = camera.intrinsics_for(w, h).K
    rays = camera.pixel_rays(K, w, h).astype(np.float32)
    z = (-plane[3] / (rays.astype(float) @ plane[:3])).astype(np.float32)  # on the plane
    img = surf.height_image(rays, z, K)
    direct = surf.height(rays.astype(float) * z[..., None].astype(float))
    # The correction is evaluated where each ray meets the plane, on an 8 px grid,
    # and interpolated: close to the direct height, not equal.
    assert img.shape == (h, w)
    assert np.abs(img - direct)[8:-8, 8:-8].max() < 0.005
