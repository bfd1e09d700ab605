"""Run a detector (or a seed baseline) on frames; draw and save what it found.

``uavguide predict --model M --source PATH --out DIR``: PATH is one RGB frame (its depth
found beside it as in a dataset folder, ``../depth/<name>``, or given by ``--depth``), a
folder of frames, or a dataset folder. Writes ``DIR/<frame>.png`` (box, heading arrow,
score) and ``DIR/detections.json`` (COCO results, plus the frame's file name).

This module also holds the frame detectors every tool shares (evaluation, benchmarks):
``load_model`` (``.onnx`` -> ``OnnxDetector``, ``.pt`` -> ``TorchDetector``) and
``make_frame_detector`` for the seed's contour methods. All take a frame (RGB uint8,
depth [m]) and return ``Detections`` in frame pixels.
"""

from __future__ import annotations

import argparse
import inspect
import math
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from uavguide.perception.contour import ContourConfig, contour_axis_in_box, find_car_contour
from uavguide.perception.decode import Detections, decode, to_coco_results
from uavguide.perception.onnx_runtime import (
    FrameDetector,
    ModelError,
    OnnxDetector,
    check_frame,
    training_hfov_deg,
)
from uavguide.perception.refine import DEFAULT_REFINE, RefineConfig


def default_decode_params(ckpt: dict | None = None) -> dict:
    """score_threshold, nms_iou, max_detections: the checkpoint's training config where it
    names them, else ``decode``'s own defaults (one source of truth for the numbers)."""
    params = {
        k: v.default
        for k, v in inspect.signature(decode).parameters.items()
        if k in ("score_threshold", "nms_iou", "max_detections")
    }
    train = (ckpt or {}).get("train_config") or {}
    for section in (train, train.get("eval") or {}):
        if isinstance(section, dict):
            params.update(
                {k: section[k] for k in params if isinstance(section.get(k), (int, float))}
            )
    return params


class TorchDetector(FrameDetector):
    """A checkpoint in PyTorch eager (EMA weights, eval), the same interface as OnnxDetector
    (``FrameDetector``: preprocessing, decode, heading refinement)."""

    window_multiple = None  # eager runs any size, but keeps OnnxDetector's contract

    def __init__(
        self,
        path: str | Path,
        threads: int = 1,
        score_threshold: float | None = None,
        nms_iou: float | None = None,
        max_detections: int | None = None,
        refine: RefineConfig | None = DEFAULT_REFINE,
    ):
        import torch

        from uavguide.perception.detector import build_from_checkpoint, load_checkpoint

        torch.set_num_threads(int(threads))
        self.path = Path(path)
        self.refine = refine
        self.model, self.config = build_from_checkpoint(self.path, use_ema=True)
        ckpt = load_checkpoint(self.path)
        d = default_decode_params(ckpt)
        self.hfov_deg = training_hfov_deg(ckpt.get("dataset_config") or ckpt.get("data_config"))
        self.default_score_threshold = float(d["score_threshold"])
        self.score_threshold = float(
            d["score_threshold"] if score_threshold is None else score_threshold
        )
        self.nms_iou = float(d["nms_iou"] if nms_iou is None else nms_iou)
        self.max_detections = int(d["max_detections"] if max_detections is None else max_detections)
        self.channels = self.config.channels
        self.input_size = tuple(self.config.input_size)
        self.strides = tuple(self.config.strides)

    def run_raw(self, batch: np.ndarray) -> list[np.ndarray]:
        """(B, C, H, W) float32 -> raw outputs per stride as numpy."""
        import torch

        with torch.inference_mode():
            outs = self.model(torch.from_numpy(np.ascontiguousarray(batch)))
        return [o.numpy() for o in outs]


def load_model(path: str | Path, threads: int = 1, **decode_kw) -> OnnxDetector | TorchDetector:
    """``.onnx`` -> OnnxDetector, ``.pt`` -> TorchDetector (decode keywords pass through)."""
    path = Path(path)
    if path.suffix == ".onnx":
        return OnnxDetector(path, threads=threads, **decode_kw)
    if path.suffix in (".pt", ".pth"):
        return TorchDetector(path, threads=threads, **decode_kw)
    raise ModelError(f"model {path}: expected an .onnx export or a .pt checkpoint")


