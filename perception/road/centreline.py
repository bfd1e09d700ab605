"""The road's centre line in one frame: the ridge of the road mask's distance transform.

A road mask (H, W) on a grid of ``grid_px`` pixels goes through a distance transform;
its ridge (the medial axis, where the distance to the road edge is locally largest) is the
road's centre line in view. Back-projected onto the fitted road plane it gives the centre
points in the world (``road_view``), which the mapping flight's guidance steers by. A thin
centre line, not the whole mask, is what works in 5 m hairpins: a circle around a point
of a 7 m wide road only leaves the road beyond its half width, but it crosses the centre
line at any radius.

``section_on_axis`` uses the same distance transform to tell a segmenter's cross sections
across the road (midpoint on the medial axis) from cuts across a hairpin's two arms.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

from uavguide.perception import camera
from uavguide.perception.numeric import median
from uavguide.perception.road.road_end import road_end_ahead


@dataclass(frozen=True)
class RoadViewConfig:
    """How a frame's road mask and depth become the centre line and heights in view."""

    grid_px: int = 4  # [px] mask cell for the distance transform
    ridge_min_m: float = 1.5  # [m] centre-line cells are at least this far from an edge
    ridge_tol_cells: float = 1.5  # [cells] a ridge cell is within this of the local max
    center_window: float = 0.1  # [-] side of the central depth window (fraction of W, H)
    clearance_percentile: float = 2.0  # [%] of the valid depth: "the nearest thing in view"

    def __post_init__(self):
        if self.grid_px < 1:
            raise ValueError(f"RoadViewConfig.grid_px={self.grid_px!r}: must be >= 1")
        if not self.ridge_min_m > 0:
            raise ValueError(f"RoadViewConfig.ridge_min_m={self.ridge_min_m!r}: must be > 0")
        if not 0 < self.center_window <= 1:
            raise ValueError(
                f"RoadViewConfig.center_window={self.center_window!r}: must be in (0, 1]"
            )


@dataclass
class MaskDistance:
    """Distance transform of a road mask on a coarse grid (see ``centre_ridge``)."""

    dt: np.ndarray  # (gh, gw) float32 distance to the nearest non-road cell [cells]
    px_per_cell: tuple[float, float]  # (x, y) image pixels per cell

    def sample(self, px: np.ndarray) -> np.ndarray:
        """Bilinear dt [cells] at continuous pixels (n, 2); 0 outside the grid."""
        sx, sy = self.px_per_cell
        x = px[:, 0] / sx - 0.5
        y = px[:, 1] / sy - 0.5
        return ndimage.map_coordinates(self.dt, [y, x], order=1, mode="constant", cval=0.0)


@dataclass
class RoadView:
    """What guidance needs from one frame, in the world frame of the ESTIMATED pose."""

    ridge: np.ndarray  # (n, 2) centre-line points in view [m]
    height_m: float | None  # measured height above the ground below [m]
    nearest_m: float | None  # low percentile of the depth image [m]
    ground_z: float | None  # estimated ground z below the drone [m]
    mask: np.ndarray | None = None  # (H, W) bool road mask (None: no road)
    T_cam_world: np.ndarray | None = None  # (4, 4) from the estimated pose
    distance: MaskDistance | None = None  # the mask's distance transform
    K: np.ndarray | None = None  # (3, 3) the camera's intrinsics

    def end_ahead(self, start, direction, offset_m: float, spread_m: float) -> float | None:
        """Distance [m] from ``start`` along ``direction`` (world xy) to where the road
        visibly ends in this frame (``road_end.road_end_ahead``), or None."""
        if self.mask is None or self.ground_z is None:
            return None
        return road_end_ahead(self.mask, self.K, self.T_cam_world, self.ground_z, start,
                              direction, offset_m, spread_m)  # fmt: skip


