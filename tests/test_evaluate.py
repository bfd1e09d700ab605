"""``uavguide evaluate`` and ``uavguide predict`` on a hand-made dataset folder: the CLI
writes its files, an ONNX file and its checkpoint score alike, every model gets depth."""

from __future__ import annotations

import math

import numpy as np
import pytest

FX = 554.25
K = [[FX, 0.0, 320.5], [0.0, FX, 240.5], [0.0, 0.0, 1.0]]


def write_tiny_dataset(root, n: int = 4, seed: int = 0) -> list[dict]:
    """A hand-made dataset folder: flat ground 18 m below, one dark box-shaped car."""
    import cv2

    from uavguide.datasets import coco

    rng = np.random.default_rng(seed)
    images, anns = [], []
    pose = {"x": 0.0, "y": 0.0, "z": 18.0, "roll": 0.0, "pitch": 0.0, "yaw": 0.0}
    for i in range(n):
        ground = 18.0
        heading = float(rng.uniform(-math.pi, math.pi))
        cu, cv = float(rng.uniform(200, 440)), float(rng.uniform(170, 310))
        px_per_m = FX / (ground - 1.5)
        rect = ((cu, cv), (4.5 * px_per_m, 1.8 * px_per_m), -math.degrees(heading))
        poly = np.round(cv2.boxPoints(rect)).astype(np.int32)
        depth = np.full((480, 640), ground, np.float32)
        rgb = np.full((480, 640, 3), 238, np.uint8)
        mask = np.zeros((480, 640), np.uint8)
        cv2.fillPoly(depth, [poly], ground - 1.5)
        cv2.fillPoly(rgb, [poly], (50, 60, 140))
        cv2.fillPoly(mask, [poly], 2)
        ys, xs = np.nonzero(mask)
        x0, y0, x1, y1 = xs.min(), ys.min(), xs.max() + 1.0, ys.max() + 1.0
        name = f"{i:06d}.png"
        coco.write_rgb(root / "rgb" / name, rgb)
        coco.write_depth(root / "depth" / name, depth)
        coco.write_mask(root / "mask" / name, mask)
        fu, fv = cu + 0.5 + 70 * math.cos(heading), cv + 0.5 - 70 * math.sin(heading)
        ru, rv = cu + 0.5 - 70 * math.cos(heading), cv + 0.5 + 70 * math.sin(heading)
        images.append(
            {
                "id": i + 1,
                "file_name": f"rgb/{name}",
                "width": 640,
                "height": 480,
                "depth_file": f"depth/{name}",
                "mask_file": f"mask/{name}",
                "K": K,
                "camera_pose": pose,
                "T_world_cam": np.eye(4).tolist(),
                "world": "seed:1",
                "look": "winter",
                "split": "val",
            }
        )
        anns.append(
            {
                "id": i + 1,
                "image_id": i + 1,
                "category_id": 1,
                "bbox": [float(x0), float(y0), float(x1 - x0), float(y1 - y0)],
                "area": float(mask.sum() / 2),
                "iscrowd": 0,
                "obb": [cu + 0.5, cv + 0.5, rect[1][0], rect[1][1], heading],
                "heading": heading,
                "center": [cu + 0.5, cv + 0.5],
                "keypoints": [fu, fv, 2, ru, rv, 2],
                "num_keypoints": 2,
                "car_pose": pose,
                "visible_fraction": 1.0,
            }
        )
    coco.write_annotations(root / "annotations.json", images, anns)
    return anns


