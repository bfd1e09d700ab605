"""The car as a raised blob in the height map (``preprocess.height_above_ground``).

``car_blob``: the raised component with most pixels in a detection's box, taken above a
plane fitted to the crop's open sides (``local_heights``, the ring's plane of most
support: the global ground fit is off by metres across a valley or ridge, and a
least-squares plane tilts onto a slope beside the road); ``blob_axis``: its principal
axis modulo 180 deg; ``blob_points``: its pixels in the frame and their scale.
``ground_contrast``: the pixels whose colour is unlike every colour of the ground ring
round the crop, whatever the car's paint (they join a blob at the border,
``RefineConfig.cut_box_colour``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial import cKDTree

from ..numeric import median
from .refine_config import DEFAULT_REFINE, RefineConfig


def touches_border(box, shape, border_px: float) -> bool:
    h, w = shape
    x0, y0, x1, y1 = (float(b) for b in box)
    return x0 < border_px or y0 < border_px or x1 > w - border_px or y1 > h - border_px


def blob_axis(height: np.ndarray, box, config: RefineConfig = DEFAULT_REFINE,
              ground: BoxGround | None = None) -> float | None:  # fmt: skip
    """Image angle [rad] (the detector's convention: direction (cos h, -sin h) in (u, v))
    of the major axis of the raised pixels in ``box`` (xyxy [px]), modulo pi; None when
    the blob is too small, too round or the box touches the border. With ``ground``
    (``box_ground`` of ``box``) the pixels are the car's blob above the local ground
    (``car_blob``), as for its centre and front; without it, every pixel more than
    ``min_height_m`` above the frame's global ground fit in the box widened by ``pad_px``."""
    if touches_border(box, height.shape, config.border_px):
        return None
    if ground is not None:
        found = car_blob(height, box, config, ground=ground)
        if found is None:
            return None
        vv, uu = np.nonzero(found[0])
    else:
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


_RIDGE = 1e-9 * np.eye(3)  # keeps the 3 x 3 normal equations solvable
RING_HYPOTHESES = 64  # plane hypotheses from ring triples (``_ring_inliers``)
RING_SCORE_SAMPLES = 128  # they are scored on this many ring pixels, evenly spaced
RING_BAND_M = 0.15  # [m] a ring pixel this near a hypothesis supports it
# the triples' positions in the ring, as shares of its length: the same for every ring
_RING_DRAWS = np.random.default_rng(0).random((RING_HYPOTHESES, 3))


def _ring_inliers(A: np.ndarray, y: np.ndarray, z: np.ndarray, height_of) -> np.ndarray | None:
    """(N,) bool: the ring pixels within ``RING_BAND_M`` of the plane, of those through
    three of them (``RING_HYPOTHESES`` fixed triples, ``_RING_DRAWS``), with the most such
    pixels of ``RING_SCORE_SAMPLES``; None when no triple gives a plane. ``A``, ``y``,
    ``z``, ``height_of`` as ``_fit_plane``."""
    n = len(y)
    tri = (_RING_DRAWS * n).astype(int)  # (M, 3); a triple with a repeat is singular
    M3 = A[tri]  # (M, 3, 3)
    ok = np.abs(np.linalg.det(M3)) > 1e-9
    if not ok.any():
        return None
    coefs = np.linalg.solve(M3[ok], y[tri[ok]][..., None])[..., 0]  # (M', 3)
    s = np.linspace(0, n - 1, min(n, RING_SCORE_SAMPLES)).astype(int)
    support = np.abs(height_of(coefs @ A[s].T, z[s])) < RING_BAND_M  # (M', S)
    best = coefs[int(np.argmax(support.sum(axis=1)))]
    return np.abs(height_of(A @ best, z)) < RING_BAND_M


def _fit_plane(A: np.ndarray, y: np.ndarray, z: np.ndarray, height_of,
               robust: bool = False) -> np.ndarray | None:  # fmt: skip
    """Least-squares coefficients of y = A @ coef (A (N, 3): 1, u, v of ring pixels), up to
    twice dropping the pixels whose height above the fit, ``height_of(A @ coef, z)`` (N,)
    [m] (``z`` (N,): the pixels' own values), is more than 0.25 m: other raised things.
    None when fewer than 12 are left. ``robust``: the first fit is to the ring pixels on
    the plane of most support through three of them (``_ring_inliers``), and pixels more
    than 0.25 m below a fit are dropped too: a ring partly on the road and partly on the
    slope falling away beside it gives the road's plane, not one tilted between the two.
    (A plane tilted through two opposite sides of the ring, one on the road and one on
    the slope, can still have the most support: the ring holds nothing between them.)"""
    keep = np.ones(len(y), bool)
    if robust and len(y) >= 12:
        inliers = _ring_inliers(A, y, z, height_of)
        if inliers is not None and inliers.sum() >= 12:
            keep = inliers
    coef = None
    for _ in range(3):
        if keep.sum() < 12:
            return None
        Ak = A[keep]
        coef = np.linalg.solve(Ak.T @ Ak + _RIDGE, Ak.T @ y[keep])
        above = height_of(A @ coef, z)
        kept, keep = keep, (np.abs(above) if robust else above) <= 0.25
        if np.array_equal(keep, kept):  # nothing dropped: the next fit is this one
            break
    return coef


def _above_heights(pred: np.ndarray, z: np.ndarray) -> np.ndarray:
    """[m] pixels of height ``z`` above the plane of heights ``pred``."""
    return z - pred


def _above_inverse_depth(inv_pred: np.ndarray, z: np.ndarray) -> np.ndarray:
    """[m] pixels of z-depth ``z`` above the plane of inverse depth ``inv_pred``; a plane
    behind them: inf."""
    return np.where(inv_pred > 0, 1.0 / np.maximum(inv_pred, 1e-12) - z, np.inf)


def local_heights(crop: np.ndarray, open_sides: tuple[bool, bool, bool, bool],
                  depth: np.ndarray | None = None, band: int = 3,
                  robust: bool = False):  # fmt: skip
    """Heights [m] above the ground under a crop of the height map ``crop`` (H, W): a plane
    fitted to the crop's outer ``band`` pixels on its open sides (left, top, right, bottom;
    those not on the frame border, where a cut car runs through), twice dropping points
    more than 0.25 m above it (other raised things). None when too little ring is left.
    ``robust``: the plane of most support through three ring pixels first, and points
    0.25 m below a fit dropped too (``_fit_plane``).

    With the crop's ``depth`` (H, W) [m, z-depth; 0 where there is no return] the plane is
    fitted where a plane under perspective is exact, 1 / z = a + b u + c v (as the frame's
    global fit, ``preprocess.height_above_ground``), and a height is the ground's z-depth
    minus the pixel's (0 without a return): the ground round the car is a plane whatever
    the global fit. Without it the plane is fitted to ``crop``'s heights, which lie on a
    plane only where the global fit is the local ground's plane (on a frame across a
    valley or ridge it is off by metres, and a height above it bends across a crop by
    more than a car stands)."""
    hh, ww = crop.shape
    rows, cols = np.nonzero(_ring(crop.shape, open_sides, band))
    A = np.stack([np.ones(len(rows)), cols.astype(np.float64), rows.astype(np.float64)], 1)
    u, v = np.arange(ww, dtype=np.float64), np.arange(hh, dtype=np.float64)
    if depth is None:
        z = crop[rows, cols].astype(np.float64)
        finite = np.isfinite(z)
        zf = z[finite]
        coef = _fit_plane(A[finite], zf, zf, _above_heights, robust)
        if coef is None:
            return None
        return crop - (coef[0] + coef[1] * u[None, :] + coef[2] * v[:, None])
    z = depth[rows, cols].astype(np.float64)
    valid = np.isfinite(z) & (z > 0)
    zv = z[valid]
    coef = _fit_plane(A[valid], 1.0 / zv, zv, _above_inverse_depth, robust)
    if coef is None:
        return None
    inv_ground = coef[0] + coef[1] * u[None, :] + coef[2] * v[:, None]
    d = depth.astype(np.float64)
    ok = (inv_ground > 0) & np.isfinite(d) & (d > 0)
    out = np.zeros(crop.shape, np.float64)
    out[ok] = 1.0 / inv_ground[ok] - d[ok]
    return out


def _ring(shape: tuple[int, int], open_sides, band: int) -> np.ndarray:
    """(H, W) bool: the outer ``band`` pixels of a crop on its open sides (``local_heights``)."""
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


@dataclass(frozen=True)
class BoxGround:
    """The crop round a detection's box and its heights above the local ground
    (``box_ground``), shared by every blob taken from that box."""

    origin: tuple[int, int]  # (c0, r0) [px] the crop's first column and row in the frame
    end: tuple[int, int]  # (c1, r1) [px] one past its last
    crop: np.ndarray  # (h, w) [m] the frame's heights above its global ground fit
    local: np.ndarray  # (h, w) [m] above the local ground (``local_heights``)
    sides: tuple[bool, bool, bool, bool]  # left, top, right, bottom not on the frame border
    # ``car_blob``'s results without colour, by (box, min_height_m, min_pixels, bridge):
    # a whole car's axis, centre and front read one blob
    blobs: dict = field(default_factory=dict, compare=False, repr=False)


def box_ground(height: np.ndarray, box, config: RefineConfig,
               depth: np.ndarray | None = None) -> BoxGround:  # fmt: skip
    """The crop round ``box`` (xyxy [px], widened by ``crop_pad`` of its longer side, at
    least 4 px) of ``height`` (H, W) [m] and its heights above the local ground, fitted in
    inverse depth with ``depth`` (unless ``config.ground_from_depth`` is off)."""
    h, w = height.shape
    x0, y0, x1, y1 = (float(b) for b in box)
    p = max(4, int(config.crop_pad * max(x1 - x0, y1 - y0)))
    c0, r0 = max(0, int(math.floor(x0)) - p), max(0, int(math.floor(y0)) - p)
    c1, r1 = min(w, int(math.ceil(x1)) + p), min(h, int(math.ceil(y1)) + p)
    crop = height[r0:r1, c0:c1]
    sides = (c0 > 0, r0 > 0, c1 < w, r1 < h)
    use_depth = depth is not None and config.ground_from_depth
    local = local_heights(
        crop, sides, depth[r0:r1, c0:c1] if use_depth else None, robust=config.ground_robust
    )
    return BoxGround((c0, r0), (c1, r1), crop, crop if local is None else local, sides)


def car_blob(height: np.ndarray, box, config: RefineConfig, min_height_m: float | None = None,
              min_pixels: int | None = None, bridge: bool = False,
              rgb: np.ndarray | None = None, depth: np.ndarray | None = None,
              ground: BoxGround | None = None):  # fmt: skip
    """The raised component (above the local ground) with most pixels inside ``box`` in a
    crop round it: (mask, crop origin (c0, r0), crop end (c1, r1), crop heights above the
    local ground), or None. Raised: more than ``min_height_m`` (default
    ``config.min_height_m``) up; at least ``min_pixels`` (``config.min_pixels``) of them.
    ``bridge``: depth dropouts touching raised pixels link components (``cut_box_bridge``).
    ``rgb`` (the frame, (H, W, 3) uint8): colours unlike the ground's (``ground_contrast``)
    count as raised, whatever its height (``cut_box_colour``). ``depth`` (the frame's
    z-depth [m]): the local ground is fitted in inverse depth (``local_heights``), unless
    ``config.ground_from_depth`` is off. ``ground``: ``box_ground`` of the same box, when
    already made; a blob taken without ``rgb`` is kept in it and found once."""
    min_height_m = config.min_height_m if min_height_m is None else min_height_m
    min_pixels = config.min_pixels if min_pixels is None else min_pixels
    if ground is None:
        ground = box_ground(height, box, config, depth)
    key = None
    if rgb is None:
        key = (tuple(float(b) for b in box), float(min_height_m), int(min_pixels), bool(bridge))
        if key in ground.blobs:
            return ground.blobs[key]
    found = _largest_in_box(ground, box, config, min_height_m, min_pixels, bridge, rgb)
    if key is not None:
        ground.blobs[key] = found
    return found


def _largest_in_box(ground: BoxGround, box, config: RefineConfig, min_height_m: float,
                    min_pixels: int, bridge: bool, rgb: np.ndarray | None):  # fmt: skip
    """``car_blob`` of a box's ``ground``: its raised component with most pixels in ``box``."""
    (c0, r0), (c1, r1), crop, local, sides = (ground.origin, ground.end, ground.crop,
                                              ground.local, ground.sides)  # fmt: skip
    x0, y0, x1, y1 = (float(b) for b in box)
    raised = local > min_height_m
    if rgb is not None:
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


def blob_points(blob: np.ndarray, origin, depth: np.ndarray, fx: float):
    """A blob's pixels in the frame: (rows, cols) in its crop, pixel centres (N, 2) (u, v),
    and its scale fx / median depth [px per m]; None without valid depth."""
    c0, r0 = origin
    rows, cols = np.nonzero(blob)
    z = depth[rows + r0, cols + c0]
    z = z[np.isfinite(z) & (z > 0)]
    if len(z) == 0:
        return None
    return rows, cols, np.stack([cols + c0 + 0.5, rows + r0 + 0.5], 1), fx / float(median(z))


def unit(a: float) -> np.ndarray:
    return np.array([math.cos(a), math.sin(a)])
