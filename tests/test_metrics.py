"""score_detections on hand-made COCO cases with known answers, and the means' intervals."""

from __future__ import annotations

import math

import numpy as np
import pytest

from uavguide.training.metrics import heading_error_deg, iou_xywh, mean_ci95, score_detections

FX = 554.25
K = [[FX, 0.0, 320.5], [0.0, FX, 240.5], [0.0, 0.0, 1.0]]
DEPTH_M = 17.0  # [m] flat depth used for the metric centre error


def make_gt(n: int = 6) -> dict:
    images, anns = [], []
    for i in range(n):
        iid = i + 1
        images.append(
            {
                "id": iid,
                "file_name": f"rgb/{i:06d}.png",
                "width": 640,
                "height": 480,
                "K": K,
                "look": "summer" if i % 2 == 0 else "winter",
                "world": f"world{1 + i % 3}",
            }
        )
        x, y = 100.0 + 30 * i, 120.0 + 10 * i
        w, h = 100.0, 50.0
        anns.append(
            {
                "id": iid,
                "image_id": iid,
                "category_id": 1,
                "bbox": [x, y, w, h],
                "area": w * h,
                "iscrowd": 0,
                "heading": math.radians(-170 + 60 * i),
                "center": [x + w / 2, y + h / 2],
            }
        )
    return {"images": images, "annotations": anns, "categories": [{"id": 1, "name": "ugv"}]}


def perfect_results(gt: dict) -> list[dict]:
    return [
        {
            "image_id": a["image_id"],
            "category_id": 1,
            "bbox": list(a["bbox"]),
            "score": 0.9,
            "heading": a["heading"],
            "center": list(a["center"]),
        }
        for a in gt["annotations"]
    ]


def flat_depth(image: dict) -> np.ndarray:
    return np.full((image["height"], image["width"]), DEPTH_M, np.float32)


def test_perfect_predictions():
    gt = make_gt()
    m = score_detections(gt, perfect_results(gt), depth_lookup=flat_depth)
    assert m["AP"] == pytest.approx(1.0) and m["AP50"] == pytest.approx(1.0)
    assert m["AP75"] == pytest.approx(1.0)
    assert m["precision"] == 1.0 and m["recall"] == 1.0
    assert m["heading_error_deg_mean"] == pytest.approx(0.0, abs=1e-9)
    assert m["heading_error_deg_p95"] == pytest.approx(0.0, abs=1e-9)
    assert m["center_error_px_mean"] == pytest.approx(0.0, abs=1e-9)
    assert m["center_error_m_mean"] == pytest.approx(0.0, abs=1e-9)
    assert set(m["per_look"]) == {"summer", "winter"}
    assert set(m["per_world"]) == {"world1", "world2", "world3"}
    assert m["per_look"]["winter"]["AP"] == pytest.approx(1.0)
    assert m["per_look"]["winter"]["n_gt"] == 3


def test_known_shift_gives_known_iou_and_centre_error():
    gt = make_gt()
    res = perfect_results(gt)
    dx = 20.0  # IoU = (100 - dx) / (100 + dx) = 2/3 for 100 x 50 boxes
    for r in res:
        r["bbox"][0] += dx
        r["center"][0] += dx
    assert iou_xywh(res[0]["bbox"], gt["annotations"][0]["bbox"]) == pytest.approx(2 / 3)
    m = score_detections(gt, res, depth_lookup=flat_depth)
    assert m["AP50"] == pytest.approx(1.0)
    assert m["AP75"] == pytest.approx(0.0)
    # IoU 0.667 passes the thresholds 0.50, 0.55, 0.60, 0.65 of ten
    assert m["AP"] == pytest.approx(0.4)
    assert m["center_error_px_mean"] == pytest.approx(dx)
    assert m["center_error_m_mean"] == pytest.approx(dx * DEPTH_M / FX, rel=1e-6)


