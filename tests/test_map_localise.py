"""Map-relative localisation: registration of rendered frames to the summer terrain, and
the offset filter."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest

from tests.test_terrain import ALTITUDE_M, fly_terrain
from uavguide.datasets.render import RenderConfig, Renderer
from uavguide.datasets.world import load_world
from uavguide.perception import camera
from uavguide.perception.map_filter import DeadReckoning, MapLocaliser
from uavguide.perception.map_localise import LocaliserConfig, apply_offset, register_frame
from uavguide.perception.terrain import TerrainMap

# the estimate minus the truth: (dx, dy, dz) [m], dyaw [rad]; the offset is its negative
BIAS = (1.2, -0.8, 0.5, math.radians(1.0))


@pytest.fixture(scope="module")
def scene():
    world = load_world("world1")
    renderer = Renderer(world, RenderConfig(width=160, height=120, seed=3))
    return world, renderer, fly_terrain(world, renderer, np.arange(150.0, 262.0, 2.0))


def true_pose(world, s: float) -> camera.Pose:
    x, y, z, yaw = (float(v) for v in world.road_point(s))
    return camera.Pose(x, y, z + ALTITUDE_M, 0.0, 0.0, yaw)


def biased(pose: camera.Pose, bias=BIAS) -> camera.Pose:
    dx, dy, dz, dyaw = bias
    return camera.Pose(pose.x + dx, pose.y + dy, pose.z + dz, pose.roll, pose.pitch,
                       pose.yaw + dyaw)  # fmt: skip


# [deg] yaw tolerance, a single frame without the loop's yaw prior: the 4-dof height-map
# fit reaches 0.27 deg on these frames, with roll and pitch fitted too (the default) 0.36
# deg, Open3D's ICP (the method measured beside) 0.29 deg
@pytest.mark.parametrize(
    "method, tilt, yaw_tol_deg",
    [("heightmap", False, 0.3), ("heightmap", True, 0.4), ("icp", False, 0.4)],
)
def test_registration_recovers_a_known_offset_and_rotation(scene, method, tilt, yaw_tol_deg):
    world, renderer, terrain = scene
    cfg = LocaliserConfig(method=method, tilt=tilt)
    # s = 240 m is left out: little relief there (information 0.004), where the yaw is
    # off by ~0.5 deg while x, y stay within 0.03 m (docs/LOCALISATION.md)
    for s in (165.0, 190.0, 215.0, 250.0):
        pose = true_pose(world, s)
        f = renderer.render(pose, rng=int(s), outputs=("depth",))  # stereo noise, its own draw
        T_est = camera.world_from_camera(biased(pose))
        reg = register_frame(f.depth, f.K, T_est, terrain, cfg)
        assert reg.accepted, (s, reg.reason)
        dx, dy, dz, dyaw = reg.offset
        assert math.hypot(dx + BIAS[0], dy + BIAS[1]) < 0.1, (s, reg.offset)
        assert abs(dz + BIAS[2]) < 0.05, (s, reg.offset)
        assert abs(math.degrees(dyaw + BIAS[3])) < yaw_tol_deg, (s, reg.offset)
        assert 0.03 < reg.rmse_m < 0.1  # the stereo noise at 17 m, ~0.045 m
        assert reg.fitness > 0.9 and reg.n_points > 1000


def flat_frame(altitude=17.0, w=160, h=120):
    """Depth of flat ground straight below (z-depth is the altitude everywhere), its K
    and a flat terrain around it."""
    K = camera.intrinsics_for(w, h).K
    terrain = TerrainMap(-30.0, -30.0, 0.5, np.zeros((121, 121), np.float32))
    T = camera.world_from_camera(camera.Pose(0.0, 0.0, altitude, 0.0, 0.0, 0.3))
    return np.full((h, w), altitude, np.float32), K, T, terrain


def test_a_tilted_estimate_lands_the_ground_below_the_drone_with_the_tilt_fitted(scene):
    """The estimate also 0.3 deg off in roll and in pitch (the `gnss` profile's sigma): a
    4-dof fit cannot turn the frame's height ramp away; with roll and pitch fitted and
    folded into the shift, the ground under the drone (where the car is fixed) lands
    within 8 cm, and on average a third as far as without (0.03 against 0.12 m here)."""
    world, renderer, terrain = scene
    errors = {False: [], True: []}
    for s, tilt in ((165.0, (0.3, -0.3)), (190.0, (-0.3, -0.3)), (215.0, (0.3, 0.3)),
                    (250.0, (-0.3, 0.3))):  # fmt: skip
        pose = true_pose(world, s)
        f = renderer.render(pose, rng=int(s), outputs=("depth",))
        b = biased(pose)
        est = camera.Pose(b.x, b.y, b.z, *np.radians(tilt), b.yaw)
        T_est = camera.world_from_camera(est)
        h, w = f.depth.shape
        d = float(f.depth[h // 2, w // 2])
        ray = camera.pixel_rays(f.K, w, h)[h // 2, w // 2]
        p_cam = np.r_[ray / ray[2] * d, 1.0]  # the nadir pixel's ground point, camera frame
        p_true = (camera.world_from_camera(pose) @ p_cam)[:3]
        p_est = (T_est @ p_cam)[:3]
        for fit in (False, True):
            reg = register_frame(f.depth, f.K, T_est, terrain, LocaliserConfig(tilt=fit))
            assert reg.accepted, (s, fit, reg.reason)
            q = apply_offset(p_est[None], T_est[:3, 3], reg.offset)[0]
            errors[fit].append(math.hypot(*(q - p_true)[:2]))
    assert max(errors[True]) < 0.08, errors
    assert np.mean(errors[True]) < 0.5 * np.mean(errors[False]), errors


def test_flat_ground_is_refused_with_a_reason():
    depth, K, T, terrain = flat_frame()
    reg = register_frame(depth, K, T, terrain)
    assert not reg.accepted
    assert "flat" in reg.reason
    assert abs(reg.offset[2]) < 1e-3  # the height still fits


def test_no_returns_and_no_terrain_are_refused_not_raised():
    depth, K, T, terrain = flat_frame()
    reg = register_frame(np.zeros_like(depth), K, T, terrain)
    assert not reg.accepted and "too few returns" in reg.reason
    far = camera.world_from_camera(camera.Pose(500.0, 500.0, 17.0))
    reg = register_frame(depth, K, far, terrain)
    assert not reg.accepted and "terrain" in reg.reason
    nan = TerrainMap(0.0, 0.0, 0.5, np.full((4, 4), np.nan, np.float32))
    assert not register_frame(depth, K, T, nan).accepted


def test_the_filter_fits_roll_and_pitch_only_once_it_holds_a_fix(scene):
    """The first registration (a wide search about an unknown offset) fits the shift
    alone; the next, about the fused offset, roll and pitch too."""
    world, renderer, terrain = scene
    loc = MapLocaliser(terrain, LocaliserConfig())
    regs = []
    for k, s in enumerate((190.0, 192.5)):
        pose = true_pose(world, s)
        f = renderer.render(pose, rng=int(s), outputs=("depth",))
        regs.append(loc.update(0.25 * k, f.depth, f.K, camera.world_from_camera(biased(pose))))
    assert regs[0].accepted and regs[0].tilt is None
    assert regs[1].accepted and regs[1].tilt is not None
    assert max(abs(v) for v in regs[1].tilt) < math.radians(0.2)  # the frames are level


def test_filter_converges_on_a_constant_bias_and_rejects_an_outlier(scene):
    world, renderer, terrain = scene
    loc = MapLocaliser(terrain, LocaliserConfig())
    t = 0.0
    for s in np.arange(165.0, 230.0, 2.5):  # 4 Hz at 10 m/s
        pose = true_pose(world, s)
        f = renderer.render(pose, outputs=("depth",))
        loc.update(t, f.depth, f.K, camera.world_from_camera(biased(pose)))
        t += 0.25
    assert loc.registration_rate > 0.9
    dx, dy, dz, dyaw = loc.offset
    assert math.hypot(dx + BIAS[0], dy + BIAS[1]) < 0.06
    assert abs(dz + BIAS[2]) < 0.03 and abs(math.degrees(dyaw + BIAS[3])) < 0.15
    # the pose estimate moved into the map frame is the truth
    fixed = loc.correct(biased(true_pose(world, 230.0)))
    truth = true_pose(world, 230.0)
    assert math.hypot(fixed.x - truth.x, fixed.y - truth.y) < 0.06
    # a frame whose estimate jumps 2.5 m (a GNSS glitch) is not fused
    before = loc.offset
    pose = true_pose(world, 232.5)
    f = renderer.render(pose, outputs=("depth",))
    glitch = (BIAS[0] + 2.5, BIAS[1], BIAS[2], BIAS[3])
    reg = loc.update(t, f.depth, f.K, camera.world_from_camera(biased(pose, glitch)))
    assert not reg.accepted, reg
    assert np.allclose(loc.offset[:3], before[:3], atol=0.01)


def test_failing_registrations_are_logged_and_fall_back_to_gnss(caplog):
    depth, K, T, terrain = flat_frame()
    cfg = LocaliserConfig(fail_streak=3)
    loc = MapLocaliser(terrain, cfg)
    loc.x = np.array([0.5, -0.3, 0.1, 0.0])  # an offset learnt earlier
    with caplog.at_level(logging.WARNING, logger="uavguide.perception.map_filter"):
        for k in range(5):
            reg = loc.update(1.0 * k, depth, K, T)
            assert not reg.accepted
    assert loc.failing and loc.registration_rate == 0.0
    assert sum("map registration failing" in r.message for r in caplog.records) == 1
    # GNSS/INS takes over: the offset relaxes to zero with tau, its variance grows
    assert 0.0 < loc.offset[0] < 0.5
    assert loc.P[0, 0] > 0.9 * LocaliserConfig().sigma_xy_m ** 2 * (1 - math.exp(-8 / 60))
    pose = loc.correct(camera.Pose(1.0, 2.0, 3.0, 0.0, 0.0, 0.5))
    assert pose.x == pytest.approx(1.0 + loc.offset[0]) and pose.yaw == pytest.approx(0.5)


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="LocaliserConfig.method"):
        LocaliserConfig(method="sift")
    with pytest.raises(ValueError, match="LocaliserConfig.tau_s"):
        LocaliserConfig(tau_s=0.0)
    with pytest.raises(ValueError, match="LocaliserConfig.pass_gap_s"):
        LocaliserConfig(pass_gap_s=-1.0)


def test_dead_reckoning_carries_the_offset_through_the_estimates_wander():
    # The estimate wanders 0.1 m a tick (white increments); the velocity estimate and the
    # gyro see the true motion: the corrected pose follows the truth plus the offset's
    # start, not the wander, and its variance grows only by the velocity error's.
    rng = np.random.default_rng(0)
    loc = MapLocaliser(None, LocaliserConfig(), start_known=True)
    dr = DeadReckoning(sigma_v_mps=0.1, tau_v_s=1.0)
    err = np.zeros(4)
    dt, v = 0.1, np.array([5.0, 1.0, 0.2])
    first = None
    for k in range(100):
        t = k * dt
        truth = camera.Pose(*(v * t), 0.0, 0.0, 0.3 + 0.05 * t)
        err = err + rng.normal(0.0, 1.0, 4) * (0.1, 0.1, 0.1, math.radians(0.1))
        est = camera.Pose(truth.x + err[0], truth.y + err[1], truth.z + err[2], 0.0, 0.0,
                          truth.yaw + err[3])  # fmt: skip
        loc.advance(t, dr.step(t, est, v, 0.05))
        c = loc.correct(est)
        got = np.array([c.x - truth.x, c.y - truth.y, c.z - truth.z, c.yaw - truth.yaw])
        first = got if first is None else first
    # the estimate's own error has wandered off (0.47 m here); the corrected one stays near
    # its start: it only leaks towards the estimate with the relaxation (tau 60 s)
    assert np.linalg.norm(err[:2]) > 0.3
    assert np.linalg.norm((got - first)[:3]) < 0.2 * np.linalg.norm((err - first)[:3])
    assert abs(got[3] - first[3]) < 0.2 * abs(err[3] - first[3])
    assert loc.P[0, 0] < 0.1**2 * 1.0 * 10.0  # sigma_v^2 tau_v a second, over 10 s


def test_a_yaw_prior_holds_the_yaw_and_leaves_the_shift_to_the_heights(scene):
    # (here the heights alone hardly move a yaw 0.5 deg off: the corridor pins it weakly)
    world, renderer, terrain = scene
    pose = true_pose(world, 190.0)
    f = renderer.render(pose, rng=11, outputs=("depth",))  # its own noise, whatever ran before
    T_est = camera.world_from_camera(biased(pose))
    seed = (0.0, 0.0, 0.0, -BIAS[3] + math.radians(0.5))  # the yaw known to 0.5 deg
    free = register_frame(f.depth, f.K, T_est, terrain, seed_offset=seed)
    held = register_frame(f.depth, f.K, T_est, terrain, seed_offset=seed,
                          yaw_sigma=math.radians(0.01))  # fmt: skip
    assert free.accepted and held.accepted, (free.reason, held.reason)
    assert abs(held.offset[3] - seed[3]) < math.radians(0.02)  # the prior holds it
    for reg in (free, held):  # the shift comes from the heights either way
        assert math.hypot(reg.offset[0] + BIAS[0], reg.offset[1] + BIAS[1]) < 0.2, reg.offset


def test_a_frame_is_placed_with_the_offset_it_was_taken_with(scene):
    """The loop measures a frame a tick after taking it, when dead reckoning has moved the
    offset by the GNSS/INS estimate's wander over the tick (4 cm with ``gnss``): the
    frame's map pose is the one the drone held when it was taken, not the estimate then
    moved by the next tick's offset."""
    from uavguide.control.drone import DroneState
    from uavguide.datasets.sensors import SensorsConfig
    from uavguide.pipeline.following.config import FollowConfig
    from uavguide.pipeline.following.navigation import DroneNavigation

    _, _, terrain = scene
    nav = DroneNavigation(FollowConfig(sensors=SensorsConfig(profile="gnss", seed=4)), terrain)
    dt, v = 0.05, 8.0
    wrong = []
    for k in range(40):
        t = k * dt
        nav.update(t, DroneState(v * t, 0.0, 30.0, 0.2, vx=v))
        taken, held = (t, nav.gnss_pose), nav.pose  # the frame's tag; where the drone was
        nav.update(t + dt, DroneState(v * (t + dt), 0.0, 30.0, 0.2, vx=v))  # a tick later
        T = nav.frame_transform(taken[1], taken[0])
        assert np.allclose(T, camera.world_from_camera(held), atol=1e-9)
        moved = nav.localiser.correct_transform(camera.world_from_camera(taken[1]))
        wrong.append(np.linalg.norm(moved[:2, 3] - T[:2, 3]))
    assert np.mean(wrong) > 0.02  # the wander the frame would otherwise carry


def test_a_frame_over_two_passes_registers_to_the_pass_under_it(scene):
    world, renderer, terrain = scene
    H, W = terrain.shape
    i, j = np.mgrid[:H, :W]
    x, y = terrain.x0 + j * terrain.res_m, terrain.y0 + i * terrain.res_m
    # the filter's prediction, 0.28 m off the true offset
    seed = (-BIAS[0] + 0.2, -BIAS[1] - 0.2, -BIAS[2], -BIAS[3])
    for s in (165.0, 215.0, 250.0):
        pose = true_pose(world, s)
        c, sn = math.cos(pose.yaw), math.sin(pose.yaw)
        # the ground more than 3 m left of the road as another pass laid it, 30 s later
        # with its own GNSS/INS error: 1.5 m along the road and 0.3 m up
        other = -(x - pose.x) * sn + (y - pose.y) * c > 3.0
        h = np.where(other, terrain.height(x - 1.5 * c, y - 1.5 * sn) + 0.3, terrain.heights)
        times = np.where(other, 50.0, 20.0 + 0.01 * j)
        two = TerrainMap(terrain.x0, terrain.y0, terrain.res_m, h.astype(np.float32),
                         times=np.where(np.isfinite(h), times, np.nan))  # fmt: skip
        f = renderer.render(pose, rng=int(s), outputs=("depth",))
        T_est = camera.world_from_camera(biased(pose))
        errors = []
        for gap in (5.0, 0.0):  # the default; 0: every return, both passes
            reg = register_frame(f.depth, f.K, T_est, two, LocaliserConfig(pass_gap_s=gap),
                                 seed_offset=seed, search_m=1.0)  # fmt: skip
            assert reg.accepted, (s, gap, reg.reason)
            errors.append(math.hypot(reg.offset[0] + BIAS[0], reg.offset[1] + BIAS[1]))
        assert errors[0] < 0.1 and errors[1] > 0.2, (s, errors)


@pytest.mark.parametrize("reset_after", [6, 0])
def test_a_filter_locked_on_a_wrong_offset_restarts_from_fixes_that_agree(scene, reset_after):
    """A wrong first fix leaves the filter sure of an offset 1.5 m off: the right fixes
    that follow are gated out, and dead reckoning keeps its variance small. Six of them in
    a row agreeing with each other restart the filter from the prior, and it holds the
    true offset; without the restart it stays off for the whole stretch."""
    world, renderer, terrain = scene
    loc = MapLocaliser(terrain, LocaliserConfig(reset_after=reset_after))
    truth = -np.array(BIAS)
    loc.x = truth + np.array([1.5, 0.0, 0.0, 0.0])
    loc.P = np.diag([0.05, 0.05, 0.05, math.radians(0.1)]) ** 2
    t, gated = 0.0, 0
    for s in np.arange(165.0, 195.0, 2.5):  # 3 s at 4 Hz
        pose = true_pose(world, s)
        f = renderer.render(pose, outputs=("depth",))
        loc.propagate(t, np.zeros(4), np.full(4, 1e-6))  # the loop's dead reckoning
        reg = loc.update(t, f.depth, f.K, camera.world_from_camera(biased(pose)))
        gated += "outlier" in reg.reason
        t += 0.25
    err = math.hypot(loc.offset[0] - truth[0], loc.offset[1] - truth[1])
    if reset_after:
        assert loc.resets == 1 and gated == reset_after - 1 and err < 0.1
    else:
        assert loc.resets == 0 and err > 1.0


# estimates (minus the truth) that pull a single coarse minimum 1.1-2.9 m off (accepted)
EDGE_BIASES = [(0.2, -0.2, 0.5, 0.0), (-0.8, 0.5, 0.5, 0.0), (-0.2, 2.0, 0.5, 0.0),
               (1.0, 1.0, 0.5, math.radians(1.0))]  # fmt: skip


@pytest.mark.parametrize("bias", EDGE_BIASES)
def test_a_cold_fix_over_the_terrains_edge_refines_the_valleys_it_holds(scene, bias):
    """A frame 4 m before the terrain begins (the road's start in winter: the summer
    terrain starts there) holds unknown ground. The coarse search counts the returns off
    known terrain at the cap, so a shift moving them onto it scores better: the single
    best coarse shift fits 1.1-2.9 m off. The minima on the returns known at every shift,
    refined and judged on the same returns (``candidates``), find the true offset."""
    world, renderer, terrain = scene
    pose = true_pose(world, 146.0)
    f = renderer.render(pose, rng=146, outputs=("depth",))
    T_est = camera.world_from_camera(biased(pose, bias))
    err = {}
    for k in (1, 3):
        cfg = LocaliserConfig(tilt=False, candidates=k)
        reg = register_frame(f.depth, f.K, T_est, terrain, cfg)
        assert reg.accepted, reg.reason
        err[k] = math.hypot(reg.offset[0] + bias[0], reg.offset[1] + bias[1])
    assert err[1] > 1.0 and err[3] < 0.2, err
