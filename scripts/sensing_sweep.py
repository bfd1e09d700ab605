"""The sensing sweep of docs/SENSING.md: whole missions on one world with the depth noise
and the GNSS sigma varied, one at a time, drawn as one figure.

    .venv/bin/python scripts/sensing_sweep.py --out runs/sweep [--world world2] [--seed 0]
        [--follow-set registration.yaw_prior=false]

Depth noise: the stereo model's disparity error (``noise_subpixel_px``, both flights) at
1x, 2x, 3x, 5x and 10x the default, sensors ``gnss``. GNSS: the horizontal sigma
(``sensors.sigma_xy_m``, both flights) at 0.3, 1, 2 and 3 m, the rest of ``gnss`` as it is.
Each mission goes to OUT/<variant>/ and is skipped when its metrics.json is there (a
killed sweep resumes); OUT/sweep.csv holds a row per mission and OUT/sweep.png the plot.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from uavguide.config import apply_overrides, atomic_write_bytes
from uavguide.datasets.noise import NoiseConfig
from uavguide.pipeline.following.config import FollowConfig
from uavguide.pipeline.mission import mapping_config, run_mission

NOISE_SCALES = (1, 2, 3, 5, 10)
SIGMAS_M = (0.3, 1.0, 2.0, 3.0)
COLUMNS = ("variant", "axis", "value", "completed", "xt_rms_m", "xt_max_m", "map_err_mean_m",
           "aligned_mean_m", "drone_err_m", "reg_rate", "realtime")  # fmt: skip


def variants() -> list[tuple[str, str, float, list[str]]]:
    """(name, axis, value, overrides of both flights)."""
    base = NoiseConfig.subpixel_px
    out = [(f"noise_x{k}", "depth noise [x default]", float(k),
            [f"noise_subpixel_px={base * k:g}"]) for k in NOISE_SCALES]  # fmt: skip
    out += [(f"gnss_{s:g}m", "GNSS horizontal sigma [m]", s, [f"sensors.sigma_xy_m={s:g}"])
            for s in SIGMAS_M]  # fmt: skip
    return out


def _row(name, axis, value, m: dict) -> dict:
    f, mp = m["following"], m["mapping"]
    return {"variant": name, "axis": axis, "value": value, "completed": m["completed"],
            "xt_rms_m": f.get("cross_track_rms_m"), "xt_max_m": f.get("cross_track_max_m"),
            "map_err_mean_m": mp.get("centerline_error_mean_m"),
            "aligned_mean_m": mp.get("centerline_error_aligned_mean_m"),
            "drone_err_m": f.get("drone_position_error_mean_m"),
            "reg_rate": f.get("registration_rate"),
            "realtime": m.get("realtime_factor")}  # fmt: skip


def run(out: Path, world: str, seed: int, follow_sets: list[str] = ()) -> list[dict]:
    rows = []
    for name, axis, value, sets in variants():
        run_dir = out / name
        done = run_dir / "metrics.json"
        if done.is_file():
            m = json.loads(done.read_text())
        else:
            common = ["sensors.profile=gnss", f"sensors.seed={seed}", f"seed={seed}", *sets]
            follow = apply_overrides(FollowConfig(), [*common, *follow_sets])
            m = run_mission(world, run_dir, follow, mapping_config([*common, "progress=false"]))
        rows.append(_row(name, axis, value, m))
        print(rows[-1], flush=True)
    return rows


def plot(rows: list[dict], path: Path, world: str) -> None:
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    axes_names = list(dict.fromkeys(r["axis"] for r in rows))
    fig, axes = plt.subplots(1, len(axes_names), figsize=(5.2 * len(axes_names), 3.8))
    for ax, name in zip(axes, axes_names, strict=True):
        rs = [r for r in rows if r["axis"] == name]
        x = [r["value"] for r in rs]
        ok = [bool(r["completed"]) for r in rs]  # a mission that did not finish: marked, no values

        def values(key, rs=rs, ok=ok):
            return [r[key] if done and r[key] is not None else float("nan")
                    for r, done in zip(rs, ok, strict=True)]  # fmt: skip

        for key, label, style in (("xt_rms_m", "cross-track RMS", "o-"),
                                  ("xt_max_m", "cross-track max", "s--"),
                                  ("map_err_mean_m", "map error mean", "^-"),
                                  ("drone_err_m", "drone error mean", "d:")):  # fmt: skip
            ax.plot(x, values(key), style, label=label)
        ax.axhline(0.15, color="grey", lw=0.8, ls=":")
        ax.axhline(0.5, color="grey", lw=0.8, ls=":")
        for v, done in zip(x, ok, strict=True):
            if not done:
                ax.annotate("not completed", (v, 0.0), xytext=(0, 12),
                            textcoords="offset points", rotation=90, ha="center",
                            va="bottom", fontsize=8, color="red")  # fmt: skip
        ax2 = ax.twinx()
        ax2.plot(x, values("reg_rate"), "k.-", alpha=0.5, label="reg. rate")
        ax2.set_ylim(0, 1.05)
        ax2.set_ylabel("registration rate")
        ax.set_xlabel(name)
        ax.set_ylabel("[m]")
        ax.set_ylim(bottom=0.0)
        ax.set_xscale("log")
        ax.set_xticks(x, [f"{v:g}" for v in x])
        ax.minorticks_off()
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="upper left")
    fig.suptitle(f"{world}, sensors gnss, map localisation: one mission per point")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, dpi=110)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--world", default="world2")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--plot", type=Path, help="the figure's path (default OUT/sweep.png)")
    ap.add_argument("--follow-set", action="append", default=[], metavar="KEY=VALUE",
                    help="a following config override for every mission (repeatable)")  # fmt: skip
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    rows = run(args.out, args.world, args.seed, args.follow_set)
    buf = [",".join(COLUMNS)]
    buf += [",".join("" if r[c] is None else str(r[c]) for c in COLUMNS) for r in rows]
    atomic_write_bytes(args.out / "sweep.csv", ("\n".join(buf) + "\n").encode())
    plot(rows, args.plot or args.out / "sweep.png", args.world)


if __name__ == "__main__":
    main()
