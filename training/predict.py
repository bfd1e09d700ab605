"""Run a detector (or a seed baseline) on frames; draw and save what it found.

``uavguide predict --model M --source PATH --out DIR``: PATH is one RGB frame (its depth
found beside it as in a dataset folder, ``../depth/<name>``, or given by ``--depth``), a
folder of frames, a dataset folder, or a bag (a rosbag2 folder or a ROS 1 ``.bag``, with
``--topic`` its image topic and ``--depth-topic`` a depth topic). Writes
``DIR/<frame>.png`` (box, heading arrow, score) and ``DIR/detections.json`` (COCO results,
plus the frame's file name and, from a bag, its ``stamp_ns``).

The frame detectors themselves live in ``perception/detection/factory.py``.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from uavguide.perception.detection.decode import Detections, to_coco_results
from uavguide.perception.detection.factory import make_frame_detector, reads_depth
from uavguide.perception.detection.runtime import ModelError


# ----------------------------------------------------------------------------- frames
def iter_dataset_frames(
    root: str | Path, limit: int | None = None, need=(True, True)
) -> Iterator[tuple[dict, np.ndarray | None, np.ndarray | None]]:
    """(image record, rgb or None, depth [m] or None) of a dataset folder, by image id."""
    from uavguide.datasets.coco import load_dataset

    ds = load_dataset(root)
    want_rgb, want_depth = need
    for img in ds.images[:limit]:
        rgb = ds.rgb(img) if want_rgb else None
        depth = ds.depth(img) if want_depth else None
        yield img, rgb, depth


def _read_frame(rgb_path: Path, depth_path: Path | None, want_depth: bool, use_depth=False):
    """rgb and depth (or None) of a frame file; depth is required with ``want_depth`` and
    read when present with ``use_depth``."""
    from uavguide.datasets.coco import read_depth, read_rgb

    rgb = read_rgb(rgb_path)
    found = depth_path is not None and depth_path.is_file()
    if want_depth and not found:
        raise FileNotFoundError(
            f"frame {rgb_path}: the model needs depth and none was found at {depth_path} "
            "(give --depth)"
        )
    depth = read_depth(depth_path) if found and (want_depth or use_depth) else None
    return rgb, depth


def is_bag(source: str | Path) -> bool:
    """A rosbag2 folder (metadata.yaml) or a ROS 1 ``.bag`` file."""
    source = Path(source)
    return (source.is_dir() and (source / "metadata.yaml").is_file()) or (
        source.is_file() and source.suffix == ".bag"
    )


def iter_bag_frames(source: str | Path, topic: str | None, depth_topic: str | None):
    """(name, image id, rgb, depth, stamp [ns]) of each image on ``topic`` of a bag, with
    the depth of ``depth_topic`` nearest in time (``datasets.bags.read_frames``)."""
    from uavguide.datasets import bags

    if topic is None:
        topics = bags.bag_topics(source)
        raise ValueError(f"bag {source}: give --topic, one of: {', '.join(sorted(topics))}")
    for i, (stamp, rgb, depth) in enumerate(bags.read_frames(source, topic, depth_topic)):
        yield f"{i:06d}", i, rgb, depth, stamp


def _detect_any_size(det, rgb, depth):
    """A frame at the model's input size (or resized to it), or a window of a frame at the
    model's scale (sides multiples of its ``window_multiple``, as the loop's bags hold)."""
    h, w = (rgb if rgb is not None else depth).shape[:2]
    m = getattr(det, "window_multiple", None)
    input_size = getattr(det, "input_size", None)
    is_window = m and input_size and (w, h) != tuple(input_size) and w % m == 0 and h % m == 0
    if is_window and w <= input_size[0] and h <= input_size[1]:
        return det.detect_window(rgb=rgb, depth=depth)
    return det.detect(rgb=rgb, depth=depth)


def iter_source_frames(
    source: str | Path, depth: str | Path | None = None, want_depth=True, use_depth=False
):
    """(name, image id, rgb, depth) of a frame file, a folder of frames or a dataset folder;
    depth is required with ``want_depth`` (the network reads it) and read where there is
    one with ``use_depth`` (the refinement reads it, whatever the network's input)."""
    source = Path(source)
    if source.is_dir() and (source / "annotations.json").is_file():
        for img, rgb, d in iter_dataset_frames(source, need=(True, want_depth or use_depth)):
            yield Path(img["file_name"]).stem, img["id"], rgb, d
        return
    if source.is_file():
        files = [source]
    elif source.is_dir():
        base = source / "rgb" if (source / "rgb").is_dir() else source
        files = sorted(base.glob("*.png"))
        if not files:
            raise FileNotFoundError(f"no .png frames in {base}")
    else:
        raise FileNotFoundError(f"source {source} does not exist")
    for i, f in enumerate(files):
        if depth is not None and len(files) == 1:
            dpath = Path(depth)
        else:  # dataset layout: root/rgb/NAME.png beside root/depth/NAME.png
            dpath = f.parent.parent / "depth" / f.name
        rgb, d = _read_frame(f, dpath, want_depth, use_depth)
        yield f.stem, i + 1, rgb, d


# Plausible median depth of a frame [m]: the camera flies 15-20 m above the ground
# (docs/DATASET.md); a median outside this is depth in another unit (cm), all holes, or
# not a depth image at all.
PLAUSIBLE_DEPTH_M = (3.0, 100.0)


def depth_problem(depth: np.ndarray | None) -> str | None:
    """Why a depth frame [m] looks wrong (None: plausible or no depth)."""
    if depth is None:
        return None
    valid = np.asarray(depth) > 0
    if not valid.any():
        return "all-zero depth (no returns)"
    median = float(np.median(np.asarray(depth)[valid]))
    lo, hi = PLAUSIBLE_DEPTH_M
    if not lo <= median <= hi:
        return (
            f"median depth {median:.2f} m, outside the plausible {lo:.0f}-{hi:.0f} m for a "
            "camera 15-20 m above the ground (depth PNGs hold uint16 millimetres)"
        )
    return None


class DepthCheck:
    """Counts frames whose depth looks wrong; ``warn`` prints one stderr line if any."""

    def __init__(self) -> None:
        self.bad = 0
        self.first: str | None = None

    def add(self, name, depth) -> None:
        why = depth_problem(depth)
        if why is not None:
            self.bad += 1
            self.first = self.first or f"{name}: {why}"

    def warn(self, prog: str, frames: int) -> None:
        if self.bad:
            print(f"{prog}: warning: {self.bad} of {frames} frames have implausible depth, "
                  f"e.g. {self.first}", file=sys.stderr)  # fmt: skip


# ----------------------------------------------------------------------------- drawing
def draw_detections(
    rgb: np.ndarray | None, depth: np.ndarray | None, dets: Detections, axis_only: bool = False
) -> np.ndarray:
    """RGB (or colour-mapped depth) with boxes, heading arrows and scores; (H, W, 3) uint8."""
    import cv2

    if rgb is not None:
        canvas = rgb.copy()
    else:
        d = np.asarray(depth, np.float32)
        valid = d > 0
        lo, hi = np.percentile(d[valid], [1, 99]) if valid.any() else (0.0, 1.0)
        g = np.clip((d - lo) / max(hi - lo, 1e-6), 0, 1)
        g = (255 * (1 - g)).astype(np.uint8)  # near = bright
        canvas = cv2.cvtColor(cv2.applyColorMap(g, cv2.COLORMAP_VIRIDIS), cv2.COLOR_BGR2RGB)
    for box, score, heading, center in zip(
        dets.boxes, dets.scores, dets.headings, dets.centers, strict=True
    ):
        x1, y1, x2, y2 = (int(round(float(v))) for v in box)
        cv2.rectangle(canvas, (x1, y1), (x2 - 1, y2 - 1), (0, 255, 0), 2)
        u, v = float(center[0]) - 0.5, float(center[1]) - 0.5  # continuous -> pixel index
        length = 0.6 * max(x2 - x1, y2 - y1)
        du, dv = math.cos(float(heading)) * length, -math.sin(float(heading)) * length
        p0 = (
            (int(round(u - du)), int(round(v - dv)))
            if axis_only
            else (int(round(u)), int(round(v)))
        )
        p1 = (int(round(u + du)), int(round(v + dv)))
        if axis_only:
            cv2.line(canvas, p0, p1, (255, 64, 0), 2)
        else:
            cv2.arrowedLine(canvas, p0, p1, (255, 64, 0), 2, tipLength=0.25)
        cv2.circle(canvas, (int(round(u)), int(round(v))), 3, (255, 0, 0), -1)
        label = f"ugv {float(score):.2f}"
        cv2.putText(
            canvas,
            label,
            (x1, max(12, y1 - 4)),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.45,
            (255, 255, 0),
            1,
            cv2.LINE_AA,
        )
    return canvas


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="uavguide predict", description=__doc__.split("\n")[0])
    p.add_argument("--model", help="detector .onnx or .pt checkpoint")
    p.add_argument(
        "--source", required=True, help="frame .png, frames folder, dataset, or a rosbag2/ROS 1 bag"
    )
    p.add_argument("--topic", help="bag source: the image topic (CompressedImage or Image)")
    p.add_argument("--depth-topic", help="bag source: a depth topic (16UC1 mm or 32FC1 m)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--depth", help="depth PNG (uint16 mm) of a single --source frame")
    p.add_argument(
        "--method", default="learned", choices=("learned", "seed-yolo-contour", "seed-contour")
    )
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--score-threshold", type=float, default=None)
    p.add_argument("--nms-iou", type=float, default=None)
    return p


