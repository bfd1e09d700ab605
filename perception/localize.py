"""Detection -> car state in the world: position of the chassis centre and heading.

The detector gives, in frame pixels, the car's box, the projection of the car centre
(a point ``CAR_CENTER_HEIGHT`` = 0.75 m above the ground under the chassis centre) and
the car's heading as an image angle. Depth is used for the one thing the image cannot
give: how far along the centre pixel's ray the car centre is.

Method (pure numpy, a few hundred pixels a frame):
1. Ground plane: depth pixels in a ring around the box (outside it by a margin, so no
   car pixel is in it) are back-projected to the world and a plane is fitted by least
   squares, with one pass of outlier rejection (trees, rocks, depth noise). On a slope
   this gives the tilt as well as the height.
2. The centre pixel's ray is intersected with that plane lifted by 0.75 m along its
   normal; dropping the hit point back by 0.75 m along the normal gives the chassis
   centre on the ground (exact for a car standing on the fitted plane, tilted with it).
3. Fallback when the ring has too few returns (car at the image border, dropouts): the
   car's top surface, the median of the nearest ``top_fraction`` of the valid depths in
   the box, taken to be ``top_height_m`` above the ground; the centre lies
   (top_height_m - centre height) further along the optical axis.
4. Heading: the detector's image angle through ``camera.world_heading``. An axis only
   (a seed's minAreaRect) is resolved against a previous heading with
   ``resolve_axis``.

Imports nothing of the project outside ``uavguide.perception``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from uavguide.angles import wrap_angle
from uavguide.perception.camera import pixel_to_world, world_heading
from uavguide.perception.numeric import median

CAR_CENTER_HEIGHT = 0.75  # [m] labelled car centre above the ground (datasets/meshes.py)


@dataclass(frozen=True)
class LocalizeConfig:
    center_height_m: float = CAR_CENTER_HEIGHT  # [m] height of the detector's centre point
    ring_margin_px: float = 4.0  # [px] gap between the box and the ground ring
    ring_width_frac: float = 0.35  # ring width as a fraction of the box's larger side
    ring_min_width_px: float = 6.0  # [px]
    ring_max_points: int = 300  # ring pixels used for the plane fit (strided sample)
    min_ground_points: int = 12  # fewer valid ring returns -> top-surface fallback
    outlier_m: float = 0.25  # [m] plane residual beyond which a ring point is dropped
    max_tilt_deg: float = 25.0  # a steeper fitted plane is rejected (fallback)
    top_fraction: float = 0.3  # nearest fraction of box depths taken as the car's top
    top_height_m: float = 1.40  # [m] height of that top surface above the ground
    min_box_points: int = 8  # fewer valid depths in the box -> no fix
    heading_step_px: float = 10.0  # [px] second point along the image heading


@dataclass(frozen=True)
class CarFix:
    """One localisation: the car chassis centre on the ground and its heading."""

    ok: bool
    x: float = math.nan  # [m] chassis centre (on the ground), world frame
    y: float = math.nan  # [m]
    z: float = math.nan  # [m] ground height under the chassis centre
    yaw: float = math.nan  # [rad] world heading, (-pi, pi]
    method: str = ""  # "ground_plane" | "top_surface" | "" (no fix)
    ground_normal: tuple[float, float, float] = (0.0, 0.0, 1.0)
    reason: str = ""  # why there is no fix (ok False)
    score: float = 0.0  # detector confidence


def _ring_pixels(box, width: int, height: int, cfg: LocalizeConfig):
    """Integer (rows, cols) of a rectangular ring around ``box`` (xyxy, continuous px)."""
    x0, y0, x1, y1 = (float(b) for b in box)
    ring = max(cfg.ring_min_width_px, cfg.ring_width_frac * max(x1 - x0, y1 - y0))
    ix0, iy0 = math.floor(x0 - cfg.ring_margin_px), math.floor(y0 - cfg.ring_margin_px)
    ix1, iy1 = math.ceil(x1 + cfg.ring_margin_px), math.ceil(y1 + cfg.ring_margin_px)
    ox0, oy0 = max(0, math.floor(ix0 - ring)), max(0, math.floor(iy0 - ring))
    ox1, oy1 = min(width, math.ceil(ix1 + ring)), min(height, math.ceil(iy1 + ring))
    if ox1 <= ox0 or oy1 <= oy0:
        return np.empty(0, int), np.empty(0, int)
    n_px = (ox1 - ox0) * (oy1 - oy0)
    stride = max(1, int(math.sqrt(n_px / max(1, 4 * cfg.ring_max_points))))
    rows = np.arange(oy0, oy1, stride)
    cols = np.arange(ox0, ox1, stride)
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    outside = (cc < ix0) | (cc >= ix1) | (rr < iy0) | (rr >= iy1)
    return rr[outside], cc[outside]


def fit_ground_plane(points: np.ndarray, cfg: LocalizeConfig):
    """Least-squares plane z = a x + b y + c through (N, 3) points, one outlier pass.

    Returns (unit normal (3,) pointing up, offset d with n . p = d) or None.
    """
    if len(points) < cfg.min_ground_points:
        return None
    p = points
    for _ in range(2):
        a = np.column_stack([p[:, 0] - p[:, 0].mean(), p[:, 1] - p[:, 1].mean(), np.ones(len(p))])
        # normal equations (3x3): centred columns keep them well conditioned
        ata = a.T @ a
        if abs(np.linalg.det(ata)) < 1e-9:
            return None  # points on a line: no plane
        coef = np.linalg.solve(ata, a.T @ p[:, 2])
        resid = p[:, 2] - a @ coef
        keep = np.abs(resid - median(resid)) < cfg.outlier_m
        if keep.all() or keep.sum() < cfg.min_ground_points:
            break
        # Objects stand above the ground: after the first fit drop what is far from it.
        p = p[keep]
    n = np.array([-coef[0], -coef[1], 1.0])
    n /= np.linalg.norm(n)
    if math.degrees(math.acos(min(1.0, n[2]))) > cfg.max_tilt_deg:
        return None
    centroid = np.array([p[:, 0].mean(), p[:, 1].mean(), coef[2]])
    return n, float(n @ centroid)


def _ray(u: float, v: float, K: np.ndarray, T_world_cam: np.ndarray):
    """World origin (3,) and direction (3,) of the pixel ray; t along it is the z-depth."""
    d_cam = np.array([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], 1.0])
    return T_world_cam[:3, 3].copy(), T_world_cam[:3, :3] @ d_cam


def localize(
    box,
    center,
    heading_image: float | None,
    depth: np.ndarray,
    K: np.ndarray,
    T_world_cam: np.ndarray,
    config: LocalizeConfig = LocalizeConfig(),
    score: float = 1.0,
) -> CarFix:
    """One detection -> ``CarFix``.

    box: (4,) xyxy [px]; center: (2,) car-centre pixel (u, v) [px, continuous];
    heading_image: image angle [rad] (atan2(-dv, du)) or None (yaw left NaN);
    depth: (H, W) z-depth [m], 0 = no return; K (3, 3); T_world_cam (4, 4).
    """
    h, w = depth.shape
    u, v = float(center[0]), float(center[1])
    rows, cols = _ring_pixels(box, w, h, config)
    z_ring = depth[rows, cols]
    valid = z_ring > 0
    plane = None
    if valid.sum() >= config.min_ground_points:
        pts = pixel_to_world(cols[valid] + 0.5, rows[valid] + 0.5, z_ring[valid], K, T_world_cam)
        plane = fit_ground_plane(pts, config)
    yaw = math.nan if heading_image is None else world_heading(heading_image, T_world_cam)
    if plane is not None:
        n, d = plane
        d_center = d + config.center_height_m  # the car's axis lies in this plane
        p0 = _ray_plane(u, v, K, T_world_cam, n, d_center)
        if p0 is not None:
            if heading_image is not None:
                # Back-project a second point of the image heading line onto the same
                # plane: exact under perspective and a tilted car, unlike the nadir
                # conversion of the image angle (off by ~1 deg on 10 % grades).
                step = config.heading_step_px
                p1 = _ray_plane(u + step * math.cos(heading_image),
                                v - step * math.sin(heading_image), K, T_world_cam, n,
                                d_center)  # fmt: skip
                if p1 is not None:
                    yaw = math.atan2(p1[1] - p0[1], p1[0] - p0[0])
            ground = p0 - config.center_height_m * n
            return CarFix(True, *(float(c) for c in ground), yaw, "ground_plane",
                          tuple(float(c) for c in n), score=score)  # fmt: skip
    return _top_surface_fix(box, u, v, yaw, depth, K, T_world_cam, config, score)


def _ray_plane(u: float, v: float, K, T_world_cam, n: np.ndarray, d: float):
    """World point (3,) where pixel (u, v)'s ray meets the plane n . p = d, or None."""
    origin, direction = _ray(u, v, K, T_world_cam)
    denom = float(n @ direction)
    if denom > -1e-6:  # the ray must come down onto the plane
        return None
    t = (d - float(n @ origin)) / denom
    return origin + t * direction if t > 0 else None


