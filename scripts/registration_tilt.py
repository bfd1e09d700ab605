"""What an INS tilt error does to the winter registration, with and without roll and pitch
fitted (``LocaliserConfig.tilt``): docs/LOCALISATION.md, "Roll and pitch".

Frames are rendered straight down at 17 m over the road (160x120, stereo depth noise) and
registered to a terrain built from true-pose frames every 2 m. The estimate is off by
(1.2, -0.8, 0.5) m, 1 deg of yaw and a roll and pitch drawn from N(0, ``--tilt-deg``).
"ground" is the horizontal error of the nadir pixel's ground point placed with the
estimate and the registered offset: what a car fix below the drone inherits.

Run: ``.venv/bin/python scripts/registration_tilt.py [--world world1] [--frames 16]``.
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from uavguide.datasets.render import RenderConfig, Renderer
from uavguide.datasets.world import load_world
from uavguide.perception import camera
from uavguide.perception.map_localise import LocaliserConfig, apply_offset, register_frame
from uavguide.perception.terrain import TerrainBuilder
from uavguide.pipeline.following.config import FollowConfig

ALTITUDE_M = FollowConfig().drone_height_m  # [m] the following flight's height above the ground
BIAS = (1.2, -0.8, 0.5, math.radians(1.0))  # the estimate minus the truth


def _pose(world, s: float) -> camera.Pose:
    x, y, z, yaw = (float(v) for v in world.road_point(s))
    return camera.Pose(x, y, z + ALTITUDE_M, 0.0, 0.0, yaw)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--world", default="world1")
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--tilt-deg", type=float, default=0.3, help="roll and pitch sigma [deg]")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    world = load_world(a.world)
    renderer = Renderer(world, RenderConfig(width=160, height=120, seed=3))
    s0, s1 = 150.0, min(262.0, float(world.length) - 10.0)
    builder = TerrainBuilder(res_m=0.5, world=world.name)
    for s in np.arange(s0, s1, 2.0):
        f = renderer.render(_pose(world, s), rng=int(s), outputs=("depth",))
        builder.add(f.depth, f.K, f.T_world_cam)
    terrain = builder.build()
    rng = np.random.default_rng(a.seed)
    rows = {False: [], True: []}
    for s in np.linspace(s0 + 10.0, s1 - 7.0, a.frames):
        truth = _pose(world, s)
        f = renderer.render(truth, rng=int(s) + 1, outputs=("depth",))
        roll, pitch = np.radians(rng.normal(0.0, a.tilt_deg, 2))
        est = camera.Pose(truth.x + BIAS[0], truth.y + BIAS[1], truth.z + BIAS[2], roll, pitch,
                          truth.yaw + BIAS[3])  # fmt: skip
        T_est = camera.world_from_camera(est)
        h, w = f.depth.shape
        ray = camera.pixel_rays(f.K, w, h)[h // 2, w // 2]
        p_cam = np.r_[ray * float(f.depth[h // 2, w // 2]), 1.0]
        p_true = (camera.world_from_camera(truth) @ p_cam)[:3]
        p_est = (T_est @ p_cam)[:3]
        for tilt in (False, True):
            reg = register_frame(f.depth, f.K, T_est, terrain, LocaliserConfig(tilt=tilt))
            q = apply_offset(p_est[None], T_est[:3, 3], reg.offset)[0]
            yaw_err = abs(math.degrees(reg.offset[3] + BIAS[3]))
            rows[tilt].append((reg.accepted, math.hypot(*(q - p_true)[:2]), yaw_err, reg.time_ms))
    print(f"{a.world}, {a.frames} frames, roll and pitch sigma {a.tilt_deg} deg")
    print("| fit | accepted | ground median / max [m] | yaw error median / max [deg] | ms median |")
    print("|---|---|---|---|---|")
    for tilt, v in rows.items():
        r = np.array(v)
        print(
            f"| {'6-dof, folded (tilt)' if tilt else '4-dof'} | {int(r[:, 0].sum())}/{len(r)} | "
            f"{np.median(r[:, 1]):.3f} / {r[:, 1].max():.3f} | "
            f"{np.median(r[:, 2]):.2f} / {r[:, 2].max():.2f} | {np.median(r[:, 3]):.1f} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
