"""Processes and priorities of the closed loops: a camera whose frames render in a child
process (``LatentCamera``), a low-priority worker for work only needed after the loop
(``Worker``), and CPU sharing (2 cores: the render process takes one, the loop the
other). Measured side by side on world1 mapping flights (docs/BENCHMARKS.md): OpenCV's
own worker threads and a map worker at normal priority each take CPU from the render
and the loop, whose frames are the critical path."""

from __future__ import annotations

import concurrent.futures
import contextlib
import os
import threading
from dataclasses import dataclass

import cv2

MAP_WORKER_NICE = 10  # niceness of work only needed after the loop (the map frames)


@contextlib.contextmanager
def cv2_threads(n: int = 1):
    """Run the block with OpenCV limited to ``n`` threads (the old count restored after).
    Loop frames are small: OpenCV's parallel rows gain little and contend with the render."""
    old = cv2.getNumThreads()
    cv2.setNumThreads(int(n))
    try:
        yield
    finally:
        cv2.setNumThreads(old)


def lower_thread_priority(nice: int = MAP_WORKER_NICE) -> None:
    """Lower the calling thread's scheduling priority by ``nice`` (Linux: a thread is a
    task of its own; elsewhere, or where not permitted, nothing changes)."""
    with contextlib.suppress(AttributeError, OSError):
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)


def idle_priority() -> None:
    """Run the calling process only on CPU nothing else wants (Linux ``SCHED_IDLE``; a
    high niceness elsewhere, or where not permitted). For a helper that may start early
    and wait: at niceness 10 alone it still took ~5 % of a busy core, which slowed the
    flight it started beside by as much (measured, docs/BENCHMARKS.md)."""
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    except (AttributeError, OSError):
        with contextlib.suppress(AttributeError, OSError):
            os.nice(19)


# ---------------------------------------------------------------------- the camera
@dataclass
class Seen:
    """A rendered frame with its tick index and the pose estimate at its capture."""

    frame: object
    k: int
    pose_est: object


class LatentCamera:
    """A loop's camera with one tick of latency: ``capture`` takes this tick's frame and
    returns the previous one (None on the first tick) to act on now; ``finish`` collects
    this tick's. Frames render in ``proc`` (a ``datasets.render.RenderProcess``, left
    open for the caller) or, with none, in one of its own when ``in_process`` is False,
    else here. Noise is drawn in tick order either way: the same frames."""

    def __init__(self, world, rc, proc=None, in_process: bool = False):
        from uavguide.datasets.render import Renderer
        from uavguide.datasets.render_process import RenderProcess

        self.proc, self.renderer = None, None
        self.job: tuple | None = None  # (k, pose_est) of the frame rendering
        self.frame = None  # the frame rendered here this tick
        self.pending: Seen | None = None  # the frame to act on next tick
        self.own = proc is None  # a given render process is the caller's to close
        if proc is not None:
            proc.check_casts_for(rc)
            self.proc = proc
        elif not in_process:
            self.proc = RenderProcess(world, rc, cast_threads=1)
        else:
            self.renderer = Renderer(world, rc)  # its own generator, seeded with rc.seed
        self.K = self.proc.K if self.proc is not None else self.renderer.K

    def capture(self, pose_true, k: int, pose_est, outputs, binning: int = 1) -> Seen | None:
        if self.proc is not None:
            self.proc.submit(pose_true, outputs, binning=binning)
        else:
            self.frame = self.renderer.render(pose_true, outputs=outputs, binning=binning)
        self.job = (k, pose_est)
        return self.pending

    def finish(self) -> None:
        if self.job is not None:
            k, pose_est = self.job
            frame = self.proc.result() if self.proc is not None else self.frame
            self.pending, self.job, self.frame = Seen(frame, k, pose_est), None, None

    def wait_ready(self) -> None:
        if self.proc is not None:
            self.proc.wait_ready()

    def close(self) -> None:
        if self.proc is not None:
            self.proc.release(owned=self.own)

    def render_cpu_s(self) -> float:
        """The render process's CPU seconds so far (0 when frames render here)."""
        return self.proc.cpu_seconds() if self.proc is not None else 0.0


# ---------------------------------------------------------------------- the worker
class Job:
    """Work sent to a ``Worker``: its future, and its arguments until it is done (the
    caller may cancel it and do it itself)."""

    def __init__(self, future: concurrent.futures.Future, args: tuple):
        self.args: tuple | None = args
        self.future = future
        self.future.add_done_callback(self._done)

    def _done(self, _future) -> None:
        self.args = None  # its inputs (a depth frame) are no longer needed


def drain(jobs: list, here) -> list:
    """The results of ``jobs`` (``Job``s, in submission order) once the loop is over: the
    jobs the worker has not started are done here (``here(*job.args)``), from the last
    back, while the worker goes on from the first (it lags behind the loop at its lower
    priority; so the backlog takes both cores)."""
    out: list = [None] * len(jobs)
    mine = set()
    for i in reversed(range(len(jobs))):
        args = jobs[i].args
        if args is None or not jobs[i].future.cancel():
            break  # the worker has it (or had it): this one and all before it are its
        out[i] = here(*args)
        mine.add(i)
    for i, job in enumerate(jobs):
        if i not in mine:
            out[i] = job.future.result()
    return out


class Worker:
    """Work only needed after the loop, at lower priority: ``submit(fn, *args)`` returns a
    ``Job``. ``in_process``: run each job here at once; else in one worker process started
    with ``init(*initargs)`` from a thread at niceness ``MAP_WORKER_NICE`` (a child
    inherits its starting thread's niceness, so even its imports take only CPU the loop
    and the render process leave). ``fn``, ``init`` and the arguments must pickle."""

    def __init__(self, init, initargs: tuple, in_process: bool = False):
        self.pool = None
        if in_process:
            init(*initargs)
            return
        from uavguide import spawn

        self.pool = concurrent.futures.ProcessPoolExecutor(
            1, mp_context=spawn.context(), initializer=init, initargs=initargs
        )

        def start():
            lower_thread_priority()
            with spawn.main_hidden():
                self.pool.submit(int)

        starter = threading.Thread(target=start, name="worker-start")
        starter.start()
        starter.join()

    def submit(self, fn, *args) -> Job:
        if self.pool is not None:
            return Job(self.pool.submit(fn, *args), args)
        future: concurrent.futures.Future = concurrent.futures.Future()
        future.set_result(fn(*args))
        return Job(future, args)

    def shutdown(self, wait: bool = False) -> None:
        """Stop the worker; ``wait=False``: its pending jobs are cancelled and the process
        is terminated, mid-job too (the caller has what it needs, or is being stopped), so
        this process's exit does not wait for it."""
        if self.pool is None:
            return
        self.pool.shutdown(wait=wait, cancel_futures=True)
        if not wait:
            terminate = getattr(self.pool, "terminate_workers", None)  # Python >= 3.14
            if terminate is not None:
                terminate()
            else:
                for proc in list((getattr(self.pool, "_processes", None) or {}).values()):
                    proc.terminate()
