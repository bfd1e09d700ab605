"""Train the learned road segmenter: ``uavguide train-road --data DIR --val DIR --out RUN``.

Data: every frame's depth and K go through ``road_model.road_input`` (height above the
fitted ground and surface tilt at the network's input size, what the ONNX runtime feeds
too) once and are kept in memory (float16, 80 KB a frame at 160x128); the target is
``evaluate_road.road_truth`` (road and car pixels, ``car_is_road``) at the frame's own
resolution (76 KB at 320x240). With ``noise_scale_max`` > 1 a share of the training and
validation frames first gets more of the dataset's stereo noise (``DepthNoise``), so the
model meets noisier cameras than the renderer's. Batches of whole frames, flipped at
random (a mirrored height map is a valid scene: the camera looks straight down).

Loss: BCE + soft Dice (over the batch) of the logits upsampled bilinearly to the
target's resolution (what the runtime does with ``cv2.INTER_LINEAR``). AdamW (decay on
conv weights only), linear warm-up then cosine per iteration (``training.optim``),
gradient clipping, a stop on a non-finite loss.

Run folder: ``config.yaml``, ``last.pt`` after every epoch, ``best.pt`` (best validation
IoU; without ``--val`` the latest), ``results.csv``; all atomic, checkpoints loadable with
``torch.load(weights_only=True)``. ``--export models/road_segmenter.onnx`` then exports
best.pt through ``training/export.py``'s exporter, writes the metadata (input layout,
preprocessing, output stride, threshold, labels, training config, data seeds) and checks
ONNX Runtime against PyTorch on real frames (max abs logit difference <= 1e-4, masks
identical); only a verified file replaces the target.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from uavguide.config import (
    ConfigError,
    atomic_write_csv,
    load_config,
    save_yaml,
    to_dict,
)
from uavguide.perception.camera import intrinsics_for
from uavguide.perception.detection import runtime as ort_meta
from uavguide.perception.detection.model import (
    CheckpointError,
    clean_state_dict,
    read_checkpoint_file,
    write_checkpoint_file,
)
from uavguide.perception.preprocess import PREPROCESS_META
from uavguide.perception.road import learned as rm

from .data import load_data_config, seed_everything
from .device import available_cores
from .evaluate_road import iou_f1, road_truth
from .export import ATOL, OPSET, ExportError, export_verified, rendered_frames
from .optim import make_optimizer, make_scheduler
from .train_detector import NonFiniteLossError

CHECKPOINT_FORMAT = "uavguide-road-segmenter"
CHECKPOINT_VERSION = 1
CSV_COLUMNS = [
    "epoch", "lr", "time_s", "train_loss", "train_bce", "train_dice",
    "val_loss", "val_iou", "val_iou_pooled", "val_f1",
]  # fmt: skip


@dataclass(frozen=True)
class RoadTrainConfig:
    model: rm.RoadNetConfig = field(default_factory=rm.RoadNetConfig)
    epochs: int = 5
    batch_size: int = 16
    lr: float = 3e-3  # AdamW peak learning rate
    weight_decay: float = 1e-4  # conv weights only
    warmup_epochs: float = 0.3
    warmup_start_factor: float = 0.05
    min_lr_ratio: float = 0.02  # cosine decays to lr * min_lr_ratio
    grad_clip: float = 5.0  # max gradient norm; 0 = off
    bce_weight: float = 1.0
    dice_weight: float = 1.0
    augment: bool = True  # random horizontal / vertical flips
    # Depth noise: each training and validation frame keeps its rendered noise with
    # probability ``noise_clean_share``; the others get more of the same stereo law, to s x
    # the rendered sigma with s log-uniform in [1, ``noise_scale_max``] (drawn once a frame,
    # seeded by ``seed`` and the frame's id). 1 = as rendered.
    noise_scale_max: float = 1.0
    noise_clean_share: float = 0.5
    car_is_road: bool = True  # car pixels are road (the road surface under the car)
    threshold: float = 0.0  # logit threshold of the exported mask (probability 0.5)
    max_frames: int = 0  # training frames used (first N; 0 = all)
    val_frames: int = 200  # validation frames used (first N; 0 = all)
    max_iters_per_epoch: int = 0  # 0 = one pass over the frames (smaller for smoke tests)
    # torch threads; 0 = available cores. 1 on a shared 2-core machine: with other jobs
    # running, a second OpenMP thread spins on barriers and makes training ~10x slower
    threads: int = 1
    seed: int = 0
    progress: bool = True  # one line per 50 iterations

    def __post_init__(self):
        if self.epochs < 1 or self.batch_size < 1:
            raise ValueError("epochs and batch_size must be >= 1")
        if self.noise_scale_max < 1.0:
            raise ValueError(f"noise_scale_max must be >= 1, got {self.noise_scale_max}")
        if not 0.0 <= self.noise_clean_share <= 1.0:
            raise ValueError(f"noise_clean_share must be in [0, 1], got {self.noise_clean_share}")


# ----------------------------------------------------------------------------- data
@dataclass
class RoadFrames:
    """Preprocessed frames in memory: inputs (N, C, h, w) float16 (network input size),
    targets (N, H, W) uint8 (frame size; one size for all frames)."""

    x: np.ndarray
    y: np.ndarray
    root: str

    def __len__(self) -> int:
        return len(self.x)


@dataclass(frozen=True)
class DepthNoise:
    """More of a dataset's stereo noise for some frames (``RoadTrainConfig``'s noise keys):
    ``k`` the law's constant of the rendered noise (sigma = k z^2, ``datasets.noise``)."""

    k: float
    scale_max: float
    clean_share: float
    seed: int

    @classmethod
    def for_dataset(cls, root, cfg: RoadTrainConfig) -> DepthNoise | None:
        """The dataset's law from its dataset.yaml (the default camera's without one); None
        when ``cfg`` adds no noise."""
        from uavguide.datasets.noise import NoiseConfig, stereo_k

        if cfg.noise_scale_max <= 1.0 or cfg.noise_clean_share >= 1.0:
            return None
        data = load_data_config(Path(root)).get("config", {})
        try:
            noise = NoiseConfig(**data.get("noise", {}))
        except (TypeError, ValueError) as e:
            raise ValueError(f"{root}/dataset.yaml: config.noise: {e}") from e
        if noise.model != "stereo":
            raise ValueError(f"{root}/dataset.yaml: config.noise.model is {noise.model!r}: "
                             "more noise of the same law needs 'stereo'")  # fmt: skip
        k = stereo_k(noise, float(data.get("hfov_deg", 60.0)))
        return cls(k, cfg.noise_scale_max, cfg.noise_clean_share, cfg.seed)

    def scale(self, image_id: int) -> float:
        """The frame's noise, in multiples of the rendered: 1 or log-uniform up to the max."""
        rng = np.random.default_rng([self.seed, int(image_id)])
        if rng.random() < self.clean_share:
            return 1.0
        return float(np.exp(rng.uniform(0.0, math.log(self.scale_max))))

    def apply(self, depth: np.ndarray, image_id: int) -> np.ndarray:
        """``depth`` (0 = no return) with its noise raised to ``scale(image_id)`` x."""
        s = self.scale(image_id)
        if s <= 1.0:
            return depth
        rng = np.random.default_rng([self.seed, int(image_id), 1])
        z = depth.astype(np.float32)
        extra = np.float32(self.k * math.sqrt(s * s - 1.0)) * z * z
        noisy = z + extra * rng.standard_normal(z.shape, dtype=np.float32)
        return np.where(z > 0, np.maximum(noisy, np.float32(0.0)), np.float32(0.0))


