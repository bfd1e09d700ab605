"""Summer mapping flight: the drone follows the road from depth alone and maps it.

``uavguide map --world W --out RUN [--worlds world1,world2,seed:1..20]
[--segmenter plane|learned] [--config configs/mapping.yaml] [--set key=value ...]``

The closed loop, each camera tick (``camera_hz``, 10 Hz by default):

1. **Sense.** Render depth at the drone's TRUE pose (320x240, the challenge camera's
   60 deg field of view). The drone's own pose comes from the simulator, standing in for
   GPS/IMU, optionally with noise (``pose_sigma_xy_m``, ``pose_sigma_yaw_deg``, white
   or Gauss-Markov with ``pose_noise_tau_s``); everything below uses that ESTIMATED pose.
2. **Segment** the road with ``segmenter``: the learned one (``perception.road_model``)
   by default, or ``perception.road_plane``'s plane fit (``--segmenter plane``).
3. **Road geometry for guidance.** The road mask, on a grid of ``grid_px`` pixels, goes
   through a distance transform; its ridge (the medial axis, where the distance to the
   road edge is locally largest) is the road's centre line in view, back-projected onto
   the fitted road plane into the world. Around the drone, circles of radius
   ``near_m`` and ``far_m`` cross that centre line in a few places (runs of angle bins):
   behind, ahead, and at a hairpin possibly on the other arm. The way on is the run
   closest to the direction of travel that is not near the path already flown
   (``visited_m``); the far run must continue the near one. A thin centre line, not the
   whole mask, is what makes this work in 5 m hairpins: a circle around a point of a
   7 m wide road only leaves the road beyond the road's half width, but it crosses the
   centre line at any radius.
4. **Guidance.** Velocity along the chord from the nearest centre point to the near run
   (anticipates bends) plus a lateral pull towards the centre line (``k_lat``); yaw
   towards the far run; speed from the curvature the two runs imply (``a_lat``:
   v = sqrt(a_lat / kappa), within [``speed_min``, ``speed_max``]), lower when the far run
   is missing or the road's end is in view. ``control.drone.DroneModel`` flies it.
5. **Altitude.** The height above the ground below is the median depth of the image
   centre; the drone holds ``target_height_m`` and climbs (never above ``max_height_m``
   measured, under the 20 m rule) when a low percentile of the depth image is much nearer
   than the ground below (``clearance_m``: a mountainside, a tall tree).

6. **Map.** Every ``map_every``-th frame taken while tracking the road is segmented by
   ``map_segmenter`` (the plane segmenter by default: its edges follow the road's few-cm
   step where the learned mask now and then runs over it) and goes to
   ``perception.mapping.RoadMapper`` after the flight, with only the cross sections worth
   keeping: the midpoint on the
   mask's medial axis along the section (``section_on_axis``: drops cuts across a
   hairpin or cut short by a hole), not behind the launch pad over the first
   ``start_clip_m``, not more than ``end_margin_m`` past the recognised end. ``build`` is
   cut at the launch pad and that end (the drone's own estimates, not truth).

States: ``launch`` (the first ``launch_m`` along the launch pad's yaw: at the road's very
start the part of the image below the drone is half the flat ground beyond the road's
end, so neither guidance nor the map use those frames) -> ``track`` <-> ``acquire`` (road
in view but not below: fly to it) / ``lost`` (no road ahead: hold the last velocity for
``lost_grace_ticks``, then coast slowly for ``lost_slow_s``, hover and climb for
``lost_climb_s``, then fly a spiral around the last place the road was seen, sweeping the
yaw; give up after ``lost_timeout_s``) -> ``end``. The end: the road stops in view, it
does not run out of it (``road_end_ahead``: three rays along the road leave the mask
inside the image at about the same distance; a bend whose centre line turns away is
not an end); within ``end_stop_m`` the drone hovers for up to ``end_watch_ticks`` ticks
and it is the end once ``end_ticks`` of them saw it (or the road is lost right after an
unconfirmed watch). Its position is the median of the sights from ``end_sight_min_m``
or more: from nearer the segmenter joins the flat ground beyond a road's end to the
road. Then ``survey`` (``end_survey``): the drone flies on to ``survey_back_m`` before
that estimate and, from nearly straight above, measures where ``end_segmenter``'s mask
ends (``survey_ticks`` frames). Beyond every road end lies a flat cap at road height
about the road's half width long, and depth alone cannot tell it from road: the plane
segmenter's mask stops at the road's end on some terrain and takes in the cap on other
terrain (0 to 4 m more), the learned segmenter's runs a steadier ``end_cap_m`` past it.
First the road's lip (``find_end_step``): the road lies 3 cm above that level cap, so a
height profile along the road's axis (from the path flown, else from the centre lines
seen while hovering: ``_axis_from_view``) steps down at the end. Without a lip, the first
estimate is kept when the survey mask ends ``survey_trust_gap_m`` or more beyond it (it
stopped at the road's end), else the end is the survey mask's end less ``end_cap_m``.
-> ``end``. Transitions are logged (python logging and ``RUN/log.txt``).

Ground truth (the world's centre line, the rendered semantic mask, the terrain height)
is used only to score, in code that never feeds back; the one exception is the start
pose (the launch pad above the road's start).

Outputs in RUN: ``map.json`` (``perception.mapping.save_map``), ``metrics.json``,
``map.png`` (the map over the true road, coloured by error, and the drone's path),
``flight.csv``, ``config.yaml``, ``log.txt``. Metrics: ``centerline_error_mean_m`` /
``_max_m`` / ``_rms_m`` and ``coverage`` (``perception.mapping.centerline_errors`` against
the true centre line), ``road_iou_mean`` (segmentation vs the rendered truth mask every
``iou_every``-th frame), ``flight_time_s`` (simulated), ``realtime_factor`` (simulated s per
wall s of the loop; setup and map building are ``setup_s``/``build_s``), ``frames``,
``lost_events``, ``segmenter``, ``map_segmenter``, ``end_survey`` (which estimate was
used and how far each lay past the true end, for scoring), ``completed`` (the end was
recognised), ``end_error_m`` (drone's final distance along the road to the true end),
``frames_binned`` (read out binned, ``flight_binning``), ``max_height_above_ground_m``
(true, the rule is 20 m), ``tick_ms`` / ``tick_cpu_ms`` (split per tick; CPU of the loop's
own thread), ``map_worker_cpu_ms`` and ``render_process_cpu_ms`` (the map worker's and
the render process's CPU per tick: with the loop's, what the flight asks of the
machine's cores).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import io
import logging
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy import ndimage

from uavguide.angles import wrap_angle
from uavguide.config import (
    ConfigError,
    atomic_write_json,
    atomic_write_text,
    load_config,
    save_yaml,
)
from uavguide.control.drone import DroneLimits, DroneModel
from uavguide.perception import camera
from uavguide.perception.numeric import median
from uavguide.perception.road.map_file import save_map
from uavguide.perception.road.mapper import MapperConfig, RoadMapper, centerline_errors
from uavguide.perception.road.plane_segmenter import RoadPlaneConfig, RoadPlaneSegmenter
from uavguide.pipeline.report import Plotter, map_plot_args, plot_map, warm_pyplot
from uavguide.pipeline.runtime import cv2_threads, lower_thread_priority

log = logging.getLogger(__name__)

DEFAULT_CONFIG = Path("configs/mapping.yaml")
MAX_HEIGHT_M = 20.0  # [m] challenge rule: at most this above the ground below
SEGMENTERS = ("plane", "learned")
STATES = ("launch", "track", "acquire", "lost", "end", "abort", "survey")
STATE_ID = {s: i for i, s in enumerate(STATES)}
TICK_PARTS = ("render", "segment", "map", "control", "score")


@dataclass(frozen=True)
class MappingConfig:
    """Everything a mapping flight depends on (saved as RUN/config.yaml)."""

    world: str = "world1"
    segmenter: str = "learned"  # the flight's: "learned" (perception.road_model) | "plane"
    # The map's cross sections come from ``map_segmenter`` (the same model and frames when it
    # is ``segmenter``), run on every ``map_every``-th frame while tracking: each frame sees
    # ~25 m of road, so at 10 Hz and <= 6 m/s a third of the frames still sees every 0.5 m
    # of road a dozen times. The plane segmenter's edges follow the road's few-cm step down
    # to the ground beside it, which the learned mask now and then runs over (1-1.5 m for
    # 10-20 m of world2: maps 0.5 m off there; ROAD.md "Which segmenter where").
    map_segmenter: str = "plane"
    map_every: int = 3  # [frames]
    learned_model: str = "models/road_segmenter.onnx"  # the learned segmenter's model file
    # camera: 10-20 Hz, rendered small (same 60 deg field of view) for speed
    camera_hz: float = 10.0
    width: int = 320  # [px]
    height: int = 240  # [px]
    hfov_deg: float = 60.0
    noise_model: str = "stereo"  # depth noise: "stereo" | "none"
    # altitude
    target_height_m: float = 17.0  # [m] above the ground below
    max_height_m: float = 19.5  # [m] measured cap (the rule is 20 m; margin for noise)
    k_z: float = 0.8  # [1/s] height error -> climb rate
    clearance_m: float = 6.0  # [m] depth this much nearer than the ground below -> climb
    clearance_percentile: float = 2.0  # [%] of the valid depth: "the nearest thing in view"
    center_window: float = 0.1  # [-] side of the central depth window (fraction of W, H)
    # road geometry from the mask
    grid_px: int = 4  # [px] mask cell for the distance transform
    ridge_min_m: float = 1.5  # [m] centre-line cells are at least this far from an edge
    ridge_tol_cells: float = 1.5  # [cells] a ridge cell is within this of the local max
    # guidance
    near_m: float = 3.0  # [m] radius of the circle that gives the way on (steering)
    far_m: float = 6.0  # [m] radius of the look-ahead circle (yaw, speed); shrunk to view
    annulus_m: float = 0.6  # [m] half width of the circles' annuli
    bin_deg: float = 6.0  # [deg] angle bins of the circle crossings
    max_turn_deg: float = 100.0  # [deg] the way on is within this of the direction of travel
    visited_m: float = 2.0  # [m] a crossing this near the path flown is behind
    acquire_m: float = 3.0  # [m] nearest centre point farther than this -> acquire
    speed_max: float = 6.0  # [m/s]
    speed_min: float = 1.5  # [m/s]
    speed_no_far: float = 2.0  # [m/s] cap when the look-ahead circle finds nothing
    a_lat: float = 2.0  # [m/s^2] speed from the estimated curvature: v = sqrt(a_lat / kappa)
    speed_up_rate: float = 1.5  # [m/s^2] the commanded speed rises at most this fast
    k_lat: float = 1.0  # [1/s] lateral pull towards the centre line
    lat_speed_max: float = 2.0  # [m/s]
    k_yaw: float = 2.0  # [1/s] yaw error -> yaw rate
    launch_m: float = 4.0  # [m] flown along the launch pad's yaw before guidance takes over
    launch_speed: float = 2.0  # [m/s]
    # which cross sections go into the map
    filter_sections: bool = True  # drop sections whose midpoint is off the medial axis
    section_tol_cells: float = 1.2  # [grid cells] ... by more than about this
    start_clip_m: float = 30.0  # [m] flown within which sections behind the launch pad go
    end_margin_m: float = 0.5  # [m] sections farther past the recognised end go; < 0 off
    # road end and recovery
    end_ticks: int = 5  # ... seen in this many of them -> the road's end
    end_slow_m: float = 9.0  # [m] slow down when the road's end in view is nearer than this
    end_stop_m: float = 6.0  # [m] ... and stop this far before it (the segmenter takes the
    # flat ground beyond a road's end for road when the drone is nearer than ~5 m)
    end_offset_m: float = 2.0  # [m] side rays of the end test (road_end_ahead)
    end_spread_m: float = 1.5  # [m]
    end_watch_ticks: int = 15  # hover at most this many ticks to confirm an end ...
    end_sight_min_m: float = 4.5  # [m] the end's position comes from sights this far or more
    end_bias_m: float = 0.3  # [m] the mask's end lies this far past the road's (measured
    # at 5-6 m on world1-3 and a 150 m test road: +0.0 to +0.5 m, mean +0.3 m)
    # End survey: once the end is confirmed, the drone flies on to hover near it and
    # measures it again from nearly straight above with ``end_segmenter``. Beyond a road's
    # end lies flat ground at road height (a rounded cap about the road's half width), so
    # any depth mask runs on past the end; the plane segmenter's by 0 to 4 m depending on
    # the terrain beyond, the learned segmenter's by a steady ``end_cap_m`` from above.
    end_survey: bool = True
    end_segmenter: str = "learned"  # "plane" | "learned": the survey's segmenter
    survey_back_m: float = 1.0  # [m] hover this far before the first end estimate
    survey_speed: float = 1.0  # [m/s]
    survey_ticks: int = 10  # frames taken while hovering there
    survey_trust_gap_m: float = 2.0  # [m] the survey mask ends this much or more past the
    # first estimate -> the first one is kept (its mask stopped at the road's end)
    end_cap_m: float = 3.0  # [m] the survey mask's end lies this far past the road's (the
    # median of the three rays; 12 worlds from 0.5 m before to 1.5 m past the end: median
    # 3.0 m, spread 2.2-4.0 m by world, steady within one)
    # The survey's first test: the road's lip. The road surface lies ROAD_SINK_M (3 cm)
    # above the flat ground around it, the cap beyond the end included; averaged over the
    # survey frames, the height profile along the road (a strip of +-``step_lateral_m``)
    # drops by that step where the road ends. Found (a drop of ``step_min_m`` to
    # ``step_max_m`` between one-sided line fits ``step_side_m`` long), it is the end;
    # otherwise the mask rule below decides.
    survey_step: bool = True
    step_lateral_m: float = 2.0  # [m]
    step_bin_m: float = 0.2  # [m] profile bins (medians)
    step_side_m: float = 1.5  # [m] line fits each side of a candidate edge
    step_min_m: float = 0.018  # [m] smaller drops are noise or the road's own shape
    step_max_m: float = 0.045  # [m] larger ones are a ditch or a bank, not the road's lip
    # (the lips found on 23 worlds measured 2.1-3.1 cm; a 5.9 cm one was a bank)
    step_cap_slope_max: float = 0.03  # [m/m] the fit after a lip lies on the cap, which is
    # level: a steeper one is ground rising beyond the cap's rim (a concave kink gives a
    # "drop" between the two fits too: seen on seeds 8 and 19, slope 0.13-0.14)
    step_search_m: tuple[float, float] = (-4.5, 1.5)  # [m] along the road from the first
    # estimate: it lay 0.6 m before to 3.9 m past the end on 23 worlds; the rim of the cap
    # (a ditch or a bank 3.5-4.5 m past the end) must stay outside
    lost_grace_ticks: int = 3  # ticks without a way on that hold the last velocity
    lost_slow_s: float = 1.0  # [s] lost: coast along the last direction at speed_min
    lost_climb_s: float = 3.0  # [s] ... then hover and climb to max_height_m
    search_speed: float = 3.0  # [m/s] ... then a spiral around the last road point
    search_spacing_m: float = 6.0  # [m] between the spiral's turns
    search_yaw_rate: float = 0.4  # [rad/s] yaw sweep while searching
    seen_memory_s: float = 5.0  # [s] lost again while acquiring: fly on to the road seen
    relapse_s: float = 2.0  # [s] lost again this soon after a recovery: the search goes on
    lost_timeout_s: float = 60.0  # [s] lost this long -> abort the flight
    # pose estimate (GPS/IMU stand-in): true pose + noise
    pose_sigma_xy_m: float = 0.0  # [m] per axis
    pose_sigma_yaw_deg: float = 0.0  # [deg]
    pose_noise_tau_s: float = 0.0  # [s] Gauss-Markov correlation time; 0 = white
    # run and scoring
    seed: int = 0
    max_time_s: float = 600.0  # [s] simulated
    iou_every: int = 5  # render the truth mask every Nth frame for road_iou_mean; 0 = never
    # While the drone tracks the road with no end in view, frames are read out binned
    # b x b (Renderer.render(binning=b)): 1 / b^2 of the rays and the noise of a b x b
    # mean, the same size and K. Both segmenters' IoU on them equals full frames'
    # (docs/ROAD.md). Near the end, lost or launching: whole frames. 1 = always whole.
    flight_binning: int = 2
    # Perception latency [camera ticks]. 1: the command of tick k comes from the frame of
    # tick k - 1, as on a real drone, where a frame is processed while the next is taken;
    # the simulator then renders frame k in a child process (datasets.render.
    # RenderProcess, one core) while this one segments frame k - 1 (the other core).
    # 0: sense, segment and act in one tick, all in this process.
    latency_ticks: int = 1
    # The map segmenter's frames (when it is not the flight's segmenter) are segmented in
    # a worker process at lower priority: the map is built after the flight, so nothing
    # waits for them, and the process takes the CPU the loop and the render process
    # leave (a thread would share this process's GIL with the loop). False: here, in
    # the loop.
    map_async: bool = True
    progress: bool = True  # tqdm bar over the road length
    plot: bool = True  # RUN/map.png
    road: RoadPlaneConfig = field(default_factory=RoadPlaneConfig)
    mapper: MapperConfig = field(default_factory=MapperConfig)
    drone: DroneLimits = field(default_factory=DroneLimits)

    def __post_init__(self):
        def need(ok: bool, name: str, why: str):
            if not ok:
                raise ValueError(f"MappingConfig.{name}={getattr(self, name)!r}: {why}")

        need(self.segmenter in SEGMENTERS, "segmenter", f"must be one of {SEGMENTERS}")
        need(self.end_segmenter in SEGMENTERS, "end_segmenter", f"must be one of {SEGMENTERS}")
        need(self.map_segmenter in SEGMENTERS, "map_segmenter", f"must be one of {SEGMENTERS}")
        need(self.map_every >= 1, "map_every", "must be >= 1")
        b = self.flight_binning
        need(
            isinstance(b, int) and b >= 1 and self.width % b == 0 and self.height % b == 0,
            "flight_binning",
            f"must be an integer >= 1 dividing {self.width}x{self.height}",
        )
        need(self.survey_ticks >= 1, "survey_ticks", "must be >= 1")
        need(self.survey_speed > 0, "survey_speed", "must be > 0")
        need(self.end_cap_m >= 0 and self.survey_back_m >= 0, "end_cap_m",
             "end_cap_m and survey_back_m must be >= 0")  # fmt: skip
        need(self.noise_model in ("none", "stereo"), "noise_model", "must be 'none' or 'stereo'")
        need(self.width > 0 and self.height > 0, "width", "camera size must be > 0")
        need(1.0 <= self.camera_hz <= 50.0, "camera_hz", "must be in [1, 50] Hz")
        need(self.latency_ticks in (0, 1), "latency_ticks", "must be 0 or 1")
        need(0 < self.target_height_m <= self.max_height_m, "target_height_m",
             "must be in (0, max_height_m]")  # fmt: skip
        need(self.max_height_m <= MAX_HEIGHT_M, "max_height_m", "must be <= 20 m (the rule)")
        need(0 < self.near_m < self.far_m, "near_m", "must be in (0, far_m)")
        need(0 < self.speed_min <= self.speed_max, "speed_min", "must be in (0, speed_max]")
        for name in ("k_z", "clearance_m", "annulus_m", "bin_deg", "a_lat", "k_yaw",
                     "launch_speed", "search_speed", "search_spacing_m", "lost_timeout_s",
                     "speed_up_rate", "max_time_s", "speed_no_far", "ridge_min_m",
                     "end_stop_m", "end_offset_m", "end_spread_m", "end_sight_min_m",
                     "end_watch_ticks"):  # fmt: skip
            need(getattr(self, name) > 0, name, "must be > 0")
        for name in ("pose_sigma_xy_m", "pose_sigma_yaw_deg", "pose_noise_tau_s", "launch_m",
                     "end_bias_m",
                     "lost_slow_s", "lost_climb_s", "k_lat", "iou_every",
                     "lost_grace_ticks", "section_tol_cells", "start_clip_m",
                     "seen_memory_s", "relapse_s"):  # fmt: skip
            need(getattr(self, name) >= 0, name, "must be >= 0")
        need(self.grid_px >= 1, "grid_px", "must be >= 1")
        need(self.end_ticks >= 1, "end_ticks", "must be >= 1")
        need(0 < self.center_window <= 1, "center_window", "must be in (0, 1]")


# ---------------------------------------------------------------------- segmenters
def make_segmenter(cfg: MappingConfig, name: str | None = None):
    """The road segmenter named ``name`` (default ``cfg.segmenter``); ``learned`` is
    imported lazily."""
    if (name or cfg.segmenter) == "plane":
        return RoadPlaneSegmenter(cfg.road)
    try:
        from uavguide.perception.road.learned import RoadModelSegmenter
    except ImportError as e:
        raise RuntimeError(
            "segmenter 'learned' needs perception/road_model.py (RoadModelSegmenter), which "
            f"is not available ({e}); use --segmenter plane"
        ) from e
    try:  # the model path is resolved (and checked) by the segmenter itself
        return RoadModelSegmenter(cfg.learned_model, plane_config=cfg.road)
    except (OSError, ValueError) as e:
        raise RuntimeError(f"segmenter 'learned': {e} (set learned_model=...)") from e


# ---------------------------------------------------------------------- road geometry
@dataclass
class RoadView:
    """What guidance needs from one frame, in the world frame of the ESTIMATED pose."""

    ridge: np.ndarray  # (n, 2) centre-line points in view [m]
    height_m: float | None  # measured height above the ground below [m]
    nearest_m: float | None  # low percentile of the depth image [m]
    ground_z: float | None  # estimated ground z below the drone [m]
    mask: np.ndarray | None = None  # (H, W) bool road mask (None: no road)
    T_cam_world: np.ndarray | None = None  # (4, 4) from the estimated pose
    distance: MaskDistance | None = None  # the mask's distance transform


def measure_height(depth: np.ndarray, window: float, percentile: float):
    """(median depth of the central window, low percentile of all valid depth) [m].

    The camera looks straight down, so the central depth is the height above the
    ground below; None where there is no valid return.
    """
    h, w = depth.shape
    ch, cw = max(1, int(h * window / 2)), max(1, int(w * window / 2))
    win = depth[h // 2 - ch : h // 2 + ch, w // 2 - cw : w // 2 + cw]
    v = win[win > 0]
    height = float(median(v)) if v.size >= 4 else None
    sub = depth[::4, ::4]
    sv = sub[sub > 0]
    nearest = float(np.percentile(sv, percentile)) if sv.size >= 20 else None
    return height, nearest


def _rays_on_plane(px: np.ndarray, K: np.ndarray, plane, depth: np.ndarray) -> np.ndarray:
    """Camera points (n, 3) of continuous pixels px (n, 2): on the road plane when there is
    one (no depth noise), else at the pixel's depth (0 where there is none)."""
    rays = camera.pixel_to_camera(px[:, 0], px[:, 1], 1.0, K)  # (n, 3), z = 1
    if plane is not None:
        n = np.asarray(plane[:3], float)
        denom = rays @ n
        t = np.where(np.abs(denom) > 1e-6, -float(plane[3]) / np.where(denom == 0, 1, denom), 0)
        t = np.where(t > 0, t, 0.0)
    else:
        h, w = depth.shape
        u = np.clip(px[:, 0].astype(int), 0, w - 1)
        v = np.clip(px[:, 1].astype(int), 0, h - 1)
        t = depth[v, u].astype(float)
    return rays * t[:, None]


