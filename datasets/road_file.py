"""A road given as a file: reading, conversion to local metres, resampling and smoothing.

Two formats (``read_road_file``):

- **CSV** with a header line ``x,y`` or ``x,y,z``: metres, x east, y north, z up. Blank
  lines and lines starting with ``#`` are skipped.
- **GeoJSON** LineString (a bare geometry, a Feature, or a FeatureCollection holding
  exactly one LineString): positions ``[lon, lat]`` or ``[lon, lat, alt]`` (degrees,
  metres above the WGS84 ellipsoid). They become local east-north-up metres about the
  first position by the local tangent plane's equirectangular approximation on the
  WGS84 ellipsoid: east = dlon cos(lat0) (N(lat0) + h0), north = dlat (M(lat0) + h0),
  up = alt - alt0, with M and N the meridional and prime-vertical radii of curvature at
  the first point. Over 1.5 km this is within a few millimetres of exact ENU.

A bad file raises ``RoadFileError`` (a ``ValueError``) whose one-line message starts with
``PATH:LINE:``.

``given_centerline`` turns the points into a world's centre line: resampled at the
generator's spacing, smoothed (a Gaussian on x and y, widened locally where the road is
tighter than ``min_radius_m`` until it is not), checked against itself (no two parts
closer than the road width + 1 m), with the file's heights (smoothed) or an elevation
profile drawn as for the procedural worlds.
"""

from __future__ import annotations

import json
import logging
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from uavguide.datasets.centerline import _elevation

if TYPE_CHECKING:
    from uavguide.datasets.world import WorldConfig

log = logging.getLogger(__name__)

WGS84_A = 6378137.0  # [m] semi-major axis
WGS84_E2 = 6.69437999014e-3  # [-] first eccentricity squared
MIN_STEP_M = 1e-3  # [m] consecutive points closer than this are duplicates
SMOOTH_SIGMA_M = 1.0  # [m] base Gaussian on the centre line (removes polyline corners)
SMOOTH_SIGMA_MAX_M = 24.0  # [m] widest local smoothing tried before a road is too tight
Z_SIGMA_M = 2.0  # [m] Gaussian on the given heights (steps between survey points)


class RoadFileError(ValueError):
    """A road file that cannot be read; the message names the file and the line."""


@dataclass(frozen=True)
class RoadPoints:
    """The points of a road file in local metres."""

    path: str
    xy: np.ndarray  # (n, 2) [m] x east, y north
    z: np.ndarray | None  # (n,) [m] up, or None when the file gives none
    lines: np.ndarray  # (n,) line number in the file of each point (1-based)


# ----------------------------------------------------------------------------- reading


