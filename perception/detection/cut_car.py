"""Heading and centre of a car cut by the image border: its blob's edges, the car's size
and side profile.

A car cut by the image border (its box touches the border) has a cut blob: its
principal axis is the cut's, and the network's heading and centre are guesses from a
part of the car (test split, cut cars: 0.71 m mean centre error, 26 deg heading, against
0.075 m and 2.4 deg on whole cars; docs/DETECTOR.md). ``complete_cut_car`` uses what is
left that is certain: the blob's contour away from the border is the car's outline, a
rectangle seen from above. The direction of its edges modulo 90 deg gives the body axis;
of the four directions the one nearest the network's heading is kept, unless the blob is
wider across it than the car can be or an axis it shows whole is not the car's size that
way (a strip along the border as wide as the car is its end, not its side), or the
shape of the blob's top fits the car's side profile better along the axis across it (a
corner, ``_profile_axis``); then the heights from a visible end say which end it is
(``profile_front``: the car's tail is high, its nose low, as in ``Car.profile``),
whatever the network thought (the blob's heights raised by ``profile_cut_lift_m``: a cut
car's top lies under the profile). Along and across that axis, a blob end whose contour is
car edge (not border) is the car's end: the centre lies half the car's length (width)
from it, the size in pixels coming from the depth of the blob and the focal length. An
axis whose two ends are cut keeps the network's centre coordinate, moved where the car
still covers the blob.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from uavguide.angles import wrap_angle
from uavguide.car import PRIUS, Car

from .car_blob import BoxGround, blob_points, car_blob, unit
from .refine_config import DEFAULT_REFINE, RefineConfig


@dataclass
class _CutBlob:
    """A cut car's raised pixels and outline, in frame pixels (``_outline``)."""

    pts: np.ndarray  # (N, 2) pixel centres (u, v) of the blob
    heights: np.ndarray  # (N,) [m] above the local ground round the blob
    contour: np.ndarray  # (M, 2) outline pixel centres
    cut: np.ndarray  # (M,) bool: outline points on the frame border or the crop's
    at_border: bool  # the blob reaches the frame border
    px_per_m: float  # fx / the blob's median depth


