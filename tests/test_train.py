"""Training loop: a tiny run learns and writes its files, resume continues exactly,
a non-finite loss stops clearly, and a 2-process DDP run (gloo) completes."""

from __future__ import annotations

import csv
import math
import os
import socket

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp

import uavguide.training.train_detector as td
from uavguide.config import from_dict, load_config, to_dict
from uavguide.perception.detection.model import (
    DetectorConfig,
    build_from_checkpoint,
    load_checkpoint,
)
from uavguide.training.checkpoint import warm_start
from uavguide.training.config import TrainConfig
from uavguide.training.data import cache_planes
from uavguide.training.device import DistInfo
from uavguide.training.train_detector import NonFiniteLossError, main, train

SIZE = (64, 48)  # (W, H) input px: stride-8 grid 8x6, stride-16 grid 4x3


def car_item(rng: np.random.Generator, size=SIZE, image_id: int = 0):
    """A height map (1, H, W) with one box "car" (cabin 1.0, lower nose 0.5 at the front)
    at a random position and full-circle heading, and its target dict."""
    w, h = size
    length, width = rng.uniform(14, 20), rng.uniform(6, 8)  # [px]
    heading = rng.uniform(-math.pi, math.pi)  # image angle, CCW from image right
    cu, cv = rng.uniform(14, w - 14), rng.uniform(14, h - 14)
    fwd = np.array([math.cos(heading), -math.sin(heading)])  # (du, dv) of the nose
    left = np.array([fwd[1], -fwd[0]])
    vv, uu = np.mgrid[0:h, 0:w] + 0.5  # pixel centres
    rel = np.stack([uu - cu, vv - cv], -1)
    a, b = rel @ fwd, rel @ left  # along / across the car [px]
    body = (np.abs(a) <= length / 2) & (np.abs(b) <= width / 2)
    img = np.where(body, np.where(a > length / 6, 0.5, 1.0), 0.0).astype(np.float32)
    ys, xs = np.nonzero(body)
    box = [xs.min(), ys.min(), xs.max() + 1.0, ys.max() + 1.0]  # continuous COCO coords
    target = {
        "boxes": torch.tensor([box], dtype=torch.float32),
        "headings": torch.tensor([heading], dtype=torch.float32),
        "centers": torch.tensor([[cu, cv]], dtype=torch.float32),
        "image_id": image_id,
    }
    return torch.from_numpy(img[None]), target


class SyntheticCars(torch.utils.data.Dataset):
    def __init__(self, n: int, seed: int = 0):
        rng = np.random.default_rng(seed)
        self.items = [car_item(rng, image_id=i + 1) for i in range(n)]

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        return self.items[i]

    def coco(self) -> dict:
        w, h = SIZE
        images = [{"id": t["image_id"], "width": w, "height": h} for _, t in self.items]
        anns = []
        for _, t in self.items:
            x0, y0, x1, y1 = t["boxes"][0].tolist()
            anns.append(
                {
                    "id": t["image_id"],
                    "image_id": t["image_id"],
                    "category_id": 1,
                    "bbox": [x0, y0, x1 - x0, y1 - y0],
                    "area": (x1 - x0) * (y1 - y0),
                    "iscrowd": 0,
                    "heading": float(t["headings"][0]),
                    "center": t["centers"][0].tolist(),
                }
            )
        return {"images": images, "annotations": anns, "categories": [{"id": 1, "name": "ugv"}]}


def tiny_config(**kw) -> TrainConfig:
    model = DetectorConfig(channels="depth", input_size=SIZE, width_mult=0.25, head_channels=16)
    base = dict(
        model=model,
        epochs=2,
        batch_size=8,
        lr=3e-3,
        warmup_epochs=0.5,
        num_workers=0,
        threads=1,
        progress=False,
        device="cpu",
    )
    base.update(kw)
    return TrainConfig(**base)


@pytest.fixture(scope="module")
def data():
    return SyntheticCars(64, seed=0), SyntheticCars(16, seed=1)


