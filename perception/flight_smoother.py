"""The summer flight's poses, smoothed after it lands: a map that is rigid where it is seen.

A GNSS/INS position error is a slow bias plus a wander that, at a first-order Gauss-Markov
process's short time scales, moves by sigma * sqrt(2 dt / tau) a step (the ``gnss``
profile: ~0.1 m in the 0.3 s between map frames, 1.5 times that in height). Laid down with
that estimate as it is, one spot's frames disagree by decimetres, the terrain and the map
blur, and the winter drone reads metre-sized shifts along the road out of the blurred
terrain. The bias itself does no harm: the winter drone registers to the map, not to the
world. So the map's frame may keep the GNSS/INS's absolute error as long as it is rigid
over the seconds a spot stays in view.

``FlightSmoother`` keeps what it needs while the drone flies (``tick`` every camera tick:
the dead-reckoned offset, ``map_filter.DeadReckoning``; ``add`` per map frame: its time,
the camera pose the flight believed, its returns in the world at that pose), registers
each map frame to those before it (``frame_registrations``: the flight's map worker does
it meanwhile, ``registration_job``) and, after the flight, ``solve`` finds per map frame k
the correction c_k = (tx, ty, tz, d) into the map's frame (turned by d about the camera,
then shifted: ``map_localise``'s offset convention), as one sparse weighted least-squares
problem over three kinds of linear terms:

- **the GNSS/INS error's model** (the sensor specification, ``SensorProfile``): per
  component a first-order Gauss-Markov process, c_0 ~ N(0, sigma^2) and
  c_k - a c_{k-1} ~ N(0, sigma^2 (1 - a^2)), a = exp(-dt / tau). It anchors the map to the
  GNSS/INS over tens of seconds;
- **dead reckoning** between consecutive map frames: c_k - c_{k-1} is the offset's change
  that the velocity estimate and the gyro integrate, with their variance (the xy part
  widened by the yaw sigma times the distance flown: the velocity is in the world's frame,
  the map's is turned by up to the yaw error);
- **registrations**: frame k's returns against the terrain of frame j alone (j = k - n for
  each n of ``neighbours``), both at their GNSS/INS poses (``map_localise.register_points``,
  the winter's height-map method), give the offset o that lays k onto j. Composing the two
  corrections, t_k - t_j - d_j Rz90 (p_k - p_j) = o_xyz and d_k - d_j = o_yaw (p: the
  cameras' estimated positions). Refused registrations give no term; after a first
  solve, terms whose residual is past ``outlier_chi2`` are dropped and it is solved again.

The flight decides on its GNSS/INS estimate as it is (the smoother runs after it); the map,
the terrain and the road's recognised end are laid with the corrected poses
(``pipeline/mapping/flight.py``). Measured: docs/SENSING.md, "The summer smoother".
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from uavguide.perception import camera
from uavguide.perception.map_filter import DeadReckoning
from uavguide.perception.map_localise import (
    LocaliserConfig,
    apply_offset,
    offset_transform,
    register_points,
)
from uavguide.perception.terrain import TerrainBuilder, frame_points

log = logging.getLogger(__name__)

CORRIDOR_M = 12.0  # [m] the half-width of the terrain grid each frame is laid in


def _pairwise() -> LocaliserConfig:
    # One frame against another 0.3-1.2 s earlier: the same ground, so the fit is good to a
    # few cm, and dead reckoning predicts the offset to ~0.1 m (a small search). Only the
    # returns over the other frame's known cells take part (``overlap_only``). No tilt
    # is fitted: frames that close share their INS tilt error (its tau is 10 s), and one
    # coarse minimum is refined (the search is small and ``overlap_only`` keeps the
    # terrain's edge out of it).
    return LocaliserConfig(search_m=1.0, meas_floor_xy_m=0.03, meas_floor_z_m=0.02,
                           meas_floor_yaw_deg=0.1, gate_m=2.0, gate_yaw_deg=3.0,
                           overlap_only=True, tilt=False, candidates=1)  # fmt: skip


@dataclass(frozen=True)
class SmootherConfig:
    """The summer smoother's knobs (module docstring)."""

    # each map frame is registered to the map frames this many frames before it (map
    # frames are ~0.3 s and ~1.8 m apart at 6 m/s; a frame sees ~15 m of ground). (1, 2, 4)
    # flew the same on eight seed:N worlds at 1.5x the time (docs/MAP.md)
    neighbours: tuple[int, ...] = (1, 3)
    max_points: int = 5000  # returns kept per frame (the terrain's), strided over the image
    registration: LocaliserConfig = field(default_factory=_pairwise)
    outlier_chi2: float = 16.0  # a registration term's Mahalanobis^2 past this is dropped
    passes: int = 2  # solves: the first, then again without the outliers

    def __post_init__(self):
        n = tuple(int(v) for v in self.neighbours)
        if not n or min(n) < 1:
            raise ValueError(f"SmootherConfig.neighbours = {self.neighbours!r}: must be a "
                             "non-empty list of integers >= 1")  # fmt: skip
        object.__setattr__(self, "neighbours", n)
        if self.max_points < 1:
            raise ValueError(f"SmootherConfig.max_points = {self.max_points!r}: must be >= 1")
        if not self.outlier_chi2 > 0:
            raise ValueError(f"SmootherConfig.outlier_chi2 = {self.outlier_chi2!r}: must be > 0")
        if self.passes < 1:
            raise ValueError(f"SmootherConfig.passes = {self.passes!r}: must be >= 1")


