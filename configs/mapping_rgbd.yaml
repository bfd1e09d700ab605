# Summer mapping flight on the colour road segmenter (models/road_segmenter_rgbd.onnx):
#   uavguide map --world W --config configs/mapping_rgbd.yaml
#   uavguide mission --world W --map-set learned_model=models/road_segmenter_rgbd.onnx \
#       --map-set map_segmenter=learned
# The flight, its end survey and the map's sections all read the colour model's mask
# (docs/ROAD.md "Colour"); the camera renders colour as well as depth.
learned_model: models/road_segmenter_rgbd.onnx
map_segmenter: learned
noisy_learned_model: ""  # the noisy model takes depth alone, this flight's model colour too
