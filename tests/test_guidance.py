"""The mapping flight's guidance: circle crossings, the way on at a hairpin, and the end
survey's verdicts (keep or replace the first estimate, the road's lip, a bend)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_road_end import lip_profile

from uavguide.control.end_survey import Survey
from uavguide.control.guidance import CameraView, Guidance, GuidanceConfig, State
from uavguide.control.path import circle_crossings
from uavguide.perception import camera
from uavguide.perception.road.centreline import RoadView
from uavguide.perception.road.road_end import LipConfig, RoadEndMeter, SurveyFrame

CAMERA = CameraView(10.0, 60.0, 320, 240)
K = camera.intrinsics_for(320, 240, 60.0).K


def _guidance(x0=0.0, y0=0.0, yaw0=0.0, cfg=None) -> Guidance:
    meter = RoadEndMeter(K, LipConfig())
    return Guidance(cfg or GuidanceConfig(), CAMERA, meter, x0, y0, yaw0)


def test_circle_crossings_of_a_line_and_a_hairpin():
    s = np.linspace(-10, 10, 201)
    line = np.column_stack([s, np.zeros_like(s)])  # centre line along +x
    cr = circle_crossings(line, (0.0, 0.0), 3.0, 0.6, 6.0)
    angles = sorted(round(math.degrees(c.angle)) % 360 for c in cr)
    assert len(cr) == 2 and abs(angles[0] - 0) <= 4 and abs(angles[1] - 180) <= 4


def test_the_way_on_at_a_hairpin_goes_into_the_bend():
    """Hairpin of radius 5 around the origin: entry arm x = 5 (going +y), exit arm
    x = -5. Flown up the entry arm to the bend, the command leads on into the bend, not
    back down the arm."""
    t = np.linspace(0, math.pi, 100)
    arm = np.linspace(-20, 0, 80)
    pts = np.concatenate([np.column_stack([np.full(80, 5.0), arm]),
                          np.column_stack([5 * np.cos(t), 5 * np.sin(t)]),
                          np.column_stack([np.full(80, -5.0), arm[::-1]])])  # fmt: skip
    view = RoadView(pts, 17.0, 17.0, 0.0)  # no mask: no end in view
    g = _guidance(5.0, -12.0, math.pi / 2)
    cmd = None
    for k, y in enumerate(np.arange(-12.0, 0.01, 0.5)):  # fly the entry arm up to the bend
        cmd = g.step(0.1 * k, np.array([5.0, y]), math.pi / 2, view)
    assert g.state is State.TRACK and cmd.state is State.TRACK
    assert cmd.vy > 0.2  # on into the bend


def _flown_line(heading: float) -> tuple[Guidance, RoadView]:
    """Flown along the centre line y = 0 from x = -20 to 0, the heading then turned to
    ``heading`` (a spur of the centre line at a hairpin's outer side can turn it)."""
    s = np.linspace(-30, 30, 301)
    view = RoadView(np.column_stack([s, np.zeros_like(s)]), 17.0, 17.0, 0.0)
    g = _guidance(-20.0, 0.0, 0.0)
    for k, x in enumerate(np.arange(-20.0, 0.01, 0.5)):
        g.step(0.1 * k, np.array([x, 0.0]), 0.0, view)
    assert g.state is State.TRACK and g.path_length > 15
    g.heading = heading
    return g, view


@pytest.mark.parametrize("state", [State.LOST, State.ACQUIRE])
def test_recovering_the_way_on_is_the_road_not_flown_whatever_the_heading(state):
    """The unflown road lies 155 deg off the heading (over ``max_turn_deg``), the flown
    road 25 deg: a search that finds the road takes the unflown way, not the way back."""
    g, view = _flown_line(math.radians(155))
    g.state = state
    cmd = g.step(5.0, np.array([0.0, 0.0]), math.radians(155), view)
    assert g.state is State.TRACK and cmd.vx > 0.5


def test_a_flown_crossing_leading_back_is_not_a_way_on():
    """Tracking with the heading turned back along the path flown, the only crossing
    within 45 deg of it is flown road behind: no way on (the road is lost and the search
    takes over), never a flight back along the road."""
    g, view = _flown_line(math.radians(170))
    cmds = [g.step(5.0 + 0.1 * k, np.array([0.0, 0.0]), math.radians(170), view)
            for k in range(g.cfg.lost_grace_ticks + 1)]  # fmt: skip
    assert all(c.note == "hold" and c.vx > 0.5 for c in cmds[:-1])  # the last velocity
    assert g.state is State.LOST
    cmd = g.step(5.5, np.array([0.0, 0.0]), math.radians(170), view)
    assert g.state is State.TRACK and cmd.vx > 0.5  # found again: the way not flown


def _survey_mask(mask_end_x: float, width_m: float = 7.0):
    """A nadir camera 17 m above flat ground z = 0 at x = 9, looking along +x, and the
    road mask of a road along the x axis whose mask runs to ``mask_end_x``."""
    pose = camera.Pose(9.0, 0.0, 17.0, 0.0, 0.0, 0.0)
    T_world_cam = camera.world_from_camera(pose)
    rays = camera.pixel_rays(K, 320, 240).reshape(-1, 3)  # camera frame, z = 1
    world = camera.transform_points(T_world_cam, rays * 17.0)  # nadir: depth 17 m = ground
    x, y = world[:, 0].reshape(240, 320), world[:, 1].reshape(240, 320)
    return camera.invert_transform(T_world_cam), (np.abs(y) < width_m / 2) & (x < mask_end_x)


def _surveying(g: Guidance, first_x: float, axis=None) -> None:
    """The guidance as its end watch leaves it: a first end estimate at ``first_x`` and
    the survey under way."""
    cfg, d = g.cfg, np.array([1.0, 0.0])
    raw = np.array([first_x, 0.0])
    g.end_point = (raw, d)
    g.survey = Survey(target=raw - cfg.survey_back_m * d, direction=d,
                      start=raw - cfg.survey_rays_back_m * d, origin=raw, t0=0.0,
                      axis=axis)  # fmt: skip
    g.survey_result = {"first_estimate": [first_x, 0.0]}
    g.state = State.SURVEY


def _hover(g: Guidance, view: RoadView, frame, ticks: int = 200):
    """Hover at x = 9 (the drone does not move here: it counts as arrived)."""
    xy, cmd = np.array([9.0, 0.0]), None
    for k in range(ticks):
        if g.survey is not None:
            g.survey.target = xy.copy()
        cmd = g.step(0.1 * (k + 1), xy, 0.0, view, frame(k))
        if g.state is not State.SURVEY:
            break
    return cmd


@pytest.mark.parametrize(
    "first_x, expect", [(9.7, "first"), (12.7, "survey"), (14.5, "survey_mask")]
)
def test_end_survey_keeps_or_replaces_the_first_estimate(first_x, expect):
    """The survey mask ends at x = 13 (the road at 10 plus a 3 m cap). A first estimate
    a cap's length before it is kept; one at the mask's end (the first segmenter took in
    the cap too) is replaced by the mask's end less ``end_cap_m``: both give x ~ 10. One
    1.5 m past the mask's end says the survey mask stopped at the road's end: its end is
    the road's (x ~ 13)."""
    g = _guidance()
    T_cam_world, mask = _survey_mask(13.0)
    _surveying(g, first_x)
    view = RoadView(np.zeros((0, 2)), 17.0, 17.0, 0.0, mask, T_cam_world, K=K)
    frame = SurveyFrame(mask, np.zeros(0), np.zeros(0), K=K, T_cam_world=T_cam_world,
                        ground_z=0.0)  # fmt: skip
    cmd = _hover(g, view, lambda k: frame)
    assert cmd.state is State.END and g.survey_result["used"] == expect
    assert g.survey_result["sights"] == g.cfg.survey_ticks
    want = {"first": first_x, "survey": 10.0, "survey_mask": 13.0}[expect]
    assert g.end_point[0][0] == pytest.approx(want, abs=0.3)
    assert g.survey_result["mask_end"][0] == pytest.approx(13.0, abs=0.3)


def test_end_survey_cancels_when_the_road_goes_on():
    """At a hairpin's exit the rays can leave the mask at its outer edge like at an end;
    hovering there, the centre line in view runs on to a place not flown over, so the
    survey gives the end up, tracking resumes and later sights there are ignored."""
    g = _guidance()
    T_cam_world, mask = _survey_mask(13.0)
    _surveying(g, 10.0)
    ridge = np.column_stack([np.full(40, 9.0), np.linspace(0.0, 12.0, 40)])  # turns left
    view = RoadView(ridge, 17.0, 17.0, 0.0, mask, T_cam_world, K=K)
    frame = SurveyFrame(mask, np.zeros(0), np.zeros(0), K=K, T_cam_world=T_cam_world,
                        ground_z=0.0)  # fmt: skip
    cmd = _hover(g, view, lambda k: frame, ticks=50)
    assert g.state is State.TRACK and cmd.state is State.TRACK
    assert g.end_point is None and g.survey_result["cancelled"] == 1
    assert len(g.false_ends) == 1 and np.linalg.norm(g.false_ends[0] - (10.0, 0.0)) < 0.5


def test_end_survey_uses_the_lip_when_it_sees_one():
    g = _guidance(-20.0, 0.0, 0.0)
    path = np.column_stack([np.arange(-20.0, 9.01, 0.5), np.zeros(59)])
    axis = g.meter.axis_from_path(path, np.array([12.7, 0.0]), np.array([1.0, 0.0]))
    assert axis is not None and axis.centre is None  # a line
    T_cam_world, mask = _survey_mask(13.0)
    _surveying(g, 12.7, axis=axis)  # the first segmenter took in the cap
    view = RoadView(np.zeros((0, 2)), 17.0, 17.0, 0.0, mask, T_cam_world, K=K)
    rng = np.random.default_rng(3)
    origin = axis.origin[0]

    def frame(k):
        along, z = lip_profile(10.0 - origin, rng, n=4000)  # the road ends at x = 10
        return SurveyFrame(mask, along, z, K=K, T_cam_world=T_cam_world, ground_z=0.0)

    cmd = _hover(g, view, frame)
    assert cmd.state is State.END and g.survey_result["used"] == "step"
    # within two bins: past the end the level cap pulls the 4 % grade's fit (the lips
    # found in flight lay within 0.23 m of the true end)
    assert g.end_point[0][0] == pytest.approx(10.0, abs=0.25)
    assert g.survey_result["step_drop_m"] == pytest.approx(0.03, abs=0.01)
    assert g.survey_result["axis"] == "line"


def _end_view(x_cam: float, mask_fn):
    """A nadir camera 17 m above flat ground z = 0 at (x_cam, 0), and the mask
    ``mask_fn(x, y)`` of the ground under each pixel."""
    pose = camera.Pose(x_cam, 0.0, 17.0, 0.0, 0.0, 0.0)
    T_world_cam = camera.world_from_camera(pose)
    rays = camera.pixel_rays(K, 320, 240).reshape(-1, 3)
    world = camera.transform_points(T_world_cam, rays * 17.0)
    x, y = world[:, 0].reshape(240, 320), world[:, 1].reshape(240, 320)
    return camera.invert_transform(T_world_cam), mask_fn(x, y)


def test_the_end_test_sees_an_end_with_a_bite_out_of_one_corner():
    """A 7 m road along +x ending at x = 12 (a rounded cap of its half width beyond); a
    bite 2.5 m deep out of one edge just before the end stops one ray early: the end is
    still seen, at the median ray's distance; a second bite (two rays early) is no end."""
    from uavguide.perception.road.road_end import road_end_ahead

    def road(x, y, bites=()):
        m = (np.abs(y) < 3.5) & ((x < 12.0) | (np.hypot(x - 12.0, y) < 3.5))
        for y0, y1 in bites:
            m &= ~((x > 9.5) & (x < 13.5) & (y > y0) & (y < y1))
        return m

    start, d = np.array([4.0, 0.0]), np.array([1.0, 0.0])
    for bites in ((), ((1.6, 3.6),)):
        T, mask = _end_view(9.0, lambda x, y, b=bites: road(x, y, b))
        e = road_end_ahead(mask, K, T, 0.0, start, d)
        assert e is not None and 11.0 < 4.0 + e < 16.0, bites
    T, mask = _end_view(9.0, lambda x, y: road(x, y, ((1.6, 3.6), (-3.6, -1.6))))
    assert road_end_ahead(mask, K, T, 0.0, start, d) is None


def test_the_end_test_sees_no_end_in_a_bend():
    """A 7 m road bending left with a 10 m radius ahead of the drone: the rays leave it in
    view through its outer edge, farther the farther left (6-11 m): no end."""
    from uavguide.perception.road.road_end import mask_end, road_end_ahead

    def bend(x, y):  # straight up to x = 4, then a circle of radius 10 about (4, 10)
        r = np.hypot(x - 4.0, y - 10.0)
        straight = (x < 4.0) & (np.abs(y) < 3.5)
        return straight | ((x >= 4.0) & (np.abs(r - 10.0) < 3.5) & (y < 10.0))

    T, mask = _end_view(10.0, bend)
    start, d = np.array([4.0, 0.0]), np.array([1.0, 0.0])
    ends = [mask_end(mask, K, T, 0.0, start + [0.0, o], d) for o in np.linspace(-2, 2, 5)]
    assert all(e is not None for e in ends) and ends == sorted(ends)  # all in view
    assert road_end_ahead(mask, K, T, 0.0, start, d) is None


def test_the_local_direction_follows_the_centre_line_not_the_fallback():
    from uavguide.control.path import local_direction

    s = np.linspace(-10, 10, 81)
    line = np.column_stack([s, 0.3 * s])  # centre line at atan(0.3) = 16.7 deg
    d = local_direction(line, (0.0, 0.0), 5.0, [math.cos(0.5), math.sin(0.5)])
    assert math.degrees(math.atan2(d[1], d[0])) == pytest.approx(16.7, abs=0.1)
    d = local_direction(line, (0.0, 0.0), 5.0, [-1.0, 0.0])  # the fallback's sign
    assert d[0] < 0
    far = local_direction(line, (50.0, 50.0), 5.0, [0.0, 1.0])  # no points near: fallback
    assert far.tolist() == [0.0, 1.0]


@pytest.mark.parametrize("gap_s, far_used", [(0.5, True), (5.0, False)])
def test_a_watch_right_after_an_unconfirmed_one_takes_its_far_sights(gap_s, far_used):
    """An end watched from 6 m and not confirmed, then, ``gap_s`` later, watched again
    from 2.5 m and confirmed: right after, the first watch's far sights give the end's
    position (less the bias); long after, only the near sights are there, and they do
    not cut the map."""
    from uavguide.control.end_survey import EndSight, EndWatch, WatchEnded

    g = _guidance()
    d = np.array([1.0, 0.0])
    far = [EndSight(np.array([20.0 + 0.1 * k, 0.0]), d, 6.0, 1.0 + 0.1 * k) for k in range(3)]
    t2 = 2.0 + gap_s  # the second watch begins
    near = [EndSight(np.array([22.5, 0.0]), d, 2.5, t2 + 0.1 * k) for k in range(5)]
    g.end_sights = far + near
    g.last_watch = WatchEnded(2.0, 1.0)
    g.watch = EndWatch(t2)
    g._finish(t2 + 0.5, "road ends in view")
    if far_used:
        assert g.end_point is not None
        assert g.end_point[0][0] == pytest.approx(20.1 - g.cfg.end_bias_m, abs=1e-6)
    else:
        assert g.end_point is None  # seen only from near
    assert g.state is State.SURVEY
