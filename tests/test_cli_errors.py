"""The CLI's error contract (pipeline/errors.py): usage errors exit 2, runtime failures 1,
Ctrl-C 130, each with one stderr line naming what is wrong; a traceback only with
``--debug``. Every case stops before any real work (no mission, no training)."""

from __future__ import annotations

import errno
import json

import pytest

from uavguide import REPO_ROOT
from uavguide.pipeline import cli

DETECTOR = REPO_ROOT / "models" / "detector.onnx"


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    (d / "afile").write_text("not a folder")
    (d / "bad.pt").write_bytes(b"garbage")
    (d / "bad.onnx").write_bytes(b"garbage")
    line = [[float(i), 0.0, 0.0] for i in range(5)]
    doc = {"format": "uavguide-road-map", "version": 1, "world": "world1", "width": 6.0,
           "centerline": line, "s": [p[0] for p in line], "widths": [6.0] * 5,
           "settings": {}}  # fmt: skip
    (d / "map5.json").write_text(json.dumps(doc))
    doc2 = dict(doc, centerline=line[:2], s=[0.0, 1.0], widths=[6.0, 6.0])
    (d / "map2.json").write_text(json.dumps(doc2))
    return d


# command line ({d}: the fixture folder) -> (exit code, a phrase of the one stderr line)
EVAL = "evaluate --data {d} --model m.onnx --out {d}/e"
FOLLOW = "follow --map {d}/map5.json --out {d}/f"
CASES = {
    "world world9 --out {d}/o": (2, "'world9'"),
    "world seed:abc --out {d}/o": (2, "'seed:abc'"),
    "world world1 --out {d}/afile": (2, "is a file"),
    "world world1 --out {d}/o --frames 0": (2, "--frames 0"),
    "world world1 --out {d}/o --size 64": (2, "--size 64"),
    "dataset --out {d}/afile --frames 1": (2, "is a file"),
    "dataset --out {d}/ds --frames 0": (2, "--frames 0"),
    f"{EVAL} --limit 0": (2, "--limit 0"),
    f"{EVAL} --limit -2": (2, "--limit -2"),
    f"{EVAL} --nms-iou -1": (2, "--nms-iou -1"),
    f"{EVAL} --score-threshold 2": (2, "--score-threshold 2"),
    f"{EVAL} --method seed-contour": (2, "uses no model"),
    "evaluate --data {d} --model m.onnx --out {d}/afile": (2, "is a file"),
    "predict --source {d}/afile --model {d}/bad.pt --out {d}/p": (2, "bad.pt is corrupt"),
    "predict --source {d} --model m.onnx --out {d}/p --score-threshold 2": (2, "threshold 2"),
    "train --data {d} --out {d}/t --set batch_size=0": (2, "batch_size=0"),
    "train --data {d} --out {d}/t --epochs 0": (2, "epochs=0"),
    "map --world world1 --out {d}/m --set hfov_deg=0": (2, "hfov_deg=0"),
    "map --world world1 --out {d}/m --set map_fill_model={d}/no.onnx": (2, "map_fill_model:"),
    "mission --world world1 --out {d}/x --map-set map_fill_model={d}/no.onnx": (
        2,
        "map_fill_model:",
    ),
    "follow --map {d}/map2.json --out {d}/f --set state=truth": (2, "at least 3"),
    "predict --source {d}/afile --model {d}/bad.onnx --out {d}/p": (2, "bad.onnx is corrupt"),
    f"{FOLLOW} --set hfov_deg=0": (2, "hfov_deg="),
    f"{FOLLOW} --set seed=-5": (2, "seed="),
    f"{FOLLOW} --set path_smoothing=-1": (2, "path_smoothing="),
    f"{FOLLOW} --set map_gate_m=-1": (2, "map_gate_m="),
    f"{FOLLOW} --set min_score=5": (2, "min_score="),
    "faults --world world1 --out {d}/x --cases nope": (2, "--cases 'nope'"),
    "faults --world world1 --out {d}/afile": (2, "is a file"),
}


