"""Map files: JSON round trip, atomic writes, and errors that name the file and field."""

from __future__ import annotations

import json

import numpy as np
import pytest

from uavguide.perception.road.map_file import (
    MAP_FORMAT,
    MapError,
    RoadMap,
    load_map,
    map_from_dict,
    map_to_dict,
    save_map,
)


def small_map() -> RoadMap:
    s = np.arange(0.0, 10.01, 0.5)
    line = np.stack([s, 0.1 * s**2 / 10, 5.0 - 0.05 * s], 1)
    return RoadMap(line, s, 7.0, np.full(len(s), 7.0), "world1", {"note": "test", "n": 3})


def test_save_load_round_trip(tmp_path):
    path = save_map(tmp_path / "runs" / "map.json", small_map())
    assert path.exists()
    assert [p.name for p in path.parent.iterdir()] == ["map.json"]  # no temp file left
    back = load_map(path)
    ref = small_map()
    assert np.allclose(back.centerline, ref.centerline, atol=1e-6)
    assert np.allclose(back.s, ref.s) and np.allclose(back.widths, ref.widths)
    assert back.width == 7.0 and back.world == "world1" and back.settings["n"] == 3
    doc = json.loads(path.read_text())
    assert doc["version"] == 1 and doc["units"] == "m" and doc["spacing_m"] == 0.5
    # Overwriting keeps the file whole.
    save_map(path, ref)
    assert load_map(path).length == pytest.approx(10.0)


def write(tmp_path, doc_or_text) -> str:
    path = tmp_path / "map.json"
    text = doc_or_text if isinstance(doc_or_text, str) else json.dumps(doc_or_text)
    path.write_text(text)
    return str(path)


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda d: d.pop("centerline"), "missing field 'centerline'"),
        (lambda d: d.update(centerline="abc"), "field 'centerline' must be a list of [x, y, z]"),
        (lambda d: d["centerline"].__setitem__(2, [1.0, 2.0]), "field 'centerline' must be"),
        (lambda d: d["centerline"].__setitem__(0, [1.0, "x", 2.0]), "'centerline'"),
        (lambda d: d.update(s=d["s"][:-1]), "field 's' must be a list of 21"),
        (lambda d: d.update(s=d["s"][::-1]), "non-decreasing"),
        (lambda d: d.update(widths=[-1.0] * 21), "field 'widths' must be"),
        (lambda d: d.update(width="7"), "field 'width' must be a positive number"),
        (lambda d: d.pop("version"), "missing field 'version'"),
        (lambda d: d.update(version=99), "field 'version' is 99"),
        (lambda d: d.update(world=3), "field 'world' must be a string"),
        (lambda d: d.update(settings=[]), "field 'settings' must be an object"),
        (lambda d: d.update(format="other"), "field 'format'"),
    ],
)
def test_bad_map_fields_name_file_and_field(tmp_path, edit, message):
    doc = json.loads(save_map(tmp_path / "good.json", small_map()).read_text())
    edit(doc)
    path = write(tmp_path, doc)
    with pytest.raises(MapError) as info:
        load_map(path)
    assert message in str(info.value)
    assert str(info.value).startswith(path)


def test_truncated_and_missing_files(tmp_path):
    text = save_map(tmp_path / "good.json", small_map()).read_text()
    path = write(tmp_path, text[: len(text) // 2])
    with pytest.raises(MapError, match="not valid JSON"):
        load_map(path)
    with pytest.raises(MapError, match="a JSON object"):
        load_map(write(tmp_path, "[1, 2]"))
    with pytest.raises(MapError, match="nothere.json: cannot read"):
        load_map(tmp_path / "nothere.json")
    assert issubclass(MapError, ValueError)


def test_dict_round_trip_without_a_file():
    doc = map_to_dict(small_map())
    assert doc["format"] == MAP_FORMAT and doc["length_m"] == 10.0
    back = map_from_dict(json.loads(json.dumps(doc)), "doc")
    np.testing.assert_allclose(back.centerline, small_map().centerline, atol=1e-6)
    with pytest.raises(MapError, match="^doc: missing field 'widths'"):
        map_from_dict({k: v for k, v in doc.items() if k != "widths"}, "doc")
