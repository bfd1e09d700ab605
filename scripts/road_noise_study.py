"""Road segmenters against depth noise: the IoU table of docs/ROAD.md, "Depth noisier than
the spec".

    .venv/bin/python scripts/road_noise_study.py [--worlds seed:21,seed:22]
        [--scales 1,2,3,5,10] [--step 25]

Frames 17 m above the true road every ``--step`` metres of each world (the drone's yaw
off the road's by up to 30 deg, up to 2 m sideways: ``benchmarks/bench_road.py``'s poses,
``datasets.sampling.poses_along_road``; the truth places the camera and scores), rendered
at each scale of the stereo model's default disparity error. Per scale and segmenter: the
mean IoU of the road mask against the rendered truth (road pixels) and its 10th
percentile. Segmenters: the plane segmenter with the frame's own noise (the default) and
with the spec's only (``noise_margin=0``), and each shipped learned model's network mask.
The dev worlds are the default: the thresholds were chosen there.
"""

from __future__ import annotations

import argparse

import numpy as np

from uavguide.datasets.noise import NoiseConfig
from uavguide.datasets.render import RenderConfig, Renderer
from uavguide.datasets.sampling import poses_along_road
from uavguide.datasets.world import load_world
from uavguide.perception.road.learned import RoadModelSegmenter
from uavguide.perception.road.plane_segmenter import RoadPlaneConfig, RoadPlaneSegmenter
from uavguide.rules import SEM_ROAD

MODELS = ("models/road_segmenter.onnx", "models/road_segmenter_noisy.onnx",
          "models/road_segmenter_rgbd.onnx")  # fmt: skip


def segmenters() -> dict:
    out = {"plane, frame's noise": RoadPlaneSegmenter(RoadPlaneConfig()),
           "plane, spec only": RoadPlaneSegmenter(RoadPlaneConfig(noise_margin=0.0))}  # fmt: skip
    for path in MODELS:
        out[path.split("/")[-1]] = RoadModelSegmenter(path)
    return out


def frames(world_names, step_m: float, scale: float):
    """Frames along each world's true road at ``scale`` x the default depth noise."""
    rng = np.random.default_rng(0)
    noise = NoiseConfig(subpixel_px=NoiseConfig.subpixel_px * scale)
    for name in world_names:
        world = load_world(name)
        renderer = Renderer(world, RenderConfig(width=320, height=240, noise=noise))
        for pose in poses_along_road(world, step_m, rng):
            yield renderer.render(pose, rng, outputs=("depth", "rgb", "mask"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--worlds", default="seed:21,seed:22")
    ap.add_argument("--scales", default="1,2,3,5,10", help="multiples of the default noise")
    ap.add_argument("--step", type=float, default=25.0, help="[m] between frames")
    args = ap.parse_args()
    segs = segmenters()
    print(f"{'noise':>6} {'segmenter':<34} {'frames':>6} {'IoU':>6} {'p10':>6}")
    for scale in (float(v) for v in args.scales.split(",")):
        ious = {k: [] for k in segs}
        for f in frames(args.worlds.split(","), args.step, scale):
            truth = f.mask == SEM_ROAD
            for name, seg in segs.items():
                mask = seg.segment(f.depth, f.K, f.T_world_cam, rgb=f.rgb).mask
                union = (mask | truth).sum()
                ious[name].append(float((mask & truth).sum() / union) if union else 1.0)
        for name, v in ious.items():
            print(f"{scale:>5g}x {name:<34} {len(v):>6} {np.mean(v):>6.3f} "
                  f"{np.percentile(v, 10):>6.3f}", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
