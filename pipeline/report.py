"""Reports of a run: plots (matplotlib Agg), the drone-view video, CSV logs, terminal tables.

Everything here only draws or writes what the loop measured; nothing feeds back into it.
"""

from __future__ import annotations

import io
import math
from pathlib import Path

import cv2
import numpy as np

from uavguide.config import atomic_write_bytes, atomic_write_text


def pyplot():
    """matplotlib.pyplot on the Agg backend (imported on first use: ~0.3 s)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


class Plotter:
    """Draws a run's plots (module-level functions that write a file): each at once, or
    a mission's all at its end, two at a time.

    ``background=False``: ``submit`` draws at once, here. ``background=True``: a helper
    process starts now at idle priority (it imports matplotlib on CPU the mission leaves
    idle); ``submit`` only records the job (a plot drawn beside a flight takes CPU from
    its loop); ``close()`` draws the last job here while the helper draws the others,
    waits for them, and raises the first failure, naming its plot. Arguments reach the
    helper pickled: send arrays (``map_plot_args``), not worlds.
    """

    def __init__(self, background: bool = False):
        self.background = bool(background)
        self._pool = None
        self._jobs: list[tuple] = []
        if self.background:
            import concurrent.futures

            from uavguide import spawn

            self._pool = concurrent.futures.ProcessPoolExecutor(
                1, mp_context=spawn.context(), initializer=_plot_helper_start
            )
            with spawn.main_hidden():  # the helper starts with its first job
                self._pool.submit(int)

    def submit(self, fn, *args) -> None:
        if not self.background:
            fn(*args)
            return
        if self._pool is None:
            raise RuntimeError("Plotter: submit after close")
        self._jobs.append((fn, args))

    def close(self) -> None:
        """Draw the recorded jobs and wait for them; raise the first failure."""
        jobs, self._jobs = self._jobs, []
        if not jobs:
            self.abort()
            return
        errors: dict[int, Exception] = {}  # by job: the first one's is raised
        try:
            futures = [self._pool.submit(fn, *args) for fn, args in jobs[:-1]]
            fn, args = jobs[-1]
            try:
                fn(*args)
            except Exception as e:
                errors[len(jobs) - 1] = e
            for k, job in enumerate(futures):
                try:
                    job.result()
                except Exception as e:
                    errors[k] = e
        finally:
            self.abort(wait=False)  # its files are written: not its exit (~0.3 s)
        if errors:
            k = min(errors)
            e = errors[k]
            raise RuntimeError(f"plot {jobs[k][0].__name__} failed: {type(e).__name__}: {e}") from e

    def abort(self, wait: bool = True) -> None:
        """Stop the helper, dropping the jobs not drawn (after a failure elsewhere);
        ``wait``: for the helper to exit."""
        self._jobs = []
        if self._pool is not None:
            self._pool.shutdown(wait=wait, cancel_futures=True)
            self._pool = None

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *_) -> None:
        if exc_type is None:
            self.close()
        else:  # the caller's error is the one to see
            self.abort()


def _plot_helper_start() -> None:
    """The plot helper's start: idle priority (it warms up on CPU the mission leaves
    idle: set-up waits, the map's build), matplotlib ready for the first job."""
    from uavguide.pipeline.runtime import idle_priority

    idle_priority()
    warm_pyplot()


