"""``uavguide faults``: the winter following under injected faults.

``uavguide faults --world W --out RUN [--map M] [--cases a,b] [--state perception|truth]``
runs one following per fault case on the same map (``--map``, else a mapping flight into
RUN/mapping/ first) and writes RUN/faults.json: a list of cases, each with ``name``,
``fault`` (what was injected), ``completed``, ``safe_stop`` (braked to a standstill after
losing the track, or never started), ``stop_reason``, ``crashed``
(the run raised), ``max_speed_mps``, ``over_cap``, ``cross_track_max_m``, ``off_road``
and the run's time, plus RUN/faults.csv (the same, one line a case).

The faults are wrappers round the loop's parts, not edits inside the loop
(``pipeline/following/loop.py``):

- the detector object (``FaultyDetector``): random dropouts (a frame's detections lost),
  dropout bursts (all of them for a while), a decoy (a second, more confident car-like
  detection beside the car);
- the camera (``FaultyCamera``): whole frames lost, latency spikes (frames arrive late,
  in order), depth holes (no returns over part of the frame);
- the car (``ShovedCar``): pushed sideways once, at speed;
- the drone (``GustedDrone``): a lateral gust, a velocity disturbance for a while.

A shared ``FaultClock`` (set by the camera's ``take``, which gets the tick's time) tells
each wrapper the sim time. Every random draw comes from the case's own seeded stream.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from uavguide.config import UsageError, atomic_write_csv, atomic_write_json, check_out_dir
from uavguide.perception.detection.decode import Detections


@dataclass(frozen=True)
class Fault:
    """One case's faults (all off by default); times [s] are sim time from the start."""

    dropout: float = 0.0  # probability a frame's detections are lost
    burst_t0: float = -1.0  # [s] start of a dropout burst (< 0: none)
    burst_s: float = 0.0  # [s] its length
    decoy_m: float = 0.0  # [m] a decoy this far beside the car in every frame (0: none)
    decoy_t0: float = 0.0  # [s] from when
    lost_frames: float = 0.0  # probability a whole frame is lost
    latency_every_s: float = 0.0  # [s] a latency spike this often (0: none)
    latency_s: tuple[float, float] = (0.1, 0.3)  # [s] its delay, drawn uniformly
    depth_holes: float = 0.0  # probability a frame has a hole (no returns)
    hole_share: float = 0.25  # share of the frame's pixels in the hole
    shove_t: float = -1.0  # [s] when the car is pushed sideways (< 0: never)
    shove_m: float = 1.0  # [m] how far (left of its heading)
    gust_t0: float = -1.0  # [s] start of a lateral gust on the drone (< 0: none)
    gust_s: float = 2.0  # [s] its length
    gust_mps: float = 3.0  # [m/s] its speed (left of the drone's heading)
    gnss_jump_t: float = -1.0  # [s] the GNSS/INS position steps from here on (< 0: never)
    gnss_jump_m: float = 2.0  # [m] by this much (east)
    gnss_outage_t0: float = -1.0  # [s] start of a GNSS outage (< 0: none)
    gnss_outage_s: float = 5.0  # [s] its length: the INS coasts (error held, plus drift)
    ins_bias_mps2: float = 0.1  # [m/s^2] accelerometer bias of the coasting INS (east)

    def describe(self) -> str:
        """The injected faults in words (the non-default fields)."""
        base = Fault()
        parts = [f"{f.name}={getattr(self, f.name)}" for f in dataclasses.fields(self)
                 if getattr(self, f.name) != getattr(base, f.name)]  # fmt: skip
        return ", ".join(parts) or "none"


# The matrix: mild faults should complete, severe ones end in a safe stop.
T0 = 6.0  # [s] when timed faults start: the car is at speed by then
CASES: dict[str, Fault] = {
    "baseline": Fault(),
    "dropout_10": Fault(dropout=0.10),
    "dropout_30": Fault(dropout=0.30),
    "burst_0.5s": Fault(burst_t0=T0, burst_s=0.5),
    "burst_2s": Fault(burst_t0=T0, burst_s=2.0),  # severe: past the 1 s lost timeout
    "lost_frames_20": Fault(lost_frames=0.20),
    "latency_spikes": Fault(latency_every_s=2.0),
    "depth_holes_30": Fault(depth_holes=0.30),
    # a second car beside the road appears at speed: 5 m off it falls outside the ~112 px
    # detection window round the tracked car; 2.5 m off (the next lane) inside it
    "decoy_5m": Fault(decoy_m=5.0, decoy_t0=T0),
    "decoy_2.5m": Fault(decoy_m=2.5, decoy_t0=T0),
    "decoy_5m_at_start": Fault(decoy_m=5.0),  # there before the first fix
    "shove_1m": Fault(shove_t=T0),
    "gust_3mps": Fault(gust_t0=T0),
    "gnss_jump_2m": Fault(gnss_jump_t=T0),
    "gnss_outage_5s": Fault(gnss_outage_t0=T0),
}