def main(argv: list[str] | None = None) -> int:
    from uavguide.config import (
        atomic_write_bytes,
        atomic_write_json,
        check_arg,
        check_out_dir,
        check_unit_interval,
    )
    from uavguide.datasets.bags import BagError
    from uavguide.datasets.coco import DatasetError, encode_png

    args = build_parser().parse_args(argv)
    out = Path(args.out)
    check_out_dir(out)
    check_arg(args.threads >= 1, "--threads", args.threads, "an integer >= 1")
    check_unit_interval("--score-threshold", args.score_threshold)
    check_unit_interval("--nms-iou", args.nms_iou, open_low=True)
    depth_check = DepthCheck()
    try:
        det = make_frame_detector(
            args.method, args.model, args.threads, args.score_threshold, args.nms_iou
        )
        results = []
        n = 0
        import cv2

        if is_bag(args.source):
            frames = iter_bag_frames(args.source, args.topic, args.depth_topic)
        else:
            frames = (
                (*f, None)
                for f in iter_source_frames(
                    args.source, args.depth, det.needs_depth, use_depth=reads_depth(det)
                )
            )
        for name, image_id, rgb, depth, stamp in frames:
            if det.needs_depth and depth is None:
                raise ValueError(
                    f"frame {name} of {args.source}: the model needs depth (give --depth-topic)"
                )
            depth_check.add(name, depth)
            dets = _detect_any_size(det, rgb, depth)
            img = draw_detections(rgb, depth, dets, getattr(det, "heading_is_axis", False))
            atomic_write_bytes(
                out / f"{name}.png", encode_png(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            )
            for r in to_coco_results(dets, image_id):
                stamped = {} if stamp is None else {"stamp_ns": int(stamp)}
                results.append({**r, "file_name": name, **stamped})
            n += 1
    except (ModelError, FileNotFoundError, DatasetError, ValueError, BagError) as e:
        print(f"uavguide predict: {e}", file=sys.stderr)
        return 2  # a bad model, source or value (pipeline/errors.py)
    depth_check.warn("uavguide predict", n)
    if not results:
        print(f"uavguide predict: warning: no car found in {n} frames of {args.source} "
              "(expected RGB frames: a frame .png, an rgb/ folder or a dataset folder)",
              file=sys.stderr)  # fmt: skip
    atomic_write_json(out / "detections.json", results)
    print(f"{n} frames, {len(results)} detections -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
