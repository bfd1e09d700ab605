"""The dataset format (COCO JSON + RGB/depth/mask PNGs): writer, reader and validator.

Layout of a dataset folder (docs/DATASET.md has every field):
    annotations.json   COCO: images, annotations, categories (one: "ugv")
    rgb/NNNNNN.png     8-bit colour (a standard RGB PNG; ``read_rgb`` returns RGB order)
    depth/NNNNNN.png   16-bit z-depth [mm], 0 = no return
    mask/NNNNNN.png    8-bit semantic ids (0 ground, 1 road, 2 car, 3 object)
    dataset.yaml       the full generation config, seed, split and version

``load_dataset`` validates everything it can cheaply (every field's presence and type,
labels inside their image, known categories, every file present with a PNG header of the
right size) and raises ``DatasetError`` naming the file and what is wrong.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from uavguide.config import atomic_write_bytes, atomic_write_text

FORMAT_VERSION = 1
ANNOTATIONS_FILE = "annotations.json"
CONFIG_FILE = "dataset.yaml"
CATEGORY_UGV = 1
CATEGORIES: list[dict] = [
    {
        "id": CATEGORY_UGV,
        "name": "ugv",
        "supercategory": "vehicle",
        "keypoints": ["front", "rear"],
        "skeleton": [[1, 2]],
    }
]
DEPTH_SCALE_MM = 1000.0  # depth PNG units per metre
DEPTH_MAX_M = 65.535  # [m] the largest depth a uint16 PNG holds; beyond -> 0 (no return)
BBOX_TOLERANCE_PX = 1e-3  # [px] slack for a bbox touching the image border

POSE_KEYS = ("x", "y", "z", "roll", "pitch", "yaw")


class DatasetError(ValueError):
    """A dataset file is missing, corrupt or inconsistent; the message names the file."""


# --- field schema --------------------------------------------------------------------
# kind: "int", "num", "str", ("vec", n) numbers, ("mat", r, c) numbers, "pose".
IMAGE_FIELDS: dict[str, Any] = {
    "id": "int",
    "file_name": "str",
    "width": "int",
    "height": "int",
    "depth_file": "str",
    "mask_file": "str",
    "K": ("mat", 3, 3),
    "camera_pose": "pose",
    "T_world_cam": ("mat", 4, 4),
    "world": "str",
    "look": "str",
    "split": "str",
}
ANNOTATION_FIELDS: dict[str, Any] = {
    "id": "int",
    "image_id": "int",
    "category_id": "int",
    "bbox": ("vec", 4),
    "area": "num",
    "iscrowd": "int",
    "obb": ("vec", 5),
    "heading": "num",
    "center": ("vec", 2),
    "keypoints": ("vec", 6),
    "num_keypoints": "int",
    "car_pose": "pose",
    "visible_fraction": "num",
}


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _check_value(value, kind) -> str | None:
    """None if ``value`` has ``kind``, else what is wrong."""
    if kind == "int":
        return None if _is_int(value) else f"expected an integer, got {value!r}"
    if kind == "num":
        return None if _is_num(value) else f"expected a finite number, got {value!r}"
    if kind == "str":
        return None if isinstance(value, str) else f"expected a string, got {value!r}"
    if kind == "pose":
        if not isinstance(value, dict):
            return f"expected a mapping with {list(POSE_KEYS)}, got {value!r}"
        for k in POSE_KEYS:
            if k not in value:
                return f"missing key {k!r}"
            if not _is_num(value[k]):
                return f"{k}: expected a finite number, got {value[k]!r}"
        return None
    if kind[0] == "vec":
        n = kind[1]
        if not isinstance(value, list) or len(value) != n or not all(map(_is_num, value)):
            return f"expected a list of {n} finite numbers, got {value!r}"
        return None
    if kind[0] == "mat":
        r, c = kind[1], kind[2]
        ok = isinstance(value, list) and len(value) == r
        ok = ok and all(isinstance(row, list) and len(row) == c for row in value)
        ok = ok and all(_is_num(x) for row in value for x in row)
        return None if ok else f"expected a {r}x{c} list of finite numbers, got {value!r}"
    raise AssertionError(kind)


def _check_record(rec, schema: dict, where: str) -> None:
    if not isinstance(rec, dict):
        raise DatasetError(f"{where}: expected an object, got {type(rec).__name__}")
    for name, kind in schema.items():
        if name not in rec:
            raise DatasetError(f"{where}: missing field {name!r}")
        problem = _check_value(rec[name], kind)
        if problem:
            raise DatasetError(f"{where}: field {name!r}: {problem}")


def validate_records(
    images: list, annotations: list, categories: list, source: str = ANNOTATIONS_FILE
) -> None:
    """Check fields, types, ids and label geometry; raise ``DatasetError`` naming ``source``."""
    for name, obj in (("images", images), ("annotations", annotations), ("categories", categories)):
        if not isinstance(obj, list):
            raise DatasetError(f"{source}: {name!r} must be a list, got {type(obj).__name__}")
    cat_ids = set()
    for i, cat in enumerate(categories):
        where = f"{source}: categories[{i}]"
        _check_record(cat, {"id": "int", "name": "str"}, where)
        cat_ids.add(cat["id"])
    sizes: dict[int, tuple[int, int]] = {}
    for i, img in enumerate(images):
        where = f"{source}: images[{i}]"
        _check_record(img, IMAGE_FIELDS, where)
        if img["id"] in sizes:
            raise DatasetError(f"{where}: duplicate image id {img['id']}")
        if img["width"] <= 0 or img["height"] <= 0:
            raise DatasetError(f"{where}: size {img['width']}x{img['height']} must be positive")
        sizes[img["id"]] = (img["width"], img["height"])
    ann_ids = set()
    for i, ann in enumerate(annotations):
        where = f"{source}: annotations[{i}]"
        _check_record(ann, ANNOTATION_FIELDS, where)
        if ann["id"] in ann_ids:
            raise DatasetError(f"{where}: duplicate annotation id {ann['id']}")
        if ann["id"] <= 0:
            raise DatasetError(f"{where}: field 'id' must be >= 1 (COCOeval treats 0 as none)")
        ann_ids.add(ann["id"])
        if ann["category_id"] not in cat_ids:
            raise DatasetError(
                f"{where}: field 'category_id': unknown category {ann['category_id']} "
                f"(known: {sorted(cat_ids)})"
            )
        if ann["image_id"] not in sizes:
            raise DatasetError(f"{where}: field 'image_id': no image with id {ann['image_id']}")
        _check_bbox(ann, sizes[ann["image_id"]], where)


def _check_bbox(ann: dict, size: tuple[int, int], where: str) -> None:
    x, y, w, h = ann["bbox"]
    width, height = size
    tol = BBOX_TOLERANCE_PX
    if w <= 0 or h <= 0:
        raise DatasetError(f"{where}: field 'bbox': width and height must be > 0, got {w}, {h}")
    if x < -tol or y < -tol or x + w > width + tol or y + h > height + tol:
        raise DatasetError(
            f"{where}: field 'bbox' {ann['bbox']} lies outside the {width}x{height} image"
        )
    if not 0.0 <= ann["visible_fraction"] <= 1.0 + 1e-6:
        raise DatasetError(f"{where}: field 'visible_fraction' must be in [0, 1]")
    if ann["iscrowd"] not in (0, 1):
        raise DatasetError(f"{where}: field 'iscrowd' must be 0 or 1, got {ann['iscrowd']}")
    flags = ann["keypoints"][2::3]
    if any(f not in (0, 1, 2) for f in flags):
        raise DatasetError(f"{where}: field 'keypoints': visibility flags must be 0, 1 or 2")


# --- writing -------------------------------------------------------------------------
def dumps_json(obj) -> str:
    """The one JSON formatting of the dataset: sorted keys, fixed separators (byte-stable)."""
    return json.dumps(obj, sort_keys=True, indent=None, separators=(",", ":"), allow_nan=False)


def write_annotations(
    path: str | os.PathLike, images: list, annotations: list, info: dict | None = None
) -> None:
    """Validate and write ``annotations.json`` atomically (images sorted by id)."""
    images = sorted(images, key=lambda r: r["id"])
    annotations = sorted(annotations, key=lambda r: r["id"])
    validate_records(images, annotations, CATEGORIES, source=str(path))
    doc = {
        "info": dict(info or {}),
        "licenses": [],
        "images": images,
        "annotations": annotations,
        "categories": CATEGORIES,
    }
    atomic_write_text(path, dumps_json(doc) + "\n")


def encode_png(img: np.ndarray) -> bytes:
    # Level 1: noisy RGB and depth barely compress further, and level 3 costs ~1.3x the time.
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise DatasetError(f"cannot encode a PNG of shape {img.shape} dtype {img.dtype}")
    return buf.tobytes()


def depth_to_png16(depth: np.ndarray) -> np.ndarray:
    """Depth [m] -> uint16 [mm]; no return, NaN and depths beyond 65.535 m -> 0."""
    d = np.asarray(depth, dtype=np.float64)
    mm = np.rint(np.where(np.isfinite(d), d, 0.0) * DEPTH_SCALE_MM)
    mm[(mm < 0) | (mm > 65535)] = 0
    return mm.astype(np.uint16)


def write_depth(path: str | os.PathLike, depth: np.ndarray) -> None:
    """Write a (H, W) depth [m] as a 16-bit millimetre PNG, atomically."""
    atomic_write_bytes(path, encode_png(depth_to_png16(depth)))


def write_rgb(path: str | os.PathLike, rgb: np.ndarray) -> None:
    """Write (H, W, 3) uint8 RGB as a PNG, atomically."""
    atomic_write_bytes(path, encode_png(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)))


def write_mask(path: str | os.PathLike, mask: np.ndarray) -> None:
    """Write (H, W) uint8 semantic ids as a PNG, atomically."""
    atomic_write_bytes(path, encode_png(np.asarray(mask, dtype=np.uint8)))


# --- reading -------------------------------------------------------------------------
def _imread(path: Path, flags: int) -> np.ndarray:
    if not path.is_file():
        raise DatasetError(f"{path}: file is missing")
    img = cv2.imread(str(path), flags)
    if img is None:
        raise DatasetError(f"{path}: cannot decode the image (corrupt or not a PNG)")
    return img


def read_depth(path: str | os.PathLike) -> np.ndarray:
    """16-bit millimetre PNG -> (H, W) float32 depth [m], 0 = no return."""
    path = Path(path)
    img = _imread(path, cv2.IMREAD_UNCHANGED)
    if img.dtype != np.uint16 or img.ndim != 2:
        raise DatasetError(
            f"{path}: depth must be a 1-channel uint16 PNG, got {img.dtype} {img.shape}"
        )
    return img.astype(np.float32) * np.float32(1.0 / DEPTH_SCALE_MM)


def read_rgb(path: str | os.PathLike) -> np.ndarray:
    """Colour PNG -> (H, W, 3) uint8 RGB."""
    path = Path(path)
    img = _imread(path, cv2.IMREAD_COLOR)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_mask(path: str | os.PathLike) -> np.ndarray:
    """Semantic mask PNG -> (H, W) uint8."""
    path = Path(path)
    img = _imread(path, cv2.IMREAD_UNCHANGED)
    if img.dtype != np.uint8 or img.ndim != 2:
        raise DatasetError(
            f"{path}: mask must be a 1-channel uint8 PNG, got {img.dtype} {img.shape}"
        )
    return img


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def png_header(path: Path) -> tuple[int, int, int, int]:
    """(width, height, bit depth, colour type) from a PNG's IHDR; DatasetError if not a PNG."""
    try:
        with open(path, "rb") as f:
            head = f.read(33)
    except FileNotFoundError:
        raise DatasetError(f"{path}: file is missing") from None
    except OSError as e:
        raise DatasetError(f"{path}: cannot read: {e}") from e
    if len(head) < 33 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise DatasetError(f"{path}: not a PNG file (bad or truncated header)")
    w, h, bit_depth, colour = struct.unpack(">IIBB", head[16:26])
    return w, h, bit_depth, colour


