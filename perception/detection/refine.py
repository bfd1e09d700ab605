"""Refinement from depth: the axis of the car's raised pixels, the direction from the network;
the centre from the blob's extents; for cars cut by the image border, heading and centre
completed from the car's known size and shape.

The detector's heading head regresses (sin, cos) from a 320x240 frame: on the test
split's whole cars its error is 2.4 deg mean (docs/DETECTOR.md). The car itself is a
raised blob in the height map (``preprocess.height_above_ground``): the principal axis of
its blob, the pixels more than ``min_height_m`` above the local ground round the
detection's box (``car_blob.box_ground``; ``axis_from_ground``), gives the body axis to a
fraction of a degree (0.3 deg median, 0.5 mean on the same cars, refined), but only
modulo 180 deg.
The network resolves front from back: of the axis' two directions the one nearer its
heading is kept, unless the blob's top along its whole length fits the car's side profile
(high tail, low nose) the other way round (``whole_car_front``, ``whole_front``).

The refined heading is used only when the blob is a credible car seen whole: the box
does not touch the image border (a cut car's blob is cut too), the blob has at least
``min_pixels`` pixels and is elongated (major / minor axis >= ``min_elongation``), and the
refined direction lies within ``max_change_deg`` of the network's (a tree or rock in the
box would turn the axis). Otherwise the network's heading stays.

A whole car's centre (``whole_car_centre``): the middle of its blob's extents along and
across the heading, the blob taken above the ring's plane of most support round it, in
inverse depth (``car_blob.box_ground``, made once a box and shared by all its blobs).
On the test split's whole cars that is 0.033 m mean against the network's 0.075 m. It is
used when the extents are the car's size, so a blob merged with a rock keeps the
network's centre.

A car cut by the image border gets its heading and centre from ``cut_car.complete_cut_car``
(from the blob's edges, the car's size and side profile).

The box of a car at the border (``cut_car_box``, ``cut_box``): the extents of its blob
taken ``box_min_height_m`` (0.15 m) above the local ground, lower than the 0.4 m above,
since the oblique view near the border shows the car's sides down to the ground and the
label's box holds every car pixel. The network's boxes of cut cars are loose (val split:
AP50:95 0.875 on cut cars against 0.985 on whole ones; 0.966 with these boxes), and of a
strip a few pixels thick about twice as thick as the strip. Whole cars get their blob's
box too (``whole_box``): the shipped network boxes them looser than their blob (val
split, whole cars AP50:95 0.933 against 0.980); for a model whose boxes are tighter than
the blob's (0.986 against 0.980 measured on one), set it off. At the border, depth
dropouts next to the blob link its parts (``cut_box_bridge``): a strip a few pixels thick is
all edge, and an edge dropout across it would leave the box only its larger part. Given
the frame's RGB, pixels whose colour is unlike the local ground's (``ground_contrast``:
far from every colour of the ground ring round the crop, whatever the car's paint) join
the border blob whatever their height (``cut_box_colour``): the strip of a car's side at
the border runs down to the ground, into the depth noise, where only colour tells it.

    from uavguide.perception.detection.refine import refine_detections
    dets = refine_detections(dets, height, depth, fx, rgb=rgb)   # in the height map's pixels
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import NamedTuple

import numpy as np

from uavguide.angles import wrap_angle

from .car_blob import (
    BoxGround,
    blob_axis,
    blob_points,
    box_ground,
    car_blob,
    ground_contrast,
    touches_border,
    unit,
)
from .cut_car import complete_cut_car, profile_front
from .decode import Detections
from .refine_config import BLOB_LENGTH_SHARE, BLOB_WIDTH_SHARE, DEFAULT_REFINE, RefineConfig

__all__ = [
    "BLOB_LENGTH_SHARE",
    "BLOB_WIDTH_SHARE",
    "DEFAULT_REFINE",
    "RefineConfig",
    "blob_axis",
    "complete_cut_car",
    "cut_car_box",
    "ground_contrast",
    "profile_front",
    "refine_detections",
    "whole_car_centre",
]


def cut_car_box(height: np.ndarray, box, config: RefineConfig = DEFAULT_REFINE, bridge=False,
                rgb: np.ndarray | None = None, depth: np.ndarray | None = None,
                ground: BoxGround | None = None):  # fmt: skip
    """Box (xyxy [px], float32) of a car (cut by the image border, or whole: ``whole_box``)
    from its detection ``box``: the extents of its blob above the local ground, taken
    ``box_min_height_m`` up; None without one. The network's box of a strip of a car a
    few pixels thick is about twice as thick and long as the strip (test split: the three
    cars it never found at IoU 0.5 were such strips, found at IoU 0.30-0.34). ``bridge``:
    the blob's parts are linked across depth dropouts; ``rgb``: the car's paint is part of
    the blob; ``depth``: the frame's z-depth [m], in which the local ground is fitted
    (``car_blob``); ``ground``: ``box_ground`` of ``box``, when already made."""
    found = car_blob(height, box, config, config.box_min_height_m, config.box_min_pixels,
                      bridge, rgb, depth, ground)  # fmt: skip
    if found is None:
        return None
    blob, (c0, r0), _, _ = found
    rows, cols = np.nonzero(blob)
    return np.array([c0 + cols.min(), r0 + rows.min(), c0 + cols.max() + 1.0,
                     r0 + rows.max() + 1.0], np.float32)  # fmt: skip


class _WholeBlob(NamedTuple):
    """A whole car's blob (``_whole_blob``)."""

    pts: np.ndarray  # (N, 2) pixel centres (u, v)
    heights: np.ndarray  # (N,) [m] above the local ground
    px_per_m: float
    length: float  # [m] along the heading
    width: float  # [m] across it


