"""Map-relative localisation: the winter drone's depth registered to the summer terrain.

Frames. The drone believes its camera is at ``T_world_cam_est`` (GNSS/INS, its own day's
error); the summer terrain (``perception/terrain.py``) lies in the summer flight's own
estimated frame, the *map frame*. The offset (dx, dy, dz, dyaw) = map minus estimate moves
the estimate into the map: the corrected camera pose has position t_est + (dx, dy, dz) and
its rotation turned by dyaw about the vertical, so a point seen at p_est lands at
Rz(dyaw) (p_est - t_est) + t_est + d in the map (the turn is about the drone, so a
constant GNSS/INS bias is a constant offset and offsets compose by adding).

Registration (``register_frame``), method ``"heightmap"`` (the default; docs/LOCALISATION.md
has the measurements): the frame's returns, strided to ~``max_points``, are put in the
world with the estimate; a coarse search over (dx, dy) on a ``coarse_step_m`` grid within
``search_m`` scores each shift by the truncated mean absolute height difference to the
terrain (dz its median; a wide search keeps several of its minima, ``candidates``, and
the fit that leaves the least residual on the returns all of them see), then Gauss-Newton
on the heights, r_i = H(q_i) - (z_i + dz) with q_i the
shifted and turned point, refines all four with Huber weights (the car, a new snow bank),
and with ``tilt`` a small roll and pitch about the drone too, folded into the shift they
give the ground (``_fold_tilt``).
Method ``"icp"``: Open3D point-to-plane ICP of the same points against the terrain's cells
cropped around the drone, seeded with the coarse search; measured beside it.

A poor registration is refused with a reason, never an exception for data reasons: too few
points on known terrain, flat or featureless ground (the normal matrix does not pin down
dx, dy, dyaw), a poor fit (rmse, inlier share), an offset past the gate.

The offset's filter over time and the dead reckoning between registrations are
``perception/map_filter.py``.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from dataclasses import replace as _replace

import numpy as np

from uavguide.angles import wrap_angle
from uavguide.perception.terrain import TerrainMap, frame_points

log = logging.getLogger(__name__)

METHODS = ("heightmap", "icp")


@dataclass(frozen=True)
class LocaliserConfig:
    """Registration and filter knobs (units in the comments)."""

    method: str = "heightmap"  # "heightmap" (coarse search + Gauss-Newton) | "icp" (Open3D)
    max_points: int = 2500  # frame returns used, strided evenly over the image
    search_m: float = 3.0  # [m] coarse search half-width in x and y about the seed
    coarse_step_m: float = 0.5  # [m] coarse search step
    coarse_points: int = 600  # points scoring each coarse shift (a subset of max_points)
    unique_m: float = 1.0  # [m] a second minimum of the coarse surface is this far off at least
    # A wide search (a cold start, a restart) may hold several valleys: the best
    # ``candidates`` coarse minima within ``candidate_ratio`` of the best's cost, on all
    # points and on the points known at every shift, are each refined and the best fit
    # kept (``_best_fit``); 1: the best coarse shift alone. Minima lie ``unique_m`` apart,
    # so a warm search (0.5 m, a 3x3 grid) holds two only at opposite corners.
    candidates: int = 3
    candidate_ratio: float = 1.5
    iterations: int = 12  # Gauss-Newton / ICP iterations at most
    converged_m: float = 2e-3  # [m] a Gauss-Newton step below this (yaw: at 5 m) ends it
    huber_m: float = 0.15  # [m] Huber threshold of the distances to the terrain
    max_slope: float = 1.0  # [1/1] steeper terrain cells are left out of the fit
    inlier_m: float = 0.3  # [m] |residual| counted as an inlier (fitness)
    icp_distance_m: float = 1.0  # [m] ICP correspondence distance
    # Only returns whose search neighbourhood is all known terrain take part: against a
    # terrain that ends inside the frame (one other frame's, ``perception.flight_smoother``),
    # a shift that moves more returns onto known cells would otherwise score better and
    # bias the fit towards where the terrain is. Off: every return on known terrain at each
    # shift (the whole summer terrain, winter).
    overlap_only: bool = False
    # On a dated terrain (``TerrainMap.times``) only the returns on the summer pass under
    # the drone take part: where a switchback's other leg is in view, its ground was laid
    # with another stretch of the GNSS/INS error (``TerrainMap.same_pass``). Cells' times
    # run on smoothly along one pass (a map frame each ~0.3 s); two passes over one spot
    # are tens of seconds apart. 0: all returns.
    pass_gap_s: float = 5.0  # [s] a jump in the cells' times that starts another pass
    # The yaw is the offset's weakest part in a road corridor (the along-road shift and the
    # turn trade off), while the filter knows it well from the gyro: the height-map fit
    # takes the filter's yaw as a prior (``MapLocaliser.update``), weighed against the
    # heights with this variance of a height residual [m^2] (0.05 m, times 25 for
    # neighbouring points' correlation).
    yaw_prior: bool = True
    residual_var_m2: float = 0.0625
    # The height-map fit also solves a small roll and pitch about the drone (the INS's
    # tilt error: at 17 m, 0.3 deg shifts the ground by 9 cm), then folds them into the
    # shift they give the ground (``_fold_tilt``): the offset stays 4-dof. The filter
    # fits them only once it holds a fix and is not failing (``MapLocaliser.update``).
    tilt: bool = True
    min_points: int = 300  # returns on known terrain needed
    min_fitness: float = 0.6  # inlier share needed
    max_rmse_m: float = 0.25  # [m] inlier rmse allowed
    # Flat-ground test: the smallest eigenvalue of the normal matrix of (dx, dy, dyaw * L)
    # per point (L = 5 m turns a yaw into a lever-arm shift), i.e. the mean squared
    # terrain slope along the weakest direction; below it the offset is not observable.
    min_information: float = 2e-3  # [1/1] mean squared slope
    gate_m: float = 4.0  # [m] |(dx, dy)| of a single registration accepted at most
    gate_yaw_deg: float = 4.0  # [deg] |dyaw| accepted at most
    # filter: Gauss-Markov offset, the difference of two days' GNSS/INS biases
    tau_s: float = 60.0  # [s] correlation time of the GNSS/INS bias
    sigma_xy_m: float = 1.5  # [m] stationary sigma of dx, dy (two 1 m biases: sqrt 2)
    sigma_z_m: float = 2.0  # [m] of dz
    sigma_yaw_deg: float = 1.5  # [deg] of dyaw
    meas_floor_xy_m: float = 0.1  # [m] least sigma given a registration's dx, dy
    meas_floor_z_m: float = 0.05  # [m] of dz
    meas_floor_yaw_deg: float = 0.3  # [deg] of dyaw
    gate_chi2: float = 18.5  # Mahalanobis^2 gate, 4 dof (99.9 %)
    fail_streak: int = 8  # failed registrations in a row before the filter says so
    gate_widen: float = 4.0  # gate_chi2 multiplier while failing
    # fixes gated out in a row that agree with each other (innovations within
    # reset_spread_m of their mean, xy) restart the filter from the prior: the filter, not
    # they, is off (a wrong first fix at the road's start); 0 = never
    reset_after: int = 6
    reset_spread_m: float = 0.3  # [m]

    def __post_init__(self):
        def need(ok: bool, name: str, why: str):
            if not ok:
                raise ValueError(f"LocaliserConfig.{name} = {getattr(self, name)!r}: {why}")

        need(self.method in METHODS, "method", f"must be one of {METHODS}")
        ints = ("max_points", "coarse_points", "iterations", "min_points", "fail_streak",
                "candidates")  # fmt: skip
        for name in ints:
            need(int(getattr(self, name)) >= 1, name, "must be >= 1")
        for name in ("search_m", "huber_m", "inlier_m", "icp_distance_m", "max_rmse_m",
                     "gate_m", "gate_yaw_deg", "tau_s", "sigma_xy_m", "sigma_z_m",
                     "sigma_yaw_deg", "meas_floor_xy_m", "meas_floor_z_m",
                     "meas_floor_yaw_deg", "gate_chi2", "coarse_step_m", "converged_m",
                     "max_slope", "residual_var_m2", "unique_m", "candidate_ratio"):  # fmt: skip
            need(float(getattr(self, name)) > 0, name, "must be > 0")
        need(0.0 <= self.min_fitness <= 1.0, "min_fitness", "must be in [0, 1]")
        need(self.min_information >= 0, "min_information", "must be >= 0")
        need(self.pass_gap_s >= 0, "pass_gap_s", "must be >= 0 (0: all returns)")
        need(self.gate_widen >= 1, "gate_widen", "must be >= 1")
        need(int(self.reset_after) >= 0, "reset_after", "must be >= 0 (0: never)")
        need(self.reset_spread_m > 0, "reset_spread_m", "must be > 0")


@dataclass(frozen=True)
class Registration:
    """One frame's registration: ``offset`` = map minus estimate (module docstring)."""

    accepted: bool
    reason: str  # "ok" or why not
    offset: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # dx, dy, dz [m], dyaw [rad]
    rmse_m: float = float("nan")  # [m] inlier height residual rms
    n_points: int = 0  # returns on known terrain
    fitness: float = 0.0  # inlier share of those
    information: float = 0.0  # smallest normal-matrix eigenvalue (flat-ground test)
    covariance: np.ndarray | None = field(default=None, compare=False)  # (4, 4) offset cov
    time_ms: float = 0.0  # [ms] wall time of the call
    tilt: tuple[float, float] | None = None  # [rad] roll, pitch fitted and folded; None: not fitted
    # the coarse search's cost surface (truncated mean |dh| [m]): its best shift's cost and
    # the best other local minimum's at least ``unique_m`` away, and that minimum's
    # distance [m] (NaN: none in the search)
    coarse_cost: float = float("nan")
    second_cost: float = float("nan")
    second_m: float = float("nan")
    search_m: float = float("nan")  # [m] the coarse search's half-width