def read_road_file(path: str | Path) -> RoadPoints:
    """The points of a CSV or GeoJSON road file (format from the first character)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise RoadFileError(f"{p}: cannot read road file: {e}") from None
    pts = _read_geojson(p, text) if text.lstrip().startswith("{") else _read_csv(p, text)
    _check_points(p, pts)
    return pts


def _read_csv(p: Path, text: str) -> RoadPoints:
    rows, lines, header, n_cols = [], [], None, 0
    for no, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        cells = [c.strip() for c in line.split(",")]
        if header is None:
            header = [c.lower() for c in cells]
            if header not in (["x", "y"], ["x", "y", "z"]):
                raise RoadFileError(f"{p}:{no}: header must be 'x,y' or 'x,y,z', got {line!r}")
            n_cols = len(header)
            continue
        if len(cells) != n_cols:
            raise RoadFileError(f"{p}:{no}: expected {n_cols} values ({','.join(header)}), "
                                f"got {len(cells)}")  # fmt: skip
        try:
            vals = [float(c) for c in cells]
        except ValueError:
            bad = next(c for c in cells if not _is_number(c))
            raise RoadFileError(f"{p}:{no}: not a number: {bad!r}") from None
        if not all(math.isfinite(v) for v in vals):
            raise RoadFileError(f"{p}:{no}: not a finite number: {line!r}")
        rows.append(vals)
        lines.append(no)
    if header is None:
        raise RoadFileError(f"{p}:1: empty road file: needs a header line 'x,y' or 'x,y,z'")
    arr = np.array(rows, dtype=float).reshape(-1, n_cols)
    z = arr[:, 2] if n_cols == 3 else None
    return RoadPoints(str(p), arr[:, :2], z, np.array(lines, dtype=int))


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def _line_string(p: Path, obj) -> list:
    """The coordinates of the one LineString in a GeoJSON object."""
    if not isinstance(obj, dict):
        raise RoadFileError(f"{p}:1: GeoJSON must be an object with a LineString")
    kind = obj.get("type")
    if kind == "FeatureCollection":
        geoms = [f.get("geometry") for f in obj.get("features", []) if isinstance(f, dict)]
        lines = [g for g in geoms if isinstance(g, dict) and g.get("type") == "LineString"]
        if len(lines) != 1:
            raise RoadFileError(f"{p}:1: FeatureCollection must hold exactly one LineString, "
                                f"found {len(lines)}")  # fmt: skip
        obj = lines[0]
    elif kind == "Feature":
        obj = obj.get("geometry")
    if not isinstance(obj, dict) or obj.get("type") != "LineString":
        got = obj.get("type") if isinstance(obj, dict) else obj
        raise RoadFileError(f"{p}:1: GeoJSON has no LineString (found {got!r})")
    coords = obj.get("coordinates")
    if not isinstance(coords, list):
        raise RoadFileError(f"{p}:1: LineString 'coordinates' must be a list")
    return coords


_NUM = r"-?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?"
_POSITION = re.compile(rf"\[\s*{_NUM}\s*,\s*{_NUM}\s*(?:,\s*{_NUM}\s*)?\]")


def _position_lines(text: str, n: int) -> np.ndarray:
    """Line numbers of the first ``n`` positions after ``"coordinates"`` (1 if unknown)."""
    start = text.find('"coordinates"')
    found = [text.count("\n", 0, m.start()) + 1 for m in _POSITION.finditer(text, max(start, 0))]
    out = np.ones(n, dtype=int)
    out[: min(n, len(found))] = found[:n]
    return out


def _read_geojson(p: Path, text: str) -> RoadPoints:
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as e:
        raise RoadFileError(f"{p}:{e.lineno}: not valid JSON: {e.msg}") from None
    coords = _line_string(p, obj)
    lines = _position_lines(text, len(coords))
    llh = np.zeros((len(coords), 3))
    has_alt = bool(coords) and all(isinstance(c, list) and len(c) == 3 for c in coords)
    for i, c in enumerate(coords):
        ok = isinstance(c, list) and len(c) in (2, 3)
        ok = ok and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in c)
        if not ok or not all(math.isfinite(v) for v in c):
            raise RoadFileError(f"{p}:{lines[i]}: position {i} must be [lon, lat] or "
                                f"[lon, lat, alt] numbers, got {c!r}")  # fmt: skip
        lon, lat = c[0], c[1]
        if not (-180.0 <= lon <= 180.0 and -90.0 <= lat <= 90.0):
            raise RoadFileError(f"{p}:{lines[i]}: position {i}: lon {lon} / lat {lat} out of "
                                f"range (lon in [-180, 180], lat in [-90, 90])")  # fmt: skip
        if abs(lat) > 89.0:
            raise RoadFileError(f"{p}:{lines[i]}: position {i}: lat {lat} too near a pole "
                                f"for a local plane")  # fmt: skip
        llh[i, : len(c)] = c
    enu = lonlat_to_enu(llh[:, 0], llh[:, 1], llh[:, 2]) if len(llh) else np.zeros((0, 3))
    return RoadPoints(str(p), enu[:, :2], enu[:, 2] if has_alt else None, lines)


def lonlat_to_enu(lon, lat, alt) -> np.ndarray:
    """(n, 3) east, north, up [m] about the first position (degrees, metres in)."""
    lon, lat, alt = (np.asarray(v, dtype=float) for v in (lon, lat, alt))
    lat0 = math.radians(float(lat[0]))
    w = math.sqrt(1.0 - WGS84_E2 * math.sin(lat0) ** 2)
    n_radius = WGS84_A / w  # [m] prime vertical
    m_radius = WGS84_A * (1.0 - WGS84_E2) / w**3  # [m] meridian
    dlon = np.radians(((lon - lon[0]) + 180.0) % 360.0 - 180.0)  # across the antimeridian
    east = dlon * math.cos(lat0) * (n_radius + alt[0])
    north = np.radians(lat - lat[0]) * (m_radius + alt[0])
    return np.column_stack([east, north, alt - alt[0]])


def _check_points(p: Path, pts: RoadPoints) -> None:
    n = len(pts.xy)
    if n < 2:
        last = int(pts.lines[-1]) if n else 1
        raise RoadFileError(f"{p}:{last}: a road needs at least 2 points, got {n}")
    step = np.linalg.norm(np.diff(pts.xy, axis=0), axis=1)
    dup = np.flatnonzero(step < MIN_STEP_M)
    if len(dup):
        i = int(dup[0]) + 1
        raise RoadFileError(f"{p}:{pts.lines[i]}: duplicate point (same as line "
                            f"{pts.lines[i - 1]})")  # fmt: skip


# ----------------------------------------------------------------------------- centre line


def _resample(xy: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Equal steps of about ``spacing`` along a polyline: (points (N, 2), input arc (N,))."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    n = max(2, int(round(s[-1] / spacing)) + 1)
    t = np.linspace(0.0, s[-1], n)
    return np.column_stack([np.interp(t, s, xy[:, 0]), np.interp(t, s, xy[:, 1])]), t


def _smooth_xy(xy: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian along the line (``sigma`` in samples), ends extended straight (odd
    reflection), so a straight end stays where it is."""
    if sigma <= 0.0:
        return xy
    pad = min(len(xy) - 1, int(4 * sigma) + 1)
    head = 2.0 * xy[0] - xy[pad:0:-1]
    tail = 2.0 * xy[-1] - xy[-2 : -pad - 2 : -1]
    ext = np.concatenate([head, xy, tail])
    return ndimage.gaussian_filter1d(ext, sigma, axis=0, mode="nearest")[pad : pad + len(xy)]


