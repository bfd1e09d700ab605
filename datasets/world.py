"""Procedural mountain-road worlds: centre line, elevation, terrain heightfield, objects.

Generation (all seeded, vectorised numpy):

1. **Centre line** (``datasets/centerline.py``): the plan view from curvature segments
   (straights, bends, hairpins), the elevation from a smoothed grade.
2. **Terrain.** A regular heightfield (``terrain_res_m``) over the road's bounding box +
   ``terrain_margin_m``. Far from the road: a mountainside, i.e. a plane rising along the
   road's overall uphill direction plus a harmonic membrane pinned to the road (ground
   rises on the uphill side of every road part, falls on the other, and runs smoothly
   between parts). Near the road (distance to the centre line from a cKDTree): the road
   height (the world's sink, 0-8 cm, under the separate road mesh) on the road and a
   flat 0.8 m strip beside it, then a shoulder (bank, ditch or nearly flush, varying in
   stretches; ``datasets/road_side.py`` draws the sink and the shoulder mix per world),
   blended into the mountainside. On top: mountains away from the road, undulation and small bumps.
3. **Objects.** Trees (3-10 m) and rocks (0.5-2 m) on the terrain, at least
   ``object_clearance_m`` from the road edge.

Conventions: SI units, world x east, y north, z up, yaw CCW from +x in (-pi, pi].
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re
from dataclasses import dataclass

import numpy as np
from scipy import ndimage, sparse
from scipy.sparse.linalg import spsolve
from scipy.spatial import cKDTree

from uavguide.angles import wrap_angle
from uavguide.datasets.centerline import draw_road
from uavguide.datasets.meshes import (
    MeshPart,
    make_part,
    rock_footprint_radius,
    rocks_part,
    tree_footprint_radius,
    trees_part,
)
from uavguide.datasets.road_file import RoadPoints, given_centerline, read_road_file
from uavguide.datasets.road_side import Sides, draw_sides, near_road_height, road_side, smoothstep
from uavguide.rules import SEM_GROUND, SEM_ROAD

_MAX_TERRAIN_TRIANGLES = 2_300_000  # the terrain grid is coarsened beyond this


@dataclass(frozen=True)
class WorldConfig:
    """Parameters of a procedural world; every random draw comes from ``seed``."""

    seed: int = 0
    length_min_m: float = 400.0  # [m] road length is drawn uniformly in [min, max]
    length_max_m: float = 800.0  # [m]
    road_width_m: float = 7.0  # [m]
    min_radius_m: float = 5.0  # [m] no part of the centre line is tighter
    hairpin_radius_min_m: float = 5.0  # [m] hairpin radius range (clipped to >= min_radius_m)
    hairpin_radius_max_m: float = 12.0  # [m]
    hairpin_prob: float = 0.2  # probability a drawn segment is a hairpin
    bend_prob: float = 0.5  # probability a drawn segment is a bend (else a straight)
    transition_m: float = 4.0  # [m] box-filter width of the curvature ramps (applied twice)
    sample_spacing_m: float = 0.25  # [m] centre-line spacing
    clearance_margin_m: float = 6.0  # [m] extra gap between non-adjacent road parts
    contact_window_m: float = 40.0  # [m] parts further apart than this along the road
    max_grade: float = 0.10  # [-] max |dz/ds|
    descent_min_m: float = 15.0  # [m] total descent drawn uniformly in [min, max]
    descent_max_m: float = 45.0  # [m]
    terrain_res_m: float = 0.5  # [m] heightfield grid spacing
    terrain_margin_m: float = 40.0  # [m] terrain beyond the road's bounding box
    max_extent_m: float = 420.0  # [m] bound on the road's bounding-box side (triangle budget)
    mountain_height_m: float = 40.0  # [m] tallest hills/mountains above the road
    n_mountains: int = 10
    bump_amplitude_m: float = 0.06  # [m] std of the small ground bumps
    # The road's sides (``datasets/road_side.py``); None: drawn per world from the seed.
    road_sink_m: float | None = None  # [m] terrain under the road this far below its mesh
    flush_fraction: float | None = None  # share of shoulder stretches nearly flush
    bank_max_m: float | None = None  # [m] the tallest bank of a stretch
    ditch_max_m: float | None = None  # [m] the deepest ditch of a stretch
    n_trees: int = 350
    n_rocks: int = 250
    object_clearance_m: float = 1.5  # [m] objects keep this far from the road edge

    def __post_init__(self):
        def need(ok: bool, field: str, why: str):
            if not ok:
                raise ValueError(f"WorldConfig.{field}={getattr(self, field)!r}: {why}")

        need(self.road_width_m > 0, "road_width_m", "must be > 0")
        need(self.min_radius_m >= 1.0, "min_radius_m", "must be >= 1 m")
        need(
            self.min_radius_m > self.road_width_m / 2,
            "min_radius_m",
            f"must exceed half the road width ({self.road_width_m / 2} m) or the inner edge folds",
        )
        need(self.length_min_m >= 50.0, "length_min_m", "must be >= 50 m")
        need(self.length_max_m >= self.length_min_m, "length_max_m", "must be >= length_min_m")
        need(self.length_max_m <= 5000.0, "length_max_m", "must be <= 5000 m")
        need(self.hairpin_radius_max_m >= self.hairpin_radius_min_m, "hairpin_radius_max_m",
             "must be >= hairpin_radius_min_m")  # fmt: skip
        need(self.hairpin_radius_max_m >= self.min_radius_m, "hairpin_radius_max_m",
             "must be >= min_radius_m")  # fmt: skip
        need(0.0 <= self.hairpin_prob <= 1.0, "hairpin_prob", "must be in [0, 1]")
        need(0.0 <= self.bend_prob <= 1.0 - self.hairpin_prob, "bend_prob",
             "must be in [0, 1 - hairpin_prob]")  # fmt: skip
        need(self.transition_m >= 0.0, "transition_m", "must be >= 0")
        need(0.05 <= self.sample_spacing_m <= 0.5, "sample_spacing_m", "must be in [0.05, 0.5]")
        need(self.clearance_margin_m >= 0.0, "clearance_margin_m", "must be >= 0")
        need(self.contact_window_m > 0.0, "contact_window_m", "must be > 0")
        need(0.0 <= self.max_grade <= 0.3, "max_grade", "must be in [0, 0.3]")
        need(self.descent_min_m >= 0.0, "descent_min_m", "must be >= 0")
        need(self.descent_max_m >= self.descent_min_m, "descent_max_m", "must be >= descent_min_m")
        need(0.1 <= self.terrain_res_m <= 5.0, "terrain_res_m", "must be in [0.1, 5] m")
        need(self.terrain_margin_m >= 5.0, "terrain_margin_m", "must be >= 5 m")
        need(self.max_extent_m >= 100.0, "max_extent_m", "must be >= 100 m")
        need(self.mountain_height_m >= 0.0, "mountain_height_m", "must be >= 0")
        need(self.n_mountains >= 0, "n_mountains", "must be >= 0")
        need(self.bump_amplitude_m >= 0.0, "bump_amplitude_m", "must be >= 0")
        for name, lo, hi in (("road_sink_m", 0.0, 0.5), ("flush_fraction", 0.0, 1.0),
                             ("bank_max_m", 0.2, 5.0), ("ditch_max_m", 0.2, 5.0)):  # fmt: skip
            v = getattr(self, name)
            need(v is None or lo <= v <= hi, name, f"must be None (drawn) or in [{lo}, {hi}]")
        need(self.n_trees >= 0, "n_trees", "must be >= 0")
        need(self.n_rocks >= 0, "n_rocks", "must be >= 0")
        need(self.object_clearance_m >= 0.0, "object_clearance_m", "must be >= 0")


# Named worlds: fixed seeds picked by trying (see docs/WORLDS.md for their facts), and
# fixed sides: a 3 cm sink and the shoulder mix their maps and tests were measured on.
_FIXED_SIDES = {"road_sink_m": 0.03, "flush_fraction": 0.12, "bank_max_m": 1.0,
                "ditch_max_m": 0.8}  # fmt: skip
NAMED_WORLDS: dict[str, WorldConfig] = {
    "world1": WorldConfig(
        seed=5, length_min_m=550.0, length_max_m=550.0, hairpin_radius_min_m=7.0,
        hairpin_radius_max_m=12.0, descent_min_m=30.0, descent_max_m=30.0, **_FIXED_SIDES,
    ),
    "world2": WorldConfig(
        seed=19, length_min_m=600.0, length_max_m=600.0, hairpin_radius_min_m=6.0,
        hairpin_radius_max_m=10.0, descent_min_m=38.0, descent_max_m=38.0, **_FIXED_SIDES,
    ),
    "world3": WorldConfig(
        seed=13, length_min_m=700.0, length_max_m=700.0, hairpin_radius_min_m=5.0,
        hairpin_radius_max_m=6.0, hairpin_prob=0.3, bend_prob=0.45, descent_min_m=50.0,
        descent_max_m=50.0, **_FIXED_SIDES,
    ),
}  # fmt: skip


# ----------------------------------------------------------------------------- terrain
@dataclass
class _Terrain:
    x0: float  # [m] x of column 0
    y0: float  # [m] y of row 0
    res: float  # [m]
    z: np.ndarray  # (ny, nx) [m]


def _harmonic_fill(values: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Solve Laplace's equation on a grid (ny, nx): ``values`` where ``known``, harmonic
    (the smoothest membrane) elsewhere, zero-gradient at the grid's border."""
    ny, nx = values.shape
    n = ny * nx
    ids = np.arange(n).reshape(ny, nx)
    pairs = [(ids[:, :-1].ravel(), ids[:, 1:].ravel()), (ids[:-1, :].ravel(), ids[1:, :].ravel())]
    i = np.concatenate([p[0] for p in pairs] + [p[1] for p in pairs])
    j = np.concatenate([p[1] for p in pairs] + [p[0] for p in pairs])
    adj = sparse.csr_matrix((np.ones(len(i)), (i, j)), shape=(n, n))
    lap = sparse.diags(np.asarray(adj.sum(axis=1)).ravel()) - adj  # graph Laplacian
    k = known.ravel()
    free = ~k
    out = values.ravel().astype(float).copy()
    rhs = -lap[free][:, k] @ out[k]
    out[free] = spsolve(lap[free][:, free].tocsc(), rhs)
    return out.reshape(ny, nx)


