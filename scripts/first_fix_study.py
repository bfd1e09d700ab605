"""How far off the winter filter's first map fixes are: docs/LOCALISATION.md, "The first
fix".

Each run is a winter flight's folder (``following/``: log.csv, registrations.csv,
metrics.json) with the summer flight's beside it (``mapping/``: flight.csv). A
registration's true offset is scored from the truth: the winter drone's true position is
taken into the map's frame by the summer flight's row nearest it (map = true + (x_map -
x) there: the map's own error at that place), less the GNSS/INS estimate the frame was
registered from. Per run: the first fused fix's error, the filter's worst error after it,
the time from which the filter stays within 0.5 m, and the car's worst cross-track error.

Runs (short winter flights from the start, on the maps of ``uavguide mission``)::

    uavguide mission --worlds seed:21..28 --sensors gnss --out RUN
    uavguide follow --world seed:N --map RUN/seed_N/mapping/map.json --sensors gnss \\
        --seed S --set max_time_s=8 --out STUDY/seed_N_sS/following \\
        [--set registration.candidates=1]
    ln -s RUN/seed_N/mapping STUDY/seed_N_sS/mapping
    .venv/bin/python scripts/first_fix_study.py STUDY/*

A mission's own folder (``RUN/seed_N``) is a run as it is.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

GOOD_M = 0.5  # [m] the filter counts as on the map from when it stays within this


def _columns(path: Path) -> np.ndarray:
    """A run's CSV as a structured array, a field a column."""
    rows = np.atleast_1d(np.genfromtxt(path, delimiter=",", names=True))
    if not rows.size:
        raise SystemExit(f"{path}: no rows")
    return rows


def registration_errors(run: Path) -> dict[str, np.ndarray]:
    """Per registration of ``run``: time, fused or not, and the horizontal error [m] of
    its fix and of the filter after it against the true offset."""
    flight = _columns(run / "mapping" / "flight.csv")
    if "x_map" not in flight.dtype.names:
        raise SystemExit(f"{run}/mapping/flight.csv: no x_map column (a map from an older "
                         f"uavguide; run the mission again)")  # fmt: skip
    tree = cKDTree(np.column_stack([flight["x"], flight["y"]]))
    map_err = np.column_stack([flight["x_map"] - flight["x"], flight["y_map"] - flight["y"]])
    log = _columns(run / "following" / "log.csv")
    reg = _columns(run / "following" / "registrations.csv")
    tick = np.searchsorted(log["t"], reg["t"] - 1e-9).clip(0, len(log["t"]) - 1)
    true = np.column_stack([log["drone_x"][tick], log["drone_y"][tick]])
    _, near = tree.query(true)
    truth = true + map_err[near] - np.column_stack([reg["gnss_x"], reg["gnss_y"]])
    fix = np.hypot(reg["dx"] - truth[:, 0], reg["dy"] - truth[:, 1])
    filt = np.hypot(reg["filter_dx"] - truth[:, 0], reg["filter_dy"] - truth[:, 1])
    return {"t": reg["t"], "accepted": reg["accepted"] > 0, "fix_m": fix, "filter_m": filt}


def summarise(run: Path) -> dict:
    e = registration_errors(run)
    m = json.loads((run / "following" / "metrics.json").read_text())
    out = {"run": run.name, "first_m": math.nan, "first_t": math.nan, "filter_max_m": math.nan,
           "good_from_s": math.nan, "xt_max_m": m["cross_track_max_m"]}  # fmt: skip
    fused = np.flatnonzero(e["accepted"])
    if len(fused):
        k = fused[0]
        out.update(first_m=float(e["fix_m"][k]), first_t=float(e["t"][k]),
                   filter_max_m=float(e["filter_m"][k:].max()))  # fmt: skip
        bad = np.flatnonzero(e["filter_m"] > GOOD_M)
        if not len(bad):
            out["good_from_s"] = float(e["t"][0])
        elif bad[-1] + 1 < len(e["t"]):
            out["good_from_s"] = float(e["t"][bad[-1] + 1])
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", type=Path, help="folders holding following/ and mapping/")
    a = ap.parse_args()
    rows = [summarise(r) for r in a.runs if (r / "following" / "metrics.json").is_file()]
    if not rows:
        raise SystemExit("no run with following/metrics.json among the folders given")
    print(
        "| run | first fix off [m] (at [s]) | filter worst after it [m] | "
        f"within {GOOD_M} m from [s] | cross-track max [m] |"
    )
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['run']} | {r['first_m']:.2f} ({r['first_t']:.2f}) | {r['filter_max_m']:.2f} "
              f"| {r['good_from_s']:.2f} | {r['xt_max_m']:.2f} |")  # fmt: skip
    first = np.array([r["first_m"] for r in rows])
    worst = np.array([r["filter_max_m"] for r in rows])
    xt = np.array([r["xt_max_m"] for r in rows])
    print(f"\n{len(rows)} runs: first fix over 0.7 m {int(np.sum(first > 0.7))}, over 2 m "
          f"{int(np.sum(first > 2.0))}; the filter over 1 m after it {int(np.sum(worst > 1.0))}; "
          f"first fix median {np.nanmedian(first):.2f} m; cross-track max median "
          f"{np.median(xt):.2f} m, worst {xt.max():.2f} m")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