@dataclass
class _Frame:
    t: float  # [s]
    T: np.ndarray  # (4, 4) T_world_cam of the GNSS/INS estimate
    rel: np.ndarray  # (N, 3) float32 returns in the world minus the camera's position
    dr: np.ndarray  # (4,) dead-reckoned offset at t
    dr_var: np.ndarray  # (4,) its accumulated variance

    @property
    def pivot(self) -> np.ndarray:
        return self.T[:3, 3]

    def points(self) -> np.ndarray:
        return self.rel.astype(np.float64) + self.pivot


@dataclass(frozen=True)
class Smoothed:
    """``solve``'s result: per map frame its correction (tx, ty, tz [m], d [rad]) and time."""

    corrections: np.ndarray  # (N, 4)
    times: np.ndarray  # (N,) [s]
    pivots: np.ndarray  # (N, 3) the cameras' estimated positions [m]
    summary: dict

    def transform(self, k: int, T_world_cam: np.ndarray) -> np.ndarray:
        """Frame ``k``'s camera transform moved into the map's frame."""
        return offset_transform(T_world_cam, self.corrections[k])

    def nearest(self, t: float) -> int:
        """The map frame nearest in time to ``t`` [s]."""
        return int(np.argmin(np.abs(self.times - t)))

    def point(self, xy, t: float) -> np.ndarray:
        """A point (x, y) [m] the flight placed with its estimate at ``t`` [s], in the
        map's frame (the correction of the map frame nearest in time)."""
        k = self.nearest(t)
        p = np.array([[float(xy[0]), float(xy[1]), 0.0]])
        return apply_offset(p, self.pivots[k], self.corrections[k])[0, :2]

    def direction(self, v, t: float) -> np.ndarray:
        """A direction (x, y) turned into the map's frame like ``point``."""
        d = self.corrections[self.nearest(t), 3]
        c, s = math.cos(d), math.sin(d)
        return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])


