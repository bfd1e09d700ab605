"""perception.numeric.median gives np.median's number (and dtype) on the arrays of a tick."""

from __future__ import annotations

import numpy as np
import pytest

from uavguide.perception.numeric import median


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_median_is_numpys(dtype):
    rng = np.random.default_rng(0)
    for n in [*range(1, 30), 1163, 1164]:
        a = (rng.normal(size=n) * 10.0 ** rng.uniform(-3, 3)).astype(dtype)
        got, want = median(a), np.median(a)
        assert got == want and np.asarray(got).dtype == np.asarray(want).dtype
    grid = rng.normal(size=(7, 6)).astype(dtype)  # any shape: all of it, as np.median
    assert median(grid) == np.median(grid)
    with_nan = rng.normal(size=9).astype(dtype)
    with_nan[4] = np.nan
    assert np.isnan(median(with_nan))
    assert np.isnan(median(np.array([], dtype=dtype)))


def test_median_of_integers_is_numpys():
    assert median(np.array([3, 1, 2, 4])) == np.median(np.array([3, 1, 2, 4])) == 2.5