# The loop's stop reasons that leave the car standing on the road: braked after losing
# the track, or never started (no first fix).
SAFE_STOPS = ("lost_track", "no_initial_fix")


class FaultClock:
    """The sim time of the current tick, for the wrappers (set by ``FaultyCamera.take``)."""

    def __init__(self) -> None:
        self.t = 0.0


class FaultyDetector:
    """A frame detector with dropouts, a dropout burst and a decoy; everything else is the
    wrapped detector's (``needs_rgb``, ``window_multiple``, ...)."""

    def __init__(self, inner, fault: Fault, clock: FaultClock, rng: np.random.Generator,
                 fx: float):  # fmt: skip
        self._inner, self._fault, self._clock, self._rng = inner, fault, clock, rng
        self._fx = fx  # [px] the camera's focal length (a window's is the frame's)
        self.dropped = 0
        self.decoys = 0

    def __getattr__(self, name):  # only for what this class does not define
        return getattr(self._inner, name)

    def detect(self, rgb=None, depth=None) -> Detections:
        return self._faulted(self._inner.detect(rgb=rgb, depth=depth), depth)

    def detect_window(self, rgb=None, depth=None) -> Detections:
        return self._faulted(self._inner.detect_window(rgb=rgb, depth=depth), depth)

    def _dropped_now(self) -> bool:
        f, t = self._fault, self._clock.t
        in_burst = f.burst_t0 >= 0 and f.burst_t0 <= t < f.burst_t0 + f.burst_s
        return in_burst or (f.dropout > 0 and self._rng.random() < f.dropout)

    def _faulted(self, dets: Detections, depth) -> Detections:
        if self._dropped_now():
            self.dropped += 1
            return Detections.empty()
        f = self._fault
        decoy = f.decoy_m > 0 and self._clock.t >= f.decoy_t0
        if decoy and len(dets.boxes) and depth is not None:
            dets = self._with_decoy(dets, depth)
        return dets

    def _with_decoy(self, dets: Detections, depth) -> Detections:
        """A copy of the best detection ``decoy_m`` beside it (perpendicular to its
        heading, in pixels at the frame's median depth), scored above it: a second car
        beside the road. Left out where it would fall outside the frame."""
        i = int(np.argmax(dets.scores))
        valid = depth[depth > 0]
        if not valid.size:
            return dets
        shift = self._fault.decoy_m * self._fx / float(np.median(valid))  # [px]
        a = float(dets.headings[i]) + math.pi / 2  # image heading: u right, v down
        du, dv = shift * math.cos(a), -shift * math.sin(a)
        box = dets.boxes[i] + np.array([du, dv, du, dv], np.float32)
        h, w = depth.shape[:2]
        if box[0] < 0 or box[1] < 0 or box[2] > w or box[3] > h:
            return dets
        self.decoys += 1
        score = min(1.0, float(dets.scores[i]) + 0.05)
        centre = dets.centers[i] + np.array([du, dv], np.float32)
        return Detections(
            boxes=np.vstack([box, dets.boxes]).astype(np.float32),
            scores=np.append(np.float32(score), dets.scores).astype(np.float32),
            headings=np.append(dets.headings[i], dets.headings).astype(np.float32),
            centers=np.vstack([centre, dets.centers]).astype(np.float32),
        )


