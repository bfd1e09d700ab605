"""The drone's pose estimate (datasets/sensors.py): its errors have the profile's size and
correlation time, ``ideal`` is the truth, each flight draws its own errors, and the loops'
decisions never read the truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from uavguide.config import ConfigError, apply_overrides
from uavguide.datasets.sensors import (
    PROFILES,
    PoseEstimator,
    SensorProfile,
    SensorsConfig,
    gauss_markov_step,
)
from uavguide.perception import camera

TRUE = camera.Pose(10.0, -5.0, 120.0, 0.0, 0.0, 0.5)


def _errors(estimator: PoseEstimator, n: int, dt: float) -> np.ndarray:
    """(n, 9) errors of a still drone sampled every ``dt`` [s]."""
    out = np.empty((n, 9))
    for k in range(n):
        p = estimator.estimate(TRUE, k * dt)
        v = estimator.velocity((0.0, 0.0, 0.0))
        out[k, :6] = (p.x - TRUE.x, p.y - TRUE.y, p.z - TRUE.z, p.roll, p.pitch, p.yaw - TRUE.yaw)
        out[k, 6:] = v
    return out


def _correlation_time(e: np.ndarray, dt: float) -> float:
    """[s] the lag where the autocorrelation first falls below 1/e."""
    e = e - e.mean()
    var = float(e @ e) / len(e)
    for lag in range(1, len(e) // 4):
        if float(e[:-lag] @ e[lag:]) / (len(e) - lag) / var < math.exp(-1.0):
            return lag * dt
    return math.inf


@pytest.mark.parametrize("name", ["sitl", "gnss"])
def test_errors_have_the_profiles_sigma_and_correlation_time(name):
    """A long still run (40 000 s, ~650 correlation times of the position error): each
    axis's spread and 1/e correlation time match the profile."""
    p = PROFILES[name]
    slow = _errors(PoseEstimator(p, seed=3, flight="summer"), 20_000, 2.0)  # every 2 s
    fast = _errors(PoseEstimator(p, seed=4, flight="summer"), 20_000, 0.1)  # every 0.1 s
    sigma, tau = p.sigmas(), p.taus()
    for i in range(6):  # position and attitude: slow
        e = slow[:, i]
        assert e.std() == pytest.approx(sigma[i], rel=0.12), (name, i)
        if tau[i] >= 30.0:
            assert _correlation_time(e, 2.0) == pytest.approx(tau[i], rel=0.25), (name, i)
    for i in (3, 4, 6, 7, 8):  # tilt and velocity: fast
        e = fast[:, i]
        assert e.std() == pytest.approx(sigma[i], rel=0.12), (name, i)
        assert _correlation_time(e, 0.1) == pytest.approx(tau[i], rel=0.25), (name, i)
    # a horizontal error of the size: 0.3 m (sitl), 1 m (gnss) an axis
    assert sigma[0] == {"sitl": 0.3, "gnss": 1.0}[name] and tau[0] == 60.0


def test_gauss_markov_step_is_exact_for_any_step():
    """One step of 2 dt has the variance of two steps of dt; dt = 0 changes nothing."""
    sigma, tau = np.array([1.0]), np.array([10.0])
    a = math.exp(-3.0 / 10.0)
    e = gauss_markov_step(np.array([2.0]), 3.0, sigma, tau, np.array([0.0]))
    assert e[0] == pytest.approx(2.0 * a)
    rng = np.random.default_rng(0)
    n = 200_000
    one = gauss_markov_step(np.zeros(n), 4.0, np.ones(n), np.full(n, 10.0), rng.standard_normal(n))
    half = gauss_markov_step(np.zeros(n), 2.0, np.ones(n), np.full(n, 10.0), rng.standard_normal(n))
    two = gauss_markov_step(half, 2.0, np.ones(n), np.full(n, 10.0), rng.standard_normal(n))
    assert one.var() == pytest.approx(1.0 - math.exp(-0.8), rel=0.02)
    assert two.var() == pytest.approx(one.var(), rel=0.02)
    same = gauss_markov_step(np.array([0.7]), 0.0, sigma, tau, np.array([5.0]))
    assert same[0] == 0.7
    white = gauss_markov_step(np.array([0.7]), 1.0, sigma, np.array([0.0]), np.array([-0.4]))
    assert white[0] == pytest.approx(-0.4)


