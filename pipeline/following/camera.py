"""The following drone's camera: each frame is taken at one control tick and measured at
the next, rendered meanwhile in a render process (``datasets.render_process``) or here.

A frame to register to the summer terrain is the whole view; perception reads only the
detection window of it, and the registration ~2,100 of its pixels (strided to
``LocaliserConfig.max_points``). With ``register_binning`` b > 1 such a frame is the
window at full resolution (with the car) plus the whole view read out binned b x b
(``Renderer.render``'s binning: one ray a block, the block mean's depth noise, as a
depth camera's decimation filter gives it): the registration gets as many points from
1 / b^2 of the rays. Either way the detection window's pixels are blanked in the
registration's depth: the car is not in the summer terrain.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uavguide.perception import camera


@dataclass
class RegistrationView:
    """What the map registration reads of a whole frame: its depth (H, W) [m] (0: no
    return; the detection window round the car blanked) and intrinsics K (3, 3)."""

    depth: np.ndarray
    K: np.ndarray


def registration_view(frame, window, binning: int = 1) -> RegistrationView:
    """The registration's view of a whole ``frame`` (a ``Frame``, binned ``binning`` x
    ``binning`` or not): at its blocks' resolution, with ``window`` (u0, v0, w, h) [px]
    (None: nothing) blanked, every block it touches."""
    b = int(binning)
    depth, K = frame.depth, np.asarray(frame.K, float)
    if b > 1:  # one value a block, repeated over its pixels: the blocks themselves
        depth, K = depth[::b, ::b], K.copy()
        K[:2] /= b  # block j's centre is pixel b j + b / 2 (pixel centres at +0.5)
    depth = np.array(depth, dtype=np.float32, copy=True)
    if window is not None:
        u0, v0, w, h = (int(v) for v in window)
        depth[v0 // b : -(-(v0 + h) // b), u0 // b : -(-(u0 + w) // b)] = 0.0
    return RegistrationView(depth=depth, K=K)


class DroneCamera:
    """The drone's camera, a tick late: ``take`` starts the frame of this tick (rendered
    whole in the render process, or here), ``collect`` hands it over at the next tick.

    ``rc``: the ``RenderConfig``; ``timer``: the loop's (the wait for the render process
    is its ``render_wait``); ``use_process``: render in ``render_process``, or in a render
    process of its own when that is None. With ``whole_views`` (a video) views render
    whole and perception's window is cut out of them here. ``register_binning`` (module
    doc): a frame to register is the window plus the whole view binned so."""

    def __init__(self, world, rc, outputs, rng, timer, whole_views: bool,
                 use_process: bool, render_process=None, register_binning: int = 1):  # fmt: skip
        from uavguide.datasets.render_process import RenderProcess

        self.world, self.rc, self.outputs, self.rng, self.timer = world, rc, outputs, rng, timer
        self.whole_views = whole_views
        self.register_binning = int(register_binning)
        # the render process starts first (or is the caller's: a mission's mapping flight
        # hands its own on); it builds its scene while the loop sets up
        self.proc, self.own_proc = None, render_process is None
        if use_process:
            if render_process is not None:
                render_process.check_casts_for(rc)
            self.proc = render_process or RenderProcess(world, rc, cast_threads=1)
            self.proc.configure(rc)  # whole frames there: rendered in this run's look
        # this process's renderer, built at its first use: with a render process never
        self._renderer = None
        # (frame, or None while the render process renders it; window; t; whole: rendered
        # whole; tag; register: a frame to register; binned: its whole view rendered apart,
        # binned)
        self._taken = None

    def wait_ready(self) -> None:
        if self.proc is not None:
            self.proc.wait_ready()  # its start-up is setup, not loop time

    @property
    def renderer(self):
        if self._renderer is None:
            from uavguide.datasets.render import Renderer

            self._renderer = Renderer(self.world, self.rc)
        return self._renderer

    def take(self, pose: camera.Pose, window, car_pose: tuple, t: float, whole: bool = False,
             tag=None) -> None:  # fmt: skip
        """Start the frame of view ``pose`` (the true pose; ``window``: perception's part of
        it, or None) with the car at ``car_pose`` (x, y, yaw), taken at ``t``; ``whole``: a
        frame to register to the map, its whole view rendered too (binned, with a window
        and ``register_binning`` > 1; module doc); ``tag``: what the loop knew when it
        took the frame, handed back with it."""
        register, b = whole, self.register_binning
        binned = register and window is not None and not self.whole_views and b > 1
        whole = (register or self.whole_views) and not binned
        cast_window = None if whole else window
        frame = None
        if self.proc is not None:
            self.proc.submit(pose, self.outputs, window=cast_window, car=car_pose,
                             whole_binning=b if binned else 0)  # fmt: skip
        else:
            from uavguide.datasets.render_process import render_frame

            frame = render_frame(self.renderer, pose, self.rng, self.outputs, cast_window,
                                 car_pose, whole_binning=b if binned else 0)  # fmt: skip
        self._taken = (frame, window, t, whole, tag, register, binned)

    def collect(self):
        """The frame taken at the last tick as ``((frame, seen, register), its time, its
        tag)``, ``seen`` being what perception reads of it (the frame, or its window cut
        from a whole view), ``register`` the ``RegistrationView`` of a frame taken to
        register (None otherwise); None when the last tick took none."""
        if self._taken is None:
            return None
        (frame, window, t_taken, whole, tag, register, binned), self._taken = self._taken, None
        if frame is None:
            frame = self.proc.result()
            self.timer.lap("render_wait")  # the render process still rendering
        if binned:  # the window, and the whole view binned
            frame, view = frame
            view = registration_view(view, window, self.register_binning)
            return (frame, frame, view), t_taken, tag
        register = registration_view(frame, window) if register else None
        if whole and window is not None:
            from uavguide.datasets.render import crop_frame

            return (frame, crop_frame(frame, window), register), t_taken, tag
        return (frame, frame, register), t_taken, tag

    def cpu_seconds(self) -> float:
        """The render process's CPU time so far [s] (0 without one)."""
        return self.proc.cpu_seconds() if self.proc is not None else 0.0

    def drain(self) -> None:
        """Wait for the frame still rendering in the render process (it belongs to the run)."""
        if self.proc is not None:
            self.proc.drain()
            self._taken = None

    def close(self) -> None:
        """Release the render process (stopped if it is this camera's own); a closed
        camera renders in this process."""
        if self.proc is not None:
            self.proc.release(owned=self.own_proc)
            self.proc = None
