"""Raw detector outputs -> car detections (boxes, scores, headings, centres). Numpy only.

This is THE decode: PyTorch evaluation (``detection.model.predict``), ONNX Runtime
(``runtime.OnnxDetector``) and the tests all call :func:`decode`, so the meaning of
the network's channels is defined here and nowhere else.

Output layout of every stride level, ``(B, 9, H / s, W / s)``, see ``OUTPUT_CHANNELS``:

=====  =======  ==============================================================
index  name     meaning once decoded
=====  =======  ==============================================================
0      obj      objectness logit; score = sigmoid(obj)
1-4    l t r b  box distances from the cell centre [input px] = softplus(raw) * s
5      sin      heading direction, y part (raw; normalised by atan2)
6      cos      heading direction, x part
7-8    dx dy    car centre = cell centre + (dx, dy) * s [input px]
=====  =======  ==============================================================

Cell (i, j) (row, column) of level stride s has its centre at ((j + 0.5) s, (i + 0.5) s)
in continuous COCO input-pixel coordinates. Heading is the image angle atan2(-dv, du)
(CCW from image right, image-up positive), radians in (-pi, pi].

The differentiable torch twin used by the loss (``training.loss.decode_predictions``)
mirrors these maps; ``tests/test_assign_loss.py`` checks that both agree.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from uavguide.angles import wrap_angle

OUTPUT_CHANNELS: tuple[str, ...] = ("obj", "l", "t", "r", "b", "sin", "cos", "dx", "dy")
NUM_OUTPUTS = len(OUTPUT_CHANNELS)
OBJ = 0
BOX = slice(1, 5)
HEADING = slice(5, 7)
CENTER = slice(7, 9)

# decode's defaults; a checkpoint's training config may name its own (factory).
SCORE_THRESHOLD = 0.3  # objectness (sigmoid) a detection needs
NMS_IOU = 0.5  # boxes overlapping a better one by more than this IoU are dropped
MAX_DETECTIONS = 10  # per image, best first


@dataclass
class Detections:
    """Detections of one image. Coordinates in the pixels of the image decoded."""

    boxes: np.ndarray  # (N, 4) float32 xyxy [px]
    scores: np.ndarray  # (N,) float32 in [0, 1], descending
    headings: np.ndarray  # (N,) float32 image angle [rad] in (-pi, pi]
    centers: np.ndarray  # (N, 2) float32 car centre (u, v) [px]

    def __len__(self) -> int:
        return int(self.scores.shape[0])

    @classmethod
    def empty(cls) -> Detections:
        return cls(
            boxes=np.zeros((0, 4), np.float32),
            scores=np.zeros((0,), np.float32),
            headings=np.zeros((0,), np.float32),
            centers=np.zeros((0, 2), np.float32),
        )

    def scaled(self, sx: float, sy: float) -> Detections:
        """Map to another pixel grid, e.g. input px -> frame px with sx = 640 / 320.

        Under an anisotropic scale the heading changes: the direction (du, dv) =
        (cos h, -sin h) becomes (sx cos h, -sy sin h).
        """
        h = self.headings.astype(np.float64)
        headings = wrap_angle(np.arctan2(np.sin(h) * sy, np.cos(h) * sx))
        return Detections(
            boxes=(self.boxes * np.array([sx, sy, sx, sy], np.float32)).astype(np.float32),
            scores=self.scores.copy(),
            headings=headings.astype(np.float32),
            centers=(self.centers * np.array([sx, sy], np.float32)).astype(np.float32),
        )


def sigmoid(x: np.ndarray) -> np.ndarray:
    # tanh form: no overflow warnings for large |x|
    return 0.5 * (1.0 + np.tanh(0.5 * x))


def softplus(x: np.ndarray) -> np.ndarray:
    return np.logaddexp(0.0, x)


def grid_centers(height: int, width: int, stride: int) -> np.ndarray:
    """Cell centres of one level, (H * W, 2) as (u, v) [input px], row-major like flatten."""
    jj, ii = np.meshgrid(np.arange(width), np.arange(height))
    return np.stack([(jj.ravel() + 0.5) * stride, (ii.ravel() + 0.5) * stride], axis=1)


def flatten_outputs(
    outputs: Sequence[np.ndarray], strides: Sequence[int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Concatenate the levels: raw (B, N, 9), cell centres (N, 2), stride per cell (N,)."""
    if len(outputs) != len(strides):
        raise ValueError(f"got {len(outputs)} output levels for {len(strides)} strides")
    raws, centers, cell_strides = [], [], []
    for out, s in zip(outputs, strides, strict=True):
        out = np.asarray(out)
        if out.ndim != 4 or out.shape[1] != NUM_OUTPUTS:
            raise ValueError(f"expected (B, {NUM_OUTPUTS}, H, W) per level, got {out.shape}")
        b, c, h, w = out.shape
        raws.append(out.reshape(b, c, h * w).transpose(0, 2, 1))  # (B, H*W, 9)
        centers.append(grid_centers(h, w, s))
        cell_strides.append(np.full(h * w, float(s)))
    return np.concatenate(raws, 1), np.concatenate(centers, 0), np.concatenate(cell_strides, 0)


