"""Road segmentation from one depth image: road plane (Open3D RANSAC), mask, edges.

In summer the road and the ground look alike in RGB, so the mapping drone finds the road
in depth alone: the road is the locally flat, nearly level surface below the drone.

    from uavguide.perception.road.plane import RoadPlaneConfig, RoadPlaneSegmenter
    seg = RoadPlaneSegmenter(RoadPlaneConfig()).segment(frame.depth, frame.K, frame.T_world_cam)
    if seg.ok:
        left, right = seg.edges_world     # (M, 3) each, world frame [m], paired by index
        seg.center_world                  # (M, 3) midpoints, ordered along seg.direction_world

``segment`` never raises on bad depth: a frame without a road (all depth invalid, a cliff
face, random depth, too few inliers) comes back with ``ok=False`` and a ``reason``.

Steps (camera frame; depth pixel (u, v) lies on the ray through (u + 0.5, v + 0.5)):
1. Back-project depth with ``camera.pixel_rays`` (cached per K and size; keeps pixel order).
2. Plane. A strided cloud (``fit_points``) of the box-filtered depth (noise / 7) goes to
   Open3D ``segment_plane``. Planes are extracted one after another (up to
   ``max_planes``); the road is the nearly level one (tilt <= ``max_tilt_deg`` from world
   up, or from the camera's -z without a pose) with the most inliers near the image
   centre, i.e. below the drone, so a large plane of terrain beside it does not win.
   Least squares on its inliers refines it.
3. Surface. The plane is grown into a ``RoadSurface``: a cubic correction along the road
   (vertical curvature, the twist of a graded bend), fitted with widening weights.
4. Mask. (a) Coarse band: pixels within max(``band_m``, ``band_sigmas`` noise sigmas) of
   the surface, sigma = ``noise_sigma_coeff`` z^2 (5 cm at 18 m), connected to the image
   centre. (b) Growth: on a grid of ``grow_grid_width`` columns of the smoothed depth,
   local planes (box-filtered moments, ``grow_window_m``) grow the road out from the
   centre; they follow a hairpin's helicoid, which no global surface does. The coarse
   band is re-taken against these local planes, with normals (cross product of
   neighbour differences of the back-projected points, smoothed over in-band pixels)
   agreeing with the plane's. (c) Fine band: the height smoothed over 9x9 pixels must
   agree to ~1.3 cm with the local height of the road's core (the coarse road less
   ``core_erode_m``): the local mean, or the local plane where the road is really sloped
   across the window. This cuts off the ground strip beside the road, a few cm lower,
   a step below one pixel's noise. Each step keeps the connected part below the drone.
5. The plane and surface are refitted on the road pixels; ``height_above_plane`` is the
   height above that surface.
6. Edges. The mask's principal direction (PCA) sets cross-section lines; from the one
   through the image centre the road is traced outwards run by run (overlap with the
   previous section, so a hairpin's other arm is not taken), then every section is
   re-cut perpendicular to the local direction of the traced centre chain. The first and
   last mask pixels of each cut give the left and right edges (sub-pixel: where the
   bilinearly sampled mask crosses 0.5); cuts that reach the image border are dropped.
   Edge pixels are back-projected onto the road surface (not the noisy depth), then
   moved to the world with ``T_world_cam``.

What depth alone cannot do: ground flush with the road and at its height (no step, no
slope) is road to this method, so the mask and widths grow there; ground a few cm lower
is separated only as far as the smoothed noise allows (~1.3 cm at 18 m, 2 cm at 20 m);
a shoulder tilted by more than ``normal_max_angle_deg`` is rejected by the normal test.
A view that is all one surface (share > ``max_inlier_share``) has no road edges.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import cv2
import numpy as np
import open3d as o3d

from uavguide.perception import camera

from ..numeric import median

log = logging.getLogger(__name__)

REASON_OK = "ok"
REASON_NO_DEPTH = "no valid depth"
REASON_NO_PLANE = "no plane"
REASON_TOO_FEW = "too few inliers"
REASON_NOT_BELOW = "no road below drone"
REASON_NO_EDGES = "no road edges"


@dataclass(frozen=True)
class RoadPlaneConfig:
    """Knobs of the depth road segmenter (pixel sizes are for any resolution)."""

    # depth
    min_depth_m: float = 0.3  # returns nearer than this are ignored [m]
    depth_trunc_m: float = 60.0  # returns farther than this are ignored [m]
    min_valid_share: float = 0.02  # fewer valid pixels -> "no valid depth"
    # plane fit (Open3D segment_plane on a strided cloud, then least squares)
    fit_points: int = 4000  # target size of the strided fit cloud
    fit_smooth_px: int = 7  # box filter of the depth for the fit cloud (noise / 7) [px]
    distance_threshold_m: float = 0.05  # RANSAC inlier distance, smoothed cloud [m]
    ransac_n: int = 3
    num_iterations: int = 100
    probability: float = 0.9999  # RANSAC early stop once this confident
    seed: int = 0  # Open3D RNG seed, set before every fit (repeatable frames)
    ransac_threads: int = 1  # Open3D threads for the fit: 1 = repeatable (0: Open3D's own)
    max_planes: int = 3  # planes extracted one after another when the first is not the road
    max_tilt_deg: float = 20.0  # road plane normal vs up (grade 10 % = 5.7 deg + attitude)
    center_window: float = 0.3  # side of the central window, fraction of image W and H
    center_accept_share: float = 0.5  # first plane accepted at once above this window share
    min_plane_share: float = 0.05  # a plane needs this share of the central window
    # mask
    surface_iters: int = 3  # growth fits of the along-road correction (0: a plain plane)
    surface_band_m: float = 0.02  # growth inliers: within this or band_sigmas smoothed sigmas
    band_m: float = 0.10  # coarse height band around the surface, per pixel [m]
    band_sigmas: float = 2.5  # ... or this many depth-noise sigmas, whichever is larger
    fine_band_m: float = 0.012  # smoothed height vs the road's local height [m]
    fine_sigmas: float = 2.5  # ... or this many sigmas of that smoothed height
    height_window_px: int = 9  # box filter of that smoothing (noise / window); 1 = no fine
    grow_iters: int = 12  # local-plane growth steps on a coarse grid (0 = global surface only)
    grow_grid_width: int = 80  # columns of that grid
    grow_window_m: float = 2.5  # local plane window [m]
    grow_seed_m: float = 3.0  # growth starts from the coarse road this near the centre [m]
    grow_band_m: float = 0.01  # growth band floor on the smoothed height [m]
    core_erode_m: float = 1.0  # coarse road minus this margin = core (no ground strip) [m]
    ref_window_m: float = 2.5  # window of the core's local plane [m]
    fine_grid_width: int = 160  # that plane is fitted on a grid of this many columns
    noise_sigma_coeff: float = 1.5e-4  # [1/m] stereo noise sigma = coeff * z^2 (6 cm at 20 m)
    normal_grid_width: int = 160  # normals on a grid of at most this many columns (speed)
    normal_window_px: int = 5  # box filter over in-band points before differencing [grid px]
    normal_step_px: int = 2  # neighbour offset of the differences [grid px]
    normal_max_angle_deg: float = 12.0  # local normal vs plane normal; 0 = no normal test
    morph_kernel_px: int = 5  # open then close, elliptic kernel
    max_hole_m2: float = 0.0  # fill holes in the road up to this size [m^2] (0: keep)
    min_inlier_share: float = 0.03  # road pixels / valid pixels below this -> too few
    max_inlier_share: float = 0.9  # above this the view is one surface: no road edges
    # edges
    trace_step_px: float = 16.0  # spacing of the coarse sections that trace the road [px]
    edge_step_px: float = 6.0  # spacing of the final cross sections along the road [px]
    tangent_halfwin: int = 3  # centre-chain neighbours each side for the local direction

    def __post_init__(self):
        if self.ransac_n < 3:
            raise ValueError(f"ransac_n must be >= 3, got {self.ransac_n}")
        if min(self.distance_threshold_m, self.band_m, self.fine_band_m) <= 0:
            raise ValueError("distance_threshold_m, band_m and fine_band_m must be positive")
        if not 0.0 < self.center_window <= 1.0:
            raise ValueError(f"center_window must be in (0, 1], got {self.center_window}")
        if min(self.normal_window_px, self.normal_step_px, self.normal_grid_width) < 1:
            raise ValueError("normal_window_px, normal_step_px, normal_grid_width must be >= 1")
        if self.edge_step_px <= 0 or self.trace_step_px <= 0:
            raise ValueError("edge_step_px and trace_step_px must be positive")


def _empty2() -> np.ndarray:
    return np.zeros((0, 2))


def _empty3() -> np.ndarray:
    return np.zeros((0, 3))


@dataclass
class RoadSegmentation:
    """One frame's road. Edge arrays are paired by index and ordered along the road.

    ``plane`` (a, b, c, d): a x + b y + c z + d = 0 in the camera frame, unit normal
    pointing to the camera side (d > 0 is the camera's height above the plane [m]).
    World fields are None when no ``T_world_cam`` was given. Left/right are as seen
    facing ``direction_*``, which points to the image top's half (the drone's forward).
    """

    ok: bool
    reason: str
    mask: np.ndarray  # (H, W) bool, road pixels
    height_above_plane: np.ndarray  # (H, W) float32 [m] above the road surface, NaN: no depth
    plane: tuple[float, float, float, float] | None = None
    surface: RoadSurface | None = None  # plane + along-road correction (edges lie on it)
    inlier_share: float = 0.0  # road pixels / valid pixels
    edges_px: tuple[np.ndarray, np.ndarray] = field(default_factory=lambda: (_empty2(), _empty2()))
    edges_cam: tuple[np.ndarray, np.ndarray] = field(default_factory=lambda: (_empty3(), _empty3()))
    center_px: np.ndarray = field(default_factory=_empty2)  # (M, 2) continuous (u, v)
    center_cam: np.ndarray = field(default_factory=_empty3)  # (M, 3) [m]
    direction_px: np.ndarray | None = None  # (2,) unit (du, dv)
    edges_world: tuple[np.ndarray, np.ndarray] | None = None  # (M, 3) each [m]
    center_world: np.ndarray | None = None  # (M, 3) [m]
    direction_world: np.ndarray | None = None  # (2,) unit xy
    T_world_cam: np.ndarray | None = None  # (4, 4) the pose the world fields used
    time_ms: float = 0.0

    @property
    def widths(self) -> np.ndarray:
        """(M,) road width of each cross section [m] (left-right distance)."""
        left, right = self.edges_cam
        return np.linalg.norm(left - right, axis=1)


def orient_plane(plane, up) -> np.ndarray:
    """Unit normal, sign chosen so that the camera (origin) is on the positive side."""
    p = np.asarray(plane, dtype=float)
    p = p / np.linalg.norm(p[:3])
    if p[3] < 0 or (p[3] == 0 and p[:3] @ up < 0):
        p = -p
    return p


def fit_plane_lsq(points: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Total least-squares plane (a, b, c, d) through points (N, 3), unit normal."""
    p = np.asarray(points, dtype=float)
    w = np.ones(len(p)) if weights is None else np.asarray(weights, dtype=float)
    c = (w[:, None] * p).sum(0) / w.sum()
    q = (p - c) * np.sqrt(w)[:, None]
    _, vecs = np.linalg.eigh(q.T @ q)  # ascending eigenvalues: smallest = normal
    n = vecs[:, 0]
    return np.array([n[0], n[1], n[2], -n @ c])


