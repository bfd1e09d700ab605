"""Dataset rendering speed: frames/s of ``uavguide dataset`` at 320x240 with 2 workers.

The frames/s row renders the test split (its 4 procedural worlds and world1-3) in a
temporary folder, world building included, as

    uavguide dataset --out D --frames 240 --seed 4322 --split test --workers 2 \
        --set width=320 --set height=240

The shares row profiles one worker (cProfile) over the first frames of the same split
and splits a frame's time into: building the worlds (terrain, meshes, renderer tables,
the scene's BVH), casting (Open3D rays of the scene and the car), shading (depth noise,
mask, RGB), labels (placing the car and the drone, the car's labels) and encoding (PNG
encoding and the atomic file writes).
"""

from __future__ import annotations

import cProfile
import pstats
import tempfile
import time
from pathlib import Path

from uavguide.datasets import generate

NOTE = (
    "Wall time of the whole command (2 worker processes on 2 cores, worlds built inside); "
    "shares from a cProfile of one worker, so they include the profiler's overhead."
)

SEED, SPLIT = 4322, "test"
SETTINGS = ["width=320", "height=240"]

# Share name -> (file suffix, function) whose cumulative time it takes; "minus" entries
# are nested inside another share and subtracted from it.
_SHARES = {
    "world": [("generate.py", "build_world"), ("render.py", "__init__"), ("render.py", "_scene")],
    "casting": [("render.py", "cast_scene"), ("render.py", "_cast_car")],
    "shading": [("render.py", "_depth_and_mask"), ("render.py", "_shade_rgb")],
    "labels": [("generate.py", "sample_frame"), ("labels.py", "car_labels")],
    "encoding": [("generate.py", "write_frame_files")],
}
_MINUS = {"casting": [("render.py", "_scene")]}


def _config() -> generate.DatasetConfig:
    from uavguide import config as cfgmod

    return cfgmod.load_config(generate.DatasetConfig, overrides=SETTINGS)


def frames_per_second(frames: int, workers: int = 2) -> dict:
    """Render ``frames`` frames of the test split in a temporary folder; the summary row."""
    with tempfile.TemporaryDirectory(prefix="uavguide-bench-") as tmp:
        t0 = time.perf_counter()
        out = generate.generate(Path(tmp) / "d", frames, SEED, SPLIT, _config(), workers,
                                progress=False)  # fmt: skip
        wall = time.perf_counter() - t0
    return {
        "what": f"{frames} frames, {workers} workers",
        "frames/s": frames / wall,
        "s": wall,
        "annotations": out["annotations"],
    }


def _cumulative(stats: pstats.Stats, suffix: str, func: str) -> float:
    return sum(
        v[3] for (path, _, name), v in stats.stats.items() if name == func and path.endswith(suffix)
    )


def shares(frames: int) -> dict:
    """Share of a frame's time per stage, from a cProfile of one worker."""
    with tempfile.TemporaryDirectory(prefix="uavguide-bench-") as tmp:
        prof = cProfile.Profile()
        t0 = time.perf_counter()
        prof.enable()
        generate.generate(Path(tmp) / "d", frames, SEED, SPLIT, _config(), 1, progress=False)
        prof.disable()
        wall = time.perf_counter() - t0
    stats = pstats.Stats(prof)
    row = {"what": f"{frames} frames, 1 worker, profiled", "frames/s": frames / wall}
    for share, funcs in _SHARES.items():
        t = sum(_cumulative(stats, *f) for f in funcs)
        t -= sum(_cumulative(stats, *f) for f in _MINUS.get(share, []))
        row[f"{share} %"] = 100.0 * t / wall
    return row


def run(quick: bool = False) -> list[dict]:
    return [frames_per_second(60 if quick else 240), shares(20 if quick else 40)]


if __name__ == "__main__":
    for r in run():
        print(r)
