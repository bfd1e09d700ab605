"""Shards: one dataset rendered in N parts (on N machines), then merged into one folder.

    uavguide dataset --out D_k --frames F --seed S --split train --shard K/N   # K = 1..N
    uavguide dataset merge --out D D_1 ... D_N

Frame i's content depends only on (seed, split, config, i) (``datasets/generate.py``),
so a shard renders the frames of its part exactly as a run in one go does. Part K of N is
the K-th of N contiguous runs of the frames in rendering order (world by world,
``generate.by_world``), so a shard builds few worlds. A shard's folder holds its frames'
PNGs and sidecars and a ``dataset.yaml`` with ``shard: K/N``; it resumes like a dataset.
``merge`` checks that the shards are of one dataset (seed, split, config, size) and
complete, copies their frames and writes the ``dataset.yaml`` and ``annotations.json``
of the whole: the folder is byte-identical to the dataset rendered in one go.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import yaml

from uavguide import config as cfgmod
from uavguide.datasets import coco, folder_check, frame_files, generate


def parse_shard(text: str) -> tuple[int, int]:
    """ "K/N" -> (K, N) with 1 <= K <= N."""
    try:
        k, n = (int(v) for v in str(text).split("/"))
    except ValueError:
        raise ValueError(f"shard must be K/N (e.g. 2/8), got {text!r}") from None
    if not 1 <= k <= n:
        raise ValueError(f"shard must be K/N with 1 <= K <= N, got {text!r}")
    return k, n


def shard_text(k: int, n: int) -> str:
    return f"{k}/{n}"


def shard_frames(frames: int, n_worlds: int, k: int, n: int) -> list[int]:
    """Frame indices of shard ``k`` of ``n`` (1-based), in rendering order."""
    order = generate.by_world(range(frames), n_worlds)
    return generate.split_even(order, n)[k - 1]


def _meta(root: Path) -> dict:
    path = root / coco.CONFIG_FILE
    if not path.is_file():
        raise coco.DatasetError(f"{root}: not a dataset shard (no {coco.CONFIG_FILE})")
    meta = yaml.safe_load(path.read_text()) or {}
    if not meta.get("shard"):
        raise coco.DatasetError(f"{root}: a whole dataset, not a shard (no 'shard' in it)")
    return meta


# What two shards of one dataset share: (dataset.yaml key, how an error names it).
_SAME = (
    ("version", "generator version"),
    ("format_version", "format version"),
    ("seed", "seed"),
    ("split", "split"),
    ("frames", "size (frames)"),
    ("config", "config"),
)


def _check_alike(first: tuple[Path, dict], other: tuple[Path, dict]) -> None:
    (root0, m0), (root, m) = first, other
    for key, what in _SAME:
        if m.get(key) != m0.get(key):
            a, b = m.get(key), m0.get(key)
            if key == "config":
                a, b = a or {}, b or {}
                diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
                raise coco.DatasetError(
                    f"{root}: a shard of another config ({', '.join(diff)} differ from {root0})"
                )
            raise coco.DatasetError(f"{root}: a shard of another {what} ({a} != {b} of {root0})")


def check_shards(roots: list[Path]) -> tuple[dict, dict[int, Path]]:
    """(meta of the first shard, {K: folder}) of shards that make one complete dataset;
    raise DatasetError (one line) otherwise."""
    if not roots:
        raise coco.DatasetError("merge needs at least one shard folder")
    metas = [(root, _meta(root)) for root in roots]
    for other in metas[1:]:
        _check_alike(metas[0], other)
    by_k: dict[int, Path] = {}
    n0 = None
    for root, m in metas:
        k, n = parse_shard(m["shard"])
        n0 = n if n0 is None else n0
        if n != n0:
            raise coco.DatasetError(f"{root}: shard {k}/{n} of {n} parts, the others of {n0}")
        if k in by_k:
            raise coco.DatasetError(f"{root}: shard {k}/{n} given twice (also {by_k[k]})")
        by_k[k] = root
    missing = [f"{k}/{n0}" for k in range(1, n0 + 1) if k not in by_k]
    if missing:
        raise coco.DatasetError(f"shards missing: {', '.join(missing)}")
    return metas[0][1], by_k


def merge(out: str | Path, shard_roots: list[str | Path]) -> dict:
    """Join complete shards into the dataset ``out``; returns the dataset's summary."""
    roots = [Path(r) for r in shard_roots]
    meta0, by_k = check_shards(roots)
    cfg = cfgmod.from_dict(generate.DatasetConfig, meta0["config"])
    seed, split, frames = int(meta0["seed"]), meta0["split"], int(meta0["frames"])
    meta = generate.dataset_meta(cfg, seed, split, frames)
    if meta["key"] != meta0.get("key"):
        raise coco.DatasetError(f"{by_k[1]}: its key {meta0.get('key')} does not match its "
                                f"config (made by another generator version?)")  # fmt: skip
    key, n = meta["key"], len(by_k)
    parts = {k: shard_frames(frames, len(meta["worlds"]), k, n) for k in by_k}
    for k, root in sorted(by_k.items()):  # all complete before anything is copied
        for i in parts[k]:
            if frame_files.read_sidecar(root, i, key) is None:
                raise coco.DatasetError(f"{root}: shard {k}/{n} is incomplete (frame {i}); "
                                        "finish it with its own command")  # fmt: skip
    dest = Path(out)
    folder_check.check_meta(dest, meta)
    cfgmod.save_yaml(dest / coco.CONFIG_FILE, meta)
    for k, root in sorted(by_k.items()):
        for i in parts[k]:
            if frame_files.read_sidecar(dest, i, key) is None:
                _copy_frame(root, dest, i)
    return generate.assemble(dest, frames, key, meta, 0, 0.0)


def _copy_frame(src: Path, dest: Path, index: int) -> None:
    """Copy a frame's files, each atomically, the sidecar last (so a kill leaves no frame
    that looks complete and is not)."""
    name = frame_files.frame_name(index)
    paths = [Path(sub) / name for sub in ("rgb", "depth", "mask")]
    paths.append(frame_files.sidecar_path(Path("."), index))
    for rel in paths:
        cfgmod.atomic_write_bytes(dest / rel, (src / rel).read_bytes())


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="uavguide dataset merge",
        description="Join the shards of one dataset (rendered with --shard K/N) into one "
        "folder, byte-identical to the dataset rendered in one go (docs/DATASET.md).",
    )
    p.add_argument("--out", required=True, help="the merged dataset's folder (created)")
    p.add_argument("shards", nargs="+", help="shard folders, all N of them, any order")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        summary = merge(args.out, args.shards)
    except (cfgmod.ConfigError, coco.DatasetError, ValueError) as e:
        print(f"uavguide dataset merge: error: {e}", file=sys.stderr)
        return 2
    print(f"{args.out}: {summary['frames']} frames merged from {len(args.shards)} shards "
          f"({summary['annotations']} annotations)")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
