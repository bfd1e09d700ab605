"""Winter following: the drone watches the sensorless car and drives it along the map.

``uavguide follow --world W --map RUN/map.json --out RUN2 [--state perception|truth]
[--video] [--config configs/following.yaml] [--set key=value ...]``

The closed loop, each control tick (20 Hz by default):

1. camera tick: render the snow world at the drone's TRUE pose (depth, plus RGB when the
   detector or the video needs it), detect the car (ONNX), localise it
   (``perception.localize``: centre pixel + ground plane from depth -> chassis centre and
   heading in the world) and fuse it in the tracker (``perception.tracker``, EKF over
   x, y, yaw, v, yaw rate). With ``state="truth"`` the measurement is the true car pose
   instead (a reference for control, no perception).
   Detection window: once the track is fresh (an accepted fix within
   ``window_max_gap_s``) only a window round the predicted car is rendered and searched
   (its projected diagonal plus ``window_margin_px`` each side, ~112x112 of 320x240 at
   17 m), since those are the only pixels perception reads; otherwise (the first frame,
   after misses) the full frame. Same pixels as the full frame there, a fifth of the ray
   casting and network work (docs/CONTROL.md has the measurements).
   ``window_margin_px=0`` always renders full frames.
   Perception latency (``latency_ticks``, 1 by default, as in the mapping flight and on
   a real drone): the frame taken at tick k is measured at tick k + 1. The track is
   updated at the frame's time and then predicted to the tick's (the acceleration
   commanded meanwhile is known); the drone's command and the next view follow from
   that estimate. With ``render_async`` a ``RenderProcess`` renders frame k whole
   (scene, car, noise, colour) while this process measures frame k - 1.
   Without latency (``latency_ticks=0``): the drone's command for a tick comes from the
   estimate BEFORE that tick's frame is measured (the dead-reckoned last fix), so the
   drone's pose at the next camera tick, and with it the next view and window, are known
   before perception runs; with ``render_async`` the next frame's scene is cast in a
   ``RenderProcess`` meanwhile, and this frame is finished here (car, noise, colour)
   after that cast has started. Either way: the same frames and run with or without
   the render process.
2. control: Stanley steering and P speed control on the map's centre line
   (``control.trajectory`` spline) with a curvature-based speed profile, all from the
   ESTIMATED car state (fresh: the last frame's fix, predicted to now); the drone's PD
   follower stays above the estimate (see 1.), its height above the ground measured
   from the depth image (the last measured frame's).
3. physics: car (kinematic bicycle) and drone integrated at ``physics_hz``.

The run ends when the estimated car reaches the map's end (or ``max_distance_m``), on a
safe stop, or at ``max_time_s``. Safe stop (latched): no accepted measurement for
``lost_timeout_s`` -> the car brakes to a standstill at ``stop_decel`` while Stanley keeps
steering it along the map on dead reckoning (a bicycle model driven by the commands sent,
reset at every fresh estimate); the drone follows that dead-reckoned car. Ground truth
(world centre line, car pose, labels) is used only to score, after the loop or in code
that never feeds back.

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
  ``speed_error_rms_mps``: the estimate vs the true car.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from uavguide.angles import wrap_angle
from uavguide.config import ConfigError, atomic_write_json, load_config, save_yaml
from uavguide.control.drone import (
    CameraView,
    DroneLimits,
    DroneModel,
    FollowerGains,
    follow_command,
)
from uavguide.control.longitudinal import SpeedGains, speed_command
from uavguide.control.speed_profile import (
    REFERENCE_LIMITS,
    SpeedLimits,
    physical_profile,
    profile_time,
    seed_profile,
)
from uavguide.control.stanley import SEED_GAINS, StanleyController, StanleyGains
from uavguide.control.trajectory import PathProgress, Trajectory
from uavguide.control.vehicle import BicycleModel, VehicleParams
from uavguide.perception import camera
from uavguide.perception.localize import (
    LocalizeConfig,
    ground_below_camera,
    localize,
    resolve_axis,
    select_detection,
)
from uavguide.perception.tracker import CarTracker, TrackerConfig

MAX_HEIGHT_M = 20.0  # [m] challenge rule: the drone stays within this of the ground below
DEFAULT_CONFIG = Path("configs/following.yaml")


@dataclass(frozen=True)
class FollowConfig:
    """Everything a following run depends on (saved as RUN2/config.yaml)."""

    world: str = "world1"
    state: str = "perception"  # "perception" (detector in the loop) | "truth" (true pose)
    detector: str = "models/detector.onnx"  # ONNX detector (perception mode)
    method: str = "learned"  # "learned" | "seed-contour" | "seed-yolo-contour" (baselines)
    detector_threads: int = 1
    refine_heading: bool = True  # detector headings refined from depth (perception/refine.py)
    min_score: float = 0.3  # detections below this confidence are ignored
    # clocks
    camera_hz: float = 20.0
    control_hz: float = 20.0
    physics_hz: float = 100.0
    # camera: the detector's input size, the challenge camera's field of view
    width: int = 320  # [px]
    height: int = 240  # [px]
    hfov_deg: float = 60.0
    noise_model: str = "stereo"  # depth noise: "stereo" | "none"
    # car control
    speed_profile: str = "physical"  # "physical" | "seed"
    gains: str = "default"  # "default" (``stanley`` below) | "seed" (the seed's gains)
    speed_cap: float = 9.72  # [m/s] 35 km/h
    cap_margin: float = 0.1  # [m/s] the profile stays this far below the cap: the speed
    # estimate's noise let the true speed overshoot it by up to 0.065 m/s (learned model)
    a_lat_max: float = 4.0  # [m/s^2] lateral-acceleration limit of the profile
    a_accel: float = 2.5  # [m/s^2]
    a_brake: float = 4.0  # [m/s^2]
    seed_v_min: float = 1.0  # [m/s] floor of the seed's law (as written it stops on hairpins)
    path_smoothing: float = 3.0  # lam of the map spline smoothing (0: interpolate the map)
    stanley: StanleyGains = field(default_factory=StanleyGains)
    speed: SpeedGains = field(default_factory=SpeedGains)
    # perception
    localize: LocalizeConfig = field(default_factory=LocalizeConfig)
    # The detector's heading is trusted less than the tracker's default (0.05 rad): with
    # the learned detector this halved the cross-track error (world1, 200 m: rms 0.196 ->
    # 0.082 m); its heading noise is not white, so the track's motion should dominate.
    # The yaw acceleration's process noise is 10 rad/s^2, not the tracker's 3: at 3 the
    # estimate's yaw rate lags the car's steering, and with the network's own headings
    # (refine_heading=false) the loop's weave grew until world1 and world3 failed (session
    # 19: those then complete; with refined headings the 23 worlds' cross-track RMS mean
    # 0.078 -> 0.065 m, lower on every world, heading estimate 0.53 -> 0.30 deg RMS).
    tracker: TrackerConfig = field(
        default_factory=lambda: TrackerConfig(yaw_std_rad=0.2, yaw_accel_std=10.0)
    )
    lost_timeout_s: float = 1.0  # [s] without an accepted measurement -> safe stop
    map_gate_m: float = 4.0  # [m] fixes farther than this from the map's centre are rejected
    acquire_timeout_s: float = 3.0  # [s] no first fix by then -> abort
    stop_decel: float = 4.0  # [m/s^2] braking of the safe stop
    # drone
    drone_height_m: float = 17.0  # [m] above the ground below (<= 20; sets the follower target)
    # No lead: the default 0.3 s lead swings the aim point round hairpins and left the
    # car 5 m off the image centre at hairpin exits (world3); centred, it stays < 1 m.
    follower: FollowerGains = field(default_factory=lambda: FollowerGains(lead_s=0.0))
    # run
    seed: int = 0
    video: bool = False
    max_time_s: float = 600.0  # [s] sim time limit
    max_distance_m: float = 0.0  # [m] stop after this much of the map (0: the whole road)
    end_tolerance_m: float = 2.0  # [m] true car within this of the goal counts as arrived
    max_overrun_m: float = 6.0  # [m] driven past the true road's end (map too long) -> failed
    drop_detections_after_s: float = -1.0  # fault injection: no measurement after t (< 0 off)
    # Detection window: while the track is fresh, only a window round the predicted car
    # is rendered and searched (the car's projected diagonal plus this margin each side,
    # sides rounded up to the model's window multiple); a full frame otherwise. 0 = always
    # full frames. Needs a detector exported with dynamic H, W (``uavguide export``).
    window_margin_px: int = 16  # [px] (about 1 m at 17 m; 8 px still found every car)
    # [s] windows only while the last accepted fix is this recent at the frame's tick: the
    # view is planned a tick ahead, so 0.17 allows one missed frame at 20 Hz
    window_max_gap_s: float = 0.17
    # Render in a render process (one core) while this one measures (the other): with
    # latency_ticks=1 the whole next frame, with 0 the next frame's scene (the car, the
    # noise and the colour are added here once the car's pose is known). Same frames,
    # same run either way. (Perception only: with true state there is nothing to
    # overlap the render with.)
    render_async: bool = True
    # Perception latency [control ticks], perception mode only. 1: the frame taken at tick
    # k is measured at tick k + 1 (as on a real drone, where a frame is processed while
    # the next is taken, and as in the mapping flight): the track is updated at the
    # frame's time and predicted to now. With render_async the render process then
    # renders frame k whole (scene, car, noise, colour) while this one measures frame
    # k - 1. 0: a frame is measured in its own tick (its scene cast beside, finished
    # here). Same frames, same run with or without the render process, either way.
    latency_ticks: int = 1

    @property
    def measures_late(self) -> bool:
        """Whether frames are measured a tick after they are taken (``latency_ticks``:
        perception only)."""
        return self.state == "perception" and self.latency_ticks == 1

    def __post_init__(self):
        def need(ok: bool, name: str, why: str):
            if not ok:
                raise ValueError(f"FollowConfig.{name}={getattr(self, name)!r}: {why}")

        need(self.state in ("perception", "truth"), "state", "must be 'perception' or 'truth'")
        need(self.speed_profile in ("physical", "seed"), "speed_profile",
             "must be 'physical' or 'seed'")  # fmt: skip
        need(self.gains in ("default", "seed"), "gains", "must be 'default' or 'seed'")
        need(self.method in ("learned", "seed-contour", "seed-yolo-contour"), "method",
             "must be 'learned', 'seed-contour' or 'seed-yolo-contour'")  # fmt: skip
        need(self.noise_model in ("none", "stereo"), "noise_model", "must be 'none' or 'stereo'")
        for name in ("camera_hz", "control_hz", "physics_hz", "speed_cap", "a_lat_max",
                     "a_accel", "a_brake", "lost_timeout_s", "stop_decel", "max_time_s",
                     "acquire_timeout_s"):  # fmt: skip
            need(getattr(self, name) > 0, name, "must be > 0")
        need(self.physics_hz >= self.control_hz, "physics_hz", "must be >= control_hz")
        need(self.width > 0 and self.height > 0, "width", "camera size must be > 0")
        need(0 < self.drone_height_m <= MAX_HEIGHT_M, "drone_height_m", "must be in (0, 20] m")
        need(self.max_distance_m >= 0, "max_distance_m", "must be >= 0")
        need(0 <= self.cap_margin < self.speed_cap, "cap_margin", "must be in [0, speed_cap)")
        need(self.window_margin_px >= 0, "window_margin_px", "must be >= 0 (0: full frames)")
        need(self.window_max_gap_s >= 0, "window_max_gap_s", "must be >= 0")
        need(self.latency_ticks in (0, 1), "latency_ticks", "must be 0 or 1")


def fixture_map(world, noise_m: float = 0.03, seed: int = 0, spacing_m: float = 0.5):
    """TEST FIXTURE, not the product path: a ``RoadMap`` of the world's TRUE centre line
    every ``spacing_m`` with smooth lateral noise of about ``noise_m`` std, standing in for
    a summer map (the product maps the road from depth: ``pipeline.summer_mapping``).

    Following needs only ``.centerline`` (N, 3) of a map."""
    from uavguide.perception.road.map_file import RoadMap

    rng = np.random.default_rng(seed)
    s = np.append(np.arange(0.0, world.length, spacing_m), world.length)
    x, y, z, yaw = world.road_point(s)
    k = np.ones(9) / 9.0  # smooth the noise over ~4 m, like a fitted map's error
    e = np.convolve(rng.normal(0.0, noise_m * 3.0, len(s) + 8), k, mode="valid")
    pts = np.column_stack([x - np.sin(yaw) * e, y + np.cos(yaw) * e, z])
    s_map = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts[:, :2], axis=0).T))])
    return RoadMap(centerline=pts, s=s_map, width=float(world.road_width),
                   widths=np.full(len(s), float(world.road_width)), world=world.name,
                   settings={"source": "TEST FIXTURE: true centre line + noise",
                             "noise_m": noise_m, "seed": seed})  # fmt: skip


def load_road_map(path: str | Path):
    """``perception.mapping.load_map`` (validated); imported lazily (another module)."""
    from uavguide.perception.road.map_file import load_map

    return load_map(path)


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


def detection_window(uv, z_m: float, fx: float, diag_m: float, margin_px: int, multiple: int,
                     size: tuple[int, int]) -> tuple[int, int, int, int] | None:  # fmt: skip
    """(u0, v0, w, h) [px] of the window round a car centred at pixel ``uv``, ``z_m`` [m]
    deep: its projected diagonal ``diag_m`` plus ``margin_px`` each side, sides rounded up
    to ``multiple`` and kept inside the frame ``size`` (W, H); None when that is the whole
    frame."""
    side = int(math.ceil((fx * diag_m / z_m + 2 * margin_px) / multiple)) * multiple
    W, H = (size[0] // multiple) * multiple, (size[1] // multiple) * multiple
    w, h = min(side, W), min(side, H)
    if w >= W and h >= H:
        return None
    u0 = int(min(max(round(uv[0] - w / 2), 0), size[0] - w))
    v0 = int(min(max(round(uv[1] - h / 2), 0), size[1] - h))
    return (u0, v0, w, h)


def _car_box_corners() -> np.ndarray:
    from uavguide.car import PRIUS

    hl, hw, h = PRIUS.length_m / 2, PRIUS.width_m / 2, PRIUS.height_m
    return np.array([[sx * hl, sy * hw, z] for sx in (-1, 1) for sy in (-1, 1) for z in (0, h)])


def car_diagonal_m() -> float:
    """[m] the car body's diagonal seen from above (the detection window's size)."""
    return 2.0 * float(np.max(np.hypot(*_car_box_corners()[:, :2].T)))


class _Timer:
    """Accumulated wall and CPU time (this process, all threads) per named part of a tick."""

    def __init__(self):
        self.total: dict[str, float] = {}
        self.cpu: dict[str, float] = {}
        self._t, self._c = time.perf_counter(), time.process_time()

    def lap(self, name: str) -> None:
        t, c = time.perf_counter(), time.process_time()
        self.total[name] = self.total.get(name, 0.0) + (t - self._t)
        self.cpu[name] = self.cpu.get(name, 0.0) + (c - self._c)
        self._t, self._c = t, c


@dataclass
class _Measurement:
    """What perception produced on one camera tick."""

    xyyaw: tuple | None = None  # (x, y, yaw) for the tracker
    box: np.ndarray | None = None
    center: np.ndarray | None = None
    heading_image: float | None = None
    n_detections: int = 0
    off_map: bool = False  # a fix was made but lay off the map (rejected)


class FollowLoop:
    """One following run's state; ``run()`` drives it to the end and returns the log."""

    def __init__(self, world, road_map, cfg: FollowConfig, detector=None, video=None,
                 render_process=None):  # fmt: skip
        from uavguide.datasets.noise import NoiseConfig
        from uavguide.datasets.render import RenderConfig
        from uavguide.datasets.render_process import RenderProcess

        self.world, self.cfg = world, cfg
        self.dt = 1.0 / cfg.control_hz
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
        self.view = CameraView(hfov_deg=cfg.hfov_deg, width=cfg.width, height=cfg.height)
        self.detector = detector
        self.video = video
        rc = RenderConfig(width=cfg.width, height=cfg.height, hfov_deg=cfg.hfov_deg,
                          look="winter", noise=NoiseConfig(model=cfg.noise_model),
                          seed=cfg.seed)  # fmt: skip
        # the render process starts first (or is the caller's: a mission's mapping flight
        # hands its own on); it builds its scene while this one sets up
        self.proc, self._own_proc = None, render_process is None
        # truth mode has no perception to overlap: a full frame each tick, cast here
        self.late = cfg.measures_late
        if cfg.render_async and cfg.state == "perception":
            if render_process is not None:
                render_process.check_casts_for(rc)
            self.proc = render_process or RenderProcess(world, rc, cast_threads=1)
            if self.late:  # whole frames there: the child renders in this run's look
                self.proc.configure(rc)
        # this process's renderer, built at its first use: with latency and a render
        # process it is never needed (its own scene only if it casts, also lazily)
        self._rc, self._renderer = rc, None
        self.K = rc.intrinsics.K.copy()
        outputs = ["depth"]
        if video is not None or (detector is not None and detector.needs_rgb):
            outputs.append("rgb")
        self.outputs = tuple(outputs)
        self.rng = np.random.default_rng(cfg.seed)
        self.corners_body = _car_box_corners()
        self.car_diag_m = car_diagonal_m()
        self.window_multiple = getattr(detector, "window_multiple", None)

        # The simulator places the car at the road's start and launches the drone above it
        # (truth, as a launch pad would); from here on the loop sees only its sensors.
        x0, y0, z0, yaw0 = world.start_pose
        self.car = BicycleModel(self.vehicle, x0, y0, yaw0, 0.0)
        g0 = float(world.ground_height(x0, y0))
        self.drone = DroneModel(self.drone_limits, x0, y0, g0 + cfg.drone_height_m, yaw0)
        self.stanley = StanleyController(self.path, _stanley_gains(cfg), self.vehicle)
        self.progress = PathProgress(self.path, s0=None)
        tracker_cfg = dataclasses.replace(cfg.tracker, lost_after_s=cfg.lost_timeout_s)
        self.tracker = CarTracker(tracker_cfg)
        self.dead_reckoning = BicycleModel(self.vehicle)  # reset at every fresh estimate
        self.timer = _Timer()
        self.last_car_z: float | None = None  # [m] ground height at the last fix
        if self.proc is not None:
            self.proc.wait_ready()  # its start-up is setup, not loop time

    @property
    def renderer(self):
        if self._renderer is None:
            from uavguide.datasets.render import Renderer

            self._renderer = Renderer(self.world, self._rc)
        return self._renderer

    # ---------------------------------------------------------------- per tick
    def _scene_cast(self):
        """This camera tick's scene cast, for the view chosen one tick before
        (``_plan_view``), and that view's window: (cast, window)."""
        pose, window = self._view
        if self._cast_pending:
            cast, self._cast_pending = self.proc.result_cast(), False
            self.timer.lap("render_wait")  # the render process still casting
        else:
            cast = self.renderer.cast_scene(pose, self._cast_window(window))
        return cast, window

    def _frame(self, cast, window):
        """This camera tick's frame and what perception sees of it (its window, or the
        frame): the scene's ``cast`` finished with the car where it is now."""
        car = self.car.state
        self.renderer.set_car(car.x, car.y, car.yaw)
        return self._seen(self.renderer.finish(cast, rng=self.rng, outputs=self.outputs), window)

    def _cast_window(self, window):
        return None if self.video is not None else window  # video: the whole view

    def _plan_view(self, t_next: float) -> None:
        """Choose the next camera tick's view (the drone's pose then: its command for
        this tick is set) and, with a render process, start casting it."""
        predicted = None
        if self.cfg.state == "perception":
            predicted = _extrapolate(self.tracker.state, t_next - self._tracker_t)
        window = self._detection_window(t_next, predicted) if predicted is not None else None
        self._view = (self._camera_pose(), window)
        if not self.late:  # late: the whole frame is rendered at its tick (``_capture``)
            self._submit_cast()

    def _submit_cast(self) -> None:
        """Start casting the planned view in the render process (if any). A window is cast
        on one thread beside this process's perception; a full frame (truth mode, after a
        miss), where this process mostly waits for it, on all cores."""
        if self.proc is None:
            return
        pose, window = self._view
        cast_window = self._cast_window(window)
        self.proc.submit_cast(pose, cast_window, threads=1 if cast_window is not None else 0)
        self._cast_pending = True

    def _capture(self, t: float) -> None:
        """Latency mode: take this tick's frame (the view planned a tick before, the car
        where it is now): started in the render process, or rendered here; ``_collect``
        takes it at the next tick."""
        pose, window = self._view
        car = self.car.state
        frame = None
        if self.proc is not None:
            self.proc.submit(pose, self.outputs, window=self._cast_window(window),
                             car=(car.x, car.y, car.yaw))  # fmt: skip
        else:
            self.renderer.set_car(car.x, car.y, car.yaw)
            frame = self.renderer.render(pose, rng=self.rng, outputs=self.outputs,
                                         window=self._cast_window(window))  # fmt: skip
        self._taken = (frame, window, t)

    def _collect(self):
        """Latency mode: the frame taken at the last tick, as ``((frame, seen), its time)``,
        or None (the first tick, or that was no camera tick)."""
        if self._taken is None:
            return None
        (frame, window, t_taken), self._taken = self._taken, None
        if frame is None:
            frame = self.proc.result()
            self.timer.lap("render_wait")  # the render process still rendering
        return self._seen(frame, window), t_taken

    def _seen(self, frame, window):
        """(frame, what perception sees of it): the frame, or with a video (whole views)
        its detection window."""
        if self.video is not None and window is not None:
            from uavguide.datasets.render import crop_frame

            return frame, crop_frame(frame, window)
        return frame, frame

    def _predicted_centre(self, predicted) -> np.ndarray:
        """World point (3,) of the tracked car's centre: the track's xy at the last fix's
        ground height plus the centre's height."""
        z = self.last_car_z + self.cfg.localize.center_height_m
        return np.array([predicted.x, predicted.y, z])

    def _camera_pose(self) -> camera.Pose:
        d = self.drone.state
        return camera.Pose(d.x, d.y, d.z, 0.0, 0.0, d.yaw)

    def _detection_window(self, t: float, predicted):
        """(u0, v0, w, h) [px] to render and search this tick, or None for the full frame:
        a window round the predicted car while the track is fresh (``window_margin_px``)."""
        cfg, m = self.cfg, self.window_multiple
        if (
            m is None
            or cfg.window_margin_px <= 0
            or predicted is None
            or not predicted.initialized
            or self.last_car_z is None
            or self._last_fix_t is None
            or t - self._last_fix_t > cfg.window_max_gap_s + 1e-9
        ):
            return None
        T_cw = camera.camera_from_world(self._camera_pose())
        uv, zc = camera.project(self._predicted_centre(predicted), self.K, T_cw)
        uv, zc = np.asarray(uv).reshape(2), float(np.asarray(zc).reshape(-1)[0])
        if zc <= 0.5:
            return None
        return detection_window(uv, zc, float(self.K[0, 0]), self.car_diag_m,
                                cfg.window_margin_px, m, (cfg.width, cfg.height))  # fmt: skip

    def _measure(self, frame, t: float, predicted) -> _Measurement:
        cfg = self.cfg
        if 0 <= cfg.drop_detections_after_s <= t:
            return _Measurement()
        if cfg.state == "truth":
            c = self.car.state
            return _Measurement(xyyaw=(c.x, c.y, c.yaw), n_detections=1)
        if frame.window is not None:
            dets = self.detector.detect_window(rgb=frame.rgb, depth=frame.depth)
        else:
            dets = self.detector.detect(rgb=frame.rgb, depth=frame.depth)
        self.timer.lap("detect")
        pred_uv = None
        if predicted is not None and predicted.initialized and self.last_car_z is not None:
            pred_uv, _ = camera.project(self._predicted_centre(predicted), frame.K,
                                        camera.invert_transform(frame.T_world_cam))  # fmt: skip
        i = select_detection(dets, pred_uv, cfg.min_score)
        if i is None:
            return _Measurement(n_detections=len(dets))
        box, center = dets.boxes[i], dets.centers[i]
        heading = float(dets.headings[i])
        fix = localize(box, center, heading, frame.depth, frame.K, frame.T_world_cam,
                       cfg.localize, score=float(dets.scores[i]))  # fmt: skip
        self.timer.lap("localize")
        m = _Measurement(box=box, center=center, heading_image=heading, n_detections=len(dets))
        if fix.ok and not self._on_map(fix):
            m.off_map = True  # the car is on the road: a fix far off the map is wrong
        elif fix.ok:
            self.last_car_z = fix.z
            yaw = fix.yaw if math.isfinite(fix.yaw) else None
            if yaw is not None and getattr(self.detector, "heading_is_axis", False):
                yaw = resolve_axis(yaw, self._reference_yaw(predicted, fix))
                m.heading_image = camera.image_heading(  # the resolved heading, for drawing
                    yaw, camera.invert_transform(frame.T_world_cam)
                )
            m.xyyaw = (fix.x, fix.y, yaw)
        return m

    def _on_map(self, fix) -> bool:
        """Whether a fix lies within ``map_gate_m`` of the map's centre line (near the
        car's progress once it is known, anywhere on the map before)."""
        if self.progress.s is None:
            _, lateral = self.path.project(fix.x, fix.y)
        else:
            _, lateral = self.path.project(fix.x, fix.y, s_hint=self.progress.s,
                                           window=(10.0, 20.0))  # fmt: skip
        return abs(lateral) <= self.cfg.map_gate_m

    def _reference_yaw(self, predicted, fix) -> float:
        """Heading an axis-only detection is resolved against: the track's, or before the
        first fix the map's direction of travel where the car is (it drives forward)."""
        if predicted is not None and predicted.initialized:
            return predicted.yaw
        s, _ = self.path.project(fix.x, fix.y)
        return float(self.path.yaw(s))

    def _in_view(self, frame) -> bool:
        T = frame.car.world_from_body() if frame.car is not None else None
        if T is None:
            return False
        pts = camera.transform_points(T, self.corners_body)
        uv, z = camera.project(pts, self.K, camera.invert_transform(frame.T_world_cam))
        w, h = self.cfg.width, self.cfg.height
        return bool(np.all(z > 0) and np.all((uv[:, 0] >= 0) & (uv[:, 0] <= w)
                                             & (uv[:, 1] >= 0) & (uv[:, 1] <= h)))  # fmt: skip

    def _estimate(self, meas, t: float, t_frame: float):
        """Fuse the measurement of the frame taken at ``t_frame`` (this tick ``t``, or the
        last one with latency: the track is then updated there and predicted to ``t``):
        (estimate or None, accepted, lost).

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
        if self.late:
            self._predict_tracker()
        if accepted:
            est = self.tracker.state if cfg.state == "perception" else self.car.state
            self._last_fix_t = t_frame
            self.dead_reckoning.reset(est.x, est.y, est.yaw, max(0.0, est.v),
                                      self.dead_reckoning.state.steer)  # fmt: skip
            fresh = est
        elif self._last_fix_t is None:
            return None, False, True
        else:
            fresh = self.dead_reckoning.state
        lost = t - self._last_fix_t > cfg.lost_timeout_s
        return fresh, accepted, lost

    def _predict_tracker(self) -> None:
        """The tracker to this tick (the acceleration commanded over the last step is known)."""
        if self.cfg.state == "perception" and self._ticked:
            vp = self.vehicle
            self.tracker.predict(self.dt, max(-vp.brake_max, min(vp.accel_max, self.accel_cmd)))
            self._tracker_t += self.dt

    def _sense(self, t: float, camera_frame, t_frame: float | None = None):
        """Measure a frame ((frame, seen) or None: no camera tick) taken at ``t_frame``
        (None: now, ``t``) and fuse: (estimate or None, lost)."""
        t_frame = t if t_frame is None else t_frame
        frame = meas = None
        if camera_frame is not None:
            frame, seen = camera_frame
            predicted = self.tracker.state if self.cfg.state == "perception" else None
            meas = self._measure(seen, t_frame, predicted)
        estimate, accepted, lost = self._estimate(meas, t, t_frame)
        self._ticked = True
        if frame is not None:
            px = seen.depth.size / float(self.cfg.width * self.cfg.height)
            self.cam_rows.append((t_frame, accepted, self._in_view(frame), meas.n_detections,
                                  px))  # fmt: skip
            g = ground_below_camera(seen.depth, seen.K, seen.T_world_cam, meas.box)
            self.height_meas = None if g is None else self.drone.state.z - g
            if self.video is not None:
                self._video_frame(frame, meas, estimate, t, seen.window)
        self.timer.lap("track")
        return estimate, lost

    def _drone_target(self):
        """What the drone follows this tick: the car as known before this tick's frame
        (the dead-reckoned last fix), or a hover before the first fix."""
        if self._last_fix_t is None:
            d = self.drone.state
            return _Hold(d.x, d.y, d.yaw)
        return self.dead_reckoning.state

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
        spd = speed_command(estimate, s_est, self.profile, cfg.speed, self.vehicle)
        self.accel_cmd, self.v_ref = spd.accel, spd.v_des
        return None

    def run(self) -> dict:
        """Drive the loop to its end; returns the raw log (see ``LOG_COLUMNS``). The
        render process is closed after it."""
        try:
            return self._run()
        finally:
            self.close()

    def close(self) -> None:
        """Stop the render process (if any); a closed loop renders in this process."""
        if self.proc is not None:
            self.proc.release(owned=self._own_proc)
            self.proc, self._cast_pending = None, False

    def _run(self) -> dict:
        cfg = self.cfg
        rows = []
        self.cam_rows = []  # per camera tick: (t, accepted, in view, n detections, pixel share)
        self._ticked, self._last_fix_t = False, None
        self._tracker_t = 0.0  # [s] the time the tracker was predicted to
        self._next_cam = 0.0
        self.acquired, self.stopping = False, False
        self.steer_cmd, self.accel_cmd, self.v_ref = 0.0, 0.0, 0.0
        self.height_meas = None
        self._view, self._cast_pending = (self._camera_pose(), None), False  # full first frame
        self._taken = None  # latency mode: the frame taken at the last tick
        render_cpu0 = self.proc.cpu_seconds() if self.proc is not None else 0.0
        if not self.late:
            self._submit_cast()
        stop_reason = "time_limit"
        t = 0.0
        self.timer = _Timer()
        wall0, cpu0 = time.perf_counter(), time.process_time()
        for tick in range(int(math.ceil(cfg.max_time_s / self.dt))):
            t = tick * self.dt
            if self.late:
                d, estimate, lost = self._late_tick(t)
            else:
                d, estimate, lost = self._tick(t)
            reason = self._decide(t, estimate, lost)
            self.timer.lap("control")
            if reason is not None and reason != "lost_track":
                stop_reason = reason
                break
            rows.append(self._row(t, self.car.state, estimate, lost, d))
            if reason is not None:
                stop_reason = reason
                break
            if not self.stopping and self.acquired and self.progress.progress >= self.goal_s:
                stop_reason = "goal"
                break
            self.car.step(self.steer_cmd, self.accel_cmd, self.dt)
            self.dead_reckoning.step(self.steer_cmd, self.accel_cmd, self.dt)
            self.timer.lap("physics")
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
        render_cpu = 0.0
        if self.proc is not None:  # the frame still rendering belongs to the run
            self.proc.drain()
            self._taken = None
            render_cpu = self.proc.cpu_seconds() - render_cpu0
        return {
            "cpu_s": cpu,
            "render_cpu_s": render_cpu,
            "rows": np.array(rows, dtype=float).reshape(-1, len(LOG_COLUMNS)),
            "cam": np.array(self.cam_rows, dtype=float).reshape(-1, 5),
            "stop_reason": stop_reason,
            "wall_s": wall,
            "sim_s": t,
            "timer": dict(self.timer.total),
            "timer_cpu": dict(self.timer.cpu),
        }

    def _tick(self, t: float):
        """Sense and fly one tick without latency: (drone state at t, estimate, lost)."""
        cfg = self.cfg
        camera_frame = scene = None
        if t + 1e-9 >= self._next_cam:  # camera tick
            self._next_cam += 1.0 / cfg.camera_hz
            scene = self._scene_cast()  # (cast, window)
            self.timer.lap("render")  # the cast here, without a render process
        self._predict_tracker()
        # the drone's command from what was known before this frame: its pose at the
        # next camera tick is then known, and that frame's scene is cast meanwhile
        # (from here: this frame's finish overlaps it too)
        d = self._fly_drone(t)
        if scene is not None:
            camera_frame = self._frame(*scene)
            self.timer.lap("render")
        estimate, lost = self._sense(t, camera_frame)
        return d, estimate, lost

    def _late_tick(self, t: float):
        """Sense and fly one tick with a tick's latency: take this tick's frame (rendered
        beside) while the last tick's is measured; then the drone's command from that
        fresh estimate. (drone state at t, estimate, lost)."""
        taken = self._collect()
        if t + 1e-9 >= self._next_cam:  # camera tick
            self._next_cam += 1.0 / self.cfg.camera_hz
            self._capture(t)
            self.timer.lap("render")  # the whole frame here, without a render process
        camera_frame, t_frame = (None, None) if taken is None else taken
        estimate, lost = self._sense(t, camera_frame, t_frame)
        return self._fly_drone(t), estimate, lost

    def _fly_drone(self, t: float):
        """The drone's command and step for this tick, then the next camera tick's view;
        returns the drone's state before the step."""
        d = self.drone.state
        dcmd = follow_command(d, self._drone_target(), self.follower, self.drone_limits,
                              self.height_meas, self.view)  # fmt: skip
        self.drone.step((dcmd.vx, dcmd.vy, dcmd.vz), dcmd.yaw_rate, self.dt)
        if t + self.dt + 1e-9 >= self._next_cam:
            self._plan_view(t + self.dt)
        self.timer.lap("drone")
        return d

    def _row(self, t, car, est, lost, d):
        v_ref, steer_cmd, accel_cmd, height_meas = (
            self.v_ref,
            self.steer_cmd,
            self.accel_cmd,
            self.height_meas,
        )
        nan = math.nan
        ex, ey, eyaw, ev = (nan,) * 4 if est is None else (est.x, est.y, est.yaw, est.v)
        return (t, car.x, car.y, car.yaw, car.v, car.steer, ex, ey, eyaw, ev, v_ref,
                steer_cmd, accel_cmd, d.x, d.y, d.z, d.yaw,
                nan if height_meas is None else height_meas, float(lost))  # fmt: skip

    def _video_frame(self, frame, meas, estimate, t, window=None):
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
            z_car = self.last_car_z if self.last_car_z is not None else float(z[0])
            p = np.array([estimate.x, estimate.y, z_car + self.cfg.localize.center_height_m])
            est_uv = camera.project(p, self.K, T_cw)[0]
        rgb = frame.rgb if frame.rgb is not None else np.zeros((*frame.depth.shape, 3), np.uint8)
        box, center = (None, None) if meas is None else (meas.box, meas.center)
        if window is not None:  # perception's window -> full-frame pixels
            off = np.array(window[:2], dtype=float)
            box = None if box is None else np.asarray(box, float) + np.tile(off, 2)
            center = None if center is None else np.asarray(center, float) + off
        img = draw_overlay(rgb, box, center,
                           None if meas is None else meas.heading_image, uv, est_uv,
                           f"t={t:5.1f}s v={self.car.state.v:4.1f}m/s")  # fmt: skip
        if window is not None:  # what perception rendered and searched this tick
            import cv2

            u0, v0, w, h = window
            cv2.rectangle(img, (u0, v0), (u0 + w - 1, v0 + h - 1), (150, 150, 150), 1)
        self.video.write(img)


