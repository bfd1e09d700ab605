"""Renderer speed: ms a frame for depth + RGB + mask at 640x480 and 320x240 on world1.

Frames follow the road with the car on it and the drone 17 m above the car, as in the
missions. Rows for world1 (~0.8 M triangles) and for world1 with a finer terrain grid
(~2 M triangles, the size the speed targets refer to). Targets: >= 15 frames/s at
640x480 and >= 50 frames/s at 320x240 (depth + RGB + mask) on 2 CPU cores.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import open3d as o3d

from uavguide.datasets.render import RenderConfig, Renderer
from uavguide.datasets.world import NAMED_WORLDS, World, load_world
from uavguide.perception.camera import Pose, camera_from_world

NOTE = (
    "Open3D ray casting (all cores) plus numpy shading; median over frames along the road, "
    "the best frame beside it, and 'bare cast ms': Open3D alone (rays + one cast of the "
    "static scene) for the same frames, interleaved, so the renderer's own cost "
    "(ms/frame - bare cast ms) reads true even on a busy machine."
)

RESOLUTIONS = ((640, 480), (320, 240))
OUTPUT_SETS = (("depth", "rgb", "mask"), ("depth",))


def _worlds():
    yield "world1", load_world("world1")
    dense = dataclasses.replace(NAMED_WORLDS["world1"], terrain_res_m=0.3)
    yield "world1 (terrain 0.3 m)", World(dense, name="world1-dense")


def _poses(world, n: int, rng: np.random.Generator):
    """n (car x, y, yaw, drone pose) along the road."""
    s = np.linspace(0.05, 0.95, n) * world.length
    xs, ys, zs, yaws = (np.ravel(v) for v in world.road_point(s))
    for x, y, z, yaw in zip(xs, ys, zs, yaws, strict=True):
        dx, dy = rng.uniform(-2.0, 2.0, size=2)
        yield float(x), float(y), float(yaw), Pose(x + dx, y + dy, z + 17.0, yaw=float(yaw))


def _bare_cast_s(renderer: Renderer, pose: Pose) -> float:
    """Seconds for Open3D alone: rays and one cast of the static scene (the floor)."""
    cfg = renderer.config
    t0 = time.perf_counter()
    rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
        intrinsic_matrix=o3d.core.Tensor(renderer.K),
        extrinsic_matrix=o3d.core.Tensor(camera_from_world(pose)),
        width_px=cfg.width,
        height_px=cfg.height,
    )
    renderer._scene.cast_rays(rays)
    return time.perf_counter() - t0


def bench_renderer(renderer: Renderer, world, outputs, n_frames: int, seed: int = 0) -> dict:
    """ms a frame (set_car + render; median and best, after two warm-up frames) and the
    median of a bare Open3D cast of the same frames, interleaved so load hits both alike."""
    rng = np.random.default_rng(seed)
    items = list(_poses(world, n_frames + 2, rng))
    times, bare = [], []
    for i, (x, y, yaw, pose) in enumerate(items):
        t0 = time.perf_counter()
        renderer.set_car(x, y, yaw)
        renderer.render(pose, rng=rng, outputs=outputs)
        dt = time.perf_counter() - t0
        b = _bare_cast_s(renderer, pose)
        if i >= 2:
            times.append(dt)
            bare.append(b)
    ms = 1e3 * float(np.median(times))
    return {
        "ms/frame": ms,
        "fps": 1e3 / ms,
        "best ms": 1e3 * float(np.min(times)),
        "bare cast ms": 1e3 * float(np.median(bare)),
    }


def run(quick: bool = False) -> list[dict]:
    n_frames = 10 if quick else 40
    rows = []
    for world_name, world in _worlds():
        n_tri = sum(len(m.triangles) for m in world.meshes())
        for width, height in RESOLUTIONS:
            t0 = time.perf_counter()
            r = Renderer(world, RenderConfig(width=width, height=height))
            build_ms = 1e3 * (time.perf_counter() - t0)
            for outputs in OUTPUT_SETS:
                timing = bench_renderer(r, world, outputs, n_frames)
                rows.append(
                    {
                        "world": world_name,
                        "triangles": n_tri,
                        "resolution": f"{width}x{height}",
                        "outputs": "+".join(outputs),
                        **timing,
                        "build ms": build_ms,
                    }
                )
        if quick:
            break
    return rows


def main(argv: list[str] | None = None) -> int:
    import argparse

    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="fewer frames, world1 only")
    args = parser.parse_args(argv)
    rows = run(quick=args.quick)
    cols = list(rows[0])
    print(" | ".join(cols))
    for row in rows:
        print(" | ".join(f"{v:.1f}" if isinstance(v, float) else str(v) for v in row.values()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
