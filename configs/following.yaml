# Winter following (uavguide follow / mission): the defaults of
# pipeline/winter_following.py FollowConfig, written out. Override any key on the
# command line with --set key=value (nested: --set stanley.k_e=2.0).
world: world1
state: perception            # perception (ONNX detector in the loop) | truth (true car pose)
detector: models/detector.onnx
detector_threads: 1
refine_heading: true         # detector headings refined from depth (perception/refine.py)
min_score: 0.3
camera_hz: 20.0
control_hz: 20.0
physics_hz: 100.0
width: 320                   # render at the detector's input size, same 60 deg HFOV
height: 240
hfov_deg: 60.0
noise_model: stereo          # depth noise: stereo | none
speed_profile: physical      # physical (curvature + accel/brake passes) | seed
gains: default               # default (stanley: below) | seed (the seed's gains)
speed_cap: 9.72              # [m/s] 35 km/h
cap_margin: 0.1              # [m/s] profile below the cap (speed-estimate noise)
a_lat_max: 4.0               # [m/s^2]
a_accel: 2.5                 # [m/s^2]
a_brake: 4.0                 # [m/s^2]
seed_v_min: 1.0              # [m/s] floor of the seed's law (as written it stalls on hairpins)
path_smoothing: 3.0          # smoothing lam of the map's centre-line spline
lost_timeout_s: 1.0          # [s] without an accepted measurement -> safe stop
map_gate_m: 4.0              # [m] fixes farther than this from the map centre line are rejected
acquire_timeout_s: 3.0       # [s]
stop_decel: 4.0              # [m/s^2]
drone_height_m: 17.0         # [m] above the ground below (rule: <= 20 m)
seed: 0
video: false
max_time_s: 600.0
max_distance_m: 0.0          # 0 = the whole road
end_tolerance_m: 2.0
max_overrun_m: 6.0           # [m] driven past the true end of the road -> not completed
drop_detections_after_s: -1.0
window_margin_px: 16         # [px] detection window round the tracked car (0 = full frames)
window_max_gap_s: 0.17       # [s] windows only while the last accepted fix is this recent (views are planned a tick ahead)
render_async: true           # cast the next frame's scene in a render process while this one is measured
latency_ticks: 1             # frame of tick k measured at tick k+1 (rendered beside while the last is measured); 0: in its own tick
follower:                    # drone PD follower (control/drone.py FollowerGains)
  lead_s: 0.0                # aim at the car itself: a lead swings the view out at hairpins
tracker:                     # car tracker (perception/tracker.py TrackerConfig)
  yaw_std_rad: 0.2           # detector heading trusted less: its noise is not white
  yaw_accel_std: 10.0        # [rad/s^2] the estimate's yaw rate keeps up with the steering (3 lags: session 19)
