"""Export a detector checkpoint to a self-describing ONNX file, verified against PyTorch.

``uavguide export --checkpoint RUN/best.pt --out models/detector.onnx [--data DIR]``

1. Rebuild the network from the checkpoint alone (EMA weights, eval mode).
2. ``torch.onnx.export`` (TorchScript exporter first: a small, clean Conv/Concat graph;
   the dynamo exporter if that fails), opset 17, input "images" (B, C, H, W) with a
   dynamic batch axis, one output per stride ("p8", "p16").
3. Write metadata_props (JSON strings, keys in ``perception.onnx_runtime``): layout,
   channels, input size, preprocessing, strides, classes, output layout, decode
   defaults and the model / training / dataset configs; ``onnx.checker``.
4. Parity on real frames (``--data``, else the dataset the checkpoint was trained on,
   else freshly rendered frames): ONNX Runtime vs PyTorch raw outputs to ``atol`` (max
   abs) and decoded detections identical (count, boxes within ``box_tol`` px).

Only when every check passes is the temp file moved onto ``--out``; a failed export
leaves no model file behind.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

from uavguide.config import FILE_MODE
from uavguide.perception.detection import runtime as ort_meta
from uavguide.perception.detection.decode import (
    OUTPUT_CHANNELS,
    decode,
    decode_dense,
    flatten_outputs,
)
from uavguide.perception.preprocess import PREPROCESS_META, make_input, resize_to_input

OPSET = 17
ATOL = 1e-4  # max abs difference of raw outputs, ORT vs PyTorch
BOX_TOL_PX = 1e-3  # [input px] decoded boxes, ORT vs PyTorch
CLASS_NAMES = ["ugv"]


class ExportError(RuntimeError):
    """The export or its verification failed; no model file was written."""


def output_names(strides) -> list[str]:
    return [f"p{int(s)}" for s in strides]


def _torch_export(model, config, path: Path, spatial_multiple: int | None = None) -> str:
    """Write the bare graph to ``path``; returns which exporter made it.

    ``spatial_multiple`` (the largest stride) also makes H and W dynamic: the graph then
    runs on any input whose sides are multiples of it (windows of a frame at the
    training scale); None keeps them fixed at ``config.input_size``."""
    import torch

    w, h = config.input_size
    dummy = torch.zeros(1, config.in_channels, h, w)
    names = output_names(config.strides)
    spatial = spatial_multiple is not None
    errors = []
    for dynamo in (False, True):
        kwargs = {
            "input_names": [ort_meta.INPUT_NAME],
            "output_names": names,
            "opset_version": OPSET,
            "dynamo": dynamo,
        }
        if dynamo:
            shape = {0: torch.export.Dim("batch")}
            if spatial:
                m = int(spatial_multiple)
                shape[2] = m * torch.export.Dim("h_blocks", min=1, max=4096 // m)
                shape[3] = m * torch.export.Dim("w_blocks", min=1, max=4096 // m)
            kwargs["dynamic_shapes"] = (shape,)
        else:
            axes = {ort_meta.INPUT_NAME: {0: "batch"}}
            if spatial:
                axes[ort_meta.INPUT_NAME].update({2: "height", 3: "width"})
            for n, s in zip(names, config.strides, strict=True):
                axes[n] = {0: "batch"}
                if spatial:
                    axes[n].update({2: f"height/{s}", 3: f"width/{s}"})
            kwargs["dynamic_axes"] = axes
            kwargs["do_constant_folding"] = True  # folds BatchNorm into the convs
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)  # TorchScript exporter
                torch.onnx.export(model, (dummy,), str(path), **kwargs)
            return "dynamo" if dynamo else "torchscript"
        except Exception as e:  # try the other exporter, then report both
            errors.append(f"{'dynamo' if dynamo else 'torchscript'}: {e}")
    raise ExportError("torch.onnx.export failed: " + " | ".join(errors))


def build_metadata(ckpt: dict, config, decode_params: dict) -> dict:
    """metadata_props of the export (values are plain data; written as JSON strings)."""
    w, h = config.input_size
    return {
        ort_meta.META_FORMAT: ort_meta.MODEL_FORMAT,
        ort_meta.META_VERSION: ort_meta.MODEL_FORMAT_VERSION,
        ort_meta.META_INPUT_NAME: ort_meta.INPUT_NAME,
        ort_meta.META_INPUT_LAYOUT: "NCHW",
        ort_meta.META_CHANNELS: config.channels,
        ort_meta.META_IN_CHANNELS: config.in_channels,
        ort_meta.META_INPUT_SIZE: [int(w), int(h)],
        ort_meta.META_WINDOW_MULTIPLE: int(max(config.strides)),
        ort_meta.META_PREPROCESS: PREPROCESS_META,
        ort_meta.META_STRIDES: [int(s) for s in config.strides],
        ort_meta.META_OUTPUT_NAMES: output_names(config.strides),
        ort_meta.META_OUTPUT_LAYOUT: {
            "shape": "(B, 9, H / s, W / s) per stride s, float32, raw (before decode)",
            "channels": list(OUTPUT_CHANNELS),
            "decode": "uavguide.perception.detection.decode.decode",
            "coordinates": "input pixels, COCO continuous; x frame/input scale after decode",
        },
        ort_meta.META_CLASS_NAMES: CLASS_NAMES,
        ort_meta.META_SCORE_THRESHOLD: float(decode_params["score_threshold"]),
        ort_meta.META_NMS_IOU: float(decode_params["nms_iou"]),
        ort_meta.META_MAX_DETECTIONS: int(decode_params["max_detections"]),
        ort_meta.META_MODEL_CONFIG: config.to_dict(),
        ort_meta.META_TRAIN_CONFIG: ckpt.get("train_config"),
        ort_meta.META_DATASET_CONFIG: ckpt.get("dataset_config") or ckpt.get("data_config"),
        "checkpoint_epoch": ckpt.get("epoch"),
    }


DETECTOR_DOC = "uavguide car detector; see metadata_props for preprocessing and decode"


def _write_metadata(path: Path, metadata: dict, doc_string: str = DETECTOR_DOC) -> None:
    import onnx

    model = onnx.load(str(path))
    del model.metadata_props[:]
    for k, v in metadata.items():
        entry = model.metadata_props.add()
        entry.key = k
        entry.value = json.dumps(v, sort_keys=True, default=str)
    model.producer_name = "uavguide export"
    model.doc_string = doc_string
    try:
        onnx.checker.check_model(model, full_check=True)
    except onnx.checker.ValidationError as e:
        raise ExportError(f"onnx.checker rejected the export: {e}") from e
    onnx.save(model, str(path))


# ----------------------------------------------------------------------------- frames
def _dataset_root_from_checkpoint(ckpt: dict) -> Path | None:
    for section in (ckpt.get("dataset_config"), ckpt.get("data_config"), ckpt.get("train_config")):
        if not isinstance(section, dict):
            continue
        for key in ("val", "val_root", "data", "root", "train", "train_root", "out"):
            v = section.get(key)
            if isinstance(v, str) and (Path(v) / "annotations.json").is_file():
                return Path(v)
    return None


def rendered_frames(n: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """Frames rendered on the fly (a seeded world, the car on its road, drone above)."""
    import math

    from uavguide.datasets.render import Renderer
    from uavguide.datasets.world import load_world
    from uavguide.perception.camera import Pose

    world = load_world(f"seed:{seed}")
    renderer = Renderer(world)
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(n):
        s = world.length * (i + 0.5) / n
        x, y, z, yaw = (float(np.asarray(v).ravel()[0]) for v in world.road_point(s))
        renderer.set_car(x, y, yaw)
        pose = Pose(x + rng.normal(0, 2), y + rng.normal(0, 2), z + 17.0, yaw=yaw + math.pi / 6)
        f = renderer.render(pose, rng=rng)
        frames.append((f.rgb, f.depth))
    return frames


def parity_frames(
    data: str | Path | None, ckpt: dict, n: int
) -> tuple[list[tuple[np.ndarray | None, np.ndarray | None]], str]:
    """Real frames for the parity check, and where they came from."""
    from uavguide.training.predict import iter_dataset_frames

    root = Path(data) if data is not None else _dataset_root_from_checkpoint(ckpt)
    if root is not None:
        frames = [(rgb, depth) for _, rgb, depth in iter_dataset_frames(root, limit=n)]
        if not frames:
            raise ExportError(f"dataset {root} has no frames for the parity check")
        return frames, str(root)
    return rendered_frames(n), "rendered (no dataset found)"


# ----------------------------------------------------------------------------- parity
def compare_detections(a, b, box_tol: float) -> str | None:
    """None when two lists of Detections agree, else what differs."""
    for i, (da, db) in enumerate(zip(a, b, strict=True)):
        if len(da) != len(db):
            return f"frame {i}: {len(da)} detections (ORT) vs {len(db)} (PyTorch)"
        if len(da):
            d = float(np.abs(da.boxes.astype(np.float64) - db.boxes).max())
            if d > box_tol:
                return f"frame {i}: boxes differ by {d:.3g} px > {box_tol:g}"
    return None


def check_parity(
    onnx_path: Path,
    model,
    config,
    frames,
    decode_params: dict,
    atol: float = ATOL,
    box_tol: float = BOX_TOL_PX,
) -> dict:
    """ORT vs PyTorch on ``frames``; raises ExportError on a mismatch; returns the numbers."""
    import torch

    ort_det = ort_meta.OnnxDetector(onnx_path, threads=1)
    batch = np.stack([make_input(r, d, config.channels, config.input_size) for r, d in frames])
    ort_out = ort_det.run_raw(batch)  # batch > 1 also proves the dynamic batch axis
    with torch.inference_mode():
        pt_out = [o.numpy() for o in model(torch.from_numpy(batch))]
    diffs = {}
    for name, o, p in zip(ort_det.output_names, ort_out, pt_out, strict=True):
        if o.shape != p.shape:
            raise ExportError(f"output {name}: ORT shape {o.shape} vs PyTorch {p.shape}")
        diffs[name] = float(np.abs(o.astype(np.float64) - p).max())
    worst = max(diffs.values())
    if not worst <= atol:  # also catches NaN
        raise ExportError(f"ORT and PyTorch raw outputs differ: max abs {diffs} > {atol:g}")
    strides = config.strides
    # Every cell decoded (no threshold, no NMS): boxes must agree even where nothing fires.
    dense = [decode_dense(*flatten_outputs(o, strides)) for o in (ort_out, pt_out)]
    dense_box_diff = float(np.abs(dense[0][1] - dense[1][1]).max())
    if not dense_box_diff <= box_tol:
        raise ExportError(f"decoded boxes of all cells differ by {dense_box_diff:.3g} px")
    n_dets = {}
    # The operating threshold, and a low one so that the check is not vacuous.
    for thr in sorted({float(decode_params["score_threshold"]), 0.05}):
        kw = dict(
            score_threshold=thr,
            nms_iou=decode_params["nms_iou"],
            max_detections=decode_params["max_detections"],
        )
        d_ort, d_pt = decode(ort_out, strides, **kw), decode(pt_out, strides, **kw)
        why = compare_detections(d_ort, d_pt, box_tol)
        if why is not None:
            raise ExportError(f"decoded detections differ at score threshold {thr}: {why}")
        n_dets[str(thr)] = int(sum(len(d) for d in d_ort))
    report = {
        "frames": len(frames),
        "max_abs_diff": diffs,
        "dense_box_max_diff_px": dense_box_diff,
        "detections": n_dets,
    }
    if ort_det.window_multiple:
        report["window"] = _window_parity(ort_det, model, config, frames, atol)
    return report


def _window_parity(ort_det, model, config, frames, atol: float) -> dict:
    """The dynamic H, W axes: ORT vs PyTorch on a window of each frame at the training
    scale (what the following loop feeds: ``OnnxDetector.detect_window``)."""
    import torch

    m = ort_det.window_multiple
    w, h = config.input_size
    ww, wh = max(m, (w // 2) // m * m), max(m, (h * 2 // 3) // m * m)
    x0, y0 = (w - ww) // 2, (h - wh) // 3
    worst = 0.0
    for rgb, depth in frames:
        r = None if rgb is None else resize_to_input(rgb, (w, h))[y0 : y0 + wh, x0 : x0 + ww]
        d = None if depth is None else resize_to_input(depth, (w, h))[y0 : y0 + wh, x0 : x0 + ww]
        x = make_input(r, d, config.channels, (ww, wh))[None]
        ort_out = ort_det.run_raw(x)
        with torch.inference_mode():
            pt_out = [o.numpy() for o in model(torch.from_numpy(x))]
        for name, o, p in zip(ort_det.output_names, ort_out, pt_out, strict=True):
            if o.shape != p.shape:
                raise ExportError(f"window {ww}x{wh}, output {name}: ORT {o.shape} vs {p.shape}")
            worst = max(worst, float(np.abs(o.astype(np.float64) - p).max()))
    if not worst <= atol:
        raise ExportError(f"window {ww}x{wh}: ORT and PyTorch differ by {worst:.3g} > {atol:g}")
    return {"size": [ww, wh], "max_abs_diff": worst}


# ----------------------------------------------------------------------------- export
def export_verified(
    model, config, out: Path, metadata: dict, check, doc_string=DETECTOR_DOC, spatial_multiple=None
):
    """Export to a temp file beside ``out``, write metadata, run ``check(path) -> report``
    and move it to ``out`` only if all of that succeeds; returns (exporter, report).
    Shared by the detector and the road segmenter, so no half-checked model is ever left.
    ``spatial_multiple``: see ``_torch_export``."""
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        exporter = _torch_export(model, config, tmp, spatial_multiple)
        _write_metadata(tmp, metadata, doc_string)
        report = check(tmp)
        os.chmod(tmp, FILE_MODE)  # mkstemp's 0600 -> what open() gives (umask-respecting)
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    return exporter, report


def export_onnx(
    checkpoint: str | Path,
    out: str | Path,
    data: str | Path | None = None,
    frames=None,
    n_frames: int = 8,
    atol: float = ATOL,
    box_tol: float = BOX_TOL_PX,
) -> dict:
    """Export ``checkpoint`` to ``out`` and verify it; returns a report dict.

    ``frames``: (rgb, depth) pairs for the parity check; else read from ``data`` /
    the checkpoint's dataset / rendered. Raises ExportError (or CheckpointError) and
    leaves no file at ``out`` when anything fails.
    """
    from uavguide.perception.detection.factory import default_decode_params
    from uavguide.perception.detection.model import build_from_checkpoint, load_checkpoint

    t0 = time.perf_counter()
    out = Path(out)
    ckpt = load_checkpoint(checkpoint)
    model, config = build_from_checkpoint(checkpoint, use_ema=True)
    model.eval()
    decode_params = default_decode_params(ckpt)
    if frames is None:
        frames, source = parity_frames(data, ckpt, n_frames)
    else:
        source = "given"
    exporter, parity = export_verified(
        model,
        config,
        out,
        build_metadata(ckpt, config, decode_params),
        lambda path: check_parity(path, model, config, frames, decode_params, atol, box_tol),
        spatial_multiple=int(max(config.strides)),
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


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="uavguide export", description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", required=True, help="training checkpoint (RUN/best.pt)")
    p.add_argument("--out", required=True, help="ONNX file to write (models/detector.onnx)")
    p.add_argument("--data", help="dataset folder with frames for the parity check")
    p.add_argument("--frames", type=int, default=8, help="frames in the parity check")
    p.add_argument("--atol", type=float, default=ATOL, help="max abs raw-output difference")
    return p


def main(argv: list[str] | None = None) -> int:
    from uavguide.perception.detection.model import CheckpointError

    args = build_parser().parse_args(argv)
    try:
        report = export_onnx(
            args.checkpoint, args.out, args.data, n_frames=args.frames, atol=args.atol
        )
    except (ExportError, CheckpointError, ort_meta.ModelError, FileNotFoundError, ValueError) as e:
        print(f"uavguide export: FAILED, no model written: {e}", file=sys.stderr)
        return 1
    diffs = ", ".join(f"{k} {v:.2e}" for k, v in report["max_abs_diff"].items())
    print(
        f"wrote {report['out']} ({report['bytes'] / 1e6:.2f} MB, {report['exporter']} "
        f"exporter, opset {report['opset']}); parity on {report['frames']} frames "
        f"({report['parity_frames_from']}): max abs {diffs}; all-cell boxes within "
        f"{report['dense_box_max_diff_px']:.1e} px; detections identical "
        f"{report['detections']}"
    )
    if "window" in report:
        w = report["window"]
        size = f"{w['size'][0]}x{w['size'][1]}"
        print(f"dynamic H, W: {size} windows agree to {w['max_abs_diff']:.2e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
