"""Redraw the README's pictures (docs/img/) from a mission run and a world view.

    .venv/bin/python scripts/figures.py                      # world1: runs both first
    .venv/bin/python scripts/figures.py --mission runs/demo  # reuse `make demo`'s run

The pictures are the commands' own outputs (``uavguide world`` and ``uavguide mission``),
scaled down for the page: nothing here draws anything itself. An existing ``--mission``
or ``--world-dir`` folder is reused, a missing one is made with the command.
"""

from __future__ import annotations

import argparse
import io
import subprocess
import sys
from pathlib import Path

from PIL import Image

from uavguide.config import atomic_write_bytes

ROOT = Path(__file__).resolve().parent.parent
UAV = Path(sys.executable).with_name("uavguide")

# (source inside its run folder, file written to --out, longest side [px], format)
MISSION_FIGURES = (
    ("mapping/map.png", "map.png", 700, "PNG"),
    ("following/trajectory.png", "trajectory.png", 760, "PNG"),
    ("following/timeseries.png", "timeseries.png", 900, "PNG"),
)
WORLD_FIGURES = (
    ("world.png", "world.png", 700, "PNG"),
    ("frames.png", "frames.jpg", 960, "JPEG"),
)


def _run(args: list[str]) -> None:
    print("$", " ".join(args), flush=True)
    subprocess.run(args, check=True, cwd=ROOT)


def _scaled(src: Path, dst: Path, longest: int, fmt: str) -> None:
    if not src.is_file():
        raise SystemExit(f"figures: {src} is missing (expected the command's output there)")
    with Image.open(src) as im:
        im = im.convert("RGB")
        scale = min(1.0, longest / max(im.size))
        if scale < 1.0:
            im = im.resize((round(im.width * scale), round(im.height * scale)), Image.LANCZOS)
        buf = io.BytesIO()
        if fmt == "JPEG":
            im.save(buf, fmt, quality=85, optimize=True)
        else:  # plots: few colours, so a palette keeps them small and sharp
            im.quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(buf, fmt, optimize=True)
    atomic_write_bytes(dst, buf.getvalue())
    print(f"wrote {dst} ({dst.stat().st_size / 1024:.0f} KB)")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--world", default="world1", help="world of both runs")
    p.add_argument("--mission", type=Path, help="mission run folder (default runs/figures/mission)")
    p.add_argument("--world-dir", type=Path, help="`uavguide world` folder (runs/figures/world)")
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "img", help="where the pictures go")
    a = p.parse_args(argv)
    mission = a.mission or ROOT / "runs" / "figures" / "mission"
    world_dir = a.world_dir or ROOT / "runs" / "figures" / "world"
    if not (mission / "metrics.json").is_file():
        _run([str(UAV), "mission", "--world", a.world, "--out", str(mission),
              "--map-set", "progress=false"])  # fmt: skip
    if not (world_dir / "frames.png").is_file():
        _run([str(UAV), "world", a.world, "--out", str(world_dir)])
    for folder, figures in ((mission, MISSION_FIGURES), (world_dir, WORLD_FIGURES)):
        for src, name, longest, fmt in figures:
            _scaled(folder / src, a.out / name, longest, fmt)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