def test_ideal_is_the_truth_exactly():
    est = PoseEstimator("ideal", seed=5, flight="winter")
    for t in (0.0, 0.05, 10.0):
        assert est.estimate(TRUE, t) is TRUE
    assert est.velocity((1.0, -2.0, 0.5)) == (1.0, -2.0, 0.5)
    assert est.flown((1.0, -2.0, 0.5)) == (1.0, -2.0, 0.5)
    assert est.launch_pose(1.0, 2.0, 3.0, 0.25) == (1.0, 2.0, 3.0, 0.25)
    assert PROFILES["ideal"].exact and not PROFILES["sitl"].exact


def test_each_flight_draws_its_own_errors_from_one_seed():
    def run(seed, flight):
        return _errors(PoseEstimator("gnss", seed=seed, flight=flight), 300, 1.0)

    summer, winter = run(7, "summer"), run(7, "winter")
    np.testing.assert_array_equal(summer, run(7, "summer"))  # reproducible
    assert not np.allclose(summer, winter)
    assert not np.allclose(summer, run(8, "summer"))
    # independent: over many seeds the two days' first errors are uncorrelated
    first = np.array([[PoseEstimator("gnss", s, f).estimate(TRUE, 0.0).x - TRUE.x
                       for f in ("summer", "winter")] for s in range(400)])  # fmt: skip
    assert abs(np.corrcoef(first.T)[0, 1]) < 0.15
    assert first.std(axis=0) == pytest.approx([1.0, 1.0], rel=0.15)
    with pytest.raises(ValueError, match="flight"):
        PoseEstimator("gnss", 0, "autumn")


def test_launch_pad_offset_stays_within_the_profile():
    offsets = np.array([PoseEstimator("gnss", s, "summer").launch_offset for s in range(300)])
    r = np.hypot(offsets[:, 0], offsets[:, 1])
    assert r.max() <= 1.0 and r.max() > 0.9  # up to 1 m
    assert np.abs(offsets[:, 2]).max() <= math.radians(5.0) + 1e-12
    assert np.abs(offsets[:, 2]).max() > math.radians(4.5)
    assert PoseEstimator("sitl", 3, "summer").launch_offset == (0.0, 0.0, 0.0)
    x, y, _, yaw = PoseEstimator("gnss", 1, "summer").launch_pose(0.0, 0.0, 0.0, math.pi)
    assert math.hypot(x, y) <= 1.0 and -math.pi < yaw <= math.pi


def test_the_autopilot_flies_its_velocity_estimate_to_the_command():
    est = PoseEstimator(SensorProfile("v", sigma_v_mps=0.5, tau_v_s=100.0), 2, "summer")
    est.estimate(TRUE, 0.0)
    v_est = est.velocity(est.flown((3.0, 1.0, 0.0)))
    assert v_est == pytest.approx((3.0, 1.0, 0.0))  # what it believes it flies
    assert est.flown((3.0, 1.0, 0.0)) != pytest.approx((3.0, 1.0, 0.0))
    with pytest.raises(ValueError, match="after"):
        est.estimate(TRUE, -1.0)


def test_config_section_is_checked():
    from uavguide.pipeline.mapping.config import MappingConfig

    assert MappingConfig().sensors == SensorsConfig("sitl", 0)
    cfg = apply_overrides(MappingConfig(), ["sensors.profile=gnss", "sensors.seed=4"])
    assert cfg.sensors == SensorsConfig("gnss", 4)
    with pytest.raises((ConfigError, ValueError), match="sensors.profile"):
        apply_overrides(MappingConfig(), ["sensors.profile=rtk"])


def test_tilt_override_zeroes_roll_and_pitch_and_leaves_the_other_draws():
    """``sensors.sigma_tilt_deg=0`` (what the tilt error costs): roll and pitch exact, every
    other error drawn as with the profile's own tilt."""
    base = SensorsConfig("gnss", 2).sensor_profile()
    flat = apply_overrides(SensorsConfig("gnss", 2), ["sigma_tilt_deg=0"]).sensor_profile()
    assert flat.sigma_tilt_deg == 0.0 and base.sigma_tilt_deg == PROFILES["gnss"].sigma_tilt_deg
    a = _errors(PoseEstimator(base, seed=2, flight="winter"), 200, 0.5)
    b = _errors(PoseEstimator(flat, seed=2, flight="winter"), 200, 0.5)
    assert np.all(b[:, 3:5] == 0.0) and np.abs(a[:, 3:5]).max() > 0.0
    np.testing.assert_array_equal(a[:, [0, 1, 2, 5, 6, 7, 8]], b[:, [0, 1, 2, 5, 6, 7, 8]])
    with pytest.raises(ValueError, match="sensors.sigma_tilt_deg"):
        SensorsConfig("gnss", sigma_tilt_deg=-0.1)