def _prepare(ds, img, inputs, input_size, car_is_road, noise) -> tuple[np.ndarray, np.ndarray]:
    rgb = ds.rgb(img) if "rgb" in inputs else None
    depth = ds.depth(img)
    if noise is not None:
        depth = noise.apply(depth, img["id"])
    x = rm.road_input(depth, np.asarray(img["K"], float), inputs, input_size, rgb)
    truth = road_truth(ds.mask(img), car_is_road)  # (H, W) at the frame's resolution
    return x.astype(np.float16), truth.astype(np.uint8)


def load_frames(
    root: str | Path,
    model: rm.RoadNetConfig,
    car_is_road=True,
    limit=0,
    workers=2,
    noise: DepthNoise | None = None,
) -> RoadFrames:
    """Read and preprocess the first ``limit`` frames (0 = all) of a dataset folder, with
    ``noise`` (``DepthNoise``) added to their depth first."""
    from uavguide.datasets.coco import load_dataset

    ds = load_dataset(root)
    images = ds.images[:limit] if limit else ds.images
    if not images:
        raise ValueError(f"dataset {root} has no frames")
    sizes = {(im["width"], im["height"]) for im in images}
    if len(sizes) > 1:
        raise ValueError(f"dataset {root} mixes frame sizes {sorted(sizes)}")
    # PNG decoding and the ground fit release the GIL in OpenCV / numpy: threads suffice
    with ThreadPoolExecutor(max(1, workers)) as pool:
        args = (model.inputs, model.input_size, car_is_road, noise)
        items = list(pool.map(lambda im: _prepare(ds, im, *args), images))
    x = np.stack([a for a, _ in items])
    y = np.stack([b for _, b in items])
    return RoadFrames(x, y, str(root))


