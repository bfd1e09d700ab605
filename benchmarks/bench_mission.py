"""Closed-loop missions: perception vs true state, the seed's speed law and gains vs ours.

``run(quick=False) -> list[dict]``: one row per (world, variant). Each world's map comes
from its summer mapping flight (``pipeline.mapping``) with the default sensors; the
following registers to that flight's terrain. The perception rows use the shipped
``models/detector.onnx``; without it the seed-contour detector stands in (labelled
``seed-contour``).

Run: ``.venv/bin/python -m benchmarks.run --only bench_mission [--quick]``.
"""

from __future__ import annotations

import dataclasses
import tempfile
from pathlib import Path

from uavguide.pipeline.following.cli import load_map_terrain, run_following
from uavguide.pipeline.following.config import FollowConfig

NOTE = (
    "Following over the whole road at 20 Hz camera and control, 100 Hz physics, 320x240 "
    "render. time_ratio is against the physical minimum on the TRUE centre line (cap 9.72 m/s, "
    "a_lat 4, accel 2.5, brake 4). realtime = sim s / wall s of the loop; realtime_cpu = sim s "
    "/ CPU s of the process (the machine is shared: wall time counts others' work too). "
    "ms columns: mean wall time per control tick (cpu_ms: CPU). 'full frames': every camera "
    "tick renders and searches the whole 320x240 frame (default: a window round the tracked "
    "car). render_ms includes the wait for the render process (render_async, default: the "
    "next frame is rendered whole there while this process measures the last one; 'render "
    "in-process': all here, one after the other). 'truth' rows drive on the car's true pose "
    "in the world along a map laid in the summer flight's estimated frame (sitl: 0.1-0.4 m "
    "off the world), so their cross-track includes the map's absolute error; the perception "
    "rows localise in the map's frame. Bars: xt_rms <= 0.15 m, xt_max <= 0.5 m, "
    "time_ratio <= 1.10, in_view 1.0, realtime >= 5."
)

MODEL = Path("models/detector.onnx")


def _variants(quick: bool) -> list[tuple[str, dict]]:
    method = "learned" if MODEL.is_file() else "seed-contour"
    perception = {"state": "perception", "method": method}
    rows = [
        ("perception/" + method, perception),
        ("perception/" + method + ", full frames", {**perception, "window_margin_px": 0}),
        ("perception/" + method + ", network headings", {**perception, "refine_heading": False}),
        ("perception/" + method + ", render in-process", {**perception, "render_async": False}),
        ("truth", {"state": "truth"}),
    ]
    if not quick:
        rows += [
            ("truth, seed speed law", {"state": "truth", "speed_profile": "seed"}),
            ("truth, seed gains", {"state": "truth", "gains": "seed"}),
            (
                "perception, seed law + gains",
                {**perception, "speed_profile": "seed", "gains": "seed"},
            ),  # fmt: skip
        ]
    return rows


def _road_map(world_name: str, out: Path):
    """The summer map of a mapping flight with the default sensors, and its map path."""
    from uavguide.perception.road.map_file import load_map
    from uavguide.pipeline.mapping.cli import run_mapping
    from uavguide.pipeline.mapping.config import MappingConfig

    run_mapping(world_name, out / "mapping", MappingConfig())
    path = out / "mapping" / "map.json"
    return load_map(path), path


def run(quick: bool = False, out_dir: str | Path | None = None) -> list[dict]:
    from uavguide.datasets.world import load_world

    worlds = ["world1"] if quick else ["world1", "world2", "world3"]
    base = Path(out_dir) if out_dir else Path(tempfile.mkdtemp(prefix="bench_mission_"))
    rows = []
    for name in worlds:
        world = load_world(name)
        road_map, map_path = _road_map(name, base / name.replace(":", "_"))
        for label, changes in _variants(quick):
            cfg = dataclasses.replace(FollowConfig(world=name), **changes)
            out = base / name.replace(":", "_") / label.replace("/", "_").replace(", ", "_")
            terrain = load_map_terrain(map_path, cfg)  # the winter drone registers to it
            m = run_following(world, road_map, cfg, out, terrain=terrain)
            ms = m["tick_ms"]
            rows.append({
                "world": name,
                "variant": label,
                "sensors": cfg.sensors.profile,
                "completed": m["completed"],
                "time_s": m["time_s"],
                "time_ratio": m["time_ratio"],
                "xt_rms_m": m["cross_track_rms_m"],
                "xt_max_m": m["cross_track_max_m"],
                "pos_err_m": m["position_error_mean_m"],
                "det_rate": m["detection_rate"],
                "pixels": m["pixel_share"],
                "in_view": m["in_view_rate"],
                "alt_margin_m": m["min_altitude_margin_m"],
                "realtime": m["realtime_factor"],
                "realtime_cpu": m["realtime_factor_cpu"],
                "cpu_ms": m["tick_cpu_ms"]["total"],
                "render_ms": ms.get("render", 0.0) + ms.get("render_wait", 0.0),
                "detect_ms": ms.get("detect", 0.0),
                "localize_ms": ms.get("localize", 0.0),
                "other_ms": ms["total"] - sum(ms.get(k, 0.0) for k in
                                              ("render", "detect", "localize")),
            })  # fmt: skip
    return rows


if __name__ == "__main__":
    from uavguide.pipeline.report import format_table

    print(format_table(run(quick=True)))
