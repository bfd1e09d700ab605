"""Angle wrapping, the one implementation every package uses (convention: (-pi, pi])."""

from __future__ import annotations

import math

import numpy as np


def wrap_angle(a):
    """Wrap angles [rad] to (-pi, pi] (a Python number in, float out; array in, array out).

    Python numbers take a math-only path (~0.2 us, for per-tick use); it computes the
    same floored modulo as ``np.mod``, so both paths give the same bits.
    """
    if isinstance(a, (float, int)):
        w = (a + math.pi) % (2.0 * math.pi) - math.pi
        return float(w + 2.0 * math.pi if w <= -math.pi else w)
    w = np.mod(np.asarray(a, dtype=float) + np.pi, 2.0 * np.pi) - np.pi
    w = np.where(w <= -np.pi, w + 2.0 * np.pi, w)
    return float(w) if np.ndim(w) == 0 else w
