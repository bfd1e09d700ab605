"""The map's ends against the mapper's end settings (docs/SENSING.md, "The road's end").

    .venv/bin/python scripts/map_end_study.py --worlds seed:21 seed:22 ... \
        [--sensors gnss] [--seed 0] [--variant end_taper_m=0 --variant end_fit_m=10 ...] \
        [--set map_edge_max_angle_deg=30] [--sections]

Flies the mapping flight over each world once (the mission's mapping config with
``--sensors``), then rebuilds its map from the same map frames under each variant's
``MapperConfig`` overrides (the default first) and scores its end as the following sees
it: the map fitted rigidly to the true road over the 40 m before its last 5 m (the winter
drone registers to the map locally, so its absolute offset does not matter), then the
largest lateral offset of the map over the road's last 5 m (map points past the true end
are left out: the following scores none). Prints one row per world and variant and, per
variant, the worlds within ``--good-m``. With ``--set map_end_edge=true`` each world also
gets the map built from the same frames without the end edges.

Each world's row also names how far its true road turns over its last 10 m (the maps'
worst ends are roads that end in a bend), and with ``--sections`` the median lateral
offset of the map frames' section midpoints (plane and fill, in the same local fit) by
their distance before the true end: the sections of the last metres are the ones to
look at (docs/SENSING.md, "The road's end").
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from uavguide.config import apply_overrides
from uavguide.datasets.world import load_world
from uavguide.pipeline.mapping.flight import fly
from uavguide.pipeline.mapping.map_frames import build_map
from uavguide.pipeline.mapping.metrics import rigid_fit_2d
from uavguide.pipeline.mission import mapping_config

END_M = 5.0  # [m] the road's last stretch scored
FIT_M = 40.0  # [m] the stretch before it that the map is fitted on
TURN_M = 10.0  # [m] the true road's turn over its last this many metres is printed
BINS_M = ((0.0, 1.0), (1.0, 2.0), (2.0, 3.0), (3.0, 5.0), (5.0, 8.0), (8.0, 12.0))


def local_fit(centerline: np.ndarray, world):
    """The map's xy (N, 2) -> the true road's frame: a rigid fit of the whole map, then of
    its ``FIT_M`` before its last ``END_M`` (as the winter drone registers to it, locally)."""
    c = np.asarray(centerline, float)[:, :2]
    truth = world.centerline[:, :2]
    R, t = rigid_fit_2d(c, truth)
    a = c @ R.T + t
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(a, axis=0), axis=1))])
    near = (arc > arc[-1] - END_M - FIT_M) & (arc < arc[-1] - END_M)
    R2, t2 = rigid_fit_2d(a[near], truth)
    return lambda p: (np.asarray(p, float)[..., :2] @ R.T + t) @ R2.T + t2


def end_offset(centerline: np.ndarray, world) -> float:
    """Largest |lateral| [m] of the map over the road's last ``END_M``, after
    ``local_fit``."""
    a = local_fit(centerline, world)(centerline)
    s, lateral = world.project_to_road(a[:, 0], a[:, 1])
    last = (s > world.length - END_M) & (s < world.length - 1e-6)
    return float(np.abs(lateral[last]).max()) if last.any() else float("nan")


def end_turn_deg(world) -> float:
    """How far [deg] the true road turns over its last ``TURN_M`` (signed, left +)."""
    c = world.centerline[:, :2]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))])
    heading = np.unwrap(np.arctan2(np.diff(c[:, 1]), np.diff(c[:, 0])))
    return float(np.degrees(heading[-1] - heading[np.searchsorted(s, s[-1] - TURN_M)]))


def section_offsets(mapper, centerline: np.ndarray, world) -> dict[str, list]:
    """Per source ("plane", "fill"): (median |lateral| [m], count) of the map frames'
    section midpoints in each ``BINS_M`` bin of distance before the true end, in the
    map's ``local_fit``; None where a bin has none."""
    to_truth = local_fit(centerline, world)
    out = {}
    for name, field in (("plane", "center"), ("fill", "fill_center")):
        pts = [getattr(f, field) for f in mapper._frames if len(getattr(f, field))]
        if not pts:
            out[name] = [None] * len(BINS_M)
            continue
        a = to_truth(np.concatenate(pts))
        s, lateral = world.project_to_road(a[:, 0], a[:, 1])
        before = world.length - s
        out[name] = []
        for lo, hi in BINS_M:
            q = (before >= lo) & (before < hi) & (s < world.length - 1e-6)
            out[name].append((float(np.median(np.abs(lateral[q]))), int(q.sum())) if q.any()
                             else None)  # fmt: skip
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--worlds", nargs="+", required=True)
    p.add_argument("--sensors", default="gnss")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="mapping config overrides for the flights (repeatable)")  # fmt: skip
    p.add_argument("--variant", action="append", default=[],
                   help="MapperConfig overrides, comma-separated (repeatable)")  # fmt: skip
    p.add_argument("--good-m", type=float, default=0.15)
    p.add_argument("--sections", action="store_true",
                   help="the section midpoints' offsets by distance before the end")  # fmt: skip
    args = p.parse_args(argv)
    variants = ["", *args.variant]
    base = [f"sensors.profile={args.sensors}", f"sensors.seed={args.seed}", f"seed={args.seed}",
            "progress=false", "plot=false"]  # fmt: skip
    cfg = mapping_config([*base, *args.set])
    scores: dict[str, list[float]] = {v: [] for v in variants}
    for name in args.worlds:
        world = load_world(name)
        res = fly(world, dataclasses.replace(cfg, world=name))
        print(f"{name:10s} the true road turns {end_turn_deg(world):+.0f} deg over its last "
              f"{TURN_M:g} m", flush=True)  # fmt: skip
        for v in variants:
            mcfg = apply_overrides(cfg.mapper, [kv for kv in v.split(",") if kv])
            road_map = build_map(res["mapper"].with_config(mcfg), res["launch_xy"],
                                 res["end_point"], res["measured_end"])  # fmt: skip
            e = end_offset(road_map.centerline, world)
            scores[v].append(e)
            print(f"{name:10s} {v or 'default':28s} last {END_M:g} m: {e:.3f} m", flush=True)
            if args.sections and not v:
                for src, cells in section_offsets(res["mapper"], road_map.centerline,
                                                  world).items():  # fmt: skip
                    text = " ".join(
                        f"{lo:g}-{hi:g} m: " + ("-" if c is None else f"{c[0]:.2f} ({c[1]})")
                        for (lo, hi), c in zip(BINS_M, cells, strict=True)
                    )
                    print(f"{'':10s} {src} sections, median |lateral| before the end: {text}")
        if res["end_edges"] is not None:  # the same flight's map without its end edges
            road_map = build_map(res["mapper"], res["launch_xy"], res["end_point"])
            e = end_offset(road_map.centerline, world)
            scores.setdefault("without end edges", []).append(e)
            print(f"{name:10s} {'without end edges':28s} last {END_M:g} m: {e:.3f} m",
                  flush=True)  # fmt: skip
    for v, es in scores.items():
        good = sum(e <= args.good_m for e in es)
        print(f"{v or 'default':28s} within {args.good_m:g} m: {good} of {len(es)}; "
              f"within 0.3 / 0.5 m: {sum(e <= 0.3 for e in es)} / {sum(e <= 0.5 for e in es)}; "
              f"mean {np.nanmean(es):.2f} m; "
              f"others {', '.join(f'{e:.2f}' for e in es if e > args.good_m)} m")  # fmt: skip


if __name__ == "__main__":
    main()
