"""The whole mission: summer mapping, then winter following on that map.

``uavguide mission --world W --out RUN [--state perception|truth] [--video]
[--sensors ideal|sitl|gnss] [--seed N|N,M|N..M] [--localisation map|gnss]
[--map existing/map.json] [--set key=value ...] [--map-set key=value ...]``

- ``RUN/mapping/``: the summer flight (``pipeline.mapping.cli.run_mapping``):
  ``map.json``, its metrics and plots. With ``--map`` an existing map is used instead.
- ``RUN/following/``: winter following on that map (``pipeline.following.cli.run_following``).
- ``RUN/metrics.json``: ``{"world", "mapping": {...}, "following": {...},
  "realtime_factor", "sim_s", "wall_s"}``; the realtime factor is the whole mission's
  simulated seconds (mapping flight + following) over its wall seconds, setup included.

``--worlds world1,world2,seed:1..20`` runs a batch, one mission per world in
``RUN/<world>/``, and writes ``RUN/summary.json`` (one row per world + an aggregate row);
the table is printed too. ``--set`` overrides the following config (FollowConfig),
``--map-set`` the mapping config. ``--sensors`` and ``--seed`` set both flights' (each
flight draws its own errors from the seed); several seeds run one mission each, in
``.../seed_N/``. ``RUN/metrics.json`` also names the ``sensors`` and the ``localisation``.
"""

from __future__ import annotations

import argparse
import math
import re
import sys
import time
from pathlib import Path

import numpy as np

from uavguide.config import (
    ConfigError,
    apply_overrides,
    atomic_write_json,
    find_config,
    flag_overrides,
    load_config,
)
from uavguide.datasets.sensors import PROFILES
from uavguide.pipeline.following.cli import (
    FLAG_KEYS,
    load_map_terrain,
    load_road_map,
    make_detector,
    run_following,
)
from uavguide.pipeline.following.config import DEFAULT_CONFIG, FollowConfig
from uavguide.pipeline.following.navigation import LOCALISATIONS
from uavguide.pipeline.mapping.cli import run_mapping, sensor_overrides
from uavguide.pipeline.mapping.config import MappingConfig, check_segmenters
from uavguide.pipeline.mapping.flight import render_config
from uavguide.pipeline.report import Plotter, format_table

ROW_KEYS = (
    "world", "completed", "map_error_mean_m", "map_error_max_m", "map_error_aligned_mean_m",
    "map_error_aligned_max_m", "time_s", "time_ratio", "cross_track_rms_m",
    "cross_track_max_m", "detection_rate", "in_view_rate", "min_altitude_margin_m",
    "position_error_mean_m", "drone_position_error_mean_m", "registration_rate",
    "realtime_factor",
)  # fmt: skip


def expand_seeds(text: str | None) -> list[int | None]:
    """``"1,2,3"`` or ``"1..3"`` -> [1, 2, 3]; None (no ``--seed``) -> [None]: the configs'."""
    if text is None:
        return [None]
    seeds: list[int | None] = []
    for part in (p.strip() for p in text.split(",") if p.strip()):
        m = re.fullmatch(r"(\d+)(?:\.\.(\d+))?", part)
        if not m:
            raise ValueError(f"--seed {text!r}: expected N, N,M,... or N..M")
        lo, hi = int(m.group(1)), int(m.group(2) or m.group(1))
        if hi < lo:
            raise ValueError(f"seed range {part!r}: end before start")
        seeds += range(lo, hi + 1)
    if not seeds:
        raise ValueError(f"no seed in {text!r}")
    return seeds


def expand_worlds(text: str) -> list[str]:
    """``"world1,seed:1..3"`` -> ["world1", "seed:1", "seed:2", "seed:3"]."""
    names = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        m = re.fullmatch(r"seed:(\d+)\.\.(\d+)", part)
        if m:
            lo, hi = int(m.group(1)), int(m.group(2))
            if hi < lo:
                raise ValueError(f"world range {part!r}: end before start")
            names += [f"seed:{i}" for i in range(lo, hi + 1)]
        else:
            names.append(part)
    if not names:
        raise ValueError(f"no world in {text!r}")
    return names


def mapping_config(overrides: list[str] | None):
    """The summer mapping's config with ``--map-set`` overrides."""
    return apply_overrides(MappingConfig(), overrides)


