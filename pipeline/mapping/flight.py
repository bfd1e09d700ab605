"""The summer mapping flight: the drone follows the road from depth alone and maps it.

The closed loop, each camera tick (``camera_hz``, 10 Hz by default):

1. **Sense.** Render depth at the drone's TRUE pose (320x240, the challenge camera's
   60 deg field of view; ``runtime.LatentCamera``: the command of tick k comes from the
   frame of tick k - 1). The drone knows its own pose only from its GNSS/INS estimate
   (``datasets.sensors.PoseEstimator``, profile ``sensors.profile``: the summer flight's
   own errors); everything below uses that ESTIMATED pose, and its autopilot flies the
   velocity command on its velocity estimate.
2. **Segment** the road with ``segmenter``: the learned one (``perception.road.learned``)
   by default, or ``perception.road.plane``'s plane fit (``--segmenter plane``).
3. **Road geometry.** The centre line in view (``perception.road.centreline.road_view``:
   the ridge of the mask's distance transform, on the fitted road plane) and the height
   above the ground below (the median depth of the image centre).
4. **Guidance** (``control.guidance.Guidance``, a state machine: launch, track, acquire,
   lost, survey, end, abort) turns them into a velocity and yaw rate command;
   ``control.drone.DroneModel`` flies it. While it surveys the road's end, this loop
   measures the frame for it (``perception.road.road_end.SurveyFrame``).
5. **Map.** Every ``map_every``-th frame taken while tracking goes to the map
   (``pipeline.mapping.map_frames``), built after the flight, and to the terrain kept
   beside it (``perception.terrain.TerrainBuilder``: the depth at the estimated pose, what
   the winter drone registers its frames to). Map and terrain are in the summer
   estimate's frame.

Ground truth renders the frames and scores the flight (``pipeline.mapping.metrics``);
the one other use is the launch: the drone starts on the pad above the road's start
(``PoseEstimator.launch_pose``: up to 1 m and 5 deg off it with ``gnss``), and believes
its estimate of that pose.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import sys
import time
from dataclasses import dataclass

import numpy as np

from uavguide.control.drone import DroneModel
from uavguide.control.guidance import CameraView, Command, Guidance, State
from uavguide.datasets.sensors import PoseEstimator
from uavguide.perception import camera
from uavguide.perception.flight_smoother import FlightSmoother
from uavguide.perception.road.centreline import road_view
from uavguide.perception.road.mapper import RoadMapper
from uavguide.perception.road.plane_segmenter import RoadPlaneSegmenter
from uavguide.perception.road.road_end import RoadEndMeter, SurveyFrame, end_profile
from uavguide.perception.terrain import TerrainBuilder
from uavguide.pipeline.bag_export import CameraRecorder
from uavguide.pipeline.mapping.config import (
    MappingConfig,
    make_fill_segmenter,
    make_segmenter,
    uses_fill,
)
from uavguide.pipeline.mapping.map_frames import (
    MapContext,
    MapSections,
    clip_beyond_end,
    collect_map_frames,
    collect_registrations,
    mappable,
    measured_end,
    slim,
    start_map_worker,
    submit_map_frame,
    submit_registrations,
    world_end_edges,
)
from uavguide.pipeline.mapping.metrics import FLIGHT_COLUMNS, iou
from uavguide.pipeline.report import warm_pyplot
from uavguide.pipeline.runtime import LatentCamera, cv2_threads
from uavguide.rules import MAX_HEIGHT_M, SEM_ROAD

log = logging.getLogger(__name__)

TICK_PARTS = ("render", "segment", "map", "control", "score")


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


def render_config(cfg: MappingConfig):
    """The mapping camera's ``RenderConfig`` (summer look)."""
    from uavguide.datasets.noise import NoiseConfig
    from uavguide.datasets.render import RenderConfig

    return RenderConfig(width=cfg.width, height=cfg.height, hfov_deg=cfg.hfov_deg,
                        look="summer", seed=cfg.seed,
                        noise=NoiseConfig(model=cfg.noise_model,
                                          subpixel_px=cfg.noise_subpixel_px))  # fmt: skip