def sample_batch(frames: RoadFrames, idx, augment, rng) -> tuple[torch.Tensor, ...]:
    """Frames ``idx`` -> (inputs (B, C, h, w) float32, targets (B, 1, H, W) float32)."""
    xs, ys = [], []
    for i in idx:
        x, y = frames.x[i], frames.y[i]
        if augment and rng.random() < 0.5:
            x, y = x[..., ::-1], y[..., ::-1]
        if augment and rng.random() < 0.5:
            x, y = x[..., ::-1, :], y[::-1, :]
        xs.append(x)
        ys.append(y)
    xb = torch.from_numpy(np.ascontiguousarray(np.stack(xs), dtype=np.float32))
    xb = xb.contiguous(memory_format=torch.channels_last)  # ~1.5x faster CPU convs
    yb = torch.from_numpy(np.ascontiguousarray(np.stack(ys)[:, None], dtype=np.float32))
    return xb, yb


# ----------------------------------------------------------------------------- loss
def upsample_logits(logits: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """(B, 1, h, w) -> (B, 1, H, W) bilinear, half-pixel centres (= cv2.INTER_LINEAR)."""
    return F.interpolate(logits, size=size, mode="bilinear", align_corners=False)


def road_loss(logits: torch.Tensor, target: torch.Tensor, cfg: RoadTrainConfig) -> dict:
    """BCE + soft Dice of logits (B, 1, h, w) at the target's (B, 1, H, W) resolution."""
    z = upsample_logits(logits, target.shape[-2:])
    bce = F.binary_cross_entropy_with_logits(z, target)
    p = torch.sigmoid(z)
    dice = 1.0 - (2.0 * (p * target).sum() + 1.0) / (p.sum() + target.sum() + 1.0)
    total = cfg.bce_weight * bce + cfg.dice_weight * dice
    return {"loss": total, "bce": bce, "dice": dice}


# ----------------------------------------------------------------------------- checkpoints
def save_checkpoint(path: str | os.PathLike, model: nn.Module, config: rm.RoadNetConfig, **extra):
    """Atomic checkpoint (plain data + tensors only: ``weights_only=True`` loads it)."""
    ckpt = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "model_config": config.to_dict(),
        "model": clean_state_dict(model.state_dict()),
        **extra,
    }
    write_checkpoint_file(path, ckpt)


def load_checkpoint(path: str | os.PathLike) -> dict:
    return read_checkpoint_file(path, CHECKPOINT_FORMAT, "road segmenter", required=())


def build_from_checkpoint(path: str | os.PathLike) -> tuple[nn.Module, rm.RoadNetConfig, dict]:
    """The network of a checkpoint, in eval mode, its config and the checkpoint dict."""
    ckpt = load_checkpoint(path)
    try:
        config = rm.RoadNetConfig.from_dict(ckpt["model_config"])
        model = rm.build_model(config)
        model.load_state_dict(clean_state_dict(ckpt["model"]))
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"checkpoint {path}: cannot rebuild the network: {e}") from e
    return model.eval(), config, ckpt


# ----------------------------------------------------------------------------- epochs
def train_one_epoch(model, optimizer, scheduler, frames, cfg: RoadTrainConfig, epoch: int):
    """One pass over the frames in random order (flipped at random); returns mean losses."""
    model.train()
    rng = np.random.default_rng([cfg.seed, epoch])
    order = rng.permutation(len(frames))
    n_iter = iters_per_epoch(len(frames), cfg)
    sums = {"loss": 0.0, "bce": 0.0, "dice": 0.0}
    t0 = time.perf_counter()
    for it in range(n_iter):
        idx = order[(np.arange(cfg.batch_size) + it * cfg.batch_size) % len(order)]
        x, y = sample_batch(frames, idx, cfg.augment, rng)
        losses = road_loss(model(x), y, cfg)
        if not torch.isfinite(losses["loss"]):
            raise NonFiniteLossError(
                f"epoch {epoch} iteration {it}: non-finite loss "
                f"{ {k: float(v) for k, v in losses.items()} }; lower lr or check the data"
            )
        optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        if cfg.grad_clip > 0:
            nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        optimizer.step()
        scheduler.step()
        for k in sums:
            sums[k] += losses[k].item()
        if cfg.progress and (it + 1) % 50 == 0:
            print(
                f"  epoch {epoch} it {it + 1}/{n_iter} loss {sums['loss'] / (it + 1):.4f} "
                f"({time.perf_counter() - t0:.0f} s)",
                flush=True,
            )
    return {k: v / n_iter for k, v in sums.items()}


