"""Road map builder: a winding road with hairpins from noisy overlapping frames; scoring."""

from __future__ import annotations

import math

import numpy as np
import pytest

from uavguide.perception import camera
from uavguide.perception.road.map_errors import centerline_errors
from uavguide.perception.road.map_file import load_map, save_map
from uavguide.perception.road.map_fill import fill_frame
from uavguide.perception.road.mapper import MapperConfig, RoadMapper, arc_end
from uavguide.perception.road.segmentation import RoadSegmentation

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


def test_pose_gives_same_map_as_its_transform():
    frames, _ = flight(np.random.default_rng(2), spacing=5.0, wrong_arm=())
    a, b = RoadMapper(), RoadMapper()
    for seg, T in frames:
        pose = camera.Pose(*T[:3, 3], 0.0, 0.0, 0.0)
        a.add(seg, pose)
        b.add(seg, camera.world_from_camera(pose))
    assert a.n_points == b.n_points > 0
    assert np.allclose(a.build().centerline, b.build().centerline)


def _lateral(points, line, yaw):
    """(arc length, lateral offset +left) [m] of points from the nearest line point."""
    j = np.argmin(np.linalg.norm(points[:, None, :2] - line[None, :, :2], axis=2), axis=1)
    d = points[:, :2] - line[j, :2]
    return j * 0.1, -np.sin(yaw[j]) * d[:, 0] + np.cos(yaw[j]) * d[:, 1]


def test_fill_sections_stand_in_where_the_plane_ones_are_off():
    """Over 100-165 m of the road a flush shoulder lets the left edge run 0.5-0.8 m on
    (the width filter keeps those sections), and over 190-220 m both edges sit 0.4 m to
    the left at the right width: the plane map drifts left there. A second segmenter's
    sections (on the true line, 0.03 m noise) take over there, and elsewhere most plane
    sections stay."""
    rng = np.random.default_rng(3)
    frames, line = flight(rng, cut_share=0.0, gross_share=0.0, wrong_arm=())
    _, _, yaw = winding_road()
    normal = np.stack([-np.sin(yaw), np.cos(yaw)], 1)
    plane, both = RoadMapper(), RoadMapper()
    n_fill = 0
    for seg, T in frames:
        left, right = (camera.transform_points(T, e) for e in seg.edges_cam)
        s, _ = _lateral(0.5 * (left + right), line, yaw)
        j = np.round(s / 0.1).astype(int)
        flush = (s >= 100.0) & (s < 165.0)
        left[flush, :2] += rng.uniform(0.5, 0.8, (flush.sum(), 1)) * normal[j[flush]]
        aside = (s >= 190.0) & (s < 220.0)
        left[aside, :2] += 0.4 * normal[j[aside]]
        right[aside, :2] += 0.4 * normal[j[aside]]
        mid = line[j] + np.c_[rng.normal(0, 0.03, (len(j), 2)), np.zeros(len(j))]
        fl, fr = mid.copy(), mid.copy()
        fl[:, :2] += 3.45 * normal[j]
        fr[:, :2] -= 3.45 * normal[j]
        n_fill += len(j)
        plane.add(make_segmentation(left, right, T), T)
        both.add(make_segmentation(left, right, T), T, fill=make_segmentation(fl, fr, T))
    a, b = plane.build(), both.build()
    sa, la = _lateral(a.centerline, line, yaw)
    sb, lb = _lateral(b.centerline, line, yaw)
    for lo, hi, off in ((105, 160, 0.2), (195, 215, 0.3)):
        assert np.mean(la[(sa > lo) & (sa < hi)]) > off  # the plane sections alone: drawn left
        assert np.abs(lb[(sb > lo) & (sb < hi)]).max() < 0.08  # the fill's line there
    assert np.abs(lb[(sb > 10) & (sb < 240)]).max() < 0.12
    filled = b.settings["stats"]["n_filled"]
    assert a.settings["stats"]["n_filled"] == 0 and 0 < filled < 0.6 * n_fill


def test_fill_frame_keeps_agreeing_plane_sections_and_drops_the_rest_near_the_fill():
    """Along a straight road (x 0-25 m) the plane sections agree with the colour ones up
    to x = 10 and sit 0.5 m aside beyond; the colour sections stop at x = 15 (a road's
    end, say). Kept: the agreeing plane sections; the colour ones where the plane's are
    off; plane sections more than fill_cover_m past the last colour one."""
    c = MapperConfig()
    x = np.arange(0.0, 25.0, 0.25)
    y = np.where(x < 10.0, 0.0, 0.5)
    plane = np.c_[x, y, np.zeros_like(x)]
    fx = np.arange(0.0, 15.0, 0.25)
    fill = np.c_[fx, np.zeros_like(fx), np.zeros_like(fx)]
    center, width, n = fill_frame(plane, np.full(len(x), 8.0), np.ones(len(x), bool), fill,
                                  np.full(len(fx), 7.0), 8.0, 7.0, 0.84, c)  # fmt: skip
    got = {(round(float(a), 2), round(float(b), 2)) for a, b in center[:, :2]}
    assert all((float(a), 0.0) in got for a in x[x < 9.0])  # agreeing plane sections stay
    assert n == int((fx > x[x < 10.0].max() + c.fill_gap_m).sum())  # the colour beyond
    beyond = center[center[:, 1] == 0.5, 0]
    gap = np.hypot(beyond - fx[-1], 0.5)  # to the last colour section
    assert gap.min() > c.fill_cover_m and gap.min() < c.fill_cover_m + 0.3  # only past it


