"""Road map from per-frame road observations: stitched, cleaned, smoothed centre line.

    from uavguide.perception.road.mapper import RoadMapper, MapperConfig
    from uavguide.perception.road.map_errors import centerline_errors
    from uavguide.perception.road.map_file import save_map, load_map
    mapper = RoadMapper(MapperConfig(), world="world1")
    for frame in flight:                                  # in flight order
        seg = segmenter.segment(frame.depth, frame.K, frame.T_world_cam)
        mapper.add(seg, frame.T_world_cam)                # or a camera.Pose of the drone
    road_map = mapper.build(start=takeoff_xy)             # RoadMap: centre line every 0.5 m
    save_map("runs/map/map.json", road_map)               # atomic JSON (docs/MAP.md)
    centerline_errors(road_map.centerline, world.centerline)   # scoring against the truth

``add`` takes a ``RoadSegmentation`` (``segmentation.py``: paired left/right edge
points in the camera frame) and the pose the frame was taken from; frames with
``ok=False`` are counted and skipped.

``build``:
1. Cross sections whose width (left-right distance) is implausible (outside
   [min_width_m, max_width_m], or off the median width by more than width_tolerance) are
   dropped: an edge cut short by a hole in the mask, or a cut along a bend. Where frames
   came with a second segmenter's sections (``add(fill=...)``), those stand in for the
   sections that did not find both edges (``map_fill.py``).
2. Ordering. Frames come in flight order, so the road is ordered along a *backbone*: per
   frame, the centre point nearest the drone's nadir (the road below the drone), kept only
   where it moves on consistently with the drone (not onto another arm of a hairpin),
   thinned to ``backbone_step_m``. Every centre point is projected onto the backbone, but
   only onto the part within ``window_m`` of its own frame's place on it: at a hairpin,
   parts of the road 10-20 m apart in space are far apart along the backbone, so pure
   nearest-neighbour chaining cannot mix them up. The projection gives each point an arc
   length s.
3. Fit. Points are binned along s (``bin_m``); bin medians (robust to outliers) are fitted
   by smoothing splines x(s), y(s), z(s) (scipy ``UnivariateSpline``, weights from the
   point noise sigma and the bin counts, smoothing = number of bins, i.e. residuals of
   the expected size); sigma is estimated from the residuals (median |r| / 0.6745) unless
   ``noise_sigma_m`` is set; points farther than ``residual_sigmas`` sigmas from the curve
   are dropped and the fit is repeated.
4. Ends. Near a road end the cuts come out too narrow (the mask's ragged end); the line is
   continued straight to the farthest such section (less ``end_margin_m``), then cut at
   the feet of ``build(start=..., end=...)`` where given (the drone's own take-off
   position above the road's start, where the flight ended).
5. Sampling. The line is resampled every ``spacing_m`` of xy arc length with a width per
   sample (running median of section widths) and the overall median width.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import UnivariateSpline
from scipy.ndimage import median_filter

from uavguide.perception import camera

from ..numeric import run_medians
from .end_edge import join_end_widths
from .map_file import RoadMap
from .map_fill import fill_frame
from .polyline import along, arc_lengths
from .polyline import foot as _foot

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MapperConfig:
    """Knobs of the map builder (lengths in metres)."""

    spacing_m: float = 0.5  # centre-line sample spacing along the road (xy arc length)
    bin_m: float = 0.5  # along-road bins whose medians the spline fits
    min_bin_points: int = 2  # bins with fewer points are left out of the fit
    min_width_m: float = 2.0  # sections narrower / wider than this are dropped outright
    max_width_m: float = 20.0
    width_tolerance_m: float = 0.8  # ... and those off the median width by more than
    width_tolerance_frac: float = 0.12  # max(tolerance_m, frac * median)
    max_nadir_offset_m: float = 10.0  # an anchor farther from the drone's nadir is not used
    anchor_jump_m: float = 3.0  # anchor offset from the nadir may change this much (median)
    backbone_step_m: float = 5.0  # backbone vertices at least this far apart (at 1 m the
    # backbone zigzags with the anchors' 0.2-0.4 m lateral noise and the line wiggles)
    window_m: float = 40.0  # points project onto the backbone within this of their frame
    max_backbone_distance_m: float = 4.0  # points farther from the backbone are dropped
    noise_sigma_m: float = 0.0  # centre-point noise; 0 = estimated from the residuals
    residual_sigmas: float = 3.5  # points off the curve by more than this many sigmas ...
    min_residual_m: float = 0.3  # ... (and more than this) are outliers
    outlier_iterations: int = 2
    width_window_m: float = 5.0  # running median of the widths along the road
    end_extend_m: float = 3.0  # at most this far straight on to narrow road seen at the ends
    end_margin_m: float = 0.5  # ... stopping this much short of the farthest such point
    # Near a known road end or start (``build(start=..., end=...)``) the cuts run into the
    # mask's rounded end and their midpoints drift sideways (0.3-1 m over the last ~2.5
    # m): the line's last ``end_taper_m`` before the end (first after the start) is
    # replaced by a circular arc continuing the ``end_fit_m`` next to it (heading and
    # curvature fitted there); 0 = off. 5 m, not 10: where a bend straightens out just
    # before the end, a 10 m fit carries the bend on (seeds 13, 18: 0.69 / 0.81 m off at
    # the last point; with 5 m 0.31 / 0.32 m).
    end_taper_m: float = 3.0
    end_fit_m: float = 5.0
    # with a measured end (``build(end_edge=...)``, the colour mask's end edge) the line's
    # last this many metres before it are a curve to it (``end_edge.join_end``)
    end_join_m: float = 6.0
    # Fill (``map_fill.py``; frames added with ``fill=``): sections off the median width by
    # more than ``fill_tol_m``, or whose midpoint lies more than ``fill_agree_m`` from the
    # fill's nearest, give way to the fill segmenter's farther than ``fill_gap_m`` from
    # the frame's sections that pass, and are dropped within ``fill_cover_m`` of the
    # fill's (the last two chosen on dev worlds, docs/ROAD.md "Fill").
    fill_tol_m: float = 0.4
    fill_gap_m: float = 1.0
    fill_agree_m: float = 0.15
    fill_cover_m: float = 3.0

    def __post_init__(self):
        for name in ("spacing_m", "bin_m", "backbone_step_m", "window_m"):
            if getattr(self, name) <= 0:
                raise ValueError(f"MapperConfig.{name} must be positive")
        if not 0 < self.min_width_m < self.max_width_m:
            raise ValueError("MapperConfig needs 0 < min_width_m < max_width_m")


@dataclass
class _Frame:
    index: int
    center: np.ndarray  # (M, 3) world [m]
    width: np.ndarray  # (M,) [m]
    nadir: np.ndarray  # (2,) drone camera xy [m]
    fill_center: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))
    fill_width: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))  # [m]


def _sections(seg):
    """The (left, right) camera-frame edges of a usable segmentation, else None."""
    if seg is None or not seg.ok or len(seg.edges_cam[0]) == 0:
        return None
    return seg.edges_cam


def _world_sections(edges, T: np.ndarray):
    """Midpoints (M, 3) and widths (M,) in the world of camera-frame edges (or None)."""
    if edges is None:
        return np.zeros((0, 3)), np.zeros(0)
    lw = camera.transform_points(T, edges[0])
    rw = camera.transform_points(T, edges[1])
    return 0.5 * (lw + rw), np.linalg.norm(lw - rw, axis=1)


def _as_T(pose_or_T) -> np.ndarray:
    if isinstance(pose_or_T, camera.Pose):
        return camera.world_from_camera(pose_or_T)
    T = np.asarray(pose_or_T, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"expected a camera.Pose or a (4, 4) T_world_cam, got shape {T.shape}")
    return T


class RoadMapper:
    """Accumulates road observations frame by frame (``add``), then ``build``s a RoadMap."""

    def __init__(self, config: MapperConfig = MapperConfig(), world: str = ""):
        self.config = config
        self.world = world
        self._frames: list[_Frame] = []
        self._next_index = 0
        self.n_skipped = 0  # frames without a usable road

    def with_config(self, config: MapperConfig) -> RoadMapper:
        """A mapper of the same frames under another ``config`` (the frames are shared)."""
        other = RoadMapper(config, self.world)
        other._frames, other._next_index = self._frames, self._next_index
        other.n_skipped = self.n_skipped
        return other

    @property
    def n_frames(self) -> int:
        return len(self._frames)

    @property
    def n_points(self) -> int:
        return sum(len(f.center) for f in self._frames)

    def add(self, segmentation, pose_or_T=None, frame_index: int | None = None,
            fill=None) -> int:  # fmt: skip
        """Add one frame's RoadSegmentation; returns the number of cross sections taken.

        ``pose_or_T``: the drone ``camera.Pose`` or the (4, 4) T_world_cam of the frame;
        None uses ``segmentation.T_world_cam``. Frame indices count up by themselves
        (frames must come in flight order); pass ``frame_index`` to number them yourself.
        ``fill``: another segmenter's RoadSegmentation of the same frame, whose sections
        stand in where this one's are off (``map_fill.py``); ``segmentation`` may
        then be None.
        """
        index = self._next_index if frame_index is None else int(frame_index)
        self._next_index = index + 1
        road = _sections(segmentation)
        more = _sections(fill)
        if road is None and more is None:
            self.n_skipped += 1
            return 0
        if pose_or_T is None:
            pose_or_T = next(s.T_world_cam for s in (segmentation, fill) if s is not None)
        if pose_or_T is None:
            raise ValueError("RoadMapper.add needs the frame's pose (no T_world_cam given)")
        T = _as_T(pose_or_T)
        center, width = _world_sections(road, T)
        fill_center, fill_width = _world_sections(more, T)
        self._frames.append(_Frame(index, center, width, T[:2, 3].copy(), fill_center, fill_width))
        return len(width)

    # ------------------------------------------------------------------ build
    def build(self, start=None, end=None, end_edge=None) -> RoadMap:
        """Stitch, clean and fit all observations (see the module docstring).

        ``end_edge``: (point xy, direction xy) of the road's end measured by its end edge
        (``end_edge.road_end``): the line is joined to it over its last ``end_join_m``.
        ``start`` / ``end``: optional xy [m] where the road is known to begin / end, e.g.
        the drone's position at take-off above the road's start (the drone's own pose,
        not ground truth). The line is cut at their feet on it, so ground beyond a road
        end that a frame took for road does not lengthen the map.
        """
        c = self.config
        if not self._frames:
            raise ValueError("RoadMapper.build: no road observations were added")
        frames = sorted(self._frames, key=lambda f: f.index)
        width_all = np.concatenate([f.width for f in frames])
        sane = (width_all >= c.min_width_m) & (width_all <= c.max_width_m)
        if sane.sum() < 10:
            raise ValueError(f"RoadMapper.build: only {int(sane.sum())} plausible sections")
        w_med = float(np.median(width_all[sane]))
        tol = max(c.width_tolerance_m, c.width_tolerance_frac * w_med)
        fill_all = np.concatenate([f.fill_width for f in frames])
        fill_all = fill_all[(fill_all >= c.min_width_m) & (fill_all <= c.max_width_m)]
        fill_med = float(np.median(fill_all)) if len(fill_all) else 0.0
        fill_tol = max(c.width_tolerance_m, c.width_tolerance_frac * fill_med)
        keep_frames, narrow_frames = [], []
        n_filled = 0
        for f in frames:
            k = np.abs(f.width - w_med) <= tol
            if len(fill_all):
                center, width, n = fill_frame(f.center, f.width, k, f.fill_center, f.fill_width,
                                              w_med, fill_med, fill_tol, c)  # fmt: skip
                n_filled += n
            else:
                center, width = f.center[k], f.width[k]
            keep_frames.append(_Frame(f.index, center, width, f.nadir))
            narrow = ~k & (f.width < w_med) & (f.width >= 0.5)
            narrow_frames.append(_Frame(f.index, f.center[narrow], f.width[narrow], f.nadir))
        has = [len(f.center) > 0 for f in keep_frames]
        keep_frames = [f for f, h in zip(keep_frames, has, strict=True) if h]
        narrow_frames = [f for f, h in zip(narrow_frames, has, strict=True) if h]
        n_width_rejected = int(len(width_all) + n_filled - sum(len(f.width) for f in keep_frames))

        bb, bb_s, frame_s = self._backbone(keep_frames)
        pts, wid, s = self._project(keep_frames, bb, bb_s, frame_s)
        narrow_pts, _, narrow_s = self._project(narrow_frames, bb, bb_s, frame_s)
        n_far = int(sum(len(f.center) for f in keep_frames) - len(pts))
        if len(pts) < 10:
            raise ValueError("RoadMapper.build: too few points near the backbone")
        order = np.argsort(s, kind="stable")
        pts, wid, s = pts[order], wid[order], s[order]

        keep = np.ones(len(pts), bool)
        sigma = c.noise_sigma_m if c.noise_sigma_m > 0 else 0.1
        for _ in range(max(1, c.outlier_iterations + 1)):
            curve = self._fit(pts[keep], s[keep], sigma)
            resid = np.linalg.norm(pts[:, :2] - curve(s)[:, :2], axis=1)  # (P,) xy [m]
            mad = float(np.median(resid[keep]))
            if c.noise_sigma_m <= 0:
                sigma = max(mad / 0.6745, 0.01)  # robust sigma: median |r| = 0.6745 sigma
            new_keep = resid <= max(c.min_residual_m, c.residual_sigmas * sigma)
            if np.array_equal(new_keep, keep):
                break
            keep = new_keep
        curve = self._fit(pts[keep], s[keep], sigma)
        centerline, s_out, s_param = self._resample(curve, s[keep])
        widths = self._widths(s[keep], wid[keep], s_param, w_med)
        centerline, widths, ext = self._extend_ends(
            centerline, widths, curve.s_range, narrow_pts, narrow_s, w_med
        )
        centerline, widths = _cut_ends(centerline, widths, start, end, c)
        if end_edge is not None:  # the line's last metres joined to the measured end
            centerline, widths = join_end_widths(centerline, widths, *end_edge[:2],
                                                 c.end_join_m)  # fmt: skip
        centerline, widths, s_out = _even(centerline, widths, c.spacing_m)
        width = float(np.median(wid[keep]))
        stats = {
            "n_frames": len(frames),
            "n_frames_skipped": self.n_skipped,
            "n_sections": int(len(width_all)),
            "n_width_rejected": n_width_rejected,
            "n_filled": n_filled,
            "n_far_rejected": n_far,
            "n_outliers": int((~keep).sum()),
            "noise_sigma_m": round(float(sigma), 4),
            "backbone_vertices": int(len(bb)),
            "end_extension_m": [round(float(e), 3) for e in ext],
        }
        log.info("road map: %.1f m, width %.2f m, %s", s_out[-1], width, stats)
        return RoadMap(
            centerline=centerline,
            s=s_out,
            width=width,
            widths=widths,
            world=self.world,
            settings={"mapper": dataclasses.asdict(c), "stats": stats},
        )

    def _backbone(self, frames: list[_Frame]):
        """Backbone polyline (B, 2), its arc length (B,), and every frame's s on it (F,)."""
        c = self.config
        anchors = np.full((len(frames), 2), np.nan)
        for i, f in enumerate(frames):
            d = np.linalg.norm(f.center[:, :2] - f.nadir, axis=1)
            j = int(np.argmin(d))
            if d[j] <= c.max_nadir_offset_m:
                anchors[i] = f.center[j, :2]
        nadir = np.array([f.nadir for f in frames])
        offset = anchors - nadir  # (F, 2) smooth along the flight unless an arm is mixed up
        good = np.isfinite(offset[:, 0])
        if good.sum() < 2:
            raise ValueError("RoadMapper.build: no frame sees the road below the drone")
        med = np.empty_like(offset)
        gi = np.nonzero(good)[0]
        for k in range(2):  # running median (5 good frames) of the offset
            med[:, k] = np.interp(
                np.arange(len(frames)), gi, median_filter(offset[gi, k], size=5, mode="nearest")
            )
        good &= np.linalg.norm(offset - med, axis=1) <= c.anchor_jump_m
        vertices, owner = [], []
        for i in np.nonzero(good)[0]:
            if not vertices or np.linalg.norm(anchors[i] - vertices[-1]) >= c.backbone_step_m:
                vertices.append(anchors[i])
                owner.append(i)
        if len(vertices) < 2:
            vertices.append(anchors[np.nonzero(good)[0][-1]] + 1e-3)
            owner.append(int(np.nonzero(good)[0][-1]))
        bb = np.array(vertices)
        bb_s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(bb, axis=0), axis=1))])
        # Every frame's place on the backbone: its own vertex, or interpolated by frame order.
        frame_s = np.interp(np.arange(len(frames)), np.array(owner, float), bb_s)
        return bb, bb_s, frame_s

    def _project(self, frames, bb, bb_s, frame_s):
        """Points, widths and backbone arc length s of every point (near its frame's part)."""
        c = self.config
        a, b = bb[:-1], bb[1:]  # (S, 2) segments
        ab = b - a
        len2 = np.maximum((ab**2).sum(1), 1e-12)
        seg_s = bb_s[:-1]
        pts_all, wid_all, s_all = [], [], []
        for f, sf in zip(frames, frame_s, strict=True):
            sel = np.nonzero((bb_s[1:] >= sf - c.window_m) & (seg_s <= sf + c.window_m))[0]
            if len(sel) == 0:
                continue
            p = f.center[:, :2]
            t = ((p[:, None, :] - a[sel][None]) * ab[sel][None]).sum(-1) / len2[sel][None]
            # (M, S') clipped to the segment, except beyond the backbone's two ends
            lo = np.where(sel == 0, -np.inf, 0.0)
            hi = np.where(sel == len(a) - 1, np.inf, 1.0)
            t = np.clip(t, lo[None], hi[None])
            foot = a[sel][None] + t[..., None] * ab[sel][None]
            d2 = ((p[:, None, :] - foot) ** 2).sum(-1)
            j = np.argmin(d2, axis=1)
            near = d2[np.arange(len(p)), j] <= c.max_backbone_distance_m**2
            rows = np.arange(len(p))[near]
            jj = j[near]
            s = seg_s[sel][jj] + t[rows, jj] * np.sqrt(len2[sel][jj])
            pts_all.append(f.center[near])
            wid_all.append(f.width[near])
            s_all.append(s)
        if not pts_all:
            return np.zeros((0, 3)), np.zeros(0), np.zeros(0)
        return np.concatenate(pts_all), np.concatenate(wid_all), np.concatenate(s_all)

    def _fit(self, pts: np.ndarray, s: np.ndarray, sigma: float):
        """Smoothing splines x(s), y(s), z(s) through bin medians; returns curve(s) -> (.., 3)."""
        c = self.config
        edges = np.floor((s - s[0]) / c.bin_m).astype(np.int64)
        starts = np.concatenate([[0], np.nonzero(np.diff(edges))[0] + 1])
        counts = np.diff(np.concatenate([starts, [len(s)]]))
        ok = counts >= c.min_bin_points
        if ok.sum() < 4:
            ok = counts >= 1
        bs = run_medians(s, starts, counts)[ok]
        bp = run_medians(pts, starts, counts)[ok]
        bw = np.sqrt(counts[ok].astype(float))
        # The median of n points has ~1.25 sigma / sqrt(n) noise: weights = 1 / that.
        wts = bw / (1.25 * sigma)
        splines = []
        for k in range(3):
            k_deg = min(3, len(bs) - 1)
            splines.append(UnivariateSpline(bs, bp[:, k], w=wts, k=k_deg, s=len(bs)))

        def curve(q):
            q = np.asarray(q, dtype=float)
            return np.stack([sp(q) for sp in splines], -1)

        # Out to the outermost points (a half bin beyond the outer medians).
        curve.s_range = (float(s[0]), float(s[-1]))
        return curve

    def _resample(self, curve, s_pts):
        """Curve samples every spacing_m of xy arc length: (N, 3), s (N,), parameter (N,)."""
        lo, hi = curve.s_range
        q = np.linspace(lo, hi, max(2, int(math.ceil((hi - lo) / 0.05)) + 1))
        dense = curve(q)
        arc = np.concatenate(
            [[0.0], np.cumsum(np.linalg.norm(np.diff(dense[:, :2], axis=0), axis=1))]
        )
        s_out = np.arange(0.0, arc[-1] + 1e-9, self.config.spacing_m)
        if arc[-1] - s_out[-1] > 1e-6:
            s_out = np.append(s_out, arc[-1])  # keep the observed end
        param = np.interp(s_out, arc, q)
        return curve(param), s_out, param

    def _extend_ends(self, centerline, widths, s_range, narrow_pts, narrow_s, w_med):
        """Continue the line straight to where the road was still seen at its two ends.

        Near a road end (or wherever the view of the road stops) the cuts run into the
        mask's ragged end and come out too narrow, so the width filter drops them; their
        centre points still lie on the road. The line is extended along its end tangent
        to the farthest such point (at most ``end_extend_m``) that lies within half a road
        width of that tangent, less ``end_margin_m``: at a road's end the mask takes in
        part of the flat ground strip around it. Returns the line, widths and the two
        extensions [m].
        """
        c = self.config
        step = c.spacing_m
        ext = [0.0, 0.0]
        if len(centerline) < 3 or len(narrow_pts) == 0 or c.end_extend_m <= 0:
            return centerline, widths, ext
        parts_line, parts_w = [centerline], [widths]
        for end in (0, 1):
            p0 = centerline[0] if end == 0 else centerline[-1]
            p1 = (
                centerline[min(10, len(centerline) - 1)]
                if end == 0
                else centerline[max(-11, -len(centerline))]
            )
            tan = p0[:2] - p1[:2]
            tan /= max(np.linalg.norm(tan), 1e-9)
            beyond = narrow_s < s_range[0] if end == 0 else narrow_s > s_range[1]
            rel = narrow_pts[beyond, :2] - p0[:2]
            along = rel @ tan
            lateral = np.abs(rel @ np.array([-tan[1], tan[0]]))
            ok = (along > 0) & (along <= c.end_extend_m) & (lateral <= w_med / 2)
            if not ok.any():
                continue
            ext[end] = max(0.0, float(along[ok].max()) - c.end_margin_m)
            if ext[end] <= 0:
                continue
            k = np.arange(1, int(ext[end] / step) + 1) * step
            if ext[end] - (k[-1] if len(k) else 0.0) > 1e-3:
                k = np.append(k, ext[end])
            dz = (p0[2] - p1[2]) / max(np.linalg.norm(p0[:2] - p1[:2]), 1e-9)
            new = np.column_stack([p0[:2] + k[:, None] * tan, p0[2] + dz * k])
            w_end = widths[0] if end == 0 else widths[-1]
            if end == 0:
                parts_line.insert(0, new[::-1])
                parts_w.insert(0, np.full(len(k), w_end))
            else:
                parts_line.append(new)
                parts_w.append(np.full(len(k), w_end))
        return np.concatenate(parts_line), np.concatenate(parts_w), ext

    def _widths(self, s_pts, wid, param, w_med):
        """Width per sample: running median of the section widths along s."""
        c = self.config
        if len(s_pts) == 0:
            return np.full(len(param), w_med)
        nbin = max(1, int(round(c.width_window_m / c.bin_m)))
        edges = np.floor((s_pts - s_pts[0]) / c.bin_m).astype(np.int64)
        grid = np.arange(edges.max() + 1)
        sums = np.bincount(edges, minlength=len(grid))
        med = np.full(len(grid), np.nan)
        starts = np.concatenate([[0], np.nonzero(np.diff(edges))[0] + 1])
        for st, n in zip(starts, np.diff(np.concatenate([starts, [len(edges)]])), strict=True):
            med[edges[st]] = np.median(wid[st : st + n])
        have = sums > 0
        filled = np.interp(grid, grid[have], med[have])
        smooth = median_filter(filled, size=nbin, mode="nearest")
        centres = s_pts[0] + (grid + 0.5) * c.bin_m
        return np.interp(param, centres, smooth)


