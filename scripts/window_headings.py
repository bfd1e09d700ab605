"""The network's own headings in whole frames against the following loop's windows.

    .venv/bin/python scripts/window_headings.py --model models/detector.onnx --data data/val

For every car seen whole (``visible_fraction`` >= 0.95) the detector runs without
refinement (``refine=None``) on the whole frame and on windows cut round the car as the
loop cuts them (``pipeline.winter_following.detection_window``: the car's diagonal plus
``--margins`` px each side, rounded up to the model's window multiple), centred within
``--jitter`` px of the labelled centre (the loop centres on its prediction). A window is
scored twice: with its own height map (as in the loop) and with the whole frame's cropped
(the ground fitted on more pixels). The heading error [deg] is that of the detection
nearest the labelled centre (within 20 px; farther counts as missed).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
from tqdm import tqdm

from uavguide.car import PRIUS
from uavguide.datasets.coco import load_dataset
from uavguide.perception import camera
from uavguide.perception.detection.runtime import OnnxDetector
from uavguide.perception.detection.window import detection_window
from uavguide.perception.preprocess import height_above_ground, make_input
from uavguide.training.metrics import WHOLE_CAR_VISIBLE, heading_error_deg

MATCH_PX = 20.0  # [px] a detection farther than this from the labelled centre is a miss


def nearest_heading_error(dets, uv, heading: float) -> float | None:
    """|heading error| [deg] of the detection nearest ``uv``, None when none is near."""
    if len(dets) == 0:
        return None
    d = np.hypot(dets.centers[:, 0] - uv[0], dets.centers[:, 1] - uv[1])
    i = int(np.argmin(d))
    if d[i] > MATCH_PX:
        return None
    return heading_error_deg(float(dets.headings[i]), heading)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="models/detector.onnx")
    ap.add_argument("--data", required=True, help="a dataset folder (COCO, with depth)")
    ap.add_argument("--margins", default="16,48", help="window margins [px], comma-separated")
    ap.add_argument("--jitter", type=float, default=4.0, help="[px] window centre offset")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    det = OnnxDetector(args.model, refine=None)
    if det.window_multiple is None:
        sys.exit(f"{args.model}: exported without dynamic H, W (no windows); re-export it")
    margins = [int(m) for m in args.margins.split(",")]
    ds = load_dataset(args.data)
    rng = np.random.default_rng(args.seed)
    diag = PRIUS.diagonal_m
    errors: dict[str, list] = {"whole frame": []}
    for m in margins:
        errors[f"window, margin {m} px"] = []
        errors[f"window, margin {m} px, whole frame's height"] = []
    whole = [(img, a) for img in ds.images for a in ds.annotations[img["id"]]
             if a["visible_fraction"] >= WHOLE_CAR_VISIBLE]  # fmt: skip
    for img, a in tqdm(whole, desc="cars", unit="car"):
        depth = ds.depth(img)
        rgb = ds.rgb(img) if det.needs_rgb else None
        uv, heading = np.asarray(a["center"], float), float(a["heading"])
        errors["whole frame"].append(nearest_heading_error(det.detect(rgb, depth), uv, heading))
        K, T_wc = np.asarray(img["K"]), np.asarray(img["T_world_cam"])
        p = a["car_pose"]
        _, z = camera.project(np.array([[p["x"], p["y"], p["z"]]]), K,
                              camera.invert_transform(T_wc))  # fmt: skip
        height = height_above_ground(depth)
        centre = uv + rng.uniform(-args.jitter, args.jitter, 2)
        size = (depth.shape[1], depth.shape[0])
        z = float(np.ravel(z)[0])
        for m in margins:
            win = detection_window(centre, z, float(K[0, 0]), diag, m, det.window_multiple, size)
            u0, v0, w, h = win if win is not None else (0, 0, *size)
            rows, cols = slice(v0, v0 + h), slice(u0, u0 + w)
            r = rgb[rows, cols] if rgb is not None else None
            at = uv - (u0, v0)
            e = nearest_heading_error(det.detect_window(r, depth[rows, cols]), at, heading)
            errors[f"window, margin {m} px"].append(e)
            d = depth[rows, cols] if det.needs_depth else None
            hw = height[rows, cols] if det.needs_depth else None
            x = make_input(r, d, det.channels, (w, h), height=hw)
            dets = det._decode(det.run_raw(x[None]))[0]
            errors[f"window, margin {m} px, whole frame's height"].append(
                nearest_heading_error(dets, at, heading)
            )
    print(f"{args.model} on {args.data}: {len(whole)} whole cars, network headings [deg]")
    print(f"{'input':46s} {'found':>5s} {'mean':>6s} {'median':>6s} {'p95':>6s} {'rms':>6s}")
    for name, v in errors.items():
        e = np.array([x for x in v if x is not None])
        if len(e) == 0:
            print(f"{name:46s} {0:5d}")
            continue
        print(f"{name:46s} {len(e):5d} {e.mean():6.2f} {np.median(e):6.2f} "
              f"{np.percentile(e, 95):6.2f} {np.sqrt((e**2).mean()):6.2f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