def _natural_terrain(cfg, rng, centerline, tree, gx, gy, res):
    """Mountainside the road is cut into, on the fine grid (ny, nx) [m], and its uphill
    direction.

    The road's heights are explained as a tilted plane (slope ``k`` uphill along ``u``,
    the direction the road climbs overall) plus a residual r = z - k u.p. The residual is
    spread over the grid as a harmonic membrane pinned to the road (continuous, no seams
    between road parts, linear-like between parallel legs), and the plane added back: so
    the ground rises on the uphill side of every road part and falls on the other, and
    between two parts it runs smoothly from one to the other.
    """
    xy, z = centerline[:, :2], centerline[:, 2]
    fit, *_ = np.linalg.lstsq(np.column_stack([xy, np.ones(len(z))]), z, rcond=None)
    grad = fit[:2]
    if np.linalg.norm(grad) < 1e-6:
        ang = rng.uniform(0.0, 2.0 * np.pi)
        grad = np.array([np.cos(ang), np.sin(ang)])
    u = grad / np.linalg.norm(grad)  # uphill direction of the whole road
    k = rng.uniform(0.3, 0.6)  # [-] mountainside slope
    f = 8  # the membrane on an 8x coarser grid (~4 m): smooth, bilinear upsampling is enough
    h = f * res
    ncx, ncy = (len(gx) - 1) // f + 2, (len(gy) - 1) // f + 2
    hx, hy = np.meshgrid(gx[0] + h * np.arange(ncx), gy[0] + h * np.arange(ncy))
    d, i = tree.query(np.stack([hx.ravel(), hy.ravel()], -1))
    d, i = d.reshape(ncy, ncx), i.reshape(ncy, ncx)
    resid = z - k * (xy @ u)  # (n,) [m]
    known = d < 0.75 * h
    membrane = _harmonic_fill(np.where(known, resid[i], 0.0), known)
    rows = np.arange(len(gy))[:, None] / f + np.zeros((1, len(gx)))
    cols = np.arange(len(gx))[None, :] / f + np.zeros((len(gy), 1))
    fine = ndimage.map_coordinates(membrane, [rows, cols], order=1, mode="nearest")
    px, py = np.meshgrid(gx, gy)
    return fine + k * (u[0] * px + u[1] * py), u