def _fill_holes(cells: np.ndarray, max_cells: float) -> np.ndarray:
    """Fill non-road blobs (h, w) bool that do not touch the border and are small."""
    lab_n, labels, stats, _ = cv2.connectedComponentsWithStats((~cells).view(np.uint8), 4)
    if lab_n <= 1:
        return cells
    h, w = cells.shape
    x, y, bw, bh, area = (stats[:, i] for i in range(5))
    hole = (x > 0) & (y > 0) & (x + bw < w) & (y + bh < h) & (area <= max_cells)
    hole[0] = False  # label 0 is the road itself (the zeros of ~cells)
    if not hole.any():
        return cells
    return cells | hole[labels]


@dataclass
class MaskDistance:
    """Distance transform of a road mask on a coarse grid (see ``centre_ridge``)."""

    dt: np.ndarray  # (gh, gw) float32 distance to the nearest non-road cell [cells]
    px_per_cell: tuple[float, float]  # (x, y) image pixels per cell

    def sample(self, px: np.ndarray) -> np.ndarray:
        """Bilinear dt [cells] at continuous pixels (n, 2); 0 outside the grid."""
        sx, sy = self.px_per_cell
        x = px[:, 0] / sx - 0.5
        y = px[:, 1] / sy - 0.5
        return ndimage.map_coordinates(self.dt, [y, x], order=1, mode="constant", cval=0.0)