def _whole_blob(height, depth, fx, box, heading: float, config: RefineConfig,
                ground=None) -> _WholeBlob | None:  # fmt: skip
    """A whole car's blob in ``box``, its extents along and across ``heading`` [rad]; None
    without one."""
    found = car_blob(height, box, config, depth=depth, ground=ground)
    if found is None:
        return None
    blob, origin, _, local = found
    pixels = blob_points(blob, origin, depth, fx)
    if pixels is None:
        return None
    rows, cols, pts, px_per_m = pixels
    along, across = unit(-heading), unit(-heading + math.pi / 2)
    length, width = np.ptp(pts @ along) / px_per_m, np.ptp(pts @ across) / px_per_m
    return _WholeBlob(pts, local[rows, cols], px_per_m, length, width)


def _car_sized(length: float, width: float, config: RefineConfig) -> bool:
    """A blob's extents are the car's, within ``size_tol`` of ``blob_length_m`` x
    ``blob_width_m``: not merged with something else."""
    tol = config.size_tol
    return (abs(length / config.blob_length_m - 1) <= tol
            and abs(width / config.blob_width_m - 1) <= tol)  # fmt: skip


def _car_long(length: float, width: float, config: RefineConfig) -> bool:
    """A blob as long as the car (within ``size_tol``) and no wider than ``width_slack`` x
    its width: its top along its length is the car's side profile."""
    return (abs(length / config.blob_length_m - 1) <= config.size_tol
            and width <= config.width_slack * config.blob_width_m)  # fmt: skip


def _blob_centre(pts: np.ndarray, px_per_m: float, heading: float, config: RefineConfig):
    """The middle of a blob's extents along and across ``heading``, ``center_ahead_m``
    forward: (u, v) [px]."""
    along, across = unit(-heading), unit(-heading + math.pi / 2)
    pa, pc = pts @ along, pts @ across
    a = 0.5 * (pa.min() + pa.max()) + config.center_ahead_m * px_per_m
    return a * along + 0.5 * (pc.min() + pc.max()) * across


def whole_car_centre(
    height: np.ndarray,
    depth: np.ndarray,
    fx: float,
    box,
    heading: float,
    config: RefineConfig = DEFAULT_REFINE,
) -> np.ndarray | None:
    """Centre (u, v) [px] of a whole car in ``box`` (xyxy [px]) of ``height`` (H, W) [m above
    ground]: the middle of its blob's extents along and across ``heading`` [rad] (the
    blob above the local ground, as for cut cars), ``center_ahead_m`` forward. None unless
    the extents are the car's (within ``size_tol`` of ``blob_length_m`` x
    ``blob_width_m``, the scale from ``depth`` and ``fx``): a blob merged with something
    else keeps the network's centre."""
    b = _whole_blob(height, depth, fx, box, heading, config)
    if b is None or not _car_sized(b.length, b.width, config):
        return None
    return _blob_centre(b.pts, b.px_per_m, heading, config)


def whole_car_front(pts: np.ndarray, heights: np.ndarray, px_per_m: float, heading: float,
                    config: RefineConfig = DEFAULT_REFINE) -> int:  # fmt: skip
    """``profile_front`` of a whole car's blob (``_whole_blob``) along ``heading`` [rad]:
    both ends are car outline, so its top heights over the whole length are compared with
    the car's side profile both ways round (+1: the front lies along ``heading``, -1:
    against it, 0: cannot be told)."""
    along = unit(-heading)
    a = pts @ along
    return profile_front(pts, heights, along, (float(a.min()), float(a.max()), True, True),
                         px_per_m, config)  # fmt: skip


