"""Train the car detector: ``uavguide train --data DIR --out RUN [--val DIR] ...``.

Plain functions (torchvision references style): ``train_one_epoch(model, optimizer,
loader, device, epoch, ...)`` and ``evaluate(model, loader, device, gt, ...)``, driven by
``train(config, train_set, out_dir, ...)``; ``main(argv)`` only parses and builds the
datasets. AdamW, linear warm-up then cosine decay per iteration, EMA weights (used for
validation and export), gradient clipping, a stop with a clear message on a non-finite
loss. The recipe is ``TrainConfig`` (training/config.py, configs/detector.yaml).

Run folder: ``config.yaml`` (the TrainConfig, usable as ``--config``), ``last.pt`` after
every epoch, ``best.pt`` (best validation AP50:95 of the EMA model; without ``--val``
the latest), ``results.csv`` (one row per epoch). All written atomically
(training/checkpoint.py).

Resuming (``--resume``) continues exactly: every epoch's randomness (sampler order,
worker seeds, augmentation, the global torch/numpy/python generators) is a pure function
of (seed, epoch) (training/data.py), and last.pt holds model, EMA, optimizer and
scheduler state.

Device: ``device=auto`` trains on CUDA when torch sees a GPU, else on the CPU; on CUDA
the batches come from pinned memory with asynchronous copies, and the forward pass runs
in mixed precision (``amp``, training/device.py). On the CPU training is plain float32.

Multi-process: under ``torchrun`` (WORLD_SIZE > 1) it runs DistributedDataParallel (gloo
on CPU, nccl on GPU) with a DistributedSampler; ``batch_size`` is the global batch. Only
rank 0 evaluates and writes files.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader

from uavguide.config import ConfigError, load_config, save_yaml
from uavguide.perception.detection.decode import to_coco_results
from uavguide.perception.detection.model import CheckpointError, Detector, model_info, predict

from .checkpoint import CSV_COLUMNS, RunState, warm_start
from .config import TrainConfig
from .data import (
    cache_planes,
    collate,
    load_data_config,
    make_loader,
    make_val_loader,
    seed_epoch,
    seed_everything,
)
from .device import (
    DistInfo,
    MixedPrecision,
    available_cores,
    resolve_amp,
    setup_distributed,
    unwrap,
)
from .loss import LOSS_NAMES, compute_losses
from .metrics import AP_SCORE_THRESHOLD, load_ground_truth, score_detections
from .optim import ModelEMA, make_optimizer, make_scheduler


class NonFiniteLossError(FloatingPointError):
    """Training produced a NaN or infinite loss."""


# ----------------------------------------------------------------------------- epoch
def _check_finite(stats: torch.Tensor, epoch: int, it: int, optimizer) -> None:
    """Stop on a NaN or infinite loss; ``stats``: (6,) total and parts."""
    if torch.isfinite(stats).all():
        return
    parts = ", ".join(f"{k}={v:.4g}" for k, v in zip(LOSS_NAMES, stats[1:].tolist(), strict=True))
    raise NonFiniteLossError(
        f"non-finite loss at epoch {epoch + 1}, iteration {it + 1}: "
        f"total={stats[0].item():.4g} ({parts}); lower lr (now "
        f"{optimizer.param_groups[0]['lr']:.3g}) or grad_clip, or check the data"
    )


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
    precision: MixedPrecision | None = None,
) -> dict[str, float]:
    """One pass over ``loader``; returns the mean of each loss (all processes).
    ``precision``: the forward pass's autocast and the step (default: float32)."""
    cfg = config or TrainConfig()
    info = dist_info or DistInfo()
    amp = precision or MixedPrecision(None, device)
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
        outputs = amp.forward(model, images)
        losses = compute_losses(outputs, targets, strides, cfg.assign, cfg.loss)
        # (6,) total + parts; averaged over processes, so every rank sees the same value
        stats = torch.stack([losses["total"].detach()] + [losses[k].detach() for k in LOSS_NAMES])
        if info.enabled:
            dist.all_reduce(stats)
            stats /= info.world_size
        _check_finite(stats, epoch, it, optimizer)
        optimizer.zero_grad(set_to_none=True)
        amp.step(losses["total"], optimizer, model, cfg.grad_clip)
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
    """Detect on every image of ``loader`` (float32) and score against the COCO ``gt``
    dict (``training.metrics.score_detections``) in frame pixels."""
    model = unwrap(model)
    sizes = frame_sizes(gt)
    w_in, h_in = model.config.input_size
    results = []
    for images, targets in loader:
        images = images.to(device, non_blocking=True)
        dets = predict(model, images, AP_SCORE_THRESHOLD, nms_iou, max_detections=10)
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


# ----------------------------------------------------------------------------- driver
def _fmt_metric(m: dict | None, key: str) -> str:
    v = None if m is None else m.get(key)
    return "-" if v is None else f"{v:.4f}"


