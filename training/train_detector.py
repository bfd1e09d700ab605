"""Train the car detector: ``uavguide train --data DIR --out RUN [--val DIR] ...``.

Plain functions (torchvision references style): ``train_one_epoch(model, optimizer,
loader, device, epoch, ...)`` and ``evaluate(model, loader, device, gt, ...)``, driven by
``train(config, train_set, out_dir, ...)``; ``main(argv)`` only parses and builds the
datasets. AdamW, linear warm-up then cosine decay per iteration, EMA weights (used for
validation and export), gradient clipping, a stop with a clear message on a non-finite
loss.

Run folder: ``config.yaml`` (the TrainConfig, usable as ``--config``), ``last.pt`` after
every epoch, ``best.pt`` (best validation AP50:95 of the EMA model; without ``--val``
the latest), ``results.csv`` (one row per epoch). All written atomically.

Resuming (``--resume``) continues exactly: every epoch's randomness (sampler order,
worker seeds, augmentation, the global torch/numpy/python generators) is a pure function
of (seed, epoch), and last.pt holds model, EMA, optimizer and scheduler state.

Multi-process: under ``torchrun`` (WORLD_SIZE > 1) it runs DistributedDataParallel (gloo
on CPU, nccl on GPU) with a DistributedSampler; ``batch_size`` is the global batch. Only
rank 0 evaluates and writes files.
"""

from __future__ import annotations

import argparse
import copy
import csv
import math
import os
import random
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import yaml
from torch import nn
from torch.utils.data import DataLoader, DistributedSampler

from uavguide.config import (
    ConfigError,
    atomic_write_csv,
    load_config,
    load_yaml,
    save_yaml,
    to_dict,
)
from uavguide.perception.detection.decode import to_coco_results
from uavguide.perception.detection.model import (
    CheckpointError,
    Detector,
    DetectorConfig,
    clean_state_dict,
    load_checkpoint,
    model_info,
    predict,
    save_checkpoint,
)

from .assign import AssignConfig
from .loss import LOSS_NAMES, LossConfig, compute_losses

AP_SCORE_THRESHOLD = 0.01  # keep low-score detections for the PR curve


@dataclass(frozen=True)
class TrainConfig:
    # the recipe's head reads a 1x1 reduction (session 16: 12 % faster at inference, test
    # heading 1.48 deg; docs/DETECTOR.md); DetectorConfig's own default (0) stays the
    # layout of the models saved before the key
    model: DetectorConfig = field(default_factory=lambda: DetectorConfig(head_reduce=32))
    assign: AssignConfig = field(default_factory=AssignConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    # 21 epochs of the 6000-frame set (3927 iterations of batch 32) fit the 60-minute
    # budget on 2 idle CPU cores (~0.77 s an rgbd iteration); scale epochs with the set's size
    epochs: int = 21
    batch_size: int = 32  # global batch (split over DDP processes)
    lr: float = 3e-3  # AdamW peak learning rate
    weight_decay: float = 0.05  # on conv weights only (not BN, biases)
    warmup_epochs: float = 1.0  # linear warm-up from warmup_start_factor * lr
    warmup_start_factor: float = 0.01
    min_lr_ratio: float = 0.02  # cosine decays to lr * min_lr_ratio
    ema_decay: float = 0.999
    ema_tau: float = 300.0  # [iterations] EMA decay ramp: decay * (1 - exp(-n / tau))
    grad_clip: float = 10.0  # max gradient norm; 0 = off
    augment: bool = True
    # keep each frame's decoded, preprocessed planes in memory (float16; ~150 KB a depth
    # frame at 320x240): PNG decoding and the ground fit (~10 ms a frame) happen once, so
    # an epoch costs only augmentation (~3 ms a frame)
    cache: bool = True
    num_workers: int = 2  # DataLoader processes per training process
    threads: int = 0  # torch threads per process; 0 = available cores / processes
    seed: int = 0
    eval_interval: int = 2  # validate every N epochs (and after the last)
    score_threshold: float = 0.5  # operating point for precision, recall, heading error
    nms_iou: float = 0.5
    max_iters_per_epoch: int = 0  # 0 = the whole training set (smaller for smoke tests)
    device: str = "auto"  # "auto" | "cpu" | "cuda"
    progress: bool = True  # tqdm bar per epoch (rank 0)
    # warm start: a detector checkpoint whose weights (EMA if stored) start this run; the
    # stem's input channels are mapped by name (preprocess.CHANNELS), new ones start at
    # zero, so a depth model grows into an rgbd one computing the same outputs at first
    init: str = ""
    # True: tensors of ``init`` that do not fit this model (another head, e.g.
    # model.head_reduce) keep their fresh weights instead of stopping the run
    init_partial: bool = False


class NonFiniteLossError(FloatingPointError):
    """Training produced a NaN or infinite loss."""


# ----------------------------------------------------------------------------- helpers
@dataclass
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def setup_distributed(device_pref: str) -> tuple[DistInfo, torch.device]:
    """Join the torchrun process group when WORLD_SIZE > 1; pick the device."""
    info = DistInfo(
        rank=int(os.environ.get("RANK", 0)),
        world_size=int(os.environ.get("WORLD_SIZE", 1)),
        local_rank=int(os.environ.get("LOCAL_RANK", 0)),
    )
    use_cuda = device_pref == "cuda" or (device_pref == "auto" and torch.cuda.is_available())
    if use_cuda:
        torch.cuda.set_device(info.local_rank)
        device = torch.device("cuda", info.local_rank)
    else:
        device = torch.device("cpu")
    if info.enabled and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if use_cuda else "gloo")
    return info, device