def test_tiny_run_learns_and_writes_files(tmp_path, data):
    train_set, val_set = data
    cfg = tiny_config(epochs=8, lr=1e-2)
    summary = train(cfg, train_set, tmp_path, val_set=val_set, val_gt=val_set.coco())
    for name in ("last.pt", "best.pt", "results.csv", "config.yaml"):
        assert (tmp_path / name).is_file(), name
    rows = list(csv.DictReader((tmp_path / "results.csv").open()))
    assert [int(r["epoch"]) for r in rows] == list(range(1, 9))
    assert {"train_total", "train_box", "train_heading", "val_AP", "val_AP50", "lr"} <= set(rows[0])
    first, last = float(rows[0]["train_total"]), float(rows[-1]["train_total"])
    assert last < 0.6 * first, (first, last)
    assert summary["metrics"]["AP50"] > 0.5, summary["metrics"]  # it finds the cars
    ckpt = load_checkpoint(tmp_path / "last.pt")
    assert ckpt["epoch"] == 8 and ckpt["train_config"]["batch_size"] == 8
    assert {"optimizer", "scheduler", "ema", "data_config"} <= set(ckpt)
    model, mcfg = build_from_checkpoint(tmp_path / "best.pt")
    assert mcfg == cfg.model and not model.training
    # config.yaml is a valid --config for the same run
    assert load_config(TrainConfig, tmp_path / "config.yaml") == cfg


def _weights(path):
    ckpt = load_checkpoint(path)
    return ckpt["model"], ckpt["ema"]


def test_resume_continues_exactly(tmp_path, data, monkeypatch):
    train_set, _ = data
    cfg = tiny_config(epochs=2, max_iters_per_epoch=3)
    full, cut = tmp_path / "full", tmp_path / "cut"
    train(cfg, train_set, full)

    # the same schedule interrupted after epoch 1, then resumed
    orig, calls = td.train_one_epoch, []

    def one_epoch_then_interrupt(*a, **kw):
        if calls:
            raise KeyboardInterrupt
        calls.append(1)
        return orig(*a, **kw)

    monkeypatch.setattr(td, "train_one_epoch", one_epoch_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        train(cfg, train_set, cut)
    monkeypatch.setattr(td, "train_one_epoch", orig)
    assert load_checkpoint(cut / "last.pt")["epoch"] == 1
    with pytest.raises(FileExistsError, match="--resume"):
        train(cfg, train_set, cut)
    train(cfg, train_set, cut, resume=True)

    assert load_checkpoint(cut / "last.pt")["epoch"] == 2
    rows = list(csv.DictReader((cut / "results.csv").open()))
    assert [int(r["epoch"]) for r in rows] == [1, 2]
    for a, b in zip(_weights(full / "last.pt"), _weights(cut / "last.pt"), strict=True):
        for k in a:
            torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6, msg=k)


def test_non_finite_loss_stops_with_clear_error(tmp_path, data):
    train_set, _ = data
    cfg = tiny_config(lr=1e30, grad_clip=0.0, warmup_epochs=0.0, max_iters_per_epoch=4)
    with pytest.raises(NonFiniteLossError, match=r"non-finite loss at epoch 1, iteration \d"):
        train(cfg, train_set, tmp_path)


def test_mixed_precision_run_trains_and_saves_float32_weights(tmp_path, data):
    # bf16 autocast on the CPU runs the loop's mixed-precision path (no GPU needed)
    train_set, _ = data
    cfg = tiny_config(epochs=1, max_iters_per_epoch=3, amp="bf16")
    summary = train(cfg, train_set, tmp_path)
    assert all(math.isfinite(v) for v in summary["losses"].values())
    model, ema = _weights(tmp_path / "last.pt")
    assert all(v.dtype != torch.bfloat16 for v in (*model.values(), *ema.values()))


def test_main_reports_bad_config(tmp_path, capsys):
    rc = main(["--data", str(tmp_path), "--out", str(tmp_path / "run"), "--set", "lr_typo=1"])
    assert rc == 2  # a usage error
    assert "lr_typo" in capsys.readouterr().err


def test_default_recipe_matches_yaml():
    from uavguide import REPO_ROOT

    cfg = load_config(TrainConfig, REPO_ROOT / "configs" / "detector.yaml")
    assert cfg == TrainConfig()
    assert from_dict(TrainConfig, to_dict(cfg)) == cfg


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank: int, world: int, port: int, out: str) -> None:
    os.environ.update(
        RANK=str(rank),
        WORLD_SIZE=str(world),
        LOCAL_RANK=str(rank),
        MASTER_ADDR="127.0.0.1",
        MASTER_PORT=str(port),
    )
    import torch.distributed as dist

    val = SyntheticCars(4, seed=1)
    try:
        train(
            tiny_config(epochs=1, max_iters_per_epoch=2),
            SyntheticCars(16, seed=0),
            out,
            val_set=val,
            val_gt=val.coco(),
        )
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()