LOG_COLUMNS = (
    "t", "x", "y", "yaw", "v_true", "steer", "x_est", "y_est", "yaw_est", "v_est", "v_ref",
    "steer_cmd", "accel_cmd", "drone_x", "drone_y", "drone_z", "drone_yaw", "height_meas",
    "lost",
)  # fmt: skip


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


# ------------------------------------------------------------------------------ scoring
def score_run(world, loop: FollowLoop, raw: dict) -> tuple[dict, dict[str, np.ndarray]]:
    """Metrics (see the module doc) and the per-tick log columns, from truth after the loop."""
    cfg = loop.cfg
    r = raw["rows"]
    log = {name: r[:, i] for i, name in enumerate(LOG_COLUMNS)}
    n = len(r)
    s_true, lateral = world.project_to_road(log["x"], log["y"]) if n else (np.zeros(0),) * 2
    s_true, lateral = np.atleast_1d(s_true), np.atleast_1d(lateral)
    road_yaw = np.atleast_1d(world.road_point(s_true)[3]) if n else np.zeros(0)
    heading_err = np.atleast_1d(wrap_angle(log["yaw"] - road_yaw)) if n else np.zeros(0)
    vp = loop.vehicle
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
    true_path = Trajectory(world.centerline[:, :2])
    ref = physical_profile(true_path, REFERENCE_LIMITS, ds=0.1, v_start=0.0)
    keep = ref.s <= goal_true
    time_min = profile_time(np.append(ref.s[keep], goal_true),
                            np.append(ref.v[keep], ref.speed(goal_true)))  # fmt: skip
    scored = slice(0, end)
    lateral_s = lateral[scored]
    off_road = bool(end and np.any(np.abs(lateral_s) > world.road_width / 2.0))
    reached = bool(len(hit)) or bool(n and s_true[-1] >= goal_true - cfg.end_tolerance_m)
    completed = reached and not off_road and overrun_m <= cfg.max_overrun_m
    time_s = float(log["t"][end - 1]) if len(hit) else float(raw["sim_s"])
    valid = np.isfinite(pos_err)
    ticks = max(1, n)
    tick_ms = {k: 1e3 * v / ticks for k, v in raw["timer"].items()}
    tick_ms["total"] = 1e3 * raw["wall_s"] / ticks
    tick_cpu_ms = {k: 1e3 * v / ticks for k, v in raw["timer_cpu"].items()}
    tick_cpu_ms["total"] = 1e3 * raw["cpu_s"] / ticks

    def rms(a):
        a = a[np.isfinite(a)]
        return float(np.sqrt(np.mean(a * a))) if len(a) else math.nan

    def amax(a):
        a = a[np.isfinite(a)]
        return float(np.max(np.abs(a))) if len(a) else math.nan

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
        "cross_track_rms_m": rms(lateral_s),
        "cross_track_max_m": amax(lateral_s),
        "heading_error_rms_deg": math.degrees(rms(heading_err[scored])),
        "course_error_rms_deg": math.degrees(rms(course_err[scored])),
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
        "heading_estimate_error_rms_deg": math.degrees(rms(yaw_est_err)),
        "speed_error_rms_mps": rms(log["v_est"] - log["v_true"]),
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
    return metrics, log


