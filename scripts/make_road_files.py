"""Write the example road files in ``configs/roads/`` (deterministic: no random draws).

    python scripts/make_road_files.py [--out configs/roads]

- ``hairpin_1km.csv`` (x,y,z, a point every 2 m): about 1 km, a 7 m hairpin and a
  12 m one (165 deg each), bends of 30-60 m, 80 m of descent (mean grade 8 %, halved on
  the hairpins).
- ``wide_1500m.csv`` (x,y, a point every 5 m): 1.5 km, 1 km across, sweeping bends and
  a 9 m hairpin; no heights (the world draws its elevation profile).
- ``loop_small.geojson``: a LineString of ~240 m near Leh (lon, lat, alt), a point every
  ~10 m: two bends, 12 m of descent.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

# (length [m], radius [m], + left / - right / 0 straight)
# A switchback: hairpins of 165 deg, so their legs diverge (15 deg) and the ground between
# legs stays under a 1:2 slope (parallel legs would make a cliff as the road descends)
HAIRPIN = math.radians(165.0)  # [rad]
HAIRPIN_1KM = [
    (40.0, 0.0, 0), (60.0, 60.0, -1), (150.0, 0.0, 0), (HAIRPIN * 7.0, 7.0, -1),
    (150.0, 0.0, 0), (HAIRPIN * 12.0, 12.0, 1), (150.0, 0.0, 0), (60.0, 40.0, -1),
    (100.0, 0.0, 0), (70.0, 60.0, 1), (100.0, 0.0, 0), (45.0, 30.0, -1), (30.0, 0.0, 0),
]  # fmt: skip
# 1.5 km, 1 km across (east-west): the size limit of a road file's world
WIDE_1500M = [
    (60.0, 0.0, 0), (80.0, 150.0, 1), (250.0, 0.0, 0), (160.0, 150.0, -1), (250.0, 0.0, 0),
    (80.0, 150.0, 1), (200.0, 0.0, 0), (HAIRPIN * 9.0, 9.0, -1), (392.0, 0.0, 0),
]  # fmt: skip
SMALL = [(40.0, 0.0, 0), (40.0, 30.0, 1), (60.0, 0.0, 0), (50.0, 20.0, -1), (50.0, 0.0, 0)]


def plan(segments, step: float, yaw0: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(points (n, 2) [m] every ``step`` metres, curvature (n,) [1/m]) of arcs and lines."""
    parts = []
    for length, r, sign in segments:
        n = max(1, int(round(length / step)))
        # the segment turns by exactly length / r whatever the rounding of n
        parts.append(np.full(n, sign * length / r / (n * step) if r else 0.0))
    kappa = np.concatenate(parts)
    heading = yaw0 + np.concatenate([[0.0], np.cumsum(kappa * step)])
    mid = 0.5 * (heading[1:] + heading[:-1])
    xy = np.concatenate(
        [[[0.0, 0.0]], np.cumsum(step * np.stack([np.cos(mid), np.sin(mid)], -1), 0)]
    )
    return xy, np.concatenate([kappa, kappa[-1:]])


def descent_profile(kappa: np.ndarray, step: float, descent: float) -> np.ndarray:
    """z (n,) [m] falling by ``descent`` with the grade halved on tight curves."""
    weight = 1.0 - 0.5 * np.clip(np.abs(kappa) * 7.0, 0.0, 1.0)  # half at 7 m radius
    grade = weight * descent / (weight.sum() * step)
    return descent - np.concatenate([[0.0], np.cumsum(grade[:-1] * step)])


def write_csv(path: Path) -> None:
    step = 2.0  # [m]
    xy, kappa = plan(HAIRPIN_1KM, step, yaw0=math.radians(20.0))
    z = descent_profile(kappa, step, 80.0)
    lines = ["x,y,z"] + [f"{x:.3f},{y:.3f},{h:.3f}" for (x, y), h in zip(xy, z, strict=True)]
    path.write_text("\n".join(lines) + "\n")


def write_wide(path: Path) -> None:
    step = 5.0  # [m]
    xy, _ = plan(WIDE_1500M, step)
    lines = ["x,y"] + [f"{x:.3f},{y:.3f}" for x, y in xy]
    path.write_text("\n".join(lines) + "\n")


def write_geojson(path: Path) -> None:
    step = 10.0  # [m]
    xy, kappa = plan(SMALL, step, yaw0=math.radians(-30.0))
    z = 3500.0 + descent_profile(kappa, step, 12.0)
    lat0, lon0 = 34.1526, 77.5771  # [deg] near Leh
    r = 6378137.0  # [m] sphere is enough to place an example
    lat = lat0 + np.degrees(xy[:, 1] / r)
    lon = lon0 + np.degrees(xy[:, 0] / (r * math.cos(math.radians(lat0))))
    # one position a line, so an error's line number points at it
    rows = ",\n".join(
        f"    [{a:.7f}, {b:.7f}, {h:.2f}]" for a, b, h in zip(lon, lat, z, strict=True)
    )
    path.write_text(
        '{"type": "FeatureCollection", "features": [\n'
        ' {"type": "Feature", "properties": {"name": "small example road"},\n'
        '  "geometry": {"type": "LineString", "coordinates": [\n'
        f"{rows}\n  ]}}}}\n]}}\n"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("configs/roads"))
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    write_csv(args.out / "hairpin_1km.csv")
    write_wide(args.out / "wide_1500m.csv")
    write_geojson(args.out / "loop_small.geojson")
    print(f"wrote hairpin_1km.csv, wide_1500m.csv, loop_small.geojson in {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