def _build_terrain(cfg, sides: Sides, rng, centerline, heading, tree, ds) -> _Terrain:
    half = cfg.road_width_m / 2.0
    lo = centerline[:, :2].min(axis=0) - cfg.terrain_margin_m
    hi = centerline[:, :2].max(axis=0) + cfg.terrain_margin_m
    res = cfg.terrain_res_m
    cells = np.prod((hi - lo) / res)
    if 2.0 * cells > _MAX_TERRAIN_TRIANGLES:  # coarsen to stay in the triangle budget
        res = math.ceil(math.sqrt(2.0 * np.prod(hi - lo) / _MAX_TERRAIN_TRIANGLES) / 0.05) * 0.05
    nx = int(math.ceil((hi[0] - lo[0]) / res)) + 1
    ny = int(math.ceil((hi[1] - lo[1]) / res)) + 1
    gx = lo[0] + res * np.arange(nx)
    gy = lo[1] + res * np.arange(ny)
    px, py = np.meshgrid(gx, gy)  # (ny, nx)
    flat = res * 1.5 + 0.05  # [m] strip beside the edge at road height (no poke-through)
    rs = road_side(sides, cfg.road_width_m, rng, centerline, heading, ds, flat)
    natural, _uphill = _natural_terrain(cfg, rng, centerline, tree, gx, gy, res)

    # Nearest centre-line point: exact (cKDTree) near the road, where the shoulders are;
    # farther out a 4x coarser grid is enough (querying every cell would dominate the time).
    f = 4
    ncx, ncy = (nx - 1) // f + 2, (ny - 1) // f + 2
    cxg, cyg = np.meshgrid(gx[0] + f * res * np.arange(ncx), gy[0] + f * res * np.arange(ncy))
    d_c, i_c = tree.query(np.stack([cxg.ravel(), cyg.ravel()], -1))
    d_c, i_c = d_c.reshape(ncy, ncx), i_c.reshape(ncy, ncx)
    fine_rc = [np.arange(ny)[:, None] / f + 0.0 * px, np.arange(nx)[None, :] / f + 0.0 * px]
    dist = ndimage.map_coordinates(d_c, fine_rc, order=1, mode="nearest")
    idx = i_c[np.rint(fine_rc[0]).astype(int), np.rint(fine_rc[1]).astype(int)]
    blend_lo, blend_hi = 2.5, 10.5  # [m] beyond the flat strip: road-relative -> natural
    near = dist < half + flat + blend_hi + f * res  # interpolated distance errs < f * res
    d_n, i_n = tree.query(np.stack([px[near], py[near]], -1))
    dist[near], idx[near] = d_n, i_n
    base = natural.copy()
    base_n, e_n = near_road_height(rs, px[near], py[near], d_n, i_n)
    w_n = smoothstep((e_n - blend_lo) / (blend_hi - blend_lo))
    base[near] = (1.0 - w_n) * base_n + w_n * natural[near]
    e = dist - half - flat  # [m] distance beyond the flat strip

    # Where the nearest road part switches (the medial axis between two parts close
    # beside each other) the road-relative height can jump: blur it there.
    base_s = ndimage.gaussian_filter(base, sigma=2.0 / res, mode="nearest")
    jump = 3.0 / ds  # [samples] a seam: neighbours whose nearest points are > 3 m apart
    seam = np.zeros((ny, nx), dtype=bool)
    seam[:, 1:] |= np.abs(np.diff(idx, axis=1)) > jump
    seam[1:, :] |= np.abs(np.diff(idx, axis=0)) > jump
    seam &= e < blend_hi + 2.0
    to_seam = ndimage.distance_transform_edt(~seam) * res  # [m]
    w_s = (1.0 - smoothstep(to_seam / 5.0)) * smoothstep((e - 0.2) / 1.5)  # not on the road
    base = (1.0 - w_s) * base + w_s * base_s

    # Hills and mountains: Gaussian bumps centred away from the road, mostly uphill.
    far = smoothstep((e - 3.0) / 20.0)  # 0 near the road, 1 from ~24 m beyond the edge
    hills = np.zeros_like(base)
    cand = rng.uniform(lo, hi, size=(cfg.n_mountains * 6, 2))
    d_m, i_m = tree.query(cand)
    rc = [(cand[:, 1] - gy[0]) / res, (cand[:, 0] - gx[0]) / res]
    rise = ndimage.map_coordinates(natural, rc, order=1, mode="nearest") - centerline[i_m, 2]
    ok = (d_m > half + 25.0) & ((rise > 0.0) | (rng.random(len(cand)) < 0.25))
    chosen: list[np.ndarray] = []
    for m in cand[ok]:  # greedy: mountains at least 40 m apart, so they do not pile up
        if len(chosen) < cfg.n_mountains and all(np.hypot(*(m - q)) > 40.0 for q in chosen):
            chosen.append(m)
    for mx, my in chosen:
        amp = cfg.mountain_height_m * rng.uniform(0.5, 1.0)
        sig = rng.uniform(12.0, 30.0)  # [m]
        hills += amp * np.exp(-((px - mx) ** 2 + (py - my) ** 2) / (2.0 * sig**2))
    cap = 1.2 * cfg.mountain_height_m + 1e-6  # [m] overlapping flanks saturate softly
    hills = cap * np.tanh(hills / cap)

    # Medium undulation (~1 m at ~10 m scale, made on the coarse grid) and small bumps
    # (cm-dm at ~1 m scale).
    und_c = ndimage.gaussian_filter(rng.standard_normal((ncy, ncx)), 10.0 / (f * res))
    und = ndimage.map_coordinates(und_c / (und_c.std() + 1e-12), fine_rc, order=1)
    bumps = ndimage.gaussian_filter(rng.standard_normal((ny, nx)), 0.7 / res, mode="wrap")
    bumps *= cfg.bump_amplitude_m / (bumps.std() + 1e-12)
    z = base + far * (hills + und) + smoothstep(e / 1.5) * bumps

    # On the road and the flat strip: exactly the road height, sunk under the road mesh.
    road_z = centerline[idx, 2] - sides.road_sink_m
    z = np.where(e <= 0.0, road_z, z)
    return _Terrain(x0=float(gx[0]), y0=float(gy[0]), res=float(res), z=z.astype(np.float64))