def _even(line: np.ndarray, widths: np.ndarray, spacing: float):
    """Polyline (N, 3) resampled every ``spacing`` of xy arc length (the last step may be
    shorter), with its widths: (line, widths, s). The input is already dense and smooth
    (or straight where extended), so linear interpolation loses nothing that matters."""
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line[:, :2], axis=0), axis=1))])
    s = np.arange(0.0, arc[-1] + 1e-9, spacing)
    if arc[-1] - s[-1] > 1e-6:
        s = np.append(s, arc[-1])
    out = np.stack([np.interp(s, arc, line[:, k]) for k in range(3)], 1)
    return out, np.interp(s, arc, widths), s


def arc_end(line: np.ndarray, widths: np.ndarray, end, taper_m: float, fit_m: float):
    """The line (N, 3) with its last ``taper_m`` before the foot of ``end`` (xy) replaced
    by a circular arc: heading and curvature are a straight-line fit of the heading over
    the ``fit_m`` before, z continues its slope there. The arc runs on to where it passes
    ``end`` (also where the line stopped short of it).
    Lines too short for that are returned unchanged."""
    arc = arc_lengths(line)
    s_end = along(line, arc, end)
    s0 = s_end - taper_m
    if s0 < fit_m:
        return line, widths
    sel = (arc >= s0 - fit_m) & (arc <= s0)
    seg = np.diff(line[sel, :2], axis=0)
    s_mid = 0.5 * (arc[sel][1:] + arc[sel][:-1])
    theta = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
    if len(theta) < 3:
        return line, widths
    kappa, theta0 = np.polyfit(s_mid - s0, theta, 1)  # theta(s) = theta0 + kappa (s - s0)
    kappa = float(np.clip(kappa, -0.2, 0.2))  # [1/m] no tighter than a 5 m radius
    slope = np.polyfit(arc[sel] - s0, line[sel, 2], 1)[0]
    k0 = int(np.searchsorted(arc, s0, side="right"))  # points before the taper
    p0 = np.array([np.interp(s0, arc, line[:, k]) for k in range(3)])
    u = np.arange(0.05, s_end - s0 + 1.0 + 1e-9, 0.05)  # [m] along the arc, 1 m spare
    if abs(kappa) > 1e-6:
        dx = (np.sin(theta0 + kappa * u) - math.sin(theta0)) / kappa
        dy = (math.cos(theta0) - np.cos(theta0 + kappa * u)) / kappa
    else:
        dx, dy = u * math.cos(theta0), u * math.sin(theta0)
    new = np.column_stack([p0[0] + dx, p0[1] + dy, p0[2] + slope * u])
    w0 = float(np.interp(s0, arc, widths))
    out = np.vstack([line[:k0], p0[None], new])
    out_w = np.concatenate([widths[:k0], [w0], np.full(len(new), w0)])
    # Cut where the arc reaches the end: the later of the end's foot on the arc and its
    # along-road position on the line (s_end - s0). The end estimate lies on a straight
    # sight line from further back, so on a curving end it lies off to the outside, and a
    # point off to the outside of a curve has its foot too early: on world2 (an estimate
    # 1.8 m to the side) the foot on the arc alone put the map's end 1.1 m short.
    jf, ff = _foot(out[k0:], end)  # segment out[k0 + jf] (u = 0 at p0) -> out[k0 + jf + 1]
    u_a = 0.0 if jf == 0 else float(u[jf - 1])
    u_foot = u_a + ff * (float(u[jf]) - u_a)
    u_end = max(s_end - s0, u_foot)
    j = k0 + int(np.searchsorted(u, u_end, side="left"))  # out[k0] = p0 at u = 0
    j = min(max(j, k0), len(out) - 2)
    u_j = 0.0 if j == k0 else u[j - k0 - 1]
    u_next = u[j - k0]
    f = float(np.clip((u_end - u_j) / max(u_next - u_j, 1e-9), 0.0, 1.0))
    cut = out[j] + f * (out[j + 1] - out[j])
    return np.vstack([out[: j + 1], cut[None]]), np.concatenate([out_w[: j + 1], [w0]])


