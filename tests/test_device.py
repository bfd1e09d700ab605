"""Where training runs: device and mixed-precision selection (no GPU needed: what CUDA
offers is an argument), and MixedPrecision's float32 path is plain training."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from uavguide.training.config import TrainConfig
from uavguide.training.device import MixedPrecision, resolve_amp, resolve_device

CPU, CUDA = torch.device("cpu"), torch.device("cuda", 0)


def test_auto_picks_cuda_when_available_else_cpu():
    assert resolve_device("auto", cuda_available=True) == CUDA
    assert resolve_device("auto", cuda_available=True, local_rank=3) == torch.device("cuda", 3)
    assert resolve_device("auto", cuda_available=False) == CPU
    assert resolve_device("cpu", cuda_available=True) == CPU
    assert resolve_device("cuda", cuda_available=True) == CUDA


def test_cuda_without_cuda_and_unknown_devices_are_refused():
    with pytest.raises(ValueError, match="CUDA is not available"):
        resolve_device("cuda", cuda_available=False)
    with pytest.raises(ValueError, match="not one of"):
        resolve_device("gpu", cuda_available=True)
    with pytest.raises(ValueError, match="device 'gpu'"):
        TrainConfig(device="gpu")
    with pytest.raises(ValueError, match="amp 'half'"):
        TrainConfig(amp="half")


def test_amp_is_on_only_on_cuda_by_default():
    assert resolve_amp("auto", CPU) is None  # CPU training stays float32
    assert resolve_amp("auto", CUDA, bf16_supported=True) == torch.bfloat16
    assert resolve_amp("auto", CUDA, bf16_supported=False) == torch.float16
    assert resolve_amp("off", CUDA, bf16_supported=True) is None
    assert resolve_amp("fp16", CUDA) == torch.float16
    assert resolve_amp("bf16", CPU) == torch.bfloat16  # CPU autocast, on request only
    with pytest.raises(ValueError, match="fp16 needs a CUDA device"):
        resolve_amp("fp16", CPU)
    with pytest.raises(ValueError, match="not one of"):
        resolve_amp("half", CUDA)


def _step(precision: MixedPrecision | None, seed: int = 0) -> dict:
    torch.manual_seed(seed)
    model = nn.Sequential(nn.Conv2d(1, 4, 3), nn.BatchNorm2d(4), nn.Conv2d(4, 2, 1))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2)
    x = torch.randn(2, 1, 8, 8)
    for _ in range(3):
        opt.zero_grad(set_to_none=True)
        if precision is None:  # plain float32 training
            loss = model(x).square().mean()
            loss.backward()
            nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
        else:
            (out,) = precision.forward(lambda t: (model(t),), x)
            precision.step(out.square().mean(), opt, model, grad_clip=1.0)
    return model.state_dict()


def test_float32_precision_is_exactly_plain_training():
    amp = MixedPrecision(resolve_amp("auto", CPU), CPU)
    assert amp.dtype is None and amp.scaler is None and amp.state_dict() is None
    want, got = _step(None), _step(amp)
    assert all(torch.equal(want[k], got[k]) for k in want)


def test_bf16_autocast_on_cpu_trains_with_float32_outputs_and_weights():
    amp = MixedPrecision(torch.bfloat16, CPU)
    assert amp.scaler is None  # bfloat16 has float32's range: no gradient scaling
    (out,) = amp.forward(lambda t: (nn.Conv2d(1, 2, 3)(t),), torch.randn(1, 1, 6, 6))
    assert out.dtype == torch.float32  # the loss is computed in float32
    state = _step(amp)
    assert all(v.dtype in (torch.float32, torch.int64) for v in state.values())
    assert all(torch.isfinite(v.float()).all() for v in state.values())
