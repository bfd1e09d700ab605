"""The road map and its file format: ``RoadMap``, JSON ``save_map`` / ``load_map``.

    from uavguide.perception.road.map_file import RoadMap, save_map, load_map, MapError
    save_map("runs/map/map.json", road_map)     # atomic JSON (docs/MAP.md)
    road_map = load_map("runs/map/map.json")    # validated; MapError names file and field

``map_to_dict`` / ``map_from_dict`` are the same document as a dict (format
``MAP_FORMAT``, ``MAP_VERSION``). ``mapper.RoadMapper.build`` makes the maps.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from uavguide.config import atomic_write_bytes

MAP_FORMAT = "uavguide-road-map"
MAP_VERSION = 1
START_HEADING_M = 5.0  # [m] the start heading is the direction of the first 5 m
# A map is of the road the car stands on if its start is this close to the launch pad
# (the pose the operator sets the drone and car down at): the mapping flight's map starts
# 0.04-0.12 m and 0.5-1.7 deg from it on world1-3, a GNSS-localised one within ~1 m and
# 5 deg; the named worlds' starts differ by 85-166 deg in heading.
START_TOLERANCE_M = 5.0
START_TOLERANCE_DEG = 20.0


class MapError(ValueError):
    """A map file is missing, unreadable or invalid; the message names the file and field."""


@dataclass
class RoadMap:
    """Centre line sampled every ``spacing_m`` with road widths (world frame, metres)."""

    centerline: np.ndarray  # (N, 3) [m]
    s: np.ndarray  # (N,) xy arc length from the first sample [m]
    width: float  # median road width [m]
    widths: np.ndarray  # (N,) road width per sample [m]
    world: str = ""
    settings: dict = field(default_factory=dict)
    version: int = MAP_VERSION

    @property
    def length(self) -> float:
        return float(self.s[-1]) if len(self.s) else 0.0


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        return float(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    return x


def map_start(centerline: np.ndarray, s: np.ndarray) -> dict:
    """Where a centre line starts: its first point [m] and the heading of its first
    ``START_HEADING_M`` [deg, counter-clockwise from east]."""
    c = np.asarray(centerline, float)
    k = int(min(max(np.searchsorted(s, START_HEADING_M), 1), len(c) - 1))
    heading = math.degrees(math.atan2(c[k, 1] - c[0, 1], c[k, 0] - c[0, 0]))
    return {"x": round(float(c[0, 0]), 3), "y": round(float(c[0, 1]), 3),
            "z": round(float(c[0, 2]), 3), "heading_deg": round(heading, 2)}  # fmt: skip


def geometry_fingerprint(points: list) -> str:
    """16 hex digits of SHA-256 over the centre line as written (``[[x, y, z], ...]``,
    rounded to 1 µm): the same map file gives the same fingerprint, any edit another."""
    return hashlib.sha256(np.asarray(points, dtype="<f8").tobytes()).hexdigest()[:16]


def start_mismatch(road_map: RoadMap, pose, tol_m: float = START_TOLERANCE_M,
                   tol_deg: float = START_TOLERANCE_DEG) -> str | None:  # fmt: skip
    """Why ``road_map`` is not a map of the road whose start is ``pose`` (x, y, z, yaw
    [rad]: the launch pad), or None when its start is within the tolerances."""
    start = map_start(road_map.centerline, road_map.s)
    x, y, _, yaw = pose
    dist = math.hypot(start["x"] - x, start["y"] - y)
    dh = (start["heading_deg"] - math.degrees(yaw) + 180.0) % 360.0 - 180.0
    if dist <= tol_m and abs(dh) <= tol_deg:
        return None
    return (
        f"the map of {road_map.world or 'an unnamed world'} starts at "
        f"({start['x']:.1f}, {start['y']:.1f}) m heading {start['heading_deg']:.0f} deg, "
        f"{dist:.1f} m and {abs(dh):.0f} deg from the launch pad ({x:.1f}, {y:.1f}) m heading "
        f"{math.degrees(yaw):.0f} deg (tolerance {tol_m:g} m, {tol_deg:g} deg)"
    )


def map_to_dict(road_map: RoadMap) -> dict:
    """The JSON document of a map (docs/MAP.md)."""
    centerline = [[round(float(v), 6) for v in p] for p in road_map.centerline]
    world = road_map.world
    return {
        "format": MAP_FORMAT,
        "version": MAP_VERSION,
        "world": world,
        "road_file": world[len("road:") :] if world.startswith("road:") else "",
        "start": map_start(road_map.centerline, road_map.s),
        "fingerprint": geometry_fingerprint(centerline),
        "units": "m",
        "spacing_m": float(np.median(np.diff(road_map.s))) if len(road_map.s) > 1 else 0.0,
        "length_m": road_map.length,
        "width": float(road_map.width),
        "centerline": centerline,
        "s": [round(float(v), 6) for v in road_map.s],
        "widths": [round(float(v), 6) for v in road_map.widths],
        "settings": _jsonable(road_map.settings),
    }


def save_map(path, road_map: RoadMap) -> Path:
    """Write the map as JSON atomically (``uavguide.config.atomic_write_bytes``: temp file in
    the same folder, fsync, os.replace; the mode a plain open() gives), then fsync the
    folder so the rename itself is durable."""
    path = Path(path)
    atomic_write_bytes(path, json.dumps(map_to_dict(road_map), indent=1).encode("utf-8"))
    with contextlib.suppress(OSError):
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
    return path


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _field(doc: dict, name: str, key: str, what: str, check) -> object:
    if key not in doc:
        raise MapError(f"{name}: missing field '{key}' ({what})")
    value = doc[key]
    if not check(value):
        raise MapError(f"{name}: field '{key}' must be {what}")
    return value


def map_from_dict(doc, name: str = "map") -> RoadMap:
    """Validate a map document; errors name ``name`` (the file) and the field."""
    if not isinstance(doc, dict):
        raise MapError(f"{name}: a map file holds a JSON object, got {type(doc).__name__}")
    fmt = doc.get("format", MAP_FORMAT)
    if fmt != MAP_FORMAT:
        raise MapError(f"{name}: field 'format' must be {MAP_FORMAT!r}, got {fmt!r}")
    version = _field(
        doc, name, "version", "an integer", lambda v: isinstance(v, int) and not isinstance(v, bool)
    )
    if version > MAP_VERSION or version < 1:
        raise MapError(f"{name}: field 'version' is {version}; this reader knows 1..{MAP_VERSION}")
    pts = _field(
        doc,
        name,
        "centerline",
        "a list of [x, y, z] points (at least 3: a path needs a direction and a curvature)",
        lambda v: (
            isinstance(v, list)
            and len(v) >= 3
            and all(isinstance(p, list) and len(p) == 3 and all(_is_num(x) for x in p) for p in v)
        ),
    )
    n = len(pts)
    s = _field(
        doc,
        name,
        "s",
        f"a list of {n} non-decreasing numbers (one per centre-line point)",
        lambda v: (
            isinstance(v, list)
            and len(v) == n
            and all(_is_num(x) for x in v)
            and bool(np.all(np.diff(np.asarray(v, float)) >= 0))
        ),
    )
    widths = _field(
        doc,
        name,
        "widths",
        f"a list of {n} positive numbers (one per centre-line point)",
        lambda v: isinstance(v, list) and len(v) == n and all(_is_num(x) and x > 0 for x in v),
    )
    width = _field(doc, name, "width", "a positive number [m]", lambda v: _is_num(v) and v > 0)
    world = _field(doc, name, "world", "a string", lambda v: isinstance(v, str))
    settings = _field(doc, name, "settings", "an object", lambda v: isinstance(v, dict))
    if "fingerprint" in doc and doc["fingerprint"] != geometry_fingerprint(pts):
        raise MapError(
            f"{name}: field 'fingerprint' {doc['fingerprint']!r} does not match the centre "
            f"line ({geometry_fingerprint(pts)}): the file was edited or corrupted"
        )
    return RoadMap(
        centerline=np.asarray(pts, dtype=float),
        s=np.asarray(s, dtype=float),
        width=float(width),
        widths=np.asarray(widths, dtype=float),
        world=world,
        settings=settings,
        version=version,
    )


def load_map(path) -> RoadMap:
    """Read and validate a map file; a MapError names the file and the bad field."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise MapError(f"{path}: cannot read map file ({e.strerror or e})") from e
    except UnicodeDecodeError as e:
        raise MapError(f"{path}: not a text (UTF-8 JSON) file") from e
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise MapError(
            f"{path}: not valid JSON (truncated or corrupt?) at line {e.lineno} "
            f"column {e.colno}: {e.msg}"
        ) from e
    return map_from_dict(doc, str(path))
