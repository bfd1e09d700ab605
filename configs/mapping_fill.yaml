# Summer mapping flight with the map fill (docs/ROAD.md "Fill"): the colour road model's
# sections stand in where the plane segmenter's are off (nearly flush roads):
#   uavguide map --world W --config configs/mapping_fill.yaml
#   uavguide mission --world W --map-set map_fill_model=models/road_segmenter_rgbd.onnx
# The flight still steers on the depth model; the camera renders colour on every frame.
map_fill_model: models/road_segmenter_rgbd.onnx