def flight_binning(guidance: Guidance, cfg: MappingConfig) -> int:
    """The binning of the frame submitted now (``MappingConfig.flight_binning``): whole (1)
    unless the drone tracks the road at full speed (no bend ahead sharper than
    ``a_lat`` allows at ``speed_max``) with no end in view. Hairpins, where the ground
    between the arms is nearly flush with the road, and the road's end are where the
    segmenters need every pixel."""
    if (cfg.flight_binning == 1 or guidance.state is not State.TRACK
            or guidance.speed < cfg.guidance.speed_max or guidance.end_distance is not None
            or guidance.watch is not None):  # fmt: skip
        return 1
    return cfg.flight_binning


def _survey_frame(guidance: Guidance, models, seg, view, depth, K, T_est, lip,
                  rgb=None) -> SurveyFrame | None:  # fmt: skip
    """While the end survey hovers: the end segmenter's road mask of this frame (the
    flight's own when the two are the same) and the profile along the road. Without an
    axis from the path flown, the frame itself, for the centre lines in view to give one
    (``road_end.axis_from_view``)."""
    if guidance.state is not State.SURVEY or guidance.survey is None:
        return None
    seg_model, end_model = models[0], models[1]
    end_seg = (seg if end_model is seg_model
               else end_model.segment(depth, K, T_est, sections=False, rgb=rgb))  # fmt: skip
    mask = end_seg.mask if end_seg.ok else None
    on_ground = {"K": K, "T_cam_world": view.T_cam_world, "ground_z": view.ground_z}
    axis = guidance.survey.axis
    if axis is None:  # the axis from the hover's centre lines
        return SurveyFrame(mask, np.zeros(0), np.zeros(0), view.ridge, depth, T_est, **on_ground)
    along, z = end_profile(depth, K, T_est, axis, lip)
    return SurveyFrame(mask, along, z, **on_ground)


@dataclass
class MapInputs:
    """What the flight keeps for the map: per map frame (its segmentation without images,
    or the map worker's job; T_world_cam; frame index), the terrain its depth saw, and the
    smoother that keeps the frames until it lays both at their smoothed poses (None: the
    estimate as it is), with the map worker's jobs registering its frames (smoother frame
    -> job)."""

    observations: list
    terrain: TerrainBuilder
    smoother: FlightSmoother | None = None
    registrations: dict = dataclasses.field(default_factory=dict)


def _act_on(seen, t, xy_est, yaw_est, guidance, models, K, cfg, kept: MapInputs, ious, timer):
    """Segment a frame, decide the command from it, keep its mappable part, its terrain
    and IoU: (command, segmentation, road view). ``seen``: a ``runtime.Seen``; ``xy_est``,
    ``yaw_est``: the pose estimate now."""
    seg_model, _, map_model, worker = models
    frame = seen.frame
    map_frame = guidance.on_road and seen.k % cfg.map_every == 0
    T_est = camera.world_from_camera(seen.pose_est)
    # The guidance reads the mask and the plane; cross sections only where they are mapped
    seg = seg_model.segment(frame.depth, K, T_est, sections=map_frame and map_model is seg_model,
                            rgb=frame.rgb)  # fmt: skip
    timer.lap("segment")
    view = road_view(seg, frame.depth, K, T_est, cfg.view, cfg.guidance.target_height_m)
    survey = _survey_frame(guidance, models, seg, view, frame.depth, K, T_est, cfg.lip,
                           frame.rgb)  # fmt: skip
    cmd = guidance.step(t, xy_est, yaw_est, view, survey)
    timer.lap("control")
    if map_frame and seg.ok:
        at = MapContext.of(guidance)
        observations = kept.observations
        if kept.smoother is not None:  # the terrain is laid after the flight
            i = kept.smoother.add(seen.k / cfg.camera_hz, frame.depth, K, T_est)
            if worker is not None:  # registered to the frames before it, in the worker
                kept.registrations[i] = submit_registrations(worker, kept.smoother, i,
                                                             cfg.terrain_res_m)  # fmt: skip
        else:
            kept.terrain.add(frame.depth, K, T_est, seen.k / cfg.camera_hz)
        if map_model is seg_model:
            sections = MapSections(slim(mappable(seg, view.distance, T_est, at, cfg)))
            observations.append((sections, T_est, seen.k))
        else:  # the map's own segmenter on this frame, in the worker
            observations.append((submit_map_frame(worker, frame.depth, K, T_est, at, frame.rgb),
                                 T_est, seen.k))  # fmt: skip
    timer.lap("map")
    if frame.mask is not None:
        v = iou(seg.mask, frame.mask == SEM_ROAD)
        if v is not None:
            ious.append(v)
    return cmd, seg, view


