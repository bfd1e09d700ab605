"""The road's centre line of a procedural world: plan view and elevation (``WorldConfig``).

1. **Plan view.** The road's curvature over arc length kappa(s) [1/m] is a sequence of
   segments: straights, sweeping bends (radius 8-90 m, 20-95 deg) and hairpins (150-180
   deg at ``hairpin_radius_min_m``..``hairpin_radius_max_m``, alternating in direction like
   switchbacks). The piecewise-constant kappa is smoothed twice with a box filter
   (``transition_m``): curvature then ramps like a clothoid and never exceeds the largest
   plateau, so the minimum radius holds. Heading = integral of kappa, xy = integral of the
   heading. After each segment the new part is checked against the road so far (parts more
   than ``contact_window_m`` apart along the road must be ``road_width_m +
   clearance_margin_m`` apart); a segment that fails is redrawn, and after repeated
   failures the generator backs up a segment.
2. **Elevation.** Grade g(s) = mean descent + smoothed noise, flattened on tight curves,
   clipped to 0.95 ``max_grade``; z = integral of g. The mean is tuned so the total descent
   matches the drawn ``descent_m``.

``draw_road`` draws both from the world's generator (the terrain then continues from
it); ``road_centerline`` gives the road of a config alone.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from uavguide.angles import wrap_angle

if TYPE_CHECKING:
    from uavguide.datasets.world import WorldConfig


# ----------------------------------------------------------------------------- plan view


def _box_smooth(x: np.ndarray, width: int) -> np.ndarray:
    """Moving average of ``width`` samples (edge values held); keeps the integral."""
    if width <= 1:
        return x
    return ndimage.uniform_filter1d(x, size=width, mode="nearest")


def _integrate_plan(kappa: np.ndarray, ds: float, width: int, yaw0: float):
    """Smoothed curvature (N,) -> (xy (N, 2), heading (N,), smoothed kappa (N,))."""
    k = _box_smooth(_box_smooth(kappa, width), width)
    # Heading at the samples: trapezoid integral of kappa; xy with the mid-step heading.
    heading = yaw0 + np.concatenate([[0.0], np.cumsum(0.5 * (k[1:] + k[:-1]) * ds)])
    mid = 0.5 * (heading[1:] + heading[:-1])
    steps = ds * np.stack([np.cos(mid), np.sin(mid)], -1)
    xy = np.concatenate([np.zeros((1, 2)), np.cumsum(steps, axis=0)])
    return xy, heading, k


def _contact_ok(xy: np.ndarray, s: np.ndarray, first_new: int, cfg: WorldConfig) -> bool:
    """No point from ``first_new`` on is too close to an earlier, non-adjacent point."""
    min_far = cfg.road_width_m + cfg.clearance_margin_m  # [m] beyond contact_window_m
    min_near = cfg.road_width_m + 1.0  # [m] beyond half the window (edges never touch)
    new = np.arange(first_new, len(xy), 2)  # every other sample is plenty at 0.25 m
    old_mask = s < s[-1] - 0.5 * cfg.contact_window_m
    old = np.flatnonzero(old_mask)[::2]
    if len(new) == 0 or len(old) == 0:
        return True
    # Candidate pairs within the larger threshold from a k-d tree (its radius a hair
    # wider, so rounding never drops a pair); their distances then decide exactly.
    reach = max(min_far, min_near) * (1.0 + 1e-9) + 1e-9  # [m]
    near = cKDTree(xy[new]).sparse_distance_matrix(cKDTree(xy[old]), reach, output_type="ndarray")
    i, j = new[near["i"]], old[near["j"]]
    d = np.linalg.norm(xy[i] - xy[j], axis=-1)  # (pairs,) [m]
    gap = s[i] - s[j]  # [m] along the road
    bad_far = (gap > cfg.contact_window_m) & (d < min_far)
    bad_near = (gap > 0.5 * cfg.contact_window_m) & (d < min_near)
    return not (bad_far.any() or bad_near.any())


def _draw_segment(rng: np.random.Generator, cfg: WorldConfig, hairpin_sign: float, prev: str):
    """One plan-view segment: (kind, length [m], curvature [1/m])."""
    r = rng.random()
    if r < cfg.hairpin_prob and prev != "hairpin":
        lo = max(cfg.hairpin_radius_min_m, cfg.min_radius_m)
        radius = rng.uniform(lo, max(lo, cfg.hairpin_radius_max_m))
        angle = math.radians(rng.uniform(150.0, 180.0))
        return "hairpin", angle * radius, hairpin_sign / radius
    if r < cfg.hairpin_prob + cfg.bend_prob:
        lo = max(cfg.min_radius_m + 2.0, 8.0)
        radius = math.exp(rng.uniform(math.log(lo), math.log(max(lo, 90.0))))
        angle = math.radians(rng.uniform(20.0, 95.0))
        return "bend", angle * radius, float(rng.choice([-1.0, 1.0])) / radius
    return "straight", rng.uniform(15.0, 70.0), 0.0


def _plan_view(cfg: WorldConfig, rng: np.random.Generator, length: float):
    """Centre line in plan: (xy (N, 2), heading (N,), kappa (N,)), N = length/ds + 1."""
    ds = cfg.sample_spacing_m
    n_total = int(round(length / ds)) + 1
    width = max(1, int(round(cfg.transition_m / ds)))
    yaw0 = rng.uniform(-math.pi, math.pi)
    for _restart in range(20):
        segments: list[tuple[str, int, float]] = []  # (kind, samples, kappa)
        hairpin_sign = float(rng.choice([-1.0, 1.0]))
        fails = 0
        while sum(n for _, n, _ in segments) < n_total:
            prev = segments[-1][0] if segments else "straight"
            kind, seg_len, k = _draw_segment(rng, cfg, hairpin_sign, prev)
            if not segments:  # start on a straight so the start pose is well defined
                kind, seg_len, k = "straight", rng.uniform(15.0, 30.0), 0.0
            trial = segments + [(kind, max(1, int(round(seg_len / ds))), k)]
            kappa = np.concatenate([np.full(n, kk) for _, n, kk in trial])[:n_total]
            xy, heading, ks = _integrate_plan(kappa, ds, width, yaw0)
            s = np.arange(len(xy)) * ds
            first_new = max(0, sum(n for _, n, _ in segments) - 2 * width)
            extent = xy.max(axis=0) - xy.min(axis=0)
            if _contact_ok(xy, s, first_new, cfg) and extent.max() <= cfg.max_extent_m:
                segments = trial
                fails = 0
                if kind == "hairpin":
                    hairpin_sign = -hairpin_sign  # switchbacks alternate
                continue
            fails += 1
            if fails > 12:  # stuck: back up one segment (never the first straight)
                if len(segments) > 1:
                    segments.pop()
                fails = 0
                if rng.random() < 0.05:
                    break
        else:
            kappa = np.concatenate([np.full(n, kk) for _, n, kk in segments])[:n_total]
            xy, heading, ks = _integrate_plan(kappa, ds, width, yaw0)
            if _contact_ok(xy, np.arange(len(xy)) * ds, 0, cfg):
                return xy, heading, ks
    raise RuntimeError(f"world generation failed for seed {cfg.seed}: no self-clear road found")


# ----------------------------------------------------------------------------- elevation


def _smooth_noise(rng: np.random.Generator, n: int, sigma_samples: float) -> np.ndarray:
    """Zero-mean, unit-std smooth random signal of n samples."""
    x = ndimage.gaussian_filter1d(rng.standard_normal(n), sigma_samples, mode="reflect")
    return (x - x.mean()) / (x.std() + 1e-12)


def _elevation(cfg: WorldConfig, rng: np.random.Generator, kappa: np.ndarray, descent: float):
    """Centre-line z (N,) [m] descending by ~``descent`` with |grade| <= 0.95 max_grade."""
    ds = cfg.sample_spacing_m
    n = len(kappa)
    length = (n - 1) * ds
    noise = 0.035 * _smooth_noise(rng, n, 30.0 / ds)  # [-] grade wobble, ~30 m scale
    # Tight curves are flatter (real hairpins are): up to half the grade at min radius.
    curvy = np.clip(np.abs(kappa) * cfg.min_radius_m, 0.0, 1.0)
    flatten = 1.0 - 0.5 * curvy
    gmax = 0.95 * cfg.max_grade
    mean = -descent / max(length, 1.0)
    for _ in range(8):  # tune the mean so the clipped profile descends by `descent`
        grade = np.clip((mean + noise) * flatten, -gmax, gmax)
        got = -np.sum(0.5 * (grade[1:] + grade[:-1])) * ds
        mean -= (descent - got) / max(length, 1.0) * 1.2
    grade = np.clip((mean + noise) * flatten, -gmax, gmax)
    z = np.concatenate([[0.0], np.cumsum(0.5 * (grade[1:] + grade[:-1]) * ds)])
    return z - z.min()


def draw_road(cfg: WorldConfig, rng: np.random.Generator):
    """Centre line (N, 3) [m], heading (N,) [rad, unwrapped], design curvature (N,) [1/m]."""
    length = float(rng.uniform(cfg.length_min_m, cfg.length_max_m))
    descent = float(rng.uniform(cfg.descent_min_m, cfg.descent_max_m))
    xy, heading, kappa = _plan_view(cfg, rng, length)
    z = _elevation(cfg, rng, kappa, descent)
    return np.column_stack([xy, z]), heading, kappa


def road_centerline(config: WorldConfig) -> tuple[np.ndarray, np.ndarray]:
    """The road of ``config`` alone (no terrain), cheap: (centre line (N, 3) [m], yaw (N,)).

    Identical to ``World(config).centerline``; for tests and quick looks at many seeds.
    """
    centerline, heading, _ = draw_road(config, np.random.default_rng(config.seed))
    return centerline, wrap_angle(heading)
