"""A run as a ROS 2 bag (rosbag2, MCAP): ``uavguide map/follow/mission ... --bag``.

During the loop, ``CameraRecorder.frame`` keeps each camera frame the loop acted on (the
JPEG and the 16-bit depth, encoded at once so memory stays small) with its intrinsics,
the camera pose it was rendered from and, while following, the detection the loop
picked. After the run, ``write_following_bag`` (or ``write_mapping_bag``: the summer
flight's depth frames, the drone's true and estimated poses, the guidance's state and
the map) writes RUN/bag/ in time order on the simulation clock. The following's topics:

| topic | type | what |
|---|---|---|
| /drone/camera/image/compressed | sensor_msgs/msg/CompressedImage | the RGB the detector saw |
| /drone/camera/depth | sensor_msgs/msg/Image (16UC1, mm) | its depth |
| /drone/camera/camera_info | sensor_msgs/msg/CameraInfo | its intrinsics (the window's) |
| /drone/camera/detections | visualization_msgs/msg/ImageMarker | the picked car's box and heading |
| /tf | tf2_msgs/msg/TFMessage | map -> drone, drone_est, car, car_est, drone/camera_optical |
| /map/centerline, /world/road | nav_msgs/msg/Path | the summer map's centre line; the true road |
| /car/cmd/steering, /car/cmd/accel | std_msgs/msg/Float64 | the commands [rad], [m/s^2] |
| /car/speed, /car/speed_est, /car/speed_ref | std_msgs/msg/Float64 | [m/s] |
| /car/cross_track | std_msgs/msg/Float64 | [m], against the true road |

The camera sees a window of the frame while it tracks the car (the detector's input), so
the image size and CameraInfo change from message to message. Frames named ``*_est`` are
what the system believes; the others are the simulator's truth (for a viewer to compare;
the loop never read them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from uavguide.datasets import bags

SCALARS = (  # (log column, topic)
    ("steer_cmd", "/car/cmd/steering"),
    ("accel_cmd", "/car/cmd/accel"),
    ("v_true", "/car/speed"),
    ("v_est", "/car/speed_est"),
    ("v_ref", "/car/speed_ref"),
    ("cross_track", "/car/cross_track"),
)


@dataclass
class _Shot:
    t: float  # [s] when the frame was taken
    jpeg: bytes | None
    depth_mm: np.ndarray  # (H, W) uint16
    K: np.ndarray  # (3, 3) of the window
    T_world_cam: np.ndarray  # (4, 4) the pose it was rendered from
    corners: np.ndarray  # (n, 4, 2) [px] the picked detection's box (n = 0 or 1)
    headings: np.ndarray  # (n,) [rad] in the image


@dataclass
class CameraRecorder:
    """The camera frames of a following run, kept for its bag."""

    jpeg_quality: int = bags.JPEG_QUALITY
    shots: list[_Shot] = field(default_factory=list)

    def frame(self, t: float, seen, meas=None) -> None:
        """One camera frame as the loop saw it (``seen``: a ``datasets.render.Frame``, maybe
        a window) and, while following, the loop's ``Measurement`` of it."""
        jpeg = None if seen.rgb is None else bags.encode_jpeg(seen.rgb, self.jpeg_quality)
        depth_mm = bags.depth_to_mm(seen.depth)
        corners, headings = np.zeros((0, 4, 2)), np.zeros(0)
        if meas is not None and meas.box is not None:
            x1, y1, x2, y2 = (float(v) for v in meas.box)
            corners = np.array([[[x1, y1], [x2, y1], [x2, y2], [x1, y2]]])
            headings = np.array([meas.heading_image if meas.heading_image is not None else 0.0])
        self.shots.append(_Shot(float(t), jpeg, depth_mm, np.array(seen.K, float),
                                np.array(seen.T_world_cam, float), corners, headings))  # fmt: skip


