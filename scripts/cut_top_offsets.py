"""How far a cut car's blob top lies under the car's side profile (docs/DETECTOR.md,
"Cut cars", the corner's axis and the front).

    .venv/bin/python scripts/cut_top_offsets.py --data data/val_slivers data/val_cut \
        [--model models/detector.onnx]

For every network box at the border that matches a labelled car (IoU 0.5) and whose
blob (``cut_car._outline``) shows a car end along the label's true axis, the blob's top
heights from that end (``cut_car.end_tops``, as the profile rules take them) are
compared with the car's side
profile lying the true way round (``uavguide.car.Car.top_height``). Prints, per share of
the car in view, the median of the per-car median offsets (top minus profile) and the
median and 90th percentile of their size. ``RefineConfig.profile_axis_shape`` and
``profile_cut_lift_m`` rest on these figures. The label's heading only scores here.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from uavguide.car import PRIUS
from uavguide.datasets.coco import load_dataset
from uavguide.perception.camera import DEFAULT_HFOV_DEG
from uavguide.perception.detection import cut_car
from uavguide.perception.detection.car_blob import box_ground, touches_border, unit
from uavguide.perception.detection.factory import make_frame_detector
from uavguide.perception.detection.refine_config import DEFAULT_REFINE as C
from uavguide.perception.preprocess import height_above_ground
from uavguide.training.metrics import iou_xywh

GROUPS = ((0.0, 0.1), (0.1, 0.25), (0.25, 0.6), (0.6, 1.01))  # share of the car in view


def offsets(data: Path, model: str) -> list[tuple[float, float]]:
    """(visible fraction, median top - profile [m]) per matched cut car of ``data``."""
    ds = load_dataset(data)
    gt = json.loads((data / "annotations.json").read_text())
    by_image: dict[int, list] = {}
    for a in gt["annotations"]:
        by_image.setdefault(a["image_id"], []).append(a)
    det = make_frame_detector("learned", model, threads=1, refine=False)
    out = []
    for img in ds.images:
        anns = by_image.get(img["id"], [])
        if not anns:
            continue
        depth = ds.depth(img)
        height = height_above_ground(depth)
        fx = (depth.shape[1] / 2.0) / math.tan(math.radians(DEFAULT_HFOV_DEG) / 2.0)
        for box in det.detect(rgb=ds.rgb(img), depth=depth).boxes:
            if not touches_border(box, height.shape, C.cut_margin_px):
                continue
            xywh = [box[0], box[1], box[2] - box[0], box[3] - box[1]]
            ann = max(anns, key=lambda a: iou_xywh(xywh, a["bbox"]))
            if iou_xywh(xywh, ann["bbox"]) < 0.5:
                continue
            b = cut_car._outline(height, depth, fx, box, C, box_ground(height, box, C, depth))
            if b is None:
                continue
            along = unit(-ann["heading"])  # the true body direction in (u, v)
            ends = cut_car._ends(b, along, C)
            seen = cut_car.end_tops(b.pts, b.heights, along, ends, b.px_per_m, C)
            if seen is not None:  # the profile rules' own heights
                tops, xs = seen
                out.append((ann["visible_fraction"], float(np.median(tops - PRIUS.top_height(xs)))))
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", nargs="+", required=True, help="dataset folders")
    p.add_argument("--model", default="models/detector.onnx")
    args = p.parse_args()
    for data in args.data:
        o = np.array(offsets(Path(data), args.model)).reshape(-1, 2)
        print(f"{data}: {len(o)} cut cars with a visible end along their true axis")
        for lo, hi in GROUPS:
            m = o[(o[:, 0] >= lo) & (o[:, 0] < hi), 1]
            if len(m):
                print(
                    f"  {lo:.0%}-{min(hi, 1.0):.0%} in view: {len(m)} cars, median offset "
                    f"{np.median(m):+.3f} m, size median {np.median(np.abs(m)):.3f} m, "
                    f"90th percentile {np.percentile(np.abs(m), 90):.3f} m"
                )


if __name__ == "__main__":
    main()
