"""The numpy decode: hand-built raw outputs decode to known boxes, headings and centres;
NMS, heading wrap at +-pi, scaling to frame pixels, COCO results."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from uavguide.perception.detection.decode import (
    NUM_OUTPUTS,
    OUTPUT_CHANNELS,
    Detections,
    box_iou,
    decode,
    nms,
    to_coco_results,
)

STRIDES = (8, 16)
W, H = 320, 240


def inv_softplus(y):
    return np.log(np.expm1(y))


def empty_outputs(batch: int = 1) -> list[np.ndarray]:
    """All cells confidently empty: objectness logit -10."""
    outs = [np.zeros((batch, NUM_OUTPUTS, H // s, W // s), np.float32) for s in STRIDES]
    for o in outs:
        o[:, 0] = -10.0
    return outs


def put(outs, level, i, j, box, heading, center, logit=4.0, b=0, scale=1.0):
    """Write the raw values that decode to ``box`` (xyxy), ``heading``, ``center`` at
    cell (i, j) of ``level``; ``scale`` multiplies the (sin, cos) pair (decode normalises)."""
    s = STRIDES[level]
    cu, cv = (j + 0.5) * s, (i + 0.5) * s
    dist = np.array([cu - box[0], cv - box[1], box[2] - cu, box[3] - cv]) / s
    raw = outs[level][b, :, i, j]
    raw[0] = logit
    raw[1:5] = inv_softplus(dist)
    raw[5:7] = scale * math.sin(heading), scale * math.cos(heading)
    raw[7:9] = (center[0] - cu) / s, (center[1] - cv) / s


def test_layout_documented():
    assert OUTPUT_CHANNELS == ("obj", "l", "t", "r", "b", "sin", "cos", "dx", "dy")
    assert NUM_OUTPUTS == 9


def test_hand_built_outputs_decode_to_known_box_heading_centre():
    outs = empty_outputs()
    box, heading, center = (100.0, 60.0, 130.0, 82.0), 2.0, (116.0, 70.5)
    put(outs, 0, 8, 14, box, heading, center, logit=3.0, scale=2.5)  # cell centre (116, 68)
    big = (200.0, 100.0, 290.0, 170.0)
    put(outs, 1, 8, 15, big, -2.5, (246.0, 136.0), logit=2.0)
    (d,) = decode(outs, STRIDES, score_threshold=0.3)
    assert len(d) == 2
    np.testing.assert_allclose(
        d.scores, [1 / (1 + math.exp(-3.0)), 1 / (1 + math.exp(-2.0))], rtol=1e-5
    )
    np.testing.assert_allclose(d.boxes, [box, big], atol=1e-3)
    np.testing.assert_allclose(d.headings, [heading, -2.5], atol=1e-5)
    np.testing.assert_allclose(d.centers, [center, (246.0, 136.0)], atol=1e-3)
    assert d.boxes.dtype == np.float32 and d.centers.shape == (2, 2)


def test_threshold_batch_and_max_detections():
    outs = empty_outputs(batch=2)
    for k in range(5):  # five separate cars in image 1, none in image 0
        put(outs, 0, 3 + 5 * k, 5, (20, 20 + 40 * k, 50, 40 + 40 * k), 0.0, (35, 30 + 40 * k), b=1)
    put(outs, 0, 25, 30, (230, 190, 260, 215), 0.0, (245, 202), logit=-2.0, b=1)  # p = 0.12
    d0, d1 = decode(outs, STRIDES, score_threshold=0.3, max_detections=3)
    assert len(d0) == 0 and d0.boxes.shape == (0, 4)
    assert len(d1) == 3
    assert len(decode(outs, STRIDES, score_threshold=0.1)[1]) == 6


def test_nms_suppresses_duplicates_keeps_separate_cars():
    outs = empty_outputs()
    box = (100.0, 60.0, 140.0, 84.0)
    put(outs, 0, 8, 14, box, 0.5, (120, 72), logit=3.0)
    put(outs, 0, 8, 15, (101.0, 61.0, 141.0, 85.0), 0.6, (121, 72), logit=2.0)  # duplicate
    put(outs, 0, 9, 13, (99.0, 60.0, 139.0, 83.0), 0.4, (119, 72), logit=1.0)  # duplicate
    put(outs, 0, 20, 30, (230.0, 150.0, 262.0, 180.0), 1.0, (246, 165), logit=1.5)
    (d,) = decode(outs, STRIDES, nms_iou=0.5)
    assert len(d) == 2
    np.testing.assert_allclose(d.boxes[0], box, atol=1e-3)  # highest score survives
    assert d.headings[0] == pytest.approx(0.5, abs=1e-5)
    assert np.all(np.diff(d.scores) <= 0)
    (d_all,) = decode(outs, STRIDES, nms_iou=0.99)
    assert len(d_all) == 4


def test_nms_and_box_iou_basics():
    boxes = np.array([[0, 0, 10, 10], [1, 1, 11, 11], [20, 20, 30, 30], [0, 0, 10, 10.0]])
    iou = box_iou(boxes[:1], boxes)
    np.testing.assert_allclose(iou[0], [1.0, 81 / 119, 0.0, 1.0])
    keep = nms(boxes, np.array([0.9, 0.8, 0.7, 0.95]), 0.5)
    assert keep.tolist() == [3, 2]


@pytest.mark.parametrize("sin_sign", [1.0, -1.0, 0.0, -0.0])
def test_heading_wraps_at_pi(sin_sign):
    outs = empty_outputs()
    put(outs, 0, 10, 10, (60, 60, 110, 100), 0.0, (85, 80))
    outs[0][0, 5, 10, 10] = sin_sign * 1e-4
    outs[0][0, 6, 10, 10] = -1.0  # pointing left: heading +-pi
    (d,) = decode(outs, STRIDES)
    h = float(d.headings[0])
    assert -math.pi < h <= math.pi + 1e-6
    assert abs(abs(h) - math.pi) < 2e-4
    if sin_sign == 0.0:  # exactly on the cut: (-pi, pi] gives +pi
        assert h == pytest.approx(math.pi, abs=1e-6)


def test_boxes_clipped_to_the_image():
    outs = empty_outputs()
    put(outs, 0, 0, 0, (-5.0, -3.0, 20.0, 15.0), 0.0, (4, 4))
    (d,) = decode(outs, STRIDES)
    np.testing.assert_allclose(d.boxes[0], (0.0, 0.0, 20.0, 15.0), atol=1e-3)


def test_scaled_to_frame_pixels_recomputes_heading():
    d = Detections(
        boxes=np.array([[10, 20, 30, 40]], np.float32),
        scores=np.array([0.9], np.float32),
        headings=np.array([math.pi / 4], np.float32),
        centers=np.array([[20, 30]], np.float32),
    )
    s = d.scaled(2.0, 1.0)
    np.testing.assert_allclose(s.boxes, [[20, 20, 60, 40]])
    np.testing.assert_allclose(s.centers, [[40, 30]])
    # direction (du, dv) = (1, -1)/sqrt2 -> (2, -1): heading atan2(1, 2)
    assert float(s.headings[0]) == pytest.approx(math.atan2(1.0, 2.0), abs=1e-6)
    iso = d.scaled(2.0, 2.0)
    assert float(iso.headings[0]) == pytest.approx(math.pi / 4, abs=1e-6)
    assert float(d.scaled(1.0, 1.0).headings[0]) == pytest.approx(math.pi / 4, abs=1e-6)


def test_to_coco_results():
    d = Detections(
        boxes=np.array([[10, 20, 30, 50]], np.float32),
        scores=np.array([0.75], np.float32),
        headings=np.array([-1.0], np.float32),
        centers=np.array([[21, 34]], np.float32),
    )
    (r,) = to_coco_results(d, image_id=7)
    assert r["image_id"] == 7 and r["category_id"] == 1
    assert r["bbox"] == [10.0, 20.0, 20.0, 30.0]
    assert r["score"] == pytest.approx(0.75) and r["heading"] == pytest.approx(-1.0)
    assert r["center"] == [21.0, 34.0]
    assert all(type(v) is float for v in r["bbox"])
    assert to_coco_results(Detections.empty(), 3) == []


def test_bad_output_shapes_are_errors():
    with pytest.raises(ValueError, match="output levels"):
        decode(empty_outputs()[:1], STRIDES)
    with pytest.raises(ValueError, match=r"\(B, 9, H, W\)"):
        decode([np.zeros((1, 7, 30, 40)), np.zeros((1, 7, 15, 20))], STRIDES)


def test_decode_does_not_import_torch():
    code = "import sys, uavguide.perception.detection.decode; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