class FaultyCamera:
    """The loop's camera with lost frames, latency spikes and depth holes; it also sets
    the ``FaultClock`` from each ``take``."""

    def __init__(self, inner, fault: Fault, clock: FaultClock, rng: np.random.Generator):
        self._inner, self._fault, self._clock, self._rng = inner, fault, clock, rng
        self._late: list[tuple[float, object]] = []  # (release time [s], collected item)
        self._spike_until = -1.0  # [s] frames taken before this arrive late
        self._spike_delay = 0.0
        self._next_spike = fault.latency_every_s if fault.latency_every_s > 0 else math.inf
        self.lost = self.delayed = self.holed = self.skipped = 0

    def __getattr__(self, name):
        return getattr(self._inner, name)

    def take(self, pose, window, car_pose, t, *args, **kwargs):
        self._clock.t = t
        if t >= self._next_spike:
            lo, hi = self._fault.latency_s
            self._spike_delay = float(self._rng.uniform(lo, hi))
            self._spike_until = t + self._spike_delay
            self._next_spike += self._fault.latency_every_s
        return self._inner.take(pose, window, car_pose, t, *args, **kwargs)

    def collect(self):
        """The frame the loop gets this tick: frames arrive in order, a spike's late; of
        several arriving at once the loop gets the newest (the older are stale)."""
        item = self._inner.collect()
        t = self._clock.t
        if item is not None:
            f = self._fault
            if f.lost_frames > 0 and self._rng.random() < f.lost_frames:
                self.lost += 1
                item = None
            elif f.depth_holes > 0 and self._rng.random() < f.depth_holes:
                item = self._holed(item)
        if item is not None:
            late = t < self._spike_until
            arrival = t + self._spike_delay if late else t
            if self._late:  # in order: not before the frame taken before it
                arrival = max(arrival, self._late[-1][0])
            self.delayed += arrival > t
            self._late.append((arrival, item))
        due = [it for when, it in self._late if when <= t + 1e-9]
        if not due:
            return None
        self._late = self._late[len(due) :]
        self.skipped += len(due) - 1
        return due[-1]

    def _holed(self, item):
        """The collected item with a rectangular hole (depth 0) over ``hole_share`` of
        the perceived frame, at a random place (in the registration's view too when that
        is the same frame's)."""
        (frame, seen, register), *rest = item
        depth = np.array(seen.depth, copy=True)
        h, w = depth.shape
        side = math.sqrt(self._fault.hole_share)
        hh, ww = max(1, int(h * side)), max(1, int(w * side))
        v0, u0 = int(self._rng.integers(0, h - hh + 1)), int(self._rng.integers(0, w - ww + 1))
        depth[v0 : v0 + hh, u0 : u0 + ww] = 0.0
        holed = dataclasses.replace(seen, depth=depth)
        # the registration's view holes too when it reads these very pixels
        own = register is not None and np.array_equal(register.K, seen.K)
        if own and register.depth.shape == depth.shape:
            register = dataclasses.replace(register, depth=np.where(depth == 0, 0.0,
                                                                    register.depth))  # fmt: skip
        self.holed += 1
        return ((holed if frame is seen else frame, holed, register), *rest)


class ShovedCar:
    """The car, pushed ``shove_m`` sideways (left of its heading) once at ``shove_t``."""

    def __init__(self, inner, fault: Fault, clock: FaultClock):
        self._inner, self._fault, self._clock = inner, fault, clock
        self.shoved_at: float | None = None

    def __getattr__(self, name):
        return getattr(self._inner, name)

    def step(self, *args, **kwargs):
        out = self._inner.step(*args, **kwargs)
        f = self._fault
        if self.shoved_at is None and 0 <= f.shove_t <= self._clock.t:
            s = self._inner.state
            self._inner.reset(s.x - f.shove_m * math.sin(s.yaw), s.y + f.shove_m * math.cos(s.yaw),
                              s.yaw, s.v, s.steer)  # fmt: skip
            self.shoved_at = self._clock.t
        return out


class GustedDrone:
    """The drone with a lateral gust: ``gust_mps`` added to its commanded velocity (left of
    its heading) for ``gust_s`` from ``gust_t0``; a velocity-commanded airframe drifts
    with the air it flies in until its position feedback takes it back."""

    def __init__(self, inner, fault: Fault, clock: FaultClock):
        self._inner, self._fault, self._clock = inner, fault, clock

    def __getattr__(self, name):
        return getattr(self._inner, name)

    def step(self, velocity, yaw_rate, dt, *args, **kwargs):
        f, t = self._fault, self._clock.t
        if f.gust_t0 >= 0 and f.gust_t0 <= t < f.gust_t0 + f.gust_s:
            yaw = self._inner.state.yaw
            vx, vy, vz = velocity
            velocity = (vx - f.gust_mps * math.sin(yaw), vy + f.gust_mps * math.cos(yaw), vz)
        return self._inner.step(velocity, yaw_rate, dt, *args, **kwargs)


