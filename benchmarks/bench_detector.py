"""Detector speed: ONNX Runtime (1 thread) vs PyTorch eager (1 thread), seed baselines.

Rows (median ms a frame over repeated runs on the same frames):
- ``onnxruntime`` / ``pytorch eager``: the network alone, batch 1 at the model's input size;
- ``onnxruntime end-to-end``: preprocess (height map, resize) + network + decode, frame in,
  detections in frame pixels out (what the following loop pays);
- ``seed-contour`` and ``seed-yolo-contour`` (the latter includes the learned detector).

``run(model_path=None, frames=None)``: ``model_path`` is an ``.onnx`` (PyTorch runs the same
architecture rebuilt from its metadata) or a ``.pt`` checkpoint (exported to a temporary
ONNX first); by default ``models/detector.onnx`` if it exists, else a freshly initialised
network of the default recipe (speed does not depend on the weights). ``frames``: (rgb,
depth) pairs or a dataset folder; by default ``rendered_frames``: 8 frames of world1 at
640x480 rendered as the dataset's are, each with the car in view. The end-to-end row says
on how many frames the detector found a car: refinement runs per detection, so its time
means little on frames where nothing is found (the shipped model finds the box-shaped car
of ``synthetic_frames`` on 1 frame of 8, so those frames time little refinement).
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np

from benchmarks.timing import call_times

NOTE = (
    "1 intra-op thread for both runtimes (the deployed setting); the network alone at the "
    "model's input size, batch 1; 'end-to-end' adds preprocessing, decode and the refinement "
    "from depth at 640x480. Frames: 8 of world1 rendered as the dataset's (cars_found: on how "
    "many the detector found the car)."
)


def synthetic_frames(n: int = 8, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """(rgb, depth) 640x480: flat snow 17-19 m below, one dark 4.5 x 1.8 x 1.5 m box."""
    import cv2

    rng = np.random.default_rng(seed)
    frames = []
    for _ in range(n):
        ground = float(rng.uniform(17.0, 19.0))  # [m]
        px_per_m = 554.25 / (ground - 1.5)
        rect = (
            (rng.uniform(160, 480), rng.uniform(120, 360)),
            (4.5 * px_per_m, 1.8 * px_per_m),
            rng.uniform(-180, 180),
        )
        poly = np.round(cv2.boxPoints(rect)).astype(np.int32)
        depth = np.full((480, 640), ground, np.float32)
        rgb = np.full((480, 640, 3), 236, np.uint8)
        cv2.fillPoly(depth, [poly], ground - 1.5)
        cv2.fillPoly(rgb, [poly], (50, 60, 140))
        depth += rng.normal(0, 0.01, depth.shape).astype(np.float32)
        frames.append((rgb, depth))
    return frames


def rendered_frames(n: int = 8, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """(rgb, depth) of ``n`` frames of world1 at 640x480 rendered as the dataset generator
    renders them (``datasets.generate.FrameRenderer``; both looks, noise), each with the
    car in view and not cut by the border."""
    from uavguide.datasets.generate import DatasetConfig, FrameRenderer

    cfg = DatasetConfig(width=640, height=480, worlds=("world1",), negative_share=0.0,
                        border_cut_share=0.0)  # fmt: skip
    renderer = FrameRenderer(cfg, seed, "test", Path("."), key="")
    return [(f.rgb, f.depth) for f, *_ in (renderer.render(i) for i in range(n))]


def _time_ms(fn, items, reps: int, warmup: int = 3) -> float:
    """Median ms per call of ``fn(item)``, cycling through ``items``."""
    return 1000.0 * float(np.median(call_times(fn, items, reps, warmup)))


def _models(model_path, tmp: Path):
    """(onnx path, torch module, config, where the model came from)."""
    import torch

    from uavguide.perception.detection.model import (
        Detector,
        DetectorConfig,
        build_from_checkpoint,
        save_checkpoint,
    )
    from uavguide.training.export import export_onnx

    if model_path is None:
        default = Path(__file__).resolve().parent.parent / "models" / "detector.onnx"
        model_path = default if default.is_file() else None
    if model_path is not None and Path(model_path).suffix == ".onnx":
        from uavguide.perception.detection.runtime import OnnxDetector

        meta = OnnxDetector(model_path).metadata
        config = DetectorConfig.from_dict(meta["model_config"])
        return Path(model_path), Detector(config).eval(), config, str(model_path)
    if model_path is None:  # no trained model yet: the recipe's architecture, fresh weights
        from uavguide.training.config import TrainConfig

        torch.manual_seed(0)
        config = TrainConfig().model
        ckpt = tmp / "fresh.pt"
        save_checkpoint(ckpt, Detector(config).eval(), config)
        source = "fresh network of the default recipe (random weights)"
    else:
        ckpt, source = Path(model_path), str(model_path)
    model, config = build_from_checkpoint(ckpt)
    onnx_path = tmp / "detector.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        export_onnx(ckpt, onnx_path, frames=synthetic_frames(2))
    return onnx_path, model, config, source


def run(model_path=None, frames=None, quick: bool = False) -> list[dict]:
    import torch

    from uavguide.perception.detection.factory import SeedContourDetector, SeedYoloContourDetector
    from uavguide.perception.detection.runtime import OnnxDetector
    from uavguide.perception.preprocess import make_input
    from uavguide.training.predict import iter_dataset_frames

    reps = 30 if quick else 200
    if frames is None:
        frames = rendered_frames()
    elif isinstance(frames, (str, Path)):
        frames = [(r, d) for _, r, d in iter_dataset_frames(frames, limit=8)]
    threads_before = torch.get_num_threads()
    torch.set_num_threads(1)
    rows = []
    try:
        with tempfile.TemporaryDirectory() as tmp:
            onnx_path, model, config, source = _models(model_path, Path(tmp))
            det = OnnxDetector(onnx_path, threads=1)
            w, h = config.input_size
            inputs = [make_input(r, d, config.channels, config.input_size)[None] for r, d in frames]
            ort_ms = _time_ms(det.run_raw, inputs, reps)
            tensors = [torch.from_numpy(x) for x in inputs]

            def eager(x):
                with torch.inference_mode():
                    model(x)

            torch_ms = _time_ms(eager, tensors, reps)
            e2e_ms = _time_ms(lambda f: det.detect(rgb=f[0], depth=f[1]), frames, reps)
            found = sum(len(det.detect(rgb=r, depth=d)) > 0 for r, d in frames)
            pre_ms = _time_ms(
                lambda f: make_input(f[0], f[1], config.channels, config.input_size), frames, reps
            )
            size = f"{w}x{h}x{config.in_channels}"
            rows.append(
                {
                    "method": "onnxruntime (network)",
                    "input": size,
                    "ms_per_frame": ort_ms,
                    "vs_eager": torch_ms / ort_ms,
                    "model": source,
                }
            )
            rows.append(
                {
                    "method": "pytorch eager (network)",
                    "input": size,
                    "ms_per_frame": torch_ms,
                    "vs_eager": 1.0,
                    "model": source,
                }
            )
            rows.append(
                {
                    "method": "preprocess (height map + resize)",
                    "input": "640x480",
                    "ms_per_frame": pre_ms,
                    "vs_eager": math.nan,
                    "model": "",
                }
            )
            rows.append(
                {
                    "method": "onnxruntime end-to-end",
                    "input": "640x480",
                    "ms_per_frame": e2e_ms,
                    "vs_eager": math.nan,
                    "model": source,
                    "cars_found": f"{found} of {len(frames)}",
                }
            )
            seed = SeedContourDetector()
            rows.append(
                {
                    "method": "seed-contour",
                    "input": "640x480 rgb",
                    "ms_per_frame": _time_ms(lambda f: seed.detect(rgb=f[0]), frames, reps),
                    "vs_eager": math.nan,
                    "model": "(none)",
                }
            )
            yolo = SeedYoloContourDetector(det)
            yolo_ms = _time_ms(lambda f: yolo.detect(rgb=f[0], depth=f[1]), frames, reps)
            rows.append(
                {
                    "method": "seed-yolo-contour",
                    "input": "640x480 rgb + model input",
                    "ms_per_frame": yolo_ms,
                    "vs_eager": math.nan,
                    "model": source,
                }
            )
    finally:
        torch.set_num_threads(threads_before)
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", help=".onnx or .pt (default models/detector.onnx or a fresh net)")
    p.add_argument("--data", help="dataset folder for the frames (default: rendered_frames)")
    p.add_argument("--quick", action="store_true")
    args = p.parse_args(argv)
    rows = run(model_path=args.model, frames=args.data, quick=args.quick)
    for r in rows:
        extra = f"  ({r['vs_eager']:.2f}x eager)" if not math.isnan(r["vs_eager"]) else ""
        print(f"{r['method']:<34} {r['input']:<26} {r['ms_per_frame']:8.2f} ms{extra}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
