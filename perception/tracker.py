"""Car tracker: an extended Kalman filter with a constant turn rate and velocity model.

A car's chassis centre does not move along its heading in a bend (it slips sideways by
l_r * yaw_rate, 16 deg at a 5 m hairpin); its rear axle does. So the filter state is
the REAR axle: X = [x_r, y_r, yaw, v_r, yaw_rate] ([m], [rad], [m/s], [rad/s]), which
drives on arcs (CTRV): over dt with yaw rate w,

    x_r' = x_r + v_r / w (sin(yaw + w dt) - sin yaw)
    y_r' = y_r + v_r / w (cos yaw - cos(yaw + w dt))
    yaw' = yaw + w dt,  v_r' = v_r,  w' = w            (the straight-line limit for w ~ 0)

driven by white longitudinal acceleration (``accel_std``) and yaw acceleration
(``yaw_accel_std``) noise. Perception measures the chassis centre (x, y) and yaw (yaw
optional): h(X) = (x_r + l_r cos yaw, y_r + l_r sin yaw, yaw). Estimates are reported
for the chassis centre: position h(X), speed v = hypot(v_r, l_r w). ``rear_axle_m`` = 0
gives a plain CTRV filter of the measured point.

Robustness:
- missed frames: ``predict`` alone carries the state along its arc;
- outliers: an update is accepted only if its squared Mahalanobis distance is within
  the chi-square gate of ``gate_probability``; a measurement whose yaw fails but whose
  position passes updates the position only;
- heading flips: a measured yaw about pi off the (settled) estimate is turned by pi
  first (a car cannot turn round between two frames, a detector can confuse its ends);
- ``lost`` after ``lost_after_s`` without an accepted measurement; a measurement that
  then fails the gate re-initialises the track, and so do ``reinit_after_rejects``
  gate failures in a row (one outlier is rejected; a run of them means the model
  lost the car, e.g. a sharper turn than its noise allows).
Yaw innovations and the yaw state are wrapped to (-pi, pi].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.special import gammaincinv


def _wrap(a: float) -> float:
    a = (a + math.pi) % (2.0 * math.pi) - math.pi
    return a + 2.0 * math.pi if a <= -math.pi else a


@dataclass(frozen=True)
class TrackerConfig:
    """Noise levels and rules of the car tracker."""

    rear_axle_m: float = 1.45  # [m] rear axle behind the measured chassis centre (Prius)
    pos_std_m: float = 0.1  # [m] measurement noise of x and y
    yaw_std_rad: float = 0.05  # [rad] measurement noise of yaw
    accel_std: float = 3.0  # [m/s^2] process noise: longitudinal acceleration (brake 4)
    input_accel_std: float = 1.0  # [m/s^2] the same when the commanded accel is given
    yaw_accel_std: float = 3.0  # [rad/s^2] process noise: yaw acceleration (hairpin entry)
    init_speed: float = 0.0  # [m/s] speed assumed by a new track
    init_speed_std: float = 3.0  # [m/s]
    init_yaw_std_rad: float = 3.14  # [rad] yaw uncertainty of a track started without yaw
    init_yaw_rate_std: float = 0.5  # [rad/s]
    gate_probability: float = 0.9999  # chi-square gate of the Mahalanobis test
    lost_after_s: float = 2.0  # [s] without an accepted measurement -> lost
    reinit_after_rejects: int = 3  # consecutive gate failures that restart the track
    fix_yaw_flips: bool = True  # turn a measured yaw ~pi off the estimate by pi
    flip_settled_std_rad: float = 0.3  # [rad] flips are fixed only once yaw is this certain

    def __post_init__(self):
        positive = (
            "pos_std_m",
            "yaw_std_rad",
            "accel_std",
            "input_accel_std",
            "yaw_accel_std",
            "init_speed_std",
            "init_yaw_std_rad",
            "init_yaw_rate_std",
            "lost_after_s",
            "flip_settled_std_rad",
        )
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"TrackerConfig.{name}: must be a finite number > 0, got {value}")
        if not (math.isfinite(self.rear_axle_m) and self.rear_axle_m >= 0.0):
            raise ValueError(f"TrackerConfig.rear_axle_m: must be >= 0, got {self.rear_axle_m}")
        if self.reinit_after_rejects < 1:
            raise ValueError(
                f"TrackerConfig.reinit_after_rejects: must be >= 1, got {self.reinit_after_rejects}"
            )
        if not (math.isfinite(self.init_speed) and self.init_speed >= 0.0):
            raise ValueError(f"TrackerConfig.init_speed: must be >= 0, got {self.init_speed}")
        if not 0.0 < self.gate_probability < 1.0:
            raise ValueError(
                f"TrackerConfig.gate_probability: must be in (0, 1), got {self.gate_probability}"
            )


@dataclass(frozen=True)
class TrackEstimate:
    """The tracker's estimate of the chassis centre; duck-types as a car state
    (``.x .y .yaw .v .yaw_rate``)."""

    x: float  # [m]
    y: float  # [m]
    yaw: float  # [rad]
    v: float  # [m/s] chassis-centre speed
    yaw_rate: float  # [rad/s]
    cov: np.ndarray  # (5, 5) covariance of [x, y, yaw, v_r, yaw_rate] (centre position)
    time_since_update_s: float  # [s]
    lost: bool
    initialized: bool

    @property
    def pos_std_m(self) -> float:
        """RMS position standard deviation [m]."""
        return math.sqrt(0.5 * (self.cov[0, 0] + self.cov[1, 1]))


def ctrv_predict(state: np.ndarray, dt: float, accel: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(state after dt, Jacobian F (5, 5)) of the CTRV motion model; ``accel`` [m/s^2] is a
    known longitudinal input (the speed command sent to the car), 0 = constant velocity."""
    x, y, yaw, v0, w = state
    v = max(0.0, v0 + 0.5 * accel * dt)  # [m/s] mean speed over the step
    yaw_new = yaw + w * dt
    s0, c0, s1, c1 = math.sin(yaw), math.cos(yaw), math.sin(yaw_new), math.cos(yaw_new)
    f = np.eye(5)
    f[2, 4] = dt
    if abs(w) > 1e-4:
        x_new = x + v / w * (s1 - s0)
        y_new = y + v / w * (c0 - c1)
        f[0, 2] = v / w * (c1 - c0)
        f[0, 3] = (s1 - s0) / w
        f[0, 4] = v / (w * w) * (s0 - s1) + v * dt * c1 / w
        f[1, 2] = v / w * (s1 - s0)
        f[1, 3] = (c0 - c1) / w
        f[1, 4] = v / (w * w) * (c1 - c0) + v * dt * s1 / w
    else:  # straight-line limit, to second order in dt
        cm, sm = math.cos(yaw + 0.5 * w * dt), math.sin(yaw + 0.5 * w * dt)
        x_new = x + v * dt * cm
        y_new = y + v * dt * sm
        f[0, 2] = -v * dt * sm
        f[0, 3] = dt * cm
        f[0, 4] = -0.5 * v * dt * dt * sm
        f[1, 2] = v * dt * cm
        f[1, 3] = dt * sm
        f[1, 4] = 0.5 * v * dt * dt * cm
    return np.array([x_new, y_new, _wrap(yaw_new), max(0.0, v0 + accel * dt), w]), f


