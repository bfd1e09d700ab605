# Default recipe of the car detector (uavguide train --config configs/detector.yaml).
# Every key is a TrainConfig field (training/train_detector.py); --set key=value overrides.
model:
  channels: rgbd
  input_size: [320, 240]
  strides: [8, 16]
  width_mult: 0.25
  depth_mult: 1.0
  stage_channels: [32, 64, 128, 256]
  head_channels: 32
  head_reduce: 32            # a 1x1 conv to 32 channels before each head's 3x3 (0 before session 16)
  leaky_slope: 0.1
  prior_prob: 0.01
assign:
  center_radius: 2.5
  size_bounds: [64.0]
  overlap: 16.0
loss:
  box: 5.0
  box_type: giou
  l1: 1.0
  obj: 1.0
  iou_aware: true
  heading: 4.0               # 2.0 before session 15
  heading_type: l2
  axis: 1.0                  # the heading's axis term (0 before session 15; docs/DETECTOR.md)
  center: 1.0
epochs: 21                  # 3927 iterations of the 6000-frame set: 49 min on 2 idle CPU cores (session 15)
batch_size: 32
lr: 0.003
weight_decay: 0.05
warmup_epochs: 1.0
warmup_start_factor: 0.01
min_lr_ratio: 0.02
ema_decay: 0.999
ema_tau: 300.0
grad_clip: 10.0
augment: true
cache: true
num_workers: 2
threads: 0
seed: 0
eval_interval: 2
score_threshold: 0.5
nms_iou: 0.5
max_iters_per_epoch: 0
device: auto
progress: true
