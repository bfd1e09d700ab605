# The learned road segmenter for depth noisier than the camera's spec
# (models/road_segmenter_noisy.onnx; MappingConfig.noisy_learned_model):
#   uavguide train-road --config configs/road_noisy.yaml ...
# The default recipe (RoadTrainConfig's defaults) with more of the rendered stereo noise on
# three of four frames, training and validation: up to 8x the rendered sigma, log-uniform
# (median 2.8x), the range a mapping flight meets when its camera is noisier than the
# spec. The flight gives this model only frames noisier than the spec
# (perception/road/noise_switch.py).
noise_scale_max: 8.0
noise_clean_share: 0.25
