# Default recipe of the learned road segmenter (uavguide train-road --config configs/road.yaml).
# Every key is a RoadTrainConfig field (training/train_road.py); --set key=value overrides.
model:
  inputs: [height, tilt]   # height above the fitted ground, surface tilt (road_model.road_input)
  input_size: [160, 128]   # (W, H) network input: a 320x240 frame at half size
  widths: [16, 24, 32, 64] # encoder channels at strides 2, 4, 8, 16
  context_dilations: [2, 4]
  out_stride: 2            # logits at 80x64, resized bilinearly to the frame
epochs: 5
batch_size: 16
lr: 0.003
weight_decay: 0.0001
warmup_epochs: 0.3
warmup_start_factor: 0.05
min_lr_ratio: 0.02
grad_clip: 5.0
bce_weight: 1.0
dice_weight: 1.0
augment: true
car_is_road: true          # the car stands on the road: its pixels are road surface
threshold: 0.0
max_frames: 0
val_frames: 200
max_iters_per_epoch: 0
threads: 1
seed: 0
progress: true
