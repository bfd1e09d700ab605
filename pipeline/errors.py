"""The CLI's error contract: which exception exits with which code, and its one line.

Commands raise; ``pipeline/cli.py`` catches and prints (``report``). The contract:

- exit 2, a **usage error**: a bad argument, config value, input file or model, i.e.
  something the user fixes by changing the command (``UsageError``, ``ConfigError``,
  ``MapError``, ``DatasetError``, ``ModelError``, ``CheckpointError``, any other
  ``ValueError``);
- exit 1, a **runtime failure**: the command was fine but the run failed (``RunError``,
  an ``OSError`` such as a full disk, an unwritable or clashing ``--out``);
- exit 130, **interrupted** (Ctrl-C, or a SIGTERM: ``kill``): one line saying what was kept
  and how to resume;
- anything else is a bug: exit 1 with one line naming the exception.

Every message is one line naming the file, field or value and what was expected; the
traceback is printed only with ``uavguide --debug COMMAND ...``.
"""

from __future__ import annotations

import errno
import os

# The exceptions and argument checks live in the core so that every layer can raise them.
from uavguide.config import (  # noqa: F401 - re-exported for the commands
    RunError,
    UsageError,
    check_arg,
    check_out_dir,
    check_unit_interval,
)

EXIT_RUN = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130


# What Ctrl-C leaves behind, per command (the rest: "partial outputs may be incomplete").
RESUME_HINTS: dict[str, str] = {
    "dataset": "frames written so far are kept in --out; rerun the same command to resume",
    "train": "the last finished epoch is kept in --out/last.pt; rerun the same command "
    "with --resume to continue",
    "train-road": "checkpoints written so far are kept in --out; rerun the same command "
    "with --resume to continue",
}

_ERRNO_WORDS = {
    errno.EEXIST: "exists and is not a folder (expected an output folder)",
    errno.ENOTDIR: "a part of this path is a file, not a folder",
    errno.ENOSPC: "no space left on the device",
    errno.EACCES: "permission denied (expected a writable path)",
    errno.EROFS: "read-only file system (expected a writable path)",
    errno.ENOENT: "does not exist",
}


def first_line(text: str) -> str:
    """The first non-empty line of ``text`` (library messages can run to many lines)."""
    for line in str(text).splitlines():
        if line.strip():
            return line.strip()
    return ""


def _os_message(e: OSError) -> str:
    what = _ERRNO_WORDS.get(e.errno or -1) or e.strerror or str(e)
    if e.filename is not None:
        return f"{os.fsdecode(e.filename)}: {what}"
    return first_line(str(e)) or what


def classify(exc: BaseException, command: str = "") -> tuple[int, str]:
    """(exit code, one-line message) of an exception raised by ``command``."""
    if isinstance(exc, KeyboardInterrupt):
        hint = RESUME_HINTS.get(command, "outputs written so far may be incomplete")
        return EXIT_INTERRUPTED, f"interrupted: {hint}"
    if isinstance(exc, RunError):
        return EXIT_RUN, first_line(str(exc))
    if isinstance(exc, ValueError):  # UsageError, ConfigError, MapError, DatasetError ...
        return EXIT_USAGE, first_line(str(exc))
    if isinstance(exc, OSError):  # before RuntimeError: the file system's own failures
        return EXIT_RUN, _os_message(exc)
    if type(exc).__name__ in ("CheckpointError", "ExportError"):  # RuntimeErrors naming a file
        return EXIT_USAGE, first_line(str(exc))
    message = first_line(str(exc))
    return EXIT_RUN, (
        f"internal error: {type(exc).__name__}: {message} "
        "(rerun with 'uavguide --debug ...' for the traceback)"
    )
