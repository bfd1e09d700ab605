"""Road-end geometry: the lip in a height profile and the road's axis before its end."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from uavguide.perception.road.road_end import (
    LipConfig,
    axis_from_view,
    find_end_step,
    fit_road_axis,
)


def lip_profile(x_end, rng, n=40000, ditch_at=None):
    """(along, z): a 4 % grade road whose surface ends ``x_end`` with a 3 cm lip down to
    level ground (the cap), points with 4 cm noise; optionally a 30 cm ditch further on."""
    along = rng.uniform(-7.5, 6.5, n)
    z = 0.04 * np.minimum(along, x_end) - 0.03 * (along >= x_end) + rng.normal(0.0, 0.04, n)
    if ditch_at is not None:
        z -= 0.3 * (along >= ditch_at)
    return along, z


@pytest.mark.parametrize("x_end", [-3.2, 0.4, 1.2])
def test_find_end_step_finds_the_road_lip(x_end):
    found = find_end_step(*lip_profile(x_end, np.random.default_rng(1), ditch_at=x_end + 3.5),
                          LipConfig())  # fmt: skip
    assert found is not None
    x, drop = found
    assert x == pytest.approx(x_end, abs=0.15) and drop == pytest.approx(0.03, abs=0.01)


def test_find_end_step_without_a_lip_finds_nothing():
    cfg = LipConfig()
    rng = np.random.default_rng(2)
    along = rng.uniform(-7.5, 6.5, 40000)
    z = 0.04 * along + 0.002 * along**2 + rng.normal(0.0, 0.04, len(along))  # a bend in grade
    assert find_end_step(along, z, cfg) is None
    assert find_end_step(along[:50], z[:50], cfg) is None  # too few points
    # level ground that starts rising 12 % at x = 0.5 (beyond a cap's rim): between the
    # two fits this concave kink "drops" 2-5 cm, but the fit after it is not level, and
    # a bend without a step fits it as well as a step does
    along = rng.uniform(-7.5, 6.5, 40000)
    z = 0.12 * np.maximum(along - 0.5, 0.0) + rng.normal(0.0, 0.04, len(along))
    assert find_end_step(along, z, cfg) is None
    assert find_end_step(along, z, dataclasses.replace(cfg, cap_slope_max=1.0)) is None
    # a flush road at 4 % uphill meeting the level cap at x = 0.4: a kink, no lip
    z = 0.04 * np.minimum(along, 0.4) + rng.normal(0.0, 0.04, len(along))
    assert find_end_step(along, z, cfg) is None


@pytest.mark.parametrize("sink", [0.02, 0.05, 0.08])
def test_find_end_step_takes_no_step_size(sink):
    """Lips of 2-8 cm at the end of a 4 % grade are found at their place and size."""
    rng = np.random.default_rng(4)
    along = rng.uniform(-7.5, 6.5, 40000)
    z = 0.04 * np.minimum(along, -1.0) - sink * (along >= -1.0) + rng.normal(0.0, 0.04, 40000)
    found = find_end_step(along, z, LipConfig())
    assert found is not None
    assert found[0] == pytest.approx(-1.0, abs=0.15) and found[1] == pytest.approx(sink, abs=0.01)


def test_find_end_step_on_a_steep_descent_onto_the_cap():
    """A 10 % descent whose 3 cm lip is blurred over 0.2 m (as seen on seed 1): a convex
    bend fits it about as well as a step, but a convex bend reads as a rise, not a drop,
    so the lip stands."""
    rng = np.random.default_rng(6)
    along = rng.uniform(-7.5, 6.5, 40000)
    ramp = np.clip((along + 1.1) / 0.2, 0.0, 1.0)  # the lip from x = -1.1 to -0.9
    z = -0.1 * np.minimum(along, -1.0) - 0.03 * ramp + rng.normal(0.0, 0.04, 40000)
    found = find_end_step(along, z, LipConfig())
    assert found is not None and found[0] == pytest.approx(-1.0, abs=0.2)
    assert found[1] == pytest.approx(0.03, abs=0.012)


def test_road_axis_follows_a_bend():
    """Centre points on a 20 m circle before the estimate: the axis is that circle,
    (along, lateral) are arc length and offset, and ``point`` inverts them."""
    r, n = 20.0, 60
    ang = np.linspace(-0.6, 0.0, n)  # CCW, ending at the origin point (0, 0)
    pts = np.column_stack([r * np.sin(ang), r * (1.0 - np.cos(ang))])
    axis = fit_road_axis(pts, np.array([0.0, 0.0]), np.array([1.0, 0.0]))
    assert axis is not None and axis.radius == pytest.approx(r, rel=1e-3)
    a, lat = axis.coords(pts)
    np.testing.assert_allclose(a, r * ang, atol=1e-3)
    np.testing.assert_allclose(lat, 0.0, atol=1e-3)
    p, t = axis.point(3.0)  # 3 m on along the circle
    assert np.hypot(p[0] - 0.0, p[1] - r) == pytest.approx(r, abs=1e-6)
    assert axis.coords(p[None])[0][0] == pytest.approx(3.0, abs=1e-6)
    assert t[1] > 0  # turning left
    straight = fit_road_axis(np.column_stack([np.linspace(-10, -2.5, 20), np.full(20, 1.0)]),
                             np.array([0.0, 0.0]), np.array([1.0, 0.0]))  # fmt: skip
    assert straight.centre is None and straight.origin == pytest.approx([0.0, 1.0])
    assert fit_road_axis(pts[:3], np.array([0.0, 0.0]), np.array([1.0, 0.0])) is None
    # a 6 m hairpin just before the end: no circle in 15-300 m fits, a line fits badly
    th = np.linspace(-math.pi, 0.0, 40)
    hairpin = np.column_stack([6.0 * np.sin(th), 6.0 - 6.0 * np.cos(th)])
    assert fit_road_axis(hairpin, hairpin[-1] + (1.0, 0.0), np.array([1.0, 0.0]),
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
    axis = axis_from_view(ridge, origin, d)
    assert axis is not None and axis.radius == pytest.approx(r, rel=0.05)
    a, lat = axis.coords(np.array([[r * np.sin(-4.0 / r), r * (1 - np.cos(-4.0 / r))]]))
    assert a[0] == pytest.approx(-4.0, abs=0.1) and abs(lat[0]) < 0.1
    assert axis_from_view(ridge, np.array([0.0, -4.0]), d) is None  # off the road
    assert axis_from_view(ridge[:4], origin, d) is None
