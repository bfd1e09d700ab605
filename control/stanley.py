"""Stanley steering at the front axle, with curvature feed-forward and a limited feedback.

The law (Hoffmann et al. 2007; e > 0 left of the path, so the cross-track term steers
back with a minus sign):

    heading_error    = wrap(yaw_path(s_f) - yaw)
    cross_track_term = -atan(k_e * (e_f - e_ref) / (k_s + v))
    feedback         = (heading_error - delta_ss(kappa(s_f))) + cross_track_term
                       + k_yaw * (v * kappa - yaw_rate)
    delta            = feedforward + clamp(feedback, +-atan(L * r_fb / v))

where (s_f, e_f) is the projection of the front axle. Unclamped and without
feed-forward (feedforward = delta_ss(kappa(s_f)), k_yaw = 0) this is plain Stanley,
delta = heading_error + cross_track_term: for a kinematic car on a circle the heading
error at the front axle equals the steady-state steer. With ``feedforward`` the
steady-state part is taken from the curvature ``preview_s`` seconds ahead, which starts
the (lagged, rate-limited) steering before a bend:

    feedforward = delta_ss(kappa(s_f + v * preview_s))

Why the feedback is clamped: the heading term closes a yaw loop of gain v / L (5.2 rad/s
at 15 m/s) through a steering that lags (tau 0.1 s) and moves at most rho = 1 rad/s.
Taking back a steer deflection d takes d / rho seconds, during which the car still turns
by about (v / L) d^2 / (2 rho) rad; once that exceeds the heading error d was correcting
(d > 2 rho L / v, 0.38 rad at 15 m/s) every correction overshoots the last one, and a
30 deg start at 15 m/s swings +-10 m for good (either the lag or the rate limit alone
is stable). Clamping the feedback to atan(L r_fb / v) ~ r_fb L / v (with r_fb = rho:
half that bound) keeps every correction one the steering can take back in time; it
binds only for large errors at speed (0.30 rad at 9.6 m/s, 0.19 rad at 15 m/s), so
normal tracking is unchanged.

``delta_ss`` is the exact kinematic steer of the reference point on a circle: with
``reference="front_axle"`` the front axle rides the path, delta_ss = asin(L kappa);
with ``reference="centre"`` (the default) the chassis centre rides the path, the rear
axle runs on radius sqrt(R^2 - l_r^2) and delta_ss = atan(L kappa / sqrt(1 - l_r^2
kappa^2)) ~ atan(L kappa), and the front axle is aimed at the offset e_ref it has in
that steady state (about 0.5 m outside a 6 m hairpin). The command is clamped to
``max_steer`` and rate-limited to ``steer_rate_max``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from uavguide.angles import wrap_angle

from .trajectory import Trajectory
from .vehicle import PRIUS, VehicleParams


@dataclass(frozen=True)
class StanleyGains:
    """Stanley gains; defaults tuned on 5-10 m hairpins at the physical profile speeds."""

    k_e: float = 1.5  # [1] cross-track gain
    k_s: float = 1.0  # [m/s] softening speed (keeps the term finite at standstill)
    k_yaw: float = 0.0  # [s] yaw-rate damping on (v kappa - yaw_rate); 0 = off
    # [rad/s] r_fb: yaw rate the feedback (the steer beyond the path's steady steer) may
    # ask for, limiting it to atan(L r_fb / v) so that the rate-limited steering can take
    # it back before the yaw it causes overshoots (see the module doc); inf = no limit
    yaw_rate_fb_max: float = 1.0
    feedforward: bool = False  # curvature feed-forward with preview (see the module doc)
    preview_s: float = 0.1  # [s] feed-forward curvature taken v * preview_s ahead
    reference: Literal["centre", "front_axle"] = "centre"  # point that rides the path
    schedule: Literal["fixed", "seed"] = "fixed"  # "seed": the seed's (k_e, k_s) by speed
    window_back: float = 2.0  # [m] projection window behind the previous s
    window_ahead: float = 6.0  # [m] projection window ahead of the previous s

    def __post_init__(self):
        for name in ("k_e", "k_s", "window_ahead"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"StanleyGains.{name}: must be a finite number > 0, got {value}")
        for name in ("k_yaw", "preview_s", "window_back"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"StanleyGains.{name}: must be a finite number >= 0, got {value}")
        if not self.yaw_rate_fb_max > 0.0:  # inf allowed: no limit
            raise ValueError(
                "StanleyGains.yaw_rate_fb_max: must be > 0 (inf: no limit),"
                f" got {self.yaw_rate_fb_max}"
            )
        if self.reference not in ("centre", "front_axle"):
            raise ValueError(
                f"StanleyGains.reference: expected 'centre' or 'front_axle', got {self.reference!r}"
            )
        if self.schedule not in ("fixed", "seed"):
            raise ValueError(
                f"StanleyGains.schedule: expected 'fixed' or 'seed', got {self.schedule!r}"
            )


SEED_GAINS = StanleyGains(
    k_e=6.0,
    k_s=8.0,
    feedforward=False,
    preview_s=0.0,
    reference="front_axle",
    schedule="seed",
    yaw_rate_fb_max=math.inf,  # the seed's law as written
)


def seed_gain_schedule(v: float) -> tuple[float, float]:
    """The seed's (k_e, k_s [m/s]): (6, 8) below 13 m/s, (2, 6) above 15 m/s, linear between."""
    w = min(1.0, max(0.0, (v - 13.0) / 2.0))
    return 6.0 + w * (2.0 - 6.0), 8.0 + w * (6.0 - 8.0)


