# Summer mapping flight (uavguide map / mission): the defaults of
# pipeline/summer_mapping.py MappingConfig, written out. Override any key on the command
# line with --set key=value; nested configs too: --set road.fit_points=3000 (RoadPlaneConfig,
# perception/road_plane.py), --set mapper.bin_m=1.0 (MapperConfig, perception/mapping.py),
# --set drone.speed_max=10 (DroneLimits, control/drone.py). Their defaults live in their
# modules and are not repeated here.
world: world1
segmenter: learned           # the flight's: learned (perception/road_model.py) | plane (depth plane fit)
map_segmenter: plane         # the map's cross sections come from this one (plane | learned) ...
map_every: 3                 # ... on every 3rd frame while tracking
flight_binning: 2            # frames read out 2x2-binned while tracking with no end in view (1 = whole)
learned_model: models/road_segmenter.onnx
camera_hz: 10.0              # camera and control tick [Hz]
width: 320                   # render size [px]; same 60 deg HFOV as the 640x480 camera
height: 240
hfov_deg: 60.0
noise_model: stereo          # depth noise: stereo | none
# altitude (the rule: at most 20 m above the ground below)
target_height_m: 17.0        # [m] above the ground below (median depth of the image centre)
max_height_m: 19.5           # [m] measured cap
k_z: 0.8                     # [1/s]
clearance_m: 6.0             # [m] something this much nearer than the ground below -> climb
clearance_percentile: 2.0    # [%] of the depth image taken as "the nearest thing in view"
center_window: 0.1           # side of the central depth window, fraction of W and H
# road geometry: the centre line is the ridge of the mask's distance transform
grid_px: 4
ridge_min_m: 1.5
ridge_tol_cells: 1.5
# guidance
near_m: 3.0                  # [m] circle that gives the way on (steering)
far_m: 6.0                   # [m] look-ahead circle (yaw, speed), shrunk to the view
annulus_m: 0.6
bin_deg: 6.0
max_turn_deg: 100.0
visited_m: 2.0               # [m] a crossing this near the path flown is behind
acquire_m: 3.0               # [m] centre line farther than this from the drone -> acquire
speed_max: 6.0               # [m/s]
speed_min: 1.5
speed_no_far: 2.0            # [m/s] when the look-ahead circle finds nothing (road ends)
a_lat: 2.0                   # [m/s^2] v = sqrt(a_lat / kappa)
speed_up_rate: 1.5           # [m/s^2] the commanded speed rises at most this fast
k_lat: 1.0                   # [1/s]
lat_speed_max: 2.0
k_yaw: 2.0                   # [1/s]
launch_m: 4.0                # [m] flown along the launch pad's yaw first
launch_speed: 2.0
# which cross sections go into the map
filter_sections: true        # drop sections whose midpoint is off the mask's medial axis
section_tol_cells: 1.2
start_clip_m: 30.0           # [m] flown within which sections behind the launch pad go
end_margin_m: 0.5            # [m] sections farther past the recognised road end go
# road end and recovery
end_ticks: 5                 # an end seen in this many ticks of the watch is the end
end_slow_m: 9.0             # [m] slow down when the road's end in view is nearer
end_stop_m: 6.0             # [m] ... and stop this far before it
end_offset_m: 2.0           # [m] side rays of the end test
end_spread_m: 1.5
end_watch_ticks: 15         # hover at most this many ticks to confirm an end ...
end_sight_min_m: 4.5        # [m] the end's position comes from sights this far or more
end_bias_m: 0.3             # [m] the mask's end lies about this far past the road's
end_survey: true            # then fly on and measure the end again from above ...
end_segmenter: learned      # ... with this segmenter (plane | learned)
survey_back_m: 1.0          # [m] hover this far before the first estimate
survey_speed: 1.0           # [m/s]
survey_ticks: 10            # frames measured there
survey_trust_gap_m: 2.0     # [m] survey mask ends >= this past the first estimate: keep it
end_cap_m: 3.0              # [m] the survey mask ends this far past the road (flat cap)
survey_step: true           # first: the road's 3 cm lip in the averaged height profile
step_lateral_m: 2.0         # [m] profile strip half width about the road's axis
step_bin_m: 0.2             # [m] profile bins (medians)
step_side_m: 1.5            # [m] line fits each side of a candidate edge
step_min_m: 0.018           # [m] a drop between these is the lip ...
step_max_m: 0.045           # [m] ... larger is a ditch or a bank
step_cap_slope_max: 0.03    # [m/m] the fit after the lip must be level (the cap)
step_search_m: [-4.5, 1.5]  # [m] searched along the road from the first estimate
lost_grace_ticks: 3
lost_slow_s: 1.0
lost_climb_s: 3.0
search_speed: 3.0
search_spacing_m: 6.0
search_yaw_rate: 0.4
seen_memory_s: 5.0          # [s] lost again while acquiring: fly on to the road seen
relapse_s: 2.0              # [s] lost again this soon after a recovery: the search goes on
lost_timeout_s: 60.0
# pose estimate: true pose + noise (the map is built with the noisy pose)
pose_sigma_xy_m: 0.0
pose_sigma_yaw_deg: 0.0
pose_noise_tau_s: 0.0        # [s] 0 = white
# run and scoring
seed: 0
max_time_s: 600.0
iou_every: 5                 # truth mask every 5th frame for road_iou_mean (scoring only)
map_async: true              # the map segmenter's frames in a niced worker process (same map)
progress: true
plot: true