class FlightSmoother:
    """Keeps the flight's map frames and dead reckoning, and smooths their poses after it
    (module docstring). ``sigmas`` / ``taus``: (4,) the GNSS/INS error's 1-sigma and
    correlation time of (x, y, z [m], yaw [rad]) (``SensorProfile.sigmas()[[0, 1, 2, 5]]``)."""

    def __init__(self, sigmas, taus, sigma_v_mps: float, tau_v_s: float,
                 config: SmootherConfig = SmootherConfig()):  # fmt: skip
        self.config = config
        self.sigmas = np.maximum(np.asarray(sigmas, float), 1e-3)
        self.taus = np.asarray(taus, float)
        self.dead_reckoning = DeadReckoning(sigma_v_mps, tau_v_s)
        self._dr = np.zeros(4)
        self._dr_var = np.zeros(4)
        self._history: dict[float, tuple] = {}  # tick time -> dead-reckoned offset, variance
        self.frames: list[_Frame] = []

    @classmethod
    def for_profile(cls, profile, config: SmootherConfig = SmootherConfig()) -> FlightSmoother:
        """The smoother of a ``datasets.sensors.SensorProfile``."""
        idx = [0, 1, 2, 5]
        return cls(profile.sigmas()[idx], profile.taus()[idx], profile.sigma_v_mps,
                   profile.tau_v_s, config)  # fmt: skip

    def tick(self, t: float, pose_est: camera.Pose, v_est, yaw_rate: float) -> None:
        """Every camera tick: the dead-reckoned offset carried to ``t`` [s] (``pose_est``
        the GNSS/INS pose now, ``v_est`` its velocity estimate, ``yaw_rate`` the gyro's)."""
        step = self.dead_reckoning.step(t, pose_est, v_est, yaw_rate)
        if step is not None:
            delta, var = step
            self._dr = self._dr + delta
            self._dr_var = self._dr_var + var
        self._history[round(float(t), 3)] = (self._dr.copy(), self._dr_var.copy())
        if len(self._history) > 16:  # a frame is added a tick or two after it is taken
            self._history.pop(next(iter(self._history)))

    def add(self, t: float, depth: np.ndarray, K: np.ndarray, T_world_cam_est: np.ndarray) -> int:
        """Keeps a map frame taken at ``t`` [s] (a tick ``tick`` saw) from the estimate
        ``T_world_cam_est``; returns its index."""
        T = np.array(T_world_cam_est, dtype=float)
        dr, var = self._history.get(round(float(t), 3), (self._dr, self._dr_var))
        pts = frame_points(depth, K, T, self.config.max_points)
        self.frames.append(_Frame(float(t), T, (pts - T[:3, 3]).astype(np.float32), dr.copy(),
                                  var.copy()))  # fmt: skip
        return len(self.frames) - 1

    # ------------------------------------------------------------------ solve
    def solve(self, res_m: float = 0.5, corridor_m: float = CORRIDOR_M,
              registered: dict | None = None) -> Smoothed:  # fmt: skip
        """Registers the kept frames pairwise and solves for their corrections (module
        docstring); ``res_m`` / ``corridor_m``: the terrain grid each frame is laid in;
        ``registered``: frame -> ``frame_registrations``' result for frames registered
        already (by the map worker, during the flight)."""
        t0 = time.perf_counter()
        n = len(self.frames)
        if n == 0:
            raise ValueError("FlightSmoother.solve: no map frame was kept")
        edges, tried, reg_ms = self._registrations(res_m, corridor_m, registered)
        t_reg = time.perf_counter() - t0
        used = list(range(len(edges)))
        x, dropped = None, 0
        for _ in range(self.config.passes):
            x = self._least_squares([edges[i] for i in used])
            keep = [i for i in used if self._chi2(edges[i], x) <= self.config.outlier_chi2]
            if len(keep) == len(used):
                break
            dropped += len(used) - len(keep)
            used = keep
        corr = x.reshape(n, 4)
        summary = {
            "frames": n,
            "registrations": tried,
            "registrations_accepted": len(edges),
            "registration_rate": len(edges) / tried if tried else None,
            "outliers_dropped": dropped,
            "register_ms": reg_ms / tried if tried else None,
            "correction_mean_m": float(np.mean(np.hypot(corr[:, 0], corr[:, 1]))),
            "correction_max_m": float(np.max(np.hypot(corr[:, 0], corr[:, 1]))),
            "registration_s": t_reg,
            "solve_s": time.perf_counter() - t0 - t_reg,
        }
        log.info("summer smoother: %d frames, %d of %d registrations used (%d outliers), "
                 "corrections mean %.2f m, max %.2f m, %.1f s", n, len(used), tried, dropped,
                 summary["correction_mean_m"], summary["correction_max_m"],
                 time.perf_counter() - t0)  # fmt: skip
        return Smoothed(corr, np.array([f.t for f in self.frames]),
                        np.array([f.pivot for f in self.frames]), summary)  # fmt: skip

    def terrain(self, smoothed: Smoothed, res_m: float, corridor_m: float = CORRIDOR_M,
                world: str = "") -> TerrainBuilder:  # fmt: skip
        """The kept frames laid into a terrain at their corrected poses, dated by their
        times (``TerrainMap.times``)."""
        builder = TerrainBuilder(res_m=res_m, corridor_m=corridor_m,
                                 max_points=self.config.max_points, world=world)  # fmt: skip
        for k, f in enumerate(self.frames):
            c = smoothed.corrections[k]
            builder.add_points(apply_offset(f.points(), f.pivot, c), f.pivot[:2] + c[:2], f.t)
        return builder

    def registration_job(self, k: int) -> tuple:
        """What frame ``k``'s registrations need (``frame_registrations``' arguments but
        the grid sizes): frame k and the earlier frames it registers to. It pickles, so
        the map worker may register frame k while the drone flies on."""
        return k, self.frames[k], {k - n: self.frames[k - n] for n in self.config.neighbours
                                   if k - n >= 0}, self.config  # fmt: skip

    def _registrations(self, res_m: float, corridor_m: float, done: dict | None = None):
        """(accepted terms (k, j, offset (4,), variance (4,)), tried, total ms) of every
        frame; ``done``: frame -> ``frame_registrations``' result of the frames already
        registered (in the map worker)."""
        done = done or {}
        grids: dict[int, object] = {}
        edges, tried, total_ms = [], 0, 0.0
        for k in range(len(self.frames)):
            if k in done:
                terms, n, ms = done[k]
            else:
                terms, n, ms = frame_registrations(*self.registration_job(k), res_m, corridor_m,
                                                   grids)  # fmt: skip
            edges += terms
            tried += n
            total_ms += ms
            for j in [j for j in grids if j <= k - max(self.config.neighbours) + 1]:
                del grids[j]  # no later frame registers to it
        return edges, tried, total_ms

    def _least_squares(self, edges: list) -> np.ndarray:
        """The corrections (4N,) minimising the weighted terms of the module docstring."""
        from scipy.sparse import coo_matrix
        from scipy.sparse.linalg import spsolve

        frames, n = self.frames, len(self.frames)
        rows, cols, vals, rhs, wts = [], [], [], [], []

        def term(entries, b, var):
            r = len(rhs)
            for col, v in entries:
                rows.append(r)
                cols.append(col)
                vals.append(v)
            rhs.append(b)
            wts.append(1.0 / max(var, 1e-12))

        for c in range(4):  # the GNSS/INS error's Gauss-Markov model
            term([(c, 1.0)], 0.0, self.sigmas[c] ** 2)
        for k in range(1, n):
            dt = max(frames[k].t - frames[k - 1].t, 0.0)
            step = np.linalg.norm(frames[k].pivot[:2] - frames[k - 1].pivot[:2])
            dr = frames[k].dr - frames[k - 1].dr
            dr_var = np.maximum(frames[k].dr_var - frames[k - 1].dr_var, 1e-8)
            dr_var[:2] += (self.sigmas[3] * step) ** 2
            for c in range(4):
                tau = self.taus[c]
                a = math.exp(-dt / tau) if tau > 0 else 0.0
                term([(4 * k + c, 1.0), (4 * (k - 1) + c, -a)], 0.0,
                     self.sigmas[c] ** 2 * max(1.0 - a * a, 1e-9))  # fmt: skip
                term([(4 * k + c, 1.0), (4 * (k - 1) + c, -1.0)], dr[c], dr_var[c])
        for k, j, o, var in edges:  # the registrations
            dx, dy = frames[k].pivot[:2] - frames[j].pivot[:2]
            term([(4 * k, 1.0), (4 * j, -1.0), (4 * j + 3, dy)], o[0], var[0])
            term([(4 * k + 1, 1.0), (4 * j + 1, -1.0), (4 * j + 3, -dx)], o[1], var[1])
            term([(4 * k + 2, 1.0), (4 * j + 2, -1.0)], o[2], var[2])
            term([(4 * k + 3, 1.0), (4 * j + 3, -1.0)], o[3], var[3])
        A = coo_matrix((vals, (rows, cols)), shape=(len(rhs), 4 * n)).tocsr()
        w = np.array(wts)
        Aw = A.multiply(w[:, None]).tocsr()
        return np.asarray(spsolve((A.T @ Aw).tocsc(), A.T @ (w * np.array(rhs))), dtype=float)

    def _chi2(self, edge, x: np.ndarray) -> float:
        """A registration term's Mahalanobis^2 at the corrections ``x`` (4N,)."""
        k, j, o, var = edge
        ck, cj = x[4 * k : 4 * k + 4], x[4 * j : 4 * j + 4]
        dx, dy = self.frames[k].pivot[:2] - self.frames[j].pivot[:2]
        pred = ck - cj + np.array([cj[3] * dy, -cj[3] * dx, 0.0, 0.0])
        return float(np.sum((pred - o) ** 2 / var))