_LEVER_M = 5.0  # [m] a yaw's lever arm in the flat-ground test (about a frame's half-width)


def register_frame(depth: np.ndarray, K: np.ndarray, T_world_cam_est: np.ndarray,
                   terrain: TerrainMap, config: LocaliserConfig = LocaliserConfig(),
                   seed_offset=(0.0, 0.0, 0.0, 0.0), search_m: float | None = None,
                   yaw_sigma: float | None = None) -> Registration:  # fmt: skip
    """Registers one depth frame (z-depth [m], 0 = none) seen from ``T_world_cam_est`` to
    ``terrain``; the search starts at ``seed_offset`` (dx, dy, dz, dyaw), spans
    ``search_m`` [m] about it (None: ``config.search_m``), and the returned offset is the
    whole map-minus-estimate offset. ``yaw_sigma`` [rad]: the seed's yaw is a prior of
    that sigma in the height-map fit (None: none)."""
    t0 = time.perf_counter()
    if search_m is not None:
        config = _replace(config, search_m=float(search_m))
    T = np.asarray(T_world_cam_est, dtype=float)
    pts = frame_points(depth, K, T, config.max_points)
    reg = register_points(pts, T[:3, 3], terrain, config, seed_offset, yaw_sigma)
    return _with(reg, time_ms=1000.0 * (time.perf_counter() - t0), search_m=config.search_m)


