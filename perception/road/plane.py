"""Road plane and road surface fitting in the camera frame (points (N, 3) [m]).

    from uavguide.perception.road.plane import fit_plane, fit_surface, RoadSurface
    plane = fit_plane(points)                       # (a, b, c, d), unit normal
    surf = fit_surface(points, plane, [weights])    # plane + along-road cubic correction
    surf.height(points)                             # (N,) [m] above the surface

- ``ransac_plane``: Open3D ``segment_plane``, seeded and single-threaded (repeatable).
- ``fit_plane_lsq``: weighted total least squares; ``orient_plane`` turns the normal to
  the camera's side.
- ``RoadSurface`` / ``fit_surface``: a graded bend is no plane (the road is level across
  while its height follows the arc, a helicoid), so the surface adds a cubic correction
  along the road, grown out from the image centre by widening weights.

The segmenters (``plane_segmenter.RoadPlaneSegmenter``, ``learned.RoadModelSegmenter``)
use these fits; the edges are back-projected onto the surface (``RoadSurface.intersect``).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from uavguide.perception import camera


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


def ransac_plane(
    points: np.ndarray,
    *,
    distance_threshold_m: float = 0.05,
    ransac_n: int = 3,
    num_iterations: int = 100,
    probability: float = 0.9999,
    seed: int = 0,
    threads: int = 1,
) -> tuple[np.ndarray, np.ndarray]:
    """Open3D RANSAC on points (N, 3) -> (plane (4,), inlier indices). Seeded, repeatable.

    The keywords are ``segment_plane``'s; ``seed`` is set before the fit. Open3D runs the
    RANSAC iterations in parallel and its threads draw from the one seeded generator in
    whatever order they run, so with more than one thread the same call can return
    different planes (4 different ones in 300 calls on a fixed cloud, measured).
    ``threads`` (default 1) caps Open3D's threads for this call only
    (``o3d.utility.set_max_threads``; restored after, so ray casting keeps all cores;
    0: Open3D's own)."""
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    prev = o3d.utility.get_max_threads()
    if threads > 0:
        o3d.utility.set_max_threads(threads)
    try:
        o3d.utility.random.seed(seed)
        plane, inliers = pcd.segment_plane(
            distance_threshold=distance_threshold_m,
            ransac_n=ransac_n,
            num_iterations=num_iterations,
            probability=probability,
        )
    finally:
        if threads > 0:
            o3d.utility.set_max_threads(prev)
    return np.asarray(plane, dtype=float), np.asarray(inliers, dtype=np.int64)


def fit_plane(points: np.ndarray, **ransac) -> np.ndarray:
    """RANSAC (``ransac_plane``'s keywords), then least squares on the RANSAC inliers:
    plane (a, b, c, d), unit normal."""
    plane, inliers = ransac_plane(points, **ransac)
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
