"""perception.numeric's medians give np.median's numbers (and dtype)."""

from __future__ import annotations

import numpy as np
import pytest

from uavguide.perception.numeric import median, run_medians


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


def test_run_medians_are_numpys_medians_of_each_run():
    """Run medians (the map fit's bin medians) in one sort per column: the same numbers
    as np.median on each run (odd and even runs, ties, 1-D and 2-D, float32 and float64)."""
    rng = np.random.default_rng(0)
    for dtype in (np.float64, np.float32):
        counts = rng.integers(1, 9, size=400)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        x = rng.normal(size=(int(counts.sum()), 3)).astype(dtype)
        x[5:12] = 1.0  # ties inside runs
        runs = list(zip(starts, counts, strict=True))
        want = np.array([np.median(x[s : s + n], axis=0) for s, n in runs])
        got = run_medians(x, starts, counts)
        assert got.dtype == want.dtype and np.array_equal(got, want)
        want1 = np.array([np.median(x[s : s + n, 1]) for s, n in runs])
        assert np.array_equal(run_medians(x[:, 1], starts, counts), want1)
