"""What of the flight's frames goes into the map, and the map built from them.

Every ``map_every``-th frame taken while tracking the road is segmented by
``map_segmenter`` (in a low-priority worker process when it is not the flight's own) and
goes to ``perception.road.mapper.RoadMapper`` after the flight, with only the cross
sections worth keeping: the midpoint on the mask's medial axis along the section
(``section_on_axis``: drops cuts across a hairpin or cut short by a hole), not behind the
launch pad over the first ``start_clip_m``, not more than ``end_margin_m`` past the
recognised end. With ``map_fill_model`` the worker segments each map frame with that
colour model too: a frame's ``MapSections`` hold both, and the mapper takes the colour
model's sections where the plane sections are off (``RoadMapper.add(fill=...)``).
``build_map`` cuts the map at the launch pad and that end (the drone's own estimates, not
truth). With the summer smoother the worker also registers each map frame to the ones
before it while the drone flies on (``submit_registrations``).
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import NamedTuple

import numpy as np

from uavguide.perception import camera
from uavguide.perception.flight_smoother import FlightSmoother, frame_registrations
from uavguide.perception.road.centreline import mask_ridge, section_on_axis
from uavguide.perception.road.end_edge import end_edge, road_end
from uavguide.pipeline.mapping.config import (
    MappingConfig,
    make_fill_segmenter,
    make_segmenter,
    map_road_config,
)
from uavguide.pipeline.runtime import Job, Worker, drain


class MapSections(NamedTuple):
    """One map frame's mappable sections (segmentations without images, or None): the
    map segmenter's and the fill model's (None without one); with ``map_end_edge`` the
    fill mask's end edge (``perception.road.end_edge.EndEdge``, camera frame) or None."""

    road: object
    fill: object = None
    end_edge: object = None


@dataclasses.dataclass(frozen=True)
class MapContext:
    """What ``mappable`` needs of the guidance, as it was when the frame was taken."""

    path_length: float  # [m] flown
    launch_from: np.ndarray  # (2,) [m]
    launch_yaw: float  # [rad]

    @staticmethod
    def of(guidance) -> MapContext:
        return MapContext(guidance.path_length, np.array(guidance.launch_from, float),
                          guidance.launch_yaw)  # fmt: skip


def mappable(seg, distance, T_world_cam: np.ndarray, at: MapContext, cfg: MappingConfig):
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
    if distance is not None:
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


def slim(seg):
    """The segmentation without its images (kept for the map until the flight ends)."""
    return dataclasses.replace(seg, mask=np.zeros((1, 1), bool), surface=None,
                               height_above_plane=np.zeros((1, 1), np.float32))  # fmt: skip


def clip_beyond_end(seg, T_world_cam, end, cfg: MappingConfig):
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


def map_sections(map_model, depth, K, T_est, at: MapContext, cfg: MappingConfig,
                 cpu: list | None = None, rgb=None, fill_model=None):  # fmt: skip
    """One frame's ``MapSections`` (the map segmenter's mappable sections without images,
    and the ``fill_model``'s where given), or None when neither sees the road; the CPU
    seconds of its thread are appended to ``cpu``. ``rgb``: the colour frame, for a
    segmenter that takes it."""
    c0 = time.thread_time()
    try:
        road, _ = _sections(map_model, depth, K, T_est, at, cfg, rgb)
        fill, edge = (
            (None, None)
            if fill_model is None
            else _sections(fill_model, depth, K, T_est, at, cfg, rgb, edge=cfg.map_end_edge)
        )
        return None if road is None and fill is None else MapSections(road, fill, edge)
    finally:
        if cpu is not None:
            cpu.append(time.thread_time() - c0)


def _sections(model, depth, K, T_est, at: MapContext, cfg: MappingConfig, rgb,
              edge: bool = False):  # fmt: skip
    """(mappable sections without images or None, the mask's end edge or None)."""
    mseg = model.segment(depth, K, T_est, rgb=rgb)
    if not mseg.ok:
        return None, None
    ridge = mask_ridge(mseg.mask, mseg.plane[3], K, cfg.view)[1]
    found = end_edge(mseg, K) if edge else None
    return slim(mappable(mseg, ridge, T_est, at, cfg)), found


# ---------------------------------------------------------------------- the map worker
_WORKER: dict = {}  # in the map worker: its segmenter and config


