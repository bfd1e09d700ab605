"""``make bench``: run every benchmark and write docs/BENCHMARKS.md.

Each benchmark module has ``run(quick=False) -> list[dict]`` (rows of a table) and a
title; this script runs them in one process, one after another (so they do not compete
for the 2 cores), prints each table and writes them with the command and machine facts.
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import os
import platform
import sys
import time
import traceback
from pathlib import Path

from uavguide.config import atomic_write_text

# (module, title)
BENCHMARKS = [
    ("benchmarks.bench_render", "Renderer (Open3D ray casting: depth + RGB + mask)"),
    ("benchmarks.bench_dataset", "Dataset rendering (uavguide dataset, 320x240, 2 workers)"),
    ("benchmarks.bench_detector", "Detector (ONNX Runtime vs PyTorch eager, seed baselines)"),
    ("benchmarks.bench_road", "Road segmentation"),
    ("benchmarks.bench_calls", "Per-tick calls (steering, speed, bicycle, tracker)"),
    ("benchmarks.bench_stanley", "Stanley recovery (speed x initial offset)"),
    ("benchmarks.bench_mission", "Closed-loop missions"),
    ("benchmarks.bench_sensing", "Sensing: missions with GNSS/INS poses, map localisation"),
]


def markdown_table(rows: list[dict]) -> str:
    if not rows:
        return "(no rows)\n"
    cols = list(rows[0])
    for r in rows[1:]:
        cols += [c for c in r if c not in cols]

    def fmt(v):
        if isinstance(v, float):
            return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
        return str(v)

    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(fmt(r.get(c, "")) for c in cols) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def machine_facts() -> str:
    import numpy
    import onnxruntime
    import open3d
    import torch

    return (
        f"{platform.platform()}, {os.cpu_count()} CPU cores, Python {platform.python_version()}, "
        f"torch {torch.__version__}, onnxruntime {onnxruntime.__version__}, "
        f"open3d {open3d.__version__}, numpy {numpy.__version__}"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", default="docs/BENCHMARKS.md", help="markdown file to write")
    parser.add_argument("--only", nargs="*", help="module names to run (e.g. bench_render)")
    parser.add_argument("--quick", action="store_true", help="fewer repetitions")
    args = parser.parse_args(argv)

    sections = []
    failed = 0
    for module_name, title in BENCHMARKS:
        if args.only and module_name.split(".")[-1] not in args.only:
            continue
        print(f"== {title}", flush=True)
        t0 = time.perf_counter()
        try:
            module = importlib.import_module(module_name)
            params = inspect.signature(module.run).parameters
            rows = module.run(quick=args.quick) if "quick" in params else module.run()
            table = markdown_table(rows)
            note = getattr(module, "NOTE", "")
        except Exception:  # a broken benchmark is reported, the others still run
            failed += 1
            table = "```\n" + traceback.format_exc() + "```\n"
            note = "FAILED"
        print(table, flush=True)
        dt = time.perf_counter() - t0
        sections.append(f"## {title}\n\n{note}\n\n{table}\n_{dt:.0f} s to run._\n")

    only = " ".join(args.only or [])
    cmd = f".venv/bin/python -m benchmarks.run --only {only}" if only else "make bench"
    text = (
        "# Benchmarks\n\n"
        f"Written by `{cmd}` on {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}.\n\n"
        f"Machine: {machine_facts()}.\n\n" + "\n".join(sections)
    )
    if Path(args.out).exists():
        # Keep the sections this run did not write: the other benchmarks' (a partial
        # run) and the hand-run batches, with their commands.
        text = merge_sections(Path(args.out).read_text(), text)
    atomic_write_text(args.out, text)
    print(f"wrote {args.out}")
    return 1 if failed else 0


def merge_sections(old: str, new: str) -> str:
    def split(text):
        head, *parts = text.split("\n## ")
        return head, {p.split("\n", 1)[0]: "## " + p for p in parts}

    _, old_parts = split(old)
    head, new_parts = split(new)
    merged = {**old_parts, **new_parts}
    order = [t for _, t in BENCHMARKS]
    body = [merged[t] for t in order if t in merged]
    body += [part for t, part in merged.items() if t not in order]  # hand-run sections stay
    return head + "\n" + "\n".join(body)


if __name__ == "__main__":
    sys.exit(main())