def ransac_plane(points: np.ndarray, config: RoadPlaneConfig) -> tuple[np.ndarray, np.ndarray]:
    """Open3D RANSAC on points (N, 3) -> (plane (4,), inlier indices). Seeded, repeatable.

    Open3D runs the RANSAC iterations in parallel and its threads draw from the one seeded
    generator in whatever order they run, so with more than one thread the same call can
    return different planes (4 different ones in 300 calls on a fixed cloud, measured).
    ``config.ransac_threads`` (default 1) caps Open3D's threads for this call only
    (``o3d.utility.set_max_threads``; restored after, so ray casting keeps all cores)."""
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    prev = o3d.utility.get_max_threads()
    if config.ransac_threads > 0:
        o3d.utility.set_max_threads(config.ransac_threads)
    try:
        o3d.utility.random.seed(config.seed)
        plane, inliers = pcd.segment_plane(
            distance_threshold=config.distance_threshold_m,
            ransac_n=config.ransac_n,
            num_iterations=config.num_iterations,
            probability=config.probability,
        )
    finally:
        if config.ransac_threads > 0:
            o3d.utility.set_max_threads(prev)
    return np.asarray(plane, dtype=float), np.asarray(inliers, dtype=np.int64)


def fit_plane(points: np.ndarray, config: RoadPlaneConfig = RoadPlaneConfig()) -> np.ndarray:
    """RANSAC, then least squares on the RANSAC inliers: plane (a, b, c, d), unit normal."""
    plane, inliers = ransac_plane(points, config)
    if len(inliers) >= 3:
        plane = fit_plane_lsq(np.asarray(points)[inliers])
    return plane / np.linalg.norm(plane[:3])


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of two 3-vectors (np.cross is slow for single vectors)."""
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


_SCALE = 0.1  # [1/m] basis scaling: keeps the normal equations well conditioned
# Correction terms a^i b^j (a along the road, b across) and their degree. No pure b^2, b^3:
# a road is level across, so a bank beside it cannot bend the surface up to it.
_TERMS = ((0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (3, 0), (2, 1), (1, 2))
_N_BY_DEGREE = {1: 3, 2: 5, 3: 8}  # number of leading terms up to each degree


def _basis(a: np.ndarray, b: np.ndarray, n_terms: int = len(_TERMS)) -> np.ndarray:
    """Correction basis (..., n_terms) of a^i b^j in scaled coordinates."""
    a, b = a * _SCALE, b * _SCALE
    pa, pb = [np.ones_like(a), a, a * a], [None, b, b * b]
    pa.append(pa[2] * a)
    cols = [pa[i] if j == 0 else pa[i] * pb[j] for i, j in _TERMS[:n_terms]]
    return np.stack(cols, -1)


@dataclass(frozen=True)
class RoadSurface:
    """Road surface in the camera frame: a plane plus a small correction along the road.

    height(p) = n . p + d - q(a, b) [m], with a = ea . p - a0 along the road, b = eb . p - b0
    across it, and q a cubic in a with terms a b, a^2 b, a b^2 (``_TERMS``). A graded bend
    is no plane: the road is level across while its height follows the arc, a helicoid,
    whose edges leave a plane by ~0.1-0.2 m within 10 m at 8 % grade and 12 m radius;
    a^2 is the vertical curvature, a b the twist (cross slope changing along the road).
    """

    plane: np.ndarray  # (4,) a, b, c, d: unit normal towards the camera
    ea: np.ndarray  # (3,) unit, in the plane, along the road
    eb: np.ndarray  # (3,) unit, n x ea
    origin: np.ndarray  # (2,) a0, b0 [m]
    coef: np.ndarray  # (len(_TERMS),) correction coefficients (scaled basis)

    @staticmethod
    def flat(plane: np.ndarray) -> RoadSurface:
        n = np.asarray(plane[:3], dtype=float)
        ea = _cross(n, np.array([1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0]))
        ea /= np.linalg.norm(ea)
        coef = np.zeros(len(_TERMS))
        return RoadSurface(np.asarray(plane, float), ea, _cross(n, ea), np.zeros(2), coef)

    def correction(self, p: np.ndarray) -> np.ndarray:
        """q at points (..., 3) [m]."""
        return _basis(p @ self.ea - self.origin[0], p @ self.eb - self.origin[1]) @ self.coef

    def height(self, p: np.ndarray) -> np.ndarray:
        """Height [m] of points (..., 3) above the surface (positive towards the camera)."""
        return p @ self.plane[:3] + self.plane[3] - self.correction(p)

    def height_image(self, rays: np.ndarray, z: np.ndarray, K: np.ndarray) -> np.ndarray:
        """Height (H, W) float32 of the pixel points z * ray (rays (H, W, 3) with z = 1)."""
        f32 = np.float32
        n = self.plane[:3]
        h = z * (rays[..., 0] * f32(n[0]) + rays[..., 1] * f32(n[1]) + f32(n[2]))
        h += f32(self.plane[3])
        if self.coef.any():
            h -= self.correction_image(K, *z.shape)
        return h

    def correction_image(self, K: np.ndarray, h: int, w: int, grid: int = 8) -> np.ndarray:
        """q (H, W) float32 where each pixel's ray meets the plane: smooth, so it is
        evaluated on a grid of every ``grid`` pixels and interpolated bilinearly."""
        hs, ws = -(-h // grid), -(-w // grid)
        uu, vv = np.meshgrid(np.arange(ws) * grid + grid / 2.0, np.arange(hs) * grid + grid / 2.0)
        rays = camera.pixel_to_camera(uu, vv, 1.0, K)  # (hs, ws, 3), z = 1
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -self.plane[3] / (rays @ self.plane[:3])
        t = np.where(np.isfinite(t) & (t > 0), t, 0.0)
        q = self.correction(rays * t[..., None]).astype(np.float32)  # (hs, ws)
        big = cv2.resize(q, (ws * grid, hs * grid), interpolation=cv2.INTER_LINEAR)
        return big[:h, :w]

    def intersect(self, rays: np.ndarray, iterations: int = 3) -> tuple[np.ndarray, np.ndarray]:
        """Points (M, 3) where rays (M, 3) (from the camera centre) meet the surface; ok (M,)."""
        n, d = self.plane[:3], self.plane[3]
        den = rays @ n
        ok = np.abs(den) > 1e-9
        t = np.zeros(len(rays))
        with np.errstate(divide="ignore", invalid="ignore"):
            for _ in range(iterations + 1):  # fixed point: n . (t r) + d = q(t r)
                q = self.correction(rays * t[:, None]) if t.any() else 0.0
                t = np.where(ok, (q - d) / np.where(ok, den, 1.0), 0.0)
        ok &= np.isfinite(t) & (t > 0)
        return rays * np.where(ok, t, 0.0)[:, None], ok


def _road_axes(pts: np.ndarray, w: np.ndarray, n: np.ndarray):
    """In-plane principal axes of points (N, 3), weights (N,) -> (ea, eb, origin, elongation)."""
    q = pts - np.outer(pts @ n, n)  # projections onto the plane through the camera
    mean = (w[:, None] * q).sum(0) / w.sum()
    qc = q - mean
    vals, vecs = np.linalg.eigh((qc * w[:, None]).T @ qc)  # ascending; vals[0] ~ 0 (normal)
    ea = vecs[:, 2] - (vecs[:, 2] @ n) * n
    ea /= np.linalg.norm(ea)
    eb = _cross(n, ea)
    return ea, eb, np.array([mean @ ea, mean @ eb]), float(vals[2] / max(vals[1], 1e-12))


def fit_surface(
    pts: np.ndarray,
    plane: np.ndarray,
    weights: list[np.ndarray],
    threshold: np.ndarray | None = None,
    min_elongation: float = 1.5,
    max_degree: int = 3,
    start_degree: int = 1,
) -> RoadSurface:
    """Grow a RoadSurface from ``plane`` over points (N, 3) (camera frame).

    One weighted least-squares fit per entry of ``weights`` (N,) each (e.g. widening around
    the image centre, times 1 / sigma^2), fit k (from 0) of degree min(k + start_degree,
    max_degree):
    inliers are the points within ``threshold`` (N,) [m] of the current surface (all
    points if None), so the surface grows out along a curved, graded road. The along-road
    axis ea is the principal direction of the inliers; while they are not elongated
    (eigenvalue ratio < ``min_elongation``) the road's direction is unknown and only the
    plane is corrected (with a wrong axis, a^2 and a b contain b^2 and would bend the
    surface into a shoulder).
    """
    surf = RoadSurface.flat(plane)
    n, d = surf.plane[:3], surf.plane[3]
    everything = threshold is None
    inl = np.ones(len(pts), bool) if everything else np.abs(surf.height(pts)) < threshold
    h0 = pts @ n + d
    for k, wgt in enumerate(weights):
        if inl.sum() < 20:
            break
        w = wgt[inl]
        ea, eb, origin, elongation = _road_axes(pts[inl], w, n)
        degree = 1 if elongation < min_elongation else min(k + start_degree, max_degree)
        m = _N_BY_DEGREE[degree]
        A = _basis(pts @ ea - origin[0], pts @ eb - origin[1], m)  # (N, m)
        Ai = A[inl]
        normal = (Ai * w[:, None]).T @ Ai  # (m, m) normal equations: much cheaper than lstsq
        coef = np.zeros(len(_TERMS))
        try:
            coef[:m] = np.linalg.solve(normal + 1e-9 * np.eye(m), (Ai * w[:, None]).T @ h0[inl])
        except np.linalg.LinAlgError:
            break
        surf = RoadSurface(surf.plane, ea, eb, origin, coef)
        if not everything:
            inl = np.abs(h0 - A @ coef[:m]) < threshold
    return surf


class RoadPlaneSegmenter:
    """``segment(depth, K, T_world_cam=None) -> RoadSegmentation``; see the module doc."""

    def __init__(self, config: RoadPlaneConfig = RoadPlaneConfig()):
        self.config = config
        self._rays_key = None
        self._rays = None  # (H, W, 3) float32 camera rays with z = 1 through pixel centres
        r = config.morph_kernel_px
        self._kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (r, r)) if r > 1 else None

    # ---------------------------------------------------------------- helpers
    def rays_for(self, K: np.ndarray, h: int, w: int) -> np.ndarray:
        """(H, W, 3) float32 camera rays with z = 1 through the pixel centres (cached)."""
        key = (h, w, K.tobytes())
        if key != self._rays_key:
            self._rays = camera.pixel_rays(K, w, h).astype(np.float32)
            self._rays_key = key
        return self._rays

    def _sigma(self, z):
        """Stereo depth noise sigma [m] at depth z [m] (sigma = noise_sigma_coeff * z^2)."""
        return self.config.noise_sigma_coeff * z * z

    def _road_mask(self, height, valid, z, zf, vf, rays, K, plane, surf) -> np.ndarray | None:
        """Coarse band -> growth with local planes -> normals -> fine band; each step keeps
        the connected part below the drone. None when no road is below the drone."""
        c = self.config
        sz = self._sigma(z).astype(np.float32)  # (H, W) per-pixel noise [m]
        band = np.maximum(np.float32(c.band_m), c.band_sigmas * sz)
        n32 = plane[:3].astype(np.float32)
        coarse = valid & (np.abs(height) < band)
        raw = coarse
        if c.normal_max_angle_deg > 0 and not c.grow_iters:
            raw = coarse & self._agree_full(rays, z, coarse, n32)
        mask = self._road_component(raw)
        if mask is not None and c.grow_iters > 0:
            # Local planes follow a hairpin's helicoid where the global surface cannot.
            grown = self._grow(mask, surf, rays, zf, vf, K)
            if grown is not None:
                local_ref, reach = grown
                coarse = valid & reach & (np.abs(height - local_ref) < band)
                raw = coarse
                if c.normal_max_angle_deg > 0:
                    raw = coarse & self._agree_full(rays, z, coarse, n32)
                mask = self._road_component(raw)
        if mask is not None and c.height_window_px > 1:
            fine = self._fine_band(height, sz, raw, mask, float(median(z[mask])), K)
            mask = self._road_component(raw & fine)
        if mask is not None and c.max_hole_m2 > 0:
            px_per_m = K[0, 0] / max(float(median(z[mask])), 1e-3)
            mask = _fill_holes(mask, c.max_hole_m2 * px_per_m**2)
        return mask

    def _refit(self, mask, plane, surf, height, pts, noise_w, stride, sub, rays, z, K, up):
        """Plane and cubic surface by least squares on the fit-cloud points in ``mask``;
        returns (plane, surface, height image), unchanged if the mask holds too few."""
        m_sub = mask[::stride, ::stride][sub]
        if m_sub.sum() < 20:
            return plane, surf, height
        w_road = noise_w[m_sub]
        plane = orient_plane(fit_plane_lsq(pts[m_sub], w_road), up)
        if self.config.surface_iters:
            surf = fit_surface(pts[m_sub], plane, [w_road], start_degree=3)
        else:
            surf = RoadSurface.flat(plane)
        return plane, surf, surf.height_image(rays, z, K)

    def _grow(self, mask, surf, rays, zf, vf, K):
        """Region growing with local planes on a coarse grid of the smoothed depth.

        Grid of ~``grow_grid_width`` columns (block means of the box-filtered depth:
        noise ~ sigma / fit_smooth_px); heights above ``surf``. From the coarse road
        within ``grow_seed_m`` of the image centre, each step fits a plane per grid pixel
        to the road so far within ``grow_window_m`` (box-filtered moments) and takes in the
        pixels within max(grow_band_m, band_sigmas smoothed sigmas) of it, connected to
        the road. Returns (reference height (H, W) float32 to subtract, reach (H, W)
        bool: grid cells of the grown road and their neighbours), or None.
        """
        c = self.config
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
            f32(c.grow_band_m), f32(c.band_sigmas / max(c.fit_smooth_px, 1)) * self._sigma(zg)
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
        feats = _plane_features(ag, bg, hgt)
        for _ in range(c.grow_iters):
            ref, ok = _local_plane(road, ag, bg, hgt, k, features=feats)
            new = valid_g & ok & (np.abs(hgt - ref) < band)
            grown = self._road_component(new | road, clean=False)
            if grown is None or grown.sum() <= road.sum():
                break
            road = grown
        ref, ok = _local_plane(road, ag, bg, hgt, k, features=feats)
        ref = np.where(ok, ref, f32(0.0))
        reach = cv2.dilate(road.view(np.uint8), np.ones((3, 3), np.uint8))
        up_ref = cv2.resize(ref, (wg_n * g, hg_n * g), interpolation=cv2.INTER_LINEAR)[:H, :W]
        up_reach = np.repeat(np.repeat(reach, g, axis=0), g, axis=1)[:H, :W].view(bool)
        return up_ref, up_reach

    def _fine_band(self, height, sz, support, mask, z_med, K) -> np.ndarray:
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
        c = self.config
        f32 = np.float32
        win = c.height_window_px
        px_per_m = K[0, 0] / max(z_med, 1e-3)
        r_core = max(1, int(round(c.core_erode_m * px_per_m)))
        core = cv2.erode(mask.view(np.uint8), np.ones((2 * r_core + 1, 2 * r_core + 1), np.uint8))
        # Only the core's part below the drone: the erosion cuts thin bridges to flush
        # ground, which then has no core within reach and fails below.
        core = self._road_component(core.view(bool), clean=False)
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
        plane_g, mean_g, ok_g, spread = _local_plane(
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

    def _choose_plane(self, pts: np.ndarray, weight: np.ndarray, up: np.ndarray):
        """The road plane of the fit cloud pts (N, 3), camera frame.

        Candidates: RANSAC on the central points (weight > 0.6), then planes extracted one
        after another from the whole cloud. Among the level ones (tilt <= max_tilt_deg)
        the one with most support near the image centre wins (weight: Gaussian of the
        pixel's distance from the centre). Returns (plane (4,) or None, support share).
        """
        c = self.config
        cos_tilt = math.cos(math.radians(c.max_tilt_deg))
        wsum = float(weight.sum())
        best, best_share = None, 0.0

        def consider(plane):
            nonlocal best, best_share
            plane = orient_plane(plane, up)
            if plane[:3] @ up < cos_tilt:
                return 0.0
            near = np.abs(pts @ plane[:3] + plane[3]) < c.distance_threshold_m
            share = float(weight[near].sum()) / wsum
            if share > best_share:
                best, best_share = plane, share
            return share

        central = weight > 0.6
        if central.sum() >= 100:
            plane, inl = ransac_plane(pts[central], c)
            if len(inl) >= c.ransac_n and consider(plane) >= c.center_accept_share:
                return self._refine(pts, best, up), best_share
        remaining = np.arange(len(pts))
        for _ in range(c.max_planes):
            if len(remaining) < 50:
                break
            plane, inl = ransac_plane(pts[remaining], c)
            if len(inl) < c.ransac_n:
                break
            if consider(plane) >= c.center_accept_share:
                break
            remaining = np.delete(remaining, inl)
        if best is None or best_share < c.min_plane_share:
            return None, best_share
        return self._refine(pts, best, up), best_share

    def _refine(self, pts, plane, up):
        """Least squares on the plane's inliers, weighted by the stereo noise (1 / z^4)."""
        inl = np.abs(pts @ plane[:3] + plane[3]) < self.config.distance_threshold_m
        if inl.sum() < 3:
            return plane
        z = pts[inl, 2]
        return orient_plane(fit_plane_lsq(pts[inl], 1.0 / np.maximum(z, 1.0) ** 4), up)

    def _normals_agree(self, P: np.ndarray, inband: np.ndarray, n: np.ndarray) -> np.ndarray:
        """(h, w) bool: local surface normal within normal_max_angle_deg of the plane's n.

        P (h, w, 3) camera points, inband (h, w) bool. Points are box-filtered over in-band
        pixels only (normalised convolution), so a bank outside the band does not tilt the
        road's normals next to it; the normal is the cross product of the central
        differences ``normal_step_px`` apart along u and v.
        """
        c = self.config
        k, s = c.normal_window_px, c.normal_step_px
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
        cos2 = np.float32(math.cos(math.radians(c.normal_max_angle_deg)) ** 2)
        agree = dot * dot >= cos2 * (nx * nx + ny * ny + nz * nz)
        return np.pad(agree, s, mode="edge")

    def _road_component(self, raw: np.ndarray, clean: bool = True) -> np.ndarray | None:
        """Open and close the raw mask, keep the connected part with most pixels in the
        central window (the road below the drone)."""
        c = self.config
        m = raw.view(np.uint8)
        if clean and self._kernel is not None:
            m = cv2.morphologyEx(m, cv2.MORPH_OPEN, self._kernel)
            m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, self._kernel)
        n_lab, labels = cv2.connectedComponents(m, connectivity=4)
        if n_lab < 2:
            return None
        h, w = m.shape
        ch, cw = max(1, int(h * c.center_window / 2)), max(1, int(w * c.center_window / 2))
        win = labels[h // 2 - ch : h // 2 + ch, w // 2 - cw : w // 2 + cw]
        counts = np.bincount(win.ravel(), minlength=n_lab)
        counts[0] = 0
        if counts.max() == 0:
            return None
        return labels == int(counts.argmax())

    def failed(self, reason, shape, t0, height=None, plane=None, share=0.0, T=None):
        """A RoadSegmentation with ``ok=False`` and ``reason`` (also for other segmenters
        sharing this one's geometry: perception/road_model.py)."""
        if height is None:
            height = np.full(shape, np.nan, np.float32)
        log.debug("road plane: %s", reason)
        return RoadSegmentation(
            ok=False,
            reason=reason,
            mask=np.zeros(shape, bool),
            height_above_plane=height,
            plane=None if plane is None else tuple(float(x) for x in plane),
            inlier_share=share,
            T_world_cam=T,
            time_ms=(time.perf_counter() - t0) * 1e3,
        )

    # ---------------------------------------------------------------- main
    def segment(self, depth, K, T_world_cam=None, sections: bool = True) -> RoadSegmentation:
        """Road of one depth frame (H, W) [m] (0 = no return) with intrinsics K (3, 3).

        ``T_world_cam`` (4, 4) is optional: it gives the world fields, and the true 'up'
        for the plane's tilt test (without it the camera's -z stands for up: nadir view).
        ``sections=False`` leaves out the cross sections (``add_edges``) and with them the
        no-edges test: mask, plane, surface and heights only.
        """
        t0 = time.perf_counter()
        c = self.config
        depth = np.asarray(depth, dtype=np.float32)
        if depth.ndim != 2:
            raise ValueError(f"depth must be (H, W), got shape {depth.shape}")
        K = np.asarray(K, dtype=float).reshape(3, 3)
        T = None if T_world_cam is None else np.asarray(T_world_cam, dtype=float).reshape(4, 4)
        h, w = depth.shape
        with np.errstate(invalid="ignore"):
            valid = (depth > c.min_depth_m) & (depth < c.depth_trunc_m)  # NaN -> False
        n_valid = int(valid.sum())
        if n_valid < max(c.min_valid_share * h * w, 50):
            return self.failed(REASON_NO_DEPTH, (h, w), t0, T=T)
        z = np.where(valid, depth, np.float32(0.0))
        rays = self.rays_for(K, h, w)
        up = np.array([0.0, 0.0, -1.0]) if T is None else T[:3, :3].T @ np.array([0, 0, 1.0])

        # Strided fit cloud from the box-filtered depth (noise / fit_smooth_px): per pixel
        # the stereo noise (6 cm at 20 m) hides 10-20 cm kerbs from RANSAC and the growth.
        stride = max(1, int(round(math.sqrt(n_valid / c.fit_points))))
        zf, vf = z, valid
        if c.fit_smooth_px > 1:
            k = (c.fit_smooth_px, c.fit_smooth_px)
            cnt = cv2.blur(valid.astype(np.float32), k)
            zf = cv2.blur(z, k) / np.maximum(cnt, np.float32(1e-6))
            vf = valid & (cnt > 0.5)
        sub = vf[::stride, ::stride]
        vv, uu = np.nonzero(sub)
        pts = (rays[::stride, ::stride][sub] * zf[::stride, ::stride][sub][:, None]).astype(float)
        sig = c.center_window / 2.0
        du = (uu * stride + 0.5 - w / 2) / (w * sig)
        dv = (vv * stride + 0.5 - h / 2) / (h * sig)
        rho2 = du * du + dv * dv  # (distance from the centre / (window / 2))^2
        plane, window_share = self._choose_plane(pts, np.exp(-0.5 * rho2), up)
        if plane is None:
            return self.failed(REASON_NO_PLANE, (h, w), t0, T=T)

        # Plane -> road surface grown out from the centre (graded bends are no plane).
        sig_p = self._sigma(pts[:, 2]) / max(c.fit_smooth_px, 1)
        thr = np.maximum(c.surface_band_m, c.band_sigmas * sig_p)
        noise_w = 1.0 / np.maximum(sig_p, 1e-3) ** 2
        weights = [np.exp(-0.5 * rho2 / 4.0**k) * noise_w for k in range(c.surface_iters)]
        surf = fit_surface(pts, plane, weights, thr) if weights else RoadSurface.flat(plane)
        height = surf.height_image(rays, z, K)  # (H, W) [m] above the road surface
        mask = self._road_mask(height, valid, z, zf, vf, rays, K, plane, surf)
        share = 0.0 if mask is None else float(mask.sum()) / n_valid
        if mask is not None and share > c.max_inlier_share:  # a 7 m road in a 20 m view
            height[~valid] = np.nan
            seg = self.failed(REASON_NO_EDGES, (h, w), t0, height, plane, share, T=T)
            seg.mask = mask
            return seg
        if mask is None or share < c.min_inlier_share:
            height[~valid] = np.nan
            reason = REASON_NOT_BELOW if mask is None else REASON_TOO_FEW
            return self.failed(reason, (h, w), t0, height, plane, share, T=T)
        # Report plane and surface of the road pixels themselves.
        plane, surf, height = self._refit(mask, plane, surf, height, pts, noise_w, stride, sub,
                                          rays, z, K, up)  # fmt: skip
        height[~valid] = np.nan
        log.debug(
            "road plane %s, centre support %.2f, inlier share %.3f",
            np.round(plane, 4).tolist(),
            window_share,
            share,
        )
        seg = RoadSegmentation(
            ok=True,
            reason=REASON_OK,
            mask=mask,
            height_above_plane=height,
            plane=tuple(float(x) for x in plane),
            surface=surf,
            inlier_share=share,
            T_world_cam=T,
        )
        if sections:
            self.add_edges(seg, K, T)
        seg.time_ms = (time.perf_counter() - t0) * 1e3
        return seg

    def _agree_full(self, rays, z, inband, n) -> np.ndarray:
        """Normal test at full size, computed on a grid of at most normal_grid_width columns."""
        h, w = z.shape
        g = max(1, int(round(w / self.config.normal_grid_width)))
        zg, ig = z[::g, ::g], inband[::g, ::g]
        agree = self._normals_agree(rays[::g, ::g] * zg[..., None], ig, n)
        if g == 1:
            return agree
        return np.repeat(np.repeat(agree, g, axis=0), g, axis=1)[:h, :w]

    # ---------------------------------------------------------------- edges
    def add_edges(self, seg: RoadSegmentation, K: np.ndarray, T: np.ndarray | None) -> None:
        """Fill ``seg``'s edges, centre and direction from its mask and surface (in place):
        trace the mask's centre chain, cut it perpendicular, intersect the cuts' ends
        with the road surface, and move them to the world when ``T`` is given. A mask
        that gives no cross section makes ``seg`` not ok (``REASON_NO_EDGES``)."""
        self._add_edges(seg, K, T)
        if len(seg.center_px) == 0:
            seg.ok, seg.reason = False, REASON_NO_EDGES

    def _add_edges(self, seg: RoadSegmentation, K: np.ndarray, T: np.ndarray | None) -> None:
        c = self.config
        e1 = _principal_direction(seg.mask)
        if e1 is None:
            return
        seg.direction_px = e1
        chain, longest = _trace(seg.mask, e1, c.trace_step_px)
        if len(chain) == 0:
            return
        chain = _extend(_resample(chain, c.edge_step_px), c.trace_step_px, c.edge_step_px)
        reach = longest + 2 * c.trace_step_px  # cuts need not be longer than the runs [px]
        left_px, right_px = _cut_perpendicular(seg.mask, chain, e1, c.tangent_halfwin, reach)
        lc, ok_l = _on_surface(left_px, K, seg.surface)
        rc, ok_r = _on_surface(right_px, K, seg.surface)
        ok = ok_l & ok_r
        left_px, right_px, lc, rc = left_px[ok], right_px[ok], lc[ok], rc[ok]
        seg.edges_px = (left_px, right_px)
        seg.edges_cam = (lc, rc)
        seg.center_px = 0.5 * (left_px + right_px)
        seg.center_cam = 0.5 * (lc + rc)
        if T is None or len(lc) == 0:
            return
        lw, rw = camera.transform_points(T, lc), camera.transform_points(T, rc)
        seg.edges_world = (lw, rw)
        seg.center_world = 0.5 * (lw + rw)
        seg.direction_world = _chain_direction(seg.center_world[:, :2])


def _fill_holes(mask: np.ndarray, max_area_px: float) -> np.ndarray:
    """The mask with its small enclosed holes (not touching the image border) filled."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats((~mask).view(np.uint8), connectivity=4)
    h, w = mask.shape
    x, y, bw, bh, area = (stats[:, i] for i in range(5))
    inner = (x > 0) & (y > 0) & (x + bw < w) & (y + bh < h) & (area <= max_area_px)
    inner[0] = False  # label 0: the mask itself
    return mask | inner[labels]


def _plane_features(a, b, h) -> np.ndarray:
    """(h, w, 9) float32 [1, a, b, h, a a, b b, a b, a h, b h]: the per-pixel products whose
    box means are the moments of ``_local_plane`` (computed once for repeated fits)."""
    one = np.ones_like(a, dtype=np.float32)
    return np.dstack([one, a, b, h, a * a, b * b, a * b, a * h, b * h]).astype(np.float32)


def _local_plane(region, a, b, h, k, max_slope=0.3, with_mean=False, features=None):
    """Per pixel, the plane h ~ a, b fitted over ``region`` pixels in a k x k box (moments
    by box filters) and evaluated at the pixel: (reference (h, w) float32, ok (h, w));
    with ``with_mean`` also the window mean and the plane's extrapolation spread (per
    unit point noise) at the pixel. ``features``: ``_plane_features(a, b, h)``, when the
    same a, b, h are fitted over several regions (the region is 0/1, so the products
    are the same numbers either way)."""
    f32 = np.float32
    if features is None:
        features = _plane_features(a, b, h)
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


def _chain_direction(xy: np.ndarray) -> np.ndarray | None:
    """Unit principal direction of ordered points (M, 2), signed from first to last."""
    if len(xy) < 2:
        return None
    X = xy - xy.mean(0)
    _, vecs = np.linalg.eigh(X.T @ X)
    d = vecs[:, 1]
    return d if (xy[-1] - xy[0]) @ d >= 0 else -d


def _principal_direction(mask: np.ndarray) -> np.ndarray | None:
    """Unit (du, dv) of the mask's major axis (PCA of its pixels), pointing image-up."""
    vv, uu = np.nonzero(mask[::2, ::2])
    if len(uu) < 3:
        return None
    X = np.stack([uu, vv], 1).astype(float)
    X -= X.mean(0)
    _, vecs = np.linalg.eigh(X.T @ X)
    e1 = vecs[:, 1]
    if e1[1] > 0 or (e1[1] == 0 and e1[0] < 0):
        e1 = -e1
    return e1


