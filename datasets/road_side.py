"""The road's sides in a procedural world: how far the terrain under the road sits below
the road mesh (the sink), and the shoulder profile beside it (bank, ditch or flush,
varying in stretches along the road).

Named worlds fix every value (``WorldConfig`` fields set); a ``seed:N`` world or a road
file's world draws what its config leaves unset (None) per world (``draw_sides``), from
its own generator seeded by (seed, ``SIDES_STREAM``): the centre line drawn before it is
the same whatever the sides draw.

Ranges drawn per world (each uniform):
- sink: 0 (flush, one world in five) or 0.5-8 cm: from a gravel track level with the
  ground to asphalt laid clearly on top of it;
- flush share of the shoulder stretches 0-0.5; the tallest bank 0.3-1.6 m; the deepest
  ditch 0.3-1.2 m (each stretch draws its bank or ditch from 0.2 m up to those).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

SIDES_STREAM = 0x51DE  # the second word of the sides generator's seed
SINK_RANGE_M = (0.005, 0.08)  # [m] a raised road's sink
FLUSH_ROAD_PROB = 0.2  # share of worlds whose road lies flush with the terrain
FLUSH_SHARE_RANGE = (0.0, 0.5)  # share of shoulder stretches that are nearly flush
BANK_MAX_RANGE_M = (0.3, 1.6)  # [m] the tallest bank a world draws
DITCH_MAX_RANGE_M = (0.3, 1.2)  # [m] the deepest ditch a world draws
SHOULDER_MIN_M = 0.2  # [m] the lowest bank / shallowest ditch of a stretch


@dataclass(frozen=True)
class Sides:
    """One world's side parameters (the world's facts report them)."""

    road_sink_m: float  # [m] terrain under the road this far below the road mesh
    flush_fraction: float  # share of shoulder stretches that are nearly flush
    bank_max_m: float  # [m] stretches draw bank heights in [SHOULDER_MIN_M, this]
    ditch_max_m: float  # [m] and ditch depths in [SHOULDER_MIN_M, this]

    def facts(self) -> dict:
        return {
            "road_sink_m": round(self.road_sink_m, 4),
            "flush_fraction": round(self.flush_fraction, 3),
            "bank_max_m": round(self.bank_max_m, 3),
            "ditch_max_m": round(self.ditch_max_m, 3),
        }


def draw_sides(cfg) -> Sides:
    """The sides of the world of ``cfg`` (a ``WorldConfig``): its fields where set, else
    drawn per world. Five draws always, so one field set leaves the others' draws as
    they are."""
    u = np.random.default_rng([cfg.seed, SIDES_STREAM]).random(5)
    lo, hi = SINK_RANGE_M
    sink = 0.0 if u[0] < FLUSH_ROAD_PROB else lo + (hi - lo) * u[1]

    def pick(value, k, rng_lo_hi):
        a, b = rng_lo_hi
        return float(value) if value is not None else float(a + (b - a) * u[k])

    return Sides(
        road_sink_m=float(cfg.road_sink_m) if cfg.road_sink_m is not None else float(sink),
        flush_fraction=pick(cfg.flush_fraction, 2, FLUSH_SHARE_RANGE),
        bank_max_m=pick(cfg.bank_max_m, 3, BANK_MAX_RANGE_M),
        ditch_max_m=pick(cfg.ditch_max_m, 4, DITCH_MAX_RANGE_M),
    )


def smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def stretch_values(rng, n: int, ds: float, draw, lo_m=20.0, hi_m=80.0, blend_m=6.0):
    """Per-sample parameters (n, k) constant over random stretches, blended at the joins."""
    out, i = [], 0
    while i < n:
        m = int(rng.uniform(lo_m, hi_m) / ds)
        out.append(np.tile(np.asarray(draw(), dtype=float), (m, 1)))
        i += m
    vals = np.concatenate(out)[:n]
    return ndimage.uniform_filter1d(vals, size=max(1, int(blend_m / ds)), axis=0, mode="nearest")


@dataclass(frozen=True)
class RoadSide:
    """Along-road terrain parameters, one row per centre-line sample."""

    centerline: np.ndarray  # (n, 3) [m]
    heading: np.ndarray  # (n,) [rad]
    shoulder: np.ndarray  # (n, 4) bank height L, ditch depth L, bank R, ditch R [m]
    half: float  # [m] half the road width
    flat: float  # [m] strip beside the edge kept at road height


def road_side(sides: Sides, road_width_m: float, rng, centerline, heading, ds,
              flat) -> RoadSide:  # fmt: skip
    """The shoulders along the road: per stretch and side a bank, a ditch or nearly
    flush (``sides.flush_fraction``), drawn from the world's main generator ``rng``."""

    def shoulder_draw():
        out = []
        for _side in range(2):
            if rng.random() < sides.flush_fraction:
                out += [0.0, 0.0]  # nearly flush: no bank, no ditch
            elif rng.random() < 0.5:
                out += [rng.uniform(SHOULDER_MIN_M, sides.bank_max_m), 0.0]  # bank [m]
            else:
                out += [0.0, rng.uniform(SHOULDER_MIN_M, sides.ditch_max_m)]  # ditch [m]
        return out

    sh = stretch_values(rng, len(centerline), ds, shoulder_draw)
    return RoadSide(centerline, heading, sh, road_width_m / 2.0, flat)


def near_road_height(rs: RoadSide, px, py, dist, idx):
    """Terrain from the nearest road point alone (road z + shoulder) and the distance
    beyond the flat strip e [m]; all arrays shaped like ``px``."""
    c = rs.centerline[idx]  # (..., 3)
    th = rs.heading[idx]
    dx, dy = px - c[..., 0], py - c[..., 1]
    lateral = np.cos(th) * dy - np.sin(th) * dx  # [m] +left
    along = np.cos(th) * dx + np.sin(th) * dy  # [m] forward
    # Beyond the road's ends left and right meet across the extended centre line: blend
    # their shoulders by the sine of the angle off that line so nothing steps there.
    last = len(rs.centerline) - 1
    beyond_end = np.where(idx == 0, np.maximum(-along, 0.0), 0.0)
    beyond_end = np.where(idx == last, np.maximum(along, 0.0), beyond_end)
    w_left = 0.5 * (1.0 + lateral / np.sqrt(lateral**2 + beyond_end**2 + 1e-6))
    bank = w_left * rs.shoulder[idx, 0] + (1.0 - w_left) * rs.shoulder[idx, 2]
    ditch = w_left * rs.shoulder[idx, 1] + (1.0 - w_left) * rs.shoulder[idx, 3]
    e = dist - rs.half - rs.flat  # [m] distance beyond the flat strip
    shoulder = bank * smoothstep(e / 1.0) - ditch * np.exp(-(((e - 1.0) / 0.7) ** 2)) * (e > 0)
    return c[..., 2] + shoulder, e