def test_fill_alone_in_a_frame_maps():
    """A frame the map segmenter missed (None) may still bring the fill's sections."""
    frames, _ = flight(np.random.default_rng(4), spacing=3.0, gross_share=0.0, wrong_arm=())
    mapper = RoadMapper()
    for i, (seg, T) in enumerate(frames):
        mapper.add(None if i % 2 else seg, T, fill=seg)
    assert mapper.n_frames == len(frames) and mapper.add(None, frames[0][1]) == 0
    assert mapper.n_skipped == 1
    assert mapper.build().settings["stats"]["n_filled"] > 0


# ---------------------------------------------------------------------- files
def test_built_map_round_trip(tmp_path, built):
    road_map, _, _ = built
    back = load_map(save_map(tmp_path / "map.json", road_map))
    assert np.allclose(back.centerline, road_map.centerline, atol=1e-6)
    assert back.settings["mapper"]["spacing_m"] == 0.5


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


def test_with_config_rebuilds_the_same_frames_under_another_config(built):
    import dataclasses

    road_map, line, mapper = built
    start, end = line[50, :2], line[-80, :2]
    same = mapper.with_config(mapper.config).build(start=start, end=end)
    np.testing.assert_array_equal(same.centerline, mapper.build(start=start, end=end).centerline)
    other = mapper.with_config(dataclasses.replace(mapper.config, end_taper_m=0.0))
    assert other.n_frames == mapper.n_frames and other.config.end_taper_m == 0.0
    no_arc = other.build(start=start, end=end).centerline
    assert no_arc.shape != same.centerline.shape or not np.array_equal(no_arc, same.centerline)


def test_arc_end_replaces_a_drifting_end_with_the_circle():
    """A line on a 40 m circle whose last 2.5 m drift 0.8 m sideways (the cuts at a
    mask's rounded end): ``arc_end`` puts its last 3 m back on the circle."""
    r = 40.0
    s = np.arange(0.0, 60.0 + 1e-9, 0.5)
    a = s / r
    line = np.column_stack([r * np.sin(a), r * (1 - np.cos(a)), 0.01 * s])
    drift = np.clip((s - 57.5) / 2.5, 0.0, 1.0) * 0.8
    normal = np.column_stack([-np.sin(a), np.cos(a)])  # towards the centre (left)
    bent = line.copy()
    bent[:, :2] += drift[:, None] * normal
    out, widths = arc_end(bent, np.full(len(s), 7.0), line[-1, :2], taper_m=3.0, fit_m=10.0)
    assert len(out) == len(widths)
    dist = np.abs(np.hypot(out[:, 0], out[:, 1] - r) - r)  # off the true circle [m]
    assert dist.max() < 0.03
    assert np.linalg.norm(out[-1, :2] - line[-1, :2]) < 0.05  # reaches the end's foot
    assert out[-1, 2] == pytest.approx(line[-1, 2], abs=0.01)  # z continues its slope
    short = bent[:20]  # shorter than taper + fit: unchanged
    same, _ = arc_end(short, np.full(20, 7.0), short[-1, :2], 3.0, 10.0)
    np.testing.assert_array_equal(same, short)


def test_build_joins_the_line_to_a_measured_end(built):
    """``build(end_edge=(point, direction))``: the line's last ``end_join_m`` before the
    point become a curve that ends there along the direction; the rest stays."""
    _, line, mapper = built
    start, end = line[50, :2], line[-80, :2]
    plain = mapper.build(start=start, end=end)
    tan = plain.centerline[-1, :2] - plain.centerline[-3, :2]
    tan /= np.linalg.norm(tan)
    left = np.array([-tan[1], tan[0]])
    a = math.radians(8.0)
    d = math.cos(a) * tan + math.sin(a) * left
    point = plain.centerline[-1, :2] + 0.4 * left  # the measured end, 0.4 m aside
    joined = mapper.build(start=start, end=end, end_edge=(point, d))
    assert np.linalg.norm(joined.centerline[-1, :2] - point) < 1e-6
    last = joined.centerline[-1, :2] - joined.centerline[-2, :2]
    assert math.degrees(math.acos(last @ d / np.linalg.norm(last))) < 2.0
    cut = plain.s[-1] - mapper.config.end_join_m - 0.5
    n = int(np.searchsorted(plain.s, cut))
    np.testing.assert_allclose(joined.centerline[:n], plain.centerline[:n], atol=1e-9)
    assert np.allclose(np.diff(joined.s)[:-1], 0.5, atol=1e-6)
    assert len(joined.widths) == len(joined.centerline) == len(joined.s)
