"""Scoring a following run from the simulator's truth, after the loop.

Metrics (``RUN2/metrics.json``; "true" = the simulator's car and world):
- ``completed``: the true car reached the goal (the true road's end, or the part of it a
  ``max_distance_m`` run covers) never off the road, and drove at most ``max_overrun_m``
  past it (``overrun_m``: a map longer than the road leads the car off its end). The
  errors below are scored up to that moment.
- ``time_s``: sim time to the goal (``loop_time_s``: until the loop ended);
  ``time_min_s``: physical minimum time over the same stretch of the TRUE centre line
  with the reference limits (cap 9.72 m/s, a_lat 4.0, accel 2.5, brake 4.0,
  ``control.speed_profile``); ``time_ratio`` = time_s / time_min_s.
- ``cross_track_rms_m``/``_max_m``: true chassis centre vs the true centre line
  (``world.project_to_road``), over control ticks.
- ``heading_error_rms_deg``: true car yaw vs the true road's heading at its projection
  (includes the kinematic side-slip of the body in bends, ~15 deg on a 5 m hairpin);
  ``course_error_rms_deg``: the chassis centre's direction of travel (yaw + slip) instead.
- ``detection_rate``: share of camera ticks with a measurement the tracker accepted.
- ``window_rate``: share of camera ticks that rendered only the detection window;
  ``pixel_share``: pixels rendered and searched per tick / the full frame's, mean.
- ``in_view_rate``: share of camera ticks with the whole true car (its 8 box corners)
  inside the image.
- ``min_altitude_margin_m``: 20 m minus the largest true height of the drone above the
  ground below it (``world.ground_height``); >= 0 means the 20 m rule always held.
- ``realtime_factor``: sim seconds / wall seconds of the loop (world and renderer setup
  excluded, reported as ``setup_s``); ``tick_ms``: the split per control tick;
  ``render_process_cpu_ms``: the render process's CPU per tick.
- ``position_error_mean_m``/``_max_m``, ``heading_estimate_error_rms_deg``,
  ``speed_error_rms_mps``: the estimate vs the true car (the estimate is in the map's
  frame, so this includes the frame's offset).
- ``sensors``, ``localisation`` (``map``, or ``gnss``: the estimate as it is; ``ideal``
  sensors register nothing): the drone's own pose (``navigation``).
  ``drone_position_error_mean_m`` / ``_max_m``: the drone's position estimate (map frame)
  against its true position, both in the map's frame: the map is in the summer
  estimate's frame, so the best rigid 2D fit of the map to the true road
  (``mapping.metrics.rigid_fit_2d``) takes the estimate into the world first.
  ``registration_rate``: share of the registrations tried (every ``registration_every``-th
  camera frame) that the localiser accepted (None without registration);
  ``registrations``, ``register_ms`` (wall time of one); ``filter_restarts``: how often
  fixes that agreed with each other, not with the filter, restarted it.
"""

from __future__ import annotations

import math

import numpy as np

from uavguide.angles import wrap_angle
from uavguide.car import paint_class
from uavguide.control.speed_profile import REFERENCE_LIMITS, physical_profile, profile_time
from uavguide.control.trajectory import Trajectory
from uavguide.pipeline.following.config import car_paint_rgb
from uavguide.pipeline.mapping.metrics import rigid_fit_2d
from uavguide.rules import MAX_HEIGHT_M

LOG_COLUMNS = (
    "t", "x", "y", "yaw", "v_true", "steer", "x_est", "y_est", "yaw_est", "v_est", "v_ref",
    "steer_cmd", "accel_cmd", "drone_x", "drone_y", "drone_z", "drone_yaw", "height_meas",
    "lost", "drone_x_est", "drone_y_est",
)  # fmt: skip


def _rms(a: np.ndarray) -> float:
    a = a[np.isfinite(a)]
    return float(np.sqrt(np.mean(a * a))) if len(a) else math.nan


def _amax(a: np.ndarray) -> float:
    a = a[np.isfinite(a)]
    return float(np.max(np.abs(a))) if len(a) else math.nan