# PNG colour types: 0 grey, 2 RGB.
_EXPECTED_PNG = {"file_name": (8, 2), "depth_file": (16, 0), "mask_file": (8, 0)}


def _check_image_files(root: Path, img: dict, decode: bool) -> None:
    for key, (bits, colour) in _EXPECTED_PNG.items():
        path = root / img[key]
        w, h, b, c = png_header(path)
        if (w, h) != (img["width"], img["height"]):
            raise DatasetError(
                f"{path}: size {w}x{h} differs from image {img['id']}'s "
                f"{img['width']}x{img['height']} (field {key!r})"
            )
        if (b, c) != (bits, colour):
            raise DatasetError(
                f"{path}: PNG has bit depth {b}, colour type {c}; {key!r} needs {bits}, {colour}"
            )
        if decode:
            flags = cv2.IMREAD_COLOR if key == "file_name" else cv2.IMREAD_UNCHANGED
            _imread(path, flags)


@dataclass
class CocoDataset:
    """A loaded, validated dataset folder."""

    root: Path
    images: list[dict]  # sorted by id
    annotations: dict[int, list[dict]]  # image id -> its annotations (possibly empty)
    categories: list[dict]
    config: dict | None = None  # dataset.yaml, if present
    info: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.images)

    def image_by_id(self, image_id: int) -> dict:
        return self._by_id[image_id]

    def __post_init__(self) -> None:
        self._by_id = {img["id"]: img for img in self.images}

    def rgb(self, img: dict) -> np.ndarray:
        return read_rgb(self.root / img["file_name"])

    def depth(self, img: dict) -> np.ndarray:
        return read_depth(self.root / img["depth_file"])

    def mask(self, img: dict) -> np.ndarray:
        return read_mask(self.root / img["mask_file"])

    @property
    def annotations_file(self) -> Path:
        return self.root / ANNOTATIONS_FILE


