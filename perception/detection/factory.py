"""The frame detectors every tool shares: the loop, evaluation, predict, benchmarks.

``load_model`` (``.onnx`` -> ``OnnxDetector``, ``.pt`` -> ``TorchDetector``) and
``make_frame_detector`` for the learned detector and the seed's contour methods. All take
a frame (RGB uint8, depth [m]) and return ``Detections`` in frame pixels.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .baselines import ContourConfig, contour_axis_in_box, find_car_contour
from .decode import MAX_DETECTIONS, NMS_IOU, SCORE_THRESHOLD, Detections
from .refine import DEFAULT_REFINE, RefineConfig
from .runtime import FrameDetector, ModelError, OnnxDetector, check_frame, training_hfov_deg


def default_decode_params(ckpt: dict | None = None) -> dict:
    """score_threshold, nms_iou, max_detections: the checkpoint's training config where it
    names them, else ``decode``'s own defaults (``decode.SCORE_THRESHOLD`` etc.)."""
    params = {
        "score_threshold": SCORE_THRESHOLD,
        "nms_iou": NMS_IOU,
        "max_detections": MAX_DETECTIONS,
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

        from uavguide.perception.detection.model import build_from_checkpoint, load_checkpoint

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
    ``refine``: the learned headings refined from depth (``perception/detection/refine.py``)."""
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
