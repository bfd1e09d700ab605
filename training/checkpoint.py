"""The detector run's files: ``RunState`` (what last.pt saves and ``--resume`` restores),
``results.csv``, and the warm start of a new run from another checkpoint.

Checkpoints hold plain tensors and scalars only, so they load with
``torch.load(weights_only=True)`` (``perception.detection.model.load_checkpoint``).
"""

from __future__ import annotations

import csv
import os
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn

from uavguide.config import ConfigError, atomic_write_csv, to_dict
from uavguide.perception.detection.model import (
    CheckpointError,
    DetectorConfig,
    clean_state_dict,
    load_checkpoint,
    save_checkpoint,
)
from uavguide.perception.preprocess import CHANNELS

from .config import TrainConfig
from .device import MixedPrecision
from .loss import LOSS_NAMES
from .optim import ModelEMA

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


@dataclass
class RunState:
    """What last.pt restores: everything that evolves during training."""

    model: nn.Module
    ema: ModelEMA
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    precision: MixedPrecision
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
        self.precision.load_state_dict(ckpt.get("grad_scaler"))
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
        scaler = self.precision.state_dict()
        if scaler is not None:  # float16 training only
            extra["grad_scaler"] = scaler
        ema_state = self.ema.module.state_dict()
        save_checkpoint(out / "last.pt", self.model, cfg.model, ema_state, **extra)
        if improved:
            save_checkpoint(out / "best.pt", self.model, cfg.model, ema_state, **extra)
        write_results(out / "results.csv", self.rows)


def _plain_metrics(metrics: dict | None) -> dict | None:
    """Scalars only (checkpoints load with weights_only=True)."""
    if metrics is None:
        return None
    return {k: v for k, v in metrics.items() if isinstance(v, (int, float, str, bool))}


def warm_start(
    model: nn.Module, config: DetectorConfig, path: str | os.PathLike, partial: bool = False
) -> int:
    """Load the weights of checkpoint ``path`` (EMA if stored) into ``model`` (built from
    ``config``); returns the number of tensors loaded. The two must have the same layout
    except the stem's input channels, which are matched by name: a channel the checkpoint
    lacks gets zero weights. A clear CheckpointError otherwise, unless ``partial``: then
    each layer with a tensor that differs (name or shape; a conv with its BatchNorm) keeps
    the model's fresh weights, and the count says how many tensors were loaded."""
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