def _curvature(xy: np.ndarray, ds: float) -> np.ndarray:
    """|kappa| [1/m] at every sample of an evenly spaced line."""
    d1 = np.gradient(xy, ds, axis=0)
    d2 = np.gradient(d1, ds, axis=0)
    cross = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    return np.abs(cross) / np.maximum(np.linalg.norm(d1, axis=1) ** 3, 1e-12)


def _limit_curvature(xy: np.ndarray, ds: float, r_min: float, sigma0: float):
    """Smoothed line whose radius is >= ``r_min`` everywhere: a base Gaussian, widened
    (geometric ladder of sigmas, blended smoothly along the road) where it is still too
    tight. Returns (line (N, 2), None) or (best line, index of a sample still too tight)."""
    sig = [sigma0]  # [m]
    while sig[-1] < SMOOTH_SIGMA_MAX_M:
        sig.append(sig[-1] * 1.5)
    ladder = np.stack([_smooth_xy(xy, s / ds) for s in sig])  # (L, N, 2)
    level = np.zeros(len(xy))  # fractional ladder index per sample
    win = max(1, int(round(10.0 / ds)))  # [samples] a widening reaches 10 m either side
    target = 1.0 / (1.02 * r_min)  # [1/m] 2 % margin for the resampling after
    for _ in range(4 * len(sig)):
        lo = np.floor(level).astype(int)
        hi = np.minimum(lo + 1, len(sig) - 1)
        w = (level - lo)[:, None]
        rows = np.arange(len(xy))
        line = (1.0 - w) * ladder[lo, rows] + w * ladder[hi, rows]
        tight = _curvature(line, ds) > target
        tight[:2], tight[-2:] = False, False  # one-sided differences at the ends
        if not tight.any():
            return line, None
        if level[tight].min() >= len(sig) - 1:
            return line, int(np.flatnonzero(tight & (level >= len(sig) - 1))[0])
        bump = ndimage.maximum_filter1d(tight.astype(float), size=2 * win + 1)
        level = np.minimum(level + ndimage.uniform_filter1d(bump, size=win), len(sig) - 1)
    tight_i = np.flatnonzero(_curvature(line, ds) > target)
    return line, int(tight_i[0]) if len(tight_i) else None


def _self_clearance(xy: np.ndarray, s: np.ndarray, width: float, window: float):
    """First pair (i, j) of samples more than ``window`` apart along the road but closer
    than ``width`` + 1 m in plan (the road's edges would touch or cross), or None."""
    reach = width + 1.0  # [m]
    tree = cKDTree(xy)
    pairs = tree.query_pairs(reach, output_type="ndarray")
    if len(pairs) == 0:
        return None
    far = np.abs(s[pairs[:, 1]] - s[pairs[:, 0]]) > window
    if not far.any():
        return None
    i, j = pairs[far][np.argmin(np.linalg.norm(xy[pairs[far, 0]] - xy[pairs[far, 1]], axis=1))]
    return int(min(i, j)), int(max(i, j))


