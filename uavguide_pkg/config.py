"""Typed configuration: frozen dataclasses, YAML files and ``--set key=value`` overrides.

Every config in the project is a frozen dataclass with defaults (possibly nesting other
dataclasses). This module is the one way to build them from files and the command line:

    cfg = load_config(TrainConfig, path="configs/detector.yaml", overrides=["lr=1e-3"])

Unknown keys are errors naming the key and the valid ones; values are type-checked.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import os
import tempfile
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import yaml

T = TypeVar("T")


class ConfigError(ValueError):
    """A config file or override is invalid."""


class UsageError(ValueError):
    """A command is wrong (an argument, value or input file): the CLI exits 2 with its
    one-line message (``pipeline/errors.py`` holds the whole contract)."""


class RunError(RuntimeError):
    """A command was right but its run failed: the CLI exits 1."""


def check_arg(ok: bool, flag: str, value, expected: str) -> None:
    """A command-line range check: UsageError "--flag VALUE: expected ..." unless ``ok``."""
    if not ok:
        raise UsageError(f"{flag} {value}: expected {expected}")


def check_unit_interval(flag: str, value: float | None, open_low: bool = False) -> None:
    """``value`` (None: not given) in [0, 1], or (0, 1] with ``open_low``."""
    if value is None:
        return
    ok = (value > 0.0 if open_low else value >= 0.0) and value <= 1.0
    check_arg(ok, flag, value, f"a number in {'(' if open_low else '['}0, 1]")


def check_out_dir(path: str | os.PathLike, flag: str = "--out") -> None:
    """Refuse an output folder that cannot be one before any work is done (a file, or a
    path through a file); writability shows on the first write (an OSError: exit 1)."""
    p = os.path.abspath(os.fspath(path))
    if os.path.exists(p) and not os.path.isdir(p):
        raise UsageError(f"{flag} {os.fspath(path)}: is a file, expected an output folder")
    parent = os.path.dirname(p)
    while not os.path.exists(parent):
        parent = os.path.dirname(parent)
    if not os.path.isdir(parent):
        raise UsageError(f"{flag} {os.fspath(path)}: {parent} is a file, expected a folder")


def _type_name(tp) -> str:
    return getattr(tp, "__name__", str(tp))


def _coerce_union(value, args, where):
    if value is None and type(None) in args:
        return None
    for a in args:
        if a is type(None):
            continue
        try:
            return _coerce(value, a, where)
        except ConfigError:
            continue
    raise ConfigError(f"{where}: {value!r} matches none of {[_type_name(a) for a in args]}")


def _coerce_sequence(value, origin, args, where):
    if not isinstance(value, (list, tuple)):
        raise ConfigError(f"{where}: expected a list, got {value!r}")
    if origin is tuple and args and args[-1] is not Ellipsis:
        if len(args) != len(value):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
        types_ = args
    else:
        types_ = [args[0] if args else Any] * len(value)
    out = [
        _coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, types_, strict=True))
    ]
    return tuple(out) if origin is tuple else out


def _coerce_scalar(value, tp, where):
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: expected true/false, got {value!r}")
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise ConfigError(f"{where}: expected a number, got {value!r}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        raise ConfigError(f"{where}: expected an integer, got {value!r}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"{where}: expected a string, got {value!r}")
    if isinstance(tp, type) and not isinstance(value, tp):
        raise ConfigError(f"{where}: expected {tp.__name__}, got {value!r}")
    return value


def _coerce(value: Any, tp, where: str):
    """Check ``value`` against the annotation ``tp``, converting where it is lossless."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        return _coerce_union(value, args, where)
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{where}: {value!r} is not one of {list(args)}")
        return value
    if origin in (tuple, list):
        return _coerce_sequence(value, origin, args, where)
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping for {tp.__name__}, got {value!r}")
        return from_dict(tp, value, where=where)
    return _coerce_scalar(value, tp, where)


