"""The mapping flight's scores, its flight log and the summary rows of a batch.

Ground truth (the world's centre line, the rendered semantic mask, the terrain height)
is used here only, to score; nothing here feeds back into the flight.

Metrics: ``centerline_error_mean_m`` / ``_max_m`` / ``_rms_m`` and ``coverage``
(``perception.road.map_errors.centerline_errors`` against the true centre line),
``road_iou_mean`` (segmentation vs the rendered truth mask every ``iou_every``-th frame),
``flight_time_s`` (simulated), ``realtime_factor`` (simulated s per wall s of the loop;
setup and map building are ``setup_s``/``build_s``), ``frames``, ``lost_events``,
``segmenter``, ``map_segmenter``, ``end_survey`` (which estimate was used and how far each
lay past the true end), ``completed`` (the flight ended at the road's end: it recognised an
end, built a map, and stopped within ``END_TOLERANCE_M`` of the true end along the road;
a false end halfway is not a completed flight), ``end_error_m`` (the
drone's final distance along the road to the true end), ``frames_binned`` (read out
binned, ``flight_binning``), ``max_height_above_ground_m`` (true, the rule is 20 m),
``tick_ms`` / ``tick_cpu_ms`` (split per tick; CPU of the loop's own thread),
``map_worker_cpu_ms`` and ``render_process_cpu_ms`` (the map worker's and the render
process's CPU per tick: with the loop's, what the flight asks of the machine's cores),
``sensors`` (the pose estimate's profile), ``pose_error_mean_m`` / ``_max_m`` (the
horizontal error of the estimate the flight decides on, the map's frame, over the
flight), ``smoother`` (the summer smoother, ``perception.flight_smoother``: frames, registrations
tried and used, outliers dropped, ms a registration, seconds; None when off or exact) with
``smoothed_pose_error_mean_m`` / ``_max_m`` (the map frames' smoothed horizontal
positions against the truth),
``centerline_error_aligned_mean_m`` / ``_max_m`` (the same errors after the best rigid
2D fit of the map to the true road, ``rigid_fit_2d``: the map is in the summer
estimate's frame, and absolute error cannot beat the GNSS) and ``map_alignment`` (that
fit: shift [m] and rotation [deg]), ``end_edge`` (the map's measured end, with
``map_end_edge``: frames that found an end edge, the whole ones it took, and its point in
that fit against the true end, ``past_true_end_m`` along and ``across_m``),
``noisy_model_frames`` ([noisy, all] frames the flight's segmenter gave its model for
noisier depth, ``noisy_learned_model``; None without one).
"""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np

from uavguide.config import atomic_write_text
from uavguide.perception.road.map_errors import centerline_errors

# [m] a flight that stops farther than this before the true end did not map the road; the
# flights that end at the end stop 0-1.6 m before it (world1-3, seed:41..60)
END_TOLERANCE_M = 10.0
# x_map, y_map: the estimate in the map's frame (the summer smoother's poses, laid after the
# flight; the estimate as it is without the smoother)
FLIGHT_COLUMNS = ("t", "x", "y", "z", "yaw", "x_est", "y_est", "state", "height_meas",
                  "height_true", "speed_cmd", "seg_ok", "z_est", "yaw_est", "x_map",
                  "y_map")  # fmt: skip
SUMMARY_KEYS = ("world", "road_length_m", "completed", "centerline_error_mean_m",
                "centerline_error_max_m", "coverage", "road_iou_mean", "lost_events",
                "flight_time_s", "realtime_factor")  # fmt: skip
_SHORT = {"road_length_m": "length_m", "centerline_error_mean_m": "err_mean_m",
          "centerline_error_max_m": "err_max_m", "road_iou_mean": "iou",
          "flight_time_s": "flight_s", "realtime_factor": "realtime"}  # fmt: skip


def rigid_fit_2d(points_xy, true_line_xy, iterations: int = 100):
    """(R (2, 2), t (2,)) of the best rigid 2D fit of ``points_xy`` (N, 2) to the polyline
    ``true_line_xy`` (M, 2): R @ p + t lies on it in the least-squares sense. Iterated
    closest points: each point is matched to the nearest point of the densified line, the
    fit is Kabsch/Umeyama's (SVD of the cross-covariance, no scale), until it settles."""
    from scipy.spatial import cKDTree

    p = np.asarray(points_xy, dtype=float)[:, :2]
    line = np.asarray(true_line_xy, dtype=float)[:, :2]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    q = np.union1d(s, np.arange(0.0, s[-1], 0.05))  # [m] every 5 cm along the line
    tree = cKDTree(np.column_stack([np.interp(q, s, line[:, 0]), np.interp(q, s, line[:, 1])]))
    R, t = np.eye(2), np.zeros(2)
    for _ in range(iterations):
        q = tree.data[tree.query(p @ R.T + t)[1]]  # matched true points (N, 2)
        pm, qm = p.mean(axis=0), q.mean(axis=0)
        U, _, Vt = np.linalg.svd((q - qm).T @ (p - pm))  # cross-covariance (2, 2)
        D = np.diag([1.0, np.sign(np.linalg.det(U @ Vt))])  # a rotation, not a reflection
        R_new = U @ D @ Vt
        t_new = qm - R_new @ pm
        done = np.allclose(R_new, R, atol=1e-9) and np.allclose(t_new, t, atol=1e-6)
        R, t = R_new, t_new
        if done:
            break
    return R, t


