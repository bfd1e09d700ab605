"""Score the road segmenters side by side: ``uavguide evaluate-road --data DIR [--out EVAL]``.

Both segmenters (``plane``: ``perception.road_plane.RoadPlaneSegmenter``, ``learned``:
``perception.road_model.RoadModelSegmenter``) run on every frame's depth with the frame's
K and pose; their masks are scored against the rendered semantic mask:

- **Truth**: ``road_truth(mask)`` = road pixels plus car pixels (``SEM_ROAD`` or
  ``SEM_CAR``). A car always stands on the road and hides road surface: for mapping the
  road runs under it (its edges are not cut at a car). Trees and rocks are never on the
  road. The same truth scores both methods (``--car-not-road`` scores road pixels alone).
- **IoU** (per frame, then the mean; ``iou_pooled`` sums intersections and unions over
  all frames), **F1** (= Dice) per frame, **boundary error** [px]: the symmetric mean
  distance between the predicted and the true mask boundary (inner boundary pixels, not
  the image border; ``cv2.distanceTransform``), over frames where both masks have a
  boundary (``boundary_undefined`` counts the others); pixels the mask leaves out inside
  the road (holes at depth dropouts) count as boundary too. **ms** per frame: wall time
  of ``segment`` (preprocessing, network or plane fit, mask, edges) after one warm-up
  frame, and **cpu ms** (process CPU time, all threads: on a machine shared with other
  jobs wall time swings with the load, CPU time much less).
- Subsets: ``all`` frames and ``centre_on_road`` (the image centre is road: the mapping
  flight's case, the drone above the road; the plane segmenter keeps the road part below
  the drone only).

Writes ``EVAL/metrics.json`` (atomic) and prints a table per subset.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from uavguide.config import atomic_write_json
from uavguide.rules import SEM_CAR, SEM_ROAD

METHODS = ("plane", "learned")
SUBSETS = ("all", "centre_on_road")
_CROSS = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))


def road_truth(mask: np.ndarray, car_is_road: bool = True) -> np.ndarray:
    """Semantic mask (H, W) uint8 -> (H, W) bool road truth (car pixels count as road)."""
    ids = [SEM_ROAD, SEM_CAR] if car_is_road else [SEM_ROAD]
    return np.isin(mask, ids)


def iou_f1(pred: np.ndarray, truth: np.ndarray) -> tuple[float, float, int, int]:
    """IoU, F1 of two (H, W) bool masks (1, 1 when both are empty), intersection, union."""
    inter = int(np.count_nonzero(pred & truth))
    union = int(np.count_nonzero(pred | truth))
    total = int(np.count_nonzero(pred)) + int(np.count_nonzero(truth))
    if union == 0:
        return 1.0, 1.0, 0, 0
    return inter / union, 2.0 * inter / total, inter, union


def boundary(mask: np.ndarray) -> np.ndarray:
    """(H, W) bool inner boundary: mask pixels with a 4-neighbour off the mask (outside the
    image counts as on the mask, so the image border is no boundary)."""
    m = mask.astype(np.uint8)
    return mask & ~cv2.erode(m, _CROSS, borderType=cv2.BORDER_REPLICATE).astype(bool)


def boundary_error(pred: np.ndarray, truth: np.ndarray) -> float:
    """Symmetric mean distance [px] between the boundaries of two masks (NaN if only one
    has a boundary, 0 if neither has)."""
    bp, bt = boundary(pred), boundary(truth)
    if not bp.any() and not bt.any():
        return 0.0
    if not bp.any() or not bt.any():
        return float("nan")
    # distanceTransform: distance of every non-zero pixel to the nearest zero pixel
    to_truth = cv2.distanceTransform((~bt).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    to_pred = cv2.distanceTransform((~bp).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return 0.5 * (float(to_truth[bp].mean()) + float(to_pred[bt].mean()))


def frame_scores(pred: np.ndarray, truth: np.ndarray) -> dict:
    iou, f1, inter, union = iou_f1(pred, truth)
    return {
        "iou": iou,
        "f1": f1,
        "inter": inter,
        "union": union,
        "boundary_px": boundary_error(pred, truth),
    }


def summarize(rows: list[dict]) -> dict:
    """Per-frame rows (iou, f1, inter, union, boundary_px, ms, ok) -> aggregate metrics."""
    if not rows:
        return {"frames": 0}
    get = lambda k: np.array([r[k] for r in rows], dtype=float)  # noqa: E731
    b, ms, cpu = get("boundary_px"), get("ms"), get("cpu_ms")
    fin = np.isfinite(b)
    union = get("union").sum()
    return {
        "frames": len(rows),
        "iou_mean": float(get("iou").mean()),
        "iou_median": float(np.median(get("iou"))),
        "iou_pooled": float(get("inter").sum() / union) if union else 1.0,
        "f1_mean": float(get("f1").mean()),
        "boundary_px_mean": float(b[fin].mean()) if fin.any() else None,
        "boundary_px_median": float(np.median(b[fin])) if fin.any() else None,
        "boundary_undefined": int((~fin).sum()),
        "share_iou_ge_0.95": float((get("iou") >= 0.95).mean()),
        "ms_mean": float(ms.mean()),
        "ms_median": float(np.median(ms)),
        "ms_p95": float(np.percentile(ms, 95)),
        "cpu_ms_mean": float(cpu.mean()),
        "cpu_ms_p95": float(np.percentile(cpu, 95)),
        "ok_share": float(get("ok").mean()),
    }


def make_segmenters(methods, model_path, threads: int) -> dict:
    from uavguide.perception.road.learned import RoadModelSegmenter
    from uavguide.perception.road.plane_segmenter import RoadPlaneSegmenter

    out = {}
    for m in methods:
        if m == "plane":
            out[m] = RoadPlaneSegmenter()
        elif m == "learned":
            out[m] = RoadModelSegmenter(model_path, threads=threads)
        else:
            raise ValueError(f"unknown method {m!r}; valid: {list(METHODS)}")
    return out


def evaluate(
    data: str | Path,
    methods=METHODS,
    model_path: str | Path = "models/road_segmenter.onnx",
    limit: int = 0,
    car_is_road: bool = True,
    threads: int = 1,
) -> dict:
    """Score ``methods`` on the dataset at ``data`` (first ``limit`` frames; 0 = all)."""
    from uavguide.datasets.coco import load_dataset

    ds = load_dataset(data)
    images = ds.images[:limit] if limit else ds.images
    if not images:
        raise ValueError(f"dataset {data} has no frames")
    segs = make_segmenters(methods, model_path, threads)
    rows: dict[str, list[dict]] = {m: [] for m in segs}
    centre: list[bool] = []
    for i, img in enumerate(images):
        depth, truth = ds.depth(img), road_truth(ds.mask(img), car_is_road)
        K, T = np.asarray(img["K"], float), np.asarray(img["T_world_cam"], float)
        h, w = truth.shape
        centre.append(bool(truth[h // 2, w // 2]))
        rgb = ds.rgb(img) if any(seg.needs_rgb for seg in segs.values()) else None
        for name, seg in segs.items():
            if i == 0:
                seg.segment(depth, K, T, rgb=rgb)  # warm-up: ray cache, ORT / Open3D start-up
            t0, c0 = time.perf_counter(), time.process_time()
            r = seg.segment(depth, K, T, rgb=rgb)
            cpu_ms = (time.process_time() - c0) * 1e3
            ms = (time.perf_counter() - t0) * 1e3
            scores = frame_scores(r.mask, truth)
            rows[name].append({**scores, "ms": ms, "cpu_ms": cpu_ms, "ok": bool(r.ok)})
    keep = {"all": np.ones(len(images), bool), "centre_on_road": np.array(centre)}
    metrics = {
        name: {s: summarize([r for r, k in zip(rr, keep[s], strict=True) if k]) for s in SUBSETS}
        for name, rr in rows.items()
    }
    return {
        "data": str(data),
        "frames": len(images),
        "truth": "road + car pixels" if car_is_road else "road pixels",
        "model": str(segs["learned"].path) if "learned" in segs else None,
        "threads": threads,
        "metrics": metrics,
        "per_frame": {
            name: [{k: _round(v) for k, v in r.items()} for r in rr] for name, rr in rows.items()
        },
    }


def _round(v):
    return round(v, 5) if isinstance(v, float) and np.isfinite(v) else v


def format_table(report: dict) -> str:
    lines = []
    head = (
        f"{'subset':<15} {'method':<8} {'frames':>6} {'IoU':>7} {'IoU pool':>8} {'F1':>7} "
        f"{'bnd px':>7} {'ms mean':>8} {'ms p95':>7} {'cpu ms':>7} {'ok':>5}"
    )
    lines += [head, "-" * len(head)]
    for s in SUBSETS:
        for name, per in report["metrics"].items():
            m = per[s]
            if not m.get("frames"):
                lines.append(f"{s:<15} {name:<8} {0:>6}")
                continue
            bnd = m["boundary_px_mean"]
            lines.append(
                f"{s:<15} {name:<8} {m['frames']:>6} {m['iou_mean']:>7.4f} "
                f"{m['iou_pooled']:>8.4f} {m['f1_mean']:>7.4f} "
                f"{(f'{bnd:.2f}' if bnd is not None else '-'):>7} {m['ms_mean']:>8.2f} "
                f"{m['ms_p95']:>7.2f} {m['cpu_ms_mean']:>7.2f} {m['ok_share']:>5.2f}"
            )
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="uavguide evaluate-road", description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True, help="dataset folder (uavguide dataset)")
    p.add_argument("--out", help="folder for metrics.json")
    p.add_argument("--limit", type=int, default=0, help="first N frames only (0 = all)")
    p.add_argument("--model", default="models/road_segmenter.onnx", help="learned ONNX model")
    p.add_argument("--methods", default=",".join(METHODS), help="comma list: plane,learned")
    p.add_argument("--threads", type=int, default=1, help="ONNX Runtime threads")
    p.add_argument(
        "--car-not-road", action="store_true", help="score road pixels only (car not road)"
    )
    return p


def main(argv: list[str] | None = None) -> int:
    from uavguide.datasets.coco import DatasetError
    from uavguide.perception.detection.runtime import ModelError

    args = build_parser().parse_args(argv)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    try:
        report = evaluate(
            args.data, methods, args.model, args.limit, not args.car_not_road, args.threads
        )
    except (DatasetError, ModelError, ValueError, OSError) as e:
        print(f"uavguide evaluate-road: error: {e}", file=sys.stderr)
        return 1
    print(f"{report['frames']} frames of {report['data']}; truth = {report['truth']}")
    print(format_table(report))
    if args.out:
        out = Path(args.out) / "metrics.json"
        atomic_write_json(out, report)
        print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
