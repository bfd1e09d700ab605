"""``uavguide evaluate``: run a detector over a dataset folder and score it.

The learned detector (ONNX or a checkpoint) and the seed's contour baselines run frame
by frame (``run_method``); ``training.metrics.score_detections`` scores them. The output
folder holds metrics.json, results.json (COCO results), pr_curve.json and pr_curve.png.
"""

from __future__ import annotations

import argparse
import io
import sys
import time
from pathlib import Path

from .metrics import AP_SCORE_THRESHOLD, load_ground_truth, score_detections

METHODS = ("learned", "seed-yolo-contour", "seed-contour")


# ----------------------------------------------------------------------------- plots
def plot_pr_curve(curve: dict | None, path: str | Path, title: str, op_point=None) -> None:
    """PR curves at IoU 0.50 and 0.75 (COCOeval's interpolated precision) as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 4), dpi=100)
    if curve is not None:
        ax.plot(curve["recall"], curve["precision_iou50"], label="IoU 0.50")
        ax.plot(curve["recall"], curve["precision_iou75"], label="IoU 0.75")
    if op_point is not None and None not in op_point:
        ax.plot([op_point[0]], [op_point[1]], "ko", label="operating point")
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_xlim(0, 1.0)
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower left")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    from uavguide.config import atomic_write_bytes

    atomic_write_bytes(path, buf.getvalue())


# ----------------------------------------------------------------------------- the tool
def run_method(
    method: str,
    data: Path,
    model: str | Path | None,
    threads: int = 1,
    score_threshold: float | None = None,
    nms_iou: float | None = None,
    limit: int | None = None,
    refine: bool = True,
) -> tuple[list[dict], float, float, dict]:
    """Run ``method`` on every frame of the dataset folder ``data``.

    Returns (COCO results, ms per frame, operating score threshold, info).
    """
    from uavguide.perception.detection.decode import to_coco_results
    from uavguide.perception.detection.factory import make_frame_detector, reads_depth
    from uavguide.training.predict import DepthCheck, iter_dataset_frames

    # decode at a low threshold so that AP sees the whole PR curve
    det = make_frame_detector(
        method,
        model,
        threads=threads,
        nms_iou=nms_iou,
        score_threshold=AP_SCORE_THRESHOLD,
        refine=refine,
    )
    op_threshold = score_threshold if score_threshold is not None else det.default_score_threshold
    results: list[dict] = []
    elapsed = 0.0
    ran: list[int] = []
    need = (det.needs_rgb, reads_depth(det))
    depth_check = DepthCheck()
    for image, rgb, depth in iter_dataset_frames(data, limit=limit, need=need):
        depth_check.add(image["file_name"], depth)
        t0 = time.perf_counter()
        dets = det.detect(rgb=rgb, depth=depth)
        elapsed += time.perf_counter() - t0
        ran.append(int(image["id"]))
        results.extend(to_coco_results(dets, image["id"]))
    depth_check.warn("uavguide evaluate", len(ran))
    ms = 1000.0 * elapsed / max(len(ran), 1)
    info = {"frames": len(ran), "image_ids": ran, "model": str(model) if model else None,
            "heading_refine": bool(refine and method == "learned")}  # fmt: skip
    return results, ms, float(op_threshold), info


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="uavguide evaluate", description=__doc__.split("\n")[0])
    p.add_argument("--model", help="detector .onnx or .pt checkpoint (not for seed-contour)")
    p.add_argument("--data", required=True, help="dataset folder (annotations.json, rgb/, depth/)")
    p.add_argument("--out", required=True, help="output folder for metrics.json, results.json")
    p.add_argument("--method", choices=METHODS, default="learned")
    p.add_argument("--threads", type=int, default=1, help="inference threads (1 = deployed)")
    p.add_argument(
        "--score-threshold",
        type=float,
        default=None,
        help="operating threshold (default: the model's)",
    )
    p.add_argument("--nms-iou", type=float, default=None)
    p.add_argument("--match-iou", type=float, default=0.5)
    p.add_argument("--limit", type=int, default=None, help="only the first N frames")
    p.add_argument(
        "--no-refine",
        action="store_true",
        help="the network's own headings (default: refined from depth, perception/refine.py)",
    )
    return p


def check_args(args) -> None:
    """Ranges and combinations, before any frame runs (a UsageError: exit 2, one line)."""
    from uavguide.config import UsageError, check_arg, check_out_dir, check_unit_interval

    if args.method != "seed-contour" and not args.model:
        raise UsageError(f"--method {args.method} needs --model")
    if args.method == "seed-contour" and args.model:
        raise UsageError(
            f"--model {args.model}: --method seed-contour uses no model (leave --model out, "
            "or use --method learned / seed-yolo-contour)"
        )
    check_arg(args.limit is None or args.limit >= 1, "--limit", args.limit, "an integer >= 1")
    check_arg(args.threads >= 1, "--threads", args.threads, "an integer >= 1")
    check_unit_interval("--score-threshold", args.score_threshold)
    check_unit_interval("--nms-iou", args.nms_iou, open_low=True)
    check_unit_interval("--match-iou", args.match_iou, open_low=True)
    check_out_dir(args.out)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    check_args(args)
    data, out = Path(args.data), Path(args.out)
    try:
        gt, _ = load_ground_truth(data)
        results, ms, thr, info = run_method(
            args.method,
            data,
            args.model,
            args.threads,
            args.score_threshold,
            args.nms_iou,
            args.limit,
            refine=not args.no_refine,
        )
        if args.limit is not None:  # score only the frames that ran
            keep = set(info["image_ids"])
            gt = dict(
                gt,
                images=[im for im in gt["images"] if im["id"] in keep],
                annotations=[a for a in gt["annotations"] if a["image_id"] in keep],
            )
        mod_180 = args.method != "learned"
        metrics = score_detections(
            gt,
            results,
            score_threshold=thr,
            match_iou=args.match_iou,
            heading_mod_180=mod_180,
            data_root=data,
        )
    except (FileNotFoundError, ValueError) as e:  # bad data, model or value: exit 2
        print(f"uavguide evaluate: {e}", file=sys.stderr)
        return 2
    except RuntimeError as e:  # the run failed (e.g. inference): exit 1
        print(f"uavguide evaluate: {e}", file=sys.stderr)
        return 1
    from uavguide.config import atomic_write_json

    curve = metrics.pop("pr_curve")
    head = {
        "method": args.method,
        "model": info["model"],
        "data": str(data),
        "frames": info["frames"],
        "threads": args.threads,
        "ms_per_frame": ms,
        "heading_refine": info["heading_refine"],
        "heading_mod_180": mod_180,
        "note": (
            "heading error is modulo 180 deg: minAreaRect gives an axis, not a heading"
            if mod_180
            else "heading error is full-circle (0-180 deg)"
        ),
    }
    metrics = {**head, **metrics}
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "results.json", results)
    atomic_write_json(out / "metrics.json", metrics)
    atomic_write_json(out / "pr_curve.json", curve)
    plot_pr_curve(
        curve,
        out / "pr_curve.png",
        f"{args.method}: AP50 {metrics['AP50']:.3f}, AP {metrics['AP']:.3f}",
        (metrics["recall"], metrics["precision"]),
    )
    print(_summary(metrics))
    return 0


def _fmt(v, spec=".3f") -> str:
    return "n/a" if v is None else format(v, spec)


def _ci(m: dict, prefix: str, spec=".2f") -> str:
    ci = m.get(f"{prefix}_mean_ci95")
    return "" if ci is None else f" (95 % CI {format(ci[0], spec)}-{format(ci[1], spec)})"


def _summary(m: dict) -> str:
    unit = "deg (mod 180: axis only)" if m["heading_mod_180"] else "deg"
    return (
        (
            f"{m['method']}: AP {_fmt(m['AP'])}  AP50 {_fmt(m['AP50'])}  AP75 {_fmt(m['AP75'])}  "
            f"P {_fmt(m['precision'])}  R {_fmt(m['recall'])} @ {m['score_threshold']:.2f}\n"
            f"heading error mean {_fmt(m['heading_error_deg_mean'], '.2f')}"
            f"{_ci(m, 'heading_error_deg')} / median "
            f"{_fmt(m['heading_error_deg_median'], '.2f')} / p95 "
            f"{_fmt(m['heading_error_deg_p95'], '.2f')} {unit}\n"
            f"centre error {_fmt(m['center_error_px_mean'], '.2f')} px, "
            f"{_fmt(m['center_error_m_mean'], '.3f')}{_ci(m, 'center_error_m', '.3f')} m;  "
            f"{m['ms_per_frame']:.2f} ms/frame "
            f"({m['frames']} frames)"
        )
        + "".join(
            _group_line(name, g) for name, g in m.get("per_visibility", {}).items() if g["n_gt"]
        )
        + "".join(_group_line(f"paint {name}", g) for name, g in m.get("per_paint", {}).items())
    )


def _group_line(name: str, g: dict) -> str:
    return (
        f"\n  {name} cars ({g['n_gt']}): AP {_fmt(g['AP'])}  AP50 {_fmt(g['AP50'])}  recall "
        f"{_fmt(g['recall'])}  heading {_fmt(g['heading_error_deg_mean'], '.2f')} deg "
        f"({g.get('heading_flips', 0)} reversed, {g.get('heading_across', 0)} across)  centre "
        f"{_fmt(g['center_error_m_mean'], '.3f')} m"
    )


if __name__ == "__main__":
    sys.exit(main())
