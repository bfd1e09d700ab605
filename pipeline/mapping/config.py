"""The mapping flight's configuration (saved as RUN/config.yaml) and its segmenters."""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field

from uavguide.control.drone import DroneLimits
from uavguide.control.guidance_config import GuidanceConfig
from uavguide.datasets.noise import NoiseConfig
from uavguide.datasets.sensors import SensorsConfig
from uavguide.perception.flight_smoother import SmootherConfig
from uavguide.perception.road.centreline import RoadViewConfig
from uavguide.perception.road.mapper import MapperConfig
from uavguide.perception.road.plane_segmenter import RoadPlaneConfig, RoadPlaneSegmenter
from uavguide.perception.road.road_end import LipConfig

SEGMENTERS = ("plane", "learned")

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MappingConfig:
    """Everything a mapping flight depends on. Nested: ``view`` (the centre line in a
    frame), ``guidance`` (the state machine's gains and rules), ``lip`` (the end survey's
    lip test), ``road`` (the plane segmenter), ``mapper`` (the map), ``drone`` (limits),
    ``sensors`` (the drone's pose estimate)."""

    world: str = "world1"
    segmenter: str = "learned"  # the flight's: "learned" (perception.road.learned) | "plane"
    # The map's cross sections come from ``map_segmenter`` (the same model and frames when it
    # is ``segmenter``), run on every ``map_every``-th frame while tracking: each frame sees
    # ~25 m of road, so at 10 Hz and <= 6 m/s a third of the frames still sees every 0.5 m
    # of road a dozen times. The plane segmenter's edges follow the road's few-cm step down
    # to the ground beside it, which the depth-only learned mask now and then runs over
    # (1-1.5 m for 10-20 m of world2: maps 0.5 m off there). With a learned model that sees
    # colour (configs/mapping_rgbd.yaml) its own sections are the better ones (docs/ROAD.md
    # "Which segmenter where").
    map_segmenter: str = "plane"
    # A learned colour model whose sections stand in for the plane segmenter's where those
    # are off: too wide, or aside of the colour sections' line (a flush shoulder: depth
    # alone does not see the edge; perception/road/map_fill.py, docs/ROAD.md "Fill"). Run
    # on the same map frames in the map worker (the camera renders colour on those frames);
    # "" = off (--set map_fill_model=). Used with map_segmenter "plane".
    map_fill_model: str = "models/road_segmenter_rgbd.onnx"
    map_every: int = 3  # [frames]
    end_segmenter: str = "learned"  # the end survey's: "plane" | "learned"
    learned_model: str = "models/road_segmenter.onnx"  # the learned segmenter's model file
    # the learned segmenter's model for frames noisier than the camera's spec (trained
    # across noise levels, models/road_segmenter_noisy.md; perception/road/noise_switch.py):
    # frames within the plane segmenter's ``noise_margin`` of the spec go to
    # ``learned_model``, as without it; "" = that alone
    noisy_learned_model: str = "models/road_segmenter_noisy.onnx"
    # camera: 10-20 Hz, rendered small (same 60 deg field of view) for speed
    camera_hz: float = 10.0
    width: int = 320  # [px]
    height: int = 240  # [px]
    hfov_deg: float = 60.0
    noise_model: str = "stereo"  # depth noise: "stereo" | "none"
    # [px] the stereo model's disparity error (datasets.noise.NoiseConfig; the noise sweep)
    noise_subpixel_px: float = NoiseConfig.subpixel_px
    # which cross sections go into the map: those whose midpoint is on the mask's medial
    # axis (within ``section_tol_cells``), not behind the launch pad ...
    section_tol_cells: float = 1.2  # [grid cells]
    start_clip_m: float = 30.0  # [m] flown within which sections behind the launch pad go
    end_margin_m: float = 0.5  # [m] sections farther past the recognised end go; < 0 off
    # the map's segmenters drop cuts whose edge the mask's boundary meets more than this
    # far off square (``RoadPlaneConfig.edge_max_angle_deg``; the flight's own keep
    # ``road``'s); 0 = no test. Near a road's end the traced chain turns into the end edge
    # and its cuts there run across the road's end, their midpoints 1-3 m aside; 30 drops
    # them, but the maps' last metres are then the arc's alone and the dev worlds' ends
    # come out no better on the whole (docs/SENSING.md, "The road's end")
    map_edge_max_angle_deg: float = 0.0
    # the map's end from the colour mask's end edge: the fill model's frames that see it
    # whole near the flight's end estimate give the end point and direction, and the
    # line's last ``mapper.end_join_m`` are joined to them (perception/road/end_edge.py;
    # needs the fill; without a frame that saw it whole the map ends as before). On the
    # dev flights it puts the ends within 0.5 m of the road on 31 of 33, against 25
    # without it (docs/SENSING.md, "The road's end")
    map_end_edge: bool = True
    # the terrain kept beside the map (terrain.npz, perception.terrain): the map frames'
    # depth in a height grid of this cell size, what the winter drone registers to
    terrain_res_m: float = 0.5  # [m]
    # True: after the flight its map frames are registered pairwise and their poses
    # smoothed with the GNSS/INS error's model and dead reckoning
    # (perception.flight_smoother); the map, the terrain and the road's end are laid with
    # the smoothed poses. The flight itself decides on the estimate as it is.
    smoothing: bool = True
    smoother: SmootherConfig = field(default_factory=SmootherConfig)
    # the drone's pose estimate (GNSS/INS; datasets.sensors): profile "ideal" | "sitl" |
    # "gnss" and the seed of its errors (the summer flight draws its own)
    sensors: SensorsConfig = field(default_factory=SensorsConfig)
    # run and scoring
    seed: int = 0  # the depth noise's
    max_time_s: float = 600.0  # [s] simulated
    iou_every: int = 5  # render the truth mask every Nth frame for road_iou_mean; 0 = never
    # While the drone tracks the road with no end in view, frames are read out binned
    # b x b (Renderer.render(binning=b)): 1 / b^2 of the rays and the noise of a b x b
    # mean, the same size and K. Both segmenters' IoU on them equals full frames'
    # (docs/ROAD.md). Near the end, lost or launching: whole frames. 1 = always whole.
    flight_binning: int = 2
    # The command of tick k comes from the frame of tick k - 1, as on a real drone, where a
    # frame is processed while the next is taken. True: the simulator renders frame k in a
    # child process (datasets.render.RenderProcess, one core) while this one segments frame
    # k - 1 (the other core); False: both here, one after the other (the same frames).
    render_async: bool = True
    # The map segmenter's frames (when it is not the flight's segmenter) are segmented in
    # a worker process at lower priority: the map is built after the flight, so nothing
    # waits for them, and the process takes the CPU the loop and the render process
    # leave (a thread would share this process's GIL with the loop). False: here, in
    # the loop (the same map).
    map_async: bool = True
    progress: bool = True  # tqdm bar over the road length
    bag: bool = False  # RUN/bag/: the flight as a ROS 2 bag (rosbag2, MCAP)
    bag_every: int = 5  # every 5th frame (2 Hz) into the bag: whole depth frames, 150 kB each
    plot: bool = True  # RUN/map.png
    view: RoadViewConfig = field(default_factory=RoadViewConfig)
    guidance: GuidanceConfig = field(default_factory=GuidanceConfig)
    lip: LipConfig = field(default_factory=LipConfig)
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
        need(self.bag_every >= 1, "bag_every", "must be >= 1 (every n-th frame into the bag)")
        need(self.map_every >= 1, "map_every", "must be >= 1")
        need(self.terrain_res_m > 0, "terrain_res_m", "must be > 0")
        b = self.flight_binning
        need(
            isinstance(b, int) and b >= 1 and self.width % b == 0 and self.height % b == 0,
            "flight_binning",
            f"must be an integer >= 1 dividing {self.width}x{self.height}",
        )
        need(self.noise_model in ("none", "stereo"), "noise_model", "must be 'none' or 'stereo'")
        need(self.width > 0 and self.height > 0, "width", "camera size must be > 0")
        need(1.0 <= self.camera_hz <= 50.0, "camera_hz", "must be in [1, 50] Hz")
        need(self.max_time_s > 0, "max_time_s", "must be > 0")
        need(0 < self.hfov_deg < 180, "hfov_deg", "must be in (0, 180) deg")
        need(self.seed >= 0, "seed", "must be an integer >= 0")
        need(0.0 <= self.map_edge_max_angle_deg < 90.0, "map_edge_max_angle_deg",
             "must be in [0, 90) deg (0: no test)")  # fmt: skip
        for name in ("iou_every", "section_tol_cells", "start_clip_m"):
            need(getattr(self, name) >= 0, name, "must be >= 0")


