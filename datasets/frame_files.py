"""One frame's files in a dataset folder: their names, its COCO image and annotation
records, its PNGs and its JSON sidecar (``labels/NNNNNN.json``, written last, so a frame
with a sidecar whose key matches is complete: ``read_sidecar``). docs/DATASET.md has the
format."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from uavguide.datasets import coco


def _r(x, nd: int = 6):
    """Round floats (recursively) so the JSON is short and stable."""
    if isinstance(x, float):
        v = round(x, nd)
        return 0.0 if v == 0 else v  # no "-0.0"
    if isinstance(x, (list, tuple)):
        return [_r(v, nd) for v in x]
    if isinstance(x, dict):
        return {k: _r(v, nd) for k, v in x.items()}
    if isinstance(x, (np.floating,)):
        return _r(float(x), nd)
    if isinstance(x, (np.integer,)):
        return int(x)
    return x


def _pose_dict(p) -> dict:
    return {k: float(getattr(p, k)) for k in coco.POSE_KEYS}


def frame_name(index: int) -> str:
    return f"{index:06d}.png"


def sidecar_path(root: Path, index: int) -> Path:
    return root / "labels" / f"{index:06d}.json"


def image_record(index: int, frame, world: str, split: str, kind: str, altitude: float) -> dict:
    name = frame_name(index)
    h, w = frame.depth.shape
    return _r(
        {
            "id": index + 1,
            "file_name": f"rgb/{name}",
            "width": int(w),
            "height": int(h),
            "depth_file": f"depth/{name}",
            "mask_file": f"mask/{name}",
            "K": np.asarray(frame.K, dtype=float).tolist(),
            "camera_pose": _pose_dict(frame.pose),
            "T_world_cam": np.asarray(frame.T_world_cam, dtype=float).tolist(),
            "world": world,
            "look": frame.look,
            "split": split,
            "frame_index": index,
            "kind": kind,
            "altitude_m": altitude,
        }
    )


def annotation_record(index: int, labels: dict, car_state, paint) -> dict:
    kps = labels["keypoints"]
    return _r(
        {
            "id": index + 1,
            "image_id": index + 1,
            "category_id": coco.CATEGORY_UGV,
            "bbox": [float(v) for v in labels["bbox"]],
            "area": float(labels["area"]),
            "iscrowd": 0,
            "obb": [float(v) for v in labels["obb"]],
            "heading": float(labels["heading"]),
            "center": [float(v) for v in labels["center"]],
            "keypoints": [float(kps[0]), float(kps[1]), int(kps[2])]
            + [float(kps[3]), float(kps[4]), int(kps[5])],
            "num_keypoints": int(sum(1 for v in kps[2::3] if v > 0)),
            "car_pose": _pose_dict(car_state),
            "visible_fraction": float(labels["visible_fraction"]),
            "paint": [float(v) for v in paint],  # the body's albedo, r, g, b in [0, 1]
        }
    )


def write_frame_files(root: Path, index: int, frame) -> None:
    """The frame's three PNGs (RGB, depth, mask), each written atomically."""
    name = frame_name(index)
    coco.write_rgb(root / "rgb" / name, frame.rgb)
    coco.write_depth(root / "depth" / name, frame.depth)
    coco.write_mask(root / "mask" / name, frame.mask)


def read_sidecar(root: Path, index: int, key: str) -> dict | None:
    """The frame's sidecar if the frame is complete (sidecar + all three PNGs), else None."""
    path = sidecar_path(root, index)
    if not path.is_file():
        return None
    try:
        side = json.loads(path.read_text())
    except ValueError:
        return None
    if not isinstance(side, dict) or side.get("key") != key:
        return None
    name = frame_name(index)
    for sub in ("rgb", "depth", "mask"):
        try:
            coco.png_header(root / sub / name)
        except coco.DatasetError:
            return None
    return side
