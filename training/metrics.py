"""Score a car detector: COCO AP, precision/recall, heading and car-centre errors.

``score_detections`` is the one scoring function: the training loop calls it for
validation and ``uavguide evaluate`` (training/evaluate.py) calls it for the learned
detector (ONNX or a checkpoint) and for the seed's contour baselines alike.

Metrics:
- COCO AP (IoU 0.50:0.95), AP50, AP75 from pycocotools' COCOeval (bbox) over all results;
- precision and recall at the operating threshold: results with score >= threshold,
  matched greedily by score to the true box of highest IoU >= ``match_iou``;
- on matched pairs: heading error [deg] (full-circle, or modulo 180 deg for methods that
  only give an axis), car-centre error [px] and [m] (both centre pixels back-projected
  with the depth at the true centre, falling back to the median depth of the car pixels);
- the same per look (summer, winter), per world, per share of the car in view (with the
  cars at least a quarter in view and the border slivers as headline groups of their own)
  and per paint class of the car when a dataset holds several.
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from uavguide.perception.camera import pixel_to_camera
from uavguide.rules import SEM_CAR

CATEGORY_ID = 1  # "ugv"
# Detections kept for AP: low enough that the PR curve reaches high recall.
AP_SCORE_THRESHOLD = 0.01

DepthLookup = Callable[[dict], "np.ndarray | None"]


# ----------------------------------------------------------------------------- inputs
def load_ground_truth(gt) -> tuple[dict, Path | None]:
    """``gt`` (dict, annotations.json path or dataset folder) -> (COCO dict, dataset root)."""
    if isinstance(gt, dict):
        return gt, None
    path = Path(gt)
    if path.is_dir():
        path = path / "annotations.json"
    if not path.is_file():
        raise FileNotFoundError(f"ground truth {path} does not exist")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"ground truth {path}: invalid JSON: {e}") from e
    return data, path.parent


def _complete_gt(gt: dict) -> dict:
    """A copy of the COCO dict with the fields COCOeval needs (id, area, iscrowd)."""
    for key in ("images", "annotations"):
        if key not in gt:
            raise ValueError(f"ground truth has no {key!r} list")
    out = copy.deepcopy(gt)
    out.setdefault("categories", [{"id": CATEGORY_ID, "name": "ugv"}])
    for i, a in enumerate(out["annotations"]):
        a.setdefault("id", i + 1)
        a.setdefault("iscrowd", 0)
        a.setdefault("category_id", CATEGORY_ID)
        if "area" not in a:
            a["area"] = float(a["bbox"][2] * a["bbox"][3])
    return out


def _read_depth(path: Path) -> np.ndarray:
    from uavguide.datasets.coco import read_depth

    return read_depth(path)


def file_depth_lookup(root: Path | None) -> DepthLookup:
    """Depth [m] of an image from its ``depth_file`` under the dataset ``root`` (cached)."""
    cache: dict[int, np.ndarray | None] = {}

    def lookup(image: dict) -> np.ndarray | None:
        iid = image["id"]
        if iid not in cache:
            name = image.get("depth_file")
            path = None if root is None or not name else root / name
            cache[iid] = _read_depth(path) if path is not None and path.is_file() else None
        return cache[iid]

    return lookup


def _mask_lookup(root: Path | None) -> Callable[[dict], np.ndarray | None]:
    def lookup(image: dict) -> np.ndarray | None:
        name = image.get("mask_file")
        if root is None or not name or not (root / name).is_file():
            return None
        from uavguide.datasets.coco import read_mask

        return read_mask(root / name)

    return lookup


# ----------------------------------------------------------------------------- geometry
def iou_xywh(a, b) -> float:
    """IoU of two COCO boxes [x, y, w, h] (continuous pixel coordinates)."""
    ax1, ay1, ax2, ay2 = a[0], a[1], a[0] + a[2], a[1] + a[3]
    bx1, by1, bx2, by2 = b[0], b[1], b[0] + b[2], b[1] + b[3]
    iw = max(0.0, min(ax2, bx2) - max(ax1, bx1))
    ih = max(0.0, min(ay2, by2) - max(ay1, by1))
    inter = iw * ih
    union = a[2] * a[3] + b[2] * b[3] - inter
    return float(inter / union) if union > 0 else 0.0


def heading_error_deg(pred: float, true: float, mod_180: bool = False) -> float:
    """Absolute angle difference [deg] in [0, 180] (or [0, 90] modulo 180 deg)."""
    d = abs(math.degrees(math.remainder(pred - true, 2.0 * math.pi)))
    return min(d, 180.0 - d) if mod_180 else d


def _center_of(det: dict) -> tuple[float, float]:
    if det.get("center") is not None:
        return float(det["center"][0]), float(det["center"][1])
    x, y, w, h = det["bbox"]
    return x + w / 2.0, y + h / 2.0


def _true_center_depth(ann: dict, depth: np.ndarray, mask: np.ndarray | None) -> float | None:
    """z-depth [m] at the true car centre; else the median depth of the car pixels."""
    u, v = _center_of(ann)
    h, w = depth.shape
    col, row = int(math.floor(u)), int(math.floor(v))
    if 0 <= row < h and 0 <= col < w and depth[row, col] > 0:
        return float(depth[row, col])
    if mask is not None and mask.shape == depth.shape:
        car = depth[(mask == SEM_CAR) & (depth > 0)]
    else:  # no mask: the returns inside the true box
        x, y, bw, bh = ann["bbox"]
        r0, r1 = max(0, int(y)), min(h, int(math.ceil(y + bh)))
        c0, c1 = max(0, int(x)), min(w, int(math.ceil(x + bw)))
        patch = depth[r0:r1, c0:c1]
        car = patch[patch > 0]
    return float(np.median(car)) if car.size else None


def center_error_m(pred_uv, true_uv, z: float, K) -> float:
    """Distance [m] between the two centre pixels back-projected at z-depth ``z``."""
    K = np.asarray(K, dtype=float).reshape(3, 3)
    p = pixel_to_camera(pred_uv[0], pred_uv[1], z, K)
    t = pixel_to_camera(true_uv[0], true_uv[1], z, K)
    return float(np.linalg.norm(p - t))


# ----------------------------------------------------------------------------- matching
def match_greedy(gts: list[dict], dets: list[dict], match_iou: float) -> list[tuple[int, int]]:
    """Greedy by score: each detection takes the free true box of highest IoU >= match_iou.

    Returns (det index, gt index) pairs; detections must be sorted by descending score.
    """
    taken: set[int] = set()
    pairs = []
    for di, d in enumerate(dets):
        best, best_iou = -1, match_iou
        for gi, g in enumerate(gts):
            if gi in taken:
                continue
            iou = iou_xywh(d["bbox"], g["bbox"])
            if iou >= best_iou:
                best, best_iou = gi, iou
        if best >= 0:
            taken.add(best)
            pairs.append((di, best))
    return pairs


FLIP_DEG = 90.0  # [deg] a heading error past it: the car taken the wrong way round
# [deg] an axis error (the heading error modulo 180) past it: the car's axis taken across
ACROSS_DEG = 45.0
BOOTSTRAP_RESAMPLES = 2000  # for the means' 95 % intervals (``_stats``)


def mean_ci95(values, resamples: int = BOOTSTRAP_RESAMPLES, seed: int = 0) -> list[float]:
    """95 % percentile-bootstrap interval [lo, hi] of the mean of ``values`` (matched cars,
    resampled with replacement; seeded, so a split always gives the same interval). A few
    sliver cars 90-180 deg off dominate the heading mean, so its interval is wide."""
    a = np.asarray(values, dtype=float)
    rng = np.random.default_rng(seed)
    means = np.empty(resamples)
    for i in range(0, resamples, 250):  # (250, n) indices at a time
        k = min(250, resamples - i)
        means[i : i + k] = a[rng.integers(0, len(a), size=(k, len(a)))].mean(axis=1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return [float(lo), float(hi)]


def _stats(values: list[float], prefix: str) -> dict:
    if not values:
        return {f"{prefix}_mean": None, f"{prefix}_mean_ci95": None, f"{prefix}_median": None,
                f"{prefix}_p95": None}  # fmt: skip
    a = np.asarray(values, dtype=float)
    return {
        f"{prefix}_mean": float(a.mean()),
        f"{prefix}_mean_ci95": mean_ci95(a),
        f"{prefix}_median": float(np.median(a)),
        f"{prefix}_p95": float(np.percentile(a, 95)),
    }


# ----------------------------------------------------------------------------- COCO AP
def _coco_objects(gt: dict):
    from pycocotools.coco import COCO

    coco = COCO()
    coco.dataset = gt
    with contextlib.redirect_stdout(io.StringIO()):
        coco.createIndex()
    return coco


def _coco_ap(coco_gt, results: list[dict], img_ids: list[int]) -> tuple[dict, dict | None]:
    """AP, AP50, AP75 over ``img_ids`` and the PR curves at IoU 0.50 and 0.75."""
    from pycocotools.cocoeval import COCOeval

    n_gt = sum(len(coco_gt.getAnnIds(imgIds=[i])) for i in img_ids)
    if n_gt == 0:
        return {"AP": None, "AP50": None, "AP75": None}, None
    ids = set(img_ids)
    res = [
        {"category_id": CATEGORY_ID, **copy.deepcopy(r)} for r in results if r["image_id"] in ids
    ]
    if not res:
        return {"AP": 0.0, "AP50": 0.0, "AP75": 0.0}, None
    with contextlib.redirect_stdout(io.StringIO()):
        coco_dt = coco_gt.loadRes(res)
        ev = COCOeval(coco_gt, coco_dt, iouType="bbox")
        ev.params.imgIds = sorted(ids)
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    ap = {"AP": float(ev.stats[0]), "AP50": float(ev.stats[1]), "AP75": float(ev.stats[2])}
    ap = {k: (max(v, 0.0)) for k, v in ap.items()}  # COCOeval's -1 = "no detections"
    # precision: (T iou thresholds, R recall points, K cats, A areas, M maxDets); -1 = none
    prec = ev.eval["precision"]
    curve = {
        "recall": [float(r) for r in ev.params.recThrs],
        "precision_iou50": [max(float(p), 0.0) for p in prec[0, :, 0, 0, -1]],
        "precision_iou75": [max(float(p), 0.0) for p in prec[5, :, 0, 0, -1]],
    }
    return ap, curve


# ----------------------------------------------------------------------------- scoring
def _validate_results(results: list[dict], image_ids: set[int]) -> None:
    for i, r in enumerate(results):
        for key in ("image_id", "bbox", "score"):
            if key not in r:
                raise ValueError(f"result {i} has no {key!r} (COCO results format)")
        if r["image_id"] not in image_ids:
            raise ValueError(f"result {i}: image_id {r['image_id']} is not in the ground truth")
        if len(r["bbox"]) != 4:
            raise ValueError(f"result {i}: bbox must be [x, y, w, h], got {r['bbox']}")


def _match_metrics(
    gt: dict,
    results: list[dict],
    img_ids: list[int],
    score_threshold: float,
    match_iou: float,
    heading_mod_180: bool,
    depth_lookup: DepthLookup | None,
    mask_lookup,
) -> dict:
    images = {im["id"]: im for im in gt["images"]}
    gts_by_img: dict[int, list[dict]] = {i: [] for i in img_ids}
    for a in gt["annotations"]:
        if a["image_id"] in gts_by_img and a.get("category_id", CATEGORY_ID) == CATEGORY_ID:
            gts_by_img[a["image_id"]].append(a)
    dets_by_img: dict[int, list[dict]] = {i: [] for i in img_ids}
    for r in results:
        if r["image_id"] in dets_by_img and r["score"] >= score_threshold:
            dets_by_img[r["image_id"]].append(r)
    tp = fp = fn = 0
    head, cpx, cm = [], [], []
    for iid in img_ids:
        g = gts_by_img[iid]
        d = sorted(dets_by_img[iid], key=lambda r: -r["score"])
        pairs = match_greedy(g, d, match_iou)
        tp += len(pairs)
        fp += len(d) - len(pairs)
        fn += len(g) - len(pairs)
        depth = depth_lookup(images[iid]) if (pairs and depth_lookup) else None
        mask = mask_lookup(images[iid]) if (depth is not None and mask_lookup) else None
        for di, gi in pairs:
            det, ann = d[di], g[gi]
            if det.get("heading") is not None and ann.get("heading") is not None:
                head.append(heading_error_deg(det["heading"], ann["heading"], heading_mod_180))
            p_uv, t_uv = _center_of(det), _center_of(ann)
            cpx.append(math.hypot(p_uv[0] - t_uv[0], p_uv[1] - t_uv[1]))
            K = images[iid].get("K")
            z = _true_center_depth(ann, depth, mask) if depth is not None else None
            if z is not None and K is not None:
                cm.append(center_error_m(p_uv, t_uv, z, K))
    n_gt, n_det = tp + fn, tp + fp
    out = {
        "precision": tp / n_det if n_det else (1.0 if n_gt == 0 else 0.0),
        "recall": tp / n_gt if n_gt else None,
        "tp": tp,
        "fp": fp,
        "fn": fn,
        "n_images": len(img_ids),
        "n_gt": n_gt,
    }
    out.update(_stats(head, "heading_error_deg"))
    # front and back confused: each such car adds 90-180 deg / n to the mean
    out["heading_flips"] = sum(e > FLIP_DEG for e in head)
    # the axis taken across (90 deg off, modulo 180): a mean over the full circle halves
    # when a reversed car (180 deg) comes out across, so the count says which it was
    out["heading_across"] = sum(min(e, 180.0 - e) > ACROSS_DEG for e in head)
    out.update(_stats(cpx, "center_error_px"))
    out.update(_stats(cm, "center_error_m"))
    out["n_center_m"] = len(cm)
    return out


def score_detections(
    gt,
    results: list[dict],
    *,
    score_threshold: float = 0.5,
    match_iou: float = 0.5,
    heading_mod_180: bool = False,
    data_root: str | Path | None = None,
    depth_lookup: DepthLookup | None = None,
    breakdown: bool = True,
) -> dict:
    """Score COCO results against COCO ground truth.

    gt: COCO dict, path to ``annotations.json`` or a dataset folder. results: COCO results
    dicts ``{"image_id", "category_id": 1, "bbox": [x, y, w, h] frame px, "score",
    "heading": rad, "center": [u, v]}``; pass every detection above a low score for AP,
    ``score_threshold`` is the operating point for precision / recall and the errors.
    Depth for the metric centre error comes from ``depth_lookup(image) -> (H, W) [m]``, by
    default the image's ``depth_file`` under the dataset folder (``data_root`` or the
    folder of the annotations file); without depth ``center_error_m_*`` are None.

    Returns a JSON-safe dict: AP, AP50, AP75, precision, recall, tp, fp, fn,
    heading_error_deg_{mean,mean_ci95,median,p95}, center_error_px_*, center_error_m_*
    (``*_mean_ci95``: the mean's 95 % bootstrap interval, ``mean_ci95``), heading_mod_180,
    pr_curve and (with ``breakdown``) per_look / per_world / per_visibility
    (``_visibility_groups``), ``quarter_in_view`` and ``slivers`` (the headline figures
    of the cars at least a quarter in view and of the rest, ``headline``, each with its
    count ``n_gt``) and, when the cars wear several paints, per_paint (``_paint_groups``).
    """
    gt_dict, root = load_ground_truth(gt)
    root = Path(data_root) if data_root is not None else root
    gt_dict = _complete_gt(gt_dict)
    img_ids_all = [im["id"] for im in gt_dict["images"]]
    _validate_results(results, set(img_ids_all))
    if depth_lookup is None:
        depth_lookup = file_depth_lookup(root)
    mask_lookup = _mask_lookup(root)
    coco_gt = _coco_objects(gt_dict)

    def score(img_ids: list[int]) -> tuple[dict, dict | None]:
        ap, curve = _coco_ap(coco_gt, results, img_ids)
        m = dict(ap)
        m.update(
            _match_metrics(
                gt_dict,
                results,
                img_ids,
                score_threshold,
                match_iou,
                heading_mod_180,
                depth_lookup,
                mask_lookup,
            )
        )
        return m, curve

    metrics, curve = score(img_ids_all)
    metrics["heading_mod_180"] = bool(heading_mod_180)
    metrics["score_threshold"] = float(score_threshold)
    metrics["match_iou"] = float(match_iou)
    metrics["n_results"] = len(results)
    metrics["pr_curve"] = curve
    if breakdown:
        for key, name in (("look", "per_look"), ("world", "per_world")):
            groups: dict[str, list[int]] = {}
            for im in gt_dict["images"]:
                groups.setdefault(str(im.get(key, "unknown")), []).append(im["id"])
            metrics[name] = {g: score(ids)[0] for g, ids in sorted(groups.items())}
        metrics["per_visibility"] = {
            g: score(ids)[0] for g, ids in _visibility_groups(gt_dict).items() if ids
        }
        # The headline means mix two populations: the slivers' heading is a guess (no
        # front, back or side in view) and a few of them decide a split's mean.
        for key, group in (("quarter_in_view", "min_25"), ("slivers", "sliver")):
            g = metrics["per_visibility"].get(group)
            metrics[key] = headline(g) if g is not None else {"n_gt": 0, "n_images": 0}
        paints = _paint_groups(gt_dict)
        if len(paints) > 1:
            metrics["per_paint"] = {g: score(ids)[0] for g, ids in sorted(paints.items())}
    return metrics


HEADLINE_KEYS = ("AP", "AP50", "AP75", "precision", "recall", "heading_error_deg_mean",
                 "heading_error_deg_median", "heading_flips", "heading_across",
                 "center_error_m_mean", "n_gt",
                 "n_images")  # fmt: skip


def headline(m: dict) -> dict:
    """The headline figures of a metrics dict (``score_detections`` or a group of it)."""
    return {k: m.get(k) for k in HEADLINE_KEYS}


def _paint_groups(gt: dict) -> dict[str, list[int]]:
    """Image ids by their car's paint class (``uavguide.car.paint_class`` of the
    annotation's ``paint``; "unknown" without one); images without a car are in none."""
    from uavguide.car import paint_class

    groups: dict[str, list[int]] = {}
    for a in gt["annotations"]:
        if a.get("category_id", CATEGORY_ID) == CATEGORY_ID:
            paint = a.get("paint")
            name = paint_class(paint) if paint is not None else "unknown"
            ids = groups.setdefault(name, [])
            if a["image_id"] not in ids:
                ids.append(a["image_id"])
    return groups


WHOLE_CAR_VISIBLE = 0.95  # visible_fraction from which a car counts as whole in view
SLIVER_VISIBLE = 0.25  # below this share in view a cut car is a sliver
# slivers are split again here: under it a corner or a strip shows too little outline for
# the cut-car completion (docs/DETECTOR.md, "What the heading bar asks")
SLIVER_SPLIT_VISIBLE = 0.10


def _visibility_groups(gt: dict) -> dict[str, list[int]]:
    """Image ids by how much of their car is in view: ``whole`` (visible_fraction >= 0.95,
    what the following loop sees: the drone keeps the car in the middle), ``cut`` (by the
    image border or hidden in part), ``no_car``; the cut ones again as ``cut_25_95``
    (0.25 <= visible < 0.95) and ``sliver`` (< 0.25: a strip, often without its front,
    back or sides), the slivers again as ``sliver_0_10`` and ``sliver_10_25`` (split at
    ``SLIVER_SPLIT_VISIBLE``); and ``min_25`` = all images but the slivers' (the split as
    a benchmark that leaves out cars mostly out of view would score it). AP of a group
    counts only its images, so false positives on images without a car appear under
    ``no_car`` (and ``min_25``) alone."""
    vis: dict[int, float] = {}
    for a in gt["annotations"]:
        if a.get("category_id", CATEGORY_ID) == CATEGORY_ID:
            v = float(a.get("visible_fraction", 1.0))
            vis[a["image_id"]] = min(vis.get(a["image_id"], 1.0), v)
    names = ("whole", "cut", "no_car", "cut_25_95", "sliver", "sliver_0_10", "sliver_10_25",
             "min_25")  # fmt: skip
    groups: dict[str, list[int]] = {k: [] for k in names}
    for im in gt["images"]:
        v = vis.get(im["id"])
        key = "no_car" if v is None else ("whole" if v >= WHOLE_CAR_VISIBLE else "cut")
        groups[key].append(im["id"])
        if key == "cut" and v >= SLIVER_VISIBLE:
            groups["cut_25_95"].append(im["id"])
        elif key == "cut":
            groups["sliver"].append(im["id"])
            groups["sliver_10_25" if v >= SLIVER_SPLIT_VISIBLE else "sliver_0_10"].append(im["id"])
        if v is None or v >= SLIVER_VISIBLE:
            groups["min_25"].append(im["id"])
    return groups