def aligned_errors(map_points, true_points) -> tuple[dict, np.ndarray, np.ndarray]:
    """``centerline_errors`` of the map after ``rigid_fit_2d`` to the true line, with the
    fit (R, t)."""
    m = np.asarray(map_points, dtype=float)[:, :2]
    R, t = rigid_fit_2d(m, true_points)
    return centerline_errors(m @ R.T + t, true_points), R, t


def _pose_errors(rows: np.ndarray) -> tuple[float | None, float | None]:
    """Mean and max [m] of the pose estimate's horizontal error over the flight log."""
    if not len(rows):
        return None, None
    e = np.hypot(rows[:, 5] - rows[:, 1], rows[:, 6] - rows[:, 2])
    return float(e.mean()), float(e.max())


def _smoothed_errors(res: dict, cfg) -> tuple[float | None, float | None]:
    """Mean and max [m] of the map frames' smoothed horizontal positions' error."""
    sm, rows = res.get("smoothed"), res["rows"]
    if sm is None or not len(rows):
        return None, None
    k = np.clip(np.round(sm.times * cfg.camera_hz).astype(int), 0, len(rows) - 1)
    xy = sm.pivots[:, :2] + sm.corrections[:, :2]
    e = np.hypot(xy[:, 0] - rows[k, 1], xy[:, 1] - rows[k, 2])
    return float(e.mean()), float(e.max())


def iou(pred: np.ndarray, truth: np.ndarray) -> float | None:
    """Intersection over union of two (H, W) bool masks; None when both are empty."""
    union = int((pred | truth).sum())
    if union == 0:
        return None
    return float((pred & truth).sum()) / union


def with_true_heights(rows: np.ndarray, world) -> np.ndarray:
    """The flight log with its ``height_true`` column (the drone's true height above the
    ground below it: scoring only, so not computed in the loop)."""
    if len(rows):
        rows[:, 9] = rows[:, 3] - world.ground_height(rows[:, 1], rows[:, 2])
    return rows


def write_flight_csv(path: Path, rows: np.ndarray) -> None:
    out = io.StringIO()
    out.write(",".join(FLIGHT_COLUMNS) + "\n")
    if len(rows):
        np.savetxt(out, rows, delimiter=",", fmt="%.6g")
    atomic_write_text(path, out.getvalue())


def _end_error(world, rows: np.ndarray) -> float | None:
    if not len(rows):
        return None
    s_end, _ = world.project_to_road(rows[-1, 1], rows[-1, 2])
    return float(world.length - float(s_end))


def _completed(final_state: str, road_map, end_error: float | None) -> bool:
    """The flight recognised an end, built a map and stopped at the true end (truth scores)."""
    return (final_state == "end" and road_map is not None and end_error is not None
            and end_error <= END_TOLERANCE_M)  # fmt: skip


def _survey_scores(world, survey: dict) -> dict:
    """The end survey's record, with how far [m] past the true end (along the road's last
    direction) its first estimate, the survey mask's end and the end it settled on lay."""
    out = dict(survey)
    end, d = _true_end(world)
    for key in ("first_estimate", "mask_end", "end"):
        if key in survey:
            out[f"{key}_past_true_end_m"] = float((np.asarray(survey[key]) - end) @ d)
    return out


def _true_end(world) -> tuple[np.ndarray, np.ndarray]:
    """The true road's end point (2,) and its last direction (2,), unit."""
    x, y, _, yaw = (np.asarray(v).item() for v in world.road_point(np.array([world.length])))
    return np.array([x, y]), np.array([math.cos(yaw), math.sin(yaw)])


def _end_edge_scores(world, res: dict, R, t) -> dict | None:
    """The map's measured end (the flight's ``measured_end``): how many frames found an
    edge, how many whole ones it took, and where its point lies against the true end after
    the map's rigid fit ``R``, ``t``: metres past the end along the road's last direction
    and across it (left +). None when off."""
    edges, end = res.get("end_edges"), res.get("measured_end")
    if edges is None:
        return None
    out = {"frames": len(edges), "whole": 0 if end is None else int(end[2])}
    if end is not None and R is not None:
        true_end, d = _true_end(world)
        rel = R @ np.asarray(end[0], float) + t - true_end
        out["past_true_end_m"] = float(rel @ d)
        out["across_m"] = float(rel @ (-d[1], d[0]))
    return out


