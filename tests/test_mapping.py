"""Road map builder: a winding road with hairpins from noisy overlapping frames; map files."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from uavguide.perception import camera
from uavguide.perception.road.mapper import (
    MapError,
    MapperConfig,
    RoadMap,
    RoadMapper,
    centerline_errors,
    load_map,
    save_map,
)
from uavguide.perception.road.plane import RoadSegmentation

WIDTH = 7.0  # [m]


def winding_road(step=0.1):
    """True centre line (N, 3): bends and two hairpins (radius 6 m and 7 m: the arms are
    12-14 m apart, 5-7 m of ground between the road edges), grade 6 %."""
    segs = [(30, 0), (25, 1 / 25), (20, 0), (math.pi * 6, -1 / 6), (25, 0), (20, 1 / 15),
            (30, 0), (math.pi * 7, 1 / 7), (30, 0)]  # fmt: skip
    kappa = np.concatenate([np.full(int(round(length / step)), k) for length, k in segs])
    yaw = np.concatenate([[0.0], np.cumsum(kappa[:-1] * step)])
    x = np.concatenate([[0.0], np.cumsum(np.cos(yaw[:-1]) * step)])
    y = np.concatenate([[0.0], np.cumsum(np.sin(yaw[:-1]) * step)])
    s = np.arange(len(x)) * step
    return np.stack([x, y, 40.0 - 0.06 * s], 1), s, yaw


def make_segmentation(left_w, right_w, T) -> RoadSegmentation:
    T_cam_world = camera.invert_transform(T)
    lc = camera.transform_points(T_cam_world, left_w)
    rc = camera.transform_points(T_cam_world, right_w)
    return RoadSegmentation(
        ok=len(lc) > 0,
        reason="ok",
        mask=np.zeros((1, 1), bool),
        height_above_plane=np.zeros((1, 1), np.float32),
        edges_cam=(lc, rc),
        center_cam=0.5 * (lc + rc),
        T_world_cam=T,
    )


def flight(rng, spacing=1.5, view=10.0, section=0.4, sigma=0.12, cut_share=0.1,
           gross_share=0.04, wrong_arm=(60, 61, 62, 120)):  # fmt: skip
    """Frames in flight order: (segmentation, T_world_cam).

    The drone wanders +-0.6 m about the centre line; each frame sees the road +-``view`` m
    along it in sections ``section`` apart with edge noise ``sigma``; ``cut_share`` of the
    sections have one edge cut 0.5-3 m short (a hole in the mask), ``gross_share`` are
    moved 3-8 m sideways (ground taken for road), and the frames in ``wrong_arm`` see a
    part of the road 60 m further on (another arm of a hairpin) instead of the one below.
    """
    line, s, yaw = winding_road()
    ds = s[1] - s[0]
    normal = np.stack([-np.sin(yaw), np.cos(yaw)], 1)
    frames = []
    for fi, sf in enumerate(np.arange(0.0, s[-1] + 1e-9, spacing)):
        i = min(int(round(sf / ds)), len(s) - 1)
        nadir = line[i, :2] + 0.6 * math.sin(sf / 15.0) * normal[i]
        pose = camera.Pose(nadir[0], nadir[1], line[i, 2] + 18.0, 0.0, 0.0, yaw[i])
        T = camera.world_from_camera(pose)
        s0 = sf + (60.0 if fi in wrong_arm else 0.0)
        q = np.arange(s0 - view, s0 + view, section) + rng.uniform(0, section)
        q = q[(q >= 0) & (q <= s[-1])]
        j = np.clip(np.round(q / ds).astype(int), 0, len(s) - 1)
        c = line[j] + np.c_[rng.normal(0, 0.03, (len(j), 2)), rng.normal(0, 0.02, len(j))]
        half_l = WIDTH / 2 + rng.normal(0, sigma, len(j))
        half_r = WIDTH / 2 + rng.normal(0, sigma, len(j))
        cut = rng.random(len(j)) < cut_share
        half_l[cut] -= rng.uniform(0.5, 3.0, cut.sum())
        left, right = c.copy(), c.copy()
        left[:, :2] += half_l[:, None] * normal[j]
        right[:, :2] -= half_r[:, None] * normal[j]
        gross = rng.random(len(j)) < gross_share
        side = rng.choice([-1.0, 1.0], (gross.sum(), 1))
        shift = rng.uniform(3, 8, (gross.sum(), 1)) * side * normal[j][gross]
        left[gross, :2] += shift
        right[gross, :2] += shift
        frames.append((make_segmentation(left, right, T), T))
    return frames, line


@pytest.fixture(scope="module")
def built():
    frames, line = flight(np.random.default_rng(0))
    mapper = RoadMapper(MapperConfig(), world="synthetic")
    for seg, T in frames:
        mapper.add(seg, T)
    return mapper.build(), line, mapper


def test_winding_road_with_hairpins_is_rebuilt(built):
    road_map, line, mapper = built
    err = centerline_errors(road_map.centerline, line)
    assert err["mean"] <= 0.2
    assert err["max"] <= 0.6
    assert err["coverage"] == 1.0
    assert abs(road_map.width - WIDTH) < 0.1
    assert np.all(np.abs(road_map.widths - WIDTH) < 0.3)
    stats = road_map.settings["stats"]
    assert stats["n_width_rejected"] > 0 and stats["n_outliers"] > 0
    assert road_map.world == "synthetic"


def test_samples_every_half_metre_in_road_order(built):
    road_map, line, _ = built
    steps = np.linalg.norm(np.diff(road_map.centerline[:, :2], axis=0), axis=1)
    assert np.allclose(np.diff(road_map.s)[:-1], 0.5, atol=1e-3)
    assert np.all(np.abs(steps[:-1] - 0.5) < 0.02)
    assert abs(road_map.length - (len(line) - 1) * 0.1) < 1.0
    # In road order: the samples follow the truth's arc length monotonically, also
    # through the hairpins (nearest-neighbour chaining would jump between the arms).
    fine = np.cumsum(np.r_[0.0, np.linalg.norm(np.diff(line[:, :2], axis=0), axis=1)])
    d = np.linalg.norm(road_map.centerline[:, None, :2] - line[None, ::5, :2], axis=2)
    s_true = fine[::5][np.argmin(d, axis=1)]
    assert np.all(np.diff(s_true) > -0.6)
    # Heights follow the road too.
    z_true = 40.0 - 0.06 * s_true
    assert np.abs(road_map.centerline[:, 2] - z_true).max() < 0.2


def test_pose_or_T_and_skipped_frames():
    frames, _ = flight(np.random.default_rng(1), spacing=3.0, gross_share=0.0, wrong_arm=())
    a, b = RoadMapper(), RoadMapper()
    for seg, T in frames:
        a.add(seg, T)
        b.add(seg)  # falls back to segmentation.T_world_cam
    bad = RoadSegmentation(False, "no plane", np.zeros((1, 1), bool), np.zeros((1, 1)))
    assert a.add(bad) == 0 and a.n_skipped == 1
    assert a.n_points == b.n_points > 0
    assert np.allclose(a.build().centerline, b.build().centerline)
    no_pose = RoadSegmentation(True, "ok", np.zeros((1, 1), bool), np.zeros((1, 1)),
                               edges_cam=(np.zeros((3, 3)), np.ones((3, 3))))  # fmt: skip
    with pytest.raises(ValueError, match="pose"):
        RoadMapper().add(no_pose)
    with pytest.raises(ValueError, match="no road observations"):
        RoadMapper().build()


def test_pose_gives_same_world_points_as_its_transform():
    frames, _ = flight(np.random.default_rng(2), spacing=5.0, wrong_arm=())
    seg, T = frames[3]
    pose = camera.Pose(*T[:3, 3], 0.0, 0.0, 0.0)
    T_pose = camera.world_from_camera(pose)
    a, b = RoadMapper(), RoadMapper()
    a.add(seg, pose)
    b.add(seg, T_pose)
    assert np.allclose(a._frames[0].center, b._frames[0].center)


# ---------------------------------------------------------------------- files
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


def test_built_map_round_trip(tmp_path, built):
    road_map, _, _ = built
    back = load_map(save_map(tmp_path / "map.json", road_map))
    assert np.allclose(back.centerline, road_map.centerline, atol=1e-6)
    assert back.settings["mapper"]["spacing_m"] == 0.5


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


# ---------------------------------------------------------------------- scoring
def test_centerline_errors_symmetric_and_coverage():
    t = np.linspace(0, 50, 101)
    truth = np.stack([t, np.zeros_like(t)], 1)
    same = centerline_errors(truth, truth)
    assert same["max"] < 1e-9 and same["coverage"] == 1.0
    shifted = centerline_errors(truth[::10] + [0.0, 0.3], truth)  # sparse map, 0.3 m off
    assert shifted["map_to_truth_mean"] == pytest.approx(0.3, abs=1e-6)
    assert shifted["truth_to_map_max"] == pytest.approx(0.3, abs=0.02)  # segments, not vertices
    half = centerline_errors(truth[:51], truth)  # map covers the first half only
    assert half["map_to_truth_max"] < 1e-9
    assert half["truth_to_map_max"] == pytest.approx(25.0, abs=0.1)
    assert half["coverage"] == pytest.approx(0.52, abs=0.02)
    with pytest.raises(ValueError):
        centerline_errors(truth[:1], truth)


def test_build_trims_to_known_start_and_end(built):
    road_map, line, mapper = built
    start, end = line[50, :2], line[-80, :2]  # 5 m in, 8 m before the end
    trimmed = mapper.build(start=start, end=end)
    assert np.linalg.norm(trimmed.centerline[0, :2] - start) < 0.1
    assert np.linalg.norm(trimmed.centerline[-1, :2] - end) < 0.1
    assert trimmed.length == pytest.approx(road_map.length - 13.0, abs=0.5)
    assert np.allclose(np.diff(trimmed.s)[:-1], 0.5, atol=1e-6)
    assert len(trimmed.widths) == len(trimmed.centerline) == len(trimmed.s)


def test_arc_end_replaces_a_drifting_end_with_the_circle():
    """A line on a 40 m circle whose last 2.5 m drift 0.8 m sideways (the cuts at a
    mask's rounded end): ``_arc_end`` puts its last 3 m back on the circle."""
    from uavguide.perception.road.mapper import _arc_end

    r = 40.0
    s = np.arange(0.0, 60.0 + 1e-9, 0.5)
    a = s / r
    line = np.column_stack([r * np.sin(a), r * (1 - np.cos(a)), 0.01 * s])
    drift = np.clip((s - 57.5) / 2.5, 0.0, 1.0) * 0.8
    normal = np.column_stack([-np.sin(a), np.cos(a)])  # towards the centre (left)
    bent = line.copy()
    bent[:, :2] += drift[:, None] * normal
    out, widths = _arc_end(bent, np.full(len(s), 7.0), line[-1, :2], taper_m=3.0, fit_m=10.0)
    assert len(out) == len(widths)
    dist = np.abs(np.hypot(out[:, 0], out[:, 1] - r) - r)  # off the true circle [m]
    assert dist.max() < 0.03
    assert np.linalg.norm(out[-1, :2] - line[-1, :2]) < 0.05  # reaches the end's foot
    assert out[-1, 2] == pytest.approx(line[-1, 2], abs=0.01)  # z continues its slope
    short = bent[:20]  # shorter than taper + fit: unchanged
    same, _ = _arc_end(short, np.full(20, 7.0), short[-1, :2], 3.0, 10.0)
    np.testing.assert_array_equal(same, short)


def test_run_medians_are_numpys_medians_of_each_run():
    """The fit's bin medians in one sort per column: the same numbers as np.median on each
    run (odd and even runs, ties, 1-D and 2-D, float32 and float64)."""
    from uavguide.perception.road.mapper import _run_medians

    rng = np.random.default_rng(0)
    for dtype in (np.float64, np.float32):
        counts = rng.integers(1, 9, size=400)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        x = rng.normal(size=(int(counts.sum()), 3)).astype(dtype)
        x[5:12] = 1.0  # ties inside runs
        runs = list(zip(starts, counts, strict=True))
        want = np.array([np.median(x[s : s + n], axis=0) for s, n in runs])
        got = _run_medians(x, starts, counts)
        assert got.dtype == want.dtype and np.array_equal(got, want)
        want1 = np.array([np.median(x[s : s + n, 1]) for s, n in runs])
        assert np.array_equal(_run_medians(x[:, 1], starts, counts), want1)