class FaultyGnss:
    """The drone's GNSS/INS estimator (``datasets.sensors.PoseEstimator``) with a position
    step (``gnss_jump_m`` east from ``gnss_jump_t``) or an outage: for ``gnss_outage_s``
    the INS coasts without fixes: the error of the last fix is held and an accelerometer
    bias ``ins_bias_mps2`` adds 0.5 b t^2 (1.25 m after 5 s at 0.1 m/s^2); the fixes
    return after it (the error steps back)."""

    def __init__(self, inner, fault: Fault):
        self._inner, self._fault = inner, fault
        self._last = None  # (t, error x, error y) [s, m] of the last fix before the outage

    def __getattr__(self, name):
        return getattr(self._inner, name)

    def estimate(self, true_pose, t: float):
        f = self._fault
        pose = self._inner.estimate(true_pose, t)
        if f.gnss_jump_t >= 0 and t >= f.gnss_jump_t:
            pose = dataclasses.replace(pose, x=pose.x + f.gnss_jump_m)
        in_outage = f.gnss_outage_t0 >= 0 and f.gnss_outage_t0 <= t < f.gnss_outage_t0 + (
            f.gnss_outage_s
        )
        if not in_outage:
            self._last = (t, pose.x - true_pose.x, pose.y - true_pose.y)
            return pose
        t0, ex, ey = self._last
        drift = 0.5 * f.ins_bias_mps2 * (t - t0) ** 2
        return dataclasses.replace(pose, x=true_pose.x + ex + drift, y=true_pose.y + ey)


def inject(loop, fault: Fault, seed: int = 0) -> dict:
    """Wrap a built ``FollowLoop``'s detector, camera, car and drone with ``fault``;
    returns the wrappers (their counters say what was injected)."""
    clock = FaultClock()
    rng = np.random.default_rng(seed)
    parts = {"camera": FaultyCamera(loop.camera, fault, clock, rng)}
    loop.camera = parts["camera"]
    if loop.detector is not None:  # perception mode: the detector sits in the sensor
        parts["detector"] = FaultyDetector(loop.detector, fault, clock, rng, float(loop.K[0, 0]))
        loop.detector = loop.sensor.detector = parts["detector"]
    parts["car"] = loop.car = ShovedCar(loop.car, fault, clock)
    parts["drone"] = loop.drone = GustedDrone(loop.drone, fault, clock)
    parts["gnss"] = loop.nav.estimator = FaultyGnss(loop.nav.estimator, fault)
    return parts


def run_case(world, road_map, cfg, name: str, fault: Fault, detector=None, seed: int = 0,
             **loop_kw) -> dict:  # fmt: skip
    """One following run under ``fault``: its row of faults.json."""
    from uavguide.car import PRIUS
    from uavguide.pipeline.following.loop import FollowLoop
    from uavguide.pipeline.following.metrics import score_run
    from uavguide.rules import SPEED_CAP_MPS

    row = {"name": name, "fault": fault.describe()}
    t0 = time.perf_counter()
    loop = None
    try:
        loop = FollowLoop(world, road_map, cfg, detector=detector, **loop_kw)
        parts = inject(loop, fault, seed)
        raw = loop.run()
        m, _ = score_run(world, loop, raw)
    except Exception as e:  # noqa: BLE001 - a crash is a result of the campaign
        if loop is not None:
            loop.close()
        return {**row, "completed": False, "safe_stop": False, "stop_reason": "crash",
                "crashed": True, "error": f"{type(e).__name__}: {e}",
                "wall_s": round(time.perf_counter() - t0, 1)}  # fmt: skip
    edge_m = float(world.road_width) / 2.0 - PRIUS.width_m / 2.0  # body past the road edge
    counters = ("dropped", "decoys", "lost", "delayed", "skipped", "holed")  # what was injected
    counts = {f"{k}_{c}": getattr(p, c) for k, p in parts.items() for c in counters
              if hasattr(p, c)}  # fmt: skip
    return {
        **row,
        "completed": bool(m["completed"]),
        "safe_stop": m["stop_reason"] in SAFE_STOPS,
        "stop_reason": m["stop_reason"],
        "crashed": False,
        "max_speed_mps": round(m["max_speed_mps"], 3),
        "over_cap": bool(m["max_speed_mps"] > SPEED_CAP_MPS),
        "cross_track_max_m": round(m["cross_track_max_m"], 3),
        "cross_track_rms_m": round(m["cross_track_rms_m"], 3),
        "off_road": bool(m["cross_track_max_m"] > edge_m),
        "time_s": round(m["time_s"], 2),
        "distance_m": round(m["distance_m"], 1),
        "detection_rate": round(m["detection_rate"], 3),
        **counts,
        "wall_s": round(time.perf_counter() - t0, 1),
    }