def _top_surface_fix(box, u, v, yaw, depth, K, T_world_cam, cfg: LocalizeConfig, score):
    h, w = depth.shape
    x0, y0, x1, y1 = (float(b) for b in box)
    # The inner half of the box: the car's outline pixels mix car and ground depths.
    cx, cy, hw, hh = (x0 + x1) / 2, (y0 + y1) / 2, (x1 - x0) / 4, (y1 - y0) / 4
    r0, r1 = max(0, int(cy - hh)), min(h, int(math.ceil(cy + hh)))
    c0, c1 = max(0, int(cx - hw)), min(w, int(math.ceil(cx + hw)))
    patch = depth[r0:r1, c0:c1]
    z = patch[patch > 0]
    if len(z) < cfg.min_box_points:
        return CarFix(False, reason=f"only {len(z)} valid depths in the box", score=score)
    k = max(1, int(cfg.top_fraction * len(z)))
    z_top = float(median(np.partition(z, k - 1)[:k]))
    # Along the optical axis the centre lies (top - centre height) deeper than the roof
    # (exact for a nadir camera over level ground).
    z_center = z_top + (cfg.top_height_m - cfg.center_height_m)
    p = pixel_to_world(u, v, z_center, K, T_world_cam)
    return CarFix(
        True,
        float(p[0]),
        float(p[1]),
        float(p[2] - cfg.center_height_m),
        yaw,
        "top_surface",
        score=score,
    )