def _outline(height, depth, fx, box, config: RefineConfig, ground=None) -> _CutBlob | None:
    found = car_blob(height, box, config, depth=depth, ground=ground)
    if found is None:
        return None
    blob, (c0, r0), (c1, r1), local = found
    h, w = height.shape
    contours, _ = cv2.findContours(blob.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    c = max(contours, key=len)[:, 0, :].astype(np.float64)
    u, v = c[:, 0] + c0, c[:, 1] + r0  # outline pixels (integer indices) in the frame
    at_border = (u <= 0) | (u >= w - 1) | (v <= 0) | (v >= h - 1)
    cut = at_border.copy()
    cut |= ((c[:, 0] <= 0) & (c0 > 0)) | ((c[:, 0] >= c1 - c0 - 1) & (c1 < w))
    cut |= ((c[:, 1] <= 0) & (r0 > 0)) | ((c[:, 1] >= r1 - r0 - 1) & (r1 < h))
    pixels = blob_points(blob, (c0, r0), depth, fx)
    if pixels is None or len(c) < 2 * config.edge_step_px + 2:
        return None
    rows, cols, pts, px_per_m = pixels
    return _CutBlob(
        pts=pts,
        heights=local[rows, cols],
        contour=np.stack([u + 0.5, v + 0.5], 1),
        cut=cut,
        at_border=bool(at_border.any()),
        px_per_m=px_per_m,
    )


def _edge_axis(b: _CutBlob, config: RefineConfig) -> float | None:
    """Direction [rad, (u, v) angle] of the outline's edges away from the cut, modulo 90 deg."""
    n, k = len(b.contour), config.edge_step_px
    i = np.arange(n)
    prev, nxt = (i - k) % n, (i + k) % n
    edge = ~(b.cut[prev] | b.cut[nxt] | b.cut)
    if edge.sum() < config.min_end_px:
        return None
    d = b.contour[nxt] - b.contour[prev]
    quad = np.sum(
        np.hypot(d[:, 0], d[:, 1])[edge] * np.exp(4j * np.arctan2(d[edge, 1], d[edge, 0]))
    )
    return float(np.angle(quad)) / 4.0


def _ends(b: _CutBlob, axis: np.ndarray, config: RefineConfig):
    """The blob's extent along ``axis`` [px] and whether each end is car edge, not cut."""
    p, q = b.pts @ axis, b.contour @ axis

    def is_edge(at_end: np.ndarray) -> bool:
        good = int((~b.cut[at_end]).sum())
        return good >= config.min_end_px and good >= config.min_end_share * at_end.sum()

    return float(p.min()), float(p.max()), is_edge(q <= q.min() + 1.5), is_edge(q >= q.max() - 1.5)


def _mirrored(ends):
    """``_ends`` along an axis -> the same extent seen along the opposite direction."""
    lo, hi, lo_edge, hi_edge = ends
    return -hi, -lo, hi_edge, lo_edge


def _bin_tops(idx: np.ndarray, heights: np.ndarray, x: np.ndarray, q: float, min_count=5):
    """Per bin ``idx`` (N,) int with ``min_count`` or more points: the ``q`` percentile of
    its ``heights`` (N,) (linear, as ``np.percentile``) and the mean of its ``x`` (N,); two
    (K,) arrays in bin order."""
    if len(idx) == 0:
        return np.zeros(0), np.zeros(0)
    order = np.lexsort((heights, idx))  # by bin, then height
    idx, h = idx[order], heights[order]
    _, start, count = np.unique(idx, return_index=True, return_counts=True)
    sums = np.add.reduceat(x[order], start)
    ok = count >= min_count
    start, count, sums = start[ok], count[ok], sums[ok]
    pos = (count - 1) * (q / 100.0)
    lo = np.floor(pos).astype(int)
    frac = pos - lo
    hi = np.minimum(lo + 1, count - 1)
    tops = h[start + lo] + frac * (h[start + hi] - h[start + lo])
    return tops, sums / count


def end_tops(pts, heights, along, ends, px_per_m: float, config: RefineConfig):
    """(tops, xs): the blob's top heights from a visible end, the ``profile_top_q``
    quantile a ``profile_bin_m`` bin (the whole length when both ends are car outline,
    else ``profile_window_m`` of it), and each bin's body x [m] if the front lies along
    ``along`` (``profile_front`` has the arguments); None when no end is car outline or
    the blob shows under ``profile_min_m`` from it."""
    lo, hi, lo_edge, hi_edge = ends
    if not (lo_edge or hi_edge):
        return None
    a = pts @ along
    # s: [m] from the visible end; x_fwd: body x if the front lies along ``along``
    half = 0.5 * config.blob_length_m
    if lo_edge:
        s = (a - lo) / px_per_m
        x_fwd = s - half
    else:
        s = (hi - a) / px_per_m
        x_fwd = half - s
    if (float(s.max()) if len(s) else 0.0) < config.profile_min_m:
        return None
    b = config.profile_bin_m
    idx = np.floor(s / b).astype(int)
    # both ends seen (a whole car): its whole length; else the window near the visible end
    window = config.blob_length_m if (lo_edge and hi_edge) else config.profile_window_m
    keep = (idx >= 0) & (s <= min(window, config.blob_length_m))
    tops, xs = _bin_tops(idx[keep], heights[keep], x_fwd[keep], config.profile_top_q)
    if len(tops) < config.profile_min_m / b:
        return None
    return tops, xs


def _profile_misfits(pts, heights, along, ends, px_per_m: float, config: RefineConfig,
                     car: Car, shape: bool = False) -> tuple[float, float] | None:  # fmt: skip
    """(front along ``along``, front against it): the mean absolute difference [m] between
    the blob's top heights from a visible end (``end_tops``) and the car's side profile
    lying each way; with ``shape``, of the heights less their median difference from the
    profile (its shape, whatever its level); None without such heights."""
    seen = end_tops(pts, heights, along, ends, px_per_m, config)
    if seen is None:
        return None
    tops, xs = seen
    misfits = []
    for x in (xs, -xs):
        d = tops - car.top_height(x)
        misfits.append(float(np.mean(np.abs(d - np.median(d) if shape else d))))
    return misfits[0], misfits[1]


def profile_front(pts, heights, along, ends, px_per_m: float, config: RefineConfig = DEFAULT_REFINE,
                  car: Car = PRIUS) -> int:  # fmt: skip
    """Whether the car's front lies along ``along`` (+1), against it (-1) or cannot be told
    (0), from its blob's pixel centres ``pts`` (N, 2) [px] and their ``heights`` (N,) [m
    above the local ground], its ``ends`` along ``along`` (``_ends``: lo, hi [px], whether
    each is car outline) and scale ``px_per_m``. From a visible end, the blob's top heights
    (``profile_top_q`` quantile a ``profile_bin_m`` bin, up to ``profile_window_m`` from
    it) are compared with the car's side
    profile (``car.top_height``) both ways round: the tail is high (the roof peak set
    back, 0.9-1.5 m), the nose low (0.66-1.0 m), whatever the paint. Decided when the
    blob shows ``profile_min_m`` or more from that end and ``profile_min_width`` of the
    car's width across (its top, not a strip of its flank), and one way fits better by
    ``profile_margin_m`` [m, mean absolute difference]."""
    across = pts @ np.array([-along[1], along[0]])
    if len(pts) == 0 or np.ptp(across) < config.profile_min_width * config.blob_width_m * px_per_m:
        return 0
    fits = _profile_misfits(pts, heights, along, ends, px_per_m, config, car)
    if fits is None:
        return 0
    fwd, back = fits
    if back <= fwd - config.profile_margin_m:
        return -1
    if fwd <= back - config.profile_margin_m:
        return 1
    return 0


def _profile_axis(b: _CutBlob, candidates: list[float], fitting: list[int],
                  config: RefineConfig, car: Car = PRIUS) -> float:  # fmt: skip
    """The body direction [rad] of a cut car: the first ``fitting`` one of the four
    ``candidates`` (the nearest the network's), unless the first fitting one across it
    is where the blob's top fits the car's side profile along that axis better, by
    ``profile_axis_margin_m`` or more (``profile_axis``): a corner of a car shows two edges
    at right angles, and from its visible end the top rises as the car's tail or nose
    does only along the car. With ``profile_axis_shape`` the top's shape is compared (its
    heights less their median difference from the profile), not its level."""
    alpha = candidates[fitting[0]]
    if not config.profile_axis:
        return alpha
    others = [candidates[q] for q in fitting if (q - fitting[0]) % 2]
    if not others:
        return alpha

    def misfit(a: float) -> float | None:
        """The best fit along axis ``a``, from either visible end, either way round (from
        the far end too only when both ends are car outline: with one, both views read
        the same end)."""
        ends = _ends(b, unit(a), config)
        seen = [(a, ends)] + ([(a + math.pi, _mirrored(ends))] if ends[2] and ends[3] else [])
        fits = [_profile_misfits(b.pts, b.heights, unit(d), e, b.px_per_m, config, car,
                                 config.profile_axis_shape)
                for d, e in seen]  # fmt: skip
        fits = [min(f) for f in fits if f is not None]
        return min(fits) if fits else None

    cur, alt = misfit(alpha), misfit(others[0])
    if cur is not None and alt is not None and alt < cur - config.profile_axis_margin_m:
        return others[0]
    return alpha


def complete_cut_car(
    height: np.ndarray,
    depth: np.ndarray,
    fx: float,
    box,
    heading: float,
    center,
    config: RefineConfig = DEFAULT_REFINE,
    ground: BoxGround | None = None,
) -> tuple[float, np.ndarray] | None:
    """(heading [rad], centre (u, v) [px]) of a car whose box (xyxy [px]) touches the border
    of ``height`` (H, W) [m above ground], from its blob's edges and the car's size and
    shape (module doc); ``depth`` (H, W) [m] and ``fx`` [px] give the size in pixels. None
    when the blob does not reach the border, is too small or shows too little edge; then
    the network's values stay. So it does when the blob is larger than the car could be
    (merged with raised ground). ``ground``: ``car_blob.box_ground`` of ``box``, when
    already made."""
    b = _outline(height, depth, fx, box, config, ground)
    theta = None if b is None or not b.at_border else _edge_axis(b, config)
    if theta is None:
        return None
    # the four body directions (angles of (u, v) vectors); the network's is -heading;
    # the nearest one the blob fits (``fits``)
    spans = (np.ptp(b.pts @ unit(theta)), np.ptp(b.pts @ unit(theta + math.pi / 2)))
    max_width = config.blob_width_m * config.width_slack * b.px_per_m + 2.0
    candidates = [theta + q * math.pi / 2 for q in range(4)]
    order = sorted(range(4), key=lambda q: abs(float(wrap_angle(candidates[q] + heading))))
    max_length = config.blob_length_m * config.width_slack * b.px_per_m + 2.0

    def fits(q: int) -> bool:
        """The blob fits the car lying along candidate q: no wider or longer than it, and
        an axis seen whole (both ends car outline) as long as the car is that way."""
        if spans[(q + 1) % 2] > max_width or spans[q % 2] > max_length:
            return False
        for axis, size_m in ((candidates[q], config.blob_length_m),
                             (candidates[q] + math.pi / 2, config.blob_width_m)):  # fmt: skip
            lo, hi, lo_edge, hi_edge = _ends(b, unit(axis), config)
            if lo_edge and hi_edge and abs((hi - lo) / (size_m * b.px_per_m) - 1) > config.seen_tol:
                return False
        return True

    fitting = [q for q in order if fits(q)]
    if not fitting:  # larger than the car: merged with raised ground or another object
        return None
    alpha = _profile_axis(b, candidates, fitting, config)
    ends = _ends(b, unit(alpha), config)
    lifted = b.heights + np.float32(config.profile_cut_lift_m)  # its top lies low
    if config.profile_front and profile_front(b.pts, lifted, unit(alpha), ends,
                                              b.px_per_m, config) < 0:  # fmt: skip
        alpha += math.pi  # the network's front is the car's back
        ends = _mirrored(ends)
    along, across = unit(alpha), unit(alpha + math.pi / 2)

    def centre_on(e, size_px: float, current: float) -> float:
        lo, hi, lo_edge, hi_edge = e
        if lo_edge and hi_edge:
            return 0.5 * (lo + hi)
        if lo_edge:
            return lo + 0.5 * size_px
        if hi_edge:
            return hi - 0.5 * size_px
        # both ends cut: the network's, moved where the car still covers the blob
        return float(
            np.clip(current, hi - 0.5 * size_px, max(lo + 0.5 * size_px, hi - 0.5 * size_px))
        )

    c_net = np.asarray(center, np.float64)
    a = centre_on(ends, config.blob_length_m * b.px_per_m, float(c_net @ along))
    c = centre_on(_ends(b, across, config), config.blob_width_m * b.px_per_m, float(c_net @ across))
    a += config.center_ahead_m * b.px_per_m
    return float(wrap_angle(-alpha)), a * along + c * across