def measure_height(depth: np.ndarray, window: float, percentile: float):
    """(median depth of the central window, low percentile of all valid depth) [m].

    The camera looks straight down, so the central depth is the height above the
    ground below; None where there is no valid return.
    """
    h, w = depth.shape
    ch, cw = max(1, int(h * window / 2)), max(1, int(w * window / 2))
    win = depth[h // 2 - ch : h // 2 + ch, w // 2 - cw : w // 2 + cw]
    v = win[win > 0]
    height = float(median(v)) if v.size >= 4 else None
    sub = depth[::4, ::4]
    sv = sub[sub > 0]
    nearest = float(np.percentile(sv, percentile)) if sv.size >= 20 else None
    return height, nearest


def rays_on_plane(px: np.ndarray, K: np.ndarray, plane, depth: np.ndarray) -> np.ndarray:
    """Camera points (n, 3) of continuous pixels px (n, 2): on the road plane when there is
    one (no depth noise), else at the pixel's depth (0 where there is none)."""
    rays = camera.pixel_to_camera(px[:, 0], px[:, 1], 1.0, K)  # (n, 3), z = 1
    if plane is not None:
        n = np.asarray(plane[:3], float)
        denom = rays @ n
        t = np.where(np.abs(denom) > 1e-6, -float(plane[3]) / np.where(denom == 0, 1, denom), 0)
        t = np.where(t > 0, t, 0.0)
    else:
        h, w = depth.shape
        u = np.clip(px[:, 0].astype(int), 0, w - 1)
        v = np.clip(px[:, 1].astype(int), 0, h - 1)
        t = depth[v, u].astype(float)
    return rays * t[:, None]


def _fill_holes(cells: np.ndarray, max_cells: float) -> np.ndarray:
    """Fill non-road blobs (h, w) bool that do not touch the border and are small."""
    lab_n, labels, stats, _ = cv2.connectedComponentsWithStats((~cells).view(np.uint8), 4)
    if lab_n <= 1:
        return cells
    h, w = cells.shape
    x, y, bw, bh, area = (stats[:, i] for i in range(5))
    hole = (x > 0) & (y > 0) & (x + bw < w) & (y + bh < h) & (area <= max_cells)
    hole[0] = False  # label 0 is the road itself (the zeros of ~cells)
    if not hole.any():
        return cells
    return cells | hole[labels]


def centre_ridge(mask: np.ndarray, grid_px: int, min_m: float, tol_cells: float,
                 m_per_px: float, max_hole_m2: float = 4.0):  # fmt: skip
    """Centre-line cells of a road mask (H, W): ((n, 2) continuous pixels, MaskDistance).

    The mask on a grid of ``grid_px`` pixels, holes of up to ``max_hole_m2`` inside the
    road filled (depth dropouts; nothing stands on the road) -> L2 distance to the nearest
    non-road cell (the image border is not an edge: the road goes on beyond it) -> cells
    within ``tol_cells`` of the local maximum (5x5) and at least ``min_m`` from an edge.
    """
    h, w = mask.shape
    gh, gw = max(1, h // grid_px), max(1, w // grid_px)
    cells = cv2.resize(mask.astype(np.float32), (gw, gh), interpolation=cv2.INTER_AREA) > 0.5
    sx, sy = w / gw, h / gh  # [px per cell]
    if not cells.any():
        return np.zeros((0, 2)), MaskDistance(np.zeros((gh, gw), np.float32), (sx, sy))
    cells = _fill_holes(cells, max_hole_m2 / max(m_per_px * grid_px, 1e-6) ** 2)
    dt = cv2.distanceTransform(cells.view(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    local_max = cv2.dilate(dt, np.ones((5, 5), np.uint8))
    min_cells = min_m / max(m_per_px * grid_px, 1e-6)
    rr, cc = np.nonzero((dt >= local_max - tol_cells) & (dt >= min_cells))
    return np.stack([(cc + 0.5) * sx, (rr + 0.5) * sy], axis=1), MaskDistance(dt, (sx, sy))


def mask_ridge(mask, ref_m: float, K, cfg: RoadViewConfig):
    """``centre_ridge`` of a road mask seen from ``ref_m`` [m] (the road plane's distance)
    with ``cfg``'s grid settings: ((n, 2) pixels, MaskDistance)."""
    return centre_ridge(mask, cfg.grid_px, cfg.ridge_min_m, cfg.ridge_tol_cells,
                        ref_m / float(K[0, 0]))  # fmt: skip


def section_on_axis(seg, dist: MaskDistance, step_cells: float = 2.0,
                    tol_cells: float = 1.2) -> np.ndarray:  # fmt: skip
    """(M,) bool: the segmenter's cross sections whose midpoint is on the mask's medial axis
    along the section, i.e. not nearer one edge than the other.

    Across a road the distance to the edge peaks at the centre line; at a section's midpoint
    C with unit direction u the distance at C +- step u must not exceed the one at C by
    more than ``tol_cells`` (the midpoint is then within ~tol of the axis). Near the
    road's end, where the end edge is the nearest, the three are equal and pass; a cut
    across a hairpin's two arms or its bend, or cut short by a hole, fails.
    """
    left, right = seg.edges_px
    if len(left) == 0:
        return np.zeros(0, bool)
    c = 0.5 * (left + right)
    u = right - left
    u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-9)
    step = step_cells * np.asarray(dist.px_per_cell)[None, :]
    d0 = dist.sample(c)
    d1 = dist.sample(c + step * u)
    d2 = dist.sample(c - step * u)
    return (d0 > 0) & (np.maximum(d1, d2) <= d0 + tol_cells)


def road_view(seg, depth, K, T_world_cam_est, cfg: RoadViewConfig,
              default_height_m: float) -> RoadView:  # fmt: skip
    """Centre line in view (world xy, estimated pose) and the height measurements of a
    segmentation ``seg`` (``ok``, ``mask``, ``plane``) of ``depth``. ``default_height_m``:
    the road plane's distance [m] for the ridge's scale when there is neither a plane
    nor a measured height."""
    height, nearest = measure_height(depth, cfg.center_window, cfg.clearance_percentile)
    T_cam_world = camera.invert_transform(T_world_cam_est)
    cam_z = float(T_world_cam_est[2, 3])
    ground_z = None if height is None else cam_z - height
    empty = np.zeros((0, 2))
    if not seg.ok or not seg.mask.any():
        return RoadView(empty, height, nearest, ground_z, None, T_cam_world, K=K)
    plane = seg.plane
    ref = float(plane[3]) if plane is not None else (height or default_height_m)
    px, dist = mask_ridge(seg.mask, ref, K, cfg)
    if len(px) == 0:
        return RoadView(empty, height, nearest, ground_z, seg.mask, T_cam_world, dist, K)
    pc = rays_on_plane(px, K, plane, depth)
    pc = pc[pc[:, 2] > 0]
    pw = camera.transform_points(T_world_cam_est, pc)
    if ground_z is None and len(pw):
        ground_z = float(median(pw[:, 2]))
    return RoadView(pw[:, :2], height, nearest, ground_z, seg.mask, T_cam_world, dist, K)