# ---------------------------------------------------------------- truth reaches no decision
class SealedWorld:
    """The world as a loop's deciding code may see it: its name and the launch pad (where
    the simulator puts the drone down). Reading anything else (the road, the terrain's
    heights, the true centre line) raises once ``sealed``; before, the simulator sets the
    run up (the following launches the drone above the car's start). Rendering goes
    through a render process made from the real world, scoring through the caller."""

    ALLOWED = ("name", "start_pose")

    def __init__(self, world, sealed: bool = True):
        self._world, self.sealed = world, sealed

    def __getattr__(self, name):
        if name in SealedWorld.ALLOWED or not self.sealed:
            return getattr(self._world, name)
        raise AssertionError(f"a decision read the truth: world.{name}")


@pytest.fixture(scope="module")
def short_world():
    from uavguide.datasets.world import World, WorldConfig

    cfg = WorldConfig(seed=9, length_min_m=150.0, length_max_m=150.0, descent_min_m=8.0,
                      descent_max_m=8.0, n_trees=40, n_rocks=30)  # fmt: skip
    return World(cfg, name="test-hairpin")


def test_the_mapping_flight_decides_without_the_truth(short_world):
    """A few seconds of the summer flight with gnss errors on a sealed world: it launches,
    tracks and maps, and every pose it logged as its own is the estimate, not the truth."""
    from uavguide.datasets.render_process import RenderProcess
    from uavguide.pipeline.mapping.config import MappingConfig
    from uavguide.pipeline.mapping.flight import fly, render_config

    cfg = apply_overrides(MappingConfig(progress=False, plot=False, max_time_s=4.0, iou_every=0),
                          ["sensors.profile=gnss", "sensors.seed=2"])  # fmt: skip
    with RenderProcess(short_world, render_config(cfg), cast_threads=1) as proc:
        res = fly(SealedWorld(short_world), cfg, render_process=proc)
    rows = res["rows"]
    assert len(rows) >= 39 and res["mapper"].n_frames > 0
    err = np.hypot(rows[:, 5] - rows[:, 1], rows[:, 6] - rows[:, 2])
    assert err.min() > 0.05  # the flight's own pose was never the true one
    assert np.isnan(rows[:, 9]).all()  # the true height above ground is scoring's


def test_the_following_decides_without_the_truth(short_world):
    """Two seconds of the winter loop (perception: the seed's contour detector) on a
    sealed world after its set-up: it finds the car and drives it, and the drone's own
    position in every tick's decision is the GNSS/INS estimate, never the truth."""
    from tests.fixtures import fixture_map
    from uavguide.datasets.render_process import RenderProcess
    from uavguide.pipeline.following.cli import make_detector
    from uavguide.pipeline.following.config import FollowConfig
    from uavguide.pipeline.following.loop import FollowLoop
    from uavguide.pipeline.following.metrics import LOG_COLUMNS
    from uavguide.pipeline.mapping.config import MappingConfig
    from uavguide.pipeline.mapping.flight import render_config

    cfg = FollowConfig(world="test-hairpin", state="perception", method="seed-contour",
                       max_time_s=2.0, sensors=SensorsConfig("gnss", 1),
                       localisation="gnss")  # fmt: skip
    world = SealedWorld(short_world, sealed=False)
    rc = render_config(MappingConfig())  # as a mission's: the following reconfigures it
    with RenderProcess(short_world, rc, cast_threads=1) as proc:
        loop = FollowLoop(world, fixture_map(short_world), cfg, detector=make_detector(cfg),
                          render_process=proc)  # fmt: skip
        world.sealed = True  # from the first tick on
        raw = loop.run()
    rows = {name: raw["rows"][:, i] for i, name in enumerate(LOG_COLUMNS)}
    assert len(raw["rows"]) == 40 and raw["cam"][:, 1].mean() > 0.8  # fixes accepted
    assert rows["v_true"][-1] > 0.5  # the car drives
    err = np.hypot(rows["drone_x_est"] - rows["drone_x"], rows["drone_y_est"] - rows["drone_y"])
    assert err.min() > 0.05