def _models(cfg: MappingConfig, segmenter=None):
    """(flight segmenter, end segmenter, map segmenter or None, map worker or None). The
    map segmenter is the flight's when they are the same (and cut the same,
    ``map_road_config``), else the worker's."""
    seg_model = segmenter if segmenter is not None else make_segmenter(cfg)
    end_model = (seg_model if cfg.end_segmenter == cfg.segmenter
                 else make_segmenter(cfg, cfg.end_segmenter))  # fmt: skip
    same_sections = cfg.map_edge_max_angle_deg == cfg.road.edge_max_angle_deg
    if cfg.map_segmenter == cfg.segmenter and not uses_fill(cfg) and same_sections:
        return seg_model, end_model, seg_model, None
    return seg_model, end_model, None, start_map_worker(cfg)


def guidance_config(cfg: MappingConfig, models):
    """The guidance's config for the flight's end segmenter: a mask from colour ends at the
    road's end, not a cap's length past it (``end_cap_colour_m`` for ``end_cap_m``)."""
    g = cfg.guidance
    if getattr(models[1], "needs_rgb", False):
        return dataclasses.replace(g, end_cap_m=g.end_cap_colour_m)
    return g


def colour_every(cfg: MappingConfig, models) -> int:
    """Every how many frames the camera renders colour: 1 when a segmenter of the flight
    takes the colour frame (a learned model trained with it), ``map_every`` when only the
    map's segmenters do (the fill model; a learned map segmenter): the map frames; 0 when
    none does."""
    if any(getattr(m, "needs_rgb", False) for m in models[:3] if m is not None):
        return 1
    if uses_fill(cfg) and make_fill_segmenter(cfg).needs_rgb:
        return cfg.map_every
    learned = [m for m in models[:2] if m is not None and not isinstance(m, RoadPlaneSegmenter)]
    if models[3] is None or cfg.map_segmenter != "learned":
        return 0
    needs = learned[0].needs_rgb if learned else make_segmenter(cfg, "learned").needs_rgb
    return cfg.map_every if needs else 0


def frame_outputs(k: int, every: int, cfg: MappingConfig, score_iou: bool) -> tuple:
    """The outputs frame ``k`` renders (``datasets.render_config.OUTPUTS``): colour on every
    ``every``-th frame (``colour_every``) and on the bag's frames, the colour's noise
    drawn on the others (the depth noise stays that of a flight with colour on every
    frame); the mask where the IoU is scored."""
    if every == 0:
        colour = ()
    elif k % every == 0 or (cfg.bag and k % cfg.bag_every == 0):
        colour = ("rgb",)
    else:
        colour = ("rgb_noise",)
    return ("depth", *colour) + (("mask",) if score_iou else ())


def fly(world, cfg: MappingConfig, segmenter=None, start_offset=(0.0, 0.0),
        render_process=None) -> dict:  # fmt: skip
    """Fly the mapping loop over ``world``; returns the raw results (mapper, terrain
    builder, log, timing). The log's ``height_true`` is NaN: scoring fills it in
    (``metrics.with_true_heights``). Of ``world`` the flight reads its name, its length
    (the progress bar) and the launch pad (``start_pose``); the frames render from it.

    ``start_offset`` (forward, left) [m] moves the drone off the launch pad (tests of
    the recovery); the guidance still believes the pad's yaw. ``render_process``: a
    fresh ``RenderProcess`` of this world and camera (``render_config``) to render in,
    left open for the caller (a mission hands it on to the following); None: its own
    (``render_async``) or here.
    """
    with cv2_threads(1):  # the loop's frames are small: OpenCV threads only contend
        return _fly(world, cfg, segmenter, start_offset, render_process)