def _refine_whole(height, depth, fx, box, heading: float, centre, config: RefineConfig,
                  ground: BoxGround):  # fmt: skip
    """(heading [rad], centre (u, v) [px]) of a whole car: turned round where its side
    profile over its whole length says the front is its back (``whole_car_front``, the
    blob as long as the car), its centre from its blob (``whole_car_centre``, the blob the
    car's size); as given where the blob says nothing."""
    b = _whole_blob(height, depth, fx, box, heading, config, ground)
    if b is None:
        return heading, centre
    profile = config.whole_front and _car_long(b.length, b.width, config)
    if profile and whole_car_front(b.pts, b.heights, b.px_per_m, heading, config) < 0:
        heading = float(wrap_angle(heading + math.pi))
    if config.whole_centre and _car_sized(b.length, b.width, config):
        centre = _blob_centre(b.pts, b.px_per_m, heading, config)
    return heading, centre


def _blob_boxes(boxes: np.ndarray, height: np.ndarray, config: RefineConfig,
                rgb: np.ndarray | None, grounds):  # fmt: skip
    """``boxes`` (N, 4) with those within ``box_margin_px`` of the border (``cut_box``) and
    the others (``whole_box``) their blob's, ``cut_car_box``; a box without a blob stays.
    ``rgb``: the frame, whose car paint joins the blobs at the border (``cut_box_colour``);
    ``grounds``: ``box_ground`` per box (its crop and local ground)."""
    out = boxes.copy()
    for i, box in enumerate(boxes):
        at_border = touches_border(box, height.shape, config.box_margin_px)
        wanted = config.cut_box if at_border else config.whole_box
        if wanted:
            paint = rgb if at_border and config.cut_box_colour else None
            b = cut_car_box(
                height,
                box,
                config,
                bridge=at_border and config.cut_box_bridge,
                rgb=paint,
                ground=grounds[i],
            )
            if b is not None:
                out[i] = b
    return out


def refine_detections(
    dets: Detections,
    height: np.ndarray,
    depth: np.ndarray | None = None,
    fx: float | None = None,
    config: RefineConfig = DEFAULT_REFINE,
    rgb: np.ndarray | None = None,
) -> Detections:
    """``dets`` (in the pixels of ``height``, (H, W) [m] above the ground) with each
    heading replaced by its blob's axis, pointed as the network's, where that is trusted;
    with ``depth`` (H, W) [m] and the focal length ``fx`` [px] also each whole car's centre
    from ``whole_car_centre``, and cars cut by the border get heading and centre from
    ``complete_cut_car``. Boxes become their blob's, ``cut_car_box`` (at the border:
    ``cut_box``, the others: ``whole_box``); every step reads the network's box. ``rgb``
    (H, W, 3) uint8, the same frame: at the border the car's paint is part of its box's
    blob (``cut_box_colour``)."""
    if rgb is not None:
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[:2] != height.shape or rgb.shape[2] != 3:
            raise ValueError(
                f"refine_detections: rgb must be (H, W, 3) with the height map's (H, W) "
                f"{height.shape}, got {rgb.shape}"
            )
        if rgb.dtype != np.uint8:
            raise ValueError(f"refine_detections: rgb must be uint8, got {rgb.dtype}")
    if len(dets) == 0:
        return dets
    # the crop round each network box and its local ground: every blob below reads it
    grounds = [box_ground(height, box, config, depth) for box in dets.boxes]
    boxes = _blob_boxes(dets.boxes, height, config, rgb, grounds)
    headings = dets.headings.astype(np.float64).copy()
    centers = dets.centers.copy()
    limit = math.radians(config.max_change_deg)
    complete = config.complete_cut and depth is not None and fx is not None
    whole = (config.whole_centre or config.whole_front) and depth is not None and fx is not None
    for i, box in enumerate(dets.boxes):
        if complete and touches_border(box, height.shape, config.cut_margin_px):
            done = complete_cut_car(height, depth, fx, box, headings[i], centers[i], config,
                                    grounds[i])  # fmt: skip
            if done is not None:
                headings[i], centers[i] = done[0], done[1]
                continue
        axis = blob_axis(height, box, config, grounds[i] if config.axis_from_ground else None)
        if axis is not None:
            net = float(headings[i])
            best = min((axis, axis + math.pi), key=lambda a: abs(float(wrap_angle(a - net))))
            if abs(float(wrap_angle(best - net))) <= limit:
                headings[i] = float(wrap_angle(best))
        if whole and not touches_border(box, height.shape, config.border_px):
            headings[i], centers[i] = _refine_whole(height, depth, fx, box, float(headings[i]),
                                                    centers[i], config, grounds[i])  # fmt: skip
    return replace(dets, boxes=boxes, headings=headings.astype(np.float32),
                   centers=centers.astype(np.float32))  # fmt: skip
