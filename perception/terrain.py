"""The summer terrain the drone saw: a height grid in its own (estimated) frame.

The mapping flight hands every depth frame with the camera pose it *believes*
(``TerrainBuilder.add``); the builder back-projects the frame through the pixel centres
(``perception/camera.py``), keeps the points within ``corridor_m`` of the drone's nadir
(the road corridor the drone flies over), and takes per frame the median height of each
``res_m`` cell. ``build`` gives each cell the median over the frames that saw it, so a
frame's stray returns (an edge, a noise spike) and a passing object seen in few frames do
not move it, while static trees and rocks, seen in every frame over them, stay: they are
the features the winter registration (``perception/map_localise.py``) locks onto.

A frame added with its time also dates its cells: ``TerrainMap.times`` holds each cell's
median time over the frames that saw it. Where the road comes back near itself (a
switchback's two legs), the flight saw the ground of each leg on a different pass, each
laid with its own stretch of the GNSS/INS error, and the two may disagree by decimetres
to a metre (height included). ``TerrainMap.same_pass`` picks the returns of a frame that
lie on the pass under its centre, so a registration fits one rigid piece of the map.

``TerrainMap`` is the result: a bounding grid of heights, NaN where nothing was seen.
``save_terrain`` / ``load_terrain`` write and read it as ``terrain.npz`` beside map.json
(format: docs/MAP.md, "## terrain.npz"): only the known cells are stored, so a 550 m road
takes a few hundred kB whatever its bounding box.
"""

from __future__ import annotations

import io
import logging
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from uavguide.config import atomic_write_bytes
from uavguide.perception import camera

log = logging.getLogger(__name__)

FORMAT = "uavguide-terrain"
VERSION = 1


class TerrainError(ValueError):
    """A terrain file is missing, unreadable or invalid; the message names the file and field."""


