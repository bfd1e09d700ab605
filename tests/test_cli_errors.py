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


# (argv with {d} for the fixture folder, exit code, a phrase of the one stderr line)
CASES = {
    "unknown world": (["world", "world9", "--out", "{d}/o"], 2, "'world9'"),
    "malformed seed": (["world", "seed:abc", "--out", "{d}/o"], 2, "'seed:abc'"),
    "world --out a file": (["world", "world1", "--out", "{d}/afile"], 2, "is a file"),
    "world --frames 0": (["world", "world1", "--out", "{d}/o", "--frames", "0"], 2, "--frames 0"),
    "world --size": (["world", "world1", "--out", "{d}/o", "--size", "64"], 2, "--size 64"),
    "dataset --out a file": (["dataset", "--out", "{d}/afile", "--frames", "1"], 2, "is a file"),
    "dataset --frames 0": (["dataset", "--out", "{d}/ds", "--frames", "0"], 2, "--frames 0"),
    "evaluate --limit 0": (["evaluate", "--data", "{d}", "--model", "m.onnx", "--out", "{d}/e",
                            "--limit", "0"], 2, "--limit 0"),  # fmt: skip
    "evaluate --limit -2": (["evaluate", "--data", "{d}", "--model", "m.onnx", "--out", "{d}/e",
                             "--limit", "-2"], 2, "--limit -2"),  # fmt: skip
    "evaluate --nms-iou -1": (["evaluate", "--data", "{d}", "--model", "m.onnx", "--out",
                               "{d}/e", "--nms-iou", "-1"], 2, "--nms-iou -1"),  # fmt: skip
    "evaluate --score-threshold 2": (["evaluate", "--data", "{d}", "--model", "m.onnx", "--out",
                                      "{d}/e", "--score-threshold", "2"], 2,
                                     "--score-threshold 2"),  # fmt: skip
    "evaluate seed-contour with a model": (["evaluate", "--data", "{d}", "--method",
                                            "seed-contour", "--model", "m.onnx", "--out",
                                            "{d}/e"], 2, "uses no model"),  # fmt: skip
    "evaluate --out a file": (["evaluate", "--data", "{d}", "--model", "m.onnx", "--out",
                               "{d}/afile"], 2, "is a file"),  # fmt: skip
    "predict corrupt .pt": (["predict", "--source", "{d}/afile", "--model", "{d}/bad.pt",
                             "--out", "{d}/p"], 2, "bad.pt is corrupt"),  # fmt: skip
    "predict --score-threshold 2": (["predict", "--source", "{d}", "--model", "m.onnx",
                                     "--out", "{d}/p", "--score-threshold", "2"], 2,
                                    "--score-threshold 2"),  # fmt: skip
    "train batch_size=0": (["train", "--data", "{d}", "--out", "{d}/t", "--set",
                            "batch_size=0"], 2, "batch_size=0"),  # fmt: skip
    "train epochs=0": (["train", "--data", "{d}", "--out", "{d}/t", "--epochs", "0"], 2,
                       "epochs=0"),  # fmt: skip
    "map hfov_deg=0": (["map", "--world", "world1", "--out", "{d}/m", "--set", "hfov_deg=0"], 2,
                       "hfov_deg=0"),  # fmt: skip
    "follow two-point map": (["follow", "--map", "{d}/map2.json", "--out", "{d}/f", "--set",
                              "state=truth"], 2, "at least 3"),  # fmt: skip
    "follow corrupt onnx": (["follow", "--map", "{d}/map5.json", "--out", "{d}/f", "--set",
                             "detector={d}/bad.onnx"], 2, "bad.onnx is corrupt"),  # fmt: skip
}
for _key, _bad in [("hfov_deg", "0"), ("seed", "-5"), ("path_smoothing", "-1"),
                   ("map_gate_m", "-1"), ("min_score", "5")]:  # fmt: skip
    CASES[f"follow {_key}={_bad}"] = (
        ["follow", "--map", "{d}/map5.json", "--out", "{d}/f", "--set", f"{_key}={_bad}"],
        2,
        f"{_key}=",
    )


def is_config_line(line: str) -> bool:
    """The line saying which config a command loaded (``uavguide.config.find_config``)."""
    return ": config: " in line and (line.endswith(".yaml") or line.endswith("not found)"))


@pytest.mark.parametrize("name", list(CASES))
def test_error_is_one_line_with_its_exit_code(name, files, capsys):
    argv, code, phrase = CASES[name]
    argv = [a.replace("{d}", str(files)) for a in argv]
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