class CarTracker:
    """EKF over the rear axle [x_r, y_r, yaw, v_r, yaw_rate], measured and reported at the
    chassis centre; ``step(dt, measurement)`` once a frame."""

    def __init__(self, config: TrackerConfig = TrackerConfig()):
        self.config = config
        # chi-square quantiles for 2 (x, y) and 3 (x, y, yaw) degrees of freedom
        self._gate = {k: 2.0 * float(gammaincinv(k / 2.0, config.gate_probability)) for k in (2, 3)}
        self.reset()

    def reset(self) -> None:
        self._x = np.zeros(5)
        self._p = np.eye(5)
        self._initialized = False
        self._since_update = math.inf  # [s]
        self.n_accepted = 0
        self.n_rejected = 0
        self.n_flips = 0
        self.n_reinit = 0
        self._rejects_in_row = 0
        self.last_mahalanobis2 = math.nan

    # ---------------------------------------------------------------- properties
    @property
    def lost(self) -> bool:
        return (not self._initialized) or self._since_update > self.config.lost_after_s

    @property
    def state(self) -> TrackEstimate:
        lr = self.config.rear_axle_m
        xr, yr, yaw, v_r, w = (float(a) for a in self._x)
        c, s = math.cos(yaw), math.sin(yaw)
        j = np.eye(5)  # d(centre state) / d(rear state)
        j[0, 2], j[1, 2] = -lr * s, lr * c
        return TrackEstimate(
            x=xr + lr * c,
            y=yr + lr * s,
            yaw=yaw,
            v=math.hypot(v_r, lr * w),
            yaw_rate=w,
            cov=j @ self._p @ j.T,
            time_since_update_s=self._since_update,
            lost=self.lost,
            initialized=self._initialized,
        )

    # ---------------------------------------------------------------- filter
    def _initialize(self, x: float, y: float, yaw: float | None) -> None:
        c = self.config
        lr = c.rear_axle_m
        # a re-initialised track keeps its speed and yaw rate (with the initial uncertainty)
        v0 = float(self._x[3]) if self._initialized else c.init_speed
        w0 = float(self._x[4]) if self._initialized else 0.0
        if yaw is None:  # heading unknown: the rear axle is somewhere l_r around the centre
            self._x = np.array([x, y, 0.0, v0, w0])
            pos_var = c.pos_std_m**2 + 0.5 * lr * lr
            yaw_std = c.init_yaw_std_rad
        else:
            yaw = _wrap(yaw)
            self._x = np.array([x - lr * math.cos(yaw), y - lr * math.sin(yaw), yaw, v0, w0])
            pos_var = c.pos_std_m**2 + (lr * c.yaw_std_rad) ** 2
            yaw_std = c.yaw_std_rad
        self._p = np.diag(
            [pos_var, pos_var, yaw_std**2, c.init_speed_std**2, c.init_yaw_rate_std**2]
        )
        self._initialized = True
        self._since_update = 0.0
        self._rejects_in_row = 0

    def predict(self, dt: float, accel: float | None = None) -> TrackEstimate:
        """Carry the estimate ``dt`` [s] forward (also through frames without a detection).

        ``accel`` [m/s^2]: the acceleration commanded to the car over the step, if known
        (removes the speed lag of a constant-velocity model when braking).
        """
        self._predict(dt, accel)
        return self.state

    def _predict(self, dt: float, accel: float | None = None) -> None:
        if not dt >= 0.0:
            raise ValueError(f"dt: must be >= 0, got {dt}")
        if not self._initialized:
            return
        c = self.config
        x_new, f = ctrv_predict(self._x, dt, 0.0 if accel is None else float(accel))
        yaw = self._x[2]
        # how the noise inputs (longitudinal accel, yaw accel) enter the state over dt
        g_acc = np.array([0.5 * dt * dt * math.cos(yaw), 0.5 * dt * dt * math.sin(yaw), 0, dt, 0])
        g_yaw = np.array([0.0, 0.0, 0.5 * dt * dt, 0.0, dt])
        accel_std = c.accel_std if accel is None else c.input_accel_std  # [m/s^2]
        q = accel_std**2 * np.outer(g_acc, g_acc) + c.yaw_accel_std**2 * np.outer(g_yaw, g_yaw)
        self._x = x_new
        self._x[3] = max(self._x[3], 0.0)  # the car does not reverse
        self._p = f @ self._p @ f.T + q
        self._since_update += dt

    def _innovation(self, x: float, y: float, yaw: float | None):
        """(innovation nu (m,), H (m, 5), S^-1 (m, m), squared Mahalanobis distance)."""
        c = self.config
        lr = c.rear_axle_m
        xr, yr, yaw_est = self._x[0], self._x[1], self._x[2]
        cy, sy = math.cos(yaw_est), math.sin(yaw_est)
        m = 2 if yaw is None else 3
        h = np.zeros((m, 5))
        h[0, 0] = h[1, 1] = 1.0
        h[0, 2], h[1, 2] = -lr * sy, lr * cy
        nu = [x - (xr + lr * cy), y - (yr + lr * sy)]
        r_diag = [c.pos_std_m**2, c.pos_std_m**2]
        if yaw is not None:
            h[2, 2] = 1.0
            nu.append(_wrap(yaw - yaw_est))
            r_diag.append(c.yaw_std_rad**2)
        nu = np.array(nu)
        s_inv = np.linalg.inv(h @ self._p @ h.T + np.diag(r_diag))
        return nu, h, s_inv, float(nu @ s_inv @ nu)

    def _apply(self, nu: np.ndarray, h: np.ndarray, s_inv: np.ndarray) -> None:
        ph = self._p @ h.T  # (5, m)
        k = ph @ s_inv  # (5, m) Kalman gain
        self._x = self._x + k @ nu
        self._x[2] = _wrap(self._x[2])
        self._x[3] = max(self._x[3], 0.0)
        p = self._p - k @ ph.T
        self._p = 0.5 * (p + p.T)
        self._since_update = 0.0
        self._rejects_in_row = 0

    def _gated(self, x: float, y: float, yaw: float | None):
        """(nu, H, S^-1) of the measurement if it passes the gate (yaw dropped if only it
        fails), else None."""
        nu, h, s_inv, d2 = self._innovation(x, y, yaw)
        self.last_mahalanobis2 = d2
        if d2 > self._gate[len(nu)] and yaw is not None:
            nu, h, s_inv, d2 = self._innovation(x, y, None)  # the yaw may be the outlier
        return (nu, h, s_inv) if d2 <= self._gate[len(nu)] else None

    def update(self, x: float, y: float, yaw: float | None = None) -> bool:
        """Fuse a measurement of the car centre [m] and yaw [rad] (or None); True if accepted.

        A lost track first tries the gate (its covariance has grown) and re-initialises
        from the measurement if that fails.
        """
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ValueError(f"update: non-finite position ({x}, {y})")
        if yaw is not None and not math.isfinite(yaw):
            yaw = None
        if not self._initialized:
            self._initialize(float(x), float(y), yaw)
            self.n_accepted += 1
            return True
        c = self.config
        settled = math.sqrt(self._p[2, 2]) < c.flip_settled_std_rad
        flipped = yaw is not None and abs(_wrap(yaw - self._x[2])) > 0.5 * math.pi
        if c.fix_yaw_flips and settled and flipped:
            yaw = _wrap(yaw + math.pi)
            self.n_flips += 1
        gated = self._gated(x, y, yaw)
        if gated is None:
            self._rejects_in_row += 1
            if self.lost or self._rejects_in_row >= c.reinit_after_rejects:
                # the model, not the measurements, is wrong: start again from them
                self._initialize(float(x), float(y), yaw)
                self.n_reinit += 1
                self.n_accepted += 1
                return True
            self.n_rejected += 1
            return False
        self._apply(*gated)
        self.n_accepted += 1
        return True

    def step(self, dt: float, measurement=None, accel: float | None = None) -> TrackEstimate:
        """Predict by ``dt`` [s] (with the known ``accel`` input, if given), then fuse
        ``measurement`` = (x, y, yaw | None) if given."""
        self._predict(dt, accel)
        if measurement is not None:
            x, y, *rest = measurement
            self.update(x, y, rest[0] if rest else None)
        return self.state
