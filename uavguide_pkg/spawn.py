"""Starting child processes the one way uavguide does: ``spawn`` (no fork of a process
that holds Open3D, ONNX Runtime or OpenMP threads), with the caller's main script hidden
while the child starts.

Spawn re-runs the parent's ``__main__`` file in the child (as ``__mp_main__``) unless the
module has no ``__file__``; a user's script without an ``if __name__ == "__main__"``
guard would then run again inside every child (fly again, train again). The children
need only uavguide's modules, so the script is hidden for the start.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import sys


def context():
    """The multiprocessing context of every uavguide child process."""
    return mp.get_context("spawn")


@contextlib.contextmanager
def main_hidden():
    """Run the block (a child's start) with ``__main__``'s file and spec hidden."""
    main = sys.modules.get("__main__")
    hidden = {k: getattr(main, k) for k in ("__file__", "__spec__") if hasattr(main, k)}
    try:
        if "__file__" in hidden:
            del main.__file__
        if main is not None:
            main.__spec__ = None
        yield
    finally:
        for k, v in hidden.items():
            setattr(main, k, v)