def _terrain_mesh(t: _Terrain, rng: np.random.Generator) -> MeshPart:
    ny, nx = t.z.shape
    gx = t.x0 + t.res * np.arange(nx)
    gy = t.y0 + t.res * np.arange(ny)
    px, py = np.meshgrid(gx, gy)
    verts = np.stack([px.ravel(), py.ravel(), t.z.ravel()], -1)
    i = np.arange(ny - 1)[:, None] * nx + np.arange(nx - 1)[None, :]  # (ny-1, nx-1) corner
    a, b, c, d = i, i + 1, i + nx + 1, i + nx  # CCW seen from above
    tris = np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)]).reshape(-1, 3)
    # Summer ground: brown-green, about as bright as the road; steep cells more earthy.
    # Per cell: cos(slope) = 1 / sqrt(1 + |grad z|^2), shared by its two triangles.
    zc = t.z
    gx_ = np.diff(zc, axis=1)[:-1] + np.diff(zc, axis=1)[1:]  # (ny-1, nx-1) 2 x dz/dcol
    gy_ = np.diff(zc, axis=0)[:, :-1] + np.diff(zc, axis=0)[:, 1:]
    up = 1.0 / np.sqrt(1.0 + (gx_**2 + gy_**2) / (2.0 * t.res) ** 2)
    up = np.concatenate([up.ravel(), up.ravel()])  # (T,) in the order of `tris`
    green = np.array([0.40, 0.43, 0.28], dtype=np.float32)
    earth = np.array([0.45, 0.40, 0.31], dtype=np.float32)
    mix = np.clip((0.9 - up) / 0.3, 0.0, 1.0).astype(np.float32)[:, None]
    shade = rng.uniform(0.9, 1.1, size=(len(tris), 1)).astype(np.float32)
    alb = ((1.0 - mix) * green + mix * earth) * shade
    return make_part("terrain", verts, tris, SEM_GROUND, alb)


