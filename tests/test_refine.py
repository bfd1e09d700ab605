"""Refinement from the car's raised pixels (perception/detection/refine.py): the heading of whole
cars, heading and centre of cars cut by the image border."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from uavguide.car import PRIUS
from uavguide.datasets.meshes import _CAR_BELT_Z
from uavguide.perception.detection.decode import Detections
from uavguide.perception.detection.refine import (
    DEFAULT_REFINE,
    RefineConfig,
    blob_axis,
    complete_cut_car,
    cut_car_box,
    ground_contrast,
    refine_detections,
    whole_car_centre,
)


def car_height(heading_deg: float, size=(160, 120), centre=(80.0, 60.0), length_px=60.0, ratio=0.4):
    """Height map [m]: a 1.5 m high length x ratio * length rectangle at image heading h (the
    detector's convention: direction (cos h, -sin h) in (u, v)) on flat ground. A pixel is
    car where its centre is inside, as the ray-casting renderer samples."""
    w, hgt = size
    uu, vv = np.meshgrid(np.arange(w) + 0.5, np.arange(hgt) + 0.5)
    a = math.radians(heading_deg)
    along = (uu - centre[0]) * math.cos(a) - (vv - centre[1]) * math.sin(a)
    across = (uu - centre[0]) * math.sin(a) + (vv - centre[1]) * math.cos(a)
    inside = (np.abs(along) <= length_px / 2) & (np.abs(across) <= ratio * length_px / 2)
    top = np.where(along > 0.1 * length_px, np.float32(0.9), np.float32(1.4))
    return np.where(inside, top, np.float32(0.0))


def dets(box, heading_rad) -> Detections:
    return Detections(
        boxes=np.array([box], np.float32),
        scores=np.array([0.9], np.float32),
        headings=np.array([heading_rad], np.float32),
        centers=np.array([[(box[0] + box[2]) / 2, (box[1] + box[3]) / 2]], np.float32),
    )


def box_of(h) -> list[float]:
    vv, uu = np.nonzero(h > 0)
    return [uu.min(), vv.min(), uu.max() + 1.0, vv.max() + 1.0]


@pytest.mark.parametrize("true_deg", [0.0, 33.0, 90.0, 151.0, -120.0])
def test_axis_recovers_the_body_heading_and_the_network_picks_the_end(true_deg):
    h = car_height(true_deg)
    axis = blob_axis(h, box_of(h))
    assert axis is not None
    err = math.degrees(abs((axis - math.radians(true_deg) + math.pi / 2) % math.pi - math.pi / 2))
    assert err < 0.5  # modulo 180 deg
    net = math.radians(true_deg + 12.0)  # the network 12 deg off, the right end
    out = refine_detections(dets(box_of(h), net), h)
    d = (out.headings[0] - math.radians(true_deg) + math.pi) % (2 * math.pi) - math.pi
    assert abs(math.degrees(d)) < 0.5  # full circle: the network chose the direction


def test_untrusted_blobs_keep_the_network_heading():
    h = car_height(30.0)
    net = math.radians(30.0 + 40.0)  # more than max_change_deg away
    assert refine_detections(dets(box_of(h), net), h).headings[0] == pytest.approx(net)
    # a box at the image border (a cut car)
    h_cut = car_height(0.0, centre=(20.0, 60.0))
    b = box_of(h_cut)
    assert b[0] == 0 and blob_axis(h_cut, b) is None
    # a round blob has no axis
    round_ = np.zeros((120, 160), np.float32)
    cv2.circle(round_, (80, 60), 20, 1.5, -1)
    assert blob_axis(round_, box_of(round_)) is None
    # too few raised pixels, and no detections at all
    assert blob_axis(np.zeros((120, 160), np.float32), [50, 40, 90, 80]) is None
    assert len(refine_detections(Detections.empty(), h)) == 0


def test_bad_config_is_refused():
    with pytest.raises(ValueError, match="min_elongation"):
        RefineConfig(min_elongation=0.5)
    with pytest.raises(ValueError, match="blob_length_m"):
        RefineConfig(blob_width_m=0.0)
    with pytest.raises(ValueError, match="min_end_share"):
        RefineConfig(min_end_share=1.5)
    with pytest.raises(ValueError, match="box_min_pixels"):
        RefineConfig(box_min_pixels=0)


# a car of the refinement's blob size, 60 px long: 20 m away with fx = 60 / 4.37 * 20
CUT_RATIO = DEFAULT_REFINE.blob_width_m / DEFAULT_REFINE.blob_length_m
# [m] a level car top between the nose's heights and the tail's: no side profile tells
# its front from its back
LEVEL_TOP_M = np.float32(1.0)
Z_M, FX = 20.0, 60.0 / DEFAULT_REFINE.blob_length_m * 20.0


def depth_of(h: np.ndarray) -> np.ndarray:
    """z-depth [m] of a height map over level ground seen straight down, its car's roof
    (1.4 m) Z_M away: the height is the ground's z-depth minus the pixel's, as
    ``height_above_ground`` has it."""
    return (Z_M + 1.4 - h).astype(np.float32)


def wrapped_deg(a: float) -> float:
    return math.degrees(abs((a + math.pi) % (2 * math.pi) - math.pi))


def cut_case(true_deg, centre, size=(160, 120)):
    h = car_height(true_deg, size=size, centre=centre, ratio=CUT_RATIO)
    return h, depth_of(h), box_of(h)


@pytest.mark.parametrize(
    "true_deg, centre",
    [
        (0.0, (10.0, 60.0)),  # the rear half out of the left border, along the axis
        (90.0, (80.0, 112.0)),  # the rear out of the bottom
        (35.0, (150.0, 20.0)),  # the front corner out of the top-right corner
        (-150.0, (12.0, 60.0)),  # pointing left, its front out of the left border
    ],
)
def test_a_cut_car_gets_its_axis_and_centre_from_the_edges_and_its_size(true_deg, centre):
    h, depth, box = cut_case(true_deg, centre)
    assert box[0] == 0 or box[1] == 0 or box[2] == h.shape[1] or box[3] == h.shape[0]
    net_heading = math.radians(true_deg + 25.0)  # the network 25 deg off and 10 px away
    net_centre = np.array(centre) + [7.0, -7.0]
    heading, c = complete_cut_car(h, depth, FX, box, net_heading, net_centre)
    assert wrapped_deg(heading - math.radians(true_deg)) < 1.0
    ahead = (
        DEFAULT_REFINE.center_ahead_m
        * FX
        / Z_M
        * np.array([math.cos(math.radians(true_deg)), -math.sin(math.radians(true_deg))])
    )
    assert np.linalg.norm(c - ahead - np.array(centre)) < 1.5
    # the same through refine_detections (boxes at the border take this path)
    out = refine_detections(dets(box, net_heading), h, depth, FX)
    assert wrapped_deg(float(out.headings[0]) - math.radians(true_deg)) < 1.0
    assert np.linalg.norm(out.centers[0] - ahead - np.array(centre)) < 1.5


def test_a_blob_too_wide_to_be_seen_across_is_seen_along():
    """The network 60 deg off: its nearest body direction would be across the car, but the
    blob is longer that way than the car is wide."""
    h, depth, box = cut_case(0.0, (15.0, 60.0))
    heading, _ = complete_cut_car(h, depth, FX, box, math.radians(60.0), np.array([15.0, 60.0]))
    assert wrapped_deg(heading) < 1.0


def test_an_axis_cut_at_both_ends_keeps_the_network_coordinate():
    """A car longer than the image is tall, across it: along the car both ends are cut, so
    the centre along it stays the network's, across it comes from the two sides."""
    h = car_height(90.0, size=(160, 40), centre=(80.0, 20.0), ratio=CUT_RATIO)
    depth = depth_of(h)
    net_centre = np.array([84.0, 23.0])
    heading, c = complete_cut_car(h, depth, FX, box_of(h), math.radians(80.0), net_centre)
    assert wrapped_deg(heading - math.pi / 2) < 1.0
    assert c[1] == pytest.approx(23.0 - DEFAULT_REFINE.center_ahead_m * FX / Z_M, abs=1e-6)
    assert c[0] == pytest.approx(80.0, abs=0.6)
    # a network centre the car could not have (the 60 px car would not cover the 40 px
    # blob) moves to the nearest one that could
    _, c = complete_cut_car(h, depth, FX, box_of(h), math.radians(80.0), np.array([84.0, 45.0]))
    ahead = DEFAULT_REFINE.center_ahead_m * FX / Z_M
    assert c[1] == pytest.approx(0.0 + 30.0 - ahead, abs=0.6)  # its top end at the top row


def test_a_cut_car_without_depth_or_raised_pixels_keeps_the_network():
    h, depth, box = cut_case(0.0, (10.0, 60.0))
    net = dets(box, 0.3)
    kept = refine_detections(net, h)  # no depth: headings of whole cars only
    assert kept.headings[0] == pytest.approx(0.3) and np.all(kept.centers == net.centers)
    flat = np.zeros_like(h)
    assert complete_cut_car(flat, depth_of(flat), FX, box, 0.3, net.centers[0]) is None
    off = RefineConfig(complete_cut=False)
    assert refine_detections(net, h, depth, FX, off).headings[0] == pytest.approx(0.3)


def cut_heading_errors(true_deg, centre, net_off_deg, off: RefineConfig):
    """[deg] ``complete_cut_car``'s heading error on a cut car (``cut_case``) whose network
    heading is ``net_off_deg`` off: as it is, with the config ``off``, and on the same blob
    with a level top (where no side profile can tell anything)."""
    h, depth, box = cut_case(true_deg, centre)
    net, truth = math.radians(true_deg + net_off_deg), math.radians(true_deg)
    level = np.where(h > 0, LEVEL_TOP_M, np.float32(0.0))
    runs = ((h, depth, DEFAULT_REFINE), (h, depth, off), (level, depth_of(level), DEFAULT_REFINE))
    return tuple(wrapped_deg(complete_cut_car(hh, dd, FX, box, net, np.array(centre), cfg)[0]
                             - truth) for hh, dd, cfg in runs)  # fmt: skip


@pytest.mark.parametrize("true_deg, centre", [(0.0, (10.0, 60.0)), (0.0, (150.0, 60.0)),
                                              (90.0, (80.0, 112.0))])  # fmt: skip
def test_a_cut_car_gets_its_front_from_the_cars_profile(true_deg, centre):
    """The network's heading 170 deg off. The blob gives the body axis; its top heights
    (the car's high tail, low nose) say which end is the front, whichever end is cut.
    With that off, the network's direction decides, so the heading comes out 180 deg off;
    so it does on a blob with a level top, where the profile cannot tell."""
    on, off, level = cut_heading_errors(true_deg, centre, 170.0, RefineConfig(profile_front=False))
    assert on < 1.0 and off > 179.0 and level > 179.0


def test_a_sliver_showing_its_last_metre_gets_its_front_from_the_profile():
    """0.7 m of a car's high tail in from the left border (the rest out of the frame), the
    network 170 deg off: two or three 0.25 m bins of its top say it is the tail, so the
    heading turns round; a 1 m minimum (``profile_min_m``) would keep the network's."""
    px_m = 60.0 / DEFAULT_REFINE.blob_length_m
    centre = (0.7 * px_m - 30.0, 60.0)  # the car 60 px long, pointing right (+u)
    h, depth, box = cut_case(0.0, centre)
    net = math.radians(170.0)
    heading, _ = complete_cut_car(h, depth, FX, box, net, np.array(centre))
    assert wrapped_deg(heading) < 1.0
    one_metre = RefineConfig(profile_min_m=1.0)
    heading, _ = complete_cut_car(h, depth, FX, box, net, np.array(centre), one_metre)
    assert wrapped_deg(heading) > 179.0


def prius_height(heading_deg, centre, size=(160, 120), length_px=60.0, drop_m=0.0):
    """Height map [m] of the car description's body seen from above (``PRIUS.profile``:
    its top along the car, flat over the top's width, sloping to the belt line at the
    body's width), ``length_px`` the blob length, at image heading ``heading_deg`` (as
    ``car_height``), its top ``drop_m`` lower (on val the blob's top lies under the
    profile by 0.02-0.12 m, the median by share in view)."""
    w, hgt = size
    uu, vv = np.meshgrid(np.arange(w) + 0.5, np.arange(hgt) + 0.5)
    a, px_m = math.radians(heading_deg), length_px / DEFAULT_REFINE.blob_length_m
    x = ((uu - centre[0]) * math.cos(a) - (vv - centre[1]) * math.sin(a)) / px_m
    y = np.abs((uu - centre[0]) * math.sin(a) + (vv - centre[1]) * math.cos(a)) / px_m
    st = np.asarray(PRIUS.profile)
    top, body, flat = (np.interp(x, st[:, 0], st[:, k]) for k in (1, 2, 3))
    belt = np.minimum(_CAR_BELT_Z, top - 0.06)  # as car_mesh lofts it
    side = belt + (top - belt) * (body / 2 - y) / np.maximum(body / 2 - flat / 2, 1e-6)
    inside = (np.abs(x) <= PRIUS.length_m / 2) & (y <= body / 2)
    return np.where(inside, np.where(y <= flat / 2, top, side) - drop_m, 0.0).astype(np.float32)


@pytest.mark.parametrize("true_deg", [120.0, -120.0, 150.0])
@pytest.mark.parametrize("drop_m", [0.0, 0.15])
def test_a_cars_corner_gets_its_axis_from_the_shape_of_its_top(true_deg, drop_m):
    """A corner of a car's tail in from the left border (8-20 % of the car), the network 80
    deg off: the two edges at right angles allow the axis either way, and the nearest the
    network's is across the car; along the car the top rises as the tail's does, so the
    axis is the car's (``profile_axis``), whatever the top's level (``profile_axis_shape``).
    Comparing the heights as they are, a top 0.15 m low keeps the axis across; with the
    rule off, or on a blob with a level top, it stays across."""
    centre = (-16.0, 60.0)
    h = prius_height(true_deg, centre, drop_m=drop_m)
    box = box_of(h)
    level = np.where(h > 0, LEVEL_TOP_M, np.float32(0.0))
    net, truth = math.radians(true_deg + 80.0), math.radians(true_deg)

    def error(height, config=DEFAULT_REFINE):
        out = complete_cut_car(height, depth_of(height), FX, box, net, np.array(centre), config)
        return wrapped_deg(out[0] - truth)

    assert error(h) < 2.0
    assert abs(error(h, RefineConfig(profile_axis=False)) - 90.0) < 2.0
    assert abs(error(level) - 90.0) < 2.0
    absolute = error(h, RefineConfig(profile_axis_shape=False))
    assert absolute < 2.0 if drop_m == 0.0 else abs(absolute - 90.0) < 2.0


@pytest.mark.parametrize("true_deg", [0.0, 180.0])
def test_a_cut_cars_low_top_still_tells_its_tail(true_deg):
    """2 m of a car's tail in from the border (its front out of the frame), its top 0.2 m
    under the profile, as cut cars' tops lie on val; the network 170 deg off. Raised by
    ``profile_cut_lift_m`` the heights fit the tail, so the heading turns round; as they
    are, the low tail fits neither way by the margin and the network's front stays."""
    px_m = 60.0 / DEFAULT_REFINE.blob_length_m
    half, seen = 0.5 * PRIUS.length_m * px_m, 2.0 * px_m
    centre = (160.0 + half - seen, 60.0) if true_deg == 0.0 else (seen - half, 60.0)
    h = prius_height(true_deg, centre, drop_m=0.2)
    net, truth = math.radians(true_deg + 170.0), math.radians(true_deg)

    def error(config=DEFAULT_REFINE):
        out = complete_cut_car(h, depth_of(h), FX, box_of(h), net, np.array(centre), config)
        return wrapped_deg(out[0] - truth)

    assert error() < 1.0
    assert error(RefineConfig(profile_cut_lift_m=0.0)) > 179.0


def test_a_strip_of_a_cars_flank_keeps_the_networks_front():
    """Cut along its length, a car shows a strip of its side under the profile's width
    share: its heights are the flank's, so the network's front stays."""
    h = car_height(0.0, size=(160, 120), centre=(80.0, 2.0), ratio=CUT_RATIO)  # 1/4 of its width
    depth = depth_of(h)
    net = math.radians(170.0)
    heading, _ = complete_cut_car(h, depth, FX, box_of(h), net, np.array([80.0, 2.0]))
    assert wrapped_deg(heading) > 179.0


def test_a_whole_cars_centre_comes_from_its_blob_unless_the_blob_is_not_the_cars():
    true_deg, centre = 30.0, (80.0, 60.0)
    h = car_height(true_deg, centre=centre, ratio=CUT_RATIO)
    box = box_of(h)
    h += np.float32(0.02) * np.arange(h.shape[1], dtype=np.float32)[None, :]  # a slope
    depth = depth_of(h)
    a = math.radians(true_deg)
    ahead = DEFAULT_REFINE.center_ahead_m * FX / Z_M * np.array([math.cos(a), -math.sin(a)])
    c = whole_car_centre(h, depth, FX, box, a)
    assert np.linalg.norm(c - ahead - np.array(centre)) < 1.0
    out = refine_detections(dets(box, a + 0.1), h, depth, FX)
    assert np.linalg.norm(out.centers[0] - ahead - np.array(centre)) < 1.0
    # a rock against the car: the blob is longer than a car, so the network's centre stays
    rock = np.zeros_like(h)
    cv2.circle(rock, (int(centre[0] + 34), int(centre[1] - 20)), 9, 1.2, -1)
    merged = h + rock
    assert whole_car_centre(merged, depth_of(merged), FX, box, a) is None
    off = RefineConfig(whole_centre=False)
    kept = refine_detections(dets(box, a), h, depth, FX, off)
    assert np.allclose(kept.centers[0], dets(box, a).centers[0])


def test_the_focal_length_comes_from_the_training_frames_field_of_view():
    from uavguide.perception.camera import DEFAULT_HFOV_DEG
    from uavguide.perception.detection.runtime import training_hfov_deg

    assert training_hfov_deg({"dataset": {"config": {"hfov_deg": 45.0}}}) == 45.0
    for missing in (None, {}, {"dataset": None}, {"dataset": {"config": {}}}):
        assert training_hfov_deg(missing) == DEFAULT_HFOV_DEG


def test_a_cars_end_at_the_border_is_not_taken_for_its_side():
    """The front 10 px of a car driving up into the image from below: the strip along the
    border is the car's width, seen whole, so the car cannot lie along the border as the
    network (90 deg off) says."""
    h = car_height(90.0, centre=(80.0, 140.0), ratio=CUT_RATIO)
    depth = depth_of(h)
    heading, _ = complete_cut_car(h, depth, FX, box_of(h), 0.0, np.array([80.0, 115.0]))
    axis_err = math.degrees(abs((heading - math.pi / 2 + math.pi / 2) % math.pi - math.pi / 2))
    assert axis_err < 1.0  # modulo 180 deg: the strip shows neither bonnet nor cabin
    # without the check (and the profile's axis, ``profile_axis``) the network's axis stays
    loose = RefineConfig(seen_tol=10.0, profile_axis=False)
    heading, _ = complete_cut_car(h, depth, FX, box_of(h), 0.0, np.array([80.0, 115.0]), loose)
    assert wrapped_deg(heading) < 1.0 or wrapped_deg(heading - math.pi) < 1.0


def ground_with_noise(shape, sigma_m=0.04, seed=0) -> np.ndarray:
    return np.random.default_rng(seed).normal(0.0, sigma_m, shape).astype(np.float32)


@pytest.mark.parametrize("where", ["bottom", "left"])
def test_a_strip_of_a_car_at_the_border_gets_the_strips_box(where):
    """The last 4 px of a car at the border, its side 0.2-0.5 m high as an oblique view
    shows it, on noisy ground: the network's box, twice as thick and 12 px longer, becomes
    the strip's (IoU 0.5 needs it); the heading and centre steps still read the network's."""
    h = ground_with_noise((120, 160))
    if where == "bottom":
        h[116:, 70:90] += np.linspace(0.2, 0.5, 4, dtype=np.float32)[::-1, None]
        strip, net = [70.0, 116.0, 90.0, 120.0], [64.0, 112.0, 96.0, 120.0]
    else:
        h[40:70, :4] += np.linspace(0.2, 0.5, 4, dtype=np.float32)[None, :]
        strip, net = [0.0, 40.0, 4.0, 70.0], [0.0, 34.0, 8.0, 76.0]
    out = refine_detections(dets(net, 0.3), h)
    np.testing.assert_array_equal(out.boxes[0], strip)
    assert cut_car_box(h, net) is not None
    # off, or no raised pixels: the network's box stays
    kept = refine_detections(dets(net, 0.3), h, config=RefineConfig(cut_box=False))
    np.testing.assert_array_equal(kept.boxes[0], net)
    flat = ground_with_noise((120, 160))
    assert cut_car_box(flat, net) is None
    np.testing.assert_array_equal(refine_detections(dets(net, 0.3), flat).boxes[0], net)


def test_depth_dropouts_do_not_split_a_strip_at_the_border():
    """A strip of a car at the left border with a 2-px depth dropout across it (height 0,
    as ``height_above_ground`` gives no-return pixels): its box is the whole strip, not
    its longer half; with ``cut_box_bridge`` off it is the half."""
    h = ground_with_noise((120, 160))
    h[40:70, :4] += np.linspace(0.2, 0.5, 4, dtype=np.float32)[None, :]
    h[52:54, :4] = 0.0  # dropped out
    net = [0.0, 34.0, 8.0, 76.0]
    np.testing.assert_array_equal(refine_detections(dets(net, 0.3), h).boxes[0],
                                  [0.0, 40.0, 4.0, 70.0])  # fmt: skip
    split = refine_detections(dets(net, 0.3), h, config=RefineConfig(cut_box_bridge=False))
    np.testing.assert_array_equal(split.boxes[0], [0.0, 54.0, 4.0, 70.0])


PAINTED = {"red": (200, 15, 12), "white": (200, 200, 200), "black": (10, 10, 11),
           "blue": (20, 45, 160)}  # fmt: skip
GROUNDS = {"road": (110, 108, 100), "snow": (240, 240, 240)}


@pytest.mark.parametrize("paint", sorted(PAINTED))
@pytest.mark.parametrize("ground", sorted(GROUNDS))
def test_a_colour_unlike_the_ground_joins_a_strip_at_the_border(paint, ground):
    """A strip of a car's side at the left border whose lower half lies within the ground's
    depth noise (0.05 m up, under ``box_min_height_m``): given the frame's RGB, its colour,
    unlike the ground's whatever the paint, puts the whole strip in the box; without RGB,
    or with ``cut_box_colour`` off, the box is the raised half. Paint away from the strip
    and the paint of a whole car's box leave the boxes as they were."""
    h = ground_with_noise((120, 160), sigma_m=0.02)
    h[40:55, :4] += 0.3  # the raised half
    h[55:70, :4] += 0.05  # the low half: only its colour tells it from the ground
    rng = np.random.default_rng(0)
    rgb = np.clip(np.add(GROUNDS[ground], rng.normal(0, 4, (120, 160, 3))), 0, 255)
    rgb = rgb.astype(np.uint8)  # textured ground, sensor noise
    rgb[40:70, :4] = PAINTED[paint]  # the car's paint
    rgb[100, 150] = PAINTED[paint]  # a painted pixel far from the car
    net = [0.0, 34.0, 8.0, 76.0]
    whole = [0.0, 40.0, 4.0, 70.0]
    np.testing.assert_array_equal(refine_detections(dets(net, 0.3), h, rgb=rgb).boxes[0], whole)
    half = [0.0, 40.0, 4.0, 55.0]
    np.testing.assert_array_equal(refine_detections(dets(net, 0.3), h).boxes[0], half)
    off = RefineConfig(cut_box_colour=False)
    np.testing.assert_array_equal(
        refine_detections(dets(net, 0.3), h, config=off, rgb=rgb).boxes[0], half
    )
    # a whole car's box is its blob's, with or without the paint rule
    hw = car_height(30.0) + ground_with_noise((120, 160))
    loose = np.add(box_of(car_height(30.0)), [-2.0, -3.0, 2.0, 1.0])
    red = np.full((120, 160, 3), 110, np.uint8)
    red[hw > 0.15] = PAINTED[paint]
    red[10:14, 10:14] = PAINTED[paint]
    np.testing.assert_array_equal(refine_detections(dets(loose, 0.5), hw, rgb=red).boxes,
                                  refine_detections(dets(loose, 0.5), hw).boxes)  # fmt: skip


def test_ground_contrast_is_relative_to_the_ground_ring():
    """Pixels unlike every colour of the ring (grass and asphalt both, textured) are found,
    whatever their colour; a colour of the ring is not; without a ring, nothing is."""
    rng = np.random.default_rng(1)
    rgb = np.empty((40, 60, 3), np.float64)
    rgb[:, :30] = (60, 75, 35)  # grass
    rgb[:, 30:] = (105, 100, 95)  # asphalt
    rgb = np.clip(rgb * rng.uniform(0.85, 1.15, (40, 60, 1)), 0, 255).astype(np.uint8)
    local = np.zeros((40, 60), np.float32)
    inner = (slice(15, 25), slice(20, 40))
    for colour in [(200, 15, 12), (200, 200, 200), (10, 10, 11), (20, 45, 160)]:
        img = rgb.copy()
        img[inner] = colour
        found = ground_contrast(img, local, (True, True, True, True))
        assert found[inner].all() and found.sum() == 200, colour
    img = rgb.copy()
    img[inner] = (60, 75, 35)  # grass on the road: a ring colour, not a car
    assert not ground_contrast(img, local, (True, True, True, True)).any()
    high = np.full((40, 60), 0.5, np.float32)  # no ring pixel near the ground
    assert not ground_contrast(img, high, (True, True, True, True)).any()


def test_rgb_of_another_size_or_type_is_refused():
    h = ground_with_noise((120, 160))
    with pytest.raises(ValueError, match=r"rgb must be \(H, W, 3\).*\(120, 160\)"):
        refine_detections(dets([0.0, 34.0, 8.0, 76.0], 0.3), h, rgb=np.zeros((60, 80, 3), np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        refine_detections(dets([0.0, 34.0, 8.0, 76.0], 0.3), h, rgb=np.zeros((120, 160, 3)))
    with pytest.raises(ValueError, match="min_contrast"):
        RefineConfig(min_contrast=500)


def test_a_whole_cars_box_is_its_blobs_unless_whole_box_is_off():
    h = car_height(30.0) + ground_with_noise((120, 160))
    tight = box_of(car_height(30.0))
    net = np.add(tight, [-2.0, -3.0, 2.0, 1.0])  # the network's box, loose
    np.testing.assert_array_equal(refine_detections(dets(net, 0.5), h).boxes[0], tight)
    kept = refine_detections(dets(net, 0.5), h, config=RefineConfig(whole_box=False))
    np.testing.assert_array_equal(kept.boxes[0], net)
    # a box without raised pixels under it stays the network's
    flat = ground_with_noise((120, 160))
    np.testing.assert_array_equal(refine_detections(dets(net, 0.5), flat).boxes[0], net)


def test_the_local_ground_is_a_plane_in_inverse_depth_whatever_the_global_fit():
    """A frame whose global ground fit is off by metres (across a valley or ridge): the
    heights above it bend across a crop by more than a car stands, so a plane fitted to
    them is not the ground round the car; a plane fitted in inverse depth is (a plane
    under perspective), and the car's blob, box and centre come out right. The old way
    (``ground_from_depth=False``) loses the car."""
    true_deg, centre = 30.0, (80.0, 60.0)
    car = car_height(true_deg, centre=centre, ratio=CUT_RATIO)
    u = np.arange(car.shape[1], dtype=np.float64)[None, :] + 0.5
    ground = 1.0 / (1 / 19.0 + (1 / 21.0 - 1 / 19.0) * u / car.shape[1])  # 19-21 m z-depth
    depth = np.broadcast_to(ground - car, car.shape).astype(np.float32)
    fitted = 1.0 / (1 / 15.0 + (1 / 80.0 - 1 / 15.0) * u / car.shape[1])  # the global fit's
    height = np.broadcast_to(fitted - depth, car.shape).astype(np.float32)  # -4 to +32 m
    box = box_of(car)
    a = math.radians(true_deg)
    ahead = DEFAULT_REFINE.center_ahead_m * FX / Z_M * np.array([math.cos(a), -math.sin(a)])
    c = whole_car_centre(height, depth, FX, box, a)
    assert c is not None and np.linalg.norm(c - ahead - np.array(centre)) < 1.5
    assert np.allclose(cut_car_box(height, box, depth=depth), box)
    old = RefineConfig(ground_from_depth=False)
    assert whole_car_centre(height, depth, FX, box, a, old) is None
    assert not np.allclose(cut_car_box(height, box, old, depth=depth), box)


def test_the_local_ground_is_the_road_not_a_plane_tilted_onto_the_slope_beside_it():
    """A car on a level road whose edge falls away (0.2 m a pixel) under one side of the
    crop's ring: a least-squares plane through all the ring tilts towards the slope, the
    road on the other side stands above it and joins the blob; the plane of most support
    (``ground_robust``) is the road's, and the car keeps its box and centre."""
    car = car_height(0.0, ratio=CUT_RATIO)
    u = np.arange(car.shape[1], dtype=np.float32)[None, :] + 0.5
    h = (np.where(u < 50.0, -0.2 * (50.0 - u), 0.0) + car).astype(np.float32)
    box, depth = box_of(car), depth_of(h)
    assert np.allclose(cut_car_box(h, box, depth=depth), box)
    c = whole_car_centre(h, depth, FX, box, 0.0)
    assert c is not None and abs(c[1] - 60.0) < 0.5
    tilted = RefineConfig(ground_robust=False)
    assert not np.allclose(cut_car_box(h, box, tilted, depth=depth), box)
    assert whole_car_centre(h, depth, FX, box, 0.0, tilted) is None


@pytest.mark.parametrize("true_deg", [20.0, 35.0])
def test_a_whole_cars_axis_is_its_blobs_not_that_of_a_rock_in_its_box(true_deg):
    """A rock in a corner of the car's box, apart from the car: the axis of every raised
    pixel in the box turns towards it (4-5 deg); the axis of the car's blob above the local
    ground (``axis_from_ground``) is the car's."""
    car = car_height(true_deg, ratio=CUT_RATIO)
    box = box_of(car)
    h = car.copy()
    x0, y0 = int(box[0]), int(box[1])
    assert not car[y0 : y0 + 8, x0 : x0 + 8].any()
    h[y0 : y0 + 8, x0 : x0 + 8] = 1.0
    net = math.radians(true_deg + 10.0)
    out = refine_detections(dets(box, net), h, depth_of(h), FX)
    assert wrapped_deg(float(out.headings[0]) - math.radians(true_deg)) < 0.2
    old = refine_detections(
        dets(box, net), h, depth_of(h), FX, RefineConfig(axis_from_ground=False)
    )
    assert wrapped_deg(float(old.headings[0]) - math.radians(true_deg)) > 3.0


@pytest.mark.parametrize("true_deg", [0.0, 63.0, -140.0])
def test_a_whole_car_gets_its_front_from_its_side_profile(true_deg):
    """A whole car the network takes the wrong way round (170 deg off): the blob's axis
    keeps the network's end, then its top over the whole length (high tail, low nose)
    turns it round. With ``whole_front`` off it stays reversed, and so it does for a blob
    with a level top, where the profile cannot tell."""
    h = car_height(true_deg, ratio=CUT_RATIO)
    box, net = box_of(h), math.radians(true_deg + 170.0)
    out = refine_detections(dets(box, net), h, depth_of(h), FX)
    assert wrapped_deg(float(out.headings[0]) - math.radians(true_deg)) < 1.0
    off = RefineConfig(whole_front=False)
    out = refine_detections(dets(box, net), h, depth_of(h), FX, off)
    assert wrapped_deg(float(out.headings[0]) - math.radians(true_deg)) > 179.0
    level = np.where(h > 0, LEVEL_TOP_M, np.float32(0.0))
    out = refine_detections(dets(box, net), level, depth_of(level), FX)
    assert wrapped_deg(float(out.headings[0]) - math.radians(true_deg)) > 179.0


def test_the_profiles_bin_tops_are_numpys_percentiles():
    from uavguide.perception.detection.cut_car import _bin_tops

    rng = np.random.default_rng(0)
    for _ in range(50):
        n = int(rng.integers(0, 120))
        idx, h, x = rng.integers(0, 10, n), rng.normal(size=n), rng.normal(size=n)
        tops, xs = _bin_tops(idx, h, x, 90.0)
        full = [k for k in np.unique(idx) if (idx == k).sum() >= 5]
        assert np.allclose(tops, [np.percentile(h[idx == k], 90.0) for k in full], atol=1e-12)
        assert np.allclose(xs, [x[idx == k].mean() for k in full], atol=1e-12)
