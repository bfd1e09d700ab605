"""The road's end from the colour mask's end edge (docs/SENSING.md, "The road's end").

    .venv/bin/python scripts/end_edge_study.py --worlds seed:64 seed:61 ... [--back 3 5 7 9]

Renders the summer camera over each world's true road ``--back`` metres before its end
(the true pose, the mapping flight's height and camera), segments each frame with the
map's fill model (the colour mask) and finds the road's end edge in it
(``perception.road.end_edge.end_edge``). The edge's midpoint is the end point, its
normal the end direction. Prints, per frame, both against the true end (along and across the true
end's direction, and the angle) and the edge's length; an edge shorter than 0.85 of the
frame's median section width is marked cut (the frame's top border cuts it), one longer
than 1.3 of it merged (the boundary of something else lines up with it). The summary
takes the frames whose edge is neither.

This measures the edge alone, from the true pose; the mapping flight takes its map's end
from the same edges in its own map frames (``MappingConfig.map_end_edge``). Truth only
scores here.
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from uavguide.datasets.render import Renderer
from uavguide.datasets.world import load_world
from uavguide.perception import camera
from uavguide.perception.road.end_edge import end_edge
from uavguide.perception.road.polyline import arc_lengths
from uavguide.pipeline.mapping.config import make_fill_segmenter
from uavguide.pipeline.mapping.flight import render_config
from uavguide.pipeline.mission import mapping_config


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--worlds", nargs="+", required=True)
    p.add_argument("--back", nargs="+", type=float, default=[3.0, 5.0, 7.0, 9.0],
                   help="[m] before the true end, one frame each")  # fmt: skip
    args = p.parse_args(argv)
    cfg = mapping_config(["progress=false", "plot=false"])
    fill = make_fill_segmenter(cfg)
    if fill is None:
        raise SystemExit("end_edge_study: the mapping config has no fill model (map_fill_model)")
    kept = []
    for name in args.worlds:
        world = load_world(name)
        renderer = Renderer(world, render_config(cfg))
        line = world.centerline
        s = arc_lengths(line)
        tan = line[-1, :2] - line[-2, :2]
        tan /= np.linalg.norm(tan)
        left = np.array([-tan[1], tan[0]])
        for back in args.back:
            i = int(np.searchsorted(s, s[-1] - back))
            d = line[min(i + 1, len(line) - 1), :2] - line[i, :2]
            z = float(world.ground_height(line[i, 0], line[i, 1])) + cfg.guidance.target_height_m
            pose = camera.Pose(line[i, 0], line[i, 1], z, 0.0, 0.0, math.atan2(d[1], d[0]))
            frame = renderer.render(pose, outputs=("depth", "rgb"))
            T = camera.world_from_camera(pose)
            seg = fill.segment(frame.depth, frame.K, T, rgb=frame.rgb)
            edge = end_edge(seg, frame.K)
            if edge is None:
                print(f"{name:9s} {back:4.1f} m before: no end edge", flush=True)
                continue
            mid = camera.transform_points(T, edge.point[None])[0, :2]
            n = T[:3, :3] @ edge.direction
            n = n[:2] / np.linalg.norm(n[:2])
            length, width = edge.length_m, edge.width_m
            rel = mid - line[-1, :2]
            angle = math.degrees(math.atan2(n @ left, n @ tan))
            kind = "cut" if length < 0.85 * width else "merged" if length > 1.3 * width else ""
            print(f"{name:9s} {back:4.1f} m before: end point {rel @ tan:+.2f} m along, "
                  f"{rel @ left:+.2f} m across, direction {angle:+.1f} deg, edge {length:.1f} m "
                  f"(sections {width:.1f} m) {kind}", flush=True)  # fmt: skip
            if not kind:
                kept.append((rel @ tan, rel @ left, angle))
    if kept:
        k = np.abs(np.array(kept))
        print(f"{len(kept)} whole end edges: |along| median {np.median(k[:, 0]):.2f} max "
              f"{k[:, 0].max():.2f} m, |across| median {np.median(k[:, 1]):.2f} max "
              f"{k[:, 1].max():.2f} m, |direction| median {np.median(k[:, 2]):.1f} max "
              f"{k[:, 2].max():.1f} deg")  # fmt: skip


if __name__ == "__main__":
    main()