def steady_steer(kappa: float, vehicle: VehicleParams = PRIUS, reference: str = "centre"):
    """Kinematic steer [rad] that keeps the reference point on a circle of curvature kappa."""
    big_l = vehicle.wheelbase
    if reference == "front_axle":
        return math.asin(max(-1.0, min(1.0, big_l * kappa)))
    lr = vehicle.rear_axle
    root = math.sqrt(max(1e-9, 1.0 - (lr * kappa) ** 2))
    return math.atan(big_l * kappa / root)


def front_axle_offset(kappa: float, vehicle: VehicleParams = PRIUS, reference: str = "centre"):
    """Lateral offset [m] (+left) of the front axle from the path in the steady state.

    With the chassis centre on a circle of radius R the front axle runs on radius
    sqrt(R^2 - l_r^2 + L^2): outside by c |kappa| / (sqrt(1 + c kappa^2) + 1),
    c = L^2 - l_r^2 (the stable form of sqrt(R^2 + c) - R).
    """
    if reference == "front_axle":
        return 0.0
    c = vehicle.wheelbase**2 - vehicle.rear_axle**2  # [m^2]
    outside = c * abs(kappa) / (math.sqrt(1.0 + c * kappa * kappa) + 1.0)
    return -math.copysign(outside, kappa)  # a left bend (kappa > 0) puts the axle right


@dataclass(frozen=True)
class SteerCommand:
    steer: float  # [rad] command after clamp and rate limit
    s: float  # [m] arc length of the front axle's projection (next call's s_hint)
    cross_track: float  # [m] front axle lateral offset from the path, +left
    cross_track_ref: float  # [m] offset the front axle is steered to (0 for "front_axle")
    heading_error: float  # [rad] wrap(yaw_path(s) - yaw)
    cross_track_term: float  # [rad]
    feedforward: float  # [rad] steady-state steer (of the previewed curvature with feedforward)
    yaw_damping: float  # [rad]
    feedback: float  # [rad] the steer beyond the feed-forward, before its clamp
    feedback_max: float  # [rad] the clamp of the feedback at this speed


