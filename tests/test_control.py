"""Control: spline geometry, projection, speed profiles, bicycle model, Stanley, drone.

Property tests with tolerances plus closed-loop tests that assert error bounds.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from uavguide.control.drone import (
    CameraView,
    DroneLimits,
    DroneModel,
    FollowerGains,
    car_in_view,
    follow_command,
    max_lead_m,
)
from uavguide.control.longitudinal import SpeedGains, longitudinal_accel, speed_command
from uavguide.control.speed_profile import (
    SpeedLimits,
    physical_profile,
    profile_time,
    seed_profile,
    speed_profile,
    time_min_s,
)
from uavguide.control.stanley import (
    SEED_GAINS,
    StanleyController,
    StanleyGains,
    front_axle_offset,
    seed_gain_schedule,
    stanley_steer,
)
from uavguide.control.trajectory import PathProgress, Trajectory
from uavguide.control.vehicle import BicycleModel, VehicleParams, VehicleState, turning_radius

PRIUS = VehicleParams()


# ---------------------------------------------------------------- helpers
def road_from_curvature(segments, ds=0.05, spacing=0.5):
    """(N, 2) points every ``spacing`` [m] of a road given as (length, k0, k1) pieces with
    curvature linear from k0 to k1 [1/m] (k0 == k1: arc or straight, k0 != k1: clothoid)."""
    k = np.concatenate(
        [
            np.linspace(k0, k1, max(1, round(length / ds)), endpoint=False)
            for length, k0, k1 in segments
        ]
    )
    yaw = np.concatenate([[0.0], np.cumsum(k * ds)])
    mid = yaw[:-1] + 0.5 * k * ds
    x = np.concatenate([[0.0], np.cumsum(np.cos(mid) * ds)])
    y = np.concatenate([[0.0], np.cumsum(np.sin(mid) * ds)])
    return np.column_stack([x, y])[:: round(spacing / ds)]


def hairpin_road(radius=6.0, n=3):
    """Straights joined by ``n`` alternating 180-degree hairpins of ``radius`` [m] (curvature
    steps, no transitions: harsher than a real road), then 10 m and 8 m bends."""
    segs = [(30.0, 0.0, 0.0)]
    for i in range(n):
        k = (1.0 if i % 2 == 0 else -1.0) / radius
        segs += [(math.pi * radius, k, k), (25.0, 0.0, 0.0)]
    segs += [(math.pi / 2 * 10, 0.1, 0.1), (20.0, 0.0, 0.0), (math.pi / 2 * 8, -0.125, -0.125)]
    segs += [(30.0, 0.0, 0.0)]
    return road_from_curvature(segs)


DEFAULT_GAINS = StanleyGains()


def closed_loop(path, gains=DEFAULT_GAINS, offset=0.0, v_const=None, t_max=120.0, dt=0.05):
    """Drive the bicycle model on ``path`` from its start (``offset`` [m] to the left) with
    Stanley + P speed control at 1/dt Hz; returns (times, chassis-centre lateral errors,
    front-axle cross-track errors, finished)."""
    limits = SpeedLimits()
    if v_const is None:
        profile = physical_profile(path, limits)
    else:  # constant speed: a flat profile
        s = np.linspace(0.0, path.length, 50)
        profile = type(physical_profile(path))(s=s, v=np.full_like(s, v_const), kind="const")
    x0, y0 = path.position(0.0)
    yaw0 = float(path.yaw(0.0))
    v0 = 0.0 if v_const is None else v_const
    car = BicycleModel(PRIUS, x0 - offset * math.sin(yaw0), y0 + offset * math.cos(yaw0), yaw0, v0)
    steering = StanleyController(path, gains, PRIUS, s0=PRIUS.front_axle)
    progress = PathProgress(path, s0=0.0)
    times, lateral, front = [], [], []
    state, t = car.state, 0.0
    while t < t_max:
        cmd = steering(state, dt)
        speed = speed_command(state, cmd.s - PRIUS.front_axle, profile)
        state = car.step(cmd.steer, speed.accel, dt)
        t += dt
        _, lat = progress.update(state.x, state.y)
        times.append(t)
        lateral.append(lat)
        front.append(cmd.cross_track)
        if not path.closed and path.length - progress.s < 0.3:
            return np.array(times), np.array(lateral), np.array(front), True
    return np.array(times), np.array(lateral), np.array(front), False


# ---------------------------------------------------------------- trajectory
@pytest.mark.parametrize("radius", [5.0, 20.0])
def test_spline_curvature_of_sampled_circle(radius):
    th = np.linspace(0.0, 2.0 * np.pi, 48, endpoint=False)
    loop = Trajectory(np.column_stack([radius * np.cos(th), radius * np.sin(th)]), closed=True)
    assert loop.length == pytest.approx(2.0 * np.pi * radius, rel=1e-4)
    s = np.linspace(0.0, loop.length, 997)
    np.testing.assert_allclose(loop.curvature(s), 1.0 / radius, rtol=0.01)
    # clockwise: negative curvature; open arc: same magnitude away from the ends
    arc = Trajectory(np.column_stack([radius * np.cos(-th[:20]), radius * np.sin(-th[:20])]))
    s = np.linspace(0.1 * arc.length, 0.9 * arc.length, 200)
    np.testing.assert_allclose(arc.curvature(s), -1.0 / radius, rtol=0.01)
    # s is arc length: |dr/ds| = 1, and yaw is the tangent direction
    d = np.diff(loop.position(np.linspace(0, loop.length, 20001)), axis=0)
    assert np.sum(np.hypot(d[:, 0], d[:, 1])) == pytest.approx(loop.length, rel=1e-5)
    p, yaw = loop.position(0.0), loop.yaw(0.0)
    assert p == pytest.approx([radius, 0.0], abs=1e-6)
    assert yaw == pytest.approx(np.pi / 2, abs=1e-3)


def test_smoothed_path_keeps_a_bends_curvature_to_its_ends():
    # a map of a bend: points 0.5 m apart on a 10 m radius, 3 cm of noise, smoothed as the
    # following smooths its map (path_smoothing 10); a natural smoothing spline alone
    # would straighten the last metres (curvature 0 at the ends)
    radius, rng = 10.0, np.random.default_rng(0)
    th = np.arange(0.0, 30.0, 0.5) / radius
    pts = np.column_stack([radius * np.sin(th), radius * (1.0 - np.cos(th))])
    path = Trajectory(pts + rng.normal(0.0, 0.03, pts.shape), smoothing=10.0)
    assert path.length == pytest.approx(29.5, abs=0.2)
    for s in (0.0, 0.5, 1.0, path.length - 1.0, path.length - 0.5, path.length):
        assert path.curvature(s) == pytest.approx(1.0 / radius, rel=0.15), s
    assert np.abs(path.position(path.length) - pts[-1]).max() < 0.05
    assert np.abs(path.position(0.0) - pts[0]).max() < 0.05


def test_projection_round_trip_and_sign():
    path = Trajectory(hairpin_road(6.0))
    rng = np.random.default_rng(0)
    s_true = rng.uniform(0.5, path.length - 0.5, 300)
    lat_true = rng.uniform(-2.0, 2.0, 300)  # legs are 12 m apart: the nearest point is unique
    p = path.position(s_true)
    normal = np.column_stack([-np.sin(path.yaw(s_true)), np.cos(path.yaw(s_true))])  # left
    q = p + lat_true[:, None] * normal
    s, lat = path.project(q[:, 0], q[:, 1])
    np.testing.assert_allclose(s, s_true, atol=1e-6)
    np.testing.assert_allclose(lat, lat_true, atol=1e-6)
    # windowed (hinted) scalar projection agrees
    for i in range(0, 300, 30):
        s_i, lat_i = path.project(q[i, 0], q[i, 1], s_hint=s_true[i] - 1.0)
        assert s_i == pytest.approx(s_true[i], abs=1e-6)
        assert lat_i == pytest.approx(lat_true[i], abs=1e-6)


def test_progress_never_jumps_back_or_across_a_hairpin():
    # a 2 m hairpin puts the two legs 4 m apart: a point 2.3 m inside the first leg is
    # nearer the second leg, where a global projection lands
    segs = [(20.0, 0.0, 0.0), (math.pi * 2.0, 0.5, 0.5), (20.0, 0.0, 0.0)]
    path = Trajectory(road_from_curvature(segs))
    s_true = np.arange(0.0, path.length, 0.25)
    yaw = path.yaw(s_true)
    offset = np.where(s_true < 18.0, 2.3, 0.0)  # inside the hairpin (left of leg 1)
    p = path.position(s_true)
    q = p + offset[:, None] * np.column_stack([-np.sin(yaw), np.cos(yaw)])
    s_global, _ = path.project(q[:, 0], q[:, 1])
    assert np.max(np.abs(s_global - s_true)) > 10.0  # the naive answer jumps legs
    tracker = PathProgress(path, s0=0.0)
    out = np.array([tracker.update(x, y) for x, y in q])
    np.testing.assert_allclose(out[:, 0], s_true, atol=1e-3)
    np.testing.assert_allclose(out[:, 1], offset, atol=1e-3)
    # progress is monotone even when the point moves back a little
    before = tracker.progress
    tracker.update(*path.position(path.length - 3.0))
    assert tracker.progress == before


# ---------------------------------------------------------------- speed profiles
def test_physical_profile_respects_every_limit():
    path = Trajectory(hairpin_road(5.0))
    limits = SpeedLimits()
    prof = physical_profile(path, limits, ds=0.25)
    s, v = prof.s, prof.v
    assert v[0] == 0.0
    assert np.all(v <= limits.cap + 1e-12)
    assert np.all(v**2 * np.abs(path.curvature(s)) <= limits.a_lat_max * (1 + 1e-9))
    accel = np.diff(v**2) / (2.0 * np.diff(s))  # [m/s^2] constant between samples
    assert accel.max() <= limits.a_accel * (1 + 1e-9)
    assert accel.min() >= -limits.a_brake * (1 + 1e-9)
    # and it is not trivially slow: it touches the lateral limit in the hairpins and the cap
    assert v.max() == pytest.approx(limits.cap)
    assert np.min(np.abs(v - np.sqrt(limits.a_lat_max * 5.0))) < 0.02
    # a gentler profile is slower
    gentle = physical_profile(path, SpeedLimits(a_lat_max=2.0))
    assert gentle.time_s > prof.time_s


def test_time_min_of_a_straight_is_analytic():
    limits = SpeedLimits()
    for length in (200.0, 10.0):
        path = Trajectory(np.column_stack([np.linspace(0.0, length, 11), np.zeros(11)]))
        d_acc = limits.cap**2 / (2.0 * limits.a_accel)  # [m] to reach the cap
        if length > d_acc:
            expected = limits.cap / limits.a_accel + (length - d_acc) / limits.cap
        else:
            expected = math.sqrt(2.0 * length / limits.a_accel)
        assert time_min_s(path) == pytest.approx(expected, abs=1e-3)
    assert profile_time([0.0, 10.0, 30.0], [5.0, 5.0, 5.0]) == pytest.approx(6.0)


def test_seed_profile_is_the_law_as_written():
    th = np.linspace(0.0, np.pi, 40)
    a = 4.0
    for radius in (6.0, 13.0, 14.0):
        arc = Trajectory(np.column_stack([radius * np.cos(th), radius * np.sin(th)]))
        prof = seed_profile(arc, SpeedLimits())
        mid = prof.speed(arc.length / 2)
        law = min(9.72, math.sqrt(a * radius ** (radius - 12.0)))
        assert mid == pytest.approx(law, rel=0.02)
    big = Trajectory(np.column_stack([40 * np.cos(th), 40 * np.sin(th)]))
    assert seed_profile(big).speed(big.length / 2) == pytest.approx(9.72)  # sqrt(4 * 40^1.1) > cap
    assert speed_profile(big, "seed").kind == "seed"
    with pytest.raises(ValueError, match="kind"):
        speed_profile(big, "fast")


# ---------------------------------------------------------------- vehicle
@pytest.mark.parametrize("steer", [0.1, 0.3, -0.6])
def test_bicycle_turning_radius(steer):
    car = BicycleModel(PRIUS, v=4.0, steer=steer)
    pts = []
    for _ in range(1500):
        car.step(steer, 0.0, 0.01)
        pts.append(car.rear_axle_xy)
    pts = np.array(pts)
    # least-squares circle through the rear axle's track
    a = np.column_stack([2.0 * pts, np.ones(len(pts))])
    cx, cy, c = np.linalg.lstsq(a, np.sum(pts**2, axis=1), rcond=None)[0]
    radius = math.sqrt(c + cx * cx + cy * cy)
    assert radius == pytest.approx(abs(turning_radius(steer)), rel=1e-6)
    assert turning_radius(steer) == pytest.approx(PRIUS.wheelbase / math.tan(steer))
    st = car.state
    centre_r = math.hypot(st.x - cx, st.y - cy)  # the chassis centre: sqrt(R^2 + l_r^2)
    assert centre_r == pytest.approx(math.hypot(radius, PRIUS.rear_axle), rel=1e-6)
    assert st.yaw_rate == pytest.approx(
        st.v * math.cos(math.atan(PRIUS.rear_axle / radius)) / radius * np.sign(steer), rel=1e-6
    )


def test_bicycle_actuator_limits():
    car = BicycleModel(PRIUS, v=5.0)
    steers = []
    for _ in range(100):
        steers.append(car.step(1.0, 10.0, 0.01).steer)
    rates = np.diff([0.0, *steers]) / 0.01
    assert rates.max() <= PRIUS.steer_rate_max + 1e-9
    assert max(steers) <= PRIUS.max_steer + 1e-12
    assert car.state.v == pytest.approx(5.0 + PRIUS.accel_max * 1.0)
    for _ in range(300):
        car.step(0.0, -100.0, 0.01)
    assert car.state.v == 0.0  # brakes to a stop, never reverses


# ---------------------------------------------------------------- Stanley
def test_stanley_converges_from_offset_on_a_straight():
    path = Trajectory(np.column_stack([np.linspace(0.0, 150.0, 31), np.zeros(31)]))
    t, lat, _, _ = closed_loop(path, offset=2.0, v_const=5.0, t_max=25.0)
    assert lat[0] > 1.8
    settled = lat[t > 10.0]
    assert np.max(np.abs(settled)) < 0.02
    assert np.min(lat) > -0.2  # little overshoot


def test_stanley_converges_on_a_circle():
    radius = 20.0
    th = np.linspace(0.0, 2.0 * np.pi, 90, endpoint=False)
    path = Trajectory(
        np.column_stack([radius * np.sin(th), radius * (1 - np.cos(th))]), closed=True
    )
    for gains, bound in ((StanleyGains(), 0.02), (StanleyGains(reference="front_axle"), 0.02)):
        t, lat, front, _ = closed_loop(path, gains, offset=-2.0, v_const=8.0, t_max=20.0)
        settled = t > 12.0
        if gains.reference == "centre":  # the chassis centre rides the path
            assert np.max(np.abs(lat[settled])) < bound
            ref = front_axle_offset(1.0 / radius, PRIUS, "centre")
            assert np.max(np.abs(front[settled] - ref)) < bound
        else:  # the front axle rides it; the centre runs inside by a known amount
            assert np.max(np.abs(front[settled])) < bound
            r_centre = math.hypot(math.sqrt(radius**2 - PRIUS.wheelbase**2), PRIUS.rear_axle)
            np.testing.assert_allclose(lat[settled], radius - r_centre, atol=bound)


def test_closed_loop_hairpins_meet_the_quality_bar():
    path = Trajectory(hairpin_road(6.0))
    t, lat, _, done = closed_loop(path)
    assert done
    rms, worst = float(np.sqrt(np.mean(lat**2))), float(np.max(np.abs(lat)))
    assert rms <= 0.15, rms
    assert worst <= 0.5, worst
    assert t[-1] <= 1.10 * time_min_s(path)
    # the seed's gains and front-axle reference run the centre ~0.5 m inside the hairpins
    _, lat_seed, _, _ = closed_loop(path, SEED_GAINS)
    assert np.max(np.abs(lat_seed)) > worst


def test_stanley_terms_and_rate_limit():
    path = Trajectory(np.column_stack([np.linspace(0.0, 50.0, 11), np.zeros(11)]))
    # left of the path, heading along it: steer right, heading error 0
    cmd = stanley_steer(VehicleState(10.0, 1.0, 0.0, 5.0), path)
    assert cmd.heading_error == pytest.approx(0.0, abs=1e-9)
    assert cmd.cross_track == pytest.approx(1.0)
    assert cmd.steer < 0.0 and cmd.steer == pytest.approx(cmd.cross_track_term)
    assert cmd.cross_track_term == pytest.approx(-math.atan(1.5 * 1.0 / (1.0 + 5.0)))
    # yawed left: heading error negative
    cmd = stanley_steer(VehicleState(10.0, 0.0, 0.3, 5.0), path)
    assert cmd.heading_error == pytest.approx(-0.3, abs=1e-6)
    limited = stanley_steer(VehicleState(10.0, 5.0, 0.0, 5.0), path, prev_steer=0.0, dt=0.05)
    assert limited.steer == pytest.approx(-PRIUS.steer_rate_max * 0.05)
    assert abs(stanley_steer(VehicleState(10.0, 50.0, 0.0, 0.0), path).steer) <= PRIUS.max_steer
    assert seed_gain_schedule(5.0) == (6.0, 8.0)
    assert seed_gain_schedule(20.0) == (2.0, 6.0)
    assert seed_gain_schedule(14.0) == pytest.approx((4.0, 7.0))


# ---------------------------------------------------------------- longitudinal
def test_longitudinal_p_law_and_clamps():
    gains = SpeedGains(k_p=2.0, feedforward=True)
    assert longitudinal_accel(5.0, 6.0, gains, 0.3) == pytest.approx(2.3)
    assert longitudinal_accel(5.0, 20.0, gains) == PRIUS.accel_max
    assert longitudinal_accel(9.0, 0.0, gains) == -PRIUS.brake_max
    no_ff = SpeedGains(k_p=2.0, feedforward=False)
    assert longitudinal_accel(5.0, 5.0, no_ff, 1.0) == 0.0


# ---------------------------------------------------------------- drone
def test_drone_follower_keeps_car_in_view_with_bounded_error():
    path = Trajectory(hairpin_road(6.0))
    prof = physical_profile(path)
    x0, y0 = path.position(0.0)
    car = BicycleModel(PRIUS, x0, y0, float(path.yaw(0.0)))
    steering = StanleyController(path, StanleyGains(), PRIUS, s0=PRIUS.front_axle)
    drone = DroneModel(DroneLimits(), x0 - 3.0, y0 + 2.0, 17.0, 0.5)
    gains, dt = FollowerGains(), 0.05
    errors, inside, heights = [], [], []
    ground = lambda x: 0.02 * x  # [m] terrain rising along x  # noqa: E731
    for k in range(int(35.0 / dt)):
        st = car.state
        cmd = steering(st, dt)
        car.step(cmd.steer, speed_command(st, cmd.s - PRIUS.front_axle, prof).accel, dt)
        ds = drone.state
        height = ds.z - ground(ds.x)  # what the depth image measures
        dc = follow_command(ds, car.state, gains, DroneLimits(), height_above_ground=height)
        ds = drone.step((dc.vx, dc.vy, dc.vz), dc.yaw_rate, dt)
        st = car.state
        if k * dt > 3.0:
            errors.append(math.hypot(ds.x - st.x, ds.y - st.y))
            inside.append(car_in_view(ds, st.x, st.y, ds.z - ground(ds.x), gains)[0])
            heights.append(ds.z - ground(ds.x))
    assert all(inside)
    assert max(errors) < 5.0 and np.mean(errors) < 3.0
    assert max(heights) <= 20.0
    assert np.mean(np.abs(np.array(heights) - gains.target_height_m)) < 0.5  # climbs with terrain


def test_drone_altitude_rule_and_view_geometry():
    view = CameraView()
    half_f, half_l = view.footprint(18.0)
    assert half_l == pytest.approx(18.0 * math.tan(math.radians(30.0)))
    assert half_f == pytest.approx(18.0 * 240.0 / 554.256, rel=1e-4)
    assert max_lead_m(18.0) == pytest.approx(half_f - 2.45 - 1.0)
    greedy = FollowerGains(target_height_m=30.0)
    still = type("Car", (), {"x": 0.0, "y": 0.0, "yaw": 0.0, "v": 0.0})()
    from uavguide.control.drone import DroneState

    up = follow_command(DroneState(0, 0, 15, 0), still, greedy, height_above_ground=15.0)
    assert up.vz > 0.0 and up.height_error == pytest.approx(5.0)  # capped at 20 m, not 30
    down = follow_command(DroneState(0, 0, 25, 0), still, greedy, height_above_ground=25.0)
    assert down.vz < 0.0
    hold = follow_command(DroneState(0, 0, 25, 0), still, greedy, height_above_ground=None)
    assert hold.vz == 0.0
    model = DroneModel(DroneLimits(), 0, 0, 18, 0)
    for _ in range(100):
        st = model.step((100.0, 0.0, 100.0), 100.0, 0.05)
    assert math.hypot(st.vx, st.vy) <= DroneLimits().speed_max + 1e-9
    assert st.vz <= DroneLimits().climb_max + 1e-9
    assert st.yaw_rate == DroneLimits().yaw_rate_max


# ---------------------------------------------------------------- validation
@pytest.mark.parametrize(
    "make, field",
    [
        (lambda: SpeedLimits(cap=-1.0), "cap"),
        (lambda: SpeedLimits(a_brake=0.0), "a_brake"),
        (lambda: VehicleParams(wheelbase=3.0), "wheelbase"),
        (lambda: VehicleParams(max_steer=2.0), "max_steer"),
        (lambda: VehicleParams(steer_tau_s=-0.1), "steer_tau_s"),
        (lambda: StanleyGains(k_e=0.0), "k_e"),
        (lambda: StanleyGains(reference="rear"), "reference"),
        (lambda: SpeedGains(k_p=float("nan")), "k_p"),
        (lambda: FollowerGains(k1=-1.0), "k1"),
        (lambda: FollowerGains(lead_s=-0.1), "lead_s"),
        (lambda: DroneLimits(speed_max=0.0), "speed_max"),
        (lambda: CameraView(hfov_deg=200.0), "hfov_deg"),
        (lambda: Trajectory(np.zeros((5, 3))), "points_xy"),
        (lambda: Trajectory([[0, 0], [0, 0], [1, 1]]), "points_xy"),
        (lambda: Trajectory([[0, 0], [1, 0], [2, 0]], knot_spacing=0.0), "knot_spacing"),
        (lambda: PathProgress(Trajectory([[0, 0], [1, 0], [2, 0]]), window=(1.0, 0.0)), "window"),
    ],
)
def test_bad_params_raise_naming_the_field(make, field):
    with pytest.raises(ValueError, match=field):
        make()