# ----------------------------------------------------------------------------- world
COVERED_MARGIN_M = 0.25  # [m] terrain triangles this far inside the road's edges are hidden


class World:
    """A generated mountain road with its terrain and objects (see module docstring)."""

    def __init__(self, config: WorldConfig = WorldConfig(), name: str | None = None,
                 road: RoadPoints | None = None):  # fmt: skip
        """A procedural road from ``config``, or the given ``road`` (a road file's points,
        ``datasets/road_file.py``) with the terrain and objects drawn around it."""
        self.config = config
        self.name = name if name is not None else f"seed:{config.seed}"
        self.source = road.path if road is not None else None  # the road file, if any
        rng = np.random.default_rng(config.seed)
        ds = config.sample_spacing_m
        if road is None:
            self.centerline, heading, kappa = draw_road(config, rng)  # (N, 3) [m], (N,), (N,)
        else:
            self.centerline, heading, kappa = given_centerline(road, config, rng)
        xy = self.centerline[:, :2]
        seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(seg)])  # (N,) [m]
        self._heading = heading  # (N,) unwrapped yaw [rad]
        self._kappa = kappa  # (N,) [1/m] design curvature
        self.road_width = float(config.road_width_m)
        self.length = float(self.s[-1])
        self._tree = cKDTree(xy)
        self.start_pose = self._pose_at(0)
        self.end_pose = self._pose_at(len(xy) - 1)
        self.sides = draw_sides(config)  # the sink and the shoulder mix
        self._terrain = _build_terrain(config, self.sides, rng, self.centerline, heading,
                                       self._tree, ds)  # fmt: skip
        self._objects_rng_state = rng.bit_generator.state
        self._meshes: list[MeshPart] | None = None
        # load_world caches worlds, so callers share these arrays: keep them read-only.
        for arr in (self.centerline, self.s, self._heading, self._kappa, self._terrain.z):
            arr.setflags(write=False)

    def _pose_at(self, i: int) -> tuple[float, float, float, float]:
        x, y, z = self.centerline[i]
        return float(x), float(y), float(z), float(wrap_angle(self._heading[i]))

    # ------------------------------------------------------------------ queries
    def road_point(self, s):
        """Centre-line point(s) at arc length ``s`` [m] (clipped to [0, length]):
        (x, y, z, yaw), each shaped like ``s``."""
        s_arr = np.clip(np.asarray(s, dtype=float), 0.0, self.length)
        x = np.interp(s_arr, self.s, self.centerline[:, 0])
        y = np.interp(s_arr, self.s, self.centerline[:, 1])
        z = np.interp(s_arr, self.s, self.centerline[:, 2])
        yaw = wrap_angle(np.interp(s_arr, self.s, self._heading))
        return x, y, z, yaw

    def _project(self, x, y):
        """Nearest point on the centre-line polyline: (s, lateral, dist, before, after)."""
        p = np.stack(np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float)), -1)
        shape = p.shape[:-1]
        p = p.reshape(-1, 2)
        n = len(self.s)
        _, nearest = self._tree.query(p, k=4)  # (M, 4) candidate vertices
        seg0 = np.clip(np.concatenate([nearest - 1, nearest], axis=1), 0, n - 2)  # (M, 8)
        a = self.centerline[seg0, :2]  # (M, 8, 2)
        b = self.centerline[seg0 + 1, :2]
        ab = b - a
        L2 = np.maximum((ab**2).sum(-1), 1e-12)
        t_raw = ((p[:, None] - a) * ab).sum(-1) / L2
        t = np.clip(t_raw, 0.0, 1.0)
        foot = a + t[..., None] * ab
        d2 = ((p[:, None] - foot) ** 2).sum(-1)
        best = np.argmin(d2, axis=1)
        rows = np.arange(len(p))
        sg, tb, abb = seg0[rows, best], t[rows, best], ab[rows, best]
        s = self.s[sg] + tb * np.sqrt(L2[rows, best])
        rel = p - foot[rows, best]
        tang = abb / np.sqrt(L2[rows, best])[:, None]
        lateral = tang[:, 0] * rel[:, 1] - tang[:, 1] * rel[:, 0]
        along = (rel * tang).sum(-1)
        before = (sg == 0) & (tb <= 0.0) & (along < -1e-9)
        after = (sg == n - 2) & (tb >= 1.0) & (along > 1e-9)
        dist = np.sqrt(d2[rows, best])
        return tuple(v.reshape(shape) for v in (s, lateral, dist, before, after))

    def project_to_road(self, x, y):
        """(s [m], lateral [m]) of the nearest centre-line point; lateral > 0 on the left."""
        s, lateral, _, _, _ = self._project(x, y)
        return s, lateral

    def is_on_road(self, x, y) -> np.ndarray:
        """True where (x, y) lies on the road surface (within half the width, between ends)."""
        _, _, dist, before, after = self._project(x, y)
        return (dist <= self.road_width / 2.0) & ~before & ~after

    def ground_height(self, x, y) -> np.ndarray:
        """Surface z [m] at (x, y): the road surface on the road, else bilinear terrain."""
        x_arr, y_arr = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
        t = self._terrain
        col = (x_arr - t.x0) / t.res
        row = (y_arr - t.y0) / t.res
        z = ndimage.map_coordinates(t.z, [row.ravel(), col.ravel()], order=1, mode="nearest")
        z = z.reshape(x_arr.shape)
        s, _, dist, before, after = self._project(x_arr, y_arr)
        on = (dist <= self.road_width / 2.0) & ~before & ~after
        road_z = np.interp(s, self.s, self.centerline[:, 2])
        return np.where(on, road_z, z)

    # ------------------------------------------------------------------ meshes
    def meshes(self) -> list[MeshPart]:
        """Static scene: terrain, road, trees, rocks (cached)."""
        if self._meshes is None:
            rng = np.random.default_rng()
            rng.bit_generator.state = self._objects_rng_state
            terrain = _terrain_mesh(self._terrain, rng)
            road = self._road_mesh(rng)
            self._meshes = [self._uncovered(terrain), road, *self._object_meshes(rng)]
        return self._meshes

    def _uncovered(self, terrain: MeshPart) -> MeshPart:
        """The terrain without the triangles the road covers: all three corners at least
        ``COVERED_MARGIN_M`` inside the road's edges, between its ends and at most 2 cm
        above its surface (the terrain there lies at the sink under it, +-1.25 cm where a
        0.5 m cell meets a 10 % grade). No ray from above can reach them (one would have
        to run that margin sideways inside the few-cm gap; on a flush road they would
        poke through the road in steps), and
        a ray over the road then meets one surface instead of two: 14 % less casting
        time for a window over the road (docs/BENCHMARKS.md)."""
        v = terrain.vertices.astype(float)
        half = self.road_width / 2.0 - COVERED_MARGIN_M
        # only vertices near a centre-line sample can be on the road (fast pre-filter)
        ds = float(np.max(np.diff(self.s)))
        near, _ = self._tree.query(v[:, :2], distance_upper_bound=half + ds)
        idx = np.flatnonzero(np.isfinite(near))
        s, _, dist, before, after = self._project(v[idx, 0], v[idx, 1])
        road_z = np.interp(s, self.s, self.centerline[:, 2])
        under = np.zeros(len(v), dtype=bool)
        under[idx] = (dist <= half) & ~before & ~after & (v[idx, 2] < road_z + 0.02)
        keep = ~under[terrain.triangles].all(axis=1)
        return dataclasses.replace(terrain, triangles=np.ascontiguousarray(terrain.triangles[keep]),
                                   albedo=np.ascontiguousarray(terrain.albedo[keep]))  # fmt: skip

    def _road_mesh(self, rng: np.random.Generator) -> MeshPart:
        half = self.road_width / 2.0
        normal = np.stack([-np.sin(self._heading), np.cos(self._heading)], -1)  # (N, 2) left
        c = self.centerline
        left = np.column_stack([c[:, :2] + half * normal, c[:, 2]])
        right = np.column_stack([c[:, :2] - half * normal, c[:, 2]])
        n = len(c)
        verts = np.concatenate([right, left])  # right i -> i, left i -> n + i
        i = np.arange(n - 1)
        tris = np.concatenate(
            [np.stack([i, i + 1, n + i + 1], -1), np.stack([i, n + i + 1, n + i], -1)]
        )  # CCW seen from above
        base = np.array([0.44, 0.41, 0.37])  # grey-brown gravel/asphalt
        alb = base * rng.uniform(0.93, 1.07, size=(len(tris), 1))
        return make_part("road", verts, tris, SEM_ROAD, alb)

    def _place_objects(self, rng, count: int, radius_of, size_lo: float, size_hi: float):
        """Sizes (K,) and base points (K, 3) off the road, footprint clear of the edge."""
        t = self._terrain
        ny, nx = t.z.shape
        lo = np.array([t.x0, t.y0])
        hi = lo + t.res * np.array([nx - 1, ny - 1])
        if self.source is None:
            pts = rng.uniform(lo + 2.0, hi - 2.0, size=(count * 4, 2))
        else:  # a road file's bounding box can be mostly far from its road: draw beside it
            s = rng.uniform(0.0, self.length, size=count * 4)
            x, y, _, yaw = self.road_point(s)
            off = rng.uniform(-1.0, 1.0, size=len(s)) * (self.road_width / 2.0 + 30.0)  # [m]
            pts = np.column_stack([x - np.sin(yaw) * off, y + np.cos(yaw) * off])
            pts = pts[np.all((pts >= lo + 2.0) & (pts <= hi - 2.0), axis=1)]
        sizes = rng.uniform(size_lo, size_hi, size=len(pts))
        dist, _ = self._tree.query(pts)
        edge = dist - self.road_width / 2.0  # [m] beyond the road edge (polyline vertices)
        need = self.config.object_clearance_m + radius_of(sizes) + 0.1
        # Prefer objects near the road (what the camera sees): keep those within ~30 m.
        ok = (edge >= need) & (edge < 30.0)
        pts, sizes = pts[ok][:count], sizes[ok][:count]
        z = self.ground_height(pts[:, 0], pts[:, 1])
        return sizes, np.column_stack([pts, z])

    def _object_meshes(self, rng: np.random.Generator) -> list[MeshPart]:
        h, bases = self._place_objects(rng, self.config.n_trees, tree_footprint_radius, 3.0, 10.0)
        sz, rocks = self._place_objects(rng, self.config.n_rocks, rock_footprint_radius, 0.5, 2.0)
        return [trees_part(bases, h, rng), rocks_part(rocks, sz, rng)]

    # ------------------------------------------------------------------ facts
    def curvature_radius(self, baseline_m: float = 1.0) -> np.ndarray:
        """Radius [m] of the circle through centre-line samples ``baseline_m`` apart (N - 2k,)."""
        k = max(1, int(round(baseline_m / self.config.sample_spacing_m)))
        p0, p1, p2 = (
            self.centerline[: -2 * k, :2],
            self.centerline[k:-k, :2],
            self.centerline[2 * k :, :2],
        )
        a = np.linalg.norm(p1 - p0, axis=1)
        b = np.linalg.norm(p2 - p1, axis=1)
        c = np.linalg.norm(p2 - p0, axis=1)
        cross = (p1 - p0)[:, 0] * (p2 - p0)[:, 1] - (p1 - p0)[:, 1] * (p2 - p0)[:, 0]
        return a * b * c / np.maximum(2.0 * np.abs(cross), 1e-12)

    def grade(self) -> np.ndarray:
        """dz/ds [-] between consecutive centre-line samples (N - 1,)."""
        return np.diff(self.centerline[:, 2]) / np.maximum(np.diff(self.s), 1e-12)

    def summary(self) -> dict:
        meshes = self.meshes()
        z = self.centerline[:, 2]
        return {
            "name": self.name,
            **({"source": self.source} if self.source is not None else {}),
            "seed": self.config.seed,
            "length_m": round(self.length, 2),
            # [m] a road without curves reports 10 km (JSON has no infinity)
            "min_radius_m": round(min(float(self.curvature_radius().min()), 1e4), 2),
            "elevation_range_m": round(float(z.max() - z.min()), 2),
            "descent_m": round(float(z[0] - z[-1]), 2),
            "road_width_m": self.road_width,
            "max_grade": round(float(np.abs(self.grade()).max()), 4),
            "n_triangles": int(sum(m.n_triangles for m in meshes)),
            "terrain_res_m": self._terrain.res,
            **self.sides.facts(),  # the sink and the shoulder mix
        }


