# The car detector's default recipe: uavguide train --config configs/detector.yaml ...
# The recipe is TrainConfig's defaults (training/config.py); this file holds only the
# keys that differ from them, each with a comment why, and none does.
# --set key=value changes a key for one run (on a GPU machine, e.g. --set num_workers=8).