def resolve_axis(axis_yaw: float, reference_yaw: float | None) -> float:
    """A heading known up to 180 deg (box axis) -> the one nearer ``reference_yaw``."""
    if reference_yaw is None or not math.isfinite(reference_yaw):
        return wrap_angle(axis_yaw)
    if abs(wrap_angle(axis_yaw - reference_yaw)) > math.pi / 2:
        return wrap_angle(axis_yaw + math.pi)
    return wrap_angle(axis_yaw)


def select_detection(detections, predicted_uv=None, min_score: float = 0.0):
    """Index of the detection to use: nearest ``predicted_uv`` (px) if given, else best score.

    ``detections`` has ``scores`` (N,) and ``centers`` (N, 2). Returns None when empty.
    """
    scores = np.asarray(detections.scores, dtype=float)
    ok = np.flatnonzero(scores >= min_score)
    if len(ok) == 0:
        return None
    if predicted_uv is None or len(ok) == 1:
        return int(ok[np.argmax(scores[ok])])
    d = np.linalg.norm(np.asarray(detections.centers, float)[ok] - np.asarray(predicted_uv), axis=1)
    return int(ok[np.argmin(d)])


def localize_detections(
    detections,
    depth: np.ndarray,
    K: np.ndarray,
    T_world_cam: np.ndarray,
    config: LocalizeConfig = LocalizeConfig(),
    predicted_uv=None,
    min_score: float = 0.0,
) -> CarFix:
    """``Detections`` (boxes, scores, headings, centers) -> one ``CarFix`` (or ok False)."""
    i = select_detection(detections, predicted_uv, min_score)
    if i is None:
        return CarFix(False, reason="no detection")
    headings = getattr(detections, "headings", None)
    heading = None if headings is None else float(np.asarray(headings)[i])
    return localize(
        np.asarray(detections.boxes)[i],
        np.asarray(detections.centers)[i],
        heading,
        depth,
        K,
        T_world_cam,
        config,
        score=float(np.asarray(detections.scores)[i]),
    )


def ground_below_camera(
    depth: np.ndarray,
    K: np.ndarray,
    T_world_cam: np.ndarray,
    exclude_box=None,
    window_frac: float = 0.5,
    stride: int = 8,
    min_points: int = 10,
) -> float | None:
    """Ground height [m] (world z) below the camera from its depth image, or None.

    The median world z of valid depth pixels sampled every ``stride`` px in the central
    ``window_frac`` of the image, leaving out ``exclude_box`` (xyxy [px], the car). A
    median, not a low percentile: the drone must stay within 20 m of the GROUND, so
    trees and rocks should not lift the estimate (at 15-20 m they are far below).
    """
    h, w = depth.shape
    r0, r1 = int(h * (1 - window_frac) / 2), int(h * (1 + window_frac) / 2)
    c0, c1 = int(w * (1 - window_frac) / 2), int(w * (1 + window_frac) / 2)
    rows = np.arange(r0 + stride // 2, r1, stride)
    cols = np.arange(c0 + stride // 2, c1, stride)
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    z = depth[rr, cc]
    keep = z > 0
    if exclude_box is not None:
        x0, y0, x1, y1 = (float(b) for b in exclude_box)
        keep &= ~((cc + 0.5 >= x0) & (cc + 0.5 <= x1) & (rr + 0.5 >= y0) & (rr + 0.5 <= y1))
    if keep.sum() < min_points:
        return None
    pts = pixel_to_world(cc[keep] + 0.5, rr[keep] + 0.5, z[keep], K, T_world_cam)
    return float(median(pts[:, 2]))