def available_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def epoch_seed(seed: int, epoch: int) -> int:
    return int(np.random.SeedSequence([seed, epoch]).generate_state(1)[0])


def _worker_init(_worker_id: int) -> None:
    # a worker process has one core's worth of work: no OpenCV thread pool per worker
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:
        pass


def collate(batch):
    """[(image (C, H, W), target)] -> (images (B, C, H, W), [target])."""
    return torch.stack([b[0] for b in batch]), [b[1] for b in batch]


class _PlaneReader(torch.utils.data.Dataset):
    """Index -> (index, packed ``dataset.load_planes(index)``), to fill the cache in workers."""

    def __init__(self, dataset):
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, i: int):
        from uavguide.datasets.loader import pack_planes  # the loader's one float16 packing

        return i, pack_planes(self.dataset.load_planes(i))


def _identity(x):
    return x


def cache_planes(dataset, num_workers: int) -> bool:
    """Decode every frame once (in ``num_workers`` workers) and serve the dataset's
    ``load_planes`` from memory (``DetectionDataset.use_plane_cache``); returns False
    (and changes nothing) for datasets without that method."""
    if not hasattr(dataset, "use_plane_cache"):
        return False
    dataset.use_plane_cache(None)  # decode from the files while filling
    loader = DataLoader(
        _PlaneReader(dataset),
        batch_size=None,
        num_workers=num_workers,
        collate_fn=_identity,
        worker_init_fn=_worker_init,
    )
    dataset.use_plane_cache(dict(loader))
    return True


def unwrap(model: nn.Module) -> nn.Module:
    return model.module if hasattr(model, "module") else model


class ModelEMA:
    """Exponential moving average of the weights (and copied BN buffers), YOLOv5 style:
    decay ramps up as ``decay * (1 - exp(-updates / tau))`` so early averages are short."""

    def __init__(self, model: nn.Module, decay: float, tau: float):
        self.module = copy.deepcopy(unwrap(model)).eval()
        for p in self.module.parameters():
            p.requires_grad_(False)
        self.decay, self.tau, self.updates = decay, tau, 0

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self.updates += 1
        d = self.decay * (1.0 - math.exp(-self.updates / self.tau))
        msd = unwrap(model).state_dict()
        for k, v in self.module.state_dict().items():
            if v.dtype.is_floating_point:
                v.mul_(d).add_(msd[k].detach(), alpha=1.0 - d)
            else:
                v.copy_(msd[k])


def make_optimizer(model: nn.Module, cfg: TrainConfig) -> torch.optim.Optimizer:
    """AdamW; weight decay on conv weights only (BN scales and biases excluded)."""
    decay, no_decay = [], []
    for p in model.parameters():
        (decay if p.ndim > 1 else no_decay).append(p)
    groups = [
        {"params": decay, "weight_decay": cfg.weight_decay},
        {"params": no_decay, "weight_decay": 0.0},
    ]
    return torch.optim.AdamW(groups, lr=cfg.lr, betas=(0.9, 0.999))


