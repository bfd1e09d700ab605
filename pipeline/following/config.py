"""The winter following's configuration (saved as RUN2/config.yaml).

``configs/following.yaml`` holds what differs from these defaults; override any key on
the command line with ``--set key=value`` (nested: ``--set stanley.k_e=2.0``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from uavguide.car import WORLD_PAINT, check_paint, parse_paint, world_paint
from uavguide.control.drone import FollowerGains
from uavguide.control.longitudinal import SpeedGains
from uavguide.control.stanley import StanleyGains
from uavguide.datasets.noise import NoiseConfig
from uavguide.datasets.sensors import SensorsConfig
from uavguide.perception.localize import LocalizeConfig
from uavguide.perception.map_localise import LocaliserConfig
from uavguide.perception.tracker import TrackerConfig
from uavguide.rules import MAX_HEIGHT_M, SPEED_CAP_MPS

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
    # [px] the stereo model's disparity error (datasets.noise.NoiseConfig; the noise sweep)
    noise_subpixel_px: float = NoiseConfig.subpixel_px
    # the car's body paint: red, white, black, silver, grey, blue, green, yellow, orange,
    # "r,g,b" in [0, 1] (uavguide.car.parse_paint), or "world": the world's own car (red
    # in world1-3, drawn from the name in seed:N and road:PATH worlds, car.world_paint)
    car_paint: str = "world"
    # car control
    speed_profile: str = "physical"  # "physical" | "seed"
    gains: str = "default"  # "default" (``stanley`` below) | "seed" (the seed's gains)
    speed_cap: float = SPEED_CAP_MPS  # [m/s] the challenge's 35 km/h
    cap_margin: float = 0.1  # [m/s] the profile stays this far below the cap: the speed
    # estimate's noise let the true speed overshoot it by up to 0.065 m/s (learned model)
    a_lat_max: float = 4.0  # [m/s^2] lateral-acceleration limit of the profile
    a_accel: float = 2.5  # [m/s^2]
    a_brake: float = 4.0  # [m/s^2]
    seed_v_min: float = 1.0  # [m/s] floor of the seed's law (as written it stops on hairpins)
    # lam of the map spline smoothing (0: interpolate the map): a summer map wiggles by
    # ~0.1 m over ~6 m where its sections change source (docs/CONTROL.md)
    path_smoothing: float = 10.0
    stanley: StanleyGains = field(default_factory=StanleyGains)
    speed: SpeedGains = field(default_factory=SpeedGains)
    # perception
    localize: LocalizeConfig = field(default_factory=LocalizeConfig)
    # The detector's heading is trusted less than the tracker's default (0.05 rad): with
    # the learned detector this halved the cross-track error (world1, 200 m: rms 0.196 ->
    # 0.082 m); its heading noise is not white, so the track's motion should dominate.
    # The yaw acceleration's process noise is 10 rad/s^2, not the tracker's 3: at 3 the
    # estimate's yaw rate lags the car's steering, and with the network's own headings
    # (refine_heading=false) the loop weaves until world1 and world3 fail; at 10 they
    # complete, and with refined headings the 23 worlds' cross-track RMS mean is 0.065 m
    # instead of 0.078 m (lower on every world), the heading estimate 0.30 deg RMS
    # instead of 0.53.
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
    # The drone's own pose (pipeline/following/navigation.py): its GNSS/INS estimate
    # (``sensors``: the winter flight draws its own errors), moved into the map's frame by
    # registering every ``registration_every``-th camera frame (its whole view) to the
    # summer terrain (``localisation="map"``, ``registration``: perception.map_localise),
    # or taken as it is (``"gnss"``, the ablation).
    sensors: SensorsConfig = field(default_factory=SensorsConfig)
    localisation: str = "map"  # "map" | "gnss"
    registration_every: int = 5  # [camera frames] (4 Hz at 20 Hz: the bias drifts over ~60 s)
    # a frame to register: the detection window plus the whole view read out binned b x b
    # (pipeline/following/camera.py; 1: the whole view at full resolution). At 2 the
    # registration strides the blocks to as many points as the pixels at 1, a quarter
    # of the rays rendered.
    register_binning: int = 2
    registration: LocaliserConfig = field(default_factory=LocaliserConfig)
    # run
    seed: int = 0  # the depth noise's
    video: bool = False
    bag: bool = False  # RUN/bag/: the run as a ROS 2 bag (rosbag2, MCAP)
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
    # Perception mode: the render process renders the frame of tick k whole (scene, car,
    # noise, colour) while this process measures frame k - 1 (the frame of tick k is
    # measured at tick k + 1). False: every frame renders here. Same frames, same run
    # either way. (With true state every frame renders here.)
    render_async: bool = True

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
        need(self.car_paint != "random", "car_paint", "must be one paint, not 'random'")
        if self.car_paint != WORLD_PAINT:
            check_paint(self.car_paint)
        for name in ("camera_hz", "control_hz", "physics_hz", "speed_cap", "a_lat_max",
                     "a_accel", "a_brake", "lost_timeout_s", "stop_decel", "max_time_s",
                     "acquire_timeout_s"):  # fmt: skip
            need(getattr(self, name) > 0, name, "must be > 0")
        need(self.physics_hz >= self.control_hz, "physics_hz", "must be >= control_hz")
        need(self.width > 0 and self.height > 0, "width", "camera size must be > 0")
        need(0 < self.drone_height_m <= MAX_HEIGHT_M, "drone_height_m",
             f"must be in (0, {MAX_HEIGHT_M:g}] m")  # fmt: skip
        need(self.max_distance_m >= 0, "max_distance_m", "must be >= 0")
        need(0 <= self.cap_margin < self.speed_cap, "cap_margin", "must be in [0, speed_cap)")
        need(self.window_margin_px >= 0, "window_margin_px", "must be >= 0 (0: full frames)")
        need(self.window_max_gap_s >= 0, "window_max_gap_s", "must be >= 0")
        need(self.localisation in ("map", "gnss"), "localisation", "must be 'map' or 'gnss'")
        need(self.registration_every >= 1, "registration_every", "must be >= 1")
        b = self.register_binning
        need(b >= 1 and self.width % b == 0 and self.height % b == 0, "register_binning",
             f"must be an integer >= 1 dividing the {self.width}x{self.height} frame")  # fmt: skip
        need(0 < self.hfov_deg < 180, "hfov_deg", "must be in (0, 180) deg")
        need(0 <= self.min_score <= 1, "min_score", "must be in [0, 1] (a detection score)")
        need(self.map_gate_m > 0, "map_gate_m", "must be > 0 m")
        need(self.path_smoothing >= 0, "path_smoothing", "must be >= 0 (0: interpolate)")
        need(self.seed >= 0, "seed", "must be an integer >= 0")
        need(self.detector_threads >= 1, "detector_threads", "must be >= 1")


def car_paint_rgb(cfg: FollowConfig) -> tuple[float, float, float]:
    """The car's body albedo (r, g, b) of a run: ``car_paint`` parsed, or the world's own."""
    if cfg.car_paint == WORLD_PAINT:
        return world_paint(cfg.world)
    return parse_paint(cfg.car_paint)