def make_segmenter(cfg: MappingConfig, name: str | None = None):
    """The road segmenter named ``name`` (default ``cfg.segmenter``); ``learned`` is
    imported only when asked for (it loads ONNX Runtime)."""
    if (name or cfg.segmenter) == "plane":
        return RoadPlaneSegmenter(cfg.road)
    from uavguide.perception.road.learned import RoadModelSegmenter

    try:  # the model path is resolved (and checked) by the segmenter itself
        quiet = RoadModelSegmenter(cfg.learned_model, plane_config=cfg.road)
    except (OSError, ValueError) as e:
        raise RuntimeError(f"segmenter 'learned': {e} (set learned_model=...)") from e
    if not cfg.noisy_learned_model:
        return quiet
    from uavguide.perception.road.noise_switch import NoiseSwitch

    try:
        noisy = RoadModelSegmenter(cfg.noisy_learned_model, plane_config=cfg.road)
    except (OSError, ValueError) as e:
        raise RuntimeError(f"noisy_learned_model: {e} (set noisy_learned_model=... or '' "
                           "for none)") from e  # fmt: skip
    if noisy.needs_rgb != quiet.needs_rgb:  # a companion of another kind of model
        log.info("noisy_learned_model %s takes other frame planes than learned_model %s: "
                 "not used", noisy.path.name, quiet.path.name)  # fmt: skip
        return quiet
    return NoiseSwitch(quiet, noisy, cfg.road)


