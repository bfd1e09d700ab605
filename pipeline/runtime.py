"""CPU sharing in the closed loops (2 cores: the render process takes one, the loop the
other). Measured side by side on world1 mapping flights (docs/BENCHMARKS.md): OpenCV's
own worker threads and a map worker at normal priority each take CPU from the render
and the loop, whose frames are the critical path."""

from __future__ import annotations

import contextlib
import os
import threading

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
