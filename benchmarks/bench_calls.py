"""Per-tick calls of the following: Stanley steering, the speed command, a 100 Hz bicycle
step and a tracker step, each on world1's true centre line, and the detector's input
(``preprocess.make_input``) of a 320x240 frame over world1, each against its budget.

The budgets are checked here, where the numbers are recorded, not in ``make test``: on a
shared CI machine timed asserts would fail at random.

Run: ``.venv/bin/python -m benchmarks.run --only bench_calls [--quick]``.
"""

from __future__ import annotations

import sys

import numpy as np

from benchmarks.timing import call_times
from uavguide.control.longitudinal import speed_command
from uavguide.control.speed_profile import physical_profile
from uavguide.control.stanley import stanley_steer
from uavguide.control.trajectory import Trajectory
from uavguide.control.vehicle import BicycleModel, VehicleState
from uavguide.datasets.centerline import road_centerline
from uavguide.datasets.world import NAMED_WORLDS, load_world
from uavguide.perception.preprocess import make_input
from uavguide.perception.tracker import CarTracker

NOTE = (
    "Median and 95th percentile wall time of one call, over calls spread along the road "
    "(world1's true centre line, the car 0.2 m off it and 0.05 rad yawed, at 6 m/s). "
    "Budget: what one 20 Hz control tick (50 ms, of which the camera frame takes most) can "
    "spend on the call; the bicycle is stepped 5 times a tick (100 Hz). make_input: the "
    "detector's input planes from a whole 320x240 frame (the following passes a window, "
    "smaller), car in view, drone 17 m up."
)

DT = 0.05  # [s] control tick


def _frames(path: Trajectory, n: int = 8) -> list[tuple]:
    """(rgb, depth) of ``n`` 320x240 winter frames along world1, the car below the drone."""
    from uavguide.datasets.render import RenderConfig, Renderer
    from uavguide.perception.camera import Pose

    world = load_world("world1")
    renderer = Renderer(world, RenderConfig(width=320, height=240, look="winter", seed=0))
    frames = []
    for s in np.linspace(20.0, path.length - 20.0, n):
        x, y = path.position(s)
        yaw = float(path.yaw(s))
        car = renderer.set_car(float(x), float(y), yaw)
        f = renderer.render(Pose(float(x), float(y), car.z + 17.0, 0.0, 0.0, yaw))
        frames.append((f.rgb, f.depth))
    return frames


def _time_us(fn, args: list, reps: int) -> tuple[float, float]:
    """(median, p95) [us] of ``fn(*a)`` over ``reps`` passes through ``args``."""
    costs = call_times(lambda a: fn(*a), args, reps, warmup=5) * 1e6
    return float(np.median(costs)), float(np.percentile(costs, 95))


def run(quick: bool = False) -> list[dict]:
    reps = 300 if quick else 3000
    centerline, _ = road_centerline(NAMED_WORLDS["world1"])
    path = Trajectory(centerline[:, :2])
    profile = physical_profile(path)
    s_grid = np.linspace(5.0, path.length - 5.0, 200)
    states = []
    for s in s_grid:
        x, y = path.position(s)
        yaw = float(path.yaw(s))
        nx, ny = -np.sin(yaw), np.cos(yaw)
        states.append((VehicleState(x + 0.2 * nx, y + 0.2 * ny, yaw + 0.05, 6.0), float(s)))
    car = BicycleModel(v=6.0)
    tracker = CarTracker()
    tracker.step(DT, (0.0, 0.0, 0.0))
    k = [0]

    def track_step():
        k[0] += 1
        tracker.step(DT, (0.3 * k[0], 0.0, 0.0), 0.0)

    calls = [
        (
            "stanley_steer",
            lambda st, s: stanley_steer(st, path, s_hint=s, prev_steer=0.0, dt=DT),
            states,
            200.0,
        ),
        ("speed_command", lambda st, s: speed_command(st, s, profile), states, 200.0),
        ("bicycle step (x5 a tick)", lambda: car.step(0.1, 0.2, 0.01), [()], 100.0),
        ("tracker step", track_step, [()], 500.0),
    ]
    frames = _frames(path)
    for channels in ("depth", "rgbd"):
        calls.append((f"make_input 320x240 {channels}",
                      lambda rgb, depth, c=channels: make_input(rgb, depth, c, (320, 240)),
                      frames, 1500.0))  # fmt: skip
    rows = []
    for name, fn, args, budget in calls:
        med, p95 = _time_us(fn, args, reps)
        rows.append(
            {
                "call": name,
                "median_us": med,
                "p95_us": p95,
                "budget_us": budget,
                "within": "yes" if med <= budget else "NO",
            }
        )
    return rows


def main() -> int:
    rows = run(quick="--quick" in sys.argv)
    for r in rows:
        print(
            f"{r['call']:<26} {r['median_us']:8.1f} us  p95 {r['p95_us']:8.1f} us"
            f"  budget {r['budget_us']:.0f} us  {r['within']}"
        )
    return 0 if all(r["within"] == "yes" for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
