"""ONNX export parity (ORT vs PyTorch) and OnnxDetector's errors on bad models and inputs."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

from uavguide.perception.camera import intrinsics_for, pixel_to_camera
from uavguide.perception.detection.decode import decode
from uavguide.perception.detection.factory import TorchDetector
from uavguide.perception.detection.model import Detector, DetectorConfig, save_checkpoint
from uavguide.perception.detection.runtime import ModelError, OnnxDetector, read_metadata
from uavguide.perception.preprocess import make_input
from uavguide.training.export import ExportError, export_onnx, main

CONFIG = DetectorConfig(channels="depth", input_size=(160, 128), width_mult=0.25)


def car_frame(seed: int, size=(640, 480)) -> tuple[np.ndarray, np.ndarray]:
    """A flat ground 17-19 m below a nadir camera with a 1.5 m tall rotated box on it."""
    rng = np.random.default_rng(seed)
    w, h = size
    K = intrinsics_for(w, h).K
    ground = rng.uniform(17.0, 19.0)  # [m]
    depth = np.full((h, w), ground, np.float32)
    cu, cv = rng.uniform(150, w - 150), rng.uniform(120, h - 120)
    px_per_m = K[0, 0] / (ground - 1.5)
    rect = ((cu, cv), (4.5 * px_per_m, 1.8 * px_per_m), rng.uniform(-180, 180))
    cv2.fillPoly(depth, [np.round(cv2.boxPoints(rect)).astype(np.int32)], ground - 1.5)
    depth += rng.normal(0.0, 0.01, depth.shape).astype(np.float32)
    assert pixel_to_camera(cu, cv, ground, K)[2] == pytest.approx(ground)
    return None, depth


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A small randomly initialised checkpoint whose heads fire (varied scores)."""
    torch.manual_seed(0)
    model = Detector(CONFIG)
    with torch.no_grad():
        for head in (model.head3, model.head4):
            torch.nn.init.normal_(head.pred.weight, std=0.3)
            head.pred.bias.zero_()
        for m in model.modules():  # non-trivial BatchNorm statistics to fold
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.2, 0.2)
                m.running_var.uniform_(0.5, 2.0)
    model.eval()
    path = tmp_path_factory.mktemp("run") / "best.pt"
    ema = {k: v.clone() for k, v in model.state_dict().items()}
    save_checkpoint(
        path,
        model,
        CONFIG,
        ema_state=ema,
        epoch=3,
        train_config={"lr": 1e-3},
        dataset_config={"n_frames": 8},
    )
    return path


@pytest.fixture(scope="module")
def exported(checkpoint, tmp_path_factory):
    frames = [car_frame(i) for i in range(4)]
    out = tmp_path_factory.mktemp("models") / "detector.onnx"
    report = export_onnx(checkpoint, out, frames=frames)
    return out, report, frames


def test_export_parity_and_metadata(exported):
    out, report, _ = exported
    assert out.is_file()
    assert report["exporter"] == "torchscript"
    assert max(report["max_abs_diff"].values()) <= 1e-4
    assert all(n > 0 for n in report["detections"].values())  # the check was not vacuous
    det = OnnxDetector(out)
    m = det.metadata
    assert m["input_layout"] == "NCHW" and m["channels"] == "depth" and m["in_channels"] == 1
    assert m["input_size"] == [160, 128] and m["strides"] == [8, 16]
    assert m["output_names"] == ["p8", "p16"] and m["class_names"] == ["ugv"]
    assert m["preprocess"]["height_scale_m"] > 0
    assert m["model_config"]["width_mult"] == 0.25
    assert m["train_config"] == {"lr": 1e-3} and m["dataset_config"] == {"n_frames": 8}
    assert 0 < m["score_threshold"] < 1 and 0 < m["nms_iou"] < 1
    assert det.input_size == (160, 128) and det.channels == "depth"
    assert m["window_multiple"] == 16 and det.window_multiple == 16
    assert report["window"]["max_abs_diff"] <= 1e-4 and report["window"]["size"] == [80, 80]