def test_per_visibility_splits_whole_and_cut_cars():
    gt = make_gt()
    for a in gt["annotations"]:  # images 1-2 cut by the border, the rest whole
        a["visible_fraction"] = 0.4 if a["image_id"] <= 2 else 1.0
    gt["images"].append(dict(gt["images"][0], id=99, file_name="rgb/000099.png"))  # no car
    res = perfect_results(gt)
    res[0]["heading"] += math.radians(30.0)  # the cut car in image 1: 30 deg off
    res.append({"image_id": 99, "category_id": 1, "bbox": [5, 5, 40, 20], "score": 0.9})
    m = score_detections(gt, res)
    v = m["per_visibility"]
    assert set(v) == {"whole", "cut", "no_car", "cut_25_95", "min_25"}  # no sliver here
    assert v["whole"]["n_gt"] == 4 and v["cut"]["n_gt"] == 2 and v["no_car"]["n_gt"] == 0
    assert v["whole"]["heading_error_deg_mean"] == pytest.approx(0.0, abs=1e-9)
    assert v["cut"]["heading_error_deg_mean"] == pytest.approx(15.0)
    assert v["whole"]["AP50"] == pytest.approx(1.0) and v["whole"]["fp"] == 0
    assert v["no_car"]["fp"] == 1  # the false positive is counted where it happened
    assert m["fp"] == 1 and m["heading_error_deg_mean"] == pytest.approx(5.0)
    assert v["cut_25_95"]["n_gt"] == 2 and v["min_25"]["n_gt"] == 6 and v["min_25"]["fp"] == 1
    # a car 10 % in view is a sliver, and min_25 leaves it out
    gt["annotations"][0]["visible_fraction"] = 0.1
    v = score_detections(gt, res)["per_visibility"]
    assert v["sliver"]["n_gt"] == 1 and v["cut_25_95"]["n_gt"] == 1 and v["min_25"]["n_gt"] == 5
    assert v["sliver"]["heading_error_deg_mean"] == pytest.approx(30.0)
    assert v["sliver_10_25"]["n_gt"] == 1 and "sliver_0_10" not in v
    gt["annotations"][0]["visible_fraction"] = 0.05  # under 10 %: the other half
    v = score_detections(gt, res)["per_visibility"]
    assert v["sliver_0_10"]["n_gt"] == 1 and "sliver_10_25" not in v
    assert v["sliver_0_10"]["heading_error_deg_mean"] == pytest.approx(30.0)


def test_known_heading_offset():
    gt = make_gt()
    res = perfect_results(gt)
    for r in res:
        r["heading"] += math.radians(10.0)
    m = score_detections(gt, res)
    assert m["heading_error_deg_mean"] == pytest.approx(10.0)
    assert m["heading_error_deg_median"] == pytest.approx(10.0)
    assert m["heading_error_deg_p95"] == pytest.approx(10.0)
    assert m["center_error_m_mean"] is None  # no depth to back-project with


def test_heading_error_wraps_and_mod_180():
    assert heading_error_deg(math.radians(179), math.radians(-179)) == pytest.approx(2.0)
    assert heading_error_deg(math.radians(183), 0.0) == pytest.approx(177.0)
    assert heading_error_deg(math.radians(183), 0.0, mod_180=True) == pytest.approx(3.0)
    gt = make_gt()
    res = perfect_results(gt)
    for r in res:
        r["heading"] += math.pi  # reversed car: the axis is right, the heading 180 deg off
    assert score_detections(gt, res)["heading_error_deg_mean"] == pytest.approx(180.0)
    m = score_detections(gt, res, heading_mod_180=True)
    assert m["heading_error_deg_mean"] == pytest.approx(0.0, abs=1e-9)
    assert m["heading_mod_180"] is True


def test_false_positive_lowers_precision():
    gt = make_gt()
    res = perfect_results(gt)
    res.append(
        {
            "image_id": 1,
            "category_id": 1,
            "bbox": [500.0, 400.0, 60.0, 40.0],
            "score": 0.95,
            "heading": 0.0,
            "center": [530.0, 420.0],
        }
    )
    m = score_detections(gt, res)
    assert m["precision"] == pytest.approx(6 / 7)
    assert m["recall"] == 1.0
    assert m["fp"] == 1
    assert m["AP50"] < 1.0  # the top-scored false positive costs precision on the curve
    # below the operating threshold it does not count for precision
    res[-1]["score"] = 0.2
    m = score_detections(gt, res, score_threshold=0.5)
    assert m["precision"] == 1.0


def test_misses_lower_recall():
    gt = make_gt()
    res = perfect_results(gt)[:4]
    m = score_detections(gt, res)
    assert m["recall"] == pytest.approx(4 / 6)
    assert m["precision"] == 1.0
    assert m["fn"] == 2
    assert m["AP50"] == pytest.approx(4 / 6, abs=0.02)  # 101-point interpolation


