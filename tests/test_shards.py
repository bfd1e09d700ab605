"""datasets/shards.py: shards of a dataset merge into the dataset rendered in one go."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import yaml

from uavguide.datasets import coco, frame_files, generate, shards

FRAMES, SEED = 6, 3
SETTINGS = [
    "width=64",
    "height=48",
    "worlds_train=2",  # two short worlds: each shard of 2 renders one of them
    "world_overrides=[length_min_m=100, length_max_m=110, n_trees=20, n_rocks=20]",
    "min_car_pixels=8",
]


def args(out: Path, shard: str | None = None, seed: int = SEED, frames: int = FRAMES) -> list:
    a = ["--out", str(out), "--frames", str(frames), "--seed", str(seed), "--split", "train"]
    a += ["--quiet"] + [x for s in SETTINGS for x in ("--set", s)]
    return a + (["--shard", shard] if shard else [])


def files_of(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
    }


@pytest.fixture(scope="module")
def made(tmp_path_factory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("shards")
    dirs = {"whole": tmp / "whole", "1": tmp / "s1", "2": tmp / "s2"}
    assert generate.main(args(dirs["whole"])) == 0
    for k in ("2", "1"):
        assert generate.main(args(dirs[k], f"{k}/2")) == 0
    return dirs


def test_shards_partition_the_frames_world_by_world():
    parts = [shards.shard_frames(10, 3, k, 3) for k in (1, 2, 3)]
    assert sorted(i for p in parts for i in p) == list(range(10))
    assert parts[0] == [0, 3, 6, 9] and parts[1] == [1, 4, 7] and parts[2] == [2, 5, 8]
    assert [len(p) for p in (shards.shard_frames(7, 1, k, 3) for k in (1, 2, 3))] == [3, 2, 2]


def test_a_shard_holds_only_its_frames(made):
    meta = yaml.safe_load((made["1"] / coco.CONFIG_FILE).read_text())
    assert meta["shard"] == "1/2" and meta["frames"] == FRAMES
    assert not (made["1"] / coco.ANNOTATIONS_FILE).exists()
    mine = shards.shard_frames(FRAMES, 2, 1, 2)
    names = sorted(p.name for p in (made["1"] / "labels").iterdir())
    assert names == sorted(f"{i:06d}.json" for i in mine)


def test_merged_shards_are_the_dataset_byte_for_byte(made, tmp_path):
    out = tmp_path / "merged"
    assert generate.main(["merge", "--out", str(out), str(made["2"]), str(made["1"])]) == 0
    assert files_of(out) == files_of(made["whole"])


def test_a_killed_shard_resumes_exactly(made, tmp_path):
    out = tmp_path / "s2"
    shutil.copytree(made["2"], out)
    first = shards.shard_frames(FRAMES, 2, 2, 2)[0]
    (out / "rgb" / frame_files.frame_name(first)).unlink()
    assert generate.main(args(out, "2/2")) == 0
    assert files_of(out) == files_of(made["2"])


def _edited_copy(src: Path, dest: Path, **changes) -> Path:
    shutil.copytree(src, dest)
    path = dest / coco.CONFIG_FILE
    meta = yaml.safe_load(path.read_text())
    for k, v in changes.items():
        if k == "width":
            meta["config"]["width"] = v
        else:
            meta[k] = v
    path.write_text(yaml.safe_dump(meta, sort_keys=False))
    return dest


@pytest.mark.parametrize(
    "change, message",
    [
        ({"seed": SEED + 1}, "a shard of another seed"),
        ({"frames": FRAMES + 1}, "a shard of another size (frames)"),
        ({"width": 80}, "a shard of another config (width differ"),
        ({"shard": "1/3"}, "of 3 parts, the others of 2"),
        ({"shard": "1/2"}, "shard 1/2 given twice"),
    ],
)
def test_merge_refuses_shards_of_another_dataset(made, tmp_path, capsys, change, message):
    other = _edited_copy(made["2"], tmp_path / "other", **change)
    assert generate.main(["merge", "--out", str(tmp_path / "m"), str(made["1"]), str(other)]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err
    assert not (tmp_path / "m").exists()


def test_merge_refuses_missing_and_incomplete_shards(made, tmp_path, capsys):
    out = str(tmp_path / "m")
    assert generate.main(["merge", "--out", out, str(made["1"])]) == 2
    assert "shards missing: 2/2" in capsys.readouterr().err
    part = tmp_path / "part"
    shutil.copytree(made["2"], part)
    (part / "labels" / f"{shards.shard_frames(FRAMES, 2, 2, 2)[-1]:06d}.json").unlink()
    assert generate.main(["merge", "--out", out, str(made["1"]), str(part)]) == 2
    assert "shard 2/2 is incomplete" in capsys.readouterr().err
    assert generate.main(["merge", "--out", out, str(made["1"]), str(made["whole"])]) == 2
    assert "a whole dataset, not a shard" in capsys.readouterr().err


def test_a_shard_folder_takes_only_its_shard(made, tmp_path, capsys):
    out = tmp_path / "s1"
    shutil.copytree(made["1"], out)
    assert generate.main(args(out, "2/2")) == 2
    assert "holds shard 1/2, not shard 2/2" in capsys.readouterr().err
    assert generate.main(args(out)) == 2
    assert "holds shard 1/2, not a whole dataset" in capsys.readouterr().err


@pytest.mark.parametrize("text", ["3/2", "0/2", "1", "a/b", "1/2/3"])
def test_bad_shard_argument_is_refused(tmp_path, capsys, text):
    assert generate.main(args(tmp_path / "x", text)) == 2
    assert "shard must be K/N" in capsys.readouterr().err