def truth_log(world, vehicle, raw: dict) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """The per-tick log (``LOG_COLUMNS``, the camera ticks' columns joined on time, and
    the true errors), with the course error and the estimate's heading error [rad]."""
    r = raw["rows"]
    log = {name: r[:, i] for i, name in enumerate(LOG_COLUMNS)}
    n = len(r)
    s_true, lateral = world.project_to_road(log["x"], log["y"]) if n else (np.zeros(0),) * 2
    s_true, lateral = np.atleast_1d(s_true), np.atleast_1d(lateral)
    road_yaw = np.atleast_1d(world.road_point(s_true)[3]) if n else np.zeros(0)
    heading_err = np.atleast_1d(wrap_angle(log["yaw"] - road_yaw)) if n else np.zeros(0)
    vp = vehicle
    slip = np.arctan(vp.rear_axle * np.tan(log["steer"]) / vp.wheelbase)  # [rad] at the centre
    course_err = np.atleast_1d(wrap_angle(heading_err + slip)) if n else np.zeros(0)
    pos_err = np.hypot(log["x_est"] - log["x"], log["y_est"] - log["y"])
    yaw_est_err = np.atleast_1d(wrap_angle(log["yaw_est"] - log["yaw"])) if n else pos_err
    ground = world.ground_height(log["drone_x"], log["drone_y"]) if n else np.zeros(0)
    height_agl = log["drone_z"] - ground
    # camera-tick columns joined on time (NaN on control ticks without a frame)
    cam = raw["cam"]
    idx = np.searchsorted(log["t"], cam[:, 0] - 1e-9) if n else np.zeros(0, int)
    ok = idx < n
    for j, name in ((1, "accepted"), (2, "in_view"), (3, "n_detections")):
        col = np.full(n, np.nan)
        col[idx[ok]] = cam[ok, j]
        log[name] = col
    log.update(s_true=s_true, cross_track=lateral, heading_err=heading_err, pos_err=pos_err,
               height_agl=height_agl)  # fmt: skip
    return log, course_err, yaw_est_err


def _min_time(world, goal_true: float) -> float:
    """[s] physical minimum time from the start to ``goal_true`` [m] on the TRUE centre
    line with the reference limits."""
    true_path = Trajectory(world.centerline[:, :2])
    ref = physical_profile(true_path, REFERENCE_LIMITS, ds=0.1, v_start=0.0)
    keep = ref.s <= goal_true
    return profile_time(np.append(ref.s[keep], goal_true),
                        np.append(ref.v[keep], ref.speed(goal_true)))  # fmt: skip


def _per_tick_ms(timer: dict, total_s: float, ticks: int) -> dict[str, float]:
    ms = {k: 1e3 * v / ticks for k, v in timer.items()}
    ms["total"] = 1e3 * total_s / ticks
    return ms


