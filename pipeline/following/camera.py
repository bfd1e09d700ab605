"""The following drone's camera: each frame is taken at one control tick and measured at
the next, rendered meanwhile in a render process (``datasets.render_process``) or here."""

from __future__ import annotations

from uavguide.perception import camera


class DroneCamera:
    """The drone's camera, a tick late: ``take`` starts the frame of this tick (rendered
    whole in the render process, or here), ``collect`` hands it over at the next tick.

    ``rc``: the ``RenderConfig``; ``timer``: the loop's (the wait for the render process
    is its ``render_wait``); ``use_process``: render in ``render_process``, or in a render
    process of its own when that is None. With ``whole_views`` (a video) views render
    whole and perception's window is cut out of them here."""

    def __init__(self, world, rc, outputs, rng, timer, whole_views: bool,
                 use_process: bool, render_process=None):  # fmt: skip
        from uavguide.datasets.render_process import RenderProcess

        self.world, self.rc, self.outputs, self.rng, self.timer = world, rc, outputs, rng, timer
        self.whole_views = whole_views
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
        # (frame, or None while the render process renders it; window; t; whole; tag)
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
        it, or None) with the car at ``car_pose`` (x, y, yaw), taken at ``t``; ``whole``:
        render the whole view even with a window (a frame to register to the map);
        ``tag``: what the loop knew when it took the frame, handed back with it."""
        whole = whole or self.whole_views
        cast_window = None if whole else window
        frame = None
        if self.proc is not None:
            self.proc.submit(pose, self.outputs, window=cast_window, car=car_pose)
        else:
            self.renderer.set_car(*car_pose)
            frame = self.renderer.render(pose, rng=self.rng, outputs=self.outputs,
                                         window=cast_window)  # fmt: skip
        self._taken = (frame, window, t, whole, tag)

    def collect(self):
        """The frame taken at the last tick as ``((frame, seen), its time, its tag)``,
        ``seen`` being what perception reads of it (the frame, or its window cut from a
        whole view); None when the last tick took none."""
        if self._taken is None:
            return None
        (frame, window, t_taken, whole, tag), self._taken = self._taken, None
        if frame is None:
            frame = self.proc.result()
            self.timer.lap("render_wait")  # the render process still rendering
        if whole and window is not None:
            from uavguide.datasets.render import crop_frame

            return (frame, crop_frame(frame, window)), t_taken, tag
        return (frame, frame), t_taken, tag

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
