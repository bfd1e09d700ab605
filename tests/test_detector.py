"""Detector network: output shapes, size limits, config checks, checkpoints, predict."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from uavguide.perception.detection.decode import NUM_OUTPUTS, Detections
from uavguide.perception.detection.model import (
    CheckpointError,
    Detector,
    DetectorConfig,
    build_from_checkpoint,
    load_checkpoint,
    model_info,
    predict,
    save_checkpoint,
)

SMALL = DetectorConfig(channels="depth", input_size=(96, 64), width_mult=0.25, head_channels=16)


@pytest.mark.parametrize("channels,c_in", [("depth", 1), ("rgb", 3), ("rgbd", 4)])
def test_output_shapes(channels, c_in):
    cfg = dataclasses.replace(SMALL, channels=channels)
    assert cfg.in_channels == c_in
    model = Detector(cfg)
    p3, p4 = model(torch.zeros(2, c_in, 64, 96))
    assert p3.shape == (2, NUM_OUTPUTS, 8, 12)
    assert p4.shape == (2, NUM_OUTPUTS, 4, 6)


def test_default_model_within_limits():
    cfg = DetectorConfig()
    assert cfg.input_size == (320, 240) and cfg.strides == (8, 16)
    model = Detector(cfg)
    info = model_info(model, cfg)
    assert info["params"] < 1_500_000
    assert 0.05 < info["gflops"] < 1.0
    model.eval()
    with torch.no_grad():
        outs = model(torch.zeros(1, cfg.in_channels, 240, 320))
    assert [tuple(o.shape) for o in outs] == [(1, 9, 30, 40), (1, 9, 15, 20)]
    # objectness starts at the prior, so early losses are sane
    p = torch.sigmoid(outs[0][:, 0]).mean().item()
    assert 0.001 < p < 0.05


def test_head_reduce_adds_a_1x1_and_keeps_older_models_loading():
    reduced = dataclasses.replace(SMALL, head_reduce=8)
    model, plain = Detector(reduced), Detector(SMALL)
    p3, p4 = model(torch.zeros(1, 1, 64, 96))
    assert p3.shape == (1, NUM_OUTPUTS, 8, 12) and p4.shape == (1, NUM_OUTPUTS, 4, 6)
    assert model.head3.conv[0].in_channels == 8 and model.head4.conv[0].in_channels == 8
    reduce_keys = {k for k in model.state_dict() if ".reduce." in k and k.startswith("head")}
    assert reduce_keys and set(model.state_dict()) - reduce_keys == set(plain.state_dict())
    # a config saved before the key existed means no reduction: the same network as before
    old = {k: v for k, v in SMALL.to_dict().items() if k != "head_reduce"}
    assert DetectorConfig.from_dict(old).head_reduce == 0
    # head_reduce 0: the 3x3 reads the neck, as in every model before the key
    assert not any(".reduce." in k for k in plain.state_dict() if k.startswith("head"))
    with pytest.raises(ValueError, match="head_reduce"):
        DetectorConfig(head_reduce=-1)
    with pytest.raises(ValueError, match="head_channels"):
        DetectorConfig(head_channels=0)


def test_config_validation():
    with pytest.raises(ValueError, match="channels"):
        DetectorConfig(channels="thermal")
    with pytest.raises(ValueError, match="strides"):
        DetectorConfig(strides=(8, 16, 32))
    with pytest.raises(ValueError, match="multiples of 16"):
        DetectorConfig(input_size=(100, 64))
    assert DetectorConfig.from_dict(SMALL.to_dict()) == SMALL
    with pytest.raises(ValueError, match="unknown"):
        DetectorConfig.from_dict({**SMALL.to_dict(), "widht_mult": 1.0})


def test_checkpoint_roundtrip_uses_ema(tmp_path):
    torch.manual_seed(0)
    model, ema = Detector(SMALL), Detector(SMALL)
    path = tmp_path / "run" / "best.pt"
    save_checkpoint(path, model, SMALL, ema_state=ema.state_dict(), epoch=5, train_config={"a": 1})
    assert not list(path.parent.glob(".*tmp"))  # atomic: no temp file left
    ckpt = load_checkpoint(path)
    assert ckpt["epoch"] == 5 and ckpt["model_config"] == SMALL.to_dict()
    x = torch.randn(1, 1, 64, 96)
    ema.eval()
    model.eval()
    for use_ema, ref in ((True, ema), (False, model)):
        rebuilt, cfg = build_from_checkpoint(path, use_ema=use_ema)
        assert cfg == SMALL and not rebuilt.training
        with torch.no_grad():
            torch.testing.assert_close(rebuilt(x)[0], ref(x)[0])


def test_checkpoint_accepts_ddp_prefixes(tmp_path):
    model = Detector(SMALL)
    wrapped = torch.nn.Sequential()
    wrapped.add_module("module", model)  # state keys "module.*", as DDP writes them
    save_checkpoint(tmp_path / "c.pt", wrapped, SMALL)
    rebuilt, _ = build_from_checkpoint(tmp_path / "c.pt")
    assert set(rebuilt.state_dict()) == set(model.state_dict())


def test_checkpoint_errors(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="corrupt"):
        build_from_checkpoint(bad)
    other = tmp_path / "other.pt"
    torch.save({"state_dict": {}}, other)
    with pytest.raises(CheckpointError, match="not a uavguide detector"):
        load_checkpoint(other)
    good = tmp_path / "good.pt"
    save_checkpoint(good, Detector(SMALL), SMALL)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[:2000])
    with pytest.raises(CheckpointError, match="corrupt"):
        load_checkpoint(truncated)


def test_predict_returns_detections_and_keeps_mode():
    model = Detector(SMALL)
    model.train()
    dets = predict(model, torch.randn(3, 1, 64, 96), score_threshold=0.0, max_detections=4)
    assert model.training  # restored
    assert len(dets) == 3 and all(isinstance(d, Detections) for d in dets)
    assert all(len(d) <= 4 for d in dets)
    assert all(d.boxes.shape[1] == 4 and d.centers.shape[1] == 2 for d in dets)


def test_default_decode_params_are_decodes_unless_the_checkpoint_names_them():
    from uavguide.perception.detection.decode import MAX_DETECTIONS, NMS_IOU, SCORE_THRESHOLD
    from uavguide.perception.detection.factory import default_decode_params

    base = {
        "score_threshold": SCORE_THRESHOLD,
        "nms_iou": NMS_IOU,
        "max_detections": MAX_DETECTIONS,
    }
    assert default_decode_params() == default_decode_params({}) == base
    ckpt = {"train_config": {"score_threshold": 0.4, "eval": {"nms_iou": 0.6, "other": 1}}}
    assert default_decode_params(ckpt) == {**base, "score_threshold": 0.4, "nms_iou": 0.6}