def warm_pyplot() -> None:
    """Import matplotlib and pay its first-figure costs (fonts, the PNG writer: ~0.5 s)
    on a small figure, where a process would otherwise wait (a flight's set-up)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(2, 2))
    sc = ax.scatter([0.0, 1.0], [0.0, 1.0], c=[0.0, 1.0], s=3, label="x")
    fig.colorbar(sc, ax=ax, label="x")
    ax.set_title("x")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(io.BytesIO(), format="png", dpi=110)
    plt.close(fig)


def _save_figure(fig, path: Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    atomic_write_bytes(path, buf.getvalue())


# -- tables and CSV ------------------------------------------------------------------------
def _fmt(v) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
    return str(v)


def format_table(rows: list[dict], columns: list[str] | None = None) -> str:
    """Fixed-width text table of ``rows`` (dicts), columns in first-seen order."""
    if not rows:
        return "(no rows)"
    if columns is None:
        columns = []
        for r in rows:
            columns += [c for c in r if c not in columns]
    cells = [[_fmt(r.get(c, "")) for c in columns] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(columns)]
    line = "  ".join(c.ljust(w) for c, w in zip(columns, widths, strict=True))
    sep = "  ".join("-" * w for w in widths)
    body = ["  ".join(x.rjust(w) for x, w in zip(row, widths, strict=True)) for row in cells]
    return "\n".join([line, sep, *body])


def write_csv(path: Path, columns: dict[str, np.ndarray]) -> None:
    """Columns of equal length -> CSV with a header row (atomic)."""
    names = list(columns)
    arrays = [np.asarray(columns[n]) for n in names]
    n = len(arrays[0]) if arrays else 0
    if any(len(a) != n for a in arrays):
        raise ValueError("write_csv: columns differ in length")
    out = io.StringIO()
    out.write(",".join(names) + "\n")
    if n:
        table = np.column_stack([a.astype(float) for a in arrays])
        np.savetxt(out, table, delimiter=",", fmt="%.6g")
    atomic_write_text(path, out.getvalue())


# -- plots ---------------------------------------------------------------------------------
def plot_trajectory(
    path: Path,
    true_centerline: np.ndarray,
    map_centerline: np.ndarray,
    car_xy: np.ndarray,
    cross_track: np.ndarray,
    title: str = "",
    drone_xy: np.ndarray | None = None,
) -> None:
    """Top view: true road, map, the car's path coloured by |cross-track error| [m]."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(9, 8))
    ax.plot(
        true_centerline[:, 0],
        true_centerline[:, 1],
        "-",
        color="0.6",
        lw=6,
        alpha=0.35,
        label="true road (centre line)",
    )
    ax.plot(map_centerline[:, 0], map_centerline[:, 1], "b--", lw=0.8, label="map centre line")
    if drone_xy is not None and len(drone_xy):
        ax.plot(
            drone_xy[:, 0], drone_xy[:, 1], "-", color="tab:green", lw=0.6, alpha=0.6, label="drone"
        )
    if len(car_xy):
        e = np.abs(np.asarray(cross_track))
        sc = ax.scatter(
            car_xy[:, 0],
            car_xy[:, 1],
            c=e,
            s=3,
            cmap="inferno_r",
            vmin=0.0,
            vmax=max(0.5, float(e.max()) if len(e) else 0.5),
        )
        fig.colorbar(sc, ax=ax, label="|cross-track error| [m]", shrink=0.8)
        ax.plot(*car_xy[0], "go", ms=8, label="start")
        ax.plot(*car_xy[-1], "rs", ms=8, label="car end")
    ax.set_aspect("equal")
    ax.set_xlabel("x (east) [m]")
    ax.set_ylabel("y (north) [m]")
    ax.set_title(title)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    _save_figure(fig, path)
    plt.close(fig)


def plot_timeseries(path: Path, log: dict[str, np.ndarray], title: str = "") -> None:
    """Speed vs profile, cross-track error, steering, estimate error, drone height."""
    plt = pyplot()
    t = log["t"]
    fig, axes = plt.subplots(5, 1, figsize=(10, 11), sharex=True)
    axes[0].plot(t, log["v_true"], label="car speed (true)")
    axes[0].plot(t, log["v_ref"], "--", label="profile speed")
    if "v_est" in log:
        axes[0].plot(t, log["v_est"], ":", label="estimated speed")
    axes[0].set_ylabel("speed [m/s]")
    axes[1].plot(t, log["cross_track"], label="true cross-track (chassis centre)")
    for lim in (-0.5, 0.5):
        axes[1].axhline(lim, color="r", lw=0.5)
    axes[1].set_ylabel("cross-track [m]")
    axes[2].plot(t, np.degrees(log["steer"]), label="road-wheel angle")
    axes[2].plot(t, np.degrees(log["steer_cmd"]), ":", label="command")
    axes[2].set_ylabel("steering [deg]")
    axes[3].plot(t, log["pos_err"], label="position error of the estimate")
    axes[3].set_ylabel("[m]")
    axes[4].plot(t, log["height_agl"], label="drone height above ground (true)")
    axes[4].plot(t, log["height_meas"], ":", label="measured from depth")
    axes[4].axhline(20.0, color="r", lw=0.5, label="20 m rule")
    axes[4].set_ylabel("height [m]")
    axes[4].set_xlabel("time [s]")
    for ax in axes:
        ax.legend(fontsize=8, loc="best")
        ax.grid(alpha=0.3)
    axes[0].set_title(title)
    # A fixed layout: tight_layout measured every tick label of the five axes, half the
    # plot's time (0.5 of 1.0 s on a loaded host), for the same margins every run.
    fig.subplots_adjust(left=0.075, right=0.985, top=0.965, bottom=0.045, hspace=0.12)
    _save_figure(fig, path)
    plt.close(fig)


def _map_errors(map_xy: np.ndarray, world) -> np.ndarray:
    """Each map sample's xy distance [m] to the true centre line (densified to 5 cm)."""
    from scipy.spatial import cKDTree

    s = np.arange(0.0, world.length + 1e-9, 0.05)
    x, y, _, _ = world.road_point(s)
    return cKDTree(np.column_stack([x, y])).query(map_xy)[0]


