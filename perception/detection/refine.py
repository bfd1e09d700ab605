"""Refinement from depth: the axis of the car's raised pixels, the direction from the network;
the centre from the blob's extents; for cars cut by the image border, heading and centre
completed from the car's known size and shape.

The detector's heading head regresses (sin, cos) from a 320x240 frame: on whole cars its
error is 2.4 deg median, 3.2 deg mean (test split). The car itself is a raised blob in
the height map (``preprocess.height_above_ground``): the principal axis of its pixels
more than ``min_height_m`` above the ground, inside the detection's box, gives the body
axis to a fraction of a degree (0.3 deg median on the same cars), but only modulo 180 deg.
The network resolves front from back: of the axis' two directions the one nearer its
heading is kept.

The refined heading is used only when the blob is a credible car seen whole: the box
does not touch the image border (a cut car's blob is cut too), the blob has at least
``min_pixels`` pixels and is elongated (major / minor axis >= ``min_elongation``), and the
refined direction lies within ``max_change_deg`` of the network's (a tree or rock in the
box would turn the axis). Otherwise the network's heading stays.

A whole car's centre (``whole_car_centre``): the middle of its blob's extents along and
across the heading, the blob taken above a plane fitted round it (``_local_ground``).
On the test split's whole cars that is 0.033 m mean against the network's 0.063 m. It is
used when the extents are the car's size, so a blob merged with a rock keeps the
network's centre.

A car cut by the image border (its box touches the border) has a cut blob: its
principal axis is the cut's, and the network's heading and centre are guesses from a
part of the car (test split: 16 px mean centre error, 37 deg heading, against 1.3 px and
0.7 deg on whole cars). ``complete_cut_car`` uses what is left that is certain: the
blob's contour away from the border is the car's outline, a rectangle seen from above.
The direction of its edges modulo 90 deg gives the body axis; of the four directions the
one nearest the network's heading is kept, unless the blob is wider across it than the
car can be or an axis it shows whole is not the car's size that way (a strip along the
border as wide as the car is its end, not its side). Along and across that axis, a
blob end whose contour is car edge (not border) is the car's end: the centre lies half
the car's length (width) from it, the size in pixels coming from the depth of the blob
and the focal length. An axis whose two ends are cut keeps the network's centre
coordinate, moved where the car still covers the blob.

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
from dataclasses import dataclass, replace

import cv2
import numpy as np
from scipy.spatial import cKDTree

from uavguide.angles import wrap_angle
from uavguide.car import PRIUS, Car

from ..numeric import median
from .decode import Detections

# The raised blob (pixels more than min_height_m up) against the body's length and width:
# the nose and tail slope below the bonnet line and the pixel grid rounds the outline, so
# the blob is 3 % shorter than the car; across, it is the body (whole cars of the val
# split: median 4.37 m of 4.5 m, 1.81 m of 1.8 m; 5-95 % 4.20-4.53 m and 1.76-1.93 m).
BLOB_LENGTH_SHARE = 0.97
BLOB_WIDTH_SHARE = 1.0


@dataclass(frozen=True)
class RefineConfig:
    """Knobs of the refinement from depth (see the module doc)."""

    min_height_m: float = 0.4  # [m] car pixels: this high above the fitted ground or more
    pad_px: int = 2  # [px] the box is widened by this before taking the pixels
    border_px: float = 1.0  # [px] boxes this near the image border are not refined
    cut_margin_px: float = 6.0  # [px] boxes this near it are completed if their blob reaches it
    min_pixels: int = 30
    min_elongation: float = 1.5  # sqrt(major / minor eigenvalue) of the blob
    max_change_deg: float = 25.0  # [deg] a larger correction is not trusted
    # the car's blob above the local ground (whole and cut cars): its extents, the car's
    # (``uavguide.car.PRIUS``) times BLOB_LENGTH_SHARE and BLOB_WIDTH_SHARE
    blob_length_m: float = PRIUS.length_m * BLOB_LENGTH_SHARE
    blob_width_m: float = PRIUS.width_m * BLOB_WIDTH_SHARE
    center_ahead_m: float = 0.04  # the labelled centre lies this far ahead of the blob's middle
    crop_pad: float = 0.1  # the box is widened by this share of its longer side
    # front from back by the car's side profile (``profile_front``): a car seen over at
    # least ``profile_min_m`` of its length from a visible end, its top heights (the
    # ``profile_top_q`` quantile in ``profile_bin_m`` bins) fitting the profile the other
    # way round better by ``profile_margin_m`` [m mean absolute] or more
    profile_front: bool = True
    profile_bin_m: float = 0.25
    profile_min_m: float = 1.0
    profile_window_m: float = 1.5  # [m] the tops compared lie this near the visible end
    # (the tail rises to the roof within it, the nose stays low; farther on, a car cut at
    # the border shows its roof shorter than it is)
    profile_top_q: float = 90.0
    profile_margin_m: float = 0.15
    profile_min_width: float = 0.6  # share of the car's width the blob must span across
    # (a strip along the car's side shows its flank, not its top)
    # whole cars' centres (``whole_car_centre``)
    whole_centre: bool = True
    size_tol: float = 0.1  # the blob's extents within this share of the sizes above
    # cut cars (``complete_cut_car``)
    complete_cut: bool = True
    edge_step_px: int = 3  # contour points this far apart give an edge direction
    min_end_px: int = 5  # a blob end is a car edge: this many contour points off the border,
    min_end_share: float = 0.6  # and this share of the end's points
    width_slack: float = 1.15  # a blob wider than this x the car's width is not seen across
    seen_tol: float = 0.2  # an axis seen whole is the car's length (width) within this share
    # boxes of cars cut by the border (``cut_car_box``): the extents of their blob taken
    # this low, since at the border the oblique view shows the car's sides down to the
    # ground (val split, AP 0.961 -> 0.982; docs/DETECTOR.md)
    cut_box: bool = True
    box_margin_px: float = 3.0  # [px] boxes this near the image border get their blob's box
    box_min_height_m: float = 0.15  # [m] car pixels for the box: this high above the local ground
    box_min_pixels: int = 5  # a strip of a car at the border may have only a few dozen
    # every other box (whole cars) gets its blob's box as well, taken as above (shipped
    # detector: val AP 0.932 -> 0.977; a detector with tighter boxes lost, 0.982 -> 0.977)
    whole_box: bool = True
    # at the border, depth dropouts (edge pixels without a return) next to the blob link its
    # parts, so a strip a dropout cuts keeps its whole box (val_slivers AP 0.927 -> 0.936,
    # 53 boxes better, 4 worse; val 0.977 -> 0.977). Not for whole cars: there it loses
    # (val 0.977 -> 0.973)
    cut_box_bridge: bool = True
    # at the border, colours unlike the ground's (``ground_contrast``) mark car pixels too,
    # whatever their height: a strip of a car's side there lies partly under
    # box_min_height_m, within the depth noise of the ground (red val_slivers-like set,
    # docs/DETECTOR.md: AP 0.946 without it, 0.976 with it; the red-only rule gave 0.964)
    cut_box_colour: bool = True
    # ``ground_contrast``: a pixel unlike every colour of the ground ring round the crop
    ground_band_m: float = 0.1  # [m] ring pixels this near the local ground are ground
    min_contrast: float = 40.0  # [8-bit] RGB distance to the nearest ring colour, at least
    contrast_spread: float = 3.0  # ... and this many times the ring's own spread
    ring_samples: int = 256  # ring colours compared with (an even subsample)

    def __post_init__(self):
        if self.min_pixels < 5 or self.min_elongation < 1.0 or self.max_change_deg <= 0:
            raise ValueError(
                "RefineConfig: min_pixels must be >= 5, min_elongation >= 1, max_change_deg > 0"
            )
        if min(self.blob_length_m, self.blob_width_m, self.width_slack) <= 0:
            raise ValueError("RefineConfig: blob_length_m, blob_width_m, width_slack must be > 0")
        if self.edge_step_px < 1 or not 0.0 < self.min_end_share <= 1.0:
            raise ValueError("RefineConfig: edge_step_px must be >= 1, min_end_share in (0, 1]")
        if self.box_min_pixels < 1 or self.box_margin_px < 0:
            raise ValueError("RefineConfig: box_min_pixels must be >= 1, box_margin_px >= 0")
        if not 0 <= self.min_contrast < 442 or self.contrast_spread < 0 or self.ring_samples < 12:
            raise ValueError(
                "RefineConfig: min_contrast must be in [0, 442), contrast_spread >= 0, "
                f"ring_samples >= 12, got {self.min_contrast}, {self.contrast_spread}, "
                f"{self.ring_samples}"
            )


DEFAULT_REFINE = RefineConfig()


def _touches_border(box, shape, border_px: float) -> bool:
    h, w = shape
    x0, y0, x1, y1 = (float(b) for b in box)
    return x0 < border_px or y0 < border_px or x1 > w - border_px or y1 > h - border_px


def blob_axis(height: np.ndarray, box, config: RefineConfig = DEFAULT_REFINE) -> float | None:
    """Image angle [rad] (the detector's convention: direction (cos h, -sin h) in (u, v))
    of the major axis of the raised pixels in ``box`` (xyxy [px]), modulo pi; None when
    the blob is too small, too round or the box touches the border."""
    if _touches_border(box, height.shape, config.border_px):
        return None
    h, w = height.shape
    x0, y0, x1, y1 = (float(b) for b in box)
    p = config.pad_px
    c0, r0 = max(0, int(math.floor(x0)) - p), max(0, int(math.floor(y0)) - p)
    c1, r1 = min(w, int(math.ceil(x1)) + p), min(h, int(math.ceil(y1)) + p)
    vv, uu = np.nonzero(height[r0:r1, c0:c1] > config.min_height_m)
    if len(uu) < config.min_pixels:
        return None
    du, dv = uu - uu.mean(), vv - vv.mean()
    m20, m02, m11 = float(du @ du), float(dv @ dv), float(du @ dv)
    spread = math.hypot(m20 - m02, 2.0 * m11)
    lam1, lam2 = 0.5 * (m20 + m02 + spread), 0.5 * (m20 + m02 - spread)
    if lam2 <= 0 or lam1 < config.min_elongation**2 * lam2:
        return None
    phi = 0.5 * math.atan2(2.0 * m11, m20 - m02)  # axis direction (cos phi, sin phi) in (u, v)
    return -phi  # image v points down: heading h has direction (cos h, -sin h)


def _local_ground(crop: np.ndarray, open_sides: tuple[bool, bool, bool, bool], band: int = 3):
    """Height [m] of the ground under a crop of the height map, (H, W): a plane fitted to
    the crop's outer ``band`` pixels on its open sides (left, top, right, bottom; those not
    on the frame border, where a cut car runs through), twice dropping points more than
    0.25 m above it (other raised things). The global ground fit of
    ``height_above_ground`` is off by a metre on steep slopes. None when too little ring
    is left."""
    hh, ww = crop.shape
    u, v = np.arange(ww, dtype=np.float64), np.arange(hh, dtype=np.float64)
    left, top, right, bottom = open_sides
    a, b = (band if left else 0), (ww - band if right else ww)  # top, bottom: corners once
    sides = (
        (left, crop[:, :band], u[:band], v),
        (top, crop[:band, a:b], u[a:b], v[:band]),
        (right, crop[:, ww - band :], u[ww - band :], v),
        (bottom, crop[hh - band :, a:b], u[a:b], v[hh - band :]),
    )
    zs, us, vs = [], [], []
    for is_open, z, su, sv in sides:
        if is_open:
            zs.append(z.ravel())
            us.append(np.broadcast_to(su[None, :], z.shape).ravel())
            vs.append(np.broadcast_to(sv[:, None], z.shape).ravel())
    if not zs:
        return None
    z, A = np.concatenate(zs), np.stack([np.ones(sum(map(len, zs))), np.concatenate(us),
                                         np.concatenate(vs)], 1)  # fmt: skip
    finite = np.isfinite(z)
    z = np.where(finite, z, 0.0)
    keep = finite
    for _ in range(3):
        if keep.sum() < 12:
            return None
        Ak = A[keep]
        coef = np.linalg.solve(Ak.T @ Ak + 1e-9 * np.eye(3), Ak.T @ z[keep])
        keep = finite & (z - A @ coef <= 0.25)
    return coef[0] + coef[1] * u[None, :] + coef[2] * v[:, None]


def _ring(shape: tuple[int, int], open_sides, band: int) -> np.ndarray:
    """(H, W) bool: the outer ``band`` pixels of a crop on its open sides (``_local_ground``)."""
    ring = np.zeros(shape, bool)
    left, top, right, bottom = open_sides
    ring[:, :band] |= left
    ring[:band, :] |= top
    ring[:, shape[1] - band :] |= right
    ring[shape[0] - band :, :] |= bottom
    return ring


def ground_contrast(
    rgb: np.ndarray, local: np.ndarray, open_sides, config: RefineConfig = DEFAULT_REFINE, band=3
) -> np.ndarray:
    """(H, W) bool: the pixels of a crop's RGB ``rgb`` (H, W, 3) uint8 whose colour is
    unlike the local ground's, whatever the car's paint: farther than a threshold from
    every colour of the ground ring (the crop's outer ``band`` pixels on its open sides
    that lie within ``ground_band_m`` of the local ground, ``local`` (H, W) [m] above it).
    The threshold is ``min_contrast`` [8-bit, Euclidean RGB] or ``contrast_spread`` times
    the ring's own spread (the 90th percentile of each ring colour's distance to its
    nearest other ring colour), whichever is larger: a textured summer ring of grass and
    asphalt is its own set of colours, a plain snow ring a tight one. None of the ring:
    nothing."""
    ring = _ring(local.shape, open_sides, band) & (np.abs(local) < config.ground_band_m)
    out = np.zeros(local.shape, bool)
    if ring.sum() < 12:
        return out
    ref = rgb[ring].astype(np.float32)  # (R, 3)
    if len(ref) > config.ring_samples:  # an even subsample keeps the cost bounded
        ref = ref[np.linspace(0, len(ref) - 1, config.ring_samples).astype(int)]
    tree = cKDTree(ref)
    nn_ref = tree.query(ref, k=2)[0][:, 1]  # (R,) [8-bit] to the nearest other ring colour
    thr = max(config.min_contrast, config.contrast_spread * float(np.percentile(nn_ref, 90)))
    pix = rgb.reshape(-1, 3).astype(np.float32)
    # beyond thr the distance is inf: the k-d tree stops looking there
    far = np.isinf(tree.query(pix, k=1, distance_upper_bound=thr)[0])
    return far.reshape(local.shape)


def _car_blob(height: np.ndarray, box, config: RefineConfig, min_height_m: float | None = None,
              min_pixels: int | None = None, bridge: bool = False,
              rgb: np.ndarray | None = None):  # fmt: skip
    """The raised component (above the local ground) with most pixels inside ``box`` in a
    crop round it: (mask, crop origin (c0, r0), crop end (c1, r1), crop heights above the
    local ground), or None. Raised: more than ``min_height_m`` (default
    ``config.min_height_m``) up; at least ``min_pixels`` (``config.min_pixels``) of them.
    ``bridge``: depth dropouts touching raised pixels link components (``cut_box_bridge``).
    ``rgb`` (the frame, (H, W, 3) uint8): colours unlike the ground's (``ground_contrast``)
    count as raised,
    whatever its height (``cut_box_colour``)."""
    min_height_m = config.min_height_m if min_height_m is None else min_height_m
    min_pixels = config.min_pixels if min_pixels is None else min_pixels
    h, w = height.shape
    x0, y0, x1, y1 = (float(b) for b in box)
    p = max(4, int(config.crop_pad * max(x1 - x0, y1 - y0)))
    c0, r0 = max(0, int(math.floor(x0)) - p), max(0, int(math.floor(y0)) - p)
    c1, r1 = min(w, int(math.ceil(x1)) + p), min(h, int(math.ceil(y1)) + p)
    crop = height[r0:r1, c0:c1]
    ground = _local_ground(crop, (c0 > 0, r0 > 0, c1 < w, r1 < h))
    local = crop - ground if ground is not None else crop
    raised = local > min_height_m
    if rgb is not None:
        sides = (c0 > 0, r0 > 0, c1 < w, r1 < h)
        raised |= ground_contrast(rgb[r0:r1, c0:c1], local, sides, config)
    raised = raised.astype(np.uint8)
    if bridge:  # depth dropouts (height exactly 0: ``height_above_ground``) next to raised
        # pixels link them; the blob stays its raised pixels
        near = cv2.dilate(raised, np.ones((3, 3), np.uint8)).astype(bool)
        link = (raised > 0) | (near & (crop == 0.0))
        n, labels = cv2.connectedComponents(link.astype(np.uint8), connectivity=8)
        labels[raised == 0] = 0
    else:
        n, labels = cv2.connectedComponents(raised, connectivity=8)
    if n <= 1:
        return None
    bx0, by0 = max(0, int(math.floor(x0)) - c0), max(0, int(math.floor(y0)) - r0)
    bx1, by1 = int(math.ceil(x1)) - c0, int(math.ceil(y1)) - r0
    counts = np.bincount(labels[by0:by1, bx0:bx1].ravel(), minlength=n)
    counts[0] = 0
    k = int(counts.argmax())
    if counts[k] < min_pixels:
        return None
    return labels == k, (c0, r0), (c1, r1), local


def cut_car_box(height: np.ndarray, box, config: RefineConfig = DEFAULT_REFINE, bridge=False,
                rgb: np.ndarray | None = None):  # fmt: skip
    """Box (xyxy [px], float32) of a car (cut by the image border, or whole: ``whole_box``)
    from its detection ``box``: the extents of its blob above the local ground, taken
    ``box_min_height_m`` up; None without one. The network's box of a strip of a car a
    few pixels thick is about twice as thick and long as the strip (test split: the three
    cars it never found at IoU 0.5 were such strips, found at IoU 0.30-0.34). ``bridge``:
    the blob's parts are linked across depth dropouts; ``rgb``: the car's paint is part of
    the blob (``_car_blob``)."""
    found = _car_blob(height, box, config, config.box_min_height_m, config.box_min_pixels,
                      bridge, rgb)  # fmt: skip
    if found is None:
        return None
    blob, (c0, r0), _, _ = found
    rows, cols = np.nonzero(blob)
    return np.array([c0 + cols.min(), r0 + rows.min(), c0 + cols.max() + 1.0,
                     r0 + rows.max() + 1.0], np.float32)  # fmt: skip


def _blob_points(blob: np.ndarray, origin, depth: np.ndarray, fx: float):
    """A blob's pixels in the frame: (rows, cols) in its crop, pixel centres (N, 2) (u, v),
    and its scale fx / median depth [px per m]; None without valid depth."""
    c0, r0 = origin
    rows, cols = np.nonzero(blob)
    z = depth[rows + r0, cols + c0]
    z = z[np.isfinite(z) & (z > 0)]
    if len(z) == 0:
        return None
    return rows, cols, np.stack([cols + c0 + 0.5, rows + r0 + 0.5], 1), fx / float(median(z))


@dataclass
class _CutBlob:
    """A cut car's raised pixels and outline, in frame pixels (``_outline``)."""

    pts: np.ndarray  # (N, 2) pixel centres (u, v) of the blob
    heights: np.ndarray  # (N,) [m] above the local ground round the blob
    contour: np.ndarray  # (M, 2) outline pixel centres
    cut: np.ndarray  # (M,) bool: outline points on the frame border or the crop's
    at_border: bool  # the blob reaches the frame border
    px_per_m: float  # fx / the blob's median depth