def iters_per_epoch(n_frames: int, cfg: RoadTrainConfig) -> int:
    n = max(1, math.ceil(n_frames / cfg.batch_size))
    return min(n, cfg.max_iters_per_epoch) if cfg.max_iters_per_epoch else n


@torch.inference_mode()
def evaluate(model, frames: RoadFrames, cfg: RoadTrainConfig, batch: int = 16) -> dict:
    """Whole-frame loss, mean and pooled IoU, mean F1 at ``cfg.threshold``."""
    model.eval()
    losses, ious, f1s, inter, union = [], [], [], 0, 0
    for s in range(0, len(frames), batch):
        x = torch.from_numpy(frames.x[s : s + batch].astype(np.float32))
        x = x.contiguous(memory_format=torch.channels_last)
        y = torch.from_numpy(frames.y[s : s + batch, None].astype(np.float32))
        logits = model(x)
        losses.append(float(road_loss(logits, y, cfg)["loss"]) * len(x))
        pred = (upsample_logits(logits, y.shape[-2:]) > cfg.threshold).numpy()[:, 0]
        for p, t in zip(pred, frames.y[s : s + batch].astype(bool), strict=True):
            iou, f1, i, u = iou_f1(p, t)
            ious.append(iou)
            f1s.append(f1)
            inter, union = inter + i, union + u
    return {
        "loss": sum(losses) / len(frames),
        "iou": float(np.mean(ious)),
        "iou_pooled": inter / union if union else 1.0,
        "f1": float(np.mean(f1s)),
    }


def write_results(path: Path, rows: list[dict]) -> None:
    atomic_write_csv(path, rows, CSV_COLUMNS)


