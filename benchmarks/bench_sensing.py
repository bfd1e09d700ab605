"""Sensing as on a real drone: whole missions with a noisy pose in both flights.

``run(quick=False) -> list[dict]``: one row per (world, sensors, localisation): the summer
mapping flight and the winter following on its map (``pipeline.mission.run_mission``),
both flights with the ``gnss`` profile (1 m an axis, tau 60 s, each flight its own
errors), the winter drone localised against the summer terrain (``map``) or on its
GNSS/INS alone (``gnss``, the ablation). The default run is world1 only (about 4 min on
2 cores); the issue's table (world1-3, seeds, and ``ideal`` beside) is the hand-run batch
in docs/SENSING.md, with its commands.

Run: ``.venv/bin/python -m benchmarks.run --only bench_sensing [--quick]``.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from uavguide.config import apply_overrides
from uavguide.pipeline.following.config import FollowConfig
from uavguide.pipeline.mission import mapping_config, run_mission

NOTE = (
    "Whole missions (summer mapping + winter following, perception in the loop) with the "
    "drone's pose from its GNSS/INS estimate (docs/SENSING.md). map_err: the map's centre "
    "line against the true road (absolute; aligned: after the best rigid 2D fit). "
    "drone_err: the drone's position estimate against the truth in the map's frame. "
    "reg_rate: share of registrations (every 5th camera frame) accepted; reg_ms: one "
    "registration's wall time. realtime: the mission's sim s / wall s. Bars (issue 26): "
    "xt_rms <= 0.15 m, xt_max <= 0.5 m, time_ratio <= 1.10, realtime >= 5."
)


def _variants(quick: bool) -> list[tuple[str, str]]:
    """(sensors, localisation) pairs."""
    return [("gnss", "map")] if quick else [("gnss", "map"), ("gnss", "gnss")]


def _row(world: str, sensors: str, localisation: str, m: dict) -> dict:
    f, mp = m["following"], m["mapping"]
    return {
        "world": world,
        "sensors": sensors,
        "localisation": m.get("localisation", localisation),
        "completed": m["completed"],
        "xt_rms_m": f.get("cross_track_rms_m"),
        "xt_max_m": f.get("cross_track_max_m"),
        "time_ratio": f.get("time_ratio"),
        "map_err_mean_m": mp.get("centerline_error_mean_m"),
        "map_err_max_m": mp.get("centerline_error_max_m"),
        "aligned_mean_m": mp.get("centerline_error_aligned_mean_m"),
        "aligned_max_m": mp.get("centerline_error_aligned_max_m"),
        "drone_err_m": f.get("drone_position_error_mean_m"),
        "reg_rate": f.get("registration_rate"),
        "reg_ms": f.get("register_ms"),
        "realtime": m.get("realtime_factor"),
    }


def run(quick: bool = False, out_dir: str | Path | None = None,
        worlds: tuple[str, ...] = ("world1",), seed: int = 0) -> list[dict]:  # fmt: skip
    base = Path(out_dir) if out_dir else Path(tempfile.mkdtemp(prefix="bench_sensing_"))
    rows = []
    for world in worlds:
        for sensors, loc in _variants(quick):
            sets = [f"sensors.profile={sensors}", f"sensors.seed={seed}", f"seed={seed}"]
            follow = apply_overrides(FollowConfig(), [*sets, f"localisation={loc}"])
            mapping = mapping_config([*sets, "progress=false"])
            out = base / f"{world.replace(':', '_')}_{sensors}_{loc}"
            rows.append(_row(world, sensors, loc, run_mission(world, out, follow, mapping)))
    return rows


if __name__ == "__main__":
    from uavguide.pipeline.report import format_table

    print(format_table(run(quick=True)))