def test_ddp_two_processes_gloo(tmp_path):
    # fork: workers start in milliseconds (spawn re-imports torch, ~10 s on 2 cores)
    mp.start_processes(
        _ddp_worker, args=(2, _free_port(), str(tmp_path)), nprocs=2, start_method="fork"
    )
    ckpt = load_checkpoint(tmp_path / "last.pt")
    assert ckpt["epoch"] == 1
    assert (tmp_path / "results.csv").is_file() and (tmp_path / "best.pt").is_file()


class PlaneFrames(torch.utils.data.Dataset):
    """Like DetectionDataset: ``__getitem__`` builds the item from ``load_planes``, which
    a plane cache can serve (``use_plane_cache``)."""

    def __init__(self, n: int):
        self.items = SyntheticCars(n, seed=3).items
        self.reads = 0
        self.cache = None

    def __len__(self):
        return len(self.items)

    def use_plane_cache(self, store):
        self.cache = store

    def load_planes(self, i):
        if self.cache is not None:
            from uavguide.datasets.loader import unpack_planes

            return unpack_planes(self.cache[i])
        self.reads += 1
        image, t = self.items[i]
        labels = {"boxes": t["boxes"].numpy().astype(np.float64)}
        return None, image[0].numpy(), labels, (1.0, 1.0)

    def __getitem__(self, i):
        _, height, labels, _ = self.load_planes(i)
        return torch.from_numpy(height)[None], labels


def test_frame_cache_serves_planes_from_memory():
    ds = PlaneFrames(6)
    before = [ds[i] for i in range(6)]
    assert cache_planes(ds, num_workers=0)
    reads = ds.reads
    after = [ds[i] for i in range(6)]
    assert ds.reads == reads  # no new decode: served from the cache
    for (a, la), (b, lb) in zip(before, after, strict=True):
        torch.testing.assert_close(a, b, atol=1e-3, rtol=1e-3)  # float16 storage
        np.testing.assert_array_equal(la["boxes"], lb["boxes"])
    assert not cache_planes(SyntheticCars(2), num_workers=0)  # no plane cache: no-op


def test_warm_start_grows_a_depth_model_into_rgbd_with_the_same_outputs(tmp_path):
    from dataclasses import replace

    from uavguide.perception.detection.model import CheckpointError, Detector, save_checkpoint

    torch.manual_seed(0)
    depth_cfg = DetectorConfig(channels="depth", input_size=SIZE, width_mult=0.25, head_channels=16)
    source = Detector(depth_cfg).eval()
    save_checkpoint(tmp_path / "depth.pt", source, depth_cfg)
    rgbd_cfg = replace(depth_cfg, channels="rgbd")  # R, G, B, height
    grown = Detector(rgbd_cfg)
    assert warm_start(grown, rgbd_cfg, tmp_path / "depth.pt") == len(grown.state_dict())
    height = torch.randn(2, 1, SIZE[1], SIZE[0])
    with torch.no_grad():
        want = source(height)
        got = grown.eval()(torch.cat([torch.rand(2, 3, SIZE[1], SIZE[0]), height], 1))
    for a, b in zip(want, got, strict=True):
        assert torch.allclose(a, b, atol=1e-6)
    # a different layout is refused clearly, and a run records where it started
    wide = replace(depth_cfg, width_mult=0.5)
    with pytest.raises(CheckpointError, match="does not fit"):
        warm_start(Detector(wide), wide, tmp_path / "depth.pt")
    # partial: another head takes the backbone's weights and keeps its own fresh head
    reduced = replace(depth_cfg, head_reduce=8)
    torch.manual_seed(1)
    other = Detector(reduced)
    fresh = {k: v.clone() for k, v in other.state_dict().items()}
    n = warm_start(other, reduced, tmp_path / "depth.pt", partial=True)
    got, src = other.state_dict(), source.state_dict()
    new = [k for k in got if k.startswith(("head3.reduce.", "head3.conv.", "head4.reduce."))]
    new += [k for k in got if k.startswith("head4.conv.")]  # 3x3 and its BatchNorm
    assert n == len(got) - len(new)
    assert all(torch.equal(got[k], fresh[k]) for k in new)
    assert all(torch.equal(got[k], src[k]) for k in got if k not in new)  # incl. head*.pred
    cfg = tiny_config(model=rgbd_cfg, epochs=1, init=str(tmp_path / "depth.pt"))
    assert (
        td.new_model(cfg, False, DistInfo()).state_dict()["stem.0.0.weight"][:, :3].abs().sum() == 0
    )