def road_world(spec: str, name: str | None = None) -> World:
    """The world around a road file: ``spec`` is ``PATH`` or ``PATH?key=value&...`` with
    ``WorldConfig`` overrides (``seed`` draws the terrain and objects, default 0)."""
    from uavguide.config import apply_overrides  # config reads YAML: imported when needed

    path, _, query = spec.partition("?")
    overrides = [kv for kv in query.split("&") if kv]
    config = apply_overrides(WorldConfig(), overrides)
    return World(config, name=name or f"road:{spec}", road=read_road_file(path))


def check_world_name(name: str) -> None:
    """Raise ``ValueError`` now for a name ``load_world`` refuses: a command checks its
    worlds before it starts. A road file is read and its road built here (``load_world``
    caches the world); other worlds are not built."""
    if not (name in NAMED_WORLDS or re.fullmatch(r"seed:\d+", str(name))):
        load_world(name)


@functools.lru_cache(maxsize=8)
def load_world(name: str) -> World:
    """A named world ("world1", "world2", "world3"), "seed:N" with default settings, or
    "road:PATH" (see ``road_world``)."""
    if not isinstance(name, str):
        raise ValueError(f"world name must be a string, got {name!r}")
    if name in NAMED_WORLDS:
        return World(NAMED_WORLDS[name], name=name)
    if name.startswith("road:") and len(name) > 5:
        return road_world(name[5:], name=name)
    if name.startswith("seed:"):
        try:
            seed = int(name[5:])
        except ValueError:
            seed = -1
        if seed >= 0:
            return World(dataclasses.replace(WorldConfig(), seed=seed), name=name)
    valid = ", ".join(NAMED_WORLDS)
    raise ValueError(
        f"unknown world {name!r}: use one of {valid}, 'seed:N' (N >= 0 integer) "
        f"or 'road:PATH' (a CSV or GeoJSON road file)"
    )
