"""Detector losses: GIoU/CIoU + L1 box, objectness BCE (IoU-aware), heading, car centre.

``compute_losses`` takes the raw outputs of ``perception.detector.Detector`` and the
loader's targets, assigns labels (``training.assign``), and returns a dict of named,
weighted losses plus their sum ``total``. Box, heading and centre terms are averaged
over the positive cells; objectness is summed over all cells and divided by the number
of positives (YOLOX), so its weight compares with the others.

``decode_predictions`` is the differentiable torch twin of ``perception.decode``'s
per-cell maps (softplus box distances times the stride, centre offsets times the
stride); ``tests/test_assign_loss.py`` checks it agrees with the numpy decode.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from uavguide.perception.detection.decode import BOX, CENTER, HEADING, NUM_OUTPUTS, OBJ

from .assign import AssignConfig, assign_image, make_grid

LOSS_NAMES = ("box", "l1", "obj", "heading", "axis", "center")


@dataclass(frozen=True)
class LossConfig:
    box: float = 5.0  # weight of 1 - GIoU (or CIoU)
    box_type: str = "giou"  # "giou" | "ciou"
    l1: float = 1.0  # weight of the L1 error of the box distances [strides]
    obj: float = 1.0  # weight of the objectness BCE
    iou_aware: bool = True  # objectness target of a positive = IoU of its box (detached)
    heading: float = 4.0  # weight of the heading loss
    # "l2": 0.5 |(sin, cos)_raw - (sin h, cos h)|^2 (= 1 - cos(error) on the unit circle,
    # and pulls the raw vector to unit length, which learns faster than "cos");
    # "cos": 1 - cos(error) of the normalised raw vector
    heading_type: str = "l2"
    # weight of the heading's axis term (``axis_loss``, blind to front and back): it teaches
    # the car's axis while the direction is still a coin toss, when the direction term
    # alone is flat (its best guess for an unknown direction is v = 0)
    axis: float = 1.0  # 0: off
    center: float = 1.0  # weight of the L1 error of the car centre offset [strides]

    def __post_init__(self):
        if self.box_type not in ("giou", "ciou"):
            raise ValueError(f"box_type {self.box_type!r} is not 'giou' or 'ciou'")
        if self.heading_type not in ("l2", "cos"):
            raise ValueError(f"heading_type {self.heading_type!r} is not 'l2' or 'cos'")
        if not (math.isfinite(self.axis) and self.axis >= 0):
            raise ValueError(f"axis weight {self.axis!r} is not a number >= 0")


def flatten_outputs(outputs: Sequence[torch.Tensor]) -> torch.Tensor:
    """Levels (B, 9, H, W) -> (B, N, 9), row-major per level (as the numpy decode)."""
    return torch.cat([o.flatten(2).transpose(1, 2) for o in outputs], 1)


def decode_predictions(
    raw: torch.Tensor, centers: torch.Tensor, cell_strides: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """raw (P, 9) of cells with centres (P, 2), strides (P,) -> boxes (P, 4) xyxy [px],
    heading direction (P, 2) (sin, cos) unnormalised, car centres (P, 2) [px]."""
    s = cell_strides[:, None]
    dist = F.softplus(raw[:, BOX]) * s  # (P, 4) l, t, r, b
    boxes = torch.cat([centers - dist[:, :2], centers + dist[:, 2:]], 1)
    car_centers = centers + raw[:, CENTER] * s
    return boxes, raw[:, HEADING], car_centers


def box_iou_terms(pred: torch.Tensor, true: torch.Tensor, kind: str = "giou") -> tuple:
    """Paired xyxy boxes (P, 4) -> (IoU (P,), GIoU or CIoU (P,))."""
    eps = 1e-7
    lt = torch.maximum(pred[:, :2], true[:, :2])
    rb = torch.minimum(pred[:, 2:], true[:, 2:])
    inter = (rb - lt).clamp(min=0).prod(1)
    wp, hp = (pred[:, 2] - pred[:, 0]), (pred[:, 3] - pred[:, 1])
    wt, ht = (true[:, 2] - true[:, 0]), (true[:, 3] - true[:, 1])
    union = wp * hp + wt * ht - inter + eps
    iou = inter / union
    clt = torch.minimum(pred[:, :2], true[:, :2])
    crb = torch.maximum(pred[:, 2:], true[:, 2:])
    cwh = crb - clt  # (P, 2) enclosing box
    if kind == "giou":
        c_area = cwh.prod(1) + eps
        return iou, iou - (c_area - union) / c_area
    c2 = cwh.pow(2).sum(1) + eps
    d2 = ((pred[:, :2] + pred[:, 2:]) / 2 - (true[:, :2] + true[:, 2:]) / 2).pow(2).sum(1)
    v = (4 / math.pi**2) * (torch.atan(wt / (ht + eps)) - torch.atan(wp / (hp + eps))).pow(2)
    with torch.no_grad():
        alpha = v / (1 - iou + v + eps)
    return iou, iou - d2 / c2 - alpha * v


def heading_loss(head_vec: torch.Tensor, heading: torch.Tensor, config: LossConfig):
    """Raw (sin, cos) vectors (P, 2) and true image headings (P,) [rad] -> (P,) losses."""
    target = torch.stack([torch.sin(heading), torch.cos(heading)], 1)  # (P, 2)
    if config.heading_type == "l2":
        return 0.5 * (head_vec - target).pow(2).sum(1)
    unit = head_vec / head_vec.norm(dim=1, keepdim=True).clamp(min=1e-6)
    return 1.0 - (unit * target).sum(1)  # 1 - cos(error)


def axis_loss(head_vec: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
    """Raw (sin, cos) vectors (P, 2) and true image headings (P,) [rad] -> (P,) losses
    0.5 |D(v) - (sin 2h, cos 2h)|^2, D doubling v's angle and squaring its length: zero
    for v = (sin h, cos h) and for -v alike (the axis, not the direction)."""
    s, c = head_vec[:, 0], head_vec[:, 1]
    doubled = torch.stack([2.0 * s * c, c * c - s * s], 1)
    target = torch.stack([torch.sin(2.0 * heading), torch.cos(2.0 * heading)], 1)
    return 0.5 * (doubled - target).pow(2).sum(1)


def _targets_to(targets: Sequence[dict], device) -> list[dict]:
    """Boxes, headings and centres as float32 on ``device``; copies from pinned memory
    (the loader's ``pin_memory`` on CUDA) run asynchronously."""
    keys = ("boxes", "headings", "centers")
    return [
        {
            k: torch.as_tensor(t[k]).to(device=device, dtype=torch.float32, non_blocking=True)
            for k in keys
        }
        for t in targets
    ]


def compute_losses(
    outputs: Sequence[torch.Tensor],
    targets: Sequence[dict],
    strides: Sequence[int],
    assign_config: AssignConfig | None = None,
    config: LossConfig | None = None,
) -> dict[str, torch.Tensor]:
    """Raw outputs per level (B, 9, H/s, W/s) and per-image targets (``boxes`` (M, 4)
    xyxy, ``headings`` (M,) [rad], ``centers`` (M, 2) [input px]) -> weighted losses
    ``box``, ``l1``, ``obj``, ``heading``, ``center`` and their sum ``total`` (scalars)."""
    assign_config = assign_config or AssignConfig()
    config = config or LossConfig()
    device = outputs[0].device
    raw = flatten_outputs(outputs).float()  # (B, N, 9)
    if raw.shape[-1] != NUM_OUTPUTS:
        raise ValueError(f"expected {NUM_OUTPUTS} output channels, got {raw.shape[-1]}")
    centers, cell_strides, levels = make_grid([o.shape[2:] for o in outputs], strides, device)
    tgts = _targets_to(targets, device)

    # assignment per image -> flat lists of (image, cell, box)
    img_idx, cell_idx, gt_rows = [], [], []
    for b, t in enumerate(tgts):
        gi = assign_image(t["boxes"], centers, cell_strides, levels, assign_config)
        pos = torch.nonzero(gi >= 0).flatten()
        img_idx.append(torch.full_like(pos, b))
        cell_idx.append(pos)
        gt_rows.append(gi[pos])
    img_idx, cell_idx = torch.cat(img_idx), torch.cat(cell_idx)
    n_pos = max(int(cell_idx.numel()), 1)

    obj_target = torch.zeros(raw.shape[:2], device=device)  # (B, N)
    zero = raw.sum() * 0.0  # keeps the graph when an image has no car
    losses = {k: zero for k in ("box", "l1", "heading", "axis", "center")}
    if cell_idx.numel():
        gt_boxes = torch.cat([t["boxes"][r] for t, r in zip(tgts, gt_rows, strict=True)])
        gt_head = torch.cat([t["headings"][r] for t, r in zip(tgts, gt_rows, strict=True)])
        gt_ctr = torch.cat([t["centers"][r] for t, r in zip(tgts, gt_rows, strict=True)])
        p = raw[img_idx, cell_idx]  # (P, 9)
        c, s = centers[cell_idx], cell_strides[cell_idx]
        boxes, head_vec, car_ctr = decode_predictions(p, c, s)
        iou, giou = box_iou_terms(boxes, gt_boxes, config.box_type)
        losses["box"] = config.box * (1.0 - giou).sum() / n_pos
        gt_dist = torch.cat([c - gt_boxes[:, :2], gt_boxes[:, 2:] - c], 1)  # (P, 4) [px]
        pred_dist = torch.cat([c - boxes[:, :2], boxes[:, 2:] - c], 1)
        losses["l1"] = config.l1 * ((pred_dist - gt_dist).abs() / s[:, None]).sum() / n_pos
        losses["heading"] = config.heading * heading_loss(head_vec, gt_head, config).sum() / n_pos
        if config.axis > 0:
            losses["axis"] = config.axis * axis_loss(head_vec, gt_head).sum() / n_pos
        losses["center"] = config.center * ((car_ctr - gt_ctr).abs() / s[:, None]).sum() / n_pos
        obj_target[img_idx, cell_idx] = iou.detach().clamp(min=0.0) if config.iou_aware else 1.0
    bce = F.binary_cross_entropy_with_logits(raw[..., OBJ], obj_target, reduction="sum")
    losses["obj"] = config.obj * bce / n_pos
    losses["total"] = sum(losses[k] for k in LOSS_NAMES)
    return losses