def register_points(pts: np.ndarray, pivot: np.ndarray, terrain: TerrainMap,
                    config: LocaliserConfig = LocaliserConfig(),
                    seed_offset=(0.0, 0.0, 0.0, 0.0), yaw_sigma: float | None = None
                    ) -> Registration:  # fmt: skip
    """``register_frame`` for a frame's world points (N, 3) put there by the estimate
    already, turned about ``pivot`` (the camera's position): what the summer smoother
    registers its kept frames with (``perception.flight_smoother``)."""
    t0 = time.perf_counter()
    reg = _register_points(np.asarray(pts, float), np.asarray(pivot, float), terrain, config,
                           np.asarray(seed_offset, float), yaw_sigma)  # fmt: skip
    return _with(reg, time_ms=1000.0 * (time.perf_counter() - t0))


def offset_transform(T_world_cam: np.ndarray, offset) -> np.ndarray:
    """A camera (or body) 4x4 world transform moved by ``offset`` (dx, dy, dz, dyaw): turned
    by dyaw about the vertical through its own position, then shifted (the module
    docstring's convention, ``apply_offset`` for points)."""
    dx, dy, dz, dyaw = (float(v) for v in offset)
    c, s = math.cos(dyaw), math.sin(dyaw)
    T = np.array(T_world_cam, dtype=float)
    T[:3, :3] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ T[:3, :3]
    T[:3, 3] += (dx, dy, dz)
    return T


def _with(reg: Registration, **kw) -> Registration:
    return _replace(reg, **kw)