def centre_ridge(mask: np.ndarray, grid_px: int, min_m: float, tol_cells: float,
                 m_per_px: float, max_hole_m2: float = 4.0):  # fmt: skip
    """Centre-line cells of a road mask (H, W): ((n, 2) continuous pixels, MaskDistance).

    The mask on a grid of ``grid_px`` pixels, holes of up to ``max_hole_m2`` inside the
    road filled (depth dropouts; nothing stands on the road) -> L2 distance to the nearest
    non-road cell (the image border is not an edge: the road goes on beyond it) -> cells
    within ``tol_cells`` of the local maximum (5x5) and at least ``min_m`` from an edge.
    """
    h, w = mask.shape
    gh, gw = max(1, h // grid_px), max(1, w // grid_px)
    cells = cv2.resize(mask.astype(np.float32), (gw, gh), interpolation=cv2.INTER_AREA) > 0.5
    sx, sy = w / gw, h / gh  # [px per cell]
    if not cells.any():
        return np.zeros((0, 2)), MaskDistance(np.zeros((gh, gw), np.float32), (sx, sy))
    cells = _fill_holes(cells, max_hole_m2 / max(m_per_px * grid_px, 1e-6) ** 2)
    dt = cv2.distanceTransform(cells.view(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    local_max = cv2.dilate(dt, np.ones((5, 5), np.uint8))
    min_cells = min_m / max(m_per_px * grid_px, 1e-6)
    rr, cc = np.nonzero((dt >= local_max - tol_cells) & (dt >= min_cells))
    return np.stack([(cc + 0.5) * sx, (rr + 0.5) * sy], axis=1), MaskDistance(dt, (sx, sy))


def section_on_axis(seg, dist: MaskDistance, step_cells: float = 2.0,
                    tol_cells: float = 1.2) -> np.ndarray:  # fmt: skip
    """(M,) bool: the segmenter's cross sections whose midpoint is on the mask's medial axis
    along the section, i.e. not nearer one edge than the other.

    Across a road the distance to the edge peaks at the centre line; at a section's midpoint
    C with unit direction u the distance at C +- step u must not exceed the one at C by
    more than ``tol_cells`` (the midpoint is then within ~tol of the axis). Near the
    road's end, where the end edge is the nearest, the three are equal and pass; a cut
    across a hairpin's two arms or its bend, or cut short by a hole, fails.
    """
    left, right = seg.edges_px
    if len(left) == 0:
        return np.zeros(0, bool)
    c = 0.5 * (left + right)
    u = right - left
    u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-9)
    step = step_cells * np.asarray(dist.px_per_cell)[None, :]
    d0 = dist.sample(c)
    d1 = dist.sample(c + step * u)
    d2 = dist.sample(c - step * u)
    return (d0 > 0) & (np.maximum(d1, d2) <= d0 + tol_cells)


def _mask_ridge(mask, ref_m: float, K, cfg: MappingConfig):
    """``centre_ridge`` of a road mask seen from ``ref_m`` [m] (the road plane's distance)
    with the flight's grid settings: ((n, 2) pixels, MaskDistance)."""
    return centre_ridge(mask, cfg.grid_px, cfg.ridge_min_m, cfg.ridge_tol_cells,
                        ref_m / float(K[0, 0]))  # fmt: skip


def road_view(seg, depth, K, T_world_cam_est, cfg: MappingConfig) -> RoadView:
    """Centre line in view (world xy, estimated pose) and the height measurements."""
    height, nearest = measure_height(depth, cfg.center_window, cfg.clearance_percentile)
    T_cam_world = camera.invert_transform(T_world_cam_est)
    cam_z = float(T_world_cam_est[2, 3])
    ground_z = None if height is None else cam_z - height
    if not seg.ok or not seg.mask.any():
        return RoadView(np.zeros((0, 2)), height, nearest, ground_z, None, T_cam_world)
    plane = seg.plane
    ref = float(plane[3]) if plane is not None else (height or cfg.target_height_m)
    px, dist = _mask_ridge(seg.mask, ref, K, cfg)
    if len(px) == 0:
        return RoadView(np.zeros((0, 2)), height, nearest, ground_z, seg.mask, T_cam_world, dist)
    pc = _rays_on_plane(px, K, plane, depth)
    pc = pc[pc[:, 2] > 0]
    pw = camera.transform_points(T_world_cam_est, pc)
    if ground_z is None and len(pw):
        ground_z = float(median(pw[:, 2]))
    return RoadView(pw[:, :2], height, nearest, ground_z, seg.mask, T_cam_world, dist)


def _mask_end(mask, K, T_cam_world, ground_z: float, start, direction) -> float | None:
    """March from ``start`` along ``direction`` (world xy) on the mask seen on the ground
    plane z = ground_z: distance [m] to where the road ends inside the image, or None."""
    d = np.arange(0.0, 15.0, 0.25)  # [m]
    xy = start[None, :] + d[:, None] * direction[None, :]
    uv, z = camera.project(np.column_stack([xy, np.full(len(d), ground_z)]), K, T_cam_world)
    h, w = mask.shape
    inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    ui = np.clip(uv[:, 0].astype(int), 0, w - 1)
    vi = np.clip(uv[:, 1].astype(int), 0, h - 1)
    road = mask[vi, ui] & inside
    for i in range(len(d) - 2):
        if not inside[i]:
            return None  # left the image while still on the road
        if not road[i] and not road[i + 1] and inside[i + 1]:
            return float(d[i])
    return None


def road_end_ahead(mask, K, T_cam_world, ground_z: float, start, direction,
                   offset_m: float = 2.0, spread_m: float = 1.5) -> float | None:  # fmt: skip
    """Distance [m] ahead of ``start`` to where the road visibly ends, or None.

    Three rays along ``direction``, through ``start`` and ``offset_m`` either side: at a
    road's end all three leave the mask inside the image within ``spread_m`` of each
    other (the end runs across the road); in a bend they leave it through the outer edge
    at very different distances, and where the road runs out of the image they do not
    leave it at all.
    """
    direction = np.asarray(direction, float)
    normal = np.array([-direction[1], direction[0]])
    ends = []
    for off in (0.0, -offset_m, offset_m):
        e = _mask_end(mask, K, T_cam_world, ground_z, np.asarray(start) + off * normal,
                      direction)  # fmt: skip
        if e is None:
            return None
        ends.append(e)
    if max(ends) - min(ends) > spread_m:
        return None
    return float(median(ends))


@dataclass(frozen=True)
class Crossing:
    """Where a circle around the drone crosses the centre line."""

    angle: float  # [rad] world direction from the drone
    point: np.ndarray  # (2,) mean of the centre points in the run [m]


def circle_crossings(points: np.ndarray, centre, radius: float, half_width: float,
                     bin_deg: float) -> list[Crossing]:  # fmt: skip
    """Runs of angle bins where centre-line points (n, 2) lie within ``half_width`` of
    the circle of ``radius`` around ``centre``; gaps of one bin are bridged."""
    if len(points) == 0:
        return []
    d = points - np.asarray(centre, float)
    r = np.hypot(d[:, 0], d[:, 1])
    sel = np.abs(r - radius) <= half_width
    if sel.sum() == 0:
        return []
    p, ds = points[sel], d[sel]
    ang = np.arctan2(ds[:, 1], ds[:, 0])
    nb = max(8, int(round(360.0 / bin_deg)))
    b = np.floor((ang + math.pi) / (2 * math.pi) * nb).astype(int) % nb
    occ = np.bincount(b, minlength=nb) > 0
    occ = occ | (np.roll(occ, 1) & np.roll(occ, -1))  # bridge one-bin gaps
    if occ.all():
        return []  # the whole circle is centre line: no structure (should not happen)
    start = int(np.argmin(occ))  # an empty bin: runs do not wrap past it
    order = (np.arange(nb) + start) % nb
    runs, cur = [], []
    for k in order:
        if occ[k]:
            cur.append(k)
        elif cur:
            runs.append(cur)
            cur = []
    if cur:
        runs.append(cur)
    out = []
    for run in runs:
        inside = np.isin(b, run)
        if inside.sum() == 0:
            continue
        q = p[inside].mean(axis=0)
        dq = q - np.asarray(centre, float)
        out.append(Crossing(float(math.atan2(dq[1], dq[0])), q))
    return out


def _median_sight(sights: list) -> tuple[np.ndarray, np.ndarray]:
    """(median point (2,), mean unit direction (2,)) of end sights (point, direction, ...)."""
    point = np.median(np.array([x[0] for x in sights]), axis=0)
    d = np.mean(np.array([x[1] for x in sights]), axis=0)
    return point, d / max(float(np.linalg.norm(d)), 1e-9)


def _angle_diff(a: float, b: float) -> float:
    return abs(wrap_angle(a - b))


# ---------------------------------------------------------------------- guidance
@dataclass
class Command:
    vx: float  # [m/s] world frame
    vy: float
    vz: float
    yaw_rate: float  # [rad/s]
    state: str
    note: str = ""


class Guidance:
    """Waypoint choice, speed, yaw, altitude and the recovery state machine.

    Everything it sees is in the estimated pose's world frame; it never sees the truth.
    """

    def __init__(self, cfg: MappingConfig, x0: float, y0: float, yaw0: float):
        self.cfg = cfg
        self.state = "launch"
        self.heading = float(yaw0)  # [rad] direction of travel along the road
        self.launch_from = np.array([x0, y0], float)
        self.launch_yaw = float(yaw0)
        self._hist = np.zeros((1024, 2))  # (cap, 2) path flown (est.), every >= 0.3 m
        self._hist_s = np.zeros(1024)  # (cap,) path length at each point [m]
        self._hist[0] = self.launch_from
        self._n_hist = 1
        self.path_length = 0.0  # [m] flown (est.)
        self.lost_since: float | None = None
        self.lost_events = 0
        self.last_good = self.launch_from.copy()  # last centre point below the drone
        self.search_theta = 0.0
        self.on_road = False  # this frame may go into the map
        self.speed = 0.0  # [m/s] commanded along the road (for logs)
        self.end_distance: float | None = None  # [m] road end ahead in view
        self.misses = 0  # consecutive tracking ticks without a way on
        self._end_sights: list = []  # (point (2,), direction (2,), distance, t) of the end
        self.end_watch: list | None = None  # [start t, ticks, sights] while confirming
        self.end_ignore_until = -math.inf  # [s] after an unconfirmed end
        self.last_watch: tuple[float, float] | None = None  # (end, start) of the last watch
        self.found_t = -math.inf  # [s] when the road was last found again
        self.prev_lost_since: float | None = None
        self.end_point = None  # ... once the end is recognised
        self.seen: np.ndarray | None = None  # (2,) road centre last seen while acquiring
        self.seen_t = -math.inf  # [s] when
        self.last_v = (0.0, 0.0)  # [m/s] last tracking velocity command
        self.survey: dict | None = None  # the end survey in progress (target, direction, ...)
        self.survey_result: dict = {}  # what the survey measured (for the metrics)
        self.false_ends: list = []  # (2,) places an end survey found the road going on

    # ---------------------------------------------------------------- helpers
    def _remember(self, xy: np.ndarray) -> None:
        n = self._n_hist
        step = float(np.linalg.norm(xy - self._hist[n - 1]))
        if step < 0.3:
            return
        if n == len(self._hist):
            self._hist = np.concatenate([self._hist, np.zeros_like(self._hist)])
            self._hist_s = np.concatenate([self._hist_s, np.zeros_like(self._hist_s)])
        self.path_length += step
        self._hist[n], self._hist_s[n] = xy, self.path_length
        self._n_hist = n + 1

    @property
    def history(self) -> np.ndarray:
        """(H, 2) the path flown (estimated positions) [m]."""
        return self._hist[: self._n_hist]

    def _visited(self, point: np.ndarray, recent_m: float = 1.0) -> bool:
        """Near the path flown, leaving out its last ``recent_m``."""
        n_old = int(np.searchsorted(self._hist_s[: self._n_hist], self.path_length - recent_m))
        if n_old == 0:
            return False
        d = self._hist[:n_old] - point
        return bool(np.min(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]) < self.cfg.visited_m**2)

    def _pick_near(self, crossings: list[Crossing]) -> Crossing | None:
        lim = math.radians(self.cfg.max_turn_deg)
        ok = [c for c in crossings if _angle_diff(c.angle, self.heading) <= lim]
        fresh = [c for c in ok if not self._visited(c.point)]
        pool = fresh or [c for c in ok if _angle_diff(c.angle, self.heading) <= math.pi / 4]
        if not pool:
            return None
        return min(pool, key=lambda c: _angle_diff(c.angle, self.heading))

    def _pick_far(self, crossings, near: Crossing, xy) -> Crossing | None:
        """The far crossing that continues from the drone through the near one."""
        d_near = near.point - xy
        a_near = math.atan2(d_near[1], d_near[0])
        best, best_cost = None, math.radians(80.0)
        for c in crossings:
            d = c.point - near.point
            if np.linalg.norm(d) < 1e-6 or self._visited(c.point):
                continue
            cost = _angle_diff(math.atan2(d[1], d[0]), a_near)
            if cost < best_cost:
                best, best_cost = c, cost
        return best

    def _end_estimate(self):
        """(point (2,), direction (2,)) of the road's end: the median of the sights from at
        least ``end_sight_min_m`` away (nearer, the ground beyond the end joins the mask),
        less ``end_bias_m`` (even from there the mask ends a little past the road)."""
        far = [x for x in self._end_sights if x[2] >= self.cfg.end_sight_min_m]
        if not far:  # seen only from near: where the mask ends is not where the road does
            log.info("road end seen only from nearer than %.1f m: not used to cut the map",
                     self.cfg.end_sight_min_m)  # fmt: skip
            return None
        point, d = _median_sight(far)
        return point - self.cfg.end_bias_m * d, d

    def _end_ahead(self, view: RoadView, p_near: np.ndarray, direction: np.ndarray):
        """Distance [m] from p_near to the road's end in view ahead, or None."""
        if view.mask is None or view.ground_z is None:
            return None
        end_d = road_end_ahead(view.mask, self._K, view.T_cam_world, view.ground_z, p_near,
                               direction, self.cfg.end_offset_m, self.cfg.end_spread_m)  # fmt: skip
        if end_d is not None and np.linalg.norm(p_near + end_d * direction - self.launch_from) < 8:
            end_d = None  # the road's start (the launch pad) looks like an end
        if end_d is not None and any(
            np.linalg.norm(p_near + end_d * direction - f) < 3.0 for f in self.false_ends
        ):
            end_d = None  # a bend the end survey found the road going on from
        self.end_distance = end_d
        return end_d

    def _altitude(self, view: RoadView, climb: bool = False) -> float:
        cfg = self.cfg
        if view.height_m is None:
            return 0.0
        target = cfg.target_height_m
        near = view.nearest_m
        if climb or (near is not None and near < view.height_m - cfg.clearance_m):
            target = cfg.max_height_m
        vz = cfg.k_z * (target - view.height_m)
        if view.height_m > cfg.max_height_m:
            vz = min(vz, -0.5)  # never linger above the measured cap
        return vz

    def _yaw_rate(self, yaw: float, yaw_des: float) -> float:
        return self.cfg.k_yaw * wrap_angle(yaw_des - yaw)

    def _set_state(self, new: str, t: float, note: str) -> None:
        if new == self.state:
            return
        if new in ("lost", "acquire") and self.state == "track":
            self.lost_events += 1
            log.warning("t=%.1f s: road %s (%s)", t, "lost" if new == "lost" else
                        "off below the drone", note)  # fmt: skip
        elif new == "track" and self.state in ("lost", "acquire"):
            lost_for = t - self.lost_since if self.lost_since is not None else 0.0
            log.info("t=%.1f s: road found again after %.1f s (%s)", t, lost_for, note)
        else:
            log.info("t=%.1f s: %s -> %s (%s)", t, self.state, new, note)
        relapse = (self.state == "track" and self.prev_lost_since is not None
                   and t - self.found_t <= self.cfg.relapse_s)  # fmt: skip
        if new in ("lost", "acquire") and self.lost_since is None:
            # lost again just after a recovery: go on with that search (no coast, climb)
            self.lost_since = self.prev_lost_since if relapse else t
            if relapse:
                self.seen, self.seen_t = self.last_good.copy(), t
        if new == "track":
            self.prev_lost_since, self.lost_since = self.lost_since, None
            self.found_t = t
        if new == "lost" and self.state in ("track", "launch") and not relapse:
            self.search_theta = 0.0  # a fresh search; from "acquire" the spiral goes on
        self.state = new

    # ---------------------------------------------------------------- the tick
    def step(self, t: float, xy: np.ndarray, yaw: float, view: RoadView, K,
             survey: SurveyFrame | None = None) -> Command:  # fmt: skip
        """One tick's command from the estimated position ``xy`` (2,) and yaw [rad].

        ``survey``: what the end survey measures in this frame, while surveying."""
        self._K = K
        self.on_road = False
        if self.state == "survey":
            return self._survey(t, xy, yaw, view, survey)
        if self.state in ("launch", "track"):  # the path flown along the road, not searching
            self._remember(xy)
        if self.state == "launch":
            if float(np.linalg.norm(xy - self.launch_from)) < self.cfg.launch_m:
                v = self.cfg.launch_speed
                vz = self._altitude(view)
                c, s = math.cos(self.heading), math.sin(self.heading)
                return Command(v * c, v * s, vz, self._yaw_rate(yaw, self.heading), "launch")
            self._set_state("track", t, f"launched {self.cfg.launch_m:.1f} m")
        cmd = self._track(t, xy, yaw, view)
        if cmd is not None:
            return cmd
        return self._recover(t, xy, yaw, view)

    def _track(self, t, xy, yaw, view: RoadView) -> Command | None:
        """Follow the centre line; None when the road is not usable this tick."""
        cfg = self.cfg
        ridge = view.ridge
        if len(ridge) < 3:
            return self._lose(t, "no road in view")
        dist = np.linalg.norm(ridge - xy, axis=1)
        i_near = int(np.argmin(dist))
        p_near = ridge[i_near]
        if dist[i_near] > cfg.acquire_m:
            return self._acquire(t, xy, yaw, view, dist)
        near = None
        for r in (cfg.near_m, cfg.near_m + 1.5, cfg.near_m - 1.0):  # a ridge gap on one circle
            if near is None and r > 1.0:
                near = self._pick_near(circle_crossings(ridge, xy, r, cfg.annulus_m, cfg.bin_deg))
        direction = np.array([math.cos(self.heading), math.sin(self.heading)])
        end_d = self._end_ahead(view, p_near, direction)
        if end_d is not None:
            self._end_sights.append((p_near + end_d * direction, direction.copy(), end_d, t))
        if t < self.end_ignore_until and self.end_watch is None:
            end_d = None
        if (
            end_d is not None
            and self.end_watch is None
            and self._turns_away(ridge, xy, near, direction, p_near)
        ):
            end_d = None  # the centre line bends on beyond the "end": a bend's outer edge
        if self.end_watch is not None or (end_d is not None and end_d <= cfg.end_stop_m):
            return self._watch_end(t, view, end_d)
        if near is None:
            return self._no_way_on(t, view, end_d)
        self.misses = 0
        h = view.height_m or cfg.target_height_m
        half_fwd = h * math.tan(math.radians(cfg.hfov_deg) / 2) * cfg.height / cfg.width
        far_r = max(cfg.near_m + 1.0, min(cfg.far_m, 0.85 * half_fwd))  # inside the view
        far = self._pick_far(
            circle_crossings(ridge, xy, far_r, cfg.annulus_m, cfg.bin_deg), near, xy
        )
        if self.state != "track":
            self._set_state("track", t, f"centre line {dist[i_near]:.1f} m away")
        self.on_road = True
        self.last_good = p_near.copy()

        chord = near.point - p_near
        tang = chord / max(float(np.linalg.norm(chord)), 1e-6)  # (2,) along the road
        self.heading = math.atan2(tang[1], tang[0])
        lat = p_near - xy
        lat -= tang * float(lat @ tang)  # perpendicular part only
        lat_v = cfg.k_lat * lat
        n_lat = float(np.linalg.norm(lat_v))
        if n_lat > cfg.lat_speed_max:
            lat_v *= cfg.lat_speed_max / n_lat
        speed, yaw_des = self._speed_and_yaw(xy, near, far, end_d)
        v = speed * tang + lat_v
        self.last_v = (float(v[0]), float(v[1]))
        return Command(float(v[0]), float(v[1]), self._altitude(view),
                       self._yaw_rate(yaw, yaw_des), "track")  # fmt: skip

    def _turns_away(self, ridge, xy, near, direction, p_near) -> bool:
        """A far crossing of the centre line well off the straight line ahead."""
        if near is None:
            return False
        cfg = self.cfg
        far = self._pick_far(circle_crossings(ridge, xy, cfg.far_m, cfg.annulus_m,
                                              cfg.bin_deg), near, xy)  # fmt: skip
        if far is None:
            return False
        rel = far.point - p_near
        return abs(float(rel @ np.array([-direction[1], direction[0]]))) > 3.0  # [m]

    def _watch_end(self, t, view: RoadView, end_d: float | None) -> Command:
        """The road's end may be in view: hover up to ``end_watch_ticks`` ticks; it is the
        end once ``end_ticks`` of them saw it (the test fails on some frames of a real
        end, whose ragged mask the flat ground beyond it joins), else fly on."""
        cfg = self.cfg
        if self.end_watch is None:
            self.end_watch = [t, 0, 0]  # start [s], ticks, sights
            log.info("t=%.1f s: road end in view %.1f m ahead? hovering to confirm", t,
                     end_d if end_d is not None else math.nan)  # fmt: skip
        self.end_watch[1] += 1
        self.end_watch[2] += end_d is not None
        self.on_road = True
        t0, ticks, hits = self.end_watch
        if hits >= cfg.end_ticks:
            return self._finish(t, f"road ends {self.end_distance or math.nan:.1f} m ahead in "
                                   f"view ({hits} of {ticks} frames)")  # fmt: skip
        if ticks < cfg.end_watch_ticks:
            return Command(0.0, 0.0, self._altitude(view), 0.0, "track", "end in view?")
        self.end_watch = None
        log.info("t=%.1f s: not the road's end (%d of %d frames); on", t, hits, ticks)
        self.last_watch = (t, t0)
        self.end_ignore_until = t + 1.0
        return Command(0.0, 0.0, self._altitude(view), 0.0, "track", "end not confirmed")

    def _finish(self, t: float, note: str) -> Command:
        """The road's end: its position from the sights since the last watch began; then
        the end survey (``end_survey``) or the flight's end."""
        t0 = self.end_watch[0] if self.end_watch is not None else self.last_watch[1]
        self._end_sights = [x for x in self._end_sights if x[3] >= t0 - 1.0]
        self.end_point = self._end_estimate()
        self.end_watch = None
        rough = self.end_point
        if rough is None and self._end_sights:  # seen only from near: still a place to go
            rough = _median_sight(self._end_sights)
        if self.cfg.end_survey and rough is not None:
            point, d = rough
            # The road's axis for the lip profile: the path flown up to here follows the
            # centre line (the frames' centre points near a rounded mask end stray, and
            # a first estimate past the end would put them on the cap).
            s_path = self._hist_s[: self._n_hist]
            recent = self.history[s_path >= s_path[-1] - 20.0]
            travel = recent[-1] - recent[0]  # the way flown: sights from near can point off
            norm = float(np.linalg.norm(travel))
            axis = None
            if norm > 5.0:
                # gentle bends only: extrapolated round a tight one the arc goes astray
                axis = _road_axis(recent, point, travel / norm, radius_m=(15.0, 300.0),
                                  window=(-30.0, 0.0), max_offset_m=1.5)  # fmt: skip
            self.survey = {"target": point - self.cfg.survey_back_m * d, "direction": d,
                           "from": point - 4.0 * d, "t0": t, "ticks": 0, "sights": [],
                           "origin": point, "profile": [], "axis": axis, "hover": []}  # fmt: skip
            self.survey_result = {"first_estimate": [float(v) for v in point],
                                  "axis_from": None if axis is None else "path"}  # fmt: skip
            self._set_state("survey", t, f"{note}; surveying the end from above")
            return Command(0.0, 0.0, 0.0, 0.0, "survey")
        self._set_state("end", t, note)
        return Command(0.0, 0.0, 0.0, 0.0, "end")

    def _survey(self, t, xy, yaw, view: RoadView, survey: SurveyFrame | None) -> Command:
        """Fly at ``survey_speed`` to ``survey_back_m`` before the first end estimate (at
        most 10 s), hover ``survey_ticks`` frames measuring where the end segmenter's mask
        ends (the median of the three rays of the end test, cast from 4 m before the
        estimate). If that lies ``survey_trust_gap_m`` or more past the first estimate,
        the first is kept; else the end is ``end_cap_m`` before it. Too few sights keep
        the first estimate."""
        cfg, sv = self.cfg, self.survey
        d = sv["direction"]
        to = sv["target"] - xy
        dist = float(np.linalg.norm(to))
        arrived = dist < 0.5 or t - sv["t0"] > 10.0
        vz = self._altitude(view)
        yaw_rate = self._yaw_rate(yaw, math.atan2(d[1], d[0]))
        if not arrived:
            v = min(cfg.survey_speed, 0.8 * dist) * to / max(dist, 1e-6)
            return Command(float(v[0]), float(v[1]), vz, yaw_rate, "survey", "to the end")
        sv["ticks"] += 1
        sv["goes_on"] = sv.get("goes_on", 0) + self._road_goes_on(xy, view)
        if sv["goes_on"] * 2 > cfg.survey_ticks:  # a bend's outer edge, not the road's end
            return self._resume(t, view, sv["goes_on"], sv["ticks"])
        end_mask = None if survey is None else survey.mask
        if survey is not None and len(survey.along):
            sv["profile"].append((survey.along, survey.z))
        if survey is not None and survey.depth is not None:
            sv["hover"].append(survey)
        if end_mask is not None and view.ground_z is not None and view.T_cam_world is not None:
            normal = np.array([-d[1], d[0]])
            ends = [_mask_end(end_mask, self._K, view.T_cam_world, view.ground_z,
                              sv["from"] + off * normal, d)
                    for off in (0.0, -cfg.end_offset_m, cfg.end_offset_m)]  # fmt: skip
            if all(e is not None for e in ends):  # the cap is round: no spread test here
                sv["sights"].append(sv["from"] + float(np.median(ends)) * d)
        if sv["ticks"] < cfg.survey_ticks:
            return Command(0.0, 0.0, vz, yaw_rate, "survey", "measuring the end")
        return self._end_from_survey(t)

    def _end_from_survey(self, t: float) -> Command:
        """The survey's verdict: the road's lip in the height profile if found, else the
        end segmenter's mask rule, else the first estimate; then the flight's end."""
        cfg, sv = self.cfg, self.survey
        d = sv["direction"]
        n = len(sv["sights"])
        self.survey_result["sights"] = n
        step = None
        axis = sv.get("axis")
        if axis is None and sv["hover"]:  # the hover's own centre lines give the axis
            ridges = np.concatenate([f.ridge for f in sv["hover"]])
            self.survey_result["hover_ridge_points"] = len(ridges)
            axis = _axis_from_view(ridges, sv["origin"], d)
            if axis is not None:
                self.survey_result["axis_from"] = "view"
                sv["profile"] = [end_profile(f.depth, self._K, f.T_world_cam, axis, cfg)
                                 for f in sv["hover"]]  # fmt: skip
        kind = None if axis is None else "line" if axis.centre is None else "circle"
        self.survey_result["axis"] = kind
        self.survey_result["axis_radius_m"] = None if kind != "circle" else axis.radius
        self.survey_result["direction"] = [float(v) for v in d]  # of the end sights
        if axis is not None:  # the profile's axis at the first estimate's foot
            self.survey_result["axis_origin"] = [float(v) for v in axis.origin]
            self.survey_result["axis_direction"] = [float(v) for v in axis.direction]
        if sv["profile"] and axis is not None:
            step = find_end_step(np.concatenate([a for a, _ in sv["profile"]]),
                                 np.concatenate([z for _, z in sv["profile"]]), cfg)  # fmt: skip
        if step is not None:
            x, drop = step
            self.end_point = axis.point(x)
            self.survey_result.update(used="step", step_at_m=x, step_drop_m=drop)
            note = (
                f"road end measured from above: the road's {100 * drop:.1f} cm lip "
                f"{x:+.1f} m from the first estimate"
            )
        elif n >= max(3, cfg.survey_ticks // 3):
            mask_end = np.median(np.array(sv["sights"]), axis=0)
            self.survey_result["mask_end"] = [float(v) for v in mask_end]
            first = self.end_point
            if first is None:  # seen only from near: the raw sights, less the far bias
                raw = np.asarray(self.survey_result["first_estimate"])
                first = (raw - cfg.end_bias_m * d, d)
            gap = float((mask_end - first[0]) @ d)
            if gap >= cfg.survey_trust_gap_m:
                # the first estimate ends a cap's length before the survey mask: that
                # segmenter stopped at the road's end, not at the cap's
                self.end_point = first
                used = "first"
            else:
                self.end_point = (mask_end - cfg.end_cap_m * d, d)
                used = "survey"
            self.survey_result["used"] = used
            note = (
                f"road end measured from above ({n} of {sv['ticks']} frames; mask ends "
                f"{gap:.1f} m past the first estimate: "
                f"{used} estimate used)"
            )
        else:
            note = f"end survey saw the end in {n} of {sv['ticks']} frames: first estimate kept"
            if self.end_point is None:  # seen only from near, where the cap joins the mask
                self.end_point = (sv["target"] + (cfg.survey_back_m - cfg.end_cap_m) * d, d)
        self.survey = None
        if self.end_point is not None:
            self.survey_result["end"] = [float(v) for v in self.end_point[0]]
        self._set_state("end", t, note)
        return Command(0.0, 0.0, 0.0, 0.0, "end")

    def _road_goes_on(self, xy: np.ndarray, view: RoadView) -> bool:
        """The centre line in view crosses the ``far_m`` circle around the drone somewhere
        not flown over: the road goes on from here. (At a real end the mask runs on
        over the flat cap, but its ridge stops ``ridge_min_m`` short of the cap's rim,
        within ~4.5 m of the hovering drone: a smaller circle would cross it.)"""
        cfg = self.cfg
        if len(view.ridge) < 3:
            return False
        crossings = circle_crossings(view.ridge, xy, cfg.far_m, cfg.annulus_m, cfg.bin_deg)
        return any(not self._visited(c.point) for c in crossings)

    def _resume(self, t: float, view: RoadView, goes_on: int, ticks: int) -> Command:
        """The survey found the road going on beyond the 'end': back to tracking; end
        sights within 3 m of that place are ignored from now on."""
        self.false_ends.append(
            self.survey["target"] + self.cfg.survey_back_m * self.survey["direction"]
        )
        self.survey = None
        self.end_point = None
        self.survey_result["cancelled"] = self.survey_result.get("cancelled", 0) + 1
        self.last_watch = None
        self._set_state("track", t, f"not the road's end: the road goes on in {goes_on} of "
                                    f"{ticks} survey frames (a bend)")  # fmt: skip
        return Command(0.0, 0.0, self._altitude(view), 0.0, "track", "end cancelled")

    def _lose(self, t: float, note: str) -> Command | None:
        """Lost; but lost just after an end that was not confirmed: that was the end."""
        if self.last_watch is not None and t - self.last_watch[0] <= self.cfg.relapse_s:
            return self._finish(t, f"road lost {t - self.last_watch[0]:.1f} s after an end "
                                   "in view: that was its end")  # fmt: skip
        self._set_state("lost", t, note)
        return None

    def _no_way_on(self, t, view: RoadView, end_d: float | None) -> Command | None:
        """No crossing ahead: the road's end (it stops in view), a ragged frame, or lost."""
        cfg = self.cfg
        if end_d is not None:
            return self._watch_end(t, view, end_d)
        self.misses += 1
        if self.misses <= cfg.lost_grace_ticks and self.state == "track":
            # a frame or two without a way on (ragged mask): hold the last velocity
            self.on_road = True
            return Command(*self.last_v, self._altitude(view), 0.0, "track", "hold")
        return self._lose(t, "no way on ahead, road not ending in view")

    def _speed_and_yaw(self, xy, near: Crossing, far: Crossing | None, end_d: float | None):
        """Speed [m/s] from the curvature the crossings imply; yaw [rad] towards the far one.

        A circle's chord of length L at angle a from the tangent has curvature 2 sin(a) / L.
        """
        cfg = self.cfg
        speed = cfg.speed_max
        if far is not None:
            to_far = far.point - xy
            chord_len = float(np.linalg.norm(to_far))
            turn = _angle_diff(math.atan2(to_far[1], to_far[0]), self.heading)
            kappa = 2.0 * math.sin(min(turn, math.pi / 2)) / max(chord_len, 1e-3)  # [1/m]
            speed = min(speed, math.sqrt(cfg.a_lat / max(kappa, 1e-6)))
            yaw_des = math.atan2(to_far[1], to_far[0])
        else:
            speed = min(speed, cfg.speed_no_far)
            yaw_des = near.angle
        if end_d is not None and end_d < cfg.end_slow_m:  # creep up to the stop
            speed = min(speed, max(0.5, end_d - cfg.end_stop_m + 0.5))
        speed = max(cfg.speed_min, speed) if end_d is None else max(0.3, speed)
        # slow down at once, speed up gently: the curvature estimate is noisy
        speed = min(speed, self.speed + cfg.speed_up_rate / cfg.camera_hz)
        self.speed = speed
        return speed, yaw_des

    def _acquire(self, t, xy, yaw, view: RoadView, dist: np.ndarray) -> Command:
        """Road in view but not below: fly to its nearest centre point not flown over."""
        cfg = self.cfg
        order = np.argsort(dist)
        target = view.ridge[order[0]]
        for i in order[:: max(1, len(order) // 50)]:
            if not self._visited(view.ridge[i]):
                target = view.ridge[i]
                break
        self._set_state("acquire", t, f"centre line {dist[order[0]]:.1f} m away")
        self.seen, self.seen_t = target.copy(), t
        if self._timed_out(t):
            return Command(0.0, 0.0, 0.0, 0.0, "abort")
        d = target - xy
        n = max(float(np.linalg.norm(d)), 1e-6)
        v = min(cfg.search_speed, 0.8 * n) * d / n
        return Command(float(v[0]), float(v[1]), self._altitude(view),
                       self._yaw_rate(yaw, self.heading), "acquire")  # fmt: skip

    def _timed_out(self, t: float) -> bool:
        if self.lost_since is not None and t - self.lost_since > self.cfg.lost_timeout_s:
            self._set_state("abort", t, f"road not found for {self.cfg.lost_timeout_s:.0f} s")
            return True
        return False

    def _recover(self, t, xy, yaw, view: RoadView) -> Command:
        """Lost: coast slowly, then hover and climb, then spiral around the last road point."""
        cfg = self.cfg
        if self._timed_out(t):
            return Command(0.0, 0.0, 0.0, 0.0, "abort")
        lost_for = t - (self.lost_since if self.lost_since is not None else t)
        if lost_for < cfg.lost_slow_s:
            c, s = math.cos(self.heading), math.sin(self.heading)
            v = cfg.speed_min
            return Command(v * c, v * s, self._altitude(view), 0.0, "lost", "coast")
        vz = self._altitude(view, climb=True)
        if self.seen is not None and t - self.seen_t <= cfg.seen_memory_s:
            d = self.seen - xy  # the road was seen there a moment ago (acquire)
            n = float(np.linalg.norm(d))
            if n > 1.0:
                v = min(cfg.search_speed, 0.8 * n) * d / n
                return Command(float(v[0]), float(v[1]), vz, 0.0, "lost", "to the road seen")
        if lost_for < cfg.lost_slow_s + cfg.lost_climb_s:
            return Command(0.0, 0.0, vz, 0.0, "lost", "climb")
        b = cfg.search_spacing_m / (2 * math.pi)  # [m/rad] spiral r = b * theta
        r = max(b * self.search_theta, 1.0)
        self.search_theta += cfg.search_speed / r / cfg.camera_hz
        r = b * self.search_theta
        target = self.last_good + r * np.array([math.cos(self.search_theta),
                                                math.sin(self.search_theta)])  # fmt: skip
        d = target - xy
        v = cfg.k_lat * 2.0 * d
        n = float(np.linalg.norm(v))
        if n > cfg.search_speed * 1.5:
            v *= cfg.search_speed * 1.5 / n
        return Command(float(v[0]), float(v[1]), vz, cfg.search_yaw_rate, "lost", "search")


@dataclass(frozen=True)
class _MapContext:
    """What ``mappable`` needs of the guidance, as it was when the frame was taken."""

    path_length: float
    launch_from: np.ndarray
    launch_yaw: float

    @staticmethod
    def of(guidance: Guidance) -> _MapContext:
        return _MapContext(guidance.path_length, np.array(guidance.launch_from, float),
                           guidance.launch_yaw)  # fmt: skip


def mappable(seg, distance, T_world_cam: np.ndarray, at: _MapContext, cfg):
    """The segmentation with only the cross sections the map should take.

    Dropped: sections whose midpoint is off the mask's medial axis (``section_on_axis``:
    the segmenter's cuts across a hairpin), and, over the first ``start_clip_m`` of the
    flight, sections behind the launch pad (the drone starts above the road's start, and
    the flat ground just beyond a road's end joins the mask there). ``distance``: the
    mask's ``MaskDistance`` (None: no medial-axis test); ``at``: the guidance then.
    """
    left, right = seg.edges_cam
    if len(left) == 0:
        return seg
    keep = np.ones(len(left), bool)
    if cfg.filter_sections and distance is not None:
        keep &= section_on_axis(seg, distance, tol_cells=cfg.section_tol_cells)
    if at.path_length < cfg.start_clip_m:
        c = camera.transform_points(T_world_cam, 0.5 * (left + right))[:, :2]
        yaw0 = at.launch_yaw
        keep &= (c - at.launch_from) @ np.array([math.cos(yaw0), math.sin(yaw0)]) >= 0
    if keep.all():
        return seg
    return _keep_sections(seg, keep)


def _keep_sections(seg, keep: np.ndarray):
    """The segmentation with only its cross sections where ``keep`` (M,) bool; the world
    fields are dropped (the map moves the camera-frame edges with the frame's pose)."""
    left, right = seg.edges_cam
    return dataclasses.replace(
        seg,
        edges_px=(seg.edges_px[0][keep], seg.edges_px[1][keep]),
        edges_cam=(left[keep], right[keep]),
        center_px=seg.center_px[keep],
        center_cam=seg.center_cam[keep],
        edges_world=None,
        center_world=None,
    )


def _slim(seg):
    """The segmentation without its images (kept for the map until the flight ends)."""
    return dataclasses.replace(seg, mask=np.zeros((1, 1), bool), surface=None,
                               height_above_plane=np.zeros((1, 1), np.float32))  # fmt: skip


def _clip_beyond_end(seg, T_world_cam, end, cfg):
    """(segmentation, number dropped): sections past the road end the drone recognised.

    The end comes from its sights 4.5-6.5 m ahead (``Guidance._end_estimate``); from
    nearer, the segmenter joins the flat ground beyond a road's end to the road, so later
    frames see road there. Sections more than ``end_margin_m`` past it are dropped.
    """
    left, right = seg.edges_cam
    if end is None or len(left) == 0 or cfg.end_margin_m < 0:
        return seg, 0
    point, direction = end
    c = camera.transform_points(T_world_cam, 0.5 * (left + right))[:, :2]
    rel = c - point
    beyond = (rel @ direction > cfg.end_margin_m) & (np.linalg.norm(rel, axis=1) < 10.0)
    if not beyond.any():
        return seg, 0
    keep = ~beyond
    return _keep_sections(seg, keep), int(beyond.sum())


@dataclass
class SurveyFrame:
    """What the end survey measures in one frame: the end segmenter's road mask (None
    without one) and the height profile points along the road (``end_profile``)."""

    mask: np.ndarray | None
    along: np.ndarray  # (n,) [m] along the survey direction from the first estimate
    z: np.ndarray  # (n,) [m] world height of those points
    # without an axis from the path flown: the frame, for a profile once the hover's
    # centre lines have given one (``_axis_from_view``)
    ridge: np.ndarray | None = None  # (m, 2) the centre line in view, world xy [m]
    depth: np.ndarray | None = None
    T_world_cam: np.ndarray | None = None


def end_profile(depth, K, T_world_cam, axis: RoadAxis, cfg: MappingConfig, stride: int = 2):
    """(along, z) of the valid depth pixels (every ``stride``-th) within
    ``step_lateral_m`` of the road ``axis``, world frame [m], for ``along`` in the step
    search range widened by the fit sides."""
    h, w = depth.shape
    rays = camera.pixel_rays(K, w, h)[::stride, ::stride]
    z = depth[::stride, ::stride]
    ok = z > 0
    P = camera.transform_points(T_world_cam, rays[ok] * z[ok][:, None])
    along, lateral = axis.coords(P[:, :2])
    lo, hi = cfg.step_search_m
    keep = (np.abs(lateral) <= cfg.step_lateral_m) & (along >= lo - cfg.step_side_m)
    keep &= along < hi + cfg.step_side_m
    return along[keep], P[keep, 2]


def find_end_step(along, z, cfg: MappingConfig) -> tuple[float, float] | None:
    """(position [m] along, drop [m]) of the road's lip in a height profile, or None.

    Bin medians every ``step_bin_m``; at each candidate x (half-bin steps, outwards from
    the search range's start) a line is fitted to the bins ``step_side_m`` before and
    another to those after; the drop is the first minus the second at x (slopes and the
    road's grade cancel). The first x whose drop is within [step_min_m, step_max_m] and
    whose fit after it is level (|slope| <= ``step_cap_slope_max``: the cap) starts the
    edge; the edge is the largest such drop within 1 m after it."""
    lo, hi = cfg.step_search_m
    side, b = cfg.step_side_m, cfg.step_bin_m
    edges = np.arange(lo - side, hi + side + 1e-9, b)
    if len(along) < 100 or len(edges) < 4:
        return None
    idx = np.digitize(along, edges) - 1
    centres = edges[:-1] + b / 2
    med = np.full(len(centres), np.nan)
    order = np.argsort(idx, kind="stable")
    bounds = np.searchsorted(idx[order], np.arange(len(centres) + 1))
    for i in range(len(centres)):
        vals = z[order[bounds[i] : bounds[i + 1]]]
        if len(vals) >= 20:
            med[i] = median(vals)
    good = np.isfinite(med)
    xs, drops, level = [], [], []
    for x in np.arange(lo, hi, b / 2):
        L = good & (centres >= x - side) & (centres < x)
        R = good & (centres >= x) & (centres < x + side)
        if L.sum() < 4 or R.sum() < 4:
            continue
        left = np.polyval(np.polyfit(centres[L], med[L], 1), x)
        fit_r = np.polyfit(centres[R], med[R], 1)
        xs.append(x)
        drops.append(left - np.polyval(fit_r, x))
        level.append(abs(fit_r[0]) <= cfg.step_cap_slope_max)
    xs, drops, level = np.array(xs), np.array(drops), np.array(level, bool)
    ok = level & (drops <= cfg.step_max_m)
    start = np.flatnonzero(ok & (drops >= cfg.step_min_m))
    if len(start) == 0:
        return None
    x0 = xs[start[0]]
    near = (xs >= x0) & (xs <= x0 + 1.0) & ok
    j = int(np.argmax(np.where(near, drops, -np.inf)))
    return float(xs[j]), float(drops[j])


def _survey_frame(guidance, end_model, seg_model, seg, view, depth, K,
                  T_est) -> SurveyFrame | None:  # fmt: skip
    """While the end survey hovers: the end segmenter's road mask of this frame (the
    flight's own when the two are the same) and the profile along the road. Without an
    axis from the path flown, the centre line in view gives one (``_axis_from_view``)."""
    if guidance.state != "survey" or guidance.survey is None:
        return None
    mask = None
    if end_model is not None:
        end_seg = (seg if end_model is seg_model
                   else end_model.segment(depth, K, T_est, sections=False))  # fmt: skip
        mask = end_seg.mask if end_seg.ok else None
    along = z = np.zeros(0)
    sv = guidance.survey
    if guidance.cfg.survey_step and sv.get("axis") is None and view is not None:
        return SurveyFrame(mask, along, z, view.ridge, depth, T_est)  # axis from the hover
    if guidance.cfg.survey_step and sv.get("axis") is not None:  # none: no lip test
        along, z = end_profile(depth, K, T_est, sv["axis"], guidance.cfg)
    return SurveyFrame(mask, along, z)


@dataclass
class RoadAxis:
    """The road's centre line near its end as a circular arc (a line when nearly
    straight): (along, lateral) coordinates [m] of world points, ``along`` from the foot
    of the end estimate, positive in the direction of travel, ``lateral`` + left."""

    origin: np.ndarray  # (2,) the estimate's foot on the axis
    direction: np.ndarray  # (2,) unit tangent there
    centre: np.ndarray | None = None  # (2,) circle centre (None: a line)
    radius: float = math.inf

    @property
    def _side(self) -> float:
        """+1 when the circle's centre lies to the left of the direction of travel."""
        left = np.array([-self.direction[1], self.direction[0]])
        return 1.0 if (self.centre - self.origin) @ left > 0 else -1.0

    def coords(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        rel = np.asarray(xy, float) - self.origin
        if self.centre is None:
            left = np.array([-self.direction[1], self.direction[0]])
            return rel @ self.direction, rel @ left
        side = self._side
        r0 = self.origin - self.centre
        q = np.asarray(xy, float) - self.centre
        ang = np.arctan2(r0[0] * q[:, 1] - r0[1] * q[:, 0], q @ r0)  # from the origin, CCW
        return side * ang * self.radius, side * (self.radius - np.linalg.norm(q, axis=1))

    def point(self, along: float) -> tuple[np.ndarray, np.ndarray]:
        """(world xy (2,), unit tangent (2,)) of the axis at ``along``."""
        if self.centre is None:
            return self.origin + along * self.direction, self.direction
        a = self._side * along / self.radius
        c, s_ = math.cos(a), math.sin(a)
        r0 = self.origin - self.centre
        p = self.centre + np.array([c * r0[0] - s_ * r0[1], s_ * r0[0] + c * r0[1]])
        t = np.array([c * self.direction[0] - s_ * self.direction[1],
                      s_ * self.direction[0] + c * self.direction[1]])  # fmt: skip
        return p, t


def _road_axis(centres, origin, direction, radius_m=(4.0, 300.0), window=(-10.0, -2.5),
               max_offset_m: float = math.inf):  # fmt: skip
    """The road's axis before its end (a ``RoadAxis``), fitted to the points (n, 2) on the
    road's centre ``window`` [m] along ``direction`` from ``origin`` (the survey passes the
    path flown), refitted once without those 0.5 m off the first fit: a circle
    (algebraic least squares) with a radius in ``radius_m``, else a line; None with fewer
    than 5 points, a residual above 0.4 m RMS or ``origin`` more than ``max_offset_m``
    beside it.
    The end estimate comes from straight sight lines from further back: on a bending end
    (world2: 36 deg in the last 10 m) its direction is off by 25 deg and a straight strip
    would cross the road's edge, so the profile follows the road instead."""
    d = np.asarray(direction, float)
    c = np.asarray(centres, float)
    o = np.asarray(origin, float)
    along = (c - o) @ d
    near = c[(along >= window[0]) & (along <= window[1])]
    if len(near) < 5:
        return None
    for _ in range(2):  # fit, drop the points 0.5 m off it, refit
        axis = _fit_axis(near, o, d, radius_m)
        off = np.abs(axis.coords(near)[1])
        if np.all(off <= 0.5) or (off <= 0.5).sum() < 5:
            break
        near = near[off <= 0.5]
    # A poor fit (a hairpin tighter than the radius range seen as a line) is no axis, nor
    # is one the estimate lies more than ``max_offset_m`` beside (not the road's).
    if (
        float(np.sqrt(np.mean(off**2))) > 0.4
        or abs(float(axis.coords(o[None])[1][0])) > max_offset_m
    ):
        return None
    return axis


def _axis_from_view(ridge: np.ndarray, origin, direction) -> RoadAxis | None:
    """The road's axis from the centre lines in view while hovering (``RoadView.ridge``,
    (n, 2) world xy) over the 12 m to 3 m before the first end estimate ``origin``, or None.

    The path flown gives no axis where the road bends tightly in its last 20 m (an arc
    fitted there and carried on to the end goes astray). Hovering near the end, the
    drone sees those last metres itself: the mask's medial axis runs along the road's
    centre up to its end, so a circle (radius 5 m or more) or line fitted there is only
    carried on a few metres. Not nearer the estimate: over the round cap beyond the end
    (the learned mask's estimate lies ~3 m past it) the medial axis wanders. Measured
    where the estimate is, the axis only needs the estimate on the road: within 3 m of it
    (an end found by losing the road just after it lay 1.8 m beside it on seed 9)."""
    if len(ridge) < 5:
        return None
    return _road_axis(ridge, origin, direction, radius_m=(5.0, 300.0), window=(-12.0, -3.0),
                      max_offset_m=3.0)  # fmt: skip


def _fit_axis(near, o, d, radius_m) -> RoadAxis:
    """Circle (radius within ``radius_m``) or line through the points (n, 2)."""
    mean = near.mean(axis=0)
    _, vecs = np.linalg.eigh((near - mean).T @ (near - mean))
    tangent = vecs[:, 1] if vecs[:, 1] @ d >= 0 else -vecs[:, 1]
    line = RoadAxis(mean + ((o - mean) @ tangent) * tangent, tangent)
    # circle x^2 + y^2 + D x + E y + F = 0, centred on the points' mean for conditioning
    q = near - mean
    A = np.column_stack([q, np.ones(len(q))])
    sol, *_ = np.linalg.lstsq(A, -(q**2).sum(axis=1), rcond=None)
    cen = -0.5 * sol[:2]
    r2 = float(cen @ cen - sol[2])
    if not radius_m[0] ** 2 <= r2 <= radius_m[1] ** 2:
        return line
    centre, radius = cen + mean, math.sqrt(r2)
    foot = centre + radius * (o - centre) / max(float(np.linalg.norm(o - centre)), 1e-9)
    left = np.array([-(foot - centre)[1], (foot - centre)[0]]) / radius  # CCW tangent
    tangent = left if left @ d >= 0 else -left
    return RoadAxis(foot, tangent, centre, radius)


# ---------------------------------------------------------------------- the flight
class _Timer:
    """Accumulated wall and CPU time per named part of a tick (CPU: the loop's own
    thread; the map worker's is counted apart, ``map_worker_cpu_ms``)."""

    def __init__(self):
        self.total = dict.fromkeys(TICK_PARTS, 0.0)
        self.cpu = dict.fromkeys(TICK_PARTS, 0.0)
        self._t, self._c = time.perf_counter(), time.thread_time()

    def reset(self) -> None:
        self._t, self._c = time.perf_counter(), time.thread_time()

    def lap(self, name: str) -> None:
        t, c = time.perf_counter(), time.thread_time()
        self.total[name] += t - self._t
        self.cpu[name] += c - self._c
        self._t, self._c = t, c


class _PoseNoise:
    """Estimated pose = true pose + Gauss-Markov noise (white when tau = 0)."""

    def __init__(self, cfg: MappingConfig, rng: np.random.Generator):
        self.sig = np.array([cfg.pose_sigma_xy_m, cfg.pose_sigma_xy_m,
                             math.radians(cfg.pose_sigma_yaw_deg)])  # fmt: skip
        dt = 1.0 / cfg.camera_hz
        self.a = math.exp(-dt / cfg.pose_noise_tau_s) if cfg.pose_noise_tau_s > 0 else 0.0
        self.rng = rng
        self.e = self.sig * rng.standard_normal(3) if self.sig.any() else np.zeros(3)

    def estimate(self, x, y, z, yaw) -> camera.Pose:
        if self.sig.any():
            w = self.rng.standard_normal(3)
            self.e = self.a * self.e + math.sqrt(1.0 - self.a**2) * self.sig * w
        ex, ey, eyaw = self.e
        return camera.Pose(x + ex, y + ey, z, 0.0, 0.0, wrap_angle(yaw + eyaw))


def _world(world_or_name):
    if isinstance(world_or_name, str):
        from uavguide.datasets import world as world_module  # looked up at call time

        return world_module.load_world(world_or_name)
    return world_or_name


def _iou(pred: np.ndarray, truth: np.ndarray) -> float | None:
    union = int((pred | truth).sum())
    if union == 0:
        return None
    return float((pred & truth).sum()) / union


class _RunLog:
    """Attach a FileHandler (RUN/log.txt) to the uavguide loggers for one run."""

    def __init__(self, path: Path):
        self.path = path
        self.handler = None

    def __enter__(self):
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.handler = logging.FileHandler(self.path, mode="w", encoding="utf-8")
        self.handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: "
                                                    "%(message)s"))  # fmt: skip
        self.handler.setLevel(logging.INFO)
        root = logging.getLogger("uavguide")
        self._old_level = root.level
        if root.getEffectiveLevel() > logging.INFO:
            root.setLevel(logging.INFO)
        root.addHandler(self.handler)
        return self

    def __exit__(self, *exc):
        root = logging.getLogger("uavguide")
        root.removeHandler(self.handler)
        root.setLevel(self._old_level)
        self.handler.close()
        return False


@dataclass
class _Seen:
    """A rendered frame with its tick index and the pose estimate at its capture."""

    frame: object
    k: int
    pose_est: object


class _Camera:
    """The mapping camera. ``capture`` takes this tick's frame and returns the one to act
    on now: that same frame without latency; with ``latency_ticks=1`` the previous one
    (None on the first tick) while this tick's renders in a ``RenderProcess``, collected
    by ``finish``. Noise is drawn in tick order either way: flights are repeatable."""

    def __init__(self, world, rc, seed: int, latency_ticks: int, proc=None):
        from uavguide.datasets.render import Renderer
        from uavguide.datasets.render_process import RenderProcess

        self.proc, self.renderer, self.rng = None, None, None
        self.job, self.pending = None, None
        self.own = proc is None  # a given render process is the caller's to close
        if latency_ticks:
            if proc is not None:
                proc.check_casts_for(rc)
            self.proc = proc if proc is not None else RenderProcess(world, rc, cast_threads=1)
            self.K = self.proc.K
        else:
            self.renderer = Renderer(world, rc)
            self.rng = np.random.default_rng(seed)
            self.K = self.renderer.K

    def capture(self, pose_true, k: int, pose_est, outputs, binning: int = 1) -> _Seen | None:
        if self.proc is None:
            return _Seen(self.renderer.render(pose_true, rng=self.rng, outputs=outputs,
                                              binning=binning), k, pose_est)  # fmt: skip
        self.proc.submit(pose_true, outputs, binning=binning)
        self.job = (k, pose_est)
        return self.pending

    def finish(self) -> None:
        if self.job is not None:
            k, pose_est = self.job
            self.pending, self.job = _Seen(self.proc.result(), k, pose_est), None

    def close(self) -> None:
        if self.proc is not None:
            self.proc.release(owned=self.own)

    def render_cpu_s(self) -> float:
        """The render process's CPU seconds so far (0 when frames render here)."""
        return self.proc.cpu_seconds() if self.proc is not None else 0.0


def flight_binning(guidance: Guidance, cfg: MappingConfig) -> int:
    """The binning of the frame submitted now (``MappingConfig.flight_binning``): whole (1)
    unless the drone tracks the road at full speed (no bend ahead sharper than
    ``a_lat`` allows at ``speed_max``) with no end in view. Hairpins, where the ground
    between the arms is nearly flush with the road, and the road's end are where the
    segmenters need every pixel."""
    if (cfg.flight_binning == 1 or guidance.state != "track" or guidance.speed < cfg.speed_max
            or guidance.end_distance is not None or guidance.end_watch is not None):  # fmt: skip
        return 1
    return cfg.flight_binning


def render_config(cfg: MappingConfig):
    """The mapping camera's ``RenderConfig`` (summer look)."""
    from uavguide.datasets.noise import NoiseConfig
    from uavguide.datasets.render import RenderConfig

    return RenderConfig(width=cfg.width, height=cfg.height, hfov_deg=cfg.hfov_deg,
                        look="summer", noise=NoiseConfig(model=cfg.noise_model),
                        seed=cfg.seed)  # fmt: skip


def _map_sections(map_model, depth, K, T_est, at: _MapContext, cfg, cpu: list | None = None):
    """The map segmenter's mappable sections of one frame (without images), or None;
    the CPU seconds of its thread are appended to ``cpu``."""
    c0 = time.thread_time()
    try:
        mseg = map_model.segment(depth, K, T_est)
        if not mseg.ok:
            return None
        ridge = _mask_ridge(mseg.mask, mseg.plane[3], K, cfg)[1]
        return _slim(mappable(mseg, ridge, T_est, at, cfg))
    finally:
        if cpu is not None:
            cpu.append(time.thread_time() - c0)


def _act_on(seen, t, xy_est, yaw_est, guidance, models, K, cfg, observations, ious, timer,
            worker_cpu):  # fmt: skip
    """Segment a frame, decide the command from it, keep its mappable part and IoU:
    (command, segmentation, road view). ``seen``: a ``_Seen``; ``xy_est``, ``yaw_est``:
    the pose estimate now."""
    seg_model, end_model, map_model, pool = models
    frame = seen.frame
    T_est = camera.world_from_camera(seen.pose_est)
    # The guidance reads the mask and the plane; cross sections only where they are mapped
    seg = seg_model.segment(frame.depth, K, T_est, sections=map_model is seg_model)
    timer.lap("segment")
    view = road_view(seg, frame.depth, K, T_est, cfg)
    survey = _survey_frame(guidance, end_model, seg_model, seg, view, frame.depth, K, T_est)
    cmd = guidance.step(t, xy_est, yaw_est, view, K, survey)
    timer.lap("control")
    if guidance.on_road and seg.ok and seen.k % cfg.map_every == 0:
        at = _MapContext.of(guidance)
        if map_model is seg_model:
            observations.append((_slim(mappable(seg, view.distance, T_est, at, cfg)), T_est,
                                 seen.k))  # fmt: skip
        elif pool is not None:  # the map's own segmenter on this frame, in the worker
            observations.append((_MapJob(pool, (frame.depth, K, T_est, at)), T_est, seen.k))
        else:
            observations.append((_map_sections(map_model, frame.depth, K, T_est, at, cfg,
                                               worker_cpu), T_est, seen.k))  # fmt: skip
    timer.lap("map")
    if frame.mask is not None:
        from uavguide.rules import SEM_ROAD

        iou = _iou(seg.mask, frame.mask == SEM_ROAD)
        if iou is not None:
            ious.append(iou)
    return cmd, seg, view


_MAP_WORKER: dict = {}  # in the map worker process: its segmenter and config


def _map_worker_start(cfg: MappingConfig) -> None:
    """The map worker process's start (``map_async``): OpenCV on one thread (two
    processes keep both cores busy) and its own map segmenter. Its priority is lowered
    before it starts (``_start_map_worker``): its imports overlap the set-up."""
    import cv2

    cv2.setNumThreads(1)
    _MAP_WORKER["model"] = make_segmenter(cfg, cfg.map_segmenter)
    _MAP_WORKER["cfg"] = cfg


def _map_job(depth, K, T_est, at) -> tuple:
    """In the map worker: ``_map_sections`` of one frame and its CPU seconds."""
    cpu: list[float] = []
    sections = _map_sections(_MAP_WORKER["model"], depth, K, T_est, at, _MAP_WORKER["cfg"], cpu)
    return sections, cpu[0]


def _start_map_worker(cfg: MappingConfig) -> concurrent.futures.ProcessPoolExecutor:
    """The map worker: one process, started now from a thread at niceness
    ``MAP_WORKER_NICE`` (a child inherits its starting thread's niceness, so even its
    imports take only CPU the loop and the render process leave)."""
    import threading

    from uavguide import spawn

    pool = concurrent.futures.ProcessPoolExecutor(
        1, mp_context=spawn.context(), initializer=_map_worker_start, initargs=(cfg,)
    )

    def start():
        lower_thread_priority()
        with spawn.main_hidden():
            pool.submit(int)

    starter = threading.Thread(target=start, name="map-worker-start")
    starter.start()
    starter.join()
    return pool


def _models(cfg: MappingConfig, segmenter=None):
    """(flight segmenter, end segmenter or None, map segmenter, worker pool or None). The
    map segmenter is the flight's when they are the same, else its own instance (in the
    worker process, ``map_async``)."""
    seg_model = segmenter if segmenter is not None else make_segmenter(cfg)
    end_model = None
    if cfg.end_survey:
        end_model = (seg_model if cfg.end_segmenter == cfg.segmenter
                     else make_segmenter(cfg, cfg.end_segmenter))  # fmt: skip
    if cfg.map_segmenter == cfg.segmenter:
        return seg_model, end_model, seg_model, None
    if cfg.map_async:
        return seg_model, end_model, None, _start_map_worker(cfg)
    return seg_model, end_model, make_segmenter(cfg, cfg.map_segmenter), None


class _MapJob:
    """A map frame sent to the worker: its future, and its arguments until it is done
    (``_collect_map_frames`` may segment it here instead)."""

    def __init__(self, pool, args: tuple):
        self.args: tuple | None = args
        self.future = pool.submit(_map_job, *args)
        self.future.add_done_callback(self._done)

    def _done(self, _future) -> None:
        self.args = None  # its depth frame is no longer needed


def _collect_map_frames(observations: list, worker_cpu: list, cfg: MappingConfig) -> None:
    """The map frames still in the worker when the flight ends: this process segments
    the ones not started yet, from the last back, while the worker goes on from the
    first (the worker lags behind the loop at its lower priority; so the backlog takes
    both cores). Their sections replace the jobs in ``observations``, their CPU seconds
    go into ``worker_cpu``."""
    jobs = [i for i, (o, _, _) in enumerate(observations) if isinstance(o, _MapJob)]
    here = None
    for i in reversed(jobs):
        job = observations[i][0]
        args = job.args
        if args is None or not job.future.cancel():
            break  # the worker has it (or had it): this one and all before it are its
        if here is None:
            here = make_segmenter(cfg, cfg.map_segmenter)
        observations[i] = (_map_sections(here, *args, cfg, worker_cpu), *observations[i][1:])
    for i in jobs:
        job = observations[i][0]
        if isinstance(job, _MapJob):
            sections, cpu_s = job.future.result()
            observations[i] = (sections, *observations[i][1:])
            worker_cpu.append(cpu_s)


def fly(world, cfg: MappingConfig, segmenter=None, start_offset=(0.0, 0.0),
        render_process=None) -> dict:  # fmt: skip
    """Fly the mapping loop over ``world``; returns the raw results (mapper, log, timing).

    ``start_offset`` (forward, left) [m] moves the drone off the launch pad (tests of
    the recovery); the guidance still believes the pad's yaw. ``render_process``: a
    fresh ``RenderProcess`` of this world and camera (``render_config``) to render in,
    left open for the caller (a mission hands it on to the following); None: its own.
    """
    with cv2_threads(1):  # the loop's frames are small: OpenCV threads only contend
        return _fly(world, cfg, segmenter, start_offset, render_process)


def _fly(world, cfg: MappingConfig, segmenter, start_offset, render_process) -> dict:
    t_setup = time.perf_counter()
    rc = render_config(cfg)
    cam = _Camera(world, rc, cfg.seed, cfg.latency_ticks, render_process)  # it starts
    try:
        models = _models(cfg, segmenter)  # ... while the models load
        if cam.proc is not None:
            warm_pyplot()  # now: this process would only wait for the child here
            cam.proc.wait_ready()  # setup, not flight
    except BaseException:
        cam.close()
        raise
    K = cam.K
    pose_noise = _PoseNoise(cfg, np.random.default_rng([cfg.seed, 1]))
    x0, y0, z0, yaw0 = (float(v) for v in world.start_pose)  # the launch pad (allowed)
    fwd, left = start_offset
    x0 += fwd * math.cos(yaw0) - left * math.sin(yaw0)
    y0 += fwd * math.sin(yaw0) + left * math.cos(yaw0)
    limits = dataclasses.replace(cfg.drone, max_height_m=MAX_HEIGHT_M)
    drone = DroneModel(limits, x0, y0, z0 + cfg.target_height_m, yaw0)
    guidance = Guidance(cfg, x0, y0, yaw0)
    observations = []  # (segmentation without images, T_world_cam, frame index)
    dt = 1.0 / cfg.camera_hz
    setup_s = time.perf_counter() - t_setup

    bar = None
    if cfg.progress:
        from tqdm import tqdm

        bar = tqdm(total=int(round(world.length)), unit="m", desc=f"map {world.name}",
                   leave=False, file=sys.stderr)  # fmt: skip
    rows, ious = [], []
    timer = _Timer()
    worker_cpu: list[float] = []  # the map worker's CPU seconds per map frame
    render_cpu0 = cam.render_cpu_s()
    t, k, n_binned = 0.0, 0, 0
    final_state = "abort"
    wall0 = time.perf_counter()
    try:
        while t < cfg.max_time_s:
            timer.reset()
            st = drone.state
            score_iou = cfg.iou_every > 0 and k % cfg.iou_every == 0
            pose_est = pose_noise.estimate(st.x, st.y, st.z, st.yaw)  # now
            pose_true = camera.Pose(st.x, st.y, st.z, 0.0, 0.0, st.yaw)
            outputs = ("depth", "mask") if score_iou else ("depth",)
            binning = flight_binning(guidance, cfg)
            n_binned += binning > 1
            seen = cam.capture(pose_true, k, pose_est, outputs, binning)
            timer.lap("render")
            xy_est = np.array([pose_est.x, pose_est.y])
            seg = view = None
            if seen is None:  # the first tick with latency: nothing seen yet, hover
                cmd = Command(0.0, 0.0, 0.0, 0.0, guidance.state, "waiting for a frame")
            else:
                cmd, seg, view = _act_on(seen, t, xy_est, pose_est.yaw, guidance, models, K, cfg,
                                         observations, ious, timer, worker_cpu)  # fmt: skip
            true_h = math.nan  # scoring: filled in after the flight, all rows at once
            height = math.nan if view is None or view.height_m is None else view.height_m
            seg_ok = float(seg is not None and seg.ok)
            rows.append((t, st.x, st.y, st.z, st.yaw, pose_est.x, pose_est.y, STATE_ID[cmd.state],
                         height, true_h, guidance.speed, seg_ok))  # fmt: skip
            timer.lap("score")
            cam.finish()
            timer.lap("render")  # with latency: the wait for the frame rendering beside
            if cmd.state in ("end", "abort"):
                final_state = cmd.state
                break
            drone.step((cmd.vx, cmd.vy, cmd.vz), cmd.yaw_rate, dt)
            timer.lap("control")
            t += dt
            k += 1
            if bar is not None and k % 10 == 0:  # progress: path flown along the road
                bar.n = min(bar.total, int(guidance.path_length))
                bar.refresh()
        else:
            log.warning("flight stopped at max_time_s=%.0f s without reaching the end", t)
            final_state = "timeout"
        _collect_map_frames(observations, worker_cpu, cfg)  # their time belongs to the loop
        render_cpu = cam.render_cpu_s() - render_cpu0
    finally:
        cam.close()
        if models[3] is not None:
            models[3].shutdown(wait=False, cancel_futures=True)  # its results are in
        if bar is not None:
            bar.close()
    observations = [ob for ob in observations if ob[0] is not None]
    loop_wall = time.perf_counter() - wall0
    t_add = time.perf_counter()
    mapper = RoadMapper(cfg.mapper, world=world.name)
    n_clipped = 0
    for seg_m, T, k_obs in observations:
        seg_m, n = _clip_beyond_end(seg_m, T, guidance.end_point, cfg)
        n_clipped += n
        mapper.add(seg_m, T, frame_index=k_obs)
    if guidance.end_point is not None:
        log.info("road end at (%.1f, %.1f): %d sections beyond it left out",
                 *guidance.end_point[0], n_clipped)  # fmt: skip
    return {
        "mapper": mapper,
        "rows": _with_true_heights(np.array(rows, dtype=float).reshape(-1, 12), world),
        "ious": ious,
        "timer": timer,
        "frames": k + 1,
        "frames_binned": n_binned,
        "flight_time_s": t,
        "loop_wall_s": loop_wall,
        "render_cpu_s": render_cpu,
        "worker_cpu_s": float(sum(worker_cpu)),
        "add_s": time.perf_counter() - t_add,
        "setup_s": setup_s,
        "final_state": final_state,
        "lost_events": guidance.lost_events,
        "launch_xy": guidance.launch_from.copy(),
        "end_survey": dict(guidance.survey_result),
        "end_point": None if guidance.end_point is None else guidance.end_point[0].copy(),
        "path_length_m": guidance.path_length,
    }


def _with_true_heights(rows: np.ndarray, world) -> np.ndarray:
    """The flight log with its ``height_true`` column (the drone's true height above the
    ground below it: scoring only, so not computed in the loop)."""
    if len(rows):
        rows[:, 9] = rows[:, 3] - world.ground_height(rows[:, 1], rows[:, 2])
    return rows


FLIGHT_COLUMNS = ("t", "x", "y", "z", "yaw", "x_est", "y_est", "state", "height_meas",
                  "height_true", "speed_cmd", "seg_ok")  # fmt: skip


def _build(mapper: RoadMapper, start_xy, end_xy):
    """``mapper.build`` cut at the launch pad (the drone took off above the road's start:
    its own pose, not truth) and at the road end it recognised, where the mapper can."""
    import inspect

    params = inspect.signature(mapper.build).parameters
    if "start" in params and "end" in params:
        road_map = mapper.build(start=start_xy, end=end_xy)
    else:
        road_map = mapper.build()
    return extend_to_start(road_map, start_xy)


def extend_to_start(road_map, start_xy, max_gap_m: float = 2.0):
    """The map's line continued straight back to level with the launch pad.

    The drone took off above the road's start, but the first metre or so of road has
    ragged cuts (the road's start edge) that the mapper drops, so the line may begin a
    little after it. Only the pad's position ALONG the line's start tangent is used.
    """
    line = np.asarray(road_map.centerline, float)
    if start_xy is None or len(line) < 5:
        return road_map
    tan = line[0, :2] - line[4, :2]
    tan /= max(float(np.linalg.norm(tan)), 1e-9)  # (2,) pointing back, out of the line
    gap = float((np.asarray(start_xy, float) - line[0, :2]) @ tan)
    if not 0.05 < gap <= max_gap_m:
        return road_map
    step = float(np.median(np.diff(road_map.s))) if len(road_map.s) > 1 else 0.5
    k = np.append(np.arange(step, gap, step), gap)[::-1]  # (n,) [m] back from line[0]
    new = np.column_stack([line[0, :2] + k[:, None] * tan, np.full(len(k), line[0, 2])])
    pts = np.vstack([new, line])
    s_new = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts[:, :2], axis=0),
                                                           axis=1))])  # fmt: skip
    widths = np.concatenate([np.full(len(k), road_map.widths[0]), road_map.widths])
    settings = dict(road_map.settings, start_extension_m=round(gap, 3))
    return dataclasses.replace(road_map, centerline=pts, s=s_new, widths=widths,
                               settings=settings)  # fmt: skip