def _print_header(model, cfg: TrainConfig, n_images: int, iters: int, info, device, amp) -> None:
    mi = model_info(model, cfg.model)
    w, h = cfg.model.input_size
    precision = "float32" if amp.dtype is None else f"autocast {str(amp.dtype)[6:]}"
    print(
        f"detector: {mi['params'] / 1e6:.3f} M parameters, {mi['gflops']:.3f} GFLOPs a "
        f"{w}x{h} frame; {n_images} training images, {iters} iterations/epoch, batch "
        f"{cfg.batch_size}, {info.world_size} process(es) on {device} ({precision}), "
        f"{torch.get_num_threads()} threads",
        flush=True,
    )


def _epoch_row(epoch: int, lr: float, seconds: float, losses: dict, metrics) -> dict:
    row = {"epoch": epoch, "lr": lr, "time_s": round(seconds, 2)}
    row.update({f"train_{k}": round(v, 6) for k, v in losses.items()})
    if metrics is not None:
        row.update({k: metrics.get(k[4:]) for k in CSV_COLUMNS if k.startswith("val_")})
    return row


def _make_val(val_set, val_gt, batch: int, cfg: TrainConfig, info: DistInfo, collate_fn, pin):
    """(validation loader, COCO gt dict) on rank 0; (None, None) elsewhere or without."""
    if val_set is None:
        return None, None
    if val_gt is None:
        raise ValueError("val_set given without val_gt (COCO ground truth)")
    if not info.is_main:
        return None, None
    if not isinstance(val_gt, dict):
        val_gt = load_ground_truth(val_gt)[0]
    return make_val_loader(val_set, batch, cfg, collate_fn, pin_memory=pin), val_gt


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


def _cache(cfg: TrainConfig, train_set, val_set, info: DistInfo) -> None:
    """Fill the frame caches (``cfg.cache``) of the training and (rank 0) validation sets."""
    if not cfg.cache:
        return
    t0 = time.perf_counter()
    todo = [train_set] + ([val_set] if val_set is not None and info.is_main else [])
    cached = [cache_planes(d, cfg.num_workers) for d in todo]
    if any(cached) and info.is_main:
        print(f"cached the decoded frames in {time.perf_counter() - t0:.1f} s", flush=True)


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
    on_cuda = device.type == "cuda"
    if on_cuda:
        torch.backends.cudnn.benchmark = True  # one input size: pick the fastest kernels once
    amp = MixedPrecision(resolve_amp(cfg.amp, device), device)
    torch.set_num_threads(cfg.threads or max(1, available_cores() // info.world_size))
    _cache(cfg, train_set, val_set, info)
    seed_everything(cfg.seed)  # the same initial weights on every process
    model = new_model(cfg, resume, info).to(device)
    per_rank_batch = max(1, cfg.batch_size // info.world_size)
    loader = make_loader(train_set, per_rank_batch, True, cfg, info, collate_fn, on_cuda)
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
        amp,
    )
    if resume:
        state.restore(out / "last.pt", cfg)
    elif (out / "last.pt").exists():
        raise FileExistsError(f"{out / 'last.pt'} exists: pass --resume or choose another --out")
    if info.is_main:
        out.mkdir(parents=True, exist_ok=True)
        save_yaml(out / "config.yaml", cfg)
        _print_header(model, cfg, len(train_set), iters, info, device, amp)
    ddp_model = model
    if info.enabled:
        ids = [device.index] if on_cuda else None
        ddp_model = nn.parallel.DistributedDataParallel(model, device_ids=ids)
    val_loader, val_gt = _make_val(val_set, val_gt, per_rank_batch, cfg, info, collate_fn, on_cuda)
    state.has_val = val_loader is not None

    summary: dict = {}
    for epoch in range(state.epoch, cfg.epochs):
        t0 = time.perf_counter()
        seed_epoch(loader, train_set, cfg.seed, epoch)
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
            precision=amp,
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


def new_model(cfg: TrainConfig, resume: bool, info: DistInfo) -> nn.Module:
    """The run's model: fresh (seeded) weights, or those of ``cfg.init`` (a new run only:
    a resumed one loads its own checkpoint after)."""
    model = Detector(cfg.model)
    if cfg.init and not resume:
        n = warm_start(model, cfg.model, cfg.init, partial=cfg.init_partial)
        if info.is_main:
            total = len(model.state_dict())
            print(f"warm start from {cfg.init}: {n} of {total} tensors", flush=True)
    return model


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


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        overrides = list(args.set) + ([] if args.epochs is None else [f"epochs={args.epochs}"])
        saved = Path(args.out) / "config.yaml"
        if args.resume and args.config is None and saved.is_file():
            cfg = load_config(TrainConfig, saved, overrides)  # the run's own recipe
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
    except (ConfigError, CheckpointError, ValueError) as e:  # the command is wrong: exit 2
        print(f"uavguide train: error: {e}", file=sys.stderr)
        return 2
    except (OSError, NonFiniteLossError) as e:  # the run failed: exit 1
        print(f"uavguide train: error: {e}", file=sys.stderr)
        return 1
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
    return 0


if __name__ == "__main__":
    sys.exit(main())