@dataclass(frozen=True)
class TerrainMap:
    """Heights [m] on a regular grid: cell (row i, col j) is centred at
    (x0 + j * res_m, y0 + i * res_m); NaN = not seen."""

    x0: float  # [m] x of column 0's centre
    y0: float  # [m] y of row 0's centre
    res_m: float  # [m] cell side
    heights: np.ndarray  # (H, W) float32 [m], NaN unknown
    frames: int = 0  # depth frames that went into it (informative)
    world: str = ""  # the world the terrain was flown in (informative)
    times: np.ndarray | None = None  # (H, W) float32 [s] a cell's median time seen; None: undated
    _gradient: tuple = field(default=None, init=False, repr=False, compare=False)
    _padded: np.ndarray = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self):
        h = np.asarray(self.heights, dtype=np.float32)
        if h.ndim != 2 or min(h.shape) < 1:
            raise ValueError(f"heights must be a non-empty (H, W) grid, got shape {h.shape}")
        if not self.res_m > 0:
            raise ValueError(f"res_m must be > 0, got {self.res_m}")
        h.setflags(write=False)
        object.__setattr__(self, "heights", h)
        if self.times is not None:
            t = np.asarray(self.times, dtype=np.float32)
            if t.shape != h.shape:
                raise ValueError(f"times must be shaped like heights {h.shape}, got {t.shape}")
            t.setflags(write=False)
            object.__setattr__(self, "times", t)

    @property
    def shape(self) -> tuple[int, int]:
        return self.heights.shape

    @property
    def known(self) -> np.ndarray:
        """(H, W) bool: cells with a height."""
        return np.isfinite(self.heights)

    def cell_of(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """Continuous (row, col) of world points (x, y) [m]."""
        return (np.asarray(y, float) - self.y0) / self.res_m, (
            np.asarray(x, float) - self.x0
        ) / self.res_m

    def height(self, x, y) -> np.ndarray:
        """Bilinear height [m] at (x, y); NaN outside the grid or next to an unknown cell."""
        return self._bilinear(x, y, gradient=False)[0]

    def height_and_gradient(self, x, y):
        """(z, dz/dx, dz/dy) of the bilinear surface at (x, y), each shaped like x; NaN
        outside the grid or where one of the four cells around the point is unknown."""
        return self._bilinear(x, y, gradient=True)

    def _bilinear(self, x, y, gradient: bool):
        # The grid padded with a NaN border: indices clipped into it need no inside mask,
        # as every point off the grid reads a NaN corner.
        if self._padded is None:
            object.__setattr__(
                self, "_padded", np.pad(self.heights, 1, constant_values=np.nan).ravel()
            )
        H, W = self.heights.shape
        x, y = np.broadcast_arrays(np.asarray(x, np.float64), np.asarray(y, np.float64))
        col = (x - self.x0) * (1.0 / self.res_m) + 1.0  # padded continuous coordinates
        row = (y - self.y0) * (1.0 / self.res_m) + 1.0
        col = np.clip(col, 0.0, W + 0.5)
        row = np.clip(row, 0.0, H + 0.5)
        j0 = col.astype(np.int64)
        i0 = row.astype(np.int64)
        fj = col - j0
        fi = row - i0
        idx = i0 * (W + 2) + j0
        h = self._padded
        z00, z01 = h[idx], h[idx + 1]
        z10, z11 = h[idx + W + 2], h[idx + W + 3]
        top = z00 + (z01 - z00) * fj  # along row i0
        bot = z10 + (z11 - z10) * fj
        z = top + (bot - top) * fi
        if not gradient:
            return (z,)
        dzdx = ((z01 - z00) * (1.0 - fi) + (z11 - z10) * fi) * (1.0 / self.res_m)
        dzdy = (bot - top) * (1.0 / self.res_m)
        return z, dzdx, dzdy

    def points(self) -> np.ndarray:
        """(N, 3) float64 cell centres with their heights [m] (the known cells)."""
        i, j = np.nonzero(self.known)
        return np.stack(
            [self.x0 + j * self.res_m, self.y0 + i * self.res_m, self.heights[i, j]], axis=1
        ).astype(np.float64)

    def normals(self) -> np.ndarray:
        """(N, 3) unit surface normals (up) at ``points()``, from the grid's central
        differences (one-sided at an unknown neighbour; vertical where neither side is known)."""
        gy, gx = self._grid_gradient()
        k = self.known
        n = np.stack([-gx[k], -gy[k], np.ones(int(k.sum()))], axis=1)
        return n / np.linalg.norm(n, axis=1, keepdims=True)

    def _grid_gradient(self) -> tuple[np.ndarray, np.ndarray]:
        if self._gradient is None:
            h = self.heights.astype(np.float64)
            g = []
            for axis in (0, 1):
                fwd = (np.roll(h, -1, axis) - h) / self.res_m
                bwd = (h - np.roll(h, 1, axis)) / self.res_m
                edge = [slice(None)] * 2
                edge[axis] = -1
                fwd[tuple(edge)] = np.nan
                edge[axis] = 0
                bwd[tuple(edge)] = np.nan
                d = np.where(np.isfinite(fwd) & np.isfinite(bwd), 0.5 * (fwd + bwd), fwd)
                d = np.where(np.isfinite(d), d, bwd)
                g.append(np.where(np.isfinite(d), d, 0.0))
            object.__setattr__(self, "_gradient", (g[0], g[1]))
        return self._gradient

    def crop(self, x_min: float, x_max: float, y_min: float, y_max: float) -> TerrainMap:
        """The part of the grid over [x_min, x_max] x [y_min, y_max] [m] (at least a cell)."""
        H, W = self.heights.shape
        j0 = int(np.clip(np.floor((x_min - self.x0) / self.res_m), 0, W - 1))
        j1 = int(np.clip(np.ceil((x_max - self.x0) / self.res_m), j0, W - 1))
        i0 = int(np.clip(np.floor((y_min - self.y0) / self.res_m), 0, H - 1))
        i1 = int(np.clip(np.ceil((y_max - self.y0) / self.res_m), i0, H - 1))
        return TerrainMap(
            self.x0 + j0 * self.res_m,
            self.y0 + i0 * self.res_m,
            self.res_m,
            self.heights[i0 : i1 + 1, j0 : j1 + 1],
            self.frames,
            self.world,
            None if self.times is None else self.times[i0 : i1 + 1, j0 : j1 + 1],
        )

    def time_at(self, x, y) -> np.ndarray:
        """(..., 4) [s] the times of the four cells each (x, y)'s bilinear height reads
        (``height``); NaN off the grid, at an unknown cell or on an undated terrain."""
        x, y = np.broadcast_arrays(np.asarray(x, np.float64), np.asarray(y, np.float64))
        out = np.full((*x.shape, 4), np.nan)
        if self.times is None:
            return out
        row, col = self.cell_of(x, y)
        i0, j0 = np.floor(row).astype(np.int64), np.floor(col).astype(np.int64)
        H, W = self.shape
        for n, (di, dj) in enumerate(((0, 0), (0, 1), (1, 0), (1, 1))):
            i, j = i0 + di, j0 + dj
            ok = (i >= 0) & (i < H) & (j >= 0) & (j < W)
            out[..., n][ok] = self.times[i[ok], j[ok]]
        return out

    def time_span(self) -> float:
        """[s] the latest cell's time less the earliest's (0 on an undated terrain)."""
        if self.times is None or not np.isfinite(self.times).any():
            return 0.0
        return float(np.nanmax(self.times) - np.nanmin(self.times))

    def same_pass(self, x, y, centre, gap_s: float, radius_m: float = 5.0) -> np.ndarray:
        """(N,) bool: the points (x, y) [m] whose heights are read from the pass under
        ``centre`` (x, y) alone. The cells' times, sorted, split into passes where they
        jump by more than ``gap_s`` [s]; the pass is the one that holds the median time
        of the points within ``radius_m`` of the centre (of all, when none); a point is
        kept when each dated cell of its four (``time_at``) is on it. Undated cells do
        not count (an undated terrain keeps every point)."""
        t = self.time_at(x, y)  # (N, 4)
        dated = np.isfinite(t)
        if not dated.any():
            return np.ones(t.shape[0], dtype=bool)
        near = np.hypot(np.asarray(x) - centre[0], np.asarray(y) - centre[1]) <= radius_m
        near_dated = near[:, None] & dated
        t_c = float(np.median(t[near_dated] if near_dated.any() else t[dated]))
        u = np.unique(t[dated])
        cut = np.flatnonzero(np.diff(u) > gap_s)  # a pass ends at u[cut], the next starts after
        lo = u[cut + 1][u[cut + 1] <= t_c]
        hi = u[cut][u[cut] >= t_c]
        lo = lo.max() if len(lo) else u[0]
        hi = hi.min() if len(hi) else u[-1]
        on = (t >= lo) & (t <= hi)
        return np.all(on | ~dated, axis=1)


class TerrainBuilder:
    """Accumulates depth frames into a ``TerrainMap`` (see the module docstring)."""

    def __init__(self, res_m: float = 0.5, corridor_m: float = 12.0, max_points: int = 5000,
                 world: str = ""):  # fmt: skip
        if not res_m > 0:
            raise ValueError(f"res_m must be > 0, got {res_m}")
        if not corridor_m > 0:
            raise ValueError(f"corridor_m must be > 0, got {corridor_m}")
        self.res_m = float(res_m)
        self.corridor_m = float(corridor_m)  # [m] horizontal distance from the drone kept
        self.max_points = int(max_points)  # per frame; larger frames are strided
        self.world = world
        self._cells: list[np.ndarray] = []  # per frame: (M, 2) int64 (row, col) cell keys
        self._values: list[np.ndarray] = []  # per frame: (M,) float32 median height [m]
        self._times: list[float | None] = []  # per frame: its time [s], None: undated
        self.frames = 0

    def add(self, depth: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray,
            t: float | None = None) -> int:  # fmt: skip
        """Adds one frame (z-depth [m], 0 = no return) seen from ``T_world_cam`` (the pose
        estimate) at time ``t`` [s] (None: undated); returns the number of cells it saw."""
        pts = frame_points(depth, K, T_world_cam, self.max_points)
        return self.add_points(pts, np.asarray(T_world_cam, float)[:2, 3], t)

    def add_points(self, pts: np.ndarray, centre, t: float | None = None) -> int:
        """Adds one frame's world points (N, 3) [m] seen from above ``centre`` (x, y) [m]
        at time ``t`` [s] (None: undated); returns the number of cells it saw. The terrain
        is dated (``TerrainMap.times``) when every frame is."""
        centre = np.asarray(centre, float)
        near = np.hypot(pts[:, 0] - centre[0], pts[:, 1] - centre[1]) <= self.corridor_m
        pts = pts[near]
        if len(pts) == 0:
            return 0
        col = np.floor(pts[:, 0] / self.res_m + 0.5).astype(np.int64)
        row = np.floor(pts[:, 1] / self.res_m + 0.5).astype(np.int64)
        keys, med = _group_median(row, col, pts[:, 2])
        self._cells.append(keys)
        self._values.append(med.astype(np.float32))
        self._times.append(None if t is None else float(t))
        self.frames += 1
        return len(med)

    def build(self) -> TerrainMap:
        """The median over frames of each cell's per-frame median; ValueError if empty."""
        if not self._cells:
            raise ValueError("TerrainBuilder.build: no frame added a point")
        terrain = self._grid(self._cells, self._values, self._times)
        log.info(
            "terrain: %d frames, %d cells known of a %dx%d grid at %.2f m",
            self.frames, int(terrain.known.sum()), terrain.shape[1], terrain.shape[0],
            self.res_m,
        )  # fmt: skip
        return terrain

    def recent(self, n: int) -> TerrainMap | None:
        """The terrain of the last ``n`` frames alone (the summer smoother registers frames
        to one other frame's, ``perception.flight_smoother``); None before the first frame."""
        if not self._cells or n < 1:
            return None
        return self._grid(self._cells[-n:], self._values[-n:], self._times[-n:])

    def _grid(self, cells: list, values: list, times: list) -> TerrainMap:
        keys = np.concatenate(cells)
        vals = np.concatenate(values)
        cells, med = _group_median(keys[:, 0], keys[:, 1], vals)
        r0, c0 = cells.min(axis=0)
        r1, c1 = cells.max(axis=0)
        heights = np.full((r1 - r0 + 1, c1 - c0 + 1), np.nan, dtype=np.float32)
        heights[cells[:, 0] - r0, cells[:, 1] - c0] = med
        dates = None
        if all(t is not None for t in times):
            frame_t = np.repeat(np.array(times, dtype=np.float64), [len(c) for c in values])
            dated, t_med = _group_median(keys[:, 0], keys[:, 1], frame_t)
            dates = np.full(heights.shape, np.nan, dtype=np.float32)
            dates[dated[:, 0] - r0, dated[:, 1] - c0] = t_med
        return TerrainMap(
            float(c0 * self.res_m), float(r0 * self.res_m), self.res_m, heights,
            self.frames, self.world, dates,
        )  # fmt: skip


def frame_points(depth: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray,
                 max_points: int = 0) -> np.ndarray:  # fmt: skip
    """World points (N, 3) of a depth frame's returns (pixels through their centres),
    strided evenly in both image axes to at most ~``max_points`` (0: all)."""
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got shape {depth.shape}")
    h, w = depth.shape
    step = 1
    if max_points > 0 and h * w > max_points:
        step = int(np.ceil(np.sqrt(h * w / max_points)))
    off = step // 2  # the centre pixel of each step x step block
    v, u = np.mgrid[off:h:step, off:w:step]
    z = depth[v, u].astype(np.float64)
    ok = np.isfinite(z) & (z > 0)
    return camera.pixel_to_world(u[ok] + 0.5, v[ok] + 0.5, z[ok], K, np.asarray(T_world_cam))


def _group_median(row: np.ndarray, col: np.ndarray, z: np.ndarray):
    """((G, 2) int64 unique (row, col) keys, (G,) median of z in each).

    One float sort: the cell's index plus z scaled into [0, 0.9) (a lexsort of the three
    arrays takes 3x as long)."""
    r0, c0 = row.min(), col.min()
    n_col = int(col.max() - c0) + 1
    cell = (row - r0) * n_col + (col - c0)
    z = np.asarray(z, dtype=np.float64)
    z_lo, z_span = z.min(), max(float(np.ptp(z)), 1e-9)
    order = np.argsort(cell + (z - z_lo) * (0.9 / z_span))
    cs, zs = cell[order], z[order]
    new = np.ones(len(zs), dtype=bool)
    new[1:] = cs[1:] != cs[:-1]
    start = np.flatnonzero(new)
    count = np.diff(np.append(start, len(zs)))
    med = 0.5 * (zs[start + (count - 1) // 2] + zs[start + count // 2])
    first = cs[start]
    return np.stack([first // n_col + r0, first % n_col + c0], axis=1), med


# -- terrain.npz ---------------------------------------------------------------------------
def save_terrain(path: str | Path, terrain: TerrainMap) -> None:
    """Writes ``terrain`` to ``path`` (npz, compressed, atomically): the grid's geometry,
    a bit mask of the known cells and their heights (and times, if dated) in row-major
    order."""
    known = terrain.known
    buf = io.BytesIO()
    dated = {} if terrain.times is None else {"times": terrain.times[known].astype(np.float32)}
    np.savez_compressed(
        buf,
        **dated,
        format=np.array(FORMAT),
        version=np.array(VERSION, dtype=np.int64),
        origin=np.array([terrain.x0, terrain.y0], dtype=np.float64),
        res_m=np.array(terrain.res_m, dtype=np.float64),
        shape=np.array(terrain.shape, dtype=np.int64),
        known=np.packbits(known.ravel()),
        heights=terrain.heights[known].astype(np.float32),
        frames=np.array(terrain.frames, dtype=np.int64),
        world=np.array(terrain.world),
    )
    atomic_write_bytes(path, buf.getvalue())


def _read_npz(path: Path, bad) -> dict:
    if not path.is_file():
        raise bad("no such terrain file")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise bad(f"not a readable npz file (truncated or corrupt?): {e}") from None


_KEYS = ("format", "version", "origin", "res_m", "shape", "known", "heights")


def load_terrain(path: str | Path) -> TerrainMap:
    """Reads a ``save_terrain`` file; ``TerrainError`` naming the file and field if bad."""
    path = Path(path)

    def bad(msg: str) -> TerrainError:
        return TerrainError(f"{path}: {msg}")

    data = _read_npz(path, bad)
    missing = [k for k in _KEYS if k not in data]
    if missing:
        raise bad(f"missing field(s) {', '.join(missing)}")
    if str(data["format"]) != FORMAT:
        raise bad(f"field 'format' is {str(data['format'])!r}, expected {FORMAT!r}")
    if data["version"].shape != () or int(data["version"]) != VERSION:
        raise bad(f"field 'version' is {data['version']!r}; this reader knows version {VERSION}")
    origin, res, shape = data["origin"], data["res_m"], data["shape"]
    if origin.shape != (2,) or not np.all(np.isfinite(origin)):
        raise bad(f"field 'origin' must be 2 finite numbers [m], got shape {origin.shape}")
    if res.shape != () or not float(res) > 0:
        raise bad(f"field 'res_m' must be one number > 0, got {res!r}")
    if shape.shape != (2,) or np.any(shape < 1):
        raise bad(f"field 'shape' must be 2 positive integers (H, W), got {shape!r}")
    H, W = (int(s) for s in shape)
    if data["known"].dtype != np.uint8 or data["known"].shape != ((H * W + 7) // 8,):
        raise bad(f"field 'known' must be {(H * W + 7) // 8} packed bytes for a {H}x{W} grid")
    known = np.unpackbits(data["known"])[: H * W].astype(bool)
    heights = data["heights"]
    if heights.ndim != 1 or len(heights) != int(known.sum()):
        raise bad(f"field 'heights' must hold {int(known.sum())} values (one per known cell), "
                  f"got shape {heights.shape}")  # fmt: skip
    if not np.all(np.isfinite(heights)):
        raise bad("field 'heights' holds non-finite values")
    grid = np.full(H * W, np.nan, dtype=np.float32)
    grid[known] = heights
    frames = int(data["frames"]) if "frames" in data else 0
    world = str(data["world"]) if "world" in data else ""
    return TerrainMap(float(origin[0]), float(origin[1]), float(res), grid.reshape(H, W),
                      frames, world, _read_times(data, known, (H, W), bad))  # fmt: skip


def _read_times(data: dict, known: np.ndarray, shape, bad) -> np.ndarray | None:
    """The optional field 'times' as an (H, W) grid (None when absent)."""
    if "times" not in data:
        return None
    t = data["times"]
    n = int(known.sum())
    if t.shape != (n,) or not np.all(np.isfinite(t)):
        raise bad(f"field 'times' must hold {n} finite values (one per known cell) [s], "
                  f"got shape {t.shape}")  # fmt: skip
    times = np.full(known.shape, np.nan, dtype=np.float32)
    times[known] = t
    return times.reshape(shape)