# ------------------------------------------------------------------------------ runs
def make_detector(cfg: FollowConfig):
    """The frame detector of perception mode (clear error if the model is missing):
    the ONNX model, or a seed baseline (``method``; axis-only headings)."""
    if cfg.state != "perception":
        return None
    from uavguide.perception.detection.factory import make_frame_detector

    if cfg.method == "seed-contour":
        return make_frame_detector("seed-contour", None)
    path = Path(cfg.detector)
    if not path.is_file():
        raise FileNotFoundError(
            f"detector model {path} does not exist: train and export one (`uavguide train`, "
            "`uavguide export`), use --set method=seed-contour, or run with --state truth"
        )
    return make_frame_detector(cfg.method, path, threads=cfg.detector_threads,
                               refine=cfg.refine_heading)  # fmt: skip


def run_following(world, road_map, config: FollowConfig, out_dir, detector=None,
                  render_process=None, plotter=None) -> dict:  # fmt: skip
    """One following run on ``road_map``; writes RUN2/{metrics.json, log.csv, config.yaml,
    trajectory.png, timeseries.png[, video.mp4]} and returns the metrics. ``plotter``
    (``report.Plotter``) draws both plots (a mission's at its end, when the caller closes
    it); None: drawn here before returning."""
    from uavguide.pipeline import report

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if detector is None:
        detector = make_detector(config)
    video = None
    if config.video:
        video = report.VideoWriter(
            out / "video.mp4", config.camera_hz, (config.width, config.height)
        )
    try:
        loop = None
        loop = FollowLoop(world, road_map, config, detector=detector, video=video,
                          render_process=render_process)  # fmt: skip
        setup_s = time.perf_counter() - t0
        raw = loop.run()
    except BaseException:
        if loop is not None:
            loop.close()
        if video is not None:
            video.abort()
        raise
    if video is not None:
        video.close()
    metrics, log = score_run(world, loop, raw)
    metrics["setup_s"] = setup_s
    save_yaml(out / "config.yaml", config)
    report.write_csv(out / "log.csv", log)
    status = "completed" if metrics["completed"] else f"NOT completed ({raw['stop_reason']})"
    title = (
        f"{world.name} ({config.state}): {status} in {metrics['time_s']:.1f} s, cross-track "
        f"rms {metrics['cross_track_rms_m']:.3f} m max {metrics['cross_track_max_m']:.3f} m"
    )
    car_xy = np.column_stack([log["x"], log["y"]])
    plotter = plotter or report.Plotter()
    plotter.submit(report.plot_trajectory, out / "trajectory.png", world.centerline,
                   loop.map_xyz, car_xy, log["cross_track"], title,
                   np.column_stack([log["drone_x"], log["drone_y"]]))  # fmt: skip
    plotter.submit(report.plot_timeseries, out / "timeseries.png", log, title)
    atomic_write_json(out / "metrics.json", metrics)
    return metrics


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="uavguide follow", description="Winter following: drive the car on a summer map."
    )
    parser.add_argument("--world", help="world (world1..3, seed:N, road:PATH); default from config")
    parser.add_argument("--map", required=True, help="RUN/map.json from `uavguide map`")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--state", choices=("perception", "truth"), help="car state source")
    parser.add_argument("--video", action="store_true", help="write video.mp4 of the drone view")
    parser.add_argument("--config", default=None,
                        help=f"YAML config (default {DEFAULT_CONFIG} if present)")  # fmt: skip
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE", help="config override (repeatable)")  # fmt: skip
    args = parser.parse_args(argv)
    overrides = list(args.overrides)
    if args.world:
        overrides.append(f"world={args.world}")
    if args.state:
        overrides.append(f"state={args.state}")
    if args.video:
        overrides.append("video=true")
    path = args.config or (DEFAULT_CONFIG if DEFAULT_CONFIG.is_file() else None)
    try:
        cfg = load_config(FollowConfig, path, overrides)
    except ConfigError as e:
        print(f"uavguide follow: {e}", file=sys.stderr)
        return 2
    from uavguide.datasets.world import load_world
    from uavguide.pipeline.report import format_table

    try:
        world = load_world(cfg.world)
        road_map = load_road_map(args.map)
        detector = make_detector(cfg)
    except (ValueError, OSError) as e:  # MapError is a ValueError; a missing model an OSError
        print(f"uavguide follow: {e}", file=sys.stderr)
        return 2
    metrics = run_following(world, road_map, cfg, args.out, detector=detector)
    print(format_table([summary_row(metrics)]))
    print(f"wrote {args.out}/metrics.json")
    return 0 if metrics["completed"] else 1


SUMMARY_KEYS = (
    "world", "state", "completed", "time_s", "time_ratio", "cross_track_rms_m",
    "cross_track_max_m", "heading_error_rms_deg", "detection_rate", "in_view_rate",
    "min_altitude_margin_m", "position_error_mean_m", "realtime_factor",
)  # fmt: skip


def summary_row(metrics: dict) -> dict:
    return {k: metrics.get(k, "") for k in SUMMARY_KEYS}
