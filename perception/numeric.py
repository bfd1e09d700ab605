"""Small numeric helpers for the per-tick hot paths (numpy only)."""

from __future__ import annotations

import numpy as np


def median(values) -> np.floating:
    """``np.median`` of all of ``values`` (flattened), the same number, several times
    faster on the small arrays of a tick: a partition without ``np.median``'s generic
    axis handling (45 against 6.5 us for 1200 floats). NaN anywhere gives NaN, an empty
    array NaN (without ``np.median``'s warning)."""
    a = np.asarray(values).ravel()
    n = a.size
    if n == 0:
        return a.dtype.type(np.nan) if a.dtype.kind == "f" else np.float64(np.nan)
    k = n // 2
    if a.dtype.kind not in "fc":
        return np.median(a)  # integers and bools: np.median's own casting rules
    kth = (k, n - 1) if n % 2 else (k - 1, k, n - 1)  # the last: NaNs sort there
    p = np.partition(a, kth)
    if np.isnan(p[-1]):
        return a.dtype.type(np.nan)
    if n % 2:
        return p[k]
    return (p[k - 1] + p[k]) / 2
