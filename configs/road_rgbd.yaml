# The colour road segmenter's recipe (models/road_segmenter_rgbd.onnx, its model card):
# RoadTrainConfig's defaults (configs/road.yaml) with the colour frame's planes added.
#   uavguide train-road --data data/road_train_s --val data/road_val_s --out runs/road_rgbd \
#       --config configs/road_rgbd.yaml --export models/road_segmenter_rgbd.onnx
model:
  # height, tilt and the colour frame's R, G, B: the summer look's road differs from the
  # ground beside it in colour where depth shows no edge (a flush road, a road's end)
  inputs: [height, tilt, rgb]