def _cut_ends(line, widths, start, end, c: MapperConfig):
    """The line cut at the known start and end: an end the arc (``arc_end``) handled is
    cut there already (at its along-road position, which is not always its foot);
    ``_trim`` cuts the others at their feet."""
    trim_start, trim_end = start, end
    if end is not None and c.end_taper_m > 0:
        arc, arc_w = arc_end(line, widths, end, c.end_taper_m, c.end_fit_m)
        if arc is not line:  # (the same object back: too short for an arc)
            line, widths, trim_end = arc, arc_w, None
    if start is not None and c.end_taper_m > 0:  # the same at the start, line reversed
        rev = line[::-1]
        arc, arc_w = arc_end(rev, widths[::-1], start, c.end_taper_m, c.end_fit_m)
        if arc is not rev:
            line, widths, trim_start = arc[::-1].copy(), arc_w[::-1].copy(), None
    if trim_start is not None or trim_end is not None:
        line, widths = _trim(line, widths, trim_start, trim_end)
    return line, widths


def _trim(line: np.ndarray, widths: np.ndarray, start, end):
    """Cut the line (N, 3) and widths (N,) at the feet of ``start`` and ``end`` (xy)."""
    if start is None and end is None or len(line) < 2:
        return line, widths
    i0, t0 = _foot(line, start) if start is not None else (0, 0.0)
    i1, t1 = _foot(line, end) if end is not None else (len(line) - 2, 1.0)
    if (i1, t1) <= (i0, t0):
        log.warning("road map: end lies before start on the line; not trimmed")
        return line, widths
    p0 = line[i0] + t0 * (line[i0 + 1] - line[i0])
    p1 = line[i1] + t1 * (line[i1 + 1] - line[i1])
    inner = line[i0 + 1 : i1 + 1]
    w_inner = widths[i0 + 1 : i1 + 1]
    new_line = np.vstack([p0, inner, p1])
    new_w = np.concatenate([[widths[i0]], w_inner, [widths[min(i1 + 1, len(widths) - 1)]]])
    keep = np.r_[True, np.linalg.norm(np.diff(new_line[:, :2], axis=0), axis=1) > 1e-6]
    return new_line[keep], new_w[keep]