def _outline(height, depth, fx, box, config: RefineConfig) -> _CutBlob | None:
    found = _car_blob(height, box, config)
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
    pixels = _blob_points(blob, (c0, r0), depth, fx)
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


def _unit(a: float) -> np.ndarray:
    return np.array([math.cos(a), math.sin(a)])


def _ends(b: _CutBlob, axis: np.ndarray, config: RefineConfig):
    """The blob's extent along ``axis`` [px] and whether each end is car edge, not cut."""
    p, q = b.pts @ axis, b.contour @ axis

    def is_edge(at_end: np.ndarray) -> bool:
        good = int((~b.cut[at_end]).sum())
        return good >= config.min_end_px and good >= config.min_end_share * at_end.sum()

    return float(p.min()), float(p.max()), is_edge(q <= q.min() + 1.5), is_edge(q >= q.max() - 1.5)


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
    lo, hi, lo_edge, hi_edge = ends
    if not (lo_edge or hi_edge):
        return 0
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
        return 0
    across = pts @ np.array([-along[1], along[0]])
    if np.ptp(across) < config.profile_min_width * config.blob_width_m * px_per_m:
        return 0
    b = config.profile_bin_m
    idx = np.floor(s / b).astype(int)
    keep = (idx >= 0) & (s <= min(config.profile_window_m, config.blob_length_m))
    tops, xs = [], []
    for k in np.unique(idx[keep]):
        sel = keep & (idx == k)
        if sel.sum() >= 5:
            tops.append(float(np.percentile(heights[sel], config.profile_top_q)))
            xs.append(float(np.mean(x_fwd[sel])))
    if len(tops) < config.profile_min_m / b:
        return 0
    tops, xs = np.array(tops), np.array(xs)
    fwd = float(np.mean(np.abs(tops - car.top_height(xs))))
    back = float(np.mean(np.abs(tops - car.top_height(-xs))))
    if back <= fwd - config.profile_margin_m:
        return -1
    if fwd <= back - config.profile_margin_m:
        return 1
    return 0