def check_consistent(root: Path, config, info: dict, n_images: int) -> None:
    """dataset.yaml, annotations.json and the frames on disk describe the same dataset,
    else a DatasetError naming what disagrees (an interrupted extension leaves dataset.yaml
    with the new size, annotations.json with the old and some new frames on disk)."""
    if not isinstance(config, dict) or config.get("shard"):
        return  # no generator record (a hand-made set), or a shard (merged later)
    said, key = config.get("frames"), config.get("key")
    on_disk = sum(1 for _ in (root / "rgb").glob("*.png")) if (root / "rgb").is_dir() else 0
    problems = []
    if key and info.get("key") and info["key"] != key:
        problems.append(f"{CONFIG_FILE} has key {key}, {ANNOTATIONS_FILE} {info['key']}")
    if isinstance(said, int) and said != n_images:
        problems.append(f"{CONFIG_FILE} says {said} frames, {ANNOTATIONS_FILE} lists {n_images}")
    if problems:
        problems.append(f"rgb/ holds {on_disk} frames")
        frames = said if isinstance(said, int) else on_disk
        raise DatasetError(
            f"{root}: inconsistent ({'; '.join(problems)}): an interrupted `uavguide dataset` "
            f"run? Finish it with `uavguide dataset --out {root} --frames {frames}` (same "
            "seed, split and config)"
        )


