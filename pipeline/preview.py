"""``uavguide world NAME --out DIR``: look at a world before using it.

Writes ``DIR/world.png`` (top view: terrain height, road, start and end),
``DIR/frames.png`` (camera frames in both looks: RGB | depth | mask, with the car's box
and heading arrow drawn from the labels) and ``DIR/world.json`` (the world's facts).
Everything is rendered and encoded in memory first, then each file is written atomically
with ``world.json`` last: a failed write (full disk, read-only folder) leaves the old
preview as it was and exits 1.
"""

from __future__ import annotations

import argparse
import io
import math
import time
from pathlib import Path

import cv2
import numpy as np

from uavguide.config import (
    RunError,
    UsageError,
    atomic_write_bytes,
    atomic_write_json,
    check_arg,
    check_out_dir,
    save_yaml,
)
from uavguide.datasets.labels import car_labels
from uavguide.datasets.render import RenderConfig, Renderer
from uavguide.datasets.world import load_world
from uavguide.perception.camera import Pose

MASK_COLOURS = np.array(
    [[90, 120, 60], [170, 170, 170], [220, 30, 30], [20, 80, 20]], dtype=np.uint8
)  # ground, road, car, object (RGB)


def colourise_depth(depth: np.ndarray) -> np.ndarray:
    """Depth [m] -> RGB (turbo), no return in black."""
    valid = depth > 0
    if not valid.any():
        return np.zeros((*depth.shape, 3), np.uint8)
    lo, hi = np.percentile(depth[valid], [1, 99])
    scaled = np.clip((depth - lo) / max(hi - lo, 1e-6), 0, 1)
    bgr = cv2.applyColorMap((255 * (1 - scaled)).astype(np.uint8), cv2.COLORMAP_TURBO)
    bgr[~valid] = 0
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def draw_label(img: np.ndarray, label: dict | None) -> np.ndarray:
    """Box, centre and heading arrow of a car label (dataset conventions) on an RGB image."""
    out = img.copy()
    if label is None:
        return out
    x, y, w, h = label["bbox"]
    cv2.rectangle(out, (int(x), int(y)), (int(x + w), int(y + h)), (255, 255, 0), 2)
    cu, cv = label["center"]
    length = 0.6 * max(w, h)
    a = label["heading"]
    tip = (int(cu + length * math.cos(a)), int(cv - length * math.sin(a)))
    cv2.arrowedLine(out, (int(cu), int(cv)), tip, (0, 255, 255), 2, tipLength=0.3)
    return out


def top_view(world) -> bytes:
    """The top view as PNG bytes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    c = world.centerline
    pad = 40.0
    xs = np.arange(c[:, 0].min() - pad, c[:, 0].max() + pad, 1.0)
    ys = np.arange(c[:, 1].min() - pad, c[:, 1].max() + pad, 1.0)
    gx, gy = np.meshgrid(xs, ys)
    gz = world.ground_height(gx.ravel(), gy.ravel()).reshape(gx.shape)
    fig, ax = plt.subplots(figsize=(9, 9 * len(ys) / len(xs) + 0.8))
    im = ax.imshow(gz, origin="lower", extent=(xs[0], xs[-1], ys[0], ys[-1]), cmap="terrain")
    fig.colorbar(im, ax=ax, label="height [m]", shrink=0.8)
    ax.plot(c[:, 0], c[:, 1], "k-", lw=1.5, label="road centre line")
    ax.plot(*c[0, :2], "go", ms=10, label="start")
    ax.plot(*c[-1, :2], "rs", ms=10, label="end")
    facts = world.summary()
    ax.set_title(
        f"{world.name}: {facts['length_m']:.0f} m, min radius {facts['min_radius_m']:.1f} m, "
        f"elevation range {facts['elevation_range_m']:.0f} m"
    )
    ax.set_xlabel("x (east) [m]")
    ax.set_ylabel("y (north) [m]")
    ax.set_aspect("equal")
    ax.legend(loc="best")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()


def encode_png(rgb: np.ndarray, name: str) -> bytes:
    """RGB (H, W, 3) uint8 -> PNG bytes; a RunError if OpenCV cannot encode it."""
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RunError(f"{name}: OpenCV could not encode the image as PNG")
    return buf.tobytes()


def preview_frames(world, n: int, seed: int, width: int, height: int) -> np.ndarray:
    """n frames along the road, each in both looks: rows of RGB | depth | mask."""
    rng = np.random.default_rng(seed)
    rows = []
    renderers = {
        look: Renderer(world, RenderConfig(width=width, height=height, look=look))
        for look in ("summer", "winter")
    }
    for i in range(n):
        s = (i + 0.5) / n * world.length
        x, y, _, yaw = (float(np.ravel(v)[0]) for v in world.road_point(np.array([s])))
        look = ("summer", "winter")[i % 2]
        r = renderers[look]
        r.set_car(x, y, yaw)
        ground = float(world.ground_height(np.array([x]), np.array([y]))[0])
        pose = Pose(x + rng.uniform(-3, 3), y + rng.uniform(-3, 3), ground + 16.0, yaw=yaw)
        frame = r.render(pose, rng=rng)
        label = car_labels(frame)
        rgb = draw_label(frame.rgb, label)
        depth = draw_label(colourise_depth(frame.depth), label)
        mask = MASK_COLOURS[np.clip(frame.mask, 0, 3)]
        cv2.putText(
            rgb, f"{look} s={s:.0f} m", (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2
        )
        rows.append(np.hstack([rgb, depth, mask]))
    return np.vstack(rows)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="uavguide world",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("name", help="world1, world2, world3, seed:N or road:PATH")
    parser.add_argument("--out", required=True, type=Path, help="output folder")
    parser.add_argument("--frames", type=int, default=4, help="camera frames to show")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--size", default="640x480", help="frame size WxH")
    args = parser.parse_args(argv)
    try:
        width, height = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        raise UsageError(f"--size {args.size}: expected WxH, e.g. 640x480") from None
    check_arg(width >= 16 and height >= 16, "--size", args.size, "both sides >= 16 px")
    check_arg(args.frames >= 1, "--frames", args.frames, "an integer >= 1")
    check_arg(args.seed >= 0, "--seed", args.seed, "an integer >= 0")
    check_out_dir(args.out)

    t0 = time.perf_counter()
    world = load_world(args.name)  # a bad name or road file: ValueError naming it (exit 2)
    t_world = time.perf_counter() - t0
    facts = {"name": world.name, **world.summary(), "generation_s": round(t_world, 2)}
    top_png = top_view(world)
    grid = preview_frames(world, args.frames, args.seed, width, height)
    frames_png = encode_png(grid, str(args.out / "frames.png"))
    # Everything is in memory: now the writes, world.json last, so a folder whose
    # world.json describes this world also holds its pictures.
    atomic_write_bytes(args.out / "world.png", top_png)
    atomic_write_bytes(args.out / "frames.png", frames_png)
    save_yaml(
        args.out / "config.yaml",
        {
            "world": args.name,
            "world_config": world.config,
            "frames": args.frames,
            "seed": args.seed,
            "size": [width, height],
        },
    )
    atomic_write_json(args.out / "world.json", facts)
    print(
        f"{world.name}: length {facts['length_m']:.0f} m, min radius "
        f"{facts['min_radius_m']:.1f} m, elevation range {facts['elevation_range_m']:.1f} m, "
        f"road width {facts['road_width_m']:.1f} m"
    )
    print(f"wrote {args.out}/world.png, frames.png, world.json ({time.perf_counter() - t0:.1f} s)")
    return 0