def lr_factor(it: int, total: int, warmup: int, start: float, floor: float) -> float:
    """Learning-rate multiplier at iteration ``it``: linear warm-up, then cosine."""
    if it < warmup:
        return start + (1.0 - start) * it / max(warmup, 1)
    t = min(1.0, (it - warmup) / max(total - warmup, 1))
    return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * t))


def make_scheduler(opt, cfg: TrainConfig, iters_per_epoch: int):
    total = cfg.epochs * iters_per_epoch
    warmup = int(round(cfg.warmup_epochs * iters_per_epoch))
    return torch.optim.lr_scheduler.LambdaLR(
        opt,
        lambda it: lr_factor(it, total, warmup, cfg.warmup_start_factor, cfg.min_lr_ratio),
    )


# ----------------------------------------------------------------------------- epoch
def train_one_epoch(
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    loader: DataLoader,
    device: torch.device,
    epoch: int,
    *,
    scheduler=None,
    ema: ModelEMA | None = None,
    config: TrainConfig | None = None,
    dist_info: DistInfo | None = None,
) -> dict[str, float]:
    """One pass over ``loader``; returns the mean of each loss (all processes)."""
    cfg = config or TrainConfig()
    info = dist_info or DistInfo()
    strides = unwrap(model).config.strides
    model.train()
    n_iters = len(loader)
    if cfg.max_iters_per_epoch > 0:
        n_iters = min(n_iters, cfg.max_iters_per_epoch)
    sums = torch.zeros(len(LOSS_NAMES) + 1, dtype=torch.float64)
    bar = None
    if cfg.progress and info.is_main:
        from tqdm import tqdm

        bar = tqdm(total=n_iters, desc=f"epoch {epoch + 1}/{cfg.epochs}", leave=False)
    for it, (images, targets) in enumerate(loader):
        if it >= n_iters:
            break
        images = images.to(device, non_blocking=True)
        outputs = model(images)
        losses = compute_losses(outputs, targets, strides, cfg.assign, cfg.loss)
        # (6,) total + parts; averaged over processes, so every rank sees the same value
        stats = torch.stack([losses["total"].detach()] + [losses[k].detach() for k in LOSS_NAMES])
        if info.enabled:
            dist.all_reduce(stats)
            stats /= info.world_size
        if not torch.isfinite(stats).all():
            parts = ", ".join(
                f"{k}={v:.4g}" for k, v in zip(LOSS_NAMES, stats[1:].tolist(), strict=True)
            )
            raise NonFiniteLossError(
                f"non-finite loss at epoch {epoch + 1}, iteration {it + 1}: "
                f"total={stats[0].item():.4g} ({parts}); lower lr (now "
                f"{optimizer.param_groups[0]['lr']:.3g}) or grad_clip, or check the data"
            )
        optimizer.zero_grad(set_to_none=True)
        losses["total"].backward()
        if cfg.grad_clip > 0:
            nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        optimizer.step()
        if scheduler is not None:
            scheduler.step()
        if ema is not None:
            ema.update(model)
        sums += stats.cpu().double()
        if bar is not None:
            bar.set_postfix(
                loss=f"{stats[0].item():.3f}", lr=f"{optimizer.param_groups[0]['lr']:.2e}"
            )
            bar.update(1)
    if bar is not None:
        bar.close()
    means = (sums / max(n_iters, 1)).tolist()
    return dict(zip(("total", *LOSS_NAMES), means, strict=True))


def frame_sizes(gt: dict) -> dict[int, tuple[int, int]]:
    return {int(im["id"]): (int(im["width"]), int(im["height"])) for im in gt["images"]}


@torch.no_grad()
def evaluate(
    model: nn.Module,
    loader: DataLoader,
    device: torch.device,
    gt: dict,
    *,
    score_threshold: float = 0.5,
    nms_iou: float = 0.5,
) -> dict:
    """Detect on every image of ``loader`` and score against the COCO ``gt`` dict
    (``training.evaluate.score_detections``) in frame pixels."""
    from .evaluate import score_detections

    model = unwrap(model)
    sizes = frame_sizes(gt)
    w_in, h_in = model.config.input_size
    results = []
    for images, targets in loader:
        dets = predict(model, images.to(device), AP_SCORE_THRESHOLD, nms_iou, max_detections=10)
        for d, t in zip(dets, targets, strict=True):
            image_id = int(t["image_id"])
            w, h = sizes[image_id]
            results += to_coco_results(d.scaled(w / w_in, h / h_in), image_id)
    return score_detections(
        gt,
        results,
        score_threshold=score_threshold,
        breakdown=False,
        depth_lookup=lambda _image: None,  # metric centre error: ``uavguide evaluate``
    )