def score_run(world, loop, raw: dict) -> tuple[dict, dict[str, np.ndarray]]:
    """Metrics (see the module doc) and the per-tick log columns, from truth after the loop."""
    cfg = loop.cfg
    log, course_err, yaw_est_err = truth_log(world, loop.vehicle, raw)
    n, cam = len(raw["rows"]), raw["cam"]
    s_true, lateral = log["s_true"], log["cross_track"]
    heading_err, pos_err, height_agl = log["heading_err"], log["pos_err"], log["height_agl"]

    # The goal on the true road: its end, or where the map's goal point projects for a
    # partial run. Errors are scored until the true car first reaches it; driving on past
    # the road's end (a map longer than the road) is ``overrun_m``, not cross-track.
    goal_true = world.length
    if cfg.max_distance_m > 0:
        gx, gy = loop.path.position(loop.goal_s)
        goal_true = min(world.length, float(world.project_to_road(gx, gy)[0]))
    hit = np.flatnonzero(s_true >= goal_true - 1e-3)
    end = int(hit[0]) + 1 if len(hit) else n  # ticks scored
    step = np.hypot(np.diff(log["x"]), np.diff(log["y"])) if n > 1 else np.zeros(0)
    overrun_m = float(step[end - 1 :].sum()) if len(hit) else 0.0
    time_min = _min_time(world, goal_true)
    scored = slice(0, end)
    lateral_s = lateral[scored]
    off_road = bool(end and np.any(np.abs(lateral_s) > world.road_width / 2.0))
    reached = bool(len(hit)) or bool(n and s_true[-1] >= goal_true - cfg.end_tolerance_m)
    completed = reached and not off_road and overrun_m <= cfg.max_overrun_m
    time_s = float(log["t"][end - 1]) if len(hit) else float(raw["sim_s"])
    valid = np.isfinite(pos_err)
    ticks = max(1, n)
    tick_ms = _per_tick_ms(raw["timer"], raw["wall_s"], ticks)
    tick_cpu_ms = _per_tick_ms(raw["timer_cpu"], raw["cpu_s"], ticks)
    metrics = {
        "world": world.name,
        "state": cfg.state,
        "speed_profile": cfg.speed_profile,
        "gains": cfg.gains,
        "completed": bool(completed),
        "stop_reason": raw["stop_reason"],
        "time_s": time_s,
        "time_min_s": float(time_min),
        "time_ratio": time_s / time_min if time_min > 0 else math.nan,
        "distance_m": float(s_true[-1]) if n else 0.0,
        "goal_m": goal_true,
        "cross_track_rms_m": _rms(lateral_s),
        "cross_track_max_m": _amax(lateral_s),
        "heading_error_rms_deg": math.degrees(_rms(heading_err[scored])),
        "course_error_rms_deg": math.degrees(_rms(course_err[scored])),
        "overrun_m": overrun_m,
        "loop_time_s": float(raw["sim_s"]),
        "detection_rate": float(cam[:, 1].mean()) if len(cam) else 0.0,
        # share of camera ticks rendered and searched as a window, and of pixels rendered
        "window_rate": float((cam[:, 4] < 1.0).mean()) if len(cam) else 0.0,
        "pixel_share": float(cam[:, 4].mean()) if len(cam) else 0.0,
        "in_view_rate": float(cam[:, 2].mean()) if len(cam) else 0.0,
        "min_altitude_margin_m": MAX_HEIGHT_M - float(np.max(height_agl)) if n else math.nan,
        "max_height_agl_m": float(np.max(height_agl)) if n else math.nan,
        "mean_height_agl_m": float(np.mean(height_agl)) if n else math.nan,
        "position_error_mean_m": float(np.mean(pos_err[valid])) if valid.any() else math.nan,
        "position_error_max_m": float(np.max(pos_err[valid])) if valid.any() else math.nan,
        "heading_estimate_error_rms_deg": math.degrees(_rms(yaw_est_err)),
        "speed_error_rms_mps": _rms(log["v_est"] - log["v_true"]),
        "max_speed_mps": float(np.max(log["v_true"])) if n else 0.0,
        "realtime_factor": time_s / raw["wall_s"] if raw["wall_s"] > 0 else math.nan,
        "wall_s": float(raw["wall_s"]),
        # CPU seconds of this process (all its threads): on a shared machine wall time
        # also counts other people's work
        "cpu_s": float(raw["cpu_s"]),
        "realtime_factor_cpu": time_s / raw["cpu_s"] if raw["cpu_s"] > 0 else math.nan,
        "ticks": n,
        "camera_frames": len(cam),
        "tick_ms": {k: round(v, 3) for k, v in tick_ms.items()},
        "tick_cpu_ms": {k: round(v, 3) for k, v in tick_cpu_ms.items()},
        # what the render process's cores gave each tick (with this process's total,
        # the machine's load): 0 when frames render in this process
        "render_process_cpu_ms": round(1e3 * raw.get("render_cpu_s", 0.0) / ticks, 3),
    }
    metrics.update(_navigation_scores(world, loop, raw, log, scored))
    rgb = car_paint_rgb(loop.cfg)
    metrics["car_paint"] = {"spec": loop.cfg.car_paint, "rgb": list(rgb),
                            "class": paint_class(rgb)}  # fmt: skip
    return metrics, log


def _navigation_scores(world, loop, raw: dict, log: dict, scored: slice) -> dict:
    """The drone's own pose: its error in the map's frame and the registration's figures."""
    nav = raw.get("navigation", {})
    out = {"sensors": loop.cfg.sensors.profile, "localisation": nav.get("localisation"),
           "drone_position_error_mean_m": math.nan, "drone_position_error_max_m": math.nan,
           "registration_rate": nav.get("registration_rate"),
           "registrations": nav.get("registrations", 0),
           "register_ms": nav.get("register_ms"),
           "final_offset": nav.get("final_offset"),
           "filter_restarts": nav.get("filter_restarts")}  # fmt: skip
    est = np.column_stack([log["drone_x_est"], log["drone_y_est"]])[scored]
    if len(est):
        R, t = rigid_fit_2d(loop.map_xyz[:, :2], world.centerline[:, :2])  # map -> world
        true = np.column_stack([log["drone_x"], log["drone_y"]])[scored]
        err = np.linalg.norm(est @ R.T + t - true, axis=1)
        out["drone_position_error_mean_m"] = float(err.mean())
        out["drone_position_error_max_m"] = float(err.max())
    return out


SUMMARY_KEYS = (
    "world", "state", "completed", "time_s", "time_ratio", "cross_track_rms_m",
    "cross_track_max_m", "heading_error_rms_deg", "detection_rate", "in_view_rate",
    "min_altitude_margin_m", "position_error_mean_m", "drone_position_error_mean_m",
    "registration_rate", "realtime_factor",
)  # fmt: skip


def summary_row(metrics: dict) -> dict:
    """The row of a run in the printed summary table."""
    return {k: metrics.get(k, "") for k in SUMMARY_KEYS}
