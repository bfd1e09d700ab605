"""The mapping flight's guidance: a state machine from the centre line in view to a command.

Everything it sees is in the estimated pose's world frame; it never sees the truth. Each
camera tick ``Guidance.step`` runs the handler of the current ``State`` and returns a
``Command`` (world-frame velocity, yaw rate, the state for the flight log):

- ``LAUNCH``: the first ``launch_m`` along the launch pad's yaw (at the road's very start
  the image below the drone is half the flat ground beyond the road's end, so neither
  guidance nor the map use those frames) -> ``TRACK``.
- ``TRACK``: velocity along the chord from the nearest centre point to where the
  ``near_m`` circle crosses the centre line ahead (anticipates bends), plus a lateral pull
  towards the centre line (``k_lat``); yaw towards the ``far_m`` crossing; speed from the
  curvature the two imply, v = sqrt(a_lat / kappa) within [speed_min, speed_max], lower
  when the far crossing is missing or the road's end is in view. The way on is the
  crossing closest to the direction of travel that is not near the path already flown.
  Within ``end_stop_m`` of an end in view the drone hovers (an ``EndWatch``) for up to
  ``end_watch_ticks`` ticks; it is the end once ``end_ticks`` of them saw it (or the road
  is lost right after an unconfirmed watch). Its position is the median of the sights
  from ``end_sight_min_m`` or more (nearer, the segmenter joins the flat ground beyond a
  road's end to the road) -> ``SURVEY``.
- ``ACQUIRE``: road in view but not below: fly to its nearest centre point not flown over.
- ``LOST``: no road ahead: hold the last velocity for ``lost_grace_ticks``, coast slowly
  for ``lost_slow_s``, hover and climb for ``lost_climb_s``, then fly a spiral around the
  last place the road was seen, sweeping the yaw; ``ABORT`` after ``lost_timeout_s``.
  TRACK, ACQUIRE and LOST each look for the centre line first.
- ``SURVEY``: fly on to ``survey_back_m`` before the end estimate and, from nearly
  straight above, measure the end again (``Survey``, with the ``EndMeter`` the pipeline
  gives): the road's 3 cm lip in the height profile along the road's axis; without a lip
  the first estimate is kept when the survey mask ends ``survey_trust_gap_m`` or more
  beyond it, else the end is the survey mask's end less ``end_cap_m``. A centre line
  going on from there cancels it (a bend) -> ``END`` (or back to ``TRACK``).

Transitions happen in one place, ``_go``, which logs them.
"""

from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from uavguide.angles import wrap_angle
from uavguide.control.end_survey import (
    EndSight,
    EndWatch,
    Survey,
    WatchEnded,
    median_sight,
    survey_verdict,
)
from uavguide.control.guidance_config import CameraView, GuidanceConfig
from uavguide.control.path import (
    Crossing,
    FlownPath,
    angle_diff,
    circle_crossings,
    local_direction,
    pick_far,
    pick_near,
)

log = logging.getLogger(__name__)


class State(enum.Enum):
    """The guidance's states; the values are the flight log's ``state`` ids."""

    LAUNCH = 0
    TRACK = 1
    ACQUIRE = 2
    LOST = 3
    END = 4
    ABORT = 5
    SURVEY = 6

    @property
    def label(self) -> str:
        return self.name.lower()


class View(Protocol):
    """What the guidance reads of one frame (``perception.road.centreline.RoadView``)."""

    ridge: np.ndarray  # (n, 2) centre-line points in view, world xy [m]
    height_m: float | None  # measured height above the ground below [m]
    nearest_m: float | None  # low percentile of the depth image [m]

    def end_ahead(self, start, direction, offset_m: float, spread_m: float) -> float | None:
        """Distance [m] from ``start`` along ``direction`` to the road's end in view."""


class EndMeter(Protocol):
    """The end survey's geometry (``perception.road.road_end.RoadEndMeter``)."""

    def axis_from_path(self, path: np.ndarray, point, direction): ...
    def axis_from_view(self, ridge: np.ndarray, point, direction): ...
    def profile(self, frame, axis) -> tuple[np.ndarray, np.ndarray]: ...
    def find_lip(self, along, z) -> tuple[float, float] | None: ...


