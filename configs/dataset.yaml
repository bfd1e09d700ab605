# DatasetConfig (datasets/generate.py): how `uavguide dataset` draws and renders frames.
# These are the defaults; any key can be changed here or with --set key=value
# (e.g. --set width=320 --set height=240, --set noise.model=none). Unknown keys are errors.
# Format, seed ranges and rules: docs/DATASET.md.

# Camera: the challenge camera is 640x480 with a 60 deg HFOV (fx = fy = 554.25 px);
# other sizes keep the field of view (320x240 renders ~4x faster).
width: 640                  # [px]
height: 480                 # [px]
hfov_deg: 60.0              # [deg]
max_range_m: 100.0          # [m] depth beyond is 0 (no return)

# Depth noise (datasets/render.py NoiseConfig): stereo law sigma_z = z^2 * subpixel_px /
# (f * baseline): 0.015 m at 10 m, 0.06 m at 20 m; edge pixels drop out; 1 mm steps.
noise:
  model: stereo             # "stereo" | "none"
  baseline_m: 0.12          # [m]
  subpixel_px: 0.01         # [px]
  sensor_width_px: 640      # [px] the physical sensor the law refers to
  edge_threshold_m: 0.25    # [m] depth jump that marks an edge pixel
  edge_dropout: 0.5         # probability an edge pixel has no return
  quantize_mm: 1.0          # [mm]

# Looks: "summer" (textured), "winter" (plain snow, the car keeps its colour) or "mixed".
look: mixed
winter_share: 0.5           # share of winter frames when look is mixed

# Drone
altitude_m: [10.0, 20.0]    # [m] above the ground right below the drone, uniform
car_altitude_slack_m: 3.0   # [m] drone above the car's chassis must be in altitude_m +- this
                            #     (else re-drawn: no car 50 m below a drone over a mountainside)
roll_pitch_max_deg: 5.0     # [deg] roll and pitch uniform in +-this; yaw uniform, full circle

# Car on the road
car_lateral_max_m: 2.4      # [m] centre offset from the centre line, uniform (clipped to the lane)
heading_noise_deg: 20.0     # [deg] car yaw = road direction + uniform(+-this) (driving forward)
random_heading_share: 0.1   # share of cars at a uniformly random yaw (covers the full circle)
road_end_margin_m: 5.0      # [m] keep this far from the road's ends

# What a frame shows (drawn once per frame)
negative_share: 0.1         # no car: the drone over the road (within negative_offset_m)
negative_offset_m: 4.0      # [m]
border_cut_share: 0.15      # car centre placed across an image edge (partly cut off)
border_cut_range: [-0.4, 0.3]  # centre's signed distance inside the edge [car lengths]
interior_margin: 0.5        # other cars: centre at least this many car lengths from the edges

# Sliver rule: a frame whose car shows fewer than min_car_pixels pixels (cut by the border,
# hidden by a tree) is re-drawn (new poses, same kind and look); after max_attempts the
# frame becomes a negative.
min_car_pixels: 30
max_attempts: 20

# Worlds per split (procedural seeds: train 1_000_000 + (seed % 1000) * 1000 + k,
# val 2_000_000 + ..., test 3_000_000 + ... plus the named worlds). Frame i uses world
# i % len(worlds).
worlds_train: 16
worlds_val: 4
worlds_test: 4
test_named_worlds: [world1, world2, world3]
worlds: []                  # non-empty: exactly these worlds, whatever the split
world_overrides: []         # WorldConfig key=value for procedural worlds, e.g. [length_max_m=200]

# The car's body paint (uavguide.car.parse_paint): red, white, black, silver, grey, blue,
# green, yellow, orange, "r,g,b" in [0, 1], or random (a paint per frame, 15 % each white,
# black and greys, the rest any hue; recorded per annotation as "paint").
car_paint: random
