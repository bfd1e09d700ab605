"""Where training runs: the device, the torchrun processes, the arithmetic precision.

``resolve_device`` and ``resolve_amp`` are pure selection logic (what CUDA offers is an
argument, so it is testable without a GPU); ``setup_distributed`` joins a torchrun
process group; ``MixedPrecision`` runs the forward pass under ``torch.autocast`` and the
backward pass through a ``GradScaler`` (fp16) or plainly (float32, bf16).
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn

from .config import AMP_MODES, DEVICES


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


def resolve_device(
    preference: str, cuda_available: bool | None = None, local_rank: int = 0
) -> torch.device:
    """``"auto"``: CUDA device ``local_rank`` when CUDA is available, else the CPU;
    ``"cpu"``; ``"cuda"`` (an error without CUDA). ``cuda_available`` defaults to
    ``torch.cuda.is_available()``."""
    if preference not in DEVICES:
        raise ValueError(f"device {preference!r} is not one of {list(DEVICES)}")
    if cuda_available is None:
        cuda_available = torch.cuda.is_available()
    if preference == "cpu" or (preference == "auto" and not cuda_available):
        return torch.device("cpu")
    if not cuda_available:
        raise ValueError("device=cuda, but CUDA is not available: use device=auto or cpu")
    return torch.device("cuda", local_rank)


def resolve_amp(
    mode: str, device: torch.device, bf16_supported: bool | None = None
) -> torch.dtype | None:
    """The autocast dtype of the forward pass, None for float32. ``"auto"``: bfloat16 on
    a CUDA device that supports it, float16 on one that does not, None on the CPU (CPU
    training stays exact float32); ``"off"``; ``"bf16"`` (CUDA or CPU); ``"fp16"``
    (CUDA only). ``bf16_supported`` defaults to ``torch.cuda.is_bf16_supported()``."""
    if mode not in AMP_MODES:
        raise ValueError(f"amp {mode!r} is not one of {list(AMP_MODES)}")
    on_cuda = device.type == "cuda"
    if mode == "off" or (mode == "auto" and not on_cuda):
        return None
    if mode == "fp16" and not on_cuda:
        raise ValueError("amp=fp16 needs a CUDA device: use amp=bf16 or off on the CPU")
    if mode == "auto":
        if bf16_supported is None:
            bf16_supported = torch.cuda.is_bf16_supported()
        mode = "bf16" if bf16_supported else "fp16"
    return torch.bfloat16 if mode == "bf16" else torch.float16


class MixedPrecision:
    """The forward pass in ``dtype`` (None: float32) and the optimiser step; float16
    gradients go through a ``GradScaler`` (bfloat16 has float32's range and needs none).
    With ``dtype`` None both are exactly plain float32 training."""

    def __init__(self, dtype: torch.dtype | None, device: torch.device):
        self.dtype, self.device_type = dtype, device.type
        fp16 = dtype == torch.float16
        self.scaler = torch.amp.GradScaler(device.type) if fp16 else None

    def autocast(self):
        if self.dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(self.device_type, dtype=self.dtype)

    def forward(self, model: nn.Module, images: torch.Tensor):
        """The model's raw outputs, as float32 (the loss is computed in float32)."""
        with self.autocast():
            outputs = model(images)
        if self.dtype is None:
            return outputs
        return [o.float() for o in outputs]

    def step(self, loss: torch.Tensor, optimizer, model: nn.Module, grad_clip: float) -> None:
        """Backward, clip the gradient norm to ``grad_clip`` (0: no clipping), step."""
        if self.scaler is None:
            loss.backward()
            if grad_clip > 0:
                nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
            optimizer.step()
            return
        self.scaler.scale(loss).backward()
        if grad_clip > 0:
            self.scaler.unscale_(optimizer)  # clip the true gradients
            nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
        self.scaler.step(optimizer)  # skipped where a gradient is not finite
        self.scaler.update()

    def state_dict(self) -> dict | None:
        return None if self.scaler is None else self.scaler.state_dict()

    def load_state_dict(self, state: dict | None) -> None:
        if self.scaler is not None and state:
            self.scaler.load_state_dict(state)


def setup_distributed(device_pref: str) -> tuple[DistInfo, torch.device]:
    """Join the torchrun process group when WORLD_SIZE > 1 (nccl on CUDA, gloo on the
    CPU); pick the device (``resolve_device``)."""
    info = DistInfo(
        rank=int(os.environ.get("RANK", 0)),
        world_size=int(os.environ.get("WORLD_SIZE", 1)),
        local_rank=int(os.environ.get("LOCAL_RANK", 0)),
    )
    device = resolve_device(device_pref, local_rank=info.local_rank)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if info.enabled and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return info, device


def available_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def unwrap(model: nn.Module) -> nn.Module:
    """The model inside a DistributedDataParallel wrapper (or the model itself)."""
    return model.module if hasattr(model, "module") else model
