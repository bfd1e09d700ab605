"""Timing helper shared by the benchmarks."""

from __future__ import annotations

import time

import numpy as np


def call_times(fn, items, reps: int, warmup: int = 3) -> np.ndarray:
    """(reps,) wall seconds of ``fn(item)``, cycling through ``items``, after ``warmup``
    untimed calls (caches, lazy set-up)."""
    for i in range(warmup):
        fn(items[i % len(items)])
    times = np.empty(reps)
    for i in range(reps):
        t0 = time.perf_counter()
        fn(items[i % len(items)])
        times[i] = time.perf_counter() - t0
    return times