def _sim_seconds(metrics: dict) -> float:
    for key in ("flight_time_s", "sim_time_s", "sim_s"):
        v = metrics.get(key)
        if isinstance(v, (int, float)) and math.isfinite(v):
            return float(v)
    return 0.0


def run_mission(
    world_name: str,
    out_dir,
    follow_config: FollowConfig,
    map_config=None,
    map_path: str | Path | None = None,
    detector=None,
) -> dict:
    """Mapping (or ``map_path``), then following; writes RUN/metrics.json, returns it."""
    from uavguide.datasets.world import load_world

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    wall0 = time.perf_counter()
    proc = None  # one render process for both flights: the following's starts no other
    # the plots draw at the end, two at a time (in the mission's wall time)
    with Plotter(background=True) as plotter:
        try:
            if map_path is None:
                cfg = map_config if map_config is not None else MappingConfig()
                if cfg.render_async and follow_config.render_async:
                    from uavguide.datasets.render_process import RenderProcess

                    # it starts (imports) while this process builds the world
                    proc = RenderProcess(None, render_config(cfg), cast_threads=1)
            world = load_world(world_name)
            if proc is not None:
                proc.provide_world(world)
            if proc is None or follow_config.state != "perception":
                # the following renders here too (its renderer needs them): built now, while
                # the render process starts; in perception mode it renders in that process
                world.meshes()
            if map_path is None:
                mapping = dict(run_mapping(world, out / "mapping", cfg, render_process=proc,
                                           plotter=plotter))  # fmt: skip
                map_path = out / "mapping" / "map.json"
            else:
                mapping = {"map": str(map_path), "note": "existing map, no mapping flight"}
            if Path(map_path).is_file():
                road_map = load_road_map(map_path)
                follow_cfg = apply_overrides(follow_config, [f"world={world_name}"])
                terrain = load_map_terrain(map_path, follow_cfg)  # the summer terrain
                following = run_following(world, road_map, follow_cfg, out / "following",
                                          detector=detector, render_process=proc,
                                          plotter=plotter, terrain=terrain)  # fmt: skip
            else:  # the mapping flight built no map: nothing to follow
                following = {"completed": False, "stop_reason": "no_map", "time_s": 0.0}
        finally:
            if proc is not None:
                proc.close()  # before the plots draw: its core is theirs
    wall = time.perf_counter() - wall0
    sim = _sim_seconds(mapping) + float(following["time_s"])
    metrics = {
        "world": world_name,
        "mapping": mapping,
        "following": following,
        "sensors": follow_config.sensors.profile,
        "localisation": following.get("localisation", follow_config.localisation),
        "completed": bool(following["completed"]) and mapping.get("map_error", "") == "",
        "sim_s": sim,
        "wall_s": wall,
        "realtime_factor": sim / wall if wall > 0 else math.nan,
    }
    atomic_write_json(out / "metrics.json", metrics)
    return metrics


def mission_row(m: dict) -> dict:
    f, mp = m["following"], m["mapping"]
    row = {k: f.get(k, "") for k in ROW_KEYS}
    row["world"] = m["world"]
    row["map_error_mean_m"] = mp.get("centerline_error_mean_m", "")
    row["map_error_max_m"] = mp.get("centerline_error_max_m", "")
    row["map_error_aligned_mean_m"] = mp.get("centerline_error_aligned_mean_m", "")
    row["map_error_aligned_max_m"] = mp.get("centerline_error_aligned_max_m", "")
    row["completed"] = m["completed"]
    row["realtime_factor"] = m["realtime_factor"]
    return row


def aggregate_row(rows: list[dict]) -> dict:
    """Completed count; means of the rates and errors; worst of the maxima."""
    agg: dict = {"world": f"all ({len(rows)})"}
    agg["completed"] = f"{sum(bool(r['completed']) for r in rows)}/{len(rows)}"
    for k in ROW_KEYS[2:]:
        vals = np.array([r[k] for r in rows if isinstance(r.get(k), (int, float))], float)
        vals = vals[np.isfinite(vals)]
        if not len(vals):
            agg[k] = ""
        elif k in ("cross_track_max_m", "time_ratio", "map_error_max_m",
                   "map_error_aligned_max_m"):  # fmt: skip
            agg[k] = float(vals.max())
        elif k in ("min_altitude_margin_m", "in_view_rate", "detection_rate", "realtime_factor",
                   "registration_rate"):  # fmt: skip
            agg[k] = float(vals.min())
        else:
            agg[k] = float(vals.mean())
    return agg