def load_dataset(root: str | os.PathLike, decode_images: bool = False) -> CocoDataset:
    """Read and validate a dataset folder.

    Always checks every field, every label and every file's PNG header (presence, size,
    bit depth); ``decode_images=True`` also decodes every PNG (slow for big sets).
    """
    root = Path(root)
    ann_path = root / ANNOTATIONS_FILE
    if not ann_path.is_file():
        raise DatasetError(f"{ann_path}: file is missing")
    try:
        doc = json.loads(ann_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{ann_path}: invalid JSON: {e}") from e
    if not isinstance(doc, dict):
        raise DatasetError(f"{ann_path}: expected a JSON object at the top level")
    for key in ("images", "annotations", "categories"):
        if key not in doc:
            raise DatasetError(f"{ann_path}: missing field {key!r}")
    images, annotations, categories = doc["images"], doc["annotations"], doc["categories"]
    validate_records(images, annotations, categories, source=str(ann_path))
    for img in images:
        _check_image_files(root, img, decode_images)
    by_image: dict[int, list[dict]] = {img["id"]: [] for img in images}
    for ann in annotations:
        by_image[ann["image_id"]].append(ann)
    config = None
    cfg_path = root / CONFIG_FILE
    if cfg_path.is_file():
        try:
            config = yaml.safe_load(cfg_path.read_text())
        except yaml.YAMLError as e:
            raise DatasetError(f"{cfg_path}: invalid YAML: {e}") from e
    check_consistent(root, config, doc.get("info") or {}, len(images))
    return CocoDataset(
        root=root,
        images=sorted(images, key=lambda r: r["id"]),
        annotations=by_image,
        categories=categories,
        config=config,
        info=doc.get("info") or {},
    )


def check_pycocotools(path: str | os.PathLike):
    """Load ``annotations.json`` with pycocotools (quietly); returns the ``COCO`` object."""
    from pycocotools.coco import COCO

    path = Path(path)
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            return COCO(str(path))
    except Exception as e:  # pycocotools raises bare AssertionError/KeyError
        raise DatasetError(f"{path}: pycocotools cannot load it: {e!r}") from e
