"""The one angle wrap: (-pi, pi], the same bits on the scalar and the array path."""

from __future__ import annotations

import math

import numpy as np
import pytest

from uavguide.angles import wrap_angle


def test_wrap_angle_edges():
    assert wrap_angle(math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)
    assert wrap_angle(3 * math.pi) == pytest.approx(math.pi)
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    np.testing.assert_allclose(
        wrap_angle(np.array([0.0, 2 * math.pi + 0.1, -0.1])), [0.0, 0.1, -0.1], atol=1e-12
    )


def test_wrap_angle_range():
    a = np.array([-3 * math.pi, -math.pi, 0.0, math.pi, 3 * math.pi, 7.0, -7.0])
    w = wrap_angle(a)
    assert np.all(w > -math.pi) and np.all(w <= math.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
    np.testing.assert_allclose(w[:5], [math.pi] * 2 + [0.0] + [math.pi] * 2, atol=1e-12)


def test_scalar_and_array_paths_agree_bit_for_bit():
    a = np.random.default_rng(0).uniform(-50.0, 50.0, 2000)
    scalar = np.array([wrap_angle(float(x)) for x in a])
    assert np.array_equal(scalar, wrap_angle(a))