def _write_flight_csv(path: Path, rows: np.ndarray) -> None:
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


def run_mapping(world_name_or_world, out_dir, config: MappingConfig | None = None,
                segmenter=None, start_offset=(0.0, 0.0), render_process=None,
                plotter: Plotter | None = None) -> dict:  # fmt: skip
    """Fly, build and save the map, score it; writes RUN/* and returns the metrics.
    ``plotter`` (``report.Plotter``) draws map.png (a mission's at its end, beside its
    other plots); None: drawn here before returning."""
    cfg = config if config is not None else MappingConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    wall0 = time.perf_counter()
    with _RunLog(out / "log.txt"):
        world = _world(world_name_or_world)
        if isinstance(world_name_or_world, str):
            cfg = dataclasses.replace(cfg, world=world_name_or_world)
        else:
            cfg = dataclasses.replace(cfg, world=world.name)
        save_yaml(out / "config.yaml", cfg)
        log.info("mapping flight over %s (%.0f m), segmenter %s", world.name, world.length,
                 cfg.segmenter)  # fmt: skip
        t_world = time.perf_counter() - wall0
        res = fly(world, cfg, segmenter=segmenter, start_offset=start_offset,
                  render_process=render_process)  # fmt: skip
        t0 = time.perf_counter()
        road_map, build_error = None, ""
        try:
            road_map = _build(res["mapper"], res["launch_xy"], res["end_point"])
            save_map(out / "map.json", road_map)
        except ValueError as e:
            build_error = str(e)
            log.error("no map: %s", e)
        build_s = time.perf_counter() - t0 + res["add_s"]
        metrics = _metrics(world, cfg, res, road_map, build_error, build_s, t_world)
        rows = res["rows"]
        _write_flight_csv(out / "flight.csv", rows)
        if cfg.plot:
            title = (f"{world.name}: map error mean {_fmt(metrics['centerline_error_mean_m'])} m,"
                     f" max {_fmt(metrics['centerline_error_max_m'])} m, coverage "
                     f"{_fmt(metrics['coverage'])}")  # fmt: skip
            args = map_plot_args(world, road_map, rows[:, 1:3] if len(rows) else rows, title)
            (plotter or Plotter()).submit(plot_map, out / "map.png", *args)
        metrics["total_wall_s"] = time.perf_counter() - wall0
        atomic_write_json(out / "metrics.json", metrics)
        log.info("metrics: %s", {k: metrics[k] for k in SUMMARY_KEYS if k in metrics})
    return metrics


