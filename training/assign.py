"""Label assignment for the anchor-free detector: centre sampling at the right stride.

A cell of stride s is a positive for a true box when
- the box's size (its longer side) falls in that level's size range (``size_bounds``
  splits the levels; objects within ``overlap`` px of a bound go to both levels),
- the cell centre ((j + 0.5) s, (i + 0.5) s) lies inside the box, and
- the cell centre lies within ``center_radius`` strides of the box centre (Chebyshev).
A cell claimed by several boxes takes the smallest (FCOS). A box that gets no cell (only
boxes smaller than a stride) falls back to the cell that holds its centre.

Pure torch functions, no state: the loss calls :func:`assign_image` per image.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class AssignConfig:
    center_radius: float = 2.5  # [strides] around the box centre
    # [input px] level k takes boxes whose longer side is in [bounds[k-1], bounds[k]);
    # 64: cars up to ~80 px (drone high) at stride 8, larger ones (drone low) at 16
    size_bounds: tuple[float, ...] = (64.0,)
    overlap: float = 16.0  # [input px] sizes within this of a bound go to both levels


def make_grid(
    shapes: Sequence[tuple[int, int]], strides: Sequence[int], device=None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Cells of all levels, row-major per level like ``perception.decode.flatten_outputs``:
    centres (N, 2) (u, v) [input px], stride per cell (N,), level index per cell (N,)."""
    centers, cell_strides, levels = [], [], []
    for k, ((h, w), s) in enumerate(zip(shapes, strides, strict=True)):
        ii, jj = torch.meshgrid(
            torch.arange(h, device=device), torch.arange(w, device=device), indexing="ij"
        )
        c = torch.stack([(jj.reshape(-1) + 0.5) * s, (ii.reshape(-1) + 0.5) * s], 1)
        centers.append(c.float())
        cell_strides.append(torch.full((h * w,), float(s), device=device))
        levels.append(torch.full((h * w,), k, dtype=torch.long, device=device))
    return torch.cat(centers), torch.cat(cell_strides), torch.cat(levels)


def level_mask(boxes: torch.Tensor, n_levels: int, config: AssignConfig) -> torch.Tensor:
    """(M, 4) xyxy -> (M, n_levels) bool: which levels each box is assigned to."""
    if len(config.size_bounds) != n_levels - 1:
        raise ValueError(
            f"size_bounds {config.size_bounds} must have {n_levels - 1} values for "
            f"{n_levels} levels"
        )
    size = torch.maximum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1])  # (M,)
    inf = float("inf")
    lo = torch.tensor([-inf, *config.size_bounds], device=boxes.device) - config.overlap
    hi = torch.tensor([*config.size_bounds, inf], device=boxes.device) + config.overlap
    return (size[:, None] >= lo[None]) & (size[:, None] < hi[None])


def assign_image(
    boxes: torch.Tensor,
    centers: torch.Tensor,
    cell_strides: torch.Tensor,
    levels: torch.Tensor,
    config: AssignConfig | None = None,
) -> torch.Tensor:
    """Assign cells to true boxes of one image.

    boxes (M, 4) xyxy [input px]; centers (N, 2), cell_strides (N,), levels (N,) from
    :func:`make_grid`. Returns (N,) long: index of the assigned box, -1 for negatives.
    """
    config = config or AssignConfig()
    n = centers.shape[0]
    if boxes.numel() == 0:
        return torch.full((n,), -1, dtype=torch.long, device=centers.device)
    boxes = boxes.to(centers.dtype)
    n_levels = int(levels.max()) + 1
    u, v = centers[:, 0:1], centers[:, 1:2]  # (N, 1)
    inside = (u > boxes[:, 0]) & (u < boxes[:, 2]) & (v > boxes[:, 1]) & (v < boxes[:, 3])
    gc = (boxes[:, :2] + boxes[:, 2:]) / 2  # (M, 2) box centres
    r = config.center_radius * cell_strides[:, None]  # (N, 1)
    near = ((u - gc[:, 0]).abs() < r) & ((v - gc[:, 1]).abs() < r)  # (N, M)
    on_level = level_mask(boxes, n_levels, config)[:, levels].T  # (N, M)
    cand = inside & near & on_level  # (N, M)

    # boxes with no candidate (smaller than a stride): the cell holding the centre
    empty = ~cand.any(0)
    if empty.any():
        for m in torch.nonzero(empty).flatten().tolist():
            lvl = on_level[:, m]
            d = (centers - gc[m]).abs().max(1).values / cell_strides  # (N,) [strides]
            d = torch.where(lvl, d, torch.full_like(d, float("inf")))
            cand[torch.argmin(d), m] = True

    area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])  # (M,)
    cost = torch.where(
        cand, area[None].expand_as(cand), torch.full_like(cand, float("inf"), dtype=area.dtype)
    )
    best = cost.argmin(1)  # (N,) smallest box among candidates
    return torch.where(cand.any(1), best, torch.full_like(best, -1))