def _register_points(pts, pivot, terrain, cfg, seed, yaw_sigma=None) -> Registration:
    if len(pts) < cfg.min_points:
        return Registration(False, f"too few returns ({len(pts)} < {cfg.min_points})",
                            n_points=len(pts))  # fmt: skip
    # Crop the terrain to the frame's neighbourhood once: every lookup below is local.
    lo = pts[:, :2].min(axis=0) + seed[:2] - cfg.search_m - 1.0
    hi = pts[:, :2].max(axis=0) + seed[:2] + cfg.search_m + 1.0
    local = terrain.crop(lo[0], hi[0], lo[1], hi[1])
    if not local.known.any():
        return Registration(False, "no known terrain under the frame")
    if cfg.pass_gap_s > 0 and local.time_span() > cfg.pass_gap_s:  # else one pass in view
        q = apply_offset(pts, pivot, seed)
        pts = pts[local.same_pass(q[:, 0], q[:, 1], pivot[:2] + seed[:2], cfg.pass_gap_s)]
        if len(pts) < cfg.min_points:
            return Registration(False, f"too few returns on the summer pass under the drone "
                                f"({len(pts)} < {cfg.min_points})", n_points=len(pts))  # fmt: skip
    if cfg.overlap_only:
        pts = _inside_known(pts, pivot, local, seed, cfg.search_m + local.res_m)
        if len(pts) < cfg.min_points:
            return Registration(False, f"too few returns inside the known terrain ({len(pts)}"
                                f" < {cfg.min_points})", n_points=len(pts))  # fmt: skip
    found = _coarse_search(pts, pivot, local, cfg, seed)
    if found is None:
        return Registration(False, "too few returns on known terrain (coarse search)")
    starts, surface = found
    if cfg.method == "icp":
        regs = [_refine_icp(pts, pivot, local, cfg, x0) for x0 in starts]
    else:
        prior = None if yaw_sigma is None else (float(seed[3]), float(yaw_sigma))
        regs = [_refine_heightmap(pts, pivot, local, cfg, x0, prior) for x0 in starts]
    return _with(_best_fit(regs, pts, pivot, local, cfg), **surface)


def _best_fit(regs: list[Registration], pts, pivot, terrain, cfg) -> Registration:
    """Of the fits from several coarse minima, the accepted one whose offset leaves the
    least truncated mean |residual| on the points on known terrain under every fit (the
    same points for each, so more coverage does not score); the first if none is."""
    ok = [r for r in regs if r.accepted]
    if len(ok) < 2:
        return ok[0] if ok else regs[0]
    # the 4-dof offsets (a fitted tilt folded in: the ground moves as they say)
    res = [_residuals(pts, pivot, terrain, np.asarray(r.offset, float))[0] for r in ok]
    common = np.logical_and.reduce([np.isfinite(r) for r in res])
    if common.sum() < cfg.min_points:
        return ok[0]
    cost = [np.minimum(np.abs(r[common]), cfg.inlier_m).mean() for r in res]
    return ok[int(np.argmin(cost))]


def _inside_known(pts, pivot, terrain: TerrainMap, seed, margin_m: float) -> np.ndarray:
    """The points (moved by ``seed``) at least ``margin_m`` inside the known cells."""
    from scipy.ndimage import binary_erosion

    r = int(np.ceil(margin_m / terrain.res_m))
    inner = binary_erosion(terrain.known, np.ones((2 * r + 1, 2 * r + 1), bool))
    q = apply_offset(pts, pivot, seed)
    row, col = terrain.cell_of(q[:, 0], q[:, 1])
    i, j = np.round(row).astype(np.int64), np.round(col).astype(np.int64)
    H, W = inner.shape
    ok = (i >= 0) & (i < H) & (j >= 0) & (j < W)
    ok[ok] = inner[i[ok], j[ok]]
    return pts[ok]


def apply_offset(pts: np.ndarray, pivot: np.ndarray, offset) -> np.ndarray:
    """Points (N, 3) in the estimate's frame -> the map frame (module docstring)."""
    dx, dy, dz, dyaw = (float(v) for v in offset)
    c, s = math.cos(dyaw), math.sin(dyaw)
    rel = pts[:, :2] - pivot[:2]
    out = np.empty_like(pts)
    out[:, 0] = c * rel[:, 0] - s * rel[:, 1] + pivot[0] + dx
    out[:, 1] = s * rel[:, 0] + c * rel[:, 1] + pivot[1] + dy
    out[:, 2] = pts[:, 2] + dz
    return out