def _fmt(v) -> str:
    return "n/a" if v is None else f"{v:.3g}"


def _survey_scores(world, survey: dict) -> dict:
    """The end survey's record, with how far [m] past the true end (along the road's last
    direction) its first estimate, the survey mask's end and the end it settled on lay
    (scoring only)."""
    out = dict(survey)
    x, y, _, yaw = (np.asarray(v).item() for v in world.road_point(np.array([world.length])))
    d = np.array([math.cos(yaw), math.sin(yaw)])
    for key in ("first_estimate", "mask_end", "end"):
        if key in survey:
            out[f"{key}_past_true_end_m"] = float((np.asarray(survey[key]) - (x, y)) @ d)
    return out


def _metrics(world, cfg, res, road_map, build_error, build_s, t_world) -> dict:
    timer, frames = res["timer"], max(1, res["frames"])
    rows = res["rows"]
    err = {"mean": None, "max": None, "rms": None, "coverage": 0.0}
    if road_map is not None:
        err = centerline_errors(road_map.centerline, world.centerline)
    sim, wall = res["flight_time_s"], res["loop_wall_s"]
    cpu = sum(timer.cpu.values())
    heights = rows[:, 9] if len(rows) else np.zeros(0)
    return {
        "world": world.name,
        "segmenter": cfg.segmenter,
        "map_segmenter": cfg.map_segmenter,
        "completed": res["final_state"] == "end",
        "final_state": res["final_state"],
        "road_length_m": float(world.length),
        "map_length_m": float(road_map.length) if road_map is not None else 0.0,
        "centerline_error_mean_m": err["mean"],
        "centerline_error_max_m": err["max"],
        "centerline_error_rms_m": err["rms"],
        "coverage": err["coverage"],
        "road_iou_mean": float(np.mean(res["ious"])) if res["ious"] else None,
        "iou_frames": len(res["ious"]),
        "flight_time_s": sim,
        "realtime_factor": sim / wall if wall > 0 else None,
        "realtime_factor_cpu": sim / cpu if cpu > 0 else None,
        "frames": res["frames"],
        "frames_binned": res["frames_binned"],
        "frames_mapped": res["mapper"].n_frames,
        "lost_events": res["lost_events"],
        "end_error_m": _end_error(world, rows),
        "end_survey": _survey_scores(world, res["end_survey"]),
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
        "pose_noise": {
            "sigma_xy_m": cfg.pose_sigma_xy_m,
            "sigma_yaw_deg": cfg.pose_sigma_yaw_deg,
            "tau_s": cfg.pose_noise_tau_s,
        },  # fmt: skip
    }