def complete_cut_car(
    height: np.ndarray,
    depth: np.ndarray,
    fx: float,
    box,
    heading: float,
    center,
    config: RefineConfig = DEFAULT_REFINE,
) -> tuple[float, np.ndarray] | None:
    """(heading [rad], centre (u, v) [px]) of a car whose box (xyxy [px]) touches the border
    of ``height`` (H, W) [m above ground], from its blob's edges and the car's size and
    shape (module doc); ``depth`` (H, W) [m] and ``fx`` [px] give the size in pixels. None
    when the blob does not reach the border, is too small or shows too little edge; then
    the network's values stay. So it does when the blob is larger than the car could be
    (merged with raised ground)."""
    b = _outline(height, depth, fx, box, config)
    theta = None if b is None or not b.at_border else _edge_axis(b, config)
    if theta is None:
        return None
    # the four body directions (angles of (u, v) vectors); the network's is -heading;
    # the nearest one the blob fits (``fits``)
    spans = (np.ptp(b.pts @ _unit(theta)), np.ptp(b.pts @ _unit(theta + math.pi / 2)))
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
            lo, hi, lo_edge, hi_edge = _ends(b, _unit(axis), config)
            if lo_edge and hi_edge and abs((hi - lo) / (size_m * b.px_per_m) - 1) > config.seen_tol:
                return False
        return True

    fitting = [q for q in order if fits(q)]
    if not fitting:  # larger than the car: merged with raised ground or another object
        return None
    alpha = candidates[fitting[0]]
    ends = _ends(b, _unit(alpha), config)
    if config.profile_front and profile_front(b.pts, b.heights, _unit(alpha), ends,
                                              b.px_per_m, config) < 0:  # fmt: skip
        alpha += math.pi  # the network's front is the car's back
        ends = _ends(b, _unit(alpha), config)
    along, across = _unit(alpha), _unit(alpha + math.pi / 2)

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
    found = _car_blob(height, box, config)
    if found is None:
        return None
    blob, origin, _, _ = found
    pixels = _blob_points(blob, origin, depth, fx)
    if pixels is None:
        return None
    _, _, pts, px_per_m = pixels
    along, across = _unit(-heading), _unit(-heading + math.pi / 2)
    pa, pc = pts @ along, pts @ across
    length, width = np.ptp(pa) / px_per_m, np.ptp(pc) / px_per_m
    tol = config.size_tol
    if abs(length / config.blob_length_m - 1) > tol or abs(width / config.blob_width_m - 1) > tol:
        return None
    a = 0.5 * (pa.min() + pa.max()) + config.center_ahead_m * px_per_m
    return a * along + 0.5 * (pc.min() + pc.max()) * across