def flight_metrics(world, cfg, res: dict, road_map, build_error: str, build_s: float,
                   t_world: float) -> dict:  # fmt: skip
    """The metrics of one flight (``flight.fly``'s ``res``) and its map."""
    timer, frames = res["timer"], max(1, res["frames"])
    rows = res["rows"]
    err = {"mean": None, "max": None, "rms": None, "coverage": 0.0}
    aligned, fit, R, t = {"mean": None, "max": None}, None, None, None
    if road_map is not None:
        err = centerline_errors(road_map.centerline, world.centerline)
        aligned, R, t = aligned_errors(road_map.centerline, world.centerline)
        fit = {"shift_m": [float(v) for v in t],
               "rotation_deg": math.degrees(math.atan2(R[1, 0], R[0, 0]))}  # fmt: skip
    pose_mean, pose_max = _pose_errors(rows)
    smooth_mean, smooth_max = _smoothed_errors(res, cfg)
    sim, wall = res["flight_time_s"], res["loop_wall_s"]
    cpu = sum(timer.cpu.values())
    heights = rows[:, 9] if len(rows) else np.zeros(0)
    end_error = _end_error(world, rows)
    return {
        "world": world.name,
        "segmenter": cfg.segmenter,
        "map_segmenter": cfg.map_segmenter,
        "completed": _completed(res["final_state"], road_map, end_error),
        "final_state": res["final_state"],
        "road_length_m": float(world.length),
        "map_length_m": float(road_map.length) if road_map is not None else 0.0,
        "centerline_error_mean_m": err["mean"],
        "centerline_error_max_m": err["max"],
        "centerline_error_rms_m": err["rms"],
        "coverage": err["coverage"],
        "centerline_error_aligned_mean_m": aligned["mean"],
        "centerline_error_aligned_max_m": aligned["max"],
        "map_alignment": fit,
        "sensors": cfg.sensors.profile,
        "sensors_seed": cfg.sensors.seed,
        "pose_error_mean_m": pose_mean,
        "pose_error_max_m": pose_max,
        "smoother": None if res.get("smoothed") is None else res["smoothed"].summary,
        "smoothed_pose_error_mean_m": smooth_mean,
        "smoothed_pose_error_max_m": smooth_max,
        "road_iou_mean": float(np.mean(res["ious"])) if res["ious"] else None,
        "iou_frames": len(res["ious"]),
        "flight_time_s": sim,
        "realtime_factor": sim / wall if wall > 0 else None,
        "realtime_factor_cpu": sim / cpu if cpu > 0 else None,
        "frames": res["frames"],
        "frames_binned": res["frames_binned"],
        "frames_mapped": res["mapper"].n_frames,
        "lost_events": res["lost_events"],
        "end_error_m": end_error,
        "noisy_model_frames": res.get("noisy_model_frames"),
        "end_survey": _survey_scores(world, res["end_survey"]),
        "end_edge": _end_edge_scores(world, res, R, t),
        "path_length_m": res["path_length_m"],
        "max_height_above_ground_m": float(heights.max()) if len(heights) else None,
        "min_height_above_ground_m": float(heights.min()) if len(heights) else None,
        "tick_ms": {k: 1e3 * v / frames for k, v in timer.total.items()},
        "tick_cpu_ms": {k: 1e3 * v / frames for k, v in timer.cpu.items()},
        "map_worker_cpu_ms": 1e3 * res["worker_cpu_s"] / frames,
        "render_process_cpu_ms": 1e3 * res["render_cpu_s"] / frames,
        "loop_wall_s": wall,
        "setup_s": res["setup_s"] + t_world,
        "build_s": build_s,
        "map_error": build_error,
    }


def fmt(v) -> str:
    return "n/a" if v is None else f"{v:.3g}"


def summary_row(metrics: dict) -> dict:
    return {_SHORT.get(k, k): metrics.get(k, "") for k in SUMMARY_KEYS}


def aggregate_row(rows: list[dict]) -> dict:
    """Completed count; means of the errors and IoU; worst max error, coverage, realtime."""
    agg: dict = {"world": f"all ({len(rows)})"}

    def vals(k):
        v = np.array([r[k] for r in rows if isinstance(r.get(k), (int, float))
                      and not isinstance(r.get(k), bool)], float)  # fmt: skip
        return v[np.isfinite(v)]

    agg["length_m"] = float(vals("length_m").mean()) if len(vals("length_m")) else ""
    agg["completed"] = f"{sum(bool(r['completed']) for r in rows)}/{len(rows)}"
    for k, how in (("err_mean_m", np.mean), ("err_max_m", np.max), ("coverage", np.min),
                   ("iou", np.mean), ("lost_events", np.sum), ("flight_s", np.mean),
                   ("realtime", np.min)):  # fmt: skip
        v = vals(k)
        agg[k] = float(how(v)) if len(v) else ""
    return agg