@dataclass
class Command:
    vx: float  # [m/s] world frame
    vy: float
    vz: float
    yaw_rate: float  # [rad/s]
    state: State
    note: str = ""


@dataclass
class Search:
    """The road lost (LOST, ACQUIRE) and found again."""

    since: float | None = None  # [s] lost since (None: not lost)
    prev_since: float | None = None  # [s] when the last recovered loss began
    found_t: float = -math.inf  # [s] when the road was last found again
    theta: float = 0.0  # [rad] the spiral's angle
    seen: np.ndarray | None = None  # (2,) road centre last seen while acquiring
    seen_t: float = -math.inf  # [s] when


class Guidance:
    """Waypoint choice, speed, yaw, altitude and the recovery: the state machine above.

    ``meter``: the end survey's geometry; ``camera``: the tick and field of view.
    """

    def __init__(self, cfg: GuidanceConfig, camera: CameraView, meter: EndMeter,
                 x0: float, y0: float, yaw0: float):  # fmt: skip
        self.cfg = cfg
        self.camera = camera
        self.meter = meter
        self.state = State.LAUNCH
        self.heading = float(yaw0)  # [rad] direction of travel along the road
        self.launch_from = np.array([x0, y0], float)
        self.launch_yaw = float(yaw0)
        self.path = FlownPath(self.launch_from)  # along the road, not searching
        self.search = Search()
        self.lost_events = 0
        self.last_good = self.launch_from.copy()  # last centre point below the drone
        self.on_road = False  # this frame may go into the map
        self.speed = 0.0  # [m/s] commanded along the road (for logs)
        self.last_v = (0.0, 0.0)  # [m/s] last tracking velocity command
        self.misses = 0  # consecutive tracking ticks without a way on
        self.end_distance: float | None = None  # [m] road end ahead in view
        self.end_sights: list[EndSight] = []
        self.watch: EndWatch | None = None  # while confirming an end in view
        self.last_watch: WatchEnded | None = None
        self.end_ignore_until = -math.inf  # [s] after an unconfirmed end
        self.end_point: tuple[np.ndarray, np.ndarray] | None = None  # (point, direction)
        self.survey: Survey | None = None  # the end survey in progress
        self.survey_result: dict = {}  # what the survey measured (the metrics' record)
        self.false_ends: list[np.ndarray] = []  # (2,) where a survey found the road go on

    @property
    def path_length(self) -> float:
        """[m] flown along the road (estimated)."""
        return self.path.length

    # ---------------------------------------------------------------- the tick
    def step(self, t: float, xy: np.ndarray, yaw: float, view: View, survey=None) -> Command:
        """One tick's command from the estimated position ``xy`` (2,) and yaw [rad].

        ``survey``: what the end survey measures in this frame, while surveying (a
        ``perception.road.road_end.SurveyFrame``)."""
        self.on_road = False
        if self.state is State.SURVEY:
            return self._on_survey(t, xy, yaw, view, survey)
        if self.state in (State.LAUNCH, State.TRACK):
            self.path.remember(xy)
        if self.state is State.LAUNCH:
            return self._on_launch(t, xy, yaw, view)
        return self._on_road_search(t, xy, yaw, view)

    def _go(self, new: State, t: float, note: str) -> None:
        """The one place the state changes: logged, with the search's bookkeeping."""
        old = self.state
        if new is old:
            return
        search = self.search
        if new in (State.LOST, State.ACQUIRE) and old is State.TRACK:
            self.lost_events += 1
            log.warning("t=%.1f s: road %s (%s)", t, "lost" if new is State.LOST else
                        "off below the drone", note)  # fmt: skip
        elif new is State.TRACK and old in (State.LOST, State.ACQUIRE):
            lost_for = t - search.since if search.since is not None else 0.0
            log.info("t=%.1f s: road found again after %.1f s (%s)", t, lost_for, note)
        else:
            log.info("t=%.1f s: %s -> %s (%s)", t, old.label, new.label, note)
        relapse = (old is State.TRACK and search.prev_since is not None
                   and t - search.found_t <= self.cfg.relapse_s)  # fmt: skip
        if new in (State.LOST, State.ACQUIRE) and search.since is None:
            # lost again just after a recovery: go on with that search (no coast, climb)
            search.since = search.prev_since if relapse else t
            if relapse:
                search.seen, search.seen_t = self.last_good.copy(), t
        if new is State.TRACK:
            search.prev_since, search.since = search.since, None
            search.found_t = t
        if new is State.LOST and old in (State.TRACK, State.LAUNCH) and not relapse:
            search.theta = 0.0  # a fresh search; from ACQUIRE the spiral goes on
        self.state = new

    # ---------------------------------------------------------------- handlers
    def _on_launch(self, t, xy, yaw, view: View) -> Command:
        """Along the launch pad's yaw for ``launch_m``, then tracking."""
        cfg = self.cfg
        if float(np.linalg.norm(xy - self.launch_from)) < cfg.launch_m:
            v = cfg.launch_speed
            c, s = math.cos(self.heading), math.sin(self.heading)
            return Command(v * c, v * s, self._altitude(view),
                           self._yaw_rate(yaw, self.heading), State.LAUNCH)  # fmt: skip
        self._go(State.TRACK, t, f"launched {cfg.launch_m:.1f} m")
        return self._on_road_search(t, xy, yaw, view)

    def _on_road_search(self, t, xy, yaw, view: View) -> Command:
        """TRACK, ACQUIRE and LOST: follow the centre line where it is usable (the state
        follows from what is in view), else recover."""
        cmd = self._follow(t, xy, yaw, view)
        if cmd is not None:
            return cmd
        return self._recover(t, xy, yaw, view)

    def _follow(self, t, xy, yaw, view: View) -> Command | None:
        """Follow the centre line; None when the road is not usable this tick."""
        cfg = self.cfg
        ridge = view.ridge
        if len(ridge) < 3:
            return self._lose(t, "no road in view")
        dist = np.linalg.norm(ridge - xy, axis=1)
        i_near = int(np.argmin(dist))
        p_near = ridge[i_near]
        if dist[i_near] > cfg.acquire_m:
            return self._acquire(t, xy, yaw, view, dist)
        near = None
        for r in (cfg.near_m, cfg.near_m + 1.5, cfg.near_m - 1.0):  # a ridge gap on one circle
            if near is None and r > 1.0:
                near = self._pick_near(circle_crossings(ridge, xy, r, cfg.annulus_m, cfg.bin_deg),
                                       p_near)  # fmt: skip
        end_d, direction = self._end_test(view, ridge, p_near)
        if end_d is not None:
            self.end_sights.append(EndSight(p_near + end_d * direction, direction.copy(), end_d, t))
        if t < self.end_ignore_until and self.watch is None:
            end_d = None
        if (
            end_d is not None
            and self.watch is None
            and self._turns_away(ridge, xy, near, direction, p_near)
        ):
            end_d = None  # the centre line bends on beyond the "end": a bend's outer edge
        if self.watch is not None or (end_d is not None and end_d <= cfg.end_stop_m):
            return self._watch_end(t, view, end_d)
        if near is None:
            return self._no_way_on(t, view, end_d)
        self.misses = 0
        h = view.height_m or cfg.target_height_m
        cam = self.camera
        half_fwd = h * math.tan(math.radians(cam.hfov_deg) / 2) * cam.height / cam.width
        far_r = max(cfg.near_m + 1.0, min(cfg.far_m, 0.85 * half_fwd))  # inside the view
        far = self._pick_far(
            circle_crossings(ridge, xy, far_r, cfg.annulus_m, cfg.bin_deg), near, xy
        )
        if self.state is not State.TRACK:
            self._go(State.TRACK, t, f"centre line {dist[i_near]:.1f} m away")
        self.on_road = True
        self.last_good = p_near.copy()

        chord = near.point - p_near
        tang = chord / max(float(np.linalg.norm(chord)), 1e-6)  # (2,) along the road
        self.heading = math.atan2(tang[1], tang[0])
        lat = p_near - xy
        lat -= tang * float(lat @ tang)  # perpendicular part only
        lat_v = cfg.k_lat * lat
        n_lat = float(np.linalg.norm(lat_v))
        if n_lat > cfg.lat_speed_max:
            lat_v *= cfg.lat_speed_max / n_lat
        speed, yaw_des = self._speed_and_yaw(xy, near, far, end_d)
        v = speed * tang + lat_v
        self.last_v = (float(v[0]), float(v[1]))
        return Command(float(v[0]), float(v[1]), self._altitude(view),
                       self._yaw_rate(yaw, yaw_des), State.TRACK)  # fmt: skip

    def _acquire(self, t, xy, yaw, view: View, dist: np.ndarray) -> Command:
        """Road in view but not below: fly to its nearest centre point not flown over."""
        cfg = self.cfg
        order = np.argsort(dist)
        target = view.ridge[order[0]]
        for i in order[:: max(1, len(order) // 50)]:
            if not self.path.visited(view.ridge[i], cfg.visited_m):
                target = view.ridge[i]
                break
        self._go(State.ACQUIRE, t, f"centre line {dist[order[0]]:.1f} m away")
        self.search.seen, self.search.seen_t = target.copy(), t
        if self._timed_out(t):
            return Command(0.0, 0.0, 0.0, 0.0, State.ABORT)
        d = target - xy
        n = max(float(np.linalg.norm(d)), 1e-6)
        v = min(cfg.search_speed, 0.8 * n) * d / n
        return Command(float(v[0]), float(v[1]), self._altitude(view),
                       self._yaw_rate(yaw, self.heading), State.ACQUIRE)  # fmt: skip

    def _recover(self, t, xy, yaw, view: View) -> Command:
        """Lost: coast slowly, then hover and climb, then spiral around the last road point."""
        cfg, search = self.cfg, self.search
        if self._timed_out(t):
            return Command(0.0, 0.0, 0.0, 0.0, State.ABORT)
        lost_for = t - (search.since if search.since is not None else t)
        if lost_for < cfg.lost_slow_s:
            c, s = math.cos(self.heading), math.sin(self.heading)
            v = cfg.speed_min
            return Command(v * c, v * s, self._altitude(view), 0.0, State.LOST, "coast")
        vz = self._altitude(view, climb=True)
        if search.seen is not None and t - search.seen_t <= cfg.seen_memory_s:
            d = search.seen - xy  # the road was seen there a moment ago (acquire)
            n = float(np.linalg.norm(d))
            if n > 1.0:
                v = min(cfg.search_speed, 0.8 * n) * d / n
                return Command(float(v[0]), float(v[1]), vz, 0.0, State.LOST,
                               "to the road seen")  # fmt: skip
        if lost_for < cfg.lost_slow_s + cfg.lost_climb_s:
            return Command(0.0, 0.0, vz, 0.0, State.LOST, "climb")
        b = cfg.search_spacing_m / (2 * math.pi)  # [m/rad] spiral r = b * theta
        r = max(b * search.theta, 1.0)
        search.theta += cfg.search_speed / r / self.camera.hz
        r = b * search.theta
        target = self.last_good + r * np.array([math.cos(search.theta),
                                                math.sin(search.theta)])  # fmt: skip
        d = target - xy
        v = cfg.k_lat * 2.0 * d
        n = float(np.linalg.norm(v))
        if n > cfg.search_speed * 1.5:
            v *= cfg.search_speed * 1.5 / n
        return Command(float(v[0]), float(v[1]), vz, cfg.search_yaw_rate, State.LOST, "search")

    def _timed_out(self, t: float) -> bool:
        since = self.search.since
        if since is not None and t - since > self.cfg.lost_timeout_s:
            self._go(State.ABORT, t, f"road not found for {self.cfg.lost_timeout_s:.0f} s")
            return True
        return False

    def _lose(self, t: float, note: str) -> Command | None:
        """Lost; but lost just after an end that was not confirmed: that was the end."""
        if self.last_watch is not None and t - self.last_watch.t <= self.cfg.relapse_s:
            return self._finish(t, f"road lost {t - self.last_watch.t:.1f} s after an end "
                                   "in view: that was its end")  # fmt: skip
        self._go(State.LOST, t, note)
        return None

    def _no_way_on(self, t, view: View, end_d: float | None) -> Command | None:
        """No crossing ahead: the road's end (it stops in view), a ragged frame, or lost."""
        if end_d is not None:
            return self._watch_end(t, view, end_d)
        self.misses += 1
        if self.misses <= self.cfg.lost_grace_ticks and self.state is State.TRACK:
            # a frame or two without a way on (ragged mask): hold the last velocity
            self.on_road = True
            return Command(*self.last_v, self._altitude(view), 0.0, State.TRACK, "hold")
        return self._lose(t, "no way on ahead, road not ending in view")

    # ---------------------------------------------------------------- the road's end
    def _end_test(self, view: View, ridge: np.ndarray, p_near: np.ndarray):
        """(distance [m] to the road's end in view or None, the direction looked along).

        Along the centre line's axis near ``p_near`` first (near an end the last chord
        flown swings by 10-30 deg as its far point reaches the cap), else along that
        chord: in a tight bend the centre line's axis points into the bend, and the
        chord's rays meet the bend's outer edge, an "end" the survey then finds the road
        going on from."""
        heading = np.array([math.cos(self.heading), math.sin(self.heading)])
        direction = local_direction(ridge, p_near, self.cfg.end_axis_m, heading)
        end_d = self._end_ahead(view, p_near, direction)
        if end_d is None and direction is not heading:  # (no centre line near: the chord)
            direction = heading
            end_d = self._end_ahead(view, p_near, direction)
        return end_d, direction

    def _end_ahead(self, view: View, p_near: np.ndarray, direction: np.ndarray):
        """Distance [m] from p_near to the road's end in view ahead, or None."""
        cfg = self.cfg
        end_d = view.end_ahead(p_near, direction, cfg.end_offset_m, cfg.end_spread_m)
        if end_d is not None and (
            np.linalg.norm(p_near + end_d * direction - self.launch_from) < cfg.launch_pad_m
        ):
            end_d = None  # the road's start (the launch pad) looks like an end
        if end_d is not None and any(
            np.linalg.norm(p_near + end_d * direction - f) < cfg.false_end_m
            for f in self.false_ends
        ):
            end_d = None  # a bend the end survey found the road going on from
        self.end_distance = end_d
        return end_d

    def _turns_away(self, ridge, xy, near, direction, p_near) -> bool:
        """A far crossing of the centre line well off the straight line ahead."""
        if near is None:
            return False
        cfg = self.cfg
        far = self._pick_far(circle_crossings(ridge, xy, cfg.far_m, cfg.annulus_m,
                                              cfg.bin_deg), near, xy)  # fmt: skip
        if far is None:
            return False
        rel = far.point - p_near
        return abs(float(rel @ np.array([-direction[1], direction[0]]))) > cfg.turn_away_m

    def _watch_end(self, t, view: View, end_d: float | None) -> Command:
        """The road's end may be in view: hover up to ``end_watch_ticks`` ticks; it is the
        end once ``end_ticks`` of them saw it (the test fails on some frames of a real
        end, whose ragged mask the flat ground beyond it joins), else fly on."""
        cfg = self.cfg
        if self.watch is None:
            self.watch = EndWatch(t)
            log.info("t=%.1f s: road end in view %.1f m ahead? hovering to confirm", t,
                     end_d if end_d is not None else math.nan)  # fmt: skip
        watch = self.watch
        watch.ticks += 1
        watch.hits += end_d is not None
        self.on_road = True
        if watch.hits >= cfg.end_ticks:
            return self._finish(t, f"road ends {self.end_distance or math.nan:.1f} m ahead in "
                                   f"view ({watch.hits} of {watch.ticks} frames)")  # fmt: skip
        if watch.ticks < cfg.end_watch_ticks:
            return Command(0.0, 0.0, self._altitude(view), 0.0, State.TRACK, "end in view?")
        self.watch = None
        log.info("t=%.1f s: not the road's end (%d of %d frames); on", t, watch.hits,
                 watch.ticks)  # fmt: skip
        self.last_watch = WatchEnded(t, watch.start_t)
        self.end_ignore_until = t + cfg.end_ignore_s
        return Command(0.0, 0.0, self._altitude(view), 0.0, State.TRACK, "end not confirmed")

    def _end_estimate(self):
        """(point (2,), direction (2,)) of the road's end: the median of the sights from at
        least ``end_sight_min_m`` away (nearer, the ground beyond the end joins the mask),
        less ``end_bias_m`` (even from there the mask ends a little past the road)."""
        far = [x for x in self.end_sights if x.distance >= self.cfg.end_sight_min_m]
        if not far:  # seen only from near: where the mask ends is not where the road does
            log.info("road end seen only from nearer than %.1f m: not used to cut the map",
                     self.cfg.end_sight_min_m)  # fmt: skip
            return None
        point, d = median_sight(far)
        return point - self.cfg.end_bias_m * d, d

    def _finish(self, t: float, note: str) -> Command:
        """The road's end: its position from the sights since the last watch began; then
        the end survey."""
        cfg = self.cfg
        t0 = self.watch.start_t if self.watch is not None else self.last_watch.start_t
        last = self.last_watch
        if self.watch is not None and last is not None and t0 - last.t <= cfg.relapse_s:
            # a watch begun right after an unconfirmed one watches the same end: its sights
            # count too (the first one's from farther away, the second's from near)
            t0 = last.start_t
        self.end_sights = [x for x in self.end_sights if x.t >= t0 - 1.0]
        self.end_point = self._end_estimate()
        self.watch = None
        rough = self.end_point
        if rough is None and self.end_sights:  # seen only from near: still a place to go
            rough = median_sight(self.end_sights)
        if rough is None:
            self._go(State.END, t, note)
            return Command(0.0, 0.0, 0.0, 0.0, State.END)
        point, d = rough
        # The road's axis for the lip profile: the path flown up to here follows the
        # centre line (the frames' centre points near a rounded mask end stray, and a
        # first estimate past the end would put them on the cap).
        s_path = self.path.s
        recent = self.path.points[s_path >= s_path[-1] - cfg.axis_path_m]
        travel = recent[-1] - recent[0]  # the way flown: sights from near can point off
        norm = float(np.linalg.norm(travel))
        axis = None
        if norm > cfg.axis_travel_min_m:
            axis = self.meter.axis_from_path(recent, point, travel / norm)
        self.survey = Survey(target=point - cfg.survey_back_m * d, direction=d,
                             start=point - cfg.survey_rays_back_m * d, origin=point, t0=t,
                             axis=axis)  # fmt: skip
        self.survey_result = {"first_estimate": [float(v) for v in point],
                              "axis_from": None if axis is None else "path"}  # fmt: skip
        self._go(State.SURVEY, t, f"{note}; surveying the end from above")
        return Command(0.0, 0.0, 0.0, 0.0, State.SURVEY)

    def _on_survey(self, t, xy, yaw, view: View, survey) -> Command:
        """Fly at ``survey_speed`` to ``survey_back_m`` before the first end estimate (at
        most ``survey_max_s``), hover ``survey_ticks`` frames measuring the end
        (``end_survey.survey_verdict``), unless the road goes on from there (a bend)."""
        cfg, sv = self.cfg, self.survey
        d = sv.direction
        to = sv.target - xy
        dist = float(np.linalg.norm(to))
        arrived = dist < 0.5 or t - sv.t0 > cfg.survey_max_s
        vz = self._altitude(view)
        yaw_rate = self._yaw_rate(yaw, math.atan2(d[1], d[0]))
        if not arrived:
            v = min(cfg.survey_speed, 0.8 * dist) * to / max(dist, 1e-6)
            return Command(float(v[0]), float(v[1]), vz, yaw_rate, State.SURVEY, "to the end")
        sv.ticks += 1
        sv.goes_on += self._road_goes_on(xy, view)
        if sv.goes_on * 2 > cfg.survey_ticks:  # a bend's outer edge, not the road's end
            return self._resume(t, view, sv.goes_on, sv.ticks)
        if survey is not None:
            sv.record(survey, cfg.end_offset_m)
        if sv.ticks < cfg.survey_ticks:
            return Command(0.0, 0.0, vz, yaw_rate, State.SURVEY, "measuring the end")
        self.end_point, note = survey_verdict(sv, self.end_point, self.survey_result, cfg,
                                              self.meter)  # fmt: skip
        self.survey = None
        if self.end_point is not None:
            self.survey_result["end"] = [float(v) for v in self.end_point[0]]
        self._go(State.END, t, note)
        return Command(0.0, 0.0, 0.0, 0.0, State.END)

    def _road_goes_on(self, xy: np.ndarray, view: View) -> bool:
        """The centre line in view crosses the ``far_m`` circle around the drone somewhere
        not flown over: the road goes on from here. (At a real end the mask runs on
        over the flat cap, but its ridge stops ``ridge_min_m`` short of the cap's rim,
        within ~4.5 m of the hovering drone: a smaller circle would cross it.)"""
        cfg = self.cfg
        if len(view.ridge) < 3:
            return False
        crossings = circle_crossings(view.ridge, xy, cfg.far_m, cfg.annulus_m, cfg.bin_deg)
        return any(not self.path.visited(c.point, cfg.visited_m) for c in crossings)

    def _resume(self, t: float, view: View, goes_on: int, ticks: int) -> Command:
        """The survey found the road going on beyond the 'end': back to tracking; end
        sights within ``false_end_m`` of that place are ignored from now on."""
        self.false_ends.append(self.survey.target + self.cfg.survey_back_m * self.survey.direction)
        self.survey = None
        self.end_point = None
        self.survey_result["cancelled"] = self.survey_result.get("cancelled", 0) + 1
        self.last_watch = None
        self._go(State.TRACK, t, f"not the road's end: the road goes on in {goes_on} of "
                                 f"{ticks} survey frames (a bend)")  # fmt: skip
        return Command(0.0, 0.0, self._altitude(view), 0.0, State.TRACK, "end cancelled")

    # ---------------------------------------------------------------- the way on
    def _pick_near(self, crossings: list[Crossing], p_near: np.ndarray) -> Crossing | None:
        """``path.pick_near`` with this flight's heading, path and state."""
        cfg = self.cfg
        recovering = self.state in (State.LOST, State.ACQUIRE)
        return pick_near(crossings, self.heading, self.path, p_near, recovering,
                         math.radians(cfg.max_turn_deg), cfg.visited_m, cfg.back_tol_m)  # fmt: skip

    def _pick_far(self, crossings, near: Crossing, xy) -> Crossing | None:
        return pick_far(crossings, near, xy, self.path, math.radians(self.cfg.far_turn_deg),
                        self.cfg.visited_m)  # fmt: skip

    def _speed_and_yaw(self, xy, near: Crossing, far: Crossing | None, end_d: float | None):
        """Speed [m/s] from the curvature the crossings imply; yaw [rad] towards the far one.

        A circle's chord of length L at angle a from the tangent has curvature 2 sin(a) / L.
        """
        cfg = self.cfg
        speed = cfg.speed_max
        if far is not None:
            to_far = far.point - xy
            chord_len = float(np.linalg.norm(to_far))
            turn = angle_diff(math.atan2(to_far[1], to_far[0]), self.heading)
            kappa = 2.0 * math.sin(min(turn, math.pi / 2)) / max(chord_len, 1e-3)  # [1/m]
            speed = min(speed, math.sqrt(cfg.a_lat / max(kappa, 1e-6)))
            yaw_des = math.atan2(to_far[1], to_far[0])
        else:
            speed = min(speed, cfg.speed_no_far)
            yaw_des = near.angle
        if end_d is not None and end_d < cfg.end_slow_m:  # creep up to the stop
            speed = min(speed, max(0.5, end_d - cfg.end_stop_m + 0.5))
        speed = max(cfg.speed_min, speed) if end_d is None else max(0.3, speed)
        # slow down at once, speed up gently: the curvature estimate is noisy
        speed = min(speed, self.speed + cfg.speed_up_rate / self.camera.hz)
        self.speed = speed
        return speed, yaw_des

    def _altitude(self, view: View, climb: bool = False) -> float:
        """Climb rate [m/s]: hold ``target_height_m``; ``max_height_m`` when climbing or
        when something in view is ``clearance_m`` nearer than the ground below."""
        cfg = self.cfg
        if view.height_m is None:
            return 0.0
        target = cfg.target_height_m
        near = view.nearest_m
        if climb or (near is not None and near < view.height_m - cfg.clearance_m):
            target = cfg.max_height_m
        vz = cfg.k_z * (target - view.height_m)
        if view.height_m > cfg.max_height_m:
            vz = min(vz, -0.5)  # never linger above the measured cap
        return vz

    def _yaw_rate(self, yaw: float, yaw_des: float) -> float:
        return self.cfg.k_yaw * wrap_angle(yaw_des - yaw)
