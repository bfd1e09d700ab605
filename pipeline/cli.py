"""The ``uavguide`` console script: one subcommand per tool.

Each subcommand lives in its own module as ``main(argv) -> int`` with its own argparse
parser; this file only dispatches, so ``uavguide train --help`` shows the real options.
Commands raise; this file prints the one-line error and picks the exit code
(``pipeline/errors.py``: 2 usage, 1 runtime, 130 Ctrl-C or ``kill``). ``uavguide --debug COMMAND``
prints the traceback too.
"""

from __future__ import annotations

import importlib
import signal
import sys
import threading
import traceback

from uavguide.pipeline.errors import EXIT_USAGE, classify

# subcommand -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "world": ("uavguide.pipeline.preview", "render a preview of a world (top view, frames, facts)"),
    "dataset": ("uavguide.datasets.generate", "render a COCO-format RGB-D dataset"),
    "train": ("uavguide.training.train_detector", "train the car detector"),
    "evaluate": ("uavguide.training.evaluate", "score a detector (COCO AP, heading, centre)"),
    "export": ("uavguide.training.export", "export a detector checkpoint to ONNX, parity-checked"),
    "predict": ("uavguide.training.predict", "run a detector on frames and draw the results"),
    "train-road": ("uavguide.training.train_road", "train the learned road segmenter"),
    "evaluate-road": ("uavguide.training.evaluate_road", "score the road segmenters side by side"),
    "map": ("uavguide.pipeline.mapping.cli", "summer mapping flight: map a road from depth"),
    "follow": ("uavguide.pipeline.following.cli", "winter following: drive the car on a map"),
    "mission": ("uavguide.pipeline.mission", "mapping then following, with a report"),
    "faults": ("uavguide.pipeline.faults", "the following under injected faults (faults.json)"),
}


def usage() -> str:
    lines = ["usage: uavguide [--debug] COMMAND [options]", "", "commands:"]
    lines += [f"  {name:<14} {help_}" for name, (_, help_) in COMMANDS.items()]
    lines += [
        "",
        "Run 'uavguide COMMAND --help' for a command's options; --debug prints "
        "the traceback of an error.",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = False
    while argv[:1] == ["--debug"]:
        debug, argv = True, argv[1:]
    if argv[:1] in (["-h"], ["--help"]):
        print(usage())
        return 0
    if not argv:
        print(usage(), file=sys.stderr)
        return EXIT_USAGE
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"uavguide: unknown command {name!r}\n\n{usage()}", file=sys.stderr)
        return EXIT_USAGE
    # ``kill`` as Ctrl-C: the command unwinds, closes its render process and map worker
    # (which a SIGTERM's default would leave running) and exits 130
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, signal.default_int_handler) if main_thread else None
    try:
        return _run(name, rest, debug)
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _run(name: str, rest: list[str], debug: bool) -> int:
    try:
        module = importlib.import_module(COMMANDS[name][0])
        return int(module.main(rest) or 0)
    except SystemExit:  # argparse's own usage errors (exit 2) and --help (exit 0)
        raise
    except BaseException as e:  # noqa: BLE001 - the one place errors become exit codes
        code, message = classify(e, name)
        if debug:
            traceback.print_exc()
        print(f"uavguide {name}: {message}", file=sys.stderr)
        return code


if __name__ == "__main__":
    sys.exit(main())