def _blob_boxes(boxes: np.ndarray, height: np.ndarray, config: RefineConfig,
                rgb: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """``boxes`` (N, 4) with those within ``box_margin_px`` of the border (``cut_box``) and
    the others (``whole_box``) their blob's, ``cut_car_box``; a box without a blob stays.
    ``rgb``: the frame, whose car paint joins the blobs at the border (``cut_box_colour``)."""
    out = boxes.copy()
    for i, box in enumerate(boxes):
        at_border = _touches_border(box, height.shape, config.box_margin_px)
        wanted = config.cut_box if at_border else config.whole_box
        if wanted:
            paint = rgb if at_border and config.cut_box_colour else None
            b = cut_car_box(
                height, box, config, bridge=at_border and config.cut_box_bridge, rgb=paint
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
    boxes = _blob_boxes(dets.boxes, height, config, rgb)
    headings = dets.headings.astype(np.float64).copy()
    centers = dets.centers.copy()
    limit = math.radians(config.max_change_deg)
    complete = config.complete_cut and depth is not None and fx is not None
    centre_whole = config.whole_centre and depth is not None and fx is not None
    for i, box in enumerate(dets.boxes):
        if complete and _touches_border(box, height.shape, config.cut_margin_px):
            done = complete_cut_car(height, depth, fx, box, headings[i], centers[i], config)
            if done is not None:
                headings[i], centers[i] = done[0], done[1]
                continue
        axis = blob_axis(height, box, config)
        if axis is not None:
            net = float(headings[i])
            best = min((axis, axis + math.pi), key=lambda a: abs(float(wrap_angle(a - net))))
            if abs(float(wrap_angle(best - net))) <= limit:
                headings[i] = float(wrap_angle(best))
        if centre_whole and not _touches_border(box, height.shape, config.border_px):
            c = whole_car_centre(height, depth, fx, box, headings[i], config)
            if c is not None:
                centers[i] = c
    return replace(dets, boxes=boxes, headings=headings.astype(np.float32),
                   centers=centers.astype(np.float32))  # fmt: skip
