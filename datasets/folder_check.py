"""Whether a dataset folder holds the dataset (or shard) it is asked for.

A folder is new, or its ``dataset.yaml`` carries the same identity key (generator version,
seed, split and config: ``generate.identity_key``) and shard; a folder without
``dataset.yaml`` is judged by the key its frames' labels carry. Generation, resume and
``dataset merge`` check a folder this way before they write to it.
"""

from __future__ import annotations

import json
from pathlib import Path

from uavguide.datasets import coco


def _json_or_none(path: Path):
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) else None


def held_key(root: Path) -> str | None:
    """The key the frames already in ``root`` were made with (annotations.json's, else the
    first label sidecar's), None for an empty folder."""
    doc = _json_or_none(root / coco.ANNOTATIONS_FILE)
    if doc and (doc.get("info") or {}).get("key"):
        return str(doc["info"]["key"])
    first = min((root / "labels").glob("*.json"), default=None)
    doc = _json_or_none(first) if first is not None else None
    return str(doc["key"]) if doc and doc.get("key") else None


def check_meta(root: Path, meta: dict) -> None:
    """Raise DatasetError unless ``root`` is new or holds the dataset (or shard) ``meta``."""
    import yaml

    path = root / coco.CONFIG_FILE
    if not path.is_file():
        held = held_key(root)
        if held is not None and held != meta["key"]:
            raise coco.DatasetError(
                f"{root}: has no {coco.CONFIG_FILE}, but its frames were made with another "
                f"config, seed or split (key {held} != {meta['key']}); use a new --out"
            )
        return
    old = yaml.safe_load(path.read_text()) or {}
    if old.get("key") != meta["key"]:
        raise coco.DatasetError(
            f"{path}: {root} holds a dataset made with another config, seed or split "
            f"(key {old.get('key')} != {meta['key']}); use a new --out"
        )
    if old.get("shard") != meta.get("shard"):
        held, wanted = (f"shard {m['shard']}" if m.get("shard") else "a whole dataset"
                        for m in (old, meta))  # fmt: skip
        raise coco.DatasetError(f"{path}: {root} holds {held}, not {wanted}; use a new --out")