def _start(world, cfg: MappingConfig, segmenter, start_offset, render_process, estimator):
    """(camera, models, drone, guidance, setup seconds): the camera and the render
    process start first, the models load meanwhile. The drone starts where the
    ``estimator`` puts the launch pad (plus ``start_offset``); the guidance starts from
    the drone's estimate of that pose."""
    t_setup = time.perf_counter()
    cam = LatentCamera(world, render_config(cfg), render_process,
                       in_process=not cfg.render_async)  # fmt: skip
    try:
        models = _models(cfg, segmenter)  # ... while the render process starts
        if cam.proc is not None:
            warm_pyplot()  # now: this process would only wait for the child here
            cam.wait_ready()  # setup, not flight
    except BaseException:
        cam.close()
        raise
    # the launch pad (the simulator's truth: where the drone is put down)
    x0, y0, z0, yaw0 = estimator.launch_pose(*(float(v) for v in world.start_pose))
    fwd, left = start_offset
    x0 += fwd * math.cos(yaw0) - left * math.sin(yaw0)
    y0 += fwd * math.sin(yaw0) + left * math.cos(yaw0)
    limits = dataclasses.replace(cfg.drone, max_height_m=MAX_HEIGHT_M)
    drone = DroneModel(limits, x0, y0, z0 + cfg.guidance.target_height_m, yaw0)
    view = CameraView(cfg.camera_hz, cfg.hfov_deg, cfg.width, cfg.height)
    meter = RoadEndMeter(cam.K, cfg.lip)
    est = estimator.estimate(camera.Pose(x0, y0, drone.state.z, 0.0, 0.0, yaw0), 0.0)  # at t=0
    guidance = Guidance(guidance_config(cfg, models), view, meter, est.x, est.y, est.yaw)
    return cam, models, drone, guidance, time.perf_counter() - t_setup


def _fly(world, cfg: MappingConfig, segmenter, start_offset, render_process) -> dict:
    estimator = PoseEstimator(cfg.sensors.sensor_profile(), cfg.sensors.seed, "summer")
    recorder = CameraRecorder() if cfg.bag else None  # the frames for RUN/bag/
    cam, models, drone, guidance, setup_s = _start(world, cfg, segmenter, start_offset,
                                                   render_process, estimator)  # fmt: skip
    K = cam.K
    colour = colour_every(cfg, models)
    kept = MapInputs([], TerrainBuilder(res_m=cfg.terrain_res_m, world=world.name),
                     _smoother(cfg, estimator))  # fmt: skip
    dt = 1.0 / cfg.camera_hz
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
            pose_true = camera.Pose(st.x, st.y, st.z, 0.0, 0.0, st.yaw)
            pose_est = estimator.estimate(pose_true, t)  # now
            if kept.smoother is not None:  # the velocity estimate and the gyro's rate now
                kept.smoother.tick(t, pose_est, estimator.velocity((st.vx, st.vy, st.vz)),
                                   st.yaw_rate)  # fmt: skip
            outputs = frame_outputs(k, colour, cfg, score_iou)
            binning = flight_binning(guidance, cfg)
            n_binned += binning > 1
            seen = cam.capture(pose_true, k, pose_est, outputs, binning)
            timer.lap("render")
            xy_est = np.array([pose_est.x, pose_est.y])
            seg = view = None
            if seen is None:  # the first tick: nothing seen yet, hover
                cmd = Command(0.0, 0.0, 0.0, 0.0, guidance.state, "waiting for a frame")
            else:
                cmd, seg, view = _act_on(seen, t, xy_est, pose_est.yaw, guidance, models, K, cfg,
                                         kept, ious, timer)  # fmt: skip
                if recorder is not None and seen.k % cfg.bag_every == 0:
                    recorder.frame(seen.k * dt, seen.frame)
            true_h = math.nan  # scoring: filled in after the flight, all rows at once
            height = math.nan if view is None or view.height_m is None else view.height_m
            seg_ok = float(seg is not None and seg.ok)
            rows.append((t, st.x, st.y, st.z, st.yaw, pose_est.x, pose_est.y, cmd.state.value,
                         height, true_h, guidance.speed, seg_ok, pose_est.z,
                         pose_est.yaw, pose_est.x, pose_est.y))  # fmt: skip
            timer.lap("score")
            cam.finish()
            timer.lap("render")  # the wait for the frame rendering beside
            if cmd.state in (State.END, State.ABORT):
                final_state = cmd.state.label
                break
            drone.step(estimator.flown((cmd.vx, cmd.vy, cmd.vz)), cmd.yaw_rate, dt)
            timer.lap("control")
            t += dt
            k += 1
            if bar is not None and k % 10 == 0:  # progress: path flown along the road
                bar.n = min(bar.total, int(guidance.path_length))
                bar.refresh()
        else:
            log.warning("flight stopped at max_time_s=%.0f s without reaching the end", t)
            final_state = "timeout"
        collect_map_frames(kept.observations, worker_cpu, cfg)  # their time belongs to the loop
        render_cpu = cam.render_cpu_s() - render_cpu0
        t_reg = time.perf_counter()  # the smoother's registrations: map building's time
        registered = collect_registrations(kept.registrations)
        reg_s = time.perf_counter() - t_reg
    finally:
        cam.close()
        if models[3] is not None:
            models[3].shutdown(wait=False)  # its results are in
        if bar is not None:
            bar.close()
    loop_wall = time.perf_counter() - wall0 - reg_s
    t_add = time.perf_counter() - reg_s
    launch_xy, end_point = guidance.launch_from.copy(), guidance.end_point
    smoothed = None
    if kept.smoother is not None and kept.smoother.frames:
        smoothed = kept.smoother.solve(cfg.terrain_res_m, registered=registered)
        kept = _smoothed_inputs(kept, smoothed, cfg, world.name)
        launch_xy = smoothed.point(launch_xy, 0.0)
        if end_point is not None:
            end_point = (smoothed.point(end_point[0], t), smoothed.direction(end_point[1], t))
    mapper = _mapper(world, cfg, kept.observations, end_point)
    end_edges = world_end_edges(kept.observations) if cfg.map_end_edge else None
    end_xy = None if end_point is None else np.array(end_point[0], float)
    return {
        "mapper": mapper,
        "terrain": kept.terrain,
        "smoothed": smoothed,
        "recorder": recorder,
        "rows": _map_frame_rows(rows, smoothed),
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
        "launch_xy": launch_xy,
        "end_survey": dict(guidance.survey_result),
        "end_point": end_xy,
        "end_edges": end_edges,
        "measured_end": measured_end(end_edges, end_xy),
        "path_length_m": guidance.path_length,
        # frames the flight's segmenter sent to the noisy model (noise_switch), of all
        "noisy_model_frames": _noisy_frames(models[0]),
    }


