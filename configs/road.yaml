# The learned road segmenter's default recipe: uavguide train-road --config configs/road.yaml ...
# The recipe is RoadTrainConfig's defaults (training/train_road.py); this file holds only
# the keys that differ from them, each with a comment why, and none does.
# --set key=value changes a key for one run.
