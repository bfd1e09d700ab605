"""The optimiser, the learning-rate schedule and the EMA of the weights, shared by the
detector's and the road segmenter's training."""

from __future__ import annotations

import copy
import math

import torch
from torch import nn

from .device import unwrap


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


def make_optimizer(model: nn.Module, cfg) -> torch.optim.Optimizer:
    """AdamW at ``cfg.lr``; weight decay ``cfg.weight_decay`` on conv weights only (BN
    scales and biases excluded). ``cfg``: a TrainConfig or RoadTrainConfig."""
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


def make_scheduler(opt, cfg, iters_per_epoch: int):
    """Per-iteration ``lr_factor`` over ``cfg.epochs`` epochs of ``iters_per_epoch``."""
    total = cfg.epochs * iters_per_epoch
    warmup = int(round(cfg.warmup_epochs * iters_per_epoch))
    return torch.optim.lr_scheduler.LambdaLR(
        opt,
        lambda it: lr_factor(it, total, warmup, cfg.warmup_start_factor, cfg.min_lr_ratio),
    )
