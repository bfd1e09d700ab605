"""The road's end from the colour mask's end edge (docs/SENSING.md, "What falls short").

    .venv/bin/python scripts/end_edge_study.py --worlds seed:64 seed:61 ... [--back 3 5 7 9]

Renders the summer camera over each world's true road ``--back`` metres before its end
(the true pose, the mapping flight's height and camera), segments each frame with the
map's fill model (the colour mask) and looks for the road's end edge in it: the mask's
boundary points ahead of the centre chain's far end, their outward normals from the
mask's smoothed gradient, and a RANSAC line among them whose points face along it (an
edge across the road, not a side). The edge's midpoint is the end point, its normal the
end direction. Prints, per frame, both against the true end (along and across the true
end's direction, and the angle) and the edge's length; an edge shorter than 0.85 of the
frame's median section width is marked cut (the frame's top border cuts it), one longer
than 1.3 of it merged (the boundary of something else lines up with it). The summary
takes the frames whose edge is neither.

The map's end today is the flight's end estimate (a point on a straight sight line from
behind) and an arc that extrapolates the line's last curvature; this measures what a
map end built on the end edge would start from. Truth only scores here.
"""

from __future__ import annotations

import argparse
import math

import cv2
import numpy as np

from uavguide.datasets.render import Renderer
from uavguide.datasets.world import load_world
from uavguide.perception import camera
from uavguide.pipeline.mapping.config import make_fill_segmenter
from uavguide.pipeline.mapping.flight import render_config
from uavguide.pipeline.mission import mapping_config

NEAR_M = 7.0  # [m] boundary points this near the chain's far end are candidates ...
BEHIND_M = 4.0  # ... unless farther than this behind it along the road
INLIER_M = 0.15  # [m] a boundary point this near the line is on it ...
NORMAL_DEG = 30.0  # ... when its outward normal lies within this of the line's
ACROSS_DEG = 70.0  # the line's normal within this of the chain's direction (across)
TRIALS = 300


def boundary(seg, frame, T_world_cam):
    """The mask's boundary just outside it (not at the frame's border): world xy (B, 2)
    on the road surface and unit outward normals (B, 2) in the world."""
    m = seg.mask.astype(np.uint8)
    sm = cv2.GaussianBlur(m.astype(np.float32), (0, 0), 1.5)
    gx, gy = cv2.Sobel(sm, cv2.CV_32F, 1, 0), cv2.Sobel(sm, cv2.CV_32F, 0, 1)
    ring = (cv2.dilate(m, np.ones((3, 3), np.uint8)) - m) > 0
    ring[:3, :] = ring[-3:, :] = False
    ring[:, :3] = ring[:, -3:] = False
    vv, uu = np.nonzero(ring)
    out = -np.stack([gx[vv, uu], gy[vv, uu]], 1)  # the mask falls outward
    out /= np.linalg.norm(out, axis=1)[:, None] + 1e-9
    u, v = uu + 0.5, vv + 0.5
    p, ok = seg.surface.intersect(camera.pixel_to_camera(u, v, 1.0, frame.K))
    q, ok2 = seg.surface.intersect(
        camera.pixel_to_camera(u + 2 * out[:, 0], v + 2 * out[:, 1], 1.0, frame.K)
    )
    ok &= ok2
    pw = camera.transform_points(T_world_cam, p[ok])[:, :2]
    nw = camera.transform_points(T_world_cam, q[ok])[:, :2] - pw
    return pw, nw / (np.linalg.norm(nw, axis=1)[:, None] + 1e-9)


def end_edge(seg, frame, T_world_cam, rng):
    """(midpoint (2,), unit end direction (2,), length [m]) of the mask's end edge, or None."""
    if not seg.ok or seg.direction_world is None or len(seg.center_world) < 6:
        return None
    fwd = np.asarray(seg.direction_world, float)
    centres = seg.center_world[:, :2]
    far = centres[int(np.argmax(centres @ fwd))]
    pts, normals = boundary(seg, frame, T_world_cam)
    near = ((pts - far) @ fwd > -BEHIND_M) & (np.linalg.norm(pts - far, axis=1) < NEAR_M)
    pts, normals = pts[near], normals[near]
    if len(pts) < 10:
        return None
    best = None
    for _ in range(TRIALS):
        i, j = rng.choice(len(pts), 2, replace=False)
        d = pts[j] - pts[i]
        if np.linalg.norm(d) < 1.0:
            continue
        d /= np.linalg.norm(d)
        n = np.array([-d[1], d[0]])
        n = n if n @ fwd > 0 else -n
        if n @ fwd < math.cos(math.radians(ACROSS_DEG)):
            continue
        on = (np.abs((pts - pts[i]) @ n) < INLIER_M) & (
            normals @ n > math.cos(math.radians(NORMAL_DEG))
        )
        if best is None or on.sum() > best.sum():
            best = on
    if best is None or best.sum() < 10:
        return None
    x = pts[best]
    mu = x.mean(0)
    along = np.linalg.svd(x - mu)[2][0]
    n = np.array([-along[1], along[0]])
    n = n if n @ fwd > 0 else -n
    t = (x - mu) @ along
    return mu + 0.5 * (t.min() + t.max()) * along, n, float(np.ptp(t))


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
    rng = np.random.default_rng(0)
    kept = []
    for name in args.worlds:
        world = load_world(name)
        renderer = Renderer(world, render_config(cfg))
        line = world.centerline
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line[:, :2], axis=0),
                                                            axis=1))])  # fmt: skip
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
            edge = end_edge(seg, frame, T, rng)
            if edge is None:
                print(f"{name:9s} {back:4.1f} m before: no end edge", flush=True)
                continue
            mid, n, length = edge
            rel = mid - line[-1, :2]
            angle = math.degrees(math.atan2(n @ left, n @ tan))
            width = float(np.median(seg.widths)) if len(seg.widths) else math.nan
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
