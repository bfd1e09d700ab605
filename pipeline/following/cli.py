"""``uavguide follow``: one winter following run on a saved summer map.

``uavguide follow --world W --map RUN/map.json --out RUN2 [--state perception|truth]
[--video] [--sensors ideal|sitl|gnss] [--seed N] [--localisation map|gnss]
[--config configs/following.yaml] [--set key=value ...]``

With ``--localisation map`` (the default) the summer terrain beside the map
(``RUN/terrain.npz``) is read too.

writes ``RUN2/{metrics.json, log.csv, config.yaml, trajectory.png, timeseries.png
[, video.mp4]}`` (``pipeline.following.metrics`` describes the metrics).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from uavguide.config import (
    ConfigError,
    UsageError,
    atomic_write_json,
    find_config,
    flag_overrides,
    load_config,
    repo_path,
    save_yaml,
)
from uavguide.datasets.sensors import PROFILES
from uavguide.pipeline.bag_export import CameraRecorder, write_following_bag
from uavguide.pipeline.following.config import DEFAULT_CONFIG, FollowConfig
from uavguide.pipeline.following.loop import FollowLoop
from uavguide.pipeline.following.metrics import score_run, summary_row
from uavguide.pipeline.following.navigation import LOCALISATIONS, REGISTRATION_COLUMNS
from uavguide.pipeline.mapping.cli import sensor_overrides

# command-line flags -> FollowConfig keys (``mission`` shares them)
FLAG_KEYS = {"car_paint": "car_paint", "world": "world", "state": "state", "video": "video",
             "bag": "bag", "localisation": "localisation"}  # fmt: skip


def load_road_map(path: str | Path):
    """``perception.mapping.load_map`` (validated); imported lazily (another module)."""
    from uavguide.perception.road.map_file import load_map

    return load_map(path)


def check_map_start(road_map, world, allow: bool) -> None:
    """Refuse (a UsageError, exit 2) a map whose start is not the launch pad where the
    drone and car are set down (``map_file.start_mismatch``): a map of another road would
    be driven off the road. ``allow`` (``--allow-foreign-map``) only warns."""
    from uavguide.perception.road.map_file import start_mismatch

    why = start_mismatch(road_map, world.start_pose)
    if why is None:
        return
    if not allow:
        raise UsageError(f"{why}: a map of another road? Map this one (`uavguide map --world "
                         f"{world.name}`) or pass --allow-foreign-map")  # fmt: skip
    print(f"uavguide follow: warning: {why} (--allow-foreign-map)", file=sys.stderr)


def make_detector(cfg: FollowConfig):
    """The frame detector of perception mode (clear error if the model is missing):
    the ONNX model, or a seed baseline (``method``; axis-only headings)."""
    if cfg.state != "perception":
        return None
    from uavguide.perception.detection.factory import make_frame_detector

    if cfg.method == "seed-contour":
        return make_frame_detector("seed-contour", None)
    path = repo_path(cfg.detector)  # the default models/ works from any folder
    if not path.is_file():
        raise FileNotFoundError(
            f"detector model {path} does not exist: train and export one (`uavguide train`, "
            "`uavguide export`), use --set method=seed-contour, or run with --state truth"
        )
    return make_frame_detector(cfg.method, path, threads=cfg.detector_threads,
                               refine=cfg.refine_heading)  # fmt: skip


def load_map_terrain(map_path: str | Path, config: FollowConfig):
    """The summer terrain beside ``map_path`` (terrain.npz) when the run registers to it
    (``localisation="map"`` with sensors other than ``ideal``), else None; a missing or
    bad file is an error naming it."""
    from uavguide.datasets.sensors import profile

    if config.localisation != "map" or profile(config.sensors.profile).exact:
        return None
    from uavguide.perception.terrain import load_terrain

    path = Path(map_path).parent / "terrain.npz"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no summer terrain beside the map (map it again with "
                                "`uavguide map`, or follow with --localisation gnss)")  # fmt: skip
    return load_terrain(path)


def run_following(world, road_map, config: FollowConfig, out_dir, detector=None,
                  render_process=None, plotter=None, terrain=None) -> dict:  # fmt: skip
    """One following run on ``road_map``; writes RUN2/{metrics.json, log.csv, config.yaml,
    trajectory.png, timeseries.png[, video.mp4]} and returns the metrics. ``plotter``
    (``report.Plotter``) draws both plots (a mission's at its end, when the caller closes
    it); None: drawn here before returning. ``terrain``: the summer terrain beside the
    map (``load_map_terrain``), for ``localisation="map"``."""
    from uavguide.pipeline import report

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if detector is None:
        detector = make_detector(config)
    video = None
    if config.video:
        video = report.VideoWriter(
            out / "video.mp4", config.camera_hz, (config.width, config.height)
        )
    recorder = CameraRecorder() if config.bag else None
    try:
        loop = None
        loop = FollowLoop(world, road_map, config, detector=detector, video=video,
                          recorder=recorder, render_process=render_process,
                          terrain=terrain)  # fmt: skip
        setup_s = time.perf_counter() - t0
        raw = loop.run()
    except BaseException:
        if loop is not None:
            loop.close()
        if video is not None:
            video.abort()
        raise
    if video is not None:
        video.close()
    metrics, log = score_run(world, loop, raw)
    metrics["setup_s"] = setup_s
    save_yaml(out / "config.yaml", config)
    report.write_csv(out / "log.csv", log)
    if len(raw["registrations"]):
        regs = raw["registrations"]
        report.write_csv(out / "registrations.csv",
                         {k: regs[:, i] for i, k in enumerate(REGISTRATION_COLUMNS)})  # fmt: skip
    if recorder is not None:
        t_bag = time.perf_counter()
        write_following_bag(out / "bag", recorder, log, loop.map_xyz, world.centerline)
        metrics["bag_write_s"] = time.perf_counter() - t_bag
    status = "completed" if metrics["completed"] else f"NOT completed ({raw['stop_reason']})"
    title = (
        f"{world.name} ({config.state}): {status} in {metrics['time_s']:.1f} s, cross-track "
        f"rms {metrics['cross_track_rms_m']:.3f} m max {metrics['cross_track_max_m']:.3f} m"
    )
    car_xy = np.column_stack([log["x"], log["y"]])
    plotter = plotter or report.Plotter()
    plotter.submit(report.plot_trajectory, out / "trajectory.png", world.centerline,
                   loop.map_xyz, car_xy, log["cross_track"], title,
                   np.column_stack([log["drone_x"], log["drone_y"]]))  # fmt: skip
    plotter.submit(report.plot_timeseries, out / "timeseries.png", log, title)
    atomic_write_json(out / "metrics.json", metrics)
    return metrics


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="uavguide follow", description="Winter following: drive the car on a summer map."
    )
    parser.add_argument("--world", help="world (world1..3, seed:N, road:PATH); default from config")
    parser.add_argument("--map", required=True, help="RUN/map.json from `uavguide map`")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--state", choices=("perception", "truth"), help="car state source")
    parser.add_argument("--video", action="store_true", help="write video.mp4 of the drone view")
    parser.add_argument("--bag", action="store_true", help="write RUN/bag/, a ROS 2 bag (MCAP)")
    parser.add_argument("--sensors", choices=tuple(PROFILES),
                        help="the drone's pose estimate (default sitl)")  # fmt: skip
    parser.add_argument("--seed", type=int, help="seed of every noise draw (depth, pose)")
    parser.add_argument("--localisation", choices=LOCALISATIONS,
                        help="map: register to the summer terrain (default); gnss: no")  # fmt: skip
    parser.add_argument("--config", default=None,
                        help=f"YAML config (default {DEFAULT_CONFIG} if present)")  # fmt: skip
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE", help="config override (repeatable)")  # fmt: skip
    parser.add_argument("--allow-foreign-map", action="store_true",
                        help="drive a map whose start is not at the launch pad")  # fmt: skip
    parser.add_argument("--car-paint", metavar="SPEC",
                        help="the car's paint: white, black, silver, grey, red, blue, green, "
                        "yellow, orange, r,g,b in [0, 1], or world (default: red in "
                        "world1-3, the world's own in seed:N and road:PATH)")  # fmt: skip
    args = parser.parse_args(argv)
    overrides = list(args.overrides) + flag_overrides(args, FLAG_KEYS)
    overrides += sensor_overrides(args.sensors, args.seed)
    path = find_config(args.config, DEFAULT_CONFIG, "uavguide follow")
    try:
        cfg = load_config(FollowConfig, path, overrides)
    except ConfigError as e:
        print(f"uavguide follow: {e}", file=sys.stderr)
        return 2
    from uavguide.datasets.world import load_world
    from uavguide.pipeline.report import format_table

    try:
        world = load_world(cfg.world)
        road_map = load_road_map(args.map)
        check_map_start(road_map, world, args.allow_foreign_map)
        terrain = load_map_terrain(args.map, cfg)
        detector = make_detector(cfg)
    except (ValueError, OSError) as e:  # MapError is a ValueError; a missing model an OSError
        print(f"uavguide follow: {e}", file=sys.stderr)
        return 2
    metrics = run_following(world, road_map, cfg, args.out, detector=detector, terrain=terrain)
    print(format_table([summary_row(metrics)]))
    print(f"wrote {args.out}/metrics.json")
    return 0 if metrics["completed"] else 1
