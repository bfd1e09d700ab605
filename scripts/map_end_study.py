"""The map's ends against the mapper's end settings (docs/SENSING.md, "What falls short").

    .venv/bin/python scripts/map_end_study.py --worlds seed:21 seed:22 ... \
        [--sensors gnss] [--seed 0] [--variant end_taper_m=0 --variant end_fit_m=10 ...]

Flies the mapping flight over each world once (the mission's mapping config with
``--sensors``), then rebuilds its map from the same map frames under each variant's
``MapperConfig`` overrides (the default first) and scores its end as the following sees
it: the map fitted rigidly to the true road over the 40 m before its last 5 m (the winter
drone registers to the map locally, so its absolute offset does not matter), then the
largest lateral offset of the map over the road's last 5 m (map points past the true end
are left out: the following scores none). Prints one row per world and variant and, per
variant, the worlds within ``--good-m``.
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


def end_offset(centerline: np.ndarray, world) -> float:
    """Largest |lateral| [m] of the map over the road's last ``END_M``, after a rigid fit
    of the map's ``FIT_M`` before its last ``END_M`` to the true road."""
    c = np.asarray(centerline, float)[:, :2]
    truth = world.centerline[:, :2]
    R, t = rigid_fit_2d(c, truth)
    a = c @ R.T + t
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(a, axis=0), axis=1))])
    near = (arc > arc[-1] - END_M - FIT_M) & (arc < arc[-1] - END_M)
    R2, t2 = rigid_fit_2d(a[near], truth)
    a = a @ R2.T + t2
    s, lateral = world.project_to_road(a[:, 0], a[:, 1])
    last = (s > world.length - END_M) & (s < world.length - 1e-6)
    return float(np.abs(lateral[last]).max()) if last.any() else float("nan")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--worlds", nargs="+", required=True)
    p.add_argument("--sensors", default="gnss")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--variant", action="append", default=[],
                   help="MapperConfig overrides, comma-separated (repeatable)")  # fmt: skip
    p.add_argument("--good-m", type=float, default=0.15)
    args = p.parse_args(argv)
    variants = ["", *args.variant]
    cfg = mapping_config([f"sensors.profile={args.sensors}", f"sensors.seed={args.seed}",
                          f"seed={args.seed}", "progress=false", "plot=false"])  # fmt: skip
    scores: dict[str, list[float]] = {v: [] for v in variants}
    for name in args.worlds:
        world = load_world(name)
        res = fly(world, dataclasses.replace(cfg, world=name))
        for v in variants:
            mcfg = apply_overrides(cfg.mapper, [kv for kv in v.split(",") if kv])
            road_map = build_map(res["mapper"].with_config(mcfg), res["launch_xy"],
                                 res["end_point"])  # fmt: skip
            e = end_offset(road_map.centerline, world)
            scores[v].append(e)
            print(f"{name:10s} {v or 'default':28s} last {END_M:g} m: {e:.3f} m", flush=True)
    for v, es in scores.items():
        good = sum(e <= args.good_m for e in es)
        print(f"{v or 'default':28s} within {args.good_m:g} m: {good} of {len(es)}; "
              f"others {', '.join(f'{e:.2f}' for e in es if e > args.good_m)} m")  # fmt: skip


if __name__ == "__main__":
    main()
