"""Road segmentation and the summer mapping flight.

``run(quick=False) -> list[dict]``: first, segmentation rows (one per segmenter and
resolution): frames rendered 17 m above the TRUE road every ``step_m`` of the named
worlds, with the drone's yaw off the road's by up to 30 deg and up to 2 m sideways (the
poses are truth: this is a benchmark, not the loop), scored against the rendered semantic
mask. Then one row per mapping flight (``pipeline.mapping``'s ``run_mapping``, default
config), with the per-tick split of wall time.

Run: ``.venv/bin/python -m benchmarks.run --only bench_road [--quick]``.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

NOTE = (
    "Segmentation rows: frames 17 m above the true road (yaw off by up to 30 deg, up to 2 m "
    "sideways), IoU of the road mask vs the rendered truth mask, ms = wall time of segment() "
    "per frame (median / p95); 'end edge': end_edge() on the learned (fill) mask, as the map "
    "worker runs it on every map frame, edge_share = frames with an end edge; 'binned 2x2': "
    "the frames read out binned (Renderer.render("
    "binning=2), as the mapping flight renders its frames on straight road). Mapping rows: "
    "the whole closed-loop flight (render + segment + "
    "map + control at 10 Hz, 320x240), errors of the map's centre line vs the true one "
    "(symmetric, perception.road.map_errors.centerline_errors), coverage = share of the true line "
    "within 1 m of the map. realtime = simulated s / wall s of the loop; realtime_cpu = "
    "simulated s / CPU s of the process (the machine is shared: wall time counts others' "
    "work too). Bars: IoU >= 0.95 and <= 10 ms a frame; map error mean <= 0.2 m, max <= 0.6 "
    "m, coverage 1.0; realtime >= 5."
)


def _frames(world_names, step_m: float, width: int, height: int, seed: int = 0,
            binning: int = 1):  # fmt: skip
    """(world, Frame) pairs along the true road, with depth and the truth mask
    (``binning``: ``Renderer.render``'s, as the mapping flight renders most frames)."""
    from uavguide.datasets.render import RenderConfig, Renderer
    from uavguide.datasets.sampling import poses_along_road
    from uavguide.datasets.world import load_world

    rng = np.random.default_rng(seed)
    for name in world_names:
        world = load_world(name)
        renderer = Renderer(world, RenderConfig(width=width, height=height))
        for pose in poses_along_road(world, step_m, rng):
            yield name, renderer.render(pose, rng, outputs=("depth", "rgb", "mask"),
                                        binning=binning)  # fmt: skip


def _segmenters() -> list[tuple[str, object]]:
    from uavguide.perception.road.plane_segmenter import RoadPlaneConfig, RoadPlaneSegmenter
    from uavguide.pipeline.mapping.config import MappingConfig, make_segmenter

    out = [("plane", RoadPlaneSegmenter(RoadPlaneConfig()))]
    try:
        out.append(("learned", make_segmenter(MappingConfig(segmenter="learned"))))
    except RuntimeError as e:  # no model file
        print(f"bench_road: learned segmenter skipped ({e})")
    return out


def time_plane_segmenter(frames, config=None, repeats: int = 1) -> dict:
    """Time ``RoadPlaneSegmenter.segment`` (``config``: a ``RoadPlaneConfig``, default
    when None) on frames: objects with .depth, .K, .T_world_cam or tuples
    (depth, K[, T_world_cam]). Returns ms statistics, ok share and resolution."""
    from uavguide.perception.road.plane_segmenter import RoadPlaneConfig, RoadPlaneSegmenter

    seg = RoadPlaneSegmenter(config or RoadPlaneConfig())
    items = []
    for f in frames:
        if isinstance(f, (tuple, list)):
            items.append((f[0], f[1], f[2] if len(f) > 2 else None))
        else:
            items.append((f.depth, f.K, getattr(f, "T_world_cam", None)))
    if not items:
        raise ValueError("time_plane_segmenter needs at least one frame")
    seg.segment(*items[0])  # warm-up: ray cache, Open3D start-up
    times, oks = [], []
    for _ in range(max(1, repeats)):
        for depth, K, T in items:
            t0 = time.perf_counter()
            r = seg.segment(depth, K, T)
            times.append((time.perf_counter() - t0) * 1e3)
            oks.append(r.ok)
    ts = np.asarray(times)
    h, w = np.asarray(items[0][0]).shape
    return {
        "frames": len(items),
        "runs": len(ts),
        "resolution": f"{w}x{h}",
        "mean_ms": float(ts.mean()),
        "median_ms": float(np.median(ts)),
        "p95_ms": float(np.percentile(ts, 95)),
        "max_ms": float(ts.max()),
        "ok_share": float(np.mean(oks)),
    }


def segmentation_rows(worlds, step_m: float, sizes) -> list[dict]:
    from uavguide.perception.road.end_edge import end_edge
    from uavguide.rules import SEM_ROAD

    rows = []
    for width, height, *b in sizes:  # (width, height[, binning])
        binning = b[0] if b else 1
        frames = list(_frames(worlds, step_m, width, height, binning=binning))
        for label, seg in _segmenters():
            f0 = frames[0][1]
            seg.segment(f0.depth, f0.K, f0.T_world_cam, rgb=f0.rgb)  # warm-up
            ious, ms, oks, edge_ms, edges = [], [], [], [], 0
            for _, f in frames:
                t0 = time.perf_counter()
                r = seg.segment(f.depth, f.K, f.T_world_cam, rgb=f.rgb)
                ms.append((time.perf_counter() - t0) * 1e3)
                if label == "learned":  # the map worker's end edge on the fill mask
                    t0 = time.perf_counter()
                    edges += end_edge(r, f.K) is not None
                    edge_ms.append((time.perf_counter() - t0) * 1e3)
                truth = f.mask == SEM_ROAD
                union = (r.mask | truth).sum()
                ious.append(float((r.mask & truth).sum() / union) if union else 1.0)
                oks.append(bool(r.ok))
            rows.append({
                "what": f"segment {label}",
                "size": f"{width}x{height}" + (f" binned {binning}x{binning}" if b else ""),
                "worlds": ",".join(worlds),
                "frames": len(frames),
                "iou_mean": float(np.mean(ious)),
                "iou_p10": float(np.percentile(ious, 10)),
                "ok_share": float(np.mean(oks)),
                "ms_median": float(np.median(ms)),
                "ms_p95": float(np.percentile(ms, 95)),
            })  # fmt: skip
            if edge_ms:
                rows.append({
                    "what": f"end edge on the {label} mask",
                    "size": rows[-1]["size"],
                    "worlds": ",".join(worlds),
                    "frames": len(frames),
                    "edge_share": edges / len(frames),
                    "ms_median": float(np.median(edge_ms)),
                    "ms_p95": float(np.percentile(edge_ms, 95)),
                })  # fmt: skip
    return rows


def mapping_rows(worlds, out_dir: Path) -> list[dict]:
    from uavguide.pipeline.mapping.cli import run_mapping
    from uavguide.pipeline.mapping.config import MappingConfig

    rows = []
    for name in worlds:
        cfg = MappingConfig(progress=False)
        m = run_mapping(name, out_dir / name.replace(":", "_"), cfg)
        t = m["tick_ms"]
        rows.append({
            "what": "mapping flight",
            "world": name,
            "length_m": m["road_length_m"],
            "completed": m["completed"],
            "err_mean_m": m["centerline_error_mean_m"],
            "err_max_m": m["centerline_error_max_m"],
            "err_rms_m": m["centerline_error_rms_m"],
            "coverage": m["coverage"],
            "iou": m["road_iou_mean"],
            "lost": m["lost_events"],
            "flight_s": m["flight_time_s"],
            "realtime": m["realtime_factor"],
            "realtime_cpu": m["realtime_factor_cpu"],
            **{f"{k}_ms": v for k, v in t.items()},
        })  # fmt: skip
    return rows


def run(quick: bool = False, out_dir: str | Path | None = None) -> list[dict]:
    worlds = ["world1"] if quick else ["world1", "world2", "world3"]
    sizes = [(320, 240), (320, 240, 2)] if quick else [(320, 240), (320, 240, 2), (640, 480)]
    base = Path(out_dir) if out_dir else Path(tempfile.mkdtemp(prefix="bench_road_"))
    rows = segmentation_rows(worlds, 25.0 if quick else 10.0, sizes)
    return rows + mapping_rows(worlds, base)
