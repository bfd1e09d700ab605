"""A contact sheet of a mission's bag, read back with rosbags: frames with the recorded
detections drawn, and the cross-track error topic plotted (docs/FOXGLOVE.md's picture).

    .venv/bin/python scripts/bag_preview.py RUN/following/bag --out docs/img/bag.png
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from uavguide.config import atomic_write_bytes
from uavguide.datasets import bags


def _stamp(msg) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def read_bag(path: Path):
    """(images {stamp: BGR}, markers {stamp: [points (n, 2)]}, cross-track (t [s], e [m]))."""
    images, markers, xt = {}, {}, ([], [])
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        for conn, t, raw in reader.messages():
            if conn.topic not in (bags.TOPIC_RGB, bags.TOPIC_DETECTIONS, "/car/cross_track"):
                continue
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == bags.TOPIC_RGB:
                images[_stamp(msg)] = cv2.imdecode(np.asarray(msg.data, np.uint8), 1)
            elif conn.topic == bags.TOPIC_DETECTIONS:
                pts = np.array([[p.x, p.y] for p in msg.points])
                markers.setdefault(_stamp(msg), []).append(pts)
            else:
                xt[0].append(t * 1e-9)
                xt[1].append(msg.data)
    return images, markers, (np.array(xt[0]), np.array(xt[1]))


def contact_sheet(images, markers, n: int = 8, tile: int = 160) -> np.ndarray:
    """``n`` frames spread over the run, each with its markers, scaled to ``tile`` px."""
    stamps = sorted(images)
    pick = [stamps[int(i)] for i in np.linspace(0, len(stamps) - 1, n)]
    tiles = []
    for s in pick:
        img = images[s].copy()
        for pts in markers.get(s, []):
            cv2.polylines(img, [np.round(pts).astype(np.int32)], False, (40, 255, 40), 1)
        h, w = img.shape[:2]
        k = tile / max(h, w)
        img = cv2.resize(img, (max(1, round(w * k)), max(1, round(h * k))))
        canvas = np.full((tile, tile, 3), 255, np.uint8)
        canvas[: img.shape[0], : img.shape[1]] = img
        cv2.putText(canvas, f"t={s * 1e-9:.1f}s", (4, tile - 6), cv2.FONT_HERSHEY_SIMPLEX,
                    0.4, (0, 0, 0), 1, cv2.LINE_AA)  # fmt: skip
        tiles.append(canvas)
    return np.hstack(tiles)


def plot_strip(t: np.ndarray, e: np.ndarray, width: int, height: int = 140) -> np.ndarray:
    """The cross-track topic as a strip chart [m] (matplotlib, Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(width / 100, height / 100), dpi=100)
    ax.plot(t, e, lw=0.8)
    ax.set_xlabel("t [s] (/car/cross_track)")
    ax.set_ylabel("[m]")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.canvas.draw()
    rgba = np.asarray(fig.canvas.buffer_rgba())
    plt.close(fig)
    return cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGR)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("bag", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--frames", type=int, default=8)
    args = p.parse_args(argv)
    images, markers, (t, e) = read_bag(args.bag)
    if not images:
        print(f"bag_preview: {args.bag} has no {bags.TOPIC_RGB} images", file=sys.stderr)
        return 1
    sheet = contact_sheet(images, markers, args.frames)
    strip = plot_strip(t, e, sheet.shape[1])
    ok, png = cv2.imencode(".png", np.vstack([sheet, strip[:, : sheet.shape[1]]]))
    atomic_write_bytes(args.out, png.tobytes())
    print(f"wrote {args.out} ({len(images)} frames in the bag)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
