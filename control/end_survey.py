"""The road's end in the mapping flight's guidance: its sights, the watch that confirms
it, and the end survey (what it records while hovering, and its verdict).

Beyond every road end lies a flat cap at road height about the road's half width long,
and depth alone cannot tell it from road. Hovering near the first end estimate, the
guidance records each frame's measurements (``Survey.record``); the verdict
(``survey_verdict``) takes the road's lip (a few cm; none on a flush road) in the height
profile along the road's axis when there is one, else the end segmenter's mask rule, else
the first estimate.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class EndSight:
    """One frame's sight of the road's end."""

    point: np.ndarray  # (2,) world xy [m]
    direction: np.ndarray  # (2,) unit, the direction of travel then
    distance: float  # [m] from the nearest centre point
    t: float  # [s]


@dataclass
class EndWatch:
    """Hovering in TRACK to confirm an end in view."""

    start_t: float  # [s]
    ticks: int = 0
    hits: int = 0  # ticks that saw the end


@dataclass
class WatchEnded:
    """The last unconfirmed watch: an end lost right after it was the end."""

    t: float  # [s] when it ended
    start_t: float  # [s] when it began


def median_sight(sights: list[EndSight]) -> tuple[np.ndarray, np.ndarray]:
    """(median point (2,), mean unit direction (2,)) of end sights."""
    point = np.median(np.array([x.point for x in sights]), axis=0)
    d = np.mean(np.array([x.direction for x in sights]), axis=0)
    return point, d / max(float(np.linalg.norm(d)), 1e-9)


@dataclass
class Survey:
    """The end survey in progress."""

    target: np.ndarray  # (2,) where to hover [m]
    direction: np.ndarray  # (2,) unit, of the end sights
    start: np.ndarray  # (2,) where the mask-end rays start
    origin: np.ndarray  # (2,) the first end estimate (before its bias)
    t0: float  # [s] when it began
    axis: object | None  # the road's axis from the path flown (an ``EndMeter`` axis)
    ticks: int = 0  # hover frames
    goes_on: int = 0  # hover frames whose centre line runs on
    sights: list = field(default_factory=list)  # (2,) where the survey mask ended [m]
    profile: list = field(default_factory=list)  # (along, z) height profiles [m]
    hover: list = field(default_factory=list)  # frames for a profile on the view's axis

    def record(self, frame, offset_m: float) -> None:
        """One hover frame's measurements (a ``perception.road.road_end.SurveyFrame``):
        its height profile, the frame itself while there is no axis, and where its mask
        ends along the survey direction (rays ``offset_m`` apart)."""
        if len(frame.along):
            self.profile.append((frame.along, frame.z))
        if frame.depth is not None:
            self.hover.append(frame)
        sight = frame.mask_end_sight(self.start, self.direction, offset_m)
        if sight is not None:
            self.sights.append(sight)


def _axis_record(result: dict, axis, d: np.ndarray) -> None:
    kind = None if axis is None else "line" if axis.centre is None else "circle"
    result["axis"] = kind
    result["axis_radius_m"] = None if kind != "circle" else axis.radius
    result["direction"] = [float(v) for v in d]  # of the end sights
    if axis is not None:  # the profile's axis at the first estimate's foot
        result["axis_origin"] = [float(v) for v in axis.origin]
        result["axis_direction"] = [float(v) for v in axis.direction]


def survey_verdict(sv: Survey, first_end, result: dict, cfg, meter):
    """(end (point (2,), direction (2,)), note): the survey's verdict on the road's end.

    The road's lip in the height profile if found; else, with enough sights of the end
    segmenter's mask end, the first estimate ``first_end`` when that mask ends
    ``survey_trust_gap_m`` or more past it (the first segmenter stopped at the road's
    end), the mask's end itself when it ends ``survey_stop_gap_m`` or more before it (the
    survey mask stopped at the road's end), else the mask's end less ``end_cap_m``; else
    the first estimate. ``result``
    (the metrics' record) is filled in; ``cfg``: a ``GuidanceConfig``; ``meter``: an
    ``EndMeter``."""
    d = sv.direction
    n = len(sv.sights)
    result["sights"] = n
    axis = sv.axis
    if axis is None and sv.hover:  # the hover's own centre lines give the axis
        ridges = np.concatenate([f.ridge for f in sv.hover])
        result["hover_ridge_points"] = len(ridges)
        axis = meter.axis_from_view(ridges, sv.origin, d)
        if axis is not None:
            result["axis_from"] = "view"
            sv.profile = [meter.profile(f, axis) for f in sv.hover]
    _axis_record(result, axis, d)
    step = None
    if sv.profile and axis is not None:
        step = meter.find_lip(np.concatenate([a for a, _ in sv.profile]),
                              np.concatenate([z for _, z in sv.profile]))  # fmt: skip
    if step is not None:
        x, drop = step
        result.update(used="step", step_at_m=x, step_drop_m=drop)
        note = (
            f"road end measured from above: the road's {100 * drop:.1f} cm lip "
            f"{x:+.1f} m from the first estimate"
        )
        return axis.point(x), note
    if n >= max(3, cfg.survey_ticks // 3):
        mask_end = np.median(np.array(sv.sights), axis=0)
        result["mask_end"] = [float(v) for v in mask_end]
        first = first_end
        if first is None:  # seen only from near: the raw sights, less the far bias
            raw = np.asarray(result["first_estimate"])
            first = (raw - cfg.end_bias_m * d, d)
        gap = float((mask_end - first[0]) @ d)
        if gap >= cfg.survey_trust_gap_m:
            # the first estimate ends a cap's length before the survey mask: that
            # segmenter stopped at the road's end, not at the cap's
            end, used = first, "first"
        elif gap <= -cfg.survey_stop_gap_m:
            # the survey mask ends well before the first estimate: it stopped at the
            # road's end, with no cap in it
            end, used = (mask_end, d), "survey_mask"
        else:
            end, used = (mask_end - cfg.end_cap_m * d, d), "survey"
        result["used"] = used
        note = (
            f"road end measured from above ({n} of {sv.ticks} frames; mask ends "
            f"{gap:.1f} m past the first estimate: {used} estimate used)"
        )
        return end, note
    note = f"end survey saw the end in {n} of {sv.ticks} frames: first estimate kept"
    if first_end is None:  # seen only from near, where the cap joins the mask
        return (sv.target + (cfg.survey_back_m - cfg.end_cap_m) * d, d), note
    return first_end, note
