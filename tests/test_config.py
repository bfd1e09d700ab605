"""Typed configs: YAML + overrides, unknown keys and wrong types are errors."""

from dataclasses import dataclass, field
from pathlib import Path

import pytest

from uavguide.config import (
    ConfigError,
    apply_overrides,
    atomic_write_json,
    load_config,
    save_yaml,
    to_dict,
)


@dataclass(frozen=True)
class Inner:
    gain: float = 1.0
    name: str = "a"


@dataclass(frozen=True)
class Outer:
    epochs: int = 3
    lr: float = 1e-3
    flag: bool = False
    size: tuple[int, int] = (320, 240)
    inner: Inner = field(default_factory=Inner)
    optional: float | None = None


def test_defaults_and_overrides():
    cfg = apply_overrides(Outer(), ["epochs=5", "inner.gain=2", "size=[64, 48]", "flag=true"])
    assert cfg.epochs == 5 and cfg.inner.gain == 2.0 and cfg.size == (64, 48) and cfg.flag


def test_unknown_key_names_it_and_valid_keys():
    with pytest.raises(ConfigError, match="unknown key 'epoch'.*valid keys"):
        apply_overrides(Outer(), ["epoch=5"])
    with pytest.raises(ConfigError, match="inner.gian"):
        apply_overrides(Outer(), ["inner.gian=1"])


@pytest.mark.parametrize("bad", ["epochs=1.5", "lr=abc", "flag=3", "size=[1]", "inner=3"])
def test_wrong_types(bad):
    with pytest.raises(ConfigError):
        apply_overrides(Outer(), [bad])


def test_yaml_round_trip(tmp_path):
    cfg = apply_overrides(Outer(), ["lr=0.01", "inner.name=b", "optional=2.5"])
    save_yaml(tmp_path / "c.yaml", cfg)
    again = load_config(Outer, tmp_path / "c.yaml")
    assert again == cfg
    assert to_dict(again)["inner"] == {"gain": 1.0, "name": "b"}


def test_yaml_errors(tmp_path):
    (tmp_path / "bad.yaml").write_text("epochs: [unclosed")
    with pytest.raises(ConfigError, match="bad.yaml"):
        load_config(Outer, tmp_path / "bad.yaml")
    (tmp_path / "typo.yaml").write_text("epcohs: 3\n")
    with pytest.raises(ConfigError, match="epcohs"):
        load_config(Outer, tmp_path / "typo.yaml")
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(Outer, tmp_path / "missing.yaml")


def test_atomic_write_leaves_no_temp(tmp_path):
    atomic_write_json(tmp_path / "x.json", {"a": 1})
    assert [p.name for p in tmp_path.iterdir()] == ["x.json"]


def test_default_paths_resolve_from_any_working_directory(tmp_path, monkeypatch, capsys):
    from uavguide import REPO_ROOT
    from uavguide.config import find_config, repo_path

    monkeypatch.chdir(tmp_path)
    assert repo_path("models/detector.onnx") == REPO_ROOT / "models" / "detector.onnx"
    assert repo_path("nowhere/x.onnx") == Path("nowhere/x.onnx")  # named as the user wrote it
    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "detector.onnx").write_bytes(b"local")
    assert repo_path("models/detector.onnx") == Path("models/detector.onnx")  # cwd first
    assert find_config(None, "configs/following.yaml", "prog") == (
        REPO_ROOT / "configs" / "following.yaml"
    )
    assert find_config(None, "configs/none.yaml", "prog") is None
    err = capsys.readouterr().err.splitlines()
    assert err == [f"prog: config: {REPO_ROOT / 'configs' / 'following.yaml'}",
                   "prog: config: built-in defaults (configs/none.yaml not found)"]  # fmt: skip


def test_check_fields_names_the_field():
    from uavguide.config import check_fields, from_dict

    @dataclass(frozen=True)
    class Cfg:
        n: int = 1

        def __post_init__(self):
            check_fields(self, {"n": (lambda v: v >= 1, "an integer >= 1")})

    with pytest.raises(ConfigError, match=r"n=0: expected an integer >= 1"):
        from_dict(Cfg, {"n": 0})