def _with_search(cfg: LocaliserConfig, search_m: float) -> LocaliserConfig:
    from dataclasses import replace

    return replace(cfg, search_m=search_m)


def frame_registrations(k: int, fk: _Frame, earlier: dict, config: SmootherConfig,
                        res_m: float = 0.5, corridor_m: float = CORRIDOR_M,
                        grids: dict | None = None):  # fmt: skip
    """Frame ``k`` (``fk``) registered to each frame j of ``earlier`` (j -> frame), both at
    their GNSS/INS poses: (accepted terms (k, j, offset (4,), variance (4,)), tried, total
    ms). ``grids``: j -> frame j's terrain grid, filled in and reused (None: built here)."""
    reg_cfg = config.registration
    floors = np.array([reg_cfg.meas_floor_xy_m, reg_cfg.meas_floor_xy_m,
                       reg_cfg.meas_floor_z_m,
                       math.radians(reg_cfg.meas_floor_yaw_deg)]) ** 2  # fmt: skip
    step = max(1, int(math.ceil(config.max_points / reg_cfg.max_points)))
    grids = {} if grids is None else grids
    edges, tried, total_ms = [], 0, 0.0
    pts = None
    for j, fj in earlier.items():  # in the order of ``neighbours``: the terms' order
        if j not in grids:
            b = TerrainBuilder(res_m=res_m, corridor_m=corridor_m)
            grids[j] = b.recent(1) if b.add_points(fj.points(), fj.pivot[:2]) else None
        if grids[j] is None:
            continue
        if pts is None:
            pts = fk.points()[::step]
        seed = fk.dr - fj.dr
        var = np.maximum(fk.dr_var - fj.dr_var, 0.0)
        search = float(np.clip(3.0 * math.sqrt(var[:2].max()) + 0.25, 0.5, reg_cfg.search_m))
        reg_c = reg_cfg if search == reg_cfg.search_m else _with_search(reg_cfg, search)
        reg = register_points(pts, fk.pivot, grids[j], reg_c, seed,
                              yaw_sigma=math.sqrt(var[3] + floors[3]))  # fmt: skip
        tried += 1
        total_ms += reg.time_ms
        if not reg.accepted:
            continue
        cov = floors
        if reg.covariance is not None and np.all(np.isfinite(reg.covariance)):
            cov = np.maximum(np.diag(reg.covariance), floors)
        edges.append((k, j, np.array(reg.offset), cov))
    return edges, tried, total_ms