def _noisy_frames(model) -> list[int] | None:
    """[noisy, all] frames of a ``NoiseSwitch`` segmenter; None for any other."""
    n = getattr(model, "noisy_frames", None)
    return None if n is None else [int(n), int(model.frames)]


def _smoother(cfg: MappingConfig, estimator: PoseEstimator) -> FlightSmoother | None:
    """The summer smoother (``cfg.smoothing``) of the profile's error; None with an exact
    pose (nothing to smooth) or when switched off."""
    p = estimator.profile
    if p.exact or not cfg.smoothing:
        return None
    return FlightSmoother.for_profile(p, cfg.smoother)


def _map_frame_rows(rows: list, smoothed) -> np.ndarray:
    """The flight's rows (FLIGHT_COLUMNS; no truth in them yet) with x_map, y_map: the
    estimate moved by the smoother's correction nearest in time."""
    out = np.array(rows, dtype=float).reshape(-1, len(FLIGHT_COLUMNS))
    if smoothed is not None:
        i, j = FLIGHT_COLUMNS.index("x_est"), FLIGHT_COLUMNS.index("x_map")
        for r in out:
            r[[j, j + 1]] = smoothed.point(r[[i, i + 1]], r[0])
    return out


def _smoothed_inputs(kept: MapInputs, smoothed, cfg: MappingConfig, world: str) -> MapInputs:
    """The map frames at their smoothed poses and the terrain laid with them."""
    obs = [(seg, smoothed.transform(i, T), k) for i, (seg, T, k) in enumerate(kept.observations)]
    terrain = kept.smoother.terrain(smoothed, cfg.terrain_res_m, world=world)
    return dataclasses.replace(kept, observations=obs, terrain=terrain)


def _mapper(world, cfg: MappingConfig, observations: list, end) -> RoadMapper:
    """The mapper with the flight's map frames, less the sections past the road's end."""
    mapper = RoadMapper(cfg.mapper, world=world.name)
    n_clipped = 0
    for sections, T, k_obs in observations:
        if sections is None:
            continue
        road, fill = sections.road, sections.fill
        if road is not None:
            road, n = clip_beyond_end(road, T, end, cfg)
            n_clipped += n
        if fill is not None:
            fill = clip_beyond_end(fill, T, end, cfg)[0]
        mapper.add(road, T, frame_index=k_obs, fill=fill)
    if end is not None:
        log.info("road end at (%.1f, %.1f): %d sections beyond it left out", *end[0], n_clipped)
    return mapper