# ---------------------------------------------------------------------- command line
SUMMARY_KEYS = ("world", "road_length_m", "completed", "centerline_error_mean_m",
                "centerline_error_max_m", "coverage", "road_iou_mean", "lost_events",
                "flight_time_s", "realtime_factor")  # fmt: skip
_SHORT = {"road_length_m": "length_m", "centerline_error_mean_m": "err_mean_m",
          "centerline_error_max_m": "err_max_m", "road_iou_mean": "iou",
          "flight_time_s": "flight_s", "realtime_factor": "realtime"}  # fmt: skip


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


def _safe_name(world: str) -> str:
    return world.replace(":", "_")


def run_batch(worlds: list[str], out_dir, cfg: MappingConfig) -> dict:
    """One flight per world in RUN/<world>/; RUN/summary.json with a row each + aggregate."""
    from uavguide.pipeline.report import format_table

    out = Path(out_dir)
    rows = []
    for name in worlds:
        print(f"== map {name} -> {out / _safe_name(name)}", flush=True)
        try:
            m = run_mapping(name, out / _safe_name(name), cfg)
            rows.append(summary_row(m))
        except Exception as e:  # one bad world must not lose the batch's other rows
            log.exception("mapping %s failed", name)
            rows.append({"world": name, "completed": False, "error": str(e)})
        print(format_table([rows[-1]]), flush=True)
    agg = aggregate_row(rows)
    summary = {"rows": [*rows, agg], "config": dataclasses.asdict(cfg)}
    atomic_write_json(out / "summary.json", summary)
    print()
    print(format_table([*rows, agg]))
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="uavguide map", description="Summer mapping flight: map a road from depth."
    )
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--world", help="world name (world1..3, seed:N); default from config")
    where.add_argument("--worlds", help="a batch, e.g. world1,world2,world3,seed:1..20")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--segmenter", choices=SEGMENTERS, help="road segmenter")
    parser.add_argument("--config", default=None,
                        help=f"YAML config (default {DEFAULT_CONFIG} if present)")  # fmt: skip
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE", help="config override (repeatable)")  # fmt: skip
    args = parser.parse_args(argv)
    overrides = list(args.overrides)
    if args.world:
        overrides.append(f"world={args.world}")
    if args.segmenter:
        overrides.append(f"segmenter={args.segmenter}")
    path = args.config or (DEFAULT_CONFIG if DEFAULT_CONFIG.is_file() else None)
    try:
        cfg = load_config(MappingConfig, path, overrides)
        worlds = None
        if args.worlds:
            from uavguide.pipeline.mission import expand_worlds

            worlds = expand_worlds(args.worlds)
            cfg = dataclasses.replace(cfg, progress=False)
        make_segmenter(cfg)  # fail now, with a clear message, not inside the loop
    except (ConfigError, ValueError, RuntimeError) as e:
        print(f"uavguide map: {e}", file=sys.stderr)
        return 2
    if not logging.getLogger().handlers:  # the console shows warnings; RUN/log.txt all
        console = logging.StreamHandler()
        console.setLevel(logging.WARNING)
        console.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
        logging.getLogger().addHandler(console)
    if worlds is not None:
        summary = run_batch(worlds, args.out, cfg)
        print(f"wrote {Path(args.out) / 'summary.json'}")
        return 0 if all(r.get("completed") is True for r in summary["rows"][:-1]) else 1
    from uavguide.pipeline.report import format_table

    metrics = run_mapping(cfg.world, args.out, cfg)
    print(format_table([summary_row(metrics)]))
    t = metrics["tick_ms"]
    print("tick ms: " + ", ".join(f"{k} {v:.1f}" for k, v in t.items()))
    print(f"wrote {Path(args.out) / 'metrics.json'}")
    return 0 if metrics["completed"] else 1


if __name__ == "__main__":
    sys.exit(main())