def train(
    cfg: RoadTrainConfig,
    train_frames: RoadFrames,
    out: str | Path,
    val_frames: RoadFrames | None = None,
    data_config: dict | None = None,
) -> dict:
    """Train; writes the run folder; returns the best epoch's summary."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    save_yaml(out / "config.yaml", cfg)
    torch.set_num_threads(cfg.threads or available_cores())
    seed_everything(cfg.seed)
    model = rm.build_model(cfg.model).to(memory_format=torch.channels_last)
    optimizer = make_optimizer(model, cfg)
    n_iter = iters_per_epoch(len(train_frames), cfg)
    scheduler = make_scheduler(optimizer, cfg, n_iter)
    info = rm.model_info(model, cfg.model)
    print(
        f"road net: {info['params'] / 1e3:.1f} k parameters, {info['gmacs']:.3f} GMACs a "
        f"{cfg.model.input_size[0]}x{cfg.model.input_size[1]} frame; {len(train_frames)} "
        f"training frames, {n_iter} iterations/epoch of {cfg.batch_size}, "
        f"{torch.get_num_threads()} threads",
        flush=True,
    )
    rows, best, best_iou, t_start = [], None, -1.0, time.perf_counter()
    for epoch in range(1, cfg.epochs + 1):
        t0 = time.perf_counter()
        losses = train_one_epoch(model, optimizer, scheduler, train_frames, cfg, epoch)
        metrics = evaluate(model, val_frames, cfg) if val_frames is not None else None
        row = {
            "epoch": epoch,
            "lr": optimizer.param_groups[0]["lr"],
            "time_s": round(time.perf_counter() - t0, 2),
            **{f"train_{k}": round(v, 6) for k, v in losses.items()},
        }
        if metrics is not None:
            row.update({f"val_{k}": round(v, 6) for k, v in metrics.items()})
        rows.append(row)
        improved = metrics is None or metrics["iou"] > best_iou
        extra = {
            "epoch": epoch,
            "metrics": metrics,
            "train_config": to_dict(cfg),
            "data_config": data_config or {},
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            "train_seconds": time.perf_counter() - t_start,
        }
        save_checkpoint(out / "last.pt", model, cfg.model, **extra)
        if improved:
            best_iou = metrics["iou"] if metrics else best_iou
            best = {"epoch": epoch, "metrics": metrics, "losses": losses}
            save_checkpoint(out / "best.pt", model, cfg.model, **extra)
        write_results(out / "results.csv", rows)
        val = "" if metrics is None else f"; val IoU {metrics['iou']:.4f} F1 {metrics['f1']:.4f}"
        print(
            f"epoch {epoch}/{cfg.epochs}: loss {losses['loss']:.4f} (bce {losses['bce']:.4f}, "
            f"dice {losses['dice']:.4f}){val}, {row['time_s']:.0f} s",
            flush=True,
        )
    best["train_seconds"] = time.perf_counter() - t_start
    return best


# ----------------------------------------------------------------------------- export
def build_metadata(ckpt: dict, config: rm.RoadNetConfig) -> dict:
    """metadata_props of the ONNX export (plain data; written as JSON strings)."""
    tcfg = ckpt.get("train_config") or {}
    dcfg = ckpt.get("data_config") or {}
    w, h = config.input_size
    s = config.out_stride
    return {
        ort_meta.META_FORMAT: rm.MODEL_FORMAT,
        ort_meta.META_VERSION: rm.MODEL_FORMAT_VERSION,
        ort_meta.META_INPUT_NAME: ort_meta.INPUT_NAME,
        ort_meta.META_INPUT_LAYOUT: "NCHW",
        ort_meta.META_CHANNELS: rm.frame_channels(config.inputs),  # what a frame must provide
        rm.META_INPUTS: list(config.inputs),
        rm.META_ROAD_PREPROCESS: rm.road_preprocess_meta(config.inputs),
        ort_meta.META_IN_CHANNELS: config.in_channels,
        ort_meta.META_INPUT_SIZE: [int(w), int(h)],
        ort_meta.META_PREPROCESS: PREPROCESS_META,
        ort_meta.META_OUTPUT_NAMES: [f"p{s}"],
        rm.META_OUTPUT_STRIDE: s,
        rm.META_THRESHOLD: float(tcfg.get("threshold", 0.0)),
        rm.META_OUTPUT_LAYOUT: {
            "shape": f"(B, 1, {h // s}, {w // s}) float32 road logits",
            "to_frame": "cv2.resize to the frame size, INTER_LINEAR; road = logit > threshold",
        },
        rm.META_LABELS: {
            "road": "semantic mask road (1) or car (2)"
            if tcfg.get("car_is_road", True)
            else "semantic mask road (1)",
            "car_is_road": bool(tcfg.get("car_is_road", True)),
        },
        ort_meta.META_MODEL_CONFIG: config.to_dict(),
        ort_meta.META_TRAIN_CONFIG: tcfg,
        ort_meta.META_DATASET_CONFIG: dcfg,
        "data_seeds": {k: (dcfg.get(k) or {}).get("seed") for k in ("dataset", "val_dataset")},
        "checkpoint_epoch": ckpt.get("epoch"),
        "train_seconds": ckpt.get("train_seconds"),  # wall time up to that checkpoint
        "val_metrics": ckpt.get("metrics"),
    }


def _parity_frames(data: str | Path | None, ckpt: dict, n: int) -> tuple[list, str]:
    """(depth, K, rgb) of real frames for the parity check, and where they came from."""
    from uavguide.datasets.coco import load_dataset

    dcfg = ckpt.get("data_config") or {}
    for root in (data, dcfg.get("val"), dcfg.get("train")):
        if root and (Path(root) / "annotations.json").is_file():
            ds = load_dataset(root)
            frames = [(ds.depth(img), np.asarray(img["K"], float), ds.rgb(img))
                      for img in ds.images[:n]]  # fmt: skip
            return frames, str(root)
    frames = [(d, intrinsics_for(d.shape[1], d.shape[0]).K, rgb) for rgb, d in rendered_frames(n)]
    return frames, "rendered (no dataset found)"


def check_parity(onnx_path: Path, model, frames, atol: float = ATOL) -> dict:
    """ORT vs PyTorch logits on real frames (one batch: proves the dynamic batch axis) and
    the masks at the metadata threshold; raises ExportError on a mismatch."""
    seg = rm.RoadModelSegmenter(onnx_path, threads=1)
    batch = np.stack([seg.preprocess(d, K, rgb) for d, K, rgb in frames])  # (B, C, H, W)
    ort_out = seg.run_raw(batch)
    with torch.inference_mode():
        pt_out = model(torch.from_numpy(batch)).numpy()
    if ort_out.shape != pt_out.shape:
        raise ExportError(f"ORT output shape {ort_out.shape} vs PyTorch {pt_out.shape}")
    diff = float(np.abs(ort_out.astype(np.float64) - pt_out).max())
    if not diff <= atol:  # also catches NaN
        raise ExportError(f"ORT and PyTorch logits differ: max abs {diff:.3g} > {atol:g}")
    thr = seg.threshold
    # pixels within atol of the threshold may flip legitimately
    flips = (ort_out > thr) != (pt_out > thr)
    flips &= np.abs(pt_out - thr) > atol
    if flips.any():
        raise ExportError(f"ORT and PyTorch masks differ in {int(flips.sum())} pixels")
    return {"frames": len(frames), "max_abs_diff": diff, "road_share": float((pt_out > thr).mean())}


def export_onnx(
    checkpoint: str | Path,
    out: str | Path,
    data: str | Path | None = None,
    n_frames: int = 8,
    atol: float = ATOL,
) -> dict:
    """Export ``checkpoint`` to ``out`` (metadata, onnx.checker, parity); returns a report.

    Raises ExportError / CheckpointError / ModelError and leaves no file at ``out`` when
    anything fails.
    """
    t0 = time.perf_counter()
    out = Path(out)
    model, config, ckpt = build_from_checkpoint(checkpoint)
    frames, source = _parity_frames(data, ckpt, n_frames)
    exporter, parity = export_verified(  # the detector's exporter and atomic move
        model,
        config,
        out,
        build_metadata(ckpt, config),
        lambda path: check_parity(path, model, frames, atol),
        doc_string="uavguide road segmenter; see metadata_props for preprocessing",
    )
    return {
        "out": str(out),
        "exporter": exporter,
        "opset": OPSET,
        "bytes": out.stat().st_size,
        "parity_frames_from": source,
        **parity,
        "seconds": time.perf_counter() - t0,
    }


# ----------------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="uavguide train-road", description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True, help="training dataset folder")
    p.add_argument("--out", required=True, help="run folder (last.pt, best.pt, results.csv)")
    p.add_argument("--val", help="validation dataset folder (unseen worlds)")
    p.add_argument("--config", help="RoadTrainConfig YAML, e.g. configs/road.yaml")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a key")
    p.add_argument("--export", help="after training, export best.pt to this ONNX file")
    p.add_argument("--export-only", action="store_true", help="export RUN/best.pt, no training")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    out = Path(args.out)
    try:
        cfg = load_config(RoadTrainConfig, args.config, list(args.set))
        if not args.export_only:
            cv2.setNumThreads(1)
            t0 = time.perf_counter()
            m, car = cfg.model, cfg.car_is_road
            noise = DepthNoise.for_dataset(args.data, cfg)
            train_frames = load_frames(args.data, m, car, cfg.max_frames, noise=noise)
            val_frames = None
            if args.val:
                val_noise = DepthNoise.for_dataset(args.val, cfg)
                val_frames = load_frames(args.val, m, car, cfg.val_frames, noise=val_noise)
            print(
                f"loaded {len(train_frames)} training and "
                f"{len(val_frames) if val_frames else 0} validation frames in "
                f"{time.perf_counter() - t0:.1f} s",
                flush=True,
            )
            data_config = {
                "train": str(args.data),
                "val": str(args.val) if args.val else None,
                "dataset": load_data_config(Path(args.data)),
                "val_dataset": load_data_config(Path(args.val)) if args.val else None,
            }
            best = train(cfg, train_frames, out, val_frames, data_config)
            print(f"best epoch {best['epoch']} ({best['train_seconds']:.0f} s training)")
        if args.export or args.export_only:
            target = args.export or "models/road_segmenter.onnx"
            rep = export_onnx(out / "best.pt", target, args.val)
            print(
                f"wrote {rep['out']} ({rep['bytes'] / 1e3:.0f} kB, {rep['exporter']} exporter, "
                f"opset {rep['opset']}); parity on {rep['frames']} frames "
                f"({rep['parity_frames_from']}): max abs logit diff {rep['max_abs_diff']:.2e}, "
                "masks identical"
            )
    except (ConfigError, CheckpointError, ExportError, ort_meta.ModelError, OSError) as e:
        print(f"uavguide train-road: error: {e}", file=sys.stderr)
        return 1
    except (NonFiniteLossError, ValueError) as e:
        print(f"uavguide train-road: error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
