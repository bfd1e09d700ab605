"""Road segmentation from one depth image: road plane (Open3D RANSAC), mask, edges.

In summer the road and the ground look alike in RGB, so the mapping drone finds the road
in depth alone: the road is the locally flat, nearly level surface below the drone.

    from uavguide.perception.road.plane_segmenter import RoadPlaneConfig, RoadPlaneSegmenter
    seg = RoadPlaneSegmenter(RoadPlaneConfig()).segment(frame.depth, frame.K, frame.T_world_cam)
    if seg.ok:
        left, right = seg.edges_world     # (M, 3) each, world frame [m], paired by index
        seg.center_world                  # (M, 3) midpoints, ordered along seg.direction_world

``segment`` never raises on bad depth: a frame without a road (all depth invalid, a cliff
face, random depth, too few inliers) comes back with ``ok=False`` and a ``reason``
(``segmentation.RoadSegmentation``, ``REASON_*``).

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
   the surface, sigma = ``noise_sigma_coeff`` z^2 (5 cm at 18 m; the frame's own
   coefficient where its depth shows more than ``noise_margin`` times that,
   ``mask.frame_noise_coeff``), connected to the image centre. (b) Growth: on a grid of
   ``grow_grid_width`` columns of the smoothed depth, local planes (box-filtered moments,
   ``grow_window_m``) grow the road out from the centre; they follow a hairpin's
   helicoid, which no global surface does. The coarse band is re-taken against these
   local planes, with normals (cross product of neighbour differences of the back-
   projected points, smoothed over in-band pixels) agreeing with the plane's. (c) Fine
   band: the height smoothed over 9x9 pixels must agree to ~1.3 cm with the local height
   of the road's core (the coarse road less ``core_erode_m``): the local mean, or the
   local plane where the road is really sloped across the window. This cuts off the
   ground strip beside the road, a few cm lower, a step below one pixel's noise. Each
   step keeps the connected part below the drone.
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

import dataclasses
import logging
import math
import time
from dataclasses import dataclass

import cv2
import numpy as np

from uavguide.perception import camera

from ..numeric import median
from .edges import add_edges
from .mask import (
    depth_noise_sigma,
    fill_holes,
    fine_band,
    grow_road,
    noise_coeff_for,
    normals_agree,
    road_component,
    valid_depth,
)
from .plane import RoadSurface, fit_plane_lsq, fit_surface, orient_plane, ransac_plane
from .segmentation import (
    REASON_NO_DEPTH,
    REASON_NO_EDGES,
    REASON_NO_PLANE,
    REASON_NOT_BELOW,
    REASON_OK,
    REASON_TOO_FEW,
    RoadSegmentation,
    failed_segmentation,
)

log = logging.getLogger(__name__)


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
    # a frame whose depth shows more than this many times the spec's noise is segmented
    # with its own coefficient (``mask.frame_noise_coeff``); 0 = the spec always
    noise_margin: float = 1.25
    normal_grid_width: int = 160  # normals on a grid of at most this many columns (speed)
    normal_window_px: int = 5  # box filter over in-band points before differencing [grid px]
    normal_step_px: int = 2  # neighbour offset of the differences [grid px]
    normal_max_angle_deg: float = 12.0  # local normal vs plane normal; 0 = no normal test
    # ... or this many sigmas of the normals' own noise at the frame's depth noise, if
    # larger (1.4 deg a sigma at 17 m and the spec's noise; 7 deg at 5x it); 0 = never
    normal_sigmas: float = 3.0
    morph_kernel_px: int = 5  # open then close, elliptic kernel
    max_hole_m2: float = 0.0  # fill holes in the road up to this size [m^2] (0: keep)
    min_inlier_share: float = 0.03  # road pixels / valid pixels below this -> too few
    max_inlier_share: float = 0.9  # above this the view is one surface: no road edges
    # edges
    trace_step_px: float = 16.0  # spacing of the coarse sections that trace the road [px]
    edge_step_px: float = 6.0  # spacing of the final cross sections along the road [px]
    tangent_halfwin: int = 3  # centre-chain neighbours each side for the local direction
    # a cut is dropped where the mask's boundary meets it more than this far off square
    # (``edges.add_edges``; a cut into a road's end edge); 0 = no test. The map's sections
    # take it from ``MappingConfig.map_edge_max_angle_deg``
    edge_max_angle_deg: float = 0.0

    def __post_init__(self):
        if self.ransac_n < 3:
            raise ValueError(f"ransac_n must be >= 3, got {self.ransac_n}")
        if min(self.distance_threshold_m, self.band_m, self.fine_band_m) <= 0:
            raise ValueError("distance_threshold_m, band_m and fine_band_m must be positive")
        if not 0.0 < self.center_window <= 1.0:
            raise ValueError(f"center_window must be in (0, 1], got {self.center_window}")
        if min(self.normal_window_px, self.normal_step_px, self.normal_grid_width) < 1:
            raise ValueError("normal_window_px, normal_step_px, normal_grid_width must be >= 1")
        if not 0.0 <= self.edge_max_angle_deg < 90.0:
            a = self.edge_max_angle_deg
            raise ValueError(f"edge_max_angle_deg must be in [0, 90) deg, got {a}")
        if self.edge_step_px <= 0 or self.trace_step_px <= 0:
            raise ValueError("edge_step_px and trace_step_px must be positive")


class RoadPlaneSegmenter:
    """``segment(depth, K, T_world_cam=None) -> RoadSegmentation``; see the module doc."""

    def __init__(self, config: RoadPlaneConfig = RoadPlaneConfig()):
        self.config = config
        self._rays_key = None
        self._rays = None  # (H, W, 3) float32 camera rays with z = 1 through pixel centres
        r = config.morph_kernel_px
        self._kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (r, r)) if r > 1 else None

    def rays_for(self, K: np.ndarray, h: int, w: int) -> np.ndarray:
        """(H, W, 3) float32 camera rays with z = 1 through the pixel centres (cached)."""
        key = (h, w, K.tobytes())
        if key != self._rays_key:
            self._rays = camera.pixel_rays(K, w, h).astype(np.float32)
            self._rays_key = key
        return self._rays

    def _road_mask(self, height, valid, z, zf, vf, rays, K, plane, surf,
                   c: RoadPlaneConfig) -> np.ndarray | None:  # fmt: skip
        """Coarse band -> growth with local planes -> normals -> fine band; each step keeps
        the connected part below the drone (``c``: the frame's config). None when no road
        is below the drone."""
        sz = depth_noise_sigma(z, c.noise_sigma_coeff).astype(
            np.float32
        )  # (H, W) per-pixel noise [m]
        band = np.maximum(np.float32(c.band_m), c.band_sigmas * sz)
        n32 = plane[:3].astype(np.float32)
        coarse = valid & (np.abs(height) < band)
        raw = coarse
        if c.normal_max_angle_deg > 0 and not c.grow_iters:
            raw = coarse & self._agree_full(rays, z, coarse, n32, K, c)
        mask = road_component(raw, c.center_window, self._kernel)
        if mask is not None and c.grow_iters > 0:
            # Local planes follow a hairpin's helicoid where the global surface cannot.
            grown = grow_road(mask, surf, zf, vf, K, c)
            if grown is not None:
                local_ref, reach = grown
                coarse = valid & reach & (np.abs(height - local_ref) < band)
                raw = coarse
                if c.normal_max_angle_deg > 0:
                    raw = coarse & self._agree_full(rays, z, coarse, n32, K, c)
                mask = road_component(raw, c.center_window, self._kernel)
        if mask is not None and c.height_window_px > 1:
            fine = fine_band(height, sz, raw, mask, float(median(z[mask])), K, c)
            mask = road_component(raw & fine, c.center_window, self._kernel)
        if mask is not None and c.max_hole_m2 > 0:
            px_per_m = K[0, 0] / max(float(median(z[mask])), 1e-3)
            mask = fill_holes(mask, c.max_hole_m2 * px_per_m**2)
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
            plane, inl = self._ransac(pts[central])
            if len(inl) >= c.ransac_n and consider(plane) >= c.center_accept_share:
                return self._refine(pts, best, up), best_share
        remaining = np.arange(len(pts))
        for _ in range(c.max_planes):
            if len(remaining) < 50:
                break
            plane, inl = self._ransac(pts[remaining])
            if len(inl) < c.ransac_n:
                break
            if consider(plane) >= c.center_accept_share:
                break
            remaining = np.delete(remaining, inl)
        if best is None or best_share < c.min_plane_share:
            return None, best_share
        return self._refine(pts, best, up), best_share

    def _ransac(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``ransac_plane`` with this config's RANSAC knobs."""
        c = self.config
        return ransac_plane(
            pts,
            distance_threshold_m=c.distance_threshold_m,
            ransac_n=c.ransac_n,
            num_iterations=c.num_iterations,
            probability=c.probability,
            seed=c.seed,
            threads=c.ransac_threads,
        )

    def _refine(self, pts, plane, up):
        """Least squares on the plane's inliers, weighted by the stereo noise (1 / z^4)."""
        inl = np.abs(pts @ plane[:3] + plane[3]) < self.config.distance_threshold_m
        if inl.sum() < 3:
            return plane
        z = pts[inl, 2]
        return orient_plane(fit_plane_lsq(pts[inl], 1.0 / np.maximum(z, 1.0) ** 4), up)

    needs_rgb = False  # depth alone; ``segment`` takes and ignores ``rgb`` like the learned one

    def segment(self, depth, K, T_world_cam=None, sections: bool = True,
                rgb=None) -> RoadSegmentation:  # fmt: skip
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
        valid = valid_depth(depth, c)
        n_valid = int(valid.sum())
        if n_valid < max(c.min_valid_share * h * w, 50):
            return failed_segmentation(REASON_NO_DEPTH, (h, w), t0, T=T)
        z = np.where(valid, depth, np.float32(0.0))
        coeff = noise_coeff_for(z, valid, c.noise_sigma_coeff, c.noise_margin)
        if coeff != c.noise_sigma_coeff:  # noisier depth than the spec's: the frame's own
            c = dataclasses.replace(c, noise_sigma_coeff=coeff)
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
            return failed_segmentation(REASON_NO_PLANE, (h, w), t0, T=T)

        # Plane -> road surface grown out from the centre (graded bends are no plane).
        sig_p = depth_noise_sigma(pts[:, 2], c.noise_sigma_coeff) / max(c.fit_smooth_px, 1)
        thr = np.maximum(c.surface_band_m, c.band_sigmas * sig_p)
        noise_w = 1.0 / np.maximum(sig_p, 1e-3) ** 2
        weights = [np.exp(-0.5 * rho2 / 4.0**k) * noise_w for k in range(c.surface_iters)]
        surf = fit_surface(pts, plane, weights, thr) if weights else RoadSurface.flat(plane)
        height = surf.height_image(rays, z, K)  # (H, W) [m] above the road surface
        mask = self._road_mask(height, valid, z, zf, vf, rays, K, plane, surf, c)
        share = 0.0 if mask is None else float(mask.sum()) / n_valid
        if mask is not None and share > c.max_inlier_share:  # a 7 m road in a 20 m view
            height[~valid] = np.nan
            seg = failed_segmentation(REASON_NO_EDGES, (h, w), t0, height, plane, share, T=T)
            seg.mask = mask
            return seg
        if mask is None or share < c.min_inlier_share:
            height[~valid] = np.nan
            reason = REASON_NOT_BELOW if mask is None else REASON_TOO_FEW
            return failed_segmentation(reason, (h, w), t0, height, plane, share, T=T)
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
            add_edges(
                seg,
                K,
                T,
                trace_step_px=c.trace_step_px,
                edge_step_px=c.edge_step_px,
                tangent_halfwin=c.tangent_halfwin,
                edge_max_angle_deg=c.edge_max_angle_deg,
            )
        seg.time_ms = (time.perf_counter() - t0) * 1e3
        return seg

    def _agree_full(self, rays, z, inband, n, K, c: RoadPlaneConfig) -> np.ndarray:
        """Normal test at full size, computed on a grid of at most normal_grid_width columns
        (``c``: the frame's config), its angle ``normal_max_angle_deg`` or
        ``normal_sigmas`` times the normals' own noise, whichever is larger."""
        h, w = z.shape
        g = max(1, int(round(w / c.normal_grid_width)))
        zg, ig = z[::g, ::g], inband[::g, ::g]
        agree = normals_agree(
            rays[::g, ::g] * zg[..., None],
            ig,
            n,
            c.normal_window_px,
            c.normal_step_px,
            max(c.normal_max_angle_deg, self._normal_noise_deg(zg, ig, g, K, c)),
        )
        if g == 1:
            return agree
        return np.repeat(np.repeat(agree, g, axis=0), g, axis=1)[:h, :w]

    @staticmethod
    def _normal_noise_deg(zg, ig, g: int, K, c: RoadPlaneConfig) -> float:
        """``normal_sigmas`` x the noise [deg] of ``mask.normals_agree``'s normals at the
        band's median depth: a difference of two means of ``normal_window_px``^2 points
        (sqrt(2) sigma_z / window) across 2 ``normal_step_px`` grid steps (2 step g px,
        that many pixels' ground length)."""
        if c.normal_sigmas <= 0 or not ig.any():
            return 0.0
        z_med = float(median(zg[ig]))
        length = 2.0 * c.normal_step_px * g * z_med / float(K[0, 0])  # [m]
        sigma = math.sqrt(2.0) * depth_noise_sigma(z_med, c.noise_sigma_coeff) / c.normal_window_px
        return c.normal_sigmas * math.degrees(sigma / max(length, 1e-6))

    # ---------------------------------------------------------------- edges
