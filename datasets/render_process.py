"""A ``Renderer`` in a child process, so that rendering overlaps the caller's own work.

Open3D's ray casting holds the GIL, so a thread would not overlap; the child builds its
renderer from the world it is handed and serves frames, scene casts and look changes over
a pipe (``RenderProcess``).
"""

from __future__ import annotations

import contextlib
import time

import numpy as np

from uavguide.datasets.render import Frame, RenderConfig, Renderer, SceneCast
from uavguide.perception import camera


def _send_quietly(conn, obj) -> None:
    """Send ``obj``; a child that died first is reported by the next receive instead."""
    with contextlib.suppress(BrokenPipeError, EOFError, OSError):
        conn.send(obj)


def _pose_tuple(pose: camera.Pose) -> tuple:
    return (pose.x, pose.y, pose.z, pose.roll, pose.pitch, pose.yaw)


def _serve(conn, world, config: RenderConfig, cast_threads: int) -> None:
    """Child process: render the frames asked for over ``conn`` until it sends None."""
    try:
        if world is None:  # sent after the start (see RenderProcess.__init__)
            world = conn.recv()
        renderer = Renderer(world, config)
        renderer.cast_threads = cast_threads
        renderer.build_scene()  # now, not at the first frame
        rng = np.random.default_rng(config.seed)
        conn.send(("ready", None))
    except BaseException as e:  # reported to the parent, which raises
        conn.send(("error", f"{type(e).__name__}: {e}"))
        return
    while True:
        job = conn.recv()
        if job is None:
            return
        kind, pose, arg = job
        try:
            if kind == "cpu":  # this process's CPU seconds so far (the caller's accounting)
                conn.send(("cpu", time.process_time()))
            elif kind == "cast":  # the scene alone, for the parent to finish
                window, threads = arg
                renderer.cast_threads = cast_threads if threads is None else threads
                c = renderer.cast_scene(camera.Pose(*pose), window=window)
                conn.send(("cast", (c.t, c.tri, c.window)))
            elif kind == "configure":  # frames from now on: another look, noise and seed
                renderer = renderer.sharing_scene(arg)
                rng = np.random.default_rng(arg.seed)
                conn.send(("configured", None))
            else:
                outputs, window, car, binning, whole_binning = arg
                renderer.cast_threads = cast_threads
                f = render_frame(renderer, camera.Pose(*pose), rng, outputs, window, car,
                                 binning, whole_binning)  # fmt: skip
                conn.send(("frame", f))
        except BaseException as e:  # reported to the parent
            conn.send(("error", f"{type(e).__name__}: {e}"))


def render_frame(renderer: Renderer, pose: camera.Pose, rng, outputs, window=None, car=None,
                 binning: int = 1, whole_binning: int = 0):  # fmt: skip
    """One frame as ``RenderProcess.submit`` asks for it, rendered by ``renderer`` (in the
    child process, or in the caller's when it renders here): the car at ``car`` (x, y,
    yaw; None: none), then with ``whole_binning`` b > 0 also the whole view binned b x b,
    depth only and without the car, its noise drawn next; (frame, that whole frame) then."""
    renderer.set_car(*(car if car is not None else (None,)))  # None: no car
    f = renderer.render(pose, rng=rng, outputs=outputs, window=window, binning=binning)
    if not whole_binning:
        return f
    renderer.set_car(None)
    return f, renderer.render(pose, rng=rng, outputs=("depth",), binning=whole_binning)