def decode_dense(
    raw: np.ndarray, centers: np.ndarray, cell_strides: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Decode every cell, no thresholding: raw (..., N, 9) -> scores (..., N),
    boxes (..., N, 4) xyxy, headings (..., N), car centres (..., N, 2)."""
    raw = raw.astype(np.float64)
    s = cell_strides[:, None]
    scores = sigmoid(raw[..., OBJ])
    dist = softplus(raw[..., BOX]) * s  # (..., N, 4) l, t, r, b [px]
    u, v = centers[:, 0], centers[:, 1]
    boxes = np.stack(
        [u - dist[..., 0], v - dist[..., 1], u + dist[..., 2], v + dist[..., 3]], axis=-1
    )
    headings = wrap_angle(np.arctan2(raw[..., 5], raw[..., 6]))
    car_centers = centers + raw[..., CENTER] * s
    return scores, boxes, headings, car_centers


def box_area(boxes: np.ndarray) -> np.ndarray:
    return np.clip(boxes[..., 2] - boxes[..., 0], 0, None) * np.clip(
        boxes[..., 3] - boxes[..., 1], 0, None
    )


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise IoU of xyxy boxes: (N, 4), (M, 4) -> (N, M)."""
    a = np.asarray(a, np.float64).reshape(-1, 4)
    b = np.asarray(b, np.float64).reshape(-1, 4)
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    wh = np.clip(rb - lt, 0, None)
    inter = wh[..., 0] * wh[..., 1]
    union = box_area(a)[:, None] + box_area(b)[None, :] - inter
    return inter / np.maximum(union, 1e-12)


def nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Greedy non-maximum suppression; indices kept, highest score first."""
    order = np.argsort(-scores, kind="stable")
    keep = []
    while order.size:
        i = order[0]
        keep.append(i)
        if order.size == 1:
            break
        iou = box_iou(boxes[i : i + 1], boxes[order[1:]])[0]
        order = order[1:][iou <= iou_threshold]
    return np.asarray(keep, dtype=np.int64)


def decode(
    outputs: Sequence[np.ndarray],
    strides: Sequence[int],
    score_threshold: float = SCORE_THRESHOLD,
    nms_iou: float = NMS_IOU,
    max_detections: int = MAX_DETECTIONS,
) -> list[Detections]:
    """Raw outputs per stride, each (B, 9, H / s, W / s) -> one ``Detections`` per image.

    Boxes are clipped to the input image (W, H) = (W / s * s, H / s * s) of level 0.
    """
    raw, centers, cell_strides = flatten_outputs(outputs, strides)
    h0, w0 = np.asarray(outputs[0]).shape[2:]
    img_w, img_h = w0 * strides[0], h0 * strides[0]
    results = []
    for b in range(raw.shape[0]):
        keep = sigmoid(raw[b, :, OBJ].astype(np.float64)) >= score_threshold
        if not keep.any():
            results.append(Detections.empty())
            continue
        scores, boxes, headings, car_centers = decode_dense(
            raw[b, keep], centers[keep], cell_strides[keep]
        )
        boxes[:, [0, 2]] = np.clip(boxes[:, [0, 2]], 0, img_w)
        boxes[:, [1, 3]] = np.clip(boxes[:, [1, 3]], 0, img_h)
        idx = nms(boxes, scores, nms_iou)[:max_detections]
        results.append(
            Detections(
                boxes=boxes[idx].astype(np.float32),
                scores=scores[idx].astype(np.float32),
                headings=headings[idx].astype(np.float32),
                centers=car_centers[idx].astype(np.float32),
            )
        )
    return results


def to_coco_results(dets: Detections, image_id: int, category_id: int = 1) -> list[dict]:
    """COCO results dicts (bbox xywh, plus heading [rad] and centre [u, v]) of one image."""
    out = []
    for box, score, heading, center in zip(
        dets.boxes, dets.scores, dets.headings, dets.centers, strict=True
    ):
        x0, y0, x1, y1 = (float(v) for v in box)
        out.append(
            {
                "image_id": int(image_id),
                "category_id": int(category_id),
                "bbox": [x0, y0, x1 - x0, y1 - y0],
                "score": float(score),
                "heading": float(heading),
                "center": [float(center[0]), float(center[1])],
            }
        )
    return out
