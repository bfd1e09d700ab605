"""A detector checkpoint rebuilt from an exported ONNX model, to fine-tune a shipped model.

    python -m uavguide.training.from_onnx --model models/detector.onnx --data data/val \
        --out runs/shipped.pt

The export folds each BatchNorm into its convolution (weight W' = W * g / s, bias
b' = beta - g * mu / s, with s = sqrt(var + eps)), so the ONNX file holds one (W', b') per
``ConvBNAct``. The rebuilt model takes W' as its convolution and gets BatchNorm statistics
that are those of the data: mu and var of W' x per channel over ``--data`` frames
(``calibrate``), g = s and beta = mu + b'. In eval mode the model is then exactly the ONNX
one (BN(W' x) = W' x + b'); in training mode the batch statistics are about the stored
ones, so a fine-tune starts where the model is. ``--out`` is a checkpoint that
``uavguide train --set init=PATH`` warm-starts from; the model and training configs
come from the ONNX metadata.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
from torch import nn

from uavguide.perception.detection.model import Detector, DetectorConfig, save_checkpoint
from uavguide.perception.preprocess import make_input


def _onnx_convs(path: Path):
    """(metadata dict, [(weight, bias | None)] of the Conv nodes in graph order)."""
    import onnx
    from onnx import numpy_helper

    m = onnx.load(str(path))
    meta = {p.key: p.value for p in m.metadata_props}
    inits = {i.name: numpy_helper.to_array(i) for i in m.graph.initializer}
    convs = []
    for node in m.graph.node:
        if node.op_type == "Conv":
            w = inits[node.input[1]]
            b = inits[node.input[2]] if len(node.input) > 2 else None
            convs.append((w, b))
    return meta, convs


def _convs_in_call_order(model: Detector, config: DetectorConfig) -> list[nn.Conv2d]:
    """The model's convolutions in the order a forward pass runs them (the ONNX order)."""
    order: list[nn.Conv2d] = []
    hooks = [
        m.register_forward_hook(lambda mod, _i, _o: order.append(mod))
        for m in model.modules()
        if isinstance(m, nn.Conv2d)
    ]
    w, h = config.input_size
    with torch.inference_mode():
        model.eval()(torch.zeros(1, config.in_channels, h, w))
    for hk in hooks:
        hk.remove()
    return order


def _bn_after(model: Detector) -> dict[nn.Conv2d, nn.BatchNorm2d]:
    """Each convolution followed by a BatchNorm in a ``nn.Sequential`` (ConvBNAct)."""
    pairs = {}
    for seq in model.modules():
        if isinstance(seq, nn.Sequential):
            kids = list(seq.children())
            for a, b in zip(kids, kids[1:], strict=False):
                if isinstance(a, nn.Conv2d) and isinstance(b, nn.BatchNorm2d):
                    pairs[a] = b
    return pairs


def load_folded(path: Path) -> tuple[Detector, DetectorConfig, dict, dict]:
    """The ONNX model as a ``Detector`` whose BatchNorms are the identity plus the folded
    bias (eval mode: the ONNX function); returns (model, config, bn_of_conv, metadata)."""
    meta, convs = _onnx_convs(path)
    config = DetectorConfig.from_dict(json.loads(meta["model_config"]))
    model = Detector(config)
    order = _convs_in_call_order(model, config)
    bns = _bn_after(model)
    if len(order) != len(convs):
        raise ValueError(f"{path}: {len(convs)} Conv nodes, the model has {len(order)}")
    with torch.no_grad():
        for i, (conv, (w, b)) in enumerate(zip(order, convs, strict=True)):
            if tuple(conv.weight.shape) != w.shape:
                raise ValueError(f"{path}: Conv {i} is {w.shape}, the model's {conv.weight.shape}")
            conv.weight.copy_(torch.from_numpy(np.array(w)))
            bias = torch.from_numpy(np.array(b)) if b is not None else torch.zeros(w.shape[0])
            if conv in bns:
                bn = bns[conv]
                bn.weight.fill_(1.0)
                bn.bias.copy_(bias)
                bn.running_mean.zero_()
                bn.running_var.fill_(1.0 - bn.eps)  # (x - 0) / sqrt(var + eps) = x
            else:
                conv.bias.copy_(bias)
    return model.eval(), config, bns, meta


def calibrate(model: Detector, bns: dict, batches: list[np.ndarray]) -> None:
    """Give each BatchNorm the statistics of its input (W' x) over ``batches`` ((B, C, H, W)
    float32 inputs) and fold the bias back, leaving the eval-mode function unchanged."""
    sums = {bn: [0.0, 0.0, 0] for bn in bns.values()}

    def hook(bn):
        def record(_mod, inputs, _out):
            x = inputs[0].double()  # (B, C, H, W)
            s = sums[bn]
            s[0] = s[0] + x.sum(dim=(0, 2, 3))
            s[1] = s[1] + (x * x).sum(dim=(0, 2, 3))
            s[2] += x.numel() // x.shape[1]

        return record

    hooks = [bn.register_forward_hook(hook(bn)) for bn in sums]
    with torch.inference_mode():
        for batch in batches:
            model.eval()(torch.from_numpy(batch))
    for hk in hooks:
        hk.remove()
    with torch.no_grad():
        for bn, (s1, s2, n) in sums.items():
            mu = s1 / n
            var = (s2 / n - mu * mu).clamp_min(1e-8)
            bias = bn.bias.double().clone()
            bn.running_mean.copy_(mu.float())
            bn.running_var.copy_(var.float())
            bn.weight.copy_(torch.sqrt(var + bn.eps).float())
            bn.bias.copy_((mu + bias).float())


def frames_batches(data: Path, config: DetectorConfig, n: int, batch: int = 16):
    from uavguide.training.predict import iter_dataset_frames

    xs = [make_input(r, d, config.channels, config.input_size)
          for _, r, d in iter_dataset_frames(data, limit=n)]  # fmt: skip
    if not xs:
        raise ValueError(f"{data}: no frames to calibrate on")
    return [np.stack(xs[i : i + batch]) for i in range(0, len(xs), batch)]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m uavguide.training.from_onnx", description=__doc__)
    p.add_argument("--model", required=True, help="exported detector .onnx")
    p.add_argument("--data", required=True, help="dataset folder for the BatchNorm statistics")
    p.add_argument("--out", required=True, help="checkpoint to write (.pt)")
    p.add_argument("--frames", type=int, default=128, help="frames for the statistics")
    args = p.parse_args(argv)
    try:
        model, config, bns, meta = load_folded(Path(args.model))
        batches = frames_batches(Path(args.data), config, args.frames)
        with torch.inference_mode():
            before = [o.numpy() for o in model(torch.from_numpy(batches[0]))]
        calibrate(model, bns, batches)
        with torch.inference_mode():
            after = [o.numpy() for o in model(torch.from_numpy(batches[0]))]
    except (OSError, ValueError, KeyError) as e:
        print(f"from_onnx: error: {e}", file=sys.stderr)
        return 2
    diff = max(float(np.abs(a - b).max()) for a, b in zip(before, after, strict=True))
    extra = {"epoch": int(meta.get("checkpoint_epoch", 0) or 0),
             "train_config": json.loads(meta.get("train_config", "{}") or "{}"),
             "data_config": json.loads(meta.get("dataset_config", "{}") or "{}")}  # fmt: skip
    save_checkpoint(args.out, model, config, model.state_dict(), **extra)
    print(f"{args.out}: {len(bns)} BatchNorms calibrated on {sum(map(len, batches))} frames; "
          f"eval outputs changed by at most {diff:.2e}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