def is_config_line(line: str) -> bool:
    """The line saying which config a command loaded (``uavguide.config.find_config``)."""
    return ": config: " in line and (line.endswith(".yaml") or line.endswith("not found)"))


@pytest.mark.parametrize("name", list(CASES))
def test_error_is_one_line_with_its_exit_code(name, files, capsys):
    code, phrase = CASES[name]
    argv = name.replace("{d}", str(files)).split()
    assert cli.main(argv) == code
    err = [line for line in capsys.readouterr().err.splitlines() if not is_config_line(line)]
    assert len(err) == 1, err
    assert phrase in err[0] and err[0].startswith(f"uavguide {argv[0]}: ")
    assert "Traceback" not in err[0]


def test_bare_and_unknown_command_exit_2(capsys):
    assert cli.main([]) == 2
    assert "usage: uavguide" in capsys.readouterr().err
    assert cli.main(["nope"]) == 2
    assert cli.main(["--help"]) == 0


def test_debug_prints_the_traceback(files, capsys):
    assert cli.main(["--debug", "world", "world9", "--out", str(files / "o")]) == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and err.strip().splitlines()[-1].startswith("uavguide world: ")


def test_ctrl_c_exits_130_and_says_how_to_resume(files, monkeypatch, capsys):
    from uavguide.datasets import generate

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(generate, "generate", interrupted)
    assert cli.main(["dataset", "--out", str(files / "ds"), "--frames", "2"]) == 130
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "interrupted" in line and "rerun the same command" in line


def test_a_bug_is_one_line_naming_the_exception(monkeypatch, capsys):
    from uavguide.pipeline import preview

    def broken(argv):
        raise TypeError("unsupported operand")

    monkeypatch.setattr(preview, "main", broken)
    assert cli.main(["world", "world1"]) == 1
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "internal error: TypeError: unsupported operand" in line and "--debug" in line


def test_full_disk_in_world_exits_1_and_keeps_the_old_preview(tmp_path, monkeypatch, capsys):
    from uavguide.pipeline import preview

    out = tmp_path / "prev"
    out.mkdir()
    (out / "world.json").write_text('{"name": "old"}')
    (out / "frames.png").write_bytes(b"old")

    def full(path, data):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(preview, "atomic_write_bytes", full)
    argv = ["world", "seed:3", "--out", str(out), "--frames", "1", "--size", "64x48"]
    assert cli.main(argv) == 1
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "no space left" in line and "world.png" in line
    assert (out / "world.json").read_text() == '{"name": "old"}'
    assert (out / "frames.png").read_bytes() == b"old"


def test_atomic_writes_get_normal_permissions(tmp_path):
    import os

    from uavguide.config import FILE_MODE, atomic_write_text

    atomic_write_text(tmp_path / "a.txt", "x")
    mode = os.stat(tmp_path / "a.txt").st_mode & 0o777
    assert mode == FILE_MODE and mode & 0o044  # group and others can read (umask 022)


def test_dataset_state_disagreeing_is_refused(tmp_path):
    """An interrupted extension (dataset.yaml with the new size, annotations.json with the
    old) is refused by every reader; a rerun with another seed into a folder whose
    dataset.yaml is gone is refused, not overwritten."""
    import yaml

    from uavguide.datasets import coco, generate

    root = tmp_path / "ds"
    generate.generate(root, 2, seed=0, cfg=generate.DatasetConfig(width=64, height=48),
                      progress=False)  # fmt: skip
    meta_path = root / coco.CONFIG_FILE
    meta = yaml.safe_load(meta_path.read_text())
    meta_path.write_text(yaml.safe_dump({**meta, "frames": 5}))
    with pytest.raises(coco.DatasetError, match="says 5 frames, annotations.json lists 2"):
        coco.load_dataset(root)
    meta_path.unlink()
    coco.load_dataset(root)  # no generator record: the annotations alone are consistent
    with pytest.raises(coco.DatasetError, match="another config, seed or split"):
        generate.generate(root, 2, seed=1, cfg=generate.DatasetConfig(width=64, height=48),
                          progress=False)  # fmt: skip


