"""Road mask helpers of the plane segmenter: per-pixel local planes, normals, growth.

Pure functions on images (H, W) in the camera frame; ``grow_road`` and ``fine_band`` read
their knobs from a ``RoadPlaneConfig`` (``plane_segmenter``), whose module doc gives the
order of the steps (coarse band -> growth -> normals -> fine band).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import cv2
import numpy as np

from uavguide.perception import camera

from ..numeric import median
from .plane import RoadSurface

if TYPE_CHECKING:
    from .plane_segmenter import RoadPlaneConfig


def depth_noise_sigma(z, coeff: float):
    """Stereo depth noise sigma [m] at depth z [m]: sigma = coeff * z^2 (``coeff`` [1/m])."""
    return coeff * z * z


def valid_depth(depth: np.ndarray, config: RoadPlaneConfig) -> np.ndarray:
    """(H, W) bool: the returns the segmenters use, within ``min_depth_m`` and
    ``depth_trunc_m`` (no return and NaN: False)."""
    with np.errstate(invalid="ignore"):
        return (depth > config.min_depth_m) & (depth < config.depth_trunc_m)


NOISE_STEP_PX = 2  # pixel step of the second differences (a 2x2-binned frame's block)
NOISE_ROW_STEP = 4  # every 4th row: ~19k differences a 320x240 frame, ~1 % spread
NOISE_MIN_SAMPLES = 500


def frame_noise_coeff(z: np.ndarray, valid: np.ndarray) -> float | None:
    """The stereo law's coefficient [1/m] that the frame's own depth shows, or None when
    too few pixels are valid.

    Second differences along rows, ``NOISE_STEP_PX`` apart, d(u - s) - 2 d(u) + d(u + s):
    on ground that is locally plane they are the noise alone, sqrt(6) sigma for
    independent pixels, and at the step of a 2x2-binned frame every term is another
    block's. Divided by sqrt(6) z^2 and taken as a robust sigma (1.4826 x the median
    absolute value), so edges, kerbs and trees do not count. On rendered frames of the
    dev worlds it is within 5 % of the stereo model's own (0.01-0.10 px of disparity
    error, whole and binned frames).
    """
    s = NOISE_STEP_PX
    zr, vr = z[::NOISE_ROW_STEP], valid[::NOISE_ROW_STEP]
    if zr.shape[1] <= 2 * s:
        return None
    a, b, c = zr[:, : -2 * s], zr[:, s:-s], zr[:, 2 * s :]
    ok = vr[:, : -2 * s] & vr[:, s:-s] & vr[:, 2 * s :]
    if int(ok.sum()) < NOISE_MIN_SAMPLES:
        return None
    bm = b[ok].astype(np.float64)
    r = (a[ok] - 2.0 * b[ok] + c[ok]) / (math.sqrt(6.0) * bm * bm)
    return 1.4826 * float(median(np.abs(r)))


def noise_coeff_for(z: np.ndarray, valid: np.ndarray, spec: float, margin: float) -> float:
    """The coefficient a segmenter uses on this frame: the sensor's ``spec`` unless the
    frame shows more than ``margin`` times as much noise (``frame_noise_coeff``); then the
    frame's own. ``margin`` <= 0: the spec always."""
    if margin <= 0:
        return spec
    k = frame_noise_coeff(z, valid)
    return k if k is not None and k > margin * spec else spec