def test_no_results_and_bad_results():
    gt = make_gt()
    m = score_detections(gt, [])
    assert m["AP"] == 0.0 and m["recall"] == 0.0 and m["heading_error_deg_mean"] is None
    with pytest.raises(ValueError, match="image_id 99"):
        score_detections(gt, [{"image_id": 99, "bbox": [0, 0, 1, 1], "score": 1.0}])
    with pytest.raises(ValueError, match="'score'"):
        score_detections(gt, [{"image_id": 1, "bbox": [0, 0, 1, 1]}])


# ----------------------------------------------------------------------------- end to end


def test_the_mean_errors_come_with_a_bootstrap_interval():
    assert mean_ci95([2.0] * 10) == [2.0, 2.0]
    # one car of 100 flipped (180 deg): mean 1.8 deg; a resample holds it 0-3 times
    lo, hi = mean_ci95([0.0] * 99 + [180.0])
    assert lo == 0.0 and hi == pytest.approx(5.4)
    assert mean_ci95([0.0] * 99 + [180.0]) == [lo, hi]  # seeded
    a = np.random.default_rng(1).normal(5.0, 1.0, 400)
    lo, hi = mean_ci95(a)
    assert lo < a.mean() < hi and hi - lo == pytest.approx(2 * 1.96 / 20, rel=0.15)


def test_quarter_in_view_and_slivers_are_headline_groups_with_counts():
    gt = make_gt()
    gt["annotations"][0]["visible_fraction"] = 0.1  # image 1: a sliver, 40 deg off
    res = perfect_results(gt)
    res[0]["heading"] += math.radians(40.0)
    m = score_detections(gt, res, depth_lookup=flat_depth)
    q, s = m["quarter_in_view"], m["slivers"]
    assert q["n_gt"] == 5 and s["n_gt"] == 1
    assert q["heading_error_deg_mean"] == pytest.approx(0.0, abs=1e-9)
    assert s["heading_error_deg_mean"] == pytest.approx(40.0)
    assert m["heading_error_deg_mean"] == pytest.approx(40.0 / 6)  # the headline mixes both
    assert q["AP50"] == pytest.approx(1.0) and "center_error_m_mean" in s
    assert q["heading_flips"] == 0 and s["heading_flips"] == 0
    assert q["heading_across"] == 0 and s["heading_across"] == 0
    res[1]["heading"] += math.radians(170.0)  # a car a quarter in view taken the wrong way
    q = score_detections(gt, res, depth_lookup=flat_depth)["quarter_in_view"]
    assert q["heading_flips"] == 1 and q["heading_error_deg_mean"] == pytest.approx(170.0 / 5)
    assert q["heading_across"] == 0  # reversed, its axis right
    res[1]["heading"] -= math.radians(90.0)  # now 80 deg off: its axis across, not past 90
    q = score_detections(gt, res, depth_lookup=flat_depth)["quarter_in_view"]
    assert q["heading_across"] == 1 and q["heading_flips"] == 0
    # no sliver in the split: the group says so with its count
    gt["annotations"][0]["visible_fraction"] = 1.0
    assert score_detections(gt, res)["slivers"]["n_gt"] == 0


def test_per_paint_only_when_the_cars_wear_several_paints():
    gt = make_gt()
    res = perfect_results(gt)
    assert "per_paint" not in score_detections(gt, res)  # no paint recorded
    for a in gt["annotations"]:  # images 1-3 white, 4-6 near-red
        a["paint"] = [0.88, 0.88, 0.88] if a["image_id"] <= 3 else [0.8, 0.1, 0.12]
    res[3]["bbox"][0] += 60.0  # a red car missed at IoU 0.5
    m = score_detections(gt, res)
    assert set(m["per_paint"]) == {"white", "red"}
    assert m["per_paint"]["white"]["n_gt"] == 3 and m["per_paint"]["white"]["recall"] == 1.0
    assert m["per_paint"]["red"]["recall"] == pytest.approx(2 / 3)
    for a in gt["annotations"]:
        a["paint"] = [0.88, 0.88, 0.88]
    assert "per_paint" not in score_detections(gt, res)  # one paint: the headline says it