def truth_map(name: str):
    import numpy as np

    from uavguide.datasets.world import load_world
    from uavguide.perception.road.map_file import RoadMap

    w = load_world(name)
    c = np.asarray(w.centerline)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(c[:, :2], axis=0).T))])
    return w, RoadMap(c, s, 6.0, np.full(len(s), 6.0), world=name)


def test_follow_refuses_a_map_of_another_road(tmp_path, capsys):
    from uavguide.perception.road.map_file import load_map, save_map
    from uavguide.pipeline.following.cli import check_map_start

    world1, map1 = truth_map("world1")
    _, map2 = truth_map("world2")
    save_map(tmp_path / "map.json", map2)
    argv = ["follow", "--world", "world1", "--map", str(tmp_path / "map.json"), "--out",
            str(tmp_path / "f"), "--state", "truth"]  # fmt: skip
    assert cli.main(argv) == 2
    (line,) = [x for x in capsys.readouterr().err.splitlines() if not is_config_line(x)]
    assert "the map of world2" in line and "launch pad" in line and "--allow-foreign-map" in line
    check_map_start(map1, world1, allow=False)  # its own map: no word
    check_map_start(load_map(tmp_path / "map.json"), world1, allow=True)  # warned, not refused
    assert "warning" in capsys.readouterr().err


def test_map_file_records_its_start_and_fingerprint(tmp_path):
    import json

    from uavguide.perception.road.map_file import MapError, load_map, save_map

    _, map2 = truth_map("world2")
    save_map(tmp_path / "map.json", map2)
    doc = json.loads((tmp_path / "map.json").read_text())
    assert doc["world"] == "world2" and doc["road_file"] == ""
    assert set(doc["start"]) == {"x", "y", "z", "heading_deg"} and len(doc["fingerprint"]) == 16
    doc["centerline"][5][0] += 0.5  # an edit
    (tmp_path / "edited.json").write_text(json.dumps(doc))
    with pytest.raises(MapError, match="'fingerprint'.*edited or corrupted"):
        load_map(tmp_path / "edited.json")
    del doc["fingerprint"], doc["start"], doc["road_file"]  # an older map loads
    (tmp_path / "old.json").write_text(json.dumps(doc))
    assert load_map(tmp_path / "old.json").world == "world2"


def _children(pid: int) -> set[int]:
    """Pids whose parent is ``pid`` (Linux /proc)."""
    from pathlib import Path

    out = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.add(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    from pathlib import Path

    try:  # a zombie is gone for this purpose
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not __import__("sys").platform.startswith("linux"), reason="reads /proc")
def test_kill_stops_a_flight_and_its_child_processes(tmp_path):
    # A SIGTERM's default ends the flight's process alone: its render process and map
    # worker would run on. The CLI takes it as Ctrl-C, so the flight unwinds and closes them.
    import signal
    import subprocess
    import sys
    import time

    cmd = [sys.executable, "-m", "uavguide.pipeline.cli", "map", "--world", "seed:3", "--out",
           str(tmp_path / "m"), "--set", "progress=false"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline, kids = time.monotonic() + 120, set()
        while time.monotonic() < deadline and len(kids) < 2 and proc.poll() is None:
            kids |= _children(proc.pid)  # the render process and the map worker
            time.sleep(0.2)
        assert len(kids) >= 2, f"the flight started {len(kids)} child processes"
        time.sleep(1.0)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 130
        assert "interrupted" in proc.stderr.read()
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and any(_alive(k) for k in kids):
            time.sleep(0.2)
        assert not any(_alive(k) for k in kids), "child processes outlived the flight"
    finally:
        if proc.poll() is None:
            proc.kill()