def _tf_frames(log: dict, i: int) -> dict[str, tuple[str, np.ndarray]]:
    pose = bags.pose_matrix
    frames = {
        "car": (bags.MAP_FRAME, pose(log["x"][i], log["y"][i], 0.0, log["yaw"][i])),
        "drone": (
            bags.MAP_FRAME,
            pose(log["drone_x"][i], log["drone_y"][i], log["drone_z"][i], log["drone_yaw"][i]),
        ),  # fmt: skip
    }
    x_est, y_est, yaw_est = log["x_est"][i], log["y_est"][i], log["yaw_est"][i]
    if all(math.isfinite(v) for v in (x_est, y_est, yaw_est)):
        frames["car_est"] = (bags.MAP_FRAME, pose(x_est, y_est, 0.0, yaw_est))
    if "drone_x_est" in log:  # the drone's pose estimate; a column it lacks is the truth's
        est = [log.get(f"drone_{k}_est", log[f"drone_{k}"])[i] for k in ("x", "y", "z", "yaw")]
        if all(math.isfinite(v) for v in est):
            frames["drone_est"] = (bags.MAP_FRAME, pose(*est))
    return frames


def _write_run(folder, recorder: CameraRecorder, log: dict, paths: dict, tick) -> Path:
    """The bag of a run: ``paths`` (topic -> polyline, or None) at t = 0, then the camera
    frames and the per-tick messages (``tick(writer, t, i)`` for log row i) in time order."""
    events = [(s.t, 0, s) for s in recorder.shots]
    events += [(float(t), 1, i) for i, t in enumerate(log["t"])]
    events.sort(key=lambda e: (e[0], e[1]))  # a frame before the tick of the same time
    with bags.BagWriter(folder, replace=True) as w:
        for topic, xyz in paths.items():
            if xyz is not None:
                w.path(0.0, topic, np.asarray(xyz, float))
        for t, kind, item in events:
            if kind == 0:
                _write_shot(w, item)
            else:
                tick(w, t, item)
    return Path(folder)


def _scalars(w: bags.BagWriter, t: float, log: dict, i: int, pairs) -> None:
    for column, topic in pairs:
        v = float(log[column][i]) if column in log else math.nan
        if math.isfinite(v):
            w.scalar(t, topic, v)


def write_following_bag(
    folder: str | Path,
    recorder: CameraRecorder,
    log: dict,
    map_xyz: np.ndarray,
    road_xyz: np.ndarray | None = None,
) -> Path:
    """Write the run (``log``: the scored per-tick columns, ``following.metrics.truth_log``)
    into the rosbag2 folder ``folder`` (a bag already there is replaced once this one is
    whole); returns it. Messages go out in time order."""

    def tick(w, t, i):
        w.transforms(t, _tf_frames(log, i))
        _scalars(w, t, log, i, SCALARS)

    paths = {"/map/centerline": map_xyz, "/world/road": road_xyz}
    return _write_run(folder, recorder, log, paths, tick)


def _write_shot(w: bags.BagWriter, s: _Shot) -> None:
    w.camera_encoded(s.t, s.jpeg, s.depth_mm, s.K, s.depth_mm.shape, s.T_world_cam)
    if len(s.corners):
        w.detections(s.t, s.corners, s.headings)


FLIGHT_SCALARS = (  # (flight.csv column, topic)
    ("state", "/drone/guidance_state"),  # control.guidance.State values
    ("height_meas", "/drone/height_meas"),  # [m] above the ground below, from depth
    ("speed_cmd", "/drone/speed_cmd"),  # [m/s]
)


def write_mapping_bag(
    folder: str | Path,
    recorder: CameraRecorder,
    rows: np.ndarray,
    columns: tuple[str, ...],
    map_xyz: np.ndarray | None,
    road_xyz: np.ndarray | None = None,
) -> Path:
    """Write the summer flight (``rows``: its flight log, ``columns`` its names) into the
    rosbag2 folder ``folder``: depth frames, ``map`` -> ``drone`` / ``drone_est``, the
    guidance's state, and the map's centre line (None: no map was built)."""
    log = {name: rows[:, i] for i, name in enumerate(columns)}
    pose = bags.pose_matrix

    def tick(w, t, i):
        frames = {"drone": (bags.MAP_FRAME, pose(log["x"][i], log["y"][i], log["z"][i],
                                                  log["yaw"][i]))}  # fmt: skip
        est = [log[k][i] for k in ("x_est", "y_est", "z_est", "yaw_est")]
        if all(math.isfinite(v) for v in est):
            frames["drone_est"] = (bags.MAP_FRAME, pose(*est))
        w.transforms(t, frames)
        _scalars(w, t, log, i, FLIGHT_SCALARS)

    paths = {"/map/centerline": map_xyz, "/world/road": road_xyz}
    return _write_run(folder, recorder, log, paths, tick)