def road_component(raw: np.ndarray, center_window: float, kernel: np.ndarray | None = None):
    """The connected part of the raw mask (H, W) bool with most pixels in the central window
    (side ``center_window`` of W and H: the road below the drone), after an open and a
    close with ``kernel`` when given; None when no part reaches the window."""
    m = raw.view(np.uint8)
    if kernel is not None:
        m = cv2.morphologyEx(m, cv2.MORPH_OPEN, kernel)
        m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, kernel)
    n_lab, labels = cv2.connectedComponents(m, connectivity=4)
    if n_lab < 2:
        return None
    h, w = m.shape
    ch, cw = max(1, int(h * center_window / 2)), max(1, int(w * center_window / 2))
    win = labels[h // 2 - ch : h // 2 + ch, w // 2 - cw : w // 2 + cw]
    counts = np.bincount(win.ravel(), minlength=n_lab)
    counts[0] = 0
    if counts.max() == 0:
        return None
    return labels == int(counts.argmax())


def normals_agree(P, inband, n, window_px: int, step_px: int, max_angle_deg: float):
    """(h, w) bool: local surface normal within ``max_angle_deg`` of the plane's n (3,).

    P (h, w, 3) camera points, inband (h, w) bool. Points are box-filtered over in-band
    pixels only (normalised convolution, ``window_px``), so a bank outside the band does
    not tilt the road's normals next to it; the normal is the cross product of the central
    differences ``step_px`` apart along u and v.
    """
    k, s = window_px, step_px
    h, w = inband.shape
    if h <= 2 * s or w <= 2 * s:
        return np.ones_like(inband)
    wgt = inband.astype(np.float32)
    num = cv2.blur(P * wgt[..., None], (k, k))  # (h, w, 3)
    den = np.maximum(cv2.blur(wgt, (k, k)), 1e-6)
    X, Y, Z = (np.ascontiguousarray(num[..., i]) / den for i in range(3))  # (h, w) each

    def diffs(A):  # central differences on the interior (h - 2s, w - 2s)
        return A[s:-s, 2 * s :] - A[s:-s, : -2 * s], A[2 * s :, s:-s] - A[: -2 * s, s:-s]

    (xu, xv), (yu, yv), (zu, zv) = diffs(X), diffs(Y), diffs(Z)
    nx = yu * zv - zu * yv
    ny = zu * xv - xu * zv
    nz = xu * yv - yu * xv
    dot = nx * n[0] + ny * n[1] + nz * n[2]
    cos2 = np.float32(math.cos(math.radians(max_angle_deg)) ** 2)
    agree = dot * dot >= cos2 * (nx * nx + ny * ny + nz * nz)
    return np.pad(agree, s, mode="edge")


def fill_holes(mask: np.ndarray, max_area_px: float) -> np.ndarray:
    """The mask with its small enclosed holes (not touching the image border) filled."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats((~mask).view(np.uint8), connectivity=4)
    h, w = mask.shape
    x, y, bw, bh, area = (stats[:, i] for i in range(5))
    inner = (x > 0) & (y > 0) & (x + bw < w) & (y + bh < h) & (area <= max_area_px)
    inner[0] = False  # label 0: the mask itself
    return mask | inner[labels]


def plane_features(a, b, h) -> np.ndarray:
    """(h, w, 9) float32 [1, a, b, h, a a, b b, a b, a h, b h]: the per-pixel products whose
    box means are the moments of ``local_plane`` (computed once for repeated fits)."""
    one = np.ones_like(a, dtype=np.float32)
    return np.dstack([one, a, b, h, a * a, b * b, a * b, a * h, b * h]).astype(np.float32)


def local_plane(region, a, b, h, k, max_slope=0.3, with_mean=False, features=None):
    """Per pixel, the plane h ~ a, b fitted over ``region`` pixels in a k x k box (moments
    by box filters) and evaluated at the pixel: (reference (h, w) float32, ok (h, w));
    with ``with_mean`` also the window mean and the plane's extrapolation spread (per
    unit point noise) at the pixel. ``features``: ``plane_features(a, b, h)``, when the
    same a, b, h are fitted over several regions (the region is 0/1, so the products
    are the same numbers either way)."""
    f32 = np.float32
    if features is None:
        features = plane_features(a, b, h)
    w = region.astype(f32)
    moments = cv2.blur(features * w[..., None], (k, k))
    s0 = moments[..., 0]  # (h, w) share of region pixels in the box; one 9-channel blur
    ok = s0 * f32(k * k) >= f32(6.0)
    m = moments[..., 1:] / np.maximum(s0, f32(1e-6))[..., None]
    ma, mb, mh = m[..., 0], m[..., 1], m[..., 2]
    caa = m[..., 3] - ma * ma
    cbb = m[..., 4] - mb * mb
    cab = m[..., 5] - ma * mb
    cah = m[..., 6] - ma * mh
    cbh = m[..., 7] - mb * mh
    det = caa * cbb - cab * cab
    good = det > f32(1e-4) * (caa + cbb + f32(1e-9)) ** 2  # not all points on a line
    safe = np.where(good, det, f32(1.0))
    sa = np.where(good, (cah * cbb - cbh * cab) / safe, f32(0.0))
    sb = np.where(good, (cbh * caa - cah * cab) / safe, f32(0.0))
    sa, sb = np.clip(sa, -max_slope, max_slope), np.clip(sb, -max_slope, max_slope)
    da, db = a - ma, b - mb
    plane = mh + sa * da + sb * db
    if not with_mean:
        return plane, ok
    # Extrapolation spread of the plane at the pixel per unit point noise: sqrt of the
    # Mahalanobis distance from the window's centroid over the number of points.
    maha = np.where(good, (da * da * cbb - 2 * da * db * cab + db * db * caa) / safe, f32(0.0))
    spread = np.sqrt(np.maximum(maha, f32(0.0)) / np.maximum(s0 * f32(k * k), f32(1.0)))
    return plane, mh, ok, spread


def grow_road(mask, surf: RoadSurface, zf, vf, K, config: RoadPlaneConfig):
    """Region growing with local planes on a coarse grid of the smoothed depth.

    Grid of ~``grow_grid_width`` columns (block means of the box-filtered depth:
    noise ~ sigma / fit_smooth_px); heights above ``surf``. From the coarse road
    within ``grow_seed_m`` of the image centre, each step fits a plane per grid pixel
    to the road so far within ``grow_window_m`` (box-filtered moments) and takes in the
    pixels within max(grow_band_m, band_sigmas smoothed sigmas) of it, connected to
    the road. Returns (reference height (H, W) float32 to subtract, reach (H, W)
    bool: grid cells of the grown road and their neighbours), or None.
    """
    c = config
    f32 = np.float32
    H, W = mask.shape
    g = max(1, int(round(W / c.grow_grid_width)))
    hg_n, wg_n = -(-H // g), -(-W // g)
    pad = ((0, hg_n * g - H), (0, wg_n * g - W))
    zz = np.pad(np.where(vf, zf, f32(0.0)), pad, mode="edge")
    vv = np.pad(vf.astype(f32), pad, mode="edge")
    cnt = cv2.resize(vv, (wg_n, hg_n), interpolation=cv2.INTER_AREA)
    zg = cv2.resize(zz, (wg_n, hg_n), interpolation=cv2.INTER_AREA) / np.maximum(cnt, 1e-6)
    valid_g = cnt > 0.5
    uu, vv_ = np.meshgrid(np.arange(wg_n) * g + g / 2.0, np.arange(hg_n) * g + g / 2.0)
    pg = camera.pixel_to_camera(uu, vv_, 1.0, K) * zg[..., None]  # (hg, wg, 3) [m]
    hgt = surf.height(pg).astype(f32)
    ag, bg = (pg @ surf.ea).astype(f32), (pg @ surf.eb).astype(f32)
    z_med = float(median(zg[valid_g])) if valid_g.any() else 20.0
    cell = z_med * g / K[0, 0]  # [m] grid cell size
    band = np.maximum(
        f32(c.grow_band_m),
        f32(c.band_sigmas / max(c.fit_smooth_px, 1)) * depth_noise_sigma(zg, c.noise_sigma_coeff),
    ).astype(f32)
    # Seed: the coarse road near the centre (where the global surface is right).
    road = cv2.resize(mask.view(np.uint8), (wg_n, hg_n), interpolation=cv2.INTER_NEAREST)
    ii, jj = np.mgrid[0:hg_n, 0:wg_n]
    r_seed = c.grow_seed_m / cell
    road = (road > 0) & valid_g & (((ii - hg_n / 2) ** 2 + (jj - wg_n / 2) ** 2) <= r_seed**2)
    if road.sum() < 10:
        return None
    k = max(3, int(round(c.grow_window_m / cell)) | 1)
    ref = hgt
    feats = plane_features(ag, bg, hgt)
    for _ in range(c.grow_iters):
        ref, ok = local_plane(road, ag, bg, hgt, k, features=feats)
        new = valid_g & ok & (np.abs(hgt - ref) < band)
        grown = road_component(new | road, c.center_window)
        if grown is None or grown.sum() <= road.sum():
            break
        road = grown
    ref, ok = local_plane(road, ag, bg, hgt, k, features=feats)
    ref = np.where(ok, ref, f32(0.0))
    reach = cv2.dilate(road.view(np.uint8), np.ones((3, 3), np.uint8))
    up_ref = cv2.resize(ref, (wg_n * g, hg_n * g), interpolation=cv2.INTER_LINEAR)[:H, :W]
    up_reach = np.repeat(np.repeat(reach, g, axis=0), g, axis=1)[:H, :W].view(bool)
    return up_ref, up_reach


def fine_band(height, sz, support, mask, z_med: float, K, config: RoadPlaneConfig) -> np.ndarray:
    """(H, W) bool: smoothed height within the fine band of the road's local height.

    The coarse band (several noise sigmas per pixel) cannot see the few-cm step from
    the road down to the ground beside it. Smoothed over ``height_window_px`` (support
    pixels only: coarse band and normals agreeing, so neither a bank nor its face lifts
    the road next to it) the noise shrinks by the window's side; the reference is the
    local mean height of the road's core (the coarse road eroded by ``core_erode_m``,
    so it holds no ground strip) over
    ``ref_window_m``. A local reference, not the fitted surface: graded bends twist
    the road by more than the fine band even where the surface fit is good.
    """
    c = config
    f32 = np.float32
    win = c.height_window_px
    px_per_m = K[0, 0] / max(z_med, 1e-3)
    r_core = max(1, int(round(c.core_erode_m * px_per_m)))
    core = cv2.erode(mask.view(np.uint8), np.ones((2 * r_core + 1, 2 * r_core + 1), np.uint8))
    # Only the core's part below the drone: the erosion cuts thin bridges to flush
    # ground, which then has no core within reach and fails below.
    core = road_component(core.view(bool), c.center_window)
    if core is None:
        return support
    wgt = support.astype(f32)
    hs = cv2.blur(np.where(support, height, f32(0.0)), (win, win))
    hs /= np.maximum(cv2.blur(wgt, (win, win)), f32(1e-6))
    # Local plane (pixel coordinates) of the core's heights, on a coarser grid:
    # near a hairpin's inner edge the road is steep across a window (a mean is not).
    H, W = height.shape
    g = max(1, int(round(W / c.fine_grid_width)))
    hg, wg = -(-H // g), -(-W // g)
    pad = ((0, hg * g - H), (0, wg * g - W))
    in_core = core & support  # valid depth only
    wc = np.pad(in_core.astype(f32), pad)
    cnt = cv2.resize(wc, (wg, hg), interpolation=cv2.INTER_AREA)
    h_core = cv2.resize(np.pad(np.where(in_core, height, f32(0.0)), pad), (wg, hg),
                        interpolation=cv2.INTER_AREA) / np.maximum(cnt, f32(1e-6))  # fmt: skip
    uu, vv = np.meshgrid(np.arange(wg, dtype=f32), np.arange(hg, dtype=f32))
    k_ref = max(3, int(round(c.ref_window_m * px_per_m / g)) | 1)
    plane_g, mean_g, ok_g, spread = local_plane(
        cnt > 0.5, uu, vv, h_core, k_ref, max_slope=1e3, with_mean=True
    )
    band = np.maximum(f32(c.fine_band_m), f32(c.fine_sigmas / win) * sz)
    # The mean is the steadier reference unless the plane departs from it by more than
    # its own extrapolation noise (one-sided windows at the edges): then the road is
    # really sloped across the window (a hairpin's inner edge) and the plane is used.
    sz_g = np.pad(sz, pad, mode="edge")
    sig_cell = cv2.resize(sz_g, (wg, hg), interpolation=cv2.INTER_AREA) / f32(g)
    band_g = cv2.resize(np.pad(band, pad, mode="edge"), (wg, hg), interpolation=cv2.INTER_AREA)
    sloped = np.abs(plane_g - mean_g) > np.maximum(band_g, f32(3.0) * sig_cell * spread)
    ref_g = np.where(sloped, plane_g, mean_g)
    ref = cv2.resize(np.where(ok_g, ref_g, f32(0.0)), (wg * g, hg * g),
                     interpolation=cv2.INTER_LINEAR)[:H, :W]  # fmt: skip
    near_core = np.repeat(np.repeat(ok_g, g, axis=0), g, axis=1)[:H, :W]
    return near_core & (np.abs(hs - ref) < band)