class RenderProcess:
    """A ``Renderer`` of ``world`` in a child process, so that one frame renders while the
    caller works on the previous one: Open3D's ray casting holds the GIL, so a thread
    would not overlap. ``submit(pose, outputs)`` starts a frame, ``result()`` waits for it
    (a ``Frame``; no car). The child draws noise from its own generator seeded with
    ``config.seed``, in submission order: the same frames as ``Renderer(world,
    config).render(pose)`` with no rng argument, in the same order. ``submit_cast(pose,
    window)`` / ``result_cast()`` cast only the scene (the drone pose decides it), for the
    caller's own ``Renderer.finish`` to add the car where it is by then and the noise
    from the caller's generator. ``cast_threads``: Open3D threads of the child's casts
    (1 leaves the other core to the caller)."""

    def __init__(self, world, config: RenderConfig | None = None, cast_threads: int = 1):
        """Start the process; ``world=None`` starts it without one (its imports then
        overlap the caller building the world): hand it over with ``provide_world``."""
        from uavguide import spawn

        self.config = config if config is not None else RenderConfig()
        self.K = self.config.intrinsics.K
        ctx = spawn.context()
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(child, None, self.config, cast_threads),
                                 daemon=True, name="uavguide-render")  # fmt: skip
        with spawn.main_hidden():  # the child needs only uavguide's modules
            self._proc.start()
        child.close()
        self._sender = None
        self._pending: camera.Pose | None = None
        self._pending_kind = ""
        self._ready = False  # the child builds its scene while the caller goes on
        if world is not None:
            self.provide_world(world)

    def provide_world(self, world) -> None:
        """Hand the child its world (once). It goes over the pipe from a thread: a write
        of megabytes blocks until the child reads it, after its own imports (about a
        second), and this process has its own set-up to do meanwhile. A ``World`` goes
        with its meshes if they are built (tens of MB; the child then skips building
        them), else without."""
        import threading

        if self._sender is not None:
            raise RuntimeError("RenderProcess.provide_world: the world was given already")
        self._sender = threading.Thread(target=_send_quietly,
                                        args=(self._conn, world),
                                        daemon=True, name="uavguide-render-send")  # fmt: skip
        self._sender.start()

    def wait_ready(self) -> None:
        """Block until the child has built its renderer (raises its start-up error)."""
        if not self._ready:
            if self._sender is None:
                raise RuntimeError("RenderProcess: no world was given (provide_world)")
            self._receive("ready")
            self._sender.join()
            self._ready = True

    def _receive(self, expect: str):
        try:
            kind, payload = self._conn.recv()
        except EOFError:
            raise RuntimeError("render process died") from None
        if kind == "error":
            raise RuntimeError(f"render process: {payload}")
        if kind != expect:
            raise RuntimeError(f"render process sent {kind!r}, expected {expect!r}")
        return payload

    def configure(self, config: RenderConfig) -> None:
        """Render the frames submitted from now on with ``config``'s look, noise and seed
        (a fresh noise generator seeded ``config.seed``, as a new ``Renderer``'s), in the
        scene the child has; its camera must be this process's (``check_casts_for``).
        The child builds that renderer while the caller goes on: the next job waits."""
        self.check_casts_for(config)
        if self._pending is not None:
            raise RuntimeError("RenderProcess.configure: the previous job was not collected")
        self.wait_ready()
        self._conn.send(("configure", None, config))
        self._pending, self._pending_kind = config, "configured"  # a job in flight too
        self.config = config

    def _collect_configure(self) -> None:
        if self._pending_kind == "configured" and self._pending is not None:
            self._pending = None
            self._receive("configured")

    def submit(self, pose: camera.Pose, outputs=("depth",), window=None, car=None,
               binning: int = 1, whole_binning: int = 0) -> None:  # fmt: skip
        """Start a frame (``Renderer.render``); ``result()`` collects it. ``window``
        (u0, v0, w, h) or None; ``car`` (x, y, yaw) puts the car there for this frame (as
        ``Renderer.set_car``), None renders none; ``binning`` as ``Renderer.render``'s.
        ``whole_binning`` b > 0: the whole view is rendered too, binned b x b, depth
        only and without the car, after the frame (its noise drawn next); ``result()``
        then gives (frame, that whole frame)."""
        self._collect_configure()
        if self._pending is not None:
            raise RuntimeError("RenderProcess.submit: the previous frame was not collected")
        self.wait_ready()
        win = None if window is None else tuple(int(v) for v in window)
        car = None if car is None else tuple(float(v) for v in car)
        job = (tuple(outputs), win, car, int(binning), int(whole_binning))
        self._conn.send(("frame", _pose_tuple(pose), job))
        self._pending = pose
        self._pending_kind = "frame"

    def submit_cast(self, pose: camera.Pose, window=None, threads: int | None = None) -> None:
        """Start the scene's cast of a frame (``Renderer.cast_scene``: no car, no noise;
        ``window`` (u0, v0, w, h) or None); ``result_cast()`` collects it. ``threads``:
        Open3D threads for this cast (None: the process's ``cast_threads``)."""
        self._collect_configure()
        if self._pending is not None:
            raise RuntimeError("RenderProcess.submit_cast: the previous job was not collected")
        self.wait_ready()
        win = None if window is None else tuple(int(v) for v in window)
        self._conn.send(("cast", _pose_tuple(pose), (win, threads)))
        self._pending = pose
        self._pending_kind = "cast"

    def result_cast(self) -> SceneCast:
        """The ``SceneCast`` of the last ``submit_cast`` (waits for it); finish it with
        the parent's ``Renderer.finish``."""
        if self._pending is None or self._pending_kind != "cast":
            raise RuntimeError("RenderProcess.result_cast: no cast was submitted")
        pose, self._pending = self._pending, None
        t, tri, window = self._receive("cast")
        return SceneCast(t=t, tri=tri, pose=pose, window=window)

    def result(self) -> Frame | tuple[Frame, Frame]:
        """The frame of the last ``submit`` (waits for it): a ``Frame``, or (frame, whole
        binned frame) when it asked for ``whole_binning``."""
        if self._pending is None or self._pending_kind != "frame":
            raise RuntimeError("RenderProcess.result: no frame was submitted")
        self._pending = None
        return self._receive("frame")

    def check_casts_for(self, config: RenderConfig) -> None:
        """Raise unless this process casts the frames of ``config`` (its camera: the
        look, noise and seed of a cast do not matter, they are added by ``finish``)."""
        mine, theirs = self.config, config
        keys = ("width", "height", "hfov_deg")
        bad = [k for k in keys if getattr(mine, k) != getattr(theirs, k)]
        if bad:
            raise ValueError(f"render process casts a {mine.width}x{mine.height} "
                             f"{mine.hfov_deg} deg camera, not {theirs.width}x{theirs.height}"
                             f" {theirs.hfov_deg} deg ({', '.join(bad)} differ)")  # fmt: skip

    def cpu_seconds(self) -> float:
        """The render process's CPU time so far [s] (user + system, all its threads):
        the difference of two calls is what a flight cost it. Call it between frames
        (a ``configure`` in flight is collected first)."""
        self._collect_configure()
        if self._pending is not None:
            raise RuntimeError("RenderProcess.cpu_seconds: a job is in flight")
        self.wait_ready()
        self._conn.send(("cpu", None, None))
        return float(self._receive("cpu"))

    def drain(self) -> None:
        """Collect and drop a job still in flight (the process can then take new ones)."""
        if self._pending is not None and self._proc is not None:
            self._pending = None
            self._receive(self._pending_kind)

    def release(self, owned: bool) -> None:
        """Done with it: close it if the caller ``owned`` it, else leave it ready for its
        owner (a job still in flight is collected and dropped)."""
        if owned:
            self.close()
        else:
            self.drain()

    def close(self) -> None:
        if self._proc is None:
            return
        try:
            if self._pending is not None:
                self._conn.recv()
            if self._sender is None:  # never given a world: it waits for one
                self._proc.terminate()
            else:
                self.wait_ready()  # a child still starting would miss the stop
            self._conn.send(None)
        except (BrokenPipeError, EOFError, OSError, RuntimeError):
            pass
        self._proc.join(timeout=5.0)
        if self._proc.is_alive():
            self._proc.terminate()
        self._conn.close()
        self._proc = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