def test_evaluate_cli_seed_contour(tmp_path):
    import json

    from uavguide.training.evaluate import main

    data = tmp_path / "data"
    write_tiny_dataset(data)
    out = tmp_path / "eval"
    assert main(["--data", str(data), "--out", str(out), "--method", "seed-contour"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    for key in (
        "AP",
        "AP50",
        "AP75",
        "precision",
        "recall",
        "heading_error_deg_mean",
        "heading_error_deg_mean_ci95",
        "heading_error_deg_median",
        "heading_error_deg_p95",
        "center_error_px_mean",
        "center_error_m_mean",
        "ms_per_frame",
        "method",
        "heading_mod_180",
        "per_look",
        "per_world",
    ):
        assert key in m, key
    assert m["method"] == "seed-contour" and m["heading_mod_180"] is True
    assert m["AP50"] == pytest.approx(1.0) and m["recall"] == 1.0 and m["precision"] == 1.0
    assert m["heading_error_deg_mean"] < 2.0  # the axis, modulo 180 deg
    assert m["center_error_px_mean"] < 2.0
    assert m["center_error_m_mean"] < 0.05
    assert set(m["per_look"]) == {"winter"} and set(m["per_world"]) == {"seed:1"}
    results = json.loads((out / "results.json").read_text())
    assert len(results) == 4 and {r["image_id"] for r in results} == {1, 2, 3, 4}
    assert (out / "pr_curve.png").stat().st_size > 1000
    with pytest.raises(ValueError, match="needs --model"):  # a UsageError: the CLI exits 2
        main(["--data", str(data), "--out", str(out), "--method", "learned"])


def small_checkpoint(path, channels: str = "depth"):
    """A small random detector whose heads fire (varied scores)."""
    import torch

    from uavguide.perception.detection.model import Detector, DetectorConfig, save_checkpoint

    torch.manual_seed(0)
    cfg = DetectorConfig(channels=channels, input_size=(160, 128), width_mult=0.25)
    model = Detector(cfg)
    with torch.no_grad():
        for head in (model.head3, model.head4):
            torch.nn.init.normal_(head.pred.weight, std=0.3)
            head.pred.bias.zero_()
    save_checkpoint(path, model.eval(), cfg, ema_state=model.state_dict())
    return path


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # the TorchScript exporter
def test_onnx_and_checkpoint_score_alike_and_predict(tmp_path):
    import json

    from uavguide.training import evaluate, export, predict

    data = tmp_path / "data"
    write_tiny_dataset(data, n=3)
    ckpt = small_checkpoint(tmp_path / "best.pt")
    onnx_path = tmp_path / "detector.onnx"
    assert (
        export.main(["--checkpoint", str(ckpt), "--out", str(onnx_path), "--data", str(data)]) == 0
    )
    metrics = {}
    for model in (ckpt, onnx_path):
        out = tmp_path / f"eval_{model.suffix[1:]}"
        argv = ["--model", str(model), "--data", str(data), "--out", str(out)]
        assert evaluate.main(argv) == 0
        metrics[model.suffix] = json.loads((out / "metrics.json").read_text())
        metrics[model.suffix]["results"] = json.loads((out / "results.json").read_text())
    a, b = metrics[".pt"], metrics[".onnx"]
    assert a["heading_mod_180"] is False and a["method"] == "learned"
    assert len(a["results"]) == len(b["results"]) > 0
    for ra, rb in zip(a["results"], b["results"], strict=True):
        assert ra["image_id"] == rb["image_id"]
        np.testing.assert_allclose(ra["bbox"], rb["bbox"], atol=1e-3)
    for key in ("AP", "AP50", "precision", "recall"):
        assert a[key] == pytest.approx(b[key], abs=1e-6)
    # predict on a dataset folder and on one frame file (depth found beside it)
    pred = tmp_path / "pred"
    assert predict.main(["--model", str(onnx_path), "--source", str(data), "--out", str(pred)]) == 0
    dets = json.loads((pred / "detections.json").read_text())
    assert {d["file_name"] for d in dets} <= {"000000", "000001", "000002"}
    assert (pred / "000001.png").is_file()
    one = tmp_path / "pred_one"
    frame = data / "rgb" / "000002.png"
    assert predict.main(["--model", str(ckpt), "--source", str(frame), "--out", str(one)]) == 0
    assert (one / "000002.png").is_file()
    lonely = tmp_path / "lonely.png"  # no depth beside it: a clear error
    lonely.write_bytes(frame.read_bytes())
    assert predict.main(["--model", str(ckpt), "--source", str(lonely), "--out", str(one)]) == 2


def record_depth_given(monkeypatch) -> list[bool]:
    """Whether each ``detect`` of the frame detectors made from now on gets depth."""
    from uavguide.perception.detection import factory
    from uavguide.training import predict

    make = factory.make_frame_detector
    seen: list[bool] = []

    def recording(*args, **kwargs):
        det = make(*args, **kwargs)
        detect = det.detect

        def detect_and_record(rgb=None, depth=None):
            seen.append(depth is not None)
            return detect(rgb=rgb, depth=depth)

        det.detect = detect_and_record
        return det

    monkeypatch.setattr(factory, "make_frame_detector", recording)
    monkeypatch.setattr(predict, "make_frame_detector", recording)
    return seen


@pytest.mark.parametrize("refine", [True, False])
def test_an_rgb_model_gets_depth_for_its_refinement(tmp_path, monkeypatch, refine):
    # the following loop passes every model its depth frame; evaluation must score the
    # same detector (the refinement reads depth whatever the network's input)
    from uavguide.training import evaluate

    data = tmp_path / "data"
    write_tiny_dataset(data, n=2)
    ckpt = small_checkpoint(tmp_path / "rgb.pt", channels="rgb")
    seen = record_depth_given(monkeypatch)
    evaluate.run_method("learned", data, ckpt, refine=refine)
    assert seen == [refine] * 2


def test_predict_gives_an_rgb_model_depth_where_there_is_one(tmp_path, monkeypatch):
    # as in evaluation: the refinement reads depth, so predict reads it for an rgb network
    # too (dataset folder, frame with depth beside it); a lone frame without depth still runs
    from uavguide.training import predict

    data = tmp_path / "data"
    write_tiny_dataset(data, n=2)
    ckpt = small_checkpoint(tmp_path / "rgb.pt", channels="rgb")
    seen = record_depth_given(monkeypatch)
    out = tmp_path / "pred"
    assert predict.main(["--model", str(ckpt), "--source", str(data), "--out", str(out)]) == 0
    assert seen == [True, True]
    frame = data / "rgb" / "000001.png"
    assert predict.main(["--model", str(ckpt), "--source", str(frame), "--out", str(out)]) == 0
    lonely = tmp_path / "lonely.png"
    lonely.write_bytes(frame.read_bytes())
    assert predict.main(["--model", str(ckpt), "--source", str(lonely), "--out", str(out)]) == 0
    assert seen == [True, True, True, False]
