"""``uavguide map``: fly the summer mapping flight over one world or a batch.

``uavguide map --world W --out RUN [--worlds world1,world2,seed:1..20]
[--segmenter plane|learned] [--sensors ideal|sitl|gnss] [--seed N]
[--config configs/mapping.yaml] [--set key=value ...]``

Outputs in RUN: ``map.json`` (``perception.road.mapper.save_map``), ``terrain.npz`` (the
terrain the flight saw, in the map's frame: ``perception.terrain``), ``metrics.json``
(``pipeline.mapping.metrics``), ``map.png`` (the map over the true road, coloured by
error, and the drone's path), ``flight.csv``, ``config.yaml``, ``log.txt``. A batch
writes one RUN/<world>/ each and RUN/summary.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import time
from pathlib import Path

from uavguide.config import ConfigError, atomic_write_json, find_config, load_config, save_yaml
from uavguide.datasets.sensors import PROFILES
from uavguide.perception.road.map_file import save_map
from uavguide.perception.terrain import save_terrain
from uavguide.pipeline.bag_export import write_mapping_bag
from uavguide.pipeline.mapping.config import SEGMENTERS, MappingConfig, check_segmenters
from uavguide.pipeline.mapping.flight import fly
from uavguide.pipeline.mapping.map_frames import build_map
from uavguide.pipeline.mapping.metrics import (
    FLIGHT_COLUMNS,
    SUMMARY_KEYS,
    aggregate_row,
    flight_metrics,
    fmt,
    summary_row,
    with_true_heights,
    write_flight_csv,
)
from uavguide.pipeline.report import Plotter, format_table, map_plot_args, plot_map

log = logging.getLogger(__name__)

TERRAIN_FILE = "terrain.npz"  # beside map.json: the terrain the summer flight saw

DEFAULT_CONFIG = Path("configs/mapping.yaml")


class _RunLog:
    """Attach a FileHandler (RUN/log.txt) to the uavguide loggers for one run."""

    def __init__(self, path: Path):
        self.path = path
        self.handler = None
        self._old_level = logging.NOTSET

    def __enter__(self):
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.handler = logging.FileHandler(self.path, mode="w", encoding="utf-8")
        self.handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: "
                                                    "%(message)s"))  # fmt: skip
        self.handler.setLevel(logging.INFO)
        root = logging.getLogger("uavguide")
        self._old_level = root.level
        if root.getEffectiveLevel() > logging.INFO:
            root.setLevel(logging.INFO)
        root.addHandler(self.handler)
        return self

    def __exit__(self, *exc):
        root = logging.getLogger("uavguide")
        root.removeHandler(self.handler)
        root.setLevel(self._old_level)
        self.handler.close()
        return False


def sensor_overrides(profile: str | None, seed: int | None) -> list[str]:
    """``--set`` overrides of ``--sensors`` and ``--seed`` (the seed seeds the depth noise
    and the pose estimate's errors alike), for the mapping and following configs."""
    out = [] if profile is None else [f"sensors.profile={profile}"]
    return out if seed is None else [*out, f"seed={seed}", f"sensors.seed={seed}"]


def _world(world_or_name):
    if isinstance(world_or_name, str):
        from uavguide.datasets import world as world_module  # looked up at call time

        return world_module.load_world(world_or_name)
    return world_or_name


def run_mapping(world_name_or_world, out_dir, config: MappingConfig | None = None,
                segmenter=None, start_offset=(0.0, 0.0), render_process=None,
                plotter: Plotter | None = None) -> dict:  # fmt: skip
    """Fly, build and save the map, score it; writes RUN/* and returns the metrics.
    ``plotter`` (``report.Plotter``) draws map.png (a mission's at its end, beside its
    other plots); None: drawn here before returning."""
    cfg = config if config is not None else MappingConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    wall0 = time.perf_counter()
    with _RunLog(out / "log.txt"):
        world = _world(world_name_or_world)
        if isinstance(world_name_or_world, str):
            cfg = dataclasses.replace(cfg, world=world_name_or_world)
        else:
            cfg = dataclasses.replace(cfg, world=world.name)
        save_yaml(out / "config.yaml", cfg)
        log.info("mapping flight over %s (%.0f m), segmenter %s", world.name, world.length,
                 cfg.segmenter)  # fmt: skip
        t_world = time.perf_counter() - wall0
        res = fly(world, cfg, segmenter=segmenter, start_offset=start_offset,
                  render_process=render_process)  # fmt: skip
        res["rows"] = with_true_heights(res["rows"], world)  # scoring: truth from here on
        t0 = time.perf_counter()
        road_map, build_error = None, ""
        try:
            road_map = build_map(res["mapper"], res["launch_xy"], res["end_point"],
                                 res["measured_end"])  # fmt: skip
            save_terrain(out / TERRAIN_FILE, res["terrain"].build())  # first: a map has one
            save_map(out / "map.json", road_map)
        except ValueError as e:
            build_error = str(e)
            log.error("no map: %s", e)
        build_s = time.perf_counter() - t0 + res["add_s"]
        metrics = flight_metrics(world, cfg, res, road_map, build_error, build_s, t_world)
        rows = res["rows"]
        write_flight_csv(out / "flight.csv", rows)
        if res["recorder"] is not None:
            t_bag = time.perf_counter()
            centerline = None if road_map is None else road_map.centerline
            write_mapping_bag(out / "bag", res["recorder"], rows, FLIGHT_COLUMNS, centerline,
                              world.centerline)  # fmt: skip
            metrics["bag_write_s"] = time.perf_counter() - t_bag
        if cfg.plot:
            title = (f"{world.name}: map error mean {fmt(metrics['centerline_error_mean_m'])} m,"
                     f" max {fmt(metrics['centerline_error_max_m'])} m, coverage "
                     f"{fmt(metrics['coverage'])}")  # fmt: skip
            args = map_plot_args(world, road_map, rows[:, 1:3] if len(rows) else rows, title)
            (plotter or Plotter()).submit(plot_map, out / "map.png", *args)
        metrics["total_wall_s"] = time.perf_counter() - wall0
        atomic_write_json(out / "metrics.json", metrics)
        log.info("metrics: %s", {k: metrics[k] for k in SUMMARY_KEYS if k in metrics})
    return metrics


def _safe_name(world: str) -> str:
    return world.replace(":", "_")


def run_batch(worlds: list[str], out_dir, cfg: MappingConfig) -> dict:
    """One flight per world in RUN/<world>/; RUN/summary.json with a row each + aggregate."""
    out = Path(out_dir)
    rows = []
    for name in worlds:
        print(f"== map {name} -> {out / _safe_name(name)}", flush=True)
        try:
            m = run_mapping(name, out / _safe_name(name), cfg)
            rows.append(summary_row(m))
        except Exception as e:  # one bad world must not lose the batch's other rows
            log.exception("mapping %s failed", name)
            rows.append({"world": name, "completed": False, "error": str(e)})
        print(format_table([rows[-1]]), flush=True)
    agg = aggregate_row(rows)
    summary = {"rows": [*rows, agg], "config": dataclasses.asdict(cfg)}
    atomic_write_json(out / "summary.json", summary)
    print()
    print(format_table([*rows, agg]))
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="uavguide map", description="Summer mapping flight: map a road from depth."
    )
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--world", help="world (world1..3, seed:N, road:PATH); default from config")
    where.add_argument("--worlds", help="a batch, e.g. world1,world2,world3,seed:1..20")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--segmenter", choices=SEGMENTERS, help="road segmenter")
    parser.add_argument("--sensors", choices=tuple(PROFILES),
                        help="the drone's pose estimate (default sitl)")  # fmt: skip
    parser.add_argument("--seed", type=int, help="seed of every noise draw (depth, pose)")
    parser.add_argument("--bag", action="store_true", help="write RUN/bag/, a ROS 2 bag (MCAP)")
    parser.add_argument("--config", default=None,
                        help=f"YAML config (default {DEFAULT_CONFIG} if present)")  # fmt: skip
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE", help="config override (repeatable)")  # fmt: skip
    args = parser.parse_args(argv)
    overrides = list(args.overrides)
    if args.world:
        overrides.append(f"world={args.world}")
    if args.segmenter:
        overrides.append(f"segmenter={args.segmenter}")
    if args.bag:
        overrides.append("bag=true")
    overrides += sensor_overrides(args.sensors, args.seed)
    path = find_config(args.config, DEFAULT_CONFIG, "uavguide map")
    try:
        cfg = load_config(MappingConfig, path, overrides)
        worlds = None
        if args.worlds:
            from uavguide.pipeline.mission import expand_worlds

            worlds = expand_worlds(args.worlds)
            cfg = dataclasses.replace(cfg, progress=False)
        check_segmenters(cfg)  # fail now, with a clear message, not inside the loop
        from uavguide.datasets import world as world_module

        for name in worlds or [cfg.world]:
            world_module.check_world_name(name)  # a bad road file fails now, in one line
    except (ConfigError, ValueError, RuntimeError) as e:
        print(f"uavguide map: {e}", file=sys.stderr)
        return 2
    if not logging.getLogger().handlers:  # the console shows warnings; RUN/log.txt all
        console = logging.StreamHandler()
        console.setLevel(logging.WARNING)
        console.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
        logging.getLogger().addHandler(console)
    if worlds is not None:
        summary = run_batch(worlds, args.out, cfg)
        print(f"wrote {Path(args.out) / 'summary.json'}")
        return 0 if all(r.get("completed") is True for r in summary["rows"][:-1]) else 1
    metrics = run_mapping(cfg.world, args.out, cfg)
    print(format_table([summary_row(metrics)]))
    t = metrics["tick_ms"]
    print("tick ms: " + ", ".join(f"{k} {v:.1f}" for k, v in t.items()))
    print(f"wrote {Path(args.out) / 'metrics.json'}")
    return 0 if metrics["completed"] else 1


if __name__ == "__main__":
    sys.exit(main())
