"""The road map and its file format: ``RoadMap``, JSON ``save_map`` / ``load_map``.

    from uavguide.perception.road.map_file import RoadMap, save_map, load_map, MapError
    save_map("runs/map/map.json", road_map)     # atomic JSON (docs/MAP.md)
    road_map = load_map("runs/map/map.json")    # validated; MapError names file and field

``map_to_dict`` / ``map_from_dict`` are the same document as a dict (format
``MAP_FORMAT``, ``MAP_VERSION``). ``mapper.RoadMapper.build`` makes the maps.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from uavguide.config import atomic_write_bytes

MAP_FORMAT = "uavguide-road-map"
MAP_VERSION = 1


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


def map_to_dict(road_map: RoadMap) -> dict:
    """The JSON document of a map (docs/MAP.md)."""
    return {
        "format": MAP_FORMAT,
        "version": MAP_VERSION,
        "world": road_map.world,
        "units": "m",
        "spacing_m": float(np.median(np.diff(road_map.s))) if len(road_map.s) > 1 else 0.0,
        "length_m": road_map.length,
        "width": float(road_map.width),
        "centerline": [[round(float(v), 6) for v in p] for p in road_map.centerline],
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
