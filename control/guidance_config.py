"""The mapping flight guidance's gains, limits and rules (``control.guidance``), and the
camera its frames come from."""

from __future__ import annotations

from dataclasses import dataclass

from uavguide.rules import MAX_HEIGHT_M


@dataclass(frozen=True)
class GuidanceConfig:
    """The guidance's gains, limits and rules."""

    # altitude
    target_height_m: float = 17.0  # [m] above the ground below
    max_height_m: float = 19.5  # [m] measured cap (the rule is 20 m; margin for noise)
    k_z: float = 0.8  # [1/s] height error -> climb rate
    clearance_m: float = 6.0  # [m] depth this much nearer than the ground below -> climb
    # the way on
    near_m: float = 3.0  # [m] radius of the circle that gives the way on (steering)
    far_m: float = 6.0  # [m] radius of the look-ahead circle (yaw, speed); shrunk to view
    annulus_m: float = 0.6  # [m] half width of the circles' annuli
    bin_deg: float = 6.0  # [deg] angle bins of the circle crossings
    max_turn_deg: float = 100.0  # [deg] the way on is within this of the direction of travel
    far_turn_deg: float = 80.0  # [deg] the far crossing continues the near one within this
    visited_m: float = 2.0  # [m] a crossing this near the path flown is behind
    back_tol_m: float = 1.0  # [m] a flown crossing this far back along the path: not a way on
    acquire_m: float = 3.0  # [m] nearest centre point farther than this -> acquire
    turn_away_m: float = 3.0  # [m] a far crossing this far beside the line ahead: a bend
    # speed and steering
    speed_max: float = 6.0  # [m/s]
    speed_min: float = 1.5  # [m/s]
    speed_no_far: float = 2.0  # [m/s] cap when the look-ahead circle finds nothing
    a_lat: float = 2.0  # [m/s^2] speed from the estimated curvature: v = sqrt(a_lat / kappa)
    speed_up_rate: float = 1.5  # [m/s^2] the commanded speed rises at most this fast
    k_lat: float = 1.0  # [1/s] lateral pull towards the centre line
    lat_speed_max: float = 2.0  # [m/s]
    k_yaw: float = 2.0  # [1/s] yaw error -> yaw rate
    launch_m: float = 4.0  # [m] flown along the launch pad's yaw before guidance takes over
    launch_speed: float = 2.0  # [m/s]
    # the road's end
    end_ticks: int = 5  # ... seen in this many of them -> the road's end
    end_slow_m: float = 9.0  # [m] slow down when the road's end in view is nearer than this
    end_stop_m: float = 6.0  # [m] ... and stop this far before it (the segmenter takes the
    # flat ground beyond a road's end for road when the drone is nearer than ~5 m)
    end_offset_m: float = 2.0  # [m] outermost rays of the end test (road_end_ahead)
    end_spread_m: float = 1.5  # [m]
    end_axis_m: float = 5.0  # [m] the end test's rays follow the centre line's axis within
    # this (else, where they see no end, the last chord flown)
    end_watch_ticks: int = 15  # hover at most this many ticks to confirm an end ...
    end_ignore_s: float = 1.0  # [s] end sights ignored after an unconfirmed watch
    end_sight_min_m: float = 4.5  # [m] the end's position comes from sights this far or more
    end_bias_m: float = 0.3  # [m] the mask's end lies this far past the road's (measured
    # at 5-6 m on world1-3 and a 150 m test road: +0.0 to +0.5 m, mean +0.3 m)
    launch_pad_m: float = 8.0  # [m] an "end" this near the launch pad is the road's start
    false_end_m: float = 3.0  # [m] an "end" this near a cancelled survey's is a bend
    # End survey: once the end is confirmed, the drone flies on to hover near it and
    # measures it again from nearly straight above. Beyond a road's end lies flat ground
    # at road height (a rounded cap about the road's half width), so any depth mask runs
    # on past the end; the plane segmenter's by 0 to 4 m depending on the terrain beyond,
    # the learned segmenter's by a steady ``end_cap_m`` from above.
    survey_back_m: float = 1.0  # [m] hover this far before the first end estimate
    survey_speed: float = 1.0  # [m/s]
    survey_ticks: int = 10  # frames taken while hovering there
    survey_max_s: float = 10.0  # [s] flying to the hover place at most this long
    survey_rays_back_m: float = 4.0  # [m] the mask-end rays start this far before it
    survey_trust_gap_m: float = 2.0  # [m] the survey mask ends this much or more past the
    # first estimate -> the first one is kept (its mask stopped at the road's end)
    survey_stop_gap_m: float = 1.0  # [m] the survey mask ends this much or more before the
    # first estimate -> it has no cap in it: its end is the road's (dev seeds 21-32, sitl
    # and gnss: where the cap rule ended the map within 0.4 m the gap was -0.73 m or more,
    # where it ended it 2.6-3.2 m short -1.86 m or less)
    end_cap_m: float = 3.0  # [m] the survey mask's end lies this far past the road's (the
    # median of the three rays; 12 worlds from 0.5 m before to 1.5 m past the end: median
    # 3.0 m, spread 2.2-4.0 m by world, steady within one)
    # [m] the same for an end segmenter that sees colour (the mapping flight puts it in
    # place of end_cap_m): the ground beyond the end has the height of the road but not
    # its colour, so that mask ends at the road's end (docs/ROAD.md)
    end_cap_colour_m: float = 0.0
    axis_path_m: float = 20.0  # [m] the last path flown the lip's axis is fitted to ...
    axis_travel_min_m: float = 5.0  # [m] ... when it spans at least this
    # lost and the search
    lost_grace_ticks: int = 3  # ticks without a way on that hold the last velocity
    lost_slow_s: float = 1.0  # [s] lost: coast along the last direction at speed_min
    lost_climb_s: float = 3.0  # [s] ... then hover and climb to max_height_m
    search_speed: float = 3.0  # [m/s] ... then a spiral around the last road point
    search_spacing_m: float = 6.0  # [m] between the spiral's turns
    search_yaw_rate: float = 0.4  # [rad/s] yaw sweep while searching
    seen_memory_s: float = 5.0  # [s] lost again while acquiring: fly on to the road seen
    relapse_s: float = 2.0  # [s] lost again this soon after a recovery: the search goes on
    lost_timeout_s: float = 60.0  # [s] lost this long -> abort the flight

    def __post_init__(self):
        def need(ok: bool, name: str, why: str):
            if not ok:
                raise ValueError(f"GuidanceConfig.{name}={getattr(self, name)!r}: {why}")

        need(0 < self.target_height_m <= self.max_height_m, "target_height_m",
             "must be in (0, max_height_m]")  # fmt: skip
        need(self.max_height_m <= MAX_HEIGHT_M, "max_height_m", "must be <= 20 m (the rule)")
        need(0 < self.near_m < self.far_m, "near_m", "must be in (0, far_m)")
        need(0 < self.speed_min <= self.speed_max, "speed_min", "must be in (0, speed_max]")
        need(self.survey_ticks >= 1, "survey_ticks", "must be >= 1")
        need(self.end_ticks >= 1, "end_ticks", "must be >= 1")
        need(self.end_cap_m >= 0 and self.survey_back_m >= 0 and self.end_cap_colour_m >= 0,
             "end_cap_m", "end_cap_m, end_cap_colour_m and survey_back_m must be >= 0")  # fmt: skip
        for name in ("k_z", "clearance_m", "annulus_m", "bin_deg", "a_lat", "k_yaw",
                     "launch_speed", "search_speed", "search_spacing_m", "lost_timeout_s",
                     "speed_up_rate", "speed_no_far", "survey_speed", "end_stop_m",
                     "end_offset_m", "end_spread_m", "end_axis_m", "end_sight_min_m",
                     "survey_stop_gap_m",
                     "end_watch_ticks"):  # fmt: skip
            need(getattr(self, name) > 0, name, "must be > 0")
        for name in ("launch_m", "end_bias_m", "lost_slow_s", "lost_climb_s", "k_lat",
                     "lost_grace_ticks", "seen_memory_s", "relapse_s", "back_tol_m"):  # fmt: skip
            need(getattr(self, name) >= 0, name, "must be >= 0")


@dataclass(frozen=True)
class CameraView:
    """The camera the guidance's frames come from: its tick and its field of view."""

    hz: float  # [Hz] camera and control tick
    hfov_deg: float  # [deg]
    width: int  # [px]
    height: int  # [px]
