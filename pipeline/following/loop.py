"""Winter following: the drone watches the sensorless car and drives it along the map.

The closed loop, each control tick (20 Hz by default):

1. camera: the frame of tick k is taken at the drone's TRUE pose (depth, plus RGB when
   the detector or the video needs it) and measured at tick k + 1, as on a real drone
   (a frame is processed while the next is taken) and as in the mapping flight. With
   ``render_async`` a ``RenderProcess`` renders frame k whole (scene, car, noise,
   colour) while this process measures frame k - 1; the frames, and so the run, are the
   same without it. Measuring: detect the car (ONNX), localise it (``perception.localize``:
   centre pixel + ground plane from depth -> chassis centre and heading in the world)
   and fuse it in the tracker (``perception.tracker``, EKF over x, y, yaw, v, yaw rate)
   at the frame's time, then predict the track to the tick's (the acceleration commanded
   meanwhile is known). With ``state="truth"`` an accepted frame gives the true car pose
   now instead (a reference for control, no perception).
   Detection window (``perception.detection.window``): once the track is fresh (an
   accepted fix within ``window_max_gap_s``) only a window round the predicted car is
   rendered and searched (its projected diagonal plus ``window_margin_px`` each side,
   ~112x112 of 320x240 at 17 m), since those are the only pixels perception reads;
   otherwise (the first frame, after misses) the full frame. Same pixels as the full
   frame there, a fifth of the ray casting and network work (docs/CONTROL.md has the
   measurements). ``window_margin_px=0`` always renders full frames.
2. control: Stanley steering and P speed control on the map's centre line
   (``control.trajectory`` spline) with a curvature-based speed profile, all from the
   ESTIMATED car state (fresh: the last frame's fix, predicted to now); the drone's PD
   follower stays above that estimate, its height above the ground measured from the
   depth image (the last measured frame's), and the next camera tick's view (and
   window) follows from the drone's pose after its step.
3. physics: car (kinematic bicycle) and drone integrated at ``physics_hz``.

The run ends when the estimated car reaches the map's end (or ``max_distance_m``), on a
safe stop, or at ``max_time_s``. Safe stop (latched): no accepted measurement for
``lost_timeout_s`` -> the car brakes to a standstill at ``stop_decel`` while Stanley keeps
steering it along the map on dead reckoning (a bicycle model driven by the commands sent,
reset at every fresh estimate); the drone follows that dead-reckoned car. Ground truth
(world centre line, car pose, labels) is used only to score, after the loop or in code
that never feeds back.

The metrics of a run: ``pipeline.following.metrics``; its command: ``pipeline.following.cli``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np

from uavguide.car import PRIUS
from uavguide.control.drone import CameraView, DroneLimits, DroneModel, follow_command
from uavguide.control.longitudinal import SpeedController
from uavguide.control.speed_profile import SpeedLimits, physical_profile, seed_profile
from uavguide.control.stanley import SEED_GAINS, StanleyController, StanleyGains
from uavguide.control.trajectory import PathProgress, Trajectory
from uavguide.control.vehicle import BicycleModel, VehicleParams
from uavguide.perception import camera
from uavguide.perception.detection.window import car_box_corners, detection_window
from uavguide.perception.localize import ground_below_camera
from uavguide.perception.tracker import CarTracker
from uavguide.pipeline.following.camera import DroneCamera
from uavguide.pipeline.following.config import FollowConfig, car_paint_rgb
from uavguide.pipeline.following.metrics import LOG_COLUMNS
from uavguide.pipeline.following.navigation import REGISTRATION_COLUMNS, DroneNavigation
from uavguide.pipeline.following.sensing import CarSensor, Measurement


def _stanley_gains(cfg: FollowConfig) -> StanleyGains:
    return SEED_GAINS if cfg.gains == "seed" else cfg.stanley


def _profile(cfg: FollowConfig, path: Trajectory):
    limits = SpeedLimits(
        cap=cfg.speed_cap - cfg.cap_margin,
        a_lat_max=cfg.a_lat_max,
        a_accel=cfg.a_accel,
        a_brake=cfg.a_brake,
    )
    if cfg.speed_profile == "seed":
        return seed_profile(path, limits, v_min=cfg.seed_v_min)
    return physical_profile(path, limits)


def _extrapolate(state, dt: float):
    """The track ``dt`` [s] ahead on its own motion (constant speed and yaw rate): where
    to look for the car in the next frame. An uninitialised track is returned as is."""
    if not state.initialized or dt <= 0:
        return state
    yaw_mid = state.yaw + 0.5 * state.yaw_rate * dt
    return dataclasses.replace(state, x=state.x + state.v * math.cos(yaw_mid) * dt,
                               y=state.y + state.v * math.sin(yaw_mid) * dt,
                               yaw=state.yaw + state.yaw_rate * dt)  # fmt: skip


@dataclass(frozen=True)
class _Hold:
    """A still target for the drone follower (hover, or wait where the track was lost)."""

    x: float
    y: float
    yaw: float
    v: float = 0.0
    yaw_rate: float = 0.0


class _Timer:
    """Accumulated wall and CPU time (this process, all threads) per named part of a tick."""

    def __init__(self):
        self.total: dict[str, float] = {}
        self.cpu: dict[str, float] = {}
        self._t, self._c = time.perf_counter(), time.process_time()

    def restart(self) -> None:
        """Forget what was timed so far (set-up is not loop time)."""
        self.total, self.cpu = {}, {}
        self._t, self._c = time.perf_counter(), time.process_time()

    def lap(self, name: str) -> None:
        t, c = time.perf_counter(), time.process_time()
        self.total[name] = self.total.get(name, 0.0) + (t - self._t)
        self.cpu[name] = self.cpu.get(name, 0.0) + (c - self._c)
        self._t, self._c = t, c


class FollowLoop:
    """One following run's state; ``run()`` drives it to the end and returns the raw log."""

    def __init__(self, world, road_map, cfg: FollowConfig, detector=None, video=None, recorder=None,
                 render_process=None, terrain=None):  # fmt: skip
        from uavguide.datasets.noise import NoiseConfig
        from uavguide.datasets.render import RenderConfig

        self.world, self.cfg = world, cfg
        self.detector, self.video = detector, video
        self.recorder = recorder  # ``bag_export.CameraRecorder``: the frames for a bag
        self.dt = 1.0 / cfg.control_hz
        self.timer = _Timer()
        rc = RenderConfig(width=cfg.width, height=cfg.height, hfov_deg=cfg.hfov_deg,
                          look="winter", seed=cfg.seed, car_paint=car_paint_rgb(cfg),
                          noise=NoiseConfig(model=cfg.noise_model,
                                            subpixel_px=cfg.noise_subpixel_px))  # fmt: skip
        outputs = ("depth", "rgb") if video is not None or (
            detector is not None and detector.needs_rgb) else ("depth",)  # fmt: skip
        # first: a render process of its own starts while the rest sets up
        self.camera = DroneCamera(world, rc, outputs, np.random.default_rng(cfg.seed), self.timer,
                              whole_views=video is not None,
                              use_process=cfg.render_async and cfg.state == "perception",
                              render_process=render_process,
                              register_binning=cfg.register_binning)  # fmt: skip
        self.K = rc.intrinsics.K.copy()
        self.view = CameraView(hfov_deg=cfg.hfov_deg, width=cfg.width, height=cfg.height)
        self.corners_body = car_box_corners(PRIUS)  # (8, 3) [m] for the in-view score
        self.window_multiple = getattr(detector, "window_multiple", None)

        # the map and the car's control on it
        self.map_xyz = np.asarray(road_map.centerline, dtype=float)
        self.map_s = np.concatenate(
            [[0.0], np.cumsum(np.hypot(*np.diff(self.map_xyz[:, :2], axis=0).T))]
        )  # (N,) [m] xy arc length of the map samples
        self.path = Trajectory(self.map_xyz[:, :2], smoothing=cfg.path_smoothing)
        self.profile = _profile(cfg, self.path)
        self.goal_s = self.path.length if cfg.max_distance_m <= 0 else min(
            self.path.length, cfg.max_distance_m)  # fmt: skip
        self.vehicle = dataclasses.replace(VehicleParams(), max_substep_s=1.0 / cfg.physics_hz)
        self.drone_limits = dataclasses.replace(DroneLimits(), max_substep_s=1.0 / cfg.physics_hz)
        self.follower = dataclasses.replace(cfg.follower, target_height_m=cfg.drone_height_m)
        self.stanley = StanleyController(self.path, _stanley_gains(cfg), self.vehicle)
        self.speed = SpeedController(self.profile, cfg.speed, self.vehicle)  # car at rest
        self.progress = PathProgress(self.path, s0=None)
        self.sensor = CarSensor(detector, cfg, self.path, self.timer)

        # The simulator places the car at the road's start and launches the drone above it
        # (truth, as a launch pad would: with ``gnss`` sensors up to 1 m and 5 deg off);
        # from here on the loop sees only its sensors: its own pose is ``self.nav``'s
        # estimate (``terrain``: the summer terrain, for ``localisation="map"``).
        x0, y0, z0, yaw0 = world.start_pose
        self.car = BicycleModel(self.vehicle, x0, y0, yaw0, 0.0)
        g0 = float(world.ground_height(x0, y0))
        self.nav = DroneNavigation(cfg, terrain)
        launch = self.nav.estimator.launch_pose(x0, y0, g0 + cfg.drone_height_m, yaw0)
        self.drone = DroneModel(self.drone_limits, *launch)
        self.nav.update(0.0, self.drone.state)
        tracker_cfg = dataclasses.replace(cfg.tracker, lost_after_s=cfg.lost_timeout_s)
        self.tracker = CarTracker(tracker_cfg)
        self.dead_reckoning = BicycleModel(self.vehicle)  # reset at every fresh estimate

        # what the run knows and has commanded
        self.last_fix_t: float | None = None  # [s] time of the frame of the last accepted fix
        self.tracker_t = 0.0  # [s] the time the tracker was predicted to
        self.next_camera_t = 0.0  # [s] the next camera tick
        self.frames_taken = 0
        # (true pose, window, whole) of the next frame: the first is full
        self.view_next = (self._camera_pose(), None, False)
        self.height_meas: float | None = None  # [m] drone above the ground, last frame
        self.acquired = False  # the first fix is made
        self.stopping = False  # safe stop (latched)
        self.steer_cmd, self.accel_cmd, self.v_ref = 0.0, 0.0, 0.0
        self.rows: list[tuple] = []  # per control tick, ``LOG_COLUMNS``
        self.cam_rows: list[tuple] = []  # per camera tick: (t, accepted, in view, detections,
        # pixel share)
        self.camera.wait_ready()

    def run(self) -> dict:
        """Drive the loop to its end; returns the raw log (see ``LOG_COLUMNS``). The
        render process is closed after it."""
        try:
            return self._run()
        finally:
            self.close()

    def close(self) -> None:
        """Stop the render process (if any); a closed loop renders in this process."""
        self.camera.close()

    def _run(self) -> dict:
        render_cpu0 = self.camera.cpu_seconds()
        stop_reason, t = "time_limit", 0.0
        self.timer.restart()
        wall0, cpu0 = time.perf_counter(), time.process_time()
        for tick in range(int(math.ceil(self.cfg.max_time_s / self.dt))):
            t = tick * self.dt
            reason = self._step(t)
            if reason is not None:
                stop_reason = reason
                break
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
        self.camera.drain()  # the frame still rendering belongs to the run
        return {
            "cpu_s": cpu,
            "render_cpu_s": self.camera.cpu_seconds() - render_cpu0,
            "rows": np.array(self.rows, dtype=float).reshape(-1, len(LOG_COLUMNS)),
            "cam": np.array(self.cam_rows, dtype=float).reshape(-1, 5),
            "stop_reason": stop_reason,
            "wall_s": wall,
            "sim_s": t,
            "timer": dict(self.timer.total),
            "timer_cpu": dict(self.timer.cpu),
            "navigation": self.nav.summary(),
            "registrations": np.array(self.nav.records, dtype=float).reshape(
                -1, len(REGISTRATION_COLUMNS)
            ),  # fmt: skip
        }

    # ---------------------------------------------------------------- per tick
    def _step(self, t: float) -> str | None:
        """One control tick: sense, fly the drone, decide, log, integrate the car. Returns
        the stop reason when the run ends at this tick, else None."""
        taken = self.camera.collect()  # the last tick's frame, measured now
        if t + 1e-9 >= self.next_camera_t:  # camera tick: this tick's frame is taken
            self.next_camera_t += 1.0 / self.cfg.camera_hz
            c = self.car.state
            pose, window, whole = self.view_next
            # the frame carries what the drone believed of its pose when it was taken
            self.camera.take(pose, window, (c.x, c.y, c.yaw), t, whole=whole,
                             tag=self.nav.gnss_pose)  # fmt: skip
            self.frames_taken += 1
            self.timer.lap("render")  # the whole frame here, without a render process
        estimate, lost = self._sense(t, taken)
        d, d_est = self._fly_drone(t)
        reason = self._decide(t, estimate, lost)
        self.timer.lap("control")
        if reason is not None and reason != "lost_track":
            return reason  # ends before the tick is logged
        self.rows.append(self._row(t, self.car.state, estimate, lost, d, d_est))
        if reason is not None:
            return reason
        if not self.stopping and self.acquired and self.progress.progress >= self.goal_s:
            return "goal"
        self.car.step(self.steer_cmd, self.accel_cmd, self.dt)
        self.dead_reckoning.step(self.steer_cmd, self.accel_cmd, self.dt)
        self.timer.lap("physics")
        return None

    def _sense(self, t: float, taken):
        """Measure the frame taken at the last tick (``taken``: ``((frame, seen), its
        time)``, or None) and fuse it: (estimate or None, lost)."""
        frame = meas = None
        t_frame = t
        if taken is not None:
            (frame, seen, reg_view), t_frame, gnss_pose = taken
            if reg_view is not None:  # a frame to register: to the summer terrain first
                self.nav.register(t_frame, reg_view.depth, reg_view.K, gnss_pose)
                self.timer.lap("register")
            T_map = self.nav.frame_transform(gnss_pose, t_frame)  # where it was, map frame
            meas = self._measure(seen, T_map, t_frame)
        estimate, accepted, lost = self._estimate(meas, t, t_frame)
        if frame is not None:
            px = seen.depth.size / float(self.cfg.width * self.cfg.height)
            self.cam_rows.append((t_frame, accepted, self._in_view(frame), meas.n_detections,
                                  px))  # fmt: skip
            g = ground_below_camera(seen.depth, seen.K, T_map, meas.box)
            self.height_meas = None if g is None else self.nav.state.z - g
            if self.video is not None:
                self._video_frame(frame, meas, estimate, t, seen.window)
            if self.recorder is not None:
                self.recorder.frame(t_frame, seen, meas)
        self.timer.lap("track")
        return estimate, lost

    def _measure(self, seen, T_world_cam, t_frame: float) -> Measurement:
        """The measurement of a frame taken at ``t_frame`` from ``T_world_cam`` (the
        drone's estimate, map frame): perception's, or with true state the true car pose
        now; none after ``drop_detections_after_s``."""
        if 0 <= self.cfg.drop_detections_after_s <= t_frame:
            return Measurement()
        if self.cfg.state == "truth":
            c = self.car.state
            return Measurement(xyyaw=(c.x, c.y, c.yaw), n_detections=1)
        return self.sensor.measure(seen, T_world_cam, self.tracker.state, self.progress.s)

    def _estimate(self, meas, t: float, t_frame: float):
        """Fuse the measurement of the frame taken at ``t_frame`` (the last tick: the track
        is updated there and predicted to this tick ``t``): (estimate or None, accepted,
        lost).

        A fresh estimate (perception: the tracker right after an accepted update; truth:
        the true pose) also resets the dead-reckoning model, a bicycle model driven by
        the commands the car was sent (the car is sensorless, but what it was told to do
        is known). Without a fresh measurement the estimate is that model's prediction,
        so a safe stop still steers along the map.
        """
        cfg = self.cfg
        accepted = meas is not None and meas.xyyaw is not None
        if accepted and cfg.state == "perception":
            accepted = self.tracker.update(*meas.xyyaw)
        self._predict_tracker(t)
        if accepted:
            est = self.tracker.state if cfg.state == "perception" else self.car.state
            self.last_fix_t = t_frame
            self.dead_reckoning.reset(est.x, est.y, est.yaw, max(0.0, est.v),
                                      self.dead_reckoning.state.steer)  # fmt: skip
            fresh = est
        elif self.last_fix_t is None:
            return None, False, True
        else:
            fresh = self.dead_reckoning.state
        lost = t - self.last_fix_t > cfg.lost_timeout_s
        return fresh, accepted, lost

    def _predict_tracker(self, t: float) -> None:
        """The tracker to this tick (the acceleration commanded over the last step is
        known); at the first tick it is there already."""
        if self.cfg.state == "perception" and t > 0.0:
            vp = self.vehicle
            self.tracker.predict(self.dt, max(-vp.brake_max, min(vp.accel_max, self.accel_cmd)))
            self.tracker_t += self.dt

    def _in_view(self, frame) -> bool:
        """Whether the whole true car (its box corners) is inside the frame (scoring only)."""
        T = frame.car.world_from_body() if frame.car is not None else None
        if T is None:
            return False
        pts = camera.transform_points(T, self.corners_body)
        uv, z = camera.project(pts, self.K, camera.invert_transform(frame.T_world_cam))
        w, h = self.cfg.width, self.cfg.height
        return bool(np.all(z > 0) and np.all((uv[:, 0] >= 0) & (uv[:, 0] <= w)
                                             & (uv[:, 1] >= 0) & (uv[:, 1] <= h)))  # fmt: skip

    def _decide(self, t: float, estimate, lost: bool) -> str | None:
        """Car commands for this tick: follow, wait for the first fix, or stop safely.

        Returns a stop reason when the run ends here, else None.
        """
        cfg = self.cfg
        if not lost:
            self.acquired = True
        elif not self.acquired and t > cfg.acquire_timeout_s:
            return "no_initial_fix"
        if self.acquired and lost and not self.stopping:
            self.stopping = True  # latched
        if not self.acquired:
            self.accel_cmd, self.v_ref = -cfg.stop_decel, 0.0  # stand still until the first fix
            return None
        sc = self.stanley(estimate, self.dt)
        s_est, _ = self.progress.update(estimate.x, estimate.y)
        self.steer_cmd = sc.steer
        if self.stopping:
            # brake to a standstill, still steering along the map on the dead-reckoned car
            self.accel_cmd, self.v_ref = -cfg.stop_decel, 0.0
            # the car's own drive knows when it stands still (no perception needed)
            return "lost_track" if self.car.state.v <= 0.0 else None
        spd = self.speed(estimate, s_est, self.dt)
        self.accel_cmd, self.v_ref = spd.accel, spd.v_des
        return None

    # ---------------------------------------------------------------- the drone
    def _fly_drone(self, t: float):
        """The drone's command (from its own estimate) and step for this tick, its estimate
        after the step, then the next camera tick's view; returns the drone's true state
        and its estimate before the step."""
        d, d_est = self.drone.state, self.nav.state
        dcmd = follow_command(d_est, self._drone_target(), self.follower, self.drone_limits,
                              self.height_meas, self.view)  # fmt: skip
        self.drone.step(self.nav.flown((dcmd.vx, dcmd.vy, dcmd.vz)), dcmd.yaw_rate, self.dt)
        self.nav.update(t + self.dt, self.drone.state)  # the simulator's side: truth -> estimate
        if t + self.dt + 1e-9 >= self.next_camera_t:
            self._plan_view(t + self.dt)
        self.timer.lap("drone")
        return d, d_est

    def _drone_target(self):
        """What the drone follows this tick: the car as last estimated (dead reckoning
        from the last fix), or a hover before the first fix."""
        if self.last_fix_t is None:
            d = self.nav.state
            return _Hold(d.x, d.y, d.yaw)
        return self.dead_reckoning.state

    def _plan_view(self, t_next: float) -> None:
        """Choose the next camera tick's view (the drone's pose then: its command for this
        tick is set), the window perception will search in it (planned on the drone's
        estimate), and whether it renders whole for the map registration."""
        window = None
        if self.cfg.state == "perception":
            predicted = _extrapolate(self.tracker.state, t_next - self.tracker_t)
            window = self._detection_window(t_next, predicted)
        whole = self.nav.registration_due(self.frames_taken)
        self.view_next = (self._camera_pose(), window, whole)

    def _camera_pose(self) -> camera.Pose:
        """The camera's TRUE pose: what the simulator renders from, never a decision."""
        d = self.drone.state
        return camera.Pose(d.x, d.y, d.z, 0.0, 0.0, d.yaw)

    def _detection_window(self, t: float, predicted):
        """(u0, v0, w, h) [px] to render and search at ``t``, or None for the full frame:
        a window round the predicted car while the track is fresh (``window_margin_px``)."""
        cfg, m = self.cfg, self.window_multiple
        if (
            m is None
            or cfg.window_margin_px <= 0
            or not predicted.initialized
            or self.sensor.last_car_z is None
            or self.last_fix_t is None
            or t - self.last_fix_t > cfg.window_max_gap_s + 1e-9
        ):
            return None
        T_cw = camera.camera_from_world(self.nav.pose)  # the estimate after the step
        uv, zc = camera.project(self.sensor.predicted_centre(predicted), self.K, T_cw)
        uv, zc = np.asarray(uv).reshape(2), float(np.asarray(zc).reshape(-1)[0])
        if zc <= 0.5:
            return None
        return detection_window(uv, zc, float(self.K[0, 0]), PRIUS.diagonal_m,
                                cfg.window_margin_px, m, (cfg.width, cfg.height))  # fmt: skip

    # ---------------------------------------------------------------- outputs
    def _row(self, t, car, est, lost, d, d_est) -> tuple:
        """This tick's log row (``LOG_COLUMNS``)."""
        nan = math.nan
        ex, ey, eyaw, ev = (nan,) * 4 if est is None else (est.x, est.y, est.yaw, est.v)
        h = nan if self.height_meas is None else self.height_meas
        return (t, car.x, car.y, car.yaw, car.v, car.steer, ex, ey, eyaw, ev, self.v_ref,
                self.steer_cmd, self.accel_cmd, d.x, d.y, d.z, d.yaw, h, float(lost),
                d_est.x, d_est.y)  # fmt: skip

    def _video_frame(self, frame, meas, estimate, t, window=None):
        """Draw the frame with the detection, the map ahead and the estimate; write it."""
        from uavguide.pipeline.report import draw_overlay

        T_cw = camera.invert_transform(frame.T_world_cam)
        s0 = self.progress.s or 0.0
        s = np.linspace(s0, min(self.path.length, s0 + 40.0), 60)
        xy = self.path.position(s)
        z = np.interp(s, self.map_s, self.map_xyz[:, 2])  # map heights (spline s ~ map s)
        uv, zc = camera.project(np.column_stack([xy, z]), self.K, T_cw)
        uv = uv[zc > 0]
        est_uv = None
        if estimate is not None:
            z_car = self.sensor.last_car_z if self.sensor.last_car_z is not None else float(z[0])
            p = np.array([estimate.x, estimate.y, z_car + self.cfg.localize.center_height_m])
            est_uv = camera.project(p, self.K, T_cw)[0]
        rgb = frame.rgb if frame.rgb is not None else np.zeros((*frame.depth.shape, 3), np.uint8)
        box, center, heading = (None,) * 3 if meas is None else (
            meas.box, meas.center, meas.heading_image)  # fmt: skip
        img = draw_overlay(rgb, box, center, heading, uv, est_uv,
                           f"t={t:5.1f}s v={self.car.state.v:4.1f}m/s", window)  # fmt: skip
        self.video.write(img)