def _remap(img: np.ndarray, pts: np.ndarray, interpolation: int) -> np.ndarray:
    """img sampled at continuous points (..., 2): pixel centres sit at (u + 0.5, v + 0.5)."""
    mx = np.ascontiguousarray(pts[..., 0] - 0.5, dtype=np.float32)
    my = np.ascontiguousarray(pts[..., 1] - 0.5, dtype=np.float32)
    return cv2.remap(img, mx, my, interpolation, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def _trace(mask: np.ndarray, e1: np.ndarray, step: float) -> np.ndarray:
    """Coarse centre chain (S, 2) [px] along +e1 of the road through the image centre.

    Sections perpendicular to e1 every ``step`` px; from the one through the centre the
    road is followed outwards, taking in each section the run that overlaps the previous
    one most, so that a second road arm in view (hairpin) is not jumped to.
    """
    h, w = mask.shape
    e2 = np.array([e1[1], -e1[0]])
    o = np.array([w / 2.0, h / 2.0])
    L = int(math.ceil(math.hypot(w, h) / 2.0)) + 1
    ns = int(L / step)
    t = np.arange(-ns, ns + 1) * step  # (S,) along e1 [px]
    r = np.arange(-L, L + 1, dtype=float)  # (R,) along e2 [px]
    pts = o + t[:, None, None] * e1 + r[None, :, None] * e2  # (S, R, 2)
    vals = _remap(mask.view(np.uint8), pts, cv2.INTER_NEAREST)  # (S, R)
    pad = np.zeros((len(t), len(r) + 2), np.int8)
    pad[:, 1:-1] = vals
    d = np.diff(pad, axis=1)
    rows, starts = np.nonzero(d == 1)
    ends = np.nonzero(d == -1)[1] - 1  # same row-major order as the starts
    bounds = np.searchsorted(rows, np.arange(len(t) + 1))

    k0, j0 = ns, L  # section through the centre, index of r = 0
    a, b = starts[bounds[k0] : bounds[k0 + 1]], ends[bounds[k0] : bounds[k0 + 1]]
    if len(a) == 0:
        return _empty2(), 0.0
    gap = np.where((a <= j0) & (j0 <= b), 0, np.minimum(np.abs(a - j0), np.abs(b - j0)))
    first = (int(a[gap.argmin()]), int(b[gap.argmin()]))
    chosen = {k0: first}
    for direction in (1, -1):
        prev, k = first, k0 + direction
        while 0 <= k < len(t):
            a, b = starts[bounds[k] : bounds[k + 1]], ends[bounds[k] : bounds[k + 1]]
            overlap = np.minimum(b, prev[1]) - np.maximum(a, prev[0]) + 1
            if len(a) == 0 or overlap.max() <= 0:
                break
            i = int(overlap.argmax())
            prev = chosen[k] = (int(a[i]), int(b[i]))
            k += direction
    ks = np.array(sorted(chosen))
    mid = np.array([(chosen[k][0] + chosen[k][1]) / 2.0 for k in ks]) - j0
    longest = max(chosen[k][1] - chosen[k][0] + 1 for k in ks)
    return o + t[ks, None] * e1 + mid[:, None] * e2, float(longest)


def _resample(chain: np.ndarray, step: float) -> np.ndarray:
    """Points every ``step`` px along a polyline (S, 2)."""
    if len(chain) < 2:
        return chain
    seg = np.linalg.norm(np.diff(chain, axis=0), axis=1)
    s = np.concatenate(([0.0], np.cumsum(seg)))
    q = np.arange(0.0, s[-1] + 1e-9, step)
    return np.stack([np.interp(q, s, chain[:, 0]), np.interp(q, s, chain[:, 1])], 1)


def _extend(chain: np.ndarray, length: float, step: float) -> np.ndarray:
    """Chain (S, 2) continued straight by ``length`` px at both ends (points ``step`` apart).

    The coarse trace stops up to one trace step short of where the road leaves the mask
    (a road end, the image border); cuts from the extra points that miss the road are
    dropped later.
    """
    if len(chain) < 2:
        return chain
    k = np.arange(1, int(math.ceil(length / step)) + 1)[:, None] * step
    i = min(3, len(chain) - 1)
    t0 = chain[0] - chain[i]
    t1 = chain[-1] - chain[-1 - i]
    t0, t1 = t0 / max(np.linalg.norm(t0), 1e-9), t1 / max(np.linalg.norm(t1), 1e-9)
    return np.concatenate([chain[0] + k[::-1] * t0, chain, chain[-1] + k * t1])


def _cut_perpendicular(mask, centres, e1, halfwin, reach=None):
    """Cut the mask perpendicular to the local chain direction at each centre (S, 2).

    Along each cut, the mask is sampled bilinearly (1 px steps) outwards both ways; the
    edge is where it crosses 0.5, linearly interpolated (sub-pixel for straight edges).
    Cuts whose edge is outside the image or that miss the road are dropped.
    Returns left, right (M, 2) [px], left as seen facing along the chain.
    """
    h, w = mask.shape
    n = len(centres)
    if n >= 2:
        idx = np.arange(n)
        tan = centres[np.minimum(idx + halfwin, n - 1)] - centres[np.maximum(idx - halfwin, 0)]
    else:
        tan = e1[None, :].copy()
    norm = np.linalg.norm(tan, axis=1)
    tan = np.where(norm[:, None] > 1e-9, tan / np.maximum(norm, 1e-9)[:, None], e1)
    left_n = np.stack([tan[:, 1], -tan[:, 0]], 1)  # (S, 2): image up -> left is -u
    R = int(math.hypot(w, h)) + 2 if reach is None else int(min(reach, math.hypot(w, h))) + 2
    r = np.arange(0, R, dtype=float)
    mf = mask.astype(np.float32)
    rows = np.arange(n)
    out = []
    for sign in (1.0, -1.0):
        pts = centres[:, None, :] + sign * r[None, :, None] * left_n[:, None, :]  # (S, R, 2)
        vals = _remap(mf, pts, cv2.INTER_LINEAR)  # (S, R) in [0, 1]
        road = vals >= 0.5
        j = np.argmin(road, axis=1)  # first sample off the road (0: centre off the road)
        pj = pts[rows, j]
        inside = (pj[:, 0] >= 0) & (pj[:, 0] < w) & (pj[:, 1] >= 0) & (pj[:, 1] < h)
        good = (j > 0) & inside & road[rows, j - 1]
        v0, v1 = vals[rows, j - 1], vals[rows, j]
        frac = np.clip((v0 - 0.5) / np.maximum(v0 - v1, 1e-6), 0.0, 1.0)
        edge = (j - 1) + frac  # [px] from the centre
        out.append((centres + sign * edge[:, None] * left_n, good))
    (left, gl), (right, gr) = out
    good = gl & gr
    return left[good], right[good]


def _on_surface(px: np.ndarray, K: np.ndarray, surface: RoadSurface):
    """Continuous pixels (M, 2) -> camera points (M, 3) on the road surface, valid (M,)."""
    return surface.intersect(camera.pixel_to_camera(px[:, 0], px[:, 1], 1.0, K))


def bench(frames, config: RoadPlaneConfig = RoadPlaneConfig(), repeats: int = 1) -> dict:
    """Time ``segment`` on frames: objects with .depth, .K, .T_world_cam or tuples
    (depth, K[, T_world_cam]). Returns ms statistics, ok share and resolution."""
    seg = RoadPlaneSegmenter(config)
    items = []
    for f in frames:
        if isinstance(f, (tuple, list)):
            items.append((f[0], f[1], f[2] if len(f) > 2 else None))
        else:
            items.append((f.depth, f.K, getattr(f, "T_world_cam", None)))
    if not items:
        raise ValueError("bench needs at least one frame")
    seg.segment(*items[0])  # warm-up: ray cache, Open3D start-up
    times, oks = [], []
    for _ in range(max(1, repeats)):
        for depth, K, T in items:
            t0 = time.perf_counter()
            r = seg.segment(depth, K, T)
            times.append((time.perf_counter() - t0) * 1e3)
            oks.append(r.ok)
    ts = np.asarray(times)
    h, w = np.asarray(items[0][0]).shape
    return {
        "frames": len(items),
        "runs": len(ts),
        "resolution": f"{w}x{h}",
        "mean_ms": float(ts.mean()),
        "median_ms": float(np.median(ts)),
        "p95_ms": float(np.percentile(ts, 95)),
        "max_ms": float(ts.max()),
        "ok_share": float(np.mean(oks)),
    }