def _coarse_search(pts, pivot, terrain, cfg, seed):
    """The coarse grid's candidate offsets (K, 4) (dx, dy, dz, dyaw), best first (the
    best shift by the truncated mean |dh - dz|, dz the median dh; with ``candidates`` > 1
    more local minima, each at least ``unique_m`` from those before and within
    ``candidate_ratio`` of its surface's best: ``_minima``) and the surface's figures
    (``Registration.coarse_cost`` ...); None if no shift leaves enough points on known
    terrain."""
    step = max(1, len(pts) // cfg.coarse_points)
    sub = apply_offset(pts[::step], pivot, (0.0, 0.0, 0.0, seed[3]))
    n = int(round(cfg.search_m / cfg.coarse_step_m))
    shifts = np.arange(-n, n + 1) * cfg.coarse_step_m
    sx, sy = np.meshgrid(shifts + seed[0], shifts + seed[1])
    sx, sy = sx.ravel(), sy.ravel()  # (S,)
    h = terrain.height(sub[None, :, 0] + sx[:, None], sub[None, :, 1] + sy[:, None])  # (S, N)
    dh = h - sub[None, :, 2]
    ok = np.isfinite(dh)
    need = max(cfg.min_points * len(sub) / max(len(pts), 1), 10)
    cost, dz = _coarse_costs(dh, ok, need, cfg)
    if not np.isfinite(cost).any():
        return None
    minima = _local_minima(cost)
    picks = _minima(cost, minima, sx, sy, cfg)
    b = picks[0]
    if cfg.candidates > 1:
        # a frame over the terrain's edge (the road's start, where the summer terrain
        # begins) scores shifts that move its points onto known cells better, the points
        # off it counted at the cap: its minima on the points known at every shift join
        common = ok.all(axis=0)
        if common.sum() >= need:
            cost_c, dz_c = _coarse_costs(dh[:, common], ok[:, common], need, cfg)
            for i in _minima(cost_c, _local_minima(cost_c), sx, sy, cfg):
                if all(math.hypot(sx[i] - sx[j], sy[i] - sy[j]) >= cfg.unique_m for j in picks):
                    picks.append(i)
                    dz[i] = dz_c[i]
    surface = {"coarse_cost": float(cost[b]), "second_cost": math.nan, "second_m": math.nan}
    second = _second_minimum(cost, minima, sx, sy, b, cfg)
    if second is not None:
        surface["second_cost"] = float(cost[second])
        surface["second_m"] = float(math.hypot(sx[second] - sx[b], sy[second] - sy[b]))
    return np.array([[sx[i], sy[i], dz[i], seed[3]] for i in picks]), surface


def _coarse_costs(dh, ok, need: float, cfg) -> tuple[np.ndarray, np.ndarray]:
    """Per shift (rows of ``dh``, the terrain's height minus the points', NaN off known
    terrain) its cost (inf where fewer than ``need`` points are on known terrain) and dz."""
    count = ok.sum(axis=1)  # (S,)
    # median per shift by one sort (NaN sorts last); nanmedian loops in Python per row
    srt = np.sort(dh, axis=1)
    mid = np.clip(count // 2, 0, dh.shape[1] - 1)
    dz = np.take_along_axis(srt, mid[:, None], axis=1)[:, 0]  # (S,)
    # truncated L1: a shift is scored by its points' |dh - dz| capped at inlier_m, the
    # points off known terrain counted at the cap
    a = np.minimum(np.abs(dh - dz[:, None]), cfg.inlier_m)
    cost = np.where(ok, a, cfg.inlier_m).mean(axis=1)
    return np.where(count >= need, cost, np.inf), dz


def _local_minima(cost) -> np.ndarray:
    """Indices of the coarse surface's local minima (no lower among its 8 neighbours)."""
    k = int(round(math.sqrt(len(cost))))
    pad = np.pad(cost.reshape(k, k), 1, constant_values=np.inf)
    nb = np.stack([pad[1 + di:1 + di + k, 1 + dj:1 + dj + k]
                   for di in (-1, 0, 1) for dj in (-1, 0, 1) if di or dj])  # fmt: skip
    return np.flatnonzero((nb.min(axis=0).ravel() >= cost) & np.isfinite(cost))


def _second_minimum(cost, minima, sx, sy, b: int, cfg) -> int | None:
    """The best of the coarse surface's local ``minima`` at least ``unique_m`` from the
    best shift ``b``: a second valley a wrong fix would sit in (None: none)."""
    cand = minima[np.hypot(sx[minima] - sx[b], sy[minima] - sy[b]) >= cfg.unique_m]
    return int(cand[np.argmin(cost[cand])]) if len(cand) else None


def _minima(cost, minima, sx, sy, cfg) -> list[int]:
    """The best shift, then up to ``candidates - 1`` more of the local ``minima`` by cost,
    each at least ``unique_m`` from those picked and within ``candidate_ratio`` of the
    best."""
    b = int(np.argmin(cost))
    picks = [b]
    if cfg.candidates > 1:
        for i in minima[np.argsort(cost[minima], kind="stable")]:
            if len(picks) >= cfg.candidates or cost[i] > cfg.candidate_ratio * cost[b]:
                break
            if all(math.hypot(sx[i] - sx[j], sy[i] - sy[j]) >= cfg.unique_m for j in picks):
                picks.append(int(i))
    return picks


def _residuals(pts, pivot, terrain, x):
    """Height residuals r = H(q) - (z + dz) (N,) and their Jacobian (N, 4) at offset x;
    with a 6-vector x (``LocaliserConfig.tilt``) also the small roll and pitch x[4:] [rad]
    about the moved pivot, and a Jacobian (N, 6)."""
    q = apply_offset(pts, pivot, x[:4])
    lx = q[:, 0] - pivot[0] - x[0]
    ly = q[:, 1] - pivot[1] - x[1]
    lz = q[:, 2] - pivot[2] - x[2]
    if len(x) == 6:  # roll a about x: (0, -lz, ly); pitch b about y: (lz, 0, -lx)
        a, b = x[4], x[5]
        q = q + np.stack([b * lz, -a * lz, a * ly - b * lx], axis=1)
    h, gx, gy = terrain.height_and_gradient(q[:, 0], q[:, 1])
    r = h - q[:, 2]
    # d q / d dyaw = Rz'(dyaw) (p - pivot) = (-(qy - py), qx - px) after the shift is removed
    cols = [gx, gy, -np.ones_like(gx), gx * -ly + gy * lx]
    if len(x) == 6:
        cols += [gy * -lz - ly, gx * lz + lx]
    return r, np.stack(cols, axis=1)


def _fold_tilt(pts, pivot, x) -> np.ndarray:
    """The 4-dof offset that moves the ground as the 6-dof ``x`` does: horizontally a small
    turn about the drone moves every point by the angle times its depth below the drone,
    so on the ground, h below, a roll a and pitch b are the shift (a h, -b h) in y and x;
    the height ramp they add across the frame is dropped (the car is fixed in x, y)."""
    agl = float(np.median(pivot[2] - pts[:, 2]))  # [m] above the frame's ground
    a, b = x[4], x[5]
    return np.array([x[0] - b * agl, x[1] + a * agl, x[2], x[3]])


def _refine_heightmap(pts, pivot, terrain, cfg, x0, yaw_prior=None) -> Registration:
    """Gauss-Newton from ``x0``; ``yaw_prior`` (yaw [rad], sigma [rad]) adds the term
    (yaw - prior)^2 / sigma^2, in the heights' units (``residual_var_m2``)."""
    x = np.r_[x0, 0.0, 0.0] if cfg.tilt else x0.copy()
    lam = 0.0 if yaw_prior is None else cfg.residual_var_m2 / max(yaw_prior[1], 1e-6) ** 2
    for _ in range(cfg.iterations):
        r, J = _residuals(pts, pivot, terrain, x)
        ok = np.isfinite(r)
        if ok.sum() < cfg.min_points:
            return Registration(False, f"too few returns on known terrain ({int(ok.sum())})",
                                n_points=int(ok.sum()))  # fmt: skip
        r, J = r[ok], J[ok]
        # point-to-plane: a vertical residual over a slope g is sqrt(1 + g^2) times the
        # distance to the surface, so weigh by 1 / (1 + g^2); cells steeper than
        # max_slope (tree and rock walls on a 0.5 m grid) carry no usable plane
        g2 = J[:, 0] ** 2 + J[:, 1] ** 2
        a = np.abs(r) / np.sqrt(1.0 + g2)
        w = np.where(a <= cfg.huber_m, 1.0, cfg.huber_m / np.maximum(a, 1e-12)) / (1.0 + g2)
        w = np.where(g2 <= cfg.max_slope**2, w, 0.0)
        A = (J * w[:, None]).T @ J
        rhs = -(J * w[:, None]).T @ r
        if lam > 0.0:
            A[3, 3] += lam
            rhs[3] -= lam * wrap_angle(x[3] - yaw_prior[0])
        try:
            step = np.linalg.solve(A + 1e-9 * np.eye(len(x)), rhs)
        except np.linalg.LinAlgError:
            break
        x = x + step
        if np.all(np.abs(step[:3]) < cfg.converged_m) and np.all(
                np.abs(step[3:]) < cfg.converged_m / _LEVER_M):  # fmt: skip
            break
    return _assess(pts, pivot, terrain, cfg, x)


def _assess(pts, pivot, terrain, cfg, x) -> Registration:
    """Quality of offset ``x``: the refusals of the module docstring, else accepted."""
    r, J = _residuals(pts, pivot, terrain, x)
    ok = np.isfinite(r)
    n = int(ok.sum())
    if n < cfg.min_points:
        return Registration(False, f"too few returns on known terrain ({n} < {cfg.min_points})",
                            n_points=n)  # fmt: skip
    r, J = r[ok], J[ok]
    inl = np.abs(r) <= cfg.inlier_m
    fitness = float(inl.mean())
    rmse = float(np.sqrt(np.mean(r[inl] ** 2))) if inl.any() else float("inf")
    Ji = J[inl]
    # the flat-ground test on (dx, dy, dyaw * L): mean squared slope along the weakest way
    S = np.diag([1.0, 1.0, 1.0 / _LEVER_M])
    Jh = Ji[:, [0, 1, 3]] @ S
    info = float(np.linalg.eigvalsh(Jh.T @ Jh / max(len(Ji), 1))[0]) if len(Ji) else 0.0
    A = Ji.T @ Ji
    cov = np.linalg.pinv(A)[:4, :4] * max(rmse, 1e-3) ** 2 if len(Ji) else None
    tilt = (float(x[4]), float(x[5])) if len(x) == 6 else None
    if tilt is not None:
        x = _fold_tilt(pts, pivot, x)
    offset = (float(x[0]), float(x[1]), float(x[2]), float(wrap_angle(x[3])))
    reg = Registration(True, "ok", offset, rmse, n, fitness, info, cov, tilt=tilt)

    def refuse(why: str) -> Registration:
        return _with(reg, accepted=False, reason=why)

    if fitness < cfg.min_fitness:
        return refuse(f"poor fit: inlier share {fitness:.2f} < {cfg.min_fitness}")
    if rmse > cfg.max_rmse_m:
        return refuse(f"poor fit: rmse {rmse:.3f} m > {cfg.max_rmse_m} m")
    if info < cfg.min_information:
        return refuse(f"flat or featureless ground (information {info:.2e} < "
                      f"{cfg.min_information:.1e})")  # fmt: skip
    if math.hypot(x[0], x[1]) > cfg.gate_m or abs(offset[3]) > math.radians(cfg.gate_yaw_deg):
        return refuse(f"offset past the gate ({x[0]:.2f}, {x[1]:.2f}) m, "
                      f"{math.degrees(offset[3]):.2f} deg")  # fmt: skip
    return reg


def _refine_icp(pts, pivot, terrain, cfg, x0) -> Registration:
    """Open3D point-to-plane ICP of the frame's points (after the coarse offset) against
    the cropped terrain cells with their grid normals; the result as a 4-dof offset."""
    import open3d as o3d

    src = apply_offset(pts, pivot, x0)
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(terrain.points()))
    tgt.normals = o3d.utility.Vector3dVector(terrain.normals())
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
    res = o3d.pipelines.registration.registration_icp(
        source, tgt, max_correspondence_distance=cfg.icp_distance_m, init=np.eye(4),
        estimation_method=o3d.pipelines.registration.TransformationEstimationPointToPlane(
            o3d.pipelines.registration.TukeyLoss(k=cfg.huber_m * 2)),
        criteria=o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=cfg.iterations),
    )  # fmt: skip
    Tm = np.asarray(res.transformation)
    dyaw = math.atan2(Tm[1, 0], Tm[0, 0])
    # the pivot after the coarse shift, moved by the ICP transform
    moved = Tm[:3, :3] @ (pivot + x0[:3]) + Tm[:3, 3]
    x = np.array([*(moved - pivot), x0[3] + dyaw])
    return _assess(pts, pivot, terrain, cfg, x)