def given_centerline(pts: RoadPoints, cfg: WorldConfig, rng: np.random.Generator):
    """World centre line from a road file's points: (centre line (N, 3) [m], heading (N,)
    [rad, unwrapped], curvature (N,) [1/m]). Raises ``RoadFileError`` when the road is
    tighter than ``cfg.min_radius_m`` or comes within the road width + 1 m of itself."""
    ds = cfg.sample_spacing_m
    p = pts.path
    fine, s_in = _resample(pts.xy, ds)
    in_s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts.xy, axis=0), axis=1))])

    def line_at(s_query: float) -> int:  # the file's line nearest arc length s_query
        return int(pts.lines[min(np.searchsorted(in_s, s_query), len(in_s) - 1)])

    if s_in[-1] < 10.0:
        raise RoadFileError(f"{p}:{pts.lines[-1]}: road is {s_in[-1]:.2f} m long; "
                            f"it needs at least 10 m")  # fmt: skip
    # a sparse file's corners spread over about its point spacing (a circle drawn with a
    # chord every 10 m stays a circle, 3 % tighter), a dense one's over SMOOTH_SIGMA_M
    step = float(np.median(np.diff(in_s)))  # [m]
    smooth, bad = _limit_curvature(fine, ds, cfg.min_radius_m, max(SMOOTH_SIGMA_M, 0.5 * step))
    if bad is not None:
        r = 1.0 / max(_curvature(smooth, ds)[bad], 1e-12)
        raise RoadFileError(f"{p}:{line_at(s_in[bad])}: road is tighter than the minimum "
                            f"radius {cfg.min_radius_m} m (radius {r:.2f} m after smoothing "
                            f"{SMOOTH_SIGMA_MAX_M:.0f} m) near s = {s_in[bad]:.0f} m")  # fmt: skip
    # smoothing shortens steps a little: even them out; s_src is the file's arc length
    xy, t = _resample(smooth, ds)
    s_smooth = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(smooth, axis=0), axis=1))])
    s_src = np.interp(t, s_smooth, s_in)  # (N,) [m]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    clash = _self_clearance(xy, s, cfg.road_width_m, 0.5 * cfg.contact_window_m)
    if clash is not None:
        i, j = clash
        d = float(np.linalg.norm(xy[i] - xy[j]))
        raise RoadFileError(f"{p}:{line_at(s_src[j])}: road crosses or comes within "
                            f"{d:.2f} m of itself (its part at line {line_at(s_src[i])}); "
                            f"parts need {cfg.road_width_m + 1.0:.1f} m")  # fmt: skip
    d1 = np.gradient(xy, axis=0)
    heading = np.unwrap(np.arctan2(d1[:, 1], d1[:, 0]))
    kappa = np.gradient(heading, s)
    if pts.z is None:
        descent = float(rng.uniform(cfg.descent_min_m, cfg.descent_max_m))
        z = _elevation(cfg, rng, kappa, descent)
    else:
        z = np.interp(s_src, in_s, pts.z)
        z = _smooth_along(z, Z_SIGMA_M / ds)
    centerline = np.column_stack([xy, z])
    _warn_steep_between(centerline, s, s_src, cfg.road_width_m, line_at, p)
    return centerline, heading, kappa


def _warn_steep_between(c, s, s_src, width: float, line_at, path: str) -> None:
    """Log a warning where two parts of the road (more than 40 m apart along it, within
    40 m in plan) differ in height by more than the ground between their edges is wide:
    the terrain between them is then steeper than 1:1 (a cliff a drone's depth camera
    sees beside the road)."""
    sub = np.arange(0, len(c), 8)  # every 2 m is plenty
    pairs = cKDTree(c[sub, :2]).query_pairs(40.0, output_type="ndarray")
    if len(pairs) == 0:
        return
    i, j = sub[pairs[:, 0]], sub[pairs[:, 1]]
    far = np.abs(s[j] - s[i]) > 40.0
    i, j = i[far], j[far]
    gap = np.maximum(np.linalg.norm(c[i, :2] - c[j, :2], axis=1) - width, 0.5)  # [m]
    slope = np.abs(c[i, 2] - c[j, 2]) / gap
    if len(slope) and slope.max() > 1.0:
        k = int(np.argmax(slope))
        log.warning("%s: the ground between the road at lines %d and %d rises %.1f m over "
                    "%.1f m (steeper than 1:1)", path, line_at(s_src[i[k]]),
                    line_at(s_src[j[k]]), abs(c[i[k], 2] - c[j[k], 2]), gap[k])  # fmt: skip


def _smooth_along(v: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian of a 1-D profile with its ends extended linearly (odd reflection)."""
    return _smooth_xy(v[:, None], sigma)[:, 0]