def stanley_steer(
    state,
    path: Trajectory,
    gains: StanleyGains = StanleyGains(),
    vehicle: VehicleParams = PRIUS,
    s_hint: float | None = None,
    prev_steer: float | None = None,
    dt: float | None = None,
) -> SteerCommand:
    """Steering command for ``state`` (chassis centre ``.x .y .yaw .v``, optional
    ``.yaw_rate``) on ``path``. Pass the previous command's ``s`` as ``s_hint`` (keeps the
    projection local on hairpins) and its ``steer`` with ``dt`` [s] for the rate limit."""
    v = max(0.0, float(state.v))
    yaw = float(state.yaw)
    x_f = float(state.x) + vehicle.front_axle * math.cos(yaw)  # [m] front axle
    y_f = float(state.y) + vehicle.front_axle * math.sin(yaw)
    s_f, cross_track = path.project(
        x_f, y_f, s_hint=s_hint, window=(gains.window_back, gains.window_ahead)
    )
    _, _, yaw_path, kappa_f = path.frame_scalar(s_f)
    # curvature where the chassis centre is (sets the front axle's steady offset)
    kappa_c = path.frame_scalar(s_f - vehicle.front_axle)[3]

    k_e, k_s = seed_gain_schedule(v) if gains.schedule == "seed" else (gains.k_e, gains.k_s)
    heading_error = wrap_angle(yaw_path - yaw)
    cross_track_ref = front_axle_offset(kappa_c, vehicle, gains.reference)
    cross_track_term = -math.atan(k_e * (cross_track - cross_track_ref) / (k_s + v))
    # the path's steady steer where the car is: the part of the law that is not feedback
    kappa_ref = kappa_c if gains.reference == "centre" else kappa_f
    steady = steady_steer(kappa_ref, vehicle, gains.reference)
    feedforward = steady
    if gains.feedforward:
        # preview from the point that rides the path (the centre lies l_f behind s_f)
        s_ref = s_f - (vehicle.front_axle if gains.reference == "centre" else 0.0)
        kappa_ff = path.frame_scalar(s_ref + v * gains.preview_s)[3]
        feedforward = steady_steer(kappa_ff, vehicle, gains.reference)
    yaw_damping = 0.0
    yaw_rate = getattr(state, "yaw_rate", None)
    if gains.k_yaw > 0.0 and yaw_rate is not None:
        yaw_damping = gains.k_yaw * (v * kappa_c - float(yaw_rate))

    feedback = (heading_error - steady) + cross_track_term + yaw_damping
    feedback_max = math.atan(vehicle.wheelbase * gains.yaw_rate_fb_max / max(v, 1e-3))  # [rad]
    steer = feedforward + max(-feedback_max, min(feedback_max, feedback))
    steer = max(-vehicle.max_steer, min(vehicle.max_steer, steer))
    if prev_steer is not None and dt is not None:
        max_change = vehicle.steer_rate_max * dt  # [rad]
        steer = prev_steer + max(-max_change, min(max_change, steer - prev_steer))
    return SteerCommand(
        steer=steer,
        s=s_f,
        cross_track=cross_track,
        cross_track_ref=cross_track_ref,
        heading_error=heading_error,
        cross_track_term=cross_track_term,
        feedforward=feedforward,
        yaw_damping=yaw_damping,
        feedback=feedback,
        feedback_max=feedback_max,
    )


class StanleyController:
    """``stanley_steer`` with its memory (projection hint, last command) between ticks."""

    def __init__(
        self,
        path: Trajectory,
        gains: StanleyGains = StanleyGains(),
        vehicle: VehicleParams = PRIUS,
        s0: float | None = None,
    ):
        self.path, self.gains, self.vehicle = path, gains, vehicle
        self.s_hint = s0  # [m] None: the first call searches the whole path
        self.prev_steer: float | None = None

    def __call__(self, state, dt: float | None = None) -> SteerCommand:
        cmd = stanley_steer(
            state, self.path, self.gains, self.vehicle, self.s_hint, self.prev_steer, dt
        )
        self.s_hint, self.prev_steer = cmd.s, cmd.steer
        return cmd
