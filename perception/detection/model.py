"""Compact anchor-free car detector (YOLO-tiny style) and its checkpoints.

The network computes layers only: raw outputs at strides 8 and 16, each
``(B, 9, H / s, W / s)`` with the channel layout ``perception.detection.decode.OUTPUT_CHANNELS``.
Label assignment, losses (``training/``) and decoding (``perception/detection/decode.py``) are
separate functions. Only ops that export cleanly to ONNX: Conv-BN-LeakyReLU, channel
split, concat, max-pool (also stride-1 5x5 in SPPF), nearest upsample.

Checkpoints are plain dicts (``torch.load(weights_only=True)`` safe) that hold the model
config, so ``build_from_checkpoint`` rebuilds the network from the file alone.
"""

from __future__ import annotations

import dataclasses
import io
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from uavguide.config import atomic_write_bytes

from .decode import NUM_OUTPUTS, Detections, decode

CHANNELS_IN = {"depth": 1, "rgb": 3, "rgbd": 4}
CHECKPOINT_FORMAT = "uavguide-detector"
CHECKPOINT_VERSION = 1


class CheckpointError(RuntimeError):
    """A checkpoint file is missing, unreadable or not a detector checkpoint."""


@dataclass(frozen=True)
class DetectorConfig:
    channels: str = "rgbd"  # "depth" | "rgb" | "rgbd" (perception.preprocess.make_input)
    input_size: tuple[int, int] = (320, 240)  # (W, H) [px]
    strides: tuple[int, ...] = (8, 16)
    # 0.25: 0.14 M parameters, 0.2 GFLOPs at 320x240 (~2 ms a frame in ONNX Runtime, 1
    # thread), and fast enough to train on 2 CPU cores; 0.5 is ~4x the compute
    width_mult: float = 0.25  # scales stage_channels
    depth_mult: float = 1.0  # scales the inner 3x3 convs of each CSP block (2 at 1.0)
    stage_channels: tuple[int, int, int, int] = (32, 64, 128, 256)  # at width_mult 1.0
    head_channels: int = 32
    # > 0: each head's 3x3 conv reads a 1x1 conv's head_reduce channels instead of the
    # neck's (80 at P3 for width 0.25); 0: the 3x3 reads the neck directly
    head_reduce: int = 0
    leaky_slope: float = 0.1
    prior_prob: float = 0.01  # initial objectness probability (bias init)

    def __post_init__(self):
        if self.channels not in CHANNELS_IN:
            raise ValueError(f"channels {self.channels!r} is not one of {list(CHANNELS_IN)}")
        if tuple(self.strides) != (8, 16):
            raise ValueError(f"strides must be (8, 16) for this architecture, got {self.strides}")
        w, h = self.input_size
        if w % 16 or h % 16 or w <= 0 or h <= 0:
            raise ValueError(f"input_size {self.input_size} must be positive multiples of 16")
        if self.width_mult <= 0 or self.depth_mult <= 0:
            raise ValueError("width_mult and depth_mult must be positive")
        if self.head_channels <= 0 or self.head_reduce < 0:
            raise ValueError(
                f"head_channels must be positive and head_reduce >= 0, got "
                f"{self.head_channels} and {self.head_reduce}"
            )

    @property
    def in_channels(self) -> int:
        return CHANNELS_IN[self.channels]

    def to_dict(self) -> dict:
        """Plain data (lists, not tuples) for checkpoints and YAML."""
        return {
            k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()
        }

    @classmethod
    def from_dict(cls, data: dict) -> DetectorConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown DetectorConfig key {unknown[0]!r}; valid: {sorted(names)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


def _scaled(c: int, mult: float) -> int:
    """Channel count scaled and rounded to a multiple of 8 (even, so halves split)."""
    return max(8, int(round(c * mult / 8)) * 8)


class ConvBNAct(nn.Sequential):
    """Conv (no bias) -> BatchNorm -> LeakyReLU; (B, c_in, H, W) -> (B, c_out, H/s, W/s)."""

    def __init__(self, c_in: int, c_out: int, k: int = 3, s: int = 1, slope: float = 0.1):
        super().__init__(
            nn.Conv2d(c_in, c_out, k, s, k // 2, bias=False),
            nn.BatchNorm2d(c_out),
            nn.LeakyReLU(slope, inplace=True),
        )


class CSPTiny(nn.Module):
    """YOLOv4-tiny CSP block: 3x3 conv (c), split off one half, ``n`` 3x3 convs on it,
    concat their outputs, 1x1 conv back to c, concat with the full 3x3 output.
    (B, c_in, H, W) -> (B, 2c, H, W)."""

    def __init__(self, c_in: int, c: int, n: int = 2, slope: float = 0.1):
        super().__init__()
        self.half = c // 2
        self.conv = ConvBNAct(c_in, c, 3, slope=slope)
        self.inner = nn.ModuleList(
            ConvBNAct(self.half, self.half, 3, slope=slope) for _ in range(n)
        )
        self.fuse = ConvBNAct(self.half * n, c, 1, slope=slope)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x0 = self.conv(x)  # (B, c, H, W)
        y = x0[:, self.half :]  # (B, c/2, H, W); ONNX Slice
        outs = []
        for m in self.inner:
            y = m(y)
            outs.append(y)
        y = self.fuse(torch.cat(outs, 1))  # (B, c, H, W)
        return torch.cat([x0, y], 1)  # (B, 2c, H, W)


class SPPF(nn.Module):
    """YOLOv5's fast spatial pyramid pooling: 1x1 conv, three chained 5x5 max-pools (stride
    1), concat, 1x1 conv. Widens the receptive field of the stride-16 level cheaply, for the
    largest cars (~150 px). (B, c_in, H, W) -> (B, c_out, H, W)."""

    def __init__(self, c_in: int, c_out: int, slope: float = 0.1):
        super().__init__()
        c = c_in // 4
        self.reduce = ConvBNAct(c_in, c, 1, slope=slope)
        self.pool = nn.MaxPool2d(5, 1, 2)
        self.fuse = ConvBNAct(4 * c, c_out, 1, slope=slope)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.reduce(x)
        y1 = self.pool(x)
        y2 = self.pool(y1)
        return self.fuse(torch.cat([x, y1, y2, self.pool(y2)], 1))


class Head(nn.Module):
    """[1x1 conv to ``reduce`` channels,] 3x3 conv, then a 1x1 predictor:
    (B, c_in, H, W) -> (B, 9, H, W) raw outputs."""

    def __init__(self, c_in: int, c_mid: int, prior_prob: float, slope: float, reduce: int = 0):
        super().__init__()
        self.reduce = ConvBNAct(c_in, reduce, 1, slope=slope) if reduce else nn.Identity()
        self.conv = ConvBNAct(reduce or c_in, c_mid, 3, slope=slope)
        self.pred = nn.Conv2d(c_mid, NUM_OUTPUTS, 1)
        nn.init.normal_(self.pred.weight, std=0.01)
        nn.init.zeros_(self.pred.bias)
        with torch.no_grad():
            self.pred.bias[0] = -float(np.log((1.0 - prior_prob) / prior_prob))
            self.pred.bias[6] = 1.0  # cos: a defined heading direction at the start

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.pred(self.conv(self.reduce(x)))


class Detector(nn.Module):
    """(B, C, H, W) input -> (P3 (B, 9, H/8, W/8), P4 (B, 9, H/16, W/16)) raw outputs."""

    def __init__(self, config: DetectorConfig = DetectorConfig()):
        super().__init__()
        self.config = config
        c0, c1, c2, c3 = (_scaled(c, config.width_mult) for c in config.stage_channels)
        n = max(1, int(round(2 * config.depth_mult)))
        a = config.leaky_slope
        hc = config.head_channels
        self.stem = nn.Sequential(
            ConvBNAct(config.in_channels, c0, 3, 2, a),  # /2
            ConvBNAct(c0, c1, 3, 2, a),  # /4
        )
        self.stage1 = CSPTiny(c1, c1, n, a)  # /4 -> 2 c1
        self.stage2 = CSPTiny(2 * c1, c2, n, a)  # /8 -> 2 c2 (P3)
        self.stage3 = CSPTiny(2 * c2, c3, n, a)  # /16 -> 2 c3
        self.pool = nn.MaxPool2d(2, 2)
        self.sppf = SPPF(2 * c3, c3, a)  # P4 feature
        self.reduce4 = ConvBNAct(c3, c2 // 2, 1, slope=a)  # to be upsampled onto P3
        self.up = nn.Upsample(scale_factor=2, mode="nearest")
        hr = config.head_reduce
        self.head3 = Head(2 * c2 + c2 // 2, hc, config.prior_prob, a, hr)
        self.head4 = Head(c3, hc, config.prior_prob, a, hr)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.stem(x)  # (B, c1, H/4, W/4)
        x = self.pool(self.stage1(x))  # (B, 2 c1, H/8, W/8)
        p3 = self.stage2(x)  # (B, 2 c2, H/8, W/8)
        p4 = self.sppf(self.stage3(self.pool(p3)))  # (B, c3, H/16, W/16)
        p3 = torch.cat([p3, self.up(self.reduce4(p4))], 1)  # (B, 2 c2 + c2/2, H/8, W/8)
        return self.head3(p3), self.head4(p4)


def model_info(model: nn.Module, config: DetectorConfig) -> dict:
    """Parameter count and GFLOPs (FlopCounterMode: 2 per multiply-add) of one frame."""
    from torch.utils.flop_counter import FlopCounterMode

    params = sum(p.numel() for p in model.parameters())
    w, h = config.input_size
    was_training = model.training
    model.eval()
    x = torch.zeros(1, config.in_channels, h, w, device=next(model.parameters()).device)
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        model(x)
    model.train(was_training)
    return {"params": int(params), "gflops": counter.get_total_flops() / 1e9}


@torch.no_grad()
def predict(
    model: Detector,
    images: torch.Tensor,
    score_threshold: float = 0.3,
    nms_iou: float = 0.5,
    max_detections: int = 10,
) -> list[Detections]:
    """(B, C, H, W) preprocessed inputs -> one ``Detections`` per image [input px]."""
    was_training = model.training
    model.eval()
    try:
        device = next(model.parameters()).device
        outputs = model(images.to(device))
    finally:
        model.train(was_training)
    strides = getattr(model, "config", DetectorConfig()).strides
    return decode(
        [o.float().cpu().numpy() for o in outputs],
        strides,
        score_threshold=score_threshold,
        nms_iou=nms_iou,
        max_detections=max_detections,
    )


def clean_state_dict(state: dict) -> dict:
    """Strip DDP/compile prefixes ("module.", "_orig_mod.") so any wrapper's state loads."""
    out = {}
    for k, v in state.items():
        for prefix in ("module.", "_orig_mod."):
            while k.startswith(prefix):
                k = k[len(prefix) :]
        out[k] = v
    return out


def save_checkpoint(
    path: str | os.PathLike,
    model: nn.Module,
    config: DetectorConfig,
    ema_state: dict | None = None,
    **extra: Any,
) -> None:
    """Write a checkpoint atomically (temp file + os.replace).

    ``extra`` must be plain data or tensors (optimizer/scheduler state dicts, epoch,
    train and data configs as dicts) so that ``weights_only=True`` loading works.
    """
    path = Path(path)
    ckpt = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "model_config": config.to_dict(),
        "model": clean_state_dict(model.state_dict()),
        "ema": clean_state_dict(ema_state) if ema_state is not None else None,
        **extra,
    }
    write_checkpoint_file(path, ckpt)


def write_checkpoint_file(path: str | os.PathLike, ckpt: dict) -> None:
    """``torch.save`` a checkpoint dict atomically (temp file in the same folder, then
    ``os.replace``): readers see the old file or the new, never half of one."""
    buf = io.BytesIO()
    torch.save(ckpt, buf)
    atomic_write_bytes(path, buf.getvalue())


def read_checkpoint_file(
    path: str | os.PathLike,
    fmt: str,
    what: str,
    required: tuple[str, ...] = ("model_config", "model"),
    map_location: str | torch.device = "cpu",
) -> dict:
    """Load a checkpoint dict with ``weights_only=True``: a clear CheckpointError when the
    file is missing, unreadable, not of format ``fmt`` (``what`` names it) or lacks a key."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # truncated, not a torch file, unsafe pickle ...
        raise CheckpointError(f"checkpoint {path} is corrupt or unreadable: {e}") from e
    if not isinstance(ckpt, dict) or ckpt.get("format") != fmt:
        raise CheckpointError(f"{path} is not a uavguide {what} checkpoint")
    for key in required:
        if key not in ckpt:
            raise CheckpointError(f"checkpoint {path} lacks {key!r}")
    return ckpt


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict:
    """Load a detector checkpoint (``weights_only=True``); clear errors on bad files."""
    return read_checkpoint_file(path, CHECKPOINT_FORMAT, "detector", map_location=map_location)


def build_from_checkpoint(
    path: str | os.PathLike, use_ema: bool = True, map_location: str | torch.device = "cpu"
) -> tuple[Detector, DetectorConfig]:
    """Rebuild the detector from a checkpoint alone, in eval mode (EMA weights if stored)."""
    ckpt = load_checkpoint(path, map_location)
    try:
        config = DetectorConfig.from_dict(ckpt["model_config"])
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"checkpoint {path}: bad model_config: {e}") from e
    model = Detector(config)
    state = ckpt["ema"] if use_ema and ckpt.get("ema") is not None else ckpt["model"]
    try:
        model.load_state_dict(clean_state_dict(state))
    except RuntimeError as e:
        raise CheckpointError(f"checkpoint {path}: weights do not fit the model: {e}") from e
    model.eval()
    return model.to(map_location), config