# ----------------------------------------------------------------------------- run files
CSV_COLUMNS = (
    "epoch",
    "lr",
    "time_s",
    *(f"train_{k}" for k in ("total", *LOSS_NAMES)),
    "val_AP",
    "val_AP50",
    "val_AP75",
    "val_precision",
    "val_recall",
    "val_heading_error_deg_mean",
    "val_center_error_px_mean",
)


def read_results(path: Path, upto_epoch: int) -> list[dict]:
    if not path.is_file():
        return []
    with path.open() as f:
        return [r for r in csv.DictReader(f) if int(r["epoch"]) <= upto_epoch]


def write_results(path: Path, rows: list[dict]) -> None:
    atomic_write_csv(path, rows, CSV_COLUMNS)


def _fmt_metric(m: dict | None, key: str) -> str:
    v = None if m is None else m.get(key)
    return "-" if v is None else f"{v:.4f}"


# ----------------------------------------------------------------------------- driver
def make_loader(dataset, batch, shuffle, cfg: TrainConfig, info: DistInfo, collate_fn):
    sampler = DistributedSampler(
        dataset,
        num_replicas=info.world_size,
        rank=info.rank,
        shuffle=shuffle,
        seed=cfg.seed,
        drop_last=False,
    )
    return DataLoader(
        dataset,
        batch_size=batch,
        sampler=sampler,
        num_workers=cfg.num_workers,
        collate_fn=collate_fn,
        drop_last=shuffle and len(sampler) >= batch,  # no 1-image batches for BN
        worker_init_fn=_worker_init,
        generator=torch.Generator(),
        persistent_workers=False,  # fresh workers see set_epoch's epoch
    )


