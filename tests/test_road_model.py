"""Learned road segmenter: network shapes, a tiny training run with export parity, the ONNX
runtime's RoadSegmentation and errors, and evaluate-road on a tiny rendered set."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from uavguide.datasets import generate
from uavguide.datasets.coco import load_dataset
from uavguide.perception.detection.runtime import ModelError
from uavguide.perception.road.learned import (
    DEFAULT_MODEL,
    RoadModelSegmenter,
    RoadNetConfig,
    build_model,
    model_info,
    resolve_model_path,
)
from uavguide.perception.road.segmentation import REASON_NO_EDGES, RoadSegmentation
from uavguide.training import evaluate_road, train_road

FRAMES = 6
SETTINGS = [
    "width=320",
    "height=240",
    "worlds_train=1",  # one short world keeps the test fast
    "world_overrides=[length_min_m=120, length_max_m=150]",
    "negative_share=0.0",
    "border_cut_share=0.0",
    "look=summer",
]


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("road") / "data"
    args = ["--out", str(out), "--frames", str(FRAMES), "--seed", "3", "--split", "train"]
    args += ["--workers", "1", "--quiet"]
    for s in SETTINGS:
        args += ["--set", s]
    assert generate.main(args) == 0
    return out


def tiny_config(**kw) -> train_road.RoadTrainConfig:
    base = dict(
        epochs=3,
        batch_size=4,
        lr=1e-2,
        warmup_epochs=0.0,
        model=RoadNetConfig(input_size=(96, 64)),
        max_iters_per_epoch=8,
        threads=1,
        progress=False,
    )
    base.update(kw)
    return train_road.RoadTrainConfig(**base)


def test_depth_noise_raises_a_share_of_the_frames_to_its_scale(data):
    from uavguide.perception.road.mask import frame_noise_coeff

    cfg = tiny_config(noise_scale_max=4.0, noise_clean_share=0.3)
    noise = train_road.DepthNoise.for_dataset(data, cfg)
    assert noise is not None and train_road.DepthNoise.for_dataset(data, tiny_config()) is None
    scales = np.array([noise.scale(i) for i in range(2000)])
    assert abs(np.mean(scales == 1.0) - 0.3) < 0.05 and scales.max() <= 4.0
    assert abs(np.median(np.log(scales[scales > 1.0])) - np.log(2.0)) < 0.1  # log-uniform
    ds = load_dataset(data)
    img = ds.images[0]
    depth = ds.depth(img)
    s = next(i for i in range(100) if noise.scale(i) > 2.5)
    noisy = noise.apply(depth, s)
    ratio = frame_noise_coeff(noisy, noisy > 0) / frame_noise_coeff(depth, depth > 0)
    assert abs(ratio / noise.scale(s) - 1.0) < 0.15, (ratio, noise.scale(s))
    assert np.array_equal(noisy == 0, depth == 0)  # no return stays no return
    assert np.array_equal(noise.apply(depth, s), noisy)  # seeded by the frame's id
    with pytest.raises(ValueError, match="noise_scale_max"):
        tiny_config(noise_scale_max=0.5)


@pytest.fixture(scope="module")
def run(data, tmp_path_factory) -> dict:
    """A tiny training run on the rendered set, exported with parity."""
    cfg = tiny_config()
    frames = train_road.load_frames(data, cfg.model, cfg.car_is_road)
    torch.manual_seed(cfg.seed)  # the same initial weights as train() draws
    train_road.seed_everything(cfg.seed)
    loss0 = train_road.evaluate(build_model(cfg.model), frames, cfg)["loss"]
    out = tmp_path_factory.mktemp("run")
    best = train_road.train(cfg, frames, out, val_frames=frames, data_config={"train": str(data)})
    onnx_path = out / "road.onnx"
    report = train_road.export_onnx(out / "best.pt", onnx_path, data=data, n_frames=3)
    return {"out": out, "loss0": loss0, "best": best, "onnx": onnx_path, "report": report}


# ----------------------------------------------------------------------------- network
def test_forward_shapes_and_size():
    torch.manual_seed(0)
    for stride in (4, 2):
        cfg = RoadNetConfig(input_size=(96, 64), out_stride=stride)
        out = build_model(cfg).eval()(torch.zeros(2, cfg.in_channels, 64, 96))
        assert out.shape == (2, 1, 64 // stride, 96 // stride)
    info = model_info(build_model(RoadNetConfig()), RoadNetConfig())
    assert 50_000 <= info["params"] <= 150_000
    assert info["gmacs"] < 0.15  # at 320x240: a few ms in ONNX Runtime on one thread


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="multiples of 16"):
        RoadNetConfig(input_size=(100, 64))
    with pytest.raises(ValueError, match="inputs"):
        RoadNetConfig(inputs=("height", "normals"))
    with pytest.raises(ValueError, match="out_stride"):
        RoadNetConfig(out_stride=8)
    with pytest.raises(ValueError, match="unknown RoadNetConfig key"):
        RoadNetConfig.from_dict({"widht": 3})
    assert RoadNetConfig.from_dict(RoadNetConfig().to_dict()) == RoadNetConfig()


def test_default_recipe_matches_yaml():
    from uavguide.config import load_config

    root = Path(__file__).resolve().parents[1]
    cfg = load_config(train_road.RoadTrainConfig, root / "configs" / "road.yaml")
    assert cfg.model == RoadNetConfig()
    assert cfg.car_is_road


def test_the_noisy_models_recipe_is_the_one_it_was_trained_with():
    from uavguide.config import load_config

    root = Path(__file__).resolve().parents[1]
    cfg = load_config(train_road.RoadTrainConfig, root / "configs" / "road_noisy.yaml")
    assert (cfg.noise_scale_max, cfg.noise_clean_share) == (8.0, 0.25)
    assert cfg.model == RoadNetConfig()
    path = resolve_model_path("models/road_segmenter_noisy.onnx")
    if not path.is_file():
        pytest.skip("models/road_segmenter_noisy.onnx is not shipped in this checkout")
    trained = RoadModelSegmenter(path).metadata["train_config"]
    assert trained["noise_scale_max"] == 8.0 and trained["noise_clean_share"] == 0.25


# ----------------------------------------------------------------------------- training
def test_tiny_run_lowers_loss_and_exports_with_parity(run):
    out = run["out"]
    assert run["best"]["metrics"]["loss"] < run["loss0"]
    rows = (out / "results.csv").read_text().splitlines()
    assert rows[0].startswith("epoch,lr,time_s,train_loss") and len(rows) == 4
    ckpt = torch.load(out / "best.pt", map_location="cpu", weights_only=True)
    assert ckpt["format"] == train_road.CHECKPOINT_FORMAT and ckpt["train_config"]["epochs"] == 3
    rep = run["report"]
    assert rep["max_abs_diff"] <= 1e-4 and rep["frames"] == 3
    meta = RoadModelSegmenter(run["onnx"]).metadata
    assert meta["input_layout"] == "NCHW" and meta["input_size"] == [96, 64]
    assert meta["preprocess"]["height_scale_m"] > 0 and meta["output_stride"] == 2
    assert meta["inputs"] == ["height", "tilt"] and meta["train_config"]["lr"] == 1e-2
    assert meta["labels"]["car_is_road"] is True


def test_export_failure_leaves_no_file(run, tmp_path):
    target = tmp_path / "m.onnx"
    with pytest.raises(train_road.ExportError):
        train_road.export_onnx(run["out"] / "best.pt", target, atol=-1.0)  # nothing passes
    assert not target.exists() and not list(tmp_path.glob(".m.onnx.*"))


def test_corrupt_checkpoint_is_a_clear_error(tmp_path):
    bad = tmp_path / "best.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(train_road.CheckpointError, match="corrupt"):
        train_road.load_checkpoint(bad)
    assert train_road.main(["--data", "x", "--out", str(tmp_path), "--set", "epocs=2"]) == 1


# ----------------------------------------------------------------------------- runtime
def test_segment_returns_road_segmentation(run, data):
    ds = load_dataset(data)
    img = ds.images[0]
    seg = RoadModelSegmenter(run["onnx"])
    depth, K, T = ds.depth(img), np.array(img["K"]), np.array(img["T_world_cam"])
    r = seg.segment(depth, K, T)
    assert isinstance(r, RoadSegmentation)
    assert r.mask.shape == depth.shape and r.mask.dtype == bool
    assert r.height_above_plane.shape == depth.shape
    if r.ok:
        left, right = r.edges_world
        assert left.shape == right.shape and left.shape[1] == 3
        assert r.center_world.shape == left.shape
    no_pose = seg.segment(depth, K)
    assert no_pose.edges_world is None and np.array_equal(no_pose.mask, r.mask)


@pytest.fixture(scope="module")
def shipped() -> RoadModelSegmenter:
    path = resolve_model_path(DEFAULT_MODEL)
    if not path.is_file():
        pytest.skip(f"{DEFAULT_MODEL} is not shipped in this checkout")
    return RoadModelSegmenter(path)


def test_shipped_model_finds_the_road(data, shipped):
    ds = load_dataset(data)
    seg = shipped
    ious = []
    for img in ds.images:
        r = seg.segment(ds.depth(img), np.array(img["K"]), np.array(img["T_world_cam"]),
                        rgb=ds.rgb(img))  # fmt: skip
        ious.append(evaluate_road.iou_f1(r.mask, evaluate_road.road_truth(ds.mask(img)))[0])
        if r.ok:
            w = r.widths
            assert 4.0 < np.median(w) < 10.0  # the road is 7 m wide
    assert np.mean(ious) > 0.8, ious


def test_noise_switch_gives_noisier_frames_to_the_noisy_model(run, data, shipped):
    from uavguide.perception.road.noise_switch import NoiseSwitch

    ds = load_dataset(data)
    img = ds.images[0]
    depth, K, T = ds.depth(img), np.array(img["K"]), np.array(img["T_world_cam"])
    tiny = RoadModelSegmenter(run["onnx"])
    switch = NoiseSwitch(shipped, tiny)
    # at the spec's noise: the quiet model, the same segmentation to the pixel
    assert np.array_equal(switch.segment(depth, K, T).mask, shipped.segment(depth, K, T).mask)
    more = train_road.DepthNoise.for_dataset(
        data, tiny_config(noise_scale_max=4.0, noise_clean_share=0.0)
    )
    noisy = more.apply(depth, next(i for i in range(50) if more.scale(i) > 2))
    assert switch.is_noisy(noisy) and not switch.is_noisy(depth)
    assert np.array_equal(switch.segment(noisy, K, T).mask, tiny.segment(noisy, K, T).mask)
    assert (switch.noisy_frames, switch.frames) == (1, 2)


def test_shipped_colour_model_finds_the_road_and_needs_colour(data):
    path = resolve_model_path("models/road_segmenter_rgbd.onnx")
    if not path.is_file():
        pytest.skip("models/road_segmenter_rgbd.onnx is not shipped in this checkout")
    seg = RoadModelSegmenter(path)
    assert seg.needs_rgb and seg.inputs == ("height", "tilt", "rgb")
    ds = load_dataset(data)
    ious = []
    for img in ds.images:
        depth, K = ds.depth(img), np.array(img["K"])
        r = seg.segment(depth, K, np.array(img["T_world_cam"]), rgb=ds.rgb(img))
        ious.append(evaluate_road.iou_f1(r.mask, evaluate_road.road_truth(ds.mask(img)))[0])
    assert np.mean(ious) > 0.9, ious
    with pytest.raises(ModelError, match="needs an RGB image"):
        seg.segment(depth, K)


def test_segment_without_sections_keeps_mask_and_plane(data, shipped):
    # what a flight's guidance reads (mask, plane, heights, ok) is the same without the
    # cross sections; only the sections (and the along-road surface) are left out
    ds = load_dataset(data)
    seg = shipped
    n_ok = 0
    for img in ds.images:
        depth, K, T = ds.depth(img), np.array(img["K"]), np.array(img["T_world_cam"])
        rgb = ds.rgb(img)
        full = seg.segment(depth, K, T, rgb=rgb)
        lean = seg.segment(depth, K, T, sections=False, rgb=rgb)
        assert np.array_equal(full.mask, lean.mask) and full.plane == lean.plane
        np.testing.assert_array_equal(full.height_above_plane, lean.height_above_plane)
        assert lean.center_px.shape == (0, 2) and lean.edges_world is None
        assert lean.surface is not None and np.array_equal(lean.surface.plane, lean.plane)
        assert lean.ok == (full.ok or full.reason == REASON_NO_EDGES)
        n_ok += full.ok
        assert full.ok == (len(full.center_px) > 0)
    assert n_ok > 0


def test_missing_and_corrupt_model_errors(tmp_path, run):
    with pytest.raises(ModelError, match="does not exist"):
        RoadModelSegmenter(tmp_path / "nope.onnx")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"\x00garbage" * 10)
    with pytest.raises(ModelError, match="corrupt or not ONNX"):
        RoadModelSegmenter(junk)
    bare = onnx.load(str(run["onnx"]))
    del bare.metadata_props[:]
    onnx.save(bare, str(tmp_path / "bare.onnx"))
    with pytest.raises(ModelError, match="not a uavguide road segmenter"):
        RoadModelSegmenter(tmp_path / "bare.onnx")
    other = onnx.load(str(run["onnx"]))
    for p in other.metadata_props:
        if p.key == "preprocess":
            pre = json.loads(p.value)
            pre["height_scale_m"] = 9.0
            p.value = json.dumps(pre)
    onnx.save(other, str(tmp_path / "other.onnx"))
    with pytest.raises(ModelError, match="height_scale_m"):
        RoadModelSegmenter(tmp_path / "other.onnx")


def test_wrong_input_errors(run):
    seg = RoadModelSegmenter(run["onnx"])
    K = np.eye(3)
    with pytest.raises(ModelError, match=r"\(H, W\)"):
        seg.segment(np.zeros((240, 320, 3), np.float32), K)
    with pytest.raises(ModelError, match="float metres"):
        seg.segment(np.zeros((240, 320), np.uint16), K)
    with pytest.raises(ModelError, match="input must be"):
        seg.run_raw(np.zeros((1, 2, 100, 100), np.float32))  # not the input size
    with pytest.raises(ModelError, match="K must be"):
        seg.segment(np.ones((240, 320), np.float32), np.zeros((3, 3)))
    empty = seg.segment(np.zeros((240, 320), np.float32), K)  # no return at all
    assert not empty.ok and not empty.mask.any()


def test_colour_model_trains_exports_and_needs_the_colour_frame(data, tmp_path):
    # a model with the colour planes: 5 channels, export parity on the set's RGB-D frames,
    # and a frame without colour is a clear error naming what the model needs
    cfg = tiny_config(model=RoadNetConfig(inputs=("height", "tilt", "rgb"), input_size=(96, 64)),
                      epochs=1, max_iters_per_epoch=2)  # fmt: skip
    assert cfg.model.in_channels == 5
    frames = train_road.load_frames(data, cfg.model, cfg.car_is_road)
    assert frames.x.shape[1] == 5 and 0.0 <= frames.x[:, 2:].min() <= frames.x[:, 2:].max() <= 1.0
    train_road.train(cfg, frames, tmp_path, val_frames=frames, data_config={"train": str(data)})
    report = train_road.export_onnx(tmp_path / "best.pt", tmp_path / "rgb.onnx", data=data,
                                    n_frames=2)  # fmt: skip
    assert report["frames"] == 2
    seg = RoadModelSegmenter(tmp_path / "rgb.onnx")
    assert seg.needs_rgb and seg.channels == "rgbd" and seg.in_channels == 5
    ds = load_dataset(data)
    img = ds.images[0]
    depth, K = ds.depth(img), np.array(img["K"])
    with pytest.raises(ModelError, match="needs an RGB image"):
        seg.segment(depth, K)
    assert seg.segment(depth, K, rgb=ds.rgb(img)).mask.shape == depth.shape


# ----------------------------------------------------------------------------- evaluation
def test_metrics_on_known_masks():
    truth = np.zeros((40, 60), bool)
    truth[:, 20:40] = True
    iou, f1, _, _ = evaluate_road.iou_f1(truth, truth)
    assert iou == f1 == 1.0 and evaluate_road.boundary_error(truth, truth) == 0.0
    shifted = np.roll(truth, 2, axis=1)  # both edges 2 px off
    assert evaluate_road.boundary_error(shifted, truth) == pytest.approx(2.0)
    assert evaluate_road.iou_f1(shifted, truth)[0] == pytest.approx(18 / 22)
    assert np.isnan(evaluate_road.boundary_error(np.zeros_like(truth), truth))
    mask = np.array([[0, 1, 2, 3]], np.uint8)
    assert evaluate_road.road_truth(mask).tolist() == [[False, True, True, False]]
    assert evaluate_road.road_truth(mask, car_is_road=False).tolist() == [[0, 1, 0, 0]]


def test_evaluate_road_cli_scores_both(run, data, tmp_path, capsys):
    out = tmp_path / "eval"
    args = ["--data", str(data), "--out", str(out), "--limit", "3", "--model", str(run["onnx"])]
    assert evaluate_road.main(args) == 0
    rep = json.loads((out / "metrics.json").read_text())
    assert set(rep["metrics"]) == {"plane", "learned"} and rep["frames"] == 3
    for m in rep["metrics"].values():
        a = m["all"]
        assert a["frames"] == 3 and 0.0 <= a["iou_mean"] <= 1.0 and a["ms_mean"] > 0
    assert "learned" in capsys.readouterr().out
    assert evaluate_road.main(["--data", str(tmp_path / "none")]) == 1