def _hints(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def from_dict(cls: type[T], data: dict, where: str = "config") -> T:
    """Build dataclass ``cls`` from a (possibly partial) mapping; unknown keys are errors."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = _hints(cls)
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(
            f"{where}: unknown key {unknown[0]!r} for {cls.__name__}; valid keys: {sorted(fields)}"
        )
    kwargs = {k: _coerce(v, hints[k], f"{where}.{k}") for k, v in data.items()}
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where}: {e}") from e


def to_dict(cfg) -> dict:
    """Plain-data (JSON/YAML-safe) view of a config dataclass."""

    def conv(v):
        if dataclasses.is_dataclass(v):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, dict):
            return {str(k): conv(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [conv(x) for x in v]
        if isinstance(v, Path):
            return str(v)
        return v

    return conv(cfg)


def parse_override(text: str) -> tuple[list[str], Any]:
    """``a.b=value`` -> (["a", "b"], value parsed as YAML scalar)."""
    if "=" not in text:
        raise ConfigError(f"override {text!r}: expected key=value")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key:
        raise ConfigError(f"override {text!r}: empty key")
    try:
        value = yaml.safe_load(raw) if raw.strip() != "" else ""
    except yaml.YAMLError as e:
        raise ConfigError(f"override {text!r}: cannot parse value: {e}") from e
    return key.split("."), value


def flag_overrides(args, keys: dict[str, str]) -> list[str]:
    """``--set`` overrides of command-line flags: ``keys`` maps an argparse attribute to
    its config key; a flag left unset (None, False) gives none, ``True`` gives ``key=true``."""
    out = []
    for attr, key in keys.items():
        value = getattr(args, attr)
        if value is None or value is False:
            continue
        out.append(f"{key}=true" if value is True else f"{key}={value}")
    return out


def apply_overrides(cfg: T, overrides: list[str] | None) -> T:
    """Return ``cfg`` with ``key=value`` overrides applied (nested keys with dots)."""
    data = to_dict(cfg)
    for text in overrides or []:
        keys, value = parse_override(text)
        node, cls = data, type(cfg)
        for i, k in enumerate(keys):
            names = {f.name for f in dataclasses.fields(cls)}
            if k not in names:
                path = ".".join(keys[: i + 1])
                raise ConfigError(
                    f"override {text!r}: unknown key {path!r}; valid keys: {sorted(names)}"
                )
            if i == len(keys) - 1:
                node[k] = value
            else:
                cls = _hints(cls)[k]
                if not dataclasses.is_dataclass(cls):
                    raise ConfigError(f"override {text!r}: {k!r} has no sub-keys")
                node = node[k]
    return from_dict(type(cfg), data)


def load_yaml(path: str | os.PathLike) -> dict:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise ConfigError(f"config file {path}: invalid YAML: {e}") from e
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path}: expected a mapping at the top level")
    return data


def load_config(
    cls: type[T], path: str | os.PathLike | None = None, overrides: list[str] | None = None
) -> T:
    """Defaults, then the YAML file (if any), then ``key=value`` overrides."""
    cfg = from_dict(cls, load_yaml(path), where=str(path)) if path else cls()
    return apply_overrides(cfg, overrides)


def check_fields(cfg, rules: dict[str, tuple[typing.Callable[[Any], bool], str]]) -> None:
    """Range checks for a config's ``__post_init__``: ``{field: (ok(value), expected)}``;
    the first failing field raises a ConfigError naming the field, its value and the
    expected range (``from_dict`` adds the file or ``--set`` it came from)."""
    for name, (ok, expected) in rules.items():
        value = getattr(cfg, name)
        if not ok(value):
            raise ConfigError(f"{name}={value!r}: expected {expected}")


def _current_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


# Read once at import: os.umask can only be read by setting it, which races with other
# threads creating files.
_UMASK = _current_umask()
FILE_MODE = 0o666 & ~_UMASK  # what open() gives a new file (0644 under umask 022)


def repo_path(path: str | os.PathLike) -> Path:
    """A default file path that works from any working directory: ``path`` as given if it
    exists or is absolute, else the same relative path under the repository root
    (``uavguide.REPO_ROOT``: models/, configs/) if it exists there, else as given (so
    the error names what the user wrote)."""
    from uavguide import REPO_ROOT

    p = Path(path)
    if p.is_absolute() or p.exists():
        return p
    in_repo = REPO_ROOT / p
    return in_repo if in_repo.exists() else p


def find_config(given: str | os.PathLike | None, default: str | os.PathLike, prog: str):
    """The config file a command loads: ``--config`` if given, else ``default`` (looked up
    with ``repo_path``) when it exists, else None (the dataclass defaults). Says which on
    one stderr line, so a run never silently skips or picks up a file."""
    import sys

    path = Path(given) if given else repo_path(default)
    if not given and not path.is_file():
        print(f"{prog}: config: built-in defaults ({default} not found)", file=sys.stderr)
        return None
    print(f"{prog}: config: {path}", file=sys.stderr)
    return path


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` so that readers see the old file or the new, never half.

    The file gets the mode a plain ``open()`` would give (``FILE_MODE``, umask-respecting),
    not ``mkstemp``'s private 0600, so other users and containers can read it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, FILE_MODE)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike, obj: Any, indent: int | None = 2) -> None:
    atomic_write_text(path, json.dumps(obj, indent=indent, sort_keys=False) + "\n")


def atomic_write_csv(path: str | os.PathLike, rows: list[dict], columns: list[str]) -> None:
    """CSV with a header of ``columns``, one line per row dict (missing or None: empty;
    keys not in ``columns`` are left out), written atomically."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(columns), extrasaction="ignore")
    writer.writeheader()
    for r in rows:
        writer.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in columns})
    atomic_write_text(path, buf.getvalue())


def save_yaml(path: str | os.PathLike, cfg_or_dict: Any) -> None:
    data = to_dict(cfg_or_dict)
    atomic_write_text(path, yaml.safe_dump(data, sort_keys=False))