def map_plot_args(world, road_map, drone_xy: np.ndarray, title: str = "") -> tuple:
    """``plot_map``'s arguments after the path, for a map over its world: small arrays
    (the road's centre line and edges, the map's points and their errors), computed here,
    so that a plot helper gets no world."""
    x, y, _, yaw = world.road_point(world.s)
    half = world.road_width / 2
    nx, ny = -np.sin(yaw), np.cos(yaw)
    edges = [np.column_stack([x + sgn * half * nx, y + sgn * half * ny]) for sgn in (-1, 1)]
    map_xy = map_err = None
    if road_map is not None:
        map_xy = road_map.centerline[:, :2]
        map_err = _map_errors(map_xy, world)
    return (world.centerline[:, :2], edges, drone_xy, map_xy, map_err, title)


def plot_map(path: Path, true_xy, edges, drone_xy, map_xy=None, map_err=None, title="") -> None:
    """The map's centre line (``map_xy``, coloured by ``map_err`` [m]) over the true road
    (centre line ``true_xy``, ``edges``) and the drone's path (``map_plot_args``)."""
    plt = pyplot()

    fig, ax = plt.subplots(figsize=(8, 8))
    c = true_xy
    for edge in edges:
        ax.plot(edge[:, 0], edge[:, 1], color="0.7", lw=0.8)
    ax.plot(c[:, 0], c[:, 1], color="0.45", lw=0.8, ls="--", label="true centre line")
    if len(drone_xy):
        ax.plot(drone_xy[:, 0], drone_xy[:, 1], color="tab:blue", lw=0.8, alpha=0.7,
                label="drone path")  # fmt: skip
    if map_xy is not None:
        sc = ax.scatter(map_xy[:, 0], map_xy[:, 1], c=map_err, s=4, cmap="plasma", vmin=0.0,
                        vmax=max(0.3, float(map_err.max())), label="map", zorder=3)  # fmt: skip
        fig.colorbar(sc, ax=ax, shrink=0.7, label="map error [m]")
    ax.plot(*c[0, :2], "go", label="start")
    ax.plot(*c[-1, :2], "rs", label="end")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    _save_figure(fig, path)
    plt.close(fig)


# -- video ---------------------------------------------------------------------------------
def draw_overlay(
    rgb: np.ndarray,
    box=None,
    center=None,
    heading: float | None = None,
    path_uv: np.ndarray | None = None,
    estimate_uv=None,
    text: str = "",
    window: tuple[int, int, int, int] | None = None,
) -> np.ndarray:
    """Drone view (RGB) with the detection box, heading arrow, planned path and estimate.

    ``window``: (u0, v0, w, h) [px] the part of the view perception searched; ``box`` and
    ``center`` are then in its pixels, and it is drawn grey."""
    if window is not None:  # perception's window -> the view's pixels
        off = np.array(window[:2], dtype=float)
        box = None if box is None else np.asarray(box, float) + np.tile(off, 2)
        center = None if center is None else np.asarray(center, float) + off
    out = np.ascontiguousarray(rgb).copy()
    if path_uv is not None and len(path_uv) > 1:
        pts = np.round(path_uv).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(out, [pts], False, (40, 90, 255), 1, lineType=cv2.LINE_AA)
    if box is not None:
        x0, y0, x1, y1 = (int(round(float(b))) for b in box)
        cv2.rectangle(out, (x0, y0), (x1, y1), (255, 220, 0), 1)
    if center is not None:
        cu, cv_ = float(center[0]), float(center[1])
        if heading is not None and math.isfinite(heading):
            length = 20.0
            tip = (int(cu + length * math.cos(heading)), int(cv_ - length * math.sin(heading)))
            cv2.arrowedLine(out, (int(cu), int(cv_)), tip, (0, 230, 255), 1, tipLength=0.3)
    if estimate_uv is not None and np.all(np.isfinite(estimate_uv)):
        cv2.drawMarker(
            out, (int(estimate_uv[0]), int(estimate_uv[1])), (0, 200, 0), cv2.MARKER_CROSS, 8, 1
        )
    if text:
        cv2.putText(out, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (20, 20, 20), 1, cv2.LINE_AA)
    if window is not None:
        u0, v0, w, h = window
        cv2.rectangle(out, (u0, v0), (u0 + w - 1, v0 + h - 1), (150, 150, 150), 1)
    return out


class VideoWriter:
    """MP4 (mp4v) of RGB frames; written to a temporary name and moved into place on close,
    so a crashed run leaves no half-written video under the final name."""

    def __init__(self, path: Path, fps: float, size: tuple[int, int]):
        self.path = Path(path)
        self._tmp = self.path.with_name(f".{self.path.stem}.tmp.mp4")
        self._writer = cv2.VideoWriter(
            str(self._tmp), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), tuple(size)
        )
        if not self._writer.isOpened():
            raise RuntimeError(f"cannot open a video writer for {self._tmp}")
        self.frames = 0

    def write(self, rgb: np.ndarray) -> None:
        self._writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        self.frames += 1

    def close(self) -> None:
        if self._writer is None:
            return
        self._writer.release()
        self._writer = None
        self._tmp.replace(self.path)

    def abort(self) -> None:
        if self._writer is not None:
            self._writer.release()
            self._writer = None
        self._tmp.unlink(missing_ok=True)