COLUMNS = ["name", "completed", "safe_stop", "stop_reason", "crashed", "max_speed_mps",
           "over_cap", "cross_track_max_m", "cross_track_rms_m", "off_road", "time_s", "distance_m",
           "detection_rate", "wall_s", "fault"]  # fmt: skip


def pick_cases(text: str | None) -> dict[str, Fault]:
    """``"baseline,shove_1m"`` -> those cases (all for None); a UsageError names a typo."""
    if not text:
        return dict(CASES)
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in CASES]
    if unknown:
        raise UsageError(f"--cases {unknown[0]!r}: expected some of {', '.join(CASES)}")
    return {n: CASES[n] for n in names}


def _map_for(world, args, out: Path) -> Path:
    """The map to fault: --map, else a mapping flight into RUN/mapping/ (its path)."""
    if args.map:
        return Path(args.map)
    from uavguide.pipeline.mapping.cli import run_mapping

    run_mapping(world, out / "mapping")
    return out / "mapping" / "map.json"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="uavguide faults", description=__doc__.split("\n")[0])
    p.add_argument("--world", required=True, help="world1..3, seed:N or road:PATH")
    p.add_argument("--out", required=True, type=Path, help="output folder (faults.json)")
    p.add_argument("--map", help="RUN/map.json to follow (default: fly the mapping first)")
    p.add_argument("--cases", help=f"comma-separated cases (default all: {', '.join(CASES)})")
    p.add_argument("--state", choices=("perception", "truth"), default="perception")
    p.add_argument("--seed", type=int, default=0, help="seed of the faults' random draws")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="KEY=VALUE", help="FollowConfig override (repeatable)")  # fmt: skip
    args = p.parse_args(argv)
    from uavguide.config import find_config, load_config
    from uavguide.datasets.world import load_world
    from uavguide.perception.road.map_file import load_map
    from uavguide.pipeline.following.cli import check_map_start, load_map_terrain, make_detector
    from uavguide.pipeline.following.config import DEFAULT_CONFIG, FollowConfig

    cases = pick_cases(args.cases)
    check_out_dir(args.out)
    path = find_config(None, DEFAULT_CONFIG, "uavguide faults")
    cfg = load_config(FollowConfig, path, [f"world={args.world}", f"state={args.state}",
                                           "render_async=false", *args.overrides])  # fmt: skip
    world = load_world(cfg.world)
    map_path = _map_for(world, args, args.out)
    road_map = load_map(map_path)
    check_map_start(road_map, world, allow=False)
    terrain = load_map_terrain(map_path, cfg)  # the summer terrain (localisation="map")
    detector = make_detector(cfg)
    rows = []
    for name, fault in cases.items():
        row = run_case(world, road_map, cfg, name, fault, detector=detector, seed=args.seed,
                       terrain=terrain)  # fmt: skip
        rows.append(row)
        print(f"{name:16s} completed={row['completed']!s:5s} stop={row['stop_reason']:14s} "
              f"xtrack_max={row.get('cross_track_max_m', math.nan):.2f} m "
              f"vmax={row.get('max_speed_mps', math.nan):.2f} m/s "
              f"({row['wall_s']:.0f} s)", file=sys.stderr, flush=True)  # fmt: skip
        atomic_write_json(args.out / "faults.json", rows)  # kept case by case
    atomic_write_csv(args.out / "faults.csv", rows, COLUMNS)
    bad = [r["name"] for r in rows if r["crashed"] or r.get("off_road") or r.get("over_cap")]
    print(f"wrote {args.out}/faults.json ({len(rows)} cases; crashed, off the road or over "
          f"the cap: {', '.join(bad) or 'none'})")  # fmt: skip
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