def _worker_start(cfg: MappingConfig) -> None:
    """The map worker's start: OpenCV on one thread (two processes keep both cores busy)
    and its own map segmenters (``map_road_config``)."""
    import cv2

    cv2.setNumThreads(1)
    mcfg = map_road_config(cfg)
    _WORKER["model"] = make_segmenter(mcfg, cfg.map_segmenter)
    _WORKER["fill"] = make_fill_segmenter(mcfg)
    _WORKER["cfg"] = cfg


def _worker_job(depth, K, T_est, at, rgb=None) -> tuple:
    """In the map worker: ``map_sections`` of one frame and its CPU seconds."""
    cpu: list[float] = []
    sections = map_sections(_WORKER["model"], depth, K, T_est, at, _WORKER["cfg"], cpu, rgb,
                            _WORKER["fill"])  # fmt: skip
    return sections, cpu[0]


def start_map_worker(cfg: MappingConfig) -> Worker:
    """The map segmenter's worker (``map_async``: a process at lower priority; else here)."""
    return Worker(_worker_start, (cfg,), in_process=not cfg.map_async)


def submit_map_frame(worker: Worker, depth, K, T_est, at: MapContext, rgb=None) -> Job:
    return worker.submit(_worker_job, depth, K, T_est, at, rgb)


def collect_map_frames(observations: list, worker_cpu: list, cfg: MappingConfig) -> None:
    """The map frames still in the worker when the flight ends (``runtime.drain``: this
    process segments those not started yet). Their sections replace the jobs in
    ``observations``, their CPU seconds go into ``worker_cpu``."""
    jobs = [i for i, (o, _, _) in enumerate(observations) if isinstance(o, Job)]
    models = []

    def here(depth, K, T_est, at, rgb):
        if not models:
            mcfg = map_road_config(cfg)
            models.extend((make_segmenter(mcfg, cfg.map_segmenter), make_fill_segmenter(mcfg)))
        cpu: list[float] = []
        return map_sections(models[0], depth, K, T_est, at, cfg, cpu, rgb, models[1]), cpu[0]

    done = drain([observations[i][0] for i in jobs], here)
    for i, (sections, cpu_s) in zip(jobs, done, strict=True):
        observations[i] = (sections, *observations[i][1:])
        worker_cpu.append(cpu_s)


# ------------------------------------------------------- the summer smoother's registrations
def _registration_job(args: tuple, res_m: float) -> tuple:
    """In the map worker: ``frame_registrations`` of one map frame."""
    return frame_registrations(*args, res_m)


def submit_registrations(worker: Worker, smoother: FlightSmoother, k: int, res_m: float) -> Job:
    """Map frame ``k``'s registrations for the summer smoother, to the map worker."""
    return worker.submit(_registration_job, smoother.registration_job(k), res_m)


def collect_registrations(jobs: dict[int, Job]) -> dict[int, tuple]:
    """Frame -> ``frame_registrations``' result of the registration jobs (``drain``)."""
    frames = list(jobs)
    return dict(zip(frames, drain([jobs[k] for k in frames], _registration_job), strict=True))


# ---------------------------------------------------------------------- the map
def build_map(mapper, start_xy, end_xy, measured=None):
    """``mapper.build`` cut at the launch pad (the drone took off above the road's start:
    its own pose, not truth) and at the road end it recognised; with ``measured``
    (``measured_end``) its last metres joined to that end."""
    return extend_to_start(mapper.build(start=start_xy, end=end_xy, end_edge=measured),
                           start_xy)  # fmt: skip


def measured_end(end_edges, end_xy):
    """The road's end that the map frames' end edges (``world_end_edges``) measure near the
    flight's end estimate ``end_xy`` (``end_edge.road_end``: point, direction, the whole
    edges it took), or None: no edges, no estimate, or too few seen whole."""
    if not end_edges or end_xy is None:
        return None
    return road_end(end_edges, end_xy)


def world_end_edges(observations) -> list:
    """The map frames' end edges (``MapSections.end_edge``) in the world of each frame's
    pose: [(point xy, unit direction xy, length [m], width [m]), ...]."""
    out = []
    for sections, T, _ in observations:
        edge = None if sections is None else sections.end_edge
        if edge is None:
            continue
        p = camera.transform_points(T, edge.point[None])[0, :2]
        d = (np.asarray(T)[:3, :3] @ edge.direction)[:2]
        out.append((p, d / max(float(np.linalg.norm(d)), 1e-9), edge.length_m, edge.width_m))
    return out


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