def test_windows_of_the_input_scale_run_and_match_torch(exported, checkpoint):
    """Dynamic H, W: a window of a frame at the input scale gives PyTorch's detections."""
    out, _, frames = exported
    ort_det = OnnxDetector(out, score_threshold=0.2, refine=None)  # the network alone
    pt = TorchDetector(checkpoint, score_threshold=0.2)
    _, depth = frames[0]
    small = cv2.resize(depth, (160, 128), interpolation=cv2.INTER_AREA)  # input scale
    win = small[16:80, 32:128]  # 96 x 64
    a = ort_det.detect_window(depth=win)
    x = make_input(None, win, "depth", (96, 64))[None]
    with torch.inference_mode():
        raw = [o.numpy() for o in pt.model(torch.from_numpy(x))]
    b = decode(raw, (8, 16), score_threshold=0.2, nms_iou=ort_det.nms_iou,
               max_detections=ort_det.max_detections)[0]  # fmt: skip
    assert len(a) == len(b) > 0
    np.testing.assert_allclose(a.boxes, b.boxes, atol=1e-3)
    with pytest.raises(ModelError, match="multiples of 16, got 90x64"):
        ort_det.detect_window(depth=win[:, :90])
    with pytest.raises(ModelError, match="positive multiples of 16"):
        ort_det.run_raw(np.zeros((1, 1, 60, 80), np.float32))


def test_ort_and_torch_give_the_same_frame_detections(exported, checkpoint):
    out, _, frames = exported
    ort_det = OnnxDetector(out, score_threshold=0.2)
    pt_det = TorchDetector(checkpoint, score_threshold=0.2)
    total = 0
    for rgb, depth in frames:
        a, b = ort_det.detect(rgb=rgb, depth=depth), pt_det.detect(rgb=rgb, depth=depth)
        assert len(a) == len(b)
        total += len(a)
        np.testing.assert_allclose(a.boxes, b.boxes, atol=1e-3)
        np.testing.assert_allclose(a.headings, b.headings, atol=1e-4)
        assert a.boxes.max() > 160  # scaled to the 640x480 frame, not the 160x128 input
    assert total > 0
    batch = ort_det.detect_batch(depths=[d for _, d in frames])
    for one, (_, depth) in zip(batch, frames, strict=True):
        np.testing.assert_allclose(one.boxes, ort_det.detect(depth=depth).boxes, atol=1e-4)


def test_failed_parity_leaves_no_file(checkpoint, tmp_path):
    out = tmp_path / "detector.onnx"
    with pytest.raises(ExportError, match="differ"):
        export_onnx(checkpoint, out, frames=[car_frame(0)], atol=-1.0)
    assert list(tmp_path.iterdir()) == []  # neither the model nor a temp file


def test_export_cli_errors(tmp_path, capsys):
    rc = main(["--checkpoint", str(tmp_path / "nope.pt"), "--out", str(tmp_path / "m.onnx")])
    assert rc == 1 and "does not exist" in capsys.readouterr().err
    assert not (tmp_path / "m.onnx").exists()


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # the TorchScript exporter
def test_missing_and_corrupt_model_files(tmp_path, exported):
    with pytest.raises(ModelError, match="does not exist"):
        OnnxDetector(tmp_path / "missing.onnx")
    bad = tmp_path / "corrupt.onnx"
    bad.write_bytes(exported[0].read_bytes()[:5000])  # truncated
    with pytest.raises(ModelError, match="corrupt"):
        OnnxDetector(bad)
    bare = tmp_path / "bare.onnx"  # a valid ONNX graph without our metadata
    torch.onnx.export(
        Detector(CONFIG).eval(),
        (torch.zeros(1, 1, 128, 160),),
        str(bare),
        input_names=["images"],
        output_names=["p8", "p16"],
        dynamo=False,
    )
    with pytest.raises(ModelError, match="metadata lacks"):
        OnnxDetector(bare)


def test_wrong_inputs_give_clear_errors(exported):
    det = OnnxDetector(exported[0])
    _, depth = car_frame(1)
    rgb = np.zeros((480, 640, 3), np.uint8)
    with pytest.raises(ModelError, match="needs a depth image"):
        det.detect(rgb=rgb)
    with pytest.raises(ModelError, match="float metres, got uint16"):
        det.detect(depth=(depth * 1000).astype(np.uint16))
    with pytest.raises(ModelError, match=r"depth must be \(H, W\)"):
        det.detect(depth=depth[..., None].repeat(3, axis=2))
    with pytest.raises(ModelError, match=r"\(B, 1, 128, 160\).*got \(1, 3, 128, 160\)"):
        det.run_raw(np.zeros((1, 3, 128, 160), np.float32))
    with pytest.raises(ModelError, match="float32, got float64"):
        det.run_raw(np.zeros((1, 1, 128, 160), np.float64))
    assert read_metadata(det.session)["format"] == "uavguide-detector-onnx"
    assert json.loads(json.dumps(det.metadata))  # plain data
