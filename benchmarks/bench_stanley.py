"""Stanley's recovery from a large initial error: speed x initial offset -> settling.

The car (the kinematic bicycle with its steering lag and rate limit) starts off
PythonRobotics' Stanley course (the cubic spline through ax = [0, 100, 100, 50, 60],
ay = [0, 0, -30, -20, 0]) at a constant speed, displaced sideways and yawed, and the
default Stanley controller brings it back. The error is the chassis centre's lateral
offset from the course (the point the default law keeps on the path).

Run: ``.venv/bin/python -m benchmarks.run --only bench_stanley [--quick]`` or
``.venv/bin/python -m benchmarks.bench_stanley``.
"""

from __future__ import annotations

import dataclasses
import math
import sys

import numpy as np
from scipy.interpolate import CubicSpline

from uavguide.control.stanley import StanleyController, StanleyGains
from uavguide.control.trajectory import PathProgress, Trajectory
from uavguide.control.vehicle import PRIUS, BicycleModel, VehicleParams

COURSE_X = (0.0, 100.0, 100.0, 50.0, 60.0)  # [m] PythonRobotics' Stanley course
COURSE_Y = (0.0, 0.0, -30.0, -20.0, 0.0)  # [m]
SPEEDS = (5.0, 8.33, 10.0, 12.5, 15.0)  # [m/s]
# (lateral [m], heading [deg]), both + to the left of the path: the same signs point the
# car away from the path, opposite signs towards it
OFFSETS = ((1.0, 0.0), (3.0, 0.0), (5.0, 0.0), (0.0, 15.0), (0.0, 30.0), (3.0, 15.0),
           (5.0, 30.0), (5.0, -30.0))  # fmt: skip
SETTLE_BAND_M = 0.1  # [m] settled: within this of the path and staying
DT = 0.05  # [s] control tick (20 Hz, as the following loop)
T_MAX = 40.0  # [s]

NOTE = (
    "Constant speed on PythonRobotics' Stanley course (222 m, curvature up to 0.12 1/m), "
    "20 Hz, steering lag 0.1 s and rate limit 1 rad/s. Start offset: lateral (+left) and "
    "heading (+left; the same signs point away from the path). settle_s: the last time the "
    f"chassis centre is more than {SETTLE_BAND_M} m off the path (inf: never settles); "
    "overshoot_m: the largest excursion on the other side of the path; rms_after_m: the "
    "lateral RMS after settling; swings: crossings from one side of the band to the "
    "other; oscillates: 3 or more swings. settle_s_vs_exact: the same against the run "
    "from an exact start (within 0.1 m of it), whose largest error is exact_max_m (the "
    "law's own tracking error in the bends at that speed). *_nolimit: the same law "
    "without the feedback limit (yaw_rate_fb_max = inf)."
)


def course() -> Trajectory:
    """PythonRobotics' Stanley course as a ``Trajectory``: its natural cubic splines x(u),
    y(u) on the chord length u through the five points, sampled every 0.1 m of u (as its
    ``calc_spline_course(ax, ay, ds=0.1)``)."""
    pts = np.column_stack([COURSE_X, COURSE_Y])
    u = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])  # [m]
    spline = CubicSpline(u, pts, bc_type="natural")
    return Trajectory(spline(np.arange(0.0, u[-1], 0.1)))


def recovery_run(
    path: Trajectory,
    v: float,
    lateral_m: float,
    heading_deg: float,
    gains: StanleyGains | None = None,
    vehicle: VehicleParams = PRIUS,
    dt: float = DT,
    t_max: float = T_MAX,
) -> tuple[np.ndarray, np.ndarray]:
    """Drive ``path`` at constant speed ``v`` [m/s] from its start, displaced and yawed:
    (times [s], chassis-centre lateral errors [m], +left), until the end of the path."""
    x0, y0 = path.position(0.0)
    yaw0 = float(path.yaw(0.0))
    car = BicycleModel(
        vehicle,
        x0 - lateral_m * math.sin(yaw0),
        y0 + lateral_m * math.cos(yaw0),
        yaw0 + math.radians(heading_deg),
        v,
    )
    steering = StanleyController(path, gains or StanleyGains(), vehicle)
    progress = PathProgress(path, s0=None)
    state, times, errors = car.state, [], []
    for k in range(int(t_max / dt)):
        state = car.step(steering(state, dt).steer, 0.0, dt)  # accel 0: constant speed
        s, lateral = progress.update(state.x, state.y)
        times.append((k + 1) * dt)
        errors.append(lateral)
        if path.length - s < 1.0:
            break
    return np.array(times), np.array(errors)


def recovery_metrics(t: np.ndarray, e: np.ndarray, band: float = SETTLE_BAND_M) -> dict:
    """Settling time [s] (inf: never), overshoot [m], RMS after settling [m], swings."""
    outside = np.nonzero(np.abs(e) > band)[0]
    if len(outside) == 0:
        settle, after = 0.0, e
    elif outside[-1] == len(e) - 1:
        settle, after = math.inf, e[-1:]
    else:
        settle, after = float(t[outside[-1]]), e[outside[-1] + 1 :]
    sides = np.sign(e[outside]) if len(outside) else np.zeros(0)
    swings = int(np.count_nonzero(np.diff(sides) != 0))
    first_side = sides[0] if len(sides) else 0.0
    overshoot = max(0.0, float(np.max(-first_side * e))) if len(sides) else 0.0
    return {
        "settle_s": settle,
        "overshoot_m": overshoot,
        "rms_after_m": float(np.sqrt(np.mean(after**2))),
        "swings": swings,
        "oscillates": swings >= 3,
    }


def run(quick: bool = False) -> list[dict]:
    path = course()
    speeds = (8.33, 15.0) if quick else SPEEDS
    gains = StanleyGains()
    unlimited = dataclasses.replace(gains, yaw_rate_fb_max=math.inf)
    rows = []
    for v in speeds:
        _, e_exact = recovery_run(path, v, 0.0, 0.0, gains)
        for lateral, heading in OFFSETS:
            t, e = recovery_run(path, v, lateral, heading, gains)
            m = recovery_metrics(t, e)
            n = min(len(e), len(e_exact))  # tick-aligned: the same constant speed
            m_ref = recovery_metrics(t[:n], e[:n] - e_exact[:n])
            m0 = recovery_metrics(*recovery_run(path, v, lateral, heading, unlimited))
            rows.append(
                {
                    "v_mps": v,
                    "lateral_m": lateral,
                    "heading_deg": heading,
                    **m,
                    "settle_s_vs_exact": m_ref["settle_s"],
                    "exact_max_m": float(np.max(np.abs(e_exact))),
                    "settle_s_nolimit": m0["settle_s"],
                    "swings_nolimit": m0["swings"],
                }
            )
    return rows


def main(argv: list[str] | None = None) -> int:
    from benchmarks.run import markdown_table

    quick = "--quick" in (sys.argv[1:] if argv is None else argv)
    print(NOTE + "\n")
    print(markdown_table(run(quick=quick)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