def _safe_name(world: str) -> str:
    return world.replace(":", "_")


def _run_all(worlds: list[str], runs: list[tuple], out: Path, args, detector) -> list[dict]:
    """One mission per world and seed (``runs``: (seed, following config, mapping config));
    RUN/, RUN/<world>/ in a batch, .../seed_N/ for several seeds; their table rows."""
    rows = []
    for name in worlds:
        for seed, follow_cfg, map_cfg in runs:
            label = name if seed is None or len(runs) == 1 else f"{name} seed {seed}"
            run_dir = out if args.world else out / _safe_name(name)
            if len(runs) > 1:
                run_dir = run_dir / f"seed_{seed}"
            print(f"== mission {label} -> {run_dir}", flush=True)
            m = run_mission(name, run_dir, follow_cfg, map_cfg, args.map, detector=detector)
            rows.append({**mission_row(m), "world": label})
            print(format_table([rows[-1]]), flush=True)
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="uavguide mission", description=__doc__.split("\n")[0])
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--world", help="one world (world1..3, seed:N, road:PATH)")
    where.add_argument("--worlds", help="a batch, e.g. world1,world2,world3,seed:1..20")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--state", choices=("perception", "truth"), help="car state source")
    parser.add_argument("--video", action="store_true", help="drone-view video of following")
    parser.add_argument("--bag", action="store_true", help="ROS 2 bags (mapping/, following/)")
    parser.add_argument("--map", help="use this map.json instead of a mapping flight")
    parser.add_argument("--sensors", choices=tuple(PROFILES),
                        help="the drone's pose estimate, both flights (default sitl)")  # fmt: skip
    parser.add_argument("--seed", help="seed of every noise draw; N,M or N..M: one mission each")
    parser.add_argument("--localisation", choices=LOCALISATIONS,
                        help="winter: map (register to the summer terrain) or gnss")  # fmt: skip
    parser.add_argument("--config", help=f"following YAML (default {DEFAULT_CONFIG})")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE", help="following config override")  # fmt: skip
    parser.add_argument("--map-set", dest="map_overrides", action="append", default=[],
                        metavar="KEY=VALUE", help="mapping config override")  # fmt: skip
    parser.add_argument("--car-paint", metavar="SPEC",
                        help="the car's paint: white, black, silver, grey, red, blue, green, "
                        "yellow, orange, r,g,b in [0, 1], or world (default: red in "
                        "world1-3, the world's own in seed:N and road:PATH)")  # fmt: skip
    args = parser.parse_args(argv)
    keys = {k: v for k, v in FLAG_KEYS.items() if k != "world"}  # --world names the batch
    overrides = list(args.overrides) + flag_overrides(args, keys)
    try:
        worlds = [args.world] if args.world else expand_worlds(args.worlds)
        seeds = expand_seeds(args.seed)
        map_flags = ["bag=true"] if args.bag else []  # both flights' bags
        path = find_config(args.config, DEFAULT_CONFIG, "uavguide mission")
        # (seed, following config, mapping config) per seed: both flights' sensors alike
        runs = [(seed, load_config(FollowConfig, path,
                                   overrides + sensor_overrides(args.sensors, seed)),
                 None if args.map else mapping_config(
                     args.map_overrides + map_flags + sensor_overrides(args.sensors, seed)))
                for seed in seeds]  # fmt: skip
        from uavguide.datasets.world import check_world_name

        for name in worlds:
            check_world_name(name)  # a bad road file fails now, in one line
        if runs[0][2] is not None:
            check_segmenters(runs[0][2])  # ... and a bad road model
    except (ConfigError, ValueError, RuntimeError) as e:
        print(f"uavguide mission: {e}", file=sys.stderr)
        return 2
    try:
        detector = make_detector(runs[0][1])  # loaded once for the whole batch
        if args.map:
            load_road_map(args.map)  # fail now, not after the first world
            load_map_terrain(args.map, runs[0][1])
    except (ValueError, OSError) as e:
        print(f"uavguide mission: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    rows = _run_all(worlds, runs, out, args, detector)
    if len(rows) > 1:
        table = [*rows, aggregate_row(rows)]
        atomic_write_json(out / "summary.json", {"rows": table})
        print(format_table(table))
    print(f"wrote {out}")
    return 0 if all(r["completed"] for r in rows) else 1