def map_road_config(cfg: MappingConfig) -> MappingConfig:
    """``cfg`` whose road config has the map sections' edge test (``map_edge_max_angle_deg``):
    the map's segmenters are made from it, the flight's from ``cfg`` itself."""
    road = dataclasses.replace(cfg.road, edge_max_angle_deg=cfg.map_edge_max_angle_deg)
    return dataclasses.replace(cfg, road=road)


def uses_fill(cfg: MappingConfig) -> bool:
    """Whether the map frames also get the fill model's sections (``map_fill_model``)."""
    return cfg.map_segmenter == "plane" and bool(cfg.map_fill_model)


def make_fill_segmenter(cfg: MappingConfig):
    """The fill model's segmenter (``map_fill_model``), or None when it is off."""
    if not uses_fill(cfg):
        return None
    from uavguide.perception.road.learned import RoadModelSegmenter

    try:
        return RoadModelSegmenter(cfg.map_fill_model, plane_config=cfg.road)
    except (OSError, ValueError) as e:
        raise RuntimeError(f"map_fill_model: {e} (set map_fill_model=... or '' for none)") from e


def check_segmenters(cfg: MappingConfig) -> None:
    """Load the flight's segmenter and the fill model once: a bad model file fails now,
    in one line (RuntimeError), not inside the flight."""
    make_segmenter(cfg)
    make_fill_segmenter(cfg)
