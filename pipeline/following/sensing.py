"""Perception of the car in one following frame: detect, pick, localise, gate on the map."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from uavguide.perception import camera
from uavguide.perception.localize import localize, resolve_axis, select_detection


@dataclass
class Measurement:
    """What perception produced on one camera tick."""

    xyyaw: tuple | None = None  # (x, y, yaw) for the tracker
    box: np.ndarray | None = None
    center: np.ndarray | None = None
    heading_image: float | None = None
    n_detections: int = 0
    off_map: bool = False  # a fix was made but lay off the map (rejected)


class CarSensor:
    """The car seen by the drone's detector (``cfg``: the ``FollowConfig``; ``path``: the
    map's ``Trajectory``; ``timer``: the loop's, which times ``detect`` and ``localize``)."""

    def __init__(self, detector, cfg, path, timer):
        self.detector, self.cfg, self.path, self.timer = detector, cfg, path, timer
        self.last_car_z: float | None = None  # [m] ground height at the last fix

    def predicted_centre(self, predicted) -> np.ndarray:
        """World point (3,) of the tracked car's centre: the track's xy at the last fix's
        ground height plus the centre's height."""
        z = self.last_car_z + self.cfg.localize.center_height_m
        return np.array([predicted.x, predicted.y, z])

    def measure(self, frame, T_world_cam, predicted, s_progress: float | None) -> Measurement:
        """Perception on ``frame`` (what it sees of a frame: its pixels and K) taken from
        ``T_world_cam`` (4, 4: the drone's estimate in the map's frame, never the frame's
        true pose): detect, select the detection nearest the ``predicted`` track, localise
        it and gate it on the map near the car's progress ``s_progress`` [m] (None: not
        known yet)."""
        cfg = self.cfg
        if frame.window is not None:
            dets = self.detector.detect_window(rgb=frame.rgb, depth=frame.depth)
        else:
            dets = self.detector.detect(rgb=frame.rgb, depth=frame.depth)
        self.timer.lap("detect")
        T_cw = camera.invert_transform(T_world_cam)
        pred_uv = None
        if predicted is not None and predicted.initialized and self.last_car_z is not None:
            pred_uv, _ = camera.project(self.predicted_centre(predicted), frame.K, T_cw)
        i = select_detection(dets, pred_uv, cfg.min_score)
        if i is None:
            return Measurement(n_detections=len(dets))
        box, center = dets.boxes[i], dets.centers[i]
        heading = float(dets.headings[i])
        fix = localize(box, center, heading, frame.depth, frame.K, T_world_cam,
                       cfg.localize, score=float(dets.scores[i]))  # fmt: skip
        self.timer.lap("localize")
        m = Measurement(box=box, center=center, heading_image=heading, n_detections=len(dets))
        if fix.ok and not self._on_map(fix, s_progress):
            m.off_map = True  # the car is on the road: a fix far off the map is wrong
        elif fix.ok:
            self.last_car_z = fix.z
            yaw = fix.yaw if math.isfinite(fix.yaw) else None
            # From above, a dark car's front and back look alike now and then, and an
            # axis-only detector gives no front at all: a heading more than 90 deg off the
            # track's (or at the first fix the map's direction of travel) is turned round.
            if yaw is not None:
                resolved = resolve_axis(yaw, self._reference_yaw(predicted, fix))
                if resolved != yaw:
                    yaw = resolved
                    m.heading_image = camera.image_heading(yaw, T_cw)  # for drawing
            m.xyyaw = (fix.x, fix.y, yaw)
        return m

    def _on_map(self, fix, s_progress: float | None) -> bool:
        """Whether a fix lies within ``map_gate_m`` of the map's centre line (near the
        car's progress once it is known, anywhere on the map before)."""
        if s_progress is None:
            _, lateral = self.path.project(fix.x, fix.y)
        else:
            _, lateral = self.path.project(fix.x, fix.y, s_hint=s_progress,
                                           window=(10.0, 20.0))  # fmt: skip
        return abs(lateral) <= self.cfg.map_gate_m

    def _reference_yaw(self, predicted, fix) -> float:
        """Heading a detection is resolved against (up to 180 deg): the track's, or before
        the first fix the map's direction of travel where the car is (it drives forward)."""
        if predicted is not None and predicted.initialized:
            return predicted.yaw
        s, _ = self.path.project(fix.x, fix.y)
        return float(self.path.yaw(s))