class SeedContourDetector:
    """seed-contour: the largest car-like minAreaRect of the RGB frame; no learned model."""

    needs_rgb, needs_depth = True, False
    default_score_threshold = 0.0  # the seed kept whatever it found
    heading_is_axis = True

    def __init__(self, config: ContourConfig | None = None):
        self.config = config or ContourConfig()

    def detect(self, rgb=None, depth=None) -> Detections:
        check_frame(rgb, None, "rgb", "seed-contour")
        found = find_car_contour(rgb, self.config)
        if not found:
            return Detections.empty()
        return Detections(
            boxes=np.array([r.box for r in found], np.float32),
            scores=np.array([r.score for r in found], np.float32),
            headings=np.array([r.axis for r in found], np.float32),
            centers=np.array([r.center for r in found], np.float32),
        )


class SeedYoloContourDetector:
    """seed-yolo-contour: the learned detector's boxes; the axis from minAreaRect in each."""

    heading_is_axis = True

    def __init__(self, learned, config: ContourConfig | None = None):
        self.learned = learned
        self.config = config or ContourConfig()
        self.needs_rgb = True
        self.needs_depth = learned.needs_depth
        self.default_score_threshold = learned.default_score_threshold

    def detect(self, rgb=None, depth=None) -> Detections:
        check_frame(rgb, None, "rgb", "seed-yolo-contour")
        dets = self.learned.detect(rgb=rgb, depth=depth)
        headings = dets.headings.copy()
        for i, box in enumerate(dets.boxes):
            rect = contour_axis_in_box(rgb, box, self.config)
            if rect is not None:
                headings[i] = rect.axis
            else:  # no contour in the crop: the box's long side is the best axis left
                headings[i] = 0.0 if box[2] - box[0] >= box[3] - box[1] else math.pi / 2
        return Detections(dets.boxes, dets.scores, headings, dets.centers)


def make_frame_detector(
    method: str,
    model: str | Path | None,
    threads: int = 1,
    score_threshold: float | None = None,
    nms_iou: float | None = None,
    refine: bool = True,
):
    """A frame detector for ``method`` ("learned", "seed-yolo-contour", "seed-contour");
    ``refine``: the learned headings refined from depth (``perception/refine.py``)."""
    if method == "seed-contour":
        return SeedContourDetector()
    if model is None:
        raise ModelError(f"method {method!r} needs a model (--model)")
    learned = load_model(model, threads=threads, score_threshold=score_threshold, nms_iou=nms_iou,
                         refine=DEFAULT_REFINE if refine else None)  # fmt: skip
    if method == "learned":
        return learned
    if method == "seed-yolo-contour":
        return SeedYoloContourDetector(learned)
    raise ValueError(f"unknown method {method!r}")


def reads_depth(det) -> bool:
    """Whether frame detector ``det`` reads depth: its network does, or its refinement
    (``refine``), whatever the network's input; the following loop gives every model its
    depth frame, so evaluation and predict give it too."""
    return det.needs_depth or getattr(det, "refine", None) is not None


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
    p.add_argument("--source", required=True, help="frame .png, folder of frames or dataset")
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
    from uavguide.config import atomic_write_bytes, atomic_write_json
    from uavguide.datasets.coco import DatasetError, encode_png

    args = build_parser().parse_args(argv)
    out = Path(args.out)
    try:
        det = make_frame_detector(
            args.method, args.model, args.threads, args.score_threshold, args.nms_iou
        )
        results = []
        n = 0
        import cv2

        for name, image_id, rgb, depth in iter_source_frames(
            args.source, args.depth, det.needs_depth, use_depth=reads_depth(det)
        ):
            dets = det.detect(rgb=rgb, depth=depth)
            img = draw_detections(rgb, depth, dets, getattr(det, "heading_is_axis", False))
            atomic_write_bytes(
                out / f"{name}.png", encode_png(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            )
            for r in to_coco_results(dets, image_id):
                results.append({**r, "file_name": name})
            n += 1
    except (ModelError, FileNotFoundError, DatasetError, ValueError) as e:
        print(f"uavguide predict: {e}", file=sys.stderr)
        return 1
    atomic_write_json(out / "detections.json", results)
    print(f"{n} frames, {len(results)} detections -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
