"""The ``uavguide`` console script: one subcommand per tool.

Each subcommand lives in its own module as ``main(argv) -> int`` with its own argparse
parser; this file only dispatches, so ``uavguide train --help`` shows the real options.
"""

from __future__ import annotations

import importlib
import sys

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
}


def usage() -> str:
    lines = ["usage: uavguide COMMAND [options]", "", "commands:"]
    lines += [f"  {name:<14} {help_}" for name, (_, help_) in COMMANDS.items()]
    lines += ["", "Run 'uavguide COMMAND --help' for a command's options."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"uavguide: unknown command {name!r}\n\n{usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    return int(module.main(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