@dataclass
class RunState:
    """What last.pt restores: everything that evolves during training."""

    model: nn.Module
    ema: ModelEMA
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    epoch: int = 0  # completed epochs
    best_ap: float = -1.0
    rows: list = field(default_factory=list)  # results.csv rows so far
    has_val: bool = False  # validated (best.pt by AP) or not (best.pt = last.pt)

    def restore(self, path: Path, cfg: TrainConfig) -> None:
        ckpt = load_checkpoint(path)
        if ckpt["model_config"] != cfg.model.to_dict():
            raise ConfigError(
                f"--resume: the model config differs from {path}: "
                f"{ckpt['model_config']} vs {cfg.model.to_dict()}"
            )
        self.model.load_state_dict(ckpt["model"])
        self.ema.module.load_state_dict(ckpt["ema"])
        self.ema.updates = int(ckpt["ema_updates"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.scheduler.load_state_dict(ckpt["scheduler"])
        self.epoch, self.best_ap = int(ckpt["epoch"]), float(ckpt["best_ap"])
        self.rows = read_results(path.parent / "results.csv", self.epoch)

    def save(self, out: Path, cfg: TrainConfig, metrics, data_config, improved: bool) -> None:
        extra = {
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "ema_updates": self.ema.updates,
            "epoch": self.epoch,
            "best_ap": self.best_ap,
            "metrics": _plain_metrics(metrics),
            "train_config": to_dict(cfg),
            "data_config": data_config or {},
        }
        ema_state = self.ema.module.state_dict()
        save_checkpoint(out / "last.pt", self.model, cfg.model, ema_state, **extra)
        if improved:
            save_checkpoint(out / "best.pt", self.model, cfg.model, ema_state, **extra)
        write_results(out / "results.csv", self.rows)


def _seed_epoch(loader: DataLoader, dataset, seed: int, epoch: int) -> None:
    """Make every random draw of ``epoch`` a function of (seed, epoch) (exact resume)."""
    es = epoch_seed(seed, epoch)
    seed_everything(es)
    loader.sampler.set_epoch(epoch)
    loader.generator.manual_seed(es)  # worker base seeds
    if hasattr(dataset, "set_epoch"):
        dataset.set_epoch(epoch)


def _print_header(model, cfg: TrainConfig, n_images: int, iters: int, info, device) -> None:
    mi = model_info(model, cfg.model)
    w, h = cfg.model.input_size
    print(
        f"detector: {mi['params'] / 1e6:.3f} M parameters, {mi['gflops']:.3f} GFLOPs a "
        f"{w}x{h} frame; {n_images} training images, {iters} iterations/epoch, batch "
        f"{cfg.batch_size}, {info.world_size} process(es) on {device}, "
        f"{torch.get_num_threads()} threads",
        flush=True,
    )


def _epoch_row(epoch: int, lr: float, seconds: float, losses: dict, metrics) -> dict:
    row = {"epoch": epoch, "lr": lr, "time_s": round(seconds, 2)}
    row.update({f"train_{k}": round(v, 6) for k, v in losses.items()})
    if metrics is not None:
        row.update({k: metrics.get(k[4:]) for k in CSV_COLUMNS if k.startswith("val_")})
    return row


def _make_val(val_set, val_gt, batch: int, cfg: TrainConfig, info: DistInfo, collate_fn):
    """(validation loader, COCO gt dict) on rank 0; (None, None) elsewhere or without."""
    if val_set is None:
        return None, None
    if val_gt is None:
        raise ValueError("val_set given without val_gt (COCO ground truth)")
    if not info.is_main:
        return None, None
    if not isinstance(val_gt, dict):
        from .evaluate import load_ground_truth

        val_gt = load_ground_truth(val_gt)[0]
    loader = DataLoader(
        val_set,
        batch_size=batch,
        shuffle=False,
        num_workers=cfg.num_workers,
        collate_fn=collate_fn,
        worker_init_fn=_worker_init,
    )
    return loader, val_gt


def _finish_epoch(state: RunState, out: Path, cfg, epoch, lr, t0, losses, metrics, data_config):
    """Rank 0: results row, last.pt / best.pt, a log line; returns the epoch summary."""
    state.epoch = epoch + 1
    state.rows.append(_epoch_row(epoch + 1, lr, time.perf_counter() - t0, losses, metrics))
    # without validation best.pt follows last.pt
    improved = metrics["AP"] > state.best_ap if metrics is not None else not state.has_val
    if improved and metrics is not None:
        state.best_ap = float(metrics["AP"])
    state.save(out, cfg, metrics, data_config, improved)
    print(
        f"epoch {epoch + 1}/{cfg.epochs}  loss {losses['total']:.4f}  "
        f"AP {_fmt_metric(metrics, 'AP')}  AP50 {_fmt_metric(metrics, 'AP50')}  "
        f"heading {_fmt_metric(metrics, 'heading_error_deg_mean')} deg  "
        f"lr {lr:.2e}  {state.rows[-1]['time_s']:.1f} s",
        flush=True,
    )
    return {"epoch": epoch + 1, "losses": losses, "metrics": metrics}


def train(
    config: TrainConfig,
    train_set,
    out_dir: str | os.PathLike,
    *,
    val_set=None,
    val_gt: dict | str | os.PathLike | None = None,
    data_config: dict | None = None,
    resume: bool = False,
    collate_fn: Callable = collate,
) -> dict:
    """Train ``Detector(config.model)`` on ``train_set`` (items ``(image, target)``, as
    ``datasets.loader.DetectionDataset``); validate on ``val_set`` against the COCO
    ``val_gt`` (dict or annotations path). Returns the last epoch's summary."""
    cfg, out = config, Path(out_dir)
    info, device = setup_distributed(cfg.device)
    torch.set_num_threads(cfg.threads or max(1, available_cores() // info.world_size))
    if cfg.cache:
        t0 = time.perf_counter()
        todo = [train_set] + ([val_set] if val_set is not None and info.is_main else [])
        cached = [cache_planes(d, cfg.num_workers) for d in todo]
        if any(cached) and info.is_main:
            print(f"cached the decoded frames in {time.perf_counter() - t0:.1f} s", flush=True)
    seed_everything(cfg.seed)  # the same initial weights on every process
    model = _new_model(cfg, resume, info).to(device)
    per_rank_batch = max(1, cfg.batch_size // info.world_size)
    loader = make_loader(train_set, per_rank_batch, True, cfg, info, collate_fn)
    iters = (
        len(loader) if cfg.max_iters_per_epoch <= 0 else min(len(loader), cfg.max_iters_per_epoch)
    )
    if iters == 0:
        raise ValueError(f"a training set of {len(train_set)} images gives no batch")
    optimizer = make_optimizer(model, cfg)
    state = RunState(
        model,
        ModelEMA(model, cfg.ema_decay, cfg.ema_tau),
        optimizer,
        make_scheduler(optimizer, cfg, iters),
    )
    if resume:
        state.restore(out / "last.pt", cfg)
    elif (out / "last.pt").exists():
        raise FileExistsError(f"{out / 'last.pt'} exists: pass --resume or choose another --out")
    if info.is_main:
        out.mkdir(parents=True, exist_ok=True)
        save_yaml(out / "config.yaml", cfg)
        _print_header(model, cfg, len(train_set), iters, info, device)
    ddp_model = model
    if info.enabled:
        ids = [device.index] if device.type == "cuda" else None
        ddp_model = nn.parallel.DistributedDataParallel(model, device_ids=ids)
    val_loader, val_gt = _make_val(val_set, val_gt, per_rank_batch, cfg, info, collate_fn)
    state.has_val = val_loader is not None

    summary: dict = {}
    for epoch in range(state.epoch, cfg.epochs):
        t0 = time.perf_counter()
        _seed_epoch(loader, train_set, cfg.seed, epoch)
        lr = optimizer.param_groups[0]["lr"]
        losses = train_one_epoch(
            ddp_model,
            optimizer,
            loader,
            device,
            epoch,
            scheduler=state.scheduler,
            ema=state.ema,
            config=cfg,
            dist_info=info,
        )
        metrics = None
        due = (epoch + 1) % cfg.eval_interval == 0 or epoch + 1 == cfg.epochs
        if val_loader is not None and due:
            metrics = evaluate(
                state.ema.module,
                val_loader,
                device,
                val_gt,
                score_threshold=cfg.score_threshold,
                nms_iou=cfg.nms_iou,
            )
        if info.is_main:
            summary = _finish_epoch(state, out, cfg, epoch, lr, t0, losses, metrics, data_config)
        if info.enabled:
            dist.barrier()
    return summary


def _new_model(cfg: TrainConfig, resume: bool, info: DistInfo) -> nn.Module:
    """The run's model: fresh (seeded) weights, or those of ``cfg.init`` (a new run only:
    a resumed one loads its own checkpoint after)."""
    model = Detector(cfg.model)
    if cfg.init and not resume:
        n = warm_start(model, cfg.model, cfg.init, partial=cfg.init_partial)
        if info.is_main:
            total = len(model.state_dict())
            print(f"warm start from {cfg.init}: {n} of {total} tensors", flush=True)
    return model


def warm_start(
    model: nn.Module, config: DetectorConfig, path: str | os.PathLike, partial: bool = False
) -> int:
    """Load the weights of checkpoint ``path`` (EMA if stored) into ``model`` (built from
    ``config``); returns the number of tensors loaded. The two must have the same layout
    except the stem's input channels, which are matched by name: a channel the checkpoint
    lacks gets zero weights. A clear CheckpointError otherwise, unless ``partial``: then
    each layer with a tensor that differs (name or shape; a conv with its BatchNorm) keeps
    the model's fresh weights, and the count says how many tensors were loaded."""
    from uavguide.perception.preprocess import CHANNELS

    ckpt = load_checkpoint(path)
    try:
        old = DetectorConfig.from_dict(ckpt["model_config"])
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"init checkpoint {path}: bad model_config: {e}") from e
    src = clean_state_dict(ckpt["ema"] if ckpt.get("ema") is not None else ckpt["model"])
    dst = model.state_dict()
    stem = "stem.0.0.weight"  # the first convolution, (C_out, C_in, k, k)
    if old.channels != config.channels and stem in src and stem in dst:
        w_old, w_new = src[stem], torch.zeros_like(dst[stem])
        names_old, names_new = CHANNELS[old.channels], CHANNELS[config.channels]
        for j, name in enumerate(names_new):
            if name in names_old:
                w_new[:, j] = w_old[:, names_old.index(name)]
        src = {**src, stem: w_new}
    bad = [k for k in dst if k not in src or src[k].shape != dst[k].shape]
    if bad and not partial:
        raise CheckpointError(
            f"init checkpoint {path} does not fit this model ({len(bad)} tensors differ, "
            f"e.g. {bad[0]!r}): same width, depth, head and strides needed"
        )
    fresh = {_unit(k) for k in bad}  # a conv that does not fit starts fresh with its BN
    keep = [k for k in dst if _unit(k) not in fresh]
    model.load_state_dict({**dst, **{k: src[k] for k in keep}})
    return len(keep)


def _unit(key: str) -> str:
    """The layer a state-dict key belongs to: "head3.conv.1.weight" -> "head3.conv" (a
    ConvBNAct's conv and BatchNorm are one unit), "head3.pred.bias" -> "head3.pred"."""
    parts = key.split(".")[:-1]
    if len(parts) > 1 and parts[-1].isdigit():
        parts = parts[:-1]
    return ".".join(parts)


def _plain_metrics(metrics: dict | None) -> dict | None:
    """Scalars only (checkpoints load with weights_only=True)."""
    if metrics is None:
        return None
    return {k: v for k, v in metrics.items() if isinstance(v, (int, float, str, bool))}


# ----------------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="uavguide train", description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True, help="training dataset folder")
    p.add_argument("--out", required=True, help="run folder (last.pt, best.pt, results.csv)")
    p.add_argument("--val", help="validation dataset folder (unseen worlds)")
    p.add_argument("--config", help="TrainConfig YAML, e.g. configs/detector.yaml")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a key")
    p.add_argument("--resume", action="store_true", help="continue RUN/last.pt")
    p.add_argument("--epochs", type=int, help="override epochs (e.g. to extend a run)")
    return p


def load_data_config(root: Path) -> dict:
    path = root / "dataset.yaml"
    if not path.is_file():
        return {}
    data = yaml.safe_load(path.read_text())
    return data if isinstance(data, dict) else {}


# keys added to TrainConfig after runs were saved without them -> the value those runs
# trained with (the new default differs), so that --resume continues them exactly
ADDED_KEYS = {
    ("loss", "axis"): 0.0,  # session 15: the heading's axis term
    ("model", "head_reduce"): 0,  # session 16: the head's 1x1 reduction
}


def _added_keys_as_before(path: Path) -> list[str]:
    """``--set`` overrides giving a saved run's config the keys it predates, as it ran."""
    data = load_yaml(path)  # the config loader's reader: its errors name the file
    out = []
    for (section, key), value in ADDED_KEYS.items():
        part = data.get(section)
        if isinstance(part, dict) and key not in part:
            out.append(f"{section}.{key}={value}")
    return out


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        overrides = list(args.set) + ([f"epochs={args.epochs}"] if args.epochs else [])
        if args.resume and args.config is None and (Path(args.out) / "config.yaml").is_file():
            saved = Path(args.out) / "config.yaml"
            overrides = _added_keys_as_before(saved) + overrides
            cfg = load_config(TrainConfig, saved, overrides)
        else:
            cfg = load_config(TrainConfig, args.config, overrides)
        from uavguide.datasets.loader import DetectionDataset, collate_detection

        m = cfg.model
        kw = {"channels": m.channels, "input_size": m.input_size}
        train_set = DetectionDataset(args.data, augment=cfg.augment, seed=cfg.seed, **kw)
        val_set = DetectionDataset(args.val, augment=False, **kw) if args.val else None
        data_config = {
            "train": str(args.data),
            "val": str(args.val) if args.val else None,
            "dataset": load_data_config(Path(args.data)),
            "val_dataset": load_data_config(Path(args.val)) if args.val else None,
        }
        train(
            cfg,
            train_set,
            args.out,
            val_set=val_set,
            val_gt=Path(args.val) / "annotations.json" if args.val else None,
            data_config=data_config,
            resume=args.resume,
            collate_fn=collate_detection,
        )
    except (ConfigError, CheckpointError, OSError, NonFiniteLossError, ValueError) as e:
        print(f"uavguide train: error: {e}", file=sys.stderr)
        return 1
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
    return 0


if __name__ == "__main__":
    sys.exit(main())
