"""Label assignment (positives at the right stride and cells) and the losses."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from uavguide.perception.detection.decode import decode_dense, flatten_outputs
from uavguide.training.assign import AssignConfig, assign_image, make_grid
from uavguide.training.loss import (
    LOSS_NAMES,
    LossConfig,
    axis_loss,
    box_iou_terms,
    compute_losses,
    decode_predictions,
)

STRIDES = (8, 16)
SHAPES = [(30, 40), (15, 20)]  # 320 x 240 input


@pytest.fixture(scope="module")
def grid():
    return make_grid(SHAPES, STRIDES)


def positives(box, grid, config=None):
    centers, strides, levels = grid
    gi = assign_image(torch.tensor([box], dtype=torch.float32), centers, strides, levels, config)
    pos = gi == 0
    return centers[pos], strides[pos]


def test_small_box_gets_stride8_cells_inside_and_near_centre(grid):
    box = (100.0, 60.0, 130.0, 80.0)  # 30 x 20 px -> stride 8
    c, s = positives(box, grid)
    assert len(c) > 0 and torch.all(s == 8)
    # cell centres (j + 0.5) * 8 strictly inside the box and within 2.5 strides of (115, 70)
    us = sorted({float(u) for u in c[:, 0]})
    vs = sorted({float(v) for v in c[:, 1]})
    assert us == [108.0, 116.0, 124.0] and vs == [68.0, 76.0]
    assert len(c) == 6


def test_large_box_gets_stride16_cells(grid):
    box = (10.0, 10.0, 106.0, 70.0)  # 96 x 60 px -> stride 16
    c, s = positives(box, grid)
    assert torch.all(s == 16) and len(c) == 15  # 5 columns x 3 rows
    assert float(c[:, 0].min()) == 24.0 and float(c[:, 0].max()) == 88.0


def test_boundary_sizes_go_to_both_levels(grid):
    c, s = positives((100.0, 100.0, 170.0, 150.0), grid)  # 70 px, within 16 px of 64
    assert set(s.tolist()) == {8.0, 16.0}


@pytest.mark.parametrize(
    "box",
    [(3.0, 5.0, 40.0, 31.0), (250.0, 200.0, 318.0, 239.0), (77.3, 91.9, 101.2, 104.4)],
)
def test_no_positive_outside_the_box(box, grid):
    c, s = positives(box, grid)
    assert len(c) > 0
    assert torch.all((c[:, 0] > box[0]) & (c[:, 0] < box[2]))
    assert torch.all((c[:, 1] > box[1]) & (c[:, 1] < box[3]))
    gc = torch.tensor([(box[0] + box[2]) / 2, (box[1] + box[3]) / 2])
    assert torch.all((c - gc).abs().max(1).values < 2.5 * s)


def test_radius_limits_positives(grid):
    box = (40.0, 40.0, 70.0, 70.0)  # 30 px at stride 8: 4 x 4 cells inside
    n_wide = len(positives(box, grid)[0])
    n_tight = len(positives(box, grid, AssignConfig(center_radius=1.0))[0])
    assert n_wide == 16 and n_tight == 4


def test_tiny_box_gets_its_centre_cell(grid):
    c, s = positives((101.0, 101.0, 105.0, 104.0), grid)  # smaller than a stride
    assert len(c) == 1 and float(s[0]) == 8
    assert c[0].tolist() == [100.0, 100.0]


def test_overlapping_boxes_cell_goes_to_smaller(grid):
    centers, strides, levels = grid
    # 45 px (both levels) around 25 px (stride 8): they compete for stride-8 cells
    boxes = torch.tensor([[90.0, 50.0, 135.0, 85.0], [100.0, 60.0, 125.0, 80.0]])
    gi = assign_image(boxes, centers, strides, levels)
    inside_small = (
        (centers[:, 0] > 100) & (centers[:, 0] < 125) & (centers[:, 1] > 60) & (centers[:, 1] < 80)
    )
    both = inside_small & (gi >= 0) & (strides == 8)
    assert both.any() and torch.all(gi[both] == 1)
    assert (gi == 0).any()


def test_no_boxes_no_positives(grid):
    centers, strides, levels = grid
    gi = assign_image(torch.zeros(0, 4), centers, strides, levels)
    assert gi.shape == (centers.shape[0],) and torch.all(gi == -1)


def test_torch_decode_twin_matches_numpy_decode():
    rng = np.random.default_rng(0)
    outs = [rng.normal(size=(2, 9, h, w)).astype(np.float32) for h, w in SHAPES]
    raw_np, centers_np, strides_np = flatten_outputs(outs, STRIDES)
    scores, boxes, headings, car = decode_dense(raw_np, centers_np, strides_np)
    centers, strides, _ = make_grid(SHAPES, STRIDES)
    np.testing.assert_allclose(centers.numpy(), centers_np)
    raw_t = torch.from_numpy(raw_np[1])
    b_t, h_t, c_t = decode_predictions(raw_t, centers, strides)
    np.testing.assert_allclose(b_t.numpy(), boxes[1], rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(c_t.numpy(), car[1], rtol=1e-5, atol=1e-3)
    h = torch.atan2(h_t[:, 0], h_t[:, 1]).numpy()
    np.testing.assert_allclose(np.cos(h - headings[1]), 1.0, atol=1e-5)


def perfect_outputs(targets, config=None):
    """Raw outputs that encode the true boxes, headings and centres at every positive cell
    and say "empty" elsewhere."""
    centers, strides, levels = make_grid(SHAPES, STRIDES)
    raw = torch.zeros(len(targets), centers.shape[0], 9)
    raw[..., 0] = -12.0
    for b, t in enumerate(targets):
        gi = assign_image(t["boxes"], centers, strides, levels, config)
        pos = torch.nonzero(gi >= 0).flatten()
        box, c, s = t["boxes"][gi[pos]], centers[pos], strides[pos][:, None]
        dist = torch.cat([c - box[:, :2], box[:, 2:] - c], 1) / s
        h = t["headings"][gi[pos]]
        raw[b, pos, 0] = 12.0
        raw[b, pos, 1:5] = torch.log(torch.expm1(dist))
        raw[b, pos, 5], raw[b, pos, 6] = torch.sin(h), torch.cos(h)
        raw[b, pos, 7:9] = (t["centers"][gi[pos]] - c) / s
    outs, k = [], 0
    for h, w in SHAPES:
        outs.append(raw[:, k : k + h * w].transpose(1, 2).reshape(len(targets), 9, h, w))
        k += h * w
    return outs


def make_targets():
    return [
        {
            "boxes": torch.tensor([[100.0, 60.0, 130.0, 80.0], [180.0, 100.0, 260.0, 160.0]]),
            "headings": torch.tensor([3.0, -1.2]),
            "centers": torch.tensor([[116.0, 71.0], [221.0, 128.0]]),
        },
        {"boxes": torch.zeros(0, 4), "headings": torch.zeros(0), "centers": torch.zeros(0, 2)},
    ]


@pytest.mark.parametrize("heading_type", ["l2", "cos"])
def test_perfect_prediction_has_near_zero_losses(heading_type):
    targets = make_targets()
    cfg = LossConfig(heading_type=heading_type, iou_aware=False)
    losses = compute_losses(perfect_outputs(targets), targets, STRIDES, config=cfg)
    assert set(losses) == {*LOSS_NAMES, "total"}
    for k in ("box", "l1", "heading", "axis", "center"):
        assert losses[k].item() < 1e-4, (k, losses[k].item())
    assert losses["obj"].item() < 1e-3


def test_worse_predictions_cost_more_and_gradients_flow():
    targets = make_targets()
    good = perfect_outputs(targets)
    base = compute_losses(good, targets, STRIDES)
    for sl, name, delta in (
        (slice(1, 5), "box", 0.5),
        (slice(5, 7), "heading", -2.0),  # (sin, cos) -> -(sin, cos): heading + 180 deg
        (slice(7, 9), "center", 0.5),
    ):
        outs = [o.clone() for o in good]
        for o in outs:
            o[:, sl] = o[:, sl] * (1 + delta) if name == "heading" else o[:, sl] + delta
        assert compute_losses(outs, targets, STRIDES)[name] > base[name] + 0.05, name
    outs = [o.clone().requires_grad_(True) for o in good]
    compute_losses(outs, targets, STRIDES)["total"].backward()
    assert all(torch.isfinite(o.grad).all() for o in outs)


def test_heading_loss_is_one_minus_cos_on_the_unit_circle():
    targets = make_targets()
    outs = perfect_outputs(targets)
    err = math.radians(60)
    for o in outs:  # rotate every predicted heading by +60 deg
        s, c = o[:, 5].clone(), o[:, 6].clone()
        o[:, 5] = s * math.cos(err) + c * math.sin(err)
        o[:, 6] = c * math.cos(err) - s * math.sin(err)
    for kind in ("l2", "cos"):
        cfg = LossConfig(heading=1.0, heading_type=kind)
        loss = compute_losses(outs, targets, STRIDES, config=cfg)["heading"].item()
        assert loss == pytest.approx(1 - math.cos(err), abs=1e-4), kind


def test_axis_loss_sees_the_axis_not_the_direction():
    h = torch.tensor([0.3, -2.0, 1.0])
    v = torch.stack([torch.sin(h), torch.cos(h)], 1)
    assert axis_loss(v, h).abs().max().item() < 1e-6
    assert axis_loss(-v, h).abs().max().item() < 1e-6  # front and back alike
    # 45 deg off: doubled 90 deg, 0.5 |d - t|^2 = 1; 90 deg off: doubled 180 deg -> 2
    for err, want in ((math.pi / 4, 1.0), (math.pi / 2, 2.0)):
        w = torch.stack([torch.sin(h + err), torch.cos(h + err)], 1)
        assert axis_loss(w, h).tolist() == pytest.approx([want] * 3, abs=1e-5)
    # a zero vector (no heading learned yet) costs 0.5, as the direction term's does
    assert axis_loss(torch.zeros(3, 2), h).tolist() == pytest.approx([0.5] * 3, abs=1e-6)


def test_axis_term_is_weighted_and_off_at_weight_zero():
    targets = make_targets()
    flipped = [o.clone() for o in perfect_outputs(targets)]
    for o in flipped:
        o[:, 5:7] = -o[:, 5:7]  # heading + 180 deg: the axis is right
    off = compute_losses(flipped, targets, STRIDES, config=LossConfig(axis=0.0))
    on = compute_losses(flipped, targets, STRIDES, config=LossConfig(axis=3.0))
    assert off["axis"].item() == 0.0 and on["axis"].item() < 1e-4
    assert on["heading"].item() == pytest.approx(off["heading"].item()) and off["heading"] > 1
    turned = [o.clone() for o in perfect_outputs(targets)]
    for o in turned:
        o[:, 5:7] = torch.stack([o[:, 6], -o[:, 5]], 1)  # heading + 90 deg
    got = compute_losses(turned, targets, STRIDES, config=LossConfig(axis=3.0))["axis"].item()
    assert got == pytest.approx(3.0 * 2.0, abs=1e-4)
    with pytest.raises(ValueError, match="axis"):
        LossConfig(axis=-1.0)


def test_empty_batch_is_finite():
    targets = [make_targets()[1]] * 2
    outs = [torch.zeros(2, 9, h, w, requires_grad=True) for h, w in SHAPES]
    losses = compute_losses(outs, targets, STRIDES)
    losses["total"].backward()
    assert losses["box"].item() == 0.0 and losses["obj"].item() > 0


def test_giou_and_ciou():
    a = torch.tensor([[0.0, 0.0, 10.0, 10.0], [0.0, 0.0, 10.0, 10.0]])
    b = torch.tensor([[0.0, 0.0, 10.0, 10.0], [20.0, 0.0, 30.0, 10.0]])
    iou, giou = box_iou_terms(a, b, "giou")
    assert iou.tolist() == pytest.approx([1.0, 0.0], abs=1e-6)
    assert giou.tolist() == pytest.approx([1.0, -1.0 / 3.0], abs=1e-5)
    _, ciou = box_iou_terms(a, b, "ciou")
    assert ciou[0].item() == pytest.approx(1.0, abs=1e-5) and ciou[1].item() < 0
